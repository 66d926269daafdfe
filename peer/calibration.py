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

* depth — along each ray: the marker's metric pose (from the homography) puts its plane at a
  metric depth on every pixel, and the map points seen near the marker (on it, and on the
  table within half a marker's size around it) have a depth in SLAM units in the same
  camera; the median ratio is the scale. Its lever is the camera's distance to the marker,
  not the marker's width: on random rooms 1000, 1004 and 1021 its views scattered 0.02-0.14 %
  (median absolute deviation) where the similarity's scattered 0.1-2 %, and it needs no
  texture on the marker itself (a printed page gives ten points on it, forty around it).
  It is what the scale is taken from once the map has settled (`MarkerScale`).

A view of the marker is kept as marker-plane coordinates paired with map point ids
(`observe`), not as positions: the map may be too young to calibrate when the marker is in
view, and by the time local bundle adjustment has settled it the camera may have moved on.
`MarkerView.estimate` then measures the scale against the map points' current positions.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from coplanar.peer.marker import (
    DETECT_EVERY_CALIBRATED,
    DETECT_EVERY_UNCALIBRATED,
    MarkerFinder,
    MarkerPlane,
)
from coplanar.peer.slam.frame import undistort_pixels
from coplanar.peer.slam.matcher import TH_LOW, knn_ratio
from coplanar.shared.errors import UserError
from coplanar.shared.geometry import camera_matrix
from coplanar.shared.metrics import MetricsError, umeyama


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
        self.image = gray  # the printed image, for a MarkerFinder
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

    def _paper_pair(self, track_result) -> tuple[np.ndarray, np.ndarray] | None:
        """Indices (marker keypoint, tracked point) of the two best correspondences, or None."""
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
            if best and (np.linalg.norm(p - self.kps[best[0][0]]) < 0.05 * self.width_px
                         or np.linalg.norm(P - track_result.points_S[best[0][1]]) == 0):
                continue
            best.append((m.queryIdx, m.trainIdx))
            if len(best) == 2:
                break
        if len(best) < 2:
            return None
        return np.array([b[0] for b in best]), np.array([b[1] for b in best])

    def paper_formula(self, marker_px: np.ndarray, P: np.ndarray) -> float | None:
        """D_physic = W_physic / W_pixel · ‖p1 − p2‖, scale = D_physic / ‖P1 − P2‖."""
        d_physic = self.m_per_px * float(np.linalg.norm(marker_px[0] - marker_px[1]))
        d_slam = float(np.linalg.norm(P[0] - P[1]))
        return d_physic / d_slam if d_slam > 0 else None

    def paper_estimate(self, track_result) -> float | None:
        """The paper's formula on the two best marker↔map-point correspondences."""
        pair = self._paper_pair(track_result)
        if pair is None:
            return None
        return self.paper_formula(self.kps[pair[0]], track_result.points_S[pair[1]])

    def observe(self, image_bgr: np.ndarray, track_result, intrinsics) -> MarkerView:
        """The marker in one tracked frame: marker-plane points (metres) and the map points on them."""
        view = self._start_view(track_result)
        if track_result.state != "ok" or len(track_result.points_S) < self.min_points:
            return view
        gray = image_bgr if image_bgr.ndim == 2 else cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
        kps, desc = self.frame_orb.detectAndCompute(gray, None)
        if desc is None or len(kps) < self.min_inliers:
            return view
        K = camera_matrix(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        dist = getattr(intrinsics, "dist", None)
        pts = undistort_pixels(cv2.KeyPoint.convert(kps), K, dist)
        a, b = knn_ratio(self.desc, desc, ratio=0.8, th=80)
        view.n_matches = len(a)
        if len(a) < self.min_inliers:
            return view
        H, mask = cv2.findHomography(self.kps[a], pts[b], cv2.RANSAC, 3.0, maxIters=2000, confidence=0.999)
        if H is None or mask is None:
            return view
        view.n_inliers = int(mask.sum())
        if view.n_inliers < self.min_inliers:
            return view
        return self._points_under(H, track_result, view)

    def view_from_homography(self, H: np.ndarray, track_result, n_inliers: int = 0) -> MarkerView:
        """A view from a homography found elsewhere (a MarkerFinder's sighting): marker pixels →
        undistorted frame pixels."""
        view = self._start_view(track_result, n_inliers)
        if track_result.state != "ok" or len(track_result.points_S) < self.min_points:
            return view
        return self._points_under(H, track_result, view)

    def _start_view(self, track_result, n_inliers: int = 0) -> MarkerView:
        """An empty view of this frame, with the paper's two best correspondences when it has them."""
        view = MarkerView(self, np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 3)), n_inliers=n_inliers)
        if track_result.state != "ok":
            return view
        pair = self._paper_pair(track_result)
        if pair is not None:
            ids = np.asarray(getattr(track_result, "point_ids", np.zeros(0, np.int64)), np.int64)
            view.paper_px = self.kps[pair[0]]
            view.paper_P = np.asarray(track_result.points_S, np.float64)[pair[1]]
            view.paper_ids = ids[pair[1]] if len(ids) == len(track_result.points_S) else None
        return view

    def _points_under(self, H: np.ndarray, track_result, view: MarkerView) -> MarkerView:
        """The view's marker-plane points: tracked keypoints inside the marker, taken back to
        marker pixels through H⁻¹."""
        ids = np.asarray(getattr(track_result, "point_ids", np.zeros(0, np.int64)), np.int64)
        has_ids = len(ids) == len(track_result.points_S)
        uv = np.asarray(track_result.keypoints, np.float64)
        back = cv2.perspectiveTransform(uv.reshape(-1, 1, 2), np.linalg.inv(H)).reshape(-1, 2)
        margin = 0.02
        inside = (
            (back[:, 0] > margin * self.width_px) & (back[:, 0] < (1 - margin) * self.width_px)
            & (back[:, 1] > margin * self.height_px) & (back[:, 1] < (1 - margin) * self.height_px)
        )
        view.q = back[inside] * self.m_per_px
        view.P = np.asarray(track_result.points_S, np.float64)[inside]
        view.point_ids = ids[inside] if has_ids else np.full(int(inside.sum()), -1, np.int64)
        return view

    def estimate(self, image_bgr: np.ndarray, track_result, intrinsics) -> ScaleEstimate:
        """Both estimates from one tracked frame, against the map points as that frame saw them."""
        return self.observe(image_bgr, track_result, intrinsics).estimate()


