"""Pure coordination logic: election, stable seats, the shared area, epochs."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from coplanar.peer.leader import (
    EDGE_SEATS,
    Coordination,
    assign_edge_seats,
    assign_seats,
    compute_intersection,
    decide_seats,
    elect_leader,
    seat_count,
    shared_area,
    table_rectangle,
)
from coplanar.shared.geometry import hull_to_shared
from coplanar.shared.protocol import Intersection, Seats


def rect(cx, cz, w, d):
    return np.array([[cx - w / 2, cz - d / 2], [cx + w / 2, cz - d / 2], [cx + w / 2, cz + d / 2],
                     [cx - w / 2, cz + d / 2]])


def test_smallest_live_id_leads():
    assert elect_leader(["carol", "alice", "bob"]) == "alice"
    assert elect_leader([]) is None


def test_seats_first_assignment_in_id_order():
    assert assign_seats({}, ["c", "a", "b"]) == {"a": 0, "b": 1, "c": 2}


def test_seats_leave_keeps_others_and_n():
    seats = assign_seats({}, ["a", "b", "c"])
    after = assign_seats(seats, ["a", "c"])
    assert after == {"a": 0, "c": 2}
    assert seat_count(after) == 3  # c's angle does not move when b leaves


def test_seats_join_fills_hole_then_grows():
    seats = {"a": 0, "c": 2}
    after = assign_seats(seats, ["a", "c", "d"])
    assert after == {"a": 0, "c": 2, "d": 1}
    grown = assign_seats(after, ["a", "c", "d", "b"])
    assert grown["b"] == 3 and {k: grown[k] for k in ("a", "c", "d")} == after
    assert seat_count(grown) == 4


def test_seats_duplicate_claim_goes_to_smaller_id():
    assert assign_seats({"a": 0, "b": 0}, ["a", "b"]) == {"a": 0, "b": 1}


def test_intersection_matches_shapely():
    hulls = {"a": rect(0, 0, 1.2, 0.8), "b": rect(0.1, 0.05, 0.9, 0.9), "c": rect(-0.05, 0, 1.6, 0.6)}
    pts, area, members = compute_intersection(hulls)
    expected = Polygon(hulls["a"]).intersection(Polygon(hulls["b"])).intersection(Polygon(hulls["c"]))
    assert members == ["a", "b", "c"]
    assert area == pytest.approx(expected.area, rel=1e-9)
    assert Polygon(pts).symmetric_difference(expected).area < 1e-9


def test_intersection_skips_degenerate_and_handles_disjoint():
    pts, area, members = compute_intersection({"a": rect(0, 0, 1, 1), "b": np.zeros((0, 2)),
                                               "c": np.array([[0, 0], [1, 1]])})
    assert members == ["a"] and area == pytest.approx(1.0)
    pts, area, members = compute_intersection({"a": rect(0, 0, 1, 1), "b": rect(5, 5, 1, 1)})
    assert area == 0.0 and len(pts) == 0 and members == ["a", "b"]
    assert compute_intersection({})[2] == []


def test_leader_publishes_increasing_epochs_only_on_change():
    c = Coordination("a", seating="paper")
    c.set_live(["a", "b"])
    s1 = c.leader_seats(1.0)
    assert s1 is not None and s1.seats == {"a": 0, "b": 1} and s1.n == 2
    assert c.leader_seats(1.1) is None  # nothing changed
    c.set_hull("a", rect(0, 0, 1, 1))
    c.set_hull("b", rect(0.5, 0, 1, 1))
    i1 = c.leader_intersection(1.2)
    assert i1 is not None and i1.epoch > s1.epoch and i1.area == pytest.approx(0.5)
    assert c.leader_intersection(1.3) is None
    c.set_live(["a", "b", "c"])
    s2 = c.leader_seats(1.4)
    assert s2 is not None and s2.epoch > i1.epoch and s2.seats["c"] == 2


def test_leader_names_the_hull_seqs_it_intersected_only_when_it_knows_them_all():
    c = Coordination("a")
    c.set_live(["a", "b", "c"])
    c.set_hull("a", rect(0, 0, 1, 1), seq=4)
    c.set_hull("b", rect(0.5, 0, 1, 1), seq=9)
    c.set_hull("c", rect(0, 0, 1, 1), scaled=False, seq=2)  # not a member: SLAM units
    inter = c.leader_intersection(1.0)
    assert inter.members == ("a", "b") and inter.hull_seqs == (4, 9)
    assert Intersection.decode(inter.encode()) == inter
    c.set_hull("b", rect(0.25, 0, 1, 1))  # from a caller that has no seq
    inter = c.leader_intersection(2.0)
    assert inter.members == ("a", "b") and inter.hull_seqs is None


def test_follower_keeps_newest_from_current_leader_and_new_leader_goes_above():
    c = Coordination("b", seating="paper")
    c.set_live(["a", "b", "c"])
    assert c.leader == "a" and not c.is_leader
    assert c.accept_seats(Seats(leader="a", epoch=7, n=3, seats={"a": 0, "b": 1, "c": 2}))
    assert not c.accept_seats(Seats(leader="a", epoch=6, n=3, seats={"a": 0, "b": 2, "c": 1}))
    assert c.seat_of("b") == 1
    assert not c.accept_intersection(Intersection(leader="c", epoch=99, t=0.0, members=(), pts=(), area=0.0))
    assert c.accept_intersection(Intersection(leader="a", epoch=8, t=0.0, members=(), pts=(), area=0.0))
    assert not c.accept_intersection(Intersection(leader="a", epoch=8, t=0.0, members=(), pts=(), area=0.0))
    # The leader dies: b takes over, keeps the seats, and starts above every epoch it saw (99).
    assert c.set_live(["b", "c"])
    assert c.is_leader
    s = c.leader_seats(2.0)
    assert s is not None and s.epoch > 99 and s.seats == {"b": 1, "c": 2} and s.n == 3


def test_collaboration_angles_unchanged_by_leave():
    seats = assign_seats({}, ["a", "b", "c"])
    after = assign_seats(seats, ["a", "c"])
    theta = 2 * math.pi * after["c"] / seat_count(after)
    assert theta == pytest.approx(2 * math.pi * 2 / 3)


def test_new_leaders_message_before_the_old_leaders_delete_is_kept():
    c = Coordination("c")
    c.set_live(["a", "b", "c"])
    c.accept_seats(Seats(leader="a", epoch=5, n=3, seats={"a": 0, "b": 1, "c": 2}))
    # b saw a's DELETE first and already published; c still believes a leads.
    assert not c.accept_seats(Seats(leader="b", epoch=6, n=3, seats={"b": 1, "c": 2}))
    assert not c.accept_intersection(Intersection(leader="b", epoch=7, t=0.0, members=("b", "c"),
                                                  pts=((0, 0), (1, 0), (0, 1)), area=0.5))
    assert c.set_live(["b", "c"])
    seats, inter = c.adopt_pending()
    assert seats is not None and c.seats == {"b": 1, "c": 2}
    assert inter is not None and c.intersection.epoch == 7


def test_stale_message_from_a_lonely_start_is_not_adopted():
    c = Coordination("c")
    c.set_live(["b", "c"])
    # b started alone and led for a moment (epoch 1) before it saw a.
    c.accept_seats(Seats(leader="b", epoch=1, n=1, seats={"b": 0}))
    c.set_live(["a", "b", "c"])
    assert c.accept_seats(Seats(leader="a", epoch=9, n=3, seats={"a": 0, "b": 1, "c": 2}))
    c.set_live(["b", "c"])
    seats, _ = c.adopt_pending()
    assert seats is None and c.seats == {"a": 0, "b": 1, "c": 2}


def test_leader_re_expresses_a_hull_sent_under_old_seats():
    c = Coordination("a", seating="paper")
    c.set_live(["a", "b"])
    c.leader_seats(0.0)  # a:0, b:1 of n=2 -> b's theta is pi
    table_b = rect(0.3, 0.0, 1.0, 0.6)
    # b rotated its table-frame hull with theta 0 (before it heard of its seat).
    c.set_hull("b", table_b, theta=0.0)
    np.testing.assert_allclose(c.hull_in_current_frame("b"), hull_to_shared(table_b, math.pi), atol=1e-12)
    c.set_hull("a", rect(0.0, 0.0, 2.0, 2.0), theta=0.0)
    inter = c.leader_intersection(0.1)
    expected = Polygon(rect(0.0, 0.0, 2.0, 2.0)).intersection(Polygon(hull_to_shared(table_b, math.pi)))
    assert inter.area == pytest.approx(expected.area, rel=1e-9)


def test_uncalibrated_table_is_left_out_while_others_are_in_metres():
    c = Coordination("a")
    c.set_live(["a", "b", "c"])
    c.set_hull("a", rect(0, 0, 1.0, 1.0))
    c.set_hull("b", rect(0, 0, 0.8, 0.8))
    c.set_hull("c", rect(0, 0, 0.1, 0.1), scaled=False)  # SLAM units: not comparable
    inter = c.leader_intersection(0.0)
    assert inter.members == ("a", "b") and inter.area == pytest.approx(0.64)
    c.set_hull("c", rect(0, 0, 0.5, 0.5), scaled=True)  # c calibrated its scale
    inter = c.leader_intersection(0.1)
    assert inter.members == ("a", "b", "c") and inter.area == pytest.approx(0.25)


# --- seats at the edges of rectangular tables (issue 14) -----------------------------------------


def table(depth, width):
    """A table's outline in its own edge-aligned frame: depth along x (away from the user), width along z."""
    return rect(0.0, 0.0, depth, width)


