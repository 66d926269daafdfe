"""A flat printed target (a calibration board, a marker sheet) seen through a known camera.

The target is a texture on the plane z = 0 of its own frame B (x along the texture's width, y
down its height, metres); a view is a pose T_CB (B → camera). The ideal pinhole image is one
homography warp of the texture, from the pyramid level whose texels are about a screen pixel
(what a camera pixel integrates); radial distortion is then applied by the sim's own remap
(`distortion_maps`, the same the rooms use), and optics blur and sensor noise last. So a
calibration that is right must find the camera this renders with.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from coplanar.shared.geometry import inv_se3, se3
from coplanar.shared.sim.renderer import Camera, distortion_maps


@dataclasses.dataclass(frozen=True)
class PlanarTarget:
    """A texture lying on z = 0 of frame B: texel (u, v) (OpenCV convention, integers at texel
    centres) is the point ((u + 0.5) · m_per_texel + x0, (v + 0.5) · m_per_texel + y0, 0)."""

    texture: np.ndarray  # (H, W) or (H, W, 3) uint8
    m_per_texel: float
    x0: float = 0.0  # B coordinates of the texture's top-left edge
    y0: float = 0.0

    def texel_to_plane(self, level: int = 0) -> np.ndarray:
        """(3, 3) homogeneous map from texel coordinates at pyramid `level` to (x, y, 1) on the plane."""
        m = self.m_per_texel * 2 ** level
        return np.array([[m, 0.0, self.x0 + m / 2], [0.0, m, self.y0 + m / 2], [0.0, 0.0, 1.0]])


def look_at_target(centre_B: np.ndarray, eye_B: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """T_CB for a camera at `eye_B` (in B) looking at `centre_B`, rolled by `roll` radians about its axis.

    The camera's y points along B's +y projected on the image (a target held upright), then rolled."""
    z = np.asarray(centre_B, float) - np.asarray(eye_B, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return inv_se3(se3(np.stack([x, y, z], axis=1), eye_B))


class PlanarRenderer:
    """Renders one target through one camera (pinhole + k1, k2 radial distortion)."""

    def __init__(self, target: PlanarTarget, camera: Camera, k1: float = 0.0, k2: float = 0.0,
                 background: int = 110) -> None:
        self.target = target
        self.camera = camera
        self.background = background
        self.maps = None
        self.ideal = camera
        if k1 or k2:
            self.ideal, mx, my = distortion_maps(camera, k1, k2)
            self.maps = (mx, my)
        self.levels = [target.texture]
        while min(self.levels[-1].shape[:2]) >= 64 and all(n % 2 == 0 for n in self.levels[-1].shape[:2]):
            h, w = self.levels[-1].shape[:2]
            # INTER_AREA at exactly half averages 2x2 blocks, so texel centres stay where
            # texel_to_plane puts them (pyrDown's filter is centred half a texel off).
            self.levels.append(cv2.resize(self.levels[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA))

    def render(self, T_CB: np.ndarray, *, blur_sigma: float = 0.0, noise_sigma: float = 0.0,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """The view from T_CB: uint8, as many channels as the texture."""
        ideal = self.ideal
        H_BI = ideal.K @ np.asarray(T_CB, float)[:3, [0, 1, 3]]  # plane (x, y, 1) → ideal pixels
        level = self._level(H_BI)
        H = H_BI @ self.target.texel_to_plane(level)
        tex = self.levels[level]
        bg = (self.background,) * (1 if tex.ndim == 2 else tex.shape[2])
        image = cv2.warpPerspective(tex, H, (ideal.width, ideal.height), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=bg)
        if self.maps is not None:
            image = cv2.remap(image, *self.maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=bg)
        out = image.astype(np.float32)
        if blur_sigma > 0:
            out = cv2.GaussianBlur(out, (0, 0), blur_sigma)
        if noise_sigma > 0:
            rng = rng if rng is not None else np.random.default_rng(0)
            out += rng.normal(0.0, noise_sigma, out.shape).astype(np.float32)
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)

    def _level(self, H_BI: np.ndarray) -> int:
        """The pyramid level whose texels are at least about a pixel on screen, at the target's centre."""
        t = self.target
        h, w = t.texture.shape[:2]
        c = np.array([t.x0 + w * t.m_per_texel / 2, t.y0 + h * t.m_per_texel / 2, 1.0])
        p = H_BI @ c
        J = (H_BI[:2, :2] * p[2] - np.outer(p[:2], H_BI[2, :2])) / p[2] ** 2  # d pixel / d plane metres
        px_per_texel = math.sqrt(abs(np.linalg.det(J))) * t.m_per_texel
        level = int(math.floor(math.log2(1.0 / px_per_texel))) if px_per_texel < 1.0 else 0
        return min(max(level, 0), len(self.levels) - 1)
