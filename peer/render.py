"""The AR compositor: virtual house, avatars and shared area, z-buffered, then occluded by real depth.

Paper, "Occlusion Rendering Module": Unity draws the virtual content with the virtual
camera at the SLAM pose, and a fragment shader keeps the real image wherever the depth
map says a real surface is nearer than the virtual one. Here the same happens in numpy:

1. every mesh is moved into the camera frame (T_CS · T_SO), its back faces culled, the
   rest clipped against the near plane, and the house and the avatars rasterised together
   with a z-buffer. For all faces at once: the bounding box (off-screen faces dropped),
   the barycentric weights as affine functions of the pixel, the depth plane (1/z is affine
   in screen space: perspective-correct depth), and each row's covered span (exactly the
   pixel centres where all three weights are >= 0). Per face, only its tight box is
   touched: the plane, the z-test, OpenCV's masked copies of depth and colour. The shared
   area, flat on the table, is filled by OpenCV with its depth from the plane equation;
2. per pixel the virtual colour wins only where its depth is smaller than the real
   metric depth (no depth map: no occlusion, as in a plain AR overlay), tested only in
   the window the virtual content covers.

At 640×480 with the house, three avatars, the shared area and a depth map this takes
~12 ms of CPU a frame on the project's 2-core box, against 44-63 ms for the barycentric
fill over whole bounding boxes it replaces (the same pixels: tests/test_render_reference.py).

Geometry is in the table frame P of PROTOCOL.md (y = table normal toward the camera,
x toward the camera at plane estimation): the house stands on y = 0 at the table origin
with its door facing +x. Pinhole projection without lens distortion (render on
undistorted frames).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import cv2
import numpy as np

ORACLE_LABEL = "oracle depth"
# Overlays lying on the real table would fight with its measured depth; they are hidden only
# by things clearly above the table.
AREA_OCCLUSION_BIAS_M = 0.03
AREA_LIFT_M = 0.002          # drawn this far above the table plane
AREA_ALPHA = 0.35
AREA_EDGE_ALPHA = 0.85
AREA_EDGE_PX = 3
AREA_FILL_COLOR = (60, 200, 60)
AREA_EDGE_COLOR = (60, 230, 90)
LOST_COLOR = (150, 150, 150)


@dataclass
class Mesh:
    """Triangles with one colour each; vertices in the mesh's own frame."""

    vertices: np.ndarray          # (N, 3)
    faces: np.ndarray             # (M, 3) int
    colors: np.ndarray            # (M, 3) uint8 BGR
    normals: np.ndarray           # (M, 3) outward unit normals (for shading)
    shade: bool = True

    @staticmethod
    def merge(parts: list[Mesh]) -> Mesh:
        verts, faces, colors, normals = [], [], [], []
        offset = 0
        for p in parts:
            verts.append(p.vertices)
            faces.append(p.faces + offset)
            colors.append(p.colors)
            normals.append(p.normals)
            offset += len(p.vertices)
        return Mesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(colors),
                    np.concatenate(normals), parts[0].shade if parts else True)


