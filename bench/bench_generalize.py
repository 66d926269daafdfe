"""Generalization suite (issue 15): rooms no setting was tuned on.

Each room is `shared.sim.random_room(seed)`: a random table (0.6–2.0 m), a marker of a random
kind (photograph, printed page, logo, pattern), 0.10–0.30 m wide, anywhere on the table,
boxes, other planes in view (floor, chair seats, a second table, a shelf), a random camera
(fx 450–650, radial distortion in camera.yaml) and camera effects (noise, motion blur,
auto-exposure steps, JPEG q75), along one of four paths: look at the marker first, walk up
from ~3 m, seated sway at a grazing 20–30°, orbit.

Per room, what a SLAM peer does with it (the peer's own code: `MarkerScale` — marker found,
map anchored or calibrated — and `PlaneEstimator` with the peer's SLAM settings and the
marker's plane), fed at the camera's rate on the threaded system:

    tracked %, metric from which frame (anchored or calibrated), scale error (Sim(3)
    alignment of the metric trajectory), table picked, normal error, hull IoU with the true
    table top, ATE SE(3) of the metric part, and the reason when not metric;

and, as a second column set, the ground-truth tracker's plane without a marker (rendered
depth, the no-marker table rule): table picked, normal error.

Seeds 1000–1023 are the tuning half (settings may be chosen looking at them), 2700–2711 the
report half (never looked at while tuning; 2000–2011, 2200–2211, 2300–2311, 2400–2411,
2500–2511 and 2600–2611, report halves before, were looked at and are `--half seen`). The
README's figures are the report half.

    .venv/bin/python bench/bench_generalize.py                  # report half, 12 rooms × 300 frames
    .venv/bin/python bench/bench_generalize.py --half seen      # the earlier report halves
    .venv/bin/python bench/bench_generalize.py --half tune
    .venv/bin/python bench/bench_generalize.py --seeds 1003 1017 --back-to-back
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coplanar.peer.calibration import MarkerScale, load_marker  # noqa: E402
from coplanar.peer.plane import PlaneEstimator  # noqa: E402
from coplanar.peer.slam import SWITCH_INTERVAL_S, Settings, System  # noqa: E402
from coplanar.peer.table import TableConfig, TableEstimator  # noqa: E402
from coplanar.peer.trackers import SLAM_PLANE_CONFIG, GroundTruthTracker  # noqa: E402
from coplanar.shared.datasets import open_source, read_groundtruth  # noqa: E402
from coplanar.shared.errors import UserError  # noqa: E402
from coplanar.shared.geometry import intersect_convex, polygon_area  # noqa: E402
from coplanar.shared.metrics import evaluate  # noqa: E402
from coplanar.shared.sim import random_room, render_room  # noqa: E402

# Seeds 1012-1023 were the first report half; four of them (1014, 1015, 1021, 1022) then
# shaped rule changes, so they joined the tuning half and the report moved to fresh seeds,
# 2000-2011. One of those (2001: a marker's border taken for the table's edges) then showed a
# fault that was fixed, so they are looked-at rooms too and the report moved again, to 2100-2111,
# whose first two rooms showed another (a growing table's rectangle never taken): fixed, and the
# report moved to 2200-2211. Those were then looked at for table rules (replayed), so fresh seeds,
# 2300-2311, were run once: 2309 was never metric (a marker as bright as the cloth it lies on,
# then an anchored start on too few points): fixed, and the report moved to 2400-2411. There 2409's
# two-view start was looked at (its BA kept a false motion: fixed, and the check changed 2401's and
# 2406's starts too), and fresh seeds 2500-2511, run once, found 2501's start kept by that check
# (the epipolar cost does not hold its motion: fixed), so the report moved to 2600-2611. Its misses
# were looked into after its run (tables given too large, 2606's outline run into lettering, 2601's
# and 2600's markers 80-90 px before the map started, where the anchored start asked 90): fixed, so
# the report moved to 2700-2711.
TUNE = tuple(range(1000, 1024))
SEEN = (tuple(range(2000, 2012)) + tuple(range(2200, 2212)) + tuple(range(2300, 2312)) + tuple(range(2400, 2412))
        + tuple(range(2500, 2512)) + tuple(range(2600, 2612)))
REPORT = tuple(range(2700, 2712))
HIGHER_IS_BETTER = {"calibrated", "table_picked", "table_picked_cam", "hull_iou_median", "given_iou_median",
                    "tracked_median", "tracked_min"}
TARGETS = {"calibrated": 0.95, "scale_err_median": 0.005, "scale_err_max": 0.02,
           "map_scale_err_median": 0.005, "map_scale_err_max": 0.02,
           "table_picked": 1.0, "table_picked_cam": 1.0,
           "hull_iou_median": 0.8, "given_iou_median": 0.8,
           "normal_err_median_deg": 0.5, "normal_err_cam_median_deg": 0.5,
           "tracked_median": 0.97, "tracked_min": 0.90,
           "ate_se3_median_m": 0.01, "thirds_scale_change_max": 0.02}


def render(seed: int, frames: int, cache: Path) -> Path:
    spec = random_room(seed, frames=frames)
    out = cache / f"random-s{seed}-{frames}"
    t0 = time.perf_counter()
    render_room(spec, out)
    if time.perf_counter() - t0 > 1:
        print(f"  rendered {out.name} ({spec.trajectory}) in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return out


def _paced(src, paced: bool):
    start = t0 = None
    for fr in src:
        if paced:
            if start is None:
                start, t0 = time.perf_counter(), fr.t
            wait = start + (fr.t - t0) - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        yield fr


def slam_room(path: Path, paced: bool, record: list | None = None) -> dict:
    """A SLAM peer's view of the room: marker, map, scale and table, as `coplanar peer` does it.

    `record`, when given, receives what the table was fed, in order (`("update", frame, points_S,
    T_SC, prior)`, `("rescale", factor)`), and at the end `("score", alignment S, scene)`:
    `bench_table_replay.py` feeds it to the table alone, the same every time."""
    scene = json.loads((path / "scene.json").read_text())
    src = open_source(path, with_depth=False)
    intr = src.intrinsics
    try:
        marker = load_marker(path / "marker.png", scene["marker"]["width_m"])
    except UserError as exc:
        # A marker the peer refuses (one sentence, at start): no metric map, no table. Said, scored.
        src.close()
        return {"frames": 0, "tracked": None, "median_ms": None, "metric_from": None, "anchored": False,
                "marker_first_seen": None, "reason": str(exc)}
    calibration = MarkerScale(marker, intr)
    system = System(intr, Settings())
    # The peer's table: the plane estimator (its points' hull, the paper's frame) inside the table
    # estimator that gives out the rectangle (`--table-frame edges`, the default), fed the frames.
    table = TableEstimator(SLAM_PLANE_CONFIG, TableConfig())
    plane = table.plane
    stamps, poses, states, ms = [], [], [], []
    scaled_at = None
    map_depths = []  # (frame, keypoints, the map's metric depth at them): against rendered depth after the run
    try:
        for i, fr in enumerate(_paced(src, paced)):
            t0 = time.perf_counter()
            r, applied = calibration.track(system, i, fr.image, fr.t)
            ms.append((time.perf_counter() - t0) * 1000.0)
            T_SC = None if r.T_SC is None else np.asarray(r.T_SC, float)
            if applied:
                # The map changed units after this frame was tracked: every pose so far (this one
                # too) is brought to the new units for scoring, as `coplanar track` writes them; the
                # plane goes with the map, as the peer's does.
                factor = calibration.last_factor
                poses = [None if T is None else _scaled(T, factor) for T in poses]
                T_SC = None if T_SC is None else _scaled(T_SC, factor)
                table.rescale(factor)
                if record is not None:
                    record.append(("rescale", factor))
                map_depths = [(k, uv, z * factor) for k, uv, z in map_depths]
            if calibration.scale is not None and r.state == "ok" and i % MAP_SCALE_EVERY == 0 and len(r.points_S):
                T_CS = np.linalg.inv(np.asarray(r.T_SC, float))
                map_depths.append((i, np.asarray(r.keypoints, float),
                                   np.asarray(r.points_S, float) @ T_CS[2, :3] + T_CS[2, 3]))
            if calibration.scale is not None and scaled_at is None:
                scaled_at = i
            stamps.append(fr.t)
            states.append(r.state)
            poses.append(T_SC)
            if r.state == "ok" and system.scale is not None and not applied:
                table.update(r.points_S, r.T_SC[:3, 3], prior=calibration.plane, image=fr.image, K=intr.K,
                             dist=intr.dist, T_SC=r.T_SC)
                if record is not None:
                    record.append(("update", i, r.points_S.copy(), np.asarray(r.T_SC, float).copy(),
                                   calibration.plane))
    finally:
        system.close()
        src.close()
    out = {"frames": len(states), "tracked": states.count("ok") / max(len(states), 1),
           "median_ms": float(np.median(ms)), "metric_from": scaled_at,
           "anchored": calibration.anchored_frame is not None,
           "marker_first_seen": calibration.first_seen, "reason": None}
    why = calibration.status()
    if why is not None:
        out["reason"] = why[1]
    # Read after the run: the depth maps' decoding stays out of the paced frame loop.
    ratios = [v for k, uv, z in map_depths
              if (v := _map_scale(path, src.rgb[k][1], uv, z, intr, src.depth_factor)) is not None]
    if ratios:
        out["map_scale_err"] = float(abs(np.median(ratios) - 1.0))
        out["map_scale_frames"] = len(ratios)
    gt_t, gt = read_groundtruth(path / "groundtruth.txt")
    ok = [i for i, T in enumerate(poses) if T is not None]
    if len(ok) < 10:
        return out
    t = np.asarray(stamps)[ok]
    T = np.stack([poses[i] for i in ok])
    ev = evaluate(gt_t, gt, t, T, align="sim3")
    out["ate_sim3_m"] = ev.ate.rmse
    if scaled_at is None:
        return out
    # What a peer uses is the metric part, from calibration on: its ATE (SE(3)) and its scale
    # (the Sim(3) scale that maps it onto the truth). The whole run, earlier frames rescaled as
    # `coplanar track` writes them, is scored too.
    metric = [k for k, i in enumerate(ok) if i >= scaled_at]
    ev_run = evaluate(gt_t, gt, t, T, align="se3")
    out["ate_se3_run_m"] = ev_run.ate.rmse
    out["scale_err_run"] = float(abs(ev.scale - 1.0))
    if len(metric) < 30:
        out.update(score_table(plane, ev_run.S[:3, :3], ev_run.S[:3, 3], scene))
        out.update(score_table_seen(plane, t[metric], T[metric], gt_t, gt, scene))
        out.update(_given(table, ev_run.S, scene))
        if record is not None:
            record.append(("score", ev_run.S, scene))
        return out
    t, T = t[metric], T[metric]
    ev_m = evaluate(gt_t, gt, t, T, align="se3")
    out["ate_se3_m"] = ev_m.ate.rmse
    out["rpe_trans_m"] = ev_m.rpe_trans.rmse
    out["rpe_rot_deg"] = ev_m.rpe_rot.rmse
    out["scale_err"] = float(abs(evaluate(gt_t, gt, t, T, align="sim3").scale - 1.0))
    # Scale drift: the Sim(3) scales of the first and last thirds of the metric part, apart.
    third = len(t) // 3
    if third >= 10:
        first = evaluate(gt_t, gt, t[:third], T[:third], align="sim3")
        last = evaluate(gt_t, gt, t[-third:], T[-third:], align="sim3")
        out["thirds_scale_change"] = float(abs(last.scale / first.scale - 1.0))
        # What a third's Sim(3) scale can resolve: its residual over the spread of its path (a
        # third of a marker-first run may move a few centimetres, where a few millimetres of
        # ATE are a few percent of scale), the two thirds' added in quadrature.
        out["thirds_scale_resolution"] = float(math.hypot(_scale_resolution(first, T[:third]),
                                                          _scale_resolution(last, T[-third:])))
    # The table: the plane and hull taken to the world with the SE(3) alignment.
    out.update(score_table(plane, ev_m.S[:3, :3], ev_m.S[:3, 3], scene))
    out.update(score_table_seen(plane, t, T, gt_t, gt, scene))
    out.update(_given(table, ev_m.S, scene))
    if record is not None:
        record.append(("score", ev_m.S, scene))
    return out


# The map's own scale, against the rendered depth: a metric frame's tracked map points, their
# depth in the camera against the depth the renderer wrote at their keypoints (median ratio), every
# few frames. Free of the trajectory alignment, whose Sim(3) scale a few centimetres of path
# (a seated sway's, a marker-first start's thirds) cannot pin down.
MAP_SCALE_EVERY = 5


def _map_scale(path: Path, rgb_name: str, uv: np.ndarray, z: np.ndarray, intr, depth_factor: float) -> float | None:
    """Rendered depth over the map's depth `z` at the undistorted keypoints `uv` (median ratio)."""
    import cv2

    depth = cv2.imread(str(path / "depth" / Path(rgb_name).name), cv2.IMREAD_UNCHANGED)
    if depth is None:
        return None
    depth = depth.astype(np.float64) / depth_factor
    rays = np.c_[uv, np.ones(len(z))] @ np.linalg.inv(intr.K).T
    px, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), intr.K, np.asarray(intr.dist, float))
    px = np.round(px.reshape(-1, 2)).astype(int)
    h, w = depth.shape
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    z_true = np.zeros(len(z))
    z_true[inside] = depth[px[inside, 1], px[inside, 0]]
    good = (z_true > 0) & (z > 0)
    return float(np.median(z_true[good] / z[good])) if good.sum() >= 20 else None


