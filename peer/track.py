"""`coplanar track`: monocular SLAM over a recorded sequence, with marker scale calibration.

Writes the camera-to-SLAM-world trajectory (TUM format, metric once the marker was seen)
and a JSON summary beside it; `--viz` writes a video with the tracked keypoints drawn.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from coplanar.peer.calibration import MarkerCalibrator, MarkerScale, load_marker, marker_width_from_scene
from coplanar.peer.slam import SWITCH_INTERVAL_S, Settings, System
from coplanar.shared.datasets import is_stream_url, load_camera, open_source, write_tum
from coplanar.shared.errors import UserError


@dataclass
class SequenceRun:
    timestamps: list[float] = field(default_factory=list)
    poses: list[np.ndarray | None] = field(default_factory=list)  # T_SC as output (before/after scale)
    states: list[str] = field(default_factory=list)
    ms: list[float] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)
    scale: float | None = None
    scale_paper: float | None = None
    scale_robust: float | None = None
    scale_frame: int | None = None  # the first frame tracked in metres
    rescales: list[tuple[int, float]] = field(default_factory=list)  # (first frame in the new units, factor)
    scale_estimates: list[dict] = field(default_factory=list)
    anchored_frame: int | None = None  # the map was started from the marker on this frame (metric from it)
    marker_first_seen: int | None = None
    calibration_reason: str | None = None  # why the run ended uncalibrated
    calibration_detail: str | None = None
    n_keyframes: int = 0
    n_points: int = 0

    def metric_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Tracked poses with those from before each rescale (calibration, refinements) brought to
        the final (metric) units."""
        ts, Ts = [], []
        for i, (t, T) in enumerate(zip(self.timestamps, self.poses, strict=True)):
            if T is None:
                continue
            T = T.copy()
            T[:3, 3] *= math.prod(f for frame, f in self.rescales if i < frame)
            ts.append(t)
            Ts.append(T)
        return np.asarray(ts), (np.stack(Ts) if Ts else np.zeros((0, 4, 4)))

    def summary(self) -> dict:
        counts = Counter(self.states)
        n = len(self.states)
        ms = np.asarray(self.ms) if self.ms else np.zeros(1)
        return {
            "frames": n,
            "tracked_fraction": counts.get("ok", 0) / n if n else 0.0,
            "states": dict(counts),
            "scale": self.scale,
            "scale_paper": self.scale_paper,
            "scale_robust": self.scale_robust,
            "scale_frame": self.scale_frame,
            "rescales": [list(r) for r in self.rescales],
            "scale_estimates": self.scale_estimates,
            "anchored_frame": self.anchored_frame,
            "marker_first_seen": self.marker_first_seen,
            "calibration_reason": self.calibration_reason,
            "calibration_detail": self.calibration_detail,
            "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)),
            "median_cpu_ms": float(np.median(self.cpu_ms)) if self.cpu_ms else 0.0,
            "keyframes": self.n_keyframes,
            "map_points": self.n_points,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        }


