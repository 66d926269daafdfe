"""`coplanar replay --offline`: re-run the leader's logic over a recording and compare.

The leader's decisions are pure functions in `peer/leader.py` (`elect_leader`,
`assign_seats`, `compute_intersection`, which calls `shared.geometry.intersect_convex`), so
re-running them over the recorded inputs must give the recorded outputs bit for bit:
- at each recorded Intersection: the members' recorded hulls intersected again (the ones
  the Intersection names, or, from a leader that does not name them, the newest each
  member published before it); `pts` and `area` must be equal exactly, and every member
  must be a live peer with a recorded hull (the leader may lack a hull the recorder
  already has, which is counted but is no difference);
- at each recorded Seats: the leader's seating rule (peer/leader.py `decide_seats`) must give the
  recorded assignment and `n`, and the leader must be the smallest of the peers it seats. Under
  the paper's rule a Seats lists exactly the peers its leader saw live, so `assign_seats(previous
  seats, the peers it seats)` is the leader's input; seats at a rectangle's edges (n = 4) are re-run
  with `assign_edge_seats` on the seated peers' recorded tables (each peer's newest Hull before the
  Seats, the one before it, or one logged at most HULL_LOOKAHEAD_NS after it, as for
  Intersections), since a peer without a table is not seated yet.

The recorder receives a hull, a liveliness change and the leader's reaction over separate
links, so a hull published before an Intersection may reach the recorder after it. An
Intersection that names its inputs (`hull_seqs`, sent by this implementation) is re-run on
exactly those hulls, wherever in the recording the recorder logged them; a named hull
older than one the recorder had for RACE_WINDOW_NS is counted (a leader that lagged). For
an Intersection that does not name them (older leaders), or whose named hulls the
recording lacks (a recorder started late gets only each peer's newest hull), the check
accepts, for each member, the newest hull recorded before it, the one before that, or one
the recorder logged at most HULL_LOOKAHEAD_NS (100 ms) after it, and says when it had to.
"""

from __future__ import annotations

import bisect
import functools
import itertools
from dataclasses import dataclass, field

import numpy as np

from coplanar.peer.leader import (
    EDGE_SEATS,
    assign_edge_seats,
    assign_seats,
    compute_intersection,
    elect_leader,
    seat_count,
    table_kind,
)
from coplanar.shared.geometry import hull_from_shared, hull_to_shared, seat_angle
from coplanar.shared.protocol import Hull, Intersection, Pose, ProtocolError, Seats, decode_for_key, parse_key
from coplanar.shared.recording import KIND_LIVELINESS, KIND_PUBLICATION, Recording, decode_map

# Per member, how many of its latest hulls may stand in for the one the leader had.
HULL_CANDIDATES = 2
MAX_COMBINATIONS = 256
# A peer whose leave reached the recorder this shortly before an Intersection may still be
# live for the leader: it being a member then is a race, not a difference.
RACE_WINDOW_NS = 500_000_000
# A hull goes to the leader and to the recorder over different links, so the recorder may log
# it just after the Intersection the leader computed from it (seen in CI: logged in the same
# nanosecond, after it). Hulls logged this shortly after an Intersection are candidates too.
HULL_LOOKAHEAD_NS = 100_000_000


