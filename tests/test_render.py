"""The AR compositor: rasteriser against OpenCV and ray casting, and the occlusion test on rendered rooms."""

from __future__ import annotations

import functools

import cv2
import numpy as np
import pytest

from coplanar.peer.avatars import Avatar
from coplanar.peer.render import (
    ORACLE_LABEL,
    ARRenderer,
    Rasterizer,
    house_mesh,
    peer_color,
)
from coplanar.shared.datasets import Intrinsics
from coplanar.shared.sim.trajectories import pose_looking_at

# Table frames here have y up (the plane's normal).
look_at = functools.partial(pose_looking_at, up=(0.0, 1.0, 0.0))
K = Intrinsics(500.0, 500.0, 319.5, 239.5, (0.0, 0.0, 0.0, 0.0, 0.0), 640, 480)




def pixel_triangle(pts_uv, z=2.0, k=K) -> np.ndarray:
    """Camera-frame triangle at depth z projecting onto the given pixel coordinates."""
    uv = np.asarray(pts_uv, float)
    return np.column_stack([(uv[:, 0] - k.cx) * z / k.fx, (uv[:, 1] - k.cy) * z / k.fy, np.full(3, z)])


def raster() -> Rasterizer:
    return Rasterizer(K.fx, K.fy, K.cx, K.cy, K.width, K.height)


@pytest.mark.parametrize("seed", range(6))
def test_triangle_coverage_matches_cv2_fillpoly(seed):
    rng = np.random.default_rng(seed)
    pts = rng.integers([20, 20], [620, 460], size=(3, 2))
    def area2(p):
        return abs((p[1, 0] - p[0, 0]) * (p[2, 1] - p[0, 1]) - (p[2, 0] - p[0, 0]) * (p[1, 1] - p[0, 1]))
    while area2(pts) < 4000:  # skip slivers
        pts = rng.integers([20, 20], [620, 460], size=(3, 2))
    r = raster()
    layer = r.new_layer()
    r.draw(layer, pixel_triangle(pts)[None], np.array([[255, 255, 255]], np.uint8))
    ours = layer.mask
    ref = np.zeros((480, 640), np.uint8)
    cv2.fillPoly(ref, [pts.astype(np.int32).reshape(-1, 1, 2)], 1)
    ref = ref.astype(bool)
    perimeter = sum(np.linalg.norm(pts[i] - pts[(i + 1) % 3]) for i in range(3))
    # Only the edge pixels may differ (OpenCV fills boundary pixels generously).
    assert (ours & ~ref).sum() == 0 or (ours & ~ref).sum() < 0.1 * perimeter
    assert (ours ^ ref).sum() <= 1.5 * perimeter
    assert (ours & ref).sum() / (ours | ref).sum() > 0.95
    np.testing.assert_allclose(layer.depth[ours], 2.0, rtol=1e-6)


def test_depth_is_perspective_correct_on_a_slanted_plane():
    r = raster()
    layer = r.new_layer()
    # A big triangle on the plane z = 1 + 0.5·x (camera frame), seen obliquely.
    tri = np.array([[-1.0, -1.0, 0.5], [1.5, -1.0, 1.75], [0.0, 1.5, 1.0]])
    r.draw(layer, tri[None], np.array([[0, 0, 255]], np.uint8))
    v, u = np.nonzero(layer.mask)
    assert len(u) > 10000
    x_over_z = (u - K.cx) / K.fx
    z_true = 1.0 / (1.0 - 0.5 * x_over_z)  # z = 1 + 0.5·x with x = z·(u−cx)/fx
    np.testing.assert_allclose(layer.depth[v, u], z_true, rtol=1e-5)


