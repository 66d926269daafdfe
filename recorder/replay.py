"""`coplanar replay IN.mcap`: republish a recording into Zenoh with its original timing.

Publications go out on their recorded key with the recorded bytes; hull, seats and
intersection go through publishers with a one-sample cache, as live peers publish them, so
a late joiner still gets the last one. Recorded peer liveliness tokens are declared and
undeclared again, so a live leader or viewer sees the recorded peers join and leave;
recorded depth-worker tokens are not (no worker would stand behind them).
Camera frames and depth traffic are recorder-only channels and are not republished.

Timing: each message is sent when a monotonic clock reaches start + (log_time − first
log_time) / speed. Sleeping until an absolute target, rather than for the gap since the
previous message, keeps the error of one message from carrying over to the next.

`--offline` publishes nothing: it runs the peer's own coordination core (peer/coordination.py)
in the recorded leader's role over the recorded hulls and liveliness (recorder/offline.py) and
reports any difference from what the leader published.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import signal
import sys
import threading
import time
from array import array
from collections import deque
from pathlib import Path

import zenoh
import zenoh.ext

from coplanar.recorder.offline import check_recording, is_depth_worker_token
from coplanar.recorder.output import writing
from coplanar.shared.errors import UserError
from coplanar.shared.net import add_zenoh_arguments, config_from_args, open_session
from coplanar.shared.protocol import ProtocolError, parse_key
from coplanar.shared.recording import KIND_LIVELINESS, KIND_PUBLICATION, Recording, decode_map

HISTORY_TOPICS = ("hull", "seats", "intersection")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, metavar="IN.mcap", help="recording to replay")
    parser.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1)")
    parser.add_argument("--loop", action="store_true", help="start again at the end until interrupted")
    parser.add_argument("--start", type=float, metavar="S", help="skip the first S seconds of the recording")
    parser.add_argument("--end", type=float, metavar="E", help="stop E seconds after the recording's start")
    parser.add_argument("--topics", nargs="+", metavar="GLOB",
                        help="replay only topics matching these globs, e.g. 'coplanar/*/peer/*/pose'")
    parser.add_argument("--delay", type=float, default=0.5, metavar="S",
                        help="wait S seconds after connecting before the first message, so the subscribers' "
                             "declarations have arrived (default 0.5)")
    parser.add_argument("--offline", action="store_true",
                        help="publish nothing: re-run the leader's seats and intersection logic over the "
                             "recording and report differences (exit 1 when any)")
    parser.add_argument("--json", type=Path, metavar="OUT.json", help="with --offline: write the report here")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if args.speed <= 0:
        raise UserError(f"--speed must be positive, got {args.speed}")
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise UserError(f"--end ({args.end}) must be after --start ({args.start})")
    recording = Recording(args.input)
    if args.offline:
        return _run_offline(recording, args)
    return _run_live(recording, args)


def _run_offline(recording: Recording, args: argparse.Namespace) -> int:
    report = check_recording(recording)
    if report.damage:
        print(f"coplanar replay: warning: {report.damage}", file=sys.stderr)
    exact = report.intersections_exact + report.intersections_exact_with_earlier_hull \
        + report.intersections_exact_with_racing_hull
    print(f"intersections: {report.intersections} recorded, {exact} reproduced exactly"
          + (f" ({report.intersections_named_inputs} re-run on the hulls they name)"
             if report.intersections_named_inputs else "")
          + (f" ({report.intersections_exact_with_earlier_hull} with a member's previous hull)"
             if report.intersections_exact_with_earlier_hull else "")
          + (f" ({report.intersections_exact_with_racing_hull} with a hull logged after the intersection)"
             if report.intersections_exact_with_racing_hull else ""))
    print(f"seats: {report.seats} recorded, {report.seats_equal} reproduced "
          f"({report.seats_from_other_view} decided on another live set than the recorder saw); "
          f"leader differs {report.leader_differs}; intersection members differ {report.membership_differs} "
          f"({report.members_from_other_view} decided before the leader had a hull the recorder had)")
    for diff in report.differences[:20]:
        print("difference: " + json.dumps(diff))
    if len(report.differences) > 20:
        print(f"... and {len(report.differences) - 20} more differences")
    if args.json is not None:
        with writing(args.json, "JSON report"):
            args.json.write_text(json.dumps(report.as_dict(), indent=2))
    return 0 if report.ok else 1


class _Replayer:
    """Owns the publishers and tokens of one replay session."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.publishers: dict[str, object] = {}
        self.tokens: dict[str, zenoh.LivelinessToken] = {}

    def declare(self, topic: str):
        pub = self.publishers.get(topic)
        if pub is None:
            try:
                history = parse_key(topic).topic in HISTORY_TOPICS
            except ProtocolError:
                history = False
            # express: sent at once rather than batched, so replayed timing is not smeared;
            # BLOCK: a replay must not drop a message when the link queue is momentarily full.
            if history:
                pub = zenoh.ext.declare_advanced_publisher(
                    self.session, topic, cache=zenoh.ext.CacheConfig(max_samples=1), publisher_detection=True,
                    express=True, congestion_control=zenoh.CongestionControl.BLOCK)
            else:
                pub = self.session.declare_publisher(topic, express=True,
                                                     congestion_control=zenoh.CongestionControl.BLOCK)
            self.publishers[topic] = pub
        return pub

    def publish(self, topic: str, data: bytes) -> None:
        self.declare(topic).put(data)

    def liveliness(self, data: bytes) -> None:
        m = decode_map(data)
        if m is None or not isinstance(m.get("key"), str):
            return
        key = m["key"]
        if is_depth_worker_token(key):
            # A replayed worker token would announce a worker that is not there: live depth
            # clients would send it requests and lose a deadline on each.
            return
        if m.get("alive"):
            if key not in self.tokens:
                self.tokens[key] = self.session.liveliness().declare_token(key)
        else:
            token = self.tokens.pop(key, None)
            if token is not None:
                token.undeclare()

    def drop_tokens(self) -> None:
        for token in self.tokens.values():
            token.undeclare()
        self.tokens.clear()

    def close(self) -> None:
        self.drop_tokens()
        for pub in self.publishers.values():
            pub.undeclare()
        self.publishers.clear()