@dataclass
class OfflineReport:
    intersections: int = 0
    intersections_exact: int = 0
    intersections_exact_with_earlier_hull: int = 0
    intersections_exact_with_racing_hull: int = 0  # a hull the recorder logged after the Intersection
    intersections_named_inputs: int = 0  # Intersections that name their hulls (hull_seqs): checked on exactly those
    named_hulls_not_recorded: int = 0  # ... naming a hull the recording lacks: checked as an unnamed one
    named_hulls_stale: int = 0  # ... naming a hull older than one the recorder had long had: a lagging leader
    membership_differs: int = 0  # a member the leader cannot have had: no hull, or long gone
    members_from_other_view: int = 0  # the recorder had a hull the leader had not (yet): informational
    seats: int = 0
    seats_equal: int = 0
    seats_from_other_view: int = 0  # the leader saw another live set than the recorder (startup, races)
    leader_differs: int = 0
    undecodable: int = 0
    differences: list[dict] = field(default_factory=list)
    damage: str | None = None

    @property
    def ok(self) -> bool:
        exact = self.intersections_exact + self.intersections_exact_with_earlier_hull \
            + self.intersections_exact_with_racing_hull
        return exact == self.intersections and self.seats_equal == self.seats and self.membership_differs == 0 \
            and self.leader_differs == 0

    def as_dict(self) -> dict:
        return {
            "intersections": self.intersections,
            "intersections_exact": self.intersections_exact,
            "intersections_exact_with_earlier_hull": self.intersections_exact_with_earlier_hull,
            "intersections_exact_with_racing_hull": self.intersections_exact_with_racing_hull,
            "intersections_named_inputs": self.intersections_named_inputs,
            "named_hulls_not_recorded": self.named_hulls_not_recorded,
            "named_hulls_stale": self.named_hulls_stale,
            "membership_differs": self.membership_differs,
            "members_from_other_view": self.members_from_other_view,
            "seats": self.seats,
            "seats_equal": self.seats_equal,
            "seats_from_other_view": self.seats_from_other_view,
            "leader_differs": self.leader_differs,
            "undecodable": self.undecodable,
            "ok": self.ok,
            "differences": self.differences,
            "damage": self.damage,
        }


def _same(pts_a: np.ndarray, area_a: float, msg: Intersection) -> bool:
    b = np.asarray(msg.pts, dtype=float).reshape(-1, 2)
    a = np.asarray(pts_a, dtype=float).reshape(-1, 2)
    return a.shape == b.shape and bool(np.array_equal(a, b)) and float(area_a) == float(msg.area)


def is_depth_worker_token(key) -> bool:
    """A recorded liveliness key that belongs to a depth worker (`record --depth`), not to a peer."""
    try:
        return isinstance(key, str) and parse_key(key).topic == "depth"
    except ProtocolError:
        return False


