"""recorder/offline.py on small hand-made recordings: each Seats must follow from the seats before it."""

from __future__ import annotations

import pytest

from coplanar.recorder.offline import check_recording
from coplanar.shared.protocol import Seats, key_alive, key_seats
from coplanar.shared.recording import Recording, SessionWriter

ROOM = "offline"
T0 = 1_700_000_000_000_000_000


def _recording(tmp_path, seats: list[Seats]) -> Recording:
    path = tmp_path / "seats.mcap"
    with SessionWriter(path, ROOM) as w:
        for i, peer in enumerate(("a", "b", "c", "d")):
            w.write_liveliness(key_alive(ROOM, peer), True, T0 + i)
        for k, msg in enumerate(seats):
            w.write(key_seats(ROOM), msg.encode(), T0 + (k + 1) * 1_000_000_000)
    return Recording(path)


def test_a_leader_that_ignored_the_previous_seats_is_a_difference(tmp_path):
    first = Seats("a", 1, 3, {"a": 0, "b": 1, "c": 2})
    # b left: c keeps seat 2 (assign_seats from the previous Seats); seat 1 for c means a fresh start.
    fresh = Seats("a", 2, 2, {"a": 0, "c": 1})
    report = check_recording(_recording(tmp_path, [first, fresh]))
    assert report.seats == 2 and report.seats_equal == 1 and not report.ok
    (diff,) = report.differences
    assert diff["what"] == "seats" and diff["recomputed"] == {"n": 3, "seats": {"a": 0, "c": 2}}


def test_stable_seats_and_a_first_seats_from_nothing_are_reproduced(tmp_path):
    first = Seats("a", 1, 3, {"a": 0, "b": 1, "c": 2})
    stable = Seats("a", 2, 3, {"a": 0, "c": 2})
    report = check_recording(_recording(tmp_path, [first, stable]))
    assert report.seats == report.seats_equal == 2 and report.ok and report.differences == []


def test_a_new_leaders_first_seats_may_start_from_nothing_but_not_its_later_ones(tmp_path):
    """Startup: a leads before b's Seats reaches it (seen in live recordings); later it must follow on."""
    by_b = Seats("b", 1, 3, {"b": 0, "c": 1, "d": 2})
    first_by_a = Seats("a", 1, 2, {"a": 0, "d": 1})  # from nothing: from b's Seats d would keep seat 2
    c_back = Seats("a", 2, 3, {"a": 0, "d": 1, "c": 2})  # from a's own seats
    fresh = Seats("a", 3, 2, {"a": 0, "c": 1})  # d left; c had seat 2 in a's own seats
    report = check_recording(_recording(tmp_path, [by_b, first_by_a, c_back, fresh]))
    assert report.seats == 4 and report.seats_equal == 3 and report.leader_differs == 0
    (diff,) = report.differences
    assert diff["epoch"] == 3 and diff["recomputed"] == {"n": 3, "seats": {"a": 0, "c": 2}}


def _leader_recording(tmp_path, hulls, inter, seats: Seats | None = None, mode: str | None = None) -> Recording:
    """a, b and c live; `seats` (if any), the hulls, then the Intersection; `mode`: a Pose of the leader says it."""
    from coplanar.shared.protocol import Pose, key_hull, key_intersection, key_pose

    path = tmp_path / "leader.mcap"
    with SessionWriter(path, ROOM) as w:
        for i, peer in enumerate(("a", "b", "c")):
            w.write_liveliness(key_alive(ROOM, peer), True, T0 + i)
        if mode is not None:
            pose = Pose("a", 1, 1.0, "ok", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True, mode, 0, 0.0)
            w.write(key_pose(ROOM, "a"), pose.encode(), T0 + 5)
        if seats is not None:
            w.write(key_seats(ROOM), seats.encode(), T0 + 10)
        for k, hull in enumerate(hulls):
            w.write(key_hull(ROOM, hull.peer), hull.encode(), T0 + 20 + k)
        w.write(key_intersection(ROOM), inter.encode(), T0 + 1_000_000_000)
    return Recording(path)


