"""Metric alignment of a relative prediction to sparse metric depths (pure numpy).

MiDaS-like models predict inverse depth up to an unknown scale and shift, so per frame
we fit `1/z = s·pred + t` in disparity space to the SLAM map points the peer sent
(FACTS.md). Map points carry outliers (wrong matches, points on thin structures the
model smooths away), so the fit is RANSAC on pairs followed by Huber IRLS on the
inliers. Residuals are relative (`(s·pred + t)·z − 1`, about the relative depth error),
so one threshold serves near and far points. A metric model's output passes through
or gets a scale-only fit `z = s·pred`.

The points are in the requester's units (SLAM units, metres only once the peer is
scaled), so the plausible depth range follows the points: NEAR_FACTOR and FAR_FACTOR
times their median depth (0.01 and 100 at a median of 2 m). RANSAC scores its pair
hypotheses on at most RANSAC_POINTS evenly strided points (each hypothesis costs O(n));
the refinement uses every point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_POINTS = 6
RANSAC_POINTS = 2000
# Relative to the median point depth. Beyond far is "far": disparities below 1/far (and non-positive ones)
# map to far; nearer than near is clamped to near.
NEAR_FACTOR = 0.005
FAR_FACTOR = 50.0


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
    near: float            # the depth range used, in the points' units
    far: float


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


def depth_range(z: np.ndarray) -> tuple[float, float]:
    """(near, far) for points whose positive depths are z, in their units."""
    med = float(np.median(z)) if len(z) else 1.0
    return med * NEAR_FACTOR, med * FAR_FACTOR


def _usable(pred: np.ndarray, points_uvz) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(prediction, depth) at the points on the image with a plausible depth, and (near, far)."""
    pts = np.asarray(points_uvz, dtype=np.float64).reshape(-1, 3)
    p = sample_bilinear(pred, pts[:, 0], pts[:, 1])
    z = pts[:, 2]
    ok = np.isfinite(p) & np.isfinite(z) & (z > 0)
    near, far = depth_range(z[ok])
    keep = ok & (z > near) & (z < far)
    return p[keep], z[keep], near, far


def huber_weights(r: np.ndarray, k: float = 1.345) -> np.ndarray:
    """IRLS weights of residuals r: 1 within k robust sigmas, k·sigma/|r| beyond.

    Sigma is the MAD of at most RANSAC_POINTS evenly strided residuals: the median is the costly part.
    """
    rs = r[_strided(len(r), RANSAC_POINTS)]
    sigma = 1.4826 * float(np.median(np.abs(rs - np.median(rs)))) + 1e-12
    ar = np.abs(r)
    return np.where(ar <= k * sigma, 1.0, k * sigma / np.maximum(ar, 1e-15))


def _strided(n: int, m: int) -> np.ndarray:
    """At most m indices spread evenly over range(n), deterministic."""
    return np.arange(n) if n <= m else np.linspace(0, n - 1, m).round().astype(int)


def _weighted_line(p: np.ndarray, d: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Weighted least squares for d ≈ s·p + t (normal equations about the weighted means: well conditioned)."""
    # Plain reductions, not BLAS dot products: those wake BLAS threads that a busy machine makes slow.
    sw = float(w.sum())
    pm, dm = float((w * p).sum()) / sw, float((w * d).sum()) / sw
    wpc = w * (p - pm)
    s = float((wpc * (d - dm)).sum()) / float((wpc * (p - pm)).sum())
    return s, dm - s * pm


def fit_inverse_depth(pred: np.ndarray, points_uvz, *, threshold: float = 0.1, iterations: int = 200,
                      irls_steps: int = 10, rng: np.random.Generator | None = None) -> Alignment:
    """Fit 1/z = s·pred + t to points (u, v, z); raises AlignmentError when it cannot."""
    p, z, near, far = _usable(pred, points_uvz)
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

    sub = _strided(n, RANSAC_POINTS)
    ps, ds, zs = p[sub], d[sub], z[sub]
    # All pair hypotheses at once: the line through two points, kept when its scale is positive.
    i, j = rng.integers(0, len(sub), size=(2, iterations))
    dp = ps[i] - ps[j]
    ok = np.abs(dp) >= 1e-9 * np.maximum(1.0, np.abs(ps[i]))
    hs = (ds[i][ok] - ds[j][ok]) / dp[ok]
    ht = ds[i][ok] - hs * ps[i][ok]
    ok = hs > 0
    hs, ht = hs[ok], ht[ok]
    inl = np.zeros(n, dtype=bool)
    if len(hs):
        r = np.abs((hs[:, None] * ps + ht[:, None]) * zs - 1.0)
        # MSAC cost: inliers pay their residual, outliers the threshold; the first best wins ties.
        k = int(np.argmin(np.minimum(r, threshold).sum(axis=1)))
        inl = np.abs(rel_residual(float(hs[k]), float(ht[k]))) < threshold
    if inl.sum() < MIN_POINTS:
        raise AlignmentError(f"no scale/shift with a positive scale explains {MIN_POINTS} or more sparse points")

    s, t = _weighted_line(p[inl], d[inl], z[inl] ** 2)
    for _ in range(irls_steps):
        r = rel_residual(s, t)
        inl = np.abs(r) < threshold
        if inl.sum() < MIN_POINTS:
            break
        # Weight z² turns the disparity residual into the relative one; Huber damps the tails.
        s_new, t_new = _weighted_line(p[inl], d[inl], huber_weights(r[inl]) * z[inl] ** 2)
        converged = abs(s_new - s) <= 1e-9 * abs(s) and abs(t_new - t) <= 1e-9 * max(abs(t), 1e-9)
        s, t = s_new, t_new
        if converged:
            break
    if not s > 0:
        raise AlignmentError(f"the fitted scale {s:.3g} is not positive; the prediction does not match the points")
    r = rel_residual(s, t)
    inl = np.abs(r) < threshold
    disp_fit = s * p[inl] + t
    z_fit = 1.0 / np.maximum(disp_fit, 1.0 / far)
    return Alignment(
        scale=s, shift=t,
        residual=float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("nan"),
        median_rel_error=float(np.median(np.abs(z_fit - z[inl]) / z[inl])) if inl.any() else float("nan"),
        n_points=n, n_inliers=int(inl.sum()), space="disparity", near=near, far=far,
    )


def fit_depth_scale(pred_depth: np.ndarray, points_uvz, *, threshold: float = 0.1,
                    irls_steps: int = 10) -> Alignment:
    """Scale-only fit z = s·pred for a metric model (its metres may be off by a factor)."""
    p, z, near, far = _usable(pred_depth, points_uvz)
    keep = p > 0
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
        w = huber_weights(r[inl])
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
        near=near, far=far,
    )


def inverse_to_metric(pred: np.ndarray, alignment: Alignment) -> np.ndarray:
    """Depth 1/(s·pred + t) in the points' units; disparities below 1/far (and non-positive ones) become far."""
    disp = alignment.scale * pred.astype(np.float32) + np.float32(alignment.shift)
    depth = np.full(disp.shape, np.float32(alignment.far), dtype=np.float32)
    ok = disp > 1.0 / alignment.far
    depth[ok] = 1.0 / disp[ok]
    return np.maximum(depth, np.float32(alignment.near), out=depth)


def scale_depth(pred_depth: np.ndarray, alignment: Alignment) -> np.ndarray:
    """Exactly z = scale·pred, as the reply's `scale` with a nil `shift` says (PROTOCOL.md)."""
    return pred_depth.astype(np.float32) * np.float32(alignment.scale)
