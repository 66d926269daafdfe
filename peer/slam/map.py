"""The map: keyframes and map points.

Map points live in column arrays (position, descriptor, viewing normal, scale-invariance
distances, counters) so tracking can project the whole local map at once; each point's
observations are a small dict keyframe id → keypoint index. One lock guards it all; it is
held briefly by whoever reads or writes.
"""

from __future__ import annotations

import threading
from collections import Counter

import numpy as np

from .matcher import KeypointIndex, by_group_then_distance, hamming_pairs


class KeyFrame:
    __slots__ = (
        "id", "frame_id", "t", "_T", "center", "kps", "kps_raw", "octave", "angle", "desc", "mp", "bad",
        "_index", "neighbours",
    )

    def __init__(self, kf_id: int, frame, T_CW: np.ndarray):
        self.id = kf_id
        self.frame_id = frame.id
        self.t = frame.t
        self.T_CW = T_CW.copy()
        self.kps = frame.kps
        self.kps_raw = frame.kps_raw
        self.octave = frame.octave
        self.angle = frame.angle
        self.desc = frame.desc
        self.mp = np.full(len(frame.kps), -1, np.int64)
        self.bad = False
        self._index = None
        # Covisible keyframes (id, shared points), best first; refreshed by local mapping so
        # tracking reads it without recounting.
        self.neighbours: list[tuple[int, int]] = []

    @property
    def index(self) -> KeypointIndex:
        if self._index is None:
            self._index = KeypointIndex(self.kps)
        return self._index

    @property
    def T_CW(self) -> np.ndarray:
        return self._T

    @T_CW.setter
    def T_CW(self, T: np.ndarray) -> None:
        self._T = np.array(T, dtype=np.float64)
        self.center = -self._T[:3, :3].T @ self._T[:3, 3]


