"""`coplanar marker` (and `coplanar calibrate --print`): sheets that print at exactly the asked size.

Each PDF is rasterised by poppler's `pdftoppm` at a known DPI and measured in its pixels: the
marker must be the asked width within 0.5 %, the check bar 100 mm, a board's squares their
size. The PNG beside the PDF must be exactly the image the PDF holds. A user's image is rated:
a flat grey one and a tiled one are refused with the reason; a photo is accepted.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from coplanar.peer.marker_sheet import drawn_marker, rate
from coplanar.shared.sim import textures

ROOT = Path(__file__).resolve().parents[1]
DPI = 300
MM_PX = DPI / 25.4

pytestmark = pytest.mark.timeout(120)


def coplanar(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "coplanar", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=90)


def raster(pdf: Path) -> np.ndarray:
    """The page at DPI, gray (as PGM: pdftoppm's PNG encoding takes 30 times longer)."""
    if shutil.which("pdftoppm") is None:
        pytest.fail("poppler's pdftoppm is needed (apt-get install -y poppler-utils; .ci/run installs it)")
    prefix = pdf.with_suffix("")
    subprocess.run(["pdftoppm", "-r", str(DPI), "-gray", "-singlefile", str(pdf), str(prefix) + "_r"],
                   check=True, timeout=60)
    page = cv2.imread(str(prefix) + "_r.pgm", cv2.IMREAD_GRAYSCALE)
    assert page is not None
    return page


def components(mask: np.ndarray) -> list[tuple[int, int, int, int, int]]:
    """(x, y, w, h, area) of the connected parts of a mask, largest first."""
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    return sorted((tuple(int(v) for v in s) for s in stats[1:n]), key=lambda s: -s[4])


def marker_box(page: np.ndarray) -> tuple[int, int, int, int]:
    """The marker: the largest non-white part of the page (small gaps inside it closed)."""
    ink = cv2.morphologyEx((page < 250).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    x, y, w, h, _ = components(ink)[0]
    return x, y, w, h


def check_bar_mm(page: np.ndarray) -> float:
    """Length of the black bar (with its ticks): the widest black part that is long and thin."""
    bars = [c for c in components(page < 128) if c[2] > 10 * c[3]]
    assert bars, "no check bar on the page"
    return max(bars, key=lambda c: c[2])[2] / MM_PX


def test_the_drawn_marker_prints_at_the_asked_width_with_a_true_check_bar(tmp_path):
    pdf = tmp_path / "sheet" / "marker.pdf"
    r = coplanar("marker", str(pdf), "--width", "0.2")
    assert r.returncode == 0, r.stderr
    assert "found in 6/6 test views" in r.stdout, r.stdout
    png = pdf.with_suffix(".png")
    image = cv2.imread(str(png))
    assert np.array_equal(image, drawn_marker(0)), "OUT.png is not the drawn marker"
    page = raster(pdf)
    x, y, w, h = marker_box(page)
    width_mm, height_mm = w / MM_PX, h / MM_PX
    bar = check_bar_mm(page)
    print(f"\nmarker 0.2 m on A4 at {DPI} dpi: {width_mm:.2f} mm wide ({width_mm / 200 - 1:+.3%}), "
          f"{height_mm:.2f} mm high; check bar {bar:.2f} mm")
    assert width_mm == pytest.approx(200.0, rel=0.005)
    assert height_mm == pytest.approx(150.0, rel=0.005)
    assert bar == pytest.approx(100.0, rel=0.005)
    # The printed marker is the PNG: scaled down to the PNG's size they correlate.
    printed = cv2.resize(page[y:y + h, x:x + w], (image.shape[1], image.shape[0]), interpolation=cv2.INTER_AREA)
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    assert np.corrcoef(printed.ravel().astype(float), gray.ravel().astype(float))[0, 1] > 0.9
    text = subprocess.run(["pdftotext", str(pdf), "-"], capture_output=True, text=True, check=True).stdout
    assert "marker width 200.0 mm" in text and "--marker-width 0.2" in text and "100 mm" in text


def test_another_width_on_letter_paper(tmp_path):
    pdf = tmp_path / "m.pdf"
    r = coplanar("marker", str(pdf), "--width", "0.15", "--paper", "letter", "--seed", "3")
    assert r.returncode == 0, r.stderr
    page = raster(pdf)
    assert sorted(page.shape) == sorted((round(11 * DPI), round(8.5 * DPI)))
    _, _, w, _ = marker_box(page)
    assert w / MM_PX == pytest.approx(150.0, rel=0.005)
    assert check_bar_mm(page) == pytest.approx(100.0, rel=0.005)


def test_a_flat_grey_image_is_refused_with_the_reason_and_nothing_is_written(tmp_path):
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((480, 640, 3), 128, np.uint8))
    pdf = tmp_path / "out.pdf"
    r = coplanar("marker", str(pdf), "--width", "0.2", "--image", str(grey))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"image {grey} will not work as a marker: it has too few corners for ORB to find (0 at" in r.stderr
    assert not pdf.exists() and not pdf.with_suffix(".png").exists()


def test_ratings_refuse_repetition_and_bunched_detail_and_accept_a_photo(tmp_path):
    rng = np.random.default_rng(5)
    tiled = rate(np.tile(textures.marker_image(rng, 80, 60), (8, 8, 1)))
    assert not tiled.ok and "repeats itself" in tiled.problems[0], tiled.problems
    corner = np.full((480, 640, 3), 235, np.uint8)
    corner[:160, :200] = textures.marker_image(rng, 200, 160)
    bunched = rate(corner)
    assert not bunched.ok and "bunched in part of it" in bunched.problems[0], bunched.problems
    # A user's photo (the sim's): rated, accepted, printed as it is.
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), textures.photo_image(np.random.default_rng(3), 800, 600))
    pdf = tmp_path / "photo_marker.pdf"
    r = coplanar("marker", str(pdf), "--width", "0.18", "--image", str(photo))
    assert r.returncode == 0, r.stderr
    assert "found in" in r.stdout and "test views" in r.stdout
    assert np.array_equal(cv2.imread(str(pdf.with_suffix(".png"))), cv2.imread(str(photo)))
    _, _, w, _ = marker_box(raster(pdf))
    assert w / MM_PX == pytest.approx(180.0, rel=0.005)


