"""`coplanar replay --offline`: re-run the recorded leader over a recording and compare.

The re-run is the peer's own coordination core (peer/coordination.py `CoordinationCore`, the
object every live peer runs), put in the recorded leader's role at the moment of each recorded
Seats and Intersection (`rerun_leader`): it is told the peers the leader saw live, the seats it
held, and the Hulls it had (with their θ, `scaled` and `table`), and after one Tick it holds
what that leader decides. So the seating rule, the unscaled-hull filter, the re-expression of a
hull sent under older seats and the mode's effect are the leader's by construction, not a copy:
- at each recorded Intersection: the core's intersection of the members' recorded hulls must
  give `pts` and `area` bit for bit, and every member must be a live peer with a recorded hull
  (the leader may lack a hull the recorder already has, which is counted but is no difference);
  the seats it held are its last recorded Seats (else any leader's last), or one it published
  just after (the two go out in the same tick, so the recorder may log them either way);
- at each recorded Seats: the core, seeded with the seats the leader started from (its own last
  Seats, the last of any leader, or — for a leader's first Seats — none) and the seated peers'
  recorded tables, must decide the recorded assignment and `n`, and lead. The wire does not say
  which seating (peer/leader.py SEATINGS) a leader ran: each is tried.

The leader's mode (`leader_modes`, the one place it is decided): what its recorded Poses say; a
leader without a recorded Pose is re-run in each mode, and a decision is reproduced when one
mode reproduces it.

The recorder receives a hull, a liveliness change and the leader's reaction over separate
links, so a hull published before an Intersection may reach the recorder after it. An
Intersection that names its inputs (`hull_seqs`, sent by this implementation) is re-run on
exactly those hulls, wherever in the recording the recorder logged them; a named hull
older than one the recorder had for RACE_WINDOW_NS is counted (a leader that lagged). For
an Intersection that does not name them (older leaders), or whose named hulls the
recording lacks (a recorder started late gets only each peer's newest hull), the check
accepts, for each member, the newest hull recorded before it, the one before that, or one
the recorder logged at most HULL_LOOKAHEAD_NS (100 ms) after it, and says when it had to.
The seats check takes the seated peers' tables the same way.
"""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from coplanar.peer.coordination import SETTLE_S, CoordinationCore, MessageIn, OwnHull, PeerSeen, Tick
from coplanar.peer.leader import SEATINGS
from coplanar.shared.geometry import MODES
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


def rerun_leader(leader: str, mode: str, *, seating: str, t: float, live: Iterable[str],
                 previous: Seats | None, hulls: Iterable[Hull]) -> CoordinationCore:
    """The coordination core in `leader`'s role at time `t` (seconds), settled: the peers it saw
    `live`, the seats it held (`previous`: a recorded Seats, its own or another leader's, which seeds
    it as it seeds a live leader; None: none yet) and the Hulls it had (its own among them). After
    one Tick it holds what the leader decides: `coord.seats`, `coord.n()`, `coord.intersection`."""
    core = CoordinationCore(leader, mode, seating=seating, t_open=t - 2 * SETTLE_S, keep_avatars=False,
                            keep_events=False)
    for peer in sorted(set(live) | {leader}):
        core.step(PeerSeen(peer, True, t))
    if previous is not None:
        core.step(MessageIn(previous, t, t))
    for hull in hulls:
        core.step(OwnHull(hull) if hull.peer == leader else MessageIn(hull, t, t))
    core.step(Tick(t))
    return core


def leader_modes(modes: dict[str, str], leader: str) -> tuple[str, ...]:
    """The modes to re-run `leader` in: the one its recorded Poses say, else each (see the module docstring)."""
    return (modes[leader],) if leader in modes else MODES


@dataclass(frozen=True)
class _Moment:
    """What the recorded leader held when it published an Intersection: its mode, seats and live peers."""

    leader: str
    mode: str
    seating: str
    seats: Seats | None
    t: float

    def rerun(self, hulls: dict[str, Hull]) -> Intersection:
        live = set(hulls) | set(self.seats.seats if self.seats is not None else ())
        core = rerun_leader(self.leader, self.mode, seating=self.seating, t=self.t, live=live,
                            previous=self.seats, hulls=hulls.values())
        return core.coord.intersection


