"""The AR compositor's image against a reference rendering made pixel by pixel.

The reference shares nothing with peer/render.py's rasteriser: every pixel's ray is cast
against every triangle (Möller–Trumbore, no back-face culling, no clipping: the nearest
hit in front of the near plane wins), shaded with the light model written out again here;
the shared area is the ray's hit on the lifted table plane inside the polygon, its outline
the pixels within half the outline's width of a projected edge; then the paper's occlusion
test against a real depth map that cuts through the house and an avatar on a slant, with
a hole of unknown depth. Only the text labels are drawn by the renderer's own helpers.

The rendering may differ from it only on edges (a face's, the area's, or the occlusion's
boundary), and there in a small fraction of the pixels.
"""

from __future__ import annotations

import functools
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from coplanar.peer import render
from coplanar.peer.avatars import Avatar
from coplanar.peer.render import (
    AREA_ALPHA,
    AREA_EDGE_ALPHA,
    AREA_EDGE_COLOR,
    AREA_EDGE_PX,
    AREA_FILL_COLOR,
    AREA_LIFT_M,
    AREA_OCCLUSION_BIAS_M,
    ARRenderer,
    peer_color,
)
from coplanar.shared.sim.trajectories import pose_looking_at

# The table frame has y up (the plane's normal).
look_at = functools.partial(pose_looking_at, up=(0.0, 1.0, 0.0))
K = SimpleNamespace(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)




def rays(k) -> np.ndarray:
    v, u = np.mgrid[0:k.height, 0:k.width].astype(np.float64)
    return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)


def shaded(colors, normals_P, light_P) -> np.ndarray:
    """Lambert with an ambient floor: 0.45 + 0.55·max(0, n·l), normals and light in the table frame."""
    k = 0.45 + 0.55 * np.clip(normals_P @ light_P, 0.0, 1.0)
    return np.clip(colors * k[:, None], 0, 255).astype(np.uint8)


