"""What the peer's frame loop tracks a frame with: the `Tracker` protocol and its two adapters.

    GroundTruthTracker   the dataset's groundtruth.txt (tests the network apart from SLAM quality)
    SlamTracker          monocular SLAM (peer/slam) with the paper's one-off marker scale

A tracker turns a frame into a `Tracked` (state, camera in S, the frame's 3-D points in S and
their pixels), says whether it is metric (`scaled`, `scale`) and, while it is not, why
(`status`). It owns how the table plane is tuned for its points (`plane_config`) and what it
knows of the table (`plane_prior`: the plane the marker lies on). When its map changes units
(a calibration, or its refinement) it calls the callbacks given to `on_rescale` with the
factor, once per change, and that frame is tracked as `TrackState.INIT` (it is in the old
units); the frame loop tells it the table is locked with `table_locked()`.
"""

from __future__ import annotations

import enum
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from coplanar.peer.marker import DETECT_EVERY_CALIBRATED, DETECT_EVERY_UNCALIBRATED, MarkerPlane
from coplanar.peer.plane import PlaneConfig
from coplanar.shared.datasets import Intrinsics, read_groundtruth
from coplanar.shared.errors import UserError
from coplanar.shared.geometry import inv_se3

# Pixels sampled from rendered depth for the plane (groundtruth tracker): every STRIDE-th
# pixel; until the plane locks only the central part of the image, where the table is.
DEPTH_STRIDE = 10
CENTRE_FRACTION = 0.6

# Map points are sparse and noisier than rendered depth: wider inlier band, and cells linked
# across 15 cm, since a plain table top gives few points and the largest group of cells linked
# across 6 cm held a fifth of the table (generalization suite, tuning seeds 1000-1007: hull
# IoU median 0.35 → 0.78 with 5 cm cells linked by 3).
SLAM_PLANE_CONFIG = PlaneConfig(threshold=0.015, min_points=25, stable_estimates=4, cell=0.05, link_cells=3,
                                check_every=3)
# Rendered depth: the plane estimator's defaults are tuned for it.
GROUNDTRUTH_PLANE_CONFIG = PlaneConfig()


class TrackState(enum.StrEnum):
    """A tracked frame's state; its value (and what it compares equal to) is the wire's name for it
    in Pose and Status."""

    INIT = "init"  # not (yet) tracking in this map: starting, or the frame the map changed units on
    OK = "ok"
    LOST = "lost"


@dataclass
class Tracked:
    """One tracked frame: state, camera in S (or None), the frame's 3-D points in S and their pixels."""

    state: TrackState
    T_SC: np.ndarray | None
    points_S: np.ndarray
    pixels: np.ndarray
    # CPU seconds the tracker spent on this frame on threads of its own (the ORB extractor's worker):
    # the frame loop's clock sees only its own thread.
    helper_cpu_s: float = 0.0

    @classmethod
    def without_pose(cls, state: TrackState) -> Tracked:
        return cls(state, None, np.zeros((0, 3)), np.zeros((0, 2)))


@runtime_checkable
class Tracker(Protocol):
    """What the frame loop needs of a tracker (see the module docstring)."""

    name: str  # --tracker's value
    plane_config: PlaneConfig  # how the table plane is estimated from this tracker's points

    @property
    def scaled(self) -> bool:
        """Whether lengths are metres."""

    @property
    def scale(self) -> float | None:
        """Metres per map unit, once known."""

    @property
    def ready_for_plane(self) -> bool:
        """Whether the plane may be estimated from its points now."""

    @property
    def plane_prior(self) -> MarkerPlane | None:
        """The plane the marker lies on, in S, once seen: the table is that plane."""

    @property
    def anchored_frame(self) -> int | None:
        """The frame the map was started from the marker on (metric from it), if it was."""

    def track(self, frame) -> Tracked: ...

    def status(self) -> tuple[str, str] | None:
        """(reason, sentence) while this tracker keeps the peer from being metric, else None."""

    def on_rescale(self, callback: Callable[[float], None]) -> None:
        """Call `callback(factor)` whenever the map's units are multiplied by `factor`."""

    def table_locked(self) -> None:
        """The table plane is locked: the tracker may give the plane more of each frame."""

    def close(self) -> None: ...


