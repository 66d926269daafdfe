"""The Zenoh side of one peer and its coordination thread (paper: the "coordination thread").

`PeerNetwork` declares everything PROTOCOL.md gives a peer: its liveliness token, a
publisher per topic, and subscribers for the others. Its callbacks run on Zenoh's threads
and only check a payload's size and hand the raw bytes to one bounded `EventInbox`
(validating a 4096-point hull is milliseconds of Python that would stall Zenoh's thread).

`CoordinationLoop` is the coordination thread, and thin: it drains that inbox, decodes and
validates what it takes, turns each item into a typed event for the pure coordination core
(peer/coordination.py `CoordinationCore`: the live set, the leader, held peers across a lost
router link, seats, intersection, avatars, the hull's republish and Status all live there), and
publishes, declares and logs what the core answers. The frame loop hands it its state through
the same inbox (`set_local`, one slot: the newest replaces the previous) and reads the core's
immutable snapshot (`shared_frame` — seat, n, θ, leader and intersection together — and
`avatars`). `coplanar replay --offline` runs the same core over a recording.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import OrderedDict

import numpy as np
import zenoh
import zenoh.ext as zext

from coplanar.peer.coordination import (
    CoordinationCore,
    Lead,
    LocalChanged,
    LocalState,
    MessageIn,
    Notice,
    PeerSeen,
    Rejected,
    Snapshot,
    Tick,
)
from coplanar.shared.protocol import (
    MAX_BYTES,
    MESSAGE_CLASSES,
    Hull,
    Intersection,
    Pose,
    ProtocolError,
    Seats,
    Status,
    decode_for_key,
    key_alive,
    key_alive_all,
    key_hull,
    key_intersection,
    key_peer_all,
    key_pose,
    key_seats,
    key_status,
    parse_key,
)

log = logging.getLogger("coplanar.peer")

# What may wait for the coordination thread besides liveliness changes (which always get in).
# A flood beyond it is dropped and counted, never queued without end.
INBOX_MAX_BYTES = 64 * 1024 * 1024
INBOX_MAX_ENTRIES = 50_000
# Bytes of Python objects a waiting event holds besides its payload (tuple, key string, dict node).
ENTRY_OVERHEAD = 256
# summary() waits this long for the coordination thread to finish the event it is handling.
SUMMARY_WAIT_S = 5.0

_LIMIT_BY_TOPIC = {topic: MAX_BYTES[cls.TYPE] for topic, cls in MESSAGE_CLASSES.items()}


class EventInbox:
    """What the Zenoh callbacks and the frame loop hand to the coordination thread, bounded.

    - the frame loop's LocalState: one slot, the newest replaces the previous;
    - a sender's pose, hull or status (raw bytes, decoded by the consumer): one slot per key
      (sender and kind) and publishing session; a newer one replaces the one still waiting
      (counted as coalesced). The session (`origin`, from the Zenoh timestamp) is part of the
      slot because the bytes are not validated yet: a spoofer publishing on another peer's key
      gets its own slot instead of displacing the real, possibly last, hull of that peer;
    - everything else in arrival order, never coalesced: liveliness changes (never dropped:
      the leader and the seats follow from every one of them), Seats and Intersection (the
      leader's, and possibly a spoofer's on the same key: only the consumer can tell them
      apart), and rejections (one entry per key with a count, so every rejection is counted).
    All but liveliness count against `max_bytes` and `max_entries`; beyond them a new event
    is dropped and counted. `drain` takes everything waiting in one batch, in the order the
    events (a replaced one: its newest version) arrived.
    """

    def __init__(self, max_bytes: int = INBOX_MAX_BYTES, max_entries: int = INBOX_MAX_ENTRIES) -> None:
        self.max_bytes = int(max_bytes)
        self.max_entries = int(max_entries)
        self._cond = threading.Condition(threading.Lock())
        # slot -> [kind, key, payload, t_recv, cost]; a (key, origin) slot coalesces, an int one is one arrival
        self._events: OrderedDict = OrderedDict()
        self._local: LocalState | None = None
        self._bytes = 0
        self._ids = itertools.count()
        self._stopped = False
        self.coalesced = 0  # waiting events replaced by a newer one of the same key
        self.dropped = 0  # events refused because the inbox was full
        self.rejections_dropped = 0  # rejections that found the inbox full: still counted, sender unknown

    @property
    def entries(self) -> int:
        return len(self._events) + (self._local is not None)

    @property
    def bytes(self) -> int:
        return self._bytes

    def put_local(self, local: LocalState) -> None:
        with self._cond:
            self._local = local
            self._cond.notify()

    def take(self, sample: zenoh.Sample, coalesce: bool) -> None:
        """A Zenoh callback's whole job for a room message: size-check it (the decoder's own words
        for a refusal, without copying the payload out of Zenoh first) and hand its bytes over."""
        now = time.time()
        key = str(sample.key_expr)
        size = len(sample.payload)
        topic = key.rsplit("/", 1)[-1]
        limit = _LIMIT_BY_TOPIC.get(topic)
        if limit is not None and size > limit:
            self.put_rejected(key, f"{MESSAGE_CLASSES[topic].TYPE} payload of {size} bytes exceeds {limit}", now)
            return
        stamp = sample.timestamp  # set by the publishing session (timestamping is on): who sent it
        origin = None if stamp is None else str(stamp.get_id())
        self.put_sample(key, sample.payload.to_bytes(), now, coalesce=coalesce, origin=origin)

    def take_alive(self, sample: zenoh.Sample) -> None:
        """A Zenoh liveliness callback's whole job: the token's peer and whether it came or went."""
        now = time.time()
        key = str(sample.key_expr)
        try:
            peer = parse_key(key).peer
        except ProtocolError as exc:
            self.put_rejected(key, str(exc), now)
            return
        self.put_alive(peer, sample.kind == zenoh.SampleKind.PUT, now)

    def put_sample(self, key: str, payload: bytes, t_recv: float, *, coalesce: bool,
                   origin: str | None = None) -> bool:
        """Raw bytes received on `key` (from session `origin`); False when dropped (the inbox is full)."""
        cost = len(payload) + ENTRY_OVERHEAD
        slot = (key, origin) if coalesce else next(self._ids)
        with self._cond:
            old = self._events.get(slot) if coalesce else None
            freed = 0 if old is None else old[4]
            if self._bytes - freed + cost > self.max_bytes or (old is None and len(self._events) >= self.max_entries):
                self.dropped += 1
                return False
            if old is not None:
                del self._events[slot]
                self.coalesced += 1
            self._events[slot] = ["raw", key, payload, t_recv, cost]
            self._bytes += cost - freed
            self._cond.notify()
            return True

    def put_alive(self, peer: str, alive: bool, t_recv: float) -> None:
        with self._cond:
            self._events[next(self._ids)] = ["alive", peer, alive, t_recv, ENTRY_OVERHEAD]
            self._bytes += ENTRY_OVERHEAD
            self._cond.notify()

    def put_rejected(self, key: str, reason: str, t_recv: float) -> None:
        """A message refused before decoding (too large, bad key): counted by the consumer, per key."""
        slot = ("rejected", key)
        with self._cond:
            held = self._events.get(slot)
            if held is not None:
                held[2] = (reason, held[2][1] + 1)
                held[3] = t_recv
            elif self._bytes + ENTRY_OVERHEAD > self.max_bytes or len(self._events) >= self.max_entries:
                self.rejections_dropped += 1
            else:
                self._events[slot] = ["rejected", key, (reason, 1), t_recv, ENTRY_OVERHEAD]
                self._bytes += ENTRY_OVERHEAD
            self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify_all()

    def drain(self, timeout: float) -> tuple[LocalState | None, list[list]]:
        """(the newest LocalState or None, the waiting events in arrival order); waits up to `timeout` for one."""
        with self._cond:
            if not self._events and self._local is None and not self._stopped:
                self._cond.wait(timeout)
            local, self._local = self._local, None
            events = list(self._events.values())
            self._events = OrderedDict()
            self._bytes = 0
            return local, events

    def counts(self) -> dict[str, int]:
        with self._cond:
            return {"coalesced": self.coalesced, "dropped": self.dropped,
                    "rejections_dropped": self.rejections_dropped}


class PeerNetwork:
    """Declarations of one peer on one Zenoh session; callbacks size-check and enqueue, nothing more.

    `events`: the EventInbox to feed (default: a new one, `self.inbox`). Anything else (callers
    that made a queue.SimpleQueue for it) is accepted and not used.
    """

    def __init__(self, session: zenoh.Session, room: str, peer_id: str, events: object = None, *,
                 inbox: EventInbox | None = None) -> None:
        self.session = session
        self.room = room
        self.peer_id = peer_id
        if inbox is None:
            inbox = events if isinstance(events, EventInbox) else EventInbox()
        self.inbox = inbox
        self._leader_pubs: tuple | None = None
        self._own_pose_key = key_pose(room, peer_id)
        self._had_router = bool(session.info.routers_zid())
        self.token = session.liveliness().declare_token(key_alive(room, peer_id))
        # Poses are the hot path: express (no batching delay), and a stale one is worth nothing.
        self.pose_pub = session.declare_publisher(
            key_pose(room, peer_id), express=True, congestion_control=zenoh.CongestionControl.DROP)
        self.status_pub = session.declare_publisher(key_status(room, peer_id))
        self.hull_pub = zext.declare_advanced_publisher(
            session, key_hull(room, peer_id), cache=zext.CacheConfig(max_samples=1), publisher_detection=True)
        history = zext.HistoryConfig(detect_late_publishers=True, max_samples=1)
        # On a wildcard key max_samples bounds the whole history reply, not one sample per peer;
        # each hull publisher caches only its last hull anyway.
        every_peer = zext.HistoryConfig(detect_late_publishers=True)
        self._subs = [
            session.liveliness().declare_subscriber(key_alive_all(room), self._on_alive, history=True),
            session.declare_subscriber(key_peer_all(room, "pose"), self._on_peer_sample),
            session.declare_subscriber(key_peer_all(room, "status"), self._on_peer_sample),
            zext.declare_advanced_subscriber(session, key_peer_all(room, "hull"), self._on_peer_sample,
                                             history=every_peer),
            zext.declare_advanced_subscriber(session, key_seats(room), self._on_room_sample, history=history),
            zext.declare_advanced_subscriber(session, key_intersection(room), self._on_room_sample,
                                             history=history),
        ]

    # --- callbacks (Zenoh threads) -----------------------------------------------------------
    def _on_peer_sample(self, sample: zenoh.Sample) -> None:
        # A sender's pose, hull or status: only its newest one matters, so a waiting older one is replaced.
        self._take(sample, coalesce=True)

    def _on_room_sample(self, sample: zenoh.Sample) -> None:
        self._take(sample, coalesce=False)

    def _take(self, sample: zenoh.Sample, coalesce: bool) -> None:
        if str(sample.key_expr) == self._own_pose_key:
            return  # our own poses come back through our own subscriber
        self.inbox.take(sample, coalesce)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self.inbox.take_alive(sample)

    # --- the links ------------------------------------------------------------------------------
    def isolated(self) -> bool:
        """True while this session, which had a router, has neither a router nor a direct peer.

        Then every other token's DELETE is this session's own loss, not the peers' (any thread).
        """
        if self.session.info.routers_zid():
            self._had_router = True
            return False
        return self._had_router and not self.session.info.peers_zid()

    # --- publishing (any thread) -------------------------------------------------------------
    def put_pose(self, pose: Pose) -> None:
        self.pose_pub.put(pose.encode())

    def put_status(self, status: Status) -> None:
        self.status_pub.put(status.encode())

    def put_hull(self, hull: Hull) -> None:
        self.hull_pub.put(hull.encode())

    def set_leader(self, leading: bool) -> None:
        """Declare the leader's publishers (with a cache for late joiners) or drop them."""
        if leading and self._leader_pubs is None:
            self._leader_pubs = tuple(
                zext.declare_advanced_publisher(self.session, key, cache=zext.CacheConfig(max_samples=1),
                                                publisher_detection=True)
                for key in (key_seats(self.room), key_intersection(self.room)))
        elif not leading and self._leader_pubs is not None:
            for pub in self._leader_pubs:
                pub.undeclare()
            self._leader_pubs = None

    def put_seats(self, seats: Seats) -> None:
        if self._leader_pubs is not None:
            self._leader_pubs[0].put(seats.encode())

    def put_intersection(self, inter: Intersection) -> None:
        if self._leader_pubs is not None:
            self._leader_pubs[1].put(inter.encode())

    def close(self) -> None:
        self.set_leader(False)
        for sub in self._subs:
            sub.undeclare()
        self.hull_pub.undeclare()
        self.status_pub.undeclare()
        self.pose_pub.undeclare()
        self.token.undeclare()


