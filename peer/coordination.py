"""The coordination core: one peer's room state machine, pure (no Zenoh, no threads, no clock).

Typed events go in through `CoordinationCore.step`, which answers what to send; what the peer
believes is one immutable `Snapshot` (seat, n, θ, leader, intersection, avatars), replaced by one
reference swap whenever it changes, so a reader on another thread takes it once and gets values
that belong together.

Events (every time in them is the caller's clock, seconds since the epoch):
- `PeerSeen(peer, alive, t)`: a liveliness token came (PUT) or went (DELETE);
- `MessageIn(msg, t_recv, t)`: a decoded, validated Pose, Hull, Seats, Intersection or Status
  (`t_recv`: when the bytes arrived, `t`: now, after decoding: the pose latency's end);
- `Rejected(key, reason, count, t)`: messages refused before or while decoding;
- `LocalChanged(local, t)`: the frame loop's newest `LocalState`;
- `OwnHull(hull)`: a Hull this peer published (the core records those it makes itself; a replay
  feeds a recorded leader's own);
- `Tick(now, link_lost, …)`: time passed (settling, DELETEs told apart, held peers let go, the
  leader's work, Status at 1 Hz); `link_lost`: the session says it has lost its router, and the
  inbox's loss counters.
What `step` returns, in order: protocol messages to publish (Hull, Seats, Intersection, Status),
`Lead(leading)` (declare or drop the leader's publishers) and `Notice(text)` (a warning to log).

What it decides: the live set and the leader (peer/leader.py `Coordination`, which holds seats,
hulls and the leader's rules), the settle time before a newcomer leads, held peers while the router
link is lost (see below), the hull's republish when θ changes, avatars from poses (peer/avatars.py),
the Status content, and the statistics and events `--stats-json` reads (`summary`).

Behind a router (devices are Zenoh clients) a dead router and dead peers look the same: every token
gets a DELETE. So a DELETE that arrives while this session has lost its only router is held, not
acted on: the peers keep their seats, the leader stays the leader, and once the session has
reconnected (zenoh retries by itself; the tokens and subscribers come back with it) a held peer
whose token has not come back within RECONCILE_S is let go. A client's own token comes back to it
through the router, so its DELETE says the same: our link is gone. Every DELETE waits GONE_GRACE_S
before it is told apart, because it can arrive before the session's own view of its links changed.

The live peer runs this core on its coordination thread (peer/network.py `CoordinationLoop`), and
`coplanar replay --offline` runs it over a recording (recorder/offline.py), so the offline re-run
decides with the very code the leader ran.
"""

from __future__ import annotations

import math
from collections import defaultdict, deque
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from coplanar.peer.avatars import Avatar, AvatarMapper, percentiles_ms
from coplanar.peer.leader import Coordination
from coplanar.shared.geometry import hull_from_shared, hull_to_shared, seat_angle
from coplanar.shared.protocol import Hull, Intersection, Pose, ProtocolError, Seats, Status, check_reason, parse_key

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
DROP_LOG_PERIOD_S = 60.0
MAX_SAMPLES = 100_000  # latency / interval samples kept per sender
# Without --stats-json only the newest events are kept (summary() shows them): a peer runs for hours.
EVENTS_KEPT = 1000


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


# --- events --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PeerSeen:
    peer: str
    alive: bool
    t: float


@dataclass(frozen=True)
class MessageIn:
    msg: Pose | Hull | Seats | Intersection | Status
    t_recv: float
    t: float


@dataclass(frozen=True)
class Rejected:
    key: str
    reason: str
    count: int
    t: float


@dataclass(frozen=True)
class LocalChanged:
    local: LocalState
    t: float


@dataclass(frozen=True)
class OwnHull:
    hull: Hull


@dataclass(frozen=True)
class Tick:
    now: float
    link_lost: bool = False
    # The inbox's counters (peer/network.py EventInbox.counts), totals so far.
    inbox_coalesced: int = 0
    inbox_dropped: int = 0
    rejections_dropped: int = 0


Event = PeerSeen | MessageIn | Rejected | LocalChanged | OwnHull | Tick


# --- outputs besides protocol messages -----------------------------------------------------------
@dataclass(frozen=True)
class Lead:
    """Declare the leader's publishers (True) or drop them (False)."""

    leading: bool


@dataclass(frozen=True)
class Notice:
    """A warning for the operator's log."""

    text: str


Outgoing = Hull | Seats | Intersection | Status | Lead | Notice


