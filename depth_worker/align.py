"""Metric alignment of a relative prediction to sparse metric depths (numpy, OpenCV for the full map).

MiDaS-like models predict inverse depth up to an unknown scale and shift, so per frame
we fit `1/z = s·pred + t` in disparity space to the SLAM map points the peer sent
(FACTS.md). Map points carry outliers (wrong matches, points on thin structures the
model smooths away), so the fit is RANSAC on pairs followed by Huber IRLS on the
inliers. Residuals are relative (`(s·pred + t)·z − 1`, about the relative depth error),
so one threshold serves near and far points. A metric model's output passes through
or gets a scale-only fit `z = s·pred`.

The points are in the requester's units (SLAM units, metres only once the peer is
scaled), so the plausible depth range follows the points: NEAR_FACTOR and FAR_FACTOR
times their median depth (0.01 and 100 at a median of 2 m). RANSAC draws and scores its
pair hypotheses on at most SCORE_POINTS evenly strided points (each hypothesis costs
O(n)); medians that only place things (the depth range, the moments' centres, the Huber
scale) are taken over at most RANSAC_POINTS strided points; the refinement uses every point.

Cost: the fit reads the prediction at the points only, at the model's own resolution:
`sample_resized` evaluates the bicubic interpolant that resizing the prediction to the
request's size samples (cv2.remap, 16 pixels a point), so no full-size map is needed to fit, and the
scoring matrix of the hypotheses is float32 (its residuals are only compared with a
threshold of 0.1 and summed). A fitted disparity `s·pred + t` is affine, so it is taken at
the model's resolution too (`disparity`) and resized afterwards (resizing is linear); only
the clamp and the reciprocal run at the request's size (`clamp_disparity`, then
`inverse_to_metric` or the worker's f16 conversion).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

MIN_POINTS = 6
RANSAC_POINTS = 2000
# Pair hypotheses are drawn from and scored on at most this many strided points (a quarter of the scoring
# matrix of 2000): the pair only seeds the inliers, and the IRLS on every point refines it to the same fit.
SCORE_POINTS = 500
# Relative to the median point depth. Beyond far is "far": disparities below 1/far (and non-positive ones)
# map to far; nearer than near is clamped to near.
NEAR_FACTOR = 0.005
FAR_FACTOR = 50.0
# IRLS stops when scale and shift change by less than this, relatively: the depth then moves by at most
# 3e-6 of itself (against running on to 1e-9), 80 times below a half-float step (2.4e-4 of the value).
IRLS_TOLERANCE = 1e-5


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


_REMAP_WIDTH = 4096  # cv2.remap's maps are at most 32767 a side: long point lists go in rows of this many


def sample_resized(pred: np.ndarray, size: tuple[int, int], u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """pred resized to `size` (h, w) by cv2.resize's bicubic, at sub-pixel (u, v) of that size; float64.

    The resized map holds samples, at the pixel centres (integers), of one bicubic interpolant
    of pred (OpenCV's kernel, borders replicated); this evaluates that interpolant at the
    points with cv2.remap, reading 16 pixels of pred a point and resizing nothing. At a pixel
    it is the resized map's value (OpenCV 5: to float32 rounding; OpenCV 4 places remap's
    positions to 1/32 of a pred pixel). NaN outside [0, w-1] x [0, h-1].
    """
    uv = np.empty((len(u), 2))
    uv[:, 0] = u
    uv[:, 1] = v
    return _sample_resized(pred, size, uv)


def _sample_resized(pred: np.ndarray, size: tuple[int, int], uv: np.ndarray) -> np.ndarray:
    """sample_resized at the (n, 2) points uv (any layout)."""
    hl, wl = pred.shape
    h, w = size
    n = len(uv)
    if not n:
        return np.empty(0)
    # cv2.resize's source coordinates of destination pixels (in float64, then to float32), as one 2-channel map
    # of rows of _REMAP_WIDTH (a single column would cost OpenCV a row loop a point). Column by column: numpy
    # broadcasts over the (n, 2) layout at a pair per inner loop, ten times slower at 20000 points.
    rows = 1 if n <= _REMAP_WIDTH else -(-n // _REMAP_WIDTH)
    width = n if rows == 1 else _REMAP_WIDTH
    xy = np.empty((rows * width, 2), np.float32)
    xy[n:] = 0.0
    u, v = uv[:, 0], uv[:, 1]
    for col, c, scale in ((0, u, wl / w), (1, v, hl / h)):
        src = c * scale
        src += 0.5 * scale - 0.5
        xy[:n, col] = src
    got = cv2.remap(np.asarray(pred, dtype=np.float32), xy.reshape(rows, width, 2), None, cv2.INTER_CUBIC,
                    borderMode=cv2.BORDER_REPLICATE)
    out = got.reshape(-1)[:n].astype(np.float64)
    # On the image: u in [0, w-1] and v in [0, h-1] (NaN is in no range).
    on = (u >= 0.0) & (u <= w - 1.0) & (v >= 0.0) & (v <= h - 1.0)
    if not on.all():
        out[~on] = np.nan
    return out


def depth_range(z: np.ndarray) -> tuple[float, float]:
    """(near, far) for points whose positive depths are z, in their units: about their median (of at most
    RANSAC_POINTS strided ones; the range spans a factor 10⁴ around it)."""
    med = _median(z[_strided(len(z), RANSAC_POINTS)], scratch=True) if len(z) else 1.0
    return med * NEAR_FACTOR, med * FAR_FACTOR


def points_array(points_uvz) -> np.ndarray:
    """Points as an (n, 3) float64 array (no copy when they already are one)."""
    return np.asarray(points_uvz, dtype=np.float64).reshape(-1, 3)


def _usable(pred: np.ndarray, points_uvz, size: tuple[int, int] | None) -> tuple[np.ndarray, np.ndarray, float,
                                                                                 float]:
    """(prediction, depth) at the points on the image with a plausible depth, and (near, far)."""
    pts = points_array(points_uvz)
    p = _sample_resized(pred, pred.shape if size is None else size, pts[:, :2])
    z = pts[:, 2]
    ok = np.isfinite(p * z) & (z > 0)  # p is NaN off the image
    near, far = depth_range(z[ok])
    keep = ok & (z > near) & (z < far)
    return p[keep], z[keep], near, far


def _median(x: np.ndarray, scratch: bool = False) -> float:
    """np.median of a finite 1-D array, without its overhead (a quarter of the IRLS step on few points).

    scratch: x is a temporary the caller drops, partitioned in place instead of copied.
    """
    n = len(x)
    k = n // 2
    part = x if scratch else x.copy()
    part.partition(k)
    if n % 2:
        return float(part[k])
    # The lower middle is the largest below k: one pass over half, where a second kth costs a partition.
    return 0.5 * (float(part[:k].max()) + float(part[k]))


def _quantiles(x: np.ndarray, *qs: float) -> list[float]:
    """np.percentile's default (linear) quantiles of a finite 1-D array, by one partition."""
    pos = [q * (len(x) - 1) for q in qs]
    lo = [int(np.floor(p)) for p in pos]
    part = np.partition(x, sorted({i for k in lo for i in (k, min(k + 1, len(x) - 1))}))
    return [float(part[k]) + (p - k) * (float(part[min(k + 1, len(x) - 1)]) - float(part[k]))
            for p, k in zip(pos, lo, strict=True)]


