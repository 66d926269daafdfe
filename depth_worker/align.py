"""Metric alignment of a relative prediction to sparse metric depths (pure numpy).

MiDaS-like models predict inverse depth up to an unknown scale and shift, so per frame
we fit `1/z = s·pred + t` in disparity space to the SLAM map points the peer sent
(FACTS.md). Map points carry outliers (wrong matches, points on thin structures the
model smooths away), so the fit is RANSAC on pairs followed by Huber IRLS on the
inliers. Residuals are relative (`(s·pred + t)·z − 1`, about the relative depth error),
so one threshold serves near and far points. A metric model's output passes through
or gets a scale-only fit `z = s·pred`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_POINTS = 6
# Depths beyond this are "far": disparities below 1/MAX_DEPTH_M (and non-positive ones) map here.
MAX_DEPTH_M = 100.0
MIN_DEPTH_M = 0.01


class AlignmentError(ValueError):
    """The sparse points cannot determine a usable scale and shift for this frame."""


@dataclass(frozen=True)
class Alignment:
    scale: float
    shift: float
    residual: float        # RMS relative residual over inliers (≈ relative depth error)
    median_rel_error: float  # median |z_fit − z| / z over inliers
    n_points: int          # usable points offered
    n_inliers: int
    space: str             # "disparity" (1/z = s·pred + t) or "depth" (z = s·pred)


def sample_bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """image at sub-pixel (u, v) (pixel centres at integers); NaN outside the image."""
    h, w = image.shape
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    out = np.full(u.shape, np.nan)
    ok = (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1) & np.isfinite(u) & np.isfinite(v)
    if not ok.any():
        return out
    uu, vv = u[ok], v[ok]
    u0 = np.minimum(np.floor(uu).astype(int), w - 2) if w > 1 else np.zeros(uu.shape, int)
    v0 = np.minimum(np.floor(vv).astype(int), h - 2) if h > 1 else np.zeros(vv.shape, int)
    du = uu - u0
    dv = vv - v0
    u1 = np.minimum(u0 + 1, w - 1)
    v1 = np.minimum(v0 + 1, h - 1)
    img = image.astype(np.float64)
    out[ok] = ((1 - du) * (1 - dv) * img[v0, u0] + du * (1 - dv) * img[v0, u1]
               + (1 - du) * dv * img[v1, u0] + du * dv * img[v1, u1])
    return out


def _usable(pred: np.ndarray, points_uvz) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points_uvz, dtype=np.float64).reshape(-1, 3)
    p = sample_bilinear(pred, pts[:, 0], pts[:, 1])
    z = pts[:, 2]
    keep = np.isfinite(p) & np.isfinite(z) & (z > MIN_DEPTH_M) & (z < MAX_DEPTH_M)
    return p[keep], z[keep]


def _weighted_line(p: np.ndarray, d: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Weighted least squares for d ≈ s·p + t."""
    a = np.stack([p, np.ones_like(p)], axis=1) * np.sqrt(w)[:, None]
    b = d * np.sqrt(w)
    (s, t), *_ = np.linalg.lstsq(a, b, rcond=None)
    return float(s), float(t)


