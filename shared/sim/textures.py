"""Procedural textures rich enough for ORB at many scales, deterministic from a seed.

Every surface gets its own generator and random stream, so no two surfaces share a
pattern and nothing repeats periodically: ORB needs distinct corners at every pyramid
level, and a repeated pattern would give SLAM false matches. The ingredients are
multi-octave value noise (structure at all scales), random shapes and lines (corners),
and printed text (dense, high-frequency corners like a real desk covered in papers).
"""

from __future__ import annotations

import cv2
import numpy as np

_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_PLAIN,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_SCRIPT_SIMPLEX,
)
_LETTERS = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789#%&+=?"))


def value_noise(h: int, w: int, rng: np.random.Generator, base_cell: float, octaves: int = 5,
                persistence: float = 0.55, aniso: float = 1.0) -> np.ndarray:
    """Sum of bicubically upsampled random grids, (h, w) float32 in about [0, 1].

    `aniso` > 1 stretches the features along x (wood grain, brushed metal)."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    cell = float(base_cell)
    for _ in range(octaves):
        cx = max(cell * aniso, 1.0)
        cy = max(cell, 1.0)
        gw = int(np.ceil(w / cx)) + 2
        gh = int(np.ceil(h / cy)) + 2
        grid = rng.random((gh, gw), dtype=np.float32)
        up = cv2.resize(grid, (int(gw * cx), int(gh * cy)), interpolation=cv2.INTER_CUBIC)
        out += amp * up[:h, :w]
        total += amp
        amp *= persistence
        cell /= 2.0
        if cell < 1.0:
            break
    out /= total
    lo, hi = np.percentile(out, (1, 99))
    return np.clip((out - lo) / max(hi - lo, 1e-6), 0.0, 1.0)


def colorize(field: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Map a [0, 1] field through a piecewise-linear palette of BGR colours → float32 image."""
    stops = np.linspace(0.0, 1.0, len(colors))
    out = np.empty(field.shape + (3,), np.float32)
    for c in range(3):
        out[..., c] = np.interp(field, stops, colors[:, c])
    return out


