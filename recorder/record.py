"""`coplanar record OUT.mcap`: a Zenoh peer that writes every coplanar sample of a room to MCAP.

It subscribes to `coplanar/<room>/**` (with history, so the last hull, seats and
intersection of peers that started earlier arrive too) and to the room's liveliness
tokens `coplanar/<room>/alive/*` (joins and leaves, hence leader changes). The Zenoh
callbacks only hand `(key, bytes, receive time)` to the SessionWriter's queue; its thread
writes the file.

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
from pathlib import Path

import zenoh
import zenoh.ext

from coplanar.shared.errors import UserError
from coplanar.shared.net import add_zenoh_arguments, config_from_args, open_session
from coplanar.shared.protocol import check_room, key_alive_all, key_room_all
from coplanar.shared.recording import SessionWriter

DEPTH_ALL = "coplanar/depth/**"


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
    writer = SessionWriter(args.out, room, config, rotate_bytes=rotate_bytes, rotate_seconds=args.rotate_s,
                           compression=args.compression)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    session = None
    declared: list = []
    progress = _Progress()
    try:
        session = open_session(conf)

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                writer.write(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

        def on_token(sample: zenoh.Sample) -> None:
            writer.write_liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time_ns())

        # No max_samples in the history config: on a wildcard key it bounded the whole history
        # reply (only one of the cached keys came back when the publishers were already known);
        # each publisher's cache holds one sample anyway.
        declared.append(zenoh.ext.declare_advanced_subscriber(
            session, key_room_all(room), on_sample,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True)))
        declared.append(session.liveliness().declare_subscriber(key_alive_all(room), on_token, history=True))
        if args.depth:
            declared.append(session.declare_subscriber(DEPTH_ALL, on_sample))
            declared.append(session.liveliness().declare_subscriber(DEPTH_ALL, on_token, history=True))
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
        for d in declared:
            d.undeclare()
        if session is not None:
            session.close()
        st = writer.close()
    parts = ", ".join(str(p) for p in st.files)
    progress.show(f"recorded {st.messages} messages ({st.file_bytes / 1e6:.2f} MB) to {parts}; "
                  f"{st.dropped} dropped", final=True)
    return 0
