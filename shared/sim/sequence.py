"""Turn a room spec into a TUM RGB-D sequence on disk (or into frames in memory).

The files are exactly the TUM RGB-D layout plus the ground truth a test needs:
rgb.txt, rgb/<t>.png, depth.txt, depth/<t>.png (uint16, metres × 5000), groundtruth.txt
(camera-to-world), camera.yaml (ORB-SLAM2 settings), marker.png and scene.json.
scene.json is written last and carries a hash of the spec, so a folder with a matching
scene.json is a complete render of the same spec and is reused as it is.

scene.json (world frame: z up, floor z = 0, table centred at the origin, metres):
    name, trajectory, seed, frames, depth_factor (5000), spec (every RoomSpec field),
    spec_hash, render_version, effects {noise, blur, exposure_drift, exposure_steps, jpeg_quality}
    camera  {fx, fy, cx, cy, dist [k1 k2 p1 p2 k3], width, height, fps}
    table   {size [W, D], height, plane {normal [0,0,1], offset -height} (n·x + offset = 0),
             corners [4 × [x, y, z]] counter-clockwise seen from above}
    marker  {T_world_marker 4×4 (origin at the centre, x along the image width, y toward
             the image's top edge, z out of the face = world up), corners [4 × xyz] of
             image pixels (0,0) (W,0) (W,H) (0,H), width_m, height_m, width_px, height_px,
             image "marker.png"}
    boxes   [{center [x, y, z] (footprint centre on the table top), size [sx, sy, sz], yaw}]
    room    {x_min, x_max, y_min, y_max, wall_height}
    marker also has kind ("pattern", "photo", "text", "logo"); table_top (its texture kind)
    planes  [{name, kind, height, corners [4 × xyz] CCW from above}]: every horizontal
            surface but the table top (floor, furniture tops, chair seats, box tops)
    furniture [{kind, center [x, y], size [sx, sy], top, yaw}] (chairs, side tables, shelves)
    marker_visibility {sqrt_area_px, angle_deg, in_view_fraction}: per-frame lists
            (`shared.sim.visibility.marker_visibility`)
    marker_best {frame, t, sqrt_area_px, angle_deg, in_view_fraction} or null: the frame
            where the marker looks largest with sqrt_area_px ≥ 80, angle ≤ 60°, ≥ 95 % in view
marker.png is exactly the marker's texture (upward faces are not darkened by the light).
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from coplanar.shared import datasets
from coplanar.shared.sim import trajectories, visibility
from coplanar.shared.sim.renderer import Camera, Renderer, distortion_maps
from coplanar.shared.sim.scene import PRESETS, RoomSpec, build_scene, planes

# Bump when the renderer's output changes, so caches made by older code are redone.
RENDER_VERSION = 3
DEPTH_FACTOR = 5000.0
NOISE_SIGMA = 2.5
EXPOSURE_FRACTION = 0.5     # of the frame interval the shutter is open (motion blur length)
EXPOSURE_STEP = (0.10, 0.25)  # relative size of a sudden auto-exposure gain change
EXPOSURE_SETTLE_S = 0.1     # time constant of its settling (about 0.3 s to within 5 %)
EXPOSURE_STEP_EVERY_S = 2.5  # mean interval between steps


def room_spec(name: str, **overrides) -> RoomSpec:
    """A preset room with some fields replaced (`table=(w, d)`, `trajectory=...`, ...).

    Box and marker positions are fractions of the table half sizes, so they follow a
    replaced table size."""
    if name not in PRESETS:
        raise ValueError(f"unknown room {name!r}; presets: {', '.join(sorted(PRESETS))}")
    spec = dataclasses.replace(PRESETS[name], **overrides)
    if spec.trajectory not in trajectories.ALL_TRAJECTORIES:
        raise ValueError(f"unknown trajectory {spec.trajectory!r}; choose one of "
                         f"{', '.join(trajectories.ALL_TRAJECTORIES)}")
    if spec.frames < 1 or spec.fps <= 0 or min(spec.table) <= 0.2 or spec.marker_width <= 0:
        raise ValueError("frames must be ≥ 1, fps > 0, table sides > 0.2 m and marker width > 0")
    if spec.marker_width > 0.9 * min(spec.table):
        raise ValueError(f"a {spec.marker_width} m marker does not fit on a {spec.table[0]}x{spec.table[1]} table")
    x0, x1, y0, y1 = spec.room
    C = trajectories.poses(dataclasses.replace(spec, frames=min(spec.frames, 3000)))[1][:, :3, 3]
    margin = 0.25
    if (C[:, 0].min() < x0 + margin or C[:, 0].max() > x1 - margin or C[:, 1].min() < y0 + margin
            or C[:, 1].max() > y1 - margin):
        raise ValueError(f"a {spec.table[0]}x{spec.table[1]} table is too big for {name} "
                         f"({x1 - x0:.1f}x{y1 - y0:.1f} m): the {spec.trajectory} path would leave the room")
    return spec


def spec_hash(spec: RoomSpec) -> str:
    blob = json.dumps({"v": RENDER_VERSION, "spec": spec.hash_dict()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def intrinsics(spec: RoomSpec) -> datasets.Intrinsics:
    return datasets.Intrinsics(spec.fx, spec.fy, (spec.width - 1) / 2.0 + spec.principal_offset[0],
                               (spec.height - 1) / 2.0 + spec.principal_offset[1],
                               (spec.distortion[0], spec.distortion[1], 0.0, 0.0, 0.0),
                               spec.width, spec.height, spec.fps)


@dataclasses.dataclass
class RenderedFrame:
    index: int
    t: float
    T_wc: np.ndarray
    image: np.ndarray
    depth: np.ndarray


class SequenceRenderer:
    """Scene, renderer and trajectory of one spec; `frames()` yields the rendered sequence."""

    def __init__(self, spec: RoomSpec):
        self.spec = spec
        self.scene = build_scene(spec)
        self.stamps, self.poses = trajectories.poses(spec)
        k = intrinsics(spec)
        self.camera = Camera(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
        self.maps = None
        render_cam = self.camera
        if any(spec.distortion):
            render_cam, mx, my = distortion_maps(self.camera, *spec.distortion)
            self.maps = (mx, my)
        self.renderer = Renderer(self.scene, render_cam)
        rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 0xE0]))
        t = self.stamps
        self.gain = np.ones_like(t)
        if spec.exposure_drift:
            # Auto-exposure hunting: slow ±15 % swings, smooth in time.
            for _ in range(3):
                self.gain += 0.05 * np.sin(2 * np.pi * rng.uniform(0.05, 0.3) * t + rng.uniform(0, 2 * np.pi))
        if spec.exposure_steps:
            self.gain *= exposure_steps(spec.seed, t)

    def render(self, i: int) -> RenderedFrame:
        spec = self.spec
        T = self.poses[i]
        image, depth = self.renderer.render(T)
        if self.maps is not None:
            image = cv2.remap(image, *self.maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            depth = _remap_depth(depth, *self.maps)
        if spec.blur and i > 0:
            image = self._motion_blur(image, depth, self.poses[i - 1], T)
        if spec.exposure_drift or spec.noise or spec.exposure_steps:
            f = image.astype(np.float32) * self.gain[i]
            if spec.noise:
                rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 0x50, i]))
                f += rng.normal(0.0, NOISE_SIGMA, f.shape).astype(np.float32)
            image = np.clip(f + 0.5, 0, 255).astype(np.uint8)
        if spec.jpeg_quality > 0:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(spec.jpeg_quality)])
            image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return RenderedFrame(i, float(self.stamps[i]), T, image, depth)

    def _motion_blur(self, image: np.ndarray, depth: np.ndarray, T_prev: np.ndarray, T: np.ndarray) -> np.ndarray:
        """Blur along the image motion of the centre point (rotation-dominated motion is
        nearly uniform across the frame), over the open-shutter part of the interval."""
        h, w = depth.shape
        z = float(np.median(depth[h // 3: 2 * h // 3, w // 3: 2 * w // 3]))
        if not z > 0:
            return image
        K = self.camera.K
        X_c = z * np.linalg.solve(K, np.array([w / 2, h / 2, 1.0]))
        X_w = T[:3, :3] @ X_c + T[:3, 3]
        Xp = T_prev[:3, :3].T @ (X_w - T_prev[:3, 3])
        if Xp[2] <= 0:
            return image
        p = K @ Xp
        d = np.array([w / 2, h / 2]) - p[:2] / p[2]
        length = EXPOSURE_FRACTION * float(np.linalg.norm(d))
        if length < 1.0:
            return image
        size = int(math.ceil(length)) | 1
        kern = np.zeros((size, size), np.float32)
        c = size // 2
        ang = math.atan2(d[1], d[0])
        dx, dy = math.cos(ang) * length / 2, math.sin(ang) * length / 2
        cv2.line(kern, (round(c * 16 - dx * 16), round(c * 16 - dy * 16)),
                 (round(c * 16 + dx * 16), round(c * 16 + dy * 16)), 1.0, 1, cv2.LINE_AA, 4)
        kern /= kern.sum()
        return cv2.filter2D(image, -1, kern, borderType=cv2.BORDER_REPLICATE)

    def frames(self) -> Iterator[RenderedFrame]:
        for i in range(len(self.stamps)):
            yield self.render(i)

    def description(self) -> dict:
        spec = self.spec
        k = intrinsics(spec)
        d = self.scene.description()
        d.update({
            "camera": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "dist": list(k.dist),
                       "width": k.width, "height": k.height, "fps": k.fps},
            "trajectory": spec.trajectory,
            "seed": spec.seed,
            "frames": spec.frames,
            "depth_factor": DEPTH_FACTOR,
            "effects": {"noise": spec.noise, "blur": spec.blur, "exposure_drift": spec.exposure_drift,
                        "exposure_steps": spec.exposure_steps, "jpeg_quality": spec.jpeg_quality,
                        "distortion": any(spec.distortion)},
            "spec": spec.as_dict(),
            "spec_hash": spec_hash(spec),
            "render_version": RENDER_VERSION,
        })
        d.update(visibility_description(spec, self.poses))
        return d


def visibility_description(spec: RoomSpec, T_wc: np.ndarray) -> dict:
    """scene.json's marker_visibility (per-frame lists) and marker_best."""
    vis = visibility.marker_visibility(spec, T_wc)
    return {"marker_visibility": {k: [round(float(x), 3) for x in v] for k, v in vis.items()},
            "marker_best": visibility.best_frame(vis, spec.fps)}


