"""Randomized rooms (`shared.sim.generator.random_room`): reproducible, varied, sane paths,
the marker-visibility guarantee, the new camera effects, the CLI — and presets unchanged."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from coplanar.shared.sim import SequenceRenderer, room_spec, scene, trajectories
from coplanar.shared.sim.generator import random_room
from coplanar.shared.sim.scene import MARKER_KINDS, TABLE_TOPS, marker_geometry
from coplanar.shared.sim.sequence import exposure_steps, spec_hash
from coplanar.shared.sim.visibility import best_frame, marker_visibility

GUARANTEED = ("marker-first", "walk-up", "orbit")


def test_same_seed_same_spec_and_pixels():
    a, b = random_room(11, frames=3), random_room(11, frames=3)
    assert a == b and spec_hash(a) == spec_hash(b)
    assert random_room(11, frames=300) == dataclasses.replace(a, frames=300), "a short render starts the long one"
    assert random_room(12, frames=3) != a
    fa = SequenceRenderer(a).render(0)
    scene._build_scene.cache_clear()
    fb = SequenceRenderer(b).render(0)
    assert np.array_equal(fa.image, fb.image) and np.array_equal(fa.depth, fb.depth)


def test_variety_across_seeds():
    specs = [random_room(s) for s in range(40)]
    assert {s.trajectory for s in specs} == set(trajectories.RANDOM_TRAJECTORIES)
    assert {s.marker_kind for s in specs} == set(MARKER_KINDS)
    assert len({s.table_top for s in specs}) >= 3 and {s.table_top for s in specs} <= set(TABLE_TOPS)
    widths = [s.marker_width for s in specs]
    assert min(widths) < 0.14 and max(widths) > 0.26 and all(0.10 <= w <= 0.30 for w in widths)
    assert len({s.marker_aspect for s in specs}) >= 3
    for s in specs:
        W, D = s.table
        assert 0.6 <= W <= 2.0 and 0.6 <= D <= min(W, 1.2) and 0.68 <= s.table_height <= 0.80
        assert 450 <= s.fx <= 650 and s.fx == s.fy and max(map(abs, s.principal_offset)) <= 10
        assert s.distortion == (0.0, 0.0) or (-0.25 <= s.distortion[0] <= 0.05 and -0.05 <= s.distortion[1] <= 0.1)
        assert len(s.boxes) <= 4
        # The marker lies fully on the table.
        corners = marker_geometry(s)[1]
        assert np.all(np.abs(corners[:, 0]) < W / 2) and np.all(np.abs(corners[:, 1]) < D / 2)
        for kind, _, _, sx, sy, top, _ in s.furniture:
            if kind == "chair":
                assert 0.42 <= top <= 0.48 and 0.42 <= sx <= 0.48
            elif kind == "side-table":
                assert 0.4 <= sx <= 0.8 and 0.35 <= top <= 0.70
            else:
                assert kind == "shelf" and 0.9 <= top <= 1.4 and 0.25 <= sy <= 0.35
    kinds = {k for s in specs for k, *_ in s.furniture}
    assert kinds == {"chair", "side-table", "shelf"}
    assert sum(s.distortion != (0.0, 0.0) for s in specs) in range(8, 33)
    assert any(s.jpeg_quality == 75 for s in specs) and any(s.exposure_steps for s in specs)


@pytest.mark.parametrize("kind", trajectories.RANDOM_TRAJECTORIES)
def test_paths_stay_in_the_room_smooth_and_human(kind):
    for seed in range(8):
        spec = random_room(seed, kind)
        t, T = trajectories.poses(spec)
        C = T[:, :3, 3]
        x0, x1, y0, y1 = spec.room
        assert np.all((C[:, 0] > x0 + 0.25) & (C[:, 0] < x1 - 0.25) & (C[:, 1] > y0 + 0.25) & (C[:, 1] < y1 - 0.25))
        assert C[:, 2].min() > 0.5
        W, D = spec.table
        over = (np.abs(C[:, 0]) < W / 2 + 0.05) & (np.abs(C[:, 1]) < D / 2 + 0.05)
        assert np.all(C[over, 2] > spec.table_height + 0.15), "never through the table"
        dt = np.diff(t)
        v = np.diff(C, axis=0) / dt[:, None]
        assert np.linalg.norm(v, axis=1).max() < 1.0
        acc = np.linalg.norm(np.diff(v, axis=0), axis=1) / dt[1:]
        assert acc.max() < 4.0, "velocity must be continuous"
        dR = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
        ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))) / dt
        assert ang.max() < (75.0 if kind == "walk-up" else 60.0), "head turns at human rates (°/s)"
        if kind == "walk-up":
            p = dict(spec.trajectory_params)
            assert 1.5 <= C[0, 2] <= 1.72
            edge_dist = np.max(np.abs(C[0, :2]) - [W / 2, D / 2])
            assert 2.4 < edge_dist < 3.3
            assert np.min(np.linalg.norm(C - marker_geometry(spec)[0][:3, 3], axis=1)) < 0.7
            assert p["seat_eye"] >= 0.35
        if kind == "marker-first":
            d0 = np.linalg.norm(C[0] - marker_geometry(spec)[0][:3, 3])
            assert 0.35 < d0 < 0.65


@pytest.mark.parametrize("kind", GUARANTEED)
def test_marker_is_seen_well_at_some_frame(kind):
    for seed in range(20):
        spec = random_room(seed, kind)
        vis = marker_visibility(spec)
        assert best_frame(vis) is not None, (kind, seed)
        assert vis["sqrt_area_px"].shape == (spec.frames,)


def test_marker_first_starts_close_and_oblique():
    for seed in range(10):
        vis = marker_visibility(random_room(seed, "marker-first"))
        assert 25 <= vis["angle_deg"][0] <= 55 and vis["in_view_fraction"][0] > 0.95


def test_visibility_matches_the_rendered_marker():
    """The apparent size from ground truth agrees with the marker's pixels in a render."""
    spec = random_room(5, "marker-first", frames=1)
    spec = dataclasses.replace(spec, noise=False, blur=False, jpeg_quality=0, exposure_steps=False,
                               exposure_drift=False)
    seq = SequenceRenderer(spec)
    vis = marker_visibility(spec, seq.poses)
    # Paint the marker texture white in a copy of the scene: its projection is what changes.
    fr = seq.render(0)
    marker_quad = next(q for q in seq.scene.quads if q.name == "marker")
    saved = marker_quad.levels
    marker_quad.levels = [np.full_like(lv, 255) for lv in saved]
    try:
        white = seq.render(0).image
    finally:
        marker_quad.levels = saved
    changed = np.any(white.astype(int) != fr.image.astype(int), axis=2) & np.all(white == 255, axis=2)
    assert abs(np.sqrt(changed.sum()) - vis["sqrt_area_px"][0]) < 0.06 * vis["sqrt_area_px"][0]