def _moments(msg: Intersection, modes: tuple[str, ...], frames: list[Seats | None], t: float) -> list[_Moment]:
    """Every way the leader may have stood: each mode, each seats it may have held, each seating
    (the wire does not say which a leader ran; an empty Seats, say, is the edges' before any table
    is known, and the paper's would seat everyone)."""
    return [_Moment(msg.leader, mode, seating, seats, t) for mode in modes for seats in frames for seating in SEATINGS]


def check_recording(recording: Recording) -> OfflineReport:
    """Walk the recording once in receive order, re-deciding every Seats and Intersection."""
    report = OfflineReport()
    live: set[str] = set()
    saw_liveliness = False
    hulls: dict[str, list[Hull]] = {}  # per peer, newest last
    changed_at: dict[str, int] = {}  # log time of each peer's last join, leave or first hull
    last_seats: Seats | None = None  # the last Seats of any leader
    seats_by_leader: dict[str, Seats] = {}  # each leader's last Seats
    modes: dict[str, str] = {}  # per peer, from its Poses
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
            tables = {m: list(reversed(hulls.get(m, []))) + _logged_within(upcoming[m], msg.log_time_ns,
                                                                          HULL_LOOKAHEAD_NS, hulls.get(m, []))
                      if m in upcoming else list(reversed(hulls.get(m, []))) for m in decoded.seats}
            _check_seats(report, decoded, seats_by_leader.get(decoded.leader), last_seats,
                         leader_modes(modes, decoded.leader), live if saw_liveliness else None, t_s, tables)
            last_seats = seats_by_leader[decoded.leader] = decoded
        elif isinstance(decoded, Intersection):
            frames = [seats_by_leader.get(decoded.leader, last_seats)]
            frames += _seats_within(seats_log.get(decoded.leader), msg.log_time_ns, HULL_LOOKAHEAD_NS)
            moments = _moments(decoded, leader_modes(modes, decoded.leader), frames, t_s)
            named = _named_hulls(decoded, upcoming, by_seq, msg.log_time_ns) if decoded.hull_seqs is not None else None
            moment = _moment_that_reproduces(decoded, moments, named, upcoming, hulls)
            if decoded.hull_seqs is not None:
                if all(named.values()):
                    _check_named_intersection(report, decoded, live if saw_liveliness else None, gone_at,
                                              msg.log_time_ns, moment, named, upcoming)
                    continue
                report.named_hulls_not_recorded += 1
            racing = {p for p, t in changed_at.items() if msg.log_time_ns - t <= RACE_WINDOW_NS}
            late = {m: _logged_within(upcoming[m], msg.log_time_ns, HULL_LOOKAHEAD_NS, hulls.get(m, []))
                    for m in decoded.members if m in upcoming}
            _check_intersection(report, decoded, hulls, live if saw_liveliness else None, racing, t_s, moment,
                                late)
    report.damage = recording.damage
    return report


def _check_seats(report: OfflineReport, msg: Seats, own: Seats | None, last_any: Seats | None,
                 modes: tuple[str, ...], live: set[str] | None, t_s: float, tables: dict[str, list[Hull]]) -> None:
    """Seats name the peers their leader seated, so its decision can be re-run from them.

    The seats the leader started from are its own last Seats, or the last one it heard from
    another leader (a new leader seeds from the old one), or none, but only for a leader's first
    Seats: at startup it may decide before any other leader's Seats reaches it. A leader that
    forgot its own seats is a difference. `tables`: per seated peer, the recorded Hulls the leader
    may have had (newest first, then those logged just after), for seats at the edges.
    """
    report.seats += 1
    seated = set(msg.seats)
    if live is not None and seated != live:
        report.seats_from_other_view += 1
    peers = sorted(seated)
    choices = [tables.get(p) or [None] for p in peers]
    starts = [s for s in (own, last_any) if s is not None] + ([None] if own is None else [])
    first = None
    for previous in starts:
        for mode in modes:
            for seating in SEATINGS[::-1]:  # the paper's first: a difference is reported against it
                for combo in itertools.islice(itertools.product(*choices), MAX_COMBINATIONS):
                    core = rerun_leader(msg.leader, mode, seating=seating, t=t_s, live=seated, previous=previous,
                                        hulls=[h for h in combo if h is not None])
                    if first is None:
                        first = core
                        if core.coord.leader != msg.leader:
                            report.leader_differs += 1
                            report.differences.append({"what": "seats leader", "log_time_s": t_s,
                                                       "recorded": msg.leader, "recomputed": core.coord.leader})
                    if dict(core.coord.seats) == dict(msg.seats) and core.coord.n() == msg.n:
                        report.seats_equal += 1
                        return
    report.differences.append({"what": "seats", "log_time_s": t_s, "epoch": msg.epoch,
                               "recorded": {"n": msg.n, "seats": dict(msg.seats)},
                               "recomputed": {"n": first.coord.n(), "seats": dict(first.coord.seats)}})


