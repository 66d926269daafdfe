"""`PeerReport`: what one peer process measured, as `coplanar peer --stats-json` writes it.

The peer writes it (`PeerReport.write`) and the session tools read it (`PeerReport.load`), by
attribute instead of by string key. The file is plain JSON with the keys it has always had:

    id room mode tracker source intrinsics{fx fy cx cy width height fps} frames dropped states
    source_stats wall_s fps scaled scale status{reason detail} anchored_frame
    plane{locked T_SP hull_xz inliers rms estimates relocks refines t_lock history[{t T_SP event?}]
          frame shape}
    network{t_open latency_ms latency_ms_all interval_ms rejected rejected_by_sender poses_received
            hulls_published inbox_coalesced inbox_dropped events avatars[{peer t_sent t_cb t_recv seq
            theta theta_sender T_SC}] consistent leader live seat n theta seats intersection}
    stages{frames process_cpu_ms_per_frame cpu_ms wall_ms cpu_ms_per_frame?}
    depth{model submitted sent replies ... by_worker} | null
    poses[{seq t frame frame_t state seat n theta scaled T_SC}]

Files written before a key existed load with that field at its default. A key this module does
not know (written by a newer peer) is kept in the part's `extra` and written back as it was, so
`from_dict(d).to_dict() == d` for every file a peer wrote.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

# A latency or interval summary (peer/avatars.percentiles_ms): {"n": 0} or n, p50, p90, p99, max, mean in ms.
Percentiles = dict[str, float]


class _Part:
    """A JSON object as a dataclass: one field a key, in the file's order, unknown keys in `extra`.

    `_parts` names the fields that are parts themselves ("one", "list" or "map" of that class);
    `_omit_none` the keys the file leaves out rather than writes as null.
    """

    _parts: ClassVar[dict[str, tuple[str, type]]] = {}
    _omit_none: ClassVar[frozenset[str]] = frozenset()

    @classmethod
    def _names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls) if f.name != "extra"]

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        names = cls._names()
        kw: dict[str, Any] = {}
        for name in names:
            if name not in d:
                continue
            v = d[name]
            how = cls._parts.get(name)
            if how is not None and v is not None:
                shape, part = how
                v = (part.from_dict(v) if shape == "one" else [part.from_dict(x) for x in v] if shape == "list"
                     else {k: part.from_dict(x) for k, x in v.items()})
            kw[name] = v
        return cls(**kw, extra={k: v for k, v in d.items() if k not in names})

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in self._names():
            v = getattr(self, name)
            if v is None and name in self._omit_none:
                continue
            how = self._parts.get(name)
            if how is not None and v is not None:
                shape = how[0]
                v = (v.to_dict() if shape == "one" else [x.to_dict() for x in v] if shape == "list"
                     else {k: x.to_dict() for k, x in v.items()})
            out[name] = v
        out.update(self.extra)
        return out


def _array(v, shape: tuple[int, ...]) -> np.ndarray | None:
    return None if v is None else np.asarray(v, dtype=float).reshape(shape)


@dataclass
class IntrinsicsReport(_Part):
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    width: int = 0
    height: int = 0
    fps: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class StatusReport(_Part):
    """Why the peer was not (yet) metric and on its table at its last frame ("ok" when it was)."""

    reason: str | None = None
    detail: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class PlaneChange(_Part):
    """One change of T_SP: locked, re-locked, refined (with `event`, why), rescaled or reset (T_SP None)."""

    _omit_none: ClassVar[frozenset[str]] = frozenset({"event"})

    t: float = 0.0
    T_SP: list | None = None
    event: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def T_SP_array(self) -> np.ndarray | None:
        return _array(self.T_SP, (4, 4))


@dataclass
class PlaneReport(_Part):
    """The table as the peer last gave it out, and every change of its frame (`history`)."""

    _parts: ClassVar[dict[str, tuple[str, type]]] = {"history": ("list", PlaneChange)}

    locked: bool = False
    T_SP: list | None = None
    hull_xz: list = field(default_factory=list)
    inliers: int = 0
    rms: float = 0.0
    estimates: int = 0
    relocks: int = 0
    refines: int = 0
    t_lock: float | None = None
    history: list[PlaneChange] = field(default_factory=list)
    frame: str | None = None  # --table-frame: "edges" or "paper"
    shape: str | None = None  # None (undecided), "rectangle" or "round"
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def T_SP_array(self) -> np.ndarray | None:
        return _array(self.T_SP, (4, 4))

    @property
    def hull(self) -> np.ndarray:
        return np.asarray(self.hull_xz, dtype=float).reshape(-1, 2)


@dataclass
class AvatarRecord(_Part):
    """One pose of another peer turned into an avatar: when sent, taken by the callback, mapped."""

    peer: str = ""
    t_sent: float = 0.0
    t_cb: float | None = None
    t_recv: float = 0.0
    seq: int = 0
    theta: float = 0.0  # this peer's seat angle when it mapped the pose
    theta_sender: float | None = None  # the sender's seat angle it was mapped with
    T_SC: list | None = None  # the avatar's camera in this peer's S
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def T_SC_array(self) -> np.ndarray | None:
        return _array(self.T_SC, (4, 4))


@dataclass
class IntersectionReport(_Part):
    leader: str | None = None
    epoch: int = 0
    members: list[str] = field(default_factory=list)
    pts: list = field(default_factory=list)
    area: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def polygon(self) -> np.ndarray:
        return np.asarray(self.pts, dtype=float).reshape(-1, 2)


@dataclass
class NetworkSummary(_Part):
    """The coordination loop's `summary()`: latencies, counts, events, avatars and the last shared frame.

    `events` stay as the loop recorded them ({"t", "kind", ...}, fields by kind): `events_of(kind)`.
    """

    _parts: ClassVar[dict[str, tuple[str, type]]] = {"avatars": ("list", AvatarRecord),
                                                     "intersection": ("one", IntersectionReport)}

    t_open: float = 0.0
    latency_ms: dict[str, Percentiles] = field(default_factory=dict)
    latency_ms_all: Percentiles = field(default_factory=dict)
    interval_ms: dict[str, Percentiles] = field(default_factory=dict)
    rejected: int = 0
    rejected_by_sender: dict[str, int] = field(default_factory=dict)
    poses_received: int = 0
    hulls_published: int = 0
    inbox_coalesced: int = 0
    inbox_dropped: int = 0
    events: list[dict[str, Any]] = field(default_factory=list)
    avatars: list[AvatarRecord] = field(default_factory=list)
    consistent: bool = True
    leader: str | None = None
    live: list[str] = field(default_factory=list)
    seat: int | None = None
    n: int = 0
    theta: float | None = None
    seats: dict[str, int] = field(default_factory=dict)
    intersection: IntersectionReport | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def events_of(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("kind") == kind]


@dataclass
class StageSummary(_Part):
    """The frame loop's CPU and wall time by stage (peer/node.StageClock.summary): ms a frame."""

    _omit_none: ClassVar[frozenset[str]] = frozenset({"cpu_ms_per_frame"})

    frames: int = 0
    process_cpu_ms_per_frame: float = 0.0
    cpu_ms: dict[str, dict[str, float]] = field(default_factory=dict)  # stage -> median, p95, mean
    wall_ms: dict[str, dict[str, float]] = field(default_factory=dict)
    cpu_ms_per_frame: dict[str, list[float]] | None = None  # stage -> one value a frame (with --stats-json)
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class DepthReport(_Part):
    """The depth client's counts (peer/depth_client.DepthClientStats) and the model it asked for."""

    model: str = ""
    submitted: int = 0
    sent: int = 0
    replies: int = 0
    superseded: int = 0
    timeouts: int = 0
    late: int = 0
    errors: int = 0
    rejected: int = 0
    lost: int = 0
    resent: int = 0
    by_worker: dict[str, int] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class PoseRecord(_Part):
    """One published pose: its seq and time, the source frame, state, seat and the camera in S."""

    seq: int = 0
    t: float = 0.0
    frame: int = 0
    frame_t: float = 0.0
    state: str = "init"
    seat: int | None = None
    n: int = 0
    theta: float = 0.0
    # Poses of files from before each pose said so were the calibrated ones (readers took them as metric).
    scaled: bool = True
    T_SC: list | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def T_SC_array(self) -> np.ndarray | None:
        return _array(self.T_SC, (4, 4))


