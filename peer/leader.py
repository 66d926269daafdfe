"""Coordination without a server: leader election on liveliness, seats, the shared table area.

The paper's coordination server becomes a role any peer can hold. Every peer sees the same
set of liveliness tokens (`coplanar/<room>/alive/*`), so "the smallest live id leads" is
agreed by all without an extra round of messages; when the leader dies its token's DELETE
arrives within milliseconds and the next smallest id takes over.

This module is pure logic (no Zenoh, no clock, no I/O) so that the peer and
`coplanar replay --offline` compute exactly the same seats and intersections.

Seats: a peer keeps its seat index for as long as it is live; a leaver frees its index and
the next joiner takes the smallest free one. `n`, the number of places around the table
(the N of the paper's θ = 360°/N · i), is the highest occupied index + 1: a hole left by a
leaver keeps the others' angles unchanged until someone fills it, and n grows only when a
joiner finds every place taken.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from shared.geometry import hull_from_shared, hull_to_shared, intersect_convex, polygon_area, seat_angle
from shared.protocol import Intersection, Seats


def elect_leader(live: Iterable[str]) -> str | None:
    """The smallest id among the live peers (string order), or None when nobody is live."""
    ids = list(live)
    return min(ids) if ids else None


def assign_seats(previous: Mapping[str, int], live: Iterable[str]) -> dict[str, int]:
    """Stable seats: live peers keep their previous index, newcomers take the smallest free ones.

    Newcomers are seated in id order so every leader computes the same assignment.
    """
    live_ids = sorted(set(live))
    seats = {p: int(previous[p]) for p in live_ids if p in previous and int(previous[p]) >= 0}
    # Two live peers claiming one index (two leaders' histories merged) keep it for the smaller id.
    taken: dict[int, str] = {}
    for p in sorted(seats):
        if seats[p] in taken:
            del seats[p]
        else:
            taken[seats[p]] = p
    free = 0
    for p in live_ids:
        if p in seats:
            continue
        while free in taken:
            free += 1
        seats[p] = free
        taken[free] = p
    return seats


def seat_count(seats: Mapping[str, int]) -> int:
    """n: the number of places around the table (highest index + 1, holes included)."""
    return max(seats.values()) + 1 if seats else 0


def compute_intersection(
    hulls_by_peer: Mapping[str, np.ndarray | Iterable],
) -> tuple[np.ndarray, float, list[str]]:
    """Intersection of every usable hull (all in P'): (pts (K,2) CCW, area, members).

    A hull is usable when it is a polygon with positive area; members are the peers whose
    hulls were intersected, in id order. No usable hull gives an empty polygon and no members.
    """
    members: list[str] = []
    polygons: list[np.ndarray] = []
    for peer in sorted(hulls_by_peer):
        pts = np.asarray(hulls_by_peer[peer], dtype=float).reshape(-1, 2)
        if len(pts) >= 3 and np.all(np.isfinite(pts)) and polygon_area(pts) > 0.0:
            members.append(peer)
            polygons.append(pts)
    if not polygons:
        return np.zeros((0, 2)), 0.0, []
    pts, area = intersect_convex(polygons)
    return np.asarray(pts, dtype=float).reshape(-1, 2), float(area), members


def same_polygon(a: np.ndarray, b: np.ndarray, tol: float = 1e-6) -> bool:
    """Equal vertex lists within tol (used to publish an intersection only when it changed)."""
    a = np.asarray(a, dtype=float).reshape(-1, 2)
    b = np.asarray(b, dtype=float).reshape(-1, 2)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= tol))


class Coordination:
    """One peer's view of who leads, the seats and the shared area; pure state, fed by the peer loop.

    The peer feeds it the live set, the Seats/Intersection messages it received and the
    hulls of the others; it answers whom this peer believes leads and, when this peer is
    the leader, what to publish next (with a strictly increasing epoch).
    """

    def __init__(self, self_id: str, mode: str = "collaboration") -> None:
        self.self_id = self_id
        self.mode = mode
        self.live: set[str] = {self_id}
        self.leader: str | None = self_id
        self.max_epoch_seen = 0
        self.seats: dict[str, int] = {}
        self.seats_epoch: tuple[str, int] | None = None  # (leader, epoch) of the seats we hold
        self.intersection = None  # the newest accepted Intersection message (or our own)
        # peer -> (hull in the P' it was sent in, the θ the sender applied, the seq of its Hull
        # message; θ and seq None when unknown)
        self.hulls: dict[str, tuple[np.ndarray, float | None, int | None]] = {}
        self.unscaled: set[str] = set()  # peers whose hull is in SLAM units, not metres
        # The newest Seats/Intersection of every sender, also those not (yet) our leader: a new
        # leader's first message can arrive before the DELETE of the old leader's token does.
        self._pending_seats: dict[str, Seats] = {}
        self._pending_inter: dict[str, Intersection] = {}
        # What changed since the leader last looked: recomputing on every pose would cost more
        # than the pose itself.
        self._live_changed = True
        self._hulls_changed = True

    # --- membership -------------------------------------------------------------------
    def set_live(self, live: Iterable[str]) -> bool:
        """Replace the live set (always including self); True when the leader changed."""
        live = set(live) | {self.self_id}
        if live != self.live:
            self._live_changed = self._hulls_changed = True
        self.live = live
        leader = elect_leader(self.live)
        changed = leader != self.leader
        self.leader = leader
        if changed:
            self._live_changed = self._hulls_changed = True
        return changed

    @property
    def is_leader(self) -> bool:
        return self.leader == self.self_id

    def next_epoch(self) -> int:
        """An epoch above any this peer has seen or used, so a new leader's messages sort newest."""
        self.max_epoch_seen += 1
        return self.max_epoch_seen

    # --- what a follower accepts --------------------------------------------------------
    def adopt_pending(self) -> tuple[Seats | None, Intersection | None]:
        """After a leader change: take what the new leader already sent; returns what was taken."""
        if self.leader is None or self.leader == self.self_id:
            return None, None
        seats = self._pending_seats.get(self.leader)
        inter = self._pending_inter.get(self.leader)
        # Only what the new leader sent as leader: it starts above every epoch it has seen, so a
        # message from an earlier spell (a lonely start-up) is older than what we hold.
        if seats is not None and self.seats_epoch is not None and seats.epoch <= self.seats_epoch[1]:
            seats = None
        if inter is not None and self.intersection is not None and inter.epoch <= self.intersection.epoch:
            inter = None
        took_seats = seats if seats is not None and self.accept_seats(seats) else None
        took_inter = inter if inter is not None and self.accept_intersection(inter) else None
        return took_seats, took_inter

    def accept_seats(self, msg) -> bool:
        """Keep Seats from the current leader when newer than what we hold; True when taken."""
        self.max_epoch_seen = max(self.max_epoch_seen, int(msg.epoch))
        held = self._pending_seats.get(msg.leader)
        if held is None or msg.epoch > held.epoch:
            self._pending_seats[msg.leader] = msg
        if msg.leader != self.leader:
            # A dead or superseded leader's seats still seed the next leader's assignment.
            if self.seats_epoch is None:
                self.seats = dict(msg.seats)
            return False
        if self.seats_epoch is not None and self.seats_epoch[0] == msg.leader and msg.epoch <= self.seats_epoch[1]:
            return False
        self.seats = dict(msg.seats)
        self.seats_epoch = (msg.leader, int(msg.epoch))
        return True

    def accept_intersection(self, msg) -> bool:
        """Keep the newest (leader, epoch) intersection from the current leader; True when taken."""
        self.max_epoch_seen = max(self.max_epoch_seen, int(msg.epoch))
        held = self._pending_inter.get(msg.leader)
        if held is None or msg.epoch > held.epoch:
            self._pending_inter[msg.leader] = msg
        if msg.leader != self.leader:
            return False
        cur = self.intersection
        if cur is not None and cur.leader == msg.leader and msg.epoch <= cur.epoch:
            return False
        self.intersection = msg
        return True

    def forget(self, peer: str) -> None:
        """A peer left: its hull no longer counts (its seat is freed by the next leader_seats)."""
        if self.hulls.pop(peer, None) is not None:
            self._hulls_changed = True
        self.unscaled.discard(peer)
        self._pending_seats.pop(peer, None)
        self._pending_inter.pop(peer, None)

    def set_hull(self, peer: str, pts_shared, theta: float | None = None, scaled: bool = True,
                 seq: int | None = None) -> None:
        """A peer's hull in P' as sent, with the θ it was rotated by (protocol v2) and its Hull seq, if known."""
        self.hulls[peer] = (np.asarray(pts_shared, dtype=float).reshape(-1, 2), theta, seq)
        (self.unscaled.discard if scaled else self.unscaled.add)(peer)
        self._hulls_changed = True

    def theta_of(self, peer: str, fallback: float) -> float:
        """The θ the current seats give `peer`; `fallback` (what it used itself) when unseated."""
        seat = self.seats.get(peer)
        n = self.n()
        if self.mode == "classroom":
            return 0.0
        if seat is None or n < 1:
            return fallback
        return seat_angle(seat, n, self.mode)

    def hull_in_current_frame(self, peer: str) -> np.ndarray:
        """A peer's hull re-expressed in the P' of the current seats (a sender may lag a seat change)."""
        pts, theta, _ = self.hulls[peer]
        if theta is None:
            return pts
        current = self.theta_of(peer, theta)
        return pts if current == theta else hull_to_shared(hull_from_shared(pts, theta), current)

    def seat_of(self, peer: str) -> int | None:
        return self.seats.get(peer)

    def n(self) -> int:
        return seat_count(self.seats)

    # --- what a leader publishes --------------------------------------------------------
    def leader_seats(self, now: float) -> Seats | None:
        """New Seats when this peer leads and the live set changed the assignment, else None."""
        if not self.is_leader or not self._live_changed:
            return None
        self._live_changed = False
        seats = assign_seats(self.seats, self.live)
        held_by_us = self.seats_epoch is not None and self.seats_epoch[0] == self.self_id
        if held_by_us and seats == self.seats:
            return None
        epoch = self.next_epoch()
        self.seats = seats
        self.seats_epoch = (self.self_id, epoch)
        self._hulls_changed = True  # new seats rotate the hulls into a new P'
        return Seats(leader=self.self_id, epoch=epoch, n=seat_count(seats), seats=dict(seats), t=now)

    def leader_intersection(self, now: float) -> Intersection | None:
        """A new Intersection when this peer leads and the hulls changed it, else None."""
        if not self.is_leader or not self._hulls_changed:
            return None
        self._hulls_changed = False
        live = [p for p in self.hulls if p in self.live]
        # A table in SLAM units cannot be intersected with tables in metres: while any peer is
        # calibrated, only calibrated tables count.
        if any(p not in self.unscaled for p in live):
            live = [p for p in live if p not in self.unscaled]
        hulls = {p: self.hull_in_current_frame(p) for p in live}
        pts, area, members = compute_intersection(hulls)
        prev = self.intersection
        if (prev is not None and prev.leader == self.self_id and tuple(prev.members) == tuple(members)
                and same_polygon(np.asarray(prev.pts, dtype=float), pts)):
            return None
        seqs = [self.hulls[p][2] for p in members]
        msg = Intersection(leader=self.self_id, epoch=self.next_epoch(), t=now, members=tuple(members),
                           pts=tuple((float(x), float(z)) for x, z in pts), area=float(area),
                           hull_seqs=None if None in seqs else tuple(seqs))
        self.intersection = msg
        return msg