def _given(table: TableEstimator, S: np.ndarray, scene: dict) -> dict:
    """What the peer gives out (`table_kind`: rectangle, or the points' hull while undecided / round)."""
    scored = score_table(table, S[:3, :3], S[:3, 3], scene)
    return {"given_table": table.table_kind, "given_iou": scored["hull_iou"], "given_m2": scored["hull_m2"]}


def _scale_resolution(ev, T: np.ndarray) -> float:
    """A Sim(3) evaluation's residual over the spread of the path it aligned (T, in S)."""
    p = T[:, :3, 3]
    spread = float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1)))) * ev.scale
    return ev.ate.rmse / max(spread, 1e-9)


def score_table_seen(plane: PlaneEstimator, t: np.ndarray, T_SC: np.ndarray, gt_t: np.ndarray, gt: np.ndarray,
                     scene: dict) -> dict:
    """The table as each frame's camera sees it: the final plane's normal and distance in the
    camera's frame against the true table's, median over the metric frames.

    This is what AR draws with (a virtual object's tilt and height over the real table, seen
    from where the user is), and it needs no alignment of the trajectory to the world: the
    normal error through the SE(3) alignment (`normal_err_deg`) also holds the alignment's
    own rotation error, which on a seated sway's few centimetres of path is as large as the
    plane's (the trajectory fixes the rotation about as well as ATE / path length)."""
    if plane.T_SP is None or not len(t):
        return {"normal_err_cam_deg": None, "table_dist_err_cam_m": None, "table_picked_cam": False}
    n_S = plane.T_SP[:3, 1]
    d_S = -float(n_S @ plane.T_SP[:3, 3])
    k = np.clip(np.searchsorted(gt_t, t), 1, len(gt_t) - 1)
    k = np.where(np.abs(gt_t[k - 1] - t) < np.abs(gt_t[k] - t), k - 1, k)
    T_WC = gt[k]
    n_C = np.einsum("nji,j->ni", T_SC[:, :3, :3], n_S)  # R_SC^T n_S
    n_C_true = T_WC[:, 2, :3]  # R_WC^T e_z: the table's normal (world up) in each camera
    cos = np.abs(np.sum(n_C * n_C_true, axis=1))
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    dist = np.abs(T_SC[:, :3, 3] @ n_S + d_S)
    dist_true = np.abs(T_WC[:, 2, 3] - scene["table"]["height"])
    # Table picked, as each camera sees it: the plane's centre (its hull's) taken from S into the
    # camera, then into the world through the camera's true pose, must stand on the true table top
    # (inside it, within 3 cm of its height), the plane within 5° of it, on most metric frames.
    # The world-frame `table_picked` decides the same through the SE(3) alignment, whose rotation
    # error on a few centimetres of path can tilt or lift a right table out of the bounds.
    hull = plane.hull
    c_P = np.array([hull[:, 0].mean(), 0.0, hull[:, 1].mean()]) if len(hull) >= 3 else np.zeros(3)
    c_S = plane.T_SP[:3, :3] @ c_P + plane.T_SP[:3, 3]
    T_CS = np.linalg.inv(T_SC)
    c_C = np.einsum("nij,j->ni", T_CS[:, :3, :3], c_S) + T_CS[:, :3, 3]
    c_W = np.einsum("nij,nj->ni", T_WC[:, :3, :3], c_C) + T_WC[:, :3, 3]
    table = np.asarray(scene["table"]["corners"], float)[:, :2]
    on = [intersect_convex([table, _square(c[:2], 0.01)])[1] > 0 for c in c_W]
    ok = np.asarray(on) & (np.abs(c_W[:, 2] - scene["table"]["height"]) < 0.03) & (angle < 5.0)
    return {"normal_err_cam_deg": float(np.median(angle)),
            "table_dist_err_cam_m": float(np.median(np.abs(dist - dist_true))),
            "table_picked_cam": bool(ok.mean() > 0.5), "table_picked_cam_frames": float(ok.mean())}


