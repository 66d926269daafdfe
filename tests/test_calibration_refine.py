"""The scale is refined from later, better views of the marker (issue 15, "refine the scale from
later good views"), and the table goes with the map when it is rescaled."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import coplanar.peer.track as track_module
from coplanar.peer.calibration import MarkerScale, load_marker, marker_width_from_scene
from coplanar.peer.plane import PlaneConfig, PlaneEstimator
from coplanar.peer.slam import Settings, System
from coplanar.peer.track import track_sequence
from coplanar.shared.datasets import open_source, read_groundtruth
from coplanar.shared.geometry import polygon_area
from coplanar.shared.metrics import evaluate
from coplanar.shared.sim import random_room, render_room

ROOT = Path(__file__).resolve().parents[1]
SEED = 1001  # the same room as tests/test_peer_marker.py (one render for both)
OFF_BY = 1.04


class CalibratedOff(MarkerScale):
    """A first calibration 4 % off, as a poor set of first views can make it."""

    def apply(self, system) -> bool:
        ok = super().apply(system)
        if ok:
            system.apply_scale(OFF_BY)
            self.scale *= OFF_BY
        return ok


@pytest.fixture(scope="module")
def approach(monkeypatch_module):
    """random room 1001's look-at-the-marker-first path played backwards: the camera comes
    towards the marker from ~1 m, so the map is calibrated on a small marker and then sees it
    larger and larger."""
    room = render_room(random_room(SEED, trajectory="marker-first", frames=150),
                       ROOT / ".cache" / "coplanar" / "test-rooms" / f"random-{SEED}-marker-first-150")
    src = open_source(room)
    frames = list(src)[::-1]
    src.close()
    made = []

    def factory(calibrator, intrinsics, anchor=True):
        made.append(CalibratedOff(calibrator, intrinsics, anchor=False))  # calibrated, not anchored
        return made[-1]

    monkeypatch_module.setattr(track_module, "MarkerScale", factory)
    system = System(src.intrinsics, Settings(threaded_mapping=False))
    try:
        run = track_sequence(((k / 30.0, fr.image) for k, fr in enumerate(frames)), system,
                             load_marker(room / "marker.png", marker_width_from_scene(room)), src.intrinsics)
    finally:
        system.close()
    gt_t, gt = read_groundtruth(room / "groundtruth.txt")
    # The ground truth played backwards on the same clock as the frames.
    gt_t = (gt_t[-1] - gt_t)[::-1]
    return run, made[0], gt_t, gt[::-1]


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


def test_a_calibration_4_percent_off_is_refined_from_the_larger_views_that_follow(approach):
    run, calibration, gt_t, gt = approach
    refines = [e for e in calibration.estimates if e.get("from") == "refine"]
    assert len(refines) == 1, calibration.estimates
    assert abs(refines[0]["robust"] * OFF_BY - 1.0) < 0.015  # it undid the 4 %
    assert refines[0]["size_px"] >= 1.1 * 80.0
    # Every rescale is in the run, and its poses are brought to the final units: the whole
    # trajectory is metric within 1.5 %, where the first calibration alone left it 4 % off.
    assert [f for _, f in run.rescales][-1] == pytest.approx(refines[0]["robust"])
    ts, metric = run.metric_poses()
    scale = evaluate(gt_t, gt, ts, metric, align="sim3").scale
    assert abs(scale - 1.0) < 0.015, scale


def test_an_anchored_or_uncalibrated_map_is_not_refined():
    """Anchors sit exactly on the marker (the views would measure the map against itself); an
    uncalibrated map has nothing to refine yet."""
    room = ROOT / ".cache" / "coplanar" / "test-rooms" / f"random-{SEED}-marker-first-150"
    render_room(random_room(SEED, trajectory="marker-first", frames=150), room)
    src = open_source(room)
    calibration = MarkerScale(load_marker(room / "marker.png", marker_width_from_scene(room)), src.intrinsics)
    assert not calibration._refinable
    calibration.scale, calibration.anchored_frame = 1.0, 0
    assert not calibration._refinable
    src.close()


def test_the_table_is_rescaled_with_the_map_not_forgotten():
    rng = np.random.default_rng(3)
    est = PlaneEstimator(PlaneConfig(stable_estimates=2))
    cam = np.array([0.0, 1.0, 0.0])
    for _ in range(6):
        xz = rng.uniform(-0.5, 0.5, (300, 2))
        est.update(np.c_[xz[:, 0], rng.normal(0, 0.002, 300), xz[:, 1]], cam)
    assert est.locked
    T, area, offset = est.T_SP.copy(), polygon_area(est.hull), est.offset
    est.rescale(1.03)
    assert est.locked
    assert np.allclose(est.T_SP[:3, :3], T[:3, :3]) and np.allclose(est.T_SP[:3, 3], 1.03 * T[:3, 3])
    assert est.offset == pytest.approx(1.03 * offset)
    assert polygon_area(est.hull) == pytest.approx(1.03**2 * area, rel=0.02)
    assert "rescaled" in est.last_event
    # It goes on from there in the new units: a frame of the table, scaled, is still its plane.
    xz = rng.uniform(-0.5, 0.5, (300, 2)) * 1.03
    upd = est.update(np.c_[xz[:, 0], np.zeros(300), xz[:, 1]], 1.03 * cam)
    assert upd.locked and not upd.frame_changed
