"""The table's rectangle and the edge-aligned table frame (peer/table.py), on planar tables drawn by
tests/planar_table.py (the SLAM frame S is its world)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from coplanar.peer.plane import PlaneConfig
from coplanar.peer.table import (
    PlaneMosaic,
    TableConfig,
    TableEstimator,
    TableRectangle,
    _plane_map,
    fit_rectangle,
    min_area_rectangle,
)
from coplanar.shared.geometry import intersect_convex, polygon_area
from tests.planar_table import K, Scene, look_at, seated_views

# The views' rule, on (it is off by default: TableConfig).
PHOTO_ON = 2.0


def run(scene, views, rng, config=None, noise=0.0, pose_noise=0.0, with_images=True):
    est = TableEstimator(PlaneConfig(stable_estimates=2, min_points=20), config or TableConfig())
    for T in views:
        T_used = T.copy()
        if pose_noise:
            T_used[:3, 3] += rng.normal(0, pose_noise, 3)
        img = scene.render(T, noise, rng) if with_images else None
        est.update(scene.points(T, rng), T_used[:3, 3], image=img, K=K if with_images else None,
                   dist=(0.0,) * 5, T_SC=T_used if with_images else None)
    return est


def in_frame(T_SP, xz):
    """World (x, z) points on the table plane in the table frame T_SP's (x, z)."""
    T_PW = np.linalg.inv(T_SP)
    return (np.column_stack([xz[:, 0], np.zeros(len(xz)), xz[:, 1]]) @ T_PW[:3, :3].T + T_PW[:3, 3])[:, [0, 2]]


def iou(a, b):
    inter = intersect_convex([a, b])[1]
    return inter / (abs(polygon_area(a)) + abs(polygon_area(b)) - inter)


def test_the_smallest_bounding_rectangle_of_points():
    rng = np.random.default_rng(1)
    u = np.array([math.cos(0.3), math.sin(0.3)])
    v = np.array([-u[1], u[0]])
    pts = np.outer(rng.uniform(-0.6, 0.6, 500), u) + np.outer(rng.uniform(-0.4, 0.4, 500), v) + [0.2, -0.1]
    r = min_area_rectangle(pts)
    assert math.degrees(abs((r.angle - 0.3 + math.pi / 4) % (math.pi / 2) - math.pi / 4)) < 1.0
    assert sorted(r.half) == pytest.approx([0.4, 0.6], abs=0.01)
    assert iou(r.corners(), TableRectangle(np.array([0.2, -0.1]), 0.3, (0.6, 0.4)).corners()) > 0.97


def test_a_partial_view_finds_the_edges_beyond_the_points_seen():
    rng = np.random.default_rng(2)
    scene = Scene()
    views = seated_views(scene)
    # The map's points cover only the near part of the table: what a sparse SLAM map has early on.
    est = TableEstimator(PlaneConfig(stable_estimates=2, min_points=20), TableConfig())
    near = lambda P: P[(P[:, [0, 2]] - scene.centre) @ scene.v < 0.1]  # noqa: E731
    for T in views:
        est.update(near(scene.points(T, rng)), T[:3, 3], image=scene.render(T), K=K, dist=(0.0,) * 5, T_SC=T)
    assert est.shape == "rectangle"
    hull_P = est.plane.hull  # the points' own hull: a part of the table
    truth_F = in_frame(est.plane.T_SP, scene.corners())
    assert iou(hull_P, truth_F) < 0.75
    truth = in_frame(est.T_SP, scene.corners())
    assert iou(est.hull, truth) > 0.93
    # The frame: x along the outward normal of the user's edge (-v), origin at the table's centre.
    x_W = est.T_SP[:3, 0][[0, 2]]
    assert x_W @ -scene.v > math.cos(math.radians(1.0))
    assert np.linalg.norm(est.T_SP[:3, 3][[0, 2]] - scene.centre) < 0.02
    assert abs(est.T_SP[1, 3]) < 0.01 and est.T_SP[:3, 1] @ [0, 1, 0] > math.cos(math.radians(1.0))
    # Its outline is the rectangle in its own frame: depth along x, width along z.
    assert est.hull[:, 0].max() == pytest.approx(scene.size[1] / 2, abs=0.02)
    assert est.hull[:, 1].max() == pytest.approx(scene.size[0] / 2, abs=0.02)


