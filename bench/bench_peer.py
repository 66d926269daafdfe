"""The peer's frame loop beyond tracking: CPU per frame by stage, and the publish rate of 3 peers + a recorder.

Real `coplanar peer` processes on loopback Zenoh (explicit tcp/127.0.0.1 endpoints, multicast
scouting off) on rooms rendered by `coplanar sim` (cached under .cache/coplanar/bench-peer):
* stages: one peer at a time, every frame as fast as it goes (no --realtime), ground-truth and SLAM
  trackers; the loop's own CPU per frame by stage from its --stats-json "stages" (peer/frame_loop.py
  StageClock: thread_time of the frame loop's thread), medians and p95, and the whole process's CPU
  per frame (the source's prefetch thread, Zenoh's and the coordination thread included);
* rates: 1, then 3 ground-truth peers (rooms a, b, c) at their source's 30 Hz (--realtime --loop)
  and a `coplanar record`, all on this machine: each peer's publish rate over the steady part.
`--baseline REV` runs the same on a copy of REV's tree (git archive) first: same machine, same run.

    .venv/bin/python bench/bench_peer.py [--baseline REV] [--frames 150] [--seconds 20]

Prints a table and writes bench/results/peer.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from revisions import short_rev, tree_at  # noqa: E402

from coplanar.peer.frame_loop import STAGES  # noqa: E402
from coplanar.peer.report import PeerReport  # noqa: E402
from coplanar.shared.net import free_port  # noqa: E402
from coplanar.shared.sim import render_room, room_spec  # noqa: E402

CACHE = ROOT / ".cache" / "coplanar" / "bench-peer"
ROOMS = ("room-a", "room-b", "room-c")
ROOM_FRAMES = 300


def rooms() -> dict[str, Path]:
    return {name: render_room(room_spec(name, trajectory="orbit", frames=ROOM_FRAMES),
                              CACHE / f"{name}-orbit-{ROOM_FRAMES}") for name in ROOMS}


def _peer_cmd(code: Path, peer: str, room: Path, port: int, connect: list[int], stats: Path,
              extra: list[str]) -> list[str]:
    cmd = [sys.executable, "-m", "coplanar", "peer", "--id", peer, "--source", str(room), "--room", "benchpeer",
           "--no-multicast", "--listen", f"tcp/127.0.0.1:{port}", "--stats-json", str(stats), *extra]
    for p in connect:
        cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
    return cmd


def _env(code: Path) -> dict:
    # The code under test first on the path (a baseline worktree's peer/, not the editable install's).
    return {**os.environ, "PYTHONPATH": str(code), "PYTHONUNBUFFERED": "1"}


def stage_run(code: Path, room: Path, tracker: str, frames: int, tmp: Path) -> dict:
    stats = tmp / f"stages-{tracker}.json"
    cmd = _peer_cmd(code, "a", room, free_port(), [], stats, ["--tracker", tracker, "--frames", str(frames)])
    subprocess.run(cmd, cwd=code, env=_env(code), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                   timeout=900)
    report = PeerReport.load(stats)
    st = report.stages
    plane = report.plane
    return {"tracker": tracker, "frames": st.frames, "cpu_ms": st.cpu_ms,
            "process_cpu_ms_per_frame": st.process_cpu_ms_per_frame, "fps_flat_out": report.fps,
            # What the table came out as, to compare before and after (the same frames, the same table).
            "table": {"T_SP": plane.T_SP, "hull_xz": plane.hull_xz, "shape": plane.shape,
                      "events": [h.event for h in plane.history]}}


def rate_run(code: Path, room_dirs: list[Path], seconds: float, tmp: Path, recorder: bool) -> dict:
    ports = [free_port() for _ in room_dirs]
    procs, stats = [], []
    try:
        for k, room in enumerate(room_dirs):
            peer = "abc"[k]
            stats.append(tmp / f"rate-{len(room_dirs)}-{peer}.json")
            procs.append(subprocess.Popen(
                _peer_cmd(code, peer, room, ports[k], ports[:k], stats[-1],
                          ["--tracker", "groundtruth", "--realtime", "--loop", "--duration", str(seconds)]),
                cwd=code, env=_env(code), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        rec = None
        if recorder:
            cmd = [sys.executable, "-m", "coplanar", "record", str(tmp / f"rate-{len(room_dirs)}.mcap"), "--room",
                   "benchpeer", "--no-multicast", "--duration", str(seconds + 2),
                   *sum((["--connect", f"tcp/127.0.0.1:{p}"] for p in ports), [])]
            rec = subprocess.Popen(cmd, cwd=code, env=_env(code), stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL)
        for p in procs:
            p.wait(timeout=seconds + 120)
        if rec is not None:
            rec.wait(timeout=60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    out = {}
    for path in stats:
        report = PeerReport.load(path)
        t = np.array([r.t for r in report.poses])
        # The steady part: past the start-up (Zenoh, first frames) and before the end.
        sel = t[(t >= t[0] + 3.0) & (t <= t[-1] - 0.5)] if len(t) > 10 else t
        rate = (len(sel) - 1) / (sel[-1] - sel[0]) if len(sel) > 1 else 0.0
        out[report.id] = {"publish_hz": float(rate), "frames": report.frames, "dropped": report.dropped,
                          "loop_cpu_ms_median": {k: v.get("median") for k, v in report.stages.cpu_ms.items()},
                          "process_cpu_ms_per_frame": report.stages.process_cpu_ms_per_frame}
    return out


def measure(code: Path, label: str, args: argparse.Namespace, room_dirs: dict[str, Path]) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"bench-peer-{label}-") as d:
        tmp = Path(d)
        res = {"code": label, "stages": [stage_run(code, room_dirs["room-a"], tr, n, tmp)
                                         for tr, n in (("groundtruth", args.frames), ("slam", args.slam_frames))]}
        res["rates"] = {
            "1_peer": rate_run(code, [room_dirs["room-a"]], args.seconds, tmp, recorder=False),
            "3_peers_recorder": rate_run(code, [room_dirs[r] for r in ROOMS], args.seconds, tmp, recorder=True)}
    return res


def print_table(results: list[dict]) -> None:
    for tracker in ("groundtruth", "slam"):
        print(f"\nframe loop CPU ms a frame, {tracker} tracker (median / p95)")
        print(f"{'stage':18s}" + "".join(f"{r['code']:>22s}" for r in results))
        rows = [*STAGES, "beyond_tracking", "total"]
        for stage in rows:
            cells = []
            for r in results:
                st = next(s for s in r["stages"] if s["tracker"] == tracker)["cpu_ms"].get(stage, {})
                cells.append(f"{st.get('median', float('nan')):9.2f} / {st.get('p95', float('nan')):8.2f}")
            print(f"{stage:18s}" + "".join(f"{c:>22s}" for c in cells))
        cells = [f"{next(s for s in r['stages'] if s['tracker'] == tracker)['process_cpu_ms_per_frame']:9.2f}"
                 for r in results]
        print(f"{'process (mean)':18s}" + "".join(f"{c:>22s}" for c in cells))
    print("\npublish rate Hz (source 30 Hz)")
    for r in results:
        for k, v in r["rates"].items():
            print(f"  {r['code']:12s} {k:18s} " + "  ".join(f"{p}: {x['publish_hz']:5.1f} Hz "
                                                             f"(dropped {x['dropped']})" for p, x in v.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", help="git revision to measure first, on a copy of its tree")
    ap.add_argument("--frames", type=int, default=150, help="frames of the ground-truth stage run")
    ap.add_argument("--slam-frames", type=int, default=150, help="frames of the SLAM stage run")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each publish-rate run")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "peer.json")
    args = ap.parse_args()
    room_dirs = rooms()
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-peer-base-") as base:
        if args.baseline is not None:
            tree_at(args.baseline, Path(base))
            results.append(measure(Path(base), f"before {short_rev(args.baseline)}", args, room_dirs))
        head = short_rev("HEAD")
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--", "peer", "shared"], cwd=ROOT,
                                    capture_output=True, text=True).stdout.strip())
        results.append(measure(ROOT, f"after {head}{'+' if dirty else ''}", args, room_dirs))
    print_table(results)
    if len(results) == 2:
        for tracker in ("groundtruth", "slam"):
            a, b = (next(s for s in r["stages"] if s["tracker"] == tracker)["table"] for r in results)
            # The ground-truth peer is deterministic; SLAM's mapping thread may make two runs differ anyway.
            print(f"{tracker}: table before == after: {a == b}")
            results[1].setdefault("same_table_as_before", {})[tracker] = a == b
    out = {"bench": "peer", "cpus": os.cpu_count(), "loadavg": list(os.getloadavg()), "t": time.time(),
           "frames": args.frames, "slam_frames": args.slam_frames, "seconds": args.seconds, "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
