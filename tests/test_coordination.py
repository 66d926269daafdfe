"""Coordination (paper, "Coordination Server"): poses and hulls through the shared frame P'.

The ground truth is a shared virtual world V = P' in which every seat k's physical table frame
P_k sits rotated about the table's y axis by its seat angle. Each peer has its own random SLAM
frame and its own table somewhere in it. A camera of peer A, pushed through the wire path
(A's table → P' → B's table → B's SLAM frame), must land where the world says.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from coplanar.shared import geometry as g

TOL = 1e-9


def _random_pose(rng: np.random.Generator, spread: float = 3.0) -> np.ndarray:
    return g.from_pq(rng.uniform(-spread, spread, 3), rng.normal(size=4))


def _seat_world(k: int, n: int, mode: str) -> np.ndarray:
    """T_V_Pk built independently of table_to_shared: Rodrigues about +y by the seat angle."""
    theta = 2 * math.pi * k / n if mode == "collaboration" else 0.0
    return g.se3(g.rotation_about([0.0, 1.0, 0.0], theta), np.zeros(3))


def _azimuth(p: np.ndarray) -> float:
    """Angle of a right-handed turn about +y from the table's +x axis to p, in [0, 2π)."""
    return math.atan2(-p[2], p[0]) % (2 * math.pi)


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def test_seat_angle():
    assert g.seat_angle(0, 4, "collaboration") == 0.0
    assert g.seat_angle(1, 4, "collaboration") == pytest.approx(math.pi / 2)
    assert g.seat_angle(1, 2, "collaboration") == pytest.approx(math.pi)
    assert g.seat_angle(7, 8, "collaboration") == pytest.approx(2 * math.pi * 7 / 8)
    assert g.seat_angle(3, 4, "classroom") == 0.0
    assert g.seat_angle(None, 4, "collaboration") == 0.0
    assert g.seat_angle(None, 0, "classroom") == 0.0
    for bad in [(4, 4, "collaboration"), (-1, 4, "collaboration"), (0, 0, "collaboration"), (0, 1, "lecture")]:
        with pytest.raises(ValueError):
            g.seat_angle(*bad)


def test_table_to_shared_sign_convention():
    theta = 0.3
    T = g.table_to_shared(theta)
    assert np.allclose(T[:3, :3], g.rot_y(theta))
    assert np.allclose(T[:3, 3], 0.0)
    # P' = rot_y(θ) · P: the table's +x lands at azimuth θ in P', its +y stays +y.
    x_shared = T @ [1.0, 0.0, 0.0, 1.0]
    assert np.allclose(x_shared[:3], [math.cos(theta), 0.0, -math.sin(theta)])
    assert _azimuth(x_shared[:3]) == pytest.approx(theta)
    assert np.allclose(T @ [0.0, 1.0, 0.0, 1.0], [0.0, 1.0, 0.0, 1.0])


@pytest.mark.parametrize("theta", [0.0, 0.4, math.pi / 2, math.pi, 4.0, -2.5])
def test_hull_rotation_agrees_with_the_pose_rotation(theta):
    rng = np.random.default_rng(int(1000 * abs(theta)))
    xz = g.convex_hull(rng.uniform(-1, 1, (30, 2)))
    shared = g.hull_to_shared(xz, theta)
    pts3 = np.c_[xz[:, 0], np.zeros(len(xz)), xz[:, 1]]
    via_pose = g.transform_points(g.table_to_shared(theta), pts3)
    assert np.allclose(via_pose[:, 1], 0.0)
    assert np.allclose(shared, via_pose[:, [0, 2]], atol=1e-14)
    # A rotation keeps the counter-clockwise order and the area; the inverse undoes it.
    assert g.polygon_area(shared) == pytest.approx(g.polygon_area(xz), rel=1e-12)
    assert g.polygon_area(shared) > 0
    assert np.allclose(g.hull_from_shared(shared, theta), xz, atol=1e-14)
    assert np.allclose(g.hull_to_shared(g.hull_from_shared(xz, theta), theta), xz, atol=1e-14)


