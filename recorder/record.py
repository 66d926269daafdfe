"""`coplanar record OUT.mcap`: a Zenoh peer that writes every coplanar sample of a room to MCAP.

What it subscribes to is shared.room_recorder's RoomRecorder (the one `coplanar peer --record`
uses too): `coplanar/<room>/**` and the room's liveliness tokens, both with history.

Depth traffic: `coplanar/depth/<model>` is a queryable, and Zenoh delivers a query and its
replies only to the querier and the queryable, so a third party cannot record them. With
`--depth` the recorder records what it can see there: publications and liveliness tokens
under `coplanar/depth/**` (depth workers that announce themselves). The payloads of
requests and replies are recorded by the querying peer itself (`coplanar peer --record`).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path

from coplanar.shared.errors import UserError
from coplanar.shared.net import add_zenoh_arguments, config_from_args, open_session
from coplanar.shared.protocol import check_room
from coplanar.shared.room_recorder import RoomRecorder


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, metavar="OUT.mcap", help="recording to write")
    parser.add_argument("--room", default="default", help="room to record (default: default)")
    parser.add_argument("--depth", action="store_true",
                        help="also record what a third party can see of depth traffic (coplanar/depth/**: "
                             "publications and worker liveliness; query payloads are visible only to the querier)")
    parser.add_argument("--rotate-mb", type=float, metavar="M", help="start a new part every M megabytes")
    parser.add_argument("--rotate-s", type=float, metavar="S", help="start a new part every S seconds")
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                        help="MCAP chunk compression (default: zstd)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop by itself after S seconds")
    add_zenoh_arguments(parser)


class _Progress:
    """One status line on stderr: rewritten in place on a terminal, a line every 10 s otherwise."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.last_line = 0.0

    def show(self, text: str, final: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            sys.stderr.write("\r" + text + ("\n" if final else ""))
            sys.stderr.flush()
        elif final or now - self.last_line >= 10.0:
            self.last_line = now
            print(text, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    try:
        room = check_room(args.room)
    except ValueError as exc:
        raise UserError(f"{exc}; pass a valid --room") from None
    rotate_bytes = None if args.rotate_mb is None else int(args.rotate_mb * 1e6)
    config = {
        "tool": "coplanar record", "room": room, "depth": bool(args.depth), "rotate_mb": args.rotate_mb,
        "rotate_s": args.rotate_s, "mode": args.zenoh_mode, "connect": list(args.connect), "listen": list(args.listen),
    }
    conf = config_from_args(args)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    progress = _Progress()
    try:
        with ExitStack() as stack:
            session = open_session(conf)
            stack.callback(session.close)
            recorder = stack.enter_context(RoomRecorder(
                session, room, args.out, config, depth=bool(args.depth), rotate_bytes=rotate_bytes,
                rotate_seconds=args.rotate_s, compression=args.compression))
            writer = recorder.writer
            started = time.monotonic()
            print(f"recording room {room!r} to {args.out} (Ctrl-C to stop)", file=sys.stderr, flush=True)
            while not stop.wait(1.0):
                st = writer.stats()
                progress.show(f"recording: {st.messages} messages, {st.file_bytes / 1e6:.2f} MB, "
                              f"{len(st.files)} file(s), {st.dropped} dropped")
                if writer.error is not None:
                    break
                if args.duration is not None and time.monotonic() - started >= args.duration:
                    break
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    st = recorder.stats
    parts = ", ".join(str(p) for p in st.files)
    progress.show(f"recorded {st.messages} messages ({st.file_bytes / 1e6:.2f} MB) to {parts}; "
                  f"{st.dropped} dropped", final=True)
    return 0
