"""Coordination without a server: leader election on liveliness, seats, the shared table area.

The paper's coordination server becomes a role any peer can hold. Every peer sees the same
set of liveliness tokens (`coplanar/<room>/alive/*`), so "the smallest live id leads" is
agreed by all without an extra round of messages; when the leader dies its token's DELETE
arrives within milliseconds and the next smallest id takes over.

This module is pure logic (no Zenoh, no clock, no I/O): the rules (`decide_seats`,
`compute_intersection`, …) and `Coordination`, the state they are applied to (what a follower
accepts and what a leader publishes). The coordination core (peer/coordination.py) holds one
`Coordination` and feeds it; the live peer and `coplanar replay --offline` both run that core, so
they compute exactly the same seats and intersections.

Seats (`decide_seats`): a peer keeps its seat index for as long as it is live; nobody seated is
ever moved to make room for someone else. θ = 360°/n · seat. Two rules pick the newcomers' seats:
* seats at the edges (collaboration mode, at most four peers, no table known that is not a
  rectangle in its own edge-aligned frame, peer/table.py — a Hull says what it is in its `table`
  key; from a peer that does not say, one with four corners on P's axes is a rectangle): n = 4, so
  the seats are the table's four edges (θ in multiples of 90°). A newcomer is seated once its
  table is known to be a rectangle (a Hull marked "unknown" waits, its peer unseated at θ = 0),
  on the free edge (or, several newcomers at once, the free edges) that makes the shared area
  largest; of those within 3 % of it (15 % while other live users still wait for their tables),
  the seat that leaves both kinds of edges free for whoever comes next, then the larger area, then
  the seat farthest from the others (two users face each other), then the largest index (the
  first user takes seat 3: n is then also the highest index + 1);
* otherwise (classroom mode, a fifth peer, a table that is not a rectangle, or a leader whose own
  table frame is the paper's, `seating="paper"`) the paper's θ = 360°/N · i (`assign_seats`): a
  newcomer takes the smallest free index as soon as it is live, and `n` is the highest occupied
  index + 1, so a hole left by a leaver keeps the others' angles until someone fills it, and n
  grows only when a joiner finds every place taken.
A change of rule (a fifth peer joins four, a round table joins) changes n, which turns the seated
peers as the paper's rule does whenever N changes.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping

import numpy as np

from coplanar.shared.geometry import hull_from_shared, hull_to_shared, intersect_convex, polygon_area, seat_angle
from coplanar.shared.protocol import TABLE_KINDS, Intersection, Seats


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
    """n under the paper's rule: the number of places around the table (highest index + 1, holes included)."""
    return max(seats.values()) + 1 if seats else 0


EDGE_SEATS = 4  # a rectangle's edges: θ = 90° · seat
SEATINGS = ("edges", "paper")
# Shared areas within this fraction of the best are nearly as good when choosing seats: a table's
# rectangle is known to a few percent when its user is seated, and keeping edges of both kinds free
# for the next user is worth more than that.
AREA_NEAR = 0.03
AREA_NEAR_WAITING = 0.15  # the same while other live users still wait for their tables
AREA_TIE = 1e-9  # m²: rounding


def table_rectangle(hull_P) -> tuple[float, float, float, float] | None:
    """(x0, x1, z0, z1) when a table outline, in its own table frame P, is a rectangle with sides
    along P's axes (what an edge-aligned table frame gives out, peer/table.py), else None."""
    pts = np.asarray(hull_P, dtype=float).reshape(-1, 2)
    if len(pts) != 4 or not np.all(np.isfinite(pts)):
        return None
    x0, z0 = pts.min(axis=0)
    x1, z1 = pts.max(axis=0)
    tol = 1e-6 * max(float(np.max(np.abs(pts))), 1.0)
    if x1 - x0 <= tol or z1 - z0 <= tol:
        return None
    on_x = np.minimum(np.abs(pts[:, 0] - x0), np.abs(pts[:, 0] - x1)) <= tol
    on_z = np.minimum(np.abs(pts[:, 1] - z0), np.abs(pts[:, 1] - z1)) <= tol
    corners = {(bool(abs(x - x0) <= tol), bool(abs(z - z0) <= tol)) for x, z in pts}
    if not (np.all(on_x) and np.all(on_z)) or len(corners) != 4:
        return None
    return float(x0), float(x1), float(z0), float(z1)


def table_kind(hull_P, said: str | None = None) -> str:
    """What a table outline (in its own P) is: what its Hull said (`table`: "rectangle", "points",
    "unknown"), or, from a peer that does not say, "rectangle" when it is one along P's axes, else
    "points"."""
    if said in TABLE_KINDS:
        return said
    return "rectangle" if table_rectangle(hull_P) is not None else "points"