def _scaled(T: np.ndarray, s: float) -> np.ndarray:
    T = T.copy()
    T[:3, 3] *= s
    return T


def score_table(plane: PlaneEstimator, R_WS: np.ndarray, t_WS: np.ndarray, scene: dict) -> dict:
    """Table picked, normal error and hull IoU of a plane estimator's table, S → world by (R, t)."""
    out = {"table_picked": False, "normal_err_deg": None, "hull_iou": 0.0, "hull_m2": 0.0}
    if plane.T_SP is None:
        return out
    T_WP = np.eye(4)
    T_WP[:3, :3] = R_WS @ plane.T_SP[:3, :3]
    T_WP[:3, 3] = R_WS @ plane.T_SP[:3, 3] + t_WS
    n = T_WP[:3, 1]
    out["normal_err_deg"] = math.degrees(math.acos(min(1.0, abs(float(n[2])))))
    height = scene["table"]["height"]
    table = np.asarray(scene["table"]["corners"], float)[:, :2]
    if len(plane.hull) >= 3:
        hull_P = np.column_stack([plane.hull[:, 0], np.zeros(len(plane.hull)), plane.hull[:, 1]])
        hull_W = hull_P @ T_WP[:3, :3].T + T_WP[:3, 3]
        poly = hull_W[:, :2]
        out["hull_iou"] = _iou_as_recorded(poly, table)
        out["hull_m2"] = abs(polygon_area(poly))
        centre = hull_W.mean(axis=0)
    else:
        centre = T_WP[:3, 3]
    inside = intersect_convex([table, _square(centre[:2], 0.01)])[1] > 0
    out["table_picked"] = bool(out["normal_err_deg"] < 5.0 and abs(centre[2] - height) < 0.03 and inside)
    return out


