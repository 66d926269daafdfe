"""The table's rectangle and the table frame P built on it (`--table-frame edges`, issue 14).

The paper's table frame (peer/plane.py: origin at the inlier centroid, x toward wherever the user
stood when the plane was estimated) puts every user's table at an arbitrary angle in the shared
frame P', so the tables share little of their area. Tables are rectangles, so here P is the table's
own: the rectangle fitted to the table, origin at its centre (collaboration) or at the middle of the
edge nearest the user (classroom, so that tables line up at the users' edges), y the plane normal,
x the outward normal of the edge nearest the user, which keeps the virtual object facing the user
as the paper wants. Centred, aligned rectangles then share min(widths) × min(depths).

The rectangle is estimated from a partial view and refined as more of the table is seen, from two
kinds of evidence, both kept in the locked plane's frame:
* the table's own points (PlaneEstimator's hull of the map points or depth on the plane): all of
  it is table, so each side of the rectangle lies at least as far out as the hull. Not quite all:
  a SLAM map has points at the table's height beside it (mistriangulated where the table's edge
  meets the floor behind it; where a chair's back or a wall crosses that height), linked to the
  table's cells. The mosaic below tells them: warped onto the plane, the views agree where the
  plane is and disagree where they show something above or below it, so the cells whose views
  disagree far more than the table's can be left out of the hull the rectangle is fitted to
  (`photo_spread`; off by default, see TableConfig);
* the table's boundary in the image: each view the camera gives (every few frames, when it has
  moved) is warped onto the plane into a top-down mosaic (`PlaneMosaic`). What lies on the plane
  lands on the same cell from every view, so the mosaic's mean is sharp there; whatever is seen
  beyond the table's edge (the floor below, a chair) moves with the camera and is blurred. The
  table's edges are long straight lines of the mean (a Radon transform of its gradient gives the
  orientation, then one profile per side the line): the innermost straight, sharp line beyond the
  points on each side, since further out come the slab's lower edge, its side and the floor.

A table is a rectangle once two fits in a row agree with three of its edges seen (or two, after
`late_views` views), and, so that nobody waits long for a seat, after `decide_frames` frames on
the plane in any case. It is not (a round table: it keeps the paper's frame and hull) when, before
that, fit after fit its rectangle's corners, where two edges meet, do not look like table top. Until the
first decision its Hull is the points' hull in the paper's frame, marked "unknown" (`table_kind`),
and the leader does not seat a user on a table it has only glimpsed.

Stability: a re-estimate that moves the frame's origin by less than `move` (5 mm) and turns it by
less than `turn` (1°) is no change: the frame stays, only the rectangle's size is updated. A change
must be seen by two fits in a row before the frame moves, so one noisy fit never makes it jump.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage

from coplanar.peer.plane import PlaneConfig, PlaneEstimator, PlaneUpdate
from coplanar.shared.geometry import convex_hull, inv_se3, polygon_area

TABLE_FRAMES = ("edges", "paper")
# The strongest gradients of the mosaic that vote for the orientation (enough for every edge's cells).
ORIENTATION_POINTS = 4000
# An edge is looked at in this many pieces along its length, each of which must find it at the same place.
SEGMENTS = 4
# Cells a rectangle's corners (and its sides' middles) must have been seen in to tell a round table.
CORNER_CELLS = 50


@dataclass(frozen=True)
class TableConfig:
    frame: str = "edges"  # "edges" (this module) or "paper" (the plane estimator's frame, unchanged)
    anchor: str = "centre"  # P's origin: "centre" of the rectangle, or "front": the middle of the user's edge
    cell: float = 0.01  # mosaic cell (m once scaled)
    extent: float = 2.5  # the mosaic covers ±extent around the locked plane's origin
    max_range: float = 3.0  # plane points farther from the camera than this are not warped
    min_view_deg: float = 12.0  # nor those seen at a shallower angle to the plane
    view_move: float = 0.01  # a frame is a new view once the camera moved this far ...
    view_turn_deg: float = 2.0  # ... or turned this much since the last view
    view_every: int = 3  # and at most every this many frames
    fit_every: int = 4  # refit the rectangle every this many views (or, slow movers, one view and
    fit_frames: int = 30  # this many frames after the last fit) ...
    fit_every_steady: int = 12  # ... or this many once the last fits agree (the table is known; spare the CPU)
    search_every: int = 4  # and look at every orientation every this many fits (else near the frame's)
    min_count: int = 3  # a mosaic cell is evidence once seen in this many views
    reach: float = 1.2  # edges are looked for up to this far beyond the table's points
    inside_tol: float = 0.05  # an edge may lie this far inside the points' hull
    marker_margin: float = 0.07  # the table holds the marker and this much around it (> inside_tol: no edge)
    like_mads: float = 3.0  # a cell looks like the table top within this many robust deviations of its colours ...
    like_grey: float = 8.0  # ... plus this many grey levels
    like_beyond: float = 0.03  # an edge farther than this beyond the points ...
    band_like: float = 0.35  # ... has at least this fraction of table-like cells before it
    edge_contrast: float = 8.0  # an edge: the mean's gradient across it coherent along it (grey levels per cell) ...
    edge_sharp: float = 1.5  # ... this many times more than 3-5 cells to either side ...
    edge_cover: float = 0.3  # ... along at least this fraction of the side, seen ...
    edge_straight: float = 0.6  # ... and straight: this fraction of its pieces peak at the same place
    decide_edges: int = 3  # the table is a rectangle once this many of its sides are seen as edges ...
    decide_views: int = 16  # ... or two of them after this many views ...
    decide_fits: int = 2  # ... and this many fits in a row agree (the rectangle is no longer growing):
    agree: float = 0.03  # sides within this ...
    agree_deg: float = 2.0  # ... and orientations within this
    late_views: int = 40  # after this many views two edges seen are enough, steady or not
    decide_frames: int = 60  # and after this many frames on the plane it is a rectangle anyway
    corners_like: float = 0.15  # nor is a table whose rectangle's corners look much less like it than its sides
    points_fill: float = 0.9  # without images: a rectangle when the hull fills this much of its bounding one
    points_updates: int = 8  # ... decided after this many plane updates with a hull
    move: float = 0.005  # a re-estimate moving the origin less than this ...
    turn_deg: float = 1.0  # ... and turning x less than this is no change of the frame
    resize: float = 0.005  # the rectangle's sides are republished when one moves this much
    # A plane cell whose views disagree `photo_spread` times more than the median cell's plus `photo_grey`
    # grey levels is not table (left out of the points' hull): 2.0 and 4.0 when on. Off by default: on
    # the replayed generalization rooms it took the given tables' IoU from 0.61 to 0.75 (2600-2611) and
    # 0.81 to 0.85 (tuning), but it also leaves out the table's own edge cells (they see the floor over
    # half their square), and in the demo's rooms that moved the rectangles' frames enough to cost the
    # shared area 10 % (103 % -> 91 % of the best the seats allow). README: "Points beside the table".
    photo_spread: float = 0.0
    photo_grey: float = 4.0

    def __post_init__(self) -> None:
        if self.frame not in TABLE_FRAMES:
            raise ValueError(f"table frame must be one of {TABLE_FRAMES}, got {self.frame!r}")
        if self.anchor not in ("centre", "front"):
            raise ValueError(f"table frame anchor must be 'centre' or 'front', got {self.anchor!r}")


# ---------------------------------------------------------------------------------------------
# the rectangle


@dataclass(frozen=True)
class TableRectangle:
    """A rectangle on the plane, in some plane frame's (x, z): centre, first axis, half sizes.

    Side k (0…3) has the outward normal `normal(k)`: axis u = (cos a, sin a) for k = 0, then turning
    counter-clockwise in (x, z) by 90° per side; `half[k % 2]` is the centre's distance to it.
    `seen[k]`: side k was found as an edge in the images (else it is the points' extent).
    """

    centre: np.ndarray
    angle: float
    half: tuple[float, float]
    seen: tuple[bool, bool, bool, bool] = (False, False, False, False)
    corners_like: float | None = None  # how much its corners look like table top, against its sides' middles

    def normal(self, k: int) -> np.ndarray:
        a = self.angle + k * math.pi / 2
        return np.array([math.cos(a), math.sin(a)])

    def extent(self, k: int) -> float:
        return float(self.half[k % 2])

    def corners(self) -> np.ndarray:
        """(4, 2) counter-clockwise in (x, z)."""
        u, v = self.normal(0) * self.half[0], self.normal(1) * self.half[1]
        c = np.asarray(self.centre, float)
        return np.array([c - u - v, c + u - v, c + u + v, c - u + v])

    @property
    def edges_seen(self) -> int:
        return int(sum(self.seen))


def min_area_rectangle(pts: np.ndarray) -> TableRectangle | None:
    """The smallest rectangle holding the points (rotating calipers over their hull's edges)."""
    h = np.asarray(convex_hull(np.asarray(pts, float).reshape(-1, 2)), float)
    if len(h) < 3:
        return None
    best = None
    for i in range(len(h)):
        e = h[(i + 1) % len(h)] - h[i]
        n = float(np.hypot(*e))
        if n <= 0:
            continue
        u = e / n
        v = np.array([-u[1], u[0]])
        pu, pv = h @ u, h @ v
        area = (pu.max() - pu.min()) * (pv.max() - pv.min())
        if best is None or area < best[0]:
            best = (area, u, v, pu, pv)
    if best is None:
        return None
    _, u, v, pu, pv = best
    c = u * (pu.max() + pu.min()) / 2 + v * (pv.max() + pv.min()) / 2
    angle = math.atan2(u[1], u[0]) % (math.pi / 2)
    r = TableRectangle(c, angle, (0.0, 0.0))
    return _fit_to(r, h)


def _fit_to(rect: TableRectangle, pts: np.ndarray) -> TableRectangle:
    """The rectangle of `rect`'s orientation that just holds `pts`."""
    u, v = rect.normal(0), rect.normal(1)
    pu, pv = pts @ u, pts @ v
    c = u * (pu.max() + pu.min()) / 2 + v * (pv.max() + pv.min()) / 2
    return TableRectangle(c, rect.angle, ((pu.max() - pu.min()) / 2, (pv.max() - pv.min()) / 2), rect.seen)


# ---------------------------------------------------------------------------------------------
# the mosaic: views warped onto the plane


class PlaneMosaic:
    """Views of the table plane warped top-down onto a grid in the plane frame M and averaged.

    Grid axis 0 is M's x, axis 1 its z; cell (i, j) is centred on x = (i + ½)·cell − extent,
    z = (j + ½)·cell − extent. Per cell: the sum of the colours seen (BGR), how many views saw it
    and, with `keep_spread`, the sum of the colours' squared norms (how much the views disagree:
    `spread`; kept only when asked for: it is ~40 % of a view's cost).
    """

    def __init__(self, T_SM: np.ndarray, cell: float, extent: float, max_range: float, min_view_deg: float,
                 keep_spread: bool = False) -> None:
        self.T_SM = np.asarray(T_SM, float).copy()
        self.cell = float(cell)
        self.extent = float(extent)
        self.max_range = float(max_range)
        self.min_view = math.radians(min_view_deg)
        self.n = int(round(2 * extent / cell))
        self.sum = np.zeros((self.n, self.n, 3), np.float32)
        # Per cell: the sum over views of |colour|² (BGR; float64: it grows large), or None.
        self.sq = np.zeros((self.n, self.n)) if keep_spread else None
        self.count = np.zeros((self.n, self.n), np.float32)
        self.views = 0
        self._undistort: tuple[tuple, np.ndarray, np.ndarray] | None = None
        self._inside: np.ndarray | None = None  # the image's pixels away from its border, for warping

    def rescale(self, factor: float) -> None:
        """The map's units changed: the same views, in the new units."""
        self.T_SM[:3, 3] *= factor
        self.cell *= factor
        self.extent *= factor
        self.max_range *= factor

    def xz(self, i, j) -> tuple[np.ndarray, np.ndarray]:
        return (np.asarray(i) + 0.5) * self.cell - self.extent, (np.asarray(j) + 0.5) * self.cell - self.extent

    def _undistorted(self, image: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
        if not np.any(np.asarray(dist, float)):
            return image
        key = (image.shape[1], image.shape[0], *np.asarray(K, float).ravel(), *np.asarray(dist, float))
        if self._undistort is None or self._undistort[0] != key:
            m1, m2 = cv2.initUndistortRectifyMap(K, np.asarray(dist, float), None, K,
                                                 (image.shape[1], image.shape[0]), cv2.CV_16SC2)
            self._undistort = (key, m1, m2)
        return cv2.remap(image, self._undistort[1], self._undistort[2], cv2.INTER_LINEAR)

    def add(self, image: np.ndarray, K: np.ndarray, dist, T_SC: np.ndarray) -> bool:
        """Warp one view (BGR image, its camera's K and distortion, camera pose in S) onto the grid."""
        T_MC = inv_se3(self.T_SM) @ np.asarray(T_SC, float)
        c = T_MC[:3, 3]
        h = float(c[1])  # camera height above the plane (M's y is the normal, toward the camera)
        if h <= 1e-3 * self.max_range:
            return False
        # Plane points within max_range of the camera and seen steeper than min_view: a disc around
        # the camera's foot on the plane.
        radius = min(math.sqrt(max(self.max_range ** 2 - h * h, 0.0)), h / math.tan(self.min_view))
        if radius <= self.cell:
            return False
        H, W = image.shape[:2]
        K = np.asarray(K, float)
        # Where the image's rays meet the plane, clamped to the disc: the view's footprint's box.
        border = np.concatenate([np.column_stack([np.linspace(0, W - 1, 9), np.full(9, y)]) for y in (0, H - 1)]
                                + [np.column_stack([np.full(9, x), np.linspace(0, H - 1, 9)]) for x in (0, W - 1)])
        rays = np.column_stack([border, np.ones(len(border))]) @ np.linalg.inv(K).T @ T_MC[:3, :3].T
        down = rays[:, 1] < -1e-9
        t = np.where(down, -h / np.where(down, rays[:, 1], -1.0), np.inf)
        flat = rays[:, [0, 2]]
        flat_n = np.linalg.norm(flat, axis=1)
        hit_d = np.where(down, t * flat_n, np.inf)
        d = np.minimum(hit_d, radius)[:, None] * flat / np.maximum(flat_n, 1e-12)[:, None]
        foot = np.vstack([d + c[[0, 2]], c[[0, 2]]])
        lo = np.floor((foot.min(axis=0) + self.extent) / self.cell).astype(int) - 2
        hi = np.ceil((foot.max(axis=0) + self.extent) / self.cell).astype(int) + 2
        lo, hi = np.clip(lo, 0, self.n), np.clip(hi, 0, self.n)
        if np.any(hi - lo < 2):
            return False
        rows, cols = hi[0] - lo[0], hi[1] - lo[1]
        x0, z0 = self.xz(lo[0], lo[1])
        # Grid pixel (col j, row i) → plane (x, z, 1) → camera → image: one homography.
        A = np.array([[0.0, self.cell, x0], [self.cell, 0.0, z0], [0.0, 0.0, 1.0]])
        T_CM = inv_se3(T_MC)
        B = np.column_stack([T_CM[:3, 0], T_CM[:3, 2], T_CM[:3, 3]])
        M = K @ B @ A
        img = self._undistorted(image, K, dist)
        warped = cv2.warpPerspective(img, M, (cols, rows), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if self._inside is None or self._inside.shape != (H, W):
            self._inside = np.zeros((H, W), np.uint8)
            self._inside[2:-2, 2:-2] = 1  # bilinear samples next to the border mix in the constant
        inside = self._inside
        seen = cv2.warpPerspective(inside, M, (cols, rows), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        xs = (np.arange(rows, dtype=np.float32) + 0.5) * self.cell + (x0 - 0.5 * self.cell)
        zs = (np.arange(cols, dtype=np.float32) + 0.5) * self.cell + (z0 - 0.5 * self.cell)
        # In front of the camera (the homography maps points behind it too) and within the disc.
        depth = T_CM[2, 0] * xs[:, None] + T_CM[2, 2] * zs[None, :] + T_CM[2, 3]
        ok = seen & (depth > 1e-3) & ((xs[:, None] - c[0]) ** 2 + (zs[None, :] - c[2]) ** 2 <= radius ** 2)
        if not ok.any():
            return False
        box = (slice(lo[0], hi[0]), slice(lo[1], hi[1]))
        w = warped.astype(np.float32) * ok[..., None]
        self.sum[box] += w
        if self.sq is not None:
            self.sq[box] += np.einsum("ijk,ijk->ij", w, w)
        self.count[box] += ok
        self.views += 1
        return True

    def spread(self, xz: np.ndarray, radius: float, min_count: int) -> np.ndarray:
        """How much the views disagree around plane points `xz` (M's x, z): the median, over the cells
        within `radius` (a square) seen in at least `min_count` views, of the colours' standard deviation
        across those views (grey levels, per channel); NaN where fewer than a fifth of them were seen, or
        off the grid."""
        if self.sq is None:
            raise ValueError("this mosaic keeps no spread of its views (made without keep_spread)")
        # Floored, not rounded: radius / cell is a half-integer for the SLAM grid (2.5), and a
        # rescale of the map by 0.99 would turn round()'s 5 x 5 square into 7 x 7.
        r = max(int(radius / self.cell + 1e-6), 0)
        centre = np.floor((np.asarray(xz, float).reshape(-1, 2) + self.extent) / self.cell).astype(np.int64)
        outside = np.any((centre < 0) | (centre >= self.n), axis=1)
        off = np.arange(-r, r + 1)
        i = np.clip(centre[:, :1, None] + off[None, :, None], 0, self.n - 1)
        j = np.clip(centre[:, 1:, None] + off[None, None, :], 0, self.n - 1)
        i, j = np.broadcast_arrays(i, j)
        cnt = self.count[i, j]
        mean = self.sum[i, j] / np.maximum(cnt, 1.0)[..., None]
        var = self.sq[i, j] / np.maximum(cnt, 1.0) - np.einsum("...k,...k->...", mean, mean)
        std = np.sqrt(np.maximum(var, 0.0) / 3.0).reshape(len(centre), -1)
        seen = (cnt >= min_count).reshape(len(centre), -1)
        std[~seen] = np.nan
        enough = (seen.sum(axis=1) >= max(seen.shape[1] // 5, 1)) & ~outside  # off the grid: not seen
        out = np.full(len(centre), np.nan)
        if enough.any():
            out[enough] = np.nanmedian(std[enough], axis=1)
        return out

    def mean(self, box: tuple[slice, slice], min_count: int) -> tuple[np.ndarray, np.ndarray]:
        """(mean colour, cells seen in at least `min_count` views) in a box of the grid."""
        cnt = self.count[box]
        return self.sum[box] / np.maximum(cnt, 1.0)[..., None], cnt >= min_count


# ---------------------------------------------------------------------------------------------
# fitting the rectangle


@dataclass
class EdgeEvidence:
    """What one fit found, for logs and tests: the orientation's contrast and each side's edge."""

    orientation_ratio: float = 0.0
    sides: list[dict] = field(default_factory=list)
    angles: list[float] = field(default_factory=list)


def _gradients(mean: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-channel gradient of the mean along x (axis 0) and z (axis 1), in grey levels per cell, and
    where it is made of valid cells only."""
    gx = np.stack([cv2.Sobel(mean[..., k], cv2.CV_32F, 0, 1, ksize=3) for k in range(3)], -1) / 8.0
    gz = np.stack([cv2.Sobel(mean[..., k], cv2.CV_32F, 1, 0, ksize=3) for k in range(3)], -1) / 8.0
    inner = ndimage.binary_erosion(valid, np.ones((3, 3), bool), border_value=0)
    return gx, gz, inner


def _radon(p: np.ndarray, g: np.ndarray, normal: np.ndarray, bin_size: float) -> float:
    """Σ over lines ⊥ `normal` (bins of `bin_size`) of the squared coherent gradient along the normal."""
    rho = p @ normal
    b = np.floor((rho - rho.min()) / bin_size).astype(np.int64)
    proj = g[:, 0, :] * normal[0] + g[:, 1, :] * normal[1]  # (N, 3)
    total = 0.0
    for k in range(proj.shape[1]):
        s = np.bincount(b, weights=proj[:, k])
        total += float(s @ s)
    return total


def _orientation(p: np.ndarray, g: np.ndarray, cell: float, seeds: list[float],
                 search: bool = True) -> list[tuple[float, float]]:
    """Orientations in [0, π/2) the mosaic's strongest collinear gradients suggest, best first, each
    with its score: the two best of a coarse search every 2° (`search`), and the `seeds` (the points'
    bounding rectangle, the frame in use), each refined in 0.5° then 0.1° steps. Only the strongest
    gradients take part."""
    mag = np.sqrt((g ** 2).sum(axis=(1, 2)))
    if len(mag) > ORIENTATION_POINTS:
        keep = mag >= np.partition(mag, len(mag) - ORIENTATION_POINTS)[len(mag) - ORIENTATION_POINTS]
        p, g = p[keep], g[keep]

    def score(a: float, bin_size: float) -> float:
        u = np.array([math.cos(a), math.sin(a)])
        return _radon(p, g, u, bin_size) + _radon(p, g, np.array([-u[1], u[0]]), bin_size)

    def apart(a: float, b: float) -> float:
        return abs((a - b + math.pi / 4) % (math.pi / 2) - math.pi / 4)

    starts: list[float] = []
    if search:
        coarse = np.radians(np.arange(0.0, 90.0, 2.0))
        scores = np.array([score(a, 3 * cell) for a in coarse])
        n = len(scores)
        peaks = [i for i in range(n) if scores[i] >= scores[i - 1] and scores[i] >= scores[(i + 1) % n]]
        starts = [float(coarse[i]) for i in sorted(peaks, key=lambda i: -scores[i])[:2]]
    for a in seeds:
        if all(apart(a, b) > math.radians(1.0) for b in starts):
            starts.append(a % (math.pi / 2))
    out: list[tuple[float, float]] = []
    for start in starts:
        best, best_score = start, -1.0
        for half, step in ((1.5, 0.5), (0.4, 0.1)):
            fine = best + np.radians(np.arange(-half, half + 1e-9, step))
            fs = [score(a, cell) for a in fine]
            best, best_score = float(fine[int(np.argmax(fs))]), float(max(fs))
        best %= math.pi / 2
        if all(apart(best, a) > math.radians(0.3) for a, _ in out):
            out.append((best, best_score))
    return sorted(out, key=lambda o: -o[1])


def fit_rectangle(hull_M: np.ndarray, mosaic: PlaneMosaic | None, config: TableConfig,
                  evidence: EdgeEvidence | None = None, prior_angle: float | None = None,
                  search: bool = True, marker_M: np.ndarray | None = None) -> TableRectangle | None:
    """The table's rectangle in the mosaic's plane frame, from the points' hull and the mosaic.

    Without a mosaic (or without enough of one) it is the points' smallest bounding rectangle, no
    side seen. Else each orientation the mosaic's straight lines suggest (`_orientation`; the
    points' bounding rectangle's and `prior_angle` among them; without `search` only those) is tried:
    each side is the edge
    `_side_edge` finds from just inside the hull out to `reach` beyond it, or the hull where it
    finds none; the orientation whose edges are the strongest wins. `marker_M` (the marker's grown
    outline, when one lies on the table) is table, but its colours are not the table's.
    """
    cfg = config
    hull_M = np.asarray(hull_M, float).reshape(-1, 2)
    base = min_area_rectangle(hull_M) if len(hull_M) >= 3 else None
    if base is None or mosaic is None or mosaic.views < cfg.min_count:
        return base
    cell = mosaic.cell
    lo = np.floor((hull_M.min(axis=0) - cfg.reach + mosaic.extent) / cell).astype(int)
    hi = np.ceil((hull_M.max(axis=0) + cfg.reach + mosaic.extent) / cell).astype(int)
    lo, hi = np.clip(lo, 0, mosaic.n), np.clip(hi, 0, mosaic.n)
    box = (slice(lo[0], hi[0]), slice(lo[1], hi[1]))
    mean, valid = mosaic.mean(box, cfg.min_count)
    gx, gz, inner = _gradients(mean, valid)
    ii, jj = np.nonzero(inner)
    if len(ii) < 100:
        return base
    xs, zs = mosaic.xz(ii + lo[0], jj + lo[1])
    p = np.column_stack([xs, zs])
    g = np.stack([gx[ii, jj], gz[ii, jj]], axis=1)  # (N, 2, 3)
    seeds = [base.angle] + ([] if prior_angle is None else [prior_angle])
    options = _orientation(p, g, cell, seeds, search or prior_angle is None)
    if evidence is not None:
        evidence.orientation_ratio = options[0][1] / max(options[-1][1], 1e-12) if len(options) > 1 else 1.0
    # All valid cells (not only those with a gradient) for the side profiles.
    vi, vj = np.nonzero(valid)
    vx, vz = mosaic.xz(vi + lo[0], vj + lo[1])
    pv = np.column_stack([vx, vz])
    inner_v = inner[vi, vj]
    gv = np.stack([gx[vi, vj], gz[vi, vj]], axis=1)
    like = _table_like(mean[vi, vj], pv, hull_M, cfg, marker_M)
    best = None
    for angle, _ in options:
        rect = _fit_to(TableRectangle(np.zeros(2), angle, (0.0, 0.0)), hull_M)
        sides = []
        for k in range(4):
            n, t = rect.normal(k), rect.normal(k + 1)
            along = hull_M @ t
            sides.append(_side_edge(pv, gv, inner_v, like, n, t, float(np.max(hull_M @ n)),
                                    (float(along.min()), float(along.max())), cell, cfg))
        weight = sum(s_["strength"] * s_["cover"] for s_ in sides if s_["edge"] is not None)
        if best is None or weight > best[0]:
            best = (weight, angle, sides)
    _, angle, sides = best
    # Each edge must run along the rectangle's whole side, between its neighbours (over the points'
    # span alone a round table's outline is nearly straight too).
    for _ in range(2):
        rect = _rect_from(angle, sides)
        if rect is None:
            return base
        for k, s_ in enumerate(sides):
            if s_["edge"] is None:
                continue
            c = float(rect.centre @ rect.normal(k + 1))
            span = (c - rect.extent(k + 1), c + rect.extent(k + 1))
            if not _straight_along(pv, gv, inner_v, rect.normal(k), rect.normal(k + 1), s_["edge"], span, cell, cfg):
                s_["edge"] = None
                s_["rejected"] = "not straight along the whole side"
    if evidence is not None:
        evidence.sides = sides
        evidence.angles = [a for a, _ in options]
    rect = _rect_from(angle, sides)
    if rect is None:
        return base
    return dataclasses.replace(rect, corners_like=_corners_like(rect, pv, like))


def _corners_like(rect: TableRectangle, p: np.ndarray, like: np.ndarray) -> float | None:
    """The table-like fraction of the cells seen in the rectangle's corners between two edges it
    found, over that near those edges' middles: about 1 for a rectangular table, near 0 for the
    square around a round one (its corners are floor). None when too little of either was seen (a
    corner next to a side that is only the points' extent says nothing: the points may not reach it).
    """
    q = p - rect.centre
    s = (q @ rect.normal(0)) / rect.half[0]
    t = (q @ rect.normal(1)) / rect.half[1]
    corner = np.zeros(len(p), bool)
    middle = np.zeros(len(p), bool)
    band = lambda x: (x > 0.8) & (x < 0.97)  # noqa: E731
    for k in range(4):
        if not (rect.seen[k] and rect.seen[(k + 1) % 4]):
            continue
        # Side k's outward coordinate and side k+1's: s for 0 and 2, t for 1 and 3 (signs by side).
        a = (s, t, -s, -t)[k]
        b = (s, t, -s, -t)[(k + 1) % 4]
        corner |= band(a) & band(b)
        middle |= (band(a) & (np.abs(b) < 0.4)) | (band(b) & (np.abs(a) < 0.4))
    if np.count_nonzero(corner) < CORNER_CELLS or np.count_nonzero(middle) < CORNER_CELLS:
        return None
    m = float(np.mean(like[middle]))
    return float(np.mean(like[corner])) / m if m > 0 else None


def _rect_from(angle: float, sides: list[dict]) -> TableRectangle | None:
    """The rectangle of an orientation whose sides lie at the edges found, else at the points' hull
    (distances from the frame's origin along each side's normal)."""
    extents = [s_["edge"] if s_["edge"] is not None else s_["rho_hull"] for s_ in sides]
    seen = tuple(s_["edge"] is not None for s_ in sides)
    u, v = np.array([math.cos(angle), math.sin(angle)]), np.array([-math.sin(angle), math.cos(angle)])
    a = (extents[0] + extents[2]) / 2
    b = (extents[1] + extents[3]) / 2
    if a <= 0 or b <= 0:
        return None
    centre = u * (extents[0] - extents[2]) / 2 + v * (extents[1] - extents[3]) / 2
    return TableRectangle(centre, angle, (a, b), seen)


def _inside(p: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Which points lie inside the convex hull of `polygon`."""
    h = np.asarray(convex_hull(polygon), float)
    inside = np.ones(len(p), bool)
    for a, b in zip(h, np.roll(h, -1, axis=0), strict=True):
        e = b - a
        inside &= e[0] * (p[:, 1] - a[1]) - e[1] * (p[:, 0] - a[0]) >= 0
    return inside


def _table_like(colour: np.ndarray, p: np.ndarray, hull: np.ndarray, cfg: TableConfig,
                marker: np.ndarray | None = None) -> np.ndarray:
    """Which cells look like the table top: their mean colour within the spread of the colours
    inside the table's points' hull (median ± `like_mads` robust deviations, per channel), the
    marker's own cells (`marker`, its grown outline) left out: they are the marker's, not the table's."""
    inside = _inside(p, hull)
    if marker is not None and len(marker) >= 3:
        inside &= ~_inside(p, marker)
    if np.count_nonzero(inside) < 20:
        return np.ones(len(p), bool)
    ref = colour[inside]
    med = np.median(ref, axis=0)
    mad = 1.4826 * np.median(np.abs(ref - med), axis=0)
    return np.all(np.abs(colour - med) <= cfg.like_mads * mad + cfg.like_grey, axis=1)


def _side_edge(p, g, inner, like, n, t, rho_hull, span, cell, cfg: TableConfig) -> dict:
    """The edge of one side. Candidates: the lines ⊥ n from just inside the hull out to `reach` beyond
    it along which the mean's gradient across them is coherent over the side's span (`strength`, grey
    levels per cell), with `cover` (the fraction of the span seen), `sharp` (against the lines 3-5 cells
    to either side), `straight` (the fraction of its pieces peaking there) and `band_like` (the
    table-like fraction of the cells between the hull and it); `_pick_edge` chooses."""
    along = p @ t
    rho = p @ n
    origin = rho_hull - cfg.inside_tol - 6 * cell
    sel = (along >= span[0]) & (along <= span[1]) & (rho >= origin) & (rho <= rho_hull + cfg.reach + 6 * cell)
    out = {"edge": None, "rho_hull": rho_hull, "candidates": []}
    if np.count_nonzero(sel) < 10:
        return out
    b = np.floor((rho[sel] - origin) / cell).astype(np.int64)
    nb = int(b.max()) + 1
    w = inner[sel].astype(float)
    proj = g[sel, 0, :] * n[0] + g[sel, 1, :] * n[1]
    coh = np.sqrt(sum(np.bincount(b, weights=proj[:, k] * w, minlength=nb) ** 2 for k in range(3)))
    cnt = np.bincount(b, weights=w, minlength=nb)
    seen_n = np.bincount(b, minlength=nb).astype(float)
    liked = np.bincount(b, weights=like[sel].astype(float), minlength=nb)
    span_cells = max((span[1] - span[0]) / cell, 1.0)
    strength = coh / np.maximum(cnt, 1.0)
    cover = cnt / span_cells
    centres = origin + (np.arange(nb) + 0.5) * cell
    # The same profile in SEGMENTS pieces along the side: a straight edge peaks at one place in each.
    seg = np.clip(((along[sel] - span[0]) / max(span[1] - span[0], 1e-9) * SEGMENTS).astype(np.int64), 0,
                  SEGMENTS - 1)
    key = b * SEGMENTS + seg
    seg_coh = np.sqrt(sum(np.bincount(key, weights=proj[:, k] * w, minlength=nb * SEGMENTS) ** 2
                          for k in range(3))).reshape(nb, SEGMENTS)
    seg_cnt = np.bincount(key, weights=w, minlength=nb * SEGMENTS).reshape(nb, SEGMENTS)
    seg_strength = seg_coh / np.maximum(seg_cnt, 1.0)

    def straight(i: int) -> float:
        """The fraction of the side's pieces seen here whose own strongest line near i is at i."""
        lo_, hi_ = max(i - 5, 0), min(i + 6, nb)
        seen_seg = seg_cnt[i] >= 0.3 * span_cells / SEGMENTS
        if np.count_nonzero(seen_seg) < 2:
            return 0.0
        peak = lo_ + np.argmax(seg_strength[lo_:hi_], axis=0)
        return float(np.mean(np.abs(peak[seen_seg] - i) <= 2))

    def strip(values, weights, i0, i1):
        i0, i1 = max(i0, 0), min(i1, nb)
        ws = weights[i0:i1].sum()
        return float(values[i0:i1].sum() / ws) if ws > 0 else float("nan")

    for i in range(1, nb - 1):
        if centres[i] < rho_hull - cfg.inside_tol or centres[i] > rho_hull + cfg.reach:
            continue
        if cover[i] < 0.5 * cfg.edge_cover or strength[i] < 0.5 * cfg.edge_contrast:
            continue
        if strength[i] < strength[i - 1] or strength[i] < strength[i + 1]:
            continue
        y0, y1, y2 = strength[i - 1], strength[i], strength[i + 1]
        den = y0 - 2 * y1 + y2
        shift = float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5)) if den < 0 else 0.0
        side = np.r_[strength[max(i - 5, 0):max(i - 2, 0)], strength[i + 3:i + 6]]
        out["candidates"].append({
            "rho": float(centres[i] + shift * cell), "beyond": float(centres[i] + shift * cell - rho_hull),
            "strength": float(strength[i]), "cover": float(cover[i]), "straight": straight(i),
            "sharp": float(strength[i] / max(float(np.mean(side)) if len(side) else 0.0, 1e-6)),
            "band_like": strip(liked, seen_n, int(np.floor((rho_hull - origin) / cell)), i - 1)})
    pick = _pick_edge(out["candidates"], cfg)
    if pick is not None:
        out.update(edge=pick["rho"], **{k: v for k, v in pick.items() if k != "rho"})
    return out


def _straight_along(p, g, inner, n, t, rho, span, cell, cfg: TableConfig) -> bool:
    """Whether the line ⊥ n at `rho` is an edge along the whole `span` (the rectangle's side between its
    neighbours): in SEGMENTS pieces, those seen peak within 2 cm of it (a circle's tangent does only where
    it touches) and enough of the side is seen."""
    along = p @ t
    r = p @ n
    sel = (along >= span[0]) & (along <= span[1]) & (np.abs(r - rho) <= 5.5 * cell)
    if np.count_nonzero(sel) < 10:
        return False
    b = np.clip(np.floor((r[sel] - rho) / cell + 5.5).astype(np.int64), 0, 10)
    seg = np.clip(((along[sel] - span[0]) / max(span[1] - span[0], 1e-9) * SEGMENTS).astype(np.int64), 0,
                  SEGMENTS - 1)
    w = inner[sel].astype(float)
    proj = g[sel, 0, :] * n[0] + g[sel, 1, :] * n[1]
    key = b * SEGMENTS + seg
    coh = np.sqrt(sum(np.bincount(key, weights=proj[:, k] * w, minlength=11 * SEGMENTS) ** 2
                      for k in range(3))).reshape(11, SEGMENTS)
    cnt = np.bincount(key, weights=w, minlength=11 * SEGMENTS).reshape(11, SEGMENTS)
    span_cells = max((span[1] - span[0]) / cell, 1.0)
    seen = cnt[5] >= 0.3 * span_cells / SEGMENTS
    if np.count_nonzero(seen) < 2 or cnt[5].sum() < cfg.edge_cover * span_cells:
        return False
    peak = np.argmax(coh / np.maximum(cnt, 1.0), axis=0)
    return float(np.mean(np.abs(peak[seen] - 5) <= 2)) >= cfg.edge_straight


def _pick_edge(candidates: list[dict], cfg: TableConfig) -> dict | None:
    """The innermost line that is an edge: beyond a table's top edge come lines as straight, as
    sharp and often stronger (the slab's lower edge a few cm further out, its side face, the floor),
    while the table's points reach (nearly) to its top edge, so lines well inside them are not looked at.
    A line more than `like_beyond` beyond the points must have table top before it: at least
    `band_like` of the cells between them look like the table (a plain table's faint edge against the
    floor is missed, and the floor's lines beyond it are not the edge)."""
    edges = [c for c in candidates
             if c["strength"] >= cfg.edge_contrast and c["sharp"] >= cfg.edge_sharp and c["cover"] >= cfg.edge_cover
             and c["straight"] >= cfg.edge_straight
             and (c["beyond"] <= cfg.like_beyond or not c["band_like"] < cfg.band_like)]
    return min(edges, key=lambda c: c["rho"]) if edges else None


# ---------------------------------------------------------------------------------------------
# the table frame


def _plane_map(T_SA: np.ndarray, T_SB: np.ndarray, xz: np.ndarray) -> np.ndarray:
    """(x, z) points on plane frame A's plane expressed in plane frame B (dropping B's y)."""
    T = inv_se3(T_SB) @ T_SA
    xz = np.asarray(xz, float).reshape(-1, 2)
    p = xz[:, :1] * T[:3, 0] + xz[:, 1:] * T[:3, 2] + T[:3, 3]
    return p[:, [0, 2]]


def _rect_in(rect: TableRectangle, T_SA: np.ndarray, T_SB: np.ndarray) -> TableRectangle:
    """A rectangle in plane frame A re-expressed in plane frame B (nearly the same plane)."""
    c, e = _plane_map(T_SA, T_SB, np.array([rect.centre, rect.centre + rect.normal(0)]))
    d = e - c
    return dataclasses.replace(rect, centre=c, angle=math.atan2(d[1], d[0]))


class TableEstimator:
    """The table plane (PlaneEstimator) and, on it, the table frame P and outline the peer gives out.

    `T_SP` and `hull` are the table frame and outline of the configured kind: with `frame="paper"`
    the plane estimator's own; with `frame="edges"` the rectangle's frame and the rectangle itself
    once the table is known to be one, else (a round table, or not decided yet) the plane
    estimator's frame and hull; `table_kind` says which.
    `update` takes what `PlaneEstimator.update` takes and, for the table's boundary in the image,
    the frame (`image`, with `K` and `dist`) whose camera pose `T_SC` it was tracked at.

    Two versions say what changed, so readers re-do only what depends on it: `frame_version` is
    bumped whenever T_SP changed ((re)locked, refined, rescaled, reset: avatars are re-mapped on
    it), `hull_version` whenever T_SP or the hull changed (the Hull message is republished on it).
    A hull that only grew bumps `hull_version` alone.
    """

    def __init__(self, plane_config: PlaneConfig | None = None, config: TableConfig | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.config = config or TableConfig()
        self.plane = PlaneEstimator(plane_config, rng)
        self._marker_S: np.ndarray | None = None  # the marker's corners in S once seen: the table holds it
        self._frame_version = 0
        self._hull_version = 0
        self._clear()

    # --- what the peer reads ---------------------------------------------------------------
    @property
    def T_SP(self) -> np.ndarray | None:
        if self.config.frame == "paper" or self.shape != "rectangle":
            return self.plane.T_SP
        return self._T_SP

    @property
    def hull(self) -> np.ndarray:
        if self.config.frame == "paper" or self.shape != "rectangle":
            return self.plane.hull
        return self._hull

    @property
    def table_kind(self) -> str | None:
        """What `hull` is, for the Hull message's `table` (PROTOCOL.md): "rectangle" (the rectangle, in
        its frame), "points" (the points' hull in the paper's frame: a round table, or the paper's frame
        for everyone) or "unknown" (the points' hull while it is not decided yet); None before a plane."""
        if not self.plane.locked:
            return None
        if self.config.frame == "paper" or self.shape == "round":
            return "points"
        return "rectangle" if self.shape == "rectangle" else "unknown"

    @property
    def locked(self) -> bool:
        return self.plane.locked

    @property
    def inliers(self) -> int:
        return self.plane.inliers

    @property
    def rms(self) -> float:
        return self.plane.rms

    @property
    def estimates(self) -> int:
        return self.plane.estimates

    @property
    def relocks(self) -> int:
        return self.plane.relocks

    @property
    def refines(self) -> int:
        return self.plane.refines

    @property
    def last_event(self) -> str | None:
        return self._event or self.plane.last_event

    @property
    def frame_version(self) -> int:
        """Bumped whenever T_SP changed (a new frame, None after a reset, rescaled with the map)."""
        return self._frame_version

    @property
    def hull_version(self) -> int:
        """Bumped whenever the hull or T_SP changed."""
        return self._hull_version

    def _changed(self, frame: bool, hull: bool) -> None:
        self._frame_version += frame
        self._hull_version += frame or hull

    # --- lifecycle -------------------------------------------------------------------------
    def _clear(self) -> None:
        self.shape: str | None = None  # None (undecided), "rectangle" or "round"
        self.rect: TableRectangle | None = None  # the published rectangle, in the plane frame (PlaneEstimator.T_SP)
        self.mosaic: PlaneMosaic | None = None
        self.evidence: EdgeEvidence | None = None
        self._T_SP: np.ndarray | None = None
        self._hull = np.zeros((0, 2))
        self._side: int | None = None  # the rectangle's side the user's edge is (P's +x)
        self._pending: np.ndarray | None = None  # a changed frame seen by the last fit, not yet taken
        self._last_view: np.ndarray | None = None
        self._frames_since_view = 0
        self._views_at_fit = 0
        self._frames_at_fit = 0
        self._frames = 0  # updates since the plane locked
        self._updates_with_hull = 0
        self._recent: list[TableRectangle] = []  # the last fits' rectangles, in the plane frame
        self._steady_memo: bool | None = None  # _steady() until the next fit (it reads only shape and _recent)
        self._event: str | None = None
        self.fits = 0
        self.frame_changes = 0

    def reset(self) -> None:
        self.plane.reset()
        self._clear()
        self._changed(frame=True, hull=True)

    def rescale(self, factor: float) -> None:
        """The map's units changed by `factor`: the table goes with it (a new T_SP, the hull scaled)."""
        self._changed(frame=True, hull=True)
        self.plane.rescale(factor)
        if self._marker_S is not None:
            self._marker_S = self._marker_S * factor
        if self.mosaic is not None:
            self.mosaic.rescale(factor)
        if self.rect is not None:
            r = self.rect
            self.rect = dataclasses.replace(r, centre=np.asarray(r.centre) * factor,
                                            half=(r.half[0] * factor, r.half[1] * factor))
        if self._T_SP is not None:
            self._T_SP = self._T_SP.copy()
            self._T_SP[:3, 3] *= factor
            self._hull = self._hull * factor
        self._pending = None
        self._last_view = None

    # --- per frame -------------------------------------------------------------------------
    def update(self, points_S: np.ndarray, camera_center_S: np.ndarray, prior=None, *,
               image: np.ndarray | Callable[[], np.ndarray] | None = None, K: np.ndarray | None = None, dist=None,
               T_SC: np.ndarray | None = None) -> PlaneUpdate:
        """One frame (see the class docstring); `image` may be a function giving it, called only for a
        frame that becomes a view of the mosaic (decoding a frame's colour is most of what it costs)."""
        upd = self._update(points_S, camera_center_S, prior, image=image, K=K, dist=dist, T_SC=T_SC)
        self._changed(frame=upd.frame_changed, hull=upd.hull_changed)
        return upd

    def _update(self, points_S: np.ndarray, camera_center_S: np.ndarray, prior, *,
                image: np.ndarray | Callable[[], np.ndarray] | None, K: np.ndarray | None, dist,
                T_SC: np.ndarray | None) -> PlaneUpdate:
        cfg = self.config
        was = self.plane.T_SP
        upd = self.plane.update(points_S, camera_center_S, prior)
        if cfg.frame == "paper":
            return upd
        corners = getattr(prior, "corners", None)
        if corners is not None:
            self._marker_S = np.asarray(corners, float).reshape(-1, 3)
        if not self.plane.locked:
            if was is not None:
                self._clear()
            return upd
        if upd.frame_changed and not (self.plane.last_event or "").startswith("refined"):
            # A new plane (locked, re-locked): what was seen of the old one says nothing about it.
            self._clear()
        self._event = None
        self._frames += 1
        viewed = False
        if image is not None and K is not None and T_SC is not None:
            viewed = self._add_view(image, K, dist if dist is not None else (0.0,) * 5, T_SC)
        before = (self.shape, None if self._T_SP is None else self._T_SP.copy(), self._hull.copy())
        if len(self.plane.hull) >= 3:
            self._updates_with_hull += 1
            every = cfg.fit_every_steady if self._steady() else cfg.fit_every
            new_views = 0 if self.mosaic is None else self.mosaic.views - self._views_at_fit
            slow = not self._steady() and self._frames - self._frames_at_fit >= cfg.fit_frames
            overdue = self.shape is None and self._frames >= cfg.decide_frames and \
                self._frames - self._frames_at_fit >= cfg.fit_every
            due = overdue or (self.mosaic is not None and viewed and (new_views >= every or slow)) \
                or (self.mosaic is None and (upd.hull_changed or self.shape is None))
            if due or upd.frame_changed:
                self._fit(np.asarray(camera_center_S, float).reshape(3))
                self._steady_memo = None
        frame_changed = upd.frame_changed and self.shape != "rectangle"
        hull_changed = upd.hull_changed and self.shape != "rectangle"
        if self.shape != before[0]:
            frame_changed = hull_changed = True
        elif self.shape == "rectangle":
            frame_changed |= before[1] is None or not np.array_equal(before[1], self._T_SP)
            hull_changed |= not np.array_equal(before[2], self._hull)
        return PlaneUpdate(upd.locked, frame_changed, hull_changed or frame_changed)

    def _steady(self) -> bool:
        if self._steady_memo is None:
            cfg = self.config
            self._steady_memo = self.shape is not None and len(self._recent) == cfg.decide_fits and all(
                _same_rect(r, self._recent[-1], cfg.agree, cfg.agree_deg) for r in self._recent)
        return self._steady_memo

    def _add_view(self, image, K, dist, T_SC) -> bool:
        cfg = self.config
        self._frames_since_view += 1
        T_SC = np.asarray(T_SC, float)
        if self._last_view is not None:
            moved = float(np.linalg.norm(T_SC[:3, 3] - self._last_view[:3, 3]))
            cos = (np.trace(self._last_view[:3, :3].T @ T_SC[:3, :3]) - 1.0) / 2.0
            turned = math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))
            if self._frames_since_view < cfg.view_every or (moved < cfg.view_move and turned < cfg.view_turn_deg):
                return False
        if self.mosaic is None:
            self.mosaic = PlaneMosaic(self.plane.T_SP, cfg.cell, cfg.extent, cfg.max_range, cfg.min_view_deg,
                                      keep_spread=cfg.photo_spread > 0.0)
        if callable(image):
            image = image()
        if not self.mosaic.add(image, np.asarray(K, float), dist, T_SC):
            return False
        self._last_view = T_SC.copy()
        self._frames_since_view = 0
        return True

    # --- the rectangle and the frame -------------------------------------------------------
    def _marker_in(self, T_SM: np.ndarray) -> np.ndarray | None:
        """The marker's outline grown by `marker_margin`, in plane frame M's (x, z), or None."""
        if self._marker_S is None:
            return None
        T = inv_se3(T_SM)
        c = (self._marker_S @ T[:3, :3].T + T[:3, 3])[:, [0, 2]]
        a = np.arange(8) * (math.pi / 4)
        ring = self.config.marker_margin * np.column_stack([np.cos(a), np.sin(a)])
        return (c[:, None, :] + ring[None, :, :]).reshape(-1, 2)

    def _not_table(self, T_SF: np.ndarray) -> np.ndarray | None:
        """The plane grid's occupied cells that the views say are not on the plane (flat indices), or
        None: where the mosaic's views disagree far more than they do over the table's cells."""
        cfg = self.config
        if self.mosaic is None or cfg.photo_spread <= 0.0:
            return None
        flat, centres = self.plane.occupied_cells()
        if len(flat) < 10:
            return None
        spread = self.mosaic.spread(_plane_map(T_SF, self.mosaic.T_SM, centres), self.plane.config.cell / 2,
                                    cfg.min_count)
        known = ~np.isnan(spread)
        if np.count_nonzero(known) < 10:
            return None
        ref = float(np.median(spread[known]))
        return flat[known & (spread > cfg.photo_spread * ref + cfg.photo_grey)]

    def _fit(self, cam_S: np.ndarray) -> None:
        cfg = self.config
        self.fits += 1
        T_SF = self.plane.T_SP
        T_SM = T_SF if self.mosaic is None else self.mosaic.T_SM
        core = self.plane.core_hull(drop=self._not_table(T_SF))
        hull_M = _plane_map(T_SF, T_SM, core if len(core) >= 3 else self.plane.hull)
        marker_M = self._marker_in(T_SM)
        if marker_M is not None:
            # The marker lies on the table, so the table holds it, with its border: a marker is a
            # sharp, straight-edged rectangle on the plane, and fitted to the few points of a young
            # map its edges were taken for the table's (report room 2001: a 0.09 m² "table" around a
            # 0.25 m marker, kept while the points grew to 1.0 m²). Grown by `marker_margin`, its
            # border lies farther inside the hull than an edge is looked for (`inside_tol`).
            hull_M = np.asarray(convex_hull(np.vstack([hull_M, marker_M])), float).reshape(-1, 2) \
                if len(hull_M) else marker_M
        self.evidence = EdgeEvidence()
        prior = None if self.rect is None else _rect_in(self.rect, T_SF, T_SM).angle
        # The whole range of orientations is searched while the table is new, then every few fits.
        rect_M = fit_rectangle(hull_M, self.mosaic, cfg, self.evidence, prior,
                               search=prior is None or self.fits % cfg.search_every == 1, marker_M=marker_M)
        self._frames_at_fit = self._frames
        if self.mosaic is not None:
            self._views_at_fit = self.mosaic.views
        if rect_M is None:
            return
        rect = _rect_in(rect_M, T_SM, T_SF)
        views = 0 if self.mosaic is None else self.mosaic.views
        self._recent = (self._recent + [rect])[-cfg.decide_fits:]
        if self.mosaic is None:
            fill = abs(polygon_area(self.plane.hull)) / max(4 * rect.half[0] * rect.half[1], 1e-12)
            is_rect = fill >= cfg.points_fill
            decided = self._updates_with_hull >= cfg.points_updates
        else:
            steady = len(self._recent) == cfg.decide_fits and all(
                _same_rect(r, rect, cfg.agree, cfg.agree_deg) for r in self._recent)
            edges = rect.edges_seen >= cfg.decide_edges or (rect.edges_seen >= 2 and views >= cfg.decide_views)
            cornered = rect.corners_like is None or rect.corners_like >= cfg.corners_like
            uncornered = len(self._recent) == cfg.decide_fits and all(
                r.corners_like is not None and r.corners_like < cfg.corners_like for r in self._recent)
            if self.shape == "rectangle":
                # Its users are seated by it: it stays one (corners that do not look like table top
                # then say a side is too far out, and later fits move it).
                is_rect, decided = True, True
            elif uncornered:
                is_rect, decided = False, True
            else:
                # Evidence, or else the deadline: most tables are rectangles, and a user must not wait
                # long for the shared area; a round one is told by its corners later.
                is_rect = cornered and ((edges and steady) or (views >= cfg.late_views and rect.edges_seen >= 2)
                                        or self._frames >= cfg.decide_frames)
                decided = is_rect
        if self.shape is None and not decided:
            return
        if not is_rect:
            if self.shape != "round":
                self.shape = "round"
                why = "its outline has no corners" if uncornered else "it is not a rectangle"
                self._event = f"{why}: the table frame is the paper's (a round table)"
                self.rect, self._T_SP, self._hull, self._side, self._pending = None, None, np.zeros((0, 2)), None, None
            return
        if self.shape != "rectangle":
            self._event = f"the table is a rectangle ({rect.edges_seen} edges seen): its frame is the rectangle's"
            self.shape = "rectangle"
            self._side = None
        merged = _merge(self.rect, rect, cfg.agree_deg)
        if merged is not None:
            self._take(merged, cam_S)

    def _take(self, rect: TableRectangle, cam_S: np.ndarray) -> None:
        """Make `rect` the table's unless it is no change (see the module docstring)."""
        cfg = self.config
        T_SF = self.plane.T_SP
        side = self._side
        if side is None or self._T_SP is None:
            # The side nearest the user: the camera's foot on the plane, against each side's line.
            cam = (inv_se3(T_SF) @ np.r_[cam_S, 1.0])[[0, 2]]
            d = [rect.extent(k) - float((cam - rect.centre) @ rect.normal(k)) for k in range(4)]
            side = int(np.argmin(np.abs(d))) if all(x > 0 for x in d) else int(np.argmin(d))
        else:
            # Keep the user's edge: the side whose normal is nearest the current x axis.
            x_F = (inv_se3(T_SF)[:3, :3] @ self._T_SP[:3, 0])[[0, 2]]
            side = int(np.argmax([float(rect.normal(k) @ x_F) for k in range(4)]))
        T_SP = _frame_of(rect, side, T_SF, cfg.anchor)
        depth, width = rect.extent(side), rect.extent(side + 1)
        if self._T_SP is not None and side == self._side:
            moved = float(np.linalg.norm(T_SP[:3, 3] - self._T_SP[:3, 3]))
            cos = float(np.clip(T_SP[:3, 0] @ self._T_SP[:3, 0], -1.0, 1.0))
            if moved < cfg.move and math.degrees(math.acos(cos)) < cfg.turn_deg:
                # No change of the frame; the sides may still have moved.
                self._pending = None
                hull = _outline(depth, width, cfg.anchor)
                if np.max(np.abs(hull - self._hull)) >= cfg.resize:
                    self._hull = hull
                    self.rect = rect
                return
            if self._pending is None or not (_same_frame(self._pending, T_SP, 2 * cfg.move, 2 * cfg.turn_deg)
                                             or self._grew(rect, T_SP)):
                self._pending = T_SP
                return
        self._pending = None
        if self._T_SP is not None:
            self.frame_changes += 1
            self._event = (f"table frame refined: the rectangle is {2 * depth:.2f} × {2 * width:.2f} "
                           f"({rect.edges_seen} edges seen)")
        self._T_SP, self._side, self.rect = T_SP, side, rect
        self._hull = _outline(depth, width, cfg.anchor)

    def _grew(self, rect: TableRectangle, T_SP: np.ndarray) -> bool:
        """Whether this fit, after one that also moved the frame, is the table seen growing: the two
        agree in orientation and this rectangle is larger than the one in use. A growing table moves
        its centre with every fit, so two fits in a row never give the same frame, and the rule that a
        change be seen twice kept the first rectangle while the points grew to four times its area
        (report room 2100: 0.44 m² kept to the end, points' hull 1.7 m²)."""
        cos = float(np.clip(T_SP[:3, 0] @ self._pending[:3, 0], -1.0, 1.0))
        if math.degrees(math.acos(cos)) >= 2 * self.config.turn_deg:
            return False
        return self.rect is None or rect.half[0] * rect.half[1] > self.rect.half[0] * self.rect.half[1]


def _merge(old: TableRectangle | None, new: TableRectangle, turn_deg: float) -> TableRectangle | None:
    """A fit, with what earlier fits saw: a side this fit did not find as an edge keeps the edge found
    before (or the points' extent, when they now reach farther), so one fit that misses an edge does
    not shrink the table. A fit turned more than `turn_deg` from the rectangle in use replaces it only
    with as many edges seen; else it is ignored (None)."""
    if old is None:
        return new
    d = (new.angle - old.angle + math.pi / 4) % (math.pi / 2) - math.pi / 4
    if abs(math.degrees(d)) >= turn_deg:
        return new if new.edges_seen >= old.edges_seen else None
    dist, seen = [], []
    for k in range(4):
        n = new.normal(k)
        j = int(np.argmax([float(n @ old.normal(i)) for i in range(4)]))
        e_new = float(new.centre @ n) + new.extent(k)
        e_old = float(old.centre @ old.normal(j)) + old.extent(j)
        if new.seen[k] or not old.seen[j]:
            dist.append(e_new)
            seen.append(new.seen[k])
        else:
            dist.append(max(e_old, e_new))
            seen.append(True)
    u, v = new.normal(0), new.normal(1)
    a, b = (dist[0] + dist[2]) / 2, (dist[1] + dist[3]) / 2
    centre = u * (dist[0] - dist[2]) / 2 + v * (dist[1] - dist[3]) / 2
    return dataclasses.replace(new, centre=centre, half=(a, b), seen=tuple(seen))


def _same_rect(a: TableRectangle, b: TableRectangle, tol: float, turn_deg: float) -> bool:
    """Two rectangles with the same orientation (within `turn_deg`, any multiple of 90° apart) whose
    sides lie within `tol` of each other."""
    d = (a.angle - b.angle + math.pi / 4) % (math.pi / 2) - math.pi / 4
    if abs(math.degrees(d)) > turn_deg:
        return False
    return all(min(abs(float(np.max(a.corners() @ b.normal(k)) - np.max(b.corners() @ b.normal(k)))), 1e9) <= tol
               for k in range(4))


def _same_frame(a: np.ndarray, b: np.ndarray, move: float, turn_deg: float) -> bool:
    cos = float(np.clip(a[:3, 0] @ b[:3, 0], -1.0, 1.0))
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])) < move and math.degrees(math.acos(cos)) < turn_deg


def _frame_of(rect: TableRectangle, side: int, T_SF: np.ndarray, anchor: str) -> np.ndarray:
    """T_SP of the rectangle: y the plane's normal, x the outward normal of `side`, origin at the
    rectangle's centre or at the middle of `side`."""
    n = rect.normal(side)
    o = np.asarray(rect.centre, float) + (rect.extent(side) * n if anchor == "front" else 0.0)
    x = np.array([n[0], 0.0, n[1]])
    y = np.array([0.0, 1.0, 0.0])
    T_FP = np.eye(4)
    T_FP[:3, :3] = np.column_stack([x, y, np.cross(x, y)])
    T_FP[:3, 3] = [o[0], 0.0, o[1]]
    return T_SF @ T_FP


def _outline(depth: float, width: float, anchor: str) -> np.ndarray:
    """The rectangle in its own frame P (x, z), counter-clockwise: half depth along x, half width along z."""
    x0, x1 = (-2 * depth, 0.0) if anchor == "front" else (-depth, depth)
    return np.array([[x0, -width], [x1, -width], [x1, width], [x0, width]])