def check_recording(recording: Recording) -> OfflineReport:
    """Walk the recording once in receive order, re-deciding every Seats and Intersection."""
    report = OfflineReport()
    live: set[str] = set()
    saw_liveliness = False
    hulls: dict[str, list[Hull]] = {}  # per peer, newest last
    changed_at: dict[str, int] = {}  # log time of each peer's last join, leave or first hull
    seats_before: dict[str, int] | None = None  # the last Seats of any leader; None before the first
    seats_by_leader: dict[str, dict[str, int]] = {}
    n_by_leader: dict[str, int] = {}  # each leader's last Seats' n (edge seats: 4, not the highest index + 1)
    n_before: int | None = None
    modes: dict[str, str] = {}  # per peer, from its Poses: classroom peers are never rotated
    upcoming, seats_log = _by_log_time(recording)
    by_seq = _hulls_by_seq(upcoming)
    gone_at: dict[str, int] = {}  # log time of each peer's last leave
    for msg in recording.messages():
        if msg.kind == KIND_LIVELINESS:
            m = decode_map(msg.data)
            if m is not None and is_depth_worker_token(m.get("key")):
                continue  # a depth worker's token (record --depth): not a peer of the room
            if m is None or not isinstance(m.get("peer"), str):
                report.undecodable += 1
                continue
            saw_liveliness = True
            changed_at[m["peer"]] = msg.log_time_ns
            if m.get("alive"):
                live.add(m["peer"])
            else:
                live.discard(m["peer"])
                gone_at[m["peer"]] = msg.log_time_ns
            continue
        if msg.kind != KIND_PUBLICATION:
            continue
        try:
            topic = parse_key(msg.topic).topic
            if topic not in ("pose", "hull", "seats", "intersection"):
                continue
            decoded = decode_for_key(msg.topic, msg.data)
        except ProtocolError:
            report.undecodable += 1
            continue
        t_s = msg.log_time_ns / 1e9
        if isinstance(decoded, Pose):
            modes[decoded.peer] = decoded.mode
        elif isinstance(decoded, Hull):
            if decoded.peer not in hulls:
                changed_at[decoded.peer] = msg.log_time_ns
            hulls.setdefault(decoded.peer, []).append(decoded)
            del hulls[decoded.peer][:-HULL_CANDIDATES]
            if not saw_liveliness:
                live.add(decoded.peer)
        elif isinstance(decoded, Seats):
            tables = {m: _table_candidates(hulls.get(m, []), upcoming.get(m), msg.log_time_ns) for m in decoded.seats}
            _check_seats(report, decoded, seats_before, seats_by_leader, live if saw_liveliness else None, t_s, tables)
            seats_before = dict(decoded.seats)
            seats_by_leader[decoded.leader] = dict(decoded.seats)
            n_by_leader[decoded.leader] = n_before = int(decoded.n)
        elif isinstance(decoded, Intersection):
            # The leader's seats: its last recorded Seats, or one it published just after (the two go
            # out on their own publishers in the same tick, so the recorder may log them either way).
            frames = [(seats_by_leader.get(decoded.leader, seats_before or {}),
                       n_by_leader.get(decoded.leader, n_before))]
            frames += _seats_within(seats_log.get(decoded.leader), msg.log_time_ns, HULL_LOOKAHEAD_NS)
            in_frames = [functools.partial(_in_current_frame, seats=st, mode=modes.get(decoded.leader), n=n)
                         for st, n in frames]
            named = _named_hulls(decoded, upcoming, by_seq, msg.log_time_ns) if decoded.hull_seqs is not None else None
            in_frame = _frame_that_reproduces(decoded, in_frames, named, upcoming, hulls)
            if decoded.hull_seqs is not None:
                if all(named.values()):
                    _check_named_intersection(report, decoded, live if saw_liveliness else None, gone_at,
                                              msg.log_time_ns, in_frame, named, upcoming)
                    continue
                report.named_hulls_not_recorded += 1
            racing = {p for p, t in changed_at.items() if msg.log_time_ns - t <= RACE_WINDOW_NS}
            late = {m: _logged_within(upcoming[m], msg.log_time_ns, HULL_LOOKAHEAD_NS, hulls.get(m, []))
                    for m in decoded.members if m in upcoming}
            _check_intersection(report, decoded, hulls, live if saw_liveliness else None, racing, t_s, in_frame,
                                late)
    report.damage = recording.damage
    return report


def _check_seats(report: OfflineReport, msg: Seats, last_any: dict[str, int] | None, last_by_leader: dict[str, dict],
                 live: set[str] | None, t_s: float, tables: dict[str, list[np.ndarray]] | None = None) -> None:
    """Seats name the peers their leader seated, so its logic can be re-run from them.

    The previous assignment the leader started from is its own last Seats, or the last one
    it heard from another leader (a new leader seeds from the old one), or none, but only
    for a leader's first Seats: at startup it may decide before any other leader's Seats
    reaches it. A leader that forgot its own seats is a difference. `tables`: per seated peer,
    the recorded outlines (in its own P) the leader may have had, for seats at the edges.
    """
    report.seats += 1
    seen_live = set(msg.seats)
    leader = elect_leader(seen_live | {msg.leader})
    if msg.leader != leader:
        report.leader_differs += 1
        report.differences.append({"what": "seats leader", "log_time_s": t_s, "recorded": msg.leader,
                                   "recomputed": leader})
    if live is not None and seen_live != live:
        report.seats_from_other_view += 1
    own = last_by_leader.get(msg.leader)
    candidates = [own, last_any] + ([{}] if own is None else [])
    for previous in candidates:
        if previous is None:
            continue
        expected = assign_seats(previous, seen_live)
        if expected == dict(msg.seats) and seat_count(expected) == msg.n:
            report.seats_equal += 1
            return
        if msg.n == EDGE_SEATS and _edge_seats_reproduced(msg, previous, tables or {}):
            report.seats_equal += 1
            return
    expected = assign_seats(own or last_any or {}, seen_live)
    report.differences.append({"what": "seats", "log_time_s": t_s, "epoch": msg.epoch,
                               "recorded": {"n": msg.n, "seats": dict(msg.seats)},
                               "recomputed": {"n": seat_count(expected), "seats": expected}})