def test_near_plane_clipping_draws_only_what_is_in_front():
    r = raster()
    layer = r.new_layer()
    behind = np.array([[-1.0, -1.0, -0.5], [1.0, -1.0, -0.5], [0.0, 1.0, -0.2]])
    crossing = np.array([[-0.3, 0.2, -1.0], [0.3, 0.2, -1.0], [0.0, 0.2, 2.0]])  # a floor strip through the camera
    r.draw(layer, np.stack([behind, crossing]), np.array([[255, 0, 0], [0, 255, 0]], np.uint8))
    assert layer.mask.any()
    assert layer.depth[layer.mask].min() >= r.near - 1e-6
    assert (layer.color[layer.mask] == [0, 255, 0]).all()
    # The clipped part reaches the bottom of the image (points just in front of the camera, below it).
    assert layer.mask[-1].any()


def test_z_buffer_keeps_the_nearest_surface_whatever_the_draw_order():
    pts = [[100, 100], [500, 120], [300, 400]]
    near, far = pixel_triangle(pts, 1.0), pixel_triangle(pts, 3.0)
    colors = np.array([[0, 0, 255], [255, 0, 0]], np.uint8)
    for order in ((0, 1), (1, 0)):
        r = raster()
        layer = r.new_layer()
        tris = np.stack([near, far])[list(order)]
        r.draw(layer, tris, colors[list(order)])
        assert (layer.color[layer.mask] == [0, 0, 255]).all()
        np.testing.assert_allclose(layer.depth[layer.mask], 1.0, rtol=1e-6)


def test_occlusion_keeps_the_real_image_where_real_depth_is_nearer():
    ren = ARRenderer(K)
    image = np.full((480, 640, 3), 77, np.uint8)
    T_SC = look_at((0.8, 0.45, 0.1), (0.0, 0.08, 0.0))
    plain = ren.render(image, T_SC, np.eye(4))
    assert plain.virtual_mask.sum() > 5000 and (plain.visible_mask == plain.virtual_mask).all()
    # A real wall 0.3 m in front of the camera over the left half hides the house there.
    depth = np.full((480, 640), 10.0, np.float32)
    depth[:, :320] = 0.3
    occ = ren.render(image, T_SC, np.eye(4), depth=depth, depth_label=ORACLE_LABEL)
    left, right = plain.virtual_mask[:, :320], plain.virtual_mask[:, 320:]
    assert left.any() and right.any()
    assert not occ.visible_mask[:, :320].any()
    assert (occ.visible_mask[:, 320:] == right).all()
    assert (occ.image[:, :320][left] == 77).all()          # the real pixels, untouched
    assert not (occ.image[:, 320:][right] == 77).all(axis=1).any()
    assert f"depth: {ORACLE_LABEL}" in occ.labels
    # Invalid depth (0 = unknown in TUM files) never hides anything.
    zero = ren.render(image, T_SC, np.eye(4), depth=np.zeros((480, 640), np.float32))
    assert (zero.visible_mask == plain.visible_mask).all()


def test_house_faces_plus_x_and_stands_on_the_table():
    mesh = house_mesh()
    assert mesh.vertices[:, 1].min() == pytest.approx(0.0)
    door = np.all(mesh.colors == (35, 70, 120), axis=1)
    assert door.any() and np.allclose(mesh.normals[door], [1.0, 0.0, 0.0])
    # Seen from +x the door is visible, from −x it is not.
    ren = ARRenderer(K)
    img = np.zeros((480, 640, 3), np.uint8)
    front = ren.render(img, look_at((0.6, 0.25, 0.0), (0, 0.07, 0)), np.eye(4)).image
    back = ren.render(img, look_at((-0.6, 0.25, 0.0), (0, 0.07, 0)), np.eye(4)).image

    def door_pixels(im):
        # Shading scales colours, so the door is told apart by its green/red ratio (70/120).
        g, r = im[:, :, 1].astype(float), im[:, :, 2].astype(float)
        return int(((r > 30) & (g > 0.5 * r) & (g < 0.67 * r)).sum())
    assert door_pixels(front) > 200 and door_pixels(back) == 0


