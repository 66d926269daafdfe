"""The Zenoh side of one peer and its coordination thread (paper: the "coordination thread").

`PeerNetwork` declares everything PROTOCOL.md gives a peer: its liveliness token, a
publisher per topic, and subscribers for the others. Its callbacks run on Zenoh's threads
and only decode, validate and hand the result to one queue.

`Coordination thread` (`CoordinationLoop`) is the owner of all network state: it drains
that queue, keeps the live set and the leader (peer/leader.py), turns other users' poses
into avatars at once (so pose latency does not depend on how long this peer's SLAM takes
for a frame), republishes the hull when the seat changes, does the leader's work and
sends Status at 1 Hz. The frame loop talks to it through the same queue (`set_local`)
and reads its results as immutable snapshots (`shared_frame`, `avatars`).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field

import numpy as np
import zenoh
import zenoh.ext as zext

from peer.avatars import Avatar, AvatarMapper, percentiles_ms
from peer.leader import Coordination
from shared.geometry import hull_from_shared, hull_to_shared, seat_angle
from shared.protocol import (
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

# A new peer waits this long for the others' liveliness tokens and the leader's history
# before it acts as leader itself, so a joiner with the smallest id adopts the seats that
# already exist instead of publishing its own lonely assignment first.
SETTLE_S = 0.3
STATUS_PERIOD_S = 1.0
REJECT_LOG_PERIOD_S = 60.0
MAX_SAMPLES = 100_000  # latency / interval samples kept per sender


@dataclass(frozen=True)
class SharedFrame:
    """What the frame loop needs to express its camera in P': seat, n, θ (published atomically)."""

    seat: int | None
    n: int
    theta: float
    leader: str | None


@dataclass(frozen=True)
class LocalState:
    """The frame loop's latest plane and tracking state, handed to the coordination thread."""

    T_SP: np.ndarray | None
    hull_xz: np.ndarray  # (M,2) table frame
    hull_inliers: int
    hull_rms: float
    hull_version: int  # bumped by the frame loop whenever the hull or T_SP changed
    state: str
    fps: float
    scaled: bool
    scale: float | None


@dataclass
class NetStats:
    """Everything the coordination thread measured, for --stats-json and the tests."""

    t_open: float = 0.0  # when the session was open (the late-joiner clock starts here)
    # Bounded: a peer runs for hours; the newest samples are the ones worth a percentile.
    latency_s: dict[str, deque] = field(default_factory=lambda: defaultdict(lambda: deque(maxlen=MAX_SAMPLES)))
    interval_s: dict[str, deque] = field(default_factory=lambda: defaultdict(lambda: deque(maxlen=MAX_SAMPLES)))
    avatars: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    rejected: int = 0
    rejected_by_sender: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    poses_received: int = 0
    hulls_published: int = 0
    last_recv: dict[str, float] = field(default_factory=dict)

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
            "events": self.events,
            "avatars": self.avatars,
        }