@pytest.mark.parametrize("mode", ["classroom", "collaboration"])
@pytest.mark.parametrize("n", range(1, 9))
def test_avatar_lands_where_the_shared_world_says(n, mode):
    rng = np.random.default_rng(100 * n + (mode == "classroom"))
    # Per seat: a random SLAM frame with a random table in it, and a random camera on that side.
    T_SP = [_random_pose(rng) for _ in range(n)]
    T_VP = [_seat_world(k, n, mode) for k in range(n)]
    T_VC = [_random_pose(rng, spread=1.5) for _ in range(n)]
    T_SC = [g.compose(T_SP[k], g.inv_se3(T_VP[k]), T_VC[k]) for k in range(n)]
    for i in range(n):
        theta_i = g.seat_angle(i, n, mode)
        wire = g.camera_in_shared(T_SP[i], T_SC[i], theta_i)
        # On the wire the pose is exactly the camera in the shared world, as (p, q).
        assert np.allclose(wire, T_VC[i], atol=TOL)
        p, q = g.to_pq(wire)
        assert q[3] >= 0
        received = g.from_pq(p, q)
        for j in range(n):
            theta_j = g.seat_angle(j, n, mode)
            avatar = g.avatar_in_slam(T_SP[j], theta_j, received)
            # Direct construction: A's camera from the world into B's table, then B's SLAM frame.
            expected = g.compose(T_SP[j], g.inv_se3(T_VP[j]), T_VC[i])
            assert np.allclose(avatar, expected, atol=TOL)
            R = avatar[:3, :3]
            assert np.allclose(R.T @ R, np.eye(3), atol=TOL)
            if i == j:
                # A peer's own camera, sent round the wire, comes back where its SLAM put it.
                assert np.allclose(avatar, T_SC[i], atol=TOL)


@pytest.mark.parametrize("mode", ["classroom", "collaboration"])
@pytest.mark.parametrize("n", range(1, 9))
def test_avatars_sit_around_the_table_at_seat_angles(n, mode):
    """Peer i's camera, on the +x axis of its own table, appears around B's table at 360°/N·(i - j).

    Derivation: camera i at c = (r, h, 0) in P_i; on the wire c' = rot_y(θ_i)·c; peer j reads it
    into its table with rot_y(-θ_j), giving rot_y(θ_i - θ_j)·(r, h, 0) = (r cos φ, h, -r sin φ)
    with φ = θ_i - θ_j, i.e. azimuth atan2(-z, x) = φ, at the same radius r and height h.
    """
    rng = np.random.default_rng(7 * n + (mode == "classroom"))
    tables = []
    for _ in range(n):
        # A table from a real fit: noise-free points of a random plane in a random SLAM frame,
        # and the camera centre at the moment of the plane estimate.
        T_true = _random_pose(rng)
        local = np.c_[rng.uniform(-0.6, 0.6, 200), np.zeros(200), rng.uniform(-0.4, 0.4, 200)]
        pts = g.transform_points(T_true, local)
        cam0 = g.transform_points(T_true, [[rng.uniform(0.5, 1.5), rng.uniform(0.3, 0.8), rng.uniform(-1, 1)]])[0]
        fit = g.fit_plane(pts, threshold=1e-6, rng=0)
        T_SP = g.plane_pose(fit, pts, cam0)
        c_P = g.points_to_table(T_SP, cam0[None])[0]
        assert c_P[0] > 0 and c_P[1] > 0 and abs(c_P[2]) < 1e-9
        T_SC = g.se3(g.rotation_about(rng.normal(size=3), rng.uniform(0, math.pi)), cam0)
        tables.append((T_SP, T_SC, c_P))
    for i in range(n):
        T_SP_i, T_SC_i, c_i = tables[i]
        theta_i = g.seat_angle(i, n, mode)
        wire = g.camera_in_shared(T_SP_i, T_SC_i, theta_i)
        for j in range(n):
            T_SP_j = tables[j][0]
            theta_j = g.seat_angle(j, n, mode)
            avatar_S = g.avatar_in_slam(T_SP_j, theta_j, wire)
            pos_P = g.points_to_table(T_SP_j, avatar_S[None, :3, 3])[0]
            r = math.hypot(pos_P[0], pos_P[2])
            assert r == pytest.approx(c_i[0], abs=1e-9)
            assert pos_P[1] == pytest.approx(c_i[1], abs=1e-9)
            want = 2 * math.pi / n * (i - j) if mode == "collaboration" else 0.0
            assert _angle_diff(_azimuth(pos_P), want % (2 * math.pi)) < 1e-9
    if mode == "collaboration" and n == 2:
        # The paper's two-user case: the other user sits on the opposite side of the table.
        wire = g.camera_in_shared(tables[1][0], tables[1][1], g.seat_angle(1, 2, mode))
        pos = g.points_to_table(tables[0][0], g.avatar_in_slam(tables[0][0], 0.0, wire)[None, :3, 3])[0]
        assert pos[0] < 0 and abs(pos[2]) < 1e-9


