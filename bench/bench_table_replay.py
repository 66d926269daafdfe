"""The table alone, on what a SLAM run fed it: the same inputs every time (issue 15's table).

`bench_generalize.py` scores the table a SLAM peer gives out, but a run's threaded mapping moves
the table's inputs from run to run (the given IoU of one code moves by ~0.1 between runs), so a
change to the table code cannot be judged on one run of it. Here a SLAM run of a room is recorded
once (`--record`: every `TableEstimator.update` call's map points, camera pose and marker plane,
every rescale, and the run's alignment to the world), and then replayed into the table code of
this checkout as often as wanted: the frames' images are read again from the room's files, so a
replay is the run's table to the bit (`--check` says whether it is, against the recorded run's
own scores: it holds while the table code is the one that recorded).

    .venv/bin/python bench/bench_table_replay.py --record 1003 1009 1018    # SLAM runs, paced (30 s a room)
    .venv/bin/python bench/bench_table_replay.py                             # replay the recorded tuning rooms
    .venv/bin/python bench/bench_table_replay.py --half seen                 # ... the earlier report halves'
    .venv/bin/python bench/bench_table_replay.py --half seen --set photo_spread=0 --out /tmp/off.json  # a rule off
    .venv/bin/python bench/bench_table_replay.py --seeds 1018 --out /tmp/t.json

Per room: the table given (its kind, IoU with the true table, m² against the true m²), the points'
hull IoU, and how much of the true table the cameras saw (`seen`: on a 2 cm grid of the true table
top, the convex hull of the points some fifth metric frame saw, unoccluded, from its true pose,
against the hull of all of them, as an IoU: 1.0 when every part was in view): the most a hull of
the table's own points could reach. A replay removes the table code's run-to-run noise, not the
recording's: another SLAM run of the room feeds the table other points (the report half's given IoU
median was 0.91 on one recording and 0.80 on another). The recordings live beside the room's render, in the
render cache (`table_inputs.pkl`); they are this checkout's SLAM's, so record again after a SLAM
change. Only rooms that became metric have a table to replay.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import sys
import time
from functools import partial
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_generalize import REPORT, SEEN, TUNE, _given, render, score_table, slam_room  # noqa: E402
from coplanar.peer.slam import SWITCH_INTERVAL_S  # noqa: E402
from coplanar.peer.table import TableConfig, TableEstimator  # noqa: E402
from coplanar.peer.trackers import SLAM_PLANE_CONFIG  # noqa: E402
from coplanar.shared.datasets import open_source, read_groundtruth  # noqa: E402
from coplanar.shared.geometry import convex_iou, inside_convex, polygon_area  # noqa: E402

RECORDING = "table_inputs.pkl"
# The true table top is looked at on a grid of this pitch, in every this many metric frames.
SEEN_GRID_M = 0.02
SEEN_EVERY = 5
# A table point counts as seen where the rendered depth at its pixel is no nearer than this.
SEEN_DEPTH_TOL_M = 0.02


def _render_id(scene: dict) -> tuple:
    """Which render of the room (its scene.json) a recording belongs to: its images are read again on replay."""
    return scene.get("spec_hash"), scene.get("render_version")


def record(seed: int, frames: int, cache: Path) -> dict:
    path = render(seed, frames, cache)
    events: list = []
    row = slam_room(path, paced=True, record=events)
    scored = [e for e in events if e[0] == "score"]
    if not scored:
        # An earlier recording of the room is not this code's run: it goes.
        (path / RECORDING).unlink(missing_ok=True)
        print(f"  {seed}: not metric ({row.get('reason')}); nothing to replay", file=sys.stderr)
        return row
    with open(path / RECORDING, "wb") as f:
        scene = json.loads((path / "scene.json").read_text())
        pickle.dump({"seed": seed, "frames": frames, "render": _render_id(scene), "events": events,
                     "recorded": {k: row.get(k) for k in ("given_table", "given_iou", "given_m2", "hull_iou")}},
                    f, protocol=pickle.HIGHEST_PROTOCOL)
    return row


def load_recording(path: Path, scene: dict) -> dict:
    """A room's recording (for the render `scene` describes), or one sentence saying why it cannot be replayed."""
    try:
        rec = pickle.loads((path / RECORDING).read_bytes())
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError) as exc:
        raise SystemExit(f"{path / RECORDING} cannot be read ({exc.__class__.__name__}: {exc}); "
                         f"record the room again (--record SEED)") from None
    if rec.get("render") != _render_id(scene):
        raise SystemExit(f"{path / RECORDING} was recorded on another render of the room; "
                         f"record it again (--record {rec.get('seed', 'SEED')})")
    return rec


