"""ORB matching: Hamming distances, guided search by projection, brute force with checks.

Everything works on whole arrays; per-candidate Python loops would cost more than the
rest of tracking together.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

TH_HIGH = 100
TH_LOW = 50
HISTO_LENGTH = 30


def hamming_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distance between row i of `a` and row i of `b` (uint8 (P,32) each).

    Callers gather the rows with np.take(…, axis=0): for uint8 (N,32) rows it is ~7x faster
    than fancy indexing, and these gathers are hundreds of thousands of rows in local mapping.
    """
    if len(a) == 0:
        return np.zeros(0, np.int32)
    x = np.ascontiguousarray(a).view(np.uint64) ^ np.ascontiguousarray(b).view(np.uint64)
    c = np.bitwise_count(x)
    # Four column adds, not .sum(axis=1): a reduction over a 4-wide axis costs 7x as much.
    return c[:, 0].astype(np.int32) + c[:, 1] + c[:, 2] + c[:, 3]


def by_group_then_distance(group: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """np.lexsort((distance, group)) for non-negative whole numbers with distance < 512
    (Hamming distances, indices): one stable sort of a combined key, the same order with
    ties kept in place, in a tenth to a twentieth of lexsort's time on a few thousand rows."""
    key = np.asarray(group).astype(np.int64) * 512 + np.asarray(distance).astype(np.int64)
    return np.argsort(key, kind="stable")


def first_of_runs(a: np.ndarray) -> np.ndarray:
    """True at the first element of each run of equal values in `a` (sorted by it): what
    np.r_[True, a[1:] != a[:-1]] gives for a non-empty `a` at a fraction of np.r_'s cost,
    and an empty mask for an empty one."""
    out = np.empty(len(a), bool)
    if len(a):
        out[0] = True
        np.not_equal(a[1:], a[:-1], out=out[1:])
    return out


def hamming_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """All distances (n, m); for the small sets of a map point's observations."""
    x = np.ascontiguousarray(a).view(np.uint64)[:, None, :] ^ np.ascontiguousarray(b).view(np.uint64)[None]
    return np.bitwise_count(x).sum(axis=2, dtype=np.int32)


def rotation_consistent(angle1: np.ndarray, angle2: np.ndarray) -> np.ndarray:
    """Keep the matches whose keypoint rotation falls in the three fullest histogram bins."""
    if len(angle1) == 0:
        return np.zeros(0, bool)
    rot = np.mod(angle1 - angle2, 360.0)
    bins = np.minimum((rot * HISTO_LENGTH / 360.0).astype(np.int64), HISTO_LENGTH - 1)
    counts = np.bincount(bins, minlength=HISTO_LENGTH)
    order = np.argsort(-counts)
    keep = np.zeros(HISTO_LENGTH, bool)
    keep[order[0]] = True
    # ORB-SLAM2 keeps the second and third bins only when they hold at least a tenth of the first.
    for b in order[1:3]:
        if counts[b] > 0.1 * counts[order[0]]:
            keep[b] = True
    return keep[bins]


class KeypointIndex:
    """k-d tree over a frame's undistorted keypoints for radius searches."""

    def __init__(self, kps: np.ndarray):
        self.tree = cKDTree(kps) if len(kps) else None
        self.n = len(kps)

    def candidates(self, uv: np.ndarray, radius: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Return (query index, keypoint index) pairs with keypoint within `radius` of `uv`."""
        if self.tree is None or len(uv) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        k = min(k, self.n)
        dist, idx = self.tree.query(uv, k=k, distance_upper_bound=float(radius.max()))
        if k == 1:
            dist, idx = dist[:, None], idx[:, None]
        ok = dist <= radius[:, None]
        q = np.nonzero(ok)[0]
        return q, idx[ok]


def search_by_projection(
    index: KeypointIndex,
    frame_desc: np.ndarray,
    frame_octave: np.ndarray,
    frame_taken: np.ndarray,
    uv: np.ndarray,
    radius: np.ndarray,
    pred_level: np.ndarray | None,
    mp_desc: np.ndarray,
    th: int = TH_HIGH,
    ratio: float = 0.8,
    level_window: tuple[int, int] = (-1, 1),
    k: int = 12,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Guided matching of projected map points to keypoints.

    Returns (query index, keypoint index, distance) of accepted matches, one per keypoint
    and one per query. `frame_taken` marks keypoints that already have a map point.
    """
    q, kp = index.candidates(uv, radius, k)
    if len(q) == 0:
        return q, kp, np.zeros(0, np.int32)
    keep = ~frame_taken[kp]
    if pred_level is not None:
        lv = frame_octave[kp] - pred_level[q]
        keep &= (lv >= level_window[0]) & (lv <= level_window[1])
    q, kp = q[keep], kp[keep]
    if len(q) == 0:
        return q, kp, np.zeros(0, np.int32)
    d = hamming_pairs(np.take(mp_desc, q, axis=0), np.take(frame_desc, kp, axis=0))
    order = by_group_then_distance(q, d)
    q, kp, d = q[order], kp[order], d[order]
    first = first_of_runs(q)
    best_pos = np.flatnonzero(first)
    # Second-best distance per query (a large value where the query has a single candidate).
    second = np.full(len(best_pos), 256, np.int32)
    has2 = np.empty(len(best_pos), bool)
    np.greater(np.diff(best_pos), 1, out=has2[:-1])
    has2[-1] = len(q) - best_pos[-1] > 1
    second[has2] = d[best_pos[has2] + 1]
    qb, kb, db = q[best_pos], kp[best_pos], d[best_pos]
    ok = (db <= th) & (db < ratio * second)
    qb, kb, db = qb[ok], kb[ok], db[ok]
    if len(qb) == 0:
        return qb, kb, db
    # One map point per keypoint: the closest descriptor wins.
    order = by_group_then_distance(kb, db)
    qb, kb, db = qb[order], kb[order], db[order]
    first = first_of_runs(kb)
    return qb[first], kb[first], db[first]


def knn_ratio(desc1: np.ndarray, desc2: np.ndarray, ratio: float, th: int) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force matches 1→2 passing a ratio test and an absolute threshold, unique in 2."""
    if len(desc1) < 2 or len(desc2) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    knn = bf.knnMatch(desc1, desc2, k=2)
    arr = np.array([(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance) for m in knn if len(m) == 2])
    if len(arr) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ok = (arr[:, 2] <= th) & (arr[:, 2] < ratio * arr[:, 3])
    arr = arr[ok]
    order = by_group_then_distance(arr[:, 1], arr[:, 2])
    arr = arr[order]
    first = first_of_runs(arr[:, 1])
    arr = arr[first]
    return arr[:, 0].astype(np.int64), arr[:, 1].astype(np.int64)
