"""`PeerConfig`: everything one `coplanar peer` process is told, checked once, before anything starts."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coplanar.shared.errors import UserError
from coplanar.shared.geometry import MODES
from coplanar.shared.net import config_from_args
from coplanar.shared.protocol import check_id, check_room

TRACKERS = ("slam", "groundtruth")
TABLE_FRAMES = ("edges", "paper")


@dataclass(frozen=True)
class PeerConfig:
    """One peer's flags (see node.add_arguments for what each means), ids checked."""

    peer_id: str
    source: str  # TUM folder, image folder, video, camera index or stream URL
    room: str = "default"
    camera: Path | None = None
    marker: Path | None = None
    marker_width: float | None = None
    tracker: str = "slam"
    realtime: bool = False
    loop: bool = False
    frames: int | None = None
    duration: float | None = None
    ar_video: Path | None = None
    depth_model: str | None = None
    record: Path | None = None
    stats_json: Path | None = None
    mode: str = "collaboration"
    table_frame: str = "edges"
    view_port: int | None = None  # --view: the live AR page's port
    view_host: str = "127.0.0.1"
    preview_hz: float | None = None
    zenoh: Any = field(default=None, compare=False)  # zenoh.Config; None: Zenoh's defaults

    def __post_init__(self) -> None:
        try:
            check_id(self.peer_id, "peer id")
            check_room(self.room)
            if self.depth_model is not None:
                check_id(self.depth_model, "depth model")
        except ValueError as exc:
            raise UserError(f"{exc}; choose another --id/--room/--depth-model") from None
        for value, allowed, flag in ((self.tracker, TRACKERS, "--tracker"), (self.mode, MODES, "--mode"),
                                     (self.table_frame, TABLE_FRAMES, "--table-frame")):
            if value not in allowed:
                raise UserError(f"{flag} {value!r} is not one of {', '.join(allowed)}")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> PeerConfig:
        return cls(peer_id=args.id, source=str(args.source), room=args.room, camera=args.camera, marker=args.marker,
                   marker_width=args.marker_width, tracker=args.tracker, realtime=args.realtime, loop=args.loop,
                   frames=args.frames, duration=args.duration, ar_video=args.ar_video, depth_model=args.depth_model,
                   record=args.record, stats_json=args.stats_json, mode=args.mode, table_frame=args.table_frame,
                   view_port=args.view, view_host=args.view_host, preview_hz=args.preview,
                   zenoh=config_from_args(args))

    @property
    def wants_ar(self) -> bool:
        """An AR frame is drawn: for --ar-video, or for the live view (--view, --preview)."""
        return self.ar_video is not None or self.view_port is not None or bool(self.preview_hz)

    @property
    def needs_depth(self) -> bool:
        """Depth is read only where it is used: the groundtruth tracker's plane and the AR view's oracle
        occlusion (a depth worker replaces the latter with --depth-model)."""
        return self.tracker == "groundtruth" or (self.wants_ar and self.depth_model is None)

    @property
    def colour_now_and_then(self) -> bool:
        """A ground-truth peer without a marker or an AR view reads a frame's colour only for the table's
        mosaic views (every few frames): a TUM folder's colour PNGs are decoded then, not every frame."""
        return self.tracker == "groundtruth" and self.marker is None and not self.wants_ar

    @property
    def keep_records(self) -> bool:
        """Per-frame records (poses, avatars, stage times) are for --stats-json only: a live session of
        hours must not grow."""
        return self.stats_json is not None
