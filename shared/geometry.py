"""The geometry core of coplanar: SE(3), table planes, hulls, polygon intersection, seats.

Pure numpy, no I/O, no clock: every function here is deterministic given its inputs.

Frames (PROTOCOL.md, "Frames and units")
-----------------------------------------
- ``C``  camera frame, OpenCV convention (x right, y down, z forward).
- ``S``  a device's own SLAM frame (its first keyframe).
- ``P``  the table frame (paper, "Plane Estimation"): origin at the centroid of the plane's
  inlier points, y = plane normal toward the camera side, x = the vector from the origin to
  the camera centre projected onto the plane and normalised, z = x × y (right-handed).
- ``P'`` the shared frame: ``P`` rotated about its own y axis by the seat angle θ.
  Everything that crosses the network is expressed in ``P'``.

Names: ``T_AB`` is the pose of frame B in frame A (it maps B coordinates to A coordinates),
so ``T_SC`` is the camera pose from SLAM and ``T_SP`` the table pose in the SLAM frame.
Quaternions are ``[qx, qy, qz, qw]`` (Hamilton, TUM / ROS order), canonicalised to ``qw >= 0``.

Paper equations (section "Coordination Server")
-----------------------------------------------
- eq. 3: ``T_PS = inv(T_SP)``
- eq. 4: ``T_PC = T_PS · T_SC``        the camera relative to its own table
- eq. 5: ``T_{S_B C_A} = T_{S_B P_B} · T_{P C_A}``   the avatar of A in B's SLAM frame
- eq. 6: ``θ = 360° / N × i``          the seat angle of user i in collaboration mode

Sign convention of the seat rotation
------------------------------------
``table_to_shared(θ) = se3(rot_y(θ), 0)`` with ``rot_y`` the right-handed rotation about +y, so
``p_P' = rot_y(θ) · p_P``: the table's +x axis maps to ``(cos θ, 0, -sin θ)`` in ``P'``.
A camera that sat on the +x axis of its own table (where the table frame puts it when the plane
is estimated) therefore appears in ``P'`` at azimuth θ, where the azimuth of a point is
``atan2(-z, x)``, the angle of a right-handed turn about +y away from +x. Peer j maps a pose out of
``P'`` with ``inv(table_to_shared(θ_j))``, so peer i's camera shows up around j's table at
``θ_i - θ_j = 360°/N · (i - j)``: opposite sides for N = 2, as in the paper's figure of
Collaboration Mode. Hulls travel as (x, z) pairs of the points (x, 0, z);
``hull_to_shared`` applies the same rotation to them, which keeps their counter-clockwise order
(a rotation has determinant +1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "MODES",
    "PlaneFit",
    "avatar_in_slam",
    "camera_in_shared",
    "camera_matrix",
    "compose",
    "convex_hull",
    "convex_iou",
    "fit_plane",
    "from_pq",
    "hull_from_shared",
    "hull_to_shared",
    "inside_convex",
    "intersect_convex",
    "inv_se3",
    "plane_pose",
    "points_to_table",
    "polygon_area",
    "quat_to_rot",
    "rot_to_quat",
    "rot_y",
    "rotation_about",
    "seat_angle",
    "se3",
    "table_to_shared",
    "to_pq",
    "transform_points",
]

# The paper's two ways of seating users (eq. 6); the protocol's Pose carries one of them.
MODES = ("classroom", "collaboration")


# ---------------------------------------------------------------------------------------------
# input checks


def _array(x, shape: tuple, name: str) -> np.ndarray:
    """``x`` as a finite float64 array of ``shape``, else ValueError.

    In ``shape`` None is any length, and a leading ``...`` any number of leading dimensions (a stack).
    """
    a = np.asarray(x, dtype=np.float64)
    stacked = len(shape) > 0 and shape[0] is Ellipsis
    dims = shape[1:] if stacked else shape
    tail = a.shape[a.ndim - len(dims):] if a.ndim >= len(dims) else None
    if (tail is None or (not stacked and a.ndim != len(dims))
            or any(s is not None and s != d for s, d in zip(dims, tail, strict=True))):
        want = "(" + ", ".join("..." if s is Ellipsis else "N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains a non-finite value (nan or inf)")
    return a


# ---------------------------------------------------------------------------------------------
# SE(3)


def se3(R, t) -> np.ndarray:
    """The 4×4 homogeneous transform with rotation ``R`` (3×3) and translation ``t`` (3,)."""
    T = np.eye(4)
    T[:3, :3] = _array(R, (3, 3), "R")
    T[:3, 3] = _array(t, (3,), "t")
    return T


def inv_se3(T) -> np.ndarray:
    """The inverse of a rigid transform (4, 4), or of each one of a stack (..., 4, 4).

    Uses Rᵀ instead of a general matrix inverse.
    """
    T = _array(T, (..., 4, 4), "T")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def compose(*Ts) -> np.ndarray:
    """The product ``Ts[0] · Ts[1] · …`` (left to right); the identity for no arguments."""
    out = np.eye(4)
    for i, T in enumerate(Ts):
        out = out @ _array(T, (4, 4), f"transform {i}")
    return out


def transform_points(T, pts) -> np.ndarray:
    """Apply the 4×4 transform ``T`` to the (N, 3) points ``pts``."""
    T = _array(T, (4, 4), "T")
    pts = _array(pts, (None, 3), "points")
    return pts @ T[:3, :3].T + T[:3, 3]


def quat_to_rot(q) -> np.ndarray:
    """The rotation matrix of the quaternion ``[qx, qy, qz, qw]`` (normalised first)."""
    q = _array(q, (4,), "quaternion")
    n = float(np.linalg.norm(q))
    if n < 1e-12:
        raise ValueError("quaternion has zero norm and describes no rotation")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R) -> np.ndarray:
    """The unit quaternion ``[qx, qy, qz, qw]`` of rotation ``R``, with ``qw >= 0``.

    Shepperd's method: the square root is taken of the largest of 1 + trace and the
    1 + 2·R_ii - trace terms, so it never divides by a small number (the trace-only formula
    loses all precision near 180° rotations).
    """
    R = _array(R, (3, 3), "R")
    # Loose enough for float32 round trips, tight enough to catch a scaled (Sim3) or mirrored block,
    # whose "quaternion" would silently be a different rotation.
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-3 or np.linalg.det(R) < 0:
        raise ValueError("R is not a rotation matrix (not orthonormal with determinant +1)")
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    k = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4])
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q = np.array([s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s])
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 - R[0, 0] + R[1, 1] - R[2, 2], 0.0))
        q = np.array([(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s])
    else:
        s = 2.0 * math.sqrt(max(1.0 - R[0, 0] - R[1, 1] + R[2, 2], 0.0))
        q = np.array([(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    elif q[3] == 0.0:
        # q and -q are the same 180° rotation; pick the one whose first non-zero component is
        # positive so the wire value does not depend on rounding in the branch above.
        nz = np.flatnonzero(q)
        if q[nz[0]] < 0:
            q = -q
    return q


def from_pq(p, q) -> np.ndarray:
    """The 4×4 pose of position ``p`` (3,) and quaternion ``q`` = [qx, qy, qz, qw]."""
    return se3(quat_to_rot(q), p)


def to_pq(T) -> tuple[np.ndarray, np.ndarray]:
    """``(p (3,), q (4,))`` of a 4×4 pose, the quaternion with ``qw >= 0``."""
    T = _array(T, (4, 4), "T")
    return T[:3, 3].copy(), rot_to_quat(T[:3, :3])


def rotation_about(axis, angle_rad: float) -> np.ndarray:
    """The right-handed rotation by ``angle_rad`` about ``axis`` (Rodrigues' formula)."""
    a = _array(axis, (3,), "axis")
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise ValueError("rotation axis has zero length")
    x, y, z = a / n
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)


