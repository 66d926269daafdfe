"""Randomized tabletop rooms for a generalization suite: `random_room(seed)`.

Everything the presets hold fixed is drawn from the seed: the table (0.6–2.0 × 0.6–1.2 m,
0.68–0.80 m high, its top wood, plain, patterned or a cluttered desk), the marker (a
photograph, a printed page, a logo or the preset pattern; 0.10–0.30 m wide, 4:3, 3:2, 1:1,
3:4 or A4; anywhere on the table, any yaw), 0–4 boxes beside it, chairs, a side table and a
shelf around it, the room and its paint, the camera (fx = fy in 450–650, principal point
near the centre, radial distortion half the time), camera effects (noise, motion blur,
exposure drift, auto-exposure steps, JPEG at quality 75) and the path ("marker-first",
"walk-up", "seated-sway" or "orbit", see `trajectories`).

A draw is kept only if the path stays inside the room, above the floor, clear of the
table, the boxes and the furniture, and — except for "seated-sway", where a grazing view
is the point — the marker is at some frame ≥ 80 px (square root of its area), ≤ 60° from
frontal and fully in view; otherwise the next draw of the same seed is tried. Equal seeds
give equal specs, hence identical renders.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from coplanar.shared.sim import trajectories, visibility
from coplanar.shared.sim.scene import RoomSpec, marker_geometry, marker_px

MARKER_ASPECTS = {"photo": (0.75, 0.6667, 1.0, 1.3333), "text": (1.4142, 0.7071), "logo": (1.0, 0.75, 1.4142),
                  "pattern": (0.75, 1.0, 1.4142)}
WALL_PAINTS = ((200, 214, 226), (214, 222, 228), (186, 200, 170), (205, 190, 160), (170, 190, 210),
               (150, 160, 165), (210, 210, 214), (160, 185, 200), (120, 140, 150), (225, 228, 230))   # BGR
CLEARANCE = 0.3           # m between the camera path and furniture, walls
MAX_DRAWS = 200


def _r(x: float, nd: int = 3) -> float:
    return round(float(x), nd)


def _rect_xy(cx: float, cy: float, sx: float, sy: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    ex, ey = np.array([c, s]) * sx / 2, np.array([-s, c]) * sy / 2
    ctr = np.array([cx, cy])
    return np.array([ctr - ex - ey, ctr + ex - ey, ctr + ex + ey, ctr - ex + ey])


def _dist_to_rect(P: np.ndarray, cx: float, cy: float, sx: float, sy: float, yaw: float) -> np.ndarray:
    """Horizontal distance (N,) of points P (N, ≥2) from a yawed rectangle (0 inside)."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = P[:, :2] - (cx, cy)
    lx, ly = np.abs(d @ (c, s)) - sx / 2, np.abs(d @ (-s, c)) - sy / 2
    return np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))


