"""Relocalisation into the existing map when tracking is lost (never a new map).

Without a bag-of-words vocabulary, candidate keyframes are found by voting: the frame's
descriptors are matched against all map points and each match votes for the keyframes
that observe the point. For the best candidates (ORB-SLAM2's per-candidate loop), the
frame is matched against that keyframe's points with a ratio test, PnP RANSAC finds a
pose, pose optimisation refines it, and a guided search of the candidate's covisible
points adds matches until enough inliers support it.
"""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np

from .matcher import TH_HIGH, knn_ratio, search_by_projection
from .optimizer import optimize_pose

MAX_CANDIDATES = 5


def candidate_keyframes(tracker, F) -> list:
    m = tracker.map
    with m.lock:
        pids = m.good_points()
        if len(pids) < 30:
            return []
        D = m.desc[pids].copy()
    a, b = knn_ratio(F.desc, D, ratio=0.8, th=TH_HIGH)
    votes: Counter[int] = Counter()
    with m.lock:
        for p in pids[b]:
            votes.update(m.obs[p].keys())
        return [m.keyframes[k] for k, n in votes.most_common() if k in m.keyframes and n >= 10][:MAX_CANDIDATES]


def relocalize(tracker, F) -> bool:
    for kf in candidate_keyframes(tracker, F):
        if _try_keyframe(tracker, F, kf):
            return True
    return False


def _try_keyframe(tracker, F, kf) -> bool:
    m = tracker.map
    K = tracker.K
    with m.lock:
        ki = np.flatnonzero(kf.mp >= 0)
        kp_pids = m.resolve(kf.mp[ki])
        keep = kp_pids >= 0
        ki, kp_pids = ki[keep], kp_pids[keep]
        X_kf = m.pos[kp_pids].copy()
        # The candidate and its neighbours: the points a guided search may add.
        local = [kf] + [m.keyframes[k] for k, _ in kf.neighbours[:10] if k in m.keyframes]
        pids = np.unique(np.concatenate([k.mp[k.mp >= 0] for k in local]))
        pids = pids[~m.bad[pids]]
        X = m.pos[pids].copy()
        D = m.desc[pids].copy()
    a, b = knn_ratio(F.desc, kf.desc[ki], ratio=0.85, th=TH_HIGH - 20)
    if len(a) < 15:
        return False
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X_kf[b].astype(np.float64), F.kps[a].astype(np.float64), K, None,
        iterationsCount=500, reprojectionError=5.0, confidence=0.995, flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok or inl is None or len(inl) < 10:
        return False
    inl = inl.ravel()
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    ai, bi = a[inl], b[inl]
    T, good = optimize_pose(T, X_kf[bi], F.kps[ai], tracker.ex.inv_level_sigma2[F.octave[ai]], K)
    if good.sum() < 10:
        return False
    F.T_CW = T
    F.mp[:] = -1
    F.mp[ai[good]] = kp_pids[bi[good]]
    for radius in (10.0, 3.0):
        if (F.mp >= 0).sum() >= tracker.s.min_tracked_after_reloc:
            break
        # Few inliers: search the candidate's neighbourhood around the pose with a wide window.
        uv, z = tracker.project(F.T_CW, X)
        vis = tracker.in_image(uv, z) & ~np.isin(pids, F.mp[F.mp >= 0])
        q, kp, _ = search_by_projection(
            tracker.index(F), F.desc, F.octave, F.mp >= 0, uv[vis], np.full(int(vis.sum()), radius), None,
            D[vis], th=TH_HIGH, ratio=0.9, k=8,
        )
        F.mp[kp] = pids[np.flatnonzero(vis)[q]]
        tracker.optimize(F)
    if (F.mp >= 0).sum() < tracker.s.min_tracked_after_reloc:
        F.mp[:] = -1
        return False
    return True
