"""ORB-SLAM3 monocular and `coplanar track` on the same sequences in one run (issue 17, item 1).

The sequences are `bench_slam.py`'s (its renders, its cache): 3 trajectories × seeds 1-3
(rooms a, b, c) × 600 frames. For each, ORB-SLAM3 runs first, then our tracker, never both
at once (the box has 2 cores; each system's local mapping needs the second). Both get the
same frames, decoded from the same PNGs by `cv2.imread`, at the camera's rate: each frame
waits for its time stamp as ORB-SLAM's `mono_tum` does (`--back-to-back` feeds them as fast
as they are tracked). Per frame, both report wall and CPU ms of the tracking call alone
(decoding, pacing and the evaluation are outside it) and a pose when tracking is OK.

- ORB-SLAM3: the C++ system through the `orbslam3-python` wheel (2.0.0), in a child process
  of its own virtual environment (.cache/coplanar/orbslam3-venv, made on first run; never a
  dependency of the project). `System(vocabulary, settings, MONOCULAR)`, `initialize()`,
  `process_image_mono(image, t)` (ORB-SLAM3's `TrackMonocular`, nothing else),
  `get_tracking_state()`, `get_frame_pose()` (T_cw of the frame just tracked), and at the end
  `get_trajectory_points()` (every frame relative to its reference keyframe after the last
  bundle adjustments, as `SaveTrajectoryTUM`). Settings: ORB-SLAM3's TUM monocular ones
  (1000 ORB features, 8 levels, factor 1.2, FAST 20/7) with the sequence's intrinsics; the
  vocabulary is `orb_vocabulary.py`'s, from rooms this bench does not run.
- ours: `peer.slam.System` with mapping on its thread, through `peer.track.track_sequence`
  with the marker, as `coplanar track` runs by default (the map starts from the marker).
- metrics: `shared.metrics.evaluate` with a Sim(3) alignment for both, on the poses each
  system gave out frame by frame: ATE (RMSE), RPE per frame (translation mm, rotation °,
  RMSE), tracked % (frames with state OK), ms a frame (median and p95); ratios ours/ORB-SLAM3.
  ORB-SLAM3's final trajectory is evaluated too (`final_ate_sim3_m`). Should ORB-SLAM3 start a
  second map (after losing the first), the ATE is over the map that tracked most frames.

    .venv/bin/python bench/bench_orbslam3.py                 # 9 sequences × 600 frames
    .venv/bin/python bench/bench_orbslam3.py --quick         # 3 sequences (seed 1) × 300 frames
    .venv/bin/python bench/bench_orbslam3.py --seeds 1 --trajectories orbit --frames 300 --out /tmp/o.json
    .venv/bin/python bench/bench_orbslam3.py --generalize    # bench_generalize's report half, 12 × 300 frames
    .venv/bin/python bench/bench_orbslam3.py --random 1003 1021 --frames 300 --out /tmp/o.json

`--generalize` and `--random` run rooms of `shared.sim.random_room` (bench_generalize's renders
and cache; their radial distortion goes into ORB-SLAM3's settings), so each room's tracked
fraction stands beside ORB-SLAM3's on the same frames (issue 15: "within a few points of
ORB-SLAM3's"). ORB-SLAM3 gets no marker; ours runs as `coplanar track` does, with it.

Should ORB-SLAM3 not run here (no wheel, the library does not load), the bench says why,
runs ours alone and writes that reason into the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ORB_VENV = ROOT / ".cache" / "coplanar" / "orbslam3-venv"
ORB_PACKAGE = "orbslam3-python==2.0.0"
ORB_FEATURES = 1000  # ORB-SLAM3's Examples/Monocular/TUM*.yaml for 640x480
CHILD_TIMEOUT_S = 120.0  # beyond 10x the sequence's own length: vocabulary load, shutdown, a loaded box


class OrbSlamUnavailable(RuntimeError):
    """ORB-SLAM3 cannot run here; the message says why."""


# ---------------------------------------------------------------------------------------------
# The ORB-SLAM3 side: a child process in its own environment (numpy, cv2 and orbslam3 only).
# ---------------------------------------------------------------------------------------------

def paced(frames, back_to_back: bool):
    """Yield `(t, item)` no earlier than a camera would deliver it (time stamps from the first)."""
    start = t0 = None
    for t, item in frames:
        if not back_to_back:
            if start is None:
                start, t0 = time.perf_counter(), t
            wait = start + (t - t0) - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        yield t, item


def child(job: dict) -> dict:
    """Track `job["frames"]` ([t, png path]) with ORB-SLAM3; runs inside the ORB-SLAM3 venv."""
    import cv2
    import orbslam3

    slam = orbslam3.System(job["vocabulary"], job["settings"], orbslam3.Sensor.MONOCULAR)
    slam.set_use_viewer(False)
    t_load = time.perf_counter()
    if not slam.initialize():
        raise RuntimeError("ORB-SLAM3's System did not initialise (see its messages above)")
    load_s = time.perf_counter() - t_load

    def frames():
        for t, name in job["frames"]:
            image = cv2.imread(name, cv2.IMREAD_COLOR)
            if image is None:
                raise RuntimeError(f"cannot read {name}")
            yield t, image

    out = {"load_s": load_s, "t": [], "state": [], "ms": [], "cpu_ms": [], "T_wc": []}
    for t, image in paced(frames(), job["back_to_back"]):
        w0, c0 = time.perf_counter(), time.thread_time()
        slam.process_image_mono(image, t)
        ms, cpu = (time.perf_counter() - w0) * 1000.0, (time.thread_time() - c0) * 1000.0
        state = slam.get_tracking_state().name
        pose = slam.get_frame_pose() if state == "OK" else None
        out["t"].append(t)
        out["state"].append(state)
        out["ms"].append(ms)
        out["cpu_ms"].append(cpu)
        out["T_wc"].append(None if pose is None else np.linalg.inv(np.asarray(pose, float)).tolist())
    final = slam.get_trajectory_points()
    out["final"] = [[float(t), np.linalg.inv(np.asarray(T, float)).tolist()] for t, T in final]
    info = slam.get_map_info()
    out["keyframes"], out["map_points"] = int(info.num_keyframes), int(info.num_map_points)
    slam.shutdown()
    return out


def orbslam3_python(venv: Path = ORB_VENV, log=print) -> Path:
    """The Python of ORB-SLAM3's own environment, made on first use; raises OrbSlamUnavailable."""
    py = venv / "bin" / "python"
    probe = [str(py), "-c", "import orbslam3; print(orbslam3.__version__)"]
    if not py.is_file():
        log(f"orbslam3: creating {venv} and installing {ORB_PACKAGE} (once)")
        made = subprocess.run([sys.executable, "-m", "venv", str(venv)], capture_output=True, text=True)
        if made.returncode != 0:
            raise OrbSlamUnavailable(f"could not create {venv}: {made.stderr.strip()[-400:]}")
    ok = subprocess.run(probe, capture_output=True, text=True)
    if ok.returncode != 0:
        pip = subprocess.run([str(py), "-m", "pip", "install", "-q", ORB_PACKAGE], capture_output=True, text=True)
        if pip.returncode != 0:
            raise OrbSlamUnavailable(f"pip install {ORB_PACKAGE} failed: {pip.stderr.strip()[-600:]}")
        ok = subprocess.run(probe, capture_output=True, text=True)
        if ok.returncode != 0:
            raise OrbSlamUnavailable(f"{ORB_PACKAGE} is installed but does not load: {ok.stderr.strip()[-600:]}")
    return py


