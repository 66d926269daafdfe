"""The table alone, on what a SLAM run fed it: the same inputs every time (issue 15's table).

`bench_generalize.py` scores the table a SLAM peer gives out, but a run's threaded mapping moves
the table's inputs from run to run (the given IoU of one code moves by ~0.1 between runs), so a
change to the table code cannot be judged on one run of it. Here a SLAM run of a room is recorded
once (`--record`: every `TableEstimator.update` call's map points, camera pose and marker plane,
every rescale, and the run's alignment to the world), and then replayed into the table code of
this checkout as often as wanted: the frames' images are read again from the room's files, so a
replay is the run's table to the bit (`--check` says whether it is, against the recorded run's
own scores).

    .venv/bin/python bench/bench_table_replay.py --record 1003 1009 1018    # SLAM runs, paced (30 s a room)
    .venv/bin/python bench/bench_table_replay.py --check                     # replay every recorded room
    .venv/bin/python bench/bench_table_replay.py --seeds 1018 --out /tmp/t.json

Per room: the table given (its kind, IoU with the true table, m² against the true m²), the points'
hull IoU, and the part of the true table the cameras saw (`seen_iou`: the convex hull of the true
table top's points that some metric frame saw, unoccluded, against the whole table): the most a
hull of the table's own points could reach. The recordings live beside the room's render, in the
render cache (`table_inputs.pkl`); they are this checkout's SLAM's, so record again after a SLAM
change. Only rooms that became metric have a table to replay.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_generalize import TUNE, _given, render, score_table, slam_room  # noqa: E402
from coplanar.peer.slam import SWITCH_INTERVAL_S  # noqa: E402
from coplanar.peer.table import TableConfig, TableEstimator  # noqa: E402
from coplanar.peer.trackers import SLAM_PLANE_CONFIG  # noqa: E402
from coplanar.shared.datasets import open_source, read_groundtruth  # noqa: E402
from coplanar.shared.geometry import convex_hull, intersect_convex, polygon_area  # noqa: E402

RECORDING = "table_inputs.pkl"
# The true table top is looked at on a grid of this pitch, in every this many metric frames.
SEEN_GRID_M = 0.02
SEEN_EVERY = 5
# A table point counts as seen where the rendered depth at its pixel is no nearer than this.
SEEN_DEPTH_TOL_M = 0.02


def record(seed: int, frames: int, cache: Path) -> dict:
    path = render(seed, frames, cache)
    events: list = []
    row = slam_room(path, paced=True, record=events)
    scored = [e for e in events if e[0] == "score"]
    if not scored:
        print(f"  {seed}: not metric ({row.get('reason')}); nothing to replay", file=sys.stderr)
        return row
    with open(path / RECORDING, "wb") as f:
        pickle.dump({"seed": seed, "frames": frames, "events": events,
                     "recorded": {k: row.get(k) for k in ("given_table", "given_iou", "given_m2", "hull_iou")}},
                    f, protocol=pickle.HIGHEST_PROTOCOL)
    return row


def replay(path: Path, seen: bool = True) -> dict:
    """The recorded room's table, fed again; its scores and what the cameras saw of the table."""
    rec = pickle.loads((path / RECORDING).read_bytes())
    src = open_source(path, with_depth=False)
    intr = src.intrinsics
    names = [name for _, name in src.rgb]
    src.close()
    table = TableEstimator(SLAM_PLANE_CONFIG, TableConfig())
    out: dict = {"seed": rec["seed"], "recorded": rec["recorded"]}
    t0 = time.process_time()
    updates = 0
    for ev in rec["events"]:
        if ev[0] == "rescale":
            table.rescale(ev[1])
        elif ev[0] == "update":
            _, i, pts, T_SC, prior = ev
            image = cv2.imread(str(path / names[i]), cv2.IMREAD_COLOR)
            table.update(pts, T_SC[:3, 3], prior=prior, image=image, K=intr.K, dist=intr.dist, T_SC=T_SC)
            updates += 1
        else:
            _, S, scene = ev
            out.update(_given(table, S, scene))
            out["hull_iou"] = score_table(table.plane, S[:3, :3], S[:3, 3], scene)["hull_iou"]
    out["table_cpu_ms"] = (time.process_time() - t0) * 1000.0 / max(updates, 1)
    frames = [ev[1] for ev in rec["events"] if ev[0] == "update"]
    if seen:
        out["seen_iou"] = seen_iou(path, frames[::SEEN_EVERY], intr)
    out["replayed_same"] = all(
        (out.get(k) == v) if isinstance(v, str) or v is None else abs(out.get(k, np.nan) - v) < 1e-9
        for k, v in rec["recorded"].items())
    return out