def _percentile_ms(values: array, q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return 1e3 * ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


# Reading ahead stops this long before the next message is due (one chunk's decompression).
READ_MARGIN_S = 0.005
READ_AHEAD_MAX = 20_000


def _schedule(recording: Recording, args: argparse.Namespace):
    """(offset from the replay start in ns, message) for every message to send, in file order.

    --start and --end count from the recording's first message, whichever topics are chosen.
    """
    first_log: int | None = None
    start_ns, end_ns = 0, None
    for msg in recording.messages():
        if first_log is None:
            first_log = msg.log_time_ns
            start_ns = first_log + int((args.start or 0.0) * 1e9)
            end_ns = None if args.end is None else first_log + int(args.end * 1e9)
        if msg.kind not in (KIND_PUBLICATION, KIND_LIVELINESS) or msg.log_time_ns < start_ns:
            continue
        if end_ns is not None and msg.log_time_ns > end_ns:
            return
        if args.topics and not any(fnmatch.fnmatchcase(msg.topic, g) for g in args.topics):
            continue
        yield msg.log_time_ns - start_ns, msg


class _ReadAhead:
    """A buffer in front of the recording, filled in the idle time between messages."""

    def __init__(self, source) -> None:
        self.source = source
        self.buffer: deque = deque()
        self.exhausted = False

    def fill(self, until: float) -> None:
        while not self.exhausted and len(self.buffer) < READ_AHEAD_MAX and time.monotonic() < until:
            self._pull()

    def next(self):
        if not self.buffer and not self.exhausted:
            self._pull()
        return self.buffer.popleft() if self.buffer else None

    def _pull(self) -> None:
        try:
            self.buffer.append(next(self.source))
        except StopIteration:
            self.exhausted = True


def _wait_until(target: float, stop: threading.Event) -> bool:
    """Sleep until the monotonic clock reaches `target`; True when asked to stop meanwhile.

    Plain sleeping, no spinning: on a busy machine a spinning sender takes the CPU from
    Zenoh's own threads, and measured timing at the subscriber got worse, not better.
    """
    wait = target - time.monotonic()
    return stop.wait(wait) if wait > 0 else stop.is_set()


def _nothing_to_send(recording: Recording, args: argparse.Namespace) -> str:
    if args.topics is None and args.start is None and args.end is None:
        return (f"{recording.path} holds no publication or liveliness message to replay; "
                f"check it with `coplanar inspect {recording.path}`")
    return (f"no message in {recording.path} matches --topics/--start/--end; compare the globs and the time "
            f"window with the channels and duration that `coplanar inspect {recording.path}` lists")


def _run_live(recording: Recording, args: argparse.Namespace) -> int:
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    conf = config_from_args(args)
    conf.insert_json5("timestamping/enabled", "true")  # the cached (history) publishers need timestamps
    session = open_session(conf)
    replayer = _Replayer(session)
    late = array("d")  # seconds each message went out after its target
    sent = 0
    warned = False
    try:
        # Declaring a publisher takes milliseconds: do it for every topic before the clock starts.
        for topic in recording.topics(KIND_PUBLICATION, args.topics):
            replayer.declare(topic)
        if stop.wait(max(0.0, args.delay)):
            return 130
        while not stop.is_set():
            ahead = _ReadAhead(_schedule(recording, args))
            # The clock starts at the first message to send, after reading past those --start skips:
            # started before, the skipped reading would make the first messages late, a burst.
            item = ahead.next()
            if item is None:
                if recording.damage:
                    print(f"coplanar replay: warning: {recording.damage}", file=sys.stderr)
                raise UserError(_nothing_to_send(recording, args))
            clock0 = time.monotonic()
            while item is not None:
                offset_ns, msg = item
                target = clock0 + offset_ns / 1e9 / args.speed
                # Read on while there is time, so no chunk is decompressed when a message is due.
                ahead.fill(until=target - READ_MARGIN_S)
                if _wait_until(target, stop):
                    break
                if msg.kind == KIND_PUBLICATION:
                    replayer.publish(msg.topic, msg.data)
                else:
                    replayer.liveliness(msg.data)
                late.append(time.monotonic() - target)
                sent += 1
                item = ahead.next()
            if recording.damage and not warned:
                print(f"coplanar replay: warning: {recording.damage}", file=sys.stderr)
                warned = True
            # The recorded peers leave at the end of the recording, as they did (or will) live.
            replayer.drop_tokens()
            if not args.loop:
                break
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        replayer.close()
        session.close()
    print(f"replayed {sent} messages; send time behind schedule p50 {_percentile_ms(late, 0.5):.2f} ms, "
          f"p99 {_percentile_ms(late, 0.99):.2f} ms", file=sys.stderr)
    return 0
