"""`coplanar calibrate`: a camera's intrinsics from views of a printed board — the file `--camera` needs.

    source ─▶ board found? ─▶ sharp? ─▶ distinct? ─▶ kept views ─▶ OpenCV calibration ─▶ camera.yaml
              (chessboard      (edge      (board outline            (k1 k2 p1 p2; a view    + report,
               or ChArUco)      width)     moved ≥ 4 % of           far off the others      coverage
                                           the diagonal)            is dropped, refitted)   picture

Views are picked as they come: one is kept when the board is found in it, its edges are about
as sharp as the sharpest views seen (a blurred view moves the corners), and the board is not
where it was in a kept view (a near-duplicate adds nothing but weight). Of two near-duplicates
the sharper is kept. From a live camera or a stream it says what to do next ("cover the left
edge", "tilt the board more") until it has enough views. The result is written only when it is
good: too few views, or an RMS reprojection error over 1 px, is one sentence and no file.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import re
import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from coplanar.shared.datasets import Intrinsics, is_stream_url, open_source, write_camera_yaml
from coplanar.shared.errors import UserError
from coplanar.shared.geometry import camera_matrix

MIN_VIEWS = 8
LIVE_VIEWS = 20  # a live source stops collecting at this many views (--views)
MAX_VIEWS = 40  # a recorded one keeps at most this many (the sharpest distinct ones)
MAX_RMS_PX = 1.0
MIN_CORNERS = 8  # of a ChArUco view (a chessboard view has all of its corners or none)
# Two views are near-duplicates when the board's outline moved less than this, as a fraction of the
# image diagonal, on average over its four corners.
DUPLICATE_FRACTION = 0.04
# Edge width (px, see edge_width_px): a view is sharp enough at or below SHARP_PX, or within
# BLUR_RATIO of the sharp views' typical width (cameras differ in how sharp they are at all).
SHARP_PX = 3.0
BLUR_RATIO = 1.35
OUTLIER_RATIO = 3.0  # a view whose error is this many times the median is dropped and the fit redone
OUTLIER_MIN_PX = 0.3
MAX_EXAMINED = 400  # frames of a recorded source looked at (evenly spread)
TILTED_DEG = 20.0
GRID = 3  # coverage cells across and down
ASSUMED_FOCAL = 0.8  # of the image width: for the tilt guidance before the camera is known
GUIDANCE_EVERY_S = 2.0

CELL_NAMES = {(0, 0): "the top-left corner", (1, 0): "the top edge", (2, 0): "the top-right corner",
              (0, 1): "the left edge", (1, 1): "the centre", (2, 1): "the right edge",
              (0, 2): "the bottom-left corner", (1, 2): "the bottom edge", (2, 2): "the bottom-right corner"}
BOARD_HELP = ("chessboard:COLSxROWS:SQUARE_M (inner corners, e.g. chessboard:9x6:0.02 for 10x7 squares of "
              "20 mm) or charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT (squares, e.g. charuco:7x5:0.04:0.03:5X5_100)")


# ---------------------------------------------------------------------------- the board

@dataclasses.dataclass(frozen=True)
class Board:
    """A printed calibration board; object points in its frame B (metres, z = 0, y down the print)."""

    kind: str  # "chessboard" or "charuco"
    cols: int  # chessboard: inner corners across; charuco: squares across
    rows: int
    square_m: float
    marker_m: float = 0.0  # charuco only
    dictionary: str = ""  # charuco only, e.g. "5X5_100"

    @classmethod
    def parse(cls, spec: str) -> Board:
        parts = spec.strip().split(":")
        kind = parts[0].lower()
        forms = {"chessboard": "chessboard:COLSxROWS:SQUARE_M", "charuco": "charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT"}
        if kind not in forms:
            raise UserError(f"--board {spec!r}: unknown board kind {parts[0]!r}; give {BOARD_HELP}")
        n_sizes = 1 if kind == "chessboard" else 2
        m = re.fullmatch(r"(\d+)[xX](\d+)", parts[1]) if len(parts) == 2 + n_sizes + (kind == "charuco") else None
        sizes = _positive_numbers(parts[2:2 + n_sizes]) if m else None
        if m is None or sizes is None:
            raise UserError(f"--board {spec!r} is not {forms[kind]} with sizes in metres; give {BOARD_HELP}")
        cols, rows = int(m.group(1)), int(m.group(2))
        if kind == "chessboard":
            if min(cols, rows) < 3:
                raise UserError(f"--board {spec!r}: a chessboard needs at least 3x3 inner corners; give {BOARD_HELP}")
            if cols == rows:
                # A square grid of corners has no "first" corner: views at 90° would be numbered differently.
                raise UserError(f"--board {spec!r}: a chessboard with as many inner corners across as down is "
                                f"ambiguous under rotation; use one with different counts, e.g. 9x6")
            return cls("chessboard", cols, rows, sizes[0])
        square, marker = sizes
        if marker >= square:
            raise UserError(f"--board {spec!r}: the ChArUco marker ({marker} m) must be smaller than its square "
                            f"({square} m)")
        if min(cols, rows) < 3:
            raise UserError(f"--board {spec!r}: a ChArUco board needs at least 3x3 squares")
        name = parts[4].upper().removeprefix("DICT_")
        if not hasattr(cv2.aruco, f"DICT_{name}"):
            known = sorted(n[5:] for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)
            raise UserError(f"--board {spec!r}: unknown ArUco dictionary {parts[4]!r}; one of {', '.join(known)}")
        board = cls("charuco", cols, rows, square, marker, name)
        need = (cols * rows) // 2
        have = board._dictionary.bytesList.shape[0]
        if have < need:
            raise UserError(f"--board {spec!r}: dictionary {name} has {have} markers, the board needs {need}; "
                            f"use a larger one (e.g. {name.split('_')[0]}_1000)")
        return board

    def __str__(self) -> str:
        if self.kind == "chessboard":
            return f"chessboard:{self.cols}x{self.rows}:{self.square_m:g}"
        return f"charuco:{self.cols}x{self.rows}:{self.square_m:g}:{self.marker_m:g}:{self.dictionary}"

    @functools.cached_property
    def _dictionary(self):
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, f"DICT_{self.dictionary}"))

    @functools.cached_property
    def _charuco(self):
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, self.marker_m, self._dictionary)

    @functools.cached_property
    def _detector(self):
        return cv2.aruco.CharucoDetector(self._charuco)

    @functools.cached_property
    def corners_m(self) -> np.ndarray:
        """(N, 3) every corner the board has, in B; a detection's ids index it."""
        if self.kind == "charuco":
            return np.asarray(self._charuco.getChessboardCorners(), np.float32).reshape(-1, 3)
        c, r = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        return np.stack([c.ravel(), r.ravel(), np.zeros(c.size)], 1).astype(np.float32) * self.square_m

    @property
    def squares(self) -> tuple[int, int]:
        return (self.cols + 1, self.rows + 1) if self.kind == "chessboard" else (self.cols, self.rows)

    def detect(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(image points (N, 2), ids into `corners_m` (N,)) of the board in `gray`, or None."""
        if self.kind == "chessboard":
            # The quadrilateral detector with a global threshold is fast (5-15 ms at 640x480); where it
            # fails (uneven light, blur), the sector-based one, which fails in a few hundred ms where
            # the quadrilateral one with adaptive thresholds takes seconds.
            size = (self.cols, self.rows)
            quads = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
            ok, pts = cv2.findChessboardCorners(gray, size, flags=quads)
            if not ok:
                ok, pts = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not ok:
                return None
            pts = pts.reshape(-1, 2)
            # The refinement window: about a third of the smallest square seen, so it never reaches
            # the next corner.
            grid = pts.reshape(self.rows, self.cols, 2)
            step = min(np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
                       np.linalg.norm(np.diff(grid, axis=1), axis=2).min())
            win = int(np.clip(step / 3, 2, 11))
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
            pts = cv2.cornerSubPix(gray, pts.reshape(-1, 1, 2).astype(np.float32), (win, win), (-1, -1), crit)
            return pts.reshape(-1, 2), np.arange(self.cols * self.rows)
        corners, ids, _, marker_ids = self._detector.detectBoard(gray)
        if ids is None and marker_ids is not None and len(marker_ids) >= 4 and self.rows % 2 == 0 \
                and not self._charuco.getLegacyPattern():
            # Markers but no corners: with an even number of rows that is a board printed by OpenCV
            # before 4.6 or by calib.io (the "legacy" layout), which OpenCV does not report. Switch to it.
            self._charuco.setLegacyPattern(True)
            self._detector.setBoard(self._charuco)
            corners, ids, _, _ = self._detector.detectBoard(gray)
            if ids is None:
                self._charuco.setLegacyPattern(False)
                self._detector.setBoard(self._charuco)
        if ids is None or len(ids) < MIN_CORNERS:
            return None
        ids = ids.ravel()
        if self._charuco.checkCharucoCornersCollinear(ids):
            return None
        return corners.reshape(-1, 2).astype(np.float32), ids.astype(int)

    def texture(self, px_per_square: int, margin_squares: float = 1.0) -> tuple[np.ndarray, float, float, float]:
        """The print: (gray image, metres per pixel, x0, y0), the image's top-left edge at (x0, y0) in B;
        a white margin of `margin_squares` squares around the squares."""
        m = int(round(margin_squares * px_per_square))
        sx, sy = self.squares
        w, h = sx * px_per_square + 2 * m, sy * px_per_square + 2 * m
        m_per_px = self.square_m / px_per_square
        if self.kind == "charuco":
            image = self._charuco.generateImage((w, h), marginSize=m, borderBits=1)
            return image, m_per_px, -m * m_per_px, -m * m_per_px
        image = np.full((h, w), 255, np.uint8)
        for r in range(sy):
            for c in range(sx):
                if (r + c) % 2 == 0:
                    y, x = m + r * px_per_square, m + c * px_per_square
                    image[y:y + px_per_square, x:x + px_per_square] = 0
        # Inner corner (0, 0) lies one square in from the squares' top-left corner.
        off = m * m_per_px + self.square_m
        return image, m_per_px, -off, -off


def _positive_numbers(texts: list[str]) -> list[float] | None:
    try:
        values = [float(t) for t in texts]
    except ValueError:
        return None
    return values if all(v > 0 and math.isfinite(v) for v in values) else None


# ---------------------------------------------------------------------------- one view

@dataclasses.dataclass
class View:
    """The board in one frame."""

    frame: int
    t: float
    image_points: np.ndarray  # (N, 2)
    ids: np.ndarray  # (N,) into Board.corners_m
    edge_px: float  # how blurred (edge_width_px)
    outline: np.ndarray  # (4, 2) the board's corner extent in the image, / image diagonal
    tilt_deg: float  # board normal to optical axis, with an assumed focal length
    area_fraction: float  # of the image inside the board's outline


def edge_width_px(gray: np.ndarray, points: np.ndarray) -> float:
    """The width of the board's edges in the image, in pixels: the contrast across an edge over its
    steepest gradient (about 2 when sharp with this 3x3 Sobel, 2.5·σ more for a blur of σ px).

    Measured per edge direction (four bins), the widest counts: motion blur widens only the edges
    across the motion."""
    hull = cv2.convexHull(points.reshape(-1, 1, 2).astype(np.float32))
    x, y, w, h = cv2.boundingRect(hull)
    pad = 4
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + w + pad, gray.shape[1]), min(y + h + pad, gray.shape[0])
    crop = gray[y0:y1, x0:x1].astype(np.float32)
    mask = np.zeros(crop.shape, np.uint8)
    cv2.fillConvexPoly(mask, (hull.reshape(-1, 2) - [x0, y0]).astype(np.int32), 1)
    inside = mask.astype(bool)
    if inside.sum() < 100:
        return float("inf")
    lo, hi = np.percentile(crop[inside], [5, 95])
    contrast = hi - lo
    if contrast < 20:
        return float("inf")
    gx = cv2.Sobel(crop, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(crop, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    mag = np.hypot(gx, gy)[inside]
    ang = (np.degrees(np.arctan2(gy, gx))[inside] + 202.5) % 180.0  # bins centred on 0, 45, 90, 135
    strong = mag > 0.25 * np.percentile(mag, 99.5)
    widths = []
    for b in range(4):
        sel = strong & (ang >= 45 * b) & (ang < 45 * (b + 1))
        if sel.sum() >= max(20, 0.1 * strong.sum()):
            widths.append(contrast / max(float(np.percentile(mag[sel], 98)), 1e-6))
    return max(widths) if widths else float("inf")


def _outline(board: Board, image_points: np.ndarray, ids: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    obj = board.corners_m[ids, :2]
    H, _ = cv2.findHomography(obj, image_points, 0)
    all_m = board.corners_m[:, :2]
    (xa, ya), (xb, yb) = all_m.min(0), all_m.max(0)
    rect = np.array([[xa, ya], [xb, ya], [xb, yb], [xa, yb]], np.float64)
    px = cv2.perspectiveTransform(rect.reshape(-1, 1, 2), H).reshape(4, 2)
    return px / math.hypot(*size)


def _tilt_deg(board: Board, image_points: np.ndarray, ids: np.ndarray, size: tuple[int, int]) -> float:
    w, h = size
    f = ASSUMED_FOCAL * w
    K = camera_matrix(f, f, (w - 1) / 2, (h - 1) / 2)
    ok, rvec, _ = cv2.solvePnP(board.corners_m[ids], image_points.astype(np.float64), K, None,
                               flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return 0.0
    R, _ = cv2.Rodrigues(rvec)
    return float(np.degrees(np.arccos(min(1.0, abs(R[2, 2])))))


# ---------------------------------------------------------------------------- picking views

class ViewCollector:
    """Keeps the sharp, distinct views of the board as frames are offered; says what to do next."""

    def __init__(self, board: Board, image_size: tuple[int, int]) -> None:
        self.board = board
        self.size = image_size
        self.kept: list[View] = []
        self.edges: list[float] = []  # edge widths of every view the board was found in
        self.outcomes: Counter = Counter()
        self.examined = 0
        self.last = ""

    def offer(self, frame: int, t: float, image: np.ndarray) -> str:
        """'kept', 'replaced' (a sharper near-duplicate), 'no_board', 'blurred' or 'duplicate'."""
        self.examined += 1
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if (gray.shape[1], gray.shape[0]) != self.size:
            raise UserError(f"frame {frame} is {gray.shape[1]}x{gray.shape[0]} but the first was "
                            f"{self.size[0]}x{self.size[1]}; calibrate one camera at one size")
        found = self.board.detect(gray)
        if found is None:
            return self._outcome("no_board")
        pts, ids = found
        edge = edge_width_px(gray, pts)
        self.edges.append(edge)
        if not self._sharp(edge):
            return self._outcome("blurred")
        outline = _outline(self.board, pts, ids, self.size)
        area = cv2.contourArea((outline * math.hypot(*self.size)).astype(np.float32)) / (self.size[0] * self.size[1])
        view = View(frame, t, pts, ids, edge, outline, _tilt_deg(self.board, pts, ids, self.size), float(area))
        near = [i for i, k in enumerate(self.kept) if _distance(k, view) < DUPLICATE_FRACTION]
        if near:
            i = min(near, key=lambda j: self.kept[j].edge_px)
            if edge < 0.9 * self.kept[i].edge_px and len(near) == 1:
                self.kept[i] = view
                return self._outcome("replaced")
            return self._outcome("duplicate")
        self.kept.append(view)
        return self._outcome("kept")

    def _outcome(self, what: str) -> str:
        self.outcomes[what] += 1
        self.last = what
        return what

    def _typical_edge(self) -> float:
        """The edge width of the sharp views so far: the lower quartile of all views with the board."""
        return float(np.percentile(self.edges, 25)) if len(self.edges) >= 4 else SHARP_PX

    def _sharp(self, edge: float) -> bool:
        return edge <= SHARP_PX or edge <= BLUR_RATIO * self._typical_edge()

    def finish(self) -> list[View]:
        """The kept views, without those that turned out blurred against all the views seen."""
        blurred = [v for v in self.kept if not self._sharp(v.edge_px)]
        self.outcomes["blurred"] += len(blurred)
        self.kept = [v for v in self.kept if self._sharp(v.edge_px)]
        return self.kept

    # --- guidance ------------------------------------------------------------------------------
    def coverage(self) -> np.ndarray:
        """(GRID, GRID) corners of kept views per cell of the image (row = down, col = across)."""
        cells = np.zeros((GRID, GRID), int)
        w, h = self.size
        for v in self.kept:
            c = np.clip((v.image_points[:, 0] / w * GRID).astype(int), 0, GRID - 1)
            r = np.clip((v.image_points[:, 1] / h * GRID).astype(int), 0, GRID - 1)
            np.add.at(cells, (r, c), 1)
        return cells

    def advice(self) -> str:
        """What to do next, in one sentence."""
        if self.last == "no_board":
            return ("show the whole board, flat and well lit" if self.board.kind == "chessboard"
                    else "show the board, flat and well lit")
        if self.last == "blurred":
            return "hold the board still (or move it slower): the last view was blurred"
        if self.last == "duplicate":
            return "move the board to a new place or angle: this view is like one already kept"
        cells = self.coverage()
        # Distortion is largest at the image's corners and edges: those matter most.
        for cell in ((0, 0), (2, 0), (0, 2), (2, 2), (0, 1), (2, 1), (1, 0), (1, 2), (1, 1)):
            if cells[cell[1], cell[0]] == 0:
                return f"cover {CELL_NAMES[cell]} of the view with the board"
        tilted = sum(v.tilt_deg >= TILTED_DEG for v in self.kept)
        if tilted < max(3, len(self.kept) // 3):
            return "tilt the board more: about 30-45° away from the camera, top, bottom or sides"
        if max((v.area_fraction for v in self.kept), default=0.0) < 0.25:
            return "bring the board closer: let it fill about half the view"
        return "good: keep moving and tilting the board"


def _distance(a: View, b: View) -> float:
    return float(np.mean(np.linalg.norm(a.outline - b.outline, axis=1)))


# ---------------------------------------------------------------------------- calibration

@dataclasses.dataclass
class Calibration:
    K: np.ndarray
    dist: np.ndarray  # k1 k2 p1 p2 k3
    rms: float
    size: tuple[int, int]
    views: list[View]
    per_view: np.ndarray  # RMS px of each view in `views`
    std: np.ndarray  # standard deviations of fx fy cx cy k1 k2 p1 p2 k3
    dropped: list[tuple[int, float]]  # (frame, error px) of views dropped as far off the others

    def intrinsics(self, fps: float) -> Intrinsics:
        K, d = self.K, self.dist
        return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                          tuple(float(x) for x in d[:5]), self.size[0], self.size[1], fps)


def calibrate(board: Board, views: list[View], size: tuple[int, int], fit_k3: bool = False) -> Calibration:
    """OpenCV's calibration over the views; a view far off the others (a misdetection, a bent board) is
    dropped and the fit redone once. No checks of the result here (see check)."""
    flags = 0 if fit_k3 else cv2.CALIB_FIX_K3

    def fit(vs: list[View]):
        obj = [board.corners_m[v.ids].reshape(-1, 1, 3) for v in vs]
        img = [v.image_points.reshape(-1, 1, 2).astype(np.float32) for v in vs]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
        rms, K, d, _, _, std_in, _, per_view = cv2.calibrateCameraExtended(obj, img, size, None, None, flags=flags,
                                                                          criteria=crit)
        return float(rms), K, np.concatenate([d.ravel(), np.zeros(5)])[:5], std_in.ravel(), per_view.ravel()

    rms, K, d, std, per_view = fit(views)
    limit = max(OUTLIER_RATIO * float(np.median(per_view)), OUTLIER_MIN_PX)
    off = [i for i, e in enumerate(per_view) if e > limit]
    dropped: list[tuple[int, float]] = []
    if off and len(views) - len(off) >= MIN_VIEWS:
        dropped = [(views[i].frame, float(per_view[i])) for i in off]
        views = [v for i, v in enumerate(views) if i not in off]
        rms, K, d, std, per_view = fit(views)
    return Calibration(K, d, rms, size, views, per_view, np.concatenate([std, np.zeros(9)])[:9], dropped)


def check_views(views: list[View], board: Board, source: str) -> None:
    """One sentence, and no file, when there are too few views to calibrate from."""
    if len(views) < MIN_VIEWS:
        n = len(views)
        raise UserError(f"only {n} sharp, distinct view{'s' if n != 1 else ''} of the {board} board in {source} "
                        f"(need {MIN_VIEWS}); show it in more places and angles, tilted up to about 45°, holding "
                        f"it still for each")


def check_fit(cal: Calibration) -> None:
    """One sentence, and no file, for a calibration too far off its own views to be used."""
    if cal.rms > MAX_RMS_PX:
        raise UserError(f"the calibration's RMS reprojection error is {cal.rms:.2f} px, over {MAX_RMS_PX:g} px, so "
                        f"nothing was written: the board is not flat or not printed true (print it at 100 %, fix it "
                        f"to something flat), or the views are blurred; calibrate again with sharper views")


# ---------------------------------------------------------------------------- files

def write_opencv_yaml(path: Path, cal: Calibration, fps: float) -> None:
    """OpenCV's calibration format (camera_matrix, distortion_coefficients, image size), which
    `shared.datasets.load_camera` reads too."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", int(cal.size[0]))
        fs.write("image_height", int(cal.size[1]))
        fs.write("camera_matrix", cal.K)
        fs.write("distortion_coefficients", cal.dist.reshape(1, 5))
        fs.write("avg_reprojection_error", float(cal.rms))
        fs.write("fps", float(fps))
    finally:
        fs.release()