def _iou_as_recorded(a: np.ndarray, b: np.ndarray) -> float:
    """`shared.geometry.convex_iou` of two convex polygons but for the last bits of its areas (these
    take the shoelace sum in the polygons' own vertex order): the table scores `bench_table_replay`
    holds replays to, float for float, were recorded with this arithmetic."""
    _, a_i = intersect_convex([a, b])
    a_a, a_b = abs(polygon_area(a)), abs(polygon_area(b))
    return a_i / max(a_a + a_b - a_i, 1e-12)


def _square(c: np.ndarray, h: float) -> np.ndarray:
    return np.array([[c[0] - h, c[1] - h], [c[0] + h, c[1] - h], [c[0] + h, c[1] + h], [c[0] - h, c[1] + h]])


def groundtruth_plane(path: Path) -> dict:
    """The ground-truth tracker's table without a marker (rendered depth; the no-marker rule)."""
    src = open_source(path, with_depth=True)
    tracker = GroundTruthTracker(path, src.intrinsics)
    plane = PlaneEstimator(tracker.plane_config)
    try:
        for fr in src:
            tr = tracker.track(fr)
            if tr.state == "ok":
                plane.update(tr.points_S, tr.T_SC[:3, 3])
                if plane.locked:
                    tracker.table_locked()
    finally:
        src.close()
    T_WS = tracker.T_WS
    return {f"gt_{k}": v for k, v in score_table(plane, T_WS[:3, :3], T_WS[:3, 3],
                                                 json.loads((path / "scene.json").read_text())).items()}


