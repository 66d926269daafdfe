"""Trajectory metrics of the TUM RGB-D benchmark, pure numpy (no files, no clock).

- `associate`: TUM `associate.py` — all stamp pairs closer than `max_difference` (after
  adding `offset` to the second), taken greedily from the closest, each stamp used once.
- `umeyama`: least-squares rigid / similarity transform between point sets.
- `ate`: absolute trajectory error (translation) after an alignment.
- `rpe`: relative pose error (translation and rotation) over index pairs, per frame
  (`pairs_by_frames`) or per second (`pairs_by_seconds`: our rule, close to but not
  TUM `evaluate_rpe.py`'s; see there).
- `Stats`: the one statistics table (rmse, mean, median, std, min, max) used everywhere.

Poses are (N, 4, 4) camera-to-world matrices; the estimate is aligned onto the reference.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from coplanar.shared.geometry import inv_se3

ALIGNMENTS = ("none", "se3", "sim3")


class MetricsError(ValueError):
    """The inputs cannot give a metric (too few poses, degenerate alignment, no matches)."""


@dataclasses.dataclass(frozen=True)
class Stats:
    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    @classmethod
    def of(cls, errors: np.ndarray) -> Stats:
        e = np.asarray(errors, float)
        if e.size == 0:
            raise MetricsError("no error values to summarise")
        return cls(float(np.sqrt(np.mean(e ** 2))), float(np.mean(e)), float(np.median(e)), float(np.std(e)),
                   float(np.min(e)), float(np.max(e)), int(e.size))

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def associate(first: np.ndarray, second: np.ndarray, offset: float = 0.0,
              max_difference: float = 0.02) -> np.ndarray:
    """(K, 2) index pairs (i into first, j into second), sorted by i; see module doc."""
    a = np.asarray(first, float)
    b = np.asarray(second, float) + offset
    order = np.argsort(b, kind="stable")
    bs = b[order]
    lo = np.searchsorted(bs, a - max_difference, side="left")
    hi = np.searchsorted(bs, a + max_difference, side="right")
    counts = hi - lo
    ii = np.repeat(np.arange(len(a)), counts)
    if ii.size == 0:
        return np.zeros((0, 2), int)
    starts = np.repeat(lo - np.cumsum(np.concatenate([[0], counts[:-1]])), counts)
    jj_sorted = np.arange(ii.size) + starts
    jj = order[jj_sorted]
    diff = np.abs(a[ii] - b[jj])
    keep = diff < max_difference
    ii, jj, diff = ii[keep], jj[keep], diff[keep]
    # associate.py sorts (diff, a, b) tuples: ties broken by the stamps themselves.
    rank = np.lexsort((b[jj], a[ii], diff))
    used_a = np.zeros(len(a), bool)
    used_b = np.zeros(len(b), bool)
    out = []
    for k in rank:
        i, j = ii[k], jj[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            out.append((i, j))
    out.sort()
    return np.array(out, int).reshape(-1, 2)


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool,
            rank_rtol: float | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """R (3,3), t (3,), s minimising Σ‖y − (s R x + t)‖² for point sets x, y (N, 3).

    The fit is undefined (MetricsError) unless two singular values of the cross-covariance
    count as non-zero: above machine epsilon by default, which suits positions in metres; with
    `rank_rtol`, above `rank_rtol` times the largest one, which suits points in any unit (a SLAM
    map's), whatever their scale.
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise MetricsError("umeyama needs two (N, 3) point sets of the same shape")
    n = len(x)
    if n < 3:
        raise MetricsError(f"alignment needs at least 3 poses, got {n}")
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    var_x = float(np.sum(xc ** 2)) / n
    cov = yc.T @ xc / n
    U, d, Vt = np.linalg.svd(cov)
    floor = np.finfo(float).eps if rank_rtol is None else rank_rtol * d[0]
    if np.count_nonzero(d > floor) < 2:
        raise MetricsError("the positions are (nearly) collinear or identical: alignment is not defined")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / var_x) if with_scale else 1.0
    t = my - s * R @ mx
    return R, t, s


def alignment(est: np.ndarray, ref: np.ndarray, mode: str) -> tuple[np.ndarray, float]:
    """(S (4, 4) with s·R in its rotation block, s) mapping the estimate onto the reference."""
    if mode not in ALIGNMENTS:
        raise MetricsError(f"unknown alignment {mode!r}; choose one of {', '.join(ALIGNMENTS)}")
    S = np.eye(4)
    if mode == "none":
        return S, 1.0
    R, t, s = umeyama(est[:, :3, 3], ref[:, :3, 3], with_scale=(mode == "sim3"))
    S[:3, :3] = s * R
    S[:3, 3] = t
    return S, s


