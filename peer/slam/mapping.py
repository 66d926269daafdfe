"""Local mapping: the back end, on its own thread (ORB-SLAM2's LocalMapping).

Per new keyframe: attach its tracked points, cull young points that are rarely found,
triangulate new points with covisible keyframes, fuse duplicates with the neighbours,
run local bundle adjustment and cull redundant keyframes. Tracking only enqueues; the
map lock is held for short writes, and heavy work (matching, triangulation, BA) runs on
copies so the tracking thread never waits for it.
"""

from __future__ import annotations

import queue
import threading
import time

import cv2
import numpy as np

from .map import KeyFrame, Map
from .matcher import TH_LOW, by_group_then_distance, first_of_runs, hamming_pairs, rotation_consistent
from .optimizer import CHI2_MONO, bundle_adjust


class LocalMapping:
    def __init__(self, slam_map: Map, K: np.ndarray, scale_factors: np.ndarray, settings, threaded: bool):
        self.map = slam_map
        self.K = K
        self.Kinv = np.linalg.inv(K)
        self.sf = scale_factors
        self.inv_s2 = 1.0 / scale_factors**2
        self.s = settings
        self.threaded = threaded
        # A keyframe counts as pending from `put` until `task_done` (after it is processed), so
        # "idle" can never be read between the thread's `get` and its work on the keyframe.
        self.queue: queue.Queue = queue.Queue()
        self.recent: list[int] = []
        self.error: BaseException | None = None
        self.ba_runs = 0
        self.culled = 0  # keyframes erased as redundant
        self._stop = threading.Event()
        # Tracking priority: set while the tracker is inside a frame; mapping's checkpoints
        # wait on the condition until the frame is done or this frame's budget is spent.
        self._tracking = threading.Condition()
        self._in_frame = False
        self._frame_yielded = 0.0
        self._tracking_thread: int | None = None
        self._yield_budget = max(float(settings.mapping_yield_ms), 0.0) / 1000.0
        self.yield_s = 0.0  # total time mapping paused for tracking (diagnostics)
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="slam-local-mapping", daemon=True)
            self._thread.start()

    # -- interface for tracking --------------------------------------------------------------
    def register_initial(self, kf1: KeyFrame, kf2: KeyFrame) -> None:
        with self.map.lock:
            self.map.update_connections(kf1)
            self.map.update_connections(kf2)
        self.recent.extend(int(p) for p in kf2.mp[kf2.mp >= 0])

    def register_anchor(self, kf: KeyFrame) -> None:
        """A one-keyframe (marker-anchored) map: its points are known, not young guesses, so
        they are not in `recent` (the culling of points too few keyframes confirm)."""
        with self.map.lock:
            self.map.update_connections(kf)

    def insert(self, kf: KeyFrame, kp_idx: np.ndarray, pids: np.ndarray) -> None:
        if self.threaded:
            self.queue.put((kf, kp_idx, pids))
        else:
            self._process(kf, kp_idx, pids)

    def tracking_begin(self) -> None:
        if self.threaded:
            with self._tracking:
                self._in_frame = True
                self._frame_yielded = 0.0
                self._tracking_thread = threading.get_ident()

    def tracking_end(self) -> None:
        if self.threaded:
            with self._tracking:
                self._in_frame = False
                self._tracking.notify_all()

    def checkpoint(self) -> None:
        """Called by mapping between its steps (never holding the map lock): give way to tracking."""
        # The tracking thread itself (mapping inline) never waits on its own frame.
        if not self._in_frame or threading.get_ident() == self._tracking_thread:
            return
        with self._tracking:
            budget = self._yield_budget - self._frame_yielded
            if not self._in_frame or budget <= 0:
                return
            t0 = time.perf_counter()
            self._tracking.wait_for(lambda: not self._in_frame, timeout=budget)
            waited = time.perf_counter() - t0
            self._frame_yielded += waited
            self.yield_s += waited

    @property
    def busy(self) -> bool:
        """A keyframe is in hand or waiting."""
        return not self.idle()

    def idle(self) -> bool:
        with self.queue.mutex:
            return self.queue.unfinished_tasks == 0

    def pending_keyframes(self) -> list[KeyFrame]:
        """Keyframes queued and not yet taken by the thread."""
        with self.queue.mutex:
            return [item[0] for item in self.queue.queue]

    def queue_size(self) -> int:
        return self.queue.qsize()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until every queued keyframe is processed; False on timeout or a failed thread."""
        if not self.threaded:
            return True
        deadline = time.monotonic() + timeout
        with self.queue.all_tasks_done:
            while self.queue.unfinished_tasks and self.error is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.queue.all_tasks_done.wait(min(left, 0.05))
        return self.error is None

    # -- thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self.queue.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                self._process(*item)
            except BaseException as exc:  # surfaced to the caller of System.track
                self.error = exc
                return
            finally:
                self.queue.task_done()

    def _process(self, kf: KeyFrame, kp_idx: np.ndarray, pids: np.ndarray) -> None:
        self.checkpoint()
        self._process_new_keyframe(kf, kp_idx, pids)
        self._cull_points(kf)
        self.checkpoint()
        self._create_new_points(kf)
        if self.queue.empty():
            self._search_in_neighbours(kf)
        if self.queue.empty():
            self._local_ba(kf)
            if self.s.cull_keyframes:
                self.checkpoint()
                self._cull_keyframes(kf)

    # -- steps -------------------------------------------------------------------------------
    def _process_new_keyframe(self, kf: KeyFrame, kp_idx: np.ndarray, pids: np.ndarray) -> None:
        m = self.map
        with m.lock:
            m.add_keyframe(kf)
            pids = m.resolve(pids)
            for i, p in zip(kp_idx, pids, strict=True):
                if p < 0 or kf.id in m.obs[p]:
                    continue
                m.add_observation(int(p), kf, int(i))
            m.update_points(kf.mp[kf.mp >= 0])
            m.update_connections(kf)

    def _cull_points(self, kf: KeyFrame) -> None:
        m = self.map
        keep = []
        with m.lock:
            for p in self.recent:
                if m.bad[p]:
                    continue
                age = kf.id - m.first_kf[p]
                if m.found[p] / max(m.visible[p], 1) < 0.25:
                    m.set_bad(p)
                elif age >= 2 and len(m.obs[p]) <= 2:
                    m.set_bad(p)
                elif age < 3:
                    keep.append(p)
        self.recent = keep

    def _create_new_points(self, kf: KeyFrame) -> None:
        m = self.map
        with m.lock:
            epoch = m.epoch
            neighbours = [m.keyframes[k] for k, _ in m.covisible(kf)[: self.s.triangulation_neighbours]]
            snap = []
            for nb in neighbours:
                pts = nb.mp[nb.mp >= 0]
                depths = (m.pos[pts] @ nb.T_CW[2, :3] + nb.T_CW[2, 3]) if len(pts) else np.zeros(0)
                snap.append((nb, nb.T_CW.copy(), nb.mp.copy(), float(np.median(depths)) if len(depths) else 0.0))
            T1 = kf.T_CW.copy()
            free1 = kf.mp < 0
        C1 = -T1[:3, :3].T @ T1[:3, 3]
        new: list[tuple[np.ndarray, int, KeyFrame, int]] = []
        for nb, T2, mp2, median_depth in snap:
            self.checkpoint()
            C2 = -T2[:3, :3].T @ T2[:3, 3]
            if median_depth <= 0 or np.linalg.norm(C2 - C1) / median_depth < 0.01:
                continue
            i1 = np.flatnonzero(free1)
            i2 = np.flatnonzero(mp2 < 0)
            if len(i1) == 0 or len(i2) == 0:
                continue
            a, b = self._match_epipolar(kf, T1, i1, nb, T2, i2)
            if len(a) == 0:
                continue
            X, ok = self._triangulate(kf, T1, nb, T2, a, b)
            for j in np.flatnonzero(ok):
                new.append((X[j], int(a[j]), nb, int(b[j])))
            free1[a[ok]] = False
        if not new:
            return
        with m.lock:
            if m.epoch != epoch:
                return
            added = []
            for X, i1, nb, i2 in new:
                if kf.mp[i1] >= 0 or nb.mp[i2] >= 0 or nb.bad or nb.id not in m.keyframes:
                    continue
                pid = m.add_point(X, kf, i1)
                m.add_observation(pid, nb, i2)
                added.append(pid)
            m.update_points(np.asarray(added, np.int64))
            self.recent.extend(added)

    def _match_epipolar(self, kf1, T1, i1, kf2, T2, i2):
        R1, t1, R2, t2 = T1[:3, :3], T1[:3, 3], T2[:3, :3], T2[:3, 3]
        R12 = R1 @ R2.T
        t12 = -R12 @ t2 + t1
        tx = np.array([[0, -t12[2], t12[1]], [t12[2], 0, -t12[0]], [-t12[1], t12[0], 0]])
        F12 = self.Kinv.T @ tx @ R12 @ self.Kinv
        x1 = np.c_[kf1.kps[i1], np.ones(len(i1))]
        L2 = (x1 @ F12).astype(np.float32)  # epipolar lines of kf1's keypoints in kf2
        # Distance of every kf2 keypoint to every line, by broadcasting in float32: as one
        # matrix product it is large enough for OpenBLAS to wake its threads, which then
        # spin on the cores the tracking thread needs.
        u2, v2 = (kf2.kps[i2].astype(np.float32).T)[:, None, :]
        num = L2[:, 0:1] * u2
        num += L2[:, 1:2] * v2
        num += L2[:, 2:3]
        den = np.maximum(L2[:, 0] ** 2 + L2[:, 1] ** 2, 1e-12)
        s2 = (3.84 * self.sf[kf2.octave[i2]] ** 2).astype(np.float32)
        mask = num * num < den[:, None] * s2[None, :]
        # Keypoints near the epipole have no reliable depth (ORB-SLAM2's check).
        C1 = -R1.T @ t1
        ep = self.K @ (R2 @ C1 + t2)
        if ep[2] > 1e-9:
            e_uv = ep[:2] / ep[2]
            near = np.linalg.norm(kf2.kps[i2] - e_uv, axis=1) < 100 * self.sf[kf2.octave[i2]]
            mask[:, near] = False
        rows = np.flatnonzero(mask.any(axis=1))
        if len(rows) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        res = bf.knnMatch(kf1.desc[i1[rows]], kf2.desc[i2], k=1, mask=mask[rows].astype(np.uint8))
        arr = np.array([(m[0].queryIdx, m[0].trainIdx, m[0].distance) for m in res if m], np.float64)
        if len(arr) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        arr = arr[arr[:, 2] <= TH_LOW]
        order = by_group_then_distance(arr[:, 1], arr[:, 2])
        arr = arr[order]
        first = first_of_runs(arr[:, 1])
        arr = arr[first]
        a = i1[rows[arr[:, 0].astype(np.int64)]]
        b = i2[arr[:, 1].astype(np.int64)]
        rot = rotation_consistent(kf1.angle[a], kf2.angle[b])
        return a[rot], b[rot]

    def _triangulate(self, kf1, T1, kf2, T2, a, b):
        K = self.K
        p1, p2 = kf1.kps[a], kf2.kps[b]
        R1, t1, R2, t2 = T1[:3, :3], T1[:3, 3], T2[:3, :3], T2[:3, 3]
        r1 = (np.c_[p1, np.ones(len(a))] @ self.Kinv.T) @ R1
        r2 = (np.c_[p2, np.ones(len(b))] @ self.Kinv.T) @ R2
        cos_rays = np.einsum("ij,ij->i", r1, r2) / (np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1))
        Xh = cv2.triangulatePoints(K @ T1[:3], K @ T2[:3], p1.T.astype(np.float64), p2.T.astype(np.float64))
        w = np.where(np.abs(Xh[3]) < 1e-12, 1e-12, Xh[3])
        X = (Xh[:3] / w).T
        Xc1 = X @ R1.T + t1
        Xc2 = X @ R2.T + t2
        ok = (cos_rays > 0) & (cos_rays < 0.9998) & (Xc1[:, 2] > 0) & (Xc2[:, 2] > 0) & np.all(np.isfinite(X), 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            u1 = Xc1 @ K.T
            u2 = Xc2 @ K.T
            e1 = np.sum((u1[:, :2] / u1[:, 2:3] - p1) ** 2, axis=1) * self.inv_s2[kf1.octave[a]]
            e2 = np.sum((u2[:, :2] / u2[:, 2:3] - p2) ** 2, axis=1) * self.inv_s2[kf2.octave[b]]
        ok &= (e1 < CHI2_MONO) & (e2 < CHI2_MONO)
        C1 = -R1.T @ t1
        C2 = -R2.T @ t2
        d1 = np.linalg.norm(X - C1, axis=1)
        d2 = np.linalg.norm(X - C2, axis=1)
        ratio_dist = d2 / np.maximum(d1, 1e-12)
        ratio_oct = self.sf[kf1.octave[a]] / self.sf[kf2.octave[b]]
        factor = 1.5 * self.sf[1]
        ok &= ~((ratio_dist * factor < ratio_oct) | (ratio_dist > ratio_oct * factor))
        return X, ok

    def _search_in_neighbours(self, kf: KeyFrame) -> None:
        m = self.map
        with m.lock:
            first = [k for k, _ in m.covisible(kf)[: self.s.fuse_neighbours]]
            targets = list(first)
            seen = set(first) | {kf.id}
            for k in first:
                for k2, _ in m.covisible(m.keyframes[k])[:5]:
                    if k2 not in seen:
                        seen.add(k2)
                        targets.append(k2)
        survivors: list[int] = []
        for k in targets:
            self.checkpoint()
            with m.lock:
                target = m.keyframes.get(k)
                if target is None:
                    continue
                pids = kf.mp[kf.mp >= 0]
                survivors += self._fuse(target, pids[~m.bad[pids]])
        self.checkpoint()
        with m.lock:
            cand = [m.keyframes[k].mp for k in targets if k in m.keyframes]
            if cand:
                pids = np.unique(np.concatenate(cand))
                pids = pids[pids >= 0]
                pids = pids[~m.bad[pids]]
                survivors += self._fuse(kf, pids)
            m.update_points(np.r_[kf.mp[kf.mp >= 0], np.asarray(survivors, np.int64)])
            m.update_connections(kf)

    def _fuse(self, kf: KeyFrame, pids: np.ndarray, th: float = 3.0) -> list[int]:
        """Project points into `kf`; merge each with the keypoint's point or add the observation.

        Returns the points that absorbed a duplicate (their descriptors need refreshing).
        """
        m = self.map
        pids = np.setdiff1d(pids, kf.mp[kf.mp >= 0])
        if len(pids) == 0:
            return []
        T = kf.T_CW
        X = m.pos[pids]
        Xc = X @ T[:3, :3].T + T[:3, 3]
        z = Xc[:, 2]
        zs = np.where(z > 1e-6, z, 1e-6)
        uv = np.stack([self.K[0, 0] * Xc[:, 0] / zs + self.K[0, 2], self.K[1, 1] * Xc[:, 1] / zs + self.K[1, 2]], 1)
        Ow = kf.center
        PO = X - Ow
        dist = np.linalg.norm(PO, axis=1)
        cos_view = np.einsum("ij,ij->i", PO, m.normal[pids]) / np.maximum(dist, 1e-12)
        ok = (z > 1e-6) & (dist >= 0.8 * m.min_d[pids]) & (dist <= 1.2 * m.max_d[pids]) & (cos_view >= 0.5)
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            return []
        level = m.predict_level(pids[idx], dist[idx])
        radius = th * self.sf[level]
        q, kp = kf.index.candidates(uv[idx], radius, k=8)
        if len(q) == 0:
            return []
        lv = kf.octave[kp] - level[q]
        e = np.sum((uv[idx][q] - kf.kps[kp]) ** 2, axis=1) * self.inv_s2[kf.octave[kp]]
        keep = (lv >= -1) & (lv <= 0) & (e < CHI2_MONO)
        q, kp = q[keep], kp[keep]
        if len(q) == 0:
            return []
        d = hamming_pairs(np.take(m.desc, pids[idx][q], axis=0), np.take(kf.desc, kp, axis=0))
        order = by_group_then_distance(q, d)
        q, kp, d = q[order], kp[order], d[order]
        firsts = first_of_runs(q)
        q, kp, d = q[firsts], kp[firsts], d[firsts]
        good = d <= TH_LOW
        survivors = []
        for qq, kk in zip(q[good].tolist(), kp[good].tolist(), strict=True):
            pid = int(pids[idx[qq]])
            if m.bad[pid] or kf.id in m.obs[pid]:
                continue
            existing = int(kf.mp[kk])
            if existing >= 0 and not m.bad[existing]:
                if existing == pid:
                    continue
                if len(m.obs[existing]) > len(m.obs[pid]):
                    m.replace(pid, existing)
                    survivors.append(existing)
                else:
                    m.replace(existing, pid)
                    survivors.append(pid)
            else:
                m.add_observation(pid, kf, kk)
        return survivors

    def _local_ba(self, kf: KeyFrame) -> None:
        m = self.map
        with m.lock:
            epoch = m.epoch
            local = [kf.id] + [k for k, _ in m.covisible(kf)[: self.s.local_ba_keyframes - 1]]
            local_set = set(local)
            pids = np.unique(np.concatenate([m.keyframes[k].mp for k in local]))
            pids = pids[pids >= 0]
            pids = pids[~m.bad[pids]]
            if len(pids) < 10:
                return
            o_pt, o_kf_id, o_idx, uv, octave = m.gather(pids, "kps", "octave")
            # Slots: the local keyframes first, then the others that see their points (held fixed).
            others = np.setdiff1d(np.unique(o_kf_id), local)
            kf_ids = list(local) + others.tolist()
            slot_of = np.full(m.next_kf_id, -1, np.int64)
            slot_of[kf_ids] = np.arange(len(kf_ids))
            o_kf = slot_of[o_kf_id]
            kfs = [m.keyframes[k] for k in kf_ids]
            poses = np.stack([k.T_CW for k in kfs])
            X = m.pos[pids].copy()
            held = m.anchor[pids].copy()
        uv = uv.astype(np.float64)
        w = self.inv_s2[octave]
        fixed = np.array([k not in local_set for k in kf_ids])
        fixed |= np.array([k == 0 for k in kf_ids])
        # A monocular map's gauge is a similarity: one fixed keyframe leaves the scale free,
        # and the BA then lets it drift. With culling the outer keyframes that would be fixed
        # are gone (room-a walk-in: only keyframe 0 fixed in 27 % of the BAs, the first 40
        # included), so the oldest local keyframes are held until enough are.
        short = (self.s.local_ba_min_fixed_culling if self.s.cull_keyframes else 1) - int(fixed.sum())
        if short > 0:
            for k in sorted(k for k in local if k != kf.id and not fixed[slot_of[k]])[:short]:
                fixed[slot_of[k]] = True
        if not fixed.any():
            fixed[int(np.argmin(kf_ids))] = True
        self.checkpoint()
        poses, X, chi2 = bundle_adjust(poses, fixed, X, o_kf, o_pt, uv, w, self.K, iterations=5,
                                       checkpoint=self.checkpoint, fixed_points=held)
        inlier = chi2 < CHI2_MONO
        if (~inlier).any():
            sel = inlier
            poses, X, chi2_in = bundle_adjust(poses, fixed, X, o_kf[sel], o_pt[sel], uv[sel], w[sel], self.K,
                                              iterations=5, checkpoint=self.checkpoint, fixed_points=held)
        self.checkpoint()
        self.ba_runs += 1
        with m.lock:
            if m.epoch != epoch:
                return
            for s_i, k in enumerate(kfs):
                if not fixed[s_i] and not k.bad:
                    k.T_CW = poses[s_i]
            alive = ~m.bad[pids] & ~m.anchor[pids]
            m.pos[pids[alive]] = X[alive]
            for j in np.flatnonzero(~inlier):
                p = int(pids[o_pt[j]])
                k = kf_ids[o_kf[j]]
                if not m.bad[p] and m.obs[p].get(k) == o_idx[j]:
                    m.erase_observation(p, k)
            m.update_points(pids, descriptors=False)

    def _cull_keyframes(self, kf: KeyFrame) -> None:
        """Erase neighbours whose points are 90 % seen by three other keyframes at the same or a finer scale."""
        m = self.map
        with m.lock:
            for k, _ in kf.neighbours[: self.s.local_ba_keyframes]:
                # The newest keyframes carry the constraints of the current motion; culling
                # them (forward motion makes them look redundant) lets the scale drift.
                if k == 0 or k > kf.id - self.s.keep_recent_keyframes:
                    continue
                cand = m.keyframes.get(k)
                if cand is None:
                    continue
                if self._redundant_fraction(cand) > 0.9:
                    m.erase_keyframe(cand)
                    self.culled += 1

    def _redundant_fraction(self, cand: KeyFrame) -> float:
        m = self.map
        idx = np.flatnonzero(cand.mp >= 0)
        if len(idx) == 0:
            return 0.0
        order = np.argsort(cand.mp[idx])
        sorted_pids = cand.mp[idx][order]
        level = cand.octave[idx][order]
        count = np.zeros(len(idx), np.int64)
        # Fresh counts: a neighbour list may predate the keyframes that saw these points since.
        for k, _ in m.covisible(cand):
            other = m.keyframes.get(k)
            if other is None:
                continue
            j = np.flatnonzero(other.mp >= 0)
            pos = np.searchsorted(sorted_pids, other.mp[j]).clip(0, len(sorted_pids) - 1)
            hit = sorted_pids[pos] == other.mp[j]
            finer = other.octave[j[hit]] <= level[pos[hit]] + 1
            np.add.at(count, pos[hit][finer], 1)
        return float(np.mean(count >= 3))