class CoordinationLoop(threading.Thread):
    """The coordination thread: inbox → decode → `CoordinationCore.step` → publish; see the module docstring."""

    def __init__(self, net: PeerNetwork, mode: str, *, keep_avatars: bool = True,
                 keep_events: bool | None = None, t_open: float | None = None, seating: str = "edges") -> None:
        """`keep_avatars`: a record per avatar (for --stats-json); `keep_events`: every leader, seats,
        intersection and liveliness event rather than the newest EVENTS_KEPT (default: as keep_avatars);
        `seating`: how this peer seats the room when it leads (peer/leader.py: "edges" or "paper").
        """
        super().__init__(name=f"coordination-{net.peer_id}", daemon=True)
        self.net = net
        self.peer_id = net.peer_id
        self.mode = mode
        self.inbox = net.inbox
        self.core = CoordinationCore(net.peer_id, mode, seating=seating,
                                     t_open=time.time() if t_open is None else t_open,
                                     keep_avatars=keep_avatars, keep_events=keep_events)
        # The core's state and measurements (bench/bench_network.py and the tests read them).
        self.coord = self.core.coord
        self.stats = self.core.stats
        # Held by the coordination thread while it steps the core (one event or one tick at a
        # time), so summary() from another thread reads the dicts and counters between changes.
        self._lock = threading.Lock()
        self._halt = threading.Event()

    # --- the frame loop's side -------------------------------------------------------------
    def set_local(self, local: LocalState) -> None:
        """The frame loop's newest state; replaces one the coordination thread has not taken yet."""
        self.inbox.put_local(local)

    @property
    def shared_frame(self) -> Snapshot:
        return self.core.snapshot

    @property
    def avatars(self):
        return self.core.snapshot.avatars

    def stop(self) -> None:
        self._halt.set()
        self.inbox.stop()

    # --- the thread ------------------------------------------------------------------------
    def run(self) -> None:
        while not self._halt.is_set():
            timeout = max(0.0, self.core.status_due - time.time())
            local, events = self.inbox.drain(min(timeout, 0.1))
            if local is not None:
                self._step(LocalChanged(local, time.time()))
            # Everything already waiting is handled before the (rarer) leader and status work.
            for entry in events:
                event = self._event(entry)
                if event is not None:
                    self._step(event)
            counts = self.inbox.counts()
            # Asking the session about its links is a Zenoh call: only while a DELETE waits to be told apart.
            lost = self.core.watching_link and self.net.isolated()
            self._step(Tick(time.time(), link_lost=lost, inbox_coalesced=counts["coalesced"],
                            inbox_dropped=counts["dropped"], rejections_dropped=counts["rejections_dropped"]))

    @staticmethod
    def _event(entry: list):
        """An inbox entry as the core's event; raw bytes are decoded and validated here."""
        kind, key, payload, t_recv, _ = entry
        if kind == "raw":
            try:
                msg = decode_for_key(key, payload)
            except ProtocolError as exc:
                return Rejected(key, str(exc), 1, t_recv)
            return MessageIn(msg, t_recv, time.time())
        if kind == "alive":
            return PeerSeen(key, payload, t_recv)
        if kind == "rejected":
            reason, count = payload
            return Rejected(key, reason, count, t_recv)
        return None

    def _step(self, event) -> None:
        with self._lock:
            out = self.core.step(event)
        for item in out:
            if isinstance(item, Hull):
                self.net.put_hull(item)
            elif isinstance(item, Seats):
                self.net.put_seats(item)
            elif isinstance(item, Intersection):
                self.net.put_intersection(item)
            elif isinstance(item, Status):
                self.net.put_status(item)
            elif isinstance(item, Lead):
                self.net.set_leader(item.leading)
            elif isinstance(item, Notice):
                log.warning("%s", item.text)

    # --- snapshots for the frame loop ----------------------------------------------------------
    def intersection_in_table(self) -> np.ndarray:
        """The accepted intersection in this peer's table frame (x, z), or (0,2)."""
        return self.core.intersection_in_table()

    def summary(self) -> dict:
        """Everything measured, read between two of the coordination thread's changes.

        Called from another thread, also while the coordination thread still runs (a join that
        timed out). It waits SUMMARY_WAIT_S for the thread to finish its current event or tick;
        a thread that holds its state longer is stuck in a call and changes nothing, so the
        summary is then read as it stands and says so (`consistent: false`).
        """
        got = self._lock.acquire(timeout=SUMMARY_WAIT_S)
        try:
            if not got:
                log.warning("%s: the coordination thread did not finish its work in %.0f s; summarising "
                            "its state as it stands", self.peer_id, SUMMARY_WAIT_S)
            return {**self.core.summary(), "consistent": got}
        finally:
            if got:
                self._lock.release()
