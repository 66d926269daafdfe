"""`coplanar view --room R --port 8080`: a room's live dashboard in the browser, and optionally in Foxglove.

A Zenoh subscriber like any other (view/room.py), so it shows a live room and a `coplanar
replay` of a recording alike. Open http://127.0.0.1:PORT/ (view/web.py serves the page and
its WebSocket); `--foxglove PORT` also runs a Foxglove WebSocket server (view/foxglove_live.py)
for Foxglove's "Open connection" → ws://127.0.0.1:PORT.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time

from coplanar.shared.errors import UserError
from coplanar.shared.net import add_zenoh_arguments, config_from_args, open_session
from coplanar.shared.protocol import check_room


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--room", default="default", help="room to show (default: default)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address the page (and Foxglove server) listen on (default 127.0.0.1; 0.0.0.0 for "
                             "other machines)")
    parser.add_argument("--port", type=int, default=8080, help="web page port (default 8080; 0: any free port)")
    parser.add_argument("--no-web", action="store_true", help="no web page (with --foxglove: Foxglove only)")
    parser.add_argument("--foxglove", type=int, metavar="PORT",
                        help="also serve the room to Foxglove (WebSocket, foxglove.sdk.v1) on this port")
    parser.add_argument("--duration", type=float, metavar="S", help="stop by itself after S seconds")
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    add_zenoh_arguments(parser)


class LiveView:
    """The room model with its web page and/or Foxglove server; used by `coplanar view` and `coplanar demo`."""

    def __init__(self, session, room: str, *, host: str = "127.0.0.1", port: int | None = 8080,
                 foxglove_port: int | None = None) -> None:
        from coplanar.view.room import RoomModel
        from coplanar.view.web import KIND_PREVIEW, WebServer

        self.model = RoomModel(session, room)
        self.web = None
        self.fox = None
        try:
            if port is not None:
                self.web = WebServer("dashboard", host, port, title=f"coplanar room {room}",
                                     state_json=lambda: self.model.snapshot_json)
                self.web.start()
                self.model.listeners.append(lambda _snap, text: self.web.publish_text(text))
                self.model.preview_listeners.append(
                    lambda msg: self.web.publish_image(KIND_PREVIEW, msg.peer, msg.t, msg.seq, msg.img))
            if foxglove_port is not None:
                from coplanar.view.foxglove_live import FoxgloveLive

                self.fox = FoxgloveLive(room, host, foxglove_port)
                self.model.listeners.append(self.fox.on_snapshot)
                self.model.preview_listeners.append(self.fox.on_preview)
        except OSError as exc:
            self.close()
            raise UserError(f"cannot listen on {host}:{port} or Foxglove port {foxglove_port} ({exc}); "
                            "pick free ports") from None
        except RuntimeError as exc:  # the Foxglove server's bind error
            self.close()
            raise UserError(f"cannot start the Foxglove server on {host}:{foxglove_port} ({exc}); "
                            "pick a free --foxglove port") from None
        self.model.start()

    def close(self) -> None:
        self.model.close()
        if self.web is not None:
            self.web.stop()
        if self.fox is not None:
            self.fox.close()


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    try:
        room = check_room(args.room)
    except ValueError as exc:
        raise UserError(f"{exc}; pass a valid --room") from None
    if args.no_web and args.foxglove is None:
        raise UserError("--no-web leaves nothing to show; add --foxglove PORT or drop --no-web")
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    session = open_session(config_from_args(args))
    live = None
    try:
        live = LiveView(session, room, host=args.host, port=None if args.no_web else args.port,
                        foxglove_port=args.foxglove)
        if live.web is not None:
            print(f"coplanar view: room {room!r} at {live.web.url}", file=sys.stderr, flush=True)
        if live.fox is not None:
            print(f"coplanar view: Foxglove at ws://{args.host}:{live.fox.port} (Open connection → Foxglove "
                  "WebSocket)", file=sys.stderr, flush=True)
        started = time.monotonic()
        while not stop.wait(0.5):
            if args.duration is not None and time.monotonic() - started >= args.duration:
                break
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if live is not None:
            live.close()
        session.close()
    return 0
