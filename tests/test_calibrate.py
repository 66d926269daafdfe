"""`coplanar calibrate` on rendered board views through a known camera (issue 13).

The board is printed (its own texture) and rendered through a pinhole camera with radial
distortion (shared/sim/planar.py: the sim's distortion remap), with optics blur and sensor
noise; the calibration must find that camera: fx, fy within 0.5 %, cx, cy within 2 px, k1
within 0.02 — in-process, and as a `coplanar calibrate` process on an image folder and on an
MJPEG stream. Blurred views and near-duplicates are rejected; too few views and a board that
was not printed true (RMS over 1 px) are one sentence and no file.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from coplanar.peer.calibrate import MIN_VIEWS, Board, ViewCollector, calibrate
from coplanar.shared.datasets import load_camera
from coplanar.shared.errors import UserError
from coplanar.shared.sim.planar import PlanarRenderer, PlanarTarget, look_at_target
from coplanar.shared.sim.renderer import Camera
from tests.mjpeg_camera import MjpegCamera, jpegs

ROOT = Path(__file__).resolve().parents[1]
CAMERA = Camera(640, 480, 520.0, 515.0, 322.5, 236.0)
K1, K2 = -0.22, 0.06
CHESS = "chessboard:9x6:0.03"

pytestmark = pytest.mark.timeout(120)


def aimed(T_CB: np.ndarray, point_B: np.ndarray, u: float, v: float) -> np.ndarray:
    """T_CB turned about the camera centre so that `point_B` appears at pixel (u, v) (ideal camera)."""
    p = (T_CB[:3, :3] @ point_B + T_CB[:3, 3])
    d = np.linalg.solve(CAMERA.K, [u, v, 1.0])
    a, b = p / np.linalg.norm(p), d / np.linalg.norm(d)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    R = np.eye(3) if s < 1e-12 else cv2.Rodrigues(axis / s * math.atan2(s, a @ b))[0]
    A = np.eye(4)
    A[:3, :3] = R
    return A @ T_CB


def board_poses(board: Board, n: int, seed: int, spread: float = 1.0, whole: bool = True) -> list[np.ndarray]:
    """Views as a person takes them: 0.35-0.6 m away, tilted up to 40° either way, rolled, the board
    centre over most of the image (corners and edges too); with `whole`, all of the board in view."""
    rng = np.random.default_rng(seed)
    centre = board.corners_m.mean(0)
    grid = [(u, v) for v in (150, 240, 330) for u in (190, 320, 450)]
    poses = []
    while len(poses) < n:
        d = rng.uniform(0.35, 0.6)
        ax, ay = np.radians(rng.uniform(-40, 40, 2))
        eye = centre + d * np.array([math.sin(ay), math.sin(ax), -math.cos(ax) * math.cos(ay)])
        T = look_at_target(centre, eye, rng.uniform(-0.4, 0.4))
        u, v = grid[len(poses) % len(grid)]
        T = aimed(T, centre, 320 + spread * (u - 320 + rng.uniform(-25, 25)),
                  240 + spread * (v - 240 + rng.uniform(-20, 20)))
        Xc = board.corners_m @ T[:3, :3].T + T[:3, 3]
        px = (Xc @ CAMERA.K.T)[:, :2] / Xc[:, 2:3]
        if not whole or (px.min() > 25 and px[:, 0].max() < CAMERA.width - 25 and px[:, 1].max() < CAMERA.height - 25):
            poses.append(T)
    return poses


def renderer_for(board: Board, texture: np.ndarray | None = None) -> PlanarRenderer:
    tex, m_per_px, x0, y0 = board.texture(64)
    return PlanarRenderer(PlanarTarget(tex if texture is None else texture, m_per_px, x0, y0), CAMERA, K1, K2)


def render(board: Board, poses, seed: int, blur: float = 0.7, texture=None) -> list[np.ndarray]:
    r = renderer_for(board, texture)
    rng = np.random.default_rng(seed)
    return [r.render(T, blur_sigma=blur, noise_sigma=2.0, rng=rng) for T in poses]


@pytest.fixture(scope="module")
def chess_views():
    """20 distinct views, then 3 blurred ones and 3 near-duplicates of kept ones (2 mm moved)."""
    board = Board.parse(CHESS)
    poses = board_poses(board, 20, seed=1)
    views = render(board, poses, seed=2)
    views += render(board, board_poses(board, 3, seed=3), seed=4, blur=1.8)
    nudge = np.eye(4)
    nudge[0, 3] = 0.002
    views += render(board, [nudge @ T for T in poses[:3]], seed=5)
    return board, views


def errors(K: np.ndarray, dist) -> dict:
    """A calibration against the rendering camera: relative focal errors, pixel centre errors, k1."""
    return {"fx": abs(K[0, 0] / CAMERA.fx - 1), "fy": abs(K[1, 1] / CAMERA.fy - 1), "cx": abs(K[0, 2] - CAMERA.cx),
            "cy": abs(K[1, 2] - CAMERA.cy), "k1": abs(dist[0] - K1)}


def assert_close(err: dict) -> None:
    assert err["fx"] < 0.005 and err["fy"] < 0.005, err
    assert err["cx"] < 2.0 and err["cy"] < 2.0, err
    assert err["k1"] < 0.02, err


def test_a_chessboard_calibration_finds_the_rendering_camera_and_rejects_blur_and_duplicates(chess_views):
    board, images = chess_views
    collector = ViewCollector(board, (640, 480))
    outcomes = [collector.offer(i, i / 30, im) for i, im in enumerate(images)]
    views = collector.finish()
    assert outcomes[20:23] == ["blurred"] * 3, outcomes
    assert outcomes[23:] == ["duplicate"] * 3, outcomes
    assert len(views) >= 18 and all(v.frame < 20 for v in views)
    cal = calibrate(board, views, (640, 480))
    err = errors(cal.K, cal.dist)
    print(f"\nchessboard: {len(views)} views, RMS {cal.rms:.3f} px; fx {err['fx']:.3%} fy {err['fy']:.3%} off, "
          f"cx {err['cx']:.2f} cy {err['cy']:.2f} px off, k1 {err['k1']:.4f} off")
    assert cal.rms < 0.3
    assert_close(err)


def test_a_charuco_board_calibrates_from_views_that_show_only_part_of_it():
    board = Board.parse("charuco:7x5:0.04:0.03:5X5_100")
    # Views spread wider than the image: the board is often partly outside it (ChArUco corners are
    # identified one by one, so part of the board is a view).
    images = render(board, board_poses(board, 14, seed=11, spread=1.6, whole=False), seed=12)
    collector = ViewCollector(board, (640, 480))
    for i, im in enumerate(images):
        collector.offer(i, 0.0, im)
    views = collector.finish()
    total = len(board.corners_m)
    assert len(views) >= MIN_VIEWS and any(len(v.ids) < total for v in views)
    cal = calibrate(board, views, (640, 480))
    err = errors(cal.K, cal.dist)
    print(f"\ncharuco: {len(views)} views ({sum(len(v.ids) < total for v in views)} partial), RMS {cal.rms:.3f} px; "
          f"fx {err['fx']:.3%} fy {err['fy']:.3%}, cx {err['cx']:.2f} cy {err['cy']:.2f} px, k1 {err['k1']:.4f}")
    assert_close(err)


def test_a_charuco_board_in_the_legacy_layout_is_found_too():
    """An even number of rows printed by OpenCV before 4.6 (or calib.io) has another layout, which
    OpenCV's detector does not report on its own: zero corners, found markers."""
    board = Board.parse("charuco:7x6:0.035:0.026:5X5_100")
    legacy = Board.parse("charuco:7x6:0.035:0.026:5X5_100")
    legacy._charuco.setLegacyPattern(True)
    tex, m_per_px, x0, y0 = legacy.texture(64)
    pose = look_at_target(board.corners_m.mean(0), board.corners_m.mean(0) + [0.05, -0.1, -0.45])
    view = PlanarRenderer(PlanarTarget(tex, m_per_px, x0, y0), CAMERA, K1, K2).render(pose, blur_sigma=0.7)
    found = board.detect(view)
    assert found is not None and len(found[1]) >= 20
    # The corners are where the legacy board's corners project (the object points are the same grid).
    assert np.allclose(board.corners_m[found[1]], legacy.corners_m[found[1]])