def test_a_rectangle_is_told_from_other_outlines():
    assert table_rectangle(table(0.8, 1.2)) == pytest.approx((-0.4, 0.4, -0.6, 0.6))
    assert table_rectangle(table(0.8, 1.2)[::-1]) is not None  # either orientation
    assert table_rectangle(rect(0.3, 0.0, 0.8, 1.2)) is not None  # classroom: origin on the user's edge
    turned = hull_to_shared(table(0.8, 1.2), math.radians(10))
    assert table_rectangle(turned) is None  # not along P's axes
    assert table_rectangle(hull_to_shared(table(0.8, 1.2), math.pi / 2)) is not None
    disc = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 24, endpoint=False)),
                            np.sin(np.linspace(0, 2 * np.pi, 24, endpoint=False))]) * 0.5
    assert table_rectangle(disc) is None
    assert table_rectangle(np.array([[0, 0], [1, 0], [1, 1], [0.5, 1.5]])) is None


def test_the_demo_tables_share_their_best_area_with_seats_at_the_edges():
    # alice at a long edge of 1.2 x 0.8, bob at a long edge of 1.6 x 0.9, carol at 1.0 x 1.0.
    tables = {"alice": table(0.8, 1.2), "bob": table(0.9, 1.6), "carol": table(1.0, 1.0)}
    seats = {}
    for joined in (["alice"], ["alice", "bob"], ["alice", "bob", "carol"]):
        before = dict(seats)
        seats = assign_edge_seats(seats, joined, {p: tables[p] for p in joined})
        assert {p: seats[p] for p in before} == before  # nobody seated moves
    assert seats["alice"] == 3 and seats["bob"] == 1  # two users face each other, long edges aligned
    assert max(seats.values()) + 1 == EDGE_SEATS  # the first user's seat 3: n is also the highest index + 1
    assert shared_area(tables, seats, EDGE_SEATS) == pytest.approx(1.0 * 0.8)
    # The paper's 120° shares less of the same (centred, edge-aligned) tables.
    paper = {p: hull_to_shared(t, 2 * math.pi * i / 3) for i, (p, t) in enumerate(sorted(tables.items()))}
    assert compute_intersection(paper)[1] < 0.9 * 0.8