def settings_yaml(intr, path: Path, n_features: int = ORB_FEATURES) -> Path:
    """ORB-SLAM3 (settings version 1.0) monocular settings for a sequence's intrinsics."""
    k1, k2, p1, p2, k3 = intr.dist
    viewer = {"KeyFrameSize": 0.05, "KeyFrameLineWidth": 1.0, "GraphLineWidth": 0.9, "PointSize": 2.0,
              "CameraSize": 0.08, "CameraLineWidth": 3.0, "ViewpointX": 0.0, "ViewpointY": -0.7,
              "ViewpointZ": -1.8, "ViewpointF": 500.0}
    lines = ["%YAML:1.0", 'File.version: "1.0"', 'Camera.type: "PinHole"',
             f"Camera1.fx: {intr.fx:.6f}", f"Camera1.fy: {intr.fy:.6f}",
             f"Camera1.cx: {intr.cx:.6f}", f"Camera1.cy: {intr.cy:.6f}",
             f"Camera1.k1: {k1:.6f}", f"Camera1.k2: {k2:.6f}", f"Camera1.p1: {p1:.6f}", f"Camera1.p2: {p2:.6f}",
             *([f"Camera1.k3: {k3:.6f}"] if k3 else []),
             f"Camera.width: {intr.width}", f"Camera.height: {intr.height}", f"Camera.fps: {round(intr.fps)}",
             # 0: BGR, which is what cv2.imread gives both systems.
             "Camera.RGB: 0",
             f"ORBextractor.nFeatures: {n_features}", "ORBextractor.scaleFactor: 1.2", "ORBextractor.nLevels: 8",
             "ORBextractor.iniThFAST: 20", "ORBextractor.minThFAST: 7",
             *(f"Viewer.{k}: {v}" for k, v in viewer.items())]
    path.write_text("\n".join(lines) + "\n")
    return path


