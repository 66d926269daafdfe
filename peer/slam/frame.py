"""A frame: ORB features on a scale pyramid spread over the image, undistorted.

ORB-SLAM2 distributes features with a quadtree per pyramid level; here OpenCV's ORB
detects generously and a grid keeps the strongest responses per cell and level, which
gives the same even spread at a fraction of the Python cost.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from operator import attrgetter

import cv2
import numpy as np

from .matcher import by_group_then_distance, first_of_runs

# Read off OpenCV's KeyPoint objects by C getters: half the time of a list comprehension each.
_ANGLE, _RESPONSE = attrgetter("angle"), attrgetter("response")


@dataclass
class ExtractorSettings:
    n_features: int = 1200
    scale_factor: float = 1.2
    n_levels: int = 8
    fast_threshold: int = 12
    cell_px: int = 40
    oversample: float = 1.7


class OrbExtractor:
    """ORB detection on a pyramid with grid bucketing of the responses.

    The pyramid's levels are extracted by one single-level cv2.ORB each, on two threads (OpenCV
    releases the GIL while it works; issue 17): the frame's extraction takes 0.6-0.75x the time of
    one multi-level call on this 2-core box when the other core is free. The output is that call's,
    to the bit: the same level images (each resized from the one before, INTER_LINEAR_EXACT), the
    same share of the features per level, the same float32 scale back to level 0
    (tests/test_slam_extractor.py holds it to one cv2.ORB of `n_levels` levels on textured, blank,
    low-contrast and odd-sized pictures).
    """

    def __init__(self, settings: ExtractorSettings, width: int, height: int):
        self.s = settings
        self.width, self.height = width, height
        n = int(settings.n_features * settings.oversample)
        # cv2.ORB takes the scale factor as a float: its level scales and sizes are float32's.
        f = np.float32(settings.scale_factor)
        self._level_scale = np.array([np.float64(f) ** level for level in range(settings.n_levels)], np.float32)
        self._level_size = [(int(np.rint(np.float32(width) / s)), int(np.rint(np.float32(height) / s)))
                            for s in self._level_scale]

        def per_level(fast_threshold: int) -> list:
            return [cv2.ORB_create(nfeatures=q, scaleFactor=settings.scale_factor, nlevels=1, edgeThreshold=19,
                                   fastThreshold=fast_threshold, scoreType=cv2.ORB_FAST_SCORE)
                    for q in level_quotas(n, settings.scale_factor, settings.n_levels)]

        self.orb = per_level(settings.fast_threshold)
        # Low-contrast picture: a lower FAST threshold, as ORB-SLAM2's minThFAST does per cell.
        self.orb_low = per_level(max(3, settings.fast_threshold // 2))
        # Level 0 and the even levels on the calling thread, the pyramid and the odd levels on the
        # worker (`_levels` interleaves them back by that parity): level 0 needs no pyramid, and
        # takes about as long as building it (1.4 and 0.8 ms), so both threads start at once and
        # end within ~0.2 ms of each other (per-level times of a walk-up's frames: 1.4, 1.1, 1.1,
        # 0.65, 0.6, 0.4, 0.35, 0.3 ms).
        self._here = list(range(0, settings.n_levels, 2))
        self._there = list(range(1, settings.n_levels, 2))
        self._worker: ThreadPoolExecutor | None = None
        self._closed = False
        self.worker_cpu_s = 0.0  # the worker thread's CPU in the last extract()
        self.scale_factors = settings.scale_factor ** np.arange(settings.n_levels)
        self.level_sigma2 = self.scale_factors**2
        self.inv_level_sigma2 = 1.0 / self.level_sigma2
        self.cols = int(np.ceil(width / settings.cell_px))
        self.rows = int(np.ceil(height / settings.cell_px))

    def close(self) -> None:
        self._closed = True
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def _pyramid_and_odd_levels(self, orbs: list, images: list, built: threading.Event) -> tuple[list, float]:
        c = time.thread_time()
        try:
            for size in self._level_size[1:]:
                images.append(cv2.resize(images[-1], size, interpolation=cv2.INTER_LINEAR_EXACT))
        finally:
            built.set()
        out = [orbs[level].detectAndCompute(images[level], None) for level in self._there]
        return out, time.thread_time() - c

    def _levels(self, orbs: list, gray: np.ndarray) -> list[tuple]:
        """(keypoints, descriptors) of every level, level 0 first."""
        if self._closed:
            raise RuntimeError("the ORB extractor was closed")
        if self._worker is None:
            self._worker = ThreadPoolExecutor(1, thread_name_prefix="orb-levels")
        images, built = [gray], threading.Event()
        there = self._worker.submit(self._pyramid_and_odd_levels, orbs, images, built)
        try:
            here = [orbs[0].detectAndCompute(gray, None)]
            built.wait()
            if len(images) < len(orbs):
                there.result()  # the pyramid was not built: the worker's own error
            here += [orbs[level].detectAndCompute(images[level], None) for level in self._here[1:]]
        except BaseException:
            # Never leave the worker's task running behind an error: the next frame would queue after it.
            wait([there])
            raise
        there_out, cpu = there.result()
        self.worker_cpu_s += cpu
        levels: list = [None] * len(orbs)
        levels[0::2], levels[1::2] = here, there_out
        return levels

    def extract(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return (pixels (N,2) float32, octave (N,), angle deg (N,), response (N,), descriptors (N,32))."""
        self.worker_cpu_s = 0.0
        levels = self._levels(self.orb, gray)
        if sum(len(k) for k, _ in levels) < self.s.n_features // 2:
            levels = self._levels(self.orb_low, gray)
        counts = np.array([len(k) for k, _ in levels])
        n = int(counts.sum())
        if n == 0:
            empty = np.zeros((0,), np.float32)
            return np.zeros((0, 2), np.float32), empty.astype(np.int32), empty, empty, np.zeros((0, 32), np.uint8)
        kps = [kp for k, _ in levels for kp in k]
        desc = np.concatenate([d for k, d in levels if len(k)])
        # Back to level 0's pixels as cv2.ORB does: a float32 product with the level's scale.
        scale = np.repeat(self._level_scale, counts)
        pts = cv2.KeyPoint.convert(kps).astype(np.float32) * scale[:, None]
        octave = np.repeat(np.arange(len(levels), dtype=np.int32), counts)
        angle = np.fromiter(map(_ANGLE, kps), np.float32, n)
        resp = np.fromiter(map(_RESPONSE, kps), np.float32, n)
        keep = self._bucket(pts, octave, resp)
        return pts[keep], octave[keep], angle[keep], resp[keep], desc[keep]

    def _bucket(self, pts: np.ndarray, octave: np.ndarray, resp: np.ndarray) -> np.ndarray:
        n_target = self.s.n_features
        if len(pts) <= n_target:
            return np.arange(len(pts))
        cx = np.minimum((pts[:, 0] / self.s.cell_px).astype(np.int64), self.cols - 1)
        cy = np.minimum((pts[:, 1] / self.s.cell_px).astype(np.int64), self.rows - 1)
        cell = cy * self.cols + cx
        # Round-robin over cells: rank each keypoint within its cell by response, then keep
        # the best ranks first, so sparse cells keep their few features and dense cells give way.
        # The responses are FAST scores (ORB_FAST_SCORE above), whole numbers 0-255, so
        # 255 - resp sorts as -resp does, within the combined-key sort's range.
        weaker = 255 - resp
        order = by_group_then_distance(cell, weaker)
        cs = cell[order]
        starts = np.flatnonzero(first_of_runs(cs))
        rank = np.arange(len(cs)) - np.repeat(starts, np.diff(np.r_[starts, len(cs)]))
        sel = order[by_group_then_distance(rank, weaker[order])][:n_target]
        return np.sort(sel)