def test_a_table_turned_the_other_way_takes_the_seat_at_90_degrees():
    # bob sits at a short edge: his depth is the long side. Facing alice would cross the tables.
    tables = {"alice": table(0.8, 1.2), "bob": table(1.6, 0.9)}
    seats = assign_edge_seats({"alice": 0}, ["alice", "bob"], tables)
    assert seats["bob"] in (1, 3)
    assert shared_area(tables, seats, EDGE_SEATS) == pytest.approx(0.8 * 1.2)  # his width along alice's depth


def test_newcomers_at_once_take_the_best_of_every_way_to_seat_them():
    rng = np.random.default_rng(5)
    for _ in range(20):
        tables = {p: table(*rng.uniform(0.5, 2.0, 2)) for p in "abcd"}
        seats = assign_edge_seats({"a": int(rng.integers(0, 4))}, "abcd", tables)
        assert sorted(seats.values()) == [0, 1, 2, 3]
        best = 0.0
        free = [k for k in range(4) if k != seats["a"]]
        for choice in itertools.permutations(free):
            trial = {"a": seats["a"], **dict(zip("bcd", choice, strict=True))}
            best = max(best, shared_area(tables, trial, EDGE_SEATS))
        assert shared_area(tables, seats, EDGE_SEATS) == pytest.approx(best, rel=1e-9)


def test_seated_users_never_move_whoever_joins_or_leaves():
    rng = np.random.default_rng(11)
    for _ in range(30):
        tables = {p: table(*rng.uniform(0.5, 2.0, 2)) for p in "abcdef"}
        seats: dict[str, int] = {}
        live: set[str] = set()
        for _step in range(12):
            p = str(rng.choice(list("abcd")))
            live ^= {p}
            before = {q: s for q, s in seats.items() if q in live}
            seats, n = decide_seats(seats, live, {q: tables[q] for q in live}, "collaboration")
            assert n == (EDGE_SEATS if seats else 0) and set(seats) == live
            assert {q: seats[q] for q in before} == before