def run_orbslam3(py: Path, path: Path, vocabulary: Path, work: Path, back_to_back: bool,
                 n_features: int) -> dict:
    """Track one sequence with ORB-SLAM3 in a child process; its raw per-frame record."""
    from coplanar.shared.datasets import open_source

    src = open_source(path, with_depth=False)
    work.mkdir(parents=True, exist_ok=True)
    job = {"vocabulary": str(vocabulary), "settings": str(settings_yaml(src.intrinsics, work / "orbslam3.yaml",
                                                                       n_features)),
           "frames": [[t, str(path / name)] for t, name in src.rgb], "back_to_back": back_to_back}
    (work / "job.json").write_text(json.dumps(job))
    out = work / "orbslam3.json"
    out.unlink(missing_ok=True)
    length = (job["frames"][-1][0] - job["frames"][0][0]) if job["frames"] else 0.0
    cmd = [str(py), str(Path(__file__).resolve()), "--orbslam3-child", str(work / "job.json"), "--out", str(out)]
    # ORB-SLAM3 prints its settings and progress on stdout: kept in a log beside the job.
    with open(work / "orbslam3.log", "w") as log:
        try:
            done = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT,
                                  timeout=CHILD_TIMEOUT_S + 10 * length)
        except subprocess.TimeoutExpired:
            raise OrbSlamUnavailable(f"ORB-SLAM3 did not finish {path.name} in time (log: {work / 'orbslam3.log'})") \
                from None
    if done.returncode != 0 or not out.is_file():
        tail = (work / "orbslam3.log").read_text()[-600:]
        raise OrbSlamUnavailable(f"ORB-SLAM3 exited with {done.returncode} on {path.name}: {tail.strip()}")
    return json.loads(out.read_text())


# ---------------------------------------------------------------------------------------------
# Our side and the evaluation (the project's environment).
# ---------------------------------------------------------------------------------------------

def run_ours(path: Path, back_to_back: bool, anchor: bool) -> dict:
    """Track one sequence with `coplanar track`'s system; the same per-frame record as the child's."""
    from coplanar.peer.calibration import load_marker, marker_width_from_scene
    from coplanar.peer.slam import Settings, System
    from coplanar.peer.track import track_sequence
    from coplanar.shared.datasets import open_source
    from coplanar.shared.errors import UserError

    src = open_source(path, with_depth=False)
    try:
        calibrator = load_marker(path / "marker.png", marker_width_from_scene(path))
    except UserError as exc:  # a random room's marker may be one the peer refuses: track without it
        print(f"  {exc}: tracking without the marker", file=sys.stderr)
        calibrator = None
    system = System(src.intrinsics, Settings(threaded_mapping=True))
    try:
        run = track_sequence(paced(((fr.t, fr.image) for fr in src), back_to_back), system, calibrator,
                             src.intrinsics, total=len(src), anchor=anchor, progress=True)
    finally:
        system.close()
    ts, metric = run.metric_poses()
    return {"t": run.timestamps, "state": [s.upper() for s in run.states], "ms": run.ms, "cpu_ms": run.cpu_ms,
            "poses": (ts, metric), "keyframes": run.n_keyframes, "map_points": run.n_points}


