"""Tunable parameters of the SLAM system, with ORB-SLAM2's defaults where it has one."""

from __future__ import annotations

from dataclasses import dataclass, field

from .frame import ExtractorSettings


@dataclass
class Settings:
    extractor: ExtractorSettings = field(default_factory=ExtractorSettings)
    # Run local mapping on its own thread (the system's design); False runs it inline after
    # each keyframe, which makes runs reproducible for tests.
    threaded_mapping: bool = True
    init_min_matches: int = 100
    init_min_parallax_deg: float = 1.0
    # Search radius (pixels at level 0) when tracking the last frame with the motion model.
    motion_search_px: float = 15.0
    min_tracked_local: int = 30
    min_tracked_after_reloc: int = 50
    max_local_keyframes: int = 30
    local_ba_keyframes: int = 10
    triangulation_neighbours: int = 10
    fuse_neighbours: int = 10
    reloc_min_matches: int = 20
