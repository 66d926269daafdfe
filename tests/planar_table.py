"""A table on the floor, drawn plane by plane: views in milliseconds, for the table-frame tests.

A table top (a textured rectangle, or a disc) lies on the plane y = 0 of the world, whose y axis is
up; the floor (another texture) 0.75 m below it. A view is two homographies (floor, then table top),
exact for planes; the "map points" of a view are points of the table top the camera sees, with
noise. `write_tum` writes a room as a TUM RGB-D folder (rgb, depth, groundtruth.txt, camera.yaml,
scene.json with the table's corners) that `coplanar peer --tracker groundtruth` plays, S being the
first camera's frame there as for any TUM folder.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from coplanar.shared.datasets import Intrinsics, write_camera_yaml
from coplanar.shared.datasets import write_tum as write_poses

W, H = 320, 240
K = np.array([[260.0, 0.0, W / 2], [0.0, 260.0, H / 2], [0.0, 0.0, 1.0]])
FLOOR = -0.75
TEX = 0.004  # m per texture pixel


def texture(rng, shape, base, contrast):
    t = rng.normal(0, 1, shape + (3,)).astype(np.float32)
    t = cv2.GaussianBlur(t, (0, 0), 2.0) * contrast * 4 + np.asarray(base, np.float32)
    for _ in range(shape[0] * shape[1] // 4000):  # a few blots, so the texture has edges of its own
        c = (int(rng.integers(0, shape[1])), int(rng.integers(0, shape[0])))
        cv2.circle(t, c, int(rng.integers(3, 12)), tuple(float(x) for x in rng.uniform(0, 255, 3)), -1)
    return np.clip(t, 0, 255).astype(np.uint8)


class Scene:
    def __init__(self, size=(1.2, 0.8), yaw_deg=20.0, centre=(0.1, -0.05), round_table=False, seed=0,
                 marker=None):
        """`marker` (centre (x, z), width m): a printed square marker on the table top, axis-aligned
        with the table: a black border around a black-and-white pattern, the sharpest straight edges
        on the table."""
        rng = np.random.default_rng(seed)
        self.size, self.centre, self.round = size, np.asarray(centre, float), round_table
        self.yaw = math.radians(yaw_deg)
        self.u = np.array([math.cos(self.yaw), math.sin(self.yaw)])  # the table's first axis in (x, z)
        self.v = np.array([-self.u[1], self.u[0]])
        half = max(size) * 0.75
        self.top_origin = self.centre - half
        n = int(2 * half / TEX)
        self.top = texture(rng, (n, n), (150, 120, 90), 25)
        # The floor reaches farther than the plane is ever warped (max_range, min_view_deg), so its own
        # end is never in view.
        self.floor_origin = self.centre - 7.0
        self.floor = texture(rng, (700, 700), (70, 90, 60), 30)
        self.top_mask = self._mask(n)
        self.marker = None
        if marker is not None:
            (mx, mz), w = marker
            self.marker = (np.array([mx, mz], float), float(w))
            a, b = np.meshgrid(np.arange(n), np.arange(n))
            q = np.stack([a, b], -1) * TEX + self.top_origin - self.marker[0]
            qu, qv = q @ self.u, q @ self.v
            inside = (np.abs(qu) <= w / 2) & (np.abs(qv) <= w / 2)
            border = inside & ((np.abs(qu) > 0.4 * w) | (np.abs(qv) > 0.4 * w))
            cells = ((np.floor(qu / (w / 8)) + np.floor(qv / (w / 8))) % 2 == 0) & inside & ~border
            self.top[inside] = 255
            self.top[border | cells] = 0

    def _mask(self, n):
        # Texture pixel (col a, row b) is (x, z) = top_origin + TEX · (a, b).
        a, b = np.meshgrid(np.arange(n), np.arange(n))
        p = np.stack([a, b], -1) * TEX + self.top_origin - self.centre
        if self.round:
            inside = np.hypot(p[..., 0], p[..., 1]) <= self.size[0] / 2
        else:
            inside = (np.abs(p @ self.u) <= self.size[0] / 2) & (np.abs(p @ self.v) <= self.size[1] / 2)
        return inside.astype(np.uint8)

    def corners(self):
        a, b = self.size[0] / 2, self.size[1] / 2
        c = self.centre
        return np.array([c - a * self.u - b * self.v, c + a * self.u - b * self.v, c + a * self.u + b * self.v,
                         c - a * self.u + b * self.v])

    def render(self, T_WC, noise=0.0, rng=None):
        T_CW = np.linalg.inv(T_WC)
        img = np.full((H, W, 3), 200, np.uint8)
        # Rays that go down: the planes below the camera are in front of it along them.
        uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T @ T_WC[:3, :3].T
        down = (rays[..., 1] < -1e-6).astype(np.uint8)
        for y, tex, origin, step, mask in ((FLOOR, self.floor, self.floor_origin, 0.02, None),
                                           (0.0, self.top, self.top_origin, TEX, self.top_mask)):
            A = np.array([[step, 0, origin[0]], [0, 0, y], [0, step, origin[1]]])
            Hm = K @ (T_CW[:3, :3] @ A + np.outer(T_CW[:3, 3], [0, 0, 1]))
            warped = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_LINEAR)
            cover = cv2.warpPerspective(np.ones(tex.shape[:2], np.uint8) if mask is None else mask, Hm, (W, H),
                                        flags=cv2.INTER_NEAREST)
            sel = (cover > 0) & (down > 0)
            img[sel] = warped[sel]
        if noise:
            img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
        return img

    def on_table(self, xz):
        q = np.asarray(xz, float) - self.centre
        if self.round:
            return np.hypot(q[..., 0], q[..., 1]) <= self.size[0] / 2
        return (np.abs(q @ self.u) <= self.size[0] / 2) & (np.abs(q @ self.v) <= self.size[1] / 2)

    def depth(self, T_WC):
        """Metres along the camera's z to the table top or, beyond it, the floor, per pixel (0: sky)."""
        uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        d = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T @ T_WC[:3, :3].T  # z_C = 1
        c = T_WC[:3, 3]
        out = np.zeros((H, W))
        with np.errstate(divide="ignore", invalid="ignore"):
            for y, table in ((FLOOR, False), (0.0, True)):
                t = (y - c[1]) / d[..., 1]
                hit = np.isfinite(t) & (t > 0)
                if table:
                    xz = c[[0, 2]] + t[..., None] * d[..., [0, 2]]
                    hit &= self.on_table(np.where(hit[..., None], xz, 0.0))
                out = np.where(hit, t, out)
        return out.astype(np.float32)

    def marker_corners(self):
        """The marker's corners in the world (x, y=0, z)."""
        c, w = self.marker
        xz = np.array([c + w / 2 * (su * self.u + sv * self.v) for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        return np.column_stack([xz[:, 0], np.zeros(4), xz[:, 1]])

    def points(self, T_WC, rng, n=400, noise=0.002, visible_only=True):
        """Map points on the table top that the camera sees (SLAM's points of a frame)."""
        a, b = self.size[0] / 2, self.size[1] / 2
        if self.round:
            r = np.sqrt(rng.uniform(0, 1, n)) * a
            t = rng.uniform(0, 2 * np.pi, n)
            xz = self.centre + np.column_stack([r * np.cos(t), r * np.sin(t)])
        else:
            xz = self.centre + np.outer(rng.uniform(-a, a, n), self.u) + np.outer(rng.uniform(-b, b, n), self.v)
        P = np.column_stack([xz[:, 0], rng.normal(0, noise, n), xz[:, 1]])
        if visible_only:
            T_CW = np.linalg.inv(T_WC)
            pc = P @ T_CW[:3, :3].T + T_CW[:3, 3]
            px = pc @ K.T
            ok = (pc[:, 2] > 0.05) & (px[:, 0] > 0) & (px[:, 0] < W * pc[:, 2]) & (px[:, 1] > 0) & \
                 (px[:, 1] < H * pc[:, 2])
            P = P[ok]
        return P


def look_at(eye, target):
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    f = target - eye
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([right, down, f])
    T[:3, 3] = eye
    return T


def seated_views(scene, n=64, back=0.45, height=0.45, sway=0.12, side=-1):
    """A user seated at the table's -v edge (side=-1), swaying, looking over the table."""
    edge = scene.centre + side * (scene.size[1] / 2 + back) * scene.v
    out = []
    for k in range(n):
        s = math.sin(2 * math.pi * k / n)
        c = math.cos(2 * math.pi * k / n)
        eye = edge + sway * s * scene.u + 0.5 * sway * c * scene.v
        target = scene.centre + 0.25 * s * scene.u - side * 0.1 * scene.v
        out.append(look_at([eye[0], height, eye[1]], [target[0], 0.0, target[1]]))
    return out




def write_tum(scene: Scene, views: list[np.ndarray], out: Path, fps: float = 30.0) -> Path:
    """The views as a TUM RGB-D folder with the table's truth in scene.json (world: y up)."""
    out = Path(out)
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    stamps = np.arange(len(views)) / fps
    rgb, depth = ["# color images"], ["# depth maps"]
    for t, T in zip(stamps, views, strict=True):
        name = f"{t:.6f}.png"
        cv2.imwrite(str(out / "rgb" / name), scene.render(T))
        d16 = np.clip(np.round(scene.depth(T) * 5000.0), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(out / "depth" / name), d16)
        rgb.append(f"{t:.6f} rgb/{name}")
        depth.append(f"{t:.6f} depth/{name}")
    (out / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (out / "depth.txt").write_text("\n".join(depth) + "\n")
    write_poses(out / "groundtruth.txt", stamps, np.asarray(views))
    write_camera_yaml(out / "camera.yaml", Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], (0.0,) * 5, W, H, fps))
    c = scene.corners()
    (out / "scene.json").write_text(json.dumps({"table": {
        "size": list(scene.size), "height": 0.0, "plane": {"normal": [0.0, 1.0, 0.0], "offset": 0.0},
        "corners": [[float(x), 0.0, float(z)] for x, z in c]}}))
    return out
