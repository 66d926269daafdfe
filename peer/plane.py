"""Plane estimation over time (paper, section "Plane Estimation"): estimate, lock, refine.

Each frame's 3-D points (SLAM map points seen in the frame, or rendered depth
back-projected with `--tracker groundtruth`) go through RANSAC + least squares
(`fit_plane`). The table frame T_SP is locked only once several consecutive estimates
agree, and after that it is the reference every other peer aligns to, so it must not
jitter: small disagreements are ignored; only a large change that persists over many
estimates (the map was re-scaled, the first lock caught the wrong plane) or a forced
re-estimate moves it.

As the map grows the locked plane is refitted on the inliers of all frames so far, in a
few discrete steps (each time they double) and only when the normal turns noticeably, so
the frame settles toward the true table instead of jittering with every frame.

The hull is the whole table, not one frame's view of it: the inliers of every frame are
accumulated in the locked table frame on a grid of cells, and the hull is taken over the
largest connected group of cells, so it grows as the camera sees more of the table while
stray coplanar points (where a wall crosses the table's height) stay out.

Which plane is the table:
* with a marker, the plane the marker lies on (`prior`, from its metric pose): its normal is
  the marker's, and its height along that normal the median of the map's points within
  `prior_band` of it, so the floor, a chair seat or a shelf never compete, and a map a percent
  off in scale (whose table is a centimetre from where the marker's metric pose puts it at
  1 m) keeps its points on it. The marker's normal is taken over a RANSAC fit of the points
  because it is the better one: from the homography it was 0.04-0.3° from the truth at 50-60°
  from frontal and 0.7° frontal (median, 8 tuning rooms), while a SLAM map's table points seen
  at a grazing 60° scattered 2-8° between frames (room 2204) and never settled on one plane;
* without one, the rule for a person at a table: among the planes a frame's points support
  (sequential RANSAC, up to `max_planes`), the nearest to the camera of those with at least
  `support_fraction` of the best one's support. Someone looking at a table from their seat
  or walking up to it sees the table nearer than the floor beneath it, and the larger
  support requirement keeps a box top from winning;
* either way a hull over `max_table_area` (6 m²) is no table: that plane is refused, its
  points are left out of later estimates, and the next best plane is locked.
Each (re)lock says why in `last_event`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from coplanar.shared.geometry import PlaneFit, convex_hull, fit_plane, plane_pose, points_to_table, polygon_area


@dataclass(frozen=True)
class PlaneConfig:
    threshold: float = 0.01  # RANSAC inlier distance (metres once scaled)
    min_points: int = 30  # fewer points in a frame: no estimate from it
    stable_estimates: int = 4  # consecutive agreeing estimates before the frame locks
    agree_deg: float = 2.0  # two estimates agree when their normals are this close ...
    agree_offset: float = 0.02  # ... and their planes this close along the normal
    relock_deg: float = 6.0  # after lock, a change this large ...
    relock_offset: float = 0.05  # ... or this far along the normal ...
    relock_estimates: int = 12  # ... sustained over this many estimates re-locks the frame
    check_every: int = 5  # after lock, run RANSAC (for the re-lock test) every this many frames
    cell: float = 0.02  # accumulation grid cell (table frame, x-z)
    link_cells: int = 1  # cells this close count as connected (raise for sparse map points)
    max_extent: float = 4.0  # ignore accumulated points farther than this from the origin
    refine_growth: float = 2.0  # refit the locked plane on all kept inliers each time they grow this much ...
    refine_min_deg: float = 0.3  # ... and move the frame only when the normal turns at least this far
    reservoir: int = 20000  # inlier points kept (uniform sample) for refits and re-hulling
    hull_change_area: float = 0.005  # publish a new hull when its area changes by this fraction ...
    hull_change_dist: float = 0.005  # ... or its bounding box by this much
    max_planes: int = 3  # planes looked for in one frame (no marker)
    support_fraction: float = 0.3  # of the best-supported plane's inliers, to be a candidate
    max_table_area: float = 6.0  # m²: a larger hull is not a table
    prior_band: float = 0.03  # with a marker, points within this of its plane are fitted
    prior_deg: float = 8.0  # and the fit must agree with the marker's normal this closely
    relock_farther: float = 0.10  # without a marker, never re-lock onto a plane this much farther away


@dataclass(frozen=True)
class PlaneUpdate:
    """What one frame changed: the frame locked/re-locked, the hull changed, or nothing."""

    locked: bool  # the table frame is locked (after this frame)
    frame_changed: bool  # T_SP was (re)locked this frame
    hull_changed: bool  # the hull differs enough from the last one reported


def _oriented(fit: PlaneFit, camera_center: np.ndarray) -> tuple[np.ndarray, float]:
    """Normal and offset with the normal pointing to the camera's side (as the table frame's y)."""
    n = np.asarray(fit.normal, dtype=float)
    d = float(fit.offset)
    if float(n @ camera_center) + d < 0.0:
        n, d = -n, -d
    return n, d


def _planes_agree(n1, d1, n2, d2, deg: float, offset: float, at: np.ndarray) -> bool:
    """Normals within `deg` and planes within `offset` of each other near the point `at`."""
    angle = math.degrees(math.acos(float(np.clip(n1 @ n2, -1.0, 1.0))))
    gap = abs(float(n1 @ at) + d1 - (float(n2 @ at) + d2))
    return angle <= deg and gap <= offset


class PlaneEstimator:
    """Estimate → lock → refine the table plane of one peer, and grow its hull."""

    def __init__(self, config: PlaneConfig | None = None, rng: np.random.Generator | None = None) -> None:
        self.config = config or PlaneConfig()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._prior = None  # the marker's plane the last frame came with (see update)
        # The search for further planes draws from its own stream, so the table's own fits and
        # the inlier reservoir see the same random numbers whether or not other planes are there.
        self._rng_others = np.random.default_rng(1)
        self.reset()

    def reset(self) -> None:
        """Forget the plane: the next frames estimate and lock a new one (a forced re-estimate)."""
        self.refused: list[tuple[np.ndarray, float]] = []  # planes found too large for a table
        self._clear_plane()

    def _clear_plane(self) -> None:
        self.T_SP: np.ndarray | None = None
        self.normal: np.ndarray | None = None  # locked plane in S: normal·x + offset = 0
        self.offset = 0.0
        self.rms = 0.0
        self.estimates = 0  # RANSAC estimates so far (for stats)
        self.relocks = 0
        self.refines = 0
        self._reservoir = np.zeros((0, 3))  # a uniform sample of every inlier since the lock, in S
        self._seen = 0  # inliers offered to the reservoir since the lock
        self._refit_at = 0  # _seen at the lock or the last refit
        self._candidates: list[tuple[np.ndarray, float, np.ndarray]] = []
        self._disagree = 0
        self._frames_since_check = 0
        # Accumulation grid over [-max_extent, max_extent]² of the table frame: per cell sum x, sum z, hits.
        self._half = int(math.ceil(self.config.max_extent / self.config.cell))
        self._size = 2 * self._half
        self._sums = np.zeros((self._size * self._size, 3))
        self._groups = None  # the table hull's cell groups while no cell is newly occupied (_label_cells)
        self._occupied_box: list[int] | None = None  # [row0, row1, col0, col1] (inclusive) of occupied cells
        self._sq_sum = 0.0
        self._hits = 0
        self.hull = np.zeros((0, 2))  # (M,2) x-z in the table frame, CCW
        self._reported_hull = np.zeros((0, 2))
        self.last_event: str | None = None  # why the frame was last (re)locked or refused

    def rescale(self, factor: float) -> None:
        """The map's units changed by `factor` (a marker calibration or its refinement): scale the
        locked plane, its kept inliers and the hull with it, rather than starting over, so a
        refinement of a percent does not throw away the table seen so far. Candidates not yet
        locked are in the old units: they start over."""
        self._candidates.clear()
        self.refused = [(n, d * factor) for n, d in self.refused]
        if self.T_SP is None:
            return
        self.T_SP = self.T_SP.copy()
        self.T_SP[:3, 3] *= factor
        self.offset *= factor
        kept = self._reservoir * factor
        self._clear_hull()
        self._reservoir = kept
        self._add_to_grid(kept)
        self.hull = self._table_hull()
        self._reported_hull = self.hull.copy()
        self.last_event = f"rescaled by {factor:.4f} with the map"

    @property
    def locked(self) -> bool:
        return self.T_SP is not None

    @property
    def inliers(self) -> int:
        """Accumulated inlier points behind the hull."""
        return self._hits

    def update(self, points_S: np.ndarray, camera_center_S: np.ndarray, prior=None) -> PlaneUpdate:
        """Feed one frame's 3-D points (SLAM frame) and camera centre; returns what changed.

        `prior` (with `.normal`, `.offset`: the marker's plane in S, normal toward the camera)
        makes the table the plane the marker lies on."""
        cfg = self.config
        pts = np.asarray(points_S, dtype=float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        cam = np.asarray(camera_center_S, dtype=float).reshape(3)
        self._prior = prior
        if len(pts) < cfg.min_points:
            return PlaneUpdate(self.locked, False, False)
        if not self.locked:
            return self._try_lock(pts, cam)
        if prior is not None and not self._agrees_with_prior(self.normal, self.offset, prior):
            # A marker seen after the lock (or better than before) says the table is elsewhere.
            self._clear_plane()
            self.relocks += 1
            self.last_event = "relocked: the locked plane is not the one the marker lies on"
            return self._try_lock(pts, cam)
        frame_changed = False
        self._frames_since_check += 1
        # With a marker the plane is the marker's (checked above): no RANSAC to second-guess it.
        if self._prior is None and self._frames_since_check >= cfg.check_every:
            self._frames_since_check = 0
            frame_changed = self._check_relock(pts, cam)
        hull_changed = self._accumulate(pts) or frame_changed
        if hull_changed and len(self.hull) >= 3 and polygon_area(self.hull) > cfg.max_table_area:
            area = polygon_area(self.hull)
            self.refused.append((self.normal.copy(), self.offset))
            self._clear_plane()
            self.last_event = (f"refused: the plane grew to {area:.1f} m², too large for a table "
                               f"(over {cfg.max_table_area:g} m²); looking for another")
            return PlaneUpdate(False, True, True)
        if not frame_changed and self._seen >= cfg.refine_growth * max(self._refit_at, 1):
            if self._refine():
                frame_changed = hull_changed = True
        return PlaneUpdate(True, frame_changed, hull_changed)

    # --- estimate and lock ---------------------------------------------------------------
    def _agrees_with_prior(self, n: np.ndarray, d: float, prior) -> bool:
        cfg = self.config
        pn = np.asarray(prior.normal, float)
        angle = math.degrees(math.acos(float(np.clip(abs(n @ pn), -1.0, 1.0))))
        at = -float(prior.offset) * pn  # the prior plane's point nearest S's origin
        centre = getattr(prior, "centre", None)
        if centre is not None:
            at = np.asarray(centre, float)
        return angle <= cfg.prior_deg and abs(float(n @ at) + d) <= cfg.prior_band

    def _estimate(self, pts: np.ndarray, cam: np.ndarray) -> tuple[PlaneFit, np.ndarray, float] | None:
        """The table's plane in this frame's points (see the module docstring for the rule)."""
        cfg = self.config
        prior = self._prior
        keep = np.ones(len(pts), bool)
        for rn, rd in self.refused:
            keep &= np.abs(pts @ rn + rd) > 2.0 * cfg.threshold
        if prior is not None:
            pn = np.asarray(prior.normal, float)
            keep &= np.abs(pts @ pn + float(prior.offset)) <= cfg.prior_band
        cand = pts[keep]
        best = None
        for k in range(1 if prior is not None else cfg.max_planes):
            if len(cand) < cfg.min_points:
                break
            try:
                fit = fit_plane(cand, threshold=cfg.threshold, rng=self.rng if k == 0 else self._rng_others,
                                normal_near=None if prior is None else (prior.normal, cfg.prior_deg))
            except ValueError:
                break
            count = int(np.count_nonzero(fit.inliers))
            if count < cfg.min_points:
                break
            n, d = _oriented(fit, cam)
            if prior is not None and not self._agrees_with_prior(n, d, prior):
                break
            distance = abs(float(n @ cam) + d)
            if best is None:
                best = (fit, n, d, count, distance)
            elif count >= cfg.support_fraction * best[3] and distance < best[4]:
                best = (fit, n, d, max(count, best[3]), distance)
            # The next plane: what this one does not explain.
            cand = cand[~fit.inliers]
        if best is None:
            return None
        fit, n, d = best[0], best[1], best[2]
        # The inlier mask of the chosen plane over all of this frame's points.
        dist = np.abs(pts @ np.asarray(fit.normal, float) + float(fit.offset))
        fit = PlaneFit(np.asarray(fit.normal, float), float(fit.offset), dist <= cfg.threshold, fit.rms)
        if int(np.count_nonzero(fit.inliers)) < cfg.min_points:
            return None
        self.estimates += 1
        return fit, n, d

    def _marker_fit(self, pts: np.ndarray) -> PlaneFit | None:
        """The marker's plane at the height of the map's points on it (see the module docstring),
        or None when fewer than `min_points` of them are within `prior_band` of it."""
        cfg = self.config
        n = np.asarray(self._prior.normal, float)
        d = float(self._prior.offset)
        dist = pts @ n + d
        band = np.abs(dist) <= cfg.prior_band
        if np.count_nonzero(band) < cfg.min_points:
            return None
        # The band's median, then the median of the points within the inlier distance of it.
        d -= float(np.median(dist[band]))
        dist = pts @ n + d
        inl = np.abs(dist) <= cfg.threshold
        if np.count_nonzero(inl) < cfg.min_points:
            return None
        d -= float(np.median(dist[inl]))
        dist = pts @ n + d
        inl = np.abs(dist) <= cfg.threshold
        if np.count_nonzero(inl) < cfg.min_points:
            return None
        return PlaneFit(n, d, inl, float(np.sqrt(np.mean(dist[inl] ** 2))))

    def _try_lock(self, pts: np.ndarray, cam: np.ndarray) -> PlaneUpdate:
        cfg = self.config
        if self._prior is not None:
            # The marker says which plane and how it is turned: one frame with enough of the
            # map's points on it locks it.
            fit = self._marker_fit(pts)
            if fit is None:
                return PlaneUpdate(False, False, False)
            self.estimates += 1
            self._lock(fit, pts, cam, fit.normal, fit.offset)
            self._accumulate(pts)
            distance = abs(float(self.normal @ cam) + self.offset)
            self.last_event = (f"locked on the marker's plane, {int(np.count_nonzero(fit.inliers))} map points "
                               f"on it, {distance:.2f} from the camera")
            return PlaneUpdate(True, True, True)
        est = self._estimate(pts, cam)
        if est is None:
            return PlaneUpdate(False, False, False)
        fit, n, d = est
        centroid = pts[fit.inliers].mean(axis=0)
        if self._candidates:
            ln, ld, _ = self._candidates[-1]
            if not _planes_agree(n, d, ln, ld, cfg.agree_deg, cfg.agree_offset, centroid):
                self._candidates.clear()
        self._candidates.append((n, d, centroid))
        if len(self._candidates) < cfg.stable_estimates:
            return PlaneUpdate(False, False, False)
        self._lock(fit, pts, cam, n, d)
        self._accumulate(pts)
        distance = abs(float(n @ cam) + d)
        if self._prior is not None:
            self.last_event = f"locked on the marker's plane, {distance:.2f} from the camera"
        else:
            self.last_event = f"locked on the nearest well-supported plane, {distance:.2f} from the camera"
        return PlaneUpdate(True, True, True)

    def _lock(self, fit: PlaneFit, pts: np.ndarray, cam: np.ndarray, n: np.ndarray, d: float) -> None:
        self.T_SP = np.asarray(plane_pose(fit, pts, cam), dtype=float)
        # The frame's y axis is the normal toward the camera; keep the plane equation consistent with it.
        self.normal = self.T_SP[:3, 1].copy()
        self.offset = -float(self.normal @ self.T_SP[:3, 3])
        self.rms = float(fit.rms)
        self._candidates.clear()
        self._disagree = 0
        self._frames_since_check = 0
        self._clear_hull()
        self._reservoir = np.zeros((0, 3))
        self._seen = 0
        self._refit_at = 0

    def _clear_hull(self) -> None:
        self._sums[:] = 0.0
        self._groups = None
        self._occupied_box = None
        self._sq_sum = 0.0
        self._hits = 0
        self.hull = np.zeros((0, 2))
        self._reported_hull = np.zeros((0, 2))

    def _refine(self) -> bool:
        """Refit the locked plane on the kept inliers of all frames so far (the map has grown).

        Hysteresis: this runs only when the inliers have grown by `refine_growth` since the
        last fit, so a session sees a handful of refits, and it moves the frame only when the
        normal turned by `refine_min_deg` or more. The origin and x axis are kept, projected
        onto the refitted plane, so the table does not jump, it only settles.
        """
        cfg = self.config
        self._refit_at = self._seen
        if self._prior is not None:
            # On the marker's plane: its (latest) normal, at the kept points' height.
            fit = self._marker_fit(self._reservoir)
            if fit is None:
                return False
        else:
            try:
                fit = fit_plane(self._reservoir, threshold=cfg.threshold, rng=self.rng)
            except ValueError:
                return False
        n = np.asarray(fit.normal, dtype=float)
        d = float(fit.offset)
        if n @ self.normal < 0:
            n, d = -n, -d
        angle = math.degrees(math.acos(float(np.clip(n @ self.normal, -1.0, 1.0))))
        o = self.T_SP[:3, 3]
        lift = abs(float(n @ o) + d)  # how far the refitted plane is from the frame's origin
        if self._prior is not None:
            if angle < cfg.refine_min_deg and lift < cfg.hull_change_dist:
                return False
        elif angle < cfg.refine_min_deg or angle > cfg.relock_deg:
            return False
        o = o - (n @ o + d) * n
        x = self.T_SP[:3, 0] - (self.T_SP[:3, 0] @ n) * n
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, n, np.cross(x, n)])
        T[:3, 3] = o
        self.T_SP, self.normal, self.offset = T, n, d
        self.refines += 1
        self.last_event = (f"refined on {len(self._reservoir)} kept points: the normal turned {angle:.1f}°, "
                           f"the plane moved {lift * 100:.1f} cm")
        # Re-hull every kept inlier in the refitted frame.
        kept = self._reservoir
        self._clear_hull()
        self._add_to_grid(kept)
        self.hull = self._table_hull()
        self._reported_hull = self.hull.copy()
        return True

    def _check_relock(self, pts: np.ndarray, cam: np.ndarray) -> bool:
        cfg = self.config
        est = self._estimate(pts, cam)
        if est is None:
            return False
        fit, n, d = est
        centroid = pts[fit.inliers].mean(axis=0)
        if _planes_agree(n, d, self.normal, self.offset, cfg.relock_deg, cfg.relock_offset, centroid):
            self._disagree = 0
            return False
        if self._prior is None:
            # The table is the nearest well-supported plane: a plane farther from the camera than
            # the locked one (the floor, while an orbit looks past the table) is no reason to move.
            if abs(float(n @ cam) + d) > abs(float(self.normal @ cam) + self.offset) + cfg.relock_farther:
                return False
        self._disagree += 1
        if self._disagree < cfg.relock_estimates:
            return False
        self._lock(fit, pts, cam, n, d)
        self.relocks += 1
        self.last_event = f"relocked: {cfg.relock_estimates} estimates in a row disagreed with the locked plane"
        return True

    # --- hull ----------------------------------------------------------------------------
    def _accumulate(self, pts: np.ndarray) -> bool:
        if not self._add_to_grid(pts, keep=True):
            return False
        self.hull = self._table_hull()
        if self._hull_differs(self.hull, self._reported_hull):
            self._reported_hull = self.hull.copy()
            return True
        return False

    def _add_to_grid(self, pts: np.ndarray, keep: bool = False) -> bool:
        """Add the points within the inlier band to the grid (and, with keep, to the reservoir)."""
        cfg = self.config
        dist = pts @ self.normal + self.offset
        mask = np.abs(dist) <= cfg.threshold
        if not np.any(mask):
            return False
        local = points_to_table(self.T_SP, pts[mask])
        xz = local[:, [0, 2]]
        cells = np.floor(xz / cfg.cell).astype(np.int64) + self._half
        near = np.all((cells >= 0) & (cells < self._size), axis=1)
        if keep:
            self._keep(pts[mask][near])
        xz, cells = xz[near], cells[near]
        if not len(xz):
            return False
        self._sq_sum += float(np.sum(dist[mask][near] ** 2))
        flat = cells[:, 0] * self._size + cells[:, 1]
        if self._groups is not None and not np.all(self._sums[flat, 2] > 0):
            self._groups = None  # a cell newly occupied: the groups may have changed
        lo, hi = cells.min(axis=0), cells.max(axis=0)
        b = self._occupied_box
        self._occupied_box = [int(lo[0]), int(hi[0]), int(lo[1]), int(hi[1])] if b is None else \
            [min(b[0], int(lo[0])), max(b[1], int(hi[0])), min(b[2], int(lo[1])), max(b[3], int(hi[1]))]
        # One column at a time: numpy's fast path for 1-D add.at, the same sums in the same order.
        np.add.at(self._sums[:, 0], flat, xz[:, 0])
        np.add.at(self._sums[:, 1], flat, xz[:, 1])
        np.add.at(self._sums[:, 2], flat, 1.0)
        self._hits += len(xz)
        self.rms = math.sqrt(self._sq_sum / self._hits)
        return True

    def _keep(self, pts: np.ndarray) -> None:
        """Reservoir sampling: every inlier since the lock is equally likely to be kept."""
        cap = self.config.reservoir
        k = len(pts)
        room = max(0, cap - len(self._reservoir))
        if room:
            self._reservoir = np.vstack([self._reservoir, pts[:room]])
        rest = pts[room:]
        if len(rest):
            index = self._seen + room + np.arange(len(rest))
            take = self.rng.random(len(rest)) < cap / (index + 1.0)
            slots = self.rng.integers(0, cap, int(np.count_nonzero(take)))
            self._reservoir[slots] = rest[take]
        self._seen += k

    def _table_hull(self) -> np.ndarray:
        """Convex hull of the largest connected group of occupied cells (cell means as points)."""
        return self._group_hull(0.0, self.config.link_cells)

    def core_hull(self, min_fraction: float = 0.05, link_cells: int | None = None,
                  drop: np.ndarray | None = None) -> np.ndarray:
        """The hull of the table's well-seen part: cells holding at least `min_fraction` of the median
        cell's points, linked across at most `link_cells` (default: the configured linking), so that a
        few stray points near the plane beside the table (a mistriangulated map point) do not pull it
        out (for the table's rectangle).

        The linking must be the configured one: a SLAM map's points are sparse (plane config for
        "slam": 5 cm cells linked across 3), and linked across one cell the largest group of them was
        often only the textured patch around the marker. A rectangle fitted to that (generalization
        tuning room 1007, walk-up) was 0.31 m² for a 1.28 m² table whose points' hull was 0.85 m².

        `drop`: flat indices of occupied cells known not to be table (see `occupied_cells`), left out."""
        return self._group_hull(min_fraction, self.config.link_cells if link_cells is None else link_cells, drop)

    def occupied_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """The grid's occupied cells: their flat indices and their centres (x, z) in the table frame."""
        flat = np.flatnonzero(self._sums[:, 2] > 0)
        ij = np.column_stack([flat // self._size, flat % self._size]) - self._half
        return flat, (ij + 0.5) * self.config.cell

    def _group_hull(self, min_fraction: float, link_cells: int, drop: np.ndarray | None = None) -> np.ndarray:
        sums = self._sums.reshape(self._size, self._size, 3)
        dropping = drop is not None and len(drop) > 0
        if dropping:
            # Cells found not to be table (their flat indices) are left out before the grouping, so
            # that they neither hold hull vertices nor link other cells to the table.
            sums = sums.copy()
            sums.reshape(-1, 3)[drop] = 0.0
        if dropping or min_fraction > 0.0:
            groups = self._label_cells(sums, min_fraction, link_cells)
        else:
            # Which cells are occupied changes far less often than their counts (every frame adds
            # points to cells already seen): the labelling is kept until a cell is newly occupied.
            if self._groups is None or self._groups[0] != link_cells:
                self._groups = (link_cells, self._label_cells(sums, 0.0, link_cells))
            groups = self._groups[1]
        if groups is None:
            return np.zeros((0, 2))
        box, grid, labels, count, outline = groups
        vals = sums[box]
        if count > 1:
            weight = np.bincount(labels.ravel(), weights=vals[:, :, 2].ravel(), minlength=count + 1)
            weight[0] = 0.0
            label = int(np.argmax(weight))
            keep = labels == label
            if np.count_nonzero(keep) < 3:
                return np.zeros((0, 2))
            edge = keep & ~_eroded(keep)
        else:
            if count == 0 or np.count_nonzero(grid) < 3:
                return np.zeros((0, 2))
            edge = outline
        # Only the group's outer cells can hold hull vertices: a cell whose eight neighbours are all in
        # the group has a cell mean in each quadrant around any point of it, so its own mean lies in
        # their hull. The hull of the outer cells' means is the hull of all of them.
        kept = vals[edge]
        means = kept[:, :2] / kept[:, 2:3]
        hull = np.asarray(convex_hull(means), dtype=float).reshape(-1, 2)
        if len(hull) < 3 or polygon_area(hull) <= 0.0:
            return np.zeros((0, 2))
        return hull

    def _label_cells(self, sums: np.ndarray, min_fraction: float, link_cells: int):
        """The occupied cells' groups in their bounding box: (box, occupied, labels, count, the outer
        cells of the group when there is one), or None without any occupied cell."""
        if self._occupied_box is None:
            return None
        # Only the occupied cells' bounding box (kept as cells are added) is looked at.
        r0, r1, c0, c1 = self._occupied_box
        counts = sums[r0:r1 + 1, c0:c1 + 1, 2]
        occupied = counts > 0
        if min_fraction > 0.0 and occupied.any():
            occupied &= counts >= min_fraction * float(np.median(counts[occupied]))
        rows = np.flatnonzero(occupied.any(axis=1))
        cols = np.flatnonzero(occupied.any(axis=0))
        if not len(rows):
            return None
        grid = occupied[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        box = (slice(r0 + rows[0], r0 + rows[-1] + 1), slice(c0 + cols[0], c0 + cols[-1] + 1))
        labels, count = _label(grid, link_cells)
        return box, grid, labels, count, (grid & ~_eroded(grid)) if count <= 1 else None

    def _hull_differs(self, a: np.ndarray, b: np.ndarray) -> bool:
        if len(a) < 3:
            return False
        if len(b) < 3:
            return True
        area_a, area_b = polygon_area(a), polygon_area(b)
        if abs(area_a - area_b) > self.config.hull_change_area * max(area_b, 1e-12):
            return True
        box = np.concatenate([a.min(axis=0) - b.min(axis=0), a.max(axis=0) - b.max(axis=0)])
        return bool(np.max(np.abs(box)) > self.config.hull_change_dist)


def _eroded(mask: np.ndarray) -> np.ndarray:
    """Cells of `mask` whose eight neighbours are all in it (outside the array counts as not)."""
    out = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                    borderValue=0)
    return out.astype(bool)


def _label(grid: np.ndarray, link_cells: int) -> tuple[np.ndarray, int]:
    """Groups of the cells of `grid` linked across at most `link_cells` (8-connected once dilated by
    that many), numbered from 1 in the order their first cell comes row by row (as scipy.ndimage.label
    numbers them: the largest group's ties go to the first); 0 outside `grid`."""
    linked = grid.astype(np.uint8)
    if link_cells > 0:
        linked = cv2.dilate(np.pad(linked, link_cells), np.ones((3, 3), np.uint8), iterations=link_cells,
                            borderType=cv2.BORDER_CONSTANT, borderValue=0)
        linked = linked[link_cells:-link_cells, link_cells:-link_cells]
    n, labels = cv2.connectedComponents(np.ascontiguousarray(linked), connectivity=8, ltype=cv2.CV_32S)
    if n > 2:
        found, first = np.unique(labels.ravel(), return_index=True)
        order = np.argsort(first[found > 0], kind="stable")
        number = np.zeros(n, np.int32)
        number[found[found > 0][order]] = np.arange(1, len(order) + 1, dtype=np.int32)
        labels = number[labels]
    return np.where(grid, labels, 0), n - 1
