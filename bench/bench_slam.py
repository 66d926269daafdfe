"""Benchmark of the localization module (issue 4) on rendered sequences.

For each trajectory and seed: track with the real system (mapping on its own thread),
calibrate the scale from the marker, and compare with the ground truth: the paper's
Tables 1–2 (per-frame RPE before/after scaling), ATE after Sim(3) alignment and after
calibration with SE(3) only, the scale error, tracked fraction, time per frame and peak
RSS. A blackout run (one second of black frames) measures relocalisation.

    .venv/bin/python bench/bench_slam.py            # 3 trajectories × 3 seeds (rooms a, b, c) × 600 frames
    .venv/bin/python bench/bench_slam.py --quick    # 3 trajectories × 1 seed × 300 frames
    .venv/bin/python bench/bench_slam.py --seeds 3 --trajectories orbit --blackout-trajectories \\
        --inline-mapping --out /tmp/slam.json       # one sequence, reproducible, results elsewhere
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coplanar.peer.calibration import load_marker, marker_width_from_scene  # noqa: E402
from coplanar.peer.slam import SWITCH_INTERVAL_S, Settings, System  # noqa: E402
from coplanar.peer.track import track_sequence  # noqa: E402
from coplanar.shared.datasets import open_source, read_groundtruth  # noqa: E402
from coplanar.shared.metrics import evaluate  # noqa: E402
from coplanar.shared.sim import render_room, room_spec  # noqa: E402

TRAJECTORIES = ("orbit", "handheld", "walk-in")
ROOMS = {1: "room-a", 2: "room-b", 3: "room-c"}
TARGETS = {"rpe_trans_m": 0.003, "rpe_rot_deg": 0.3, "ate_sim3_m": 0.01, "ate_se3_m": 0.02, "scale_err": 0.01,
           "median_ms": 33.0, "reloc_frames": 10}


def render(cache: Path, trajectory: str, seed: int, frames: int) -> Path:
    room = ROOMS.get(seed, "room-a")
    spec = room_spec(room, trajectory=trajectory, frames=frames, seed=seed)
    out = cache / f"{room}-{trajectory}-s{seed}-{frames}"
    t0 = time.perf_counter()
    render_room(spec, out)
    if time.perf_counter() - t0 > 1:
        print(f"  rendered {out.name} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return out


def run_one(path: Path, blackout: tuple[int, int] | None = None, threaded: bool = True, paced: bool = True,
            anchor: bool = True, init_parallax_deg: float = Settings.init_min_parallax_deg) -> dict:
    src = open_source(path)
    intr = src.intrinsics
    calibrator = load_marker(path / "marker.png", marker_width_from_scene(path))
    system = System(intr, Settings(threaded_mapping=threaded, init_min_parallax_deg=init_parallax_deg))

    def frames():
        start = t0 = None
        for fr in src:
            image = fr.image
            if blackout and blackout[0] <= fr.index < blackout[0] + blackout[1]:
                image = np.zeros_like(image)
            if paced:
                # A camera delivers a frame every 1/fps s, not faster: wait for the frame's time, as
                # ORB-SLAM2's mono_tum does, so local mapping gets the time a live device gives it.
                if start is None:
                    start, t0 = time.perf_counter(), fr.t
                wait = start + (fr.t - t0) - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            yield fr.t, image

    try:
        run = track_sequence(frames(), system, None if blackout else calibrator, intr, total=len(src), anchor=anchor,
                             progress=True)
    finally:
        system.close()
    gt_t, gt = read_groundtruth(path / "groundtruth.txt")
    summary = run.summary()
    out = {"sequence": path.name, "frames": len(run.states), "summary": summary}
    if blackout:
        back = blackout[0] + blackout[1]
        after = run.states[back:]
        out["reloc_frames"] = after.index("ok") if "ok" in after else None
        out["lost_outside_blackout"] = sum(
            1 for i, s in enumerate(run.states) if s == "lost" and not blackout[0] <= i < back)
        return out
    ts, metric = run.metric_poses()
    scale = run.scale
    raw = metric.copy()
    if scale:
        raw[:, :3, 3] /= scale
    sim3 = evaluate(gt_t, gt, ts, raw, align="sim3")
    before = evaluate(gt_t, gt, ts, raw, align="se3")
    out.update({"ate_sim3": sim3.ate.as_dict(), "true_scale": sim3.scale, "rpe_before": {
        "trans_m": before.rpe_trans.as_dict(), "rot_deg": before.rpe_rot.as_dict()}})
    if scale:
        after = evaluate(gt_t, gt, ts, metric, align="se3")
        out.update({"scale": scale, "scale_paper": run.scale_paper, "scale_err": scale / sim3.scale - 1,
                    "scale_paper_err": (run.scale_paper / sim3.scale - 1) if run.scale_paper else None,
                    "ate_se3": after.ate.as_dict(),
                    "rpe_after": {"trans_m": after.rpe_trans.as_dict(), "rot_deg": after.rpe_rot.as_dict()}})
    return out


def table(title: str, rows: list[tuple[str, dict, dict | None]], unit: str, fmt: str) -> None:
    print(f"\n{title}")
    print(f"{'':28s} {'RMSE':>9s} {'Mean':>9s} {'Median':>9s} {'Max':>9s} {'S.D.':>9s}")
    for name, st, _ in rows:
        if st is None:
            print(f"{name:28s} {'—':>9s}")
            continue
        vals = [st["rmse"], st["mean"], st["median"], st["max"], st["std"]]
        print(f"{name:28s} " + " ".join(f"{v:{fmt}}" for v in vals) + f" {unit}")


def check(agg: dict) -> list[str]:
    """The targets a run misses, in words (an empty list: all met)."""
    missed = []
    limits = [("rpe_trans_m_max", "rpe_trans_m"), ("rpe_rot_deg_max", "rpe_rot_deg"), ("ate_sim3_m_max", "ate_sim3_m"),
              ("ate_se3_m_max", "ate_se3_m"), ("scale_err_abs_max", "scale_err"), ("median_ms", "median_ms")]
    for key, target in limits:
        if agg[key] is None or agg[key] > TARGETS[target]:
            missed.append(f"{key} {agg[key]} > {TARGETS[target]}")
    if agg["uncalibrated"]:
        missed.append(f"not calibrated: {', '.join(agg['uncalibrated'])}")
    if agg["lost_frames"]:
        missed.append(f"{agg['lost_frames']} lost frames")
    if agg["reloc_frames"] is not None and agg["reloc_frames"] > TARGETS["reloc_frames"]:
        missed.append(f"relocalised {agg['reloc_frames']} frames after the blackout > {TARGETS['reloc_frames']}")
    return missed


def summary_row(name: str, r: dict) -> str:
    s = r["summary"]
    se3 = r.get("ate_se3", {}).get("rmse")
    rpe = r.get("rpe_after", r["rpe_before"])
    se, pe = r.get("scale_err"), r.get("scale_paper_err")
    nan = float("nan")
    return (f"{name:26s} {s['tracked_fraction']:8.1%} {s['states'].get('init', 0):5d} {s['states'].get('lost', 0):5d} "
            f"{r['ate_sim3']['rmse'] * 1000:9.2f} {(se3 if se3 is not None else nan) * 1000:8.2f} "
            f"{rpe['trans_m']['rmse'] * 1000:8.3f} {r['rpe_before']['rot_deg']['rmse']:7.3f} "
            f"{se if se is not None else nan:+9.2%} {pe if pe is not None else nan:+9.2%} "
            f"{s['scale_frame'] if s['scale_frame'] is not None else -1:6d} "
            f"{s['median_ms']:7.1f} {s['p95_ms']:7.1f} {s['median_cpu_ms']:7.1f}")


def aggregate(results: list[dict], blackouts: list[dict]) -> dict:
    reloc = [b["reloc_frames"] for b in blackouts]
    return {
        "ate_sim3_m_max": max(r["ate_sim3"]["rmse"] for r in results),
        "ate_se3_m_max": max((r["ate_se3"]["rmse"] for r in results if "ate_se3" in r), default=None),
        "rpe_trans_m_max": max(r.get("rpe_after", r["rpe_before"])["trans_m"]["rmse"] for r in results),
        "rpe_rot_deg_max": max(r["rpe_before"]["rot_deg"]["rmse"] for r in results),
        "scale_err_abs_max": max((abs(r["scale_err"]) for r in results if "scale_err" in r), default=None),
        "median_ms": float(np.median([r["summary"]["median_ms"] for r in results])),
        "median_cpu_ms": float(np.median([r["summary"]["median_cpu_ms"] for r in results])),
        "tracked_fraction_min": min(r["summary"]["tracked_fraction"] for r in results),
        "tracked_fraction_median": float(np.median([r["summary"]["tracked_fraction"] for r in results])),
        "lost_frames": sum(r["summary"]["states"].get("lost", 0) for r in results),
        "uncalibrated": [r["sequence"] for r in results if "scale" not in r],
        # The worst relocalisation over the blackout runs (None: one never relocalised, or none ran).
        "reloc_frames": (None if None in reloc else max(reloc)) if reloc else None,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def main() -> int:
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # as `coplanar track` and `coplanar peer` do at their entry
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one seed, 300 frames")
    ap.add_argument("--frames", type=int, help="frames per sequence (default 600, quick 300)")
    ap.add_argument("--seeds", type=int, nargs="+", help="seeds (default 1 2 3, quick 1); seed → room: "
                    + ", ".join(f"{k} → {v}" for k, v in ROOMS.items()))
    ap.add_argument("--trajectories", nargs="+", choices=TRAJECTORIES, default=list(TRAJECTORIES))
    ap.add_argument("--blackout-trajectories", nargs="*", choices=TRAJECTORIES, default=["orbit"],
                    help="trajectories (first seed) run again with a 1 s blackout; none to skip")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("COPLANAR_SIM_CACHE", "/tmp/coplanar-sim")))
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "slam.json")
    ap.add_argument("--no-anchor", action="store_true",
                    help="never start the map from the marker (two-view start, then calibration: the old way)")
    ap.add_argument("--inline-mapping", action="store_true",
                    help="local mapping on the tracking thread (reproducible A/B runs; times not comparable)")
    ap.add_argument("--init-parallax-deg", type=float, default=Settings.init_min_parallax_deg,
                    help="parallax the two-view start waits for (default %(default)s°; the README's 2° "
                         "against 3° walk-ins)")
    ap.add_argument("--brief", action="store_true", help="leave out the paper's Tables 1-2 per sequence")
    ap.add_argument("--back-to-back", action="store_true",
                    help="feed each frame as soon as the last is tracked (default: at the camera's rate, as "
                         "ORB-SLAM2's examples do; back to back, local mapping gets only what tracking leaves)")
    args = ap.parse_args()
    frames = args.frames or (300 if args.quick else 600)
    seeds = args.seeds or ([1] if args.quick else [1, 2, 3])
    threaded = not args.inline_mapping
    args.cache.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    results = []
    for trajectory in args.trajectories:
        for seed in seeds:
            path = render(args.cache, trajectory, seed, frames)
            print(f"{path.name}", file=sys.stderr)
            results.append(run_one(path, threaded=threaded, paced=not args.back_to_back, anchor=not args.no_anchor,
                                   init_parallax_deg=args.init_parallax_deg))
    start = min(150, frames // 3)
    blackouts = []
    for trajectory in args.blackout_trajectories:
        path = render(args.cache, trajectory, seeds[0], frames)
        print(f"{path.name} with a 1 s blackout at frame {start}", file=sys.stderr)
        blackouts.append(run_one(path, (start, 30), threaded=threaded, paced=not args.back_to_back,
                                 init_parallax_deg=args.init_parallax_deg))

    print(f"\nlocalization module benchmark: {len(results)} sequences × {frames} frames, "
          f"{'threaded' if threaded else 'inline'} mapping, frames "
          f"{'back to back' if args.back_to_back else 'at the camera rate'}; load average at start {load[0]:.1f} on "
          f"{os.cpu_count()} cores (other work shares the CPU: times are inflated)")
    if not args.brief:
        for r in results:
            name = r["sequence"]
            table(f"Table 1 — translational RPE per frame, {name}",
                  [("before scaling (SLAM units)", r["rpe_before"]["trans_m"], None),
                   ("after scaling (m)", r.get("rpe_after", {}).get("trans_m"), None)], "", ".5f")
            table(f"Table 2 — rotational RPE per frame, {name}",
                  [("before scaling", r["rpe_before"]["rot_deg"], None),
                   ("after scaling", r.get("rpe_after", {}).get("rot_deg"), None)], "°", ".4f")
    print("\nper sequence (ATE and RPE translation in mm; RPE after scaling, per frame at 30 Hz):")
    print(f"{'sequence':26s} {'tracked':>8s} {'init':>5s} {'lost':>5s} {'ATE sim3':>9s} {'ATE se3':>8s} "
          f"{'RPE t':>8s} {'RPE r°':>7s} {'scale err':>9s} {'paper err':>9s} {'@frame':>6s} "
          f"{'med ms':>7s} {'p95 ms':>7s} {'cpu ms':>7s}")
    for r in results:
        print(summary_row(r["sequence"], r))
    for b in blackouts:
        print(f"blackout ({b['sequence']}, 30 black frames at {start}): relocalised {b['reloc_frames']} frames "
              f"after the picture returned; lost frames outside the blackout: {b['lost_outside_blackout']}")
    agg = aggregate(results, blackouts)
    print("\naggregate over sequences (worst, unless named median):")
    for k, v in agg.items():
        print(f"  {k:24s} {v}")
    missed = check(agg)
    print("targets: all met" if not missed else "targets missed: " + "; ".join(missed))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"frames": frames, "seeds": seeds, "threaded_mapping": threaded,
                                    "init_parallax_deg": args.init_parallax_deg, "paced": not args.back_to_back,
                                    "load_average": load, "targets": TARGETS,
                                    "aggregate": agg,
                                    "sequences": results, "blackout": blackouts[0] if blackouts else None,
                                    "blackouts": blackouts, "missed": missed}, indent=1))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