def apply_alignment(est: np.ndarray, S: np.ndarray, s: float) -> np.ndarray:
    """Poses after a similarity: positions s R p + t, orientations R R_i (still in SE(3))."""
    out = np.array(est, float, copy=True)
    R = S[:3, :3] / s
    out[:, :3, :3] = R @ est[:, :3, :3]
    out[:, :3, 3] = est[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    return out


def ate(ref: np.ndarray, est_aligned: np.ndarray) -> np.ndarray:
    """Per-pose absolute translation errors (m)."""
    return np.linalg.norm(ref[:, :3, 3] - est_aligned[:, :3, 3], axis=1)


def pairs_by_frames(n: int, delta: int = 1, all_pairs: bool = False) -> np.ndarray:
    """(K, 2) index pairs `delta` frames apart: consecutive blocks (as evo) or every start."""
    if delta < 1:
        raise MetricsError("delta must be at least 1 frame")
    if all_pairs:
        i = np.arange(max(0, n - delta))
        return np.stack([i, i + delta], axis=1)
    ids = np.arange(0, n, delta)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def pairs_by_seconds(stamps: np.ndarray, delta: float = 1.0) -> np.ndarray:
    """Pairs (i, j): every pose i with t_i + delta within the trajectory, j the pose closest to t_i + delta.

    Our rule, not exactly TUM `evaluate_rpe.py --fixed_delta`'s, which pairs every i with the
    closest j too but then drops each pair whose j is the last pose (also a full-second pair
    ending there) and keeps j == i (a zero error, after a gap of over 2·delta). Here a pair
    ending on the last pose counts and j == i does not, so on regular stamps this is evo's
    all-pairs RPE over round(delta · fps) frames (tests/test_eval.py checks that). Ties go to
    the earlier pose. tests/test_metrics.py pins the difference against TUM's pairing loop.
    """
    t = np.asarray(stamps, float)
    keep = t + delta <= t[-1] + 1e-9
    i = np.flatnonzero(keep)
    target = t[i] + delta
    j = np.clip(np.searchsorted(t, target), 1, len(t) - 1)
    j = np.where(np.abs(t[j - 1] - target) <= np.abs(t[j] - target), j - 1, j)
    good = j > i
    return np.stack([i[good], j[good]], axis=1)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle(s) in radians of (…, 3, 3) matrices, accurate for small angles too."""
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    cos2 = np.trace(R, axis1=-2, axis2=-1) - 1.0
    return np.arctan2(np.linalg.norm(axis, axis=-1), cos2)


def rpe(ref: np.ndarray, est: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair relative errors E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j): (translation m, rotation deg)."""
    if len(pairs) == 0:
        raise MetricsError("no pose pairs for RPE: the trajectory is shorter than delta")
    i, j = pairs[:, 0], pairs[:, 1]
    dq = inv_se3(ref[i]) @ ref[j]
    dp = inv_se3(est[i]) @ est[j]
    E = inv_se3(dq) @ dp
    return np.linalg.norm(E[:, :3, 3], axis=1), np.degrees(rotation_angle(E[:, :3, :3]))


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """Everything the paper's Tables 1–2 report, for one estimate against one reference."""
    align: str
    scale: float
    pairs: int
    ate: Stats
    rpe_trans: Stats
    rpe_rot: Stats
    rpe_trans_per_second: Stats | None
    rpe_rot_per_second: Stats | None
    S: np.ndarray
    est_aligned: np.ndarray
    ref: np.ndarray

    def as_dict(self) -> dict:
        def st(x):
            return None if x is None else x.as_dict()
        return {"align": self.align, "scale": self.scale, "pairs": self.pairs,
                "alignment": self.S.tolist(),
                "ate_m": st(self.ate), "rpe_trans_m": st(self.rpe_trans), "rpe_rot_deg": st(self.rpe_rot),
                "rpe_trans_m_1s": st(self.rpe_trans_per_second),
                "rpe_rot_deg_1s": st(self.rpe_rot_per_second)}


def evaluate(ref_t: np.ndarray, ref: np.ndarray, est_t: np.ndarray, est: np.ndarray, align: str = "se3",
             delta_frames: int = 1, max_difference: float = 0.02, offset: float = 0.0) -> Evaluation:
    """Associate by time, align, and compute ATE and RPE (per `delta_frames` and per second)."""
    pairs = associate(est_t, ref_t, offset=offset, max_difference=max_difference)
    if len(pairs) < 2:
        raise MetricsError(f"only {len(pairs)} pose(s) matched in time within {max_difference} s")
    E = est[pairs[:, 0]]
    Q = ref[pairs[:, 1]]
    stamps = ref_t[pairs[:, 1]]
    S, s = alignment(E, Q, align)
    Ea = apply_alignment(E, S, s)
    tr, rot = rpe(Q, Ea, pairs_by_frames(len(Q), delta_frames))
    per_s = pairs_by_seconds(stamps, 1.0) if stamps[-1] - stamps[0] >= 1.0 else np.zeros((0, 2), int)
    tr_s = rot_s = None
    if len(per_s):
        a, b = rpe(Q, Ea, per_s)
        tr_s, rot_s = Stats.of(a), Stats.of(b)
    return Evaluation(align, s, len(pairs), Stats.of(ate(Q, Ea)), Stats.of(tr), Stats.of(rot), tr_s, rot_s,
                      S, Ea, Q)