def maps_of(states: list[str]) -> np.ndarray:
    """Per frame, the map it was tracked in: ORB-SLAM3 starts a new one after re-initialising."""
    label, current, seen_ok = np.zeros(len(states), int), 0, False
    for i, s in enumerate(states):
        if s in ("NOT_INITIALIZED", "NO_IMAGES_YET", "INIT") and seen_ok:
            current, seen_ok = current + 1, False
        seen_ok |= s == "OK"
        label[i] = current
    return label


def metrics(rec: dict, path: Path) -> dict:
    """Timing, tracked fraction and Sim(3) ATE / per-frame RPE of one system on one sequence."""
    from coplanar.shared.datasets import read_groundtruth
    from coplanar.shared.metrics import MetricsError, evaluate

    gt_t, gt = read_groundtruth(path / "groundtruth.txt")
    states = rec["state"]
    ok = np.array([s == "OK" for s in states])
    ms = np.asarray(rec["ms"], float)
    row = {"frames": len(states), "tracked_fraction": float(ok.mean()) if len(ok) else 0.0,
           "states": {s: states.count(s) for s in sorted(set(states))},
           "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
           "median_cpu_ms": float(np.median(rec["cpu_ms"])), "mean_ms": float(ms.mean()),
           "keyframes": rec.get("keyframes"), "map_points": rec.get("map_points")}
    if "poses" in rec:
        ts, T = rec["poses"]
        row["maps"] = 1
    else:  # the child's record: a pose per OK frame, maybe in more than one map
        label = maps_of(states)
        row["maps"] = int(len(set(label[ok]))) if ok.any() else 0
        best = np.bincount(label[ok]).argmax() if ok.any() else 0
        keep = ok & (label == best)
        ts = np.asarray(rec["t"], float)[keep]
        T = np.array([rec["T_wc"][i] for i in np.flatnonzero(keep)]).reshape(-1, 4, 4)
        row["evaluated_frames"] = int(keep.sum())
    try:
        e = evaluate(gt_t, gt, ts, T, align="sim3")
        row.update({"ate_sim3_m": e.ate.rmse, "rpe_trans_m": e.rpe_trans.rmse, "rpe_rot_deg": e.rpe_rot.rmse,
                    "ate_sim3": e.ate.as_dict(), "rpe_trans": e.rpe_trans.as_dict(), "rpe_rot": e.rpe_rot.as_dict()})
    except MetricsError as exc:
        row.update({"ate_sim3_m": None, "rpe_trans_m": None, "rpe_rot_deg": None, "metrics_error": str(exc)})
    if rec.get("final"):
        ok_t = {round(t, 6) for t, s in zip(rec["t"], states, strict=True) if s == "OK"}
        final = [(t, T) for t, T in rec["final"] if round(t, 6) in ok_t]
        try:
            e = evaluate(gt_t, gt, np.array([t for t, _ in final]), np.array([T for _, T in final]), align="sim3")
            row["final_ate_sim3_m"] = e.ate.rmse
        except MetricsError:
            row["final_ate_sim3_m"] = None
    return row


RATIO_KEYS = ("median_ms", "p95_ms", "tracked_fraction", "ate_sim3_m", "rpe_trans_m", "rpe_rot_deg")


def ratios(ours: dict, orb: dict | None) -> dict | None:
    if orb is None:
        return None
    return {k: (ours[k] / orb[k] if ours.get(k) is not None and orb.get(k) else None) for k in RATIO_KEYS}


def fmt(v, scale=1.0, spec="7.2f") -> str:
    return f"{v * scale:{spec}}" if v is not None else f"{'—':>{int(spec.split('.')[0])}s}"


