"""One room as a subscriber sees it: the model behind `coplanar view` (web page and Foxglove).

`RoomModel` declares only subscribers (no liveliness token, no publisher), so it is a
third party like `coplanar record`: it works on a live room and on `coplanar replay` of a
recording alike. Its Zenoh callbacks only size-check and hand the raw bytes to the peers'
own bounded `EventInbox` (peer/network.py); its thread decodes with the protocol's
decoders, keeps the leader, seats and shared area with the peers' own `Coordination`
(peer/leader.py: the same rules a follower applies, so the page shows what the peers
hold), and after each batch of events (at most every `min_interval_s`, at least every
`max_interval_s`) publishes an immutable snapshot to its listeners. A message that does not
decode is counted against its sender and never reaches a listener.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh
import zenoh.ext as zext

from coplanar.depth_worker.images import JPEG_MAGIC, header_size
from coplanar.peer.avatars import STALE_S
from coplanar.peer.leader import Coordination
from coplanar.peer.network import ENTRY_OVERHEAD, EventInbox
from coplanar.shared.geometry import seat_angle, table_to_shared
from coplanar.shared.protocol import (
    Hull,
    Intersection,
    Pose,
    Preview,
    ProtocolError,
    Seats,
    Status,
    check_room,
    decode_for_key,
    key_alive_all,
    key_intersection,
    key_peer_all,
    key_seats,
    parse_key,
)

log = logging.getLogger("coplanar.view")

# Coordination always counts its own id as live and elects the smallest id; the view is not a
# peer, so it takes an id that sorts after every valid one ([A-Za-z0-9_-] are all below DEL) and
# is never a peer's: the leader it computes is then the peers' own.
_NOT_A_PEER = "\x7f"
TRAIL_S = 3.0  # the avatar trail on the page: this many seconds of positions
TRAIL_POINTS = 90
SAMPLES_KEPT = 600  # latency / interval samples per peer behind the card's percentiles
# The cards' percentiles are for a person to read: recomputed twice a second, not in every
# snapshot (at 8 peers and 50 snapshots a second they had been half the view's CPU, and the
# snapshots came late for it: bench_view).
CARD_STATS_EVERY_S = 0.5
GONE_KEPT_S = 120.0  # a peer whose token went stays on the page, marked lost, this long
REJECT_LOG_PERIOD_S = 60.0


@dataclass
class PeerView:
    """What the room model knows of one peer."""

    peer: str
    alive: bool = False
    t_alive: float = 0.0
    t_gone: float | None = None
    pose: Pose | None = None
    t_pose_recv: float = 0.0
    status: Status | None = None
    t_status_recv: float = 0.0
    trail: deque = field(default_factory=lambda: deque(maxlen=TRAIL_POINTS))
    latency_s: deque = field(default_factory=lambda: deque(maxlen=SAMPLES_KEPT))
    interval_s: deque = field(default_factory=lambda: deque(maxlen=SAMPLES_KEPT))
    poses: int = 0
    rejected: int = 0  # messages on this peer's keys this view refused
    preview: Preview | None = None
    previews: int = 0
    card_stats: tuple[dict, dict] | None = None  # (latency_ms, interval_ms) as last computed
    t_card_stats: float = 0.0


def _ms(samples) -> dict:
    if not samples:
        return {"n": 0}
    p50, p99 = np.percentile(np.fromiter(samples, dtype=float, count=len(samples)) * 1e3, (50, 99))
    return {"n": len(samples), "p50": float(p50), "p99": float(p99)}


def _heading(q) -> float:
    """The camera's viewing direction (its +z axis) seen from above, as atan2(z, x) in P'."""
    x, y, z, w = q
    fx, fz = 2 * (x * z + y * w), 1 - 2 * (x * x + y * y)
    return math.atan2(fz, fx)


def _rotate_y(angle: float, q) -> list[float]:
    """R_y(angle) · q as a quaternion [x, y, z, w] (P' of the current seats from the sender's P')."""
    if angle == 0.0:
        return [float(v) for v in q]
    x, y, z, w = q
    s, c = math.sin(angle / 2), math.cos(angle / 2)  # R_y(angle) = (0, s, 0, c)
    return [c * x + s * z, c * y + s * w, c * z - s * x, c * w - s * y]


class RoomModel(threading.Thread):
    """Subscribes to one room; `listeners` get `(snapshot_dict, snapshot_json)` and `preview_listeners`
    get each accepted Preview."""

    def __init__(self, session: zenoh.Session, room: str, *, min_interval_s: float = 0.02,
                 max_interval_s: float = 0.1, mode: str = "collaboration") -> None:
        super().__init__(name=f"room-{room}", daemon=True)
        self.session = session
        self.room = check_room(room)
        self.min_interval_s = float(min_interval_s)
        self.max_interval_s = float(max_interval_s)
        self.inbox = EventInbox()
        self.coord = Coordination(_NOT_A_PEER, mode)
        self.peers: dict[str, PeerView] = {}
        self.rejected = 0
        self.rejected_unknown = 0  # refused before any sender could be read from the key
        self._reject_logged: dict[str, float] = {}
        self.listeners: list[Callable[[dict, str], None]] = []
        self.preview_listeners: list[Callable[[Preview], None]] = []
        self.snapshot: dict = {}
        self.snapshot_json = "{}"
        self.snapshots = 0
        self._halt = threading.Event()
        self._lock = threading.Lock()
        every = zext.HistoryConfig(detect_late_publishers=True)
        self._subs = [
            session.liveliness().declare_subscriber(key_alive_all(self.room), self._on_alive, history=True),
            session.declare_subscriber(key_peer_all(self.room, "pose"), self._on_peer_sample),
            session.declare_subscriber(key_peer_all(self.room, "status"), self._on_peer_sample),
            session.declare_subscriber(key_peer_all(self.room, "preview"), self._on_peer_sample),
            zext.declare_advanced_subscriber(session, key_peer_all(self.room, "hull"), self._on_peer_sample,
                                             history=every),
            zext.declare_advanced_subscriber(session, key_seats(self.room), self._on_room_sample,
                                             history=zext.HistoryConfig(detect_late_publishers=True, max_samples=1)),
            zext.declare_advanced_subscriber(session, key_intersection(self.room), self._on_room_sample,
                                             history=zext.HistoryConfig(detect_late_publishers=True, max_samples=1)),
        ]

    # --- Zenoh threads: size-check and hand over, nothing more -------------------------------
    def _on_peer_sample(self, sample: zenoh.Sample) -> None:
        self._take(sample, coalesce=True)

    def _on_room_sample(self, sample: zenoh.Sample) -> None:
        self._take(sample, coalesce=False)

    def _take(self, sample: zenoh.Sample, coalesce: bool) -> None:
        # Poses coalesce per sender like the peers' (only the newest matters to the page); the
        # trail keeps what the thread takes, 50 Hz and more of it.
        self.inbox.take(sample, coalesce)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self.inbox.take_alive(sample)

    # --- the model's thread -----------------------------------------------------------------
    def run(self) -> None:
        last = 0.0
        dirty = True
        while not self._halt.is_set():
            now = time.monotonic()
            wait = max(0.0, (last + (self.min_interval_s if dirty else self.max_interval_s)) - now)
            _, events = self.inbox.drain(wait)
            for event in events:
                try:
                    self._handle(event)
                except Exception:  # a bug here must not stop the page; the message is counted as refused
                    log.exception("room view: could not take an event on %s", event[1])
                    self._count_rejected(str(event[1]), "internal error", time.time())
            dirty = dirty or bool(events)
            now = time.monotonic()
            if now - last >= (self.min_interval_s if dirty else self.max_interval_s):
                self._publish()
                last = now
                dirty = False

    def stop(self) -> None:
        self._halt.set()
        self.inbox.stop()

    def close(self) -> None:
        self.stop()
        if self.is_alive():
            self.join(timeout=2.0)
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # the session may already be closed; nothing is left to release then
                pass
        self._subs = []

    def _peer(self, peer: str) -> PeerView:
        pv = self.peers.get(peer)
        if pv is None:
            pv = self.peers[peer] = PeerView(peer)
        return pv

    def _handle(self, event: list) -> None:
        kind, key, payload, t_recv, _ = event
        if kind == "alive":
            self._on_alive_event(key, payload, t_recv)
            return
        if kind == "rejected":
            reason, count = payload
            self._count_rejected(key, reason, t_recv, count)
            return
        try:
            msg = decode_for_key(key, payload)
            if isinstance(msg, Preview):
                _check_preview(msg)
        except ProtocolError as exc:
            self._count_rejected(key, str(exc), t_recv)
            return
        with self._lock:
            self._on_message(msg, t_recv)

    def _on_message(self, msg, t_recv: float) -> None:
        if isinstance(msg, Pose):
            pv = self._peer(msg.peer)
            prev = pv.pose
            if prev is not None and msg.seq == prev.seq + 1:
                pv.interval_s.append(t_recv - pv.t_pose_recv)
            pv.pose, pv.t_pose_recv = msg, t_recv
            pv.poses += 1
            pv.latency_s.append(t_recv - msg.t)
            if msg.state == "ok":
                p = self._in_current_frame(msg)
                # Rounded once here, not in every snapshot that shows it.
                pv.trail.append((msg.t, [round(float(p[0]), 4), round(float(p[2]), 4)]))
        elif isinstance(msg, Status):
            pv = self._peer(msg.peer)
            pv.status, pv.t_status_recv = msg, t_recv
        elif isinstance(msg, Hull):
            self._peer(msg.peer)
            self.coord.set_hull(msg.peer, np.asarray(msg.pts, dtype=float), msg.theta, msg.scaled, msg.seq)
        elif isinstance(msg, Seats):
            self.coord.accept_seats(msg)
        elif isinstance(msg, Intersection):
            self.coord.accept_intersection(msg)
        elif isinstance(msg, Preview):
            pv = self._peer(msg.peer)
            pv.preview = msg
            pv.previews += 1
            for listener in list(self.preview_listeners):
                listener(msg)

    def _in_current_frame(self, pose: Pose) -> np.ndarray:
        """The pose's camera centre in the P' of the current seats (a sender may lag a seat change)."""
        p = np.asarray(pose.p, dtype=float)
        theta_now = self.coord.theta_of(pose.peer, pose.theta)
        if theta_now != pose.theta:
            p = table_to_shared(theta_now - pose.theta)[:3, :3] @ p
        return p

    def _on_alive_event(self, peer: str, alive: bool, t_recv: float) -> None:
        with self._lock:
            live = {p for p in self.coord.live if p != _NOT_A_PEER}
            pv = self._peer(peer)
            if alive:
                live.add(peer)
                pv.alive, pv.t_alive, pv.t_gone = True, t_recv, None
            else:
                live.discard(peer)
                self.coord.forget(peer)
                pv.alive, pv.t_gone = False, t_recv
            if self.coord.set_live(live):
                self.coord.adopt_pending()

    def _count_rejected(self, key: str, reason: str, t_recv: float, count: int = 1) -> None:
        with self._lock:
            self.rejected += count
            try:
                sender = parse_key(key).peer
            except ProtocolError:
                sender = None
            if sender is None:
                self.rejected_unknown += count
            else:
                self._peer(sender).rejected += count
        who = sender or key
        last = self._reject_logged.get(who)
        if last is None or t_recv - last >= REJECT_LOG_PERIOD_S:
            self._reject_logged[who] = t_recv
            log.warning("room view: rejected a message on %s: %s (further ones are counted, logged again in a minute)",
                        key[:200], reason)

    # --- snapshots ----------------------------------------------------------------------------
    def _publish(self) -> None:
        with self._lock:
            snap = self._snapshot(time.time())
        text = json.dumps(snap, separators=(",", ":"), allow_nan=False)
        self.snapshot, self.snapshot_json = snap, text
        self.snapshots += 1
        for listener in list(self.listeners):
            try:
                listener(snap, text)
            except Exception:  # one broken listener (a closed page) must not stop the others
                log.exception("room view: a listener failed")

    def _snapshot(self, now: float) -> dict:
        leader = self.coord.leader if self.coord.leader != _NOT_A_PEER else None
        n = self.coord.n()
        for peer in [p for p, v in self.peers.items() if v.t_gone is not None and now - v.t_gone > GONE_KEPT_S]:
            del self.peers[peer]
        peers = []
        trail_from = now - TRAIL_S
        for peer in sorted(self.peers):
            pv = self.peers[peer]
            st, pose = pv.status, pv.pose
            seat = self.coord.seat_of(peer)
            hull = None
            if peer in self.coord.hulls:
                hull = [[round(float(x), 4), round(float(z), 4)] for x, z in self.coord.hull_in_current_frame(peer)]
            pose_out = None
            if pose is not None and pose.state == "ok":
                p = self._in_current_frame(pose)
                theta_now = self.coord.theta_of(peer, pose.theta)
                q = _rotate_y(theta_now - pose.theta, pose.q)
                # recv: when this view got it (bench_view splits the way to the screen there)
                pose_out = {"t": pose.t, "recv": pv.t_pose_recv, "seq": pose.seq, "x": float(p[0]),
                            "y": float(p[1]), "z": float(p[2]), "q": q, "heading": _heading(q)}
            if pv.card_stats is None or now - pv.t_card_stats >= CARD_STATS_EVERY_S:
                pv.card_stats, pv.t_card_stats = (_ms(pv.latency_s), _ms(pv.interval_s)), now
            stats = pv.card_stats
            stale = pose is None or now - pv.t_pose_recv > STALE_S
            if not pv.alive:
                shown = "lost"
                why = "its liveliness token is gone (the peer stopped or its link lease ran out)"
            elif pose is None:
                shown, why = "waiting", "no pose received yet"
            elif stale:
                shown, why = "stale", f"no pose for {now - pv.t_pose_recv:.1f} s"
            else:
                shown, why = pose.state, None
            peers.append({
                "id": peer, "alive": pv.alive, "shown": shown, "why_lost": why, "leader": peer == leader,
                "state": None if pose is None else pose.state,
                "fps": None if st is None else st.fps,
                "scaled": (st.scaled if st is not None else (pose.scaled if pose is not None else None)),
                "scale": None if st is None else st.scale,
                "reason": None if st is None else st.reason,
                "detail": None if st is None else st.detail,
                "status_age_s": None if st is None else now - pv.t_status_recv,
                "believes_leader": None if st is None else st.leader,
                "rejected_by_peer": None if st is None else st.rejected,
                "rejected_here": pv.rejected,
                "latency_ms": stats[0], "interval_ms": stats[1], "poses": pv.poses,
                "seat": seat,
                "seat_theta": (seat_angle(seat, n, self.coord.mode) if seat is not None and n > 0 else None),
                "pose": pose_out,
                "trail": [xz for t, xz in pv.trail if t >= trail_from],
                "hull": hull,
                "preview_seq": None if pv.preview is None else pv.preview.seq,
            })
        inter = self.coord.intersection
        return {
            "room": self.room, "t": now, "seq": self.snapshots + 1, "leader": leader, "n": n,
            "seats": dict(self.coord.seats),
            "shared_area": None if inter is None else {
                "leader": inter.leader, "epoch": inter.epoch, "members": list(inter.members),
                "area": inter.area, "pts": [[float(x), float(z)] for x, z in inter.pts]},
            "peers": peers,
            "rejected": self.rejected, "rejected_unknown_sender": self.rejected_unknown,
            "inbox": {**self.inbox.counts(), "entry_overhead": ENTRY_OVERHEAD},
        }


def _check_preview(msg: Preview) -> None:
    """A preview's bytes must be a JPEG of the size it claims (read from the header, not decoded)."""
    if msg.img[:2] != JPEG_MAGIC or header_size(msg.img) != (msg.h, msg.w):
        raise ProtocolError(f"Preview image is not a {msg.w}x{msg.h} JPEG")