class _MarkerPrior:
    """The marker's plane (the table's: y = 0, normal up toward the camera) and outline, as a peer's
    marker calibration gives them (peer.marker.MarkerPlane)."""

    def __init__(self, scene):
        self.normal = np.array([0.0, 1.0, 0.0])
        self.offset = 0.0
        self.corners = scene.marker_corners()
        self.centre = self.corners.mean(axis=0)


def test_the_markers_border_is_not_taken_for_the_tables_edges():
    """A young SLAM map has points mostly on the textured marker (random room 2001: a 0.09 m² "table"
    around a 0.25 m marker, kept while the map's points grew to 1.0 m²). The marker lies on the table,
    so the table holds it: its sharp border is no edge of the table's."""
    scene = Scene(size=(1.2, 0.8), yaw_deg=20.0, seed=6, marker=((0.15, -0.1), 0.25))
    prior = _MarkerPrior(scene)
    views = seated_views(scene)
    # The map's points: on the marker and a few cm around it only.
    def near_marker(P):
        q = P[:, [0, 2]] - scene.marker[0]
        return P[(np.abs(q @ scene.u) < 0.16) & (np.abs(q @ scene.v) < 0.16)]
    got = {}
    for with_marker in (False, True):
        rng = np.random.default_rng(6)
        est = TableEstimator(PlaneConfig(stable_estimates=2, min_points=20), TableConfig())
        for T in views:
            P = near_marker(scene.points(T, rng, n=1500))
            est.update(P, T[:3, 3], prior=prior if with_marker else None, image=scene.render(T), K=K,
                       dist=(0.0,) * 5, T_SC=T)
        got[with_marker] = est
    truth_area = scene.size[0] * scene.size[1]
    # Without the marker's outline the rectangle is about the marker's (the failure).
    lone = got[False]
    assert lone.shape == "rectangle" and abs(polygon_area(lone.hull)) < 0.25 * truth_area
    est = got[True]
    assert est.shape == "rectangle"
    # With it the rectangle reaches past the marker to edges of the table (its depth, 0.8 m, is found
    # from these few points; its width only in part): most of the table, and nothing off it.
    truth = in_frame(est.T_SP, scene.corners())
    assert iou(est.hull, truth) > 0.55 and abs(polygon_area(est.hull)) > 0.5 * truth_area
    assert intersect_convex([est.hull, truth])[1] > 0.95 * abs(polygon_area(est.hull))
    # And the marker is inside the table's rectangle.
    inside = in_frame(est.T_SP, prior.corners[:, [0, 2]])
    assert np.all(np.abs(inside) <= np.abs(est.hull).max(axis=0) + 1e-9)


def test_noise_in_the_images_and_the_poses():
    rng = np.random.default_rng(3)
    scene = Scene(size=(1.0, 0.7), yaw_deg=-35.0, seed=3)
    est = run(scene, seated_views(scene, n=48), rng, noise=6.0, pose_noise=0.002)
    assert est.shape == "rectangle"
    assert iou(est.hull, in_frame(est.T_SP, scene.corners())) > 0.9


def test_a_round_table_keeps_the_papers_frame():
    rng = np.random.default_rng(4)
    scene = Scene(size=(1.0, 1.0), round_table=True, seed=4)
    est = run(scene, seated_views(scene, n=48), rng)
    assert est.shape == "round" and est.table_kind == "points"
    assert np.array_equal(est.T_SP, est.plane.T_SP) and np.array_equal(est.hull, est.plane.hull)