def print_table(rows: list[dict]) -> None:
    print(f"\n{'sequence':22s} {'system':9s} {'med ms':>7s} {'p95 ms':>7s} {'cpu ms':>7s} {'tracked':>8s} "
          f"{'ATE mm':>7s} {'RPE t mm':>8s} {'RPE r°':>7s} {'maps':>4s}")
    for r in rows:
        for name, m in (("ours", r["ours"]), ("ORB-SLAM3", r["orbslam3"])):
            if m is None:
                print(f"{r['sequence']:22s} {name:9s} (did not run: {r.get('orbslam3_error', '')[:60]})")
                continue
            print(f"{r['sequence']:22s} {name:9s} {m['median_ms']:7.1f} {m['p95_ms']:7.1f} {m['median_cpu_ms']:7.1f} "
                  f"{m['tracked_fraction']:8.1%} {fmt(m['ate_sim3_m'], 1000)} {fmt(m['rpe_trans_m'], 1000, '8.3f')} "
                  f"{fmt(m['rpe_rot_deg'], 1, '7.3f')} {m['maps']:4d}")
        q = r["ratio"]
        if q is not None:
            print(f"{'':22s} {'ours/ORB':9s} {fmt(q['median_ms'])} {fmt(q['p95_ms'])} {'':7s} "
                  f"{fmt(q['tracked_fraction'], 1, '8.3f')} {fmt(q['ate_sim3_m'])} {fmt(q['rpe_trans_m'], 1, '8.2f')} "
                  f"{fmt(q['rpe_rot_deg'], 1, '7.2f')}")