class PeerNetwork:
    """Declarations of one peer on one Zenoh session; callbacks decode and enqueue, nothing more."""

    def __init__(self, session: zenoh.Session, room: str, peer_id: str, events: queue.SimpleQueue) -> None:
        self.session = session
        self.room = room
        self.peer_id = peer_id
        self.events = events
        self._leader_pubs: tuple | None = None
        self._own_pose_key = key_pose(room, peer_id)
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
            session.declare_subscriber(key_peer_all(room, "pose"), self._on_sample),
            session.declare_subscriber(key_peer_all(room, "status"), self._on_sample),
            zext.declare_advanced_subscriber(session, key_peer_all(room, "hull"), self._on_sample,
                                             history=every_peer),
            zext.declare_advanced_subscriber(session, key_seats(room), self._on_sample, history=history),
            zext.declare_advanced_subscriber(session, key_intersection(room), self._on_sample, history=history),
        ]

    # --- callbacks (Zenoh threads) -----------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = time.time()
        key = str(sample.key_expr)
        if key == self._own_pose_key:
            return  # our own poses come back through our own subscriber
        try:
            msg = decode_for_key(key, sample.payload.to_bytes())
        except ProtocolError as exc:
            self.events.put(("rejected", key, str(exc), now))
            return
        self.events.put(("msg", key, msg, now))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        now = time.time()
        key = str(sample.key_expr)
        try:
            peer = parse_key(key).peer
        except ProtocolError as exc:
            self.events.put(("rejected", key, str(exc), now))
            return
        self.events.put(("alive", peer, sample.kind == zenoh.SampleKind.PUT, now))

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
                 t_open: float | None = None) -> None:
        super().__init__(name=f"coordination-{net.peer_id}", daemon=True)
        self.net = net
        self.peer_id = net.peer_id
        self.mode = mode
        self.keep_avatars = keep_avatars
        self.events = net.events
        self.coord = Coordination(net.peer_id, mode)
        self.stats = NetStats(t_open=time.time() if t_open is None else t_open)
        self.shared_frame = SharedFrame(seat=None, n=0, theta=0.0, leader=net.peer_id)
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

    # --- the frame loop's side -------------------------------------------------------------
    def set_local(self, local: LocalState) -> None:
        self.events.put(("local", None, local, time.time()))

    def stop(self) -> None:
        self._halt.set()
        self.events.put(("stop", None, None, time.time()))

    # --- the thread ------------------------------------------------------------------------
    def run(self) -> None:
        while not self._halt.is_set():
            timeout = max(0.0, self._last_status + STATUS_PERIOD_S - time.time())
            try:
                event = self.events.get(timeout=min(timeout, 0.1))
            except queue.Empty:
                event = None
            if event is not None:
                self._handle(event)
                # Drain what is already queued before the (rarer) leader and status work.
                while True:
                    try:
                        self._handle(self.events.get_nowait())
                    except queue.Empty:
                        break
            self._tick(time.time())

    def _handle(self, event) -> None:
        kind, key, payload, t_recv = event
        if kind == "msg":
            self._on_message(payload, t_recv)
        elif kind == "alive":
            self._on_alive(key, payload, t_recv)
        elif kind == "rejected":
            self._on_rejected(key, payload, t_recv)
        elif kind == "local":
            self.local = payload

    def _on_message(self, msg, t_recv: float) -> None:
        if isinstance(msg, Pose):
            if msg.peer != self.peer_id:
                self._on_pose(msg, t_recv)
        elif isinstance(msg, Hull):
            # A hull may arrive (history) before its sender's liveliness token; the leader only
            # intersects the hulls of live peers, so keep it either way.
            if msg.peer != self.peer_id:
                self.coord.set_hull(msg.peer, np.asarray(msg.pts, dtype=float), msg.theta, msg.scaled, msg.seq)
                self.stats.events.append({"t": t_recv, "kind": "hull", "peer": msg.peer, "seq": msg.seq})
        elif isinstance(msg, Seats):
            if self.coord.accept_seats(msg):
                self.stats.events.append({"t": t_recv, "kind": "seats", "leader": msg.leader,
                                          "epoch": msg.epoch, "n": msg.n, "seats": dict(msg.seats)})
                self._update_shared_frame()
        elif isinstance(msg, Intersection):
            if self.coord.accept_intersection(msg):
                self._log_intersection(msg, t_recv)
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
        key = (local.hull_version, self.shared_frame.theta)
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

    def _on_rejected(self, key: str, reason: str, t_recv: float) -> None:
        self.stats.rejected += 1
        try:
            sender = parse_key(key).peer or key
        except ProtocolError:
            sender = key
        self.stats.rejected_by_sender[sender] += 1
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
        self.shared_frame = SharedFrame(seat=seat, n=n, theta=theta, leader=self.coord.leader)

    # --- periodic work ---------------------------------------------------------------------
    def _tick(self, now: float) -> None:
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
        if now - self._last_status >= STATUS_PERIOD_S:
            self._last_status = now
            local = self.local
            self.net.put_status(Status(
                peer=self.peer_id, t=now, state=local.state if local else "init",
                fps=float(local.fps) if local and math.isfinite(local.fps) else 0.0,
                scaled=bool(local.scaled) if local else False, scale=local.scale if local else None,
                leader=self.coord.leader, rejected=self.stats.rejected))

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
                    theta=float(theta))
        self.net.put_hull(hull)
        self.coord.set_hull(self.peer_id, pts, theta, bool(local.scaled), hull.seq)
        self._published_hull = key
        self.stats.hulls_published += 1

    # --- snapshots for the frame loop ----------------------------------------------------------
    def intersection_in_table(self) -> np.ndarray:
        """The accepted intersection in this peer's table frame (x, z), or (0,2)."""
        inter = self.coord.intersection
        if inter is None or len(inter.pts) < 3:
            return np.zeros((0, 2))
        return hull_from_shared(np.asarray(inter.pts, dtype=float), self.shared_frame.theta)

    def summary(self) -> dict:
        inter = self.coord.intersection
        return {
            **self.stats.summary(),
            "leader": self.coord.leader,
            "live": sorted(self.coord.live),
            "seat": self.shared_frame.seat,
            "n": self.shared_frame.n,
            "theta": self.shared_frame.theta,
            "seats": dict(self.coord.seats),
            "intersection": None if inter is None else {
                "leader": inter.leader, "epoch": inter.epoch, "members": list(inter.members),
                "pts": [list(p) for p in inter.pts], "area": inter.area},
        }
