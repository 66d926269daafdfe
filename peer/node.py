"""`coplanar peer`: one AR device as a Zenoh peer — arguments → PeerConfig → run.

    source ─▶ tracker ─▶ plane ─▶ pose in P' ─▶ Zenoh        (peer/frame_loop.py)
                                   ▲ seat θ          │
              coordination thread ─┴─ avatars ◀──────┘        (peer/network.py)

`run_peer` is the composition root: it opens the source, the tracker (peer/trackers.py:
`--tracker slam`, monocular SLAM with marker scale; `--tracker groundtruth`, the dataset's
groundtruth.txt, so the network can be tested apart from SLAM quality), the Zenoh session,
the room recorder (--record), the depth client (--depth-model), the live AR view and the
peer's network, runs the frame loop, writes --stats-json (peer/report.py) and closes it all,
in reverse order, however it ends. SIGUSR1 forces a new table estimate; SIGTERM/SIGINT stop
it cleanly (stats written, Zenoh session closed).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from contextlib import ExitStack, closing
from pathlib import Path

from coplanar.peer.config import TABLE_FRAMES, TRACKERS, PeerConfig
from coplanar.peer.frame_loop import FrameLoop
from coplanar.peer.network import CoordinationLoop, PeerNetwork
from coplanar.peer.trackers import open_tracker
from coplanar.shared.datasets import open_source
from coplanar.shared.geometry import MODES
from coplanar.shared.net import add_zenoh_arguments, open_session
from coplanar.view.ar import ARView, add_view_arguments

GIL_SWITCH_S = 0.0005


def run_peer(config: PeerConfig, stop: threading.Event | None = None,
             reestimate: threading.Event | None = None) -> int:
    """Run one peer until its source ends, --frames/--duration are reached or `stop` is set."""
    with ExitStack() as stack:
        source = stack.enter_context(closing(open_source(
            config.source, config.camera, with_depth=config.needs_depth,
            deferred_image=config.colour_now_and_then)))
        tracker = stack.enter_context(closing(open_tracker(
            config.tracker, Path(config.source), source.intrinsics, config.marker, config.marker_width)))
        session = open_session(config.zenoh)
        stack.callback(session.close)
        t_open = time.time()
        recorder = None
        if config.record is not None:
            from coplanar.shared.room_recorder import RoomRecorder

            recorder = stack.enter_context(RoomRecorder(session, config.room, config.record,
                                                        {"recorder": f"coplanar peer {config.peer_id}"}))
        depth = None
        if config.depth_model is not None:
            from coplanar.peer.depth_client import DepthClient

            depth = DepthClient(session, config.depth_model, peer=config.peer_id,
                                recorder=None if recorder is None else recorder.writer)
            stack.callback(depth.close)
        view = None
        if config.view_port is not None or config.preview_hz:
            view = ARView(session, config.room, config.peer_id, port=config.view_port, host=config.view_host,
                          preview_hz=config.preview_hz, intrinsics=source.intrinsics)
            stack.callback(view.close)
        net = PeerNetwork(session, config.room, config.peer_id)
        stack.callback(net.close)
        coord = CoordinationLoop(net, config.mode, t_open=t_open, keep_avatars=config.keep_records,
                                 seating=config.table_frame)
        loop = FrameLoop(config, source, tracker, coord, net, depth=depth, view=view, stop=stop,
                         reestimate=reestimate)
        if config.stats_json is not None:
            # After the coordination thread has stopped, before the network closes.
            stack.callback(lambda: loop.report(coord.summary()).write(config.stats_json))
        coord.start()

        @stack.callback
        def _stop_coordination() -> None:
            coord.stop()
            coord.join(timeout=2.0)

        loop.run()
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", required=True, help="this peer's id (A-Z a-z 0-9 _ -, at most 64)")
    parser.add_argument("--source", required=True,
                        help="TUM RGB-D folder, image folder, video file, camera index or stream URL "
                             "(http://…/video.mjpg, rtsp://…: reconnected when it drops)")
    parser.add_argument("--camera", type=Path, help="camera intrinsics yaml (ORB-SLAM2 or OpenCV format)")
    parser.add_argument("--marker", type=Path, help="marker image for the one-off scale calibration")
    parser.add_argument("--marker-width", type=float, help="printed marker width in metres")
    parser.add_argument("--room", default="default", help="room id: peers in one room see each other")
    parser.add_argument("--tracker", choices=TRACKERS, default="slam",
                        help="slam (default) or the dataset's groundtruth.txt (tests the network apart from SLAM)")
    parser.add_argument("--realtime", action="store_true", help="pace a file source at its fps (drop late frames)")
    parser.add_argument("--loop", action="store_true", help="restart a file source when it ends")
    parser.add_argument("--frames", type=int, help="stop after this many frames")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--ar-video", type=Path, help="write the AR view (avatars, shared area) to this .mp4")
    parser.add_argument("--depth-model", metavar="NAME",
                        help="depth worker model for the AR view's occlusion (default: the source's own depth, "
                             "if it has one)")
    parser.add_argument("--record", type=Path,
                        help="record this peer's room traffic, and its depth queries and replies, to this .mcap")
    parser.add_argument("--stats-json", type=Path, help="write timings, poses, avatars and plane to this JSON")
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    parser.add_argument("--mode", choices=MODES, default="collaboration",
                        help="classroom: everyone on one side; collaboration: seats around the table (default)")
    parser.add_argument("--table-frame", choices=TABLE_FRAMES, default="edges",
                        help="edges: the table frame of the table's fitted rectangle (default); paper: origin at "
                             "the plane's centroid, x toward the camera")
    add_view_arguments(parser)
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    config = PeerConfig.from_args(args)
    # The coordination thread must turn a pose into an avatar within about a millisecond, but a
    # thread waiting for the GIL waits up to the switch interval (5 ms by default) while the
    # frame loop runs Python code; SLAM's heavy lifting is in C and releases the GIL anyway.
    sys.setswitchinterval(GIL_SWITCH_S)
    stop, reestimate = threading.Event(), threading.Event()
    _install_stop_handlers(stop, reestimate)
    return run_peer(config, stop, reestimate)


def _install_stop_handlers(stop: threading.Event, reestimate: threading.Event) -> None:
    def handler(signum, _frame):
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGUSR1, lambda _s, _f: reestimate.set())
