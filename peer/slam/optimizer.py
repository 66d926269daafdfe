"""Pose-only optimisation (Gauss–Newton, Huber) and bundle adjustment (sparse least squares).

Poses are T_CW (world to camera); errors are pixels weighted by the keypoint's pyramid
level (σ² = scale_factor^(2·octave)), with ORB-SLAM2's χ² thresholds for 2-dof errors.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.linalg.lapack import dgesv

from .matcher import first_of_runs

CHI2_MONO = 5.991
HUBER_DELTA = float(np.sqrt(CHI2_MONO))


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def rodrigues(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (N,3,3) from rotation vectors (N,3)."""
    r = np.atleast_2d(r)
    theta = np.linalg.norm(r, axis=1)
    small = theta < 1e-12
    k = r / np.where(small, 1.0, theta)[:, None]
    Kx = np.zeros((len(r), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2] = -k[:, 2], k[:, 1]
    Kx[:, 1, 0], Kx[:, 1, 2] = k[:, 2], -k[:, 0]
    Kx[:, 2, 0], Kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s = np.sin(theta)[:, None, None]
    c = (1 - np.cos(theta))[:, None, None]
    return np.eye(3)[None] + s * Kx + c * (Kx @ Kx)


def rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (N,3) from rotation matrices (N,3,3)."""
    R = np.asarray(R).reshape(-1, 3, 3)
    tr = np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(tr)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.sin(theta)
    out = np.zeros((len(R), 3))
    regular = s > 1e-6
    out[regular] = w[regular] * (theta[regular] / (2 * s[regular]))[:, None]
    near_pi = (~regular) & (theta > 1.0)
    for i in np.flatnonzero(near_pi):
        # θ ≈ π: the axis is the column of R + I with the largest norm.
        M = R[i] + np.eye(3)
        j = int(np.argmax(np.linalg.norm(M, axis=0)))
        axis = M[:, j] / np.linalg.norm(M[:, j])
        out[i] = axis * theta[i]
    return out


def project(K: np.ndarray, Xc: np.ndarray) -> np.ndarray:
    z = Xc[:, 2]
    z = np.where(np.abs(z) < 1e-9, 1e-9, z)
    return np.stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]], axis=1)


def optimize_pose(
    T_CW: np.ndarray,
    X: np.ndarray,
    uv: np.ndarray,
    inv_sigma2: np.ndarray,
    K: np.ndarray,
    rounds: int = 4,
    iterations: int = 10,
) -> tuple[np.ndarray, np.ndarray]:
    """Motion-only BA: returns (T_CW, inlier mask). Outliers are re-classified every round."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R, t = T_CW[:3, :3].copy(), T_CW[:3, 3].copy()
    inlier = np.ones(len(X), bool)
    if len(X) < 3:
        return T_CW.copy(), np.zeros(len(X), bool)
    X = np.asarray(X, np.float64)
    uv = np.asarray(uv, np.float64)
    for rnd in range(rounds):
        robust = rnd < rounds - 2
        # This round's inliers, gathered once rather than masked in every iteration.
        Xi, ui, vi, si = X[inlier], uv[inlier, 0], uv[inlier, 1], inv_sigma2[inlier]
        for _ in range(iterations):
            Xc = Xi @ R.T + t
            z = Xc[:, 2]
            ok = z > 1e-6
            if not ok.all():
                Xc, z = Xc[ok], z[ok]
                u, v, s = ui[ok], vi[ok], si[ok]
            else:
                u, v, s = ui, vi, si
            if len(z) < 3:
                break
            iz = 1.0 / z
            xn, yn = Xc[:, 0] * iz, Xc[:, 1] * iz
            eu = u - (fx * xn + cx)
            ev = v - (fy * yn + cy)
            w = s
            if robust:
                r = np.sqrt(s * (eu * eu + ev * ev))
                w = s * np.minimum(1.0, HUBER_DELTA / np.maximum(r, 1e-12))
            # de/dξ for the left increment (ω, v): e = uv − π(exp(ξ)·X_c); rows u then v.
            n = len(z)
            J = np.empty((2 * n, 6))
            Ju, Jv = J[:n], J[n:]
            xy = xn * yn
            Ju[:, 0] = fx * xy
            Ju[:, 1] = -fx * (1 + xn * xn)
            Ju[:, 2] = fx * yn
            Ju[:, 3] = -fx * iz
            Ju[:, 4] = 0.0
            Ju[:, 5] = fx * xn * iz
            Jv[:, 0] = fy * (1 + yn * yn)
            Jv[:, 1] = -fy * xy
            Jv[:, 2] = -fy * xn
            Jv[:, 3] = 0.0
            Jv[:, 4] = -fy * iz
            Jv[:, 5] = fy * yn * iz
            w2 = np.concatenate([w, w])
            Jw = J * w2[:, None]
            H = Jw.T @ J
            g = Jw.T @ np.concatenate([eu, ev])
            H.flat[::7] += 1e-9  # the diagonal
            # LAPACK's dgesv directly: np.linalg.solve's checks cost 4x the solve of a 6x6. It is
            # the routine np.linalg.solve calls, though from scipy's OpenBLAS rather than numpy's
            # (the same results on 5000 random systems here).
            _lu, _piv, dx, info = dgesv(H, g)
            if info != 0:  # singular
                break
            dx = -dx
            dR = cv2.Rodrigues(dx[:3])[0]
            R = dR @ R
            t = dR @ t + dx[3:]
            if dx @ dx < 1e-12:
                break
        Xc = X @ R.T + t
        e = uv - project(K, Xc)
        chi2 = inv_sigma2 * np.einsum("ij,ij->i", e, e)
        inlier = (chi2 < CHI2_MONO) & (Xc[:, 2] > 0)
        if inlier.sum() < 10:
            break
    T = np.eye(4)
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ Vt
    T[:3, 3] = t
    return T, inlier


def _rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a[idx] for an integer index: np.take copies the rows 4-7x faster than fancy indexing."""
    return np.take(a, idx, axis=0)


def _mv(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product (N,i,j)·(N,j) → (N,i)."""
    return (A @ v[:, :, None])[:, :, 0]


def _inv3(A: np.ndarray) -> np.ndarray:
    """Batched inverse of 3×3 matrices by the adjugate (np.linalg.inv is slow for tiny blocks)."""
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 0], A[:, 1, 1], A[:, 1, 2]
    g, h, i = A[:, 2, 0], A[:, 2, 1], A[:, 2, 2]
    co = np.empty_like(A)
    co[:, 0, 0], co[:, 0, 1], co[:, 0, 2] = e * i - f * h, c * h - b * i, b * f - c * e
    co[:, 1, 0], co[:, 1, 1], co[:, 1, 2] = f * g - d * i, a * i - c * g, c * d - a * f
    co[:, 2, 0], co[:, 2, 1], co[:, 2, 2] = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * co[:, 0, 0] + b * co[:, 1, 0] + c * co[:, 2, 0]
    det = np.where(np.abs(det) < 1e-300, 1e-300, det)
    return co / det[:, None, None]