def seen_iou(path: Path, frames: list[int], intr) -> float:
    """The convex hull of the true table top's points seen, unoccluded, from the frames' true poses,
    against the whole table (IoU): what a hull of the table's own points could cover at most."""
    scene = json.loads((path / "scene.json").read_text())
    corners = np.asarray(scene["table"]["corners"], float)[:, :2]
    height = float(scene["table"]["height"])
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], SEEN_GRID_M) + SEEN_GRID_M / 2,
                         np.arange(lo[1], hi[1], SEEN_GRID_M) + SEEN_GRID_M / 2)
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    inside = np.array([intersect_convex([corners, _dot(p)])[1] > 0 for p in grid])
    P_W = np.column_stack([grid[inside], np.full(int(inside.sum()), height)])
    gt_t, gt = read_groundtruth(path / "groundtruth.txt")
    src = open_source(path, with_depth=True)
    seen = np.zeros(len(P_W), bool)
    by_index = set(frames)
    for fr in src:
        if fr.index not in by_index:
            continue
        k = int(np.argmin(np.abs(gt_t - fr.t)))
        T_CW = np.linalg.inv(gt[k])
        P_C = P_W @ T_CW[:3, :3].T + T_CW[:3, 3]
        front = P_C[:, 2] > 1e-3
        px, _ = cv2.projectPoints(P_C[front], np.zeros(3), np.zeros(3), intr.K, np.asarray(intr.dist, float))
        px = np.round(px.reshape(-1, 2)).astype(int)
        h, w = fr.depth.shape
        ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        idx = np.flatnonzero(front)[ok]
        z = fr.depth[px[ok, 1], px[ok, 0]]
        seen[idx[z >= P_C[idx, 2] - SEEN_DEPTH_TOL_M]] = True
    src.close()
    if seen.sum() < 3:
        return 0.0
    hull = np.asarray(convex_hull(grid[inside][seen]), float)
    a_i = intersect_convex([hull, corners])[1]
    a_h, a_t = abs(polygon_area(hull)), abs(polygon_area(corners))
    return float(a_i / max(a_h + a_t - a_i, 1e-12))


def _dot(p: np.ndarray, h: float = 1e-4) -> np.ndarray:
    return np.array([[p[0] - h, p[1] - h], [p[0] + h, p[1] - h], [p[0] + h, p[1] + h], [p[0] - h, p[1] + h]])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--record", type=int, nargs="*", metavar="SEED",
                    help="run these seeds' rooms as a SLAM peer (paced) and record the table's inputs")
    ap.add_argument("--seeds", type=int, nargs="*", help="replay these seeds (default: every recorded room)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--no-seen", action="store_true", help="leave out what the cameras saw (the depth maps' decoding)")
    ap.add_argument("--check", action="store_true", help="fail unless each replay is its recorded run's table")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("COPLANAR_SIM_CACHE", "/tmp/coplanar-sim")))
    ap.add_argument("--out", type=Path, help="JSON results (default bench/results/table_replay.json)")
    args = ap.parse_args()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    for seed in args.record or []:
        print(f"recording {seed} …", file=sys.stderr, flush=True)
        record(seed, args.frames, args.cache)
    def recorded(seed: int) -> bool:
        return (args.cache / f"random-s{seed}-{args.frames}" / RECORDING).is_file()

    # After recording, the rooms just recorded (those that became metric); else every recorded room.
    seeds = args.seeds or [s for s in (args.record or TUNE) if recorded(s)]
    if not seeds:
        raise SystemExit(f"no recorded rooms in {args.cache}; record some first (--record SEED …)")
    rows = []
    print(f"{'seed':>5} {'given':>9} {'IoU':>5} {'m²':>5} {'true m²':>7} {'hull IoU':>8} {'seen IoU':>8} "
          f"{'ms':>5} {'same':>4}")
    for seed in seeds:
        path = args.cache / f"random-s{seed}-{args.frames}"
        if not recorded(seed):
            raise SystemExit(f"room {seed} has no recording in {path}; record it first (--record {seed})")
        r = replay(path, seen=not args.no_seen)
        scene = json.loads((path / "scene.json").read_text())
        r["true_m2"] = abs(polygon_area(np.asarray(scene["table"]["corners"], float)[:, :2]))
        rows.append(r)
        seen = r.get("seen_iou", float("nan"))
        print(f"{seed:>5} {str(r.get('given_table')):>9} {r.get('given_iou', 0):5.2f} {r.get('given_m2', 0):5.2f} "
              f"{r['true_m2']:7.2f} {r['hull_iou']:8.2f} {seen:8.2f} {r['table_cpu_ms']:5.1f} "
              f"{'yes' if r['replayed_same'] else 'no':>4}", flush=True)
    med = {k: float(np.median(v)) for k in ("given_iou", "hull_iou", "seen_iou", "table_cpu_ms")
           if (v := [r[k] for r in rows if r.get(k) is not None])}
    print("median: " + ", ".join(f"{k} {v:.3f}" for k, v in med.items()))
    out = args.out or ROOT / "bench" / "results" / "table_replay.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"seeds": seeds, "frames": args.frames, "median": med, "rooms": rows}, indent=1,
                              default=float))
    print(f"→ {out}")
    if args.check and not all(r["replayed_same"] for r in rows):
        print("a replay differs from its recorded run", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