def test_jpeg_and_exposure_steps_change_the_image():
    spec = dataclasses.replace(random_room(4, frames=600), noise=False, blur=False, exposure_drift=False,
                               jpeg_quality=0, exposure_steps=False)
    plain = SequenceRenderer(spec).render(0).image
    jpg = SequenceRenderer(dataclasses.replace(spec, jpeg_quality=75)).render(0).image
    diff = np.abs(jpg.astype(int) - plain.astype(int))
    assert 0.5 < diff.mean() < 8.0, "JPEG q75 changes pixels a little"
    again = cv2.imdecode(cv2.imencode(".jpg", plain, [cv2.IMWRITE_JPEG_QUALITY, 75])[1], cv2.IMREAD_COLOR)
    assert np.array_equal(jpg, again)
    # Exposure steps: sudden ±10–25 % jumps that settle within ~0.3 s.
    t = np.arange(600) / 30.0
    g = exposure_steps(4, t)
    jumps = np.flatnonzero(np.abs(np.diff(g)) > 0.08)
    assert len(jumps) >= 3
    for j in jumps[:5]:
        assert 0.08 < abs(g[j + 1] - g[j - 1 if j else j]) < 0.3
        k = min(j + 10, len(g) - 1)
        assert abs(g[k] - 1.0) < 0.5 * abs(g[j + 1] - 1.0) + 0.02, "settles back"
    j = int(jumps[0]) + 1
    seq = SequenceRenderer(dataclasses.replace(spec, exposure_steps=True))
    stepped = seq.render(j).image.astype(float)
    ref = SequenceRenderer(spec).render(j).image.astype(float)
    ratio = stepped[ref > 30].mean() / ref[ref > 30].mean()
    assert abs(ratio - seq.gain[j]) < 0.03 and abs(ratio - 1) > 0.08


