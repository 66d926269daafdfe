"""A frame's CPU and wall time in tracking, this checkout's `peer/slam` against an older revision's,
paired frame by frame in one process (issue 17: a faster frame, same results).

Run to run, this 2-core box moves a frame's time by ±20 % (other tenants, the CPU's clock), far
more than most changes to the tracker's code. So both versions run here in one process on the
same frames: REV's `peer/slam` (extracted with `git archive` into a temporary folder and loaded
as a package of its own) and this checkout's, each frame tracked by both in alternating order,
mapping inline (deterministic) with its time left out, so each frame gives a ratio of two
timings taken a few milliseconds apart. Both see no marker (the two-view start), so the
tracking thread alone is compared. Per frame the two poses and states are compared too: a
change meant to be the same to the bit shows as "identical"; otherwise the first frame where
they part is given.

    .venv/bin/python bench/bench_tracking_paired.py --baseline f41f0fb
    .venv/bin/python bench/bench_tracking_paired.py --baseline HEAD~3 --seeds 2201 --frames 120

The rooms are `bench_generalize`'s (`shared.sim.random_room`), rendered into its cache; the
default seeds are of its tuning half. Prints a table and writes JSON
(bench/results/tracking_paired.json by default).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from revisions import short_rev, tree_at  # noqa: E402

import coplanar.peer.slam as current_slam  # noqa: E402
from coplanar.shared.datasets import open_source  # noqa: E402

DEFAULT_SEEDS = (1003, 1009)  # a walk-up and an orbit of the tuning half


def load_package(folder: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, folder / "__init__.py",
                                                  submodule_search_locations=[str(folder)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


class Timed:
    """A System of one package whose track() reports the frame's CPU (the process's: every thread
    that worked on it) and its wall time, mapping excluded."""

    def __init__(self, package, intrinsics):
        self.in_mapping = 0.0
        self.in_mapping_wall = 0.0
        self.system = package.System(intrinsics, package.Settings(threaded_mapping=False))
        # Mapping runs inside the tracker's call to mapper.insert (inline): time it on this
        # system's own mapper, so nothing of the package's classes is patched.
        insert = self.system.mapper.insert

        def timed_insert(*a):
            c, w = time.process_time(), time.perf_counter()
            try:
                insert(*a)
            finally:
                self.in_mapping += time.process_time() - c
                self.in_mapping_wall += time.perf_counter() - w

        self.system.mapper.insert = timed_insert

    def track(self, image, t):
        before, before_wall = self.in_mapping, self.in_mapping_wall
        # The process's CPU: both systems run here alone (mapping inline), so it is this frame's on
        # every thread that worked on it (the extractor's worker, OpenCV's own pool), mapping left out.
        c, w = time.process_time(), time.perf_counter()
        r = self.system.track(image, t)
        wall = (time.perf_counter() - w) - (self.in_mapping_wall - before_wall)
        cpu = (time.process_time() - c) - (self.in_mapping - before)
        return r, cpu, wall


def run_room(baseline, path: Path, frames: int) -> dict:
    # Every frame decoded before the timing starts: the source's prefetch thread decoding the next
    # ones would be the process's CPU during a frame (~7 ms a frame of PNG decoding here).
    src = open_source(path, with_depth=False)
    try:
        intrinsics = src.intrinsics
        images = [(fr.image, fr.t) for _, fr in zip(range(frames), src, strict=False)]
    finally:
        src.close()
    pairs = [Timed(baseline, intrinsics), Timed(current_slam, intrinsics)]
    cpu, wall = [[], []], [[], []]
    tracked = [0, 0]
    diverged = None
    try:
        for i, (image, t) in enumerate(images):
            got = [None, None]
            for j in ((0, 1) if i % 2 == 0 else (1, 0)):  # alternate who goes first (caches)
                got[j], c, w = pairs[j].track(image, t)
                cpu[j].append(c * 1000.0)
                wall[j].append(w * 1000.0)
            a, b = got
            tracked[0] += a.state == "ok"
            tracked[1] += b.state == "ok"
            same = a.state == b.state and ((a.T_SC is None and b.T_SC is None) or
                                           (a.T_SC is not None and b.T_SC is not None and
                                            np.array_equal(a.T_SC, b.T_SC)))
            if not same and diverged is None:
                diverged = i
            if i % 50 == 0:
                print(f"  {path.name}: frame {i}", file=sys.stderr)
    finally:
        for p in pairs:
            p.system.close()
    base, new = np.array(cpu[0]), np.array(cpu[1])
    ratio = new / np.maximum(base, 1e-6)
    base_w, new_w = np.array(wall[0]), np.array(wall[1])
    ratio_w = new_w / np.maximum(base_w, 1e-6)
    return {"room": path.name, "frames": len(base), "baseline_cpu_ms_median": float(np.median(base)),
            "cpu_ms_median": float(np.median(new)), "ratio_median": float(np.median(ratio)),
            "ratio_q25": float(np.percentile(ratio, 25)), "ratio_q75": float(np.percentile(ratio, 75)),
            "baseline_wall_ms_median": float(np.median(base_w)), "wall_ms_median": float(np.median(new_w)),
            "wall_ratio_median": float(np.median(ratio_w)), "wall_ratio_q25": float(np.percentile(ratio_w, 25)),
            "wall_ratio_q75": float(np.percentile(ratio_w, 75)),
            "tracked": tracked[1], "baseline_tracked": tracked[0],
            "identical": diverged is None, "first_divergence": diverged}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", required=True, metavar="REV", help="the revision to compare against")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(DEFAULT_SEEDS), help="random rooms")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("COPLANAR_SIM_CACHE", "/tmp/coplanar-sim")))
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "tracking_paired.json")
    args = ap.parse_args()
    from bench_generalize import render

    rev = short_rev(args.baseline)
    rows = []
    with tempfile.TemporaryDirectory(prefix="coplanar-baseline-") as tmp:
        tree_at(args.baseline, Path(tmp), "peer/slam")
        baseline = load_package(Path(tmp) / "peer" / "slam", "baseline_slam")
        for seed in args.seeds:
            rows.append(run_room(baseline, render(seed, args.frames, args.cache), args.frames))
    print(f"\nA frame's CPU (all its threads) and wall time, this checkout against {rev}, paired in one "
          f"process (mapping inline, its time excluded; no marker)")
    print(f"{'room':22s} {'frames':>6s} {'tracked':>9s} {'CPU before':>10s} {'now':>6s} {'now/before':>10s} "
          f"{'IQR':>13s} {'wall before':>11s} {'now':>6s} {'now/before':>10s} {'IQR':>13s}  same poses")
    for r in rows:
        same = "identical" if r["identical"] else f"part at frame {r['first_divergence']}"
        print(f"{r['room']:22s} {r['frames']:6d} {r['baseline_tracked']:4d}/{r['tracked']:<4d} "
              f"{r['baseline_cpu_ms_median']:10.2f} {r['cpu_ms_median']:6.2f} "
              f"{r['ratio_median']:10.3f} {r['ratio_q25']:6.3f}-{r['ratio_q75']:.3f} "
              f"{r['baseline_wall_ms_median']:11.2f} {r['wall_ms_median']:6.2f} "
              f"{r['wall_ratio_median']:10.3f} {r['wall_ratio_q25']:6.3f}-{r['wall_ratio_q75']:.3f}  {same}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"baseline": rev, "load_average": os.getloadavg(), "rooms": rows}, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
