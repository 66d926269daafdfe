"""Render a scene of textured quads: one homography warp per screen-sized piece, z-buffered.

A plane maps to the image by a homography, so each quad is drawn by warping its texture
with `cv2.warpPerspective` into the quad's bounding box, from the pyramid level whose
texel area matches the on-screen pixel area (what a camera's pixel integrates). Depth is exact: on a
plane 1/z is affine in pixel coordinates. Quads are split into cells so each cell can
pick its own level (a floor seen at a grazing angle needs several) and is clipped
against the near plane in its own (s, t) parameters before projection.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from coplanar.shared.geometry import camera_matrix
from coplanar.shared.sim.scene import Quad, Scene

NEAR = 0.05
CELL_M = 1.5           # world size of a cell (levels and clipping are chosen per cell)
CELL_TEXELS = 768      # and at most this many level-0 texels across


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
        return camera_matrix(self.fx, self.fy, self.cx, self.cy)


@dataclasses.dataclass
class _Cell:
    quad: int              # index into the renderer's quads
    st: np.ndarray         # (4, 2) (s, t) corners (s0,t0) (s1,t0) (s1,t1) (s0,t1)
    corners: np.ndarray    # (4, 3) world corners


def _cells(qi: int, quad: Quad) -> list[_Cell]:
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
            out.append(_Cell(qi, st, corners))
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
    """Draws one `Scene` from any camera pose; built once, called per frame.

    The z-buffer holds inverse depth (0 = nothing yet): it is what is affine on a plane,
    so no per-pixel division is needed until the final depth map."""

    def __init__(self, scene: Scene, camera: Camera):
        self.camera = camera
        quads = scene.quads
        self.quads = quads
        self.cells = [c for qi, q in enumerate(quads) for c in _cells(qi, q)]
        self._cell_quad = np.array([c.quad for c in self.cells])
        self._corners = np.stack([c.corners for c in self.cells])            # (N, 4, 3)
        self._q_normals = np.stack([q.normal for q in quads])                 # (Q, 3)
        self._q_origin = np.stack([q.origin for q in quads])
        self._q_u = np.stack([q.u for q in quads])
        self._q_v = np.stack([q.v for q in quads])
        self._decal = np.array([quads[c.quad].decal for c in self.cells])
        self._u = np.arange(camera.width, dtype=np.float32)
        self._v = np.arange(camera.height, dtype=np.float32)

    def render(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image (H, W, 3) BGR uint8 and depth (H, W) float32 metres (0 where nothing) for a
        camera-to-world pose in the OpenCV convention."""
        cam = self.camera
        W, H = cam.width, cam.height
        K = cam.K
        R_cw = T_wc[:3, :3].T
        C = T_wc[:3, 3]
        t_cw = -R_cw @ C
        image = np.zeros((H, W, 3), np.uint8)
        ibuf = np.zeros((H, W), np.float32)

        # Per quad: homography (s, t, 1) -> pixel, and the plane's inverse-depth coefficients.
        Hs = np.einsum("ij,qjk->qik", K, np.stack([self._q_u @ R_cw.T, self._q_v @ R_cw.T,
                                                   self._q_origin @ R_cw.T + t_cw], axis=2))
        n_c = self._q_normals @ R_cw.T
        d_c = -np.einsum("qk,qk->q", n_c, self._q_origin @ R_cw.T + t_cw)
        facing_q = d_c > 1e-9           # camera on the visible side of the plane
        with np.errstate(divide="ignore", invalid="ignore"):
            coef = np.stack([-n_c[:, 0] / (cam.fx * d_c), -n_c[:, 1] / (cam.fy * d_c),
                             -(n_c[:, 2] - n_c[:, 0] * cam.cx / cam.fx - n_c[:, 1] * cam.cy / cam.fy) / d_c], 1)

        # Vectorised culling: back faces, cells fully behind the near plane or off screen.
        pc = self._corners @ R_cw.T + t_cw                                   # (N, 4, 3)
        zc = pc[..., 2]
        ahead = (zc >= NEAR).any(axis=1)
        zsafe = np.maximum(zc, NEAR)
        px = cam.fx * pc[..., 0] / zsafe + cam.cx
        py = cam.fy * pc[..., 1] / zsafe + cam.cy
        behind_any = (zc < NEAR).any(axis=1)
        off = ~behind_any & ((px.max(1) < -1) | (px.min(1) > W) | (py.max(1) < -1) | (py.min(1) > H))
        draw = facing_q[self._cell_quad] & ahead & ~off
        # Near to far, so hidden cells are found hidden before they are warped; decals last,
        # since they must land on the surface they lie on.
        idx = np.flatnonzero(draw)
        dist = np.linalg.norm(self._corners[idx].mean(axis=1) - C, axis=1)
        idx = idx[np.lexsort((dist, self._decal[idx]))]
        for i in idx:
            qi = self._cell_quad[i]
            self._draw_cell(self.cells[i], self.quads[qi], zc[i], Hs[qi], coef[qi], image, ibuf)
        with np.errstate(divide="ignore"):
            depth = np.where(ibuf > 0, 1.0 / ibuf, 0.0).astype(np.float32)
        return image, depth

    def _draw_cell(self, cell: _Cell, q: Quad, z: np.ndarray, Hst: np.ndarray, coef: np.ndarray,
                   image: np.ndarray, ibuf: np.ndarray) -> None:
        W, H = self.camera.width, self.camera.height
        st = cell.st
        if (z < NEAR).any():
            st = _clip_near(st, z, NEAR)
            if len(st) < 3:
                return
        ph = np.c_[st, np.ones(len(st))] @ Hst.T
        pix = ph[:, :2] / ph[:, 2:3]
        bx0 = max(0, int(math.floor(pix[:, 0].min())))
        by0 = max(0, int(math.floor(pix[:, 1].min())))
        bx1 = min(W, int(math.ceil(pix[:, 0].max())) + 1)
        by1 = min(H, int(math.ceil(pix[:, 1].max())) + 1)
        if bx1 <= bx0 or by1 <= by0:
            return
        a, b, c = (float(x) for x in coef)
        ibroi = ibuf[by0:by1, bx0:bx1]
        # Hidden already (inverse depth is affine, so its largest value is at a vertex)?
        inv_vertices = a * pix[:, 0] + b * pix[:, 1] + c
        if not q.decal and ibroi.min() > inv_vertices.max():
            return

        # Pyramid level from the texels per pixel at the cell's centre, by area: the largest
        # stretch would blur oblique surfaces (the marker seen from a chair) far more than a
        # camera does, the smallest would alias.
        h0, w0 = q.levels[0].shape[:2]
        sc, tc = st.mean(axis=0)
        pc = Hst @ np.array([sc, tc, 1.0])
        J = (Hst[:2, :2] - np.outer(pc[:2] / pc[2], Hst[2, :2])) / pc[2]     # d pixel / d (s, t)
        px_per_texel2 = abs(J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]) / (w0 * h0)
        level = 0 if px_per_texel2 >= 1.0 else \
            min(len(q.levels) - 1, int(0.5 * math.log2(1.0 / max(px_per_texel2, 1e-18))))
        tex = q.levels[level]
        hl, wl = tex.shape[:2]
        margin = 2
        s0, t0 = cell.st[0]
        s1, t1 = cell.st[2]
        ox = max(0, int(math.floor(s0 * wl)) - margin)
        oy = max(0, int(math.floor(t0 * hl)) - margin)
        ex = min(wl, int(math.ceil(s1 * wl)) + margin)
        ey = min(hl, int(math.ceil(t1 * hl)) + margin)
        # crop pixel (x, y) has its centre at s = (x + ox + 0.5) / wl, t = (y + oy + 0.5) / hl.
        A = np.array([[1.0 / wl, 0, (ox + 0.5) / wl], [0, 1.0 / hl, (oy + 0.5) / hl], [0, 0, 1.0]])
        Tb = np.array([[1.0, 0, -bx0], [0, 1.0, -by0], [0, 0, 1.0]])
        bw, bh = bx1 - bx0, by1 - by0
        warped = cv2.warpPerspective(tex[oy:ey, ox:ex], Tb @ Hst @ A, (bw, bh), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)

        mask = np.zeros((bh, bw), np.uint8)
        shift = 4
        poly = np.round((pix - [bx0, by0]) * (1 << shift)).astype(np.int32)
        cv2.fillConvexPoly(mask, poly, 255, cv2.LINE_8, shift)
        inv = (a * self._u[bx0:bx1])[None, :] + (b * self._v[by0:by1] + c)[:, None]
        if q.decal:
            # Decals lie exactly on an earlier quad: win ties, within float noise.
            ok = cv2.compare(inv, ibroi * np.float32(1.0 - 1e-5), cv2.CMP_GE)
        else:
            ok = cv2.compare(inv, ibroi, cv2.CMP_GT)
        cv2.bitwise_and(ok, mask, dst=ok)
        cv2.copyTo(warped, ok, image[by0:by1, bx0:bx1])
        cv2.copyTo(inv, ok, ibroi)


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
