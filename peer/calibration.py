"""Marker scale calibration (paper, section "Localization Module").

The marker is any image with distinct ORB features whose physical width is known. Two
estimates of the SLAM-to-metre scale are computed from one frame:

* paper — the two most similar marker↔frame ORB correspondences that have map points:
  D_physic = W_physic / W_pixel · ‖p1 − p2‖,  scale = D_physic / ‖P1 − P2‖.
* robust — a homography (RANSAC) from the marker image to the frame; every tracked map
  point whose keypoint falls inside the marker is taken back to marker coordinates
  (metres on the marker plane), and a similarity between those metric coordinates and
  the map points, refitted without the points that disagree, gives the scale. Tens of
  points and two rounds of outlier rejection make it insensitive to the odd wrong match
  that can ruin the two-point formula.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from peer.slam.frame import undistort_pixels
from peer.slam.matcher import TH_LOW, knn_ratio


@dataclass
class ScaleEstimate:
    paper: float | None  # two best correspondences (the paper's formula)
    robust: float | None  # homography inliers → marker-plane points, similarity fit
    n_pairs: int  # marker-plane ↔ map point correspondences the robust estimate used
    n_matches: int = 0  # marker↔frame ORB matches
    n_inliers: int = 0  # homography inliers among them

    @property
    def value(self) -> float | None:
        """The estimate to use: the robust one when it exists."""
        return self.robust if self.robust is not None else self.paper


class MarkerCalibrator:
    """Scale from a marker of known width seen in a tracked frame."""

    def __init__(self, marker_bgr: np.ndarray, marker_width_m: float, n_features: int = 2000,
                 min_inliers: int = 25, min_points: int = 8):
        if marker_bgr is None or getattr(marker_bgr, "size", 0) == 0:
            raise ValueError("the marker image is empty")
        if not np.isfinite(marker_width_m) or marker_width_m <= 0:
            raise ValueError(f"the marker width must be a positive number of metres, got {marker_width_m}")
        gray = marker_bgr if marker_bgr.ndim == 2 else cv2.cvtColor(marker_bgr, cv2.COLOR_BGR2GRAY)
        self.width_px = gray.shape[1]
        self.height_px = gray.shape[0]
        self.width_m = float(marker_width_m)
        self.m_per_px = self.width_m / self.width_px
        # Detect on a copy no wider than 800 px: the marker usually appears small in the frame.
        self._shrink = min(1.0, 800.0 / self.width_px)
        work = cv2.resize(gray, None, fx=self._shrink, fy=self._shrink, interpolation=cv2.INTER_AREA) \
            if self._shrink < 1.0 else gray
        self.orb = cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=8, fastThreshold=12)
        kps, desc = self.orb.detectAndCompute(work, None)
        if desc is None or len(kps) < 20:
            raise ValueError("the marker image has too few ORB features to be recognised; use a textured image")
        self.kps = cv2.KeyPoint.convert(kps).astype(np.float64) / self._shrink  # marker pixels
        self.desc = desc
        self.frame_orb = cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=8, fastThreshold=12)
        self.min_inliers = min_inliers
        self.min_points = min_points

    def paper_estimate(self, track_result) -> float | None:
        """The paper's formula on the two best marker↔map-point correspondences."""
        desc = getattr(track_result, "descriptors", None)
        if desc is None or len(desc) < 2:
            return None
        bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        matches = sorted(bf.match(self.desc, desc), key=lambda m: m.distance)
        best: list = []
        for m in matches:
            if m.distance > TH_LOW:
                break
            p = self.kps[m.queryIdx]
            P = track_result.points_S[m.trainIdx]
            # The pair must span some distance, or the ratio is all noise.
            if best and (np.linalg.norm(p - best[0][0]) < 0.05 * self.width_px or np.linalg.norm(P - best[0][1]) == 0):
                continue
            best.append((p, P))
            if len(best) == 2:
                break
        if len(best) < 2:
            return None
        d_physic = self.m_per_px * float(np.linalg.norm(best[0][0] - best[1][0]))
        d_slam = float(np.linalg.norm(best[0][1] - best[1][1]))
        return d_physic / d_slam if d_slam > 0 else None

    def estimate(self, image_bgr: np.ndarray, track_result, intrinsics) -> ScaleEstimate:
        paper = self.paper_estimate(track_result) if track_result.state == "ok" else None
        empty = ScaleEstimate(paper, None, 0)
        if track_result.state != "ok" or len(track_result.points_S) < self.min_points:
            return empty
        gray = image_bgr if image_bgr.ndim == 2 else cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
        kps, desc = self.frame_orb.detectAndCompute(gray, None)
        if desc is None or len(kps) < self.min_inliers:
            return empty
        K = np.array([[intrinsics.fx, 0, intrinsics.cx], [0, intrinsics.fy, intrinsics.cy], [0, 0, 1]], float)
        dist = getattr(intrinsics, "dist", None)
        pts = undistort_pixels(cv2.KeyPoint.convert(kps), K, dist)
        a, b = knn_ratio(self.desc, desc, ratio=0.8, th=80)
        empty.n_matches = len(a)
        if len(a) < self.min_inliers:
            return empty
        H, mask = cv2.findHomography(self.kps[a], pts[b], cv2.RANSAC, 3.0, maxIters=2000, confidence=0.999)
        if H is None or mask is None:
            return empty
        n_inl = int(mask.sum())
        empty.n_inliers = n_inl
        if n_inl < self.min_inliers:
            return empty
        # Tracked keypoints inside the marker, taken back to marker pixels through H⁻¹.
        uv = np.asarray(track_result.keypoints, np.float64)
        back = cv2.perspectiveTransform(uv.reshape(-1, 1, 2), np.linalg.inv(H)).reshape(-1, 2)
        margin = 0.02
        inside = (
            (back[:, 0] > margin * self.width_px) & (back[:, 0] < (1 - margin) * self.width_px)
            & (back[:, 1] > margin * self.height_px) & (back[:, 1] < (1 - margin) * self.height_px)
        )
        q = back[inside] * self.m_per_px
        P = np.asarray(track_result.points_S, np.float64)[inside]
        n = len(q)
        empty.n_pairs = n
        if n < self.min_points:
            return empty
        scale, used = fit_marker_scale(q, P)
        empty.n_pairs = int(used.sum())
        if scale is None or empty.n_pairs < self.min_points:
            return empty
        empty.robust = scale
        return empty