def track_sequence(frames: Iterable, system: System, calibrator: MarkerCalibrator | None, intrinsics,
                   total: int | None = None, progress: bool = False, viz=None, anchor: bool = True) -> SequenceRun:
    """Track `(t, image)` pairs; with a marker, start the map from it (`anchor`) or calibrate
    the scale once from it."""
    run = SequenceRun()
    calibration = None if calibrator is None else MarkerScale(calibrator, intrinsics, anchor=anchor)
    t_start = time.perf_counter()
    for i, (t, image) in enumerate(frames):
        if calibration is None:
            r, applied = system.track(image, t), False
        else:
            r, applied = calibration.track(system, i, image, t)
            if calibration.anchored_frame == i:
                run.anchored_frame = i
                _record_scale(run, calibration, i, 1.0)
        run.timestamps.append(t)
        run.poses.append(r.T_SC)
        run.states.append(r.state)
        run.ms.append(r.ms)
        run.cpu_ms.append(r.cpu_ms)
        if applied:
            # This frame was tracked before the map was rescaled: it is in the old units.
            _record_scale(run, calibration, i + 1, calibration.last_factor)
        if viz is not None:
            viz.write(draw(image, r, run.scale))
        if progress and (i % 10 == 0 or (total is not None and i + 1 == total)):
            done = i + 1
            ok = run.states.count("ok") / done
            rate = done / max(time.perf_counter() - t_start, 1e-9)
            of = f"/{total}" if total else ""
            scale = f"  scale {run.scale:.4f}" if run.scale else ""
            print(f"\rtrack: {done}{of} frames  {r.state:4s}  tracked {ok:.0%}  {rate:.1f} fps  "
                  f"median {np.median(run.ms):.1f} ms{scale}   ", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    if calibration is not None and calibration.scale is None and calibration.views:
        # The sequence ended before the map was old enough: use the views there are.
        system.mapper.wait_idle()
        if calibration.apply(system):
            _record_scale(run, calibration, len(run.states), calibration.scale)
    if calibration is not None:
        run.scale_estimates = calibration.estimates
        run.marker_first_seen = calibration.first_seen
        why = calibration.status()
        if why is not None:
            run.calibration_reason, run.calibration_detail = why
    system.mapper.wait_idle()
    run.n_keyframes = system.n_keyframes
    run.n_points = system.n_points
    return run


def _record_scale(run: SequenceRun, calibration: MarkerScale, frame: int, factor: float) -> None:
    run.scale = run.scale_robust = calibration.scale
    run.scale_paper = calibration.scale_paper
    if run.scale_frame is None:
        run.scale_frame = frame
    run.rescales.append((frame, factor))


def draw(image: np.ndarray, r, scale: float | None) -> np.ndarray:
    out = image.copy()
    for u, v in np.asarray(r.keypoints):
        cv2.circle(out, (int(round(u)), int(round(v))), 3, (0, 255, 0), 1, cv2.LINE_AA)
    label = f"{r.state}  {len(r.keypoints)} map points  {r.ms:.0f} ms" + (f"  scale {scale:.4f}" if scale else "")
    cv2.putText(out, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="TUM RGB-D folder, image folder, video, camera index or stream URL "
                                        "(http://…/video.mjpg, rtsp://…; Ctrl-C ends a live one and writes the result)")
    parser.add_argument("--camera", help="camera yaml (default: DATASET/camera.yaml)")
    parser.add_argument("--marker", help="marker image for scale calibration (default: DATASET/marker.png)")
    parser.add_argument("--marker-width", type=float, help="physical marker width in metres "
                        "(default: from DATASET/scene.json)")
    parser.add_argument("--no-calibration", action="store_true", help="keep the SLAM scale")
    parser.add_argument("--frames", type=int, help="track only the first N frames")
    parser.add_argument("--out", required=True, help="TUM trajectory to write; the summary goes beside it (.json)")
    parser.add_argument("--viz", help="write a video with the tracked keypoints (e.g. out.mp4)")
    parser.add_argument("--no-anchor", action="store_true",
                        help="never start the map from the marker: two-view initialisation, then calibrate "
                             "(the paper's way; for comparison)")
    parser.add_argument("--inline-mapping", action="store_true",
                        help="run local mapping after each keyframe on the tracking thread (reproducible)")


def run(args: argparse.Namespace) -> int:
    live = is_stream_url(args.dataset) or args.dataset.isdigit()
    dataset = Path(args.dataset)
    if not live and not dataset.exists():
        raise UserError(f"dataset {dataset} does not exist; give a TUM RGB-D folder, image folder, video, "
                        f"camera index or stream URL")
    camera = Path(args.camera) if args.camera else (dataset / "camera.yaml" if dataset.is_dir() else None)
    if camera is None or not camera.is_file():
        raise UserError(f"camera file {camera or 'camera.yaml'} not found; pass --camera camera.yaml")
    intrinsics = load_camera(camera)
    calibrator = None
    if not args.no_calibration:
        marker = Path(args.marker) if args.marker else (dataset / "marker.png" if dataset.is_dir() else None)
        if args.marker and not marker.is_file():
            raise UserError(f"marker image {marker} does not exist; pass an existing file with --marker")
        if marker is not None and marker.is_file():
            width = args.marker_width if args.marker_width is not None else marker_width_from_scene(dataset)
            calibrator = load_marker(marker, width)
    source = open_source(args.dataset if live else dataset, camera)
    stop = threading.Event()
    if live:
        # A live source never ends by itself: Ctrl-C ends it, and the run is written as for a file.
        signal.signal(signal.SIGINT, lambda _s, _f: stop.set())
    total = len(source) if hasattr(source, "__len__") else None
    if args.frames is not None:
        total = min(total, args.frames) if total is not None else args.frames
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    if args.viz:
        writer = cv2.VideoWriter(args.viz, cv2.VideoWriter_fourcc(*"mp4v"), float(intrinsics.fps),
                                 (intrinsics.width, intrinsics.height))
        if not writer.isOpened():
            raise UserError(f"cannot write video {args.viz}; use an .mp4 path in a writable folder")

    broken: list[UserError] = []  # a file the source could not read, mid-way

    def readable(source_frames):
        """The source's frames up to one it cannot read: the frames before it are tracked and
        written, then the error is said, so a long run is not lost to one bad file."""
        try:
            yield from source_frames
        except UserError as exc:
            broken.append(exc)

    def frames():
        for i, fr in enumerate(readable(source.frames(stop))):
            if args.frames is not None and i >= args.frames:
                return
            h, w = fr.image.shape[:2]
            if (w, h) != (intrinsics.width, intrinsics.height):
                raise UserError(f"frame {i} of {dataset} is {w}x{h} but camera {camera} says "
                                f"{intrinsics.width}x{intrinsics.height}; pass the matching --camera")
            yield fr.t, fr.image

    sys.setswitchinterval(SWITCH_INTERVAL_S)
    system = System(intrinsics, Settings(threaded_mapping=not args.inline_mapping))
    try:
        result = track_sequence(frames(), system, calibrator, intrinsics, total=total, progress=True, viz=writer,
                                anchor=not args.no_anchor)
    finally:
        system.close()
        source.close()
        if writer is not None:
            writer.release()
    if broken and not result.timestamps:
        raise broken[0]  # the first frame: nothing tracked, nothing to write
    ts, Ts = result.metric_poses()
    write_tum(out, ts, Ts)
    summary = result.summary()
    summary.update({"dataset": str(dataset), "camera": str(camera), "trajectory": str(out),
                    "marker": None if calibrator is None else str(args.marker or dataset / "marker.png"),
                    "ended_by": str(broken[0]) if broken else None})
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    if broken:
        raise UserError(f"{broken[0]} (the {summary['frames']} frames before it were tracked: {len(ts)} poses "
                        f"written to {out})")
    s = summary
    if s["anchored_frame"] is not None:
        paper = f"{s['scale_paper']:.4f}" if s["scale_paper"] else "none"
        scale = f"metric from frame {s['anchored_frame']} (map started from the marker; paper's estimate {paper})"
    elif s["scale"]:
        scale = f"scale {s['scale']:.5f} (paper {s['scale_paper']})"
    elif calibrator is None:
        scale = "scale not calibrated (no marker)"
    else:
        scale = f"scale not calibrated: {s['calibration_detail']}"
    print(f"{s['frames']} frames, tracked {s['tracked_fraction']:.1%}, {scale}, median {s['median_ms']:.1f} ms, "
          f"p95 {s['p95_ms']:.1f} ms → {out}", file=sys.stderr)
    return 0