def test_a_marker_wider_than_the_paper_is_one_sentence(tmp_path):
    r = coplanar("marker", str(tmp_path / "big.pdf"), "--width", "0.3")
    assert r.returncode == 2 and "does not fit on A4 paper" in r.stderr and "choose a smaller width" in r.stderr
    assert not (tmp_path / "big.pdf").exists()


def test_a_printed_chessboard_has_its_squares_true_and_is_found(tmp_path):
    pdf = tmp_path / "board.pdf"
    r = coplanar("calibrate", "--board", "chessboard:9x6:0.02", "--print", str(pdf))
    assert r.returncode == 0, r.stderr
    page = raster(pdf)
    ok, corners = cv2.findChessboardCorners(page, (9, 6))
    assert ok, "the printed board is not found as a 9x6 chessboard"
    grid = corners.reshape(6, 9, 2)
    across = np.linalg.norm(grid[:, -1] - grid[:, 0], axis=1).mean() / 8 / MM_PX
    down = np.linalg.norm(grid[-1] - grid[0], axis=1).mean() / 5 / MM_PX
    print(f"\nprinted chessboard squares {across:.3f} x {down:.3f} mm (20 mm asked)")
    assert across == pytest.approx(20.0, rel=0.005) and down == pytest.approx(20.0, rel=0.005)
    assert check_bar_mm(page) == pytest.approx(100.0, rel=0.005)
    # The usual 25 mm squares do not fit on A4 with the bar and the text: it says what does.
    r = coplanar("calibrate", "--board", "chessboard:9x6:0.025", "--print", str(tmp_path / "big.pdf"))
    assert r.returncode == 2 and "does not fit on A4 paper; choose squares of at most" in r.stderr