def _edge_seats_reproduced(msg: Seats, previous: dict[str, int], tables: dict[str, list[np.ndarray]]) -> bool:
    """Whether `assign_edge_seats` on some combination of the seated peers' candidate tables gives the
    recorded seats (a peer the previous seats kept needs no table)."""
    peers = sorted(msg.seats)
    choices = [tables.get(p) or [None] for p in peers]
    for combo in itertools.islice(itertools.product(*choices), MAX_COMBINATIONS):
        known = {p: t for p, t in zip(peers, combo, strict=True) if t is not None}
        if assign_edge_seats(previous, peers, known) == dict(msg.seats):
            return True
    return False


def _table_candidates(seen: list[Hull], logged: tuple[list[int], list[Hull]] | None, t_ns: int) -> list[np.ndarray]:
    """The rectangles (in the peer's own P) the leader may have held for a peer at `t_ns`: its newest
    recorded hulls before, then those logged just after (a race of two links)."""
    later = _logged_within(logged, t_ns, HULL_LOOKAHEAD_NS, seen) if logged is not None else []
    out = []
    for h in list(reversed(seen)) + later:
        pts = np.asarray(h.pts, dtype=float)
        pts = pts if h.theta is None else hull_from_shared(pts, h.theta)
        # Only a rectangle takes a seat at the edges (peer/leader.py decide_seats).
        if table_kind(pts, h.table) == "rectangle":
            out.append(pts)
    return out


def _in_current_frame(hull: Hull, seats: dict[str, int], mode: str | None, n: int | None = None) -> np.ndarray:
    """The hull in the P' of the leader's seats, as peer.leader.Coordination re-expresses it.

    A sender may lag a seat change; its `theta` says which P' it used. `mode` is the
    leader's (it rotates by its own mode, as Coordination.theta_of does: a classroom leader
    to θ = 0); unknown (no Pose of the leader recorded) counts as collaboration when the
    hull's theta is not 0, and as no rotation when it is. `n`: the leader's Seats' (unknown: the
    paper's, highest index + 1).
    """
    pts = np.asarray(hull.pts, dtype=float)
    if mode == "classroom":
        current = 0.0  # a classroom leader puts every table at θ = 0, a collaboration sender's too
    elif (mode is None and hull.theta == 0.0) or hull.peer not in seats:
        return pts
    else:
        current = seat_angle(seats[hull.peer], n or seat_count(seats), "collaboration")
    return pts if current == hull.theta else hull_to_shared(hull_from_shared(pts, hull.theta), current)


def _by_log_time(recording: Recording) -> tuple[dict[str, tuple[list[int], list[Hull]]],
                                                dict[str, tuple[list[int], list[tuple[dict, int]]]]]:
    """Every decodable Hull of the recording per peer and every Seats per leader, each as (log
    times, items) in log order; one read of the file for both."""
    hulls: dict[str, tuple[list[int], list[Hull]]] = {}
    seats: dict[str, tuple[list[int], list[tuple[dict, int]]]] = {}
    for msg in recording.messages():
        if msg.kind != KIND_PUBLICATION:
            continue
        try:
            topic = parse_key(msg.topic).topic
            if topic not in ("hull", "seats"):
                continue
            decoded = decode_for_key(msg.topic, msg.data)
        except ProtocolError:
            continue
        if topic == "hull":
            times, kept = hulls.setdefault(decoded.peer, ([], []))
            kept.append(decoded)
        else:
            times, kept = seats.setdefault(decoded.leader, ([], []))
            kept.append((dict(decoded.seats), int(decoded.n)))
        times.append(msg.log_time_ns)
    return hulls, seats


def _seats_within(logged, t_ns: int, window_ns: int) -> list[tuple[dict, int]]:
    """A leader's Seats logged in (t_ns, t_ns + window_ns]."""
    if logged is None:
        return []
    times, kept = logged
    return kept[bisect.bisect_right(times, t_ns):bisect.bisect_right(times, t_ns + window_ns)]