def _scatter(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sum rows of `values` (N, ...) into n bins by `index` (faster than np.add.at)."""
    shape = values.shape[1:]
    m = int(np.prod(shape)) if shape else 1
    flat = values.reshape(len(values), m)
    out = np.empty((n, m))
    for j in range(m):
        out[:, j] = np.bincount(index, weights=flat[:, j], minlength=n)
    return out.reshape((n, *shape))


def _huber_cost(chi2: np.ndarray) -> float:
    d2 = CHI2_MONO
    return float(np.where(chi2 <= d2, chi2, 2 * HUBER_DELTA * np.sqrt(chi2) - d2).sum())


def _same_point_pairs(pt: np.ndarray, pose: np.ndarray, nf: int):
    """Pairs (a, b) of observations of one point with pose[a] < pose[b], grouped by pose block.

    The reduced camera system is symmetric, so its upper blocks are the sum over these
    pairs (a point has at most one observation per keyframe, so pose[a] == pose[b] only for
    a == b: the diagonal). Returns (a, b, group starts, block index pose_a·nf + pose_b).
    """
    order = np.argsort(pt, kind="stable")
    ps = pt[order]
    starts = np.flatnonzero(first_of_runs(ps))
    counts = np.diff(np.r_[starts, len(ps)])
    # For a point with k observations: k² ordered pairs (i, j) over its run in `order`.
    rep = np.repeat(counts, counts)
    a_sorted = np.repeat(np.arange(len(ps)), rep)
    run_pos = np.arange(len(a_sorted)) - np.repeat(np.r_[0, np.cumsum(rep)[:-1]], rep)
    a = order[a_sorted]
    b = order[np.repeat(np.repeat(starts, counts), rep) + run_pos]
    upper = pose[a] < pose[b]
    a, b = a[upper], b[upper]
    block = pose[a] * nf + pose[b]
    by_block = np.argsort(block, kind="stable")
    a, b, block = a[by_block], b[by_block], block[by_block]
    g = np.flatnonzero(first_of_runs(block))
    return a, b, g, block[g]


def bundle_adjust(
    poses: np.ndarray,
    fixed: np.ndarray,
    points: np.ndarray,
    obs_kf: np.ndarray,
    obs_pt: np.ndarray,
    obs_uv: np.ndarray,
    obs_inv_sigma2: np.ndarray,
    K: np.ndarray,
    iterations: int = 10,
    robust: bool = True,
    checkpoint=None,
    fixed_points: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg–Marquardt bundle adjustment with the Schur complement on the poses.

    Poses T_CW (n,4,4) with `fixed` ones held constant (the gauge, the outer keyframes of a
    local BA); points (P,3), with `fixed_points` (P,) bool held constant (known positions:
    they fix the gauge's scale too). IRLS Huber weights. Returns (poses, points, χ² per observation).
    `checkpoint`, if given, is called between iterations (local mapping yields to tracking there).
    """
    fx, fy = K[0, 0], K[1, 1]
    n_kf, n_pt = len(poses), len(points)
    R = poses[:, :3, :3].copy()
    t = poses[:, :3, 3].copy()
    X = points.copy()
    free = ~fixed
    slot = np.full(n_kf, -1)
    slot[free] = np.arange(int(free.sum()))
    nf = int(free.sum())
    of = slot[obs_kf]
    fo = np.flatnonzero(of >= 0)
    eye3 = np.eye(3)[None]
    eye6 = np.eye(6)[None]
    # A held point is a point with infinite information: its block of the Schur complement
    # vanishes (Hll⁻¹ → 0) and its step is zero, so the poses see it as a fixed landmark.
    held = None if fixed_points is None or not np.any(fixed_points) else np.flatnonzero(fixed_points)
    if nf:
        # Reduced camera system S = Hpp − Σ_points W_p·Hll_p⁻¹·W_pᵀ, summed over pairs of
        # free-pose observations of the same point (the coupling W is sparse: a dense W made
        # OpenBLAS spread a large product over threads the tracking thread needs).
        pt_fo, pose_fo = obs_pt[fo], of[fo]
        pa, pb, groups, blocks = _same_point_pairs(pt_fo, pose_fo, nf)
        blk_r, blk_c = blocks // nf, blocks % nf
        rows6 = (6 * blk_r)[:, None, None] + np.arange(6)[None, :, None]
        cols6 = (6 * blk_c)[:, None, None] + np.arange(6)[None, None, :]
        pose_diag = (6 * np.arange(nf))[:, None] + np.arange(6)[None, :]

    def evaluate(R, t, X):
        Xc = _mv(_rows(R, obs_kf), _rows(X, obs_pt)) + _rows(t, obs_kf)
        e = project(K, Xc) - obs_uv
        chi2 = obs_inv_sigma2 * np.einsum("ij,ij->i", e, e)
        return Xc, e, chi2

    Xc, e, chi2 = evaluate(R, t, X)
    cost = _huber_cost(chi2) if robust else float(chi2.sum())
    lam = 1e-3
    for _ in range(iterations):
        if checkpoint is not None:
            checkpoint()
        w = obs_inv_sigma2.copy()
        if robust:
            r = np.sqrt(chi2)
            big = r > HUBER_DELTA
            w[big] *= HUBER_DELTA / r[big]
        w[Xc[:, 2] <= 1e-6] = 0.0
        x, y, z = Xc[:, 0], Xc[:, 1], np.maximum(Xc[:, 2], 1e-6)
        iz, iz2 = 1.0 / z, 1.0 / (z * z)
        P = np.zeros((len(z), 2, 3))
        P[:, 0, 0] = fx * iz
        P[:, 0, 2] = -fx * x * iz2
        P[:, 1, 1] = fy * iz
        P[:, 1, 2] = -fy * y * iz2
        Jl = P @ _rows(R, obs_kf)
        JlT = np.transpose(Jl, (0, 2, 1)) * w[:, None, None]
        Hll = _scatter(obs_pt, JlT @ Jl, n_pt)
        gl = _scatter(obs_pt, (JlT @ e[:, :, None])[:, :, 0], n_pt)
        if held is not None:
            Hll[held] += 1e15 * eye3[0]
            gl[held] = 0.0
        if nf:
            Jp = np.empty((len(fo), 2, 6))
            S3 = np.zeros((len(fo), 3, 3))
            xc = _rows(Xc, fo)
            Pf = _rows(P, fo)
            S3[:, 0, 1], S3[:, 0, 2] = xc[:, 2], -xc[:, 1]
            S3[:, 1, 0], S3[:, 1, 2] = -xc[:, 2], xc[:, 0]
            S3[:, 2, 0], S3[:, 2, 1] = xc[:, 1], -xc[:, 0]
            Jp[:, :, :3] = Pf @ S3  # dXc/dω = −[Xc]× = S3
            Jp[:, :, 3:] = Pf
            wf = w[fo]
            JpT = np.transpose(Jp, (0, 2, 1)) * wf[:, None, None]
            Hpp = _scatter(of[fo], JpT @ Jp, nf)
            gp = _scatter(of[fo], (JpT @ _rows(e, fo)[:, :, None])[:, :, 0], nf)
            Hpl = JpT @ _rows(Jl, fo)
            HplT = np.transpose(Hpl, (0, 2, 1))
        while True:
            Hll_d = Hll + lam * (Hll * eye3) + 1e-9 * eye3
            Hll_inv = _inv3(Hll_d)
            if nf:
                Hpp_d = Hpp + lam * (Hpp * eye6) + 1e-9 * eye6
                Y = Hpl @ _rows(Hll_inv, pt_fo)
                Sm = np.zeros((6 * nf, 6 * nf))
                if len(groups):
                    upper = np.add.reduceat(_rows(Y, pa) @ _rows(HplT, pb), groups, axis=0)
                    Sm[rows6, cols6] = -upper
                    Sm[cols6.transpose(0, 2, 1), rows6.transpose(0, 2, 1)] = -upper.transpose(0, 2, 1)
                Sm[pose_diag[:, :, None], pose_diag[:, None, :]] += Hpp_d - _scatter(pose_fo, Y @ HplT, nf)
                b = -gp + _scatter(pose_fo, _mv(Y, _rows(gl, pt_fo)), nf)
                try:
                    dp = np.linalg.solve(Sm, b.ravel()).reshape(nf, 6)
                except np.linalg.LinAlgError:
                    dp = np.zeros((nf, 6))
                rhs = -gl - _scatter(pt_fo, _mv(HplT, _rows(dp, pose_fo)), n_pt)
            else:
                dp = np.zeros((0, 6))
                rhs = -gl
            dl = _mv(Hll_inv, rhs)
            if held is not None:
                dl[held] = 0.0
            Rn, tn = R.copy(), t.copy()
            if nf:
                dR = rodrigues(dp[:, :3])
                Rn[free] = dR @ R[free]
                tn[free] = _mv(dR, t[free]) + dp[:, 3:]
            Xn = X + dl
            Xc_n, e_n, chi2_n = evaluate(Rn, tn, Xn)
            cost_n = _huber_cost(chi2_n) if robust else float(chi2_n.sum())
            if cost_n < cost:
                R, t, X, Xc, e, chi2, cost = Rn, tn, Xn, Xc_n, e_n, chi2_n, cost_n
                lam = max(lam / 3.0, 1e-7)
                break
            lam *= 6.0
            if lam > 1e6:
                break
        if lam > 1e6 or (len(dl) and np.abs(dl).max() < 1e-10 and (not nf or np.abs(dp).max() < 1e-10)):
            break
    out = poses.copy()
    out[:, :3, :3] = R
    out[:, :3, 3] = t
    return out, X, chi2