def seating_rule(mode: str, live: Iterable[str], kinds: Mapping[str, str], seating: str = "edges") -> str:
    """"edges" or "paper" (see the module docstring) for these live peers and the kinds of their known
    tables; a leader told `seating="paper"` (one whose own table frame is the paper's) always uses the
    paper's."""
    if seating == "paper" or mode != "collaboration" or len(set(live)) > EDGE_SEATS:
        return "paper"
    if any(k == "points" for k in kinds.values()):
        return "paper"
    return "edges"


def shared_area(tables: Mapping[str, np.ndarray], seats: Mapping[str, int], n: int) -> float:
    """The area the tables (each in its own P) share with each rotated by its seat's θ."""
    rotated = {p: hull_to_shared(t, seat_angle(seats[p], n, "collaboration")) for p, t in tables.items() if p in seats}
    return compute_intersection(rotated)[1]


def _spread(seats: Mapping[str, int], n: int) -> int:
    """The smallest gap (in seats) between two seated peers around the table: larger is more apart."""
    taken = sorted(set(seats.values()))
    if len(taken) < 2:
        return n
    return min((b - a) % n for a, b in zip(taken, taken[1:] + taken[:1], strict=True))


def assign_edge_seats(previous: Mapping[str, int], live: Iterable[str],
                      tables: Mapping[str, np.ndarray]) -> dict[str, int]:
    """Seats at a rectangle's edges (n = EDGE_SEATS): live seated peers keep theirs; newcomers with a
    known table (outline in its own P) take the free edges that make the shared area largest.

    Among the assignments within AREA_NEAR of the largest area (AREA_NEAR_WAITING while other live
    peers still wait for their tables: they will need edges too), the one that leaves free edges of
    both parities wins (a later user can then still sit along or across the tables seated so far:
    the area with the next table may depend on it), then the larger area, then the one that keeps
    the peers farthest apart, then the largest seats in id order, so every leader computes the same.
    The first peer takes seat 3, so that n = 4 is also the highest seat + 1 (what readers older than
    edge seats took n to be) for as long as it stays. More newcomers than free edges: the first in id
    order are seated, the others wait.
    """
    live_ids = sorted(set(live))
    seats = {p: int(previous[p]) for p in live_ids if p in previous and 0 <= int(previous[p]) < EDGE_SEATS}
    taken: dict[int, str] = {}
    for p in sorted(seats):
        if seats[p] in taken:
            del seats[p]
        else:
            taken[seats[p]] = p
    free = [k for k in range(EDGE_SEATS) if k not in taken]
    waiting = [p for p in live_ids if p not in seats and p in tables][:len(free)]
    if not waiting:
        return seats
    options = []
    for choice in itertools.permutations(free, len(waiting)):
        trial = {**seats, **dict(zip(waiting, choice, strict=True))}
        area = shared_area({p: tables[p] for p in trial if p in tables}, trial, EDGE_SEATS)
        # Edges left of both parities keep a later user free to sit along or across the others.
        left = {k % 2 for k in free if k not in choice}
        options.append((area, len(left), _spread(trial, EDGE_SEATS), tuple(choice), trial))
    top = max(o[0] for o in options)
    # Users still waiting for their table will need edges too: keep both kinds free at a larger cost.
    still_waiting = any(p not in seats and p not in waiting for p in live_ids)
    near = [o for o in options if o[0] >= top * (1 - (AREA_NEAR_WAITING if still_waiting else AREA_NEAR)) - AREA_TIE]
    return max(near, key=lambda o: (o[1], o[0] * (1 + AREA_TIE), o[2], o[3]))[4]


