"""Render a scene of textured quads: one homography warp per screen-sized piece, z-buffered.

A plane maps to the image by a homography, so each quad is drawn by warping its texture
with `cv2.warpPerspective` into the quad's bounding box, from the pyramid level whose
texel size matches the on-screen pixel size (no aliasing, no blur). Depth is exact: on a
plane 1/z is affine in pixel coordinates. Quads are split into cells so each cell can
pick its own level (a floor seen at a grazing angle needs several) and is clipped
against the near plane in its own (s, t) parameters before projection.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from shared.sim.scene import Quad, Scene

NEAR = 0.05
CELL_M = 0.6           # world size of a cell (levels and clipping are chosen per cell)
CELL_TEXELS = 512      # and at most this many level-0 texels across


@dataclasses.dataclass(frozen=True)
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


@dataclasses.dataclass
class _Cell:
    quad: Quad
    s0: float
    s1: float
    t0: float
    t1: float
    corners: np.ndarray    # (4, 3) world corners in (s, t) order (s0,t0) (s1,t0) (s1,t1) (s0,t1)


def _cells(quad: Quad) -> list[_Cell]:
    h0, w0 = quad.levels[0].shape[:2]
    lu, lv = float(np.linalg.norm(quad.u)), float(np.linalg.norm(quad.v))
    nu = max(1, math.ceil(max(lu / CELL_M, w0 / CELL_TEXELS)))
    nv = max(1, math.ceil(max(lv / CELL_M, h0 / CELL_TEXELS)))
    out = []
    for i in range(nu):
        for j in range(nv):
            s0, s1, t0, t1 = i / nu, (i + 1) / nu, j / nv, (j + 1) / nv
            st = np.array([[s0, t0], [s1, t0], [s1, t1], [s0, t1]])
            corners = quad.origin + st[:, :1] * quad.u + st[:, 1:] * quad.v
            out.append(_Cell(quad, s0, s1, t0, t1, corners))
    return out


def _clip_near(st: np.ndarray, z: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex (s, t) polygon to z >= near (z affine in s, t)."""
    out = []
    n = len(st)
    for i in range(n):
        a, b = st[i], st[(i + 1) % n]
        za, zb = z[i], z[(i + 1) % n]
        if za >= near:
            out.append(a)
        if (za >= near) != (zb >= near):
            out.append(a + (b - a) * (near - za) / (zb - za))
    return np.array(out)