def fit_inverse_depth(pred: np.ndarray, points_uvz, *, threshold: float = 0.1, iterations: int = 200,
                      irls_steps: int = 10, rng: np.random.Generator | None = None) -> Alignment:
    """Fit 1/z = s·pred + t to points (u, v, z); raises AlignmentError when it cannot."""
    p, z = _usable(pred, points_uvz)
    n = len(p)
    if n < MIN_POINTS:
        raise AlignmentError(f"only {n} sparse points fall on the image with a valid depth (need {MIN_POINTS})")
    spread = np.percentile(p, 90) - np.percentile(p, 10)
    if not spread > 1e-6 * max(1.0, float(np.abs(p).max())):
        raise AlignmentError("the prediction is flat at the sparse points; scale cannot be fitted")
    d = 1.0 / z
    rng = rng if rng is not None else np.random.default_rng(0)

    def rel_residual(s: float, t: float) -> np.ndarray:
        return (s * p + t) * z - 1.0

    best_inliers = np.zeros(n, dtype=bool)
    best_cost = np.inf
    pairs = rng.integers(0, n, size=(iterations, 2))
    for i, j in pairs:
        dp = p[i] - p[j]
        if abs(dp) < 1e-9 * max(1.0, abs(p[i])):
            continue
        s = (d[i] - d[j]) / dp
        if s <= 0:
            continue
        t = d[i] - s * p[i]
        r = np.abs(rel_residual(s, t))
        inl = r < threshold
        # MSAC cost: inliers pay their residual, outliers the threshold.
        cost = float(np.minimum(r, threshold).sum())
        if cost < best_cost:
            best_cost, best_inliers = cost, inl
    if best_inliers.sum() < MIN_POINTS:
        raise AlignmentError(f"no scale/shift with a positive scale explains {MIN_POINTS} or more sparse points")

    inl = best_inliers
    s, t = _weighted_line(p[inl], d[inl], z[inl] ** 2)
    for _ in range(irls_steps):
        r = rel_residual(s, t)
        inl = np.abs(r) < threshold
        if inl.sum() < MIN_POINTS:
            break
        sigma = 1.4826 * float(np.median(np.abs(r[inl] - np.median(r[inl])))) + 1e-12
        delta = 1.345 * sigma
        ar = np.abs(r[inl])
        huber = np.where(ar <= delta, 1.0, delta / np.maximum(ar, 1e-15))
        # Weight z² turns the disparity residual into the relative one; Huber damps the tails.
        s_new, t_new = _weighted_line(p[inl], d[inl], huber * z[inl] ** 2)
        converged = abs(s_new - s) <= 1e-9 * abs(s) and abs(t_new - t) <= 1e-9 * max(abs(t), 1e-9)
        s, t = s_new, t_new
        if converged:
            break
    if not s > 0:
        raise AlignmentError(f"the fitted scale {s:.3g} is not positive; the prediction does not match the points")
    r = rel_residual(s, t)
    inl = np.abs(r) < threshold
    disp_fit = s * p[inl] + t
    z_fit = 1.0 / np.maximum(disp_fit, 1.0 / MAX_DEPTH_M)
    return Alignment(
        scale=s, shift=t,
        residual=float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("nan"),
        median_rel_error=float(np.median(np.abs(z_fit - z[inl]) / z[inl])) if inl.any() else float("nan"),
        n_points=n, n_inliers=int(inl.sum()), space="disparity",
    )


def fit_depth_scale(pred_depth: np.ndarray, points_uvz, *, threshold: float = 0.1,
                    irls_steps: int = 10) -> Alignment:
    """Scale-only fit z = s·pred for a metric model (its metres may be off by a factor)."""
    p, z = _usable(pred_depth, points_uvz)
    keep = p > MIN_DEPTH_M
    p, z = p[keep], z[keep]
    n = len(p)
    if n < MIN_POINTS:
        raise AlignmentError(f"only {n} sparse points fall on the image with a valid depth (need {MIN_POINTS})")
    s = float(np.median(z / p))
    for _ in range(irls_steps):
        r = s * p / z - 1.0
        inl = np.abs(r) < threshold
        if inl.sum() < MIN_POINTS:
            break
        sigma = 1.4826 * float(np.median(np.abs(r[inl] - np.median(r[inl])))) + 1e-12
        ar = np.abs(r[inl])
        w = np.where(ar <= 1.345 * sigma, 1.0, 1.345 * sigma / np.maximum(ar, 1e-15))
        # Minimise sum w (s·p/z − 1)²: closed form.
        q = p[inl] / z[inl]
        s = float(np.sum(w * q) / np.sum(w * q * q))
    r = s * p / z - 1.0
    inl = np.abs(r) < threshold
    if not s > 0 or inl.sum() < MIN_POINTS:
        raise AlignmentError("no positive scale explains the sparse points")
    return Alignment(
        scale=s, shift=0.0, residual=float(np.sqrt(np.mean(r[inl] ** 2))),
        median_rel_error=float(np.median(np.abs(r[inl]))), n_points=n, n_inliers=int(inl.sum()), space="depth",
    )


def inverse_to_metric(pred: np.ndarray, alignment: Alignment, max_depth: float = MAX_DEPTH_M) -> np.ndarray:
    """Metric depth from a relative inverse-depth map; near-zero and negative disparities become max_depth."""
    disp = alignment.scale * pred.astype(np.float32) + np.float32(alignment.shift)
    depth = np.full(disp.shape, np.float32(max_depth), dtype=np.float32)
    ok = disp > 1.0 / max_depth
    depth[ok] = 1.0 / disp[ok]
    return np.maximum(depth, np.float32(MIN_DEPTH_M), out=depth)


def scale_depth(pred_depth: np.ndarray, alignment: Alignment, max_depth: float = MAX_DEPTH_M) -> np.ndarray:
    depth = pred_depth.astype(np.float32) * np.float32(alignment.scale)
    return np.clip(depth, MIN_DEPTH_M, max_depth)