@dataclass
class PeerReport(_Part):
    """Everything one peer process measured (see the module docstring for the file's keys)."""

    _parts: ClassVar[dict[str, tuple[str, type]]] = {
        "intrinsics": ("one", IntrinsicsReport), "status": ("one", StatusReport), "plane": ("one", PlaneReport),
        "network": ("one", NetworkSummary), "stages": ("one", StageSummary), "depth": ("one", DepthReport),
        "poses": ("list", PoseRecord)}

    id: str = ""
    room: str = ""
    mode: str = ""
    tracker: str = ""
    source: str = ""
    intrinsics: IntrinsicsReport = field(default_factory=IntrinsicsReport)
    frames: int = 0
    dropped: int = 0
    states: dict[str, int] = field(default_factory=dict)
    source_stats: dict[str, Any] = field(default_factory=dict)  # the source's own counts (shared/datasets)
    wall_s: float = 0.0
    fps: float = 0.0
    scaled: bool = False
    scale: float | None = None
    status: StatusReport = field(default_factory=StatusReport)
    anchored_frame: int | None = None  # the frame the map started from the marker at (SLAM), if it did
    plane: PlaneReport = field(default_factory=PlaneReport)
    network: NetworkSummary = field(default_factory=NetworkSummary)
    stages: StageSummary = field(default_factory=StageSummary)
    depth: DepthReport | None = None
    poses: list[PoseRecord] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def load(cls, path: str | Path) -> PeerReport:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def write(self, path: str | Path) -> None:
        """Written whole or not at all: a reader never sees half a file."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_dict()))
        tmp.replace(path)