def _by_log_time(recording: Recording) -> tuple[dict[str, tuple[list[int], list[Hull]]],
                                                dict[str, tuple[list[int], list[Seats]]]]:
    """Every decodable Hull of the recording per peer and every Seats per leader, each as (log
    times, items) in log order; one read of the file for both."""
    hulls: dict[str, tuple[list[int], list[Hull]]] = {}
    seats: dict[str, tuple[list[int], list[Seats]]] = {}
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
            kept.append(decoded)
        times.append(msg.log_time_ns)
    return hulls, seats


def _seats_within(logged, t_ns: int, window_ns: int) -> list[Seats]:
    """A leader's Seats logged in (t_ns, t_ns + window_ns]."""
    if logged is None:
        return []
    times, kept = logged
    return kept[bisect.bisect_right(times, t_ns):bisect.bisect_right(times, t_ns + window_ns)]


def _moment_that_reproduces(msg: Intersection, moments: list[_Moment], named: dict[str, list[int]] | None,
                            logged: dict[str, tuple[list[int], list[Hull]]], hulls: dict[str, list[Hull]]) -> _Moment:
    """Of the ways the leader may have stood, the first under which the members' named (else newest)
    hulls give the recorded polygon; the first when none does (the check then reports the difference)."""
    if len(moments) == 1:
        return moments[0]
    chosen = {}
    for m in msg.members:
        if named and named.get(m):
            chosen[m] = logged[m][1][named[m][0]]
        elif hulls.get(m):
            chosen[m] = hulls[m][-1]
        else:
            return moments[0]
    for moment in moments:
        if _same_as(moment.rerun(chosen), msg):
            return moment
    return moments[0]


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
                              gone_at: dict[str, int], t_ns: int, moment: _Moment,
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
    def hull_of(member: str, i: int) -> Hull:
        return logged[member][1][i]

    found = _reproduce(msg, [named[m] for m in msg.members], hull_of, moment)
    if found is None:
        first = moment.rerun({m: hull_of(m, named[m][0]) for m in msg.members})
        report.differences.append(_polygon_difference(msg, t_s, first,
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


def _same_as(recomputed: Intersection | None, msg: Intersection) -> bool:
    return recomputed is not None and _same(np.asarray(recomputed.pts, dtype=float), recomputed.area, msg)


def _reproduce(msg: Intersection, choices: list[list], hull_of, moment: _Moment) -> tuple[int, tuple] | None:
    """The first combination of the members' candidate hulls, in `choices` order, from which the
    leader (re-run at `moment`) intersects the recorded polygon bit for bit: (its rank, the
    candidates), or None."""
    for rank, combo in enumerate(itertools.islice(itertools.product(*choices), MAX_COMBINATIONS)):
        hulls = {m: hull_of(m, c) for m, c in zip(msg.members, combo, strict=True)}
        if _same_as(moment.rerun(hulls), msg):
            return rank, combo
    return None


def _polygon_difference(msg: Intersection, t_s: float, recomputed: Intersection | None, **extra) -> dict:
    """A difference entry: the recorded Intersection against the re-run leader's."""
    return {"what": "intersection", "log_time_s": t_s, "epoch": msg.epoch, **extra,
            "recorded": {"area": msg.area, "pts": [list(p) for p in msg.pts]},
            "recomputed": None if recomputed is None else {"area": recomputed.area,
                                                           "pts": [list(p) for p in recomputed.pts]}}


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
                        live: set[str] | None, racing: set[str], t_s: float, moment: _Moment,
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
    found = _reproduce(msg, choices, lambda _m, h: h, moment)
    if found is None:
        newest = {m: hulls[m][-1] if m in hulls else late[m][0] for m in msg.members}
        report.differences.append(_polygon_difference(msg, t_s, moment.rerun(newest)))
    elif any(any(h is x for x in late.get(m, ())) for m, h in zip(msg.members, found[1], strict=True)):
        report.intersections_exact_with_racing_hull += 1
    elif found[0] == 0:
        report.intersections_exact += 1
    else:
        report.intersections_exact_with_earlier_hull += 1
