"""SE(3), plane fit, table frame, hulls and convex intersection of shared.geometry.

Areas are checked against shapely (an independent implementation) on random convex polygons,
including the degenerate families the paper's "Virtual Plane Computation" meets in practice:
disjoint tables, tables that touch, identical and nested tables, hulls with collinear and
duplicate points, and chains of 3 and 8 peers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import MultiPoint, Polygon

from coplanar.shared import geometry as g

AREA_TOL = 1e-9
PROPERTY = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow], print_blob=True)


# ---------------------------------------------------------------------------------------------
# SE(3)

unit = st.floats(-1.0, 1.0, allow_nan=False)
quats = st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 1e-3)
vec3 = st.tuples(*[st.floats(-100.0, 100.0, allow_nan=False)] * 3)
angles = st.floats(-4 * math.pi, 4 * math.pi, allow_nan=False)


def _random_pose(rng: np.random.Generator, spread: float = 3.0) -> np.ndarray:
    q = rng.normal(size=4)
    return g.from_pq(rng.uniform(-spread, spread, 3), q)


@settings(max_examples=300, deadline=None)
@given(p=vec3, q=quats)
def test_pq_matrix_round_trip_and_quaternion_sign(p, q):
    T = g.from_pq(p, q)
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    p2, q2 = g.to_pq(T)
    assert q2[3] >= 0.0
    assert np.linalg.norm(q2) == pytest.approx(1.0, abs=1e-12)
    qn = np.asarray(q) / np.linalg.norm(q)
    # q and -q are one rotation; the canonical one has qw >= 0.
    assert min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max()) < 1e-9
    assert np.allclose(p2, p, atol=0.0)
    assert np.allclose(g.from_pq(p2, q2), T, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(axis=vec3.filter(lambda a: np.linalg.norm(a) > 1e-3), angle=angles)
def test_rotation_about_and_shepperd_conversion(axis, angle):
    R = g.rotation_about(axis, angle)
    a = np.asarray(axis) / np.linalg.norm(axis)
    assert np.allclose(R @ a, a, atol=1e-12)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    # The rotation angle is read back from the trace.
    assert (np.trace(R) - 1) / 2 == pytest.approx(math.cos(angle), abs=1e-12)
    q = g.rot_to_quat(R)
    assert q[3] >= 0.0
    assert np.allclose(g.quat_to_rot(q), R, atol=1e-12)


@pytest.mark.parametrize("eps", [0.0, 1e-12, 1e-8, 1e-4])
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, -2, 0.5), (-0.3, 0.1, 2.0)])
def test_shepperd_is_accurate_near_half_turns(axis, eps):
    # The trace-only formula divides by ~sqrt(1 + trace) → 0 here; Shepperd must not.
    R = g.rotation_about(axis, math.pi - eps)
    q = g.rot_to_quat(R)
    assert q[3] >= 0.0
    assert np.allclose(g.quat_to_rot(q), R, atol=1e-12)
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    assert abs(abs(q[:3] @ a) - math.cos(eps / 2)) < 1e-9


def test_half_turn_quaternion_sign_is_canonical():
    for axis in [(1, 0, 0), (0, 1, 0), (0, 0, 1)]:
        q = g.rot_to_quat(g.rotation_about(axis, math.pi))
        assert q[3] == pytest.approx(0.0, abs=1e-15)
        assert np.allclose(q[:3], axis, atol=1e-12)
    q = g.rot_to_quat(np.diag([-1.0, -1.0, 1.0]))
    assert np.array_equal(q, [0.0, 0.0, 1.0, 0.0])


def test_inverse_compose_and_points():
    rng = np.random.default_rng(7)
    A, B, C = (_random_pose(rng) for _ in range(3))
    assert np.allclose(g.compose(A, g.inv_se3(A)), np.eye(4), atol=1e-12)
    assert np.allclose(g.compose(g.inv_se3(A), A), np.eye(4), atol=1e-12)
    assert np.allclose(g.compose(A, B, C), A @ B @ C, atol=1e-12)
    assert np.array_equal(g.compose(), np.eye(4))
    assert np.allclose(g.inv_se3(g.compose(A, B)), g.inv_se3(B) @ g.inv_se3(A), atol=1e-12)
    pts = rng.normal(size=(10, 3))
    homog = np.c_[pts, np.ones(10)] @ A.T
    assert np.allclose(g.transform_points(A, pts), homog[:, :3], atol=1e-12)
    assert np.allclose(g.se3(A[:3, :3], A[:3, 3]), A)


def test_rot_y_is_the_right_handed_rotation_about_y():
    for a in np.linspace(-7, 7, 29):
        assert np.allclose(g.rot_y(a), g.rotation_about([0, 1, 0], a), atol=1e-15)
    # A quarter turn about +y takes +x to -z and +z to +x.
    assert np.allclose(g.rot_y(math.pi / 2) @ [1, 0, 0], [0, 0, -1], atol=1e-15)
    assert np.allclose(g.rot_y(math.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)


def test_se3_input_errors():
    with pytest.raises(ValueError, match="zero norm"):
        g.quat_to_rot([0, 0, 0, 0])
    with pytest.raises(ValueError, match="zero length"):
        g.rotation_about([0, 0, 0], 1.0)
    with pytest.raises(ValueError, match="shape"):
        g.inv_se3(np.eye(3))
    with pytest.raises(ValueError, match="non-finite"):
        g.from_pq([0, 0, math.nan], [0, 0, 0, 1])
    with pytest.raises(ValueError, match="shape"):
        g.to_pq(np.eye(4)[:3])
    with pytest.raises(ValueError, match="not a rotation"):
        g.rot_to_quat(2.0 * np.eye(3))
    with pytest.raises(ValueError, match="not a rotation"):
        g.rot_to_quat(np.diag([1.0, 1.0, -1.0]))
    # A float32 round trip is still a rotation.
    R = g.rotation_about([1, 2, 3], 0.7)
    assert np.allclose(g.quat_to_rot(g.rot_to_quat(R.astype(np.float32))), R, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# plane fit and table frame


def _table_scene(rng: np.random.Generator, n: int = 800, outlier_frac: float = 0.4, noise: float = 0.002):
    """Points of a 1.2 m × 0.8 m table at a random pose plus uniform gross outliers in the room."""
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    u = np.cross(normal, rng.normal(size=3))
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    # SLAM starts at the first keyframe, so the table is about a metre from the SLAM origin.
    centre = rng.uniform(-0.8, 0.8, 3)
    n_out = int(round(outlier_frac * n))
    n_in = n - n_out
    a = rng.uniform(-0.6, 0.6, n_in)
    b = rng.uniform(-0.4, 0.4, n_in)
    table = centre + a[:, None] * u + b[:, None] * v + rng.normal(0, noise, n_in)[:, None] * normal
    # Outliers fill a room-sized box around the table: clutter, walls, bad triangulations.
    room = centre + rng.uniform(-1.0, 1.0, (n_out, 3))
    pts = np.vstack([table, room])
    perm = rng.permutation(n)
    is_table = np.r_[np.ones(n_in, bool), np.zeros(n_out, bool)][perm]
    return pts[perm], normal, float(-normal @ centre), is_table


@pytest.mark.parametrize("seed", range(8))
def test_fit_plane_recovers_table_with_noise_and_40_percent_outliers(seed):
    rng = np.random.default_rng(seed)
    pts, normal, offset, is_table = _table_scene(rng)
    fit = g.fit_plane(pts, threshold=0.01, rng=seed)
    sign = 1.0 if fit.normal @ normal > 0 else -1.0
    angle = math.degrees(math.acos(min(1.0, abs(float(fit.normal @ normal)))))
    assert angle < 0.5
    assert abs(sign * fit.offset - offset) < 0.002
    # Where the table is, the fitted plane is far closer than the offset bound.
    assert abs(fit.normal @ pts[is_table].mean(axis=0) + fit.offset) < 0.0005
    assert np.linalg.norm(fit.normal) == pytest.approx(1.0, abs=1e-12)
    # Nearly every table point is an inlier; outliers are only those that happen to be near the plane.
    assert fit.inliers[is_table].mean() > 0.99
    assert fit.inliers[~is_table].mean() < 0.05
    # The inlier mask is exactly "within threshold of the returned plane"; rms is theirs.
    dist = np.abs(pts @ fit.normal + fit.offset)
    assert np.array_equal(fit.inliers, dist <= 0.01)
    assert fit.rms == pytest.approx(float(np.sqrt(np.mean(dist[fit.inliers] ** 2))), rel=1e-9)
    assert 0.001 < fit.rms < 0.006


def test_ransac_iteration_count_follows_the_confidence():
    # N = log(1 - p) / log(1 - w³): 60 % inliers at 0.999 need 28.4 triples, 30 % need 252.4.
    assert g._required_iterations(60, 100, 0.999) == pytest.approx(28.39, abs=0.01)
    assert g._required_iterations(30, 100, 0.999) == pytest.approx(252.4, abs=0.1)
    assert g._required_iterations(100, 100, 0.999) == 1.0
    assert g._required_iterations(0, 100, 0.999) == math.inf


def test_fit_plane_with_70_percent_outliers_draws_enough_triples():
    rng = np.random.default_rng(21)
    pts, normal, offset, is_table = _table_scene(rng, n=1500, outlier_frac=0.7)
    fit = g.fit_plane(pts, rng=1)
    assert math.degrees(math.acos(min(1.0, abs(float(fit.normal @ normal))))) < 0.5
    assert fit.inliers[is_table].mean() > 0.99


def test_fit_plane_prefers_the_dominant_plane_over_a_wall():
    rng = np.random.default_rng(11)
    table = np.c_[rng.uniform(-1, 1, 500), rng.normal(0, 0.001, 500), rng.uniform(-1, 1, 500)]
    wall = np.c_[rng.uniform(-1, 1, 300), rng.uniform(0, 1, 300), np.full(300, 1.0)]
    clutter = rng.uniform(-1, 1, (200, 3))
    fit = g.fit_plane(np.vstack([wall, clutter, table]), threshold=0.005, rng=3)
    assert abs(fit.normal[1]) > math.cos(math.radians(0.5))
    assert fit.inliers[-500:].all()
    assert fit.inliers[:300].sum() < 10


def test_fit_plane_is_deterministic_given_rng():
    pts = _table_scene(np.random.default_rng(5), outlier_frac=0.6)[0]
    a = g.fit_plane(pts, rng=42)
    b = g.fit_plane(pts, rng=np.random.default_rng(42))
    c = g.fit_plane(pts)
    d = g.fit_plane(pts)
    for x, y in [(a, b), (c, d)]:
        assert np.array_equal(x.normal, y.normal)
        assert x.offset == y.offset
        assert np.array_equal(x.inliers, y.inliers)


def test_fit_plane_exact_points_are_all_inliers():
    rng = np.random.default_rng(2)
    T = _random_pose(rng)
    local = np.c_[rng.uniform(-1, 1, 50), np.zeros(50), rng.uniform(-1, 1, 50)]
    pts = g.transform_points(T, local)
    fit = g.fit_plane(pts, threshold=1e-6, max_iterations=1)
    assert fit.inliers.all()
    assert abs(abs(fit.normal @ T[:3, 1]) - 1.0) < 1e-12
    assert fit.rms < 1e-12


def test_fit_plane_minimal_three_points():
    fit = g.fit_plane([[0, 0, 1], [1, 0, 1], [0, 1, 1]])
    assert np.allclose(fit.normal, [0, 0, 1])
    assert fit.offset == pytest.approx(-1.0)
    assert fit.inliers.all()


@pytest.mark.parametrize(
    "pts, message",
    [
        ([[0, 0, 0], [1, 1, 1]], "at least 3"),
        (np.zeros((0, 3)), "at least 3"),
        ([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]], "collinear"),
        ([[1, 2, 3]] * 5, "collinear"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, math.inf]], "non-finite"),
        ([[0, 0], [1, 0], [0, 1]], "shape"),
    ],
)
def test_fit_plane_rejects_degenerate_input(pts, message):
    with pytest.raises(ValueError, match=message):
        g.fit_plane(pts)


@pytest.mark.parametrize("kwargs", [{"threshold": 0.0}, {"confidence": 1.0}, {"max_iterations": 0}])
def test_fit_plane_rejects_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        g.fit_plane([[0, 0, 0], [1, 0, 0], [0, 1, 0]], **kwargs)


@pytest.mark.parametrize("seed", range(6))
def test_plane_pose_axes_follow_the_protocol(seed):
    rng = np.random.default_rng(100 + seed)
    pts, normal, _, _ = _table_scene(rng, outlier_frac=0.3)
    fit = g.fit_plane(pts, rng=seed)
    origin = pts[fit.inliers].mean(axis=0)
    side = 1.0 if seed % 2 else -1.0
    cam = origin + side * rng.uniform(0.3, 1.0) * normal + rng.normal(size=3)
    T = g.plane_pose(fit, pts, cam)
    R = T[:3, :3]
    x, y, z = R.T
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(np.cross(x, y), z, atol=1e-12)
    assert np.allclose(T[:3, 3], origin)
    assert abs(abs(y @ normal) - 1.0) < 1e-4
    v = cam - origin
    assert y @ v > 0
    # x points at the camera: the in-plane part of (camera - origin) is along +x, nothing along z.
    assert x @ v > 0
    assert abs(z @ v) < 1e-9 * np.linalg.norm(v)
    cam_P = g.points_to_table(T, cam[None])[0]
    assert cam_P[0] > 0 and cam_P[1] > 0 and abs(cam_P[2]) < 1e-9
    # Inliers sit on y = 0 of the table frame, within the fit threshold.
    assert np.all(np.abs(g.points_to_table(T, pts[fit.inliers])[:, 1]) <= 0.01 + 1e-12)


def test_plane_pose_camera_straight_above_origin_is_deterministic():
    pts = np.array([[x, 0.0, z] for x in (-1, 0, 1) for z in (-1, 0, 1)], dtype=float)
    fit = g.fit_plane(pts)
    for cam in ([0, 2, 0], [0, -2, 0]):
        T = g.plane_pose(fit, pts, cam)
        R = T[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert R[:, 1] @ np.asarray(cam) > 0
        assert abs(R[:, 0] @ R[:, 1]) < 1e-12
        assert np.array_equal(T, g.plane_pose(fit, pts, cam))


def test_plane_pose_rejects_mismatched_mask():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1], [1, 0, 1]], dtype=float)
    fit = g.fit_plane(pts)
    with pytest.raises(ValueError, match="inlier flags"):
        g.plane_pose(fit, pts[:3], [0, 1, 0])


# ---------------------------------------------------------------------------------------------
# convex hull


def _strictly_convex_ccw(h: np.ndarray) -> bool:
    if len(h) < 3:
        return True
    # Orientation of each vertex triple, as (b - a) × (c - a): the form the hull code uses, so
    # rounding in the check agrees with rounding in the code on sub-ulp slivers.
    a, b, c = h, np.roll(h, -1, axis=0), np.roll(h, -2, axis=0)
    cr = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    return bool(np.all(cr > 0))


def _check_hull(pts: np.ndarray) -> None:
    h = g.convex_hull(pts)
    ref = MultiPoint([tuple(p) for p in pts]).convex_hull
    scale = max(1.0, float(np.abs(pts).max()))
    assert abs(g.polygon_area(h) - ref.area) <= 1e-9 * scale * scale
    assert len(np.unique(h, axis=0)) == len(h)
    assert _strictly_convex_ccw(h)
    assert g.polygon_area(h) >= 0.0
    # Every input point lies inside (or on) the hull, and every hull vertex is an input point.
    if len(h) >= 3:
        d = shapely.distance(Polygon(h), shapely.points(pts))
        assert np.all(d <= 1e-9 * scale)
    assert all(np.any(np.all(pts == v, axis=1)) for v in h)


# Coordinates of 1e-200 m and below mean nothing for a table, and there GEOS itself is wrong:
# for (0, 0), (0, 1), (1, 0), (-2.4e-241, 0), (0, 6.1e-290) shapely's hull has area 1.2e-241
# where the true one (and ours) is 0.5. So the reference is asked only about coordinates that
# are 0 or at least 1e-100 in magnitude.
coordinate = st.floats(-10, 10).filter(lambda v: v == 0.0 or abs(v) >= 1e-100)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(coordinate, coordinate), min_size=1, max_size=40))
def test_convex_hull_random_points(pts):
    _check_hull(np.array(pts, dtype=float))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(-4, 4), st.integers(-4, 4)), min_size=1, max_size=40))
def test_convex_hull_grid_points_with_collinear_and_duplicates(pts):
    _check_hull(np.array(pts, dtype=float))


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.floats(-5, 5), min_size=1, max_size=30),
    st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
    st.floats(0, 2 * math.pi),
)
def test_convex_hull_collinear_sets_give_the_two_extremes(ts, origin, angle):
    d = np.array([math.cos(angle), math.sin(angle)])
    pts = np.asarray(origin) + np.asarray(ts)[:, None] * d
    h = g.convex_hull(pts)
    if len(np.unique(pts, axis=0)) == 1:
        assert len(h) == 1
        return
    # Points computed in floating point along a line are collinear only up to rounding, so the
    # hull may keep a sliver; its extent must still be the two extreme points.
    assert len(h) >= 2
    assert abs(g.polygon_area(h)) < 1e-12
    proj = (h - np.asarray(origin)) @ d
    assert proj.min() == pytest.approx(min(ts), abs=1e-9)
    assert proj.max() == pytest.approx(max(ts), abs=1e-9)


@pytest.mark.parametrize("kind", ["normal", "disk", "grid", "square", "circle"])
@pytest.mark.parametrize("n", [65, 400, 3000])
def test_convex_hull_large_clouds(kind, n):
    # Above 64 points the Akl–Toussaint prefilter runs: it must never drop a hull vertex.
    rng = np.random.default_rng(n + len(kind))
    if kind == "normal":
        pts = rng.normal(size=(n, 2)) * [3.0, 0.2]
    elif kind == "disk":
        r, t = np.sqrt(rng.uniform(0, 1, n)), rng.uniform(0, 2 * np.pi, n)
        pts = np.c_[r * np.cos(t), r * np.sin(t)] + 5.0
    elif kind == "grid":
        pts = rng.integers(-6, 7, (n, 2)).astype(float)
    elif kind == "square":
        # Many points exactly on the bounding box edges, which are also the octagon's edges.
        pts = rng.uniform(-1, 1, (n, 2))
        side = rng.integers(0, 4, n // 2)
        pts[: n // 2, 0] = np.where(side == 0, -1.0, np.where(side == 1, 1.0, pts[: n // 2, 0]))
        pts[: n // 2, 1] = np.where(side == 2, -1.0, np.where(side == 3, 1.0, pts[: n // 2, 1]))
    else:
        t = rng.uniform(0, 2 * np.pi, n)
        pts = np.c_[np.cos(t), np.sin(t)]
    _check_hull(pts)


def test_convex_hull_small_and_exact_cases():
    assert g.convex_hull(np.zeros((0, 2))).shape == (0, 2)
    assert np.array_equal(g.convex_hull([[1, 2]]), [[1, 2]])
    assert np.array_equal(g.convex_hull([[1, 2], [1, 2], [1, 2]]), [[1, 2]])
    assert np.array_equal(g.convex_hull([[3, 3], [1, 1], [3, 3]]), [[1, 1], [3, 3]])
    line = [[0, 0], [1, 1], [2, 2], [3, 3], [1, 1], [0.5, 0.5]]
    assert np.array_equal(g.convex_hull(line), [[0, 0], [3, 3]])
    square = [[0, 0], [1, 1], [1, 0], [0, 1], [0.5, 0], [1, 0.5], [0.5, 0.5], [0, 0], [1, 1]]
    assert np.array_equal(g.convex_hull(square), [[0, 0], [1, 0], [1, 1], [0, 1]])


def test_polygon_area_sign():
    sq = np.array([[0, 0], [2, 0], [2, 1], [0, 1]], dtype=float)
    assert g.polygon_area(sq) == 2.0
    assert g.polygon_area(sq[::-1]) == -2.0
    assert g.polygon_area(sq[:2]) == 0.0
    # Far from the origin the shoelace must not lose the area to cancellation.
    assert g.polygon_area(sq + 1e7) == pytest.approx(2.0, abs=1e-7)


# ---------------------------------------------------------------------------------------------
# convex intersection vs shapely


# Strategies built once: constructing them inside the composite costs more than drawing.
_N_VERTICES = st.integers(3, 10)
_SEEDS = st.integers(0, 2**32 - 1)
_ARCS = st.sampled_from([3600, 3600, 900, 60])
_ASPECTS = st.sampled_from([1.0, 0.05])
_BOOL = st.booleans()


@st.composite
def convex_polygons(draw, centre: float = 2.0, rmin: float = 0.05, rmax: float = 2.0, fat: bool = False):
    """Vertices of a random convex polygon: points on a random ellipse, in either orientation.

    Hypothesis picks the shape's knobs (vertex count, size, aspect, arc, duplicates, order);
    numpy, seeded by hypothesis, draws the angles: per-value draws would spend most of the
    test's time in the strategy.
    """
    n = draw(_N_VERTICES)
    rng = np.random.default_rng(draw(_SEEDS))
    # Angles on a 0.1° grid: repeated angles give duplicate vertices, and no sliver is so thin
    # (1e-300 wide) that shapely, the oracle, stops answering. A narrow arc gives slivers.
    if fat:
        # Angles spread round the whole circle: a table-like polygon around its centre, so long
        # chains of them still overlap.
        base = np.arange(n) * (3600 // n)
        angs = (base + rng.integers(0, 3600 // n, n) + rng.integers(0, 3600)) % 3600
    else:
        arc = draw(_ARCS)
        angs = (rng.integers(0, arc, n) + rng.integers(0, 3600)) % 3600
    if draw(_BOOL):
        angs[rng.integers(0, n)] = angs[0]
    c = np.array([draw(st.floats(-centre, centre)), draw(st.floats(-centre, centre))])
    r = draw(st.floats(rmin, rmax))
    if fat:
        aspect = rng.uniform(0.5, 1.0)
    else:
        aspect = draw(_ASPECTS) if draw(_BOOL) else rng.uniform(0.05, 1.0)
    phi = rng.uniform(0, math.pi)
    t = np.sort(angs) * (2 * math.pi / 3600)
    local = np.c_[r * np.cos(t), r * aspect * np.sin(t)]
    R = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    pts = np.roll(local @ R.T + c, int(rng.integers(0, n)), axis=0)
    if draw(_BOOL):
        pts = pts[::-1]
    return pts


def _shapely_area(polys) -> float:
    shape = Polygon(polys[0]).buffer(0)
    for p in polys[1:]:
        shape = shape.intersection(Polygon(p).buffer(0))
    return float(shape.area)


def _check_intersection(polys) -> tuple[np.ndarray, float]:
    pts, area = g.intersect_convex(polys)
    assert pts.ndim == 2 and pts.shape[1] == 2
    assert area >= 0.0
    assert abs(area - _shapely_area(polys)) <= AREA_TOL
    assert area == pytest.approx(max(g.polygon_area(pts), 0.0), abs=1e-15)
    assert _strictly_convex_ccw(pts)
    if len(pts) < 3:
        assert area == 0.0
    # Every vertex of the result lies inside (or on) every input polygon.
    for p in polys:
        hull = MultiPoint([tuple(v) for v in p]).convex_hull
        if len(pts):
            assert np.all(shapely.distance(hull, shapely.points(pts)) <= 1e-9)
    return pts, area


@PROPERTY
@given(a=convex_polygons(), b=convex_polygons())
def test_intersect_random_pairs(a, b):
    _, area = _check_intersection([a, b])
    _, area_ba = g.intersect_convex([b, a])
    assert area_ba == pytest.approx(area, abs=AREA_TOL)
    # SLAM and table coordinates need not be near the origin: the tolerance scales with them, and
    # a point within it of a polygon counts as inside, so the area may differ by up to tolerance ×
    # perimeter (seen: 1.8e-9 for a ∩ b with b an ulp-scale copy of a, 250 units out).
    shift = np.array([137.5, -250.25])
    _, area_far = g.intersect_convex([a + shift, b + shift])
    tol_far = 1e-11 * float(np.max(np.abs(np.vstack([a, b]) + shift)))
    perimeter = sum(float(np.sum(np.hypot(*(np.roll(h, -1, axis=0) - h).T))) for h in (a, b))
    assert area_far == pytest.approx(area, abs=max(1e-12, 2 * tol_far * perimeter))


@PROPERTY
@given(a=convex_polygons(), b=convex_polygons(), gap=st.floats(1e-6, 1.0), ang=st.floats(0, 2 * math.pi))
def test_intersect_disjoint(a, b, gap, ang):
    # Separate b from a along a random direction by at least gap.
    d = np.array([math.cos(ang), math.sin(ang)])
    b = b + ((a @ d).max() - (b @ d).min() + gap) * d
    pts, area = g.intersect_convex([a, b])
    assert pts.shape == (0, 2)
    assert area == 0.0
    assert _shapely_area([a, b]) == 0.0


@st.composite
def touching_pairs(draw):
    """Two polygons either side of the line x = 0, touching along a segment or at one point."""
    left = draw(convex_polygons(centre=0.0))
    right = draw(convex_polygons(centre=0.0))
    left = left - [left[:, 0].max() + draw(st.floats(1e-3, 1.0)), 0.0]
    right = right - [right[:, 0].min() - draw(st.floats(1e-3, 1.0)), 0.0]
    # Ends of the shared segments on a 0.05 grid: either equal or clearly apart (the tolerance
    # would rightly call ends 1e-12 apart touching).
    grid = st.integers(-40, 40).map(lambda k: k / 20)
    y = draw(st.lists(grid, min_size=1, max_size=2))
    yr = draw(st.lists(grid, min_size=1, max_size=2))
    if draw(st.booleans()):
        yr = y[:1]  # one shared point: touching at a vertex
    a = np.vstack([left, [[0.0, v] for v in y]])
    b = np.vstack([right, [[0.0, v] for v in yr]])
    return a, b, y, yr


@PROPERTY
@given(touching_pairs())
def test_intersect_touching_edge_or_vertex(pair):
    a, b, y, yr = pair
    pts, area = _check_intersection([a, b])
    assert area == 0.0
    lo, hi = max(min(y), min(yr)), min(max(y), max(yr))
    if lo > hi:
        assert len(pts) == 0
    elif lo == hi:
        assert np.array_equal(pts, [[0.0, lo]])
    else:
        # The shared segment on x = 0, from lo to hi.
        assert len(pts) == 2
        assert np.all(pts[:, 0] == 0.0)
        assert sorted(pts[:, 1]) == [lo, hi]


@PROPERTY
@given(touching_pairs(), st.floats(0, 2 * math.pi), st.tuples(st.floats(-3, 3), st.floats(-3, 3)))
def test_intersect_touching_after_rotation(pair, ang, shift):
    # Rotated, the shared edge is no longer exact in floating point: the tolerance must cope.
    a, b, _, _ = pair
    R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    _, area = _check_intersection([a @ R.T + shift, b @ R.T + shift])
    assert area < 1e-12


@PROPERTY
@given(a=convex_polygons(), roll=st.integers(0, 20), flip=st.booleans(), dup=st.integers(0, 3))
def test_intersect_identical(a, roll, flip, dup):
    b = np.roll(a, roll, axis=0)
    if flip:
        b = b[::-1]
    b = np.vstack([b] + [b[:1]] * dup)
    pts, area = _check_intersection([a, b])
    assert area == pytest.approx(abs(g.polygon_area(a)), abs=1e-12)
    assert area == pytest.approx(g.polygon_area(g.convex_hull(a)), abs=1e-12)


@PROPERTY
@given(a=convex_polygons(), s=st.floats(0.01, 1.0), first=st.booleans())
def test_intersect_nested(a, s, first):
    c = a.mean(axis=0)
    inner = c + s * (a - c)
    polys = [inner, a] if first else [a, inner]
    _, area = _check_intersection(polys)
    assert area == pytest.approx(abs(g.polygon_area(g.convex_hull(inner))), abs=1e-12)


@PROPERTY
@given(
    a=convex_polygons(centre=0.5),
    b=convex_polygons(centre=0.5),
    ts=st.lists(st.floats(0, 1), min_size=1, max_size=8),
    dup=st.lists(st.integers(0, 9), max_size=6),
)
def test_intersect_collinear_and_duplicate_points(a, b, ts, dup):
    # Extra points on a's edges (collinear up to rounding) and repeated vertices of b.
    k = len(a)
    extra = [a[i % k] + t * (a[(i + 1) % k] - a[i % k]) for i, t in enumerate(ts)]
    a2 = np.vstack([a, extra])
    a2 = a2[np.argsort(np.arctan2(*(a2 - a.mean(axis=0)).T[::-1]))]
    b2 = np.vstack([b] + [b[i % len(b)][None] for i in dup])
    b2 = b2[np.argsort(np.arctan2(*(b2 - b.mean(axis=0)).T[::-1]), kind="stable")]
    _check_intersection([a2, b2])


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(convex_polygons(centre=0.4, rmin=0.5, fat=True), min_size=3, max_size=3))
def test_intersect_chain_of_three(polys):
    _, area = _check_intersection(polys)
    _, rev = g.intersect_convex(polys[::-1])
    assert rev == pytest.approx(area, abs=AREA_TOL)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(convex_polygons(centre=0.3, rmin=0.6, fat=True), min_size=8, max_size=8))
def test_intersect_chain_of_eight(polys):
    _check_intersection(polys)


def test_intersect_exact_cases():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    pts, area = g.intersect_convex([sq, sq + [0.5, 0.5]])
    assert area == pytest.approx(0.25)
    assert np.allclose(pts, [[0.5, 0.5], [1, 0.5], [1, 1], [0.5, 1]])
    pts, area = g.intersect_convex([sq, sq + [1, 0]])
    assert area == 0.0 and np.array_equal(pts, [[1, 0], [1, 1]])
    pts, area = g.intersect_convex([sq, sq + [1, 1]])
    assert area == 0.0 and np.array_equal(pts, [[1, 1]])
    pts, area = g.intersect_convex([sq, sq + [2, 0]])
    assert area == 0.0 and pts.shape == (0, 2)
    # A clockwise input is accepted and the result is counter-clockwise.
    pts, area = g.intersect_convex([sq[::-1], sq[::-1]])
    assert area == 1.0 and g.polygon_area(pts) == 1.0
    pts, area = g.intersect_convex([sq])
    assert area == 1.0
    # A degenerate input (a segment crossing the square) gives the chord.
    pts, area = g.intersect_convex([sq, [[-1, 0.5], [2, 0.5]]])
    assert area == 0.0 and np.allclose(pts, [[0, 0.5], [1, 0.5]])
    # A single point inside is its own intersection; outside, there is none.
    pts, area = g.intersect_convex([sq, [[0.25, 0.5]]])
    assert area == 0.0 and np.array_equal(pts, [[0.25, 0.5]])
    pts, area = g.intersect_convex([[[0.25, 1.5]], sq])
    assert area == 0.0 and pts.shape == (0, 2)
    # The empty result stops the fold early and stays empty.
    pts, area = g.intersect_convex([sq, sq + 5, sq])
    assert pts.shape == (0, 2) and area == 0.0


def test_intersect_input_errors():
    with pytest.raises(ValueError, match="at least one"):
        g.intersect_convex([])
    with pytest.raises(ValueError, match="single"):
        g.intersect_convex(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="polygon 1"):
        g.intersect_convex([np.zeros((3, 2)), np.zeros((3, 3))])
    with pytest.raises(ValueError, match="non-finite"):
        g.intersect_convex([[[0, 0], [1, 0], [math.nan, 1]]])


def test_convex_hull_with_subnormal_scale_coordinates_keeps_the_unit_triangle():
    """The case GEOS gets wrong (see `coordinate`): our hull is the unit triangle."""
    pts = np.array([(0.0, 0.0), (0.0, 1.0), (0.0, 6.122398095007938e-290), (1.0, 0.0), (-2.358539900679011e-241, 0.0)])
    h = g.convex_hull(pts)
    assert abs(g.polygon_area(h) - 0.5) <= 1e-12
    assert _strictly_convex_ccw(h)


def test_an_edge_an_ulp_long_cuts_nothing_away():
    """Found by hypothesis on a loaded CI-like box: a vertex repeated an ulp off its neighbour made
    an edge whose direction was rounding noise, and as a half-plane it clipped b away entirely."""
    a = np.array([(0.40079986863460343, -0.8871924661454567), (0.40079986863460326, -0.8871924661454564),
                  (-0.23509782401382492, 0.9389980936799309), (-0.6445700317279605, 0.524698088804796),
                  (-0.672150154211753, 0.2276693114516028)])
    b = np.array([(0.09839567296332022, -0.5385759263305788), (0.41717635644258644, -0.5029577585820193),
                  (0.36181338140261976, -0.4506623297408105)])
    _, area = _check_intersection([a, b])
    assert area == pytest.approx(0.003136429568444905, rel=1e-9)
    _, without_the_repeat = g.intersect_convex([np.delete(a, 1, axis=0), b])
    assert area == pytest.approx(without_the_repeat, rel=1e-12)


def test_fit_plane_near_a_known_normal_ignores_a_steeper_plane_with_more_support():
    """A thin noisy slab of table points crossed by a wall: unconstrained, RANSAC takes the wall
    (more points); told the table's normal to within 8°, it takes the table."""
    rng = np.random.default_rng(4)
    table = np.c_[rng.uniform(-0.5, 0.5, 150), rng.normal(0, 0.006, 150), rng.uniform(-0.3, 0.3, 150)]
    wall = np.c_[rng.uniform(-0.5, 0.5, 400), rng.uniform(-0.03, 0.03, 400), np.full(400, 0.35)]
    pts = np.vstack([table, wall])
    assert abs(g.fit_plane(pts, threshold=0.015, rng=0).normal[2]) > 0.99  # the wall
    fit = g.fit_plane(pts, threshold=0.015, rng=0, normal_near=(np.array([0.0, 1.0, 0.0]), 8.0))
    assert math.degrees(math.acos(min(1.0, abs(float(fit.normal[1]))))) < 2.0
    assert fit.inliers[:150].mean() > 0.9
    with pytest.raises(ValueError, match="within 8 degrees"):
        g.fit_plane(wall, threshold=0.015, normal_near=(np.array([0.0, 1.0, 0.0]), 8.0))


def test_inside_convex_agrees_with_shapely_in_either_orientation():
    rng = np.random.default_rng(4)
    poly = rng.normal(size=(9, 2))
    pts = rng.uniform(-2.5, 2.5, size=(400, 2))
    want = np.array([Polygon(g.convex_hull(poly)).contains(shapely.Point(p)) for p in pts])
    assert np.array_equal(g.inside_convex(pts, poly), want)
    assert np.array_equal(g.inside_convex(pts, poly[::-1]), want)
    # Within a tolerance of the hull: a point just outside an edge counts.
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert g.inside_convex([[0.5, -0.01]], square, tol=0.02).tolist() == [True]
    assert g.inside_convex([[0.5, -0.01]], square).tolist() == [False]