@dataclass
class MarkerView:
    """What one frame saw of the marker; `estimate(positions)` turns it into a scale."""
    calibrator: MarkerCalibrator
    q: np.ndarray  # (N,2) marker-plane coordinates, metres, of tracked keypoints inside the marker
    point_ids: np.ndarray  # (N,) their map point ids (-1 where unknown)
    P: np.ndarray  # (N,3) those map points' positions when the frame was tracked
    n_matches: int = 0  # marker↔frame ORB matches
    n_inliers: int = 0  # homography inliers among them
    paper_px: np.ndarray | None = None  # (2,2) marker pixels of the paper's two best correspondences
    paper_P: np.ndarray | None = None  # (2,3) their map points as seen then
    paper_ids: np.ndarray | None = None  # (2,) their map point ids
    size_px: float = 0.0  # the marker's size in the frame (square root of its area)

    @property
    def n_points(self) -> int:
        return len(self.q)

    def paper(self, positions=None) -> float | None:
        """The paper's two-point estimate of this view (positions as in `estimate`), or None."""
        paper_P = self.paper_P
        if positions is not None and self.paper_ids is not None:
            pp, pv = positions(self.paper_ids)
            paper_P = pp if pv.all() else None
        return self.calibrator.paper_formula(self.paper_px, paper_P) if paper_P is not None else None

    def estimate(self, positions=None) -> ScaleEstimate:
        """The scale of this view; `positions(ids) -> (P (n,3), valid (n,))` gives the map's current
        point positions (None: the positions the frame saw)."""
        cal = self.calibrator
        q, P = self.q, self.P
        if positions is not None:
            P, valid = positions(self.point_ids)
            q, P = q[valid], P[valid]
        est = ScaleEstimate(self.paper(positions), None, len(q), self.n_matches, self.n_inliers)
        if len(q) < cal.min_points:
            return est
        scale, used = fit_marker_scale(q, P)
        est.n_pairs = int(used.sum())
        if scale is not None and est.n_pairs >= cal.min_points:
            est.robust = scale
        return est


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
        try:
            R, t, s = umeyama(Q[used], P[used], with_scale=True, rank_rtol=1e-12)
        except MetricsError:
            return None, used
        r = np.linalg.norm(P - (s * Q @ R.T + t), axis=1)
        sigma = 1.4826 * np.median(r[used])
        new = r <= max(3.0 * sigma, 1e-12)
        if np.array_equal(new, used):
            break
        used = new
    return (1.0 / s if s else None), used


