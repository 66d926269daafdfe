"""`coplanar router`: the room's Zenoh router, in Python (zenoh-python opens one in mode "router").

`--config DIR/router.json5` (from `coplanar keys`) gives mTLS, usrpwd and the roster's
access-control list; `--listen tcp/0.0.0.0:7447` alone is a quick plain router for one LAN
or a test, with nobody authenticated and nothing denied.

Denials: zenoh-python has no hook for the ACL's decisions and the PyPI wheel exposes no
drop statistics (its admin space has no metrics). What zenoh does is log, at trace level:
`zenoh::net::routing::interceptor` says "Msg intercepted!" for every message an interceptor
(here only the ACL) dropped, naming nobody; `…::access_control` logs every decision, allowed
ones too, naming the session, its subject (certificate CN, user name) and the key. So this
process sends zenoh's own log (the Rust side writes it to file descriptor 1) into a pipe and
counts from it, passing every other line on to the real stdout:
- by default it turns on only the first: every denied message is counted, none is named, and
  the count is logged at most once a minute. It costs next to nothing (one line per denial);
- `--deny-detail` turns on the second: denials are counted per identity and logged once per
  identity per minute, but zenoh then formats a line for every message the ACL checks, which
  costs the router several times its CPU and, on a loaded machine, poses (bench_router.py).
A link whose credentials match no subject at all gets the default deny; zenoh logs that once,
at info, when the link opens, and it is counted once, as "unmatched", in both modes.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import logging
import os
import re
import signal
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

from coplanar.shared.errors import UserError
from coplanar.shared.security import ROUTER_WAIT_BEFORE_DROP_US

log = logging.getLogger("coplanar.router")

DENY_LOG_PERIOD_S = 60.0
INTERCEPTOR_TARGET = "zenoh::net::routing::interceptor"
ACL_TARGET = INTERCEPTOR_TARGET + "::access_control"
ANONYMOUS = "(unnamed)"
PIPE_BYTES = 1 << 20  # zenoh's threads block when the pipe is full; a large one rides out a slow reader
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DENIED = re.compile(r"(?:Using cached result: )?(?P<zid>[0-9a-f]+)(?: on (?P<subject>\S+))? is unauthorized to "
                     r"(?P<action>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)")
_CN = re.compile(r"CertCommonName\(([^)]*)\)")
_USER = re.compile(r"Username\(([^)]*)\)")
_UNMATCHED = re.compile(r"(?P<zid>[0-9a-f]+) did not match any configured ACL subject")
_CACHING = re.compile(r"caching permissions for `(?P<key>[^`]*)`")
_THREAD = re.compile(r"ThreadId\((\d+)\)")


class DenialCounter:
    """Counts the ACL's denials per identity from Zenoh's log lines; logs each identity at most once a minute."""

    def __init__(self, period_s: float = DENY_LOG_PERIOD_S, emit=None, *, detail: bool = False) -> None:
        """`detail`: zenoh's per-decision lines are on (count per identity); else only its drop lines."""
        self.period_s = period_s
        self.detail = detail
        self.counts: dict[str, int] = defaultdict(int)
        self.examples: dict[str, str] = {}
        self._who: dict[str, str] = {}  # zid -> identity, learned from the uncached lines that name the subject
        # thread -> key whose permissions that thread is computing: zenoh evaluates all nine actions
        # for a key the first time it sees it (lines that say "unauthorized" for actions nobody tried),
        # so those lines teach who a session is but are not denials.
        self._caching: dict[str, str] = {}
        self._logged: dict[str, float] = {}
        self._lock = threading.Lock()
        self._emit = emit or (lambda msg: log.warning("%s", msg))

    def feed_bytes(self, line: bytes) -> bool:
        """`feed` for a raw line, skipping the allowed-message lines (nearly all of them) without decoding."""
        if b"Msg intercepted!" in line:
            if not self.detail:
                self._count(ANONYMOUS, "a message the access-control list does not allow")
            return True
        if b"access_control" not in line:
            return False
        if b"is authorized" in line and b"Using cached result" in line:
            return True  # an allowed message: nothing to count or learn
        return self.feed(line.decode(errors="replace"))

    def feed(self, line: str) -> bool:
        """Take one log line; True when it was an ACL line (counted or not), False for anything else."""
        line = _ANSI.sub("", line)
        if "Msg intercepted!" in line:
            return self.feed_bytes(line.encode())
        if ACL_TARGET not in line:
            return False
        thread_m = _THREAD.search(line)
        thread = thread_m[1] if thread_m else ""
        c = _CACHING.search(line)
        if c is not None:
            self._caching[thread] = c["key"]
            return True
        m = _DENIED.search(line)
        if m is None:
            subject = re.search(r"(?P<zid>[0-9a-f]+) on (?P<subject>\S+) is authorized", line)
            if subject is not None:
                self._learn(subject["zid"], subject["subject"])
            u = _UNMATCHED.search(line)
            if u is not None:
                self._count(f"unmatched:{u['zid'][:8]}", "a link whose certificate and user name match no identity "
                                                          "of the roster (every message it sends is denied)")
            return True
        zid = m["zid"]
        if m["subject"]:
            self._learn(zid, m["subject"])
            if self._caching.get(thread) == m["key"]:
                return True  # an evaluation for the cache, not a message
        self._count(self._who.get(zid, zid[:8]), f"{m['action'].lower()} ({m['flow']}) on {m['key']}")
        return True

    def _learn(self, zid: str, subject: str) -> None:
        if zid not in self._who:
            cn, user = _CN.search(subject), _USER.search(subject)
            self._who[zid] = (cn or user)[1] if (cn or user) else zid[:8]

    def _count(self, who: str, what: str) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts[who] += 1
            self.examples[who] = what
            last = self._logged.get(who)
            due = last is None or now - last >= self.period_s
            if due:
                self._logged[who] = now
            n = self.counts[who]
        if due and who == ANONYMOUS:
            self._emit(f"denied {n} message{'s' if n != 1 else ''} so far, the latest {what} (zenoh names "
                       "the sender only with --deny-detail; further ones are counted and logged again in a minute)")
        elif due:
            self._emit(f"denied {who}: {what} ({n} denial{'s' if n != 1 else ''} of {who} so far; "
                       f"further ones are counted and logged again in a minute)")

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)