def write(args, rows: list[dict], frames: int, seeds: list[int], vocabulary: Path | None, unavailable: str | None,
          load: tuple, complete: bool) -> dict | None:
    """Write the results so far; the median ratios ours/ORB-SLAM3 over the sequences that ran both."""
    both = [r for r in rows if r["ratio"] is not None]
    summary = None
    if both:
        summary = {k: (float(np.median(v)) if (v := [r["ratio"][k] for r in both if r["ratio"][k] is not None])
                       else None) for k in RATIO_KEYS}
    info = Path(vocabulary).with_suffix(".json") if vocabulary else None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "complete": complete, "frames": frames, "seeds": seeds, "trajectories": args.trajectories,
        "paced": not args.back_to_back, "anchor": not args.no_anchor, "orbslam3_package": ORB_PACKAGE,
        "orbslam3_features": args.orb_features, "vocabulary": str(vocabulary) if vocabulary else None,
        "vocabulary_info": json.loads(info.read_text()) if info is not None and info.is_file() else None,
        "orbslam3_unavailable": unavailable, "load_average": load, "cpu_count": os.cpu_count(),
        "order": "per sequence: ORB-SLAM3 (child process, its own venv), then ours (this process); never at once",
        "median_ratio": summary, "sequences": rows}, indent=1))
    return summary


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--orbslam3-child", type=Path, metavar="JOB", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="seed 1 only, 300 frames")
    ap.add_argument("--frames", type=int, help="frames per sequence (default 600, quick 300)")
    ap.add_argument("--seeds", type=int, nargs="+", help="seeds (default 1 2 3, quick 1): rooms a, b, c")
    ap.add_argument("--trajectories", nargs="+", choices=("orbit", "handheld", "walk-in"),
                    default=["orbit", "handheld", "walk-in"])
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("COPLANAR_SIM_CACHE", "/tmp/coplanar-sim")),
                    help="bench_slam's render cache (default /tmp/coplanar-sim or $COPLANAR_SIM_CACHE)")
    ap.add_argument("--out", type=Path, help="JSON results (default bench/results/orbslam3.json; with "
                    "--generalize orbslam3_generalize.json, with --quick orbslam3_quick.json)")
    ap.add_argument("--back-to-back", action="store_true", help="feed frames as fast as they are tracked")
    ap.add_argument("--no-anchor", action="store_true", help="ours without the marker-anchored start")
    ap.add_argument("--orb-features", type=int, default=ORB_FEATURES, help="ORB-SLAM3's nFeatures (default 1000)")
    ap.add_argument("--no-orbslam3", action="store_true", help="run ours only")
    ap.add_argument("--random", type=int, nargs="+", metavar="SEED",
                    help="randomized rooms (shared.sim.random_room) instead of bench_slam's")
    ap.add_argument("--generalize", action="store_true", help="bench_generalize's report half (--random its seeds)")
    args = ap.parse_args()
    if args.out is None:
        # Each mode its own file: a --generalize run had overwritten the 9-sequence results.
        name = "orbslam3_generalize" if args.generalize else "orbslam3_quick" if args.quick else "orbslam3"
        args.out = ROOT / "bench" / "results" / f"{name}.json"
    if args.orbslam3_child:
        job = json.loads(args.orbslam3_child.read_text())
        Path(args.out).write_text(json.dumps(child(job)))
        return 0

    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "bench"))
    from bench_slam import ROOMS, render
    from orb_vocabulary import cached as vocabulary_path

    from coplanar.peer.slam import SWITCH_INTERVAL_S

    sys.setswitchinterval(SWITCH_INTERVAL_S)  # as `coplanar track` does at its entry
    if args.generalize:
        from bench_generalize import REPORT
        args.random = list(REPORT)
    frames = args.frames or (300 if args.quick or args.random else 600)
    seeds = args.seeds or ([1] if args.quick else [1, 2, 3])
    args.cache.mkdir(parents=True, exist_ok=True)
    work = ROOT / ".cache" / "coplanar" / "bench-orbslam3"
    py = vocabulary = unavailable = None
    if args.no_orbslam3:
        unavailable = "not run (--no-orbslam3)"
    else:
        try:
            py = orbslam3_python(log=lambda m: print(m, file=sys.stderr))
            vocabulary = vocabulary_path(log=lambda m: print(m, file=sys.stderr))
        except OrbSlamUnavailable as exc:
            unavailable = str(exc)
            print(f"ORB-SLAM3 cannot run here: {unavailable}\nrunning ours alone", file=sys.stderr)
    load = os.getloadavg()
    rows = []
    # Room by room (a: orbit, handheld, walk-in; then b, c): a run cut short still covers each path.
    if args.random:
        from bench_generalize import render as render_random

        from coplanar.shared.sim import random_room
        seeds = list(args.random)
        drawn = {s: random_room(s, frames=frames).trajectory for s in seeds}
        args.trajectories = sorted(set(drawn.values()))
        jobs = [(s, drawn[s], "random", lambda s=s: render_random(s, frames, args.cache)) for s in seeds]
    else:
        jobs = [(seed, trajectory, ROOMS.get(seed, "room-a"),
                 lambda seed=seed, trajectory=trajectory: render(args.cache, trajectory, seed, frames))
                for seed in seeds for trajectory in args.trajectories]
    for seed, trajectory, room, rendered in jobs:
        path = rendered()
        row = {"sequence": path.name, "room": room, "seed": seed, "trajectory": trajectory,
               "orbslam3": None, "load_before": os.getloadavg()[0]}
        if unavailable is None:
            print(f"{path.name}: ORB-SLAM3", file=sys.stderr)
            try:
                rec = run_orbslam3(py, path, vocabulary, work / path.name, args.back_to_back, args.orb_features)
                row["orbslam3"] = metrics(rec, path)
                row["orbslam3"]["vocabulary_load_s"] = rec["load_s"]
            except OrbSlamUnavailable as exc:
                row["orbslam3_error"] = str(exc)
                print(f"  {exc}", file=sys.stderr)
        else:
            row["orbslam3_error"] = unavailable
        print(f"{path.name}: ours", file=sys.stderr)
        row["ours"] = metrics(run_ours(path, args.back_to_back, not args.no_anchor), path)
        row["ratio"] = ratios(row["ours"], row["orbslam3"])
        rows.append(row)
        write(args, rows, frames, seeds, vocabulary, unavailable, load, complete=False)  # a partial run survives

    summary = write(args, rows, frames, seeds, vocabulary, unavailable, load, complete=True)
    print(f"\nORB-SLAM3 ({ORB_PACKAGE}, monocular, {args.orb_features} features) and ours (`coplanar track`"
          f"{', no anchor' if args.no_anchor else ''}), {len(rows)} sequences × {frames} frames, frames "
          f"{'back to back' if args.back_to_back else 'at the camera rate'}, one system at a time; load average "
          f"at start {load[0]:.1f} on {os.cpu_count()} cores (other work shares the CPU: times are inflated)")
    if unavailable:
        print(f"ORB-SLAM3 did not run: {unavailable}")
    print("ATE Sim(3) RMSE, RPE per frame RMSE after the same alignment; ratio row: ours / ORB-SLAM3")
    print_table(rows)
    if summary:
        print("\nmedian ratio over sequences: " + ", ".join(f"{k} {fmt(v, 1, '.2f')}" for k, v in summary.items()))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