def _part(vertices, faces, color, centre=None, shade: bool = True) -> Mesh:
    """A convex part: normals point away from its centre, so winding does not matter."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    c = v.mean(axis=0) if centre is None else np.asarray(centre, dtype=np.float64)
    a, b, d = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, d - a)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    flip = np.einsum("ij,ij->i", n, (a + b + d) / 3.0 - c) < 0
    n[flip] *= -1
    colors = np.tile(np.asarray(color, dtype=np.uint8), (len(f), 1))
    return Mesh(v, f, colors, n, shade)


def _quad(p0, p1, p2, p3, color, centre) -> Mesh:
    return _part([p0, p1, p2, p3], [[0, 1, 2], [0, 2, 3]], color, centre)


def box_mesh(lo, hi, color, shade: bool = True) -> Mesh:
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
         [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
    f = [[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6], [0, 4, 5], [0, 5, 1],
         [3, 2, 6], [3, 6, 7], [0, 3, 7], [0, 7, 4], [1, 5, 6], [1, 6, 2]]
    return _part(v, f, color, shade=shade)


def house_mesh(width: float = 0.16, length: float = 0.20, wall_height: float = 0.11,
               roof_height: float = 0.07, overhang: float = 0.02) -> Mesh:
    """A small house on y = 0, centred at the origin, front gable and door facing +x.

    width along x (front to back), length along z; the roof ridge runs along x.
    """
    hx, hz, h = width / 2, length / 2, wall_height
    walls = (205, 225, 240)
    roof = (45, 50, 170)
    parts = [box_mesh((-hx, 0.0, -hz), (hx, h, hz), walls)]
    # Roof prism: eaves at y = h beyond the side walls, ridge at y = h + roof_height over z = 0.
    rx, rz, top = hx + overhang, hz + overhang, h + roof_height
    centre = (0.0, h + roof_height / 3, 0.0)
    parts += [
        _quad((-rx, h, -rz), (rx, h, -rz), (rx, top, 0.0), (-rx, top, 0.0), roof, centre),
        _quad((-rx, h, rz), (rx, h, rz), (rx, top, 0.0), (-rx, top, 0.0), roof, centre),
        _part([(rx, h, -rz), (rx, h, rz), (rx, top, 0.0)], [[0, 1, 2]], walls, centre),
        _part([(-rx, h, -rz), (-rx, h, rz), (-rx, top, 0.0)], [[0, 1, 2]], walls, centre),
        _quad((-rx, h, -rz), (rx, h, -rz), (rx, h, rz), (-rx, h, rz), roof, (0.0, h + 1.0, 0.0)),
    ]
    eps = 0.002  # decals sit just outside the wall they belong to
    door_w, door_h = 0.05, 0.075
    parts.append(_quad((hx + eps, 0.0, -door_w / 2), (hx + eps, 0.0, door_w / 2),
                       (hx + eps, door_h, door_w / 2), (hx + eps, door_h, -door_w / 2), (35, 70, 120),
                       (0.0, door_h / 2, 0.0)))
    win = (235, 205, 130)
    for side in (-1.0, 1.0):
        z = side * (hz + eps)
        for x in (-hx / 2, hx / 2):
            parts.append(_quad((x - 0.02, 0.05, z), (x + 0.02, 0.05, z), (x + 0.02, 0.085, z),
                               (x - 0.02, 0.085, z), win, (x, 0.0675, 0.0)))
    back = -hx - eps
    parts.append(_quad((back, 0.05, -0.025), (back, 0.05, 0.025), (back, 0.085, 0.025), (back, 0.085, -0.025),
                       win, (0.0, 0.0675, 0.0)))
    return Mesh.merge(parts)


def avatar_mesh(color, head: float = 0.14, frustum_depth: float = 0.18, aspect: float = 4 / 3) -> Mesh:
    """A peer's camera: a head box around the camera centre and a viewing pyramid along +z (camera frame)."""
    h = head / 2
    parts = [box_mesh((-h, -h, -head * 0.9), (h, h, head * 0.1), color)]
    light = tuple(int(min(255, c * 0.6 + 100)) for c in color)
    fz = head * 0.1 + frustum_depth
    fx, fy = frustum_depth * 0.5 * aspect, frustum_depth * 0.5
    apex = (0.0, 0.0, head * 0.1)
    corners = [(-fx, -fy, fz), (fx, -fy, fz), (fx, fy, fz), (-fx, fy, fz)]
    v = [apex, *corners]
    f = [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1], [1, 2, 3], [1, 3, 4]]
    parts.append(_part(v, f, light))
    return Mesh.merge(parts)


def peer_color(peer: str) -> tuple[int, int, int]:
    """A stable, saturated BGR colour per peer id."""
    hue = zlib.crc32(peer.encode()) % 180
    hsv = np.uint8([[[hue, 200, 235]]])
    b, g, r = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


@dataclass
class Layer:
    """A rasterised layer: colour, depth (inf where empty) and, for overlays, per-pixel alpha."""

    color: np.ndarray             # (H, W, 3) uint8
    depth: np.ndarray             # (H, W) float32, camera z in SLAM units (inf: nothing)
    alpha: np.ndarray | None = None
    window: tuple[slice, slice] | None = None   # a box round all that was drawn (None: anywhere)

    @property
    def mask(self) -> np.ndarray:
        return np.isfinite(self.depth)

    def grow(self, y0: int, y1: int, x0: int, x1: int) -> None:
        """Widen `window` to take in rows y0:y1, columns x0:x1 (a window of None stays anywhere)."""
        if self.window is None:
            return
        ys, xs = self.window
        if ys.stop > ys.start and xs.stop > xs.start:
            y0, y1 = min(y0, ys.start), max(y1, ys.stop)
            x0, x1 = min(x0, xs.start), max(x1, xs.stop)
        self.window = (slice(y0, y1), slice(x0, x1))


