"""`coplanar sim NAME OUT_DIR`: render a synthetic tabletop room as a TUM RGB-D folder.

NAME is a preset (room-a, room-b, room-c) or `random`: a randomized room drawn from
`--seed` (`shared.sim.generator.random_room`), along `--trajectory` or a drawn one."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from coplanar.shared.errors import UserError
from coplanar.shared.sim.generator import random_room
from coplanar.shared.sim.scene import PRESETS
from coplanar.shared.sim.sequence import render_room, room_spec
from coplanar.shared.sim.trajectories import ALL_TRAJECTORIES, RANDOM_TRAJECTORIES, TRAJECTORIES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    presets = ", ".join(f"{k} (table {v.table[0]}x{v.table[1]})" for k, v in sorted(PRESETS.items()))
    parser.add_argument("name", metavar="NAME", help=f"room preset: {presets}; or 'random' (a room drawn from "
                        "--seed)")
    parser.add_argument("out_dir", metavar="OUT_DIR", help="folder to write the TUM RGB-D sequence into")
    parser.add_argument("--table", metavar="WxD", help="table size in metres, e.g. 1.2x0.8 (default: preset's)")
    parser.add_argument("--marker-width", type=float, help="physical marker width in metres (default 0.20)")
    parser.add_argument("--trajectory", choices=ALL_TRAJECTORIES,
                        help=f"camera path (presets: {', '.join(TRAJECTORIES)}, default orbit; random rooms: "
                             f"{', '.join(RANDOM_TRAJECTORIES)}, default drawn from the seed)")
    parser.add_argument("--frames", type=int, default=300, help="number of frames (default 300)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    parser.add_argument("--seed", type=int, help="seed for textures and trajectory jitter (default: preset's)")
    parser.add_argument("--noise", action="store_true", help="add sensor noise")
    parser.add_argument("--blur", action="store_true", help="add motion blur along the image motion")
    parser.add_argument("--exposure-drift", action="store_true", help="let the exposure drift slowly")
    parser.add_argument("--distortion", metavar="K1,K2", help="radial distortion coefficients, e.g. -0.1,0.02")
    parser.add_argument("--force", action="store_true", help="re-render even if OUT_DIR holds this render")


def _pair(text: str, sep: str, what: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.lower().split(sep))
    except ValueError:
        raise UserError(f"{what} {text!r} is not two numbers separated by '{sep}'") from None
    return a, b


def _random_spec(args: argparse.Namespace):
    for flag, value in (("--table", args.table), ("--marker-width", args.marker_width),
                        ("--distortion", args.distortion)):
        if value is not None:
            raise UserError(f"{flag} cannot be set for a random room: the seed draws it")
    try:
        spec = random_room(0 if args.seed is None else args.seed, args.trajectory, args.frames)
    except (ValueError, RuntimeError) as exc:
        raise UserError(str(exc)) from None
    return dataclasses.replace(spec, fps=args.fps, noise=spec.noise or args.noise, blur=spec.blur or args.blur,
                               exposure_drift=spec.exposure_drift or args.exposure_drift)


def spec_from_args(args: argparse.Namespace):
    if args.name == "random":
        return _random_spec(args)
    over: dict = {"trajectory": args.trajectory or "orbit", "frames": args.frames, "fps": args.fps,
                  "noise": args.noise, "blur": args.blur, "exposure_drift": args.exposure_drift}
    if args.table:
        over["table"] = _pair(args.table, "x", "--table")
    if args.marker_width is not None:
        over["marker_width"] = args.marker_width
    if args.seed is not None:
        over["seed"] = args.seed
    if args.distortion:
        over["distortion"] = _pair(args.distortion, ",", "--distortion")
    try:
        return room_spec(args.name, **over)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    spec = spec_from_args(args)

    def progress(done: int, total: int, fps: float) -> None:
        end = "\n" if done == total else ""
        print(f"\rsim {spec.name} {spec.trajectory}: frame {done}/{total} ({fps:.1f} frames/s)",
              end=end, file=sys.stderr, flush=True)

    try:
        out = render_room(spec, args.out_dir, progress=progress, force=args.force)
    except OSError as exc:
        raise UserError(f"cannot write to {args.out_dir} ({exc.strerror or exc}); choose a writable OUT_DIR") \
            from None
    print(out)
    return 0