def rot_y(angle_rad: float) -> np.ndarray:
    """The right-handed rotation about +y: +x turns toward -z for a positive angle."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def camera_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The pinhole intrinsic matrix K (3×3) of focal lengths and principal point, in pixels."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


# ---------------------------------------------------------------------------------------------
# plane estimation (paper, "Plane Estimation")


@dataclass(frozen=True)
class PlaneFit:
    """A plane ``normal · x + offset = 0`` fitted to points, with its inlier mask.

    ``inliers`` are exactly the points within the fit threshold of the returned plane, and
    ``rms`` is the root-mean-square point-to-plane distance of those inliers.
    """

    normal: np.ndarray
    offset: float
    inliers: np.ndarray
    rms: float


def _rng(rng) -> np.random.Generator:
    # None means a fixed seed: a replayed recording must estimate the same table every time.
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(0 if rng is None else rng)


def _svd_plane(pts: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Least-squares plane through ``pts``: the right singular vector of the smallest singular value.

    None when the points are collinear, where that vector is not determined.
    """
    c = pts.mean(axis=0)
    _, sv, vt = np.linalg.svd(pts - c, full_matrices=False)
    if sv[0] == 0.0 or sv[1] <= 1e-10 * sv[0]:
        return None
    n = vt[2]
    # A fixed sign (largest component positive) keeps the fit deterministic; plane_pose turns
    # the normal toward the camera anyway.
    if n[np.argmax(np.abs(n))] < 0:
        n = -n
    return n, float(-n @ c)