def decide_seats(previous: Mapping[str, int], live: Iterable[str], tables: Mapping[str, np.ndarray],
                 mode: str, seating: str = "edges", kinds: Mapping[str, str | None] | None = None,
                 ) -> tuple[dict[str, int], int]:
    """(seats, n) for the live peers given the seats before and the tables known (outlines in each
    peer's own P, and what their Hulls said they are, `kinds`): the rule of the module docstring.
    A table still "unknown" waits for a seat at the edges; only rectangles take one."""
    live = sorted(set(live))
    kind = {p: table_kind(t, (kinds or {}).get(p)) for p, t in tables.items()}
    if seating_rule(mode, live, kind, seating) == "paper":
        seats = assign_seats(previous, live)
        return seats, seat_count(seats)
    rectangles = {p: t for p, t in tables.items() if kind[p] == "rectangle"}
    seats = assign_edge_seats(previous, live, rectangles)
    return seats, EDGE_SEATS if seats else 0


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
    """One peer's view of who leads, the seats and the shared area; pure state, as a follower and as a leader.

    Its owner (peer/coordination.py `CoordinationCore`; view/room.py's watcher) feeds it the live
    set, the Seats/Intersection messages it received and the hulls of the others; it answers whom
    this peer believes leads and, when this peer is the leader, what to publish next (with a
    strictly increasing epoch).
    """

    def __init__(self, self_id: str, mode: str = "collaboration", seating: str = "edges") -> None:
        if seating not in SEATINGS:
            raise ValueError(f"seating must be one of {SEATINGS}, got {seating!r}")
        self.self_id = self_id
        self.mode = mode
        self.seating = seating
        self.live: set[str] = {self_id}
        self.leader: str | None = self_id
        self.max_epoch_seen = 0
        self.seats: dict[str, int] = {}
        self.seats_n = 0  # n of the seats we hold (the Seats message's: not always the highest index + 1)
        self.seats_epoch: tuple[str, int] | None = None  # (leader, epoch) of the seats we hold
        self.intersection = None  # the newest accepted Intersection message (or our own)
        # peer -> (hull in the P' it was sent in, the θ the sender applied, the seq of its Hull
        # message; θ and seq None when unknown)
        self.hulls: dict[str, tuple[np.ndarray, float | None, int | None]] = {}
        self.unscaled: set[str] = set()  # peers whose hull is in SLAM units, not metres
        self.table_kinds: dict[str, str | None] = {}  # what each peer's Hull said its outline is (or None)
        # The newest Seats/Intersection of every sender, also those not (yet) our leader: a new
        # leader's first message can arrive before the DELETE of the old leader's token does.
        self._pending_seats: dict[str, Seats] = {}
        self._pending_inter: dict[str, Intersection] = {}
        # What changed since the leader last looked: recomputing on every pose would cost more
        # than the pose itself.
        self._live_changed = True
        self._hulls_changed = True
        self._tables_changed = True  # a table the seats may depend on arrived or changed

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
                self.seats_n = int(msg.n)
            return False
        if self.seats_epoch is not None and self.seats_epoch[0] == msg.leader and msg.epoch <= self.seats_epoch[1]:
            return False
        self.seats = dict(msg.seats)
        self.seats_n = int(msg.n)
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
        self.table_kinds.pop(peer, None)
        self.unscaled.discard(peer)
        self._pending_seats.pop(peer, None)
        self._pending_inter.pop(peer, None)

    def set_hull(self, peer: str, pts_shared, theta: float | None = None, scaled: bool = True,
                 seq: int | None = None, table: str | None = None) -> None:
        """A peer's hull in P' as sent, with the θ it was rotated by (protocol v2), its Hull seq and what
        the Hull said the outline is (`table`), if known."""
        self.hulls[peer] = (np.asarray(pts_shared, dtype=float).reshape(-1, 2), theta, seq)
        self.table_kinds[peer] = table
        (self.unscaled.discard if scaled else self.unscaled.add)(peer)
        self._hulls_changed = True
        self._tables_changed = True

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
        """n of the seats held: the Seats message's (seats set without one: the paper's, highest index + 1)."""
        if not self.seats:
            return 0
        return self.seats_n or seat_count(self.seats)

    def tables(self) -> dict[str, np.ndarray]:
        """The live peers' table outlines, each in its own table frame P (the θ it sent undone); while
        any peer is calibrated, only the calibrated ones (areas in metres)."""
        live = [p for p in sorted(self.hulls) if p in self.live]
        if any(p not in self.unscaled for p in live):
            live = [p for p in live if p not in self.unscaled]
        out = {}
        for p in live:
            pts, theta, _ = self.hulls[p]
            if len(pts) >= 3:
                out[p] = pts if theta is None else hull_from_shared(pts, theta)
        return out

    # --- what a leader publishes --------------------------------------------------------
    def leader_seats(self, now: float) -> Seats | None:
        """New Seats when this peer leads and the live set changed the assignment, else None."""
        if not self.is_leader or not (self._live_changed or self._tables_changed):
            return None
        self._live_changed = self._tables_changed = False
        tables = self.tables()
        seats, n = decide_seats(self.seats, self.live, tables, self.mode, self.seating,
                                {p: self.table_kinds.get(p) for p in tables})
        held_by_us = self.seats_epoch is not None and self.seats_epoch[0] == self.self_id
        if held_by_us and seats == self.seats and n == self.n():
            return None
        epoch = self.next_epoch()
        self.seats, self.seats_n = seats, n
        self.seats_epoch = (self.self_id, epoch)
        self._hulls_changed = True  # new seats rotate the hulls into a new P'
        return Seats(leader=self.self_id, epoch=epoch, n=n, seats=dict(seats), t=now)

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
