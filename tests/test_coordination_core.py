"""The pure coordination core (peer/coordination.py) with a fake clock: events in, messages and a snapshot out."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from coplanar.peer.coordination import (
    GONE_GRACE_S,
    RECONCILE_S,
    SETTLE_S,
    STATUS_PERIOD_S,
    CoordinationCore,
    Lead,
    LocalChanged,
    LocalState,
    MessageIn,
    Notice,
    OwnHull,
    PeerSeen,
    Rejected,
    Tick,
)
from coplanar.shared.geometry import hull_to_shared
from coplanar.shared.protocol import Hull, Intersection, Pose, Seats, Status

T0 = 1_000.0
TABLE = np.array([[-0.6, -0.4], [0.6, -0.4], [0.6, 0.4], [-0.6, 0.4]])


def _of(out, cls):
    return [m for m in out if isinstance(m, cls)]


def _core(peer: str, *live: str, mode: str = "classroom", seating: str = "edges", **kw) -> CoordinationCore:
    core = CoordinationCore(peer, mode, seating=seating, t_open=T0, **kw)
    for p in (peer, *live):
        core.step(PeerSeen(p, True, T0))
    return core


def _hull(peer: str, seq: int, pts=TABLE, theta: float = 0.0, scaled: bool = True, table: str | None = None) -> Hull:
    return Hull(peer, seq, T0, tuple(map(tuple, hull_to_shared(pts, theta).tolist())), 100, 0.001, scaled, theta, table)


def _local(version: int = 1, frame_version: int | None = None, T_SP=None, reason: str | None = None) -> LocalState:
    return LocalState(T_SP=np.eye(4) if T_SP is None else T_SP, hull_xz=TABLE, hull_inliers=100, hull_rms=0.001,
                      hull_version=version, state="ok", fps=30.0, scaled=True, scale=1.0, reason=reason,
                      frame_version=frame_version)


def _pose(peer: str, seq: int, theta: float = 0.0, t: float = T0) -> Pose:
    return Pose(peer=peer, seq=seq, t=t, state="ok", p=(1.0, 0.0, 0.0), q=(0.0, 0.0, 0.0, 1.0), scaled=True,
                mode="collaboration", seat=None, theta=theta)


def test_a_newcomer_settles_before_it_leads_then_seats_the_room():
    core = _core("a")
    assert _of(core.step(Tick(T0 + SETTLE_S / 2)), Lead) == []  # still listening for an existing leader
    out = core.step(Tick(T0 + SETTLE_S + 0.01))
    assert _of(out, Lead) == [Lead(True)]
    (seats,) = _of(out, Seats)
    assert seats.leader == "a" and dict(seats.seats) == {"a": 0} and seats.t == T0 + SETTLE_S + 0.01
    assert core.snapshot.seat == 0 and core.snapshot.leader == "a"
    core.step(PeerSeen("b", True, T0 + 1))
    (seats2,) = _of(core.step(Tick(T0 + 1)), Seats)
    assert dict(seats2.seats) == {"a": 0, "b": 1} and seats2.epoch > seats.epoch
    assert _of(core.step(Tick(T0 + 1.01)), Seats) == []  # nothing changed: nothing sent


def test_seats_on_join_and_leave_keep_the_others_angles():
    core = _core("a", "b", "c")
    core.step(Tick(T0 + 1))
    assert dict(core.coord.seats) == {"a": 0, "b": 1, "c": 2}
    core.step(PeerSeen("b", False, T0 + 2))
    assert "b" in core.live  # a DELETE waits GONE_GRACE_S before it is told apart
    out = core.step(Tick(T0 + 2.01 + GONE_GRACE_S))
    (seats,) = _of(out, Seats)
    assert dict(seats.seats) == {"a": 0, "c": 2} and seats.n == 3 and "b" not in core.live
    assert core.stats.events[-1]["kind"] == "seats"


def test_failover_the_next_smallest_id_leads_above_the_old_epochs():
    core = _core("b", "a")
    core.step(Tick(T0 + 1))
    assert core.snapshot.leader == "a"
    core.step(MessageIn(Seats("a", 7, 2, {"a": 0, "b": 1}, T0 + 1), T0 + 1, T0 + 1))
    assert core.snapshot.seat == 1 and core.snapshot.n == 2
    core.step(PeerSeen("a", False, T0 + 2))
    out = core.step(Tick(T0 + 2.01 + GONE_GRACE_S))
    assert Lead(True) in out and core.snapshot.leader == "b"
    (seats,) = _of(out, Seats)
    assert seats.leader == "b" and seats.epoch > 7 and dict(seats.seats) == {"b": 1}  # b keeps its seat
    assert [(e["kind"], e.get("leader")) for e in core.stats.events if e["kind"] in ("leader", "gone")][-2:] \
        == [("leader", "b"), ("gone", None)]


def test_a_delete_while_the_router_link_is_lost_is_held_then_reconciled():
    core = _core("b", "a")
    core.step(Tick(T0 + 1))
    core.step(PeerSeen("a", False, T0 + 2))
    assert core.watching_link
    out = core.step(Tick(T0 + 2.01 + GONE_GRACE_S, link_lost=True))
    assert _of(out, Notice) and "a" in core.live and core.snapshot.leader == "a"
    assert core.stats.events[-1] == {"t": T0 + 2.01 + GONE_GRACE_S, "kind": "held", "peer": "a"}
    # The router is back and a's token with it: a stays, nothing changed.
    core.step(Tick(T0 + 3, link_lost=False))
    core.step(PeerSeen("a", True, T0 + 3.1))
    core.step(Tick(T0 + 3 + RECONCILE_S + 1))
    assert "a" in core.live and core.snapshot.leader == "a" and not core.watching_link


def test_a_held_peer_whose_token_does_not_come_back_is_let_go():
    core = _core("b", "a")
    core.step(PeerSeen("b", False, T0 + 2))  # our own token's DELETE: our link is gone
    core.step(PeerSeen("a", False, T0 + 2))
    core.step(Tick(T0 + 2.5))  # the session itself has not noticed yet: our own DELETE says it
    assert "a" in core.live
    core.step(PeerSeen("b", True, T0 + 3))  # reconnected
    (back,) = _of(core.step(Tick(T0 + 3)), Notice)
    assert "back" in back.text
    assert "a" in core.live
    out = core.step(Tick(T0 + 3 + RECONCILE_S))
    assert "a" not in core.live and core.snapshot.leader == "b" and Lead(True) in out


def test_the_leader_leaves_uncalibrated_tables_out_while_others_are_in_metres():
    core = _core("a", "b", "c")
    core.step(OwnHull(_hull("a", 1)))
    core.step(MessageIn(_hull("b", 1, 0.5 * TABLE), T0, T0))
    core.step(MessageIn(_hull("c", 1, 0.1 * TABLE, scaled=False), T0, T0))
    (inter,) = _of(core.step(Tick(T0 + 1)), Intersection)
    assert inter.members == ("a", "b") and inter.hull_seqs == (1, 1)
    assert inter.area == pytest.approx(0.25 * 1.2 * 0.8)
    assert core.snapshot.intersection is inter


def test_the_hull_is_republished_when_theta_changes_and_avatars_keyed_on_the_frame():
    core = _core("b", "a", mode="collaboration")
    core.step(LocalChanged(_local(version=1, frame_version=1), T0))
    (h1,) = _of(core.step(Tick(T0 + 0.01)), Hull)
    assert h1.theta == 0.0 and h1.seq == 1
    assert _of(core.step(Tick(T0 + 0.02)), Hull) == []  # same hull, same θ
    core.step(MessageIn(Seats("a", 1, 2, {"a": 0, "b": 1}, T0), T0, T0))
    (h2,) = _of(core.step(Tick(T0 + 0.03)), Hull)
    assert h2.theta == pytest.approx(math.pi) and h2.seq == 2
    assert np.allclose(h2.pts, hull_to_shared(TABLE, math.pi))
    core.step(MessageIn(_pose("a", 1), T0, T0 + 0.004))
    first = core.snapshot.avatars["a"]
    assert core.stats.latency_s["a"][-1] == pytest.approx(0.004)
    # The hull grew (hull_version 2) under the same T_SP version: avatars keep their mapping, the hull goes out.
    moved = np.eye(4)
    moved[:3, 3] = (5.0, 0.0, 0.0)
    core.step(LocalChanged(_local(version=2, frame_version=1, T_SP=moved), T0 + 0.05))
    assert len(_of(core.step(Tick(T0 + 0.06)), Hull)) == 1
    core.step(MessageIn(_pose("a", 2), T0 + 0.07, T0 + 0.07))
    assert np.array_equal(core.snapshot.avatars["a"].T_SC, first.T_SC)
    # A new T_SP version re-maps them.
    core.step(LocalChanged(_local(version=3, frame_version=2, T_SP=moved), T0 + 0.08))
    core.step(MessageIn(_pose("a", 3), T0 + 0.09, T0 + 0.09))
    assert np.allclose(core.snapshot.avatars["a"].T_SC[:3, 3], first.T_SC[:3, 3] + (5.0, 0.0, 0.0))


def test_status_at_one_hertz_and_at_once_on_a_new_reason():
    core = _core("a")
    (s,) = _of(core.step(Tick(T0)), Status)
    assert s.state == "init" and s.leader == "a"
    assert _of(core.step(Tick(T0 + STATUS_PERIOD_S / 2)), Status) == []
    (s,) = _of(core.step(LocalChanged(_local(reason="waiting_for_marker"), T0 + 0.6)), Status)
    assert s.reason == "waiting_for_marker" and s.t == T0 + 0.6
    assert _of(core.step(LocalChanged(_local(reason="waiting_for_marker"), T0 + 0.7)), Status) == []
    assert core.status_due == pytest.approx(T0 + 0.6 + STATUS_PERIOD_S)


def test_hostile_input_is_counted_never_raised():
    core = _core("b", "a")
    core.step(Tick(T0 + 1))
    out = core.step(Rejected("coplanar/r/peer/evil/pose", "too large", 5, T0 + 1))
    assert _of(out, Notice)
    assert _of(core.step(Rejected("not a key", "bad key", 1, T0 + 1.1)), Notice)  # its own sender
    # Logged at most once a minute per sender, every one counted.
    assert core.step(Rejected("coplanar/r/peer/evil/pose", "too large", 1, T0 + 2)) == []
    assert core.stats.rejected == 7 and dict(core.stats.rejected_by_sender) == {"evil": 6, "not a key": 1}
    # A spoofer's Seats and Intersection on the leader's key from a non-leader are kept aside, not taken.
    core.step(MessageIn(Seats("z", 99, 3, {"b": 2}, T0), T0, T0))
    core.step(MessageIn(Intersection("z", 99, T0, ("z",), ((0, 0), (1, 0), (1, 1)), 0.5), T0, T0))
    assert core.snapshot.seat is None and core.snapshot.intersection is None
    # Poses of peers that are not live, lost poses, our own echoes and Statuses change nothing.
    for msg in (_pose("ghost", 1), dataclasses.replace(_pose("a", 1), state="lost"), _pose("b", 1),
                Status(peer="a", t=T0, state="ok", fps=30.0, scaled=True, scale=1.0, leader="a", rejected=0)):
        core.step(MessageIn(msg, T0, T0))
    assert dict(core.snapshot.avatars) == {}
    # An echo of our own hull is not taken from the wire (only what we made, or OwnHull).
    core.step(MessageIn(_hull("b", 50, 9 * TABLE), T0, T0))
    assert "b" not in core.coord.hulls
    # Inbox losses come in with the Tick: a rejection that found the inbox full still counts.
    core.step(Tick(T0 + 3, inbox_dropped=4, rejections_dropped=2))
    assert core.stats.rejected == 9 and core.stats.inbox_dropped == 4
    with pytest.raises(TypeError):
        core.step("not an event")


def test_the_snapshot_is_immutable_and_replaced_whole():
    core = _core("b", "a")
    core.step(LocalChanged(_local(), T0))
    before = core.snapshot
    core.step(MessageIn(_pose("a", 1), T0, T0))
    after = core.snapshot
    assert before is not after and "a" not in before.avatars and "a" in after.avatars
    with pytest.raises(dataclasses.FrozenInstanceError):
        after.theta = 1.0
    with pytest.raises(TypeError):
        after.avatars["x"] = None
    core.step(PeerSeen("a", False, T0 + 1))
    core.step(Tick(T0 + 1.01 + GONE_GRACE_S))
    assert "a" not in core.snapshot.avatars and "a" in after.avatars


def test_summary_has_the_keys_stats_json_readers_use():
    core = _core("a", "b")
    core.step(Tick(T0 + 1))
    s = core.summary()
    assert set(s) >= {"t_open", "latency_ms", "latency_ms_all", "interval_ms", "rejected", "rejected_by_sender",
                      "poses_received", "hulls_published", "inbox_coalesced", "inbox_dropped", "events", "avatars",
                      "leader", "live", "seat", "n", "theta", "seats", "intersection"}
    assert s["leader"] == "a" and s["live"] == ["a", "b"] and s["seats"] == {"a": 0, "b": 1}
