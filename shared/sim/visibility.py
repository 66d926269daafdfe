"""How well the camera sees the marker in each frame, from ground truth alone (no rendering).

For every frame: `sqrt_area_px`, the square root of the marker's projected area inside the
image (pixels, with the camera's radial distortion); `angle_deg`, the angle between the
marker's normal and the ray from its centre to the camera (0 = seen head on); and
`in_view_fraction`, the share of the marker's area that projects inside the image and is
not hidden behind a box on the table. The marker is sampled on a GRID × GRID grid of cells,
so areas and fractions are good to about 1/GRID of the marker's extent at its border.
"""

from __future__ import annotations

import math

import numpy as np

from coplanar.shared.sim import trajectories
from coplanar.shared.sim.scene import RoomSpec, marker_geometry

GRID = 16
NEAR = 0.05
BEST_MIN_SQRT_AREA_PX = 80.0
BEST_MAX_ANGLE_DEG = 60.0
BEST_MIN_IN_VIEW = 0.95


def _camera(spec: RoomSpec) -> tuple[float, float, float, float]:
    return (spec.fx, spec.fy, (spec.width - 1) / 2.0 + spec.principal_offset[0],
            (spec.height - 1) / 2.0 + spec.principal_offset[1])


def _max_ideal_radius(spec: RoomSpec) -> float:
    """Largest normalised ideal radius the distorted image covers (its corners), so points
    beyond it are outside the view even where the distortion polynomial folds back."""
    fx, fy, cx, cy = _camera(spec)
    k1, k2 = spec.distortion
    r = 0.0
    for u, v in ((0, 0), (spec.width - 1, 0), (0, spec.height - 1), (spec.width - 1, spec.height - 1)):
        rd = math.hypot((u - cx) / fx, (v - cy) / fy)
        ri = rd
        for _ in range(100):   # r (1 + k1 r² + k2 r⁴) = rd by fixed-point iteration
            ri = rd / (1 + k1 * ri ** 2 + k2 * ri ** 4)
        r = max(r, ri)
    return r * 1.02


def _occluded(spec: RoomSpec, P: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(N, M) bool: the segment from marker point P[j] to camera centre C[i] crosses a box."""
    W, D = spec.table
    hidden = np.zeros((len(C), len(P)), bool)
    for fx, fy, bx, by, bz, yaw in spec.boxes:
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])         # world → box axes
        ctr = np.array([fx * W / 2, fy * D / 2, spec.table_height + bz / 2])
        half = np.array([bx / 2, by / 2, bz / 2])
        o = ((P - ctr) @ R.T).astype(np.float32)                             # (M, 3)
        d = ((C[:, None, :] - P[None, :, :]) @ R.T).astype(np.float32)       # (N, M, 3), t ∈ [0, 1]
        half = half.astype(np.float32)
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
        lo = np.minimum(t1, t2).max(axis=2)
        hi = np.maximum(t1, t2).min(axis=2)
        hidden |= (hi >= np.maximum(lo, 1e-6)) & (lo <= 1.0)
    return hidden


def marker_visibility(spec: RoomSpec, T_wc: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-frame arrays {sqrt_area_px, angle_deg, in_view_fraction} (N,) for the spec's
    trajectory (or the given camera-to-world poses), without rendering."""
    if T_wc is None:
        T_wc = trajectories.poses(spec)[1]
    T_wm, _, mw, mh = marker_geometry(spec)
    g = (np.arange(GRID + 1) / GRID - 0.5)
    gx, gy = np.meshgrid(g * mw, -g * mh)                                    # (G+1, G+1) corner lattice
    Pw = T_wm[:3, 3] + gx[..., None] * T_wm[:3, 0] + gy[..., None] * T_wm[:3, 1]
    corners = Pw.reshape(-1, 3)
    centres = ((Pw[:-1, :-1] + Pw[1:, 1:]) / 2).reshape(-1, 3)
    fx, fy, cx, cy = _camera(spec)
    k1, k2 = spec.distortion
    r_max = _max_ideal_radius(spec)
    R, C = T_wc[:, :3, :3], T_wc[:, :3, 3]

    def project(X: np.ndarray):
        Xc = (X[None, :, :] - C[:, None, :]) @ R                               # (N, M, 3) camera coords
        z = Xc[..., 2]
        zs = np.where(z > NEAR, z, np.nan)
        x, y = Xc[..., 0] / zs, Xc[..., 1] / zs
        r2 = x * x + y * y
        f = 1 + k1 * r2 + k2 * r2 * r2
        ok = (z > NEAR) & (r2 <= r_max ** 2)
        return fx * x * f + cx, fy * y * f + cy, ok

    u, v, ok_c = project(corners)
    n = len(T_wc)
    u = u.reshape(n, GRID + 1, GRID + 1)
    v = v.reshape(n, GRID + 1, GRID + 1)
    # Each cell's projected area (shoelace over its four corners).
    a = (u[:, :-1, :-1] * v[:, :-1, 1:] - u[:, :-1, 1:] * v[:, :-1, :-1]
         + u[:, :-1, 1:] * v[:, 1:, 1:] - u[:, 1:, 1:] * v[:, :-1, 1:]
         + u[:, 1:, 1:] * v[:, 1:, :-1] - u[:, 1:, :-1] * v[:, 1:, 1:]
         + u[:, 1:, :-1] * v[:, :-1, :-1] - u[:, :-1, :-1] * v[:, 1:, :-1])
    area = 0.5 * np.abs(a).reshape(n, -1)
    uc, vc, ok = project(centres)
    inside = ok & (uc >= -0.5) & (uc <= spec.width - 0.5) & (vc >= -0.5) & (vc <= spec.height - 0.5)
    ok_cell = ok_c.reshape(n, GRID + 1, GRID + 1)
    ok_cell = (ok_cell[:, :-1, :-1] & ok_cell[:, :-1, 1:] & ok_cell[:, 1:, :-1] & ok_cell[:, 1:, 1:]).reshape(n, -1)
    if spec.boxes:
        inside &= ~_occluded(spec, centres, C)
    area = np.where(inside & ok_cell, np.nan_to_num(area), 0.0)
    to_cam = C - T_wm[:3, 3]
    cosang = (to_cam @ T_wm[:3, 2]) / np.linalg.norm(to_cam, axis=1)
    return {"sqrt_area_px": np.sqrt(area.sum(axis=1)),
            "angle_deg": np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0))),
            "in_view_fraction": inside.mean(axis=1)}


def best_frame(vis: dict[str, np.ndarray], fps: float | None = None) -> dict | None:
    """The frame where the marker looks largest among those with sqrt_area_px ≥ 80,
    angle_deg ≤ 60 and in_view_fraction ≥ 0.95, as {frame, sqrt_area_px, angle_deg,
    in_view_fraction[, t]}; None when no frame qualifies."""
    s, a, f = vis["sqrt_area_px"], vis["angle_deg"], vis["in_view_fraction"]
    good = (s >= BEST_MIN_SQRT_AREA_PX) & (a <= BEST_MAX_ANGLE_DEG) & (f >= BEST_MIN_IN_VIEW)
    if not good.any():
        return None
    i = int(np.argmax(np.where(good, s, -1.0)))
    out = {"frame": i, "sqrt_area_px": float(s[i]), "angle_deg": float(a[i]), "in_view_fraction": float(f[i])}
    if fps:
        out["t"] = i / fps
    return out