def run_room(seed: int, frames: int, cache: Path, paced: bool) -> dict:
    path = render(seed, frames, cache)
    scene = json.loads((path / "scene.json").read_text())
    spec = scene["spec"]
    row = {"seed": seed, "trajectory": spec["trajectory"], "marker_kind": spec.get("marker_kind"),
           "marker_width": spec["marker_width"], "table": spec["table"], "fx": spec["fx"],
           "effects": {k: spec.get(k) for k in ("noise", "blur", "exposure_steps", "jpeg_quality", "distortion")},
           "marker_best": scene.get("marker_best")}
    row.update(slam_room(path, paced))
    row.update(groundtruth_plane(path))
    return row


def summarize(rows: list[dict]) -> dict:
    eligible = [r for r in rows if r.get("marker_best")]
    metric_rows = [r for r in rows if r.get("metric_from") is not None]
    calibrated = [r for r in eligible if r["metric_from"] is not None]
    scale = [r["scale_err"] for r in rows if r.get("scale_err") is not None]
    # A metric room that gave no table (too few tracked frames to score one) gave IoU 0.
    iou = [r.get("hull_iou", 0.0) for r in rows if r.get("metric_from") is not None]
    normal = [r["normal_err_deg"] for r in rows if r.get("normal_err_deg") is not None]
    normal_cam = [r["normal_err_cam_deg"] for r in rows if r.get("normal_err_cam_deg") is not None]
    tracked = [r["tracked"] for r in rows if r["tracked"] is not None]
    ate = [r["ate_se3_m"] for r in rows if r.get("ate_se3_m") is not None]

    def med(x):
        return float(np.median(x)) if x else None

    return {
        "rooms": len(rows), "marker_eligible": len(eligible),
        "calibrated": len(calibrated) / max(len(eligible), 1),
        "anchored": sum(r["anchored"] for r in rows),
        "scale_err_median": med(scale), "scale_err_max": max(scale) if scale else None,
        "map_scale_err_median": med(mapped := [r["map_scale_err"] for r in rows if "map_scale_err" in r]),
        "map_scale_err_max": max(mapped) if mapped else None,
        # The table is looked for once the peer is metric: scored over the rooms where it was.
        "table_picked": sum(bool(r.get("table_picked")) for r in metric_rows) / max(len(metric_rows), 1),
        "table_picked_cam": sum(bool(r.get("table_picked_cam")) for r in metric_rows) / max(len(metric_rows), 1),
        "hull_iou_median": med(iou), "normal_err_median_deg": med(normal),
        "normal_err_cam_median_deg": med(normal_cam),
        "table_dist_err_cam_median_m": med([r["table_dist_err_cam_m"] for r in rows
                                            if r.get("table_dist_err_cam_m") is not None]),
        "tracked_median": med(tracked), "tracked_min": min(tracked) if tracked else None,
        "ate_se3_median_m": med(ate), "median_ms": med([r["median_ms"] for r in rows if r["median_ms"] is not None]),
        "thirds_scale_change_median": med([r["thirds_scale_change"] for r in rows if "thirds_scale_change" in r]),
        "thirds_scale_change_max": max([r["thirds_scale_change"] for r in rows if "thirds_scale_change" in r],
                                       default=None),
        "thirds_scale_resolution_median": med([r["thirds_scale_resolution"] for r in rows
                                               if "thirds_scale_resolution" in r]),
        "given_iou_median": med([r["given_iou"] for r in rows if r.get("metric_from") is not None
                                 and "given_iou" in r]),
        "given_rectangles": sum(r.get("given_table") == "rectangle" for r in metric_rows),
        "gt_table_picked": sum(bool(r.get("gt_table_picked")) for r in rows) / max(len(rows), 1),
        "gt_normal_err_median_deg": med([r["gt_normal_err_deg"] for r in rows
                                         if r.get("gt_normal_err_deg") is not None]),
    }


