"""Marker scale calibration on a rendered marker view, against the depth maps' truth."""

import json

import cv2
import numpy as np
import pytest

from coplanar.peer.calibration import MarkerCalibrator
from coplanar.peer.slam import Settings, System
from coplanar.shared.datasets import open_source
from coplanar.shared.sim import render_room, room_spec


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    """Track the start of an orbit (the marker is in view) and keep the last tracked frames."""
    out = render_room(room_spec("room-a", trajectory="orbit", frames=45, seed=1),
                      tmp_path_factory.mktemp("sim") / "orbit")
    src = open_source(out)
    system = System(src.intrinsics, Settings(threaded_mapping=False))
    kept = []
    try:
        for fr in src:
            r = system.track(fr.image, fr.t)
            if r.state == "ok" and fr.index >= 30:
                kept.append((fr, r))
    finally:
        system.close()
    scene = json.loads((out / "scene.json").read_text())
    marker = cv2.imread(str(out / scene["marker"]["image"]))
    return {"frames": kept[-12::3], "intrinsics": src.intrinsics, "marker": marker,
            "width": scene["marker"]["width_m"], "K": system.K}


def true_scale(fr, r, K):
    """Metres per SLAM unit from the rendered depth at the tracked keypoints."""
    T_CS = np.linalg.inv(r.T_SC)
    z = (r.points_S @ T_CS[:3, :3].T + T_CS[:3, 3])[:, 2]
    uv = np.round(r.keypoints).astype(int)
    d = fr.depth[uv[:, 1].clip(0, fr.depth.shape[0] - 1), uv[:, 0].clip(0, fr.depth.shape[1] - 1)]
    ok = (d > 0) & (z > 0)
    return float(np.median(d[ok] / z[ok]))


def test_robust_scale_within_two_percent(tracked):
    assert tracked["frames"], "no tracked frames with a mature map"
    cal = MarkerCalibrator(tracked["marker"], tracked["width"])
    errors = []
    for fr, r in tracked["frames"]:
        est = cal.estimate(fr.image, r, tracked["intrinsics"])
        assert est.robust is not None and est.n_pairs >= 15 and est.n_inliers >= 25
        assert est.value == est.robust
        assert est.paper is None or est.paper > 0
        errors.append(est.robust / true_scale(fr, r, tracked["K"]) - 1)
    assert np.max(np.abs(errors)) < 0.02, errors


def test_any_resolution_of_the_marker_image_gives_the_same_scale(tracked):
    fr, r = tracked["frames"][-1]
    big = cv2.resize(tracked["marker"], None, fx=2.0, fy=2.0, interpolation=cv2.INTER_CUBIC)
    a = MarkerCalibrator(tracked["marker"], tracked["width"]).estimate(fr.image, r, tracked["intrinsics"])
    b = MarkerCalibrator(big, tracked["width"]).estimate(fr.image, r, tracked["intrinsics"])
    assert abs(b.robust / a.robust - 1) < 0.01


def test_without_the_marker_in_view_there_is_no_robust_estimate(tracked):
    fr, r = tracked["frames"][-1]
    other = np.random.default_rng(0).integers(0, 255, (300, 400, 3), dtype=np.uint8)
    other = cv2.GaussianBlur(other, (5, 5), 0)
    est = MarkerCalibrator(other, 0.2).estimate(fr.image, r, tracked["intrinsics"])
    assert est.robust is None


def test_bad_marker_inputs_are_rejected():
    with pytest.raises(ValueError, match="features"):
        MarkerCalibrator(np.full((100, 100, 3), 90, np.uint8), 0.2)
    with pytest.raises(ValueError, match="width"):
        MarkerCalibrator(np.zeros((10, 10, 3), np.uint8), -1.0)
    with pytest.raises(ValueError, match="empty"):
        MarkerCalibrator(np.zeros((0, 0, 3), np.uint8), 0.2)


