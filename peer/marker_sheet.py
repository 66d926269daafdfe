"""`coplanar marker`: the marker to print, at exactly its width, and whether an image will be found.

    coplanar marker marker.pdf --width 0.20 [--image IMG] [--paper a4|letter] [--seed N]

writes `marker.pdf` (the marker at exactly that width, a 100 mm check bar, the width written
under it) and `marker.png` beside it, the image itself for `coplanar peer --marker`. The PDF
holds the PNG's own pixels, so what is printed is what the peer looks for.

Without `--image` the marker is drawn: the synthetic rooms' marker texture (dense, contrasty
shapes and letters over smooth colour, no symmetry; `shared.sim.textures.marker_image`), from
`--seed`. With `--image` the image is rated first, as the peer will see it: ORB features at the
finder's working size and at the size a marker is seen from about 0.7 m, how they spread over
the image, how many repeat elsewhere in it (a tiled pattern gives ambiguous matches), and
whether the project's marker finder (`peer.marker.MarkerFinder`) finds it in rendered views
(small, tilted, blurred). An image that will not work is refused, saying why.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np

from coplanar.shared.errors import UserError
from coplanar.shared.pdf import MM, PAPERS_MM, PdfPage

MARGIN_MM = 10.0  # most printers print to within 5 mm of the edge
CHECK_BAR_MM = 100.0
# Rating (see Rating): sizes the finder works at, and what a usable image has.
RATE_WIDTH = 640  # px: the finder's largest view of the marker image
SEEN_WIDTH = 160  # px: a 20 cm marker about 0.7 m from a 525 px camera
MIN_PIXELS = 200  # the image's shorter side
MIN_FEATURES = 150
MIN_FEATURES_SEEN = 40
GRID = 4
MIN_CELLS = 8  # of GRID x GRID cells holding features
MAX_REPEATED = 0.4
REPEAT_HAMMING = 40  # ORB descriptors this close (of 256 bits) look the same
MIN_FOUND = 4  # of the finder's trial views
DEFAULT_WIDTH_PX = 640  # the drawn marker


@dataclasses.dataclass
class Rating:
    """How findable an image is (see module docstring)."""

    size: tuple[int, int]
    features: int
    features_seen: int
    cells: int  # of GRID * GRID with features
    repeated: float  # fraction of features with a look-alike elsewhere in the image
    found: int  # trial views the finder found it in
    tried: int
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        return (f"{self.size[0]}x{self.size[1]} px; ORB features {self.features} at {RATE_WIDTH} px wide, "
                f"{self.features_seen} at {SEEN_WIDTH} px; spread over {self.cells}/{GRID * GRID} cells; "
                f"repeated {self.repeated:.0%}; found in {self.found}/{self.tried} test views")


def _orb(gray: np.ndarray, n: int = 1000):
    # The finder's own settings for frames (peer.marker FRAME_FEATURES' detector).
    orb = cv2.ORB_create(nfeatures=n, scaleFactor=1.2, nlevels=8, edgeThreshold=15, fastThreshold=10)
    return orb.detectAndCompute(gray, None)


def _resized(gray: np.ndarray, width: int) -> np.ndarray:
    h, w = gray.shape
    return cv2.resize(gray, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def rate(image: np.ndarray) -> Rating:
    """Rate a marker image (BGR) for finding; `problems` says what is wrong, one clause each."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    h, w = gray.shape
    problems: list[str] = []
    if min(h, w) < MIN_PIXELS:
        problems.append(f"it is only {w}x{h} px (give at least {MIN_PIXELS} px on the shorter side)")
    if max(w, h) > 3 * min(w, h):
        problems.append(f"it is {w}x{h}, too long and thin to be seen whole and large (keep it within 3:1)")
    work = _resized(gray, RATE_WIDTH)
    kps, desc = _orb(work)
    kps_seen, _ = _orb(_resized(gray, SEEN_WIDTH))
    n, n_seen = len(kps), len(kps_seen)
    cells = 0
    repeated = 0.0
    if n:
        pts = cv2.KeyPoint.convert(kps)
        wh = np.array(work.shape[::-1], float)
        cell = np.clip((pts / wh * GRID).astype(int), 0, GRID - 1)
        counts = np.zeros((GRID, GRID), int)
        np.add.at(counts, (cell[:, 1], cell[:, 0]), 1)
        cells = int(np.sum(counts >= max(2, 0.01 * n)))
        repeated = _repeated_fraction(pts, desc, RATE_WIDTH)
    if n < MIN_FEATURES or n_seen < MIN_FEATURES_SEEN:
        problems.append(f"it has too few corners for ORB to find ({n} at {RATE_WIDTH} px wide, {n_seen} at "
                        f"{SEEN_WIDTH} px; a usable marker has at least {MIN_FEATURES} and {MIN_FEATURES_SEEN}): "
                        f"use an image with more contrasty detail")
    elif cells < MIN_CELLS:
        problems.append(f"its detail is bunched in part of it ({cells} of {GRID * GRID} cells have features, need "
                        f"{MIN_CELLS}): use an image textured all over")
    if n and repeated > MAX_REPEATED:
        problems.append(f"it repeats itself ({repeated:.0%} of its features look like others elsewhere in it, at "
                        f"most {MAX_REPEATED:.0%}), so matches are ambiguous: use an image whose parts differ "
                        f"(no tiling, few repeated letters)")
    found, tried = (0, 0) if problems else _finder_trials(image)
    if not problems and found < MIN_FOUND:
        problems.append(f"the marker finder found it in only {found} of {tried} test views (small, tilted, blurred; "
                        f"it needs {MIN_FOUND}): use an image with larger, more contrasty shapes")
    return Rating((w, h), n, n_seen, cells, repeated, found, tried, problems)