def fit_marker_scale(q: np.ndarray, P: np.ndarray, rounds: int = 4) -> tuple[float | None, np.ndarray]:
    """Metres per SLAM unit from marker-plane points q (N,2, metres) and their map points P (N,3).

    A similarity P ≈ s·R·[q, 0] + t is fitted (Umeyama) and refitted on the points whose
    residual is within three robust standard deviations, so points off the marker plane
    or wrongly matched drop out; the scale is 1/s. Returns (scale or None, points used).
    """
    Q = np.c_[q, np.zeros(len(q))]
    used = np.ones(len(q), bool)
    s = None
    for _ in range(rounds):
        if used.sum() < 4:
            return None, used
        s, R, t = _umeyama(Q[used], P[used])
        if s is None:
            return None, used
        r = np.linalg.norm(P - (s * Q @ R.T + t), axis=1)
        sigma = 1.4826 * np.median(r[used])
        new = r <= max(3.0 * sigma, 1e-12)
        if np.array_equal(new, used):
            break
        used = new
    return (1.0 / s if s else None), used


def _umeyama(x: np.ndarray, y: np.ndarray):
    """s, R, t minimising Σ‖y − (s R x + t)‖²; (None, None, None) when x is degenerate."""
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    var_x = float(np.sum(xc**2)) / len(x)
    if var_x <= 0:
        return None, None, None
    U, d, Vt = np.linalg.svd(yc.T @ xc / len(x))
    if np.count_nonzero(d > 1e-12 * max(d[0], 1e-300)) < 2:
        return None, None, None
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / var_x)
    return s, R, my - s * R @ mx