def test_a_round_table_or_a_fifth_user_falls_back_to_the_papers_angles():
    disc = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 24, endpoint=False)),
                            np.sin(np.linspace(0, 2 * np.pi, 24, endpoint=False))]) * 0.5
    seats, n = decide_seats({}, ["a", "b", "c"], {"a": table(0.8, 1.2), "b": disc}, "collaboration")
    assert seats == {"a": 0, "b": 1, "c": 2} and n == 3  # θ = 360°/N · i, c seated without a table
    four = {p: table(1.0, 1.0) for p in "abcd"}
    seats, n = decide_seats({}, "abcd", four, "collaboration")
    assert n == EDGE_SEATS and sorted(seats.values()) == [0, 1, 2, 3]
    grown, n = decide_seats(seats, "abcde", {**four, "e": table(1, 1)}, "collaboration")
    assert n == 5 and grown["e"] == 4 and {p: grown[p] for p in "abcd"} == seats
    # Classroom mode and a paper-frame leader keep the paper's rule.
    assert decide_seats({}, ["a", "b"], {}, "classroom") == ({"a": 0, "b": 1}, 2)
    assert decide_seats({}, ["a", "b"], four, "collaboration", seating="paper") == ({"a": 0, "b": 1}, 2)


def test_the_leader_seats_a_peer_once_its_table_is_known():
    c = Coordination("a")
    c.set_live(["a", "b"])
    first = c.leader_seats(1.0)
    assert first is not None and first.seats == {} and first.n == 0
    c.set_hull("a", table(0.8, 1.2), theta=0.0)
    s1 = c.leader_seats(1.1)
    assert s1.seats == {"a": 3} and s1.n == EDGE_SEATS and c.seat_of("b") is None
    # b sent its table before it had a seat (θ = 0); the leader seats it where the area is largest.
    c.set_hull("b", table(1.6, 0.9), theta=0.0)
    s2 = c.leader_seats(1.2)
    assert s2.epoch > s1.epoch and s2.seats["a"] == 3 and s2.seats["b"] in (0, 2) and s2.n == EDGE_SEATS
    assert c.theta_of("b", 0.0) == pytest.approx(math.pi / 2 * s2.seats["b"])
    inter = c.leader_intersection(1.3)
    assert inter.area == pytest.approx(0.8 * 1.2)
    assert c.leader_seats(1.4) is None  # nothing changed
    # A follower takes n from the Seats message, not from the highest index.
    f = Coordination("b")
    f.set_live(["a", "b"])
    assert f.accept_seats(s2) and f.n() == EDGE_SEATS


def test_a_tie_leaves_both_kinds_of_edges_for_whoever_comes_next():
    # carol's square comes first, then alice's table: any edge shares the same with carol, but
    # across from carol only edges of one kind would be left, and bob could not align with alice.
    tables = {"alice": table(0.8, 1.2), "bob": table(0.9, 1.6), "carol": table(1.0, 1.0)}
    seats = assign_edge_seats({}, ["carol"], {"carol": tables["carol"]})
    seats = assign_edge_seats(seats, ["carol", "alice"], {p: tables[p] for p in ("carol", "alice")})
    assert (seats["alice"] - seats["carol"]) % 2 == 1
    seats = assign_edge_seats(seats, ["carol", "alice", "bob"], tables)
    assert shared_area(tables, seats, EDGE_SEATS) == pytest.approx(1.0 * 0.8)


def test_a_table_still_unknown_waits_and_points_mean_the_papers_rule():
    c = Coordination("a")
    c.set_live(["a", "b"])
    c.set_hull("a", table(0.8, 1.2), theta=0.0, table="rectangle")
    blob = np.array([[0.0, 0.0], [0.5, -0.1], [0.6, 0.4], [0.1, 0.5], [-0.2, 0.3]])
    c.set_hull("b", blob, theta=0.0, table="unknown")  # b's peer has not told its table yet
    s = c.leader_seats(1.0)
    assert s.seats == {"a": 3} and s.n == EDGE_SEATS
    c.set_hull("b", table(0.9, 1.6), theta=0.0, table="rectangle")
    s = c.leader_seats(1.1)
    assert s.seats == {"a": 3, "b": 1} and s.n == EDGE_SEATS
    # A table that is not a rectangle (said, or, from a peer that does not say, seen) seats by the paper.
    assert decide_seats({}, ["a", "b"], {"a": table(1, 1), "b": blob}, "collaboration",
                        kinds={"a": "rectangle", "b": "points"}) == ({"a": 0, "b": 1}, 2)
    assert decide_seats({}, ["a", "b"], {"a": table(1, 1), "b": blob}, "collaboration")[1] == 2
    assert decide_seats({}, ["a", "b"], {"a": table(1, 1), "b": table(1, 2)}, "collaboration")[1] == EDGE_SEATS