def reference(ren: ARRenderer, image, T_SC, T_SP, avatars, area_xz, real, lost=frozenset()):
    """(image, opaque depth, face id) of the scene, pixel by pixel."""
    k, near = ren.intrinsics, ren.raster.near
    T_CS = np.linalg.inv(T_SC)
    light = ren.light_P
    tris, colors = [], []
    parts = [(ren.house, T_SP, T_SP)] + [
        (render.avatar_mesh(render.LOST_COLOR if a.peer in lost else peer_color(a.peer)), a.T_SC, T_SP)
        for a in avatars]
    for mesh, T_SO, T_SP_ in parts:
        T_CO = T_CS @ T_SO
        v = mesh.vertices @ T_CO[:3, :3].T + T_CO[:3, 3]
        tris.append(v[mesh.faces])
        # The normal in the table frame: R_PS · R_SO · n.
        n_P = mesh.normals @ (T_SP_[:3, :3].T @ T_SO[:3, :3]).T
        colors.append(shaded(mesh.colors.astype(np.float64), n_P, light) if mesh.shade else mesh.colors)
    tris, colors = np.concatenate(tris), np.concatenate(colors)
    all_rays = rays(k)
    best = np.full((k.height, k.width), np.inf)
    face = np.full((k.height, k.width), -1)
    for i, (a, b, c) in enumerate(tris):
        # Only the pixels of the triangle's projected box can see it (all of them if it reaches behind the camera).
        tri = np.stack([a, b, c])
        if (tri[:, 2] < near).all():
            continue
        win = (slice(None), slice(None))
        if (tri[:, 2] > near).all():
            uv = tri[:, :2] / tri[:, 2:] * [k.fx, k.fy] + [k.cx, k.cy]
            x0, y0 = np.clip(np.floor(uv.min(axis=0)).astype(int), 0, [k.width, k.height])
            x1, y1 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + 1, 0, [k.width, k.height])
            if x1 <= x0 or y1 <= y0:
                continue
            win = (slice(y0, y1), slice(x0, x1))
        d = all_rays[win].reshape(-1, 3)
        e1, e2 = b - a, c - a
        p = np.cross(d, e2)
        det = p @ e1
        if np.abs(det).max() < 1e-15:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = -a
            bu = (p @ s) * inv
            q = np.cross(s, e1)
            bv = (d @ q) * inv
            t = (q @ e2) * inv  # the ray's z, since d has unit z
        bw, fw = best[win].reshape(-1), face[win].reshape(-1)
        hit = (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t >= near) & (t < bw)
        bw[hit] = t[hit]
        fw[hit] = i
        best[win], face[win] = bw.reshape(best[win].shape), fw.reshape(face[win].shape)
    depth = best
    real_ok = np.where(np.isfinite(real) & (real > 0), real, np.inf)
    out = image.astype(np.float64)

    # The shared area: the ray's hit on the lifted table plane, inside the polygon (table x, z).
    T_PC = np.linalg.inv(T_SP) @ T_SC
    lift = AREA_LIFT_M * ren.scale
    o = T_PC[:3, 3]
    dirs = rays(k) @ T_PC[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (lift - o[1]) / dirs[..., 1]
    hit = o + t[..., None] * dirs
    poly = np.asarray(area_xz, float)
    inside = t >= near
    def cross(a, b, px, pz):
        return (b[0] - a[0]) * (pz - a[1]) - (b[1] - a[1]) * (px - a[0])
    winding = np.sign(cross(poly[0], poly[1], *poly[2]))
    for i in range(len(poly)):
        inside &= winding * cross(poly[i], poly[(i + 1) % len(poly)], hit[..., 0], hit[..., 2]) >= 0
    # The outline: pixels within half its width of a projected edge (all the area is in front of the camera).
    P = np.column_stack([poly[:, 0], np.full(len(poly), lift), poly[:, 1]])
    Pc = (np.linalg.inv(T_PC) @ np.column_stack([P, np.ones(len(P))]).T).T[:, :3]
    uv = Pc[:, :2] / Pc[:, 2:] * [k.fx, k.fy] + [k.cx, k.cy]
    v, u = np.mgrid[0:k.height, 0:k.width].astype(np.float64)
    dist = np.full(u.shape, np.inf)
    for i in range(len(uv)):
        a, b = uv[i], uv[(i + 1) % len(uv)]
        ab = b - a
        s = np.clip(((u - a[0]) * ab[0] + (v - a[1]) * ab[1]) / (ab @ ab), 0, 1)
        dist = np.minimum(dist, np.hypot(u - a[0] - s * ab[0], v - a[1] - s * ab[1]))
    edge = dist <= AREA_EDGE_PX / 2
    on = (inside | edge) & (t >= near)
    area_z = np.where(on, t, np.inf)  # ray parameter = camera z
    shown = on & (area_z < real_ok + AREA_OCCLUSION_BIAS_M * ren.scale) & (area_z < depth)
    for mask, color, alpha in ((shown & ~edge, AREA_FILL_COLOR, AREA_ALPHA), (shown & edge, AREA_EDGE_COLOR,
                                                                               AREA_EDGE_ALPHA)):
        out[mask] += (np.asarray(color, float) - out[mask]) * alpha
    visible = np.isfinite(depth) & (depth < real_ok)
    out[visible] = colors[face[visible]]
    img = np.floor(out + 0.5).astype(np.uint8)
    ren._draw_labels(img, T_SC, avatars, lost)
    render._text(img, "depth: test", (8, img.shape[0] - 10), (255, 255, 255))
    # Labels of the reference's pieces: a change between neighbours is an edge.
    seen = np.where(visible, face, np.where(np.isfinite(depth), -1, -2))  # a face, hidden by the real scene, none
    label = (seen + 2) * 3 + np.where(shown, 1 + edge, 0)
    return img, depth, visible, label, on | np.isfinite(depth)


def edges_of(label: np.ndarray) -> np.ndarray:
    e = np.zeros(label.shape, bool)
    e[:, 1:] |= label[:, 1:] != label[:, :-1]
    e[:, :-1] |= label[:, 1:] != label[:, :-1]
    e[1:] |= label[1:] != label[:-1]
    e[:-1] |= label[1:] != label[:-1]
    return cv2.dilate(e.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


@pytest.mark.parametrize("camera", [(0.55, 0.3, 0.2), (-0.3, 0.45, 0.5), (-0.5, 0.3, -0.35)])
def test_the_image_matches_a_per_pixel_reference_with_occlusion(camera):
    rng = np.random.default_rng(7)
    image = rng.integers(0, 255, (480, 640, 3)).astype(np.uint8)
    T_SC = look_at(camera, (0.0, 0.07, 0.0))
    # The table frame is not the SLAM frame: a turn and a shift between them.
    T_SP = np.eye(4)
    c, s = np.cos(0.4), np.sin(0.4)
    T_SP[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T_SP[:3, 3] = (0.1, -0.05, 0.2)
    T_SC = T_SP @ T_SC
    avatars = [Avatar("alice", T_SP @ look_at((-0.35, 0.25, 0.3), (0, 0.05, 0))),
               Avatar("bob", T_SP @ look_at((0.1, 0.3, -0.45), (0, 0.05, 0))),
               Avatar("carol", T_SP @ look_at((0.45, 0.2, -0.3), (0, 0.05, 0)))]
    area = [(-0.35, -0.3), (0.35, -0.3), (0.4, 0.3), (-0.3, 0.35)]
    # A real surface slanting through the scene's depths: it hides some of the house and the avatars.
    ren = ARRenderer(K)
    dist = np.linalg.norm(np.asarray(camera))
    v, u = np.mgrid[0:480, 0:640].astype(np.float32)
    real = (dist - 0.15 + 0.3 * (u / 640.0) + 0.1 * (v / 480.0)).astype(np.float32)
    real[300:380, 40:200] = 0.0  # unknown depth: hides nothing

    lost = frozenset({"bob"})
    got = ren.render(image, T_SC, T_SP, avatars, area, depth=real, depth_label="test", lost=lost)
    ref, ref_depth, ref_visible, label, drawn = reference(ren, image, T_SC, T_SP, avatars, area, real, lost)

    covered = np.isfinite(ref_depth)
    assert covered.sum() > 8000, "the house and the avatars must be in view"
    assert 0.1 < (covered & ~ref_visible).sum() / covered.sum() < 0.9, "the real surface must hide part of them"
    edges = edges_of(label)
    differ = np.abs(got.image.astype(int) - ref.astype(int)).max(axis=2) > 2
    assert not (differ & ~edges).any(), f"{(differ & ~edges).sum()} pixels differ away from every edge"
    assert differ.sum() <= min(0.1 * edges.sum(), 0.02 * drawn.sum()), (differ.sum(), edges.sum(), drawn.sum())
    # The same faces at the same depths, the same occlusion, apart from edge pixels.
    assert not ((got.virtual_mask ^ covered) & ~edges).any()
    assert not ((got.visible_mask ^ ref_visible) & ~edges).any()
    both = got.virtual_mask & covered & ~edges
    np.testing.assert_allclose(got.virtual_depth[both], ref_depth[both], rtol=1e-4)