def huber_weights(r: np.ndarray, k: float = 1.345) -> np.ndarray:
    """IRLS weights of residuals r: 1 within k robust sigmas, k·sigma/|r| beyond.

    Sigma is the MAD of at most RANSAC_POINTS evenly strided residuals: the median is the costly part.
    """
    return _huber(np.abs(r), _huber_scale(r, k))


def _huber_scale(r: np.ndarray, k: float, scratch: bool = False) -> float:
    """k robust sigmas of residuals r (their MAD, over at most RANSAC_POINTS strided ones); scratch as for
    _median (the order of r may change)."""
    if len(r) > RANSAC_POINTS:
        r, scratch = r[_strided(len(r), RANSAC_POINTS)], True
    dev = r - _median(r, scratch)
    return k * (1.4826 * _median(np.abs(dev, out=dev), scratch=True) + 1e-12)


def _huber(abs_r: np.ndarray, ks: float) -> np.ndarray:
    """min(1, ks/|r|): 1 within ks, ks/|r| beyond."""
    return ks / np.maximum(abs_r, ks)


@functools.lru_cache(maxsize=64)
def _strided(n: int, m: int) -> np.ndarray:
    """At most m indices spread evenly over range(n), deterministic (read-only: drawn once per n and m)."""
    idx = np.arange(n) if n <= m else np.linspace(0, n - 1, m).round().astype(np.intp)
    idx.flags.writeable = False
    return idx