@dataclass(frozen=True)
class Snapshot:
    """What this peer believes about its shared table, as one object.

    Published by one reference swap, so a reader that takes it once gets an intersection and the
    θ that goes with it, never one from before a change and one from after; `avatars` is a
    read-only view of a dict that is never changed once published.
    """

    seat: int | None
    n: int
    theta: float
    leader: str | None
    intersection: Intersection | None = None
    avatars: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))


@dataclass
class NetStats:
    """Everything the coordination core measured, for --stats-json and the tests."""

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


class CoordinationCore:
    """One peer's coordination state machine; see the module docstring. Not thread-safe: one
    caller steps it (the live peer's coordination thread, or the offline re-run)."""

    def __init__(self, peer_id: str, mode: str, *, seating: str = "edges", t_open: float = 0.0,
                 keep_avatars: bool = True, keep_events: bool | None = None) -> None:
        """`keep_avatars`: a record per avatar (for --stats-json); `keep_events`: every leader, seats,
        intersection and liveliness event rather than the newest EVENTS_KEPT (default: as keep_avatars);
        `seating`: how this peer seats the room when it leads (peer/leader.py: "edges" or "paper");
        `t_open`: when the session opened (the settle time counts from it)."""
        self.peer_id = peer_id
        self.mode = mode
        self.keep_avatars = keep_avatars
        self.coord = Coordination(peer_id, mode, seating)
        self.stats = NetStats(t_open=t_open)
        if keep_avatars if keep_events is None else keep_events:
            self.stats.events = []
        self.snapshot = Snapshot(seat=None, n=0, theta=0.0, leader=peer_id)
        self.local: LocalState | None = None
        self.status_due = 0.0  # when the next 1 Hz Status is due
        self._sent_reason: str | None = None
        self._dropped_logged = 0.0
        self._dropped_seen = 0
        self._published_hull: tuple[int, float] | None = None  # (hull_version, theta) last sent
        self._hull_seq = 0
        self._reject_logged: dict[str, float] = {}
        self._leading = False
        self._last_pose_seq: dict[str, int] = {}
        self._mapper: AvatarMapper | None = None
        self._mapper_key: tuple | None = None
        self._held: set[str] = set()  # peers whose DELETE came while this session had lost its router
        self._pending_gone: dict[str, float] = {}  # peer -> time of a DELETE not yet told apart
        self._own_gone = False  # our own token was deleted: our link to the router is gone
        self._link_lost = False  # the session's own view at the last Tick
        self._relinked_at: float | None = None  # when the router was back, while peers are held
        self._out: list[Outgoing] = []

    # --- the one entry -------------------------------------------------------------------------
    def step(self, event: Event) -> list[Outgoing]:
        """Apply one event; what to publish, declare and log because of it, in that order."""
        self._out = []
        if isinstance(event, MessageIn):
            self._on_message(event.msg, event.t_recv, event.t)
        elif isinstance(event, PeerSeen):
            self._on_alive(event.peer, event.alive, event.t)
        elif isinstance(event, Rejected):
            self._on_rejected(event.key, event.reason, event.t, event.count)
        elif isinstance(event, LocalChanged):
            self.local = event.local
            if event.local.reason != self._sent_reason:
                self._publish_status(event.t)  # a new reason is news now, not at the next tick
        elif isinstance(event, OwnHull):
            self._set_own_hull(event.hull)
        elif isinstance(event, Tick):
            self._tick(event)
        else:
            raise TypeError(f"not a coordination event: {type(event).__name__}")
        out, self._out = self._out, []
        return out

    @property
    def live(self) -> frozenset[str]:
        return frozenset(self.coord.live)

    @property
    def watching_link(self) -> bool:
        """Whether the next Tick's `link_lost` matters: a DELETE waits to be told apart, or peers are held."""
        return bool(self._pending_gone or self._held)

    @property
    def avatars(self) -> MappingProxyType:
        return self.snapshot.avatars

    # --- messages ------------------------------------------------------------------------------
    def _on_message(self, msg, t_recv: float, t: float) -> None:
        if isinstance(msg, Pose):
            if msg.peer != self.peer_id:
                self._on_pose(msg, t_recv, t)
        elif isinstance(msg, Hull):
            # A hull may arrive (history) before its sender's liveliness token; the leader only
            # intersects the hulls of live peers, so keep it either way.
            if msg.peer != self.peer_id:
                self.coord.set_hull(msg.peer, np.asarray(msg.pts, dtype=float), msg.theta, msg.scaled, msg.seq,
                                    table=msg.table)
                self.stats.events.append({"t": t_recv, "kind": "hull", "peer": msg.peer, "seq": msg.seq})
        elif isinstance(msg, Seats):
            if self.coord.accept_seats(msg):
                self._log_seats(msg, t_recv)
                self._update_snapshot()
        elif isinstance(msg, Intersection):
            if self.coord.accept_intersection(msg):
                self._log_intersection(msg, t_recv)
                self._update_snapshot()
        # Status messages carry nothing this peer acts on; the recorder and tools read them.

    def _on_pose(self, msg: Pose, t_recv: float, now: float) -> None:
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
        theta = self.snapshot.theta
        frame = local.hull_version if local.frame_version is None else local.frame_version
        key = (frame, theta)
        if self._mapper_key != key:
            self._mapper = AvatarMapper(local.T_SP, theta)
            self._mapper_key = key
        theta_sender = self.coord.theta_of(msg.peer, msg.theta)
        avatar = self._mapper(msg, t_recv, theta_sender)
        self.stats.latency_s[msg.peer].append(now - msg.t)
        self._set_avatars({**self.snapshot.avatars, msg.peer: avatar})
        if self.keep_avatars:
            self.stats.avatars.append({"peer": msg.peer, "t_sent": msg.t, "t_cb": t_recv, "t_recv": now, "seq": msg.seq,
                                       "theta": theta, "theta_sender": theta_sender, "T_SC": avatar.T_SC.tolist()})

    def _set_avatars(self, avatars: dict[str, Avatar]) -> None:
        s = self.snapshot
        self.snapshot = Snapshot(seat=s.seat, n=s.n, theta=s.theta, leader=s.leader, intersection=s.intersection,
                                 avatars=MappingProxyType(avatars))

    # --- liveliness ----------------------------------------------------------------------------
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
            self._pending_gone.setdefault(peer, t_recv)
            return
        self._apply_alive(peer, alive, t_recv)

    def _settle_gone(self, now: float) -> None:
        """DELETEs older than GONE_GRACE_S: held while our link is lost, else the peer is gone."""
        due = [p for p, t in self._pending_gone.items() if now - t >= GONE_GRACE_S]
        if not due:
            return
        lost = self._own_gone or self._link_lost
        for peer in sorted(due):
            del self._pending_gone[peer]
            if lost:
                # Our own link is gone, not the peer: keep its seat and the leader until the router is back.
                if not self._held:
                    self._out.append(Notice(f"{self.peer_id}: lost the router; keeping the room as it was "
                                            "until it is back"))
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
            if peer in self.snapshot.avatars:
                self._set_avatars({p: a for p, a in self.snapshot.avatars.items() if p != peer})
        if self.coord.set_live(live):
            self.stats.events.append({"t": t_recv, "kind": "leader", "leader": self.coord.leader})
            seats, inter = self.coord.adopt_pending()
            if seats is not None:
                self._log_seats(seats, t_recv)
            if inter is not None:
                self._log_intersection(inter, t_recv)
        self.stats.events.append({"t": t_recv, "kind": "alive" if alive else "gone", "peer": peer})
        self._update_snapshot()

    def _reconcile_held(self, now: float) -> None:
        """Let go of held peers whose tokens did not come back within RECONCILE_S of the router's return."""
        if self._own_gone or self._link_lost:
            self._relinked_at = None
            return
        if self._relinked_at is None:
            self._relinked_at = now
            self._out.append(Notice(f"{self.peer_id}: the router is back; waiting {RECONCILE_S:.0f} s for "
                                    f"{', '.join(sorted(self._held))} to reappear"))
        elif now - self._relinked_at >= RECONCILE_S:
            gone, self._held, self._relinked_at = sorted(self._held), set(), None
            for peer in gone:
                self._apply_alive(peer, False, now)

    # --- rejections ----------------------------------------------------------------------------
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
            self._out.append(Notice(f"rejected a message on {key}: {reason} (further rejections from {sender} "
                                    "are counted, logged again in a minute)"))

    # --- periodic work -------------------------------------------------------------------------
    def _tick(self, tick: Tick) -> None:
        now = tick.now
        self._link_lost = bool(tick.link_lost)
        if self._pending_gone:
            self._settle_gone(now)
        if self._held:
            self._reconcile_held(now)
        self._count_inbox_losses(tick)
        self._publish_hull_if_needed(now)
        settled = now - self.stats.t_open >= SETTLE_S
        leading = settled and self.coord.is_leader
        if leading != self._leading:
            self._out.append(Lead(leading))
            self._leading = leading
        if leading:
            seats = self.coord.leader_seats(now)
            if seats is not None:
                self._out.append(seats)
                self._log_seats(seats, now)
                self._update_snapshot()
                self._publish_hull_if_needed(now)
            inter = self.coord.leader_intersection(now)
            if inter is not None:
                self._out.append(inter)
                self._log_intersection(inter, now)
                self._update_snapshot()
        if now >= self.status_due:
            self._publish_status(now)

    def _count_inbox_losses(self, tick: Tick) -> None:
        self.stats.inbox_coalesced = tick.inbox_coalesced
        # A rejection that found the inbox full is still a rejection; its sender is not known.
        unseen = tick.rejections_dropped - self.stats.rejections_dropped
        if unseen > 0:
            self.stats.rejected += unseen
            self.stats.rejections_dropped = tick.rejections_dropped
        dropped = tick.inbox_dropped
        if dropped > self._dropped_seen and tick.now - self._dropped_logged >= DROP_LOG_PERIOD_S:
            self._dropped_logged = tick.now
            self._out.append(Notice(f"{self.peer_id}: the network inbox was full: dropped {dropped} messages so "
                                    "far (logged again in a minute)"))
        self._dropped_seen = dropped
        self.stats.inbox_dropped = dropped

    def _publish_status(self, now: float) -> None:
        self.status_due = now + STATUS_PERIOD_S
        local = self.local
        self._sent_reason = local.reason if local else None
        self._out.append(Status(
            peer=self.peer_id, t=now, state=local.state if local else "init",
            fps=float(local.fps) if local and math.isfinite(local.fps) else 0.0,
            scaled=bool(local.scaled) if local else False, scale=local.scale if local else None,
            leader=self.coord.leader, rejected=self.stats.rejected,
            reason=local.reason if local else None, detail=local.detail if local else None))

    def _publish_hull_if_needed(self, now: float) -> None:
        """Send the hull in the current P' when it changed or when the seat (θ) changed."""
        local = self.local
        if local is None or local.T_SP is None or len(local.hull_xz) < 3:
            return
        theta = self.snapshot.theta
        key = (local.hull_version, theta)
        if self._published_hull == key:
            return
        pts = hull_to_shared(local.hull_xz, theta)
        self._hull_seq += 1
        hull = Hull(peer=self.peer_id, seq=self._hull_seq, t=now, pts=tuple((float(x), float(z)) for x, z in pts),
                    inliers=int(local.hull_inliers), rms=float(local.hull_rms), scaled=bool(local.scaled),
                    theta=float(theta), table=local.table)
        self._out.append(hull)
        self._set_own_hull(hull)
        self._published_hull = key
        self.stats.hulls_published += 1

    def _set_own_hull(self, hull: Hull) -> None:
        self.coord.set_hull(self.peer_id, np.asarray(hull.pts, dtype=float), hull.theta, bool(hull.scaled),
                            hull.seq, table=hull.table)

    # --- the snapshot and the events log -------------------------------------------------------
    def _log_seats(self, msg: Seats, t: float) -> None:
        self.stats.events.append({"t": t, "kind": "seats", "leader": msg.leader, "epoch": msg.epoch,
                                  "n": msg.n, "seats": dict(msg.seats)})

    def _log_intersection(self, msg: Intersection, t: float) -> None:
        self.stats.events.append({"t": t, "kind": "intersection", "leader": msg.leader, "epoch": msg.epoch,
                                  "members": list(msg.members), "area": msg.area,
                                  "pts": [list(p) for p in msg.pts]})

    def _update_snapshot(self) -> None:
        seat = self.coord.seat_of(self.peer_id)
        n = self.coord.n()
        theta = seat_angle(seat, n, self.mode) if seat is not None and n > 0 else 0.0
        self.snapshot = Snapshot(seat=seat, n=n, theta=theta, leader=self.coord.leader,
                                 intersection=self.coord.intersection, avatars=self.snapshot.avatars)

    def intersection_in_table(self) -> np.ndarray:
        """The accepted intersection in this peer's table frame (x, z), or (0,2)."""
        sf = self.snapshot  # one snapshot: the intersection and the θ it is re-expressed with
        inter = sf.intersection
        if inter is None or len(inter.pts) < 3:
            return np.zeros((0, 2))
        return hull_from_shared(np.asarray(inter.pts, dtype=float), sf.theta)

    def summary(self) -> dict:
        """Everything measured and believed, as --stats-json's "network" holds it (without "consistent")."""
        sf = self.snapshot
        inter = sf.intersection
        return {
            **self.stats.summary(),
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