def test_avatars_area_and_labels():
    ren = ARRenderer(K)
    img = np.zeros((480, 640, 3), np.uint8)
    T_SC = look_at((1.0, 0.6, 0.0), (0.0, 0.0, 0.0))
    alice = Avatar("alice", look_at((-0.4, 0.35, 0.25), (0.0, 0.05, 0.0)))
    bob = Avatar("bob", look_at((-0.4, 0.35, -0.3), (0.0, 0.05, 0.0)))
    area = [(-0.3, 0.3), (0.3, 0.3), (0.3, -0.3), (-0.3, -0.3)][::-1]
    res = ren.render(img, T_SC, np.eye(4), [alice, bob], area, lost=frozenset({"bob"}))
    assert "alice" in res.labels and "bob (lost)" in res.labels
    color = np.array(peer_color("alice"))
    assert (np.abs(res.image.astype(int) - color) <= 60).all(axis=2).sum() > 100
    grey = (np.abs(res.image.astype(int) - 150) <= 30).all(axis=2) & (res.image.max(axis=2) - res.image.min(axis=2) < 8)
    assert grey.sum() > 100
    # The shared area is translucent green over the (black) table.
    green = (res.image[:, :, 1] > 40) & (res.image[:, :, 1] > 2 * res.image[:, :, 2].astype(int))
    assert green.sum() > 2000
    assert peer_color("alice") == peer_color("alice") != peer_color("carol")


# ----------------------------------------------------------------------------- rendered rooms


