"""The SLAM system: one object the peer feeds frames to (ORB-SLAM2's System)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from coplanar.shared.geometry import camera_matrix, inv_se3

from .frame import OrbExtractor, make_frame
from .map import Map
from .mapping import LocalMapping
from .settings import Settings
from .tracking import Tracker


@dataclass
class TrackResult:
    state: str  # "init" | "ok" | "lost"
    T_SC: np.ndarray | None  # camera-to-SLAM-world (4,4)
    points_S: np.ndarray  # (K,3) map points seen in this frame
    keypoints: np.ndarray  # (K,2) their undistorted pixels
    ms: float
    descriptors: np.ndarray = field(default_factory=lambda: np.zeros((0, 32), np.uint8))  # (K,32) ORB
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (K,) map point ids
    scaled: bool = False
    cpu_ms: float = 0.0  # CPU time of the calling thread and the extractor's worker: the frame's cost without waiting


class System:
    """Monocular keyframe SLAM: `track(image, t)` per frame, `apply_scale(s)` once, `close()`."""

    def __init__(self, intrinsics, settings: Settings | None = None):
        self.settings = settings or Settings()
        self.intrinsics = intrinsics
        self.K = camera_matrix(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        dist = getattr(intrinsics, "dist", None)
        self.dist = None if dist is None else np.asarray(dist, np.float64)
        self.width, self.height = int(intrinsics.width), int(intrinsics.height)
        fps = float(getattr(intrinsics, "fps", 30.0) or 30.0)
        self.extractor = OrbExtractor(self.settings.extractor, self.width, self.height)
        ex = self.settings.extractor
        self.map = Map(ex.scale_factor, ex.n_levels)
        self.mapper = LocalMapping(self.map, self.K, self.extractor.scale_factors, self.settings,
                                   self.settings.threaded_mapping)
        self.tracker = Tracker(self.K, (self.width, self.height), fps, self.extractor, self.map, self.mapper,
                               self.settings)
        self.frame_count = 0
        self.scale: float | None = None  # SLAM → metres applied so far (1.0 for an anchored map)
        # The GIL switch interval matters to the threaded mapping (see peer.slam.SWITCH_INTERVAL_S)
        # but is a process-wide setting: entry points set it, library code does not.

    def track(self, image_bgr: np.ndarray, t: float, anchor=None) -> TrackResult:
        """Track one frame. While initialising, `anchor(frame)` may return (T_CM, on_marker,
        Q_M) — the marker's metric pose and, per keypoint of the frame, whether it lies on the
        marker and where (marker frame, metres) — to start the map from this frame in metres."""
        if self.mapper.error is not None:
            raise RuntimeError("local mapping thread failed") from self.mapper.error
        h, w = image_bgr.shape[:2]
        if (w, h) != (self.width, self.height):
            raise ValueError(f"image is {w}x{h} but the camera is {self.width}x{self.height}")
        t0 = time.perf_counter()
        c0 = time.thread_time()
        self.mapper.tracking_begin()
        try:
            F = make_frame(self.frame_count, t, image_bgr, self.extractor, self.K, self.dist)
            self.frame_count += 1
            hint = anchor(F) if anchor is not None and self.tracker.state == "init" else None
            self.tracker.process(F, hint)
        finally:
            self.mapper.tracking_end()
        if self.tracker.anchored and self.scale is None:
            self.scale = 1.0
        state = self.tracker.state
        if state == "ok" and F.T_CW is not None:
            idx = np.flatnonzero(F.mp >= 0)
            with self.map.lock:
                pts = self.map.pos[F.mp[idx]].copy()
            result = TrackResult("ok", inv_se3(F.T_CW), pts, F.kps[idx].copy(), 0.0, F.desc[idx].copy(),
                                 F.mp[idx].copy(), self.scale is not None)
        else:
            empty = np.zeros((0, 3))
            result = TrackResult(state, None, empty, np.zeros((0, 2)), 0.0, scaled=self.scale is not None)
        result.ms = (time.perf_counter() - t0) * 1000.0
        # The extractor's worker thread is this frame's CPU too.
        result.cpu_ms = (time.thread_time() - c0 + self.extractor.worker_cpu_s) * 1000.0
        return result

    def apply_scale(self, s: float) -> None:
        """Rescale the map and all later output by `s` (metric after marker calibration).

        Local mapping is drained first (ORB-SLAM3 brackets such changes with RequestStop and
        Release): a keyframe still queued would otherwise join the map later with its pose in
        the old units, and one in hand could write back points triangulated from old poses.
        Only this (the tracking) thread queues keyframes, so once drained nothing new comes
        until the scale is applied. Should the drain fail, queued keyframes are scaled too, and
        the map's epoch makes work in hand discard itself.
        """
        if not np.isfinite(s) or s <= 0:
            raise ValueError(f"scale must be a positive number, got {s}")
        self.mapper.wait_idle(timeout=60.0)
        with self.map.lock:
            for kf in self.mapper.pending_keyframes():
                T = kf.T_CW.copy()
                T[:3, 3] *= s
                kf.T_CW = T
            self.map.apply_scale(s)
            tr = self.tracker
            for frame in (tr.last, tr.init_ref):
                if frame is not None and frame.T_CW is not None:
                    frame.T_CW = frame.T_CW.copy()
                    frame.T_CW[:3, 3] *= s
            if tr.velocity is not None:
                tr.velocity = tr.velocity.copy()
                tr.velocity[:3, 3] *= s
            self.scale = float(s) * (self.scale if self.scale is not None else 1.0)

    def anchor_points(self, ids: np.ndarray) -> int:
        """Hold map points `ids` (following fusions) fixed in bundle adjustment from now on:
        their metric positions are known (on the marker). Returns how many."""
        with self.map.lock:
            cur = self.map.resolve(np.asarray(ids, np.int64))
            cur = np.unique(cur[cur >= 0])
            self.map.anchor[cur] = True
            return len(cur)

    def point_positions(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Current positions (n,3) of map points `ids`, following fusions, and which still exist (n,)."""
        with self.map.lock:
            cur = self.map.resolve(np.asarray(ids, np.int64))
            return self.map.pos[cur.clip(0)].copy(), cur >= 0

    @property
    def n_keyframes(self) -> int:
        return len(self.map.keyframes)

    @property
    def n_points(self) -> int:
        return int((~self.map.bad[: self.map.n]).sum())

    def close(self) -> None:
        self.mapper.close()
        self.extractor.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