def _table_hull(peer: str, table, theta: float, scaled: bool = True):
    from coplanar.shared.geometry import hull_to_shared
    from coplanar.shared.protocol import Hull

    return Hull(peer, 1, 1.0, tuple(map(tuple, hull_to_shared(table, theta).tolist())), 100, 0.01, scaled, theta)


@pytest.mark.parametrize("mode", ["collaboration", "classroom"])
def test_offline_re_expresses_a_lagging_hull_as_the_leader_does(tmp_path, mode):
    import math

    import numpy as np

    from coplanar.peer.leader import compute_intersection
    from coplanar.shared.geometry import hull_from_shared, hull_to_shared, seat_angle
    from coplanar.shared.protocol import Intersection

    table = np.array([[-0.6, -0.4], [0.6, -0.4], [0.6, 0.4], [-0.6, 0.4]])
    seats = Seats("a", 1, 3, {"a": 0, "b": 1, "c": 2})
    # b rotated its table for seat 1 of 2 (θ = π); the leader now seats 3, so b's is re-expressed
    # (a classroom leader puts every table at θ = 0, also one a collaboration peer rotated).
    hulls = [_table_hull("a", table, 0.0), _table_hull("b", 0.8 * table + [0.1, 0.0], math.pi),
             _table_hull("c", 0.9 * table, seat_angle(2, 3, mode))]
    current = {h.peer: seat_angle(seats.seats[h.peer], 3, mode) for h in hulls}
    pts, area, members = compute_intersection(
        {h.peer: hull_to_shared(hull_from_shared(np.asarray(h.pts), h.theta), current[h.peer]) for h in hulls})
    inter = Intersection("a", 2, 2.0, tuple(members), tuple(map(tuple, pts.tolist())), area, (1, 1, 1))
    report = check_recording(_leader_recording(tmp_path, hulls, inter, seats, mode))
    assert report.intersections == report.intersections_exact == 1 and report.ok, report.differences
    # Without the re-expression the polygon differs: the check does see θ.
    pts, area, members = compute_intersection({h.peer: np.asarray(h.pts) for h in hulls})
    unturned = Intersection("a", 2, 2.0, tuple(members), tuple(map(tuple, pts.tolist())), area, (1, 1, 1))
    assert not check_recording(_leader_recording(tmp_path, hulls, unturned, seats, mode)).ok


def test_offline_leaves_an_uncalibrated_table_out_as_the_leader_does(tmp_path):
    import numpy as np

    from coplanar.peer.leader import compute_intersection
    from coplanar.shared.protocol import Intersection

    table = np.array([[-0.6, -0.4], [0.6, -0.4], [0.6, 0.4], [-0.6, 0.4]])
    seats = Seats("a", 1, 3, {"a": 0, "b": 1, "c": 2})
    hulls = [_table_hull("a", table, 0.0), _table_hull("b", 0.8 * table, 0.0), _table_hull("c", 0.1 * table, 0.0,
                                                                                           scaled=False)]
    pts, area, members = compute_intersection({h.peer: np.asarray(h.pts) for h in hulls[:2]})
    assert members == ["a", "b"]
    # A leader that intersected c's table in SLAM units with the others' in metres: the core would not have.
    with_c, c_area, _ = compute_intersection({h.peer: np.asarray(h.pts) for h in hulls})
    claimed = Intersection("a", 2, 2.0, ("a", "b", "c"), tuple(map(tuple, with_c.tolist())), c_area, (1, 1, 1))
    report = check_recording(_leader_recording(tmp_path, hulls, claimed, seats, "classroom"))
    assert not report.ok and report.differences[0]["recomputed"]["area"] == pytest.approx(area)
    # What the leader publishes (a and b) is reproduced; c's unscaled table is the filter's, not a difference.
    inter = Intersection("a", 2, 2.0, tuple(members), tuple(map(tuple, pts.tolist())), area, (1, 1))
    report = check_recording(_leader_recording(tmp_path, hulls, inter, seats, "classroom"))
    assert report.intersections_exact == 1 and report.ok, report.differences