def random_palette(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    base = rng.uniform(lo, hi, 3)
    cols = [np.clip(base + rng.normal(0, 45, 3), 0, 255) for _ in range(n)]
    cols.sort(key=lambda c: float(c.sum()))
    return np.array(cols, np.float32)


def random_word(rng: np.random.Generator, lo: int = 3, hi: int = 9) -> str:
    return "".join(rng.choice(_LETTERS, rng.integers(lo, hi + 1)))


def _color(rng: np.random.Generator, contrast: bool) -> tuple[int, int, int]:
    """A random BGR colour; with `contrast`, pushed to very dark or very bright, because ORB
    sees only intensity and equal-luminance colours are invisible to it."""
    c = rng.integers(0, 256, 3).astype(float)
    if contrast:
        c = c * 0.25 if rng.random() < 0.5 else 255 - (255 - c) * 0.25
    return tuple(int(x) for x in c)


def scatter_shapes(img: np.ndarray, rng: np.random.Generator, count: int, size_px: tuple[float, float],
                   alpha_fill: bool = True, contrast: bool = False) -> None:
    """Random filled/outlined circles, rectangles, polygons and lines, in place."""
    h, w = img.shape[:2]
    for _ in range(count):
        kind = rng.integers(0, 5)
        col = _color(rng, contrast)
        size = float(np.exp(rng.uniform(np.log(size_px[0]), np.log(size_px[1]))))
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        thick = -1 if (alpha_fill and rng.random() < 0.5) else int(rng.integers(1, max(2, int(size / 8) + 2)))
        if kind == 0:
            cv2.circle(img, (cx, cy), max(1, int(size / 2)), col, thick, cv2.LINE_AA)
        elif kind == 1:
            d = rng.uniform(0.3, 1.0, 2) * size
            cv2.rectangle(img, (cx, cy), (int(cx + d[0]), int(cy + d[1])), col, thick, cv2.LINE_AA)
        elif kind == 2:
            n = int(rng.integers(3, 7))
            pts = (np.array([cx, cy]) + rng.uniform(-size / 2, size / 2, (n, 2))).astype(np.int32)
            if thick < 0:
                cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
            else:
                cv2.polylines(img, [pts], True, col, thick, cv2.LINE_AA)
        elif kind == 3:
            ang = rng.uniform(0, np.pi)
            dx, dy = np.cos(ang) * size, np.sin(ang) * size
            cv2.line(img, (int(cx - dx), int(cy - dy)), (int(cx + dx), int(cy + dy)), col,
                     int(rng.integers(1, 4)), cv2.LINE_AA)
        else:
            axes = (max(1, int(size / 2)), max(1, int(size * rng.uniform(0.15, 0.5))))
            cv2.ellipse(img, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, col, thick, cv2.LINE_AA)


def scatter_text(img: np.ndarray, rng: np.random.Generator, count: int, height_px: tuple[float, float],
                 dark: bool | None = None, contrast: bool = False) -> None:
    h, w = img.shape[:2]
    for _ in range(count):
        font = int(rng.choice(_FONTS))
        target = float(np.exp(rng.uniform(np.log(height_px[0]), np.log(height_px[1]))))
        scale = target / 22.0
        if dark is None:
            col = _color(rng, contrast)
        elif dark:
            col = tuple(int(c) for c in rng.integers(0, 90, 3))
        else:
            col = tuple(int(c) for c in rng.integers(170, 256, 3))
        thick = max(1, int(round(scale * rng.uniform(1.0, 2.5))))
        org = (int(rng.integers(-20, w)), int(rng.integers(0, h + 20)))
        cv2.putText(img, random_word(rng), org, font, scale, col, thick, cv2.LINE_AA)


def paper_patch(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A printed sheet: off-white page, lines of text, a figure or two."""
    base = rng.uniform(215, 250)
    page = np.full((h, w, 3), base, np.float32) + rng.normal(0, 3, 3).astype(np.float32)
    page = np.clip(page, 0, 255).astype(np.uint8)
    line_h = rng.uniform(0.035, 0.07) * h
    y = int(0.08 * h + line_h)
    margin = int(0.08 * w)
    while y < 0.92 * h:
        if rng.random() < 0.12:
            fh = int(rng.uniform(3, 6) * line_h)
            x0 = int(rng.integers(margin, max(margin + 1, w // 2)))
            fig = page[y - int(line_h):y - int(line_h) + fh, x0:x0 + int(w * 0.4)]
            if fig.size:
                scatter_shapes(fig, rng, 8, (4, max(6, fh / 2)))
            y += fh
            continue
        x = margin
        while x < w - margin:
            word = random_word(rng, 2, 8)
            scale = line_h / 30.0
            cv2.putText(page, word, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale,
                        (int(rng.integers(0, 60)),) * 3, max(1, int(scale * 1.6)), cv2.LINE_AA)
            (tw, _), _ = cv2.getTextSize(word, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
            x += tw + int(line_h * 0.5)
        y += int(line_h * 1.5)
    return page


def paste_rotated(dst: np.ndarray, patch: np.ndarray, center: tuple[float, float], angle_deg: float) -> None:
    """Composite `patch` rotated by `angle_deg` around `center` (dst pixels), in place."""
    ph, pw = patch.shape[:2]
    h, w = dst.shape[:2]
    r = 0.5 * float(np.hypot(pw, ph)) + 2
    x0, y0 = max(0, int(center[0] - r)), max(0, int(center[1] - r))
    x1, y1 = min(w, int(center[0] + r) + 1), min(h, int(center[1] + r) + 1)
    if x1 <= x0 or y1 <= y0:
        return
    M = cv2.getRotationMatrix2D((pw / 2, ph / 2), angle_deg, 1.0)
    M[:, 2] += np.array(center) - np.array([pw / 2, ph / 2]) - np.array([x0, y0])
    size = (x1 - x0, y1 - y0)
    warped = cv2.warpAffine(patch, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    mask = cv2.warpAffine(np.full((ph, pw), 255, np.uint8), M, size, flags=cv2.INTER_LINEAR)
    roi = dst[y0:y1, x0:x1]
    a = (mask.astype(np.float32) / 255.0)[..., None]
    roi[:] = (roi * (1 - a) + warped * a + 0.5).astype(np.uint8)


def finish(img_f: np.ndarray, rng: np.random.Generator, grain: float = 6.0) -> np.ndarray:
    """Add fine per-texel grain (texture at the finest ORB level) and convert to uint8."""
    img_f = img_f + rng.normal(0, grain, img_f.shape[:2]).astype(np.float32)[..., None]
    return np.clip(img_f, 0, 255).astype(np.uint8)


WOOD_TONES = np.array([[40, 62, 96], [62, 98, 146], [92, 140, 190], [120, 170, 215]], np.float32)   # BGR
FLOOR_TONES = {"wood": WOOD_TONES, "stone": np.array([[95, 100, 105], [140, 145, 150], [175, 178, 182]], np.float32),
               "carpet": np.array([[70, 60, 50], [105, 90, 80], [130, 120, 110]], np.float32)}
WALL_TONES = np.array([[200, 214, 226], [214, 222, 228], [190, 205, 215], [222, 226, 222], [180, 200, 205]],
                      np.float32)


def _tones(rng: np.random.Generator, tones: np.ndarray, n: int, spread: float) -> np.ndarray:
    """`n` sorted colours near a randomly chosen natural tone (no garish hues)."""
    base = tones[rng.integers(0, len(tones))]
    cols = np.clip(base + rng.normal(0, spread, (n, 3)) + rng.normal(0, spread * 0.5, (n, 1)), 0, 255)
    return cols[np.argsort(cols.sum(1))].astype(np.float32)


def wood(h: int, w: int, rng: np.random.Generator, grain_px: float | None = None, natural: bool = False) -> np.ndarray:
    """Wood-grain-like field: long streaks warped by low-frequency noise, plus knots.

    `natural` keeps every tone in wood's hue family (blue ≤ green ≤ red); without it a
    tone can stray to olive, as some preset surfaces do."""
    grain_px = grain_px or max(h / 90, 2)
    warp = value_noise(h, w, rng, base_cell=max(h, w) / 3, octaves=3)
    streak = value_noise(h, w, rng, base_cell=grain_px, octaves=4, aniso=12.0)
    ys = np.arange(h, dtype=np.float32)[:, None] / max(grain_px * 40, 1)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (ys * rng.uniform(0.8, 1.4) + 3.0 * warp))
    field = np.clip(0.45 * rings + 0.55 * streak, 0, 1)
    tones = _tones(rng, WOOD_TONES, 3, 25)
    if natural:
        tones = np.sort(tones, axis=1)
    out = finish(colorize(field, tones), rng, 4.0)
    for _ in range(int(rng.integers(3, 8))):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        r = int(rng.uniform(0.3, 1.0) * grain_px * 3) + 2
        for k in range(4):
            cv2.ellipse(out, c, (r * (k + 1) * 2, r * (k + 1)), 0, 0, 360,
                        tuple(int(x) for x in rng.integers(25, 80, 3)), 1, cv2.LINE_AA)
    return out


def _frame_picture(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A framed picture: a small noisy 'painting' of shapes inside a dark or light border."""
    field = value_noise(h, w, rng, base_cell=max(h / 4, 2), octaves=5)
    pic = finish(colorize(field, random_palette(rng, 4, 40, 220)), rng, 4.0)
    scatter_shapes(pic, rng, 12, (max(3, w / 12), max(4, w / 3)), contrast=True)
    b = max(2, min(w, h) // 12)
    col = tuple(int(x) for x in (rng.integers(10, 50, 3) if rng.random() < 0.6 else rng.integers(200, 245, 3)))
    cv2.rectangle(pic, (0, 0), (w - 1, h - 1), col, b)
    return pic


def surface(h: int, w: int, rng: np.random.Generator, px_per_m: float, kind: str, style: str | None = None,
            tones: np.ndarray | None = None, natural: bool = False) -> np.ndarray:
    """A texture for one kind of surface ("floor", "wall", "ceiling", "box", "leg", "side").

    `style` forces the floor's style ("wood", "stone", "carpet"; random by default) and
    `tones` the wall's base colours (`WALL_TONES` by default); the random stream is used
    the same way either way. `natural` keeps wood in wood's colours (see `wood`)."""
    area = h * w / px_per_m ** 2
    if kind == "floor":
        drawn = ("wood", "stone", "carpet")[int(rng.integers(0, 3))]
        style = style or drawn
        if style == "wood":
            img = wood(h, w, rng, grain_px=0.004 * px_per_m + 1, natural=natural)
            # Planks of random lengths and widths: seams everywhere, but nothing repeats.
            y = 0.0
            while y < h:
                ph = rng.uniform(0.12, 0.2) * px_per_m
                x = -rng.uniform(0, 1.5) * px_per_m
                while x < w:
                    pl = rng.uniform(0.6, 1.8) * px_per_m
                    x0, y0, x1, y1 = int(max(x, 0)), int(y), int(min(x + pl, w)), int(min(y + ph, h))
                    img[y0:y1, x0:x1] = np.clip(img[y0:y1, x0:x1] * rng.uniform(0.8, 1.2), 0, 255).astype(np.uint8)
                    cv2.line(img, (int(x), y0), (int(x), y1), (30, 40, 55), 2, cv2.LINE_AA)
                    x += pl
                cv2.line(img, (0, int(y)), (w, int(y)), (30, 40, 55), 2, cv2.LINE_AA)
                y += ph
        else:
            field = value_noise(h, w, rng, base_cell=0.5 * px_per_m, octaves=8, persistence=0.65)
            img = finish(colorize(field, _tones(rng, FLOOR_TONES[style], 4, 30)), rng, 9.0)
            if style == "stone":
                y = 0.0
                while y < h:
                    th = rng.uniform(0.3, 0.6) * px_per_m
                    x = -rng.uniform(0, 0.6) * px_per_m
                    while x < w:
                        tw = rng.uniform(0.3, 0.7) * px_per_m
                        cv2.rectangle(img, (int(x), int(y)), (int(x + tw), int(y + th)), (70, 72, 75), 2, cv2.LINE_AA)
                        x += tw
                    y += th
        # Clutter: a rug, cables, stains, scraps of paper.
        for _ in range(int(rng.integers(1, 3))):
            rw, rh = (rng.uniform(0.8, 1.6, 2) * px_per_m).astype(int) + 8
            rug = finish(colorize(value_noise(int(rh), int(rw), rng, 0.15 * px_per_m, 6),
                                  random_palette(rng, 4, 50, 190)), rng, 6.0)
            scatter_shapes(rug, rng, 40, (0.03 * px_per_m, 0.2 * px_per_m), contrast=True)
            cv2.rectangle(rug, (0, 0), (int(rw) - 1, int(rh) - 1), tuple(int(c) for c in rng.integers(20, 90, 3)),
                          max(3, int(0.04 * px_per_m)))
            paste_rotated(img, rug, (rng.uniform(0, w), rng.uniform(0, h)), rng.uniform(0, 180))
        scatter_shapes(img, rng, int(6 * area), (0.02 * px_per_m, 0.2 * px_per_m))
        for _ in range(int(1.5 * area)):
            pw = int(rng.uniform(0.1, 0.3) * px_per_m) + 8
            paste_rotated(img, paper_patch(rng, pw, int(pw * 1.4)), (rng.uniform(0, w), rng.uniform(0, h)),
                          rng.uniform(0, 360))
    elif kind == "wall":
        field = value_noise(h, w, rng, base_cell=0.8 * px_per_m, octaves=8, persistence=0.6)
        img = finish(colorize(field, _tones(rng, WALL_TONES if tones is None else tones, 3, 12)), rng, 5.0)
        # Skirting board along the floor (texture y grows downward, the wall's bottom is y = h).
        sk = int(0.1 * px_per_m)
        img[h - sk:] = np.clip(img[h - sk:].astype(np.float32) * 0.55, 0, 255).astype(np.uint8)
        cv2.line(img, (0, h - sk), (w, h - sk), (40, 45, 50), 2, cv2.LINE_AA)
        for _ in range(max(2, int(1.2 * w / px_per_m))):
            pw, ph = (rng.uniform(0.25, 0.9, 2) * px_per_m).astype(int) + 8
            if rng.random() < 0.5:
                item = paper_patch(rng, int(pw), int(ph))
                scatter_shapes(item, rng, 20, (4, pw / 3), contrast=True)
                scatter_text(item, rng, 3, (ph / 12, ph / 6), contrast=True)
            else:
                item = _frame_picture(rng, int(pw), int(ph))
            paste_rotated(img, item, (rng.uniform(0, w), rng.uniform(0.15 * h, 0.6 * h)), rng.normal(0, 2))
        # A window or a whiteboard, shelves with books: large structures with many corners.
        for _ in range(max(1, int(w / px_per_m / 2.5))):
            ww, wh = int(rng.uniform(0.8, 1.4) * px_per_m), int(rng.uniform(0.6, 1.0) * px_per_m)
            x, y = int(rng.uniform(0, max(1, w - ww))), int(rng.uniform(0.1 * h, max(0.1 * h + 1, 0.5 * h - wh / 2)))
            if rng.random() < 0.5:      # window: bright panes, dark frame and mullions
                panes = finish(colorize(value_noise(wh, ww, rng, wh / 2, 4), _tones(rng, WALL_TONES, 2, 10)) * 1.1,
                               rng, 3.0)
                img[y:y + wh, x:x + ww] = panes[: h - y, : w - x]
                nx, ny = int(rng.integers(2, 4)), int(rng.integers(2, 4))
                for k in range(nx + 1):
                    cv2.line(img, (x + k * (ww - 1) // nx, y), (x + k * (ww - 1) // nx, y + wh), (50, 55, 60), 6)
                for k in range(ny + 1):
                    cv2.line(img, (x, y + k * (wh - 1) // ny), (x + ww, y + k * (wh - 1) // ny), (50, 55, 60), 6)
            else:                       # whiteboard with writing
                board = np.full((wh, ww, 3), 238, np.uint8)
                scatter_text(board, rng, 14, (wh / 20, wh / 8), contrast=True)
                scatter_shapes(board, rng, 8, (wh / 12, wh / 3), alpha_fill=False, contrast=True)
                cv2.rectangle(board, (0, 0), (ww - 1, wh - 1), (140, 140, 145), 8)
                img[y:y + wh, x:x + ww] = board[: h - y, : w - x]
        for _ in range(int(rng.integers(1, 3))):
            sw = int(rng.uniform(0.6, 1.2) * px_per_m)
            x, y = int(rng.uniform(0, max(1, w - sw))), int(rng.uniform(0.3 * h, 0.7 * h))
            bx = x
            while bx < x + sw:          # a row of books standing on a shelf board
                bw_, bh_ = int(rng.uniform(0.02, 0.05) * px_per_m) + 2, int(rng.uniform(0.15, 0.28) * px_per_m)
                col = tuple(int(c) for c in rng.integers(20, 220, 3))
                cv2.rectangle(img, (bx, y - bh_), (bx + bw_, y), col, -1)
                cv2.rectangle(img, (bx, y - bh_), (bx + bw_, y), (20, 20, 20), 1)
                bx += bw_ + int(rng.integers(0, 3))
            cv2.rectangle(img, (x - 5, y), (x + sw + 5, y + int(0.025 * px_per_m)), (60, 90, 120), -1)
        # A few sockets and switches near the floor and by the door height.
        for _ in range(int(rng.integers(1, 4))):
            x, y = int(rng.uniform(0, w)), int(rng.uniform(0.55 * h, 0.85 * h))
            s_ = int(0.08 * px_per_m)
            cv2.rectangle(img, (x, y), (x + s_, y + s_), (235, 238, 240), -1)
            cv2.rectangle(img, (x, y), (x + s_, y + s_), (120, 125, 130), 1, cv2.LINE_AA)
    elif kind == "ceiling":
        field = value_noise(h, w, rng, base_cell=0.5 * px_per_m, octaves=6)
        img = finish(colorize(field, _tones(rng, WALL_TONES, 2, 8)), rng, 4.0)
        for _ in range(int(rng.integers(2, 5))):
            c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
            r = int(rng.uniform(0.12, 0.25) * px_per_m)
            cv2.circle(img, c, r, (250, 252, 252), -1, cv2.LINE_AA)
            cv2.circle(img, c, r, (150, 150, 150), 2, cv2.LINE_AA)
    elif kind in ("leg", "side"):
        img = wood(h, w, rng, grain_px=0.003 * px_per_m + 1, natural=natural)
        scatter_shapes(img, rng, int(200 * area) + 4, (0.005 * px_per_m, 0.03 * px_per_m))
    else:   # "box": a printed product box, a book or a tin
        field = value_noise(h, w, rng, base_cell=max(0.08 * px_per_m, 4), octaves=6)
        img = finish(colorize(field, random_palette(rng, 3, 50, 210)), rng, 5.0)
        for _ in range(int(rng.integers(1, 3))):
            lw, lh = int(rng.uniform(0.3, 0.8) * w) + 4, int(rng.uniform(0.15, 0.4) * h) + 4
            label = np.full((lh, lw, 3), rng.integers(215, 250), np.uint8)
            scatter_text(label, rng, 5, (lh / 8, lh / 3), dark=True)
            img_y, img_x = int(rng.uniform(0, max(1, h - lh))), int(rng.uniform(0, max(1, w - lw)))
            img[img_y:img_y + lh, img_x:img_x + lw] = label[: h - img_y, : w - img_x]
        scatter_shapes(img, rng, int(h * w / (0.004 * px_per_m ** 2)) + 6, (0.01 * px_per_m, 0.06 * px_per_m),
                       contrast=True)
        scatter_text(img, rng, int(h * w / (0.01 * px_per_m ** 2)) + 3, (0.01 * px_per_m, 0.05 * px_per_m),
                     contrast=True)
    return img


def table_top(h: int, w: int, rng: np.random.Generator, px_per_m: float, natural: bool = False) -> np.ndarray:
    """Wood grain covered with scattered printed papers, notes and doodles."""
    img = wood(h, w, rng, grain_px=0.003 * px_per_m + 1, natural=natural)
    # Desk clutter: pens, coins, clips, scribbles — corners between the papers.
    scatter_shapes(img, rng, int(h * w / (0.012 * px_per_m ** 2)), (0.008 * px_per_m, 0.06 * px_per_m),
                   contrast=True)
    area_m2 = h * w / px_per_m ** 2
    for _ in range(int(6 * area_m2) + 3):
        pw = int(rng.uniform(0.10, 0.21) * px_per_m)
        ph = int(pw * rng.uniform(1.0, 1.45))
        paste_rotated(img, paper_patch(rng, pw, ph), (rng.uniform(0, w), rng.uniform(0, h)), rng.uniform(0, 360))
    for _ in range(int(12 * area_m2) + 4):
        s = int(rng.uniform(0.04, 0.08) * px_per_m)
        note = np.empty((s, s, 3), np.uint8)
        note[:] = rng.integers(120, 256, 3)
        scatter_text(note, rng, 4, (s / 8, s / 4), dark=True)
        paste_rotated(img, note, (rng.uniform(0, w), rng.uniform(0, h)), rng.uniform(0, 360))
    scatter_text(img, rng, int(60 * area_m2), (0.008 * px_per_m, 0.03 * px_per_m))
    return img


def marker_image(rng: np.random.Generator, w: int = 640, h: int = 480) -> np.ndarray:
    """The calibration marker: a dense, non-symmetric, high-contrast image of shapes and text.

    Its features are sized for how it is seen (a 20 cm marker about half a metre away is
    ~200 px wide, so a third of this image's resolution): mostly large, contrasty shapes
    and letters that survive that downscaling, and that out-rank the desk's print."""
    field = value_noise(h, w, rng, base_cell=h / 3, octaves=4)
    img = finish(colorize(field, random_palette(rng, 4, 20, 235)), rng, 3.0)
    scatter_shapes(img, rng, 70, (25, 160), contrast=True)
    scatter_text(img, rng, 22, (28, 80), contrast=True)
    scatter_shapes(img, rng, 60, (8, 30), contrast=True)
    cv2.putText(img, "COPLANAR", (int(0.25 * w), int(0.16 * h)), cv2.FONT_HERSHEY_DUPLEX, w / 400,
                (15, 15, 15), max(3, w // 110), cv2.LINE_AA)
    # An orientation block: the marker is not symmetric under any rotation or flip.
    cv2.rectangle(img, (0, 0), (w // 6, h // 6), (0, 0, 230), -1)
    return img


def pyramid(img: np.ndarray, min_size: int = 8) -> list[np.ndarray]:
    """Image pyramid (level 0 = full size) used to pick an alias-free level per screen scale."""
    levels = [img]
    while min(levels[-1].shape[:2]) >= 2 * min_size and levels[-1].shape[0] % 2 == 0 \
            and levels[-1].shape[1] % 2 == 0:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


# ------------------------------------------------------------------ randomized rooms
# Everything below is used only by rooms with non-default kinds (`shared.sim.generator`):
# the three presets never call it, so their textures are unchanged.

PAINT_TONES = np.array([[200, 214, 226], [214, 222, 228], [186, 200, 170], [205, 190, 160], [170, 190, 210],
                        [150, 160, 165], [210, 210, 214], [160, 185, 200], [120, 140, 150]], np.float32)   # BGR
_SANS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX)
_SERIF = (cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_TRIPLEX)


def _words(rng: np.random.Generator, n: int) -> str:
    vowels, cons = "aeiou", "bcdfghklmnprstvwz"
    out = []
    for _ in range(n):
        k = int(rng.integers(1, 4))
        out.append("".join(rng.choice(list(cons)) + rng.choice(list(vowels)) for _ in range(k))
                   + (rng.choice(list(cons)) if rng.random() < 0.5 else ""))
    return " ".join(out)


def photo_image(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A photograph-like print: smooth colour regions and gradients (sky, hills, a lake or
    a street), a few objects with soft edges (trees, houses with windows, a sun, people),
    lens softness, vignetting and sensor grain. Few hard corners, as in a real photo."""
    yy = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
    horizon = rng.uniform(0.35, 0.6)
    sky_top = np.array([rng.uniform(150, 230), rng.uniform(90, 160), rng.uniform(30, 90)], np.float32)  # BGR
    sky_low = np.array([rng.uniform(200, 250), rng.uniform(190, 235), rng.uniform(150, 235)], np.float32)
    if rng.random() < 0.3:   # sunset
        sky_low = np.array([rng.uniform(60, 140), rng.uniform(120, 190), rng.uniform(200, 255)], np.float32)
    img = sky_top + (sky_low - sky_top) * np.clip(yy / horizon, 0, 1) + np.zeros((1, w, 3), np.float32)
    clouds = value_noise(h, w, rng, base_cell=w / 5, octaves=4)
    img += (np.clip(clouds - 0.55, 0, 1) * 160)[..., None] * (yy < horizon)
    if rng.random() < 0.5:
        c = (int(rng.uniform(0.1, 0.9) * w), int(rng.uniform(0.05, 0.8) * horizon * h))
        cv2.circle(img, c, int(rng.uniform(0.03, 0.07) * w), (200, 245, 255), -1, cv2.LINE_AA)
    ground = colorize(value_noise(h, w, rng, base_cell=w / 6, octaves=6), _tones(rng, np.array(
        [[60, 120, 90], [70, 140, 120], [80, 110, 140], [100, 130, 150], [60, 90, 70]], np.float32), 4, 20))
    xs = np.arange(w, dtype=np.float32)
    for layer in range(int(rng.integers(1, 4))):    # hills, far ones paler
        bumps = value_noise(1, w, rng, base_cell=w / rng.uniform(2, 5), octaves=3)[0]
        ridge = horizon * h - (0.05 + 0.25 * bumps) * h * rng.uniform(0.3, 1.0) + layer * 0.04 * h
        mask = np.arange(h, dtype=np.float32)[:, None] >= ridge[None, :]
        tint = 0.6 + 0.4 * layer / 3.0
        col = ground * tint + sky_low * (1 - tint) * 0.6
        img[mask] = col[mask]
    img[int(horizon * h):] = ground[int(horizon * h):] * np.linspace(0.8, 1.15, h - int(horizon * h),
                                                                    dtype=np.float32)[:, None, None]
    if rng.random() < 0.4:   # a lake: reflection of the sky
        y0 = int((horizon + rng.uniform(0.05, 0.15)) * h)
        y1 = min(h, y0 + int(rng.uniform(0.1, 0.25) * h))
        x0, x1 = sorted((int(rng.uniform(0, 0.5) * w), int(rng.uniform(0.5, 1.0) * w)))
        img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * 0.3 + sky_low * 0.6
    ground_y = horizon * h
    for _ in range(int(rng.integers(2, 7))):    # houses with windows and a roof
        bw, bh = rng.uniform(0.08, 0.22) * w, rng.uniform(0.08, 0.25) * h
        x = rng.uniform(0, w - bw)
        yb = ground_y + rng.uniform(0.0, 0.25) * (h - ground_y)
        wall = tuple(float(c) for c in rng.uniform(90, 230, 3))
        cv2.rectangle(img, (int(x), int(yb - bh)), (int(x + bw), int(yb)), wall, -1, cv2.LINE_AA)
        roof = np.array([[x - 0.05 * bw, yb - bh], [x + bw * 1.05, yb - bh], [x + bw / 2, yb - 1.5 * bh]], np.int32)
        cv2.fillConvexPoly(img, roof, tuple(float(c) for c in rng.uniform(20, 90, 3)), cv2.LINE_AA)
        for _ in range(int(rng.integers(2, 6))):
            wx, wy = x + rng.uniform(0.1, 0.75) * bw, yb - bh + rng.uniform(0.15, 0.6) * bh
            cv2.rectangle(img, (int(wx), int(wy)), (int(wx + 0.12 * bw), int(wy + 0.15 * bh)),
                          tuple(float(c) for c in rng.uniform(30, 120, 3)), -1, cv2.LINE_AA)
    for _ in range(int(rng.integers(3, 12))):   # trees: trunk and a blobby crown
        x, yb = rng.uniform(0, w), ground_y + rng.uniform(0, 0.5) * (h - ground_y)
        s = rng.uniform(0.04, 0.12) * h * (0.6 + yb / h)
        cv2.rectangle(img, (int(x - s * 0.08), int(yb - s)), (int(x + s * 0.08), int(yb)), (30, 50, 70), -1)
        green = np.array([rng.uniform(20, 70), rng.uniform(70, 140), rng.uniform(30, 80)])
        for _ in range(5):
            c = (int(x + rng.normal(0, s * 0.25)), int(yb - s - rng.normal(0, s * 0.25)))
            cv2.circle(img, c, int(s * rng.uniform(0.3, 0.5)), tuple(float(v) for v in green * rng.uniform(0.8, 1.2)),
                       -1, cv2.LINE_AA)
    for _ in range(int(rng.integers(0, 4))):   # people: a dark figure with a head
        x, yb = rng.uniform(0.05, 0.95) * w, ground_y + rng.uniform(0.3, 0.9) * (h - ground_y)
        s = rng.uniform(0.08, 0.18) * h
        col = tuple(float(c) for c in rng.uniform(20, 200, 3))
        cv2.ellipse(img, (int(x), int(yb - s * 0.45)), (int(s * 0.15), int(s * 0.4)), 0, 0, 360, col, -1, cv2.LINE_AA)
        cv2.circle(img, (int(x), int(yb - s * 0.95)), int(s * 0.1), (110, 140, 190), -1, cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.8, 1.6))
    r2 = ((xs[None, :] - w / 2) / w) ** 2 + ((np.arange(h, dtype=np.float32)[:, None] - h / 2) / h) ** 2
    img *= (1.0 - rng.uniform(0.2, 0.5) * r2)[..., None]
    out = finish(img, rng, 3.0)
    if rng.random() < 0.5:   # a white print border
        b = max(4, int(rng.uniform(0.02, 0.05) * min(w, h)))
        cv2.rectangle(out, (0, 0), (w - 1, h - 1), (242, 244, 245), 2 * b)
    return out


def text_page(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A printed page: white paper, maybe a heading, paragraphs of dark text, page number."""
    page = np.full((h, w, 3), rng.uniform(232, 250), np.float32)
    page += value_noise(h, w, rng, base_cell=w / 4, octaves=3)[..., None] * 8 - 4
    page = finish(page, rng, 2.0)
    font = int(rng.choice(_SERIF if rng.random() < 0.5 else _SANS))
    margin = int(rng.uniform(0.08, 0.13) * w)
    line_h = rng.uniform(0.022, 0.04) * h
    scale = line_h / 30.0
    ink = (int(rng.integers(10, 50)),) * 3
    y = int(rng.uniform(0.07, 0.12) * h)
    if rng.random() < 0.8:   # a heading
        hs = scale * rng.uniform(1.8, 2.8)
        title = _words(rng, int(rng.integers(1, 4))).title()
        (tw, th_), _ = cv2.getTextSize(title, font, hs, max(2, int(hs * 2)))
        if tw > w - 2 * margin:
            hs *= (w - 2 * margin) / tw
        y += int(th_)
        cv2.putText(page, title, (margin, y), font, hs, ink, max(2, int(hs * 2)), cv2.LINE_AA)
        y += int(line_h * 1.6)
    col_w = w - 2 * margin
    while y < h - margin:
        n_lines = int(rng.integers(3, 9))
        for k in range(n_lines):
            if y > h - margin:
                break
            x = margin + (int(line_h) if k == 0 else 0)
            end = margin + col_w * (rng.uniform(0.3, 0.9) if k == n_lines - 1 else 1.0)
            while True:
                word = _words(rng, 1)
                (tw, _), _ = cv2.getTextSize(word, font, scale, 1)
                if x + tw > end:
                    break
                cv2.putText(page, word, (x, y), font, scale, ink, max(1, int(scale * 1.5)), cv2.LINE_AA)
                x += tw + int(line_h * 0.45)
            y += int(line_h * 1.45)
        y += int(line_h * 0.8)
        if rng.random() < 0.15 and y < h * 0.7:   # a figure or table
            fh = int(rng.uniform(0.1, 0.2) * h)
            box = page[y:y + fh, margin:margin + int(col_w * rng.uniform(0.5, 1.0))]
            box[:] = np.clip(box.astype(np.int16) - 10, 0, 255).astype(np.uint8)
            scatter_shapes(box, rng, 6, (6, max(8, fh / 2)), alpha_fill=False)
            y += fh + int(line_h)
    cv2.putText(page, str(int(rng.integers(1, 300))), (w // 2, h - margin // 2), font, scale, ink, 1, cv2.LINE_AA)
    return page


def logo_image(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A bold logo or poster: flat background, two to five large shapes, one bold word."""
    bg = np.array(_color(rng, False), np.float32)
    img = np.empty((h, w, 3), np.float32)
    img[:] = bg
    if rng.random() < 0.4:   # a soft two-tone gradient background
        other = np.array(_color(rng, False), np.float32)
        img += (other - bg) * np.linspace(0, 1, w, dtype=np.float32)[None, :, None]
    img = finish(img, rng, 1.5)
    s = min(w, h)
    for _ in range(int(rng.integers(2, 6))):
        col = _color(rng, True)
        cx, cy = int(rng.uniform(0.15, 0.85) * w), int(rng.uniform(0.15, 0.7) * h)
        r = int(rng.uniform(0.12, 0.3) * s)
        kind = int(rng.integers(0, 4))
        if kind == 0:
            cv2.circle(img, (cx, cy), r, col, -1 if rng.random() < 0.6 else max(6, r // 4), cv2.LINE_AA)
        elif kind == 1:
            a = rng.uniform(0, 2 * np.pi)
            pts = np.array([[cx + r * np.cos(a + k * 2 * np.pi / 3), cy + r * np.sin(a + k * 2 * np.pi / 3)]
                            for k in range(3)], np.int32)
            cv2.fillConvexPoly(img, pts, col, cv2.LINE_AA)
        elif kind == 2:
            box = cv2.boxPoints(((cx, cy), (2 * r, r * rng.uniform(0.4, 1.2)), rng.uniform(0, 90))).astype(np.int32)
            cv2.fillConvexPoly(img, box, col, cv2.LINE_AA)
        else:
            cv2.ellipse(img, (cx, cy), (r, r), rng.uniform(0, 360), 0, rng.uniform(120, 300), col, max(8, r // 3),
                        cv2.LINE_AA)
    word = random_word(rng, 3, 7).upper()
    font = int(rng.choice((cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_SIMPLEX)))
    thick = max(4, s // 40)
    (tw, th_), _ = cv2.getTextSize(word, font, 1.0, thick)
    scale = 0.8 * w / tw
    thick = max(4, int(thick * scale * 0.6))
    (tw, th_), _ = cv2.getTextSize(word, font, scale, thick)
    col = _color(rng, True)
    org = (int((w - tw) / 2), int(min(h - 0.06 * h, rng.uniform(0.75, 0.92) * h)))
    cv2.putText(img, word, org, font, scale, col, thick, cv2.LINE_AA)
    if rng.random() < 0.5:
        cv2.putText(img, _words(rng, 2), (org[0], int(org[1] + 0.06 * h)), cv2.FONT_HERSHEY_SIMPLEX, scale * 0.25,
                    col, max(1, thick // 5), cv2.LINE_AA)
    return img


def marker_texture(kind: str, rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """The marker image of a kind: "pattern" (`marker_image`), "photo", "text" or "logo"."""
    if kind == "pattern":
        return marker_image(rng, w, h)
    if kind == "photo":
        return photo_image(rng, w, h)
    if kind == "text":
        return text_page(rng, w, h)
    if kind == "logo":
        return logo_image(rng, w, h)
    raise ValueError(f"unknown marker kind {kind!r}")


def table_top_kind(kind: str, h: int, w: int, rng: np.random.Generator, px_per_m: float,
                   natural: bool = False) -> np.ndarray:
    """A table top: "desk" (`table_top`, wood covered in papers), "wood" (clean wood with a
    few things on it), "plain" (laminate with little texture) or "patterned" (a tablecloth)."""
    if kind == "desk":
        return table_top(h, w, rng, px_per_m, natural)
    area_m2 = h * w / px_per_m ** 2
    if kind == "wood":
        img = wood(h, w, rng, grain_px=rng.uniform(0.002, 0.005) * px_per_m + 1, natural=True)
        scatter_shapes(img, rng, int(3 * area_m2) + 2, (0.01 * px_per_m, 0.05 * px_per_m), contrast=True)
        for _ in range(int(rng.integers(0, 3))):
            pw = int(rng.uniform(0.12, 0.21) * px_per_m)
            paste_rotated(img, paper_patch(rng, pw, int(pw * 1.41)), (rng.uniform(0, w), rng.uniform(0, h)),
                          rng.uniform(0, 360))
        return img
    if kind == "plain":
        base = np.array(_tones(rng, np.array([[235, 236, 238], [200, 205, 210], [60, 62, 66], [180, 200, 215],
                                              [150, 150, 140]], np.float32), 1, 10)[0])
        field = value_noise(h, w, rng, base_cell=0.3 * px_per_m, octaves=5)
        img = finish(base + (field[..., None] - 0.5) * 10.0, rng, 1.5)
        for _ in range(int(rng.integers(1, 4))):   # a few faint stains or scratches
            c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
            col = tuple(float(x) for x in np.clip(base * rng.uniform(0.88, 0.97), 0, 255))
            if rng.random() < 0.5:
                cv2.circle(img, c, int(rng.uniform(0.01, 0.04) * px_per_m), col, 2, cv2.LINE_AA)
            else:
                d = (rng.uniform(-1, 1, 2) * 0.15 * px_per_m).astype(int)
                cv2.line(img, c, (c[0] + int(d[0]), c[1] + int(d[1])), col, 1, cv2.LINE_AA)
        for _ in range(int(rng.integers(0, 3))):   # a sticky note or a pen
            s = int(rng.uniform(0.05, 0.08) * px_per_m)
            note = np.empty((s, s, 3), np.uint8)
            note[:] = rng.integers(120, 256, 3)
            scatter_text(note, rng, 3, (s / 8, s / 4), dark=True)
            paste_rotated(img, note, (rng.uniform(0, w), rng.uniform(0, h)), rng.uniform(0, 360))
        return img
    if kind == "patterned":
        cloth = np.array([[50, 50, 180], [150, 90, 40], [60, 130, 60], [120, 170, 200], [90, 60, 120],
                          [40, 110, 190], [110, 110, 110]], np.float32)   # BGR: red, blue, green, beige, ...
        a = np.clip(cloth[rng.integers(0, len(cloth))] + rng.normal(0, 15, 3), 0, 255).astype(np.float32)
        b = np.clip(a + (rng.uniform(200, 245) - a) * rng.uniform(0.6, 0.95), 0, 255)
        cell = rng.uniform(0.02, 0.06) * px_per_m
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        style = int(rng.integers(0, 3))
        if style == 0:      # gingham checks
            fx = (np.floor(xx / cell) % 2)
            fy = (np.floor(yy / cell) % 2)
            field = 0.5 * (fx + fy)
        elif style == 1:    # stripes, a little irregular
            field = (np.sin(2 * np.pi * (xx + 0.3 * yy) / (2 * cell)) > rng.uniform(-0.5, 0.5)).astype(np.float32)
        else:               # polka dots on a field
            field = (((xx % (2 * cell)) - cell) ** 2 + ((yy % (2 * cell)) - cell) ** 2 < (0.45 * cell) ** 2)
            field = field.astype(np.float32)
        field = cv2.GaussianBlur(field, (0, 0), 1.0)
        img = a + (b - a) * field[..., None]
        # Folds and creases: soft low-frequency shading, so the cloth does not read as a print.
        img *= (0.88 + 0.2 * value_noise(h, w, rng, base_cell=0.25 * px_per_m, octaves=3))[..., None]
        img = finish(img, rng, 4.0)
        scatter_shapes(img, rng, int(2 * area_m2) + 2, (0.01 * px_per_m, 0.05 * px_per_m), contrast=True)
        return img
    raise ValueError(f"unknown table top {kind!r}")


def wall_paint(h: int, w: int, rng: np.random.Generator, px_per_m: float, paint: np.ndarray) -> np.ndarray:
    """A wall in a given paint colour: the preset wall's decorations on another base tone."""
    return surface(h, w, rng, px_per_m, "wall", tones=np.asarray(paint, np.float32)[None, :])


def shelf_front(h: int, w: int, rng: np.random.Generator, px_per_m: float) -> np.ndarray:
    """The front of a bookcase: wooden frame, boards, rows of book spines, a box or two."""
    img = wood(h, w, rng, grain_px=0.003 * px_per_m + 1, natural=True)
    inner = np.clip(img.astype(np.float32) * 0.45, 0, 255).astype(np.uint8)
    frame = max(3, int(0.02 * px_per_m))
    n = max(2, int(round(h / (0.33 * px_per_m))))
    for k in range(n):
        y0 = frame + k * (h - frame) // n
        y1 = (k + 1) * (h - frame) // n
        img[y0:y1, frame:w - frame] = inner[y0:y1, frame:w - frame]
        x = frame
        while x < w - frame - 4:
            if rng.random() < 0.08:      # a gap or a box
                x += int(rng.uniform(0.05, 0.2) * px_per_m)
                continue
            bw_ = int(rng.uniform(0.015, 0.05) * px_per_m) + 2
            bh_ = int(rng.uniform(0.55, 0.92) * (y1 - y0))
            col = tuple(int(c) for c in rng.integers(20, 220, 3))
            x1 = min(x + bw_, w - frame)
            cv2.rectangle(img, (x, y1 - bh_), (x1, y1), col, -1)
            cv2.rectangle(img, (x, y1 - bh_), (x1, y1), (20, 20, 20), 1)
            if bw_ > 8 and rng.random() < 0.5:
                cv2.line(img, (x + 2, y1 - bh_ // 2), (x1 - 2, y1 - bh_ // 2), (230, 230, 230), 1)
            x = x1 + int(rng.integers(0, 2))
    return img


def fabric(h: int, w: int, rng: np.random.Generator, px_per_m: float) -> np.ndarray:
    """Upholstery: a woven colour with fine noise and seams."""
    field = value_noise(h, w, rng, base_cell=0.02 * px_per_m + 2, octaves=4)
    img = finish(colorize(field, random_palette(rng, 3, 40, 200)), rng, 6.0)
    for _ in range(int(rng.integers(1, 3))):
        y = int(rng.uniform(0.1, 0.9) * h)
        cv2.line(img, (0, y), (w, y), tuple(int(c) for c in rng.integers(10, 80, 3)), 1, cv2.LINE_AA)
    return img