@functools.lru_cache(maxsize=64)
def _pairs(m: int, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """The RANSAC pairs default_rng(0) draws for m points: the same every time, so drawn once per m."""
    i, j = np.random.default_rng(0).integers(0, m, size=(2, iterations))
    i.flags.writeable = j.flags.writeable = False
    return i, j


class _Lines:
    """Weighted least squares for d ≈ s·p + t with any weights over fixed points, from five moments.

    The moments are taken about the points' medians, so that they stay well conditioned (the
    weighted means are near the centres); one product per fit (OpenCV's gemm: no BLAS threads),
    zero weights leaving a point out.
    """

    def __init__(self, p: np.ndarray, d: np.ndarray) -> None:
        sub = _strided(len(p), RANSAC_POINTS)  # centres need only be near the data: medians of a sample
        self.pc, self.dc = _median(p[sub], scratch=True), _median(d[sub], scratch=True)
        m = np.empty((5, len(p)))
        m[0] = 1.0
        np.subtract(p, self.pc, out=m[1])
        np.subtract(d, self.dc, out=m[2])
        np.multiply(m[1], m[1], out=m[3])
        np.multiply(m[1], m[2], out=m[4])
        self.m = m

    def fit(self, w: np.ndarray) -> tuple[float, float]:
        sw, sp, sd, spp, spd = cv2.gemm(self.m, w.reshape(-1, 1), 1.0, None, 0.0).reshape(-1).tolist()
        sp, sd, spp, spd = sp / sw, sd / sw, spp / sw, spd / sw
        s = (spd - sp * sd) / (spp - sp * sp)
        return s, self.dc + sd - s * (self.pc + sp)


def _best_pair_hypothesis(p: np.ndarray, d: np.ndarray, z: np.ndarray, pz: np.ndarray, threshold: float,
                          iterations: int, rng: np.random.Generator | None) -> tuple[float, float] | None:
    """RANSAC on pairs, all hypotheses at once, scored (MSAC) on at most SCORE_POINTS strided points."""
    if len(p) > SCORE_POINTS:
        sub = _strided(len(p), SCORE_POINTS)
        p, d, z, pz = p[sub], d[sub], z[sub], pz[sub]
    i, j = _pairs(len(p), iterations) if rng is None else rng.integers(0, len(p), size=(2, iterations))
    pi, di = p[i], d[i]
    dp = pi - p[j]
    ok = np.abs(dp) >= 1e-9 * np.maximum(1.0, np.abs(pi))
    hs = (di - d[j])[ok] / dp[ok]
    ht = di[ok] - hs * pi[ok]
    ok = hs > 0
    k = int(np.count_nonzero(ok))
    if not k:
        return None
    hs, ht = hs[ok], ht[ok]
    # Relative residuals (s·p + t)·z − 1 = [s, t, −1]·[p·z, z, 1] of every hypothesis at every point: one
    # float32 product (OpenCV's own gemm, no BLAS threads), then |·|, the MSAC cap and the row sums in place.
    hyp = np.empty((k, 3), np.float32)
    hyp[:, 0], hyp[:, 1], hyp[:, 2] = hs, ht, -1.0
    at = np.empty((3, len(p)), np.float32)
    at[0], at[1], at[2] = pz, z, 1.0
    r = cv2.gemm(hyp, at, 1.0, None, 0.0)
    np.abs(r, out=r)
    cv2.threshold(r, threshold, 0.0, cv2.THRESH_TRUNC, dst=r)
    # MSAC cost: inliers pay their residual, outliers the threshold; the first best wins ties.
    best = int(np.argmin(cv2.reduce(r, 1, cv2.REDUCE_SUM, dtype=cv2.CV_64F)))
    return float(hs[best]), float(ht[best])


def fit_inverse_depth(pred: np.ndarray, points_uvz, *, size: tuple[int, int] | None = None, threshold: float = 0.1,
                      iterations: int = 200, irls_steps: int = 10, rng: np.random.Generator | None = None) -> Alignment:
    """Fit 1/z = s·pred + t to points (u, v, z); raises AlignmentError when it cannot.

    `size`: the (h, w) of the image the points' pixels are in, when pred is at another
    resolution (the model's): pred is read as resized to it (`sample_resized`). Default: pred's.
    `rng` draws the RANSAC pairs (default: the same pairs every call, as default_rng(0) draws them).
    """
    p, z, near, far = _usable(pred, points_uvz, size)
    n = len(p)
    if n < MIN_POINTS:
        raise AlignmentError(f"only {n} sparse points fall on the image with a valid depth (need {MIN_POINTS})")
    p10, p90 = _quantiles(p[_strided(n, RANSAC_POINTS)], 0.1, 0.9)
    if not p90 - p10 > 1e-6 * max(1.0, float(np.abs(p).max())):
        raise AlignmentError("the prediction is flat at the sparse points; scale cannot be fitted")
    d = 1.0 / z
    z2 = z * z
    # Relative residuals (s·p + t)·z − 1 as one product [s, t, −1]·[p·z, z, 1] (OpenCV's gemm).
    at = np.empty((3, n))
    np.multiply(p, z, out=at[0])
    at[1], at[2] = z, 1.0
    coef = np.array([[0.0, 0.0, -1.0]])

    def rel_residual(s: float, t: float) -> np.ndarray:
        coef[0, 0], coef[0, 1] = s, t
        return cv2.gemm(coef, at, 1.0, None, 0.0).reshape(-1)

    best = _best_pair_hypothesis(p, d, z, at[0], threshold, iterations, rng)
    inl = np.zeros(n, dtype=bool) if best is None else np.abs(rel_residual(*best)) < threshold
    if np.count_nonzero(inl) < MIN_POINTS:
        raise AlignmentError(f"no scale/shift with a positive scale explains {MIN_POINTS} or more sparse points")

    lines = _Lines(p, d)
    # Weight z² turns the disparity residual into the relative one; outliers weigh nothing.
    s, t = lines.fit(z2 * inl)
    for _ in range(irls_steps):
        r = rel_residual(s, t)
        abs_r = np.abs(r)
        inl = abs_r < threshold
        if np.count_nonzero(inl) < MIN_POINTS:
            break
        # Huber damps the tails; its scale is the inliers' MAD.
        w = _huber(abs_r, _huber_scale(r[inl], 1.345, scratch=True))
        w *= inl
        w *= z2
        s_new, t_new = lines.fit(w)
        converged = (abs(s_new - s) <= IRLS_TOLERANCE * abs(s)
                     and abs(t_new - t) <= IRLS_TOLERANCE * max(abs(t), 1e-9))
        s, t = s_new, t_new
        if converged:
            break
    if not s > 0:
        raise AlignmentError(f"the fitted scale {s:.3g} is not positive; the prediction does not match the points")
    r = rel_residual(s, t)
    inl = np.abs(r) < threshold
    k = int(np.count_nonzero(inl))
    if not k:
        return Alignment(scale=s, shift=t, residual=float("nan"), median_rel_error=float("nan"), n_points=n,
                         n_inliers=0, space="disparity", near=near, far=far)
    r_in, z_in = r[inl], z[inl]
    z_fit = 1.0 / np.maximum(s * p[inl] + t, 1.0 / far)
    z_fit -= z_in
    np.abs(z_fit, out=z_fit)
    z_fit /= z_in
    return Alignment(
        scale=s, shift=t, residual=float(np.sqrt((r_in * r_in).sum() / k)), median_rel_error=_median(z_fit, True),
        n_points=n, n_inliers=k, space="disparity", near=near, far=far,
    )


def fit_depth_scale(pred_depth: np.ndarray, points_uvz, *, size: tuple[int, int] | None = None,
                    threshold: float = 0.1, irls_steps: int = 10) -> Alignment:
    """Scale-only fit z = s·pred for a metric model (its metres may be off by a factor); `size` as for
    fit_inverse_depth."""
    p, z, near, far = _usable(pred_depth, points_uvz, size)
    keep = p > 0
    p, z = p[keep], z[keep]
    n = len(p)
    if n < MIN_POINTS:
        raise AlignmentError(f"only {n} sparse points fall on the image with a valid depth (need {MIN_POINTS})")
    q_all = p / z
    s = _median(z / p, scratch=True)
    for _ in range(irls_steps):
        r = s * q_all - 1.0
        inl = np.abs(r) < threshold
        if inl.sum() < MIN_POINTS:
            break
        w = huber_weights(r[inl])
        # Minimise sum w (s·p/z − 1)²: closed form.
        q = q_all[inl]
        s = float(np.sum(w * q) / np.sum(w * q * q))
    r = s * q_all - 1.0
    inl = np.abs(r) < threshold
    if not s > 0 or inl.sum() < MIN_POINTS:
        raise AlignmentError("no positive scale explains the sparse points")
    return Alignment(
        scale=s, shift=0.0, residual=float(np.sqrt(np.mean(r[inl] ** 2))),
        median_rel_error=_median(np.abs(r[inl]), scratch=True), n_points=n, n_inliers=int(inl.sum()), space="depth",
        near=near, far=far,
    )


def _float32(pred: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """The buffer to work in: `out` (pred itself may be it), else a float32 copy of pred."""
    if out is None:
        return np.array(pred, dtype=np.float32)
    if out is not pred:
        np.copyto(out, pred, casting="same_kind")
    return out


def disparity(pred: np.ndarray, alignment: Alignment, out: np.ndarray | None = None) -> np.ndarray:
    """s·pred + t, float32; a non-finite result becomes 0 (no disparity: far). `out` as for inverse_to_metric.

    Affine, so resizing commutes with it: the worker takes it at the model's resolution.
    """
    disp = _float32(pred, out)
    disp *= np.float32(alignment.scale)
    disp += np.float32(alignment.shift)
    if not np.isfinite(disp).all():
        disp[~np.isfinite(disp)] = 0.0
    return disp


def _floor_for(far: float) -> np.float32:
    """The largest float32 disparity whose float32 reciprocal is at least far."""
    lo = np.float32(1.0 / far)
    while np.float32(1.0) / lo < np.float32(far):
        lo = np.nextafter(lo, np.float32(0.0))
    return lo


def _ceiling_for(near: float) -> np.float32:
    """The smallest float32 disparity whose float32 reciprocal is at most near."""
    hi = np.float32(1.0 / near)
    while np.float32(1.0) / hi > np.float32(near):
        hi = np.nextafter(hi, np.float32(np.inf))
    return hi


def clamp_disparity(disp: np.ndarray, alignment: Alignment) -> np.ndarray:
    """In place: disparities up to 1/far (zero and negative ones too) to 1/far, beyond 1/near to 1/near.

    Their reciprocal is then depth within [near, far] (to one float32 rounding), far for no disparity.
    """
    cv2.max(disp, float(_floor_for(alignment.far)), dst=disp)
    return cv2.min(disp, float(_ceiling_for(alignment.near)), dst=disp)


def inverse_to_metric(pred: np.ndarray, alignment: Alignment, out: np.ndarray | None = None) -> np.ndarray:
    """Depth 1/(s·pred + t) in the points' units; disparities below 1/far (and non-positive ones) become far.

    float32, within [near, far]. `out` (float32, pred's shape, may be pred itself): written in
    place and returned, no allocation; else a new array.
    """
    depth = clamp_disparity(disparity(pred, alignment, out), alignment)
    np.reciprocal(depth, out=depth)
    return np.clip(depth, np.float32(alignment.near), np.float32(alignment.far), out=depth)


def scale_depth(pred_depth: np.ndarray, alignment: Alignment, out: np.ndarray | None = None) -> np.ndarray:
    """Exactly z = scale·pred, as the reply's `scale` with a nil `shift` says (PROTOCOL.md); float32, `out` as
    for inverse_to_metric."""
    depth = _float32(pred_depth, out)
    depth *= np.float32(alignment.scale)
    return depth