def _coplanar(*args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "coplanar", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def _write_folder(folder: Path, images: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True)
    for i, im in enumerate(images):
        cv2.imwrite(str(folder / f"{i:04d}.png"), im)
    return folder


def test_coplanar_calibrate_as_a_process_writes_both_yamls_a_report_and_a_coverage_picture(chess_views, tmp_path):
    board, images = chess_views
    # A frame without the board among them, as in any recording.
    blank = np.full_like(images[0], 110)
    folder = _write_folder(tmp_path / "views", [images[0], blank, *images[1:]])
    out = tmp_path / "cam" / "phone.yaml"
    r = _coplanar("calibrate", "--source", str(folder), "--board", CHESS, "--out", str(out), "--opencv")
    assert r.returncode == 0, r.stderr
    # The 3 blurred views and the 3 nudged copies at least (two random views may be alike too).
    m = re.search(r"kept (\d+) views \(rejected 3 blurred, (\d+) near-duplicate\)", r.stdout)
    assert m and int(m.group(1)) >= 18 and int(m.group(2)) >= 3, r.stdout
    orb, ocv = load_camera(out), load_camera(out.with_name("phone_opencv.yaml"))
    assert (orb.width, orb.height) == (ocv.width, ocv.height) == (640, 480)
    for k in (orb, ocv):
        assert_close(errors(k.K, k.dist))
    assert orb.fx == pytest.approx(ocv.fx, abs=1e-3) and orb.dist[1] == pytest.approx(ocv.dist[1], abs=1e-5)
    assert "coplanar calibrate --board chessboard:9x6:0.03" in out.read_text()
    report = json.loads(out.with_name("phone_report.json").read_text())
    assert report["rms_px"] < 0.3 and len(report["views"]) >= 18
    assert all(v["error_px"] < 1.0 for v in report["views"])
    assert report["outcomes"]["no_board"] == 1 and report["frames_examined"] == len(images) + 1
    # Every part of the image has corners in it: the views cover it.
    assert min(min(row) for row in report["coverage"]) > 0
    picture = cv2.imread(str(out.with_name("phone_coverage.png")))
    assert picture.shape == (480, 640, 3)
    assert np.count_nonzero(np.any(picture != 255, axis=2)) > 5000  # the corners are drawn


def test_too_few_views_is_one_sentence_and_no_file(chess_views, tmp_path):
    board, images = chess_views
    folder = _write_folder(tmp_path / "few", images[:5])
    out = tmp_path / "few.yaml"
    r = _coplanar("calibrate", "--source", str(folder), "--board", CHESS, "--out", str(out))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"only 5 sharp, distinct views of the {CHESS} board" in r.stderr and f"need {MIN_VIEWS}" in r.stderr
    assert not out.exists() and not list(tmp_path.glob("few_*"))


def test_a_board_not_printed_true_is_refused_for_its_rms(tmp_path):
    """Squares of uneven size (a printer that stretched it, a board that is not flat): the fit is
    worse than 1 px, and nothing is written."""
    board = Board.parse(CHESS)
    rng = np.random.default_rng(21)
    pps, margin = 64, 64
    cols = margin + np.concatenate([[0], np.cumsum(np.round(pps * rng.uniform(0.85, 1.15, 10)))]).astype(int)
    rows = margin + np.concatenate([[0], np.cumsum(np.round(pps * rng.uniform(0.85, 1.15, 7)))]).astype(int)
    uneven = np.full((9 * pps, 12 * pps), 255, np.uint8)
    for r in range(7):
        for c in range(10):
            if (r + c) % 2 == 0:
                uneven[rows[r]:rows[r + 1], cols[c]:cols[c + 1]] = 0
    images = render(board, board_poses(board, 14, seed=22), seed=23, texture=uneven)
    folder = _write_folder(tmp_path / "uneven", images)
    out = tmp_path / "uneven.yaml"
    r = _coplanar("calibrate", "--source", str(folder), "--board", CHESS, "--out", str(out))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "RMS reprojection error is" in r.stderr and "over 1 px, so nothing was written" in r.stderr
    assert not out.exists()


def test_a_wrong_board_size_says_to_check_the_board(chess_views, tmp_path):
    _, images = chess_views
    folder = _write_folder(tmp_path / "v", images[:2])
    r = _coplanar("calibrate", "--source", str(folder), "--board", "chessboard:8x6:0.03", "--out",
                  str(tmp_path / "x.yaml"))
    assert r.returncode == 2
    assert "board was not found in any of the 2 frames" in r.stderr and "inner corners" in r.stderr


@pytest.mark.parametrize("spec, words", [
    ("chess:9x6:0.03", "unknown board kind"),
    ("chessboard:9x6", "is not chessboard:COLSxROWS:SQUARE_M"),
    ("chessboard:9by6:0.03", "is not chessboard:COLSxROWS:SQUARE_M"),
    ("chessboard:9x6:-1", "is not chessboard:COLSxROWS:SQUARE_M"),
    ("chessboard:7x7:0.03", "ambiguous under rotation"),
    ("charuco:7x5:0.04:0.05:5X5_100", "must be smaller than its square"),
    ("charuco:7x5:0.04:0.03:6X6_7", "unknown ArUco dictionary"),
    ("charuco:20x20:0.01:0.008:4X4_50", "has 50 markers, the board needs 200"),
])
def test_board_mistakes_are_one_sentence(spec, words):
    with pytest.raises(UserError, match=words):
        Board.parse(spec)


def test_the_guidance_asks_for_what_the_views_lack(chess_views):
    board, images = chess_views
    collector = ViewCollector(board, (640, 480))
    # Only views whose board sits right of centre: the left of the image is not covered yet.
    right = [i for i, im in enumerate(images[:20]) if board.detect(im) is not None
             and board.detect(im)[0][:, 0].min() > 200]
    assert right, "no view right of centre to start from"
    for i in right:
        collector.offer(i, 0.0, images[i])
    advice = collector.advice()
    assert advice.startswith("cover the") and "left" in advice, advice
    collector.offer(99, 0.0, images[right[0]])
    assert collector.advice().startswith("move the board to a new place"), collector.advice()
    collector.offer(100, 0.0, images[20])
    assert collector.advice().startswith("hold the board still"), collector.advice()
    collector.offer(101, 0.0, np.full_like(images[0], 110))
    assert collector.advice().startswith("show the whole board")
    # With every view the image is covered and tilted enough, but the board was never near.
    full = ViewCollector(board, (640, 480))
    for i, im in enumerate(images[:20]):
        full.offer(i, 0.0, im)
    assert full.advice() == "bring the board closer: let it fill about half the view", full.advice()
    centre = board.corners_m.mean(0)
    full.offer(20, 0.0, render(board, [look_at_target(centre, centre + [0.0, 0.0, -0.28])], seed=6)[0])
    assert full.advice() == "good: keep moving and tilting the board", full.advice()


def test_coplanar_calibrate_on_a_live_stream_guides_and_stops_at_enough_views(chess_views, tmp_path):
    board, images = chess_views
    cam = MjpegCamera(jpegs(images[:20], quality=95), fps=6).start()
    out = tmp_path / "stream.yaml"
    try:
        r = _coplanar("calibrate", "--source", cam.url, "--board", CHESS, "--out", str(out), "--views", "12",
                      "--duration", "40")
    finally:
        cam.stop()
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("calibrate: kept")]
    assert lines and lines[-1].startswith("calibrate: kept 12/12 views"), r.stderr
    assert any("cover the" in ln or "tilt the board" in ln for ln in lines), r.stderr
    k = load_camera(out)
    assert_close(errors(k.K, k.dist))
    assert 3.0 <= k.fps <= 9.0  # the stream's own rate, from the frames' arrival