def _frame_that_reproduces(msg: Intersection, in_frames: list, named: dict[str, list[int]] | None,
                           logged: dict[str, tuple[list[int], list[Hull]]], hulls: dict[str, list[Hull]]):
    """Of the leader's possible seats (as `in_frame` functions), the first under which the members'
    named (else newest) hulls give the recorded polygon; the first when none does (the check then
    reports the difference)."""
    if len(in_frames) == 1:
        return in_frames[0]
    for in_frame in in_frames:
        polygons = {}
        for m in msg.members:
            if named and named.get(m):
                polygons[m] = in_frame(logged[m][1][named[m][0]])
            elif hulls.get(m):
                polygons[m] = in_frame(hulls[m][-1])
            else:
                break
        else:
            pts, area, _ = compute_intersection(polygons)
            if _same(pts, area, msg):
                return in_frame
    return in_frames[0]


def _logged_within(logged: tuple[list[int], list[Hull]], t_ns: int, window_ns: int, seen: list[Hull]) -> list[Hull]:
    """The hulls logged in [t_ns, t_ns + window_ns] that are not among those already `seen`."""
    times, kept = logged
    lo, hi = bisect.bisect_left(times, t_ns), bisect.bisect_right(times, t_ns + window_ns)
    known = {(h.seq, h.t) for h in seen}
    return [h for h in kept[lo:hi] if (h.seq, h.t) not in known]


def _hulls_by_seq(logged: dict[str, tuple[list[int], list[Hull]]]) -> dict[tuple[str, int], list[int]]:
    """(peer, seq) -> the indices into `logged[peer]` of every recorded Hull with that seq, in log order."""
    out: dict[tuple[str, int], list[int]] = {}
    for peer, (_, kept) in logged.items():
        for i, hull in enumerate(kept):
            out.setdefault((peer, hull.seq), []).append(i)
    return out


def _named_hulls(msg: Intersection, logged: dict[str, tuple[list[int], list[Hull]]],
                 by_seq: dict[tuple[str, int], list[int]], t_ns: int) -> dict[str, list[int]]:
    """Per member, the indices into `logged[member]` of the recorded Hulls with the seq the
    Intersection names: those logged before it first, the latest first, then the later ones.
    A peer restarted under its id counts its seqs from 1 again, so one seq can name hulls of
    two runs; the check tries each.
    """
    out: dict[str, list[int]] = {}
    for member, seq in zip(msg.members, msg.hull_seqs, strict=True):
        same = by_seq.get((member, seq), [])
        times = logged[member][0] if same else []
        out[member] = [i for i in reversed(same) if times[i] <= t_ns] + [i for i in same if times[i] > t_ns]
    return out


def _check_named_intersection(report: OfflineReport, msg: Intersection, live: set[str] | None,
                              gone_at: dict[str, int], t_ns: int, in_frame,
                              named: dict[str, list[int]], logged: dict[str, tuple[list[int], list[Hull]]]) -> None:
    """Re-run the leader on the very hulls it names: anything but the recorded polygon is a difference.

    The hulls are the leader's own inputs, so the only membership error left is a member
    the recorder saw leave well before the Intersection; one the recorder has not seen join
    yet is its own lag.
    """
    t_s = t_ns / 1e9
    report.intersections += 1
    report.intersections_named_inputs += 1
    dead = [m for m in msg.members
            if live is not None and m not in live and m in gone_at and t_ns - gone_at[m] > RACE_WINDOW_NS]
    if dead:
        report.membership_differs += 1
        report.differences.append({"what": "intersection members", "log_time_s": t_s, "epoch": msg.epoch,
                                   "recorded": list(msg.members), "error": f"{dead} had left"})
    def polygon_of(member: str, i: int) -> np.ndarray:
        return in_frame(logged[member][1][i])

    found = _reproduce(msg, [named[m] for m in msg.members], polygon_of)
    if found is None:
        report.differences.append(_polygon_difference(msg, t_s, {m: polygon_of(m, named[m][0]) for m in msg.members},
                                                      hull_seqs=dict(zip(msg.members, msg.hull_seqs, strict=True))))
        return
    used = list(zip(msg.members, found[1], strict=True))
    if any(logged[m][0][i] > t_ns for m, i in used):
        report.intersections_exact_with_racing_hull += 1
    else:
        report.intersections_exact += 1
    # A newer hull the recorder had long had: the leader lagged (informational).
    if any(i + 1 < bisect.bisect_right(logged[m][0], t_ns - RACE_WINDOW_NS) for m, i in used):
        report.named_hulls_stale += 1


