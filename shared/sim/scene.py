"""A tabletop room as planar textured quads, with its ground truth geometry.

World frame: z up, floor at z = 0, table centred at the origin with edges along x / y,
table top at `table_height`. Units are metres. Every quad is `origin + s·u + t·v` for
(s, t) in [0, 1]², with texture pixel (0, 0) at `origin`, texture x along `u` and texture
y along `v`. As in an image seen by a camera (x right, y down, z forward), u × v points
away from the viewer, so the visible side is −(u × v) and textures never appear mirrored;
back faces are culled.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from coplanar.shared.sim import textures

TABLE_THICKNESS = 0.04
LEG_SIZE = 0.05
WALL_HEIGHT = 2.6
MARKER_PX = (640, 480)


@dataclasses.dataclass(frozen=True)
class Box:
    """An object standing on the table: centre of its footprint on the table top, size, yaw."""
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float


@dataclasses.dataclass(frozen=True)
class RoomSpec:
    """Everything that determines a rendered sequence; equal specs give identical files."""
    name: str
    table: tuple[float, float]
    room: tuple[float, float, float, float]       # x_min, x_max, y_min, y_max of the walls
    marker_xy: tuple[float, float]                # marker centre as a fraction of the table half sizes
    marker_yaw: float                             # radians, about world z
    marker_width: float
    boxes: tuple[tuple[float, float, float, float, float, float], ...]  # fx, fy, sx, sy, sz, yaw
    floor_boxes: tuple[tuple[float, float, float, float, float, float], ...]  # x, y, sx, sy, sz, yaw
    trajectory: str = "orbit"
    frames: int = 300
    fps: float = 30.0
    seed: int = 0
    width: int = 640
    height: int = 480
    fx: float = 525.0
    fy: float = 525.0
    distortion: tuple[float, float] = (0.0, 0.0)
    noise: bool = False
    blur: bool = False
    exposure_drift: bool = False
    table_height: float = 0.75
    # Fields of randomized rooms (`shared.sim.generator`); their defaults are the presets' look.
    marker_kind: str = "pattern"                  # "pattern", "photo", "text" or "logo"
    marker_aspect: float = 0.75                   # image height / width (0.75 = 4:3 landscape)
    table_top: str = "desk"                       # "desk", "wood", "plain" or "patterned"
    furniture: tuple[tuple[str, float, float, float, float, float, float], ...] = ()
    #   (kind, x, y, sx, sy, top height, yaw): kind "chair" (seat on legs, a backrest on its
    #   local +y side), "side-table" (top on legs) or "shelf" (a bookcase, front on local -y)
    wall_paint: tuple[float, float, float] | None = None   # BGR base tone of the walls (None: random)
    floor_style: str | None = None                # "wood", "stone" or "carpet" (None: random)
    principal_offset: tuple[float, float] = (0.0, 0.0)     # (cx, cy) minus the image centre, px
    exposure_steps: bool = False                  # sudden auto-exposure gain steps that settle
    jpeg_quality: int = 0                         # > 0: every frame JPEG-encoded at this quality
    trajectory_params: tuple[tuple[str, float], ...] = ()  # named parameters of the path
    natural_wood: bool = False                    # wooden surfaces never stray to olive tones

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def hash_dict(self) -> dict:
        """`as_dict` without the fields added for randomized rooms where they hold their
        defaults, so the presets keep the spec hashes (and caches) they had before."""
        d = self.as_dict()
        for f in dataclasses.fields(self):
            if f.name in OPTIONAL_FIELDS and getattr(self, f.name) == f.default:
                del d[f.name]
        return d


OPTIONAL_FIELDS = ("marker_kind", "marker_aspect", "table_top", "furniture", "wall_paint", "floor_style",
                   "principal_offset", "exposure_steps", "jpeg_quality", "trajectory_params", "natural_wood")
MARKER_KINDS = ("pattern", "photo", "text", "logo")
TABLE_TOPS = ("desk", "wood", "plain", "patterned")
FURNITURE_KINDS = ("chair", "side-table", "shelf")
CHAIR_BACK = 0.42          # backrest height above the seat, m


PRESETS: dict[str, RoomSpec] = {
    "room-a": RoomSpec(
        name="room-a", table=(1.2, 0.8), room=(-2.4, 2.6, -3.1, 1.9),
        marker_xy=(0.30, -0.55), marker_yaw=math.radians(8.0), marker_width=0.20,
        boxes=((-0.62, 0.45, 0.18, 0.12, 0.20, 0.3), (0.70, 0.55, 0.09, 0.09, 0.24, -0.2),
               (-0.15, 0.62, 0.22, 0.10, 0.08, 0.05)),
        floor_boxes=((2.1, 1.2, 0.6, 0.45, 0.9, 0.0), (-2.0, -1.5, 0.5, 0.8, 0.7, 0.1)),
        seed=1,
    ),
    "room-b": RoomSpec(
        name="room-b", table=(1.6, 0.9), room=(-3.0, 3.0, -3.3, 2.2),
        marker_xy=(-0.25, -0.50), marker_yaw=math.radians(-12.0), marker_width=0.20,
        boxes=((0.55, 0.40, 0.16, 0.16, 0.28, 0.6), (-0.70, 0.50, 0.24, 0.14, 0.12, -0.1),
               (0.10, 0.60, 0.10, 0.10, 0.18, 0.0), (0.80, -0.45, 0.12, 0.08, 0.10, 0.9)),
        floor_boxes=((2.5, 1.6, 0.8, 0.5, 1.1, 0.0), (-2.4, 1.5, 0.5, 0.5, 0.5, 0.4),
                     (2.3, -2.2, 0.6, 0.6, 0.75, 0.2)),
        seed=2,
    ),
    "room-c": RoomSpec(
        name="room-c", table=(1.0, 1.0), room=(-2.2, 2.5, -3.0, 1.7),
        marker_xy=(0.10, -0.52), marker_yaw=math.radians(3.0), marker_width=0.20,
        boxes=((-0.55, 0.55, 0.14, 0.14, 0.22, 0.4), (0.60, 0.35, 0.20, 0.12, 0.10, -0.5)),
        floor_boxes=((-1.8, 1.1, 0.7, 0.5, 0.8, 0.0),),
        seed=3,
    ),
}


def marker_px(spec: RoomSpec) -> tuple[int, int]:
    """(width, height) of the marker image in pixels: the long side 640, sides multiples of 16."""
    if spec.marker_aspect == 0.75:
        return MARKER_PX
    if spec.marker_aspect <= 1.0:
        return 640, int(16 * round(640 * spec.marker_aspect / 16))
    return int(16 * round(640 / spec.marker_aspect / 16)), 640


def marker_geometry(spec: RoomSpec) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(T_world_marker (4, 4), corners (4, 3) of image pixels (0,0) (W,0) (W,H) (0,H), width m,
    height m) from the spec alone (no textures)."""
    W, D = spec.table
    H = spec.table_height
    wpx, hpx = marker_px(spec)
    mw = spec.marker_width
    mh = mw * hpx / wpx
    mc = np.array([spec.marker_xy[0] * W / 2, spec.marker_xy[1] * D / 2, H])
    c, s = math.cos(spec.marker_yaw), math.sin(spec.marker_yaw)
    ax = np.array([c, s, 0.0])
    ay = np.array([-s, c, 0.0])
    T_wm = np.eye(4)
    T_wm[:3, 0], T_wm[:3, 1], T_wm[:3, 2], T_wm[:3, 3] = ax, ay, (0, 0, 1), mc
    tl = mc - ax * mw / 2 + ay * mh / 2
    corners = np.array([tl, tl + ax * mw, tl + ax * mw - ay * mh, tl - ay * mh])
    return T_wm, corners, mw, mh


