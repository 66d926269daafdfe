"""`RoomRecorder`: everything a Zenoh session sees of one room, written to MCAP.

The one recorder of `coplanar record` (recorder/record.py) and `coplanar peer --record`. It
subscribes to the room's keys published with history (hulls, seats, intersection) with an
advanced subscriber each (so the last ones of peers that started earlier, or that it meets late,
arrive too), to every other key of `coplanar/<room>/**` plainly, and to the room's liveliness tokens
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

import time
from pathlib import Path

import zenoh
import zenoh.ext

from coplanar.shared.protocol import key_alive_all, key_intersection, key_peer_all, key_room_all, key_seats
from coplanar.shared.recording import SessionWriter, WriterStats

DEPTH_ALL = "coplanar/depth/**"
# Why live samples and history come from different subscribers: zenoh.ext's advanced subscriber
# keeps one "last delivered" timestamp per publishing *session* over every key it matches and
# drops a sample stamped earlier. On `coplanar/<room>/**` that loses samples, since one peer puts
# its pose and its status from two threads and races its own timestamps (2 000 of each, recorded
# on the publishing session as `peer --record` does: 92 lost; a pose in a CI run). On a key
# published with history (docs/PROTOCOL.md: a peer's hull, the leader's seats and intersection)
# each session puts from one thread, so there it is safe, and it is what brings the cached last
# sample of a publisher met late.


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
        cached = (key_peer_all(room, "hull"), key_seats(room), key_intersection(room))
        self._cached = tuple(zenoh.KeyExpr(k) for k in cached)
        try:
            self._declared.append(session.declare_subscriber(key_room_all(room), self._on_live))
            # No max_samples in the history config: on a wildcard key it bounded the whole history
            # reply (only one of the cached keys came back when the publishers were already known);
            # each publisher's cache holds one sample anyway.
            for key in cached:
                self._declared.append(zenoh.ext.declare_advanced_subscriber(
                    session, key, self._on_sample, history=zenoh.ext.HistoryConfig(detect_late_publishers=True)))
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
        # The keys with history come through their own subscribers (above), once.
        if not any(k.intersects(sample.key_expr) for k in self._cached):
            self._on_sample(sample)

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