def replay(path: Path, seen: bool = True, config: TableConfig | None = None) -> dict:
    """The recorded room's table, fed again; its scores and what the cameras saw of the table."""
    scene = json.loads((path / "scene.json").read_text())
    rec = load_recording(path, scene)
    src = open_source(path, with_depth=False)
    intr, rgb, depth_factor = src.intrinsics, list(src.rgb), src.depth_factor
    src.close()
    names = [name for _, name in rgb]
    table = TableEstimator(SLAM_PLANE_CONFIG, config or TableConfig())
    out: dict = {"seed": rec["seed"], "recorded": rec["recorded"],
                 "true_m2": abs(polygon_area(np.asarray(scene["table"]["corners"], float)[:, :2]))}
    t0 = time.process_time()
    updates = 0
    for ev in rec["events"]:
        if ev[0] == "rescale":
            table.rescale(ev[1])
        elif ev[0] == "update":
            _, i, pts, T_SC, prior = ev
            # Decoded only for a frame that becomes a view of the mosaic, as the peer's frame loop does.
            image = partial(cv2.imread, str(path / names[i]), cv2.IMREAD_COLOR)
            table.update(pts, T_SC[:3, 3], prior=prior, image=image, K=intr.K, dist=intr.dist, T_SC=T_SC)
            updates += 1
        else:
            S = ev[1]
            out.update(_given(table, S, scene))
            out["hull_iou"] = score_table(table.plane, S[:3, :3], S[:3, 3], scene)["hull_iou"]
    out["table_cpu_ms"] = (time.process_time() - t0) * 1000.0 / max(updates, 1)
    frames = [ev[1] for ev in rec["events"] if ev[0] == "update"]
    if seen:
        out["seen"] = seen_fraction(path, scene, [rgb[i] for i in frames[::SEEN_EVERY]], intr, depth_factor)
    # To the bit: the same inputs through the same code give the same floats.
    out["replayed_same"] = all(out.get(k) == v for k, v in rec["recorded"].items())
    return out


def seen_fraction(path: Path, scene: dict, frames: list[tuple[float, str]], intr, depth_factor: float) -> float:
    """How much of the true table top the frames' cameras saw: the convex hull of the table's points
    (a grid) seen unoccluded from the frames' true poses, against the hull of all of them (IoU; 1.0
    when every part of the table was in some view). What a hull of the table's own points could cover.
    `frames`: (time stamp, rgb file) of the frames looked from."""
    corners = np.asarray(scene["table"]["corners"], float)[:, :2]
    height = float(scene["table"]["height"])
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], SEEN_GRID_M) + SEEN_GRID_M / 2,
                         np.arange(lo[1], hi[1], SEEN_GRID_M) + SEEN_GRID_M / 2)
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    grid = grid[inside_convex(grid, corners, tol=1e-4)]  # a last row or column on the table's edge counts
    P_W = np.column_stack([grid, np.full(len(grid), height)])
    K, dist = np.asarray(intr.K, float), np.asarray(intr.dist, float)
    inside_image = _inside_image(intr)
    gt_t, gt = read_groundtruth(path / "groundtruth.txt")
    seen = np.zeros(len(P_W), bool)
    for stamp, name in frames:
        depth = cv2.imread(str(path / "depth" / Path(name).name), cv2.IMREAD_UNCHANGED)
        if depth is None:
            continue
        depth = depth.astype(np.float64) / depth_factor
        T_CW = np.linalg.inv(gt[int(np.argmin(np.abs(gt_t - stamp)))])
        P_C = P_W @ T_CW[:3, :3].T + T_CW[:3, 3]
        idx = np.flatnonzero(P_C[:, 2] > 1e-3)
        idx = idx[inside_image(P_C[idx, :2] / P_C[idx, 2:3])]
        if not len(idx):
            continue
        px, _ = cv2.projectPoints(P_C[idx], np.zeros(3), np.zeros(3), K, dist)
        px = np.round(px.reshape(-1, 2)).astype(int)
        h, w = depth.shape
        ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        idx, px = idx[ok], px[ok]
        z = depth[px[:, 1], px[:, 0]]
        seen[idx[z >= P_C[idx, 2] - SEEN_DEPTH_TOL_M]] = True
    if seen.sum() < 3:
        return 0.0
    return convex_iou(grid[seen], grid) or 0.0


def _inside_image(intr):
    """Whether normalised image points (x/z, y/z) lie within the image once distorted: inside the
    undistorted image border's inscribed box. The distortion model folds points far off the axis
    back into the image (k1 < 0), where projecting them alone would count them as seen."""
    w, h = int(intr.width), int(intr.height)
    t = np.linspace(0.0, 1.0, 33)
    edges = [np.column_stack([np.zeros_like(t), t * (h - 1)]), np.column_stack([np.full_like(t, w - 1), t * (h - 1)]),
             np.column_stack([t * (w - 1), np.zeros_like(t)]), np.column_stack([t * (w - 1), np.full_like(t, h - 1)])]
    K, dist = np.asarray(intr.K, float), np.asarray(intr.dist, float)
    left, right, top, bottom = (cv2.undistortPoints(e.reshape(-1, 1, 2), K, dist).reshape(-1, 2) for e in edges)
    x0, x1, y0, y1 = left[:, 0].max(), right[:, 0].min(), top[:, 1].max(), bottom[:, 1].min()
    return lambda q: (q[:, 0] >= x0) & (q[:, 0] <= x1) & (q[:, 1] >= y0) & (q[:, 1] <= y1)