def _rect(cx: float, cy: float, sx: float, sy: float, yaw: float, z: float) -> np.ndarray:
    """(4, 3) corners of a yawed rectangle at height z, counter-clockwise seen from above."""
    c, s = math.cos(yaw), math.sin(yaw)
    ex, ey = np.array([c, s]) * sx / 2, np.array([-s, c]) * sy / 2
    ctr = np.array([cx, cy])
    xy = [ctr - ex - ey, ctr + ex - ey, ctr + ex + ey, ctr - ex + ey]
    return np.array([[p[0], p[1], z] for p in xy])


def planes(spec: RoomSpec) -> list[dict]:
    """Every horizontal surface but the table top: the floor, the tops of the furniture on
    the floor (`floor_boxes`, then `furniture`: chair seats, side tables, shelves) and of the
    boxes on the table. Each {name, kind, height, corners (4 × xyz, CCW from above)}."""
    x0, x1, y0, y1 = spec.room
    W, D = spec.table
    out = [{"name": "floor", "kind": "floor", "height": 0.0,
            "corners": [[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]]}]
    for i, (px, py, bx, by, bz, yaw) in enumerate(spec.floor_boxes):
        out.append({"name": f"furniture{i}.top", "kind": "cabinet", "height": bz,
                    "corners": _rect(px, py, bx, by, yaw, bz).tolist()})
    for i, (kind, px, py, bx, by, top, yaw) in enumerate(spec.furniture):
        out.append({"name": f"{kind}{i}.top", "kind": kind, "height": top,
                    "corners": _rect(px, py, bx, by, yaw, top).tolist()})
    for i, (fx, fy, bx, by, bz, yaw) in enumerate(spec.boxes):
        z = spec.table_height + bz
        out.append({"name": f"box{i}.top", "kind": "box", "height": z,
                    "corners": _rect(fx * W / 2, fy * D / 2, bx, by, yaw, z).tolist()})
    return out


