"""The shared table over random rooms (issue 14): how much of what the true tables allow users share.

Twenty rooms, `shared.sim.random_room(seed)` for seeds 3000–3019 (tables 0.6–2.0 × 0.6–1.2 m,
every path: marker first, walk up, seated sway, orbit), each run once as a peer runs it: the
peer's tracker (`--tracker groundtruth`: the true poses and the plane from rendered depth, as
`coplanar peer --tracker groundtruth`; `--tracker slam`: monocular SLAM with the marker's scale) and
its table estimator (peer/table.py) fed every frame, the table frame and outline it gives out
recorded as they change. Twenty sessions of three users each then sit at rooms (k, k+1, k+2)
mod 20: the leader's own logic (peer/leader.py) seats each user when its table is first given
out, in that order, and intersects the tables as they are at the end, and the area is scored
against the true tables:

    area          the leader's shared area (m²)
    valid         the part of it on every true table
    best          the most aligned, centred rectangles of the true tables share with the seats the
                  leader may give (collaboration: distinct edges, θ = 90° · seat; classroom: θ = 0,
                  tables lined up at the users' edges), each user's depth and width as its frame sees them
    smallest      the smallest of the three tables

in collaboration mode (edge-aligned frames and edge seats; and the paper's frames and seats for
comparison) and in classroom mode (the same rectangles, anchored at the users' edges).

    .venv/bin/python bench/bench_shared_area.py                       # groundtruth tracker, 300 frames
    .venv/bin/python bench/bench_shared_area.py --tracker slam
    .venv/bin/python bench/bench_shared_area.py --seeds 3000 3001 3002 --rerun

Per-room runs are kept in .cache/coplanar/bench-shared-area/ (reused while peer/table.py and
peer/plane.py are unchanged); results go to bench/results/shared_area_<tracker>.json.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coplanar.peer.leader import compute_intersection, decide_seats  # noqa: E402
from coplanar.peer.table import TableConfig, TableEstimator  # noqa: E402
from coplanar.peer.trackers import GroundTruthTracker, SlamTracker  # noqa: E402
from coplanar.session_eval import best_shared_area, load_truth, to_world, true_table_frame  # noqa: E402
from coplanar.shared.datasets import open_source, read_groundtruth  # noqa: E402
from coplanar.shared.geometry import hull_to_shared, intersect_convex, seat_angle  # noqa: E402
from coplanar.shared.metrics import umeyama  # noqa: E402
from coplanar.shared.sim import random_room, render_room  # noqa: E402

SEEDS = tuple(range(3000, 3020))
USERS = 3
TARGET = 0.85  # of the best achievable
CACHE = ROOT / ".cache" / "coplanar"


def code_version() -> str:
    h = hashlib.sha256()
    for f in ("peer/table.py", "peer/plane.py", "peer/trackers.py"):
        h.update((ROOT / f).read_bytes())
    return h.hexdigest()[:16]


def render(seed: int, frames: int) -> Path:
    spec = random_room(seed, frames=frames)
    path = CACHE / "bench-rooms" / f"random-{seed}-{spec.trajectory}-{frames}"
    render_room(spec, path)
    return path


def run_room(path: Path, tracker_name: str) -> dict:
    """One peer on one room: every frame through its tracker and table estimator; the table frames
    and outlines it gives out (edges and paper), when they change, and its camera path."""
    scene = json.loads((path / "scene.json").read_text())
    src = open_source(path, with_depth=tracker_name == "groundtruth")
    intr = src.intrinsics
    if tracker_name == "groundtruth":
        tracker = GroundTruthTracker(path, intr)
    else:
        tracker = SlamTracker(intr, path / "marker.png", scene["marker"]["width_m"])
    table = TableEstimator(tracker.plane_config, TableConfig())
    events: list[dict] = []  # every change of what the peer gives out (edges frame)
    cams: list[tuple[float, list]] = []  # (frame time, T_SC) of tracked frames, for the alignment

    def rescaled(factor: float) -> None:
        """The map changed units (the peer's own hook): the table and the camera path go with it."""
        table.rescale(factor)
        cams[:] = [(t, _scaled(T, factor)) for t, T in cams]

    tracker.on_rescale(rescaled)
    given = None
    ms = []
    try:
        for i, fr in enumerate(src.frames()):
            tr = tracker.track(fr)
            if tr.state != "ok" or not tracker.ready_for_plane:
                continue
            cams.append((fr.t, tr.T_SC.tolist()))
            t0 = time.perf_counter()
            table.update(tr.points_S, tr.T_SC[:3, 3], prior=tracker.plane_prior, image=fr.image, K=intr.K,
                         dist=intr.dist, T_SC=tr.T_SC)
            ms.append((time.perf_counter() - t0) * 1e3)
            if table.locked:
                tracker.table_locked()
            now = None if table.T_SP is None or len(table.hull) < 3 else (table.table_kind, table.T_SP.tolist(),
                                                                           table.hull.tolist())
            if now != given and now is not None:
                events.append({"frame": i, "table": now[0], "T_SP": now[1], "hull": now[2],
                               "paper_T_SP": table.plane.T_SP.tolist(), "paper_hull": table.plane.hull.tolist()})
            given = now
    finally:
        src.close()
        tracker.close()
    return {"room": path.name, "tracker": tracker_name, "frames": i + 1, "events": events, "cams": cams,
            "table_ms_median": float(np.median(ms)) if ms else None,
            "scaled": bool(tracker.scaled), "shape": table.shape}


def _scaled(T: list, factor: float) -> list:
    T = np.asarray(T, float).copy()
    T[:3, 3] *= factor
    return T.tolist()


def alignment(room: dict, path: Path) -> tuple[np.ndarray, float]:
    """S → world: the first true camera pose (groundtruth tracker) or a Sim(3) fit of the path (SLAM)."""
    t_gt, G = read_groundtruth(path / "groundtruth.txt")
    if room["tracker"] == "groundtruth":
        return G[0].copy(), 1.0
    est, ref = [], []
    for t, T in room["cams"]:
        i = int(np.argmin(np.abs(t_gt - t)))
        if abs(t_gt[i] - t) <= 0.02:
            est.append(np.asarray(T)[:3, 3])
            ref.append(G[i][:3, 3])
    R, t, s = umeyama(np.asarray(est), np.asarray(ref), with_scale=True)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    return A, float(s)


def true_table(path: Path, T_WP_est: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
    """The true table in the peer's frame moved onto the true plane (x, z), and its (depth, width) as
    that frame sees it (session_eval's truth)."""
    truth = load_truth(path)
    inv = np.linalg.inv(true_table_frame(T_WP_est, truth))
    xz = (truth.corners_W @ inv[:3, :3].T + inv[:3, 3])[:, [0, 2]]
    c = truth.corners_W
    e1, e2 = c[1] - c[0], c[3] - c[0]
    a, b = float(np.linalg.norm(e1)), float(np.linalg.norm(e2))
    x = T_WP_est[:3, 0]
    return xz, ((a, b) if abs(x @ e1) / a >= abs(x @ e2) / b else (b, a))


def table_size(path: Path) -> tuple[float, float]:
    return tuple(json.loads((path / "scene.json").read_text())["table"]["size"])


def _front(T_SP: np.ndarray, hull: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The classroom frame of an edge-aligned table: its origin moved to the user's edge (x max)."""
    d = float(np.max(hull[:, 0]))
    T = np.asarray(T_SP, float).copy()
    T[:3, 3] = T[:3, 3] + d * T[:3, 0]
    return T, hull - [d, 0.0]


def session(rooms: list[dict], paths: list[Path], mode: str, frame: str) -> dict:
    """Three users at these rooms, started together: the leader's seats as it decides them on each
    table it is given (peer/leader.py, in the order of the rooms' frames), the shared area of the
    tables as they are at the end, against the true tables."""
    users = [f"u{k}" for k in range(len(rooms))]
    timeline = []
    for u, r in zip(users, rooms, strict=True):
        for ev in r["events"]:
            if frame == "paper":
                T, h, kind = np.asarray(ev["paper_T_SP"]), np.asarray(ev["paper_hull"]), "points"
            else:
                T, h, kind = np.asarray(ev["T_SP"]), np.asarray(ev["hull"]), ev["table"]
                if mode == "classroom" and kind == "rectangle":
                    T, h = _front(T, h)
            timeline.append((ev["frame"], u, T, h, kind))
    timeline.sort(key=lambda e: (e[0], e[1]))
    tables, kinds, final = {}, {}, {}
    seats, n = decide_seats({}, users, {}, mode, "paper" if frame == "paper" else "edges")
    for _, u, T, h, kind in timeline:
        tables[u], kinds[u], final[u] = h, kind, (T, h)
        seats, n = decide_seats(seats, users, tables, mode, "paper" if frame == "paper" else "edges", kinds)
    theta = {u: seat_angle(seats[u], n, mode) if u in seats else 0.0 for u in users}
    shared = {u: hull_to_shared(h, theta[u]) for u, (_, h) in final.items()}
    pts, area, members = compute_intersection(shared)
    true_tables, extents = [], []
    for u, r, p in zip(users, rooms, paths, strict=True):
        if u not in final:
            continue
        A, s = alignment(r, p)
        xz, ext = true_table(p, to_world(A, s, final[u][0]))
        true_tables.append(hull_to_shared(xz, theta[u]))
        extents.append(ext)
    true_pts, true_area = intersect_convex(true_tables) if true_tables else (np.zeros((0, 2)), 0.0)
    valid = intersect_convex([pts, true_pts])[1] if len(pts) >= 3 and len(true_pts) >= 3 else 0.0
    union = area + true_area - valid
    best = best_shared_area(extents, mode) if len(extents) == len(users) else {"seated": 0.0, "any": 0.0}
    sizes = [table_size(p) for p in paths]
    smallest = min(a * b for a, b in sizes)
    return {"rooms": [r["room"] for r in rooms], "members": members, "seats": seats, "n": n, "area": area,
            "valid": valid, "true_area": true_area, "iou": valid / union if union > 0 else None,
            "best": best["seated"], "best_any": best["any"], "smallest": smallest,
            "kinds": {u: kinds.get(u) for u in users},
            "of_best": area / best["seated"] if best["seated"] else None,
            "valid_of_best": valid / best["seated"] if best["seated"] else None,
            "of_smallest": area / smallest}


def summarise(rows: list[dict]) -> dict:
    def stat(key):
        v = [r[key] for r in rows if r.get(key) is not None]
        return {"median": float(np.median(v)), "min": float(np.min(v)), "n": len(v)} if v else None
    return {"of_best": stat("of_best"), "valid_of_best": stat("valid_of_best"), "iou": stat("iou"),
            "of_smallest": stat("of_smallest"),
            "at_target": sum(1 for r in rows if (r.get("of_best") or 0) >= TARGET),
            "valid_at_target": sum(1 for r in rows if (r.get("valid_of_best") or 0) >= TARGET), "sessions": len(rows)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tracker", choices=("groundtruth", "slam"), default="groundtruth")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rerun", action="store_true", help="run every room again (else reuse cached runs)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    version = code_version()
    cache = CACHE / "bench-shared-area" / args.tracker
    cache.mkdir(parents=True, exist_ok=True)
    rooms, paths = [], []
    for seed in args.seeds:
        path = render(seed, args.frames)
        f = cache / f"{path.name}.json"
        room = json.loads(f.read_text()) if f.is_file() and not args.rerun else None
        if room is None or room.get("version") != version:
            t0 = time.time()
            room = run_room(path, args.tracker)
            room["version"] = version
            room["wall_s"] = time.time() - t0
            f.write_text(json.dumps(room))
        ev = room["events"]
        rect = next((e["frame"] for e in ev if e.get("table") == "rectangle"), None)
        print(f"{path.name:34s} {room['shape'] or '-':9s} table given out at frame {ev[0]['frame'] if ev else '-'}, "
              f"a rectangle from frame {rect if rect is not None else '-'}; table estimator "
              f"{room['table_ms_median'] or 0:.0f} ms/frame", file=sys.stderr, flush=True)
        rooms.append(room)
        paths.append(path)
    results = {"tracker": args.tracker, "frames": args.frames, "seeds": args.seeds, "version": version,
               "rooms": [{k: r[k] for k in ("room", "shape", "scaled", "table_ms_median")} |
                         {"given_at": r["events"][0]["frame"] if r["events"] else None,
                          "rectangle_at": next((e["frame"] for e in r["events"] if e.get("table") == "rectangle"),
                                               None)} for r in rooms]}
    m = len(rooms)
    for name, mode, frame in (("collaboration", "collaboration", "edges"), ("classroom", "classroom", "edges"),
                              ("paper", "collaboration", "paper")):
        rows = []
        for k in range(m if m >= USERS else 0):
            idx = [(k + j) % m for j in range(USERS)]
            rows.append(session([rooms[i] for i in idx], [paths[i] for i in idx], mode, frame))
        results[name] = {"sessions": rows, "summary": summarise(rows)}
    print(f"{'mode':14s} {'sessions':>8s} {'area/best med':>13s} {'min':>6s} {'≥85 %':>6s} "
          f"{'valid/best med':>14s} {'min':>6s} {'≥85 %':>6s} {'IoU med':>7s} {'area/smallest med':>17s}")
    for name in ("collaboration", "classroom", "paper"):
        s = results[name]["summary"]
        if not s["of_best"]:
            continue
        ob, vb = s["of_best"], s["valid_of_best"]
        print(f"{name:14s} {s['sessions']:8d} {100 * ob['median']:12.0f}% {100 * ob['min']:5.0f}% {s['at_target']:6d} "
              f"{100 * vb['median']:13.0f}% {100 * vb['min']:5.0f}% {s['valid_at_target']:6d} "
              f"{s['iou']['median']:7.2f} {100 * s['of_smallest']['median']:16.0f}%")
    out = args.out or ROOT / "bench" / "results" / f"shared_area_{args.tracker}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
