"""The `coplanar` command: one entry point, one subcommand per tool.

Each subcommand lives in its own module exposing `add_arguments(parser)` and
`run(args) -> int`; this file only lists them, so `coplanar --help` shows exactly the
tools that exist.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from coplanar import __version__
from coplanar.shared.errors import UserError

# (name, module, one-line help). Add a line here when a tool is built, never before.
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("sim", "coplanar.shared.sim.cli",
     "render a synthetic tabletop room as a TUM RGB-D sequence"),
    ("track", "coplanar.peer.track",
     "monocular SLAM over a sequence with marker scale calibration; writes a TUM trajectory"),
    ("eval", "coplanar.shared.evaluation",
     "ATE/RPE tables (paper Tables 1-2) and top-view plot of a TUM trajectory vs GT"),
    ("depth-worker", "coplanar.depth_worker.cli",
     "serve a monocular depth model (ONNX Runtime) on coplanar/depth/<model>"),
    ("record", "coplanar.recorder.record",
     "record a room's Zenoh traffic to MCAP (wire bytes, schemas, rotation)"),
    ("replay", "coplanar.recorder.replay",
     "republish an MCAP recording with its timing, or re-run the leader offline"),
    ("inspect", "coplanar.recorder.inspect",
     "per-channel and per-peer statistics of a recording; plot it from above"),
    ("export", "coplanar.recorder.export",
     "convert a recording to Foxglove JSON schemas"),
    ("peer", "coplanar.peer.node",
     "run one AR device as a Zenoh peer: track, estimate the table, share poses, show avatars"),
    ("calibrate", "coplanar.peer.calibrate",
     "the --camera yaml, from views of a chessboard or ChArUco board"),
    ("marker", "coplanar.peer.marker_sheet",
     "a marker to print at an exact width (PDF + PNG); rates your own image first"),
    ("keys", "coplanar.peer.keys",
     "make a room's CA, certificates, passwords, router config with its ACL, and device configs"),
    ("router", "coplanar.peer.router",
     "run the room's Zenoh router (TLS, usrpwd, access control) for devices across buildings"),
    ("view", "coplanar.view.cli",
     "a room's live dashboard in the browser (and Foxglove with --foxglove): peers, tables"),
    ("demo", "coplanar.demo",
     "main job: three rendered rooms, three SLAM peers on Zenoh, ~20 s, report and AR videos"),
)


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; only the `selected` subcommand's module is imported (or all when None).

    Importing one module keeps `coplanar --help` fast and means one tool's broken import
    cannot take the others down.
    """
    parser = argparse.ArgumentParser(
        prog="coplanar",
        description="Multi-user AR positioning on a shared virtual table (monocular SLAM + Zenoh peers).",
    )
    parser.add_argument("--version", action="version", version=f"coplanar {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module_name, help_text in COMMANDS:
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if selected is None or name == selected:
            module = importlib.import_module(module_name)
            module.add_arguments(sp)
            sp.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    names = {name for name, _, _ in COMMANDS}
    selected = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(selected if selected in names else "")
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except UserError as exc:
        print(f"coplanar {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"coplanar {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