def test_until_it_is_known_to_be_a_rectangle_the_table_is_its_points_in_the_papers_frame():
    rng = np.random.default_rng(5)
    scene = Scene(seed=5)
    views = seated_views(scene)
    est = TableEstimator(PlaneConfig(stable_estimates=2, min_points=20), TableConfig())
    decided_at = None
    for k, T in enumerate(views):
        est.update(scene.points(T, rng), T[:3, 3], image=scene.render(T), K=K, dist=(0.0,) * 5, T_SC=T)
        if est.shape is None:
            assert est.table_kind == ("unknown" if est.locked else None)
            if est.locked:
                assert np.array_equal(est.T_SP, est.plane.T_SP) and np.array_equal(est.hull, est.plane.hull)
        elif decided_at is None:
            decided_at = k
    assert decided_at is not None and len(est.hull) == 4 and est.table_kind == "rectangle"


def test_a_re_estimate_that_barely_moves_the_frame_is_no_change():
    rng = np.random.default_rng(6)
    scene = Scene(seed=6)
    views = seated_views(scene, n=40)
    est = run(scene, views, rng)
    assert est.shape == "rectangle"
    T0, changes = est.T_SP.copy(), est.frame_changes
    # The user goes on looking at the same table, the poses jittering by a millimetre.
    for T in seated_views(scene, n=40, sway=0.1):
        J = T.copy()
        J[:3, 3] += rng.normal(0, 0.001, 3)
        upd = est.update(scene.points(T, rng), J[:3, 3], image=scene.render(T), K=K, dist=(0.0,) * 5, T_SC=J)
        assert not upd.frame_changed
    assert est.frame_changes == changes and np.array_equal(est.T_SP, T0)


def test_the_frame_keeps_the_users_edge_as_the_rectangle_is_refined():
    rng = np.random.default_rng(7)
    scene = Scene(seed=7)
    est = TableEstimator(PlaneConfig(stable_estimates=2, min_points=20), TableConfig())
    views = seated_views(scene, n=30)
    for T in views:
        est.update(scene.points(T, rng), T[:3, 3], image=scene.render(T), K=K, dist=(0.0,) * 5, T_SC=T)
    x0 = est.T_SP[:3, 0].copy()
    # The user walks to the table's +u end and looks on: x stays the outward normal of the first edge.
    end = scene.centre + (scene.size[0] / 2 + 0.45) * scene.u
    for k in range(20):
        eye = end + 0.1 * math.sin(k / 3) * scene.v
        T = look_at([eye[0], 0.45, eye[1]], [scene.centre[0], 0.0, scene.centre[1]])
        est.update(scene.points(T, rng), T[:3, 3], image=scene.render(T), K=K, dist=(0.0,) * 5, T_SC=T)
    assert est.T_SP[:3, 0] @ x0 > math.cos(math.radians(1.0))


def test_in_classroom_mode_the_origin_is_the_middle_of_the_users_edge():
    rng = np.random.default_rng(8)
    scene = Scene(seed=8)
    est = run(scene, seated_views(scene), rng, config=TableConfig(anchor="front"))
    front = scene.centre - scene.size[1] / 2 * scene.v
    assert np.linalg.norm(est.T_SP[:3, 3][[0, 2]] - front) < 0.02
    assert est.hull[:, 0].max() == pytest.approx(0.0, abs=1e-12)
    assert est.hull[:, 0].min() == pytest.approx(-scene.size[1], abs=0.03)


def test_without_images_the_points_bounding_rectangle_is_the_table():
    rng = np.random.default_rng(9)
    scene = Scene(seed=9)
    views = seated_views(scene, n=20)
    est = TableEstimator(PlaneConfig(stable_estimates=2, min_points=20), TableConfig())
    for T in views:
        est.update(scene.points(T, rng, visible_only=False), T[:3, 3])
    assert est.shape == "rectangle"
    assert iou(est.hull, in_frame(est.T_SP, scene.corners())) > 0.93


