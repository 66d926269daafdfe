"""The Tracker protocol (peer/trackers.py): both adapters satisfy it, their states are the wire's, the
plane tuning is the tracker's, and a rescale of the map reaches the rescale hook once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coplanar.peer.slam.system import TrackResult
from coplanar.peer.trackers import (
    GROUNDTRUTH_PLANE_CONFIG,
    SLAM_PLANE_CONFIG,
    GroundTruthTracker,
    SlamTracker,
    Tracker,
    TrackState,
    open_tracker,
)
from coplanar.shared.datasets import open_source
from coplanar.shared.errors import UserError
from coplanar.shared.protocol import Pose
from coplanar.shared.sim import render_room, room_spec

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def room():
    return render_room(room_spec("room-a", frames=30), ROOT / ".cache" / "coplanar" / "test-rooms" / "room-a-30")


def test_the_states_are_the_wires():
    assert [s.value for s in TrackState] == ["init", "ok", "lost"] and TrackState.OK == "ok"
    for s in TrackState:
        Pose("a", 1, 0.0, s.value, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True, "collaboration", 0).encode()


def test_the_groundtruth_adapter_is_a_tracker_and_widens_its_points_once_the_table_is_locked(room):
    src = open_source(room)
    tracker = open_tracker("groundtruth", room, src.intrinsics, None, None)
    assert isinstance(tracker, GroundTruthTracker) and isinstance(tracker, Tracker)
    assert tracker.plane_config == GROUNDTRUTH_PLANE_CONFIG and tracker.scaled and tracker.scale == 1.0
    assert tracker.status() is None and tracker.anchored_frame is None and tracker.ready_for_plane
    fired = []
    tracker.on_rescale(fired.append)
    frames = list(src)[:2]
    centre = tracker.track(frames[0])
    assert centre.state is TrackState.OK and centre.T_SC.shape == (4, 4) and len(centre.points_S) > 0
    tracker.table_locked()
    whole = tracker.track(frames[1])
    assert len(whole.points_S) > 2 * len(centre.points_S) and len(whole.pixels) == len(whole.points_S)
    assert fired == []
    tracker.close()


def test_groundtruth_needs_a_tum_folder(tmp_path, room):
    intr = open_source(room).intrinsics
    with pytest.raises(UserError, match="TUM folder"):
        open_tracker("groundtruth", tmp_path / "video.mp4", intr, None, None)
    with pytest.raises(UserError, match="groundtruth.txt"):
        open_tracker("groundtruth", tmp_path, intr, None, None)


class _Calibration:
    """MarkerScale's part the SLAM adapter uses: the map is rescaled by 1.5 on frame 2."""

    def __init__(self) -> None:
        self.scale = None
        self.last_factor = 1.0
        self.plane = None
        self.anchored_frame = None

    def track(self, system, i, image, t):
        applied = i == 2
        if applied:
            self.scale = self.last_factor = 1.5
        T = np.eye(4)
        return TrackResult("ok", T, np.zeros((0, 3)), np.zeros((0, 2)), 0.0), applied

    def status(self):
        return None if self.scale is not None else ("calibrating", "marker found: measuring the scale")


def test_the_slam_adapter_is_a_tracker_and_its_rescale_hook_fires_once_per_rescale(room):
    src = open_source(room)
    tracker = SlamTracker(src.intrinsics, None, None)
    try:
        assert isinstance(tracker, Tracker) and tracker.plane_config == SLAM_PLANE_CONFIG
        assert tracker.status()[0] == "no_marker" and tracker.ready_for_plane and not tracker.scaled
        tracker.calibration = _Calibration()
        assert not tracker.ready_for_plane  # with a marker: metres first
        fired = []
        tracker.on_rescale(fired.append)
        states = [tracker.track(fr).state for fr in list(src)[:5]]
        assert fired == [1.5]
        # The frame the map was rescaled on was tracked in the old units: no pose from it.
        assert states == [TrackState.OK, TrackState.OK, TrackState.INIT, TrackState.OK, TrackState.OK]
        assert tracker.scaled and tracker.scale == 1.5 and tracker.ready_for_plane and tracker.status() is None
    finally:
        tracker.close()
