"""Map initialisation on a bare plane (a marker on a table) and calibration from earlier marker views."""

import numpy as np
import pytest

from coplanar.peer.calibration import MarkerCalibrator, load_marker, marker_width_from_scene
from coplanar.peer.slam import Settings, System
from coplanar.peer.slam.initializer import Initializer
from coplanar.peer.slam.optimizer import project, rodrigues, rotvec
from coplanar.peer.track import track_sequence
from coplanar.shared.datasets import open_source, read_groundtruth
from coplanar.shared.metrics import evaluate
from coplanar.shared.sim import render_room, room_spec

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
# Camera motions of 3 cm, mostly along the viewing axis (leaning back from the marker), whose
# sideways part turns from one frame to the next, as a hand sways.
SWAY = [(0.1, -0.5, -0.8), (0.3, -0.4, -0.8), (0.5, -0.2, -0.8), (0.5, 0.2, -0.8), (0.3, 0.5, -0.8),
        (-0.2, 0.5, -0.8)]


def plane_views(seed: int):
    """A table plane half a metre ahead seen at 55°: the reference pixels and the sway views."""
    rng = np.random.default_rng(seed)
    n = 500
    tilt = rodrigues(np.array([np.radians(-35.0), 0.0, 0.0]))[0]
    X = np.c_[rng.uniform(-0.25, 0.25, (n, 2)), np.zeros(n)] @ tilt.T + [0.0, 0.0, 0.5]

    def observe(t):
        return project(K, X + t) + rng.normal(0, 0.5, (n, 2))

    views = []
    for d in SWAY:
        t = 0.03 * np.asarray(d, float) / np.linalg.norm(d)
        views.append((t, observe(t)))
    return observe(np.zeros(3)), views


def test_one_pair_of_plane_views_is_ambiguous():
    p1, views = plane_views(5)
    for _t, p2 in views:
        assert Initializer(K, 3.0).initialize(p1, p2) is None


def test_earlier_views_of_the_plane_pick_the_true_motion():
    p1, views = plane_views(5)
    ini = Initializer(K, 3.0)
    results = [ini.initialize(p1, p2) for _t, p2 in views]
    assert results[0] is None  # nothing to compare with yet
    done = [(r, t) for r, (t, _) in zip(results, views, strict=True) if r is not None]
    assert done, "the sway never disambiguated the plane"
    for r, t in done:
        assert r.model == "H" and r.parallax_deg >= 3.0
        assert np.degrees(np.linalg.norm(rotvec(r.R))) < 0.5  # the views do not rotate
        assert np.dot(r.t / np.linalg.norm(r.t), t / np.linalg.norm(t)) > 0.995


def test_a_new_reference_frame_forgets_the_old_planes():
    p1, views = plane_views(5)
    ini = Initializer(K, 3.0)
    for _t, p2 in views[:3]:
        ini.initialize(p1, p2)
    assert len(ini._normals) == 3
    ini.reset()  # the tracker's call when it takes another reference frame
    q1, other = plane_views(6)
    assert ini.initialize(q1, other[3][1]) is None  # on its own this pair is ambiguous
    assert len(ini._normals) == 1


@pytest.fixture(scope="module")
def room_c_orbit(tmp_path_factory):
    """The start of room-c's orbit: leaning over a marker on a bare square table, then leaving."""
    return render_room(room_spec("room-c", trajectory="orbit", frames=120, seed=3),
                       tmp_path_factory.mktemp("sim") / "room-c-orbit")


def test_room_c_orbit_initialises_and_calibrates_while_the_marker_is_in_view(room_c_orbit):
    src = open_source(room_c_orbit)
    calibrator = load_marker(room_c_orbit / "marker.png", marker_width_from_scene(room_c_orbit))
    assert isinstance(calibrator, MarkerCalibrator)
    system = System(src.intrinsics, Settings(threaded_mapping=False))
    try:
        run = track_sequence(((fr.t, fr.image) for fr in src), system, calibrator, src.intrinsics)
    finally:
        system.close()
    first_ok = run.states.index("ok")
    # The camera leans over the marker for about 2.5 s (75 frames) before it moves away; the
    # 3° of parallax come at frame ~60. Before the plane ambiguity was resolved, frame 115.
    assert first_ok < 70
    assert "lost" not in run.states
    # Calibrated once the marker had been out of view for a second, not at the end of the sequence.
    assert run.scale is not None and run.scale_frame < 115
    assert all(e["frame"] < 80 for e in run.scale_estimates)
    gt_t, gt = read_groundtruth(room_c_orbit / "groundtruth.txt")
    ts, metric = run.metric_poses()
    raw = metric.copy()
    raw[:, :3, 3] /= run.scale
    true = evaluate(gt_t, gt, ts, raw, align="sim3").scale
    assert abs(run.scale / true - 1) < 0.02
    assert evaluate(gt_t, gt, ts, metric, align="se3").ate.rmse < 0.01
