"""A frame: ORB features on a scale pyramid spread over the image, undistorted.

ORB-SLAM2 distributes features with a quadtree per pyramid level; here OpenCV's ORB
detects generously and a grid keeps the strongest responses per cell and level, which
gives the same even spread at a fraction of the Python cost.
"""

from __future__ import annotations

from dataclasses import dataclass
from operator import attrgetter

import cv2
import numpy as np

from .matcher import by_group_then_distance, first_of_runs

# Read off OpenCV's KeyPoint objects by C getters: half the time of a list comprehension each.
_OCTAVE, _ANGLE, _RESPONSE = attrgetter("octave"), attrgetter("angle"), attrgetter("response")


@dataclass
class ExtractorSettings:
    n_features: int = 1200
    scale_factor: float = 1.2
    n_levels: int = 8
    fast_threshold: int = 12
    cell_px: int = 40
    oversample: float = 1.7


class OrbExtractor:
    """ORB detection on a pyramid with grid bucketing of the responses."""

    def __init__(self, settings: ExtractorSettings, width: int, height: int):
        self.s = settings
        self.width, self.height = width, height
        self.orb = cv2.ORB_create(
            nfeatures=int(settings.n_features * settings.oversample),
            scaleFactor=settings.scale_factor,
            nlevels=settings.n_levels,
            edgeThreshold=19,
            fastThreshold=settings.fast_threshold,
            scoreType=cv2.ORB_FAST_SCORE,
        )
        self.orb_low = cv2.ORB_create(
            nfeatures=int(settings.n_features * settings.oversample),
            scaleFactor=settings.scale_factor,
            nlevels=settings.n_levels,
            edgeThreshold=19,
            fastThreshold=max(3, settings.fast_threshold // 2),
            scoreType=cv2.ORB_FAST_SCORE,
        )
        self.scale_factors = settings.scale_factor ** np.arange(settings.n_levels)
        self.level_sigma2 = self.scale_factors**2
        self.inv_level_sigma2 = 1.0 / self.level_sigma2
        self.cols = int(np.ceil(width / settings.cell_px))
        self.rows = int(np.ceil(height / settings.cell_px))

    def extract(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return (pixels (N,2) float32, octave (N,), angle deg (N,), response (N,), descriptors (N,32))."""
        kps, desc = self.orb.detectAndCompute(gray, None)
        if len(kps) < self.s.n_features // 2:
            # Low-contrast picture: a lower FAST threshold, as ORB-SLAM2's minThFAST does per cell.
            kps, desc = self.orb_low.detectAndCompute(gray, None)
        if desc is None or len(kps) == 0:
            empty = np.zeros((0,), np.float32)
            return np.zeros((0, 2), np.float32), empty.astype(np.int32), empty, empty, np.zeros((0, 32), np.uint8)
        pts = cv2.KeyPoint.convert(kps).astype(np.float32)
        n = len(kps)
        octave = np.fromiter(map(_OCTAVE, kps), np.int32, n)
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


def undistort_pixels(pts: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    if len(pts) == 0 or dist is None or not np.any(np.asarray(dist) != 0):
        return pts.astype(np.float64)
    und = cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), K, np.asarray(dist, np.float64), P=K)
    return und.reshape(-1, 2)


def make_frame(frame_id: int, t: float, image_bgr: np.ndarray, extractor: OrbExtractor, K, dist) -> Frame:
    gray = image_bgr if image_bgr.ndim == 2 else cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    pts, octave, angle, _resp, desc = extractor.extract(gray)
    return Frame(frame_id, t, pts, undistort_pixels(pts, K, dist), octave, angle, desc)