def test_cli_random_writes_a_complete_folder(tmp_path):
    out = tmp_path / "r3"
    res = subprocess.run([sys.executable, "-m", "coplanar", "sim", "random", str(out), "--seed", "3", "--frames", "5"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    for f in ("rgb.txt", "depth.txt", "groundtruth.txt", "camera.yaml", "marker.png", "scene.json"):
        assert (out / f).is_file(), f
    assert len(list((out / "rgb").glob("*.png"))) == 5 and len(list((out / "depth").glob("*.png"))) == 5
    meta = json.loads((out / "scene.json").read_text())
    spec = random_room(3, frames=5)
    assert meta["spec_hash"] == spec_hash(spec) and meta["marker"]["kind"] == spec.marker_kind
    assert len(meta["marker_visibility"]["sqrt_area_px"]) == 5
    assert meta["planes"][0]["name"] == "floor" and all(len(p["corners"]) == 4 for p in meta["planes"])
    assert meta["camera"]["fx"] == spec.fx
    marker = cv2.imread(str(out / "marker.png"))
    assert marker.shape[:2] == (meta["marker"]["height_px"], meta["marker"]["width_px"])


# The three presets render exactly as before the randomized rooms existed: hashes of a
# few frames taken with the code before that change (OpenCV 5.1.0, NumPy 2.4.6).
PRESET_PIXELS = {
    ("room-a", "orbit", 0): ("7aeaf78e9bbd82b7", "b4f5c0b01277a889"),
    ("room-a", "orbit", 150): ("f21cae4b631adf96", "436bd2c02c9f8f08"),
    ("room-b", "handheld", 200): ("38638da6e3c260fe", "30bfc51882d4906b"),
    ("room-c", "walk-in", 280): ("777012bbce93219c", "06ccd833df161422"),
}
PRESET_FX_PIXELS = {1: ("137ee845a00013e8", "3744a32bfaeccffd")}   # room-c handheld, every effect
PRESET_SPEC_HASHES = {"room-a": "c651ab1c082045f5", "room-b": "50d3cde3b96c1d18", "room-c": "ace6296f296b1b2e"}


def _h(a: np.ndarray) -> str:
    return hashlib.sha256(a.tobytes()).hexdigest()[:16]


def test_presets_render_exactly_as_before():
    if (cv2.__version__, np.__version__) != ("5.1.0", "2.4.6"):
        pytest.skip("the pinned hashes were taken with OpenCV 5.1.0 and NumPy 2.4.6")
    for name, h in PRESET_SPEC_HASHES.items():
        assert spec_hash(room_spec(name, trajectory={"room-a": "orbit", "room-b": "handheld",
                                                     "room-c": "walk-in"}[name])) == h
    for (name, trajectory, i), (img, dep) in PRESET_PIXELS.items():
        fr = SequenceRenderer(room_spec(name, trajectory=trajectory, frames=300)).render(i)
        assert (_h(fr.image), _h(fr.depth)) == (img, dep), (name, trajectory, i)
    seq = SequenceRenderer(room_spec("room-c", trajectory="handheld", frames=300, distortion=(-0.12, 0.02),
                                     noise=True, blur=True, exposure_drift=True))
    for i, (img, dep) in PRESET_FX_PIXELS.items():
        fr = seq.render(i)
        assert (_h(fr.image), _h(fr.depth)) == (img, dep)