def exposure_steps(seed: int, t: np.ndarray) -> np.ndarray:
    """Gain (N,) of an auto exposure that jumps now and then: at random moments (about every
    2.5 s) the gain changes suddenly by ±10–25 %, then settles back over ~0.3 s."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE1]))
    gain = np.ones_like(t)
    when = 0.5 + rng.exponential(EXPOSURE_STEP_EVERY_S)
    while when < (t[-1] if len(t) else 0.0):
        size = rng.uniform(*EXPOSURE_STEP) * (1 if rng.random() < 0.5 else -1)
        after = t >= when
        gain[after] *= 1.0 + size * np.exp(-(t[after] - when) / EXPOSURE_SETTLE_S)
        when += 0.4 + rng.exponential(EXPOSURE_STEP_EVERY_S)
    return gain


def _remap_depth(depth: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """Resample depth exactly on planes: 1/z is affine in pixels there, so interpolating
    inverse depth is exact inside a surface; across an occlusion edge (where the linear
    value strays from the nearest one) the nearest sample is kept instead of a blend."""
    with np.errstate(divide="ignore"):
        inv = np.where(depth > 0, 1.0 / depth, 0.0).astype(np.float32)
    lin = cv2.remap(inv, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    near = cv2.remap(inv, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    use = np.where(np.abs(lin - near) <= 0.02 * near, lin, near)
    with np.errstate(divide="ignore"):
        return np.where(use > 0, 1.0 / use, 0.0).astype(np.float32)


def _is_cached(out: Path, spec: RoomSpec) -> bool:
    try:
        meta = json.loads((out / "scene.json").read_text())
    except (OSError, ValueError):
        return False
    if meta.get("spec_hash") != spec_hash(spec):
        return False
    return all((out / f).is_file() for f in ("rgb.txt", "depth.txt", "groundtruth.txt", "camera.yaml", "marker.png"))


def _top_up(out: Path, spec: RoomSpec) -> None:
    """Add what later versions put in scene.json (marker visibility, planes) to a cached
    render that lacks it; the frames are the same, so they are not redone."""
    path = out / "scene.json"
    meta = json.loads(path.read_text())
    if "marker_visibility" in meta and "planes" in meta:
        return
    meta.setdefault("planes", planes(spec))
    meta["marker"].setdefault("kind", spec.marker_kind)
    meta.update(visibility_description(spec, trajectories.poses(spec)[1]))
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=1))
    tmp.replace(path)


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"could not write {path}")


def render_room(spec: RoomSpec, out_dir: str | Path, progress: Callable[[int, int, float], None] | None = None,
                force: bool = False) -> Path:
    """Render `spec` into `out_dir` as a TUM RGB-D folder and return its path.

    A folder already holding a complete render of the same spec is returned untouched
    (unless `force`). `progress(done, total, fps)` is called after every frame."""
    out = Path(out_dir)
    if not force and _is_cached(out, spec):
        _top_up(out, spec)
        return out
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    (out / "scene.json").unlink(missing_ok=True)
    for old in [*(out / "rgb").glob("*.png"), *(out / "depth").glob("*.png")]:
        old.unlink()   # frames of an earlier, different render of this folder
    seq = SequenceRenderer(spec)
    cv2.imwrite(str(out / "marker.png"), seq.scene.marker)
    datasets.write_camera_yaml(out / "camera.yaml", intrinsics(spec), DEPTH_FACTOR)
    datasets.write_tum(out / "groundtruth.txt", seq.stamps, seq.poses)
    rgb_lines = ["# color images", f"# file: '{spec.name}'", "# timestamp filename"]
    depth_lines = ["# depth maps", f"# file: '{spec.name}'", "# timestamp filename"]
    t0 = time.perf_counter()
    n = len(seq.stamps)
    # PNG encoding costs more than rendering; cv2 releases the GIL while encoding, so a
    # small pool overlaps it with the next frames (bounded, to keep memory flat).
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        pending: collections.deque = collections.deque()
        for fr in seq.frames():
            name = f"{fr.t:.6f}.png"
            d16 = np.clip(np.round(fr.depth * DEPTH_FACTOR), 0, 65535).astype(np.uint16)
            pending.append(pool.submit(_write_png, out / "rgb" / name, fr.image))
            pending.append(pool.submit(_write_png, out / "depth" / name, d16))
            while len(pending) > 8:
                pending.popleft().result()
            rgb_lines.append(f"{fr.t:.6f} rgb/{name}")
            depth_lines.append(f"{fr.t:.6f} depth/{name}")
            if progress is not None:
                progress(fr.index + 1, n, (fr.index + 1) / max(time.perf_counter() - t0, 1e-9))
        for f in pending:
            f.result()
    (out / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (out / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (out / "scene.json").write_text(json.dumps(seq.description(), indent=1))
    return out