def _rects_overlap(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """Separating-axis test of two convex quads (4, 2), grown by `gap`."""
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            n = np.array([-e[1], e[0]]) / np.linalg.norm(e)
            pa, pb = a @ n, b @ n
            if pa.max() + gap < pb.min() or pb.max() + gap < pa.min():
                return False
    return True


def _draw_marker(rng: np.random.Generator, W: float, D: float):
    kind = ("photo", "text", "logo", "pattern")[int(rng.integers(0, 4))]
    width = _r(rng.uniform(0.10, 0.30))
    aspect = float(rng.choice(MARKER_ASPECTS[kind]))
    probe = RoomSpec(name="probe", table=(W, D), room=(-1, 1, -1, 1), marker_xy=(0, 0), marker_yaw=0.0,
                     marker_width=width, boxes=(), floor_boxes=(), marker_aspect=aspect)
    wpx, hpx = marker_px(probe)
    mh = width * hpx / wpx
    for _ in range(50):
        yaw = float(rng.uniform(-math.pi, math.pi))
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        ex, ey = c * width / 2 + s * mh / 2, s * width / 2 + c * mh / 2
        fx, fy = W / 2 - ex - 0.03, D / 2 - ey - 0.03
        if fx > 0 and fy > 0:
            x, y = rng.uniform(-fx, fx), rng.uniform(-fy, fy)
            return kind, width, aspect, (_r(x / (W / 2), 4), _r(y / (D / 2), 4)), _r(yaw, 4)
    return None


def _draw_boxes(rng: np.random.Generator, W: float, D: float, marker_poly: np.ndarray):
    boxes, polys = [], [marker_poly]
    for _ in range(int(rng.integers(0, 5))):
        for _try in range(20):
            sx, sy, sz = _r(rng.uniform(0.06, 0.3)), _r(rng.uniform(0.06, 0.3)), _r(rng.uniform(0.03, 0.3))
            yaw = _r(rng.uniform(-math.pi, math.pi), 4)
            r = 0.5 * math.hypot(sx, sy)
            if W / 2 - r - 0.02 <= 0 or D / 2 - r - 0.02 <= 0:
                continue
            hx, hy = W / 2 - r - 0.02, D / 2 - r - 0.02
            x, y = rng.uniform(-hx, hx), rng.uniform(-hy, hy)
            fx, fy = _r(x / (W / 2), 4), _r(y / (D / 2), 4)
            poly = _rect_xy(fx * W / 2, fy * D / 2, sx, sy, yaw)
            if any(_rects_overlap(poly, q, 0.04) for q in polys):
                continue
            boxes.append((fx, fy, sx, sy, sz, yaw))
            polys.append(poly)
            break
    return tuple(boxes)


def _path_ok(spec: RoomSpec, C: np.ndarray) -> bool:
    """Inside the room, above the floor, not through the table top or a box."""
    x0, x1, y0, y1 = spec.room
    if (C[:, 0].min() < x0 + CLEARANCE or C[:, 0].max() > x1 - CLEARANCE or C[:, 1].min() < y0 + CLEARANCE
            or C[:, 1].max() > y1 - CLEARANCE or C[:, 2].min() < 0.5):
        return False
    W, D = spec.table
    H = spec.table_height
    over = _dist_to_rect(C, 0.0, 0.0, W, D, 0.0) < 0.05
    if np.any(C[over, 2] < H + 0.15):
        return False
    for fx, fy, bx, by, bz, yaw in spec.boxes:
        near = _dist_to_rect(C, fx * W / 2, fy * D / 2, bx, by, yaw) < 0.1
        if np.any(C[near, 2] < H + bz + 0.15):
            return False
    return True


def _draw_furniture(rng: np.random.Generator, spec: RoomSpec, C: np.ndarray, seat_edge: int | None):
    """Chairs beside the table, a second smaller table and a shelf against a wall, each
    kept only where it is clear of the camera path, the table and the other pieces."""
    W, D = spec.table
    x0, x1, y0, y1 = spec.room
    table_poly = _rect_xy(0, 0, W, D, 0)
    placed: list[tuple] = []
    polys: list[np.ndarray] = []

    def try_place(kind, make, tries=12, may_tuck=False):
        for _ in range(tries):
            item = make()
            if item is None:
                continue
            _, cx, cy, sx, sy, top, yaw = item
            poly = _rect_xy(cx, cy, sx, sy, yaw)
            foot = _rect_xy(cx, cy, sx, sy + (0.04 if kind == "chair" else 0.0), yaw)
            if foot[:, 0].min() < x0 + 0.02 or foot[:, 0].max() > x1 - 0.02 or foot[:, 1].min() < y0 + 0.02 \
                    or foot[:, 1].max() > y1 - 0.02:
                continue
            if not may_tuck and _rects_overlap(poly, table_poly, 0.05):
                continue
            if any(_rects_overlap(poly, q, 0.05) for q in polys):
                continue
            if _dist_to_rect(C, cx, cy, sx, sy, yaw).min() < CLEARANCE:
                continue
            placed.append(item)
            polys.append(poly)
            return

    edges = [e for e in range(4) if e != seat_edge]
    for _ in range(int(rng.integers(1, 3)) if rng.random() < 0.6 else 0):
        def chair():
            e = int(rng.choice(edges))
            out, along, half = trajectories._edge(spec, e)
            half_along = W / 2 if e in (0, 2) else D / 2
            size = _r(rng.uniform(0.42, 0.48))
            ctr = (half + rng.uniform(0.1, 0.35)) * out + rng.uniform(-0.6, 0.6) * half_along * along
            yaw = math.atan2(-out[0], out[1]) + rng.normal(0, 0.15)     # backrest away from the table
            return ("chair", _r(ctr[0]), _r(ctr[1]), size, size, _r(rng.uniform(0.42, 0.48)), _r(yaw, 4))
        try_place("chair", chair, may_tuck=True)
    if rng.random() < 0.4:
        def side_table():
            sw = _r(rng.uniform(0.4, 0.8))
            sd = _r(rng.uniform(0.35, min(0.6, sw)))
            e = int(rng.integers(0, 4))
            out, along, half = trajectories._edge(spec, e)
            ctr = (half + rng.uniform(0.5, 1.3)) * out + rng.uniform(-1.0, 1.0) * along
            return ("side-table", _r(ctr[0]), _r(ctr[1]), sw, sd, _r(rng.uniform(0.35, 0.70)),
                    _r(rng.uniform(-math.pi, math.pi), 4))
        try_place("side-table", side_table)
    if rng.random() < 0.5:
        def shelf():
            length, depth = _r(rng.uniform(0.6, 1.6)), _r(rng.uniform(0.25, 0.35))
            wall = int(rng.integers(0, 4))
            if wall in (0, 2):     # walls y = y0 / y1: the shelf runs along x
                x = rng.uniform(x0 + length / 2 + 0.05, x1 - length / 2 - 0.05)
                y = y0 + depth / 2 + 0.03 if wall == 0 else y1 - depth / 2 - 0.03
                yaw = math.pi if wall == 0 else 0.0
            else:
                y = rng.uniform(y0 + length / 2 + 0.05, y1 - length / 2 - 0.05)
                x = x1 - depth / 2 - 0.03 if wall == 1 else x0 + depth / 2 + 0.03
                yaw = -math.pi / 2 if wall == 1 else math.pi / 2
            return ("shelf", _r(x), _r(y), length, depth, _r(rng.uniform(0.9, 1.4)), _r(yaw, 4))
        try_place("shelf", shelf)
    return tuple(placed)


def _furniture_ok(spec: RoomSpec, C: np.ndarray) -> bool:
    for kind, cx, cy, sx, sy, _top, yaw in spec.furniture:
        if _dist_to_rect(C, cx, cy, sx, sy + (0.04 if kind == "chair" else 0.0), yaw).min() < CLEARANCE:
            return False
    return True


def _one_draw(seed: int, draw: int, kind: str, frames: int) -> RoomSpec | None:
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5A, draw]))
    W = _r(rng.uniform(0.6, 2.0), 2)
    D = _r(rng.uniform(0.6, min(W, 1.2)), 2)
    H = _r(rng.uniform(0.68, 0.80))
    m = _draw_marker(rng, W, D)
    if m is None:
        return None
    marker_kind, mw, aspect, mxy, myaw = m
    base = RoomSpec(name=f"random-{seed}", table=(W, D), room=(-10.0, 10.0, -10.0, 10.0), marker_xy=mxy,
                    marker_yaw=myaw, marker_width=mw, boxes=(), floor_boxes=(), trajectory=kind, frames=frames,
                    seed=seed, table_height=H, marker_kind=marker_kind, marker_aspect=aspect)
    marker_poly = marker_geometry(base)[1][:, :2]
    boxes = _draw_boxes(rng, W, D, marker_poly)
    f = _r(rng.uniform(450, 650), 1)
    dist = (_r(rng.uniform(-0.25, 0.05), 4), _r(rng.uniform(-0.05, 0.1), 4)) if rng.random() < 0.5 else (0.0, 0.0)
    spec = dataclasses.replace(
        base, boxes=boxes, fx=f, fy=f, distortion=dist,
        principal_offset=(_r(np.clip(rng.normal(0, 4), -10, 10), 1), _r(np.clip(rng.normal(0, 4), -10, 10), 1)),
        noise=bool(rng.random() < 0.5), blur=bool(rng.random() < 0.4), exposure_drift=bool(rng.random() < 0.3),
        exposure_steps=bool(rng.random() < 0.4), jpeg_quality=75 if rng.random() < 0.4 else 0,
        table_top=("desk", "wood", "plain", "patterned")[int(rng.choice(4, p=(0.25, 0.3, 0.2, 0.25)))],
        wall_paint=tuple(float(c) for c in WALL_PAINTS[int(rng.integers(0, len(WALL_PAINTS)))]),
        floor_style=("wood", "stone", "carpet")[int(rng.integers(0, 3))], natural_wood=True)
    spec = dataclasses.replace(spec, trajectory_params=trajectories.draw_params(kind, spec, rng))
    # The path is judged over at least 10 s, so a short render (frames=5) is the start of
    # the same room as a long one.
    long = dataclasses.replace(spec, frames=max(frames, 300))
    _, T = trajectories.poses(long)
    C = T[:, :3, 3]
    # The room: around the path and the table with a margin, at least 3 × 3 m.
    lo = np.minimum(C[:, :2].min(axis=0), [-W / 2, -D / 2]) - rng.uniform(0.5, 1.4, 2)
    hi = np.maximum(C[:, :2].max(axis=0), [W / 2, D / 2]) + rng.uniform(0.5, 1.4, 2)
    for k in range(2):
        short = 3.0 - (hi[k] - lo[k])
        if short > 0:
            lo[k] -= short / 2
            hi[k] += short / 2
    spec = dataclasses.replace(spec, room=(_r(math.floor(lo[0] * 100) / 100, 2), _r(math.ceil(hi[0] * 100) / 100, 2),
                                           _r(math.floor(lo[1] * 100) / 100, 2), _r(math.ceil(hi[1] * 100) / 100, 2)))
    seat_edge = int(dict(spec.trajectory_params)["edge"]) if "edge" in dict(spec.trajectory_params) else None
    spec = dataclasses.replace(spec, furniture=_draw_furniture(rng, spec, C, seat_edge))
    if not _path_ok(spec, C) or not _furniture_ok(spec, C):
        return None
    if kind != "seated-sway" and visibility.best_frame(visibility.marker_visibility(long, T)) is None:
        return None
    return spec


def random_room(seed: int, trajectory: str | None = None, frames: int = 300) -> RoomSpec:
    """A randomized room from `seed` (≥ 0), along `trajectory` (one of
    `trajectories.RANDOM_TRAJECTORIES`, or any preset path; drawn from the seed if None)."""
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, not {seed!r}")
    if frames < 1:
        raise ValueError("frames must be ≥ 1")
    if trajectory is None:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5A]))
        trajectory = trajectories.RANDOM_TRAJECTORIES[int(rng.integers(0, len(trajectories.RANDOM_TRAJECTORIES)))]
    if trajectory not in trajectories.ALL_TRAJECTORIES:
        raise ValueError(f"unknown trajectory {trajectory!r}; choose one of "
                         f"{', '.join(trajectories.RANDOM_TRAJECTORIES)}")
    for draw in range(MAX_DRAWS):
        spec = _one_draw(int(seed), draw, trajectory, frames)
        if spec is not None:
            return spec
    raise RuntimeError(f"no valid {trajectory} room in {MAX_DRAWS} draws of seed {seed}")