def _fmt(x, spec: str = ".3f") -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    return format(x, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--half", choices=("tune", "report", "seen", "all"), default="report")
    ap.add_argument("--seeds", type=int, nargs="*", help="run these seeds instead of a half")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--back-to-back", action="store_true",
                    help="feed frames as fast as they are tracked, not at the camera rate")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("COPLANAR_SIM_CACHE", "/tmp/coplanar-sim")))
    ap.add_argument("--out", type=Path, help="JSON results (default bench/results/generalize_<half>.json)")
    args = ap.parse_args()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    seeds = args.seeds or {"tune": TUNE, "report": REPORT, "seen": SEEN, "all": TUNE + SEEN + REPORT}[args.half]
    label = "custom" if args.seeds else args.half
    rows = []
    print(f"{'seed':>5} {'trajectory':12} {'marker':7} {'w':>5} {'tracked':>7} {'metric@':>7} {'scale%':>7} "
          f"{'map%':>5} "
          f"{'table':>5} {'cam':>3} {'n°':>5} {'n°cam':>5} {'IoU':>5} {'given':>5} {'ATE cm':>6} {'ms':>5} "
          f"{'gt-table':>8}  reason")
    for seed in seeds:
        r = run_room(seed, args.frames, args.cache, paced=not args.back_to_back)
        map_pct = None if r.get("map_scale_err") is None else 100 * r["map_scale_err"]
        rows.append(r)
        metric = ("a" if r["anchored"] else "c") + str(r["metric_from"]) if r["metric_from"] is not None else "—"
        scale_pct = None if r.get("scale_err") is None else 100 * r["scale_err"]
        ate_cm = None if r.get("ate_se3_m") is None else 100 * r["ate_se3_m"]
        print(f"{seed:>5} {r['trajectory']:12} {str(r['marker_kind']):7} {r['marker_width']:5.2f} "
              f"{_fmt(r['tracked'], '7.1%'):>7} {metric:>7} {_fmt(scale_pct, '.2f'):>7} {_fmt(map_pct, '.2f'):>5} "
              f"{_fmt(r.get('table_picked')):>5} {_fmt(r.get('table_picked_cam')):>3} "
              f"{_fmt(r.get('normal_err_deg'), '.2f'):>5} {_fmt(r.get('normal_err_cam_deg'), '.2f'):>5} "
              f"{_fmt(r.get('hull_iou'), '.2f'):>5} {_fmt(r.get('given_iou'), '.2f'):>5} {_fmt(ate_cm, '.2f'):>6} "
              f"{_fmt(r['median_ms'], '5.1f'):>5} {_fmt(r.get('gt_table_picked')):>8}  {r['reason'] or ''}", flush=True)
    summary = summarize(rows)
    print("\nsummary (" + label + " half" * (not args.seeds) + "):")
    for k, v in summary.items():
        target = TARGETS.get(k)
        mark = ""
        if target is not None and v is not None:
            up = k in HIGHER_IS_BETTER
            good = v >= target if up else v <= target
            mark = f"  (target {'≥' if up else '≤'} {target}: {'met' if good else 'NOT met'})"
        print(f"  {k:26} {v}{mark}")
    out = args.out or ROOT / "bench" / "results" / f"generalize_{label}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"half": label, "seeds": list(seeds), "frames": args.frames,
                               "paced": not args.back_to_back, "summary": summary, "rooms": rows}, indent=1,
                              default=float))
    print(f"→ {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