def _required_iterations(n_inliers: int, n_points: int, confidence: float) -> float:
    """RANSAC's N = log(1 - conf) / log(1 - w³) for inlier ratio w."""
    w = n_inliers / n_points
    p_good = w**3
    if p_good >= 1.0:
        return 1.0
    if p_good <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log1p(-p_good)


def fit_plane(
    points,
    threshold: float = 0.01,
    confidence: float = 0.999,
    max_iterations: int = 2000,
    rng=None,
    normal_near=None,
) -> PlaneFit:
    """Fit a plane to (N, 3) ``points`` with RANSAC, then refit it by least squares.

    RANSAC draws triples in vectorised batches; the number of triples needed is recomputed from
    the best consensus so far, ``log(1 - confidence) / log(1 - w³)``, capped at ``max_iterations``.
    The consensus set is then refit by SVD (normal = singular vector of the smallest singular value
    of the centred inliers, through their centroid) and the inliers recomputed, repeated until the
    inlier set stops changing. ``threshold`` is a point-to-plane distance in the points' units.
    ``rng`` is a ``np.random.Generator``, a seed, or None (seed 0). ``normal_near`` = (normal,
    degrees) keeps only hypotheses whose normal is that close to the given one: when the plane's
    orientation is known (a marker lies on it), a plane crossing the points at a steep angle must
    not win on their scatter. Raises ValueError when fewer than 3 non-collinear points are given,
    or when no hypothesis is near ``normal_near``.
    """
    pts = _array(points, (None, 3), "points")
    if not threshold > 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be at least 1, got {max_iterations}")
    n = len(pts)
    if n < 3:
        raise ValueError(f"a plane needs at least 3 points, got {n}")
    # Work about the centroid so SLAM coordinates far from the origin do not cost precision.
    centre = pts.mean(axis=0)
    q = pts - centre
    if _svd_plane(q) is None:
        raise ValueError("the points are collinear (or identical) and do not define a plane")
    scale = float(np.max(np.linalg.norm(q, axis=1)))
    gen = _rng(rng)
    if normal_near is not None:
        near_n = np.asarray(normal_near[0], dtype=np.float64)
        near_n = near_n / np.linalg.norm(near_n)
        near_cos = math.cos(math.radians(float(normal_near[1])))

    # Distances are computed for a whole batch of hypotheses at once: (N, B) floats, kept small.
    batch_cap = int(max(4, min(512, 2_000_000 // n)))
    best_count, best_cost = -1, math.inf
    best_n, best_d = None, 0.0
    needed = math.inf
    drawn = 0
    while drawn < min(needed, max_iterations):
        # Until a consensus is known, batches of 64 triples: enough for 40 % outliers at 0.999
        # confidence (28 needed), and cheap when the data are clean. Then what is still needed.
        want = 64 if best_n is None else max(8, math.ceil(needed) - drawn)
        b = int(min(batch_cap, max_iterations - drawn, want))
        idx = gen.integers(0, n, size=(b, 3))
        drawn += b
        a0, a1, a2 = q[idx[:, 0]], q[idx[:, 1]], q[idx[:, 2]]
        normals = np.cross(a1 - a0, a2 - a0)
        norms = np.linalg.norm(normals, axis=1)
        # Nearly collinear triples give a normal dominated by rounding: discard them.
        ok = norms > 1e-9 * scale * scale
        if normal_near is not None:
            ok &= np.abs(normals @ near_n) >= near_cos * np.where(ok, norms, 1.0)
        if not np.any(ok):
            continue
        normals = normals[ok] / norms[ok, None]
        offsets = -np.einsum("ij,ij->i", normals, a0[ok])
        dist = np.abs(q @ normals.T + offsets)
        inl = dist <= threshold
        counts = inl.sum(axis=0)
        # Ties in consensus go to the hypothesis whose inliers fit tighter.
        costs = np.where(inl, dist, 0.0).sum(axis=0)
        order = np.lexsort((costs, -counts))
        k = order[0]
        if counts[k] > best_count or (counts[k] == best_count and costs[k] < best_cost):
            best_count, best_cost = int(counts[k]), float(costs[k])
            best_n, best_d = normals[k], float(offsets[k])
            needed = _required_iterations(best_count, n, confidence)
    if best_n is None:
        if normal_near is not None:
            raise ValueError(f"no plane within {float(normal_near[1]):g} degrees of the given normal")
        raise ValueError("no three of the points span a plane (all samples were degenerate)")

    normal, off = best_n, best_d
    mask = np.abs(q @ normal + off) <= threshold
    for _ in range(20):
        if mask.sum() < 3:
            break
        fitted = _svd_plane(q[mask])
        if fitted is None:
            break
        n_new, d_new = fitted
        mask_new = np.abs(q @ n_new + d_new) <= threshold
        if mask_new.sum() < 3:
            break
        normal, off = n_new, d_new
        if np.array_equal(mask_new, mask):
            break
        mask = mask_new
    mask = np.abs(q @ normal + off) <= threshold
    if normal[np.argmax(np.abs(normal))] < 0:
        normal, off = -normal, -off
    resid = q[mask] @ normal + off
    rms = float(np.sqrt(np.mean(resid * resid)))
    # Back from centroid coordinates: n·(x - centre) + off = 0  ⇔  n·x + (off - n·centre) = 0.
    return PlaneFit(normal=normal.copy(), offset=float(off - normal @ centre), inliers=mask, rms=rms)


def plane_pose(fit: PlaneFit, points, camera_center) -> np.ndarray:
    """``T_SP``: the table frame of PROTOCOL.md for a plane fit and the camera centre in S.

    Origin = centroid of the inlier points, y = the normal turned toward the camera, x = the
    vector from the origin to the camera centre projected onto the plane, z = x × y.
    """
    pts = _array(points, (None, 3), "points")
    cam = _array(camera_center, (3,), "camera_center")
    mask = np.asarray(fit.inliers, dtype=bool)
    if mask.shape != (len(pts),):
        raise ValueError(f"the fit has {mask.shape[0]} inlier flags for {len(pts)} points")
    if not mask.any():
        raise ValueError("the plane fit has no inliers")
    origin = pts[mask].mean(axis=0)
    y = np.asarray(fit.normal, dtype=np.float64)
    y = y / np.linalg.norm(y)
    v = cam - origin
    # A camera exactly in the plane has no side; the fit's own normal sign is kept then.
    if v @ y < 0:
        y = -y
    x = v - (v @ y) * y
    xn = float(np.linalg.norm(x))
    if xn <= 1e-9 * max(float(np.linalg.norm(v)), 1e-300):
        # The camera is straight above the origin, so "toward the camera" gives no direction in
        # the plane. Any in-plane x is a valid table frame (it only orients the virtual objects);
        # the S axis least aligned with the normal, projected, is a fixed choice, so the same map
        # always yields the same frame.
        e = np.eye(3)[int(np.argmin(np.abs(y)))]
        x = e - (e @ y) * y
        xn = float(np.linalg.norm(x))
    x = x / xn
    z = np.cross(x, y)
    return se3(np.column_stack([x, y, z]), origin)


# ---------------------------------------------------------------------------------------------
# 2-D hulls and intersection (paper, "Virtual Plane Computation")


def _cross(o, a, b) -> float:
    """Orientation of the triple (o, a, b): (a - o) × (b - o), positive for a left turn."""
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _chain(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Graham's stack scan over points in sorted order: keeps only strict left turns."""
    stack: list[tuple[float, float]] = []
    for pt in seq:
        while len(stack) >= 2 and _cross(stack[-2], stack[-1], pt) <= 0.0:
            stack.pop()
        stack.append(pt)
    return stack


def _interior_mask(p: np.ndarray) -> np.ndarray:
    """Points that cannot be hull vertices: strictly inside the octagon of 8 extreme points.

    Akl–Toussaint's filter; it leaves the scan a few percent of a large cloud. The octagon's
    corners are input points, so it lies inside the hull and its interior holds no hull vertex.
    """
    x, y = p[:, 0], p[:, 1]
    keys = [x, x + y, y, y - x]
    idx = {int(np.argmin(k)) for k in keys} | {int(np.argmax(k)) for k in keys}
    ring = [(float(a), float(b)) for a, b in p[sorted(idx)]]
    ring = ring[:1] if len(ring) == 1 else _chain(ring)[:-1] + _chain(ring[::-1])[:-1]
    if len(ring) < 3:
        return np.zeros(len(p), dtype=bool)
    q = np.asarray(ring)
    e = np.roll(q, -1, axis=0) - q
    u = e / np.hypot(e[:, 0], e[:, 1])[:, None]
    margin = 1e-9 * float(np.max(np.abs(p)))
    inside = np.ones(len(p), dtype=bool)
    for a, d in zip(q, u, strict=True):
        inside &= d[0] * (y - a[1]) - d[1] * (x - a[0]) > margin
    return inside


def convex_hull(pts) -> np.ndarray:
    """The convex hull of (N, 2) points by Graham's scan: CCW, strictly convex, no duplicates.

    The scan is Graham's stack scan in Andrew's monotone-chain form: points are sorted by
    coordinates instead of by angle around a pivot. An angular sort rounds the difference vectors
    it takes atan2 of, and on near-collinear points that order can disagree with the orientation
    test the scan pops by, which loses extreme points; a lexicographic sort is exact.

    Degenerate inputs give degenerate hulls: no points → (0, 2), one distinct point → (1, 2),
    collinear points → their two extreme points. The first vertex is the lexicographically
    smallest point.
    """
    p = _array(pts, (None, 2), "points")
    if len(p) == 0:
        return np.zeros((0, 2))
    p = p[np.lexsort((p[:, 1], p[:, 0]))]  # sorted by x, then y; duplicates are now adjacent
    p = p[np.r_[True, np.any(p[1:] != p[:-1], axis=1)]]
    if len(p) < 3:
        return p
    if len(p) > 64:
        p = p[~_interior_mask(p)]
    # Python floats: the scan is a loop, and scalar arithmetic on them is the same IEEE arithmetic
    # as numpy's, several times faster per operation.
    seq = [(float(a), float(b)) for a, b in p]
    lower = _chain(seq)
    upper = _chain(seq[::-1])
    # Each chain ends where the other starts; the joins are checked by _strictly_convex.
    return _strictly_convex(np.array(lower[:-1] + upper[:-1]))


def _strictly_convex(h: np.ndarray) -> np.ndarray:
    """Drop vertices whose turn rounds to zero or negative, so every cyclic triple turns left.

    The scan never tests the triples across the joins of its two chains. In exact arithmetic
    they turn left unless all points are collinear; on slivers narrower than an ulp their rounded
    orientation can be zero or negative anyway. Of a flat triple the point between
    the other two goes, so a sliver keeps its extent.
    """
    while len(h) >= 3:
        m = len(h)
        a, c = h[np.arange(-1, m - 1)], h[np.arange(1, m + 1) % m]
        cr = (h[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (h[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        bad = np.flatnonzero(cr <= 0.0)
        if len(bad) == 0:
            break
        i = int(bad[0])
        tri = [(i - 1) % m, i, (i + 1) % m]
        # The pair farthest apart are the extremes; the vertex opposite that pair is dropped.
        d = [float(np.sum((h[tri[(k + 1) % 3]] - h[tri[(k + 2) % 3]]) ** 2)) for k in range(3)]
        h = np.delete(h, tri[int(np.argmax(d))], axis=0)
    return h


def polygon_area(pts) -> float:
    """Signed shoelace area of a polygon (M, 2): positive for counter-clockwise order."""
    p = _array(pts, (None, 2), "polygon")
    if len(p) < 3:
        return 0.0
    x, y = p[:, 0], p[:, 1]
    # Shoelace about the first vertex: the same sum, without cancellation far from the origin.
    x = x - x[0]
    y = y - y[0]
    return 0.5 * float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))


def _edges(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge start points and direction vectors of a hull (a segment has one edge, a point none)."""
    if len(h) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    if len(h) == 2:
        return h[:1], h[1:] - h[:1]
    return h, np.concatenate([h[1:], h[:1]]) - h


def _inside(p: np.ndarray, h: np.ndarray, tol: float) -> np.ndarray:
    """Which of the points ``p`` (K, 2) lie inside or within ``tol`` of the hull ``h``."""
    if len(p) == 0 or len(h) == 0:
        return np.zeros(len(p), dtype=bool)
    # Lengths by hypot, which neither underflows nor overflows on extreme edge vectors.
    if len(h) == 1:
        return np.hypot(*(p - h[0]).T) <= tol
    if len(h) == 2:
        a, e = h[0], h[1] - h[0]
        length = float(np.hypot(*e))
        u = e / length
        s = np.clip((p - a) @ u, 0.0, length)
        return np.hypot(*(p - (a + s[:, None] * u)).T) <= tol
    a, e = _edges(h)
    u = e / np.hypot(e[:, 0], e[:, 1])[:, None]
    w = p[:, None, :] - a[None, :, :]
    # Signed distance to every edge line, positive on the inner (left) side of a CCW hull.
    sd = u[None, :, 0] * w[..., 1] - u[None, :, 1] * w[..., 0]
    return np.all(sd >= -tol, axis=1)


def _merge_close(c: np.ndarray, tol: float) -> np.ndarray:
    """Drop points within ``tol`` of an earlier one, so one corner found twice is one vertex."""
    kept: list[np.ndarray] = []
    for pt in c:
        if not kept or np.min(np.hypot(*(np.asarray(kept) - pt).T)) > tol:
            kept.append(pt)
    return np.asarray(kept).reshape(-1, 2)


def _without_short_edges(h: np.ndarray, tol: float) -> np.ndarray:
    """The hull without vertices within ``tol`` of the previous kept one.

    An edge shorter than the tolerance has no direction worth the name: two input vertices an
    ulp apart make one, and as a half-plane in `_inside` it would cut a line through the hull
    at whatever angle rounding gave it. Dropping a vertex of a convex polygon keeps it convex,
    and in a convex polygon vertices that close are neighbours, so one pass around it does.
    """
    if len(h) < 2:
        return h
    kept = [0]
    for i in range(1, len(h)):
        if float(np.hypot(*(h[i] - h[kept[-1]]))) > tol:
            kept.append(i)
    if len(kept) > 1 and float(np.hypot(*(h[kept[-1]] - h[kept[0]]))) <= tol:
        kept.pop()
    return h[kept]


def _intersect_pair(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """A ∩ B for two hulls, from the paper's properties 1, 2 and 4 (3 follows from 1)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2))
    # Vertices first: when a crossing point coincides with a vertex, the exact vertex is kept.
    cands = [a[_inside(a, b, tol)], b[_inside(b, a, tol)]]
    sa, ea = _edges(a)
    sb, eb = _edges(b)
    if len(sa) and len(sb):
        denom = ea[:, None, 0] * eb[None, :, 1] - ea[:, None, 1] * eb[None, :, 0]
        w = sb[None, :, :] - sa[:, None, :]
        # Parallel edge pairs (denom 0) have no crossing point; where they overlap, the overlap's
        # ends are vertices of one polygon on the other, already collected above.
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[..., 0] * eb[None, :, 1] - w[..., 1] * eb[None, :, 0]) / denom
            u = (w[..., 0] * ea[:, None, 1] - w[..., 1] * ea[:, None, 0]) / denom
        da = (tol / np.hypot(ea[:, 0], ea[:, 1]))[:, None]
        db = (tol / np.hypot(eb[:, 0], eb[:, 1]))[None, :]
        hit = (denom != 0.0) & (t >= -da) & (t <= 1 + da) & (u >= -db) & (u <= 1 + db)
        i, j = np.nonzero(hit)
        # Clipping to the edge keeps every candidate on A's boundary; the test below then keeps
        # only points within tol of B too, so rounding near parallel edges can never add area.
        tt = np.clip(t[i, j], 0.0, 1.0)
        pts = sa[i] + tt[:, None] * ea[i]
        keep = _inside(pts, b, tol) & _inside(pts, a, tol)
        cands.append(pts[keep])
    c = _merge_close(np.concatenate(cands, axis=0), tol)
    return convex_hull(c)


def intersect_convex(polygons: Sequence, rel_tol: float = 1e-11) -> tuple[np.ndarray, float]:
    """The intersection of any number of convex polygons in (x, z): ``(pts (K, 2) CCW, area)``.

    Each input (M, 2) may be clockwise or counter-clockwise and may repeat points or hold collinear
    ones; it is normalised to its convex hull first. The result follows the paper's properties:
    the vertices of each polygon inside the other plus all edge–edge crossing points, hulled;
    it is folded over the polygons in order.

    A point counts as inside when it is within ``rel_tol`` × (size of the inputs) of a polygon,
    so polygons that share an edge or a vertex up to rounding still touch. Results:
    overlapping → a strictly convex polygon (K >= 3), area > 0; touching along an edge → the
    shared segment (K = 2), area 0.0; touching at a vertex → that point (K = 1), area 0.0;
    disjoint (or no overlap within the tolerance) → (0, 2), area 0.0. Callers that need a usable
    region test ``area > 0``.
    """
    if isinstance(polygons, np.ndarray) and polygons.ndim == 2:
        raise ValueError("intersect_convex takes a sequence of polygons, got a single (M, 2) array")
    hulls = [convex_hull(_array(p, (None, 2), f"polygon {i}")) for i, p in enumerate(polygons)]
    if not hulls:
        raise ValueError("intersect_convex needs at least one polygon")
    allp = np.concatenate(hulls, axis=0)
    if len(allp) == 0:
        return np.zeros((0, 2)), 0.0
    size = max(float(np.max(np.ptp(allp, axis=0))), float(np.max(np.abs(allp))))
    tol = rel_tol * size
    hulls = [_without_short_edges(h, tol) for h in hulls]
    out = hulls[0]
    for h in hulls[1:]:
        out = _intersect_pair(out, h, tol)
        if len(out) == 0:
            break
    return out, max(polygon_area(out), 0.0)


# ---------------------------------------------------------------------------------------------
# coordination (paper, "Coordination Server")


def inside_convex(pts, polygon, tol: float = 0.0) -> np.ndarray:
    """Which of the (K, 2) points lie inside the convex hull of `polygon`, or within `tol` of it."""
    return _inside(np.asarray(pts, dtype=float).reshape(-1, 2), convex_hull(np.asarray(polygon, dtype=float)), tol)


def convex_iou(a, b) -> float | None:
    """Intersection over union of two convex polygons (x, z), either orientation; None when either
    has fewer than three points or both are degenerate."""
    if len(a) < 3 or len(b) < 3:
        return None
    a, b = convex_hull(np.asarray(a, dtype=float)), convex_hull(np.asarray(b, dtype=float))
    _, inter = intersect_convex([a, b])
    union = polygon_area(a) + polygon_area(b) - inter
    return float(inter / union) if union > 0 else None


def seat_angle(seat: int | None, n: int, mode: str) -> float:
    """θ of eq. 6: 2π·seat/n in collaboration mode; 0 in classroom mode or without a seat."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode == "classroom" or seat is None:
        return 0.0
    if n < 1:
        raise ValueError(f"the number of seats must be at least 1, got {n}")
    if not 0 <= seat < n:
        raise ValueError(f"seat {seat} is outside 0…{n - 1}")
    return 2.0 * math.pi * seat / n


def table_to_shared(theta: float) -> np.ndarray:
    """``T_P'P``: maps table-frame coordinates to shared-frame coordinates, rot_y(θ)."""
    T = np.eye(4)
    T[:3, :3] = rot_y(theta)
    return T


def camera_in_shared(T_SP, T_SC, theta: float) -> np.ndarray:
    """``T_P'C = table_to_shared(θ) · inv(T_SP) · T_SC``: eqs. 3–4 plus the seat rotation."""
    return compose(table_to_shared(theta), inv_se3(T_SP), T_SC)


def avatar_in_slam(T_SP_self, theta_self: float, T_PpC_other) -> np.ndarray:
    """``T_{S C_other} = T_SP · inv(table_to_shared(θ_self)) · T_P'C_other`` (eq. 5)."""
    return compose(T_SP_self, table_to_shared(-theta_self), T_PpC_other)


def points_to_table(T_SP, pts_S) -> np.ndarray:
    """SLAM-frame points (N, 3) in table coordinates: ``inv(T_SP)`` applied to each."""
    return transform_points(inv_se3(T_SP), pts_S)


def _rotate_xz(pts_xz, theta: float) -> np.ndarray:
    p = _array(pts_xz, (None, 2), "polygon")
    c, s = math.cos(theta), math.sin(theta)
    # rot_y(θ) acting on (x, 0, z): x' = c·x + s·z, z' = -s·x + c·z.
    return np.column_stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]])


def hull_to_shared(pts_xz, theta: float) -> np.ndarray:
    """Table-frame (x, z) points to shared-frame (x, z), the same rotation as ``table_to_shared``."""
    return _rotate_xz(pts_xz, theta)


def hull_from_shared(pts_xz, theta: float) -> np.ndarray:
    """Shared-frame (x, z) points back to table-frame (x, z): the inverse of ``hull_to_shared``."""
    return _rotate_xz(pts_xz, -theta)