def _config(settings: list[str]) -> TableConfig:
    """TableConfig with `FIELD=VALUE` changes, or one sentence naming the bad one."""
    fields = [f.name for f in dataclasses.fields(TableConfig)]
    defaults = TableConfig()
    changes = {}
    for item in settings:
        name, _, value = item.partition("=")
        if name not in fields or not value:
            raise SystemExit(f"--set {item!r}: give FIELD=VALUE with a TableConfig field ({', '.join(fields)})")
        if name in changes:
            raise SystemExit(f"--set {name} given twice; give each field once")
        try:
            changes[name] = type(getattr(defaults, name))(value)  # the fields are numbers and strings
            TableConfig(**{name: changes[name]})  # its own checks (a frame or anchor it does not know)
        except ValueError as exc:
            raise SystemExit(f"--set {item!r}: {value!r} is not a value for {name} ({exc})") from None
    return TableConfig(**changes)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--record", type=int, nargs="*", metavar="SEED",
                    help="run these seeds' rooms as a SLAM peer (paced) and record the table's inputs")
    ap.add_argument("--seeds", type=int, nargs="*", help="replay these seeds (default: the half's recorded rooms)")
    ap.add_argument("--half", choices=("tune", "report", "seen", "all"), default="tune",
                    help="without --seeds or --record, replay this half's recorded rooms (default tune)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--no-seen", action="store_true",
                    help="leave out what the cameras saw (the depth maps' decoding)")
    ap.add_argument("--check", action="store_true", help="fail unless each replay is its recorded run's table")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("COPLANAR_SIM_CACHE", "/tmp/coplanar-sim")))
    ap.add_argument("--out", type=Path, help="JSON results (default bench/results/table_replay.json for the tuning "
                                             "half, table_replay_<half>.json for another, table_replay_custom.json "
                                             "for --seeds, --record or --set)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="replay with this TableConfig field changed (a rule off or tuned: --set photo_spread=0; "
                         "the replays then differ from their recordings, so --check fails)")
    args = ap.parse_args()
    config = _config(args.set)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    for seed in args.record or []:
        print(f"recording {seed} …", file=sys.stderr, flush=True)
        record(seed, args.frames, args.cache)

    def recorded(seed: int) -> bool:
        return (args.cache / f"random-s{seed}-{args.frames}" / RECORDING).is_file()

    # After recording, the rooms just recorded (those that became metric); else the half's recorded rooms.
    half = {"tune": TUNE, "report": REPORT, "seen": SEEN, "all": TUNE + SEEN + REPORT}[args.half]
    seeds = args.seeds or [s for s in (args.record or half) if recorded(s)]
    if not seeds:
        what = "none of them became metric" if args.record else f"none of the {args.half} half's rooms is"
        raise SystemExit(f"no recorded room to replay in {args.cache} ({what}); record some first (--record SEED …)")
    missing = [s for s in seeds if not recorded(s)]
    if missing:
        raise SystemExit(f"rooms {' '.join(map(str, missing))} have no recording in {args.cache}; record them "
                         f"first (--record {' '.join(map(str, missing))})")
    rows = []
    print(f"{'seed':>5} {'given':>9} {'IoU':>5} {'m²':>5} {'true m²':>7} {'hull IoU':>8} {'seen':>5} "
          f"{'ms':>5} {'same':>4}")
    for seed in seeds:
        path = args.cache / f"random-s{seed}-{args.frames}"
        r = replay(path, seen=not args.no_seen, config=config)
        rows.append(r)
        seen = r.get("seen", float("nan"))
        print(f"{seed:>5} {str(r.get('given_table')):>9} {r.get('given_iou', 0):5.2f} {r.get('given_m2', 0):5.2f} "
              f"{r['true_m2']:7.2f} {r['hull_iou']:8.2f} {seen:5.2f} {r['table_cpu_ms']:5.1f} "
              f"{'yes' if r['replayed_same'] else 'no':>4}", flush=True)
    med = {k: float(np.median(v)) for k in ("given_iou", "hull_iou", "seen", "table_cpu_ms")
           if (v := [r[k] for r in rows if r.get(k) is not None])}
    print("median: " + ", ".join(f"{k} {v:.3f}" for k, v in med.items()))
    # A replay of a few rooms must not overwrite a half's figures (the README's).
    if args.seeds or args.record or args.set:
        name = "table_replay_custom.json"
    else:
        name = "table_replay.json" if args.half == "tune" else f"table_replay_{args.half}.json"
    out = args.out or ROOT / "bench" / "results" / name
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"seeds": seeds, "frames": args.frames, "set": args.set, "median": med, "rooms": rows},
                              indent=1, default=float))
    print(f"→ {out}")
    if args.check and not all(r["replayed_same"] for r in rows):
        print("a replay differs from its recorded run", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
