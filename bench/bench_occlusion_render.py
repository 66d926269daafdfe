"""AR compositor cost per frame at 640×480: house, + 3 avatars, + shared area, + occlusion test.

    .venv/bin/python bench/bench_occlusion_render.py [--frames 40]

Renders a rendered room's frames (true depth as the occlusion depth, "oracle depth")
from a camera orbiting the table. Prints medians and writes bench/results/occlusion_render.json;
timings on a shared machine are inflated by the other processes (load average recorded).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coplanar.peer.avatars import Avatar  # noqa: E402
from coplanar.peer.render import ORACLE_LABEL, ARRenderer  # noqa: E402
from coplanar.shared.sim import SequenceRenderer, room_spec  # noqa: E402
from coplanar.shared.sim.sequence import intrinsics  # noqa: E402
from coplanar.shared.sim.trajectories import pose_looking_at as look_at  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "occlusion_render.json"




def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    seq = SequenceRenderer(room_spec("room-a", frames=2))
    k = intrinsics(seq.spec)
    table_z = seq.spec.table_height
    T_SP = np.eye(4)
    T_SP[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # y up (world z), x = world x
    T_SP[:3, 3] = (0.0, 0.0, table_z)
    avatars = [Avatar(f"peer{i}", look_at((1.1 * np.cos(a), 1.1 * np.sin(a), table_z + 0.45), (0, 0, table_z)))
               for i, a in enumerate((2.0, 3.2, 4.4))]
    area = [(-0.4, 0.3), (0.4, 0.3), (0.4, -0.3), (-0.4, -0.3)][::-1]
    ren = ARRenderer(k)
    cases = {
        "house": {},
        "house + 3 avatars": {"avatars": avatars},
        "house + 3 avatars + area": {"avatars": avatars, "area_xz": area},
        "all + occlusion (oracle depth)": {"avatars": avatars, "area_xz": area, "occlude": True},
    }
    frames = []
    for i in range(args.frames):
        a = 2 * np.pi * i / args.frames
        T_wc = look_at((1.3 * np.cos(a), 1.3 * np.sin(a), table_z + 0.5), (0, 0, table_z + 0.05))
        image, depth = seq.renderer.render(T_wc)
        frames.append((T_wc, image, depth))
    load = os.getloadavg()
    result = {"image": [k.width, k.height], "frames": args.frames, "load_avg": load, "cases": {}}
    for name, kw in cases.items():
        times = []
        for T_wc, image, depth in frames:
            occ = kw.get("occlude", False)
            t0 = time.perf_counter()
            ren.render(image, T_wc, T_SP, kw.get("avatars", ()), kw.get("area_xz"),
                       depth=depth if occ else None, depth_label=ORACLE_LABEL if occ else None)
            times.append((time.perf_counter() - t0) * 1e3)
        result["cases"][name] = {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90))}
    print(f"\nAR compositor, {k.width}x{k.height}, {args.frames} frames, load avg {load[0]:.1f}")
    print(f"{'case':34s} {'p50 ms':>8s} {'p90 ms':>8s}")
    for name, r in result["cases"].items():
        print(f"{name:34s} {r['median_ms']:8.1f} {r['p90_ms']:8.1f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
