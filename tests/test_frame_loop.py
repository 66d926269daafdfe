"""The frame loop (peer/frame_loop.py) in-process, with a tracker, source and network of the test's own:
the tracker's rescale hook reaches the table once, the versions handed to the coordination thread are
the table estimator's, and a tracker that is not metric yet gets no table."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coplanar.peer.config import PeerConfig
from coplanar.peer.frame_loop import FrameLoop
from coplanar.peer.plane import PlaneConfig
from coplanar.peer.trackers import Tracked, Tracker, TrackState
from coplanar.shared.datasets import Intrinsics
from tests.planar_table import H, K, Scene, W, seated_views

RESCALE_AT = 25


@dataclass
class _Frame:
    index: int
    t: float
    image: np.ndarray
    depth: None = None


class _Source:
    def __init__(self, n: int) -> None:
        self.intrinsics = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], (0.0,) * 5, W, H, 30.0)
        self.n = n

    def frames(self, stop, on_idle):
        for i in range(self.n):
            yield _Frame(i, i / 30.0, np.zeros((H, W, 3), np.uint8))

    def stats(self) -> dict:
        return {"kind": "recorded"}


class _Tracker:
    """Map points of a planar table, seen from a seated user; the map is rescaled by 2 on RESCALE_AT
    (the poses and points are in the new units from then on)."""

    name = "test"
    plane_config = PlaneConfig(stable_estimates=2, min_points=20)
    ready_for_plane = True
    plane_prior = None
    anchored_frame = None

    def __init__(self, scene: Scene, metric_from: int = 0) -> None:
        self.scene = scene
        self.views = seated_views(scene, n=60)
        self.rng = np.random.default_rng(3)
        self.units = 1.0
        self.metric_from = metric_from
        self.callbacks = []
        self.locked_told = 0

    @property
    def scaled(self) -> bool:
        return self.i >= self.metric_from

    scale = 1.0
    i = 0

    def on_rescale(self, callback) -> None:
        self.callbacks.append(callback)

    def table_locked(self) -> None:
        self.locked_told += 1

    def status(self):
        return None if self.scaled else ("calibrating", "marker found: measuring the scale")

    def close(self) -> None:
        pass

    def track(self, frame) -> Tracked:
        self.i = frame.index
        if frame.index == RESCALE_AT:
            self.units = 2.0
            for cb in self.callbacks:
                cb(2.0)
            return Tracked.without_pose(TrackState.INIT)
        T = self.views[frame.index % len(self.views)].copy()
        T[:3, 3] *= self.units
        pts = self.scene.points(self.views[frame.index % len(self.views)], self.rng) * self.units
        return Tracked(TrackState.OK, T, pts, np.zeros((len(pts), 2)))


@dataclass(frozen=True)
class _SharedFrame:
    seat: int | None = 0
    n: int = 1
    theta: float = 0.0


class _Coordination:
    def __init__(self) -> None:
        self.local = []
        self.shared_frame = _SharedFrame()
        self.avatars = {}

    def set_local(self, local) -> None:
        self.local.append(local)

    def intersection_in_table(self):
        return np.zeros((0, 2))


class _Network:
    def __init__(self) -> None:
        self.poses = []

    def put_pose(self, pose) -> None:
        self.poses.append(pose)


def _run(tracker, frames=50, table_frame="paper"):
    config = PeerConfig(peer_id="a", source="test", tracker="slam", table_frame=table_frame,
                        stats_json=None)
    coord, net = _Coordination(), _Network()
    loop = FrameLoop(config, _Source(frames), tracker, coord, net)
    loop.run()
    return loop, coord, net


def test_the_rescale_hook_reaches_the_table_once_and_the_versions_are_the_estimators():
    tracker = _Tracker(Scene(seed=21))
    assert isinstance(tracker, Tracker)
    loop, coord, net = _run(tracker)
    assert len(tracker.callbacks) == 1 and tracker.locked_told > 0
    # One plane change from the rescale, with the rescaled frame; the rescaled frame published no pose.
    history = loop.plane_history
    rescaled = [h for h in history if h.event is None]
    assert len(rescaled) == 1 and rescaled[0].T_SP is not None
    assert net.poses[RESCALE_AT].state == "init" and loop.states["init"] == 1
    assert loop.plane.locked and np.linalg.norm(loop.plane.T_SP[:3, 3]) > 0
    # Every state handed over carries the estimator's versions; they never go back.
    frames = [s.frame_version for s in coord.local]
    hulls = [s.hull_version for s in coord.local]
    assert frames == sorted(frames) and hulls == sorted(hulls)
    assert coord.local[-1].frame_version == loop.plane.frame_version
    assert coord.local[-1].hull_version == loop.plane.hull_version
    # The hull grew far more often than the frame changed: avatars are re-mapped only on the latter.
    assert loop.plane.hull_version > loop.plane.frame_version + 3


def test_no_table_before_the_tracker_is_metric():
    class NotYet(_Tracker):
        @property
        def ready_for_plane(self) -> bool:
            return self.scaled

    tracker = NotYet(Scene(seed=22), metric_from=1000)
    loop, coord, net = _run(tracker, frames=20)
    assert not loop.plane.locked and coord.local[-1].reason == "calibrating"
    assert all(p.state != "ok" for p in net.poses)