def _repeated_fraction(pts: np.ndarray, desc: np.ndarray, width: int) -> float:
    """Fraction of features whose descriptor has a look-alike more than 5 % of the width away."""
    if desc is None or len(desc) < 3:
        return 0.0
    matches = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc, desc, k=min(8, len(desc)))
    far2 = (0.05 * width) ** 2
    rep = 0
    for ms in matches:
        for m in ms:
            if m.trainIdx == m.queryIdx or m.distance > REPEAT_HAMMING:
                continue
            if np.sum((pts[m.trainIdx] - pts[m.queryIdx]) ** 2) > far2:
                rep += 1
                break
    return rep / len(desc)


def _finder_trials(image: np.ndarray) -> tuple[int, int]:
    """Views of the image lying on a desk, rendered through a 640x480 camera (sizes 100-220 px,
    tilts up to 55°, one blurred), and how many of them the project's finder finds it in, at the
    right place (corners within 5 % of its size)."""
    from coplanar.peer.marker import MarkerFinder
    from coplanar.shared.sim import textures
    from coplanar.shared.sim.planar import PlanarRenderer, PlanarTarget, look_at_target
    from coplanar.shared.sim.renderer import Camera

    marker = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    marker = cv2.resize(marker, (RATE_WIDTH, max(1, round(marker.shape[0] * RATE_WIDTH / marker.shape[1]))),
                        interpolation=cv2.INTER_AREA)
    mh, mw = marker.shape[:2]
    width_m = 0.2
    m_per_px = width_m / mw
    rng = np.random.default_rng(7)
    # The marker in the middle of a desk three times its size; the desk is drawn at a quarter of the
    # marker's resolution (drawing it full size takes seconds, and it is seen smaller anyway).
    dw, dh = 3 * mw // 32 * 32, 3 * mh // 32 * 32 + 32
    desk = cv2.resize(textures.table_top(dh // 4, dw // 4, rng, 0.25 / m_per_px), (dw, dh),
                      interpolation=cv2.INTER_LINEAR)
    ox, oy = (dw - mw) // 2, (dh - mh) // 2
    # On its sheet: the paper's white shows around a printed marker.
    pad = mw // 10
    desk[oy - pad:oy + mh + 2 * pad, ox - pad:ox + mw + pad] = 245
    desk[oy:oy + mh, ox:ox + mw] = marker
    target = PlanarTarget(desk, m_per_px, -ox * m_per_px, -oy * m_per_px)
    cam = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)
    renderer = PlanarRenderer(target, cam)
    try:
        finder = MarkerFinder(marker, width_m, cam.K, None, (cam.width, cam.height))
    except ValueError:
        return 0, 1
    centre = np.array([width_m / 2, mh * m_per_px / 2, 0.0])
    corners_m = np.array([[0, 0, 0], [width_m, 0, 0], [width_m, mh * m_per_px, 0], [0, mh * m_per_px, 0]])
    trials = [(220, 0, 0.0), (140, 0, 0.0), (100, 0, 0.0), (200, 40, 0.0), (170, 55, 0.0), (160, 20, 1.5)]
    found = 0
    for size_px, tilt_deg, blur in trials:
        dist = cam.fx * width_m / size_px
        a = math.radians(tilt_deg)
        eye = centre + dist * np.array([0.0, math.sin(a), -math.cos(a)])
        T_CB = look_at_target(centre, eye, roll=0.3)
        view = renderer.render(T_CB, blur_sigma=blur, noise_sigma=2.0, rng=rng)
        sighting = finder.detect_in(cv2.cvtColor(view, cv2.COLOR_BGR2GRAY), view)
        if sighting is None:
            continue
        Xc = corners_m @ T_CB[:3, :3].T + T_CB[:3, 3]
        truth = (Xc @ cam.K.T)[:, :2] / Xc[:, 2:3]
        if np.max(np.linalg.norm(sighting.corners - truth, axis=1)) < 0.05 * size_px:
            found += 1
    return found, len(trials)


