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

# Local mapping is mostly numpy but still holds the GIL between calls; a short switch
# interval hands it back to the tracking thread within a millisecond instead of the default
# 5 ms, which otherwise adds up over a frame's many calls. Process-wide, so the programs
# that run SLAM (`coplanar track`, `coplanar peer`, the benchmarks) set it at their entry.
SWITCH_INTERVAL_S = 0.001

__all__ = ["SWITCH_INTERVAL_S", "Settings", "System", "TrackResult"]
