"""Monocular keyframe SLAM after ORB-SLAM2, on OpenCV and numpy.

One module per concept, as in ORB-SLAM2: `frame` (grid-spread ORB on a pyramid,
undistorted keypoints), `matcher` (Hamming distances, guided search by projection),
`initializer` (two-view H/F model selection, triangulation, parallax and cheirality
checks), `map` (keyframes, column-stored map points, covisibility), `optimizer` (pose-only
Gauss–Newton with Huber kernel, Levenberg–Marquardt bundle adjustment with the Schur
complement), `tracking` (motion model → local map → keyframe decision), `mapping` (the
local-mapping thread: triangulation, culling, fusion, local BA, keyframe culling),
`relocalization` (keyframe voting + PnP RANSAC, into the same map), and `system` (the
object a peer feeds frames to). States are "init", "ok" and "lost"; a lost tracker
relocalises into its one map and never re-initialises silently.
"""

from .settings import Settings
from .system import System, TrackResult

__all__ = ["Settings", "System", "TrackResult"]
