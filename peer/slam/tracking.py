"""Tracking: the per-frame thread of the system (ORB-SLAM2's Tracking).

init → two-view map; ok → motion model (or reference keyframe) → pose optimisation →
local map → keyframe decision; lost → relocalisation into the same map.
"""

from __future__ import annotations

from collections import Counter
from itertools import chain

import numpy as np

from coplanar.shared.geometry import inv_se3

from .frame import Frame, OrbExtractor
from .initializer import Initializer
from .map import KeyFrame, Map
from .matcher import TH_HIGH, TH_LOW, KeypointIndex, knn_ratio, rotation_consistent, search_by_projection
from .optimizer import CHI2_MONO, bundle_adjust, optimize_pose
from .relocalization import relocalize
from .settings import Settings


class Tracker:
    def __init__(self, K: np.ndarray, size: tuple[int, int], fps: float, extractor: OrbExtractor,
                 slam_map: Map, mapper, settings: Settings):
        self.K = K
        self.width, self.height = size
        self.fps = fps
        self.ex = extractor
        self.map = slam_map
        self.mapper = mapper
        self.s = settings
        self.initializer = Initializer(K, settings.init_min_parallax_deg)
        self.state = "init"
        self.init_ref: Frame | None = None
        self.last: Frame | None = None
        self.velocity: np.ndarray | None = None
        self.ref_kf: KeyFrame | None = None
        self.last_kf_frame = -1
        self.last_reloc_frame = -(10**9)
        self.n_inliers = 0
        self.frames_since_lost = 0
        self.anchored = False  # the map was started from the marker (metric from its first frame)

    # -- public ------------------------------------------------------------------------------
    def process(self, F: Frame, anchor=None) -> None:
        """Track F; `anchor` (marker pose T_CM and the metric marker-plane points of F's
        keypoints on it) may start the map from this one frame while initialising."""
        if self.state == "init":
            if anchor is not None and self._anchor(F, *anchor):
                return
            self._initialize(F)
            return
        if F.n < 15:
            self._lose()
            return
        ok = False
        if self.state == "ok":
            ok = self._track_motion_model(F)
            if not ok:
                ok = self._track_reference_kf(F)
        else:
            ok = relocalize(self, F)
            if ok:
                self.last_reloc_frame = F.id
        if ok:
            ok = self._track_local_map(F)
        if not ok:
            self._lose()
            return
        if self.last is not None and self.last.T_CW is not None and self.state == "ok":
            self.velocity = F.T_CW @ inv_se3(self.last.T_CW)
        else:
            self.velocity = None
        self.state = "ok"
        self.frames_since_lost = 0
        if self._need_keyframe(F):
            self._insert_keyframe(F)
        self.last = F

    def _lose(self) -> None:
        self.state = "lost"
        self.velocity = None
        self.frames_since_lost += 1

    # -- initialisation ----------------------------------------------------------------------
    def _initialize(self, F: Frame) -> None:
        s = self.s
        if self.init_ref is None:
            if F.n >= s.init_min_matches:
                self._set_init_ref(F)
            return
        ref = self.init_ref
        i1, i2 = knn_ratio(ref.desc, F.desc, ratio=0.9, th=TH_LOW)
        if len(i1):
            near = np.linalg.norm(ref.kps[i1] - F.kps[i2], axis=1) < 100
            i1, i2 = i1[near], i2[near]
            rot = rotation_consistent(ref.angle[i1], F.angle[i2])
            i1, i2 = i1[rot], i2[rot]
        if len(i1) < s.init_min_matches:
            self._set_init_ref(F if F.n >= s.init_min_matches else None)
            return
        res = self.initializer.initialize(ref.kps[i1], F.kps[i2])
        if res is None:
            return
        better = self._create_initial_map(ref, F, i1[res.match_idx], i2[res.match_idx], res.R, res.t, res.points)
        if better is not None:
            # The BA kept a false motion: once more from the one the matches favour.
            res = self.initializer.from_motion(*better)
            if res is not None:
                # Once: a second refusal (its own better motion) is dropped, and a later frame tries.
                self._create_initial_map(ref, F, i1[res.match_idx], i2[res.match_idx], res.R, res.t, res.points)

    def _anchor(self, F: Frame, T_CM: np.ndarray, on_marker: np.ndarray, Q_M: np.ndarray) -> bool:
        """The marker-anchored start: a one-keyframe map in metres from a single view.

        The homography of a marker of known width gives the camera's metric pose relative to
        the marker plane, and every keypoint on the marker a metric 3-D point (on the plane,
        where its ray meets it). That is a map: tracking starts on this frame, in metres, with
        no two-view initialisation (which needs parallax the user has not made yet, and whose
        homography solution is ambiguous on a near-planar close-up). S is this camera's frame.
        """
        idx = np.flatnonzero(on_marker)
        if len(idx) < self.s.anchor_min_points:
            return False
        X = Q_M[idx] @ T_CM[:3, :3].T + T_CM[:3, 3]
        if np.any(X[:, 2] <= 0):
            return False
        m = self.map
        with m.lock:
            kf = m.new_keyframe(F, np.eye(4))
            m.add_keyframe(kf)
            for j, x in zip(idx, X, strict=True):
                m.add_point(x, kf, int(j), anchor=True)
            m.update_points(kf.mp[kf.mp >= 0])
        F.T_CW = np.eye(4)
        F.mp[:] = kf.mp
        self.mapper.register_anchor(kf)
        self.ref_kf = kf
        self.last = F
        self.last_kf_frame = F.id
        self.velocity = None
        self.state = "ok"
        self.anchored = True
        self._set_init_ref(None)
        self.n_inliers = len(idx)
        return True

    def _set_init_ref(self, F: Frame | None) -> None:
        # The initialiser's plane-normal votes hold only against one reference frame.
        self.init_ref = F
        self.initializer.reset()

    def _create_initial_map(self, F1, F2, i1, i2, R, t, X) -> tuple[np.ndarray, np.ndarray] | None:
        """The two-view map, bundle adjusted; or no map, and then a motion that explains the
        matches clearly better than where the BA ended (Initializer.check_motion), if there is one."""
        m = self.map
        T2 = np.eye(4)
        T2[:3, :3], T2[:3, 3] = R, t
        inv_s2 = self.ex.inv_level_sigma2
        poses = np.stack([np.eye(4), T2])
        n = len(X)
        obs_kf = np.r_[np.zeros(n, np.int64), np.ones(n, np.int64)]
        obs_pt = np.r_[np.arange(n), np.arange(n)]
        obs_uv = np.vstack([F1.kps[i1], F2.kps[i2]])
        obs_w = np.r_[inv_s2[F1.octave[i1]], inv_s2[F2.octave[i2]]]
        fixed = np.array([True, False])
        poses, X, chi2 = bundle_adjust(poses, fixed, X, obs_kf, obs_pt, obs_uv, obs_w, self.K, iterations=20)
        good = (chi2[:n] < CHI2_MONO) & (chi2[n:] < CHI2_MONO) & (X[:, 2] > 0)
        X2 = X @ poses[1, :3, :3].T + poses[1, :3, 3]
        good &= X2[:, 2] > 0
        if good.sum() < self.s.init_min_matches:
            return
        held, better = self.initializer.check_motion(poses[1, :3, :3], poses[1, :3, 3])
        if not held:
            return better
        median_depth = float(np.median(X[good, 2]))
        if median_depth <= 0:
            return
        inv_d = 1.0 / median_depth
        X = X * inv_d
        poses[1, :3, 3] *= inv_d
        with m.lock:
            kf1 = m.new_keyframe(F1, np.eye(4))
            kf2 = m.new_keyframe(F2, poses[1])
            m.add_keyframe(kf1)
            m.add_keyframe(kf2)
            for j in np.flatnonzero(good):
                pid = m.add_point(X[j], kf1, int(i1[j]))
                m.add_observation(pid, kf2, int(i2[j]))
            m.update_points(kf1.mp[kf1.mp >= 0])
        F1.T_CW = np.eye(4)
        F2.T_CW = poses[1].copy()
        F2.mp[:] = kf2.mp
        self.mapper.register_initial(kf1, kf2)
        self.ref_kf = kf2
        self.last = F2
        self.last_kf_frame = F2.id
        self.velocity = None
        self.state = "ok"
        self._set_init_ref(None)
        self.n_inliers = int(good.sum())

    # -- tracking (public: relocalization's guided search uses them too) ---------------------
    def index(self, F: Frame) -> KeypointIndex:
        """F's keypoints indexed for search by position (kept for the frame being tracked)."""
        if not hasattr(self, "_idx_cache") or self._idx_cache[0] is not F:
            self._idx_cache = (F, KeypointIndex(F.kps))
        return self._idx_cache[1]

    def project(self, T_CW: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels and depths of the world points X seen from T_CW."""
        Xc = X @ T_CW[:3, :3].T + T_CW[:3, 3]
        z = np.where(Xc[:, 2] > 1e-6, Xc[:, 2], 1e-6)
        uv = np.stack([self.K[0, 0] * Xc[:, 0] / z + self.K[0, 2], self.K[1, 1] * Xc[:, 1] / z + self.K[1, 2]], 1)
        return uv, Xc[:, 2]

    def in_image(self, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Which projections are in front of the camera and inside the image."""
        return (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)

    def optimize(self, F: Frame, rounds: int = 4) -> int:
        """Pose-only optimisation on F's matches; drops outliers; returns the inlier count."""
        idx = np.flatnonzero(F.mp >= 0)
        if len(idx) < 10:
            return 0
        with self.map.lock:
            X = np.take(self.map.pos, F.mp[idx], axis=0)  # a copy: np.take gathers rows 4-7x faster
        T, inl = optimize_pose(F.T_CW, X, F.kps[idx], self.ex.inv_level_sigma2[F.octave[idx]], self.K, rounds=rounds)
        F.T_CW = T
        F.mp[idx[~inl]] = -1
        return int(inl.sum())

    def _track_motion_model(self, F: Frame) -> bool:
        last = self.last
        if last is None or last.T_CW is None:
            return False
        # Without a velocity (first frame after initialisation or relocalisation) the last
        # pose is the prediction and the search window is wider.
        factors = (1.0, 2.0) if self.velocity is not None else (2.0, 4.0)
        F.T_CW = (self.velocity if self.velocity is not None else np.eye(4)) @ last.T_CW
        with self.map.lock:
            li = np.flatnonzero(last.mp >= 0)
            pids = self.map.resolve(last.mp[li])
            keep = pids >= 0
            li, pids = li[keep], pids[keep]
            X = np.take(self.map.pos, pids, axis=0)
            D = np.take(self.map.desc, pids, axis=0)
        uv, z = self.project(F.T_CW, X)
        vis = self.in_image(uv, z)
        li, pids, uv, D = li[vis], pids[vis], uv[vis], D[vis]
        level = last.octave[li]
        index = self.index(F)
        for factor in factors:
            F.mp[:] = -1
            radius = factor * self.s.motion_search_px * self.ex.scale_factors[level]
            q, kp, _ = search_by_projection(index, F.desc, F.octave, F.mp >= 0, uv, radius, level, D,
                                            th=TH_HIGH, ratio=0.9, level_window=(-1, 1), k=8 * int(factor))
            rot = rotation_consistent(last.angle[li[q]], F.angle[kp])
            q, kp = q[rot], kp[rot]
            F.mp[kp] = pids[q]
            if len(kp) >= 20:
                break
        if (F.mp >= 0).sum() < 20:
            return False
        # A first estimate only: the local-map step re-optimises with all four rounds.
        return self.optimize(F, rounds=2) >= 10

    def _track_reference_kf(self, F: Frame) -> bool:
        ref = self.ref_kf
        if ref is None or ref.bad:
            return False
        with self.map.lock:
            ki = np.flatnonzero(ref.mp >= 0)
            pids = self.map.resolve(ref.mp[ki])
        keep = pids >= 0
        ki, pids = ki[keep], pids[keep]
        a, b = knn_ratio(ref.desc[ki], F.desc, ratio=0.8, th=TH_HIGH - 20)
        if len(a) < 15:
            return False
        rot = rotation_consistent(ref.angle[ki[a]], F.angle[b])
        a, b = a[rot], b[rot]
        F.mp[:] = -1
        F.mp[b] = pids[a]
        F.T_CW = (self.last.T_CW if self.last is not None and self.last.T_CW is not None else ref.T_CW).copy()
        return len(b) >= 15 and self.optimize(F) >= 10

    def local_keyframes(self, F: Frame) -> list[KeyFrame]:
        """Keyframes that see F's matched points, then their best covisible neighbours."""
        m = self.map
        # Counted in C: the keyframe ids of every observation of every matched point.
        counts = Counter(chain.from_iterable(map(m.obs.__getitem__, F.mp[F.mp >= 0].tolist())))
        ranked = sorted((c, k) for k, c in counts.items() if k in m.keyframes)[::-1]
        if not ranked:
            return []
        self.ref_kf = m.keyframes[ranked[0][1]]
        chosen = [k for _, k in ranked[: self.s.max_local_keyframes]]
        seen = set(chosen)
        for k in chosen[:10]:
            if len(chosen) >= self.s.max_local_keyframes:
                break
            if k not in m.keyframes:
                continue
            for nb, _w in m.keyframes[k].neighbours[:5]:
                if nb not in seen and nb in m.keyframes:
                    seen.add(nb)
                    chosen.append(nb)
        return [m.keyframes[k] for k in chosen if k in m.keyframes]

    def _track_local_map(self, F: Frame) -> bool:
        m = self.map
        with m.lock:
            F.mp[F.mp >= 0] = m.resolve(F.mp[F.mp >= 0])
            kfs = self.local_keyframes(F)
            if not kfs:
                return False
            # The local map's points, ascending, as a mask over point ids (np.unique and
            # np.isin sort what a mask only marks); a keypoint without a point (-1) marks the
            # spare last slot.
            local = np.zeros(m.n + 1, bool)
            local[np.concatenate([kf.mp for kf in kfs])] = True
            local[F.mp] = False
            pids = np.flatnonzero(local[: m.n] & ~m.bad[: m.n])
            X = np.take(m.pos, pids, axis=0)
            D = np.take(m.desc, pids, axis=0)
            normal = np.take(m.normal, pids, axis=0)
            min_d, max_d = np.take(m.min_d, pids), np.take(m.max_d, pids)
        R, t = F.T_CW[:3, :3], F.T_CW[:3, 3]
        Ow = -R.T @ t
        uv, z = self.project(F.T_CW, X)
        PO = X - Ow
        dist = np.linalg.norm(PO, axis=1)
        cos_view = np.einsum("ij,ij->i", PO, normal) / np.maximum(dist, 1e-12)
        vis = self.in_image(uv, z) & (dist >= 0.8 * min_d) & (dist <= 1.2 * max_d) & (cos_view >= 0.5)
        pids, uv, D, dist, cos_view = pids[vis], uv[vis], D[vis], dist[vis], cos_view[vis]
        with m.lock:
            m.visible[pids] += 1
            level = m.predict_level(pids, dist)
        th = 5.0 if F.id - self.last_reloc_frame < 2 else 1.0
        radius = np.where(cos_view > 0.998, 2.5, 4.0) * th * self.ex.scale_factors[level]
        q, kp, _ = search_by_projection(self.index(F), F.desc, F.octave, F.mp >= 0, uv, radius, level, D,
                                        th=TH_HIGH, ratio=0.8, level_window=(-1, 0), k=8)
        F.mp[kp] = pids[q]
        n = self.optimize(F)
        with m.lock:
            matched = F.mp[F.mp >= 0]
            m.found[matched] += 1
        self.n_inliers = n
        need = self.s.min_tracked_after_reloc if F.id - self.last_reloc_frame < self.fps else self.s.min_tracked_local
        return n >= need

    # -- keyframes ---------------------------------------------------------------------------
    def _need_keyframe(self, F: Frame) -> bool:
        if self.ref_kf is None:
            return False
        n_kfs = len(self.map.keyframes)
        max_frames = int(round(self.fps))
        # ORB-SLAM2 takes no keyframe for a second after a relocalisation (its pose is the least
        # sure), once the map has a second's worth of them. Unless the map is about to be lost
        # (`urgent` below): a camera that loses the picture every second (a hand over the lens,
        # a flickering source) would otherwise never add a keyframe again, and be lost for good
        # as soon as it left the part of the room already mapped.
        after_reloc = F.id - self.last_reloc_frame < max_frames and n_kfs > max_frames
        if n_kfs == 1:
            return self._need_second_keyframe(F)
        with self.map.lock:
            ref_pids = self.ref_kf.mp[self.ref_kf.mp >= 0]
            min_obs = 2 if n_kfs <= 2 else 3
            n_obs = np.fromiter(map(len, map(self.map.obs.__getitem__, ref_pids.tolist())), np.int64, len(ref_pids))
            n_ref = int((n_obs >= min_obs).sum())
        idle = self.mapper.idle()
        c1a = F.id >= self.last_kf_frame + max_frames
        c1b = idle
        # ORB-SLAM2's 90 % rule, plus a keyframe every half second once the view has changed
        # a little: a slow, smooth camera would otherwise leave the map with few keyframes.
        half = F.id >= self.last_kf_frame + max_frames // 2
        c2 = (self.n_inliers < 0.9 * n_ref or (half and self.n_inliers < 0.95 * n_ref)) and self.n_inliers > 15
        # Too few points tracked: a keyframe is needed now even if mapping is busy.
        urgent = self.n_inliers < 0.5 * n_ref and self.n_inliers > 15
        return (not after_reloc and (c1a or c1b) and c2 and idle) or (urgent and self.mapper.queue_size() < 2)

    def _need_second_keyframe(self, F: Frame) -> bool:
        """An anchored map has one keyframe, whose points are seen once: a second keyframe, to
        triangulate the rest of the scene against, as soon as the camera has moved enough
        for it (or the marker points start to leave the view)."""
        kf = self.ref_kf
        with self.map.lock:
            pids = kf.mp[kf.mp >= 0]
            depth = float(np.median(self.map.pos[pids] @ kf.T_CW[2, :3] + kf.T_CW[2, 3])) if len(pids) else 0.0
        C = -F.T_CW[:3, :3].T @ F.T_CW[:3, 3]
        baseline = float(np.linalg.norm(C - kf.center))
        moved = depth > 0 and baseline >= self.s.anchor_second_kf_baseline * depth
        fading = self.n_inliers < 0.7 * len(pids)
        return (moved or fading) and self.n_inliers > 15 and self.mapper.idle()

    def _insert_keyframe(self, F: Frame) -> None:
        with self.map.lock:
            kf = self.map.new_keyframe(F, F.T_CW)
        matches = np.flatnonzero(F.mp >= 0)
        self.mapper.insert(kf, matches, F.mp[matches].copy())
        self.last_kf_frame = F.id
