"""`coplanar eval EST GT`: the paper's Tables 1–2 (and Figs. 4–5) for any TUM trajectory pair.

A thin shell over `shared.metrics`: read both TUM files, associate by time, align,
print ATE and RPE (translation and rotation, per `--delta-frames` and per second) as
RMSE / Mean / Median / Max / S.D. rows, write them as JSON, and draw the top view of
the estimate against the ground truth.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from coplanar.shared import metrics
from coplanar.shared.datasets import read_groundtruth
from coplanar.shared.errors import UserError

ROWS = (("RMSE", "rmse"), ("Mean", "mean"), ("Median", "median"), ("Max", "max"), ("Min", "min"), ("S.D.", "std"))
PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("est", metavar="EST.txt", help="estimated trajectory (TUM: t tx ty tz qx qy qz qw)")
    parser.add_argument("gt", metavar="GT.txt", help="ground-truth trajectory (TUM format)")
    parser.add_argument("--align", choices=metrics.ALIGNMENTS, default="se3",
                        help="Umeyama alignment of the estimate onto the ground truth (default se3)")
    parser.add_argument("--delta-frames", type=int, default=1, help="RPE step in frames (default 1)")
    parser.add_argument("--max-difference", type=float, default=0.02,
                        help="largest time difference for associating poses, s (default 0.02)")
    parser.add_argument("--offset", type=float, default=0.0, help="time offset added to GT stamps, s")
    parser.add_argument("--json", metavar="OUT.json", help="write the tables as JSON")
    parser.add_argument("--plot", metavar="OUT.png", help="draw the top view of estimate vs ground truth")
    parser.add_argument("--plane", choices=tuple(PLANES), default="xy",
                        help="plane of the top view (default xy: the sim's world is z up)")


def format_tables(ev: metrics.Evaluation, step: str = "1f") -> str:
    """The paper's Tables 1-2 side by side: rows RMSE … S.D., one column per error kind
    (RPE over `step`, frames, and over one second)."""
    cols = [("ATE (m)", ev.ate), (f"RPE trans {step} (m)", ev.rpe_trans), (f"RPE rot {step} (deg)", ev.rpe_rot)]
    if ev.rpe_trans_per_second is not None:
        cols += [("RPE trans 1s (m)", ev.rpe_trans_per_second), ("RPE rot 1s (deg)", ev.rpe_rot_per_second)]
    width = max(len(c[0]) for c in cols) + 2
    lines = ["".ljust(8) + "".join(name.rjust(width) for name, _ in cols)]
    for label, key in ROWS:
        fmt = [f"{getattr(st, key):.4f}" for _, st in cols]
        lines.append(label.ljust(8) + "".join(f.rjust(width) for f in fmt))
    return "\n".join(lines)


def plot_top_view(ev: metrics.Evaluation, path: str | Path, plane: str = "xy", title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, b = PLANES[plane]
    ref = ev.ref[:, :3, 3]
    est = ev.est_aligned[:, :3, 3]
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    ax.plot(ref[:, a], ref[:, b], "--", color="0.3", lw=1.5, label="ground truth")
    ax.plot(est[:, a], est[:, b], "-", color="tab:blue", lw=1.5, label=f"estimate ({ev.align} aligned)")
    ax.plot(ref[0, a], ref[0, b], "o", color="0.3", ms=5)
    ax.plot(est[0, a], est[0, b], "o", color="tab:blue", ms=5)
    ax.set_xlabel(f"{plane[0]} (m)")
    ax.set_ylabel(f"{plane[1]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(title or f"ATE RMSE {ev.ate.rmse:.4f} m, RPE RMSE {ev.rpe_trans.rmse:.4f} m / "
                          f"{ev.rpe_rot.rmse:.3f}°")
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    est_t, est = read_groundtruth(args.est)
    gt_t, gt = read_groundtruth(args.gt)
    if args.delta_frames < 1:
        raise UserError("--delta-frames must be at least 1")
    try:
        ev = metrics.evaluate(gt_t, gt, est_t, est, align=args.align, delta_frames=args.delta_frames,
                              max_difference=args.max_difference, offset=args.offset)
    except metrics.MetricsError as exc:
        raise UserError(f"cannot evaluate {args.est} against {args.gt}: {exc}") from None
    print(f"{args.est} vs {args.gt}: {ev.pairs} matched poses, alignment {args.align} (scale {ev.scale:.4f})")
    print(format_tables(ev, f"{args.delta_frames}f"))
    if args.json:
        out = ev.as_dict()
        out.update({"est": str(args.est), "gt": str(args.gt), "delta_frames": args.delta_frames})
        try:
            Path(args.json).write_text(json.dumps(out, indent=1))
        except OSError as exc:
            raise UserError(f"cannot write {args.json} ({exc.strerror})") from None
    if args.plot:
        try:
            plot_top_view(ev, args.plot, args.plane)
        except OSError as exc:
            raise UserError(f"cannot write {args.plot} ({exc.strerror})") from None
    return 0

