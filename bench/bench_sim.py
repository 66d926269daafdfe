"""Render speed of `coplanar sim` at 640×480: median ms per frame for each trajectory.

Measures the renderer alone (what an in-process demo pays per frame; wall and CPU time,
OpenCV held to one thread) and the PNG encoding of rgb + depth that `render_room` adds
on top (it overlaps encoding with rendering in two threads), after a scene build that
is timed separately (later trajectories of the same room reuse the cached scene).
Target: ≥ 20 frames/s rendering on one core. Prints a table, writes bench/results/sim.json.

    .venv/bin/python bench/bench_sim.py [--frames 60] [--room room-b] [--effects]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np

from coplanar.shared.sim import TRAJECTORIES, SequenceRenderer, room_spec

TARGET_FPS = 20.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60, help="frames timed per trajectory (spread over 300)")
    ap.add_argument("--room", default="room-b", help="room preset (default room-b, the largest table)")
    ap.add_argument("--effects", action="store_true", help="also enable noise, blur and exposure drift")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "sim.json"))
    args = ap.parse_args()
    # The target is for one core: keep OpenCV from spreading a frame over threads.
    cv2.setNumThreads(1)

    rows = []
    for trajectory in TRAJECTORIES:
        spec = room_spec(args.room, trajectory=trajectory, frames=300, noise=args.effects, blur=args.effects,
                         exposure_drift=args.effects)
        t0 = time.perf_counter()
        seq = SequenceRenderer(spec)
        build_s = time.perf_counter() - t0
        idx = np.linspace(0, spec.frames - 1, args.frames).astype(int)
        wall_ms, cpu_ms, encode_ms = [], [], []
        for i in idx:
            c0 = time.process_time()
            t0 = time.perf_counter()
            fr = seq.render(int(i))
            t1 = time.perf_counter()
            cpu_ms.append((time.process_time() - c0) * 1e3)
            cv2.imencode(".png", fr.image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            cv2.imencode(".png", np.round(fr.depth * 5000).astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 1])
            t2 = time.perf_counter()
            wall_ms.append((t1 - t0) * 1e3)
            encode_ms.append((t2 - t1) * 1e3)
        r = float(np.median(wall_ms))
        e = float(np.median(encode_ms))
        rows.append({"trajectory": trajectory, "room": args.room, "frames_timed": len(idx), "build_s": build_s,
                     "render_ms_median": r, "render_cpu_ms_median": float(np.median(cpu_ms)),
                     "render_ms_p90": float(np.percentile(wall_ms, 90)), "render_fps": 1e3 / r,
                     "encode_ms_median": e, "serial_fps": 1e3 / (r + e)})

    print(f"{'trajectory':<10} {'build s':>8} {'render ms':>10} {'cpu ms':>8} {'p90 ms':>8} {'render fps':>11} "
          f"{'png ms':>8} {'serial fps':>11}")
    for row in rows:
        print(f"{row['trajectory']:<10} {row['build_s']:8.2f} {row['render_ms_median']:10.1f} "
              f"{row['render_cpu_ms_median']:8.1f} {row['render_ms_p90']:8.1f} {row['render_fps']:11.1f} "
              f"{row['encode_ms_median']:8.1f} {row['serial_fps']:11.1f}")
    worst = min(r["render_fps"] for r in rows)
    load = os.getloadavg()
    print(f"slowest trajectory renders at {worst:.1f} frames/s (target {TARGET_FPS:.0f}); "
          f"load average {load[0]:.2f} on {os.cpu_count()} CPUs (other work inflates these times)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"bench": "sim", "width": 640, "height": 480, "effects": args.effects,
                               "target_fps": TARGET_FPS, "min_render_fps": worst, "meets_target": worst >= TARGET_FPS,
                               "loadavg": list(load), "cpus": os.cpu_count(), "opencv_threads": 1,
                               "machine": platform.machine(), "python": platform.python_version(),
                               "rows": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
