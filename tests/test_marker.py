"""Finding and tracking the marker (issue 15): size and angle limits, blur and noise, tracking
past where detection fails, the marker-anchored start, and the reasons a peer gives."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from coplanar.peer.calibration import MarkerCalibrator, MarkerScale
from coplanar.peer.marker import MIN_MATCHES, MarkerFinder
from coplanar.peer.slam import Settings, System
from coplanar.shared.datasets import open_source, read_groundtruth
from coplanar.shared.sim import SequenceRenderer, random_room, render_room, room_spec
from coplanar.shared.sim.trajectories import look_at


@pytest.fixture(scope="module")
def room():
    seq = SequenceRenderer(room_spec("room-b", frames=2))
    finder = MarkerFinder(seq.scene.marker, seq.spec.marker_width, seq.camera.K)
    return seq, finder


def view(seq, size_px: float, angle_deg: float, azimuth_deg: float = 20.0):
    """A rendered frame with the marker about `size_px` (√area) big, `angle_deg` from frontal."""
    spec, scene = seq.spec, seq.scene
    mc = scene.T_world_marker[:3, 3]
    mw = spec.marker_width
    area = mw * mw * scene.marker.shape[0] / scene.marker.shape[1] * math.cos(math.radians(angle_deg))
    d = seq.camera.fx * math.sqrt(area) / size_px
    a, z = math.radians(azimuth_deg), math.radians(angle_deg)
    C = mc + d * np.array([math.sin(z) * math.cos(a), math.sin(z) * math.sin(a), math.cos(z)])
    T = look_at(C[None], mc[None] + np.array([[1e-4, 1e-4, 0.0]]), np.zeros(1))[0]
    image, _ = seq.renderer.render(T)
    return image, T


def true_corners(seq, T):
    Xc = (seq.scene.marker_corners - T[:3, 3]) @ T[:3, :3]
    return (Xc @ seq.camera.K.T)[:, :2] / Xc[:, 2:3]


@pytest.mark.parametrize("size, angle", [(85, 0), (85, 58), (150, 45), (300, 60)])
def test_found_down_to_80_px_and_up_to_60_degrees(room, size, angle):
    seq, finder = room
    image, T = view(seq, size, angle)
    finder.last = None
    s = finder.find(image)
    assert s is not None, f"not found at {size} px, {angle}°"
    assert not s.tracked
    assert np.abs(s.corners - true_corners(seq, T)).max() < 1.5
    c = true_corners(seq, T)
    true_size = math.sqrt(0.5 * abs(np.dot(c[:, 0], np.roll(c[:, 1], -1)) - np.dot(np.roll(c[:, 0], -1), c[:, 1])))
    assert s.size_px == pytest.approx(true_size, rel=0.02)
    assert s.angle_deg == pytest.approx(angle, abs=3.0)  # a near-frontal tilt is the least certain
    # The metric pose: the marker centre's distance from the camera.
    centre = seq.scene.T_world_marker[:3, 3]
    assert s.distance_m == pytest.approx(np.linalg.norm(T[:3, 3] - centre), rel=0.01)


def test_found_under_motion_blur_noise_and_an_exposure_step(room):
    seq, finder = room
    image, T = view(seq, 120, 45)
    kernel = np.zeros((9, 9), np.float32)
    cv2.line(kernel, (0, 4), (8, 4), 1.0)
    blurred = cv2.filter2D(image, -1, kernel / kernel.sum())
    rng = np.random.default_rng(0)
    noisy = np.clip(blurred.astype(np.float32) * 0.7 + rng.normal(0, 4.0, image.shape) + 0.5, 0, 255).astype(np.uint8)
    finder.last = None
    s = finder.find(noisy)
    assert s is not None
    assert np.abs(s.corners - true_corners(seq, T)).max() < 2.5


def test_not_found_where_it_is_not(room):
    seq, finder = room
    image, _ = view(seq, 120, 30)
    # The same frame with the marker painted over by the table's colour around it.
    corners = true_corners(seq, view(seq, 120, 30)[1])
    covered = image.copy()
    cv2.fillConvexPoly(covered, np.round(corners).astype(np.int32), tuple(int(x) for x in np.median(image, (0, 1))))
    finder.last = None
    assert finder.find(covered) is None
    assert finder.find(np.full_like(image, 128)) is None


def test_tracking_keeps_the_marker_after_a_fresh_detection_fails(room):
    """Backing off from 150 px to 55 px: detection alone loses it below ~80 px, tracking keeps it."""
    seq, finder = room
    finder.last = None
    sizes = np.linspace(150, 55, 12)
    kept = []
    for size in sizes:
        image, T = view(seq, float(size), 50.0)
        s = finder.find(image)
        kept.append(s is not None and np.abs(s.corners - true_corners(seq, T)).max() < 2.0)
    assert all(kept)
    assert finder.last.tracked and finder.last.size_px < 60
    fresh = MarkerFinder(seq.scene.marker, seq.spec.marker_width, seq.camera.K)
    assert fresh.find(view(seq, 55.0, 50.0)[0]) is None


def test_a_metric_pose_predicts_the_marker_where_a_fresh_detection_fails(room):
    """Once the map is metric and the marker's corners are known in it, a frame's pose (here 1 cm
    and half a degree off, as a SLAM pose may be) says where the marker is: ECC from there finds
    it at 55 px, where a fresh detection does not, and no detection runs."""
    from coplanar.shared.geometry import rotation_about

    seq, finder = room
    image, T = view(seq, 55.0, 50.0)
    off = T.copy()
    off[:3, :3] = rotation_about(np.array([0.3, 1.0, 0.2]), math.radians(0.5)) @ T[:3, :3]
    off[:3, 3] += np.array([0.01, -0.005, 0.004])
    H = finder.predict(seq.scene.marker_corners, off)
    finder.last = None
    detections = finder.detections
    s = finder.find(image, detect=False, predicted=H)
    assert s is not None and s.tracked and finder.detections == detections
    assert np.abs(s.corners - true_corners(seq, T)).max() < 2.0
    # A pose that puts the marker behind the camera predicts nothing.
    behind = T.copy()
    behind[:3, :3] = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    assert finder.predict(seq.scene.marker_corners, behind) is None


def test_fresh_detections_back_off_while_they_find_nothing_and_resume_when_seen(room):
    """Every third frame while the marker is out of view, a third as often after ten misses in a
    row (a failed detection costs ~100 ms), and back to every third once it is seen again."""
    from coplanar.peer.marker import DETECT_BACKOFF_FACTOR, DETECT_BACKOFF_MISSES

    seq, _ = room
    finder = MarkerFinder(seq.scene.marker, seq.spec.marker_width, seq.camera.K)
    blank = np.full((480, 640, 3), 128, np.uint8)
    tried = [i for i in range(90) if finder.detect_due(i, 3) and finder.find(blank) is None]
    assert tried[:DETECT_BACKOFF_MISSES] == list(range(0, 3 * DETECT_BACKOFF_MISSES, 3))
    later = tried[DETECT_BACKOFF_MISSES:]
    assert later and all(b - a == 3 * DETECT_BACKOFF_FACTOR for a, b in zip(later, later[1:], strict=False))
    image, _ = view(seq, 150.0, 30.0)
    assert finder.find(image) is not None and finder.misses == 0 and finder.detect_due(3, 3)


@pytest.fixture(scope="module")
def close_up(tmp_path_factory):
    """A randomized look-at-the-marker-first room (a seed of the suite's tuning half)."""
    spec = random_room(1002, trajectory="marker-first", frames=40)
    return render_room(spec, tmp_path_factory.mktemp("closeup") / "room")


def test_the_map_starts_from_the_marker_on_the_first_frame_in_metres(close_up):
    import json

    scene = json.loads((close_up / "scene.json").read_text())
    src = open_source(close_up, with_depth=False)
    frames = list(src)
    cal = MarkerCalibrator(cv2.imread(str(close_up / "marker.png")), scene["marker"]["width_m"])
    scale = MarkerScale(cal, src.intrinsics)
    system = System(src.intrinsics, Settings(threaded_mapping=False))
    try:
        results = [scale.track(system, i, fr.image, fr.t)[0] for i, fr in enumerate(frames)]
    finally:
        system.close()
    assert results[0].state == "ok" and results[0].scaled and scale.anchored_frame == 0
    assert all(r.state == "ok" for r in results)
    # Metric from frame 1 on: camera motion relative to the first frame matches the truth in metres.
    _, gt = read_groundtruth(close_up / "groundtruth.txt")
    G0inv = np.linalg.inv(gt[0])
    err = [np.linalg.norm(r.T_SC[:3, 3] - (G0inv @ gt[i])[:3, 3]) for i, r in enumerate(results)]
    travelled = [np.linalg.norm((G0inv @ gt[i])[:3, 3]) for i in range(len(results))]
    assert max(err) < 0.01, (max(err), max(travelled))
    # The marker's plane (the table) is known in S from the first frame.
    assert scale.plane is not None
    n_true = (G0inv[:3, :3] @ np.array([0.0, 0.0, 1.0]))
    assert math.degrees(math.acos(abs(float(scale.plane.normal @ n_true)))) < 1.0


def test_reasons_say_what_to_do(room):
    seq, _ = room
    finder = MarkerFinder(seq.scene.marker, seq.spec.marker_width, seq.camera.K)
    assert "not seen yet" in finder.advice(seq.camera.fx)
    image, _ = view(seq, 140, 66)
    assert finder.find(image) is not None and finder.best is None  # seen, but too slanted to use
    text = finder.advice(seq.camera.fx)
    assert "66°" in text or "65°" in text or "67°" in text
    assert "from above" in text
    far, _ = view(seq, 140, 30)
    finder.find(far)
    assert finder.best is not None


def _page(rng: np.random.Generator) -> np.ndarray:
    """A printed page: lines of dark 'words' on white, a white margin all round."""
    page = np.full((448, 640), 245, np.uint8)
    for y in range(50, 400, 22):
        x = 60
        while x < 560:
            w = int(rng.integers(15, 60))
            cv2.rectangle(page, (x, y), (min(x + w, 580), y + 9), int(rng.integers(20, 70)), -1)
            x += w + int(rng.integers(8, 16))
    return cv2.cvtColor(page, cv2.COLOR_GRAY2BGR)


def test_the_marker_size_of_a_page_with_a_white_margin_is_measured_free_of_the_edge_blur():
    """A page on a darker table, 90 px big, blurred as a camera blurs it: the frame's pixels at
    the page's edge mix white with the table and pull ECC's outline inwards (here 2 % small);
    `edge_free` measures the size without that band (the scale estimates take it), closer to the
    true size (here 1.2 % small: blur this strong reaches past the band)."""
    rng = np.random.default_rng(5)
    page = _page(rng)
    K = np.array([[550.0, 0, 320], [0, 550, 240], [0, 0, 1]])
    finder = MarkerFinder(page, 0.2, K)
    h, w = page.shape[:2]
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = np.float32([[280, 200], [385, 206], [380, 283], [276, 278]])  # ~90 px, a little oblique
    H_true = cv2.getPerspectiveTransform(src, dst).astype(np.float64)
    frame = np.full((480, 640), 110, np.uint8)
    frame[:] = cv2.GaussianBlur(rng.integers(80, 140, (480, 640)).astype(np.uint8), (0, 0), 3)
    warped = cv2.warpPerspective(cv2.cvtColor(page, cv2.COLOR_BGR2GRAY), H_true, (640, 480), flags=cv2.INTER_AREA)
    inside = cv2.warpPerspective(np.full((h, w), 255, np.uint8), H_true, (640, 480)) > 127
    frame[inside] = warped[inside]
    frame = cv2.GaussianBlur(frame, (0, 0), 1.4)
    true_size = math.sqrt(abs(cv2.contourArea(dst)))
    s = finder.find(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    assert s is not None
    free = finder.edge_free(s)
    err, err_free = s.size_px / true_size - 1, free.size_px / true_size - 1
    assert err < -0.01 and abs(err_free) < 0.7 * abs(err), (err, err_free)
    assert abs(free.angle_deg - s.angle_deg) < 1.0  # only the size changes
    assert finder.edge_free(free) is free  # not the last sighting: left as it is


def _isoluminant_desk(marker: np.ndarray):
    """A desk cloth the marker's own brightness at its border, in another colour (red against a
    photograph's greens), with white dots on it that draw the frame's features, and the marker
    in its middle."""
    gray = cv2.cvtColor(marker, cv2.COLOR_BGR2GRAY).astype(np.float64)
    rim = np.median(np.r_[gray[:8].ravel(), gray[-8:].ravel(), gray[:, :8].ravel(), gray[:, -8:].ravel()])
    # BGR (b, b, r) with 0.114 b + 0.587 b + 0.299 r = rim: a red whose grey is the rim's.
    b = max(0.0, (rim - 0.299 * 235.0) / 0.701)
    red = np.array([b, b, (rim - 0.701 * b) / 0.299])
    mh, mw = marker.shape[:2]
    dh, dw = 3 * mh, 3 * mw
    desk = np.empty((dh, dw, 3), np.uint8)
    desk[:] = np.clip(red, 0, 255).astype(np.uint8)
    step = mw // 3
    for y in range(step // 2, dh, step):
        for x in range(step // 2, dw, step):
            cv2.circle(desk, (x, y), step // 5, (235, 235, 235), -1, cv2.LINE_AA)
    ox, oy = (dw - mw) // 2, (dh - mh) // 2
    desk[oy:oy + mh, ox:ox + mw] = marker
    return desk, ox, oy


def test_a_marker_as_bright_as_the_cloth_it_lies_on_is_found_by_its_colour_outline():
    # Random room 2309: a soft green photograph on a red tablecloth of the same grey, its features
    # lost among the frame's (no fresh detection by them), its outline gone in grey. The outline
    # path is the one such a marker relies on: here it finds nothing in grey, and in colour finds
    # the marker to the pixel, down to 86 px and 50 degrees.
    from coplanar.shared.sim.planar import PlanarRenderer, PlanarTarget, look_at_target
    from coplanar.shared.sim.renderer import Camera
    from coplanar.shared.sim.textures import photo_image

    marker = cv2.GaussianBlur(photo_image(np.random.default_rng(2), 640, 432), (0, 0), 2.0)
    width_m = 0.27
    m_per_px = width_m / marker.shape[1]
    desk, ox, oy = _isoluminant_desk(marker)
    cam = Camera(640, 480, 480.0, 480.0, 319.5, 239.5)
    renderer = PlanarRenderer(PlanarTarget(desk, m_per_px, -ox * m_per_px, -oy * m_per_px), cam)
    h_m = marker.shape[0] * m_per_px
    centre = np.array([width_m / 2, h_m / 2, 0.0])
    corners_m = np.array([[0, 0, 0], [width_m, 0, 0], [width_m, h_m, 0], [0, h_m, 0]])
    finder = MarkerFinder(marker, width_m, cam.K)
    for dist, tilt in ((0.75, 40.0), (0.85, 30.0), (0.7, 45.0), (1.0, 50.0)):
        a = math.radians(tilt)
        T_CB = look_at_target(centre, centre + dist * np.array([0.0, math.sin(a), -math.cos(a)]), roll=0.4)
        view = renderer.render(T_CB, blur_sigma=0.8, noise_sigma=2.0)
        gray = cv2.cvtColor(view, cv2.COLOR_BGR2GRAY)
        assert finder._detect_by_outline(gray) is None  # the premise: no outline in grey
        s = finder._detect_by_outline(gray, view)
        assert s is not None, f"not found at {dist} m, {tilt}°"
        Xc = corners_m @ T_CB[:3, :3].T + T_CB[:3, 3]
        truth = (Xc @ cam.K.T)[:, :2] / Xc[:, 2:3]
        assert np.abs(s.corners - truth).max() < 1.5
        # detect_in hands the colour frame to the outline when the features fail: found either way.
        assert finder.detect_in(gray, view) is not None


def test_a_finder_matches_the_same_whatever_ran_before_it(room):
    # FLANN's LSH tables come from OpenCV's random generator: two finders of one marker, one built
    # after the generator was drawn from, match a frame's features alike.
    seq, finder = room
    image, _ = view(seq, 110, 40)
    desc = finder.orb.detectAndCompute(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), None)[1]
    cv2.randu(np.empty((1000, 1000), np.float32), 0.0, 1.0)
    other = MarkerFinder(seq.scene.marker, seq.spec.marker_width, seq.camera.K)
    a, b = finder._match(desc), other._match(desc)
    assert len(a[0]) >= MIN_MATCHES and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_an_outline_that_runs_into_lettering_beside_the_marker_is_still_its_outline(monkeypatch):
    """Random room 2606: a 0.10 m photograph with a white border, 88 px at 40° from frontal, with
    bold lettering printed against its lower edge. Its features are too few at that size; its
    border's contour runs into the lettering, so the hull's quadrilateral has one corner tens of
    pixels out and ECC does not converge from it. The corner put where the other three make a
    parallelogram is a few pixels from the truth, and ECC takes it from there."""
    import coplanar.peer.marker as marker_module

    seq = SequenceRenderer(random_room(2606, frames=300))
    frame = seq.render(0)
    finder = MarkerFinder(seq.scene.marker, seq.spec.marker_width, seq.camera.K)
    gray = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)
    T_CW = np.linalg.inv(frame.T_wc)
    Xc = seq.scene.marker_corners @ T_CW[:3, :3].T + T_CW[:3, 3]
    truth = (Xc @ seq.camera.K.T)[:, :2] / Xc[:, 2:3]
    s = finder._detect_by_outline(gray, frame.image)
    assert s is not None and s.correlation >= 0.95
    assert 80 < s.size_px < 95
    assert np.abs(s.corners - truth).max() < 1.5
    # The premise: without the corners moved, no outline of it passes.
    monkeypatch.setattr(marker_module, "_corner_variants", lambda q: [])
    assert finder._detect_by_outline(gray, frame.image) is None