@pytest.mark.parametrize("n", range(1, 9))
def test_hulls_meet_in_the_shared_frame(n):
    """A table hull sent by seat i and read back by seat j is i's table turned by θ_i - θ_j."""
    rng = np.random.default_rng(n)
    for i in range(n):
        theta_i = g.seat_angle(i, n, "collaboration")
        table_i = g.convex_hull(rng.uniform([-0.6, -0.4], [0.6, 0.4], (40, 2)))
        on_wire = g.hull_to_shared(table_i, theta_i)
        assert g.polygon_area(on_wire) > 0
        for j in range(n):
            theta_j = g.seat_angle(j, n, "collaboration")
            seen_by_j = g.hull_from_shared(on_wire, theta_j)
            pts3 = np.c_[table_i[:, 0], np.zeros(len(table_i)), table_i[:, 1]]
            turned = g.transform_points(g.se3(g.rot_y(theta_i - theta_j), np.zeros(3)), pts3)
            assert np.allclose(seen_by_j, turned[:, [0, 2]], atol=1e-12)


def test_intersection_of_seated_tables():
    # Classroom: θ = 0 for all, so the shared polygons are the table hulls themselves and the
    # usable area is that of the smallest nested table.
    big = np.array([[-0.6, -0.4], [0.6, -0.4], [0.6, 0.4], [-0.6, 0.4]])
    small = 0.5 * big
    shared = [g.hull_to_shared(h, g.seat_angle(k, 2, "classroom")) for k, h in enumerate([big, small])]
    _, area = g.intersect_convex(shared)
    assert area == pytest.approx(g.polygon_area(small))
    # Collaboration with two seats: the second table is turned 180°, a centred rectangle maps onto
    # itself, so the area is unchanged.
    shared = [g.hull_to_shared(h, g.seat_angle(k, 2, "collaboration")) for k, h in enumerate([big, small])]
    _, area = g.intersect_convex(shared)
    assert area == pytest.approx(g.polygon_area(small))
    # Four seats: the 0.96 m × 0.64 m table turned by 90° is 0.64 m along x and 0.96 m along z;
    # over the 1.2 m × 0.8 m table that leaves 0.64 m × 0.8 m.
    mid = 0.8 * big
    shared = [g.hull_to_shared(big, 0.0), g.hull_to_shared(mid, g.seat_angle(1, 4, "collaboration"))]
    pts, area = g.intersect_convex(shared)
    assert area == pytest.approx(0.64 * 0.8)
    assert np.allclose(np.abs(pts).max(axis=0), [0.32, 0.4])
    assert g.polygon_area(pts) > 0


def test_points_to_table_inverts_the_table_pose():
    rng = np.random.default_rng(3)
    T_SP = _random_pose(rng)
    local = rng.normal(size=(20, 3))
    pts_S = g.transform_points(T_SP, local)
    assert np.allclose(g.points_to_table(T_SP, pts_S), local, atol=1e-12)
