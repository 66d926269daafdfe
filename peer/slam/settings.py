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
    # While the tracker works on a frame, local mapping pauses at its checkpoints for at most
    # this long per frame: the Python of both threads cannot run at once, and tracking must
    # not wait on mapping. The bound keeps mapping going when frames arrive back to back. The
    # pause begins before feature extraction: that runs without the GIL but on both cores
    # (frame.OrbExtractor), and mapping running beside it took one of them.
    mapping_yield_ms: float = 20.0
    init_min_matches: int = 100
    # ORB-SLAM2 uses 1°; a two-view map from less parallax at 2 m is noisy enough that the
    # scale of a forward walk drifts (walk-in, 600 frames, Sim(3) ATE: room-a 6.9 cm at 1°,
    # 1.2 mm at 2°; room-b 8.3 cm at 2°, 1.6 mm at 3°). Measured again with today's mapping
    # (bench_slam, 9 sequences): 2° tracks 90-98 % of frames instead of 86-97 %, but the
    # room-b and room-c walk-ins drift to 11.9 and 6.8 cm and scale errors reach 6 % (3-11 % in four
    # later runs). Why: a 2° forward start's map has its depths bent (room-b: interquartile 0.83-1.37
    # of the true depths, far points too near; 0.97-1.03 at 3°), for ~120 frames, and a global BA
    # does not undo it.
    init_min_parallax_deg: float = 3.0
    # Search radius (pixels at level 0) when tracking the last frame with the motion model.
    motion_search_px: float = 15.0
    min_tracked_local: int = 30
    min_tracked_after_reloc: int = 50
    max_local_keyframes: int = 30
    local_ba_keyframes: int = 10
    # With culling on, keyframes the local BA holds fixed at the least (two fix a monocular
    # map's scale). Without culling ORB-SLAM2's rule (the keyframes outside the window that
    # see its points, and keyframe 0) is better: forcing two there pinned early windows to the
    # scale of their two oldest keyframes (inline runs, 600 frames, scale error with 2 vs 1:
    # room-b orbit -1.30 vs -0.50 %, room-c walk-in -0.62 vs -0.22 %, room-a walk-in -0.56 vs
    # -0.62 %, room-a orbit +0.34 vs +0.27 %).
    local_ba_min_fixed_culling: int = 2
    triangulation_neighbours: int = 10
    fuse_neighbours: int = 10
    # ORB-SLAM2's keyframe culling (90 % of the points seen by three others). Its scale
    # drift came from local BAs left with one fixed keyframe (fixed: `local_ba_min_fixed_culling`).
    # Off by default still: on 600-frame sims it halves the keyframes and keeps the Sim(3)
    # ATE, but the marker-calibrated scale is worse (room-a handheld -0.44/-0.62 % vs
    # +0.05/+0.07 % in two runs each, room-b orbit -1.00 vs -0.69 %).
    cull_keyframes: bool = False
    # Culling never touches the newest keyframes.
    keep_recent_keyframes: int = 6
    reloc_min_matches: int = 20
    # Marker-anchored start: keypoints on the marker needed to start a map from one view, and
    # the baseline (fraction of the scene depth) after which its second keyframe is taken.
    # As many as tracking asks of a relocalisation (a map of one view is as new to it): with 30
    # (what tracking needs to stay "ok") random room 2309's soft photograph started a map on 30
    # points, kept 26 on the next frame and was lost for good; every anchored start of the
    # tuning and report halves had 92 or more, and a two-view start is the better way in below.
    anchor_min_points: int = 50
    anchor_second_kf_baseline: float = 0.03