class GroundTruthTracker:
    """The dataset's true camera poses, with S = the first camera's frame (as a SLAM would start).

    The plane is still estimated from measurements: the rendered depth back-projected at
    sampled pixels (the image's centre until the table is locked), so the table frame carries
    a real (small) estimation error. Metric from the start; never rescaled.
    """

    name = "groundtruth"
    plane_config = GROUNDTRUTH_PLANE_CONFIG
    scaled = True
    scale: float | None = 1.0
    ready_for_plane = True
    anchored_frame = None

    def __init__(self, root: Path, intrinsics: Intrinsics, marker: Path | None = None,
                 marker_width: float | None = None) -> None:
        gt = root / "groundtruth.txt"
        if not gt.is_file():
            raise UserError(f"--tracker groundtruth needs {gt}; use a TUM folder with ground truth or --tracker slam")
        self.t, T_WC = read_groundtruth(gt)
        self.T_WS = T_WC[0].copy()
        self.T_SC_all = np.einsum("ij,njk->nik", inv_se3(self.T_WS), T_WC)
        self.K_inv = np.linalg.inv(intrinsics.K)
        self._centre_only = True
        # With --marker the table is the plane the marker lies on (found in the frames and put
        # in S through the true pose); without one the plane estimator's own rule picks it.
        self.finder = None
        if marker is not None:
            from coplanar.peer.calibration import load_marker
            from coplanar.peer.marker import MarkerFinder

            cal = load_marker(Path(marker), marker_width)
            self.finder = MarkerFinder(cal.image, cal.width_m, intrinsics.K, intrinsics.dist,
                                       (int(intrinsics.width), int(intrinsics.height)))
        self.plane_prior: MarkerPlane | None = None
        self._frames = 0

    def close(self) -> None:
        """Nothing to release: the poses are an array."""

    def status(self) -> tuple[str, str] | None:
        return None  # metric from the start: the dataset's poses are in metres

    def on_rescale(self, callback: Callable[[float], None]) -> None:
        """Never called: the dataset's poses are in metres from the first frame."""

    def table_locked(self) -> None:
        self._centre_only = False

    def track(self, frame) -> Tracked:
        i = int(np.argmin(np.abs(self.t - frame.t)))
        if abs(self.t[i] - frame.t) > 0.02:
            return Tracked.without_pose(TrackState.LOST)
        T_SC = self.T_SC_all[i]
        self._frames += 1
        prior = self.plane_prior
        if self.finder is not None and (prior is None or self._frames % DETECT_EVERY_CALIBRATED == 0
                                        or prior.worth_following(self._frames)):
            # The poses are metric: once the marker's place is known, this frame's pose predicts it.
            predicted = None if prior is None else prior.homography_in(self.finder, T_SC)
            s = self.finder.find(frame.image, detect=self.finder.detect_due(self._frames, DETECT_EVERY_UNCALIBRATED),
                                 predicted=predicted)
            if s is not None and (self.plane_prior is None or self.plane_prior.improved_by(s)):
                self.plane_prior = MarkerPlane.seen(self.finder, s, T_SC, self._frames)
        if frame.depth is None:
            return Tracked(TrackState.OK, T_SC, np.zeros((0, 3)), np.zeros((0, 2)))
        h, w = frame.depth.shape
        if self._centre_only:
            m = (1.0 - CENTRE_FRACTION) / 2
            vs = np.arange(int(h * m), int(h * (1 - m)), DEPTH_STRIDE)
            us = np.arange(int(w * m), int(w * (1 - m)), DEPTH_STRIDE)
        else:
            vs = np.arange(DEPTH_STRIDE // 2, h, DEPTH_STRIDE)
            us = np.arange(DEPTH_STRIDE // 2, w, DEPTH_STRIDE)
        uu, vv = np.meshgrid(us, vs)
        z = frame.depth[vv, uu].astype(float).ravel()
        uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(float)
        ok = z > 0
        uv, z = uv[ok], z[ok]
        rays = (self.K_inv @ np.column_stack([uv, np.ones(len(uv))]).T).T
        pts_C = rays * z[:, None]
        pts_S = pts_C @ T_SC[:3, :3].T + T_SC[:3, 3]
        return Tracked(TrackState.OK, T_SC, pts_S, uv)


class SlamTracker:
    """Monocular SLAM (peer/slam) with the paper's one-off marker scale calibration.

    The marker's part is `coplanar track`'s (`peer.calibration.MarkerScale`): the map starts
    from the marker when it is in view (metric from that frame), else it is calibrated once
    from marker views measured against the settled map; frames are counted as this peer
    tracked them (a real-time peer skips frames it has no time for).
    """

    name = "slam"
    plane_config = SLAM_PLANE_CONFIG

    def __init__(self, intrinsics: Intrinsics, marker: Path | None, marker_width: float | None,
                 anchor: bool = True) -> None:
        # The SLAM stack is heavy; the groundtruth tracker never loads it.
        from coplanar.peer.calibration import MarkerScale, load_marker
        from coplanar.peer.slam import System

        self.intrinsics = intrinsics
        self.system = System(intrinsics)
        self.scale: float | None = None
        self.scaled = False
        self._frames = 0
        self._on_rescale: list[Callable[[float], None]] = []
        self.calibration = None if marker is None else MarkerScale(load_marker(Path(marker), marker_width), intrinsics,
                                                                   anchor=anchor)

    @property
    def ready_for_plane(self) -> bool:
        # A plane locked in SLAM units would be thrown away at calibration: wait for metres.
        return self.scaled or self.calibration is None

    @property
    def plane_prior(self) -> MarkerPlane | None:
        return None if self.calibration is None else self.calibration.plane

    @property
    def anchored_frame(self) -> int | None:
        return None if self.calibration is None else self.calibration.anchored_frame

    def status(self) -> tuple[str, str] | None:
        if self.calibration is None:
            return ("no_marker", "no marker given: lengths stay in SLAM units; pass --marker and --marker-width")
        return self.calibration.status()

    def on_rescale(self, callback: Callable[[float], None]) -> None:
        self._on_rescale.append(callback)

    def table_locked(self) -> None:
        """Map points come from the whole frame already."""

    def track(self, frame) -> Tracked:
        tracked = self._track(frame)
        tracked.helper_cpu_s = self.system.extractor.worker_cpu_s
        return tracked

    def _track(self, frame) -> Tracked:
        if self.calibration is None:
            res, applied = self.system.track(frame.image, frame.t), False
        else:
            res, applied = self.calibration.track(self.system, self._frames, frame.image, frame.t)
        self._frames += 1
        if self.calibration is not None and self.calibration.scale is not None:
            self.scale = self.calibration.scale  # refinements change it after the first calibration
            self.scaled = True
        if applied:
            # The map changed units (calibration, or its refinement from later views): what depends
            # on its lengths goes with it. This frame was tracked before, in the old units.
            for callback in self._on_rescale:
                callback(self.calibration.last_factor)
            return Tracked.without_pose(TrackState.INIT)
        if res.state != "ok" or res.T_SC is None:
            return Tracked.without_pose(TrackState(res.state))
        pts = np.asarray(res.points_S, dtype=float).reshape(-1, 3)
        px = np.asarray(res.keypoints, dtype=float).reshape(-1, 2)
        return Tracked(TrackState.OK, np.asarray(res.T_SC, dtype=float), pts, px)

    def close(self) -> None:
        self.system.close()


def open_tracker(kind: str, source: Path, intrinsics: Intrinsics, marker: Path | None,
                 marker_width: float | None) -> Tracker:
    """The tracker `--tracker` names. A rendered room's own marker is the SLAM tracker's when none is
    given: its scene.json says which marker lies on its table and how wide it is."""
    if kind == "groundtruth":
        if not source.is_dir():
            raise UserError("--tracker groundtruth needs a TUM folder as --source (with groundtruth.txt)")
        return GroundTruthTracker(source, intrinsics, marker, marker_width)
    if marker is None and source.is_dir() and (source / "marker.png").is_file() and (source / "scene.json").is_file():
        marker = source / "marker.png"
        marker_width = marker_width or json.loads((source / "scene.json").read_text()).get("marker", {}).get("width_m")
    return SlamTracker(intrinsics, marker, marker_width)