def test_the_camera_path_scale_fit_recovers_a_similarity_despite_outliers():
    """The fallback for markers with too few map points on them: where the camera was, in metres
    (marker pose) and in SLAM units (tracking), related by one similarity."""
    from coplanar.peer.calibration import _fit_similarity_scale
    from coplanar.shared.geometry import rotation_about

    rng = np.random.default_rng(4)
    C_M = rng.normal(0.0, 0.06, (60, 3)) + np.array([0.1, -0.2, 0.5])  # a lean over the marker: cm
    R = rotation_about(np.array([0.3, 1.0, -0.2]), 1.1)
    C_S = 3.7 * C_M @ R.T + np.array([2.0, 0.5, -1.0]) + rng.normal(0.0, 0.002, (60, 3))
    C_S[:5] += rng.normal(0.0, 0.3, (5, 3))  # tracking glitches
    s, used = _fit_similarity_scale(C_M, C_S)
    assert s == pytest.approx(3.7, rel=0.01) and 50 <= used <= 56


def test_the_depth_along_rays_scale_is_within_half_a_percent_on_rendered_views(tracked):
    """The estimate the scale is taken from (`depth_ray_scale`), on a marker the finder found,
    against the rendered depth at the same keypoints: tighter than the similarity's 2 %."""
    from coplanar.peer.calibration import depth_ray_scale
    from coplanar.peer.marker import MarkerFinder

    intr = tracked["intrinsics"]
    cal = MarkerCalibrator(tracked["marker"], tracked["width"])
    errors = []
    for fr, r in tracked["frames"]:
        finder = MarkerFinder(cal.image, cal.width_m, tracked["K"], intr.dist, (intr.width, intr.height))
        sighting = finder.find(fr.image)
        assert sighting is not None, f"the marker was not found in frame {fr.index}"
        got = depth_ray_scale(sighting.H, sighting.T_CM, r, tracked["K"], cal.width_px, cal.height_px)
        assert got is not None
        scale, agree, on = got
        assert agree.sum() >= 12 and on.sum() <= agree.sum()
        errors.append(scale / true_scale(fr, r, tracked["K"]) - 1)
    assert np.max(np.abs(errors)) < 0.005, errors


def test_the_depth_along_rays_scale_ignores_points_off_the_marker_plane():
    """A synthetic view: a plane 0.8 m away seen at 50°, its points in a map 2.5x smaller and
    moved rigidly, a box standing on it beside the marker. The scale is exact; the box's points
    do not agree."""
    from types import SimpleNamespace

    from coplanar.peer.calibration import depth_ray_scale

    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    rot, _ = cv2.Rodrigues(np.array([np.radians(50.0), 0.0, 0.0]))
    T_CM = np.eye(4)
    T_CM[:3, :3], T_CM[:3, 3] = rot, [-0.1, -0.08, 0.8]  # marker 0.2 x 0.15 m, its corner here
    rng = np.random.default_rng(3)
    on_plane = np.c_[rng.uniform(-0.08, 0.28, 60), rng.uniform(-0.06, 0.21, 60), np.zeros(60)]  # marker, table by it
    box = np.c_[rng.uniform(0.21, 0.27, 15), rng.uniform(0.0, 0.15, 15), -rng.uniform(0.05, 0.08, 15)]  # a box
    X_M = np.vstack([on_plane, box])
    X_C = X_M @ T_CM[:3, :3].T + T_CM[:3, 3]
    uv = X_C[:, :2] / X_C[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    scale = 2.5  # metres per SLAM unit
    T_SC = np.eye(4)
    T_SC[:3, :3], _ = cv2.Rodrigues(np.array([0.2, -0.4, 0.1]))
    T_SC[:3, 3] = [0.3, -1.0, 2.0]
    P_S = (X_C / scale) @ T_SC[:3, :3].T + T_SC[:3, 3]  # the camera at T_SC, in SLAM units
    r = SimpleNamespace(keypoints=uv, points_S=P_S, T_SC=T_SC)
    marker_px = (400, 300)  # 0.2 x 0.15 m at 2000 px per metre
    H = K @ np.c_[T_CM[:3, :2], T_CM[:3, 3]] @ np.diag([0.2 / 400, 0.15 / 300, 1.0])
    got = depth_ray_scale(H, T_CM, r, K, *marker_px)
    assert got is not None
    s, agree, _ = got
    assert abs(s / scale - 1) < 1e-9
    assert agree[:60].all() and not agree[60:].any()