class Renderer:
    """Draws one `Scene` from any camera pose; built once, called per frame."""

    def __init__(self, scene: Scene, camera: Camera):
        self.scene = scene
        self.camera = camera
        self.cells = [c for q in scene.quads for c in _cells(q)]
        self._corners = np.stack([c.corners for c in self.cells])            # (N, 4, 3)
        self._normals = np.stack([c.quad.normal for c in self.cells])         # (N, 3)
        self._centers = self._corners.mean(axis=1)
        self._decal = np.array([c.quad.decal for c in self.cells])
        w, h = camera.width, camera.height
        self._u = np.arange(w, dtype=np.float32)
        self._v = np.arange(h, dtype=np.float32)

    def render(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image (H, W, 3) BGR uint8 and depth (H, W) float32 metres (0 where nothing) for a
        camera-to-world pose in the OpenCV convention."""
        cam = self.camera
        W, H = cam.width, cam.height
        R_cw = T_wc[:3, :3].T
        C = T_wc[:3, 3]
        t_cw = -R_cw @ C
        image = np.zeros((H, W, 3), np.uint8)
        zbuf = np.full((H, W), np.inf, np.float32)

        # Vectorised culling: back faces, cells fully behind the near plane or off screen.
        facing = np.einsum("nk,nk->n", self._normals, C - self._centers) > 1e-9
        pc = self._corners @ R_cw.T + t_cw                                   # (N, 4, 3)
        zc = pc[..., 2]
        ahead = (zc >= NEAR).any(axis=1)
        zsafe = np.maximum(zc, NEAR)
        px = cam.fx * pc[..., 0] / zsafe + cam.cx
        py = cam.fy * pc[..., 1] / zsafe + cam.cy
        behind_any = (zc < NEAR).any(axis=1)
        off = ~behind_any & ((px.max(1) < -1) | (px.min(1) > W) | (py.max(1) < -1) | (py.min(1) > H))
        draw = facing & ahead & ~off
        K = cam.K
        for idx in np.flatnonzero(draw):
            self._draw_cell(self.cells[idx], zc[idx], R_cw, t_cw, K, image, zbuf)
        zbuf[~np.isfinite(zbuf)] = 0.0
        return image, zbuf

    def _draw_cell(self, cell: _Cell, z: np.ndarray, R_cw, t_cw, K, image, zbuf) -> None:
        cam = self.camera
        W, H = cam.width, cam.height
        q = cell.quad
        st = np.array([[cell.s0, cell.t0], [cell.s1, cell.t0], [cell.s1, cell.t1], [cell.s0, cell.t1]])
        if (z < NEAR).any():
            st = _clip_near(st, z, NEAR)
            if len(st) < 3:
                return
        # Homography from (s, t, 1) of the quad to pixels.
        Hst = K @ np.column_stack([R_cw @ q.u, R_cw @ q.v, R_cw @ q.origin + t_cw])
        ph = (Hst @ np.column_stack([st, np.ones(len(st))]).T).T
        pix = ph[:, :2] / ph[:, 2:3]
        bx0 = max(0, int(math.floor(pix[:, 0].min())))
        by0 = max(0, int(math.floor(pix[:, 1].min())))
        bx1 = min(W, int(math.ceil(pix[:, 0].max())) + 1)
        by1 = min(H, int(math.ceil(pix[:, 1].max())) + 1)
        if bx1 <= bx0 or by1 <= by0:
            return

        # Pyramid level: the largest texel-per-pixel stretch at the cell's centre.
        h0, w0 = q.levels[0].shape[:2]
        sc, tc = st.mean(axis=0)
        pc = Hst @ np.array([sc, tc, 1.0])
        J = (Hst[:2, :2] - np.outer(pc[:2] / pc[2], Hst[2, :2])) / pc[2]     # d pixel / d (s, t)
        J = J / np.array([w0, h0])                                           # d pixel / d texel
        smin = np.linalg.svd(J, compute_uv=False)[-1]
        level = 0 if smin >= 1.0 else min(len(q.levels) - 1, int(math.log2(1.0 / max(smin, 1e-9))))
        tex = q.levels[level]
        hl, wl = tex.shape[:2]
        margin = 2
        ox = max(0, int(math.floor(cell.s0 * wl)) - margin)
        oy = max(0, int(math.floor(cell.t0 * hl)) - margin)
        ex = min(wl, int(math.ceil(cell.s1 * wl)) + margin)
        ey = min(hl, int(math.ceil(cell.t1 * hl)) + margin)
        crop = tex[oy:ey, ox:ex]
        # crop pixel (x, y) has centre at s = (x + ox + 0.5) / wl, t = (y + oy + 0.5) / hl.
        A = np.array([[1.0 / wl, 0, (ox + 0.5) / wl], [0, 1.0 / hl, (oy + 0.5) / hl], [0, 0, 1.0]])
        Tb = np.array([[1.0, 0, -bx0], [0, 1.0, -by0], [0, 0, 1.0]])
        M = Tb @ Hst @ A
        bw, bh = bx1 - bx0, by1 - by0
        warped = cv2.warpPerspective(crop, M, (bw, bh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

        mask = np.zeros((bh, bw), np.uint8)
        shift = 4
        poly = np.round((pix - [bx0, by0]) * (1 << shift)).astype(np.int32)
        cv2.fillConvexPoly(mask, poly, 1, cv2.LINE_8, shift)

        # Inverse depth of the plane n·X + d = 0 (camera frame) along the ray K⁻¹ [u, v, 1].
        n_c = R_cw @ q.normal
        d_c = -float(n_c @ (R_cw @ q.origin + t_cw))
        a = -n_c[0] / (cam.fx * d_c)
        b = -n_c[1] / (cam.fy * d_c)
        c = -(n_c[2] - n_c[0] * cam.cx / cam.fx - n_c[1] * cam.cy / cam.fy) / d_c
        inv_z = (a * self._u[bx0:bx1])[None, :] + (b * self._v[by0:by1] + c)[:, None]
        zroi = zbuf[by0:by1, bx0:bx1]
        with np.errstate(divide="ignore"):
            zz = 1.0 / inv_z
        if q.decal:
            # Decals lie exactly on an earlier quad: win ties, within float noise.
            ok = (mask > 0) & (zz <= zroi * (1.0 + 1e-5)) & (zz > 0)
        else:
            ok = (mask > 0) & (zz < zroi) & (zz > 0)
        np.copyto(image[by0:by1, bx0:bx1], warped, where=ok[..., None])
        np.copyto(zroi, zz, where=ok)


def distortion_maps(camera: Camera, k1: float, k2: float) -> tuple[Camera, np.ndarray, np.ndarray]:
    """Ideal (pinhole) camera covering the distorted view, and the remap that distorts it.

    For each output pixel of the distorted camera, the maps give where to read in an ideal
    image rendered with the returned camera (same focal length, shifted principal point,
    larger canvas so barrel distortion has no black corners)."""
    W, H = camera.width, camera.height
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    norm = undistort_normalised(pts, camera.K, np.array([k1, k2, 0.0, 0.0, 0.0]))
    ix = norm[:, 0] * camera.fx + camera.cx
    iy = norm[:, 1] * camera.fy + camera.cy
    x0, y0 = math.floor(ix.min()) - 1, math.floor(iy.min()) - 1
    x1, y1 = math.ceil(ix.max()) + 2, math.ceil(iy.max()) + 2
    ideal = Camera(int(x1 - x0), int(y1 - y0), camera.fx, camera.fy, camera.cx - x0, camera.cy - y0)
    map_x = (ix - x0).reshape(H, W).astype(np.float32)
    map_y = (iy - y0).reshape(H, W).astype(np.float32)
    return ideal, map_x, map_y


def undistort_normalised(pts: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(N, 2) ideal normalised coordinates of distorted pixels (N, 1, 2), iterated to 1e-10."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    pts = np.asarray(pts, np.float64).reshape(-1, 1, 2)
    if hasattr(cv2, "undistortPointsIter"):      # OpenCV 4.x spells the iterated form this way
        return cv2.undistortPointsIter(pts, K, dist, None, None, crit).reshape(-1, 2)
    return cv2.undistortPoints(pts, K, dist, R=None, P=None, criteria=crit).reshape(-1, 2)