class Map:
    def __init__(self, scale_factor: float, n_levels: int, capacity: int = 4096):
        self.lock = threading.RLock()
        self.scale_factor = scale_factor
        self.n_levels = n_levels
        self.log_scale = np.log(scale_factor)
        self.keyframes: dict[int, KeyFrame] = {}
        self.next_kf_id = 0
        self.n = 0
        self._alloc(capacity)
        self.obs: list[dict[int, int]] = []
        # Covisibility weights (shared map points) kept up to date on every observation change.
        self.covis: dict[int, Counter[int]] = {}
        # Bumped when the whole map changes frame (scale calibration): results computed from
        # an older snapshot are then discarded instead of written back.
        self.epoch = 0

    def _alloc(self, cap: int) -> None:
        def grow(name, shape, dtype, fill):
            new = np.full((cap, *shape), fill, dtype)
            old = getattr(self, name, None)
            if old is not None:
                new[: len(old)] = old
            setattr(self, name, new)

        grow("pos", (3,), np.float64, 0.0)
        grow("desc", (32,), np.uint8, 0)
        grow("normal", (3,), np.float64, 0.0)
        grow("min_d", (), np.float64, 0.0)
        grow("max_d", (), np.float64, np.inf)
        grow("visible", (), np.int64, 1)
        grow("found", (), np.int64, 1)
        grow("bad", (), bool, True)
        grow("first_kf", (), np.int64, -1)
        grow("replaced", (), np.int64, -1)
        grow("ref_kf", (), np.int64, -1)
        # Points whose metric position is known (on the marker, from the anchored start):
        # bundle adjustment holds them, so they keep the map's scale in metres.
        grow("anchor", (), bool, False)
        self.cap = cap

    # -- keyframes -------------------------------------------------------------------------
    def new_keyframe(self, frame, T_CW: np.ndarray) -> KeyFrame:
        kf = KeyFrame(self.next_kf_id, frame, T_CW)
        self.next_kf_id += 1
        return kf

    def add_keyframe(self, kf: KeyFrame) -> None:
        self.keyframes[kf.id] = kf
        self.covis.setdefault(kf.id, Counter())

    def covisible(self, kf: KeyFrame, min_weight: int = 1) -> list[tuple[int, int]]:
        """Keyframes sharing map points with `kf`, as (id, shared count), most shared first."""
        count = self.covis.get(kf.id)
        if not count:
            return []
        return [(k, w) for k, w in count.most_common() if w >= max(min_weight, 1) and k in self.keyframes]

    def update_connections(self, kf: KeyFrame) -> None:
        """Refresh the ordered covisibility lists of `kf` and of its neighbours."""
        kf.neighbours = self.covisible(kf)
        for k, _ in kf.neighbours[:20]:
            nb = self.keyframes.get(k)
            if nb is not None:
                nb.neighbours = self.covisible(nb)

    def erase_keyframe(self, kf: KeyFrame) -> None:
        """Remove `kf` (keyframe culling): its observations leave its points, points left with
        one observation turn bad, the survivors get their viewing data from the keyframes that
        still see them, and every keyframe it shared points with gets a fresh neighbour list."""
        pids = kf.mp[kf.mp >= 0].copy()
        linked = [k for k, w in self.covis.get(kf.id, Counter()).items() if w > 0]
        for pid in pids.tolist():
            self.erase_observation(pid, kf.id)
        kf.bad = True
        self.keyframes.pop(kf.id, None)
        for other in self.covis.pop(kf.id, Counter()):
            if other in self.covis:
                self.covis[other].pop(kf.id, None)
        kf.neighbours = []
        # The normal and the scale-invariance distances were computed with this keyframe's
        # view (and its level, where it was the reference keyframe).
        self.update_points(pids)
        for k in linked:
            nb = self.keyframes.get(k)
            if nb is not None:
                nb.neighbours = self.covisible(nb)

    # -- map points ------------------------------------------------------------------------
    def add_point(self, pos: np.ndarray, kf: KeyFrame, kp_idx: int, anchor: bool = False) -> int:
        if self.n == self.cap:
            self._alloc(self.cap * 2)
        pid = self.n
        self.n += 1
        self.pos[pid] = pos
        self.anchor[pid] = anchor
        self.desc[pid] = kf.desc[kp_idx]
        self.bad[pid] = False
        self.visible[pid] = 1
        self.found[pid] = 1
        self.first_kf[pid] = kf.id
        self.obs.append({})
        self.ref_kf[pid] = kf.id
        self.add_observation(pid, kf, kp_idx)
        return pid

    def _link(self, pid: int, kf_id: int, delta: int) -> None:
        # Called per observation, under the map lock: `setdefault(k, Counter())` built a
        # Counter on every call (1.2 M of them in a 300-frame run), so look up first.
        covis = self.covis
        mine = covis.get(kf_id)
        if mine is None:
            mine = covis[kf_id] = Counter()
        for k in self.obs[pid]:
            if k != kf_id:
                mine[k] += delta
                other = covis.get(k)
                if other is None:
                    other = covis[k] = Counter()
                other[kf_id] += delta

    def add_observation(self, pid: int, kf: KeyFrame, kp_idx: int) -> None:
        obs = self.obs[pid]
        if kf.id not in obs:
            self._link(pid, kf.id, +1)
        obs[kf.id] = int(kp_idx)
        kf.mp[kp_idx] = pid

    def erase_observation(self, pid: int, kf_id: int) -> None:
        obs = self.obs[pid]
        if kf_id in obs:
            self._link(pid, kf_id, -1)
        idx = obs.pop(kf_id, None)
        kf = self.keyframes.get(kf_id)
        if idx is not None and kf is not None and kf.mp[idx] == pid:
            kf.mp[idx] = -1
        if self.ref_kf[pid] == kf_id and obs:
            self.ref_kf[pid] = next(iter(obs))
        # A point seen by fewer than two keyframes is no longer triangulated: drop it.
        if len(obs) <= 1:
            self.set_bad(pid)

    def set_bad(self, pid: int) -> None:
        if self.bad[pid]:
            return
        self.bad[pid] = True
        self._drop_all(pid)

    def _drop_all(self, pid: int) -> None:
        """Remove every observation of `pid` (keyframe slots and covisibility weights)."""
        for kf_id, idx in list(self.obs[pid].items()):
            self.obs[pid].pop(kf_id)
            self._link(pid, kf_id, -1)
            kf = self.keyframes.get(kf_id)
            if kf is not None and kf.mp[idx] == pid:
                kf.mp[idx] = -1

    def replace(self, pid: int, by: int) -> None:
        """Fuse duplicate `pid` into `by` (observations move, `pid` turns bad).

        The caller refreshes `by`'s descriptor and viewing data (`update_points`), once for
        all the fusions of a step.
        """
        if pid == by or self.bad[pid] or self.bad[by]:
            return
        moved = list(self.obs[pid].items())
        self._drop_all(pid)
        for kf_id, idx in moved:
            kf = self.keyframes.get(kf_id)
            if kf is not None and kf_id not in self.obs[by]:
                self.add_observation(by, kf, idx)
        self.visible[by] += self.visible[pid]
        self.found[by] += self.found[pid]
        if self.anchor[pid] and not self.anchor[by]:
            # The fused point is the known one: it keeps the known position.
            self.anchor[by] = True
            self.pos[by] = self.pos[pid]
        self.bad[pid] = True
        self.replaced[pid] = by

    def gather(self, pids: np.ndarray, *fields: str) -> tuple[np.ndarray, ...]:
        """Every observation of `pids`, read from the keyframes' point slots (kept equal to `obs`).

        Returns (row into `pids`, keyframe id, keypoint index, then per observation the
        named KeyFrame arrays, e.g. "desc", "octave", "kps"), grouped by keyframe: a few
        array operations per keyframe instead of Python work per observation.
        """
        where = np.full(self.n, -1, np.int64)
        where[pids] = np.arange(len(pids))
        rows, kf_ids, kps = [], [], []
        values: list[list[np.ndarray]] = [[] for _ in fields]
        for kf in self.keyframes.values():
            j = np.flatnonzero(kf.mp >= 0)
            r = where[kf.mp[j]]
            hit = r >= 0
            if not hit.any():
                continue
            j = j[hit]
            rows.append(r[hit])
            kf_ids.append(np.full(len(j), kf.id, np.int64))
            kps.append(j)
            for out, name in zip(values, fields, strict=True):
                out.append(getattr(kf, name)[j])
        if not rows:
            # No observation at all: empty arrays (callers test the row count first).
            return tuple(np.zeros(0, np.int64) for _ in range(3 + len(fields)))
        return (np.concatenate(rows), np.concatenate(kf_ids), np.concatenate(kps),
                *(np.concatenate(v) for v in values))

    def update_points(self, pids: np.ndarray, descriptors: bool = True) -> None:
        """Refresh viewing normal, scale-invariance distances and (optionally) descriptor of `pids`."""
        pids = np.unique(np.asarray(pids, np.int64))
        pids = pids[~self.bad[pids]]
        if len(pids) == 0:
            return
        rows, kf_ids, _kps, desc, octave = self.gather(pids, "desc", "octave")
        if len(rows) == 0:
            return
        if descriptors:
            self._update_descriptors(pids, rows, desc)
        self._update_normal_depth(pids, rows, kf_ids, octave)

    def _update_descriptors(self, pids: np.ndarray, rows: np.ndarray, desc: np.ndarray) -> None:
        """Per point, the observation descriptor with the least median distance to the others (ORB-SLAM2)."""
        order = np.argsort(rows, kind="stable")
        rows, desc = rows[order], desc[order]
        counts = np.bincount(rows, minlength=len(pids))
        starts = np.cumsum(counts) - counts
        # All pairs within each point's run: observation a against every b of the same point.
        k = counts[rows]
        a = np.repeat(np.arange(len(rows)), k)
        row_start = np.cumsum(k) - k
        b = np.repeat(starts[rows], k) + (np.arange(len(a)) - np.repeat(row_start, k))
        d = hamming_pairs(np.take(desc, a, axis=0), np.take(desc, b, axis=0))
        # `a` runs in ascending groups and d ≤ 256: one sort of a·512 + d orders each group by
        # distance (the same order as lexsort((d, a)), in a third of its time).
        median = np.sort(a * 512 + d)[row_start + (k - 1) // 2] & 511
        # Stable, so ties go to the earlier observation, as lexsort((median, rows)) gave.
        best = by_group_then_distance(rows, median)
        first = best[starts[counts > 0]]
        has = np.flatnonzero(counts > 0)
        # Fewer than three observations: no median to speak of, the newest descriptor.
        few = counts[has] < 3
        pick = np.where(few, starts[has] + counts[has] - 1, first)
        self.desc[pids[has]] = desc[pick]

    def _update_normal_depth(self, pids: np.ndarray, rows: np.ndarray, kf_ids: np.ndarray,
                             octave: np.ndarray) -> None:
        centers = np.zeros((self.next_kf_id, 3))
        for k, kf in self.keyframes.items():
            centers[k] = kf.center
        P = self.pos[pids]
        v = P[rows] - centers[kf_ids]
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        nsum = np.stack([np.bincount(rows, weights=v[:, c], minlength=len(pids)) for c in range(3)], axis=1)
        norm = np.linalg.norm(nsum, axis=1)
        ref_id = self.ref_kf[pids]
        is_ref = kf_ids == ref_id[rows]
        has_ref = np.zeros(len(pids), bool)
        has_ref[rows[is_ref]] = True
        ref_level = np.zeros(len(pids), np.int64)
        ref_level[rows[is_ref]] = octave[is_ref]
        ok = (norm > 1e-12) & has_ref
        self.normal[pids[ok]] = nsum[ok] / norm[ok, None]
        dist = np.linalg.norm(P - centers[ref_id], axis=1)
        self.max_d[pids[ok]] = dist[ok] * self.scale_factor ** ref_level[ok]
        self.min_d[pids[ok]] = self.max_d[pids[ok]] / self.scale_factor ** (self.n_levels - 1)

    def predict_level(self, pids: np.ndarray, dist: np.ndarray) -> np.ndarray:
        ratio = self.max_d[pids] / np.maximum(dist, 1e-12)
        lv = np.ceil(np.log(np.maximum(ratio, 1e-12)) / self.log_scale)
        return np.clip(lv, 0, self.n_levels - 1).astype(np.int32)

    def good_points(self) -> np.ndarray:
        return np.flatnonzero(~self.bad[: self.n])

    def resolve(self, pids: np.ndarray) -> np.ndarray:
        """Follow fusions to the surviving point; -1 where the point is gone."""
        pids = pids.copy()
        for _ in range(4):
            rep = self.replaced[pids.clip(0)]
            step = (pids >= 0) & self.bad[pids.clip(0)] & (rep >= 0)
            if not step.any():
                break
            pids[step] = rep[step]
        pids[(pids >= 0) & self.bad[pids.clip(0)]] = -1
        return pids

    def apply_scale(self, s: float) -> None:
        with self.lock:
            self.epoch += 1
            self.pos[: self.n] *= s
            self.min_d[: self.n] *= s
            self.max_d[: self.n] *= s
            for kf in self.keyframes.values():
                T = kf.T_CW.copy()
                T[:3, 3] *= s
                kf.T_CW = T