def test_offline_runs_the_core_the_live_peer_runs(tmp_path, monkeypatch):
    from coplanar.peer import coordination, network
    from coplanar.recorder import offline

    assert offline.CoordinationCore is network.CoordinationCore is coordination.CoordinationCore
    made = []
    real_init = coordination.CoordinationCore.__init__

    def counting_init(self, *args, **kwargs):
        made.append(self)
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(coordination.CoordinationCore, "__init__", counting_init)
    report = check_recording(_recording(tmp_path, [Seats("a", 1, 3, {"a": 0, "b": 1, "c": 2})]))
    assert report.ok and made and all(type(c) is coordination.CoordinationCore for c in made)


def test_a_recorded_depth_worker_token_is_neither_a_peer_nor_undecodable(tmp_path):
    from coplanar.shared.protocol import key_depth_worker

    path = tmp_path / "worker.mcap"
    seats = Seats("a", 1, 2, {"a": 0, "b": 1})
    with SessionWriter(path, ROOM) as w:
        for i, peer in enumerate(("a", "b")):
            w.write_liveliness(key_alive(ROOM, peer), True, T0 + i)
        # record --depth: a worker whose id sorts before every peer would otherwise lead the room.
        w.write_liveliness(key_depth_worker("midas_small_256", "A0"), True, T0 + 2)
        w.write(key_seats(ROOM), seats.encode(), T0 + 1_000_000_000)
    report = check_recording(Recording(path))
    assert report.undecodable == 0
    assert report.seats == report.seats_equal == 1 and report.leader_differs == 0 and report.ok


def _square(cx: float, half: float) -> tuple[tuple[float, float], ...]:
    return ((cx - half, -half), (cx + half, -half), (cx + half, half), (cx - half, half))


def _racing_recording(tmp_path, lag_ns: int, hull_seqs: tuple[int, ...] | None = None) -> Recording:
    """a leads (classroom, theta 0); b's second hull reaches the recorder `lag_ns` after the
    Intersection the leader computed from it. `hull_seqs`: what the Intersection says it used."""
    from coplanar.peer.leader import compute_intersection
    from coplanar.shared.protocol import Hull, Intersection, key_hull, key_intersection

    a = Hull("a", 1, 1.0, _square(0.0, 0.5), 100, 0.01, True, 0.0)
    b1 = Hull("b", 1, 1.0, _square(0.3, 0.5), 100, 0.01, True, 0.0)
    b2 = Hull("b", 2, 2.0, _square(0.4, 0.5), 100, 0.01, True, 0.0)
    pts, area, members = compute_intersection({"a": a.pts, "b": b2.pts})
    inter = Intersection("a", 1, 2.0, tuple(members), tuple(map(tuple, pts.tolist())), area, hull_seqs)
    path = tmp_path / "race.mcap"
    with SessionWriter(path, ROOM) as w:
        for i, peer in enumerate(("a", "b")):
            w.write_liveliness(key_alive(ROOM, peer), True, T0 + i)
        w.write(key_hull(ROOM, "a"), a.encode(), T0 + 10)
        w.write(key_hull(ROOM, "b"), b1.encode(), T0 + 20)
        w.write(key_intersection(ROOM), inter.encode(), T0 + 1_000_000_000)
        w.write(key_hull(ROOM, "b"), b2.encode(), T0 + 1_000_000_000 + lag_ns)
    return Recording(path)


def test_a_hull_logged_just_after_the_intersection_made_from_it_is_a_race_not_a_difference(tmp_path):
    report = check_recording(_racing_recording(tmp_path, 0))  # seen in CI: the same nanosecond, after it
    assert report.intersections == report.intersections_exact_with_racing_hull == 1
    assert report.differences == [] and report.ok


def test_a_hull_logged_long_after_the_intersection_is_still_a_difference(tmp_path):
    report = check_recording(_racing_recording(tmp_path, 2_000_000_000))
    assert report.intersections == 1 and report.intersections_exact_with_racing_hull == 0
    assert len(report.differences) == 1 and not report.ok


def test_an_intersection_naming_its_hulls_is_checked_on_them_however_late_they_were_logged(tmp_path):
    # CI saw the recorder log the leader's input hulls more than 100 ms late under load.
    report = check_recording(_racing_recording(tmp_path, 2_000_000_000, hull_seqs=(1, 2)))
    assert report.intersections == report.intersections_named_inputs == 1
    assert report.intersections_exact_with_racing_hull == 1 and report.differences == [] and report.ok