@dataclass
class AreaOverlay:
    """The shared area in the window its projection covers: depth (inf off the area) and its outline."""

    window: tuple[slice, slice]
    depth: np.ndarray             # (h, w) float32, camera z in SLAM units
    edge: np.ndarray              # (h, w) bool: the outline (the rest of the finite depth is fill)


@dataclass
class RenderResult:
    image: np.ndarray             # the composited frame (BGR uint8)
    virtual_depth: np.ndarray     # opaque virtual content's camera depth (SLAM units), inf where none
    virtual_mask: np.ndarray      # pixels covered by opaque virtual content
    visible_mask: np.ndarray      # of those, pixels shown after the occlusion test
    labels: list[str] = field(default_factory=list)

    @property
    def occluded_mask(self) -> np.ndarray:
        return self.virtual_mask & ~self.visible_mask


class Rasterizer:
    """Z-buffered triangle rasteriser for a pinhole camera; pixel centres at integer coordinates."""

    def __init__(self, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                 near: float = 0.02) -> None:
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.width, self.height = int(width), int(height)
        self.near = float(near)
        self._cols = np.arange(self.width, dtype=np.int16)
        self._ramp = np.arange(max(self.width, self.height), dtype=np.float64)

    def new_layer(self, with_alpha: bool = False) -> Layer:
        h, w = self.height, self.width
        return Layer(np.zeros((h, w, 3), np.uint8), np.full((h, w), np.inf, np.float32),
                     np.zeros((h, w), np.float32) if with_alpha else None, (slice(0, 0), slice(0, 0)))

    def clip_polygon_near(self, poly: np.ndarray) -> np.ndarray:
        """A convex camera-frame polygon (K, 3) cut to z >= near (Sutherland–Hodgman)."""
        out = []
        k = len(poly)
        for i in range(k):
            a, b = poly[i], poly[(i + 1) % k]
            a_in, b_in = a[2] >= self.near, b[2] >= self.near
            if a_in:
                out.append(a)
            if a_in != b_in:
                s = (self.near - a[2]) / (b[2] - a[2])
                out.append(a + s * (b - a))
        return np.array(out).reshape(-1, 3)

    def clip_near(self, tri: np.ndarray) -> list[np.ndarray]:
        """A camera-frame triangle cut to z >= near: 0, 1 or 2 triangles."""
        poly = self.clip_polygon_near(tri)
        if len(poly) < 3:
            return []
        return [np.array([poly[0], poly[k], poly[k + 1]]) for k in range(1, len(poly) - 1)]

    def draw(self, layer: Layer, tris_c: np.ndarray, colors: np.ndarray, alpha: float | None = None) -> None:
        """Rasterise (M, 3, 3) camera-frame triangles with (M, 3) colours into the layer."""
        z = tris_c[:, :, 2]
        inside = (z >= self.near).all(axis=1)
        partial = ~inside & (z >= self.near).any(axis=1)
        tris = [tris_c[inside]]
        cols = [colors[inside]]
        for t, c in zip(tris_c[partial], colors[partial], strict=True):
            pieces = self.clip_near(t)
            tris += [np.stack(pieces)] if pieces else []
            cols += [np.tile(c, (len(pieces), 1))] if pieces else []
        tris_all = np.concatenate(tris)
        cols_all = np.concatenate(cols)
        if len(tris_all) == 0:
            return
        zs = tris_all[:, :, 2]
        us = self.fx * tris_all[:, :, 0] / zs + self.cx
        vs = self.fy * tris_all[:, :, 1] / zs + self.cy
        # Everything a face needs, for all faces at once; the per-face loop below only touches pixels.
        x0 = np.maximum(np.ceil(us.min(axis=1)), 0)
        x1 = np.minimum(np.floor(us.max(axis=1)), self.width - 1)
        y0 = np.maximum(np.ceil(vs.min(axis=1)), 0)
        y1 = np.minimum(np.floor(vs.max(axis=1)), self.height - 1)
        area = (us[:, 1] - us[:, 0]) * (vs[:, 2] - vs[:, 0]) - (us[:, 2] - us[:, 0]) * (vs[:, 1] - vs[:, 0])
        # Off-screen and degenerate faces cost nothing.
        keep = (x0 <= x1) & (y0 <= y1) & (np.abs(area) >= 1e-12)
        if not keep.any():
            return
        # Barycentric weight of vertex i, affine in the pixel (u, v): λi = A[i]·u + B[i]·v + C[i], from the edge
        # (j, k) opposite it, normalised by the signed area (so λi >= 0 inside, whatever the winding).
        j, k = (1, 2, 0), (2, 0, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            A = (vs[:, j] - vs[:, k]) / area[:, None]
            B = (us[:, k] - us[:, j]) / area[:, None]
            C = (us[:, j] * vs[:, k] - us[:, k] * vs[:, j]) / area[:, None]
            # 1/z is affine in screen space (the face's depth plane): 1/z = P·u + Q·v + R.
            inv_z = 1.0 / zs
        P, Q, R = (A * inv_z).sum(axis=1), (B * inv_z).sum(axis=1), (C * inv_z).sum(axis=1)
        idx = np.flatnonzero(keep)
        spans = self._spans(idx, x0, x1, y0, y1, A, B, C)
        for i, (bx0, bx1, by0, lo, hi) in zip(idx, spans, strict=True):
            if len(lo):
                self._fill(layer, bx0, bx1, by0, lo, hi, (P[i], Q[i], R[i]), cols_all[i], alpha)

    @staticmethod
    def _spans(idx, x0, x1, y0, y1, A, B, C) -> list[tuple[int, int, int, np.ndarray, np.ndarray]]:
        """Each face's covered span on each row: exactly the pixel centres where every λi >= 0, computed
        for the rows of all faces at once. Per face (x0, x1, y0 of its tight box, lo, hi: (rows, 1) int16
        first and last covered column of each row; an empty row has lo > hi)."""
        n = (y1[idx] - y0[idx] + 1).astype(np.int64)
        face = np.repeat(np.arange(len(idx)), n)
        first = np.cumsum(n) - n
        rows = y0[idx][face] + (np.arange(n.sum()) - first[face])
        a, b, c = A[idx][face], B[idx][face], C[idx][face]
        s = b * rows[:, None] + c  # λi = a·u + s on a row
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = -s / a
        lo = np.maximum(np.where(a > 0, bound, -np.inf).max(axis=1), x0[idx][face])
        hi = np.minimum(np.where(a < 0, bound, np.inf).min(axis=1), x1[idx][face])
        # An edge along the rows (a = 0) has a row all in or all out.
        hi[((a == 0) & (s < 0)).any(axis=1)] = -np.inf
        # The same tolerance as a barycentric test with λ >= -1e-9 (pixel centres on an edge are in).
        lo = np.ceil(lo - 1e-7)
        hi = np.floor(hi + 1e-7)
        full = lo <= hi
        lo[~full], hi[~full] = 32000, -32000
        # Each face's tight box: its first and last covered row, its leftmost and rightmost covered column.
        at = np.arange(len(rows))
        r0 = np.minimum.reduceat(np.where(full, at, len(rows)), first)
        r1 = np.maximum.reduceat(np.where(full, at, -1), first) + 1
        bx0, bx1 = np.minimum.reduceat(lo, first), np.maximum.reduceat(hi, first)
        lo16, hi16 = lo.astype(np.int16)[:, None], hi.astype(np.int16)[:, None]
        return [(int(bx0[k]), int(bx1[k]), int(rows[r0[k]]), lo16[r0[k]:r1[k]], hi16[r0[k]:r1[k]]) if r1[k] > 0
                else (0, -1, 0, lo16[:0], hi16[:0]) for k in range(len(idx))]

    def _fill(self, layer: Layer, x0: int, x1: int, y0: int, lo: np.ndarray, hi: np.ndarray,
              plane: tuple[float, float, float], color, alpha: float | None) -> None:
        """One triangle, given its spans: the depth plane and the z-test only inside its tight box."""
        y1 = y0 + len(lo) - 1
        # int16 compares: numpy's broadcast compares are its slowest step here, and images are < 32768 wide.
        cols = self._cols[x0:x1 + 1][None, :]
        cover = cols >= lo
        cover &= cols <= hi
        # The plane relative to the box's corner keeps float32 exact enough far from the image origin.
        p, q, r = plane
        r_corner = p * x0 + q * y0 + r
        du = (p * self._ramp[:x1 - x0 + 1])[None, :].astype(np.float32)
        dv = (q * self._ramp[:y1 - y0 + 1] + r_corner)[:, None].astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            depth = np.add(du, dv)
            np.divide(np.float32(1.0), depth, out=depth)
        box = (slice(y0, y1 + 1), slice(x0, x1 + 1))
        zbuf = layer.depth[box]
        win = np.less(depth, zbuf)
        win &= cover
        # OpenCV's masked copies write into the layer's views in place (numpy's copyto(where=) is ~20x slower).
        mask = win.view(np.uint8)
        cv2.copyTo(depth, mask, zbuf)
        # One row of the colour repeated: np.full of a 3-channel colour is ~50x slower.
        solid = np.repeat(np.full((1, win.shape[1], 3), color, np.uint8), win.shape[0], axis=0)
        cv2.copyTo(solid, mask, layer.color[box])
        if layer.alpha is not None:
            np.copyto(layer.alpha[box], np.float32(1.0 if alpha is None else alpha), where=win)
        layer.grow(y0, y1 + 1, x0, x1 + 1)


def _transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


class ARRenderer:
    """Draws the shared virtual scene over a camera frame with the paper's depth-based occlusion.

    `render(image, T_SC, T_SP, avatars, area_xz, depth, depth_label, lost)`:
    - T_SC: this camera in its SLAM frame; T_SP: the table frame in the same SLAM frame;
    - avatars: other users' cameras in this SLAM frame (peer.avatars.Avatar: its `peer` and `T_SC`);
    - lost: the peers among them drawn as lost (no pose for a while at the frame's time);
    - area_xz: the shared area, a convex (x, z) polygon in the table frame, or None;
    - depth: metric depth (H, W) for the occlusion test in the SLAM frame's units (metres once the
      peer is scale-calibrated; a depth worker aligned to this peer's map points answers in them),
      or None (no occlusion);
    - depth_label: what the depth is ("oracle depth", a model name, ...), drawn on the frame.
    """

    def __init__(self, intrinsics, *, near: float = 0.02, house: Mesh | None = None,
                 light_dir=(0.35, 1.0, 0.55), scale: float = 1.0) -> None:
        self.intrinsics = intrinsics
        self.raster = Rasterizer(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy,
                                 intrinsics.width, intrinsics.height, near)
        self.house = house if house is not None else house_mesh()
        l = np.asarray(light_dir, dtype=np.float64)
        self.light_P = l / np.linalg.norm(l)  # light direction in the table frame (from above, front-left)
        # SLAM units per metre: meshes are sized in metres; a peer not yet scale-calibrated passes its estimate.
        self.scale = float(scale)
        self._avatar_meshes: dict[tuple[int, int, int], Mesh] = {}
        self._solids: dict[tuple[int, int, int], np.ndarray] = {}

    # ------------------------------------------------------------------ virtual layers

    def _shade(self, mesh: Mesh, R_SO: np.ndarray, R_SP: np.ndarray) -> np.ndarray:
        if not mesh.shade:
            return mesh.colors
        light_O = R_SO.T @ (R_SP @ self.light_P)
        k = 0.45 + 0.55 * np.clip(mesh.normals @ light_O, 0.0, 1.0)
        return np.clip(mesh.colors.astype(np.float64) * k[:, None], 0, 255).astype(np.uint8)

    def _front_faces(self, mesh: Mesh, T_CO: np.ndarray, colors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mesh's faces that face the camera, as camera-frame triangles, and their colours."""
        v = _transform(T_CO, mesh.vertices * self.scale)
        tris = v[mesh.faces]
        # Back faces of the closed, outward-oriented parts can never be seen: skip half the work.
        facing = np.einsum("ij,ij->i", mesh.normals @ T_CO[:3, :3].T, tris.mean(axis=1)) < 0
        return tris[facing], colors[facing]

    def _avatar_mesh(self, color) -> Mesh:
        key = tuple(int(c) for c in color)
        if key not in self._avatar_meshes:
            self._avatar_meshes[key] = avatar_mesh(key)
        return self._avatar_meshes[key]

    def render_layers(self, T_SC, T_SP, avatars=(), area_xz=None,
                      lost: frozenset[str] = frozenset()) -> tuple[Layer, AreaOverlay | None]:
        """(opaque layer: house + avatars, the shared area's overlay or None)."""
        T_SC = np.asarray(T_SC, dtype=np.float64)
        T_SP = np.asarray(T_SP, dtype=np.float64)
        T_CS = np.linalg.inv(T_SC)
        T_CP = T_CS @ T_SP
        faces = [self._front_faces(self.house, T_CP, self._shade(self.house, T_SP[:3, :3], T_SP[:3, :3]))]
        for av in avatars:
            T_SA = np.asarray(av.T_SC, dtype=np.float64)
            mesh = self._avatar_mesh(LOST_COLOR if av.peer in lost else peer_color(av.peer))
            faces.append(self._front_faces(mesh, T_CS @ T_SA, self._shade(mesh, T_SA[:3, :3], T_SP[:3, :3])))
        # The house and every avatar in one z-buffered pass: one set of per-face arrays, not one per mesh.
        opaque = self.raster.new_layer()
        self.raster.draw(opaque, np.concatenate([t for t, _ in faces]), np.concatenate([c for _, c in faces]))
        overlay = None
        if area_xz is not None and len(area_xz) >= 3:
            overlay = self._area_overlay(T_CP, area_xz)
        return opaque, overlay

    def _area_overlay(self, T_CP: np.ndarray, area_xz) -> AreaOverlay | None:
        """The shared area and its outline, in the window they cover.

        It lies in the table plane, so OpenCV fills its projection and each pixel's depth
        comes from the plane equation: exact, and far cheaper than rasterising a polygon
        that covers half the image triangle by triangle."""
        r = self.raster
        pts = np.asarray(area_xz, dtype=np.float64).reshape(-1, 2)
        lift = AREA_LIFT_M * self.scale
        P = np.column_stack([pts[:, 0], np.full(len(pts), lift), pts[:, 1]])
        poly = r.clip_polygon_near(_transform(T_CP, P))
        if len(poly) < 3:
            return None
        uv = np.column_stack([r.fx * poly[:, 0] / poly[:, 2] + r.cx, r.fy * poly[:, 1] / poly[:, 2] + r.cy])
        # 4 fractional bits, as cv2 draws with `shift`; clamp so far-off vertices stay in int32.
        fixed = np.round(np.clip(uv, -4e6, 4e6) * 16).astype(np.int32).reshape(-1, 1, 2)
        fill = np.zeros((r.height, r.width), np.uint8)
        cv2.fillPoly(fill, [fixed], 1, cv2.LINE_8, 4)
        edge = np.zeros_like(fill)
        cv2.polylines(edge, [fixed], True, 1, AREA_EDGE_PX, cv2.LINE_8, 4)
        x, y, w, h = cv2.boundingRect(fill | edge)
        if w == 0 or h == 0:
            return None
        win = (slice(y, y + h), slice(x, x + w))
        n = T_CP[:3, :3] @ np.array([0.0, 1.0, 0.0])
        offset = float(n @ (T_CP[:3, :3] @ np.array([0.0, lift, 0.0]) + T_CP[:3, 3]))
        # Ray of pixel (u, v) is ((u − cx)/fx, (v − cy)/fy, 1); it meets the plane n·X = offset at z = offset / (n·ray).
        ru = ((np.arange(x, x + w, dtype=np.float32) - r.cx) / r.fx)[None, :]
        rv = ((np.arange(y, y + h, dtype=np.float32) - r.cy) / r.fy)[:, None]
        denom = np.float32(n[0]) * ru + (np.float32(n[1]) * rv + np.float32(n[2]))
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.divide(np.float32(offset), denom, out=denom)
        on_edge = edge[win] > 0
        on = (fill[win] > 0) | on_edge
        on &= z >= r.near  # also false where z is nan (the ray runs along the plane)
        on_edge &= on
        return AreaOverlay(win, np.where(on, z, np.float32(np.inf)), on_edge)

    def _solid(self, color) -> np.ndarray:
        """A frame-sized image of one colour (cached): what the area is blended with."""
        key = tuple(int(c) for c in color)
        if key not in self._solids:
            self._solids[key] = np.full((self.raster.height, self.raster.width, 3), key, np.uint8)
        return self._solids[key]

    # ------------------------------------------------------------------ occlusion + composite

    @staticmethod
    def visible(virtual_depth: np.ndarray, real_depth: np.ndarray | None, bias: float = 0.0) -> np.ndarray:
        """The fragment test: virtual pixels nearer than the real surface (invalid real depth: far)."""
        mask = np.isfinite(virtual_depth)
        if real_depth is None:
            return mask
        # `~(real > 0)`: no real surface there (0 = unknown in TUM files, or nan); inf compares as far.
        mask &= (virtual_depth < real_depth + np.float32(bias)) | ~(real_depth > 0)
        return mask

    def _fit_depth(self, depth: np.ndarray | None) -> np.ndarray | None:
        if depth is None:
            return None
        d = np.asarray(depth, dtype=np.float32)
        h, w = self.raster.height, self.raster.width
        if d.shape != (h, w):
            d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
        return d

    def render(self, image: np.ndarray, T_SC, T_SP, avatars=(), area_xz=None, depth: np.ndarray | None = None,
               depth_label: str | None = None, lost: frozenset[str] = frozenset()) -> RenderResult:
        real = self._fit_depth(depth)
        opaque, overlay = self.render_layers(T_SC, T_SP, avatars, area_xz, lost)
        out = np.array(image, dtype=np.uint8, copy=True)
        if overlay is not None:
            self._blend_area(out, overlay, opaque, real)
        # Only the window the virtual content covers is tested and copied: mostly a small part of the frame.
        ow = opaque.window
        vis = np.zeros(opaque.depth.shape, bool)
        vis[ow] = self.visible(opaque.depth[ow], None if real is None else real[ow])
        cv2.copyTo(opaque.color[ow], vis[ow].view(np.uint8), out[ow])
        labels = self._draw_labels(out, T_SC, avatars, lost)
        if depth_label:
            status = f"depth: {depth_label}"
        else:
            status = "depth: none (no occlusion)" if real is None else "depth: metric"
        _text(out, status, (8, out.shape[0] - 10), (255, 255, 255))
        labels.append(status)
        return RenderResult(out, opaque.depth, opaque.mask, vis, labels)

    def _blend_area(self, out: np.ndarray, overlay: AreaOverlay, opaque: Layer, real: np.ndarray | None) -> None:
        """The translucent area over the camera image, where the real scene and the opaque content leave it seen."""
        win = overlay.window
        shown = self.visible(overlay.depth, None if real is None else real[win], AREA_OCCLUSION_BIAS_M * self.scale)
        shown &= overlay.depth < opaque.depth[win]
        base = out[win]
        for mask, color, a in ((shown & ~overlay.edge, AREA_FILL_COLOR, AREA_ALPHA),
                               (shown & overlay.edge, AREA_EDGE_COLOR, AREA_EDGE_ALPHA)):
            # base·(1 − a) + colour·a, rounded: OpenCV's SIMD blend of the window, kept where the mask is.
            blend = cv2.addWeighted(base, 1.0 - a, self._solid(color)[win], a, 0.0)
            cv2.copyTo(blend, mask.view(np.uint8), base)

    def _draw_labels(self, out: np.ndarray, T_SC, avatars, lost: frozenset[str]) -> list[str]:
        labels = []
        T_CS = np.linalg.inv(np.asarray(T_SC, dtype=np.float64))
        r = self.raster
        for av in avatars:
            text = f"{av.peer} (lost)" if av.peer in lost else av.peer
            # Anchor above the head box (camera -y is up for an upright peer).
            top = _transform(T_CS @ np.asarray(av.T_SC, dtype=np.float64), np.array([[0.0, -0.1 * self.scale, 0.0]]))
            x, y, z = top[0]
            if z <= r.near:
                continue
            u, v = r.fx * x / z + r.cx, r.fy * y / z + r.cy
            if not (-40 <= u < r.width + 40 and -r.height <= v < r.height + 60):
                continue
            color = LOST_COLOR if av.peer in lost else peer_color(av.peer)
            org = (int(np.clip(u - 4 * len(text), 2, r.width - 8 * len(text))), int(np.clip(v - 6, 14, r.height - 24)))
            _text(out, text, org, color)
            labels.append(text)
        return labels


def _text(img: np.ndarray, text: str, org: tuple[int, int], color) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, tuple(int(c) for c in color), 1, cv2.LINE_AA)