def _reproduce(msg: Intersection, choices: list[list], polygon_of) -> tuple[int, tuple] | None:
    """The first combination of the members' candidate hulls, in `choices` order, whose
    intersection is the recorded polygon bit for bit: (its rank, the candidates), or None."""
    for rank, combo in enumerate(itertools.islice(itertools.product(*choices), MAX_COMBINATIONS)):
        pts, area, _ = compute_intersection({m: polygon_of(m, c) for m, c in zip(msg.members, combo, strict=True)})
        if _same(pts, area, msg):
            return rank, combo
    return None


def _polygon_difference(msg: Intersection, t_s: float, polygons: dict[str, np.ndarray], **extra) -> dict:
    """A difference entry: the recorded Intersection against the one `polygons` give."""
    pts, area, _ = compute_intersection(polygons)
    return {"what": "intersection", "log_time_s": t_s, "epoch": msg.epoch, **extra,
            "recorded": {"area": msg.area, "pts": [list(p) for p in msg.pts]},
            "recomputed": {"area": area, "pts": pts.tolist()}}


def _check_members(report: OfflineReport, msg: Intersection, hulls: dict[str, list[Hull]],
                   live: set[str] | None, racing: set[str], t_s: float) -> None:
    """Count the Intersection; its members must be live peers the recorder has hulls of (or racing ones)."""
    report.intersections += 1
    usable = sorted(p for p in hulls if live is None or p in live)
    # A hull reaches the leader and the recorder over different links: the leader may not
    # have one the recorder has (late-joiner history still on its way), which is no error.
    # Using a hull the recorder never saw, or one of a peer gone for a while, is one.
    if set(usable) - set(msg.members):
        report.members_from_other_view += 1
    if live is not None and not set(msg.members) - set(usable) <= racing:
        report.membership_differs += 1
        report.differences.append({"what": "intersection members", "log_time_s": t_s, "epoch": msg.epoch,
                                   "recorded": list(msg.members), "recomputed": usable})


def _check_intersection(report: OfflineReport, msg: Intersection, hulls: dict[str, list[Hull]],
                        live: set[str] | None, racing: set[str], t_s: float, in_frame,
                        late: dict[str, list[Hull]]) -> None:
    """An Intersection that does not name its hulls: try the likely ones (see the module docstring)."""
    _check_members(report, msg, hulls, live, racing, t_s)
    missing = [m for m in msg.members if m not in hulls and not late.get(m)]
    if missing:
        report.differences.append({"what": "intersection", "log_time_s": t_s, "epoch": msg.epoch,
                                   "error": f"no recorded hull of {missing}"})
        return
    # Newest hulls first, then earlier ones, then those the recorder logged just after the
    # Intersection (a race of two links).
    choices = [list(reversed(hulls.get(m, []))) + late.get(m, []) for m in msg.members]
    found = _reproduce(msg, choices, lambda _m, h: in_frame(h))
    if found is None:
        newest = {m: in_frame(hulls[m][-1] if m in hulls else late[m][0]) for m in msg.members}
        report.differences.append(_polygon_difference(msg, t_s, newest))
    elif any(any(h is x for x in late.get(m, ())) for m, h in zip(msg.members, found[1], strict=True)):
        report.intersections_exact_with_racing_hull += 1
    elif found[0] == 0:
        report.intersections_exact += 1
    else:
        report.intersections_exact_with_earlier_hull += 1