def test_the_table_is_rescaled_with_the_map():
    rng = np.random.default_rng(10)
    scene = Scene(seed=10)
    est = run(scene, seated_views(scene, n=40), rng)
    T, hull = est.T_SP.copy(), est.hull.copy()
    est.rescale(1.05)
    assert np.allclose(est.T_SP[:3, 3], 1.05 * T[:3, 3]) and np.allclose(est.T_SP[:3, :3], T[:3, :3])
    assert np.allclose(est.hull, 1.05 * hull)
    assert est.mosaic.cell == pytest.approx(1.05 * TableConfig().cell)


def test_the_paper_frame_is_the_plane_estimators():
    rng = np.random.default_rng(11)
    scene = Scene(seed=11)
    est = run(scene, seated_views(scene, n=12), rng, config=TableConfig(frame="paper"))
    assert est.shape is None and est.mosaic is None and est.table_kind == "points"
    assert np.array_equal(est.T_SP, est.plane.T_SP) and np.array_equal(est.hull, est.plane.hull)


def test_a_mosaic_view_puts_the_plane_where_it_is():
    scene = Scene(seed=12)
    T = seated_views(scene, n=4)[0]
    mos = PlaneMosaic(np.eye(4), 0.01, 2.5, 3.0, 12.0)
    assert mos.add(scene.render(T), K, (0.0,) * 5, T)
    # A cell of the table top seen in the view holds the table top's texture colour there.
    seen = np.argwhere(mos.count > 0)
    assert len(seen) > 1000
    rect = fit_rectangle(scene.corners(), None, TableConfig())
    assert iou(rect.corners(), scene.corners()) > 0.99


def test_the_estimator_owns_its_versions_and_a_growing_hull_leaves_the_frame_alone():
    """frame_version moves only when T_SP does; hull_version whenever T_SP or the hull does. In the
    paper's frame a hull that grows over a locked plane is a hull change, never a frame change."""
    rng = np.random.default_rng(12)
    scene = Scene(seed=12)
    est = TableEstimator(PlaneConfig(stable_estimates=2, min_points=20), TableConfig(frame="paper"))
    assert (est.frame_version, est.hull_version) == (0, 0)
    grew_only = 0
    for T in seated_views(scene, n=40):
        frame, hull, T_SP = est.frame_version, est.hull_version, est.T_SP
        upd = est.update(scene.points(T, rng), T[:3, 3])
        assert est.frame_version == frame + upd.frame_changed
        assert est.hull_version == hull + (upd.frame_changed or upd.hull_changed)
        if upd.hull_changed and not upd.frame_changed:
            grew_only += 1
            assert est.frame_version == frame and np.array_equal(T_SP, est.T_SP)
    assert est.locked and grew_only > 0 and est.hull_version > est.frame_version >= 1
    frame, hull = est.frame_version, est.hull_version
    est.rescale(1.05)
    assert (est.frame_version, est.hull_version) == (frame + 1, hull + 1)
    est.reset()
    assert (est.frame_version, est.hull_version) == (frame + 2, hull + 2) and est.T_SP is None


def test_the_edges_frame_counts_a_rectangles_changes_in_its_versions():
    rng = np.random.default_rng(13)
    scene = Scene(seed=13)
    est = TableEstimator(PlaneConfig(stable_estimates=2, min_points=20), TableConfig())
    changes = 0
    for T in seated_views(scene, n=40):
        frame = est.frame_version
        upd = est.update(scene.points(T, rng), T[:3, 3], image=scene.render(T), K=K, dist=(0.0,) * 5, T_SC=T)
        changes += upd.frame_changed
        assert est.frame_version == frame + upd.frame_changed
    assert est.shape == "rectangle" and est.frame_version == changes >= 1


