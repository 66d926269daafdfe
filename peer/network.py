"""The Zenoh side of one peer and its coordination thread (paper: the "coordination thread").

`PeerNetwork` declares everything PROTOCOL.md gives a peer: its liveliness token, a
publisher per topic, and subscribers for the others. Its callbacks run on Zenoh's threads
and only check a payload's size and hand the raw bytes to one bounded `EventInbox`
(validating a 4096-point hull is milliseconds of Python that would stall Zenoh's thread).

`Coordination thread` (`CoordinationLoop`) is the owner of all network state: it drains
that inbox, decodes and validates what it takes, keeps the live set and the leader
(peer/leader.py), turns other users' poses into avatars at once (so pose latency does not
depend on how long this peer's SLAM takes for a frame), republishes the hull when the seat
changes, does the leader's work and sends Status at 1 Hz and whenever the frame loop's
`reason` changes. The frame loop hands it its state through the same inbox (`set_local`,
one slot: the newest replaces the previous) and reads its results as immutable snapshots
(`shared_frame` — seat, n, θ, leader and intersection together — and `avatars`).

Behind a router (devices are Zenoh clients) a dead router and dead peers look the same:
every token gets a DELETE. So a DELETE that arrives while this session has lost its only
router is held, not acted on: the peers keep their seats, the leader stays the leader,
and once the session has reconnected (zenoh retries by itself; the tokens and subscribers
come back with it) a held peer whose token has not come back within RECONCILE_S is let go.
A client's own token comes back to it through the router, so its DELETE says the same: our
link is gone. Every DELETE waits GONE_GRACE_S before it is told apart, because it can arrive
before the session's own view of its links has changed.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections import OrderedDict, defaultdict, deque
from dataclasses import dataclass, field

import numpy as np
import zenoh
import zenoh.ext as zext

from coplanar.peer.avatars import Avatar, AvatarMapper, percentiles_ms
from coplanar.peer.leader import Coordination
from coplanar.shared.geometry import hull_from_shared, hull_to_shared, seat_angle
from coplanar.shared.protocol import (
    MAX_BYTES,
    MESSAGE_CLASSES,
    Hull,
    Intersection,
    Pose,
    ProtocolError,
    Seats,
    Status,
    check_reason,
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

# A new peer waits this long for the others' liveliness tokens and the leader's history
# before it acts as leader itself, so a joiner with the smallest id adopts the seats that
# already exist instead of publishing its own lonely assignment first.
SETTLE_S = 0.3
# After a lost router link is back: how long a held peer's token may take to reappear before
# that peer counts as gone (tokens came back within 0.1 s of reconnecting on loopback).
RECONCILE_S = 2.0
# A DELETE can reach the coordination thread before zenoh has dropped the lost router from
# its session info, so a DELETE waits this long before it is told apart (peer gone, or our link).
GONE_GRACE_S = 0.1
STATUS_PERIOD_S = 1.0
REJECT_LOG_PERIOD_S = 60.0
MAX_SAMPLES = 100_000  # latency / interval samples kept per sender
# Without --stats-json only the newest events are kept (summary() shows them): a peer runs for hours.
EVENTS_KEPT = 1000
# What may wait for the coordination thread besides liveliness changes (which always get in).
# A flood beyond it is dropped and counted, never queued without end.
INBOX_MAX_BYTES = 64 * 1024 * 1024
INBOX_MAX_ENTRIES = 50_000
# Bytes of Python objects a waiting event holds besides its payload (tuple, key string, dict node).
ENTRY_OVERHEAD = 256
DROP_LOG_PERIOD_S = 60.0
# summary() waits this long for the coordination thread to finish the event it is handling.
SUMMARY_WAIT_S = 5.0

_LIMIT_BY_TOPIC = {topic: MAX_BYTES[cls.TYPE] for topic, cls in MESSAGE_CLASSES.items()}


@dataclass(frozen=True)
class SharedFrame:
    """The frame of this peer's shared table: seat, n, θ, leader and the accepted intersection.

    Published as one object (one reference swap), so a reader that takes `shared_frame` once
    gets an intersection and the θ that goes with it, never one from before a change and one
    from after.
    """

    seat: int | None
    n: int
    theta: float
    leader: str | None
    intersection: Intersection | None = None


@dataclass(frozen=True)
class LocalState:
    """The frame loop's latest plane and tracking state, handed to the coordination thread.

    `reason`/`detail`: why this peer is (not yet) metric and on its table, for its Status
    (PROTOCOL.md: a code matching [a-z0-9_]{1,32} and a sentence of at most 200 characters).
    """

    T_SP: np.ndarray | None
    hull_xz: np.ndarray  # (M,2) table frame
    hull_inliers: int
    hull_rms: float
    hull_version: int  # bumped whenever the hull or T_SP changed (keys the hull's republish)
    state: str
    fps: float
    scaled: bool
    scale: float | None
    reason: str | None = None
    detail: str | None = None
    table: str | None = None  # what hull_xz is (Hull.table: "rectangle", "points", "unknown")
    # The version of T_SP alone (the plane's frame), bumped when T_SP changed but not when only the
    # hull grew: avatars are re-mapped on it. None: not told apart, hull_version stands for both.
    frame_version: int | None = None

    def __post_init__(self) -> None:
        if self.reason is not None:
            check_reason(self.reason)
        if self.detail is not None and not isinstance(self.detail, str):
            raise ValueError(f"status detail must be a sentence (a string), not {type(self.detail).__name__}")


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


@dataclass
class NetStats:
    """Everything the coordination thread measured, for --stats-json and the tests."""

    t_open: float = 0.0  # when the session was open (the late-joiner clock starts here)
    # Bounded: a peer runs for hours; the newest samples are the ones worth a percentile.
    latency_s: dict[str, deque] = field(default_factory=lambda: defaultdict(lambda: deque(maxlen=MAX_SAMPLES)))
    interval_s: dict[str, deque] = field(default_factory=lambda: defaultdict(lambda: deque(maxlen=MAX_SAMPLES)))
    avatars: list[dict] = field(default_factory=list)
    events: list[dict] | deque = field(default_factory=lambda: deque(maxlen=EVENTS_KEPT))
    rejected: int = 0
    rejected_by_sender: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    poses_received: int = 0
    hulls_published: int = 0
    last_recv: dict[str, float] = field(default_factory=dict)
    inbox_coalesced: int = 0  # network messages replaced, still waiting, by a newer one of their sender
    inbox_dropped: int = 0  # network messages dropped because the inbox was full
    rejections_dropped: int = 0  # of `rejected`: refused while the inbox was full (sender unknown)

    def summary(self) -> dict:
        return {
            "t_open": self.t_open,
            "latency_ms": {p: percentiles_ms(list(v)) for p, v in self.latency_s.items()},
            "latency_ms_all": percentiles_ms([x for v in self.latency_s.values() for x in v]),
            "interval_ms": {p: percentiles_ms(list(v)) for p, v in self.interval_s.items()},
            "rejected": self.rejected,
            "rejected_by_sender": dict(self.rejected_by_sender),
            "poses_received": self.poses_received,
            "hulls_published": self.hulls_published,
            "inbox_coalesced": self.inbox_coalesced,
            "inbox_dropped": self.inbox_dropped,
            "events": list(self.events),
            "avatars": self.avatars,
        }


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
    """Owner of the network state: drains the event queue; see the module docstring."""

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
        self.keep_avatars = keep_avatars
        self.inbox = net.inbox
        self.coord = Coordination(net.peer_id, mode, seating)
        self.stats = NetStats(t_open=time.time() if t_open is None else t_open)
        if keep_avatars if keep_events is None else keep_events:
            self.stats.events = []
        self.shared_frame = SharedFrame(seat=None, n=0, theta=0.0, leader=net.peer_id)
        # Held by the coordination thread while it changes its state (one event or one tick at a
        # time), so summary() from another thread reads the dicts and counters between changes.
        self._lock = threading.Lock()
        self._sent_reason: str | None = None
        self._dropped_logged = 0.0
        self._dropped_seen = 0
        self.avatars: dict[str, Avatar] = {}
        self.local: LocalState | None = None
        self._published_hull: tuple[int, float] | None = None  # (hull_version, theta) last sent
        self._hull_seq = 0
        self._halt = threading.Event()
        self._reject_logged: dict[str, float] = {}
        self._last_status = 0.0
        self._leading = False
        self._last_pose_seq: dict[str, int] = {}
        self._mapper: AvatarMapper | None = None
        self._mapper_key: tuple | None = None
        self._held: set[str] = set()  # peers whose DELETE came while this session had lost its router
        self._pending_gone: dict[str, float] = {}  # peer -> monotonic time of a DELETE not yet told apart
        self._own_gone = False  # our own token was deleted: our link to the router is gone
        self._relinked_at: float | None = None  # when the router was back, while peers are held

    # --- the frame loop's side -------------------------------------------------------------
    def set_local(self, local: LocalState) -> None:
        """The frame loop's newest state; replaces one the coordination thread has not taken yet."""
        self.inbox.put_local(local)

    def stop(self) -> None:
        self._halt.set()
        self.inbox.stop()

    # --- the thread ------------------------------------------------------------------------
    def run(self) -> None:
        while not self._halt.is_set():
            timeout = max(0.0, self._last_status + STATUS_PERIOD_S - time.time())
            local, events = self.inbox.drain(min(timeout, 0.1))
            if local is not None:
                with self._lock:
                    self._take_local(local)
            # Everything already waiting is handled before the (rarer) leader and status work.
            for event in events:
                with self._lock:
                    self._handle(event)
            with self._lock:
                self._tick(time.time())

    def _take_local(self, local: LocalState) -> None:
        self.local = local
        if local.reason != self._sent_reason:
            self._publish_status(time.time())  # a new reason is news now, not at the next tick

    def _handle(self, event: list) -> None:
        kind, key, payload, t_recv, _ = event
        if kind == "raw":
            try:
                msg = decode_for_key(key, payload)
            except ProtocolError as exc:
                self._on_rejected(key, str(exc), t_recv)
                return
            self._on_message(msg, t_recv)
        elif kind == "alive":
            self._on_alive(key, payload, t_recv)
        elif kind == "rejected":
            reason, count = payload
            self._on_rejected(key, reason, t_recv, count)

    def _on_message(self, msg, t_recv: float) -> None:
        if isinstance(msg, Pose):
            if msg.peer != self.peer_id:
                self._on_pose(msg, t_recv)
        elif isinstance(msg, Hull):
            # A hull may arrive (history) before its sender's liveliness token; the leader only
            # intersects the hulls of live peers, so keep it either way.
            if msg.peer != self.peer_id:
                self.coord.set_hull(msg.peer, np.asarray(msg.pts, dtype=float), msg.theta, msg.scaled, msg.seq,
                                    table=msg.table)
                self.stats.events.append({"t": t_recv, "kind": "hull", "peer": msg.peer, "seq": msg.seq})
        elif isinstance(msg, Seats):
            if self.coord.accept_seats(msg):
                self.stats.events.append({"t": t_recv, "kind": "seats", "leader": msg.leader,
                                          "epoch": msg.epoch, "n": msg.n, "seats": dict(msg.seats)})
                self._update_shared_frame()
        elif isinstance(msg, Intersection):
            if self.coord.accept_intersection(msg):
                self._log_intersection(msg, t_recv)
                self._update_shared_frame()
        # Status messages carry nothing this peer acts on; the recorder and tools read them.

    def _on_pose(self, msg: Pose, t_recv: float) -> None:
        self.stats.poses_received += 1
        prev = self.stats.last_recv.get(msg.peer)
        self.stats.last_recv[msg.peer] = t_recv
        last_seq = self._last_pose_seq.get(msg.peer)
        self._last_pose_seq[msg.peer] = msg.seq
        if prev is not None and last_seq is not None and msg.seq == last_seq + 1:
            self.stats.interval_s[msg.peer].append(t_recv - prev)
        local = self.local
        if msg.state != "ok" or msg.peer not in self.coord.live or local is None or local.T_SP is None:
            return
        frame = local.hull_version if local.frame_version is None else local.frame_version
        key = (frame, self.shared_frame.theta)
        if self._mapper_key != key:
            self._mapper = AvatarMapper(local.T_SP, self.shared_frame.theta)
            self._mapper_key = key
        theta_sender = self.coord.theta_of(msg.peer, msg.theta)
        avatar = self._mapper(msg, t_recv, theta_sender)
        now = time.time()
        self.stats.latency_s[msg.peer].append(now - msg.t)
        avatars = dict(self.avatars)
        avatars[msg.peer] = avatar
        self.avatars = avatars  # one reference swap: the frame loop reads a consistent dict
        if self.keep_avatars:
            self.stats.avatars.append({"peer": msg.peer, "t_sent": msg.t, "t_cb": t_recv, "t_recv": now, "seq": msg.seq,
                                       "theta": self.shared_frame.theta, "theta_sender": theta_sender,
                                       "T_SC": avatar.T_SC.tolist()})

    def _on_alive(self, peer: str, alive: bool, t_recv: float) -> None:
        if peer == self.peer_id:
            # This peer is live by definition; its own token's DELETE only says its link is gone.
            self._own_gone = not alive
            if not alive:
                return
        elif alive:
            self._held.discard(peer)
            self._pending_gone.pop(peer, None)
        elif peer in self.coord.live:
            self._pending_gone.setdefault(peer, time.monotonic())
            return
        self._apply_alive(peer, alive, t_recv)

    def _link_lost(self) -> bool:
        return self._own_gone or self.net.isolated()

    def _settle_gone(self, now: float) -> None:
        """DELETEs older than GONE_GRACE_S: held while our link is lost, else the peer is gone."""
        due = [p for p, t in self._pending_gone.items() if time.monotonic() - t >= GONE_GRACE_S]
        if not due:
            return
        lost = self._link_lost()
        for peer in sorted(due):
            del self._pending_gone[peer]
            if lost:
                # Our own link is gone, not the peer: keep its seat and the leader until the router is back.
                if not self._held:
                    log.warning("%s: lost the router; keeping the room as it was until it is back", self.peer_id)
                self._held.add(peer)
                self.stats.events.append({"t": now, "kind": "held", "peer": peer})
            else:
                self._apply_alive(peer, False, now)

    def _apply_alive(self, peer: str, alive: bool, t_recv: float) -> None:
        live = set(self.coord.live)
        if alive:
            live.add(peer)
        else:
            live.discard(peer)
            self.coord.forget(peer)
            self.avatars = {p: a for p, a in self.avatars.items() if p != peer}
        if self.coord.set_live(live):
            self.stats.events.append({"t": t_recv, "kind": "leader", "leader": self.coord.leader})
            seats, inter = self.coord.adopt_pending()
            if seats is not None:
                self.stats.events.append({"t": t_recv, "kind": "seats", "leader": seats.leader,
                                          "epoch": seats.epoch, "n": seats.n, "seats": dict(seats.seats)})
            if inter is not None:
                self._log_intersection(inter, t_recv)
        self.stats.events.append({"t": t_recv, "kind": "alive" if alive else "gone", "peer": peer})
        self._update_shared_frame()

    def _on_rejected(self, key: str, reason: str, t_recv: float, count: int = 1) -> None:
        self.stats.rejected += count
        try:
            sender = parse_key(key).peer or key
        except ProtocolError:
            sender = key
        self.stats.rejected_by_sender[sender] += count
        last = self._reject_logged.get(sender)
        if last is None or t_recv - last >= REJECT_LOG_PERIOD_S:
            self._reject_logged[sender] = t_recv
            log.warning("rejected a message on %s: %s (further rejections from %s are counted, "
                        "logged again in a minute)", key, reason, sender)

    def _log_intersection(self, msg: Intersection, t_recv: float) -> None:
        self.stats.events.append({"t": t_recv, "kind": "intersection", "leader": msg.leader, "epoch": msg.epoch,
                                  "members": list(msg.members), "area": msg.area,
                                  "pts": [list(p) for p in msg.pts]})

    def _update_shared_frame(self) -> None:
        seat = self.coord.seat_of(self.peer_id)
        n = self.coord.n()
        theta = seat_angle(seat, n, self.mode) if seat is not None and n > 0 else 0.0
        self.shared_frame = SharedFrame(seat=seat, n=n, theta=theta, leader=self.coord.leader,
                                        intersection=self.coord.intersection)

    # --- periodic work ---------------------------------------------------------------------
    def _reconcile_held(self, now: float) -> None:
        """Let go of held peers whose tokens did not come back within RECONCILE_S of the router's return."""
        if self._link_lost():
            self._relinked_at = None
            return
        if self._relinked_at is None:
            self._relinked_at = now
            log.warning("%s: the router is back; waiting %.0f s for %s to reappear", self.peer_id, RECONCILE_S,
                        ", ".join(sorted(self._held)))
        elif now - self._relinked_at >= RECONCILE_S:
            gone, self._held, self._relinked_at = sorted(self._held), set(), None
            for peer in gone:
                self._apply_alive(peer, False, now)

    def _tick(self, now: float) -> None:
        if self._pending_gone:
            self._settle_gone(now)
        if self._held:
            self._reconcile_held(now)
        self._count_inbox_losses(now)
        self._publish_hull_if_needed(now)
        settled = now - self.stats.t_open >= SETTLE_S
        leading = settled and self.coord.is_leader
        if leading != self._leading:
            self.net.set_leader(leading)
            self._leading = leading
        if leading:
            seats = self.coord.leader_seats(now)
            if seats is not None:
                self.net.put_seats(seats)
                self.stats.events.append({"t": now, "kind": "seats", "leader": seats.leader, "epoch": seats.epoch,
                                          "n": seats.n, "seats": dict(seats.seats)})
                self._update_shared_frame()
                self._publish_hull_if_needed(now)
            inter = self.coord.leader_intersection(now)
            if inter is not None:
                self.net.put_intersection(inter)
                self._log_intersection(inter, now)
                self._update_shared_frame()
        if now - self._last_status >= STATUS_PERIOD_S:
            self._publish_status(now)

    def _publish_status(self, now: float) -> None:
        self._last_status = now
        local = self.local
        self._sent_reason = local.reason if local else None
        self.net.put_status(Status(
            peer=self.peer_id, t=now, state=local.state if local else "init",
            fps=float(local.fps) if local and math.isfinite(local.fps) else 0.0,
            scaled=bool(local.scaled) if local else False, scale=local.scale if local else None,
            leader=self.coord.leader, rejected=self.stats.rejected,
            reason=local.reason if local else None, detail=local.detail if local else None))

    def _count_inbox_losses(self, now: float) -> None:
        counts = self.inbox.counts()
        self.stats.inbox_coalesced = counts["coalesced"]
        # A rejection that found the inbox full is still a rejection; its sender is not known.
        unseen = counts["rejections_dropped"] - self.stats.rejections_dropped
        if unseen:
            self.stats.rejected += unseen
            self.stats.rejections_dropped = counts["rejections_dropped"]
        dropped = counts["dropped"]
        if dropped > self._dropped_seen and now - self._dropped_logged >= DROP_LOG_PERIOD_S:
            self._dropped_logged = now
            log.warning("%s: the network inbox was full (%d MiB / %d events waiting): dropped %d messages so far "
                        "(logged again in a minute)", self.peer_id, self.inbox.max_bytes >> 20,
                        self.inbox.max_entries, dropped)
        self._dropped_seen = dropped
        self.stats.inbox_dropped = dropped

    def _publish_hull_if_needed(self, now: float) -> None:
        """Send the hull in the current P' when it changed or when the seat (θ) changed."""
        local = self.local
        if local is None or local.T_SP is None or len(local.hull_xz) < 3:
            return
        theta = self.shared_frame.theta
        key = (local.hull_version, theta)
        if self._published_hull == key:
            return
        pts = hull_to_shared(local.hull_xz, theta)
        self._hull_seq += 1
        hull = Hull(peer=self.peer_id, seq=self._hull_seq, t=now, pts=tuple((float(x), float(z)) for x, z in pts),
                    inliers=int(local.hull_inliers), rms=float(local.hull_rms), scaled=bool(local.scaled),
                    theta=float(theta), table=local.table)
        self.net.put_hull(hull)
        self.coord.set_hull(self.peer_id, pts, theta, bool(local.scaled), hull.seq, table=local.table)
        self._published_hull = key
        self.stats.hulls_published += 1

    # --- snapshots for the frame loop ----------------------------------------------------------
    def intersection_in_table(self) -> np.ndarray:
        """The accepted intersection in this peer's table frame (x, z), or (0,2)."""
        sf = self.shared_frame  # one snapshot: the intersection and the θ it is re-expressed with
        inter = sf.intersection
        if inter is None or len(inter.pts) < 3:
            return np.zeros((0, 2))
        return hull_from_shared(np.asarray(inter.pts, dtype=float), sf.theta)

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
            sf = self.shared_frame
            inter = sf.intersection
            return {
                **self.stats.summary(),
                "consistent": got,
                "leader": self.coord.leader,
                "live": sorted(self.coord.live),
                "seat": sf.seat,
                "n": sf.n,
                "theta": sf.theta,
                "seats": dict(self.coord.seats),
                "intersection": None if inter is None else {
                    "leader": inter.leader, "epoch": inter.epoch, "members": list(inter.members),
                    "pts": [list(p) for p in inter.pts], "area": inter.area},
            }
        finally:
            if got:
                self._lock.release()