@dataclasses.dataclass
class Quad:
    name: str
    origin: np.ndarray     # (3,)
    u: np.ndarray          # (3,) world vector spanning texture width
    v: np.ndarray          # (3,) world vector spanning texture height
    levels: list[np.ndarray]   # texture pyramid, level 0 first
    decal: bool = False    # coplanar with, and drawn over, an earlier quad

    @property
    def normal(self) -> np.ndarray:
        """Unit normal of the visible side."""
        return _visible_normal(self.u, self.v)


def _visible_normal(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    n = -np.cross(u, v)
    return n / np.linalg.norm(n)


@dataclasses.dataclass
class Scene:
    spec: RoomSpec
    quads: list[Quad]
    marker: np.ndarray                 # the exact marker image used as texture
    T_world_marker: np.ndarray         # (4, 4)
    marker_corners: np.ndarray         # (4, 3) world corners of image pixels (0,0), (W,0), (W,H), (0,H)
    table_corners: np.ndarray          # (4, 3) CCW seen from above
    boxes: list[Box]

    def description(self) -> dict:
        s = self.spec
        _, _, mw, mh = marker_geometry(s)
        wpx, hpx = marker_px(s)
        return {
            "name": s.name,
            "table": {
                "size": list(s.table),
                "height": s.table_height,
                "plane": {"normal": [0.0, 0.0, 1.0], "offset": -s.table_height},
                "corners": self.table_corners.tolist(),
            },
            "marker": {
                "T_world_marker": self.T_world_marker.tolist(),
                "corners": self.marker_corners.tolist(),
                "width_m": mw,
                "height_m": mh,
                "width_px": wpx,
                "height_px": hpx,
                "image": "marker.png",
                "kind": s.marker_kind,
            },
            "boxes": [{"center": list(b.center), "size": list(b.size), "yaw": b.yaw} for b in self.boxes],
            "room": {"x_min": s.room[0], "x_max": s.room[1], "y_min": s.room[2], "y_max": s.room[3],
                     "wall_height": WALL_HEIGHT},
            "planes": planes(s),
            "furniture": [{"kind": k, "center": [x, y], "size": [sx, sy], "top": top, "yaw": yaw}
                          for k, x, y, sx, sy, top, yaw in s.furniture],
            "table_top": s.table_top,
        }


def _tex_size(extent_m: float, px_per_m: float, cap: int) -> int:
    """Texture side in pixels: a multiple of 64 so the pyramid halves exactly."""
    return int(min(cap, max(64, 64 * math.ceil(extent_m * px_per_m / 64))))


LIGHT = np.array([0.4, -0.3, 1.0]) / np.linalg.norm([0.4, -0.3, 1.0])   # towards a window high to one side
AMBIENT, DIFFUSE = 0.62, 0.38


def _quad(name: str, origin, u, v, img: np.ndarray, decal: bool = False) -> Quad:
    """A quad with its texture lit once by a distant light (flat shading is exact for a
    plane): faces of one box differ in brightness, which reads as 3D to people and depth
    networks alike. Normalised so upward faces (floor, table top, the marker) keep their
    texture exactly: marker.png is byte for byte what the camera sees, before effects."""
    u, v = np.asarray(u, float), np.asarray(v, float)
    shade = (AMBIENT + DIFFUSE * max(0.0, float(_visible_normal(u, v) @ LIGHT))) / (AMBIENT + DIFFUSE * LIGHT[2])
    if abs(shade - 1.0) > 1e-9:
        img = np.clip(img.astype(np.float32) * min(shade, 1.0) + 0.5, 0, 255).astype(np.uint8)
    return Quad(name, np.asarray(origin, float), u, v, textures.pyramid(img), decal)


def _textured(rng: np.random.Generator, w_m: float, h_m: float, px_per_m: float, kind: str,
              cap: int = 2048, **kw) -> np.ndarray:
    return textures.surface(_tex_size(h_m, px_per_m, cap), _tex_size(w_m, px_per_m, cap), rng, px_per_m, kind, **kw)


def _box_quads(name: str, center_xy, z0: float, size, yaw: float, rng: np.random.Generator,
               px_per_m: float, kind: str, top: bool = True, front=None, top_tex=None,
               natural: bool = False) -> list[Quad]:
    """The visible faces of an upright box: four sides (outward normals) and the top.

    `front(h, w, rng, px_per_m)` makes the texture of the side facing local -y (side0), and
    `top_tex` that of the top, instead of `kind`'s."""
    sx, sy, sz = size
    c, s = math.cos(yaw), math.sin(yaw)
    ex = np.array([c, s, 0.0]) * sx
    ey = np.array([-s, c, 0.0]) * sy
    ez = np.array([0.0, 0.0, sz])
    base = np.array([center_xy[0], center_xy[1], z0]) - ex / 2 - ey / 2
    p000, p100, p110, p010 = base, base + ex, base + ex + ey, base + ey
    faces = [(p000 + ez, ex, -ez, sx), (p100 + ez, ey, -ez, sy), (p110 + ez, -ex, -ez, sx),
             (p010 + ez, -ey, -ez, sy)]
    box_c = np.array([center_xy[0], center_xy[1], z0 + sz / 2])
    quads = []
    for i, (o, u, v, w_m) in enumerate(faces):
        if np.dot(_visible_normal(u, v), o + u / 2 + v / 2 - box_c) < 0:   # seen from outside
            o, u = o + u, -u
        if i == 0 and front is not None:
            img = front(_tex_size(sz, px_per_m, 1024), _tex_size(w_m, px_per_m, 1024), rng, px_per_m)
        else:
            img = _textured(rng, w_m, sz, px_per_m, kind, 1024, **({"natural": True} if natural else {}))
        quads.append(_quad(f"{name}.side{i}", o, u, v, img))
    if top:
        if top_tex is not None:
            img = top_tex(_tex_size(sy, px_per_m, 1024), _tex_size(sx, px_per_m, 1024), rng, px_per_m)
        else:
            img = _textured(rng, sx, sy, px_per_m, kind, 1024, **({"natural": True} if natural else {}))
        quads.append(_quad(f"{name}.top", p010 + ez, ex, -ey, img))
    return quads


def build_scene(spec: RoomSpec) -> Scene:
    """All textures and quads of a room (deterministic from `spec.seed`).

    Cached per room geometry and seed: texture synthesis costs seconds, and a demo renders
    the same room along several trajectories. Scenes are never modified after building."""
    camera_only = {f.name: f.default for f in dataclasses.fields(RoomSpec)
                   if f.name not in _SCENE_FIELDS}
    return _build_scene(dataclasses.replace(spec, **camera_only))


_SCENE_FIELDS = ("name", "table", "room", "marker_xy", "marker_yaw", "marker_width", "boxes", "floor_boxes",
                 "seed", "table_height", "marker_kind", "marker_aspect", "table_top", "furniture", "wall_paint",
                 "floor_style", "natural_wood")


@functools.lru_cache(maxsize=4)
def _build_scene(spec: RoomSpec) -> Scene:
    root = np.random.SeedSequence([spec.seed, 0xC0])
    streams = iter(np.random.default_rng(s) for s in root.spawn(64))
    W, D = spec.table
    H = spec.table_height
    x0, x1, y0, y1 = spec.room
    quads: list[Quad] = []

    # Room: floor, walls (seen from inside), ceiling.
    quads.append(_quad("floor", (x0, y1, 0.0), (x1 - x0, 0, 0), (0, y0 - y1, 0),
                       _textured(next(streams), x1 - x0, y1 - y0, 350, "floor", style=spec.floor_style,
                                 natural=spec.natural_wood)))
    paint = None if spec.wall_paint is None else np.asarray(spec.wall_paint, np.float32)[None, :]
    # Clockwise seen from above, so each wall's visible side faces into the room.
    walls = [((x1, y0), (x0, y0)), ((x0, y0), (x0, y1)), ((x0, y1), (x1, y1)), ((x1, y1), (x1, y0))]
    for i, (a, b) in enumerate(walls):
        a3 = np.array([a[0], a[1], WALL_HEIGHT])
        u = np.array([b[0] - a[0], b[1] - a[1], 0.0])
        quads.append(_quad(f"wall{i}", a3, u, (0, 0, -WALL_HEIGHT),
                           _textured(next(streams), float(np.linalg.norm(u)), WALL_HEIGHT, 260, "wall", tones=paint)))
    quads.append(_quad("ceiling", (x0, y0, WALL_HEIGHT), (x1 - x0, 0, 0), (0, y1 - y0, 0),
                       _textured(next(streams), x1 - x0, y1 - y0, 120, "ceiling")))

    # Table: legs, the four edges of the slab, then the top (texture x along world x, y along -y).
    top_px = 1100.0
    for i, (sx, sy) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
        cxy = (sx * (W / 2 - LEG_SIZE), sy * (D / 2 - LEG_SIZE))
        quads += _box_quads(f"leg{i}", cxy, 0.0, (LEG_SIZE, LEG_SIZE, H - TABLE_THICKNESS), 0.0,
                            next(streams), 400, "leg", top=False, natural=spec.natural_wood)
    quads += _box_quads("table", (0.0, 0.0), H - TABLE_THICKNESS, (W, D, TABLE_THICKNESS), 0.0,
                        next(streams), 600, "side", top=False, natural=spec.natural_wood)
    top_img = textures.table_top_kind(spec.table_top, _tex_size(D, top_px, 2048), _tex_size(W, top_px, 2048),
                                      next(streams), top_px, spec.natural_wood)
    quads.append(_quad("table.top", (-W / 2, D / 2, H), (W, 0, 0), (0, -D, 0), top_img))
    table_corners = np.array([[-W / 2, -D / 2, H], [W / 2, -D / 2, H], [W / 2, D / 2, H], [-W / 2, D / 2, H]])

    # Marker: flat on the table, face up. Frame: origin at its centre, x along image width,
    # y toward the image's top edge, z out of the face (world up), as Vuforia/ArUco do.
    marker = textures.marker_texture(spec.marker_kind, next(streams), *marker_px(spec))
    T_wm, marker_corners, mw, mh = marker_geometry(spec)
    ax, ay, tl = T_wm[:3, 0], T_wm[:3, 1], marker_corners[0]
    quads.append(_quad("marker", tl, ax * mw, -ay * mh, marker, decal=True))

    # Objects on the table and furniture on the floor.
    boxes = []
    for i, (fx, fy, bx, by, bz, yaw) in enumerate(spec.boxes):
        ctr = (fx * W / 2, fy * D / 2)
        boxes.append(Box((ctr[0], ctr[1], H), (bx, by, bz), yaw))
        quads += _box_quads(f"box{i}", ctr, H, (bx, by, bz), yaw, next(streams), 900, "box")
    for i, (px, py, bx, by, bz, yaw) in enumerate(spec.floor_boxes):
        quads += _box_quads(f"furniture{i}", (px, py), 0.0, (bx, by, bz), yaw, next(streams), 300, "box")
    quads += _furniture_quads(spec)

    return Scene(spec, quads, marker, T_wm, marker_corners, table_corners, boxes)


def _furniture_quads(spec: RoomSpec) -> list[Quad]:
    """Chairs, side tables and shelves (`spec.furniture`), from their own random streams."""
    quads: list[Quad] = []
    for i, (kind, px, py, sx, sy, top, yaw) in enumerate(spec.furniture):
        root = np.random.SeedSequence([spec.seed, 0xC1, i])
        streams = iter(np.random.default_rng(s) for s in root.spawn(8))
        c, s = math.cos(yaw), math.sin(yaw)
        ex, ey = np.array([c, s]), np.array([-s, c])
        name = f"{kind}{i}"
        if kind == "shelf":
            quads += _box_quads(name, (px, py), 0.0, (sx, sy, top), yaw, next(streams), 250, "side",
                                front=textures.shelf_front, natural=True,
                                top_tex=lambda h, w, r, p: textures.wood(h, w, r, natural=True))
            continue
        slab = 0.05 if kind == "chair" else 0.03
        leg = 0.04
        top_tex = textures.fabric if kind == "chair" else \
            (lambda h, w, r, p: textures.table_top_kind(("wood", "plain", "patterned")[int(r.integers(0, 3))],
                                                         h, w, r, p))
        quads += _box_quads(f"{name}.seat", (px, py), top - slab, (sx, sy, slab), yaw, next(streams), 500, "side",
                            top_tex=top_tex, natural=True)
        leg_rng = next(streams)
        for k, (a, b) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
            cxy = np.array([px, py]) + ex * a * (sx / 2 - leg) + ey * b * (sy / 2 - leg)
            quads += _box_quads(f"{name}.leg{k}", tuple(cxy), 0.0, (leg, leg, top - slab), yaw, leg_rng, 300,
                                "leg", top=False, natural=True)
        if kind == "chair":   # a backrest on the far side (local +y)
            cxy = np.array([px, py]) + ey * (sy / 2 - 0.02)
            quads += _box_quads(f"{name}.back", tuple(cxy), top, (sx, 0.04, CHAIR_BACK), yaw, next(streams), 400,
                                "side", natural=True)
    return quads