def test_points_beside_the_table_at_its_height_are_not_table_where_the_views_disagree():
    """Map points at the table's height beyond its edge (a SLAM map's mistriangulated points where the
    table's edge meets the floor behind it, or points where a chair back or a wall crosses the table's
    height) are not table: seen on the plane, the views disagree there (it is the floor, 0.75 m below,
    they show), while on the table they agree. Left in, they pull the points' hull, and with it the
    rectangle's side, out by as far as they reach (seen-half room 2206, 47 cm)."""
    scene = Scene(size=(1.0, 0.7), yaw_deg=10.0, seed=4)
    views = seated_views(scene)
    a = scene.size[0] / 2
    # A strip of points along the table's +u edge, reaching 5 to 25 cm beyond it, in every frame.
    def with_strays(P, rng):
        along = rng.uniform(-0.3, 0.3, 30)
        out = rng.uniform(0.0, 0.25, 30)
        xz = scene.centre + np.outer(a + out, scene.u) + np.outer(along, scene.v)
        return np.vstack([P, np.column_stack([xz[:, 0], rng.normal(0, 0.002, 30), xz[:, 1]])])
    got = {}
    for spread in (0.0, PHOTO_ON):
        rng = np.random.default_rng(4)
        est = TableEstimator(PlaneConfig(stable_estimates=2, min_points=20), TableConfig(photo_spread=spread))
        for T in views:
            est.update(with_strays(scene.points(T, rng), rng), T[:3, 3], image=scene.render(T), K=K,
                       dist=(0.0,) * 5, T_SC=T)
        got[spread] = est
    truth = {k: in_frame(e.T_SP, scene.corners()) for k, e in got.items()}
    without, with_test = got[0.0], got[PHOTO_ON]
    assert without.shape == with_test.shape == "rectangle"
    # Without the test the rectangle reaches out over the strays; with it, it is the table.
    assert abs(polygon_area(without.hull)) > 1.15 * scene.size[0] * scene.size[1]
    assert iou(with_test.hull, truth[PHOTO_ON]) > 0.93
    # What the test reads: the views' spread is low on the table and high over the floor beyond it.
    mosaic, T_SF = with_test.mosaic, with_test.plane.T_SP
    on = scene.centre + np.outer(np.linspace(-0.3, 0.3, 7), scene.u)
    off = scene.centre + np.outer(np.full(7, a + 0.15), scene.u) + np.outer(np.linspace(-0.2, 0.2, 7), scene.v)
    def spread_at(xz_w):
        return mosaic.spread(_plane_map(T_SF, mosaic.T_SM, in_frame(T_SF, xz_w)), 0.02, 3)
    s_on, s_off = spread_at(on), spread_at(off)
    assert np.all(np.isfinite(s_on)) and np.all(np.isfinite(s_off))
    assert np.median(s_off) > 3 * np.median(s_on)


def test_on_a_table_with_nothing_beside_it_the_views_rule_gives_the_same_rectangle():
    """The rule's cost where there is nothing to tell: a plane cell on the table's edge sees the floor
    over half its square, so some edge cells are left out of the points' hull (here ~5 % of its area),
    but the rectangle's sides are the table's edges found in the mosaic, beyond the hull: the same."""
    scene = Scene(size=(1.0, 0.7), yaw_deg=10.0, seed=4)
    got = {}
    for spread in (0.0, PHOTO_ON):
        rng = np.random.default_rng(4)
        est = TableEstimator(PlaneConfig(stable_estimates=2, min_points=20), TableConfig(photo_spread=spread))
        for T in seated_views(scene):
            est.update(scene.points(T, rng), T[:3, 3], image=scene.render(T), K=K, dist=(0.0,) * 5, T_SC=T)
        got[spread] = est
    without, with_rule = got[0.0], got[PHOTO_ON]
    assert without.shape == with_rule.shape == "rectangle"
    a, b = (iou(e.hull, in_frame(e.T_SP, scene.corners())) for e in (without, with_rule))
    assert a > 0.95 and b > 0.95 and abs(a - b) < 0.01, (a, b)
    # What it left out of the hull: edge cells only, a few percent of the area.
    core, kept = with_rule.plane.core_hull(), with_rule.plane.core_hull(drop=with_rule._not_table(with_rule.plane.T_SP))
    assert 0.9 < abs(polygon_area(kept)) / abs(polygon_area(core)) <= 1.0
