"""`RoomRecorder`: everything a Zenoh session sees of one room, written to MCAP.

The one recorder of `coplanar record` (recorder/record.py) and `coplanar peer --record`. It
subscribes to `coplanar/<room>/**` twice: plainly, for every live sample, and with history (so
the last hull, seats and intersection of peers that started earlier, or that it learns of late,
arrive too), writing a sample from the second only if the first has not (see `_Seen`); and to
the room's liveliness tokens
`coplanar/<room>/alive/*` with history (joins and leaves, hence leader changes); with `depth`
also to what a third party can see of depth traffic (`coplanar/depth/**` publications and
worker tokens). The Zenoh callbacks only hand `(key, bytes, receive time)` to the
SessionWriter's queue; its thread writes the file. A depth client given `writer` adds the
queries it sends and the replies it gets.

    with RoomRecorder(session, room, path, {"tool": ...}) as rec:
        ...                              # rec.writer.stats(), rec.writer.error
    rec.stats                            # WriterStats once closed
"""

from __future__ import annotations

import threading
import time
from collections import deque
from pathlib import Path

import zenoh
import zenoh.ext

from coplanar.shared.protocol import key_alive_all, key_room_all
from coplanar.shared.recording import SessionWriter, WriterStats

DEPTH_ALL = "coplanar/depth/**"
# How long a live sample's (key, timestamp) is remembered, so that its copy from the history
# subscriber is not written again: longer than the history subscriber may hold a live sample
# back (while one of its history queries is pending: at most zenoh's query timeout, 10 s). At
# the recorder's top rate (~20 000 messages/s) that is ~240 000 entries.
SEEN_FOR_S = 12.0


class _Seen:
    """Which (key, timestamp) samples were written, for a while: the two subscribers' meeting point.

    zenoh.ext's advanced subscriber alone loses samples: it keeps one "last delivered" timestamp
    per publishing *session* over every key it matches, and drops a sample older than that. One
    session publishing a pose and a status from two threads (every peer does) races its own
    timestamps, and the later-stamped one may arrive first (2 000 poses and 2 000 statuses put
    from two threads and recorded on that session, as `peer --record` does: 92 lost; a pose in a
    CI run). So live samples come from a plain subscriber, which loses nothing,
    and the advanced one contributes only what the plain one never saw: history from publishers'
    caches. Both copies of a sample carry the publisher's timestamp (every coplanar session
    stamps, see shared/net.py), which names it.
    """

    def __init__(self, keep_s: float = SEEN_FOR_S) -> None:
        self.keep_ns = int(keep_s * 1e9)
        self._lock = threading.Lock()
        self._seen: set[tuple[str, str]] = set()
        self._order: deque[tuple[int, tuple[str, str]]] = deque()

    def first(self, key: str, timestamp, now_ns: int) -> bool:
        """True the first time this (key, timestamp) is offered within `keep_s`."""
        name = (key, str(timestamp))
        with self._lock:
            while self._order and now_ns - self._order[0][0] > self.keep_ns:
                self._seen.discard(self._order.popleft()[1])
            if name in self._seen:
                return False
            self._seen.add(name)
            self._order.append((now_ns, name))
            return True


class RoomRecorder:
    """Subscribers on one room of `session` feeding a SessionWriter at `path`; `close()` undeclares them
    and closes the file (the session stays open: it is the caller's)."""

    def __init__(self, session: zenoh.Session, room: str, path: str | Path, config: dict | None = None, *,
                 depth: bool = False, rotate_bytes: int | None = None, rotate_seconds: float | None = None,
                 compression: str = "zstd") -> None:
        self.writer = SessionWriter(path, room, config, rotate_bytes=rotate_bytes, rotate_seconds=rotate_seconds,
                                    compression=compression)
        self.stats: WriterStats | None = None
        self._declared: list = []
        self._seen = _Seen()
        try:
            self._declared.append(session.declare_subscriber(key_room_all(room), self._on_live))
            # No max_samples in the history config: on a wildcard key it bounded the whole history
            # reply (only one of the cached keys came back when the publishers were already known);
            # each publisher's cache holds one sample anyway.
            self._declared.append(zenoh.ext.declare_advanced_subscriber(
                session, key_room_all(room), self._on_history,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True)))
            self._declared.append(session.liveliness().declare_subscriber(key_alive_all(room), self._on_token,
                                                                          history=True))
            if depth:
                self._declared.append(session.declare_subscriber(DEPTH_ALL, self._on_sample))
                self._declared.append(session.liveliness().declare_subscriber(DEPTH_ALL, self._on_token,
                                                                              history=True))
        except BaseException:
            self.close()
            raise

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.writer.write(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def _on_live(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        now = time.time_ns()
        key = str(sample.key_expr)
        if sample.timestamp is None or self._seen.first(key, sample.timestamp, now):
            self.writer.write(key, sample.payload.to_bytes(), now)

    def _on_history(self, sample: zenoh.Sample) -> None:
        # An unstamped sample cannot be told from its live copy, which the plain subscriber wrote.
        if sample.kind != zenoh.SampleKind.PUT or sample.timestamp is None:
            return
        now = time.time_ns()
        key = str(sample.key_expr)
        if self._seen.first(key, sample.timestamp, now):
            self.writer.write(key, sample.payload.to_bytes(), now)

    def _on_token(self, sample: zenoh.Sample) -> None:
        self.writer.write_liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time_ns())

    def close(self) -> WriterStats:
        """Stop recording: no callback writes after the subscribers are undeclared; the file is closed."""
        if self.stats is None:
            for d in self._declared:
                d.undeclare()
            self._declared.clear()
            self.stats = self.writer.close()
        return self.stats

    def __enter__(self) -> RoomRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