def capture_zenoh_log(counter: DenialCounter | None, base_level: str) -> None:
    """Route Zenoh's log through a pipe into `counter`; Python's own stdout and stderr stay where they were.

    Zenoh's Rust logger writes to file descriptor 1 (stdout). This must run before that logger
    starts (init_log_from_env_or), once per process.
    """
    directives = base_level
    if counter is not None and counter.detail:
        directives += f",{ACL_TARGET}=trace"
    elif counter is not None:
        # The drop line of the interceptor chain, not its members' own trace lines; info keeps the
        # ACL's "did not match any subject" line.
        directives += f",{INTERCEPTOR_TARGET}=trace,{ACL_TARGET}=info" + "".join(
            f",{INTERCEPTOR_TARGET}::{m}={base_level}" for m in ("authorization", "downsampling", "low_pass",
                                                                   "qos_overwrite"))
    os.environ["RUST_LOG"] = directives
    import zenoh

    if counter is None:
        zenoh.init_log_from_env_or(base_level)
        return
    sys.stdout.flush()
    real = os.dup(1)
    r, w = os.pipe()
    try:
        fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
    except OSError:
        pass  # the default 64 KiB still works, only with less slack
    os.dup2(w, 1)
    os.close(w)
    sys.stdout = os.fdopen(real, "w", buffering=1)
    out = sys.stdout

    def pump() -> None:
        # Bytes in large reads: zenoh writes a line for every message the ACL allows, and a slow
        # reader would stall zenoh's threads on a full pipe.
        rest = b""
        while chunk := os.read(r, PIPE_BYTES):
            *lines, rest = (rest + chunk).split(b"\n")
            for line in lines:
                if not counter.feed_bytes(line):
                    out.write(line.decode(errors="replace") + "\n")

    threading.Thread(target=pump, name="zenoh-log", daemon=True).start()
    zenoh.init_log_from_env_or(base_level)