def test_an_intersection_that_does_not_follow_from_the_hulls_it_names_is_a_difference(tmp_path):
    # The polygon is a ∩ b2, but the leader claims b's seq 1: no window may excuse that.
    report = check_recording(_racing_recording(tmp_path, 0, hull_seqs=(1, 1)))
    assert report.intersections == report.intersections_named_inputs == 1 and not report.ok
    (diff,) = report.differences
    assert diff["what"] == "intersection" and diff["hull_seqs"] == {"a": 1, "b": 1}

def _named_recording(tmp_path, events) -> Recording:
    """A hand-made recording of (log offset ns, what) with a and b live; `what` is a Hull or an Intersection."""
    from coplanar.shared.protocol import Hull, key_hull, key_intersection

    path = tmp_path / "named.mcap"
    with SessionWriter(path, ROOM) as w:
        for i, peer in enumerate(("a", "b")):
            w.write_liveliness(key_alive(ROOM, peer), True, T0 + i)
        for dt, what in events:
            if isinstance(what, Hull):
                w.write(key_hull(ROOM, what.peer), what.encode(), T0 + dt)
            elif isinstance(what, tuple):  # ("leave" | "join", peer)
                w.write_liveliness(key_alive(ROOM, what[1]), what[0] == "join", T0 + dt)
            else:
                w.write(key_intersection(ROOM), what.encode(), T0 + dt)
    return Recording(path)


def _hull(peer: str, seq: int, cx: float):
    from coplanar.shared.protocol import Hull

    return Hull(peer, seq, 1.0, _square(cx, 0.5), 100, 0.01, True, 0.0)


def _inter_of(*hulls, seqs=None):
    from coplanar.peer.leader import compute_intersection
    from coplanar.shared.protocol import Intersection

    pts, area, members = compute_intersection({h.peer: h.pts for h in hulls})
    return Intersection("a", 1, 2.0, tuple(members), tuple(map(tuple, pts.tolist())), area,
                        tuple(h.seq for h in hulls) if seqs is None else seqs)


def test_a_restarted_peer_reusing_a_seq_is_checked_on_the_hull_that_reproduces(tmp_path):
    a, old_b, new_b = _hull("a", 1, 0.0), _hull("b", 3, 0.3), _hull("b", 3, 0.45)
    # b's first run published seq 3; b restarted, and its new seq 3 reached the recorder after the Intersection.
    events = [(10, a), (20, old_b), (30, ("leave", "b")), (40, ("join", "b")),
              (1_000_000_000, _inter_of(a, new_b)), (1_000_000_100, new_b)]
    report = check_recording(_named_recording(tmp_path, events))
    assert report.intersections_named_inputs == 1 and report.intersections_exact_with_racing_hull == 1
    assert report.differences == [] and report.ok


def test_a_named_hull_the_recording_lacks_falls_back_to_the_recorded_ones(tmp_path):
    # A recorder started late got only b's newest hull (seq 5); the leader's cached Intersection
    # names seq 4, whose polygon was the same (the leader publishes only changed areas).
    a, b4, b5 = _hull("a", 1, 0.0), _hull("b", 4, 0.3), _hull("b", 5, 0.3)
    events = [(10, a), (20, b5), (1_000_000_000, _inter_of(a, b4))]
    report = check_recording(_named_recording(tmp_path, events))
    assert report.named_hulls_not_recorded == 1 and report.intersections_exact == 1 and report.ok


def test_a_leader_intersecting_a_long_superseded_hull_is_counted(tmp_path):
    a, b1, b2 = _hull("a", 1, 0.0), _hull("b", 1, 0.3), _hull("b", 2, 0.4)
    events = [(10, a), (20, b1), (30, b2), (2_000_000_000, _inter_of(a, b1))]
    report = check_recording(_named_recording(tmp_path, events))
    assert report.intersections_exact == 1 and report.named_hulls_stale == 1
    fresh = [(10, a), (20, b1), (1_900_000_000, b2), (2_000_000_000, _inter_of(a, b1))]  # b2 just in: a race
    assert check_recording(_named_recording(tmp_path, fresh)).named_hulls_stale == 0