class Frame:
    """Features of one image plus its pose (T_CW, world-to-camera) once tracked."""

    __slots__ = (
        "id", "t", "kps_raw", "kps", "octave", "angle", "desc", "mp", "outlier", "T_CW", "ref_kf", "n",
    )

    def __init__(self, frame_id: int, t: float, kps_raw, kps, octave, angle, desc):
        self.id = frame_id
        self.t = t
        self.kps_raw = kps_raw
        self.kps = kps
        self.octave = octave
        self.angle = angle
        self.desc = desc
        self.n = len(kps)
        self.mp = np.full(self.n, -1, np.int64)  # map point id per keypoint, -1 for none
        self.outlier = np.zeros(self.n, bool)
        self.T_CW: np.ndarray | None = None
        self.ref_kf = None


def level_quotas(n_features: int, scale_factor: float, n_levels: int) -> list[int]:
    """cv2.ORB's share of `n_features` per pyramid level (a geometric series by 1/scale_factor, the
    rounding's remainder to the top level), in its float32 arithmetic."""
    factor = np.float32(1.0 / np.float64(np.float32(scale_factor)))
    per_scale = np.float32(n_features * (1 - factor) / (1 - np.float32(np.float64(factor) ** n_levels)))
    quotas = []
    for _ in range(n_levels - 1):
        quotas.append(int(np.rint(per_scale)))
        per_scale = np.float32(per_scale * factor)
    return quotas + [max(n_features - sum(quotas), 0)]


def undistort_pixels(pts: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    if len(pts) == 0 or dist is None or not np.any(np.asarray(dist) != 0):
        return pts.astype(np.float64)
    und = cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), K, np.asarray(dist, np.float64), P=K)
    return und.reshape(-1, 2)


def make_frame(frame_id: int, t: float, image_bgr: np.ndarray, extractor: OrbExtractor, K, dist) -> Frame:
    gray = image_bgr if image_bgr.ndim == 2 else cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    pts, octave, angle, _resp, desc = extractor.extract(gray)
    return Frame(frame_id, t, pts, undistort_pixels(pts, K, dist), octave, angle, desc)