# The table around the marker, in marker sizes on each side, whose map points the depth estimate
# also uses: on the marker's plane, where the homography's plane is still accurate.
DEPTH_MARGIN = 0.5
DEPTH_MIN_POINTS = 12
DEPTH_AGREE = 0.05  # a point's ratio within this of the median counts (boxes on the table do not)


@dataclass
class DepthView:
    """One frame's depth-along-rays scale (`depth_ray_scale`)."""
    frame: int
    scale: float
    n_points: int
    size_px: float
    on_marker_ids: np.ndarray  # map point ids of the agreeing points on the marker itself


def depth_ray_scale(H: np.ndarray, T_CM: np.ndarray, track_result, K: np.ndarray, width_px: int,
                    height_px: int) -> tuple[float, np.ndarray, np.ndarray] | None:
    """Metres per SLAM unit from one tracked frame in which the marker was seen (homography H,
    marker pixels → undistorted frame pixels, and its metric pose T_CM).

    Each tracked keypoint near the marker (H⁻¹ puts it within `DEPTH_MARGIN` marker sizes of
    it) looks along a ray that meets the marker's plane at a metric depth; its map point has a
    depth in SLAM units in the same camera (T_SC). The ratio of the two is the scale; the
    median over the points, then again over those within `DEPTH_AGREE` of it (points off the
    plane drop out). Returns (scale, which keypoints agreed, which of them are on the marker),
    or None with fewer than `DEPTH_MIN_POINTS` agreeing.
    """
    uv = np.asarray(track_result.keypoints, np.float64).reshape(-1, 2)
    P_S = np.asarray(track_result.points_S, np.float64).reshape(-1, 3)
    if len(uv) < DEPTH_MIN_POINTS or track_result.T_SC is None:
        return None
    back = cv2.perspectiveTransform(uv.reshape(-1, 1, 2), np.linalg.inv(H)).reshape(-1, 2)
    u, v = back[:, 0] / width_px, back[:, 1] / height_px
    near = (u > -DEPTH_MARGIN) & (u < 1 + DEPTH_MARGIN) & (v > -DEPTH_MARGIN) & (v < 1 + DEPTH_MARGIN)
    on = (u > 0.02) & (u < 0.98) & (v > 0.02) & (v < 0.98)
    T_CS = np.linalg.inv(np.asarray(track_result.T_SC, np.float64))
    z_slam = P_S @ T_CS[2, :3] + T_CS[2, 3]
    rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T  # z = 1: a ray's parameter is its depth
    n, t = T_CM[:3, 2], T_CM[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        z_metric = float(n @ t) / (rays @ n)
        ratio = z_metric / z_slam
    near &= (z_slam > 0) & np.isfinite(ratio) & (ratio > 0)
    if near.sum() < DEPTH_MIN_POINTS:
        return None
    agree = near & (np.abs(ratio / np.median(ratio[near]) - 1.0) < DEPTH_AGREE)
    if agree.sum() < DEPTH_MIN_POINTS:
        return None
    return float(np.median(ratio[agree])), agree, agree & on


def _fit_similarity_scale(x: np.ndarray, y: np.ndarray, rounds: int = 4) -> tuple[float | None, int]:
    """s of y ≈ s·R·x + t (Umeyama), refitted without the points whose residual is over three
    robust standard deviations; (s or None, points used)."""
    used = np.ones(len(x), bool)
    s = None
    for _ in range(rounds):
        if used.sum() < 4:
            return None, int(used.sum())
        try:
            R, t, s = umeyama(x[used], y[used], with_scale=True, rank_rtol=1e-12)
        except MetricsError:
            return None, int(used.sum())
        r = np.linalg.norm(y - (s * x @ R.T + t), axis=1)
        new = r <= max(3.0 * 1.4826 * np.median(r[used]), 1e-12)
        if np.array_equal(new, used):
            break
        used = new
    return s, int(used.sum())


# Calibrate from several views and take the median, so one frame's noise does not decide
# the scale for the whole session. The first views, as the marker comes into view, are far
# and oblique: on room-a walk-in the median of the first 5 was 0.6-1.0 % low, of the first
# 10 within 0.1 %.
CALIBRATION_FRAMES = 10
CALIBRATION_MIN_POINTS = 15
CALIBRATION_EVERY = 3
# A young map (just initialised, not yet refined by local BA) has a scale that still moves:
# the marker views are kept (map point ids, not positions) and measured against the map
# once it has this many keyframes.
CALIBRATION_MIN_KEYFRAMES = 5
# Frames without a new marker view after which the marker is taken to have left the view,
# and the views at hand are used.
CALIBRATION_MARKER_GONE = 30
# Views that come slowly (the marker only now and then big and frontal enough): after this
# many frames since the first, this many views are enough for the median.
CALIBRATION_PATIENCE = 60
CALIBRATION_ENOUGH_VIEWS = 5
# The marker-anchored start needs a view in which the marker's metric pose is sure: big
# enough that a pixel of error is a small fraction of it, not grazing, one pose solution.
ANCHOR_MIN_PX = 90.0
ANCHOR_MAX_DEG = 60.0
# A marker with too few map points on it is calibrated from the camera's path instead: its
# metric pose against tracking, over frames where it is this big, once the camera has moved
# this much (RMS about the mean position) while it was in view.
POSE_PAIR_MIN_PX = 80.0
POSE_PAIRS_MIN = 20
POSE_PAIRS_KEPT = 150
POSE_PAIRS_SPREAD_M = 0.05
# Once calibrated, later views keep measuring the map against the marker: when this many
# agree that the map is off by more than REFINE_MIN_CHANGE (and by more than three standard
# errors of their median), the map is rescaled again and the views start over. On random
# room 1019 the similarity's views after calibration scattered ±1 % around the truth, and
# twenty located the scale within about 0.3-0.5 %; the depth views (`depth_ray_scale`, every
# CALIBRATION_EVERY frames: each costs an ECC run for the marker's size, `edge_free`) scatter
# a tenth of that, so ten (1 s at 30 fps: the better views may not last) suffice. A calibration
# 2.4 % off (seen on 1019 once in two runs of the threaded system) is corrected, one within the
# noise is left alone. Only views clearly
# better than the calibration's count (the marker REFINE_BETTER × larger in the frame): on
# random room 1001, backing off from the marker after calibrating close to it, the views'
# estimates slid 8 % as the marker shrank from 125 to 80 px, so a worse view would only
# undo a good calibration. An anchored map is not refined: its anchors sit exactly on the
# marker, so its views measure it against itself.
REFINE_VIEWS = 10
REFINE_MIN_CHANGE = 0.005
# The depth views a calibration takes (every CALIBRATION_EVERY frames, once the map has
# settled): as many as the similarity's; five suffice once the marker has left the view.
DEPTH_VIEWS = CALIBRATION_FRAMES
REFINE_MAX = 3
REFINE_BETTER = 1.1




class MarkerScale:
    """The marker's part in one tracking run, frame by frame (`coplanar track` and `peer`).

    `track(system, i, image, t)` per frame: find the marker (tracked from the last frame,
    else detected now and then); while the map is not initialised, start it from a good
    sighting, in metres (the marker-anchored start); a map started without it is calibrated
    once it has `min_keyframes` keyframes from `DEPTH_VIEWS` depth-along-rays views
    (`depth_ray_scale`, their median), else from marker views (kept as map point ids from
    initialisation on, measured against the map once it has settled and either `n_views` views
    are in or the marker has left the view; the median robust estimate is applied), else
    from the camera's path, and refined when
    clearly better views later agree it is off (`_refine`); and once metric, the plane the
    marker lies on is kept as the table's (`plane`). Every rescale of the map is in
    `rescales`; `track` says when one happened, and `last_factor` by how much.
    """

    def __init__(self, calibrator: MarkerCalibrator, intrinsics, n_views: int = CALIBRATION_FRAMES,
                 min_keyframes: int = CALIBRATION_MIN_KEYFRAMES, anchor: bool = True) -> None:

        self.calibrator = calibrator
        self.intrinsics = intrinsics
        self.n_views = n_views
        self.min_keyframes = min_keyframes
        self.anchor = anchor
        self.finder = MarkerFinder(calibrator.image, calibrator.width_m, intrinsics.K,
                                   getattr(intrinsics, "dist", None), (int(intrinsics.width), int(intrinsics.height)))
        self.views: list[tuple[int, MarkerView]] = []
        self.depth_views: list[DepthView] = []  # once the map has settled (see depth_ray_scale)
        self._last_usable: int | None = None  # the last frame whose sighting a calibration could use
        self._depth_possible = True  # the last depth view tried gave an estimate (or none was tried yet)
        self.scale: float | None = None
        self.scale_paper: float | None = None
        self.anchored_frame: int | None = None
        self.estimates: list[dict] = []  # every estimate measured, with the frame of its view
        self.sighting = None  # this frame's MarkerSighting, or None
        self._last_T_SC: np.ndarray | None = None  # the last tracked pose (predicts the marker, see _find)
        self.pose_pairs: list[tuple[int, np.ndarray, np.ndarray]] = []  # (frame, T_SC, T_CM) while in view
        self.plane: MarkerPlane | None = None
        self.first_seen: int | None = None
        self.refine_views: list[tuple[float, float]] = []  # (estimate, marker px) of later views
        self.calibrated_px: float | None = None  # how big the marker was in the views the scale came from
        self.rescales: list[tuple[int, float]] = []  # (frame, factor) of every rescale applied to the map

    @property
    def done(self) -> bool:
        return self.scale is not None

    def track(self, system, i: int, image: np.ndarray, t: float):
        """Track frame `i` with `system`; returns (TrackResult, whether the scale was applied
        to an existing map on this frame — the caller's units changed)."""
        sighting = self._find(system, i, image)
        anchor = None
        if self.anchor and sighting is not None and self._anchorable(sighting):
            def anchor(frame):
                on, Q = self.finder.points_on_marker(sighting, frame.kps)
                return sighting.T_CM, on, Q
        r = system.track(image, t, anchor=anchor)
        if self.scale is None and getattr(system.tracker, "anchored", False):
            self.scale = 1.0
            self.anchored_frame = i
            view = self.calibrator.view_from_homography(sighting.H, r)
            est = view.estimate()
            self.scale_paper = est.paper
        applied = False
        scale_before = self.scale
        if self.scale is None:
            applied = self._collect(i, r, system)
        elif self._refinable:
            applied = self._refine(i, r, system)
        if r.state == "ok" and r.T_SC is not None:
            self._last_T_SC = np.asarray(r.T_SC, np.float64).copy()
        if applied:
            self.rescales.append((i, self.scale / (scale_before or 1.0)))
            if self._last_T_SC is not None:
                self._last_T_SC[:3, 3] *= self.last_factor  # the map's new units
        if not applied and sighting is not None and r.state == "ok" and system.scale is not None:
            self._update_plane(i, sighting, r)
        return r, applied

    def _find(self, system, i: int, image: np.ndarray):
        every = DETECT_EVERY_CALIBRATED if self.scale is not None else DETECT_EVERY_UNCALIBRATED
        needed = self.scale is None or self.plane is None or self.plane.worth_following(i)
        # While the scale can still be refined, a marker seen big enough to refine it is followed
        # on every frame, so its views come on consecutive frames (see REFINE_VIEWS).
        big = self.sighting is not None and self.sighting.size_px >= self._refine_px
        needed = needed or (self._refinable and big)
        if needed or i % every == 0:
            # Fresh detections (tens of ms; a hundred when a far marker fails both ways) only on
            # every `every`-th frame, initialising or not: in between the marker is tracked, and
            # once the map is metric its place in the map predicts it.
            predicted = None
            if self.plane is not None and self._last_T_SC is not None:
                predicted = self.plane.homography_in(self.finder, self._last_T_SC)
            self.sighting = self.finder.find(image, detect=self.finder.detect_due(i, every), predicted=predicted)
        else:
            self.sighting = None
            self.finder.last = None
        if self.sighting is not None and self.first_seen is None:
            self.first_seen = i
        return self.sighting

    def _anchorable(self, s) -> bool:
        return s.size_px >= ANCHOR_MIN_PX and s.angle_deg <= ANCHOR_MAX_DEG and not s.ambiguous

    def _collect(self, i: int, r, system) -> bool:
        s = self.sighting
        # Views as the anchored start takes them: not grazing (at 68° a room's text page gave
        # 180 consistent points and a scale 1.6x off), the marker big enough to measure.
        usable = s is not None and s.angle_deg <= ANCHOR_MAX_DEG and s.size_px >= POSE_PAIR_MIN_PX
        if r.state == "ok" and usable and i % CALIBRATION_EVERY == 0:
            view = self.calibrator.view_from_homography(s.H, r)
            view.size_px = s.size_px
            if view.n_points >= CALIBRATION_MIN_POINTS:
                self.views.append((i, view))
                del self.views[:-self.n_views]
        if r.state == "ok" and usable and not s.ambiguous:
            self.pose_pairs.append((i, np.asarray(r.T_SC, float).copy(), s.T_CM.copy()))
            del self.pose_pairs[:-POSE_PAIRS_KEPT]
        if system.n_keyframes < self.min_keyframes:
            return False
        # The settled map, measured along the rays (the better estimate, see depth_ray_scale): while
        # the marker gives such views, the similarity's views wait for them.
        hold = False
        if r.state == "ok" and usable and not s.ambiguous:
            self._last_usable = i
            if i % CALIBRATION_EVERY == 0:
                view = self._depth_view(i, s, r)
                self._depth_possible = view is not None
                if view is not None:
                    self.depth_views.append(view)
            hold = self._depth_possible
        if self.depth_views:
            gone = self._last_usable is None or i - self._last_usable >= CALIBRATION_MARKER_GONE
            slow = i - self.depth_views[0].frame >= CALIBRATION_PATIENCE
            if len(self.depth_views) >= DEPTH_VIEWS or (len(self.depth_views) >= CALIBRATION_ENOUGH_VIEWS
                                                        and (gone or slow)):
                return self.apply(system)
            if not gone:
                return False
            self.depth_views.clear()  # too few before the marker left: the similarity's views decide
        elif hold:
            return False
        if self.views and (len(self.views) >= self.n_views or i - self.views[-1][0] >= CALIBRATION_MARKER_GONE
                           or (len(self.views) >= CALIBRATION_ENOUGH_VIEWS
                               and i - self.views[0][0] >= CALIBRATION_PATIENCE)):
            return self.apply(system)
        if not self.views and len(self.pose_pairs) >= POSE_PAIRS_MIN:
            return self._apply_from_poses(i, system)
        return False

    def _depth_view(self, i: int, s, r) -> DepthView | None:
        cal = self.calibrator
        s = self.finder.edge_free(s)  # the size free of the edge's blur (a printed page's margin)
        got = depth_ray_scale(s.H, s.T_CM, r, self.finder.K, cal.width_px, cal.height_px)
        if got is None:
            return None
        scale, agree, on = got
        ids = np.asarray(getattr(r, "point_ids", np.zeros(0, np.int64)), np.int64)
        on_ids = ids[on] if len(ids) == len(on) else np.zeros(0, np.int64)
        return DepthView(i, scale, int(agree.sum()), float(s.size_px), on_ids)

    @property
    def last_factor(self) -> float:
        """The factor the map was rescaled by last (the caller's units changed by it)."""
        return self.rescales[-1][1] if self.rescales else 1.0

    @property
    def _refinable(self) -> bool:
        return self.scale is not None and self.anchored_frame is None and len(self.rescales) <= REFINE_MAX

    @property
    def _refine_px(self) -> float:
        """How big the marker must be in a view that may refine the scale."""
        return max(POSE_PAIR_MIN_PX, REFINE_BETTER * (self.calibrated_px or 0.0))

    def _refine(self, i: int, r, system) -> bool:
        """Measure the metric map against this frame's view of the marker; rescale it when enough
        views agree it is off (see REFINE_VIEWS)."""
        s = self.sighting
        usable = (s is not None and r.state == "ok" and s.angle_deg <= ANCHOR_MAX_DEG
                  and s.size_px >= self._refine_px and i % CALIBRATION_EVERY == 0)
        if not usable:
            return False
        depth = None if s.ambiguous else self._depth_view(i, s, r)
        if depth is not None:
            self.refine_views.append((depth.scale, s.size_px))
        else:
            est = self.calibrator.view_from_homography(s.H, r).estimate()
            if est.robust is None or est.n_pairs < CALIBRATION_MIN_POINTS:
                return False
            self.refine_views.append((est.robust, s.size_px))
        if len(self.refine_views) < REFINE_VIEWS:
            return False
        views = np.asarray([v for v, _ in self.refine_views])
        sizes = [px for _, px in self.refine_views]
        self.refine_views.clear()
        factor = float(np.median(views))
        sigma = 1.4826 * float(np.median(np.abs(views - factor)))
        standard_error = 1.2533 * sigma / math.sqrt(len(views))
        if abs(factor - 1.0) <= max(REFINE_MIN_CHANGE, 3.0 * standard_error):
            return False
        self.scale *= factor
        self.calibrated_px = float(np.median(sizes))
        self.estimates.append({"frame": i, "paper": None, "robust": factor, "n_views": len(views),
                               "from": "refine", "sigma": sigma, "size_px": self.calibrated_px})
        system.apply_scale(factor)
        if self.plane is not None:
            self.plane = self.plane.scaled(factor)
        return True

    def _apply_from_poses(self, i: int, system) -> bool:
        """The scale from where the camera was, seen two ways, while the marker was in view: in
        metres relative to the marker (its pose) and in SLAM units (tracking). For a marker with
        too few map points on it to measure (a page of small text), once the camera has moved
        enough for the two paths to be compared (`POSE_PAIRS_SPREAD_M`)."""
        C_S = np.stack([T[:3, 3] for _, T, _ in self.pose_pairs])
        C_M = np.stack([-T[:3, :3].T @ T[:3, 3] for _, _, T in self.pose_pairs])
        spread = float(np.sqrt(np.mean(np.sum((C_M - C_M.mean(0)) ** 2, axis=1))))
        if spread < POSE_PAIRS_SPREAD_M:
            return False
        s, used = _fit_similarity_scale(C_M, C_S)
        if s is None or used < POSE_PAIRS_MIN:
            return False
        self.scale = 1.0 / s
        self.calibrated_px = POSE_PAIR_MIN_PX
        self.estimates.append({"frame": i, "paper": None, "robust": self.scale, "n_pairs": used,
                               "from": "camera path", "spread_m": spread})
        self.pose_pairs.clear()
        system.apply_scale(self.scale)
        return True

    def apply(self, system) -> bool:
        """Measure the views at hand against the map now and apply their median; False when none
        gives an estimate any more (their points culled since): those views are not tried again.
        Depth views (`depth_ray_scale`), where there are any, decide; the similarity's views then
        give only the paper's two-point estimate, reported beside."""
        if self.depth_views:
            return self._apply_depth(system)
        estimates, views_used = [], []
        for i, view in self.views:
            est = view.estimate(system.point_positions)
            if est.robust is not None and est.n_pairs >= CALIBRATION_MIN_POINTS:
                estimates.append(est)
                views_used.append((i, view))
                self.estimates.append({"frame": i, "paper": est.paper, "robust": est.robust,
                                       "n_pairs": est.n_pairs, "n_inliers": est.n_inliers})
        self.views.clear()
        if not estimates:
            return False
        papers = [e.paper for e in estimates if e.paper is not None]
        self.scale = float(np.median([e.robust for e in estimates]))
        self.calibrated_px = float(np.median([v.size_px for _, v in views_used]))
        self.scale_paper = float(np.median(papers)) if papers else None
        system.apply_scale(self.scale)
        # From now on the points on the marker are known in metres: local BA holds them (as it
        # holds an anchored start's), so the map keeps the calibrated scale around the table
        # instead of drifting away from it.
        system.anchor_points(np.concatenate([v.point_ids for _, v in views_used]))
        return True

    def _apply_depth(self, system) -> bool:
        views, self.depth_views = self.depth_views, []
        papers = [p for _, v in self.views if (p := v.paper(system.point_positions)) is not None]
        self.views.clear()
        self.scale = float(np.median([v.scale for v in views]))
        self.calibrated_px = float(np.median([v.size_px for v in views]))
        self.scale_paper = float(np.median(papers)) if papers else None
        spread = 1.4826 * float(np.median(np.abs(np.array([v.scale for v in views]) / self.scale - 1.0)))
        self.estimates.append({"frame": views[-1].frame, "paper": self.scale_paper, "robust": self.scale,
                               "from": "depth", "n_views": len(views),
                               "n_points": int(np.median([v.n_points for v in views])), "sigma": spread,
                               "size_px": self.calibrated_px})
        system.apply_scale(self.scale)
        # As `apply`: the points on the marker are known in metres from now on; local BA holds them.
        system.anchor_points(np.concatenate([v.on_marker_ids for v in views]))
        return True

    def _update_plane(self, i: int, s, r) -> None:
        """The marker plane in S from this sighting, kept when its view is the best yet."""
        if self.plane is None or self.plane.improved_by(s):
            self.plane = MarkerPlane.seen(self.finder, s, r.T_SC, i)

    def status(self) -> tuple[str, str] | None:
        """(reason, sentence) while the scale is unknown, else None."""
        if self.scale is not None:
            return None
        if self.depth_views:
            return ("calibrating", f"marker found: measuring the scale ({len(self.depth_views)} of {DEPTH_VIEWS} "
                                   "views)")
        if self.views:
            return ("calibrating", f"marker found: measuring the scale ({len(self.views)} of {self.n_views} views)")
        if self.pose_pairs:
            return ("calibrating", "marker found: move the camera a little around it, keeping it in view, "
                                   "to measure the scale")
        return ("waiting_for_marker", self.finder.advice(float(self.intrinsics.fx)))


def load_marker(path: Path, width: float | None) -> MarkerCalibrator:
    """The marker image at `path`, `width` metres wide, ready to calibrate from (UserError if not)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise UserError(f"marker image {path} cannot be read; pass a PNG or JPEG with --marker")
    if width is None:
        raise UserError(f"the physical width of marker {path} is unknown; pass --marker-width METRES")
    try:
        return MarkerCalibrator(image, width)
    except ValueError as exc:
        raise UserError(f"marker {path}: {exc}") from None


def marker_width_from_scene(dataset: Path) -> float | None:
    """The marker's width a rendered room's scene.json gives, or None."""
    scene = dataset / "scene.json"
    if not scene.is_file():
        return None
    try:
        return float(json.loads(scene.read_text())["marker"]["width_m"])
    except (ValueError, KeyError, TypeError):
        return None