def drawn_marker(seed: int) -> np.ndarray:
    """The default marker: the synthetic rooms' marker texture, 4:3, from `seed`."""
    from coplanar.shared.sim.textures import marker_image

    return marker_image(np.random.default_rng(seed), DEFAULT_WIDTH_PX, DEFAULT_WIDTH_PX * 3 // 4)


# ---------------------------------------------------------------------------- the sheet

def _text_mm(n_lines: int) -> tuple[float, float]:
    """Room above the image (the title) and under it (the lines, the check bar and its label)."""
    return 8.0, 5.0 * n_lines + 20.0


def widest_mm(aspect: float, n_lines: int, paper: str) -> float:
    """The widest image of this aspect (height / width) that fits on the paper, either way round."""
    over, under = _text_mm(n_lines)
    pw, ph = PAPERS_MM[paper]
    return max(min(a - 2 * MARGIN_MM, (b - 2 * MARGIN_MM - over - under) / aspect) for a, b in ((pw, ph), (ph, pw)))


def page_for(width_mm: float, aspect: float, n_lines: int, paper: str, what: str) -> tuple[float, float]:
    """(width, height) mm of the page, portrait or else landscape, that holds an image of this width and
    aspect (height / width) with its text; a UserError where neither does."""
    over_mm, under_mm = _text_mm(n_lines)
    pw, ph = PAPERS_MM[paper]
    for page_w, page_h in ((pw, ph), (ph, pw)):
        if width_mm <= page_w - 2 * MARGIN_MM and width_mm * aspect + over_mm + under_mm <= page_h - 2 * MARGIN_MM:
            return page_w, page_h
    raise UserError(f"{what} {width_mm:.1f} mm wide does not fit on {paper.upper()} paper (with this image's shape "
                    f"at most {math.floor(widest_mm(aspect, n_lines, paper))} mm); choose a smaller width")


def write_sheet(path: Path, pixels_rgb: np.ndarray, width_mm: float, paper: str, lines: list[str],
                what: str) -> None:
    """A page with the image at exactly `width_mm`, `lines` of text under it and the 100 mm check bar;
    portrait, or landscape where only that fits; a UserError where neither does."""
    h_px, w_px = pixels_rgb.shape[:2]
    height_mm = width_mm * h_px / w_px
    over_mm, _ = _text_mm(len(lines))
    page_w, page_h = page_for(width_mm, h_px / w_px, len(lines), paper, what)
    page = PdfPage(page_w * MM, page_h * MM)
    x = (page_w - width_mm) / 2
    top = page_h - MARGIN_MM
    page.text(x * MM, (top - 4) * MM, 10, "Print at 100 % (actual size), not 'fit to page'; then measure the bar.")
    y_img = top - over_mm - height_mm
    page.image(pixels_rgb, x * MM, y_img * MM, width_mm * MM, height_mm * MM)
    y = y_img - 5
    for line in lines:
        page.text(x * MM, y * MM, 9, line)
        y -= 5
    # The check bar: exactly CHECK_BAR_MM long, ticks every 10 mm under it.
    y -= 4
    page.rect(x * MM, y * MM, CHECK_BAR_MM * MM, 3 * MM, 0.0)
    for k in range(0, int(CHECK_BAR_MM) + 1, 10):
        tick = 3.0 if k % 50 == 0 else 1.5
        page.line((x + k) * MM, y * MM, (x + k) * MM, (y - tick) * MM, width=0.4)
    page.text(x * MM, (y - 8) * MM, 9, f"This bar is {CHECK_BAR_MM:.0f} mm long. If it is not, the printer "
                                       f"scaled the page: print again at 100 %.")
    page.save(path)


def write_board_sheet(path: Path, board, paper: str) -> None:
    """A calibration board (peer.calibrate.Board) at its exact square size. The page's white is the
    quiet zone around the squares that the detectors need (keep 1 cm of it when cutting)."""
    px_per_square = 100
    gray, m_per_px, _, _ = board.texture(px_per_square, margin_squares=0.0)
    width_mm = gray.shape[1] * m_per_px * 1000
    lines = [f"{board}: squares {board.square_m * 1000:.1f} mm"
             + (f", markers {board.marker_m * 1000:.1f} mm" if board.kind == "charuco" else ""),
             f"coplanar calibrate --source SRC --board {board} --out camera.yaml"]
    squares_x = board.squares[0]
    largest = widest_mm(gray.shape[0] / gray.shape[1], len(lines), paper) / squares_x
    if width_mm > squares_x * largest:
        raise UserError(f"the {board} board ({squares_x} squares of {board.square_m * 1000:.1f} mm across) does not "
                        f"fit on {paper.upper()} paper; choose squares of at most {math.floor(largest * 10) / 10} mm "
                        f"(SQUARE_M {math.floor(largest * 10) / 10000:g})")
    write_sheet(Path(path), np.dstack([gray] * 3), width_mm, paper, lines, f"the {board} board")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, help="the PDF to write; the marker image goes beside it as OUT.png")
    parser.add_argument("--width", type=float, required=True, help="printed marker width in metres (e.g. 0.20)")
    parser.add_argument("--image", type=Path, help="your own image to print (rated first; refused if it will not "
                                                   "be found); default: a drawn marker")
    parser.add_argument("--paper", choices=sorted(PAPERS_MM), default="a4", help="paper size (default a4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the drawn marker (default 0)")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix.lower() != ".pdf":
        raise UserError(f"{out} should be a .pdf file (the marker image goes beside it as {out.stem}.png)")
    if not (math.isfinite(args.width) and 0.03 <= args.width <= 1.0):
        raise UserError(f"--width {args.width} is not a marker width in metres between 0.03 and 1 (e.g. 0.20)")
    if args.image is None:
        image = drawn_marker(args.seed)
        source = f"drawn (seed {args.seed})"
    else:
        image = _read_image(Path(args.image))
        source = str(args.image)
    width_mm = args.width * 1000
    lines = [f"marker width {width_mm:.1f} mm: coplanar peer --marker {out.stem}.png --marker-width {args.width:g}"]
    page_for(width_mm, image.shape[0] / image.shape[1], len(lines), args.paper, "a marker")  # before the rating
    rating = rate(image)
    print(f"marker {source}: {rating.summary()}")
    if not rating.ok:
        raise UserError(f"image {args.image or source} will not work as a marker: " + "; ".join(rating.problems))
    out.parent.mkdir(parents=True, exist_ok=True)
    write_sheet(out, cv2.cvtColor(image, cv2.COLOR_BGR2RGB), width_mm, args.paper, lines, "a marker")
    png = out.with_suffix(".png")
    if not cv2.imwrite(str(png), image):
        raise UserError(f"cannot write {png}; choose a writable folder")
    print(f"wrote {out} (print at 100 %: the marker is {width_mm:.1f} mm wide, the check bar 100 mm) and {png} "
          f"(for --marker)")
    return 0


def _read_image(path: Path) -> np.ndarray:
    if not path.is_file():
        raise UserError(f"image {path} does not exist; give a PNG or JPEG with --image")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise UserError(f"image {path} is not a readable image; give a PNG or JPEG with --image")
    if raw.dtype != np.uint8:
        raw = cv2.convertScaleAbs(raw, alpha=255.0 / max(float(raw.max()), 1.0))
    if raw.ndim == 2:
        return cv2.cvtColor(raw, cv2.COLOR_GRAY2BGR)
    if raw.shape[2] == 4:
        # Transparent parts print as paper: white.
        alpha = raw[:, :, 3:4].astype(np.float32) / 255.0
        return (raw[:, :, :3] * alpha + 255 * (1 - alpha)).astype(np.uint8)
    return raw[:, :, :3]