def coverage_picture(cal: Calibration, kept_before: list[View]) -> np.ndarray:
    """Where the corners of the views fell in the image, coloured by each view's error
    (green below 0.5 px, orange below 1 px, red above); dropped views in grey; the 3x3 cells."""
    w, h = cal.size
    out = np.full((h, w, 3), 255, np.uint8)
    for k in range(1, GRID):
        cv2.line(out, (k * w // GRID, 0), (k * w // GRID, h), (200, 200, 200), 1)
        cv2.line(out, (0, k * h // GRID), (w, k * h // GRID), (200, 200, 200), 1)
    errors = {v.frame: e for v, e in zip(cal.views, cal.per_view, strict=True)}
    for v in kept_before:
        e = errors.get(v.frame)
        color = (160, 160, 160) if e is None else (0, 170, 0) if e < 0.5 else (0, 140, 255) if e < 1.0 else (0, 0, 230)
        hull = (v.outline * math.hypot(w, h)).astype(np.int32)
        cv2.polylines(out, [hull], True, color, 1, cv2.LINE_AA)
        for u, q in v.image_points:
            cv2.circle(out, (int(round(u)), int(round(q))), 2, color, -1, cv2.LINE_AA)
    text = f"{len(cal.views)} views, RMS {cal.rms:.3f} px; green < 0.5 px, orange < 1 px, red >= 1 px, grey dropped"
    scale = max(0.4, w / 1600)
    cv2.putText(out, text, (8, h - 10), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def report(cal: Calibration, collector: ViewCollector, board: Board, source: str, fps: float) -> dict:
    K = cal.K
    names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    values = (K[0, 0], K[1, 1], K[0, 2], K[1, 2], *cal.dist)
    return {
        "source": source, "board": str(board), "image_width": cal.size[0], "image_height": cal.size[1], "fps": fps,
        "rms_px": cal.rms,
        "intrinsics": {n: float(v) for n, v in zip(names, values, strict=True)},
        "std": {n: float(s) for n, s in zip(names, cal.std, strict=True)},
        "views": [{"frame": v.frame, "t": v.t, "error_px": float(e), "corners": len(v.ids), "edge_px": v.edge_px,
                   "tilt_deg": v.tilt_deg} for v, e in zip(cal.views, cal.per_view, strict=True)],
        "dropped": [{"frame": f, "error_px": e} for f, e in cal.dropped],
        "frames_examined": collector.examined,
        "outcomes": dict(collector.outcomes),
        "coverage": collector.coverage().tolist(),
    }


# ---------------------------------------------------------------------------- the command

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", help="camera index, video file, image folder or stream URL "
                                         "(http://…/video.mjpg, rtsp://…)")
    parser.add_argument("--board", required=True, help=BOARD_HELP)
    parser.add_argument("--out", type=Path, help="ORB-SLAM2 settings yaml to write (what --camera reads); the "
                                                 "report (_report.json) and coverage picture (_coverage.png) go "
                                                 "beside it")
    parser.add_argument("--opencv", nargs="?", const=True, default=None, metavar="PATH",
                        help="also write OpenCV's calibration yaml (default OUT_opencv.yaml)")
    parser.add_argument("--views", type=int, default=LIVE_VIEWS,
                        help=f"a live source stops at this many kept views (default {LIVE_VIEWS}); a recorded one "
                             f"keeps at most {MAX_VIEWS}")
    parser.add_argument("--duration", type=float, help="stop collecting from a live source after this many seconds")
    parser.add_argument("--size", help="WxH to ask a camera index for (default: what it gives); calibrate at the "
                                       "size the peer will use")
    parser.add_argument("--fps", type=float, help="frame rate to write (default: the source's)")
    parser.add_argument("--k3", action="store_true", help="also fit k3 (wide-angle lenses; needs many views)")
    parser.add_argument("--print", dest="print_pdf", type=Path, metavar="PDF",
                        help="write the board as a PDF to print (exact square size, with a 100 mm check bar) "
                             "and exit")
    parser.add_argument("--paper", choices=("a4", "letter"), default="a4", help="paper for --print (default a4)")


def _size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    m = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if m is None or min(int(m.group(1)), int(m.group(2))) <= 0:
        raise UserError(f"--size {text!r} is not WIDTHxHEIGHT in pixels, e.g. 1280x720")
    return int(m.group(1)), int(m.group(2))


def run(args: argparse.Namespace) -> int:
    board = Board.parse(args.board)
    if args.print_pdf is not None:
        from coplanar.peer.marker_sheet import write_board_sheet

        write_board_sheet(args.print_pdf, board, args.paper)
        print(f"wrote {args.print_pdf}: the {board} board; print it at 100 % (check the 100 mm bar) and fix it "
              f"to something flat")
        return 0
    if args.source is None or args.out is None:
        raise UserError("--source SRC and --out camera.yaml are needed (or --print BOARD.pdf to print the board)")
    if args.views < MIN_VIEWS:
        raise UserError(f"--views {args.views} is fewer than the {MIN_VIEWS} a calibration needs")
    out = Path(args.out)
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise UserError(f"--out {out} should be a .yaml file (ORB-SLAM2 settings)")
    source = open_source(args.source, None, with_depth=False, needs_camera=False, size=_size(args.size))
    live = is_stream_url(args.source) or str(args.source).isdigit()
    stop = threading.Event()
    if live:
        # Ctrl-C ends the collection; the calibration runs on the views kept so far.
        signal.signal(signal.SIGINT, lambda _s, _f: stop.set())
    try:
        collector, fps = _collect(source, board, args, live, stop)
    finally:
        source.close()
    views = collector.finish()
    check_views(views, board, str(args.source))
    fps = args.fps or fps
    cal = calibrate(board, views if live else _spread(views, MAX_VIEWS), collector.size, fit_k3=args.k3)
    check_fit(cal)
    out.parent.mkdir(parents=True, exist_ok=True)
    intr = cal.intrinsics(fps)
    write_camera_yaml(out, intr, comment=f"coplanar calibrate --board {board}: {len(cal.views)} views of "
                                         f"{args.source}, RMS {cal.rms:.3f} px")
    written = [out]
    if args.opencv is not None:
        cv_path = out.with_name(out.stem + "_opencv.yaml") if args.opencv is True else Path(args.opencv)
        write_opencv_yaml(cv_path, cal, fps)
        written.append(cv_path)
    rep = report(cal, collector, board, str(args.source), fps)
    rep_path, pic_path = out.with_name(out.stem + "_report.json"), out.with_name(out.stem + "_coverage.png")
    rep_path.write_text(json.dumps(rep, indent=1))
    cv2.imwrite(str(pic_path), coverage_picture(cal, views))
    written += [rep_path, pic_path]
    _print_summary(cal, collector, intr)
    print(f"wrote {', '.join(str(p) for p in written)}")
    return 0


def _collect(source, board: Board, args, live: bool, stop: threading.Event) -> tuple[ViewCollector, float]:
    """Offer the source's frames to a collector: a live one until enough views (saying what to do
    next as it goes), a recorded one evenly spread over at most MAX_EXAMINED frames."""
    n = len(source) if hasattr(source, "__len__") else getattr(source, "count", None)
    every = max(1, math.ceil(n / MAX_EXAMINED)) if (n and not live) else 1
    collector = None
    said, said_at = "", 0.0
    t_start = time.monotonic()
    for i, frame in enumerate(source.frames(stop)):
        if i % every:
            continue
        if collector is None:
            h, w = frame.image.shape[:2]
            collector = ViewCollector(board, (w, h))
            if live:
                print(f"calibrate: collecting {args.views} views of the {board} board from {args.source} "
                      f"({w}x{h}); Ctrl-C to stop early", file=sys.stderr)
        outcome = collector.offer(frame.index, frame.t, frame.image)
        if live:
            line = f"kept {len(collector.kept)}/{args.views} views: {collector.advice()}"
            # Said when a view was kept, or when the advice changed and the last line is 2 s old (frames
            # without the board and frames with it alternate; a line per frame would be noise).
            now = time.monotonic()
            if line != said and (outcome in ("kept", "replaced") or now - said_at >= GUIDANCE_EVERY_S):
                print(f"calibrate: {line}", file=sys.stderr, flush=True)
                said, said_at = line, now
            if len(collector.kept) >= args.views:
                break
            if args.duration is not None and time.monotonic() - t_start >= args.duration:
                break
    if collector is None:
        raise UserError(f"{args.source} gave no frames; check the source")
    if live:
        fps = source.stats()["fps"] or 30.0
    else:
        fps = float(getattr(source, "fps", 0.0) or 30.0)
    if not collector.kept and collector.outcomes["no_board"] == collector.examined:
        raise UserError(f"the {board} board was not found in any of the {collector.examined} frames of {args.source}; "
                        f"check --board ({BOARD_HELP})")
    return collector, round(fps, 1)


def _spread(views: list[View], n: int) -> list[View]:
    """At most n views, as different from each other as possible (farthest first from the sharpest)."""
    if len(views) <= n:
        return views
    chosen = [min(range(len(views)), key=lambda i: views[i].edge_px)]
    d = np.array([_distance(views[chosen[0]], v) for v in views])
    while len(chosen) < n:
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, [_distance(views[i], v) for v in views])
    return [views[i] for i in sorted(chosen)]


def _print_summary(cal: Calibration, collector: ViewCollector, k: Intrinsics) -> None:
    o = collector.outcomes
    dropped = f", dropped {len(cal.dropped)} far off the others" if cal.dropped else ""
    print(f"examined {collector.examined} frames: board in {collector.examined - o['no_board']}, kept "
          f"{len(cal.views)} views (rejected {o['blurred']} blurred, {o['duplicate'] + o['replaced']} "
          f"near-duplicate{dropped})")
    s = cal.std
    print(f"fx {k.fx:.2f} ± {s[0]:.2f}  fy {k.fy:.2f} ± {s[1]:.2f}  cx {k.cx:.2f} ± {s[2]:.2f}  "
          f"cy {k.cy:.2f} ± {s[3]:.2f}  (px)")
    print("k1 {:.4f}  k2 {:.4f}  p1 {:.5f}  p2 {:.5f}  k3 {:.4f}".format(*k.dist))
    e = cal.per_view
    print(f"RMS reprojection error {cal.rms:.3f} px; per view: median {np.median(e):.3f}, max {e.max():.3f} px")