def build_config(config: Path | None, listen: list[str], lease_ms: int | None):
    """The router's zenoh.Config: the file (its dictionary_file resolved next to it) with the flags on top."""
    import zenoh

    if config is None and not listen:
        raise UserError("the router needs --config DIR/router.json5 (from coplanar keys) or --listen ENDPOINT")
    if config is not None:
        path = Path(config)
        if not path.is_file():
            raise UserError(f"router config {path} does not exist; run coplanar keys ROOM --peers … --out DIR "
                            "and pass DIR/router.json5")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise UserError(f"router config {path} is not a valid zenoh config ({exc}); regenerate it with "
                            "coplanar keys") from None
        dictionary = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
        if dictionary:
            full = Path(dictionary) if Path(dictionary).is_absolute() else path.parent / dictionary
            if not full.is_file():
                raise UserError(f"the usrpwd dictionary {full} named by {path} does not exist; keep it next to "
                                "router.json5 or regenerate the folder with coplanar keys")
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(full.resolve())))
    else:
        conf = zenoh.Config()
        # A quick plain router: devices dial it explicitly, nothing to scout for.
        conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("timestamping/enabled", "true")
    if config is None or "wait_before_drop" not in Path(config).read_text(errors="replace"):
        # Not said by the config: coplanar's router waits longer than zenoh's 1 ms before it drops (why: there).
        conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                          str(ROUTER_WAIT_BEFORE_DROP_US))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return conf


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, metavar="FILE",
                        help="router.json5 from coplanar keys: mTLS, usrpwd and the room's access-control list")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; overrides the config's)")
    parser.add_argument("--lease-ms", type=int, default=None,
                        help="the router's link lease: how fast devices notice that the router is gone")
    parser.add_argument("--deny-detail", action="store_true",
                        help="count and log ACL denials per identity (zenoh then logs every message the ACL checks: "
                             "several times the router's CPU)")
    parser.add_argument("--no-deny-count", action="store_true", help="do not count ACL denials at all")
    parser.add_argument("--stats-json", type=Path, help="write the denial counts to this JSON when stopping")
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    conf = build_config(args.config, list(args.listen), args.lease_ms)
    acl = json.loads(conf.get_json("access_control/enabled")) is True
    counter = DenialCounter(detail=args.deny_detail) if acl and not args.no_deny_count else None
    capture_zenoh_log(counter, "warn" if str(args.log_level).upper() != "DEBUG" else "info")
    import zenoh

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda _s, _f: stop.set())
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        raise UserError(f"could not start the router ({exc}); check that the --listen/config endpoints name "
                        "this machine's addresses and that the port is free") from None
    try:
        endpoints = json.loads(conf.get_json("listen/endpoints"))
        if isinstance(endpoints, dict):  # zenoh's default: one list per mode
            endpoints = endpoints.get("router", [])
        subjects = json.loads(conf.get_json("access_control/subjects")) or []
        what = f"access control for {len(subjects)} identities" if acl else "no access control"
        print(f"coplanar router {session.info.zid()} listening on {', '.join(map(str, endpoints))}, {what}",
              flush=True)
        stop.wait()
    finally:
        if not _close_within(session, CLOSE_WAIT_S):
            # zenoh's close can hang on a link that closes at the same moment (a CI run: "Unknown
            # token" from a client just gone, then no exit 10 s after SIGTERM). The router has nothing
            # left to deliver: the counts are written and the process leaves without it.
            log.warning("the zenoh session did not close within %.0f s; leaving without it", CLOSE_WAIT_S)
            _write_stats(counter, args.stats_json)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)
        _write_stats(counter, args.stats_json)
    return 0


# How long a stopping router waits for its zenoh session to close.
CLOSE_WAIT_S = 5.0


def _close_within(session, seconds: float) -> bool:
    """Close the session on a helper thread; whether it finished within `seconds`."""
    closer = threading.Thread(target=session.close, name="zenoh-close", daemon=True)
    closer.start()
    closer.join(seconds)
    return not closer.is_alive()


def _write_stats(counter, stats_json: Path | None) -> None:
    """The denial counts on stdout and, with --stats-json, in that file."""
    if counter is not None:
        counts = counter.snapshot()
        if counts:
            print("denials: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())), flush=True)
    if stats_json is not None:
        stats_json.write_text(json.dumps({"denials": counter.snapshot() if counter else None,
                                          "examples": dict(counter.examples) if counter else None},
                                         indent=2) + "\n")