def ray_cast_depth(mesh_vertices_c: np.ndarray, faces: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Reference virtual depth: Möller–Trumbore per pixel ray, independent of the rasteriser."""
    # Only pixels inside the projected bounding box can hit (all vertices are in front of the camera here).
    assert (mesh_vertices_c[:, 2] > 0).all()
    uv = mesh_vertices_c[:, :2] / mesh_vertices_c[:, 2:] * [k.fx, k.fy] + [k.cx, k.cy]
    u0, v0 = np.clip(np.floor(uv.min(axis=0)).astype(int), 0, [k.width - 1, k.height - 1])
    u1, v1 = np.clip(np.ceil(uv.max(axis=0)).astype(int), 0, [k.width - 1, k.height - 1])
    v, u = np.mgrid[v0:v1 + 1, u0:u1 + 1]
    d = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, float)], axis=-1).reshape(-1, 3)
    best = np.full(len(d), np.inf)
    for f in faces:
        a, b, c = mesh_vertices_c[f]
        e1, e2 = b - a, c - a
        p = np.cross(d, e2)
        det = p @ e1
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = -a
        bu = (p @ s) * inv
        q = np.cross(s, e1)
        bv = (d @ q) * inv
        t = (q @ e2) * inv  # ray parameter = camera z, since d has unit z
        hit = ok & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 0)
        best = np.where(hit & (t < best), t, best)
    out = np.full((k.height, k.width), np.inf)
    out[v0:v1 + 1, u0:u1 + 1] = best.reshape(u.shape)
    return out


@pytest.fixture(scope="module")
def room():
    from coplanar.shared.sim import SequenceRenderer, room_spec
    from coplanar.shared.sim.sequence import intrinsics

    seq = SequenceRenderer(room_spec("room-a", frames=2))
    return seq, intrinsics(seq.spec)


def view_past_box(box, table_z, behind, cam_distance, cam_height):
    """A camera outside the table looking over `box` at a house `behind` metres beyond it (negative: before it).

    Returns (T_wc, T_SP), world = SLAM frame: the table frame has y up and x toward the camera."""
    c = np.array(box.center[:2])
    out = c / np.linalg.norm(c)  # from the table centre through the box, toward the table edge
    cam = np.array([*(c + cam_distance * out), table_z + cam_height])
    origin = np.array([*(c - behind * out), table_z])
    T_wc = look_at(cam, origin + [0.0, 0.0, 0.08], up=(0.0, 0.0, 1.0))
    x = np.array([*out, 0.0])
    y = np.array([0.0, 0.0, 1.0])
    T_SP = np.eye(4)
    T_SP[:3, :3] = np.stack([x, y, np.cross(x, y)], axis=1)
    T_SP[:3, 3] = origin
    return T_wc, T_SP


@pytest.mark.parametrize("box,behind,distance,height", [
    (0, 0.25, 0.9, 0.5), (1, 0.2, 0.8, 0.3), (2, 0.22, 1.0, 0.25), (0, 0.3, 0.7, 0.5), (1, -0.3, 0.9, 0.35),
])
def test_occlusion_mask_from_true_depth_matches_the_reference(room, box, behind, distance, height):
    seq, k = room
    T_wc, T_SP = view_past_box(seq.scene.boxes[box], seq.spec.table_height, behind, distance, height)
    image, true_depth = seq.renderer.render(T_wc)
    ren = ARRenderer(k)
    res = ren.render(image, T_wc, T_SP, depth=true_depth, depth_label=ORACLE_LABEL)

    T_CP = np.linalg.inv(T_wc) @ T_SP
    verts_c = ren.house.vertices @ T_CP[:3, :3].T + T_CP[:3, 3]
    z_virtual = ray_cast_depth(verts_c, ren.house.faces, k)
    real = np.where(true_depth > 0, true_depth, np.inf)
    reference = np.isfinite(z_virtual) & (z_virtual < real)

    covered = np.isfinite(z_virtual)
    assert covered.sum() > 1500, "the house must be in view"
    assert (res.virtual_mask & covered).sum() / (res.virtual_mask | covered).sum() > 0.98
    iou = (res.visible_mask & reference).sum() / (res.visible_mask | reference).sum()
    assert iou >= 0.98
    hidden = (covered & ~reference).sum() / covered.sum()
    if behind > 0:
        assert 0.1 < hidden < 0.9, "the box must hide part, not all, of the house"
    else:
        assert hidden < 0.02, "in front of the box the house is not hidden"
    assert f"depth: {ORACLE_LABEL}" in res.labels


def test_unscaled_slam_units_give_the_same_picture():
    """A map at 2 SLAM units per metre: house twice as large in SLAM units, camera twice as far, same image."""
    img = np.zeros((480, 640, 3), np.uint8)
    area = [(-0.3, 0.3), (0.3, 0.3), (0.3, -0.3), (-0.3, -0.3)][::-1]
    one = ARRenderer(K).render(img, look_at((0.7, 0.4, 0.2), (0, 0.06, 0)), np.eye(4), area_xz=area)
    two = ARRenderer(K, scale=2.0).render(img, look_at((1.4, 0.8, 0.4), (0, 0.12, 0)), np.eye(4),
                                           area_xz=[(2 * x, 2 * z) for x, z in area])
    assert (one.virtual_mask == two.virtual_mask).all()
    np.testing.assert_allclose(two.virtual_depth[one.virtual_mask], 2 * one.virtual_depth[one.virtual_mask],
                               rtol=1e-5)
    assert np.abs(one.image.astype(int) - two.image.astype(int)).max() <= 2


def test_nothing_in_view_leaves_the_camera_image_as_it_was():
    """House and avatars behind the camera, the area out of view: only the status line is drawn."""
    ren = ARRenderer(K)
    image = np.full((480, 640, 3), 77, np.uint8)
    T_SC = look_at((0.8, 0.45, 0.1), (3.0, 0.45, 0.1))  # looking away from the table
    area = [(-0.3, 0.3), (0.3, 0.3), (0.3, -0.3), (-0.3, -0.3)]
    res = ren.render(image, T_SC, np.eye(4), [Avatar("alice", look_at((-0.4, 0.35, 0.25), (0, 0.05, 0)))], area,
                     depth=np.ones((480, 640), np.float32))
    assert not res.virtual_mask.any() and not res.visible_mask.any()
    assert (res.image[:440] == 77).all()
