"""Relocalisation into the existing map when tracking is lost (never a new map).

Without a bag-of-words vocabulary, the frame's descriptors are matched against the map
points of the keyframes (nearest neighbour with a ratio test), then PnP RANSAC finds the
pose, pose optimisation refines it, and a guided search of the candidate keyframes' points
adds matches until enough inliers support it.
"""

from __future__ import annotations

import cv2
import numpy as np

from .matcher import TH_HIGH, knn_ratio, search_by_projection
from .optimizer import optimize_pose


def relocalize(tracker, F) -> bool:
    m = tracker.map
    K = tracker.K
    with m.lock:
        pids = m.good_points()
        if len(pids) < 30:
            return False
        n_obs = np.fromiter((len(m.obs[p]) for p in pids), np.int64, len(pids))
        pids = pids[n_obs >= 2]
        D = m.desc[pids].copy()
        X = m.pos[pids].copy()
    a, b = knn_ratio(F.desc, D, ratio=0.75, th=TH_HIGH)
    if len(a) < tracker.s.reloc_min_matches:
        return False
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X[b].astype(np.float64), F.kps[a].astype(np.float64), K, None,
        iterationsCount=300, reprojectionError=4.0, confidence=0.99, flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok or inl is None or len(inl) < 15:
        return False
    inl = inl.ravel()
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    ai, bi = a[inl], b[inl]
    T, good = optimize_pose(T, X[bi], F.kps[ai], tracker.ex.inv_level_sigma2[F.octave[ai]], K)
    if good.sum() < 10:
        return False
    F.T_CW = T
    F.mp[:] = -1
    F.mp[ai[good]] = pids[bi[good]]
    if good.sum() < tracker.s.min_tracked_after_reloc:
        # Few inliers: search the rest of the map around the PnP pose with a wide window.
        uv, z = tracker._project(T, X)
        vis = tracker._in_image(uv, z)
        taken = F.mp >= 0
        vis[bi[good]] = False
        q, kp, _ = search_by_projection(
            tracker._index(F), F.desc, F.octave, taken, uv[vis], np.full(int(vis.sum()), 10.0), None,
            D[vis], th=TH_HIGH, ratio=0.9, k=8,
        )
        F.mp[kp] = pids[np.flatnonzero(vis)[q]]
        if tracker._optimize(F) < tracker.s.min_tracked_after_reloc:
            F.mp[:] = -1
            return False
    return True
