"""Plane estimation over time: lock only when stable, no jitter after lock, growing hull, re-lock."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from coplanar.peer.plane import PlaneConfig, PlaneEstimator
from coplanar.shared.geometry import rotation_about, se3

# A tilted table in an arbitrary SLAM frame: T_S_table maps table coords (x, y up, z) to S.
R_TABLE = rotation_about(np.array([1.0, 0.3, -0.2]), 0.7)
T_TABLE = se3(R_TABLE, np.array([0.4, -0.2, 1.5]))
CENTRE = T_TABLE[:3, 3]
CAMERA = (T_TABLE @ np.array([0.0, 1.0, -1.2, 1.0]))[:3]


def table_points(rng, x_range, z_range, n=400, noise=0.002, clutter=100):
    """Points on part of the table, plus clutter off the plane and a far coplanar strip."""
    x = rng.uniform(*x_range, n)
    z = rng.uniform(*z_range, n)
    y = rng.normal(0.0, noise, n)
    local = [np.column_stack([x, y, z])]
    local.append(np.column_stack([rng.uniform(-1, 1, clutter), rng.uniform(0.05, 0.6, clutter),
                                  rng.uniform(-1, 1, clutter)]))
    # A wall crossing the table's height 3 m away: coplanar but not the table.
    local.append(np.column_stack([rng.uniform(-1, 1, 40), rng.normal(0, noise, 40), np.full(40, 3.0)]))
    pts = np.concatenate(local)
    return (T_TABLE[:3, :3] @ pts.T).T + T_TABLE[:3, 3]


def to_table(est, pts_S):
    T = np.linalg.inv(est.T_SP)
    return (T[:3, :3] @ pts_S.T).T + T[:3, 3]


def test_locks_after_stable_estimates_and_hull_grows_to_whole_table():
    rng = np.random.default_rng(1)
    est = PlaneEstimator(PlaneConfig(stable_estimates=4, check_every=2))
    updates = [est.update(table_points(rng, (-0.6, 0.0), (-0.4, 0.4)), CAMERA) for _ in range(4)]
    assert [u.locked for u in updates] == [False, False, False, True]
    assert updates[-1].frame_changed and updates[-1].hull_changed
    normal_S = T_TABLE[:3, 1]
    assert np.degrees(np.arccos(abs(est.T_SP[:3, 1] @ normal_S))) < 0.5
    assert est.T_SP[:3, 1] @ (CAMERA - est.T_SP[:3, 3]) > 0  # y toward the camera
    half = Polygon(est.hull).area
    T_locked = est.T_SP.copy()
    grew = False
    for _ in range(20):  # the camera now sees the other half of the table
        u = est.update(table_points(rng, (0.0, 0.6), (-0.4, 0.4)), CAMERA)
        grew |= u.hull_changed
        assert not u.frame_changed
    assert grew
    np.testing.assert_array_equal(est.T_SP, T_locked)  # no jitter
    # The hull is the whole 1.2 x 0.8 table, in the locked table frame, and not the wall strip.
    corners_S = (T_TABLE[:3, :3] @ np.array([[-0.6, 0, -0.4], [0.6, 0, -0.4], [0.6, 0, 0.4],
                                               [-0.6, 0, 0.4]]).T).T + T_TABLE[:3, 3]
    true_xz = to_table(est, corners_S)[:, [0, 2]]
    true_poly = Polygon(true_xz).convex_hull
    hull_poly = Polygon(est.hull)
    iou = hull_poly.intersection(true_poly).area / hull_poly.union(true_poly).area
    assert iou > 0.93 and hull_poly.area > 1.8 * half


def test_unstable_estimates_do_not_lock():
    rng = np.random.default_rng(2)
    est = PlaneEstimator(PlaneConfig(stable_estimates=3))
    for k in range(6):
        R = rotation_about(np.array([0.0, 0.0, 1.0]), 0.2 * (k % 2))  # alternates by 11°
        pts = table_points(rng, (-0.5, 0.5), (-0.4, 0.4), clutter=0)
        pts = (R @ (pts - CAMERA).T).T + CAMERA
        assert not est.update(pts, CAMERA).locked


def test_small_changes_ignored_large_sustained_change_relocks_and_reset_forces():
    rng = np.random.default_rng(3)
    cfg = PlaneConfig(stable_estimates=2, check_every=1, relock_estimates=5, relock_deg=6.0)
    est = PlaneEstimator(cfg)
    for _ in range(2):
        est.update(table_points(rng, (-0.5, 0.5), (-0.4, 0.4)), CAMERA)
    T0 = est.T_SP.copy()
    # Tilts about the table's centre: the wobble of a re-fitted plane, not a camera motion.
    for k in range(10):  # a ±2° wobble: below the re-lock threshold, and it averages out: the frame stays
        small = rotation_about(T_TABLE[:3, 0], np.radians(2.0 if k % 2 else -2.0))
        pts = table_points(rng, (-0.5, 0.5), (-0.4, 0.4))
        assert not est.update((small @ (pts - CENTRE).T).T + CENTRE, CAMERA).frame_changed
    np.testing.assert_array_equal(est.T_SP, T0)
    big = rotation_about(T_TABLE[:3, 0], np.radians(15.0))
    changed = []
    for _ in range(6):  # a 15° change held over several estimates moves the frame once
        pts = table_points(rng, (-0.5, 0.5), (-0.4, 0.4))
        changed.append(est.update((big @ (pts - CENTRE).T).T + CENTRE, CAMERA).frame_changed)
    assert changed == [False, False, False, False, True, False]
    assert est.relocks == 1
    assert np.degrees(np.arccos(np.clip(est.T_SP[:3, 1] @ T0[:3, 1], -1, 1))) == pytest.approx(15.0, abs=1.0)
    est.reset()
    assert not est.locked and len(est.hull) == 0


def test_too_few_points_is_not_an_estimate():
    est = PlaneEstimator()
    u = est.update(np.zeros((5, 3)), CAMERA)
    assert not u.locked and est.estimates == 0


def _patch(rng, half, n, noise):
    """Noisy points on a centred patch of the table only (no clutter): what a young map sees."""
    local = np.column_stack([rng.uniform(-half[0], half[0], n), rng.normal(0.0, noise, n),
                             rng.uniform(-half[1], half[1], n)])
    return (T_TABLE[:3, :3] @ local.T).T + T_TABLE[:3, 3]


def test_locked_plane_settles_in_few_steps_as_inliers_accumulate():
    normal_S = T_TABLE[:3, 1]

    def err(T):
        return np.degrees(np.arccos(np.clip(abs(T[:3, 1] @ normal_S), -1, 1)))

    for seed in (5, 7, 9):
        rng = np.random.default_rng(seed)
        cfg = PlaneConfig(threshold=0.02, stable_estimates=2, check_every=1000, cell=0.03, link_cells=2,
                          agree_deg=10.0, agree_offset=0.05)
        est = PlaneEstimator(cfg)
        for _ in range(2):  # locked from a 12 cm patch: a degree or two off
            est.update(_patch(rng, (0.06, 0.06), 40, 0.006), CAMERA)
        first = err(est.T_SP)
        origin = est.T_SP[:3, 3].copy()
        changes = sum(est.update(_patch(rng, (0.6, 0.4), 40, 0.006), CAMERA).frame_changed for _ in range(200))
        assert first > 0.9
        assert err(est.T_SP) < 0.3
        # A handful of discrete steps (inliers doubling), never a change every frame, and the
        # origin only slides onto the refitted plane.
        assert 1 <= changes == est.refines <= 4
        assert np.linalg.norm(est.T_SP[:3, 3] - origin) < 0.01


def _plane_points(rng, T, x_range, z_range, n, noise=0.002):
    """n points on the y = 0 plane of frame T (table coords), in S."""
    local = np.column_stack([rng.uniform(*x_range, n), rng.normal(0.0, noise, n), rng.uniform(*z_range, n)])
    return (T[:3, :3] @ local.T).T + T[:3, 3]


# A floor 0.75 m below the table (in the table's frame: y = -0.75), much larger in view.
T_FLOOR = T_TABLE @ se3(np.eye(3), np.array([0.0, -0.75, 0.0]))


def test_the_table_is_chosen_over_a_floor_that_dominates_the_view():
    """A walk-up: the floor fills most of the view, the table is nearer (issue 15)."""
    rng = np.random.default_rng(7)
    est = PlaneEstimator(PlaneConfig(stable_estimates=3))
    for _ in range(3):
        pts = np.vstack([_plane_points(rng, T_TABLE, (-0.6, 0.6), (-0.4, 0.4), 250),
                         _plane_points(rng, T_FLOOR, (-2.5, 2.5), (-3.0, 1.0), 700)])
        est.update(pts, CAMERA)
    assert est.locked
    assert np.degrees(np.arccos(abs(est.T_SP[:3, 1] @ T_TABLE[:3, 1]))) < 1.0
    # On the table's plane, not the floor's: the origin is within a centimetre of it.
    assert abs(T_TABLE[:3, 1] @ (est.T_SP[:3, 3] - CENTRE)) < 0.01
    assert "nearest" in est.last_event


def test_a_marker_prior_picks_its_plane_even_when_another_is_nearer():
    """With a marker the table is the plane it lies on: a nearer shelf loses (issue 15)."""
    from types import SimpleNamespace

    rng = np.random.default_rng(8)
    T_SHELF = T_TABLE @ se3(np.eye(3), np.array([0.0, 0.45, -0.6]))  # 45 cm above, nearer the camera
    n = T_TABLE[:3, 1]
    prior = SimpleNamespace(normal=n, offset=-float(n @ CENTRE), centre=CENTRE)
    est = PlaneEstimator(PlaneConfig(stable_estimates=3))
    for _ in range(3):
        pts = np.vstack([_plane_points(rng, T_TABLE, (-0.6, 0.6), (-0.4, 0.4), 150),
                         _plane_points(rng, T_SHELF, (-0.8, 0.8), (-0.2, 0.2), 400)])
        est.update(pts, CAMERA, prior=prior)
    assert est.locked and "marker" in est.last_event
    assert abs(n @ (est.T_SP[:3, 3] - CENTRE)) < 0.01
    # Without the prior the nearer, better supported shelf would have been taken.
    plain = PlaneEstimator(PlaneConfig(stable_estimates=3))
    for _ in range(3):
        pts = np.vstack([_plane_points(rng, T_TABLE, (-0.6, 0.6), (-0.4, 0.4), 150),
                         _plane_points(rng, T_SHELF, (-0.8, 0.8), (-0.2, 0.2), 400)])
        plain.update(pts, CAMERA)
    assert abs(n @ (plain.T_SP[:3, 3] - CENTRE) - 0.45) < 0.01


def test_a_plane_too_large_for_a_table_is_refused_and_the_next_one_locked():
    """Only a floor in view at first: it locks, grows past 6 m², is refused, and the table
    (once in view) is locked instead; the floor never comes back."""
    rng = np.random.default_rng(9)
    est = PlaneEstimator(PlaneConfig(stable_estimates=2, max_extent=6.0))
    refused = False
    for _ in range(12):
        u = est.update(_plane_points(rng, T_FLOOR, (-2.0, 2.0), (-3.0, 0.5), 800), CAMERA)
        refused |= not u.locked and u.frame_changed
    assert refused and "too large" in est.last_event and len(est.refused) == 1
    for _ in range(4):
        pts = np.vstack([_plane_points(rng, T_TABLE, (-0.6, 0.6), (-0.4, 0.4), 200),
                         _plane_points(rng, T_FLOOR, (-2.0, 2.0), (-3.0, 0.5), 800)])
        est.update(pts, CAMERA)
    assert est.locked
    assert abs(T_TABLE[:3, 1] @ (est.T_SP[:3, 3] - CENTRE)) < 0.01
    assert Polygon(est.hull).area < 1.5


def test_a_farther_plane_seen_for_long_does_not_take_the_table_away():
    """An orbit looks past the table at the floor for seconds: without a marker the locked
    table stays (the rule is the nearest plane), where 12 disagreeing estimates used to re-lock."""
    rng = np.random.default_rng(10)
    est = PlaneEstimator(PlaneConfig(stable_estimates=2, check_every=1, relock_estimates=5))
    for _ in range(2):
        est.update(_plane_points(rng, T_TABLE, (-0.6, 0.6), (-0.4, 0.4), 300), CAMERA)
    T0 = est.T_SP.copy()
    for _ in range(20):
        est.update(_plane_points(rng, T_FLOOR, (-2.0, 2.0), (-3.0, 0.5), 800), CAMERA)
    assert est.relocks == 0
    np.testing.assert_array_equal(est.T_SP, T0)


def test_with_a_marker_the_table_is_its_plane_at_the_height_of_the_maps_points():
    """Grazing-view map points scatter a few degrees from frame to frame and never agree long
    enough to lock (report room 2204, 48 metric frames). With a marker, its normal is the
    table's and the map's points give only the height: one frame locks it, tilted as the marker
    is, at the points' median height, which a map 1.5 % off in scale puts 1.5 cm from where
    the marker's metric pose says (issue 15)."""
    from types import SimpleNamespace

    rng = np.random.default_rng(12)
    n = T_TABLE[:3, 1]
    prior = SimpleNamespace(normal=n, offset=-float(n @ CENTRE) - 0.015, centre=CENTRE + 0.015 * n)
    est = PlaneEstimator(PlaneConfig(threshold=0.015, stable_estimates=4))
    # Points scattered along the camera's rays (the depth error of a grazing view), and a shelf.
    pts = _plane_points(rng, T_TABLE, (-0.6, 0.6), (-0.4, 0.4), 120, noise=0.0)
    rays = (pts - CAMERA) / np.linalg.norm(pts - CAMERA, axis=1, keepdims=True)
    pts = pts + rays * rng.normal(0.0, 0.012, (len(pts), 1))
    shelf = _plane_points(rng, T_TABLE @ se3(np.eye(3), np.array([0.0, 0.3, -0.5])), (-0.5, 0.5), (-0.2, 0.2), 300)
    u = est.update(np.vstack([pts, shelf]), CAMERA, prior=prior)
    assert u.locked and u.frame_changed and "marker's plane" in est.last_event
    assert np.degrees(np.arccos(min(1.0, abs(float(est.T_SP[:3, 1] @ n))))) < 1e-6
    assert abs(n @ (est.T_SP[:3, 3] - CENTRE)) < 0.003  # the points' height, not the prior's 1.5 cm
    # A better view of the marker turns the plane: a refit follows it (normal from the marker).
    turned = rotation_about(T_TABLE[:3, 0], np.radians(0.5)) @ n
    est_prior = SimpleNamespace(normal=turned, offset=-float(turned @ CENTRE), centre=CENTRE)
    changed = 0
    for _ in range(6):
        more = _plane_points(rng, T_TABLE, (-0.6, 0.6), (-0.4, 0.4), 120, noise=0.004)
        changed += est.update(more, CAMERA, prior=est_prior).frame_changed
    assert changed >= 1 and "refined" in est.last_event
    assert np.degrees(np.arccos(min(1.0, abs(float(est.T_SP[:3, 1] @ turned))))) < 1e-6
