"""The peer's coordination thread in one process: a bounded inbox, decoding off Zenoh's threads,
consistent snapshots, and Status reasons. Real Zenoh sessions on loopback (explicit endpoints,
no multicast); the peer under test is a PeerNetwork + CoordinationLoop, the others are plain
sessions publishing on the protocol's keys.
"""

from __future__ import annotations

import math
import sys
import threading
import time
import tracemalloc

import numpy as np
import pytest

from coplanar.peer.coordination import EVENTS_KEPT, CoordinationCore, LocalState
from coplanar.peer.network import CoordinationLoop, EventInbox, PeerNetwork
from coplanar.shared.geometry import hull_from_shared, hull_to_shared, seat_angle
from coplanar.shared.net import free_ports, loopback_config, open_session
from coplanar.shared.protocol import Hull, Intersection, Pose, Seats, Status, key_hull, key_pose, key_status

pytestmark = pytest.mark.timeout(120)
ROOM = "inboxtest"


@pytest.fixture
def sessions():
    """Two connected sessions, the peer's own ("b") and another's, and the port the peer's listens on."""
    port_b, port_o = free_ports(2)
    own = open_session(loopback_config(port_b))
    other = open_session(loopback_config(port_o, [port_b]))
    yield own, other, port_b
    other.close()
    own.close()


def _local(version: int = 1, reason: str | None = None, detail: str | None = None) -> LocalState:
    return LocalState(T_SP=np.eye(4), hull_xz=np.array([[-0.5, -0.4], [0.5, -0.4], [0.5, 0.4], [-0.5, 0.4]]),
                      hull_inliers=100, hull_rms=0.001, hull_version=version, state="ok", fps=30.0,
                      scaled=True, scale=1.0, reason=reason, detail=detail)


def _pose(peer: str, seq: int) -> Pose:
    return Pose(peer=peer, seq=seq, t=time.time(), state="ok", p=(0.1, 0.2, 0.3), q=(0.0, 0.0, 0.0, 1.0),
                scaled=True, mode="collaboration", seat=1, theta=0.0)


def _matched(*pubs, timeout: float = 10.0) -> None:
    """Wait until every publisher sees the peer's subscriber (a put before that reaches nobody)."""
    deadline = time.monotonic() + timeout
    while not all(p.matching_status.matching for p in pubs):
        assert time.monotonic() < deadline, "the peer's subscriber never matched"
        time.sleep(0.02)
    time.sleep(0.2)  # an advanced subscriber's history query settles


def _settled(read, quiet_s: float = 0.5, timeout: float = 30.0) -> int:
    """Wait until `read()` stops changing (everything sent has arrived); its last value."""
    last, since, deadline = read(), time.monotonic(), time.monotonic() + timeout
    while time.monotonic() < deadline:
        time.sleep(0.05)
        now = read()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            break
    return last


def test_a_flood_of_frames_and_poses_waits_in_two_slots(sessions):
    own, other, _ = sessions
    net = PeerNetwork(own, ROOM, "b")
    coord = CoordinationLoop(net, "collaboration", keep_avatars=False)  # not started: nothing consumes
    pub = other.declare_publisher(key_pose(ROOM, "a"))
    _matched(pub)
    payload = _pose("a", 1).encode()
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        local = _local()
        for _ in range(100_000):
            coord.set_local(local)
        for _ in range(100_000):
            pub.put(payload)
        received = _settled(lambda: net.inbox.coalesced)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert received > 10_000, f"only {received} of 100000 poses reached the peer: the flood did not happen"
    # One LocalState slot and one slot for a's poses, whatever was sent (and this peer's own token).
    assert net.inbox.entries == 3
    assert net.inbox.bytes <= len(payload) + 1024
    assert after - before < 2 * 1024 * 1024, f"the waiting events hold {(after - before) / 2**20:.1f} MiB"
    assert net.inbox.dropped == 0
    newest, waiting = net.inbox.drain(0.0)
    assert newest is local
    assert [(e[0], e[1]) for e in waiting] == [("alive", "b"), ("raw", key_pose(ROOM, "a"))]
    net.close()


def test_the_inbox_is_bounded_in_bytes_but_keeps_every_liveliness_change_and_rejection():
    inbox = EventInbox(max_bytes=1024 * 1024, max_entries=1000)
    for _ in range(10):  # a repeated rejection waits as one entry with its count
        inbox.put_rejected("coplanar/r/peer/evil/pose", "too large", 0.0)
    big = bytes(100 * 1024)
    for i in range(100):  # a hull from each of 100 senders: 10 MiB offered to a 1 MiB inbox
        inbox.put_sample(f"coplanar/r/peer/p{i}/hull", big, 0.0, coalesce=True)
    assert inbox.bytes <= inbox.max_bytes and inbox.dropped == 100 - (inbox.entries - 1) > 80
    for _ in range(5000):  # entries beyond the entry bound
        inbox.put_sample("coplanar/r/seats", b"x", 0.0, coalesce=False)
    assert inbox.entries <= inbox.max_entries
    for i in range(2000):  # liveliness is never dropped: the leader rule depends on every change
        inbox.put_alive(f"p{i % 7}", i % 2 == 0, float(i))
    inbox.put_rejected("coplanar/r/peer/evil/pose", "too large", 0.0)  # joins its waiting count
    inbox.put_rejected("coplanar/r/peer/evil2/pose", "too large", 0.0)  # inbox full: counted apart
    local, events = inbox.drain(0.0)
    assert local is None
    assert sum(1 for e in events if e[0] == "alive") == 2000
    assert [e[2][1] for e in events if e[0] == "rejected"] == [11]
    assert inbox.rejections_dropped == 1
    assert inbox.entries == 0 and inbox.bytes == 0


def _circle_hull(peer: str, seq: int, n: int = 4096, r: float = 0.5) -> Hull:
    pts = tuple((r * math.cos(2 * math.pi * i / n), r * math.sin(2 * math.pi * i / n)) for i in range(n))
    return Hull(peer=peer, seq=seq, t=time.time(), pts=pts, inliers=500, rms=0.001, scaled=True, theta=0.0)


def test_hulls_are_validated_on_the_coordination_thread_and_rejections_counted(sessions):
    own, other, _ = sessions
    net = PeerNetwork(own, ROOM, "b")
    coord = CoordinationLoop(net, "collaboration")
    pubs = {p: other.declare_publisher(key_hull(ROOM, p)) for p in ("a", "c")}
    _matched(*pubs.values())
    good = _circle_hull("a", 1)
    star = [[math.cos(math.radians(a)), math.sin(math.radians(a))] for a in (0, 144, 288, 72, 216)]
    bad = Hull(peer="c", seq=1, t=time.time(), pts=tuple(map(tuple, star)), inliers=5, rms=0.0, scaled=True)
    deadline = time.monotonic() + 20
    while net.inbox.entries < 3:  # the two hulls and this peer's own token; a put may miss a fresh subscriber
        assert time.monotonic() < deadline, "the hulls never reached the peer"
        pubs["a"].put(good.encode())  # a repeat waits in the same slot (same key, same session)
        pubs["c"].put(bad.encode())
        _settled(lambda: net.inbox.entries, quiet_s=0.5)
    # The callbacks only took the bytes: nothing is decoded or counted before the coordination thread runs.
    _, waiting = net.inbox.drain(0.0)
    raw = [e for e in waiting if e[0] == "raw"]
    assert sorted(e[1] for e in raw) == [key_hull(ROOM, "a"), key_hull(ROOM, "c")]
    assert all(isinstance(e[2], bytes) for e in raw)
    assert coord.stats.rejected == 0
    net.inbox.put_alive("b", True, time.time())  # hand them back as they came, then let the thread work
    for e in raw:
        net.inbox.put_sample(e[1], e[2], e[3], coalesce=True)
    coord.start()
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and ("a" not in coord.coord.hulls or coord.stats.rejected < 1):
            time.sleep(0.05)
        assert "a" in coord.coord.hulls and len(coord.coord.hulls["a"][0]) == 4096
        assert coord.stats.rejected == 1 and dict(coord.stats.rejected_by_sender) == {"c": 1}
        # An oversized payload is refused in the callback, by its size alone, and counted too.
        pubs["c"].put(bytes(200 * 1024))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and coord.stats.rejected < 2:
            time.sleep(0.05)
        assert coord.stats.rejected_by_sender["c"] == 2
    finally:
        coord.stop()
        coord.join(5)
        net.close()


def _square(k: int) -> np.ndarray:
    """Pair k's intersection as the peer must see it in its own table frame: a square whose side names k."""
    h = (0.5 + 1e-4 * k) / 2
    return np.array([[-h, -h], [h, -h], [h, h], [-h, h]])


def _pair_of(table_pts: np.ndarray) -> int:
    x, z = table_pts[:, 0], table_pts[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(z, -1)) - np.dot(np.roll(x, -1), z))
    return round((math.sqrt(area) - 0.5) / 1e-4)


def test_the_intersection_and_its_theta_are_read_together(sessions):
    own, _, _ = sessions
    net = PeerNetwork(own, ROOM, "b")
    coord = CoordinationLoop(net, "collaboration", keep_avatars=False)
    coord.start()
    pairs = 1500
    thetas = {k: seat_angle(k % 4, 4, "collaboration") for k in range(pairs + 1)}
    done = threading.Event()

    def leader() -> None:
        # Leader "a" flips (intersection, θ) pairs: for pair k first the Intersection, expressed in the
        # P' of seat k mod 4, then the Seats that put this peer ("b") on that seat. So in the peer's state
        # pair k's intersection is held with θ_{k-1} (between the two) or θ_k, never with any later θ.
        net.inbox.put_alive("a", True, time.time())
        for k in range(1, pairs + 1):
            pts = hull_to_shared(_square(k), thetas[k])
            inter = Intersection(leader="a", epoch=k, t=time.time(), members=("a", "b"),
                                 pts=tuple((float(x), float(z)) for x, z in pts), area=float((0.5 + 1e-4 * k) ** 2))
            free = [i for i in range(4) if i != k % 4]
            seats = Seats(leader="a", epoch=k, n=4, seats={"b": k % 4, "a": free[0], "c": free[1], "d": free[2]},
                          t=time.time())
            net.inbox.put_sample("coplanar/inboxtest/intersection", inter.encode(), time.time(), coalesce=False)
            net.inbox.put_sample("coplanar/inboxtest/seats", seats.encode(), time.time(), coalesce=False)
            while net.inbox.entries > 200:
                time.sleep(0)
        done.set()

    previous = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)  # switch threads often, so a read that takes two looks gets split
    writer = threading.Thread(target=leader)
    tables, summaries = [], []
    try:
        writer.start()
        # Read as fast as possible (check afterwards), so reads overlap the thread's updates often.
        while (not done.is_set() or net.inbox.entries) and len(tables) < 300_000:
            tables.append(coord.intersection_in_table())
            if len(tables) % 500 == 0:
                summaries.append(coord.summary())
    finally:
        sys.setswitchinterval(previous)
        writer.join(30)
        coord.stop()
        coord.join(5)
        net.close()
    torn = []
    tables = [t for t in tables if len(t)]
    for table in tables:
        k = _pair_of(table)
        sent = hull_to_shared(_square(k), thetas[k])
        if not any(np.allclose(table, hull_from_shared(sent, thetas[j]), atol=1e-9) for j in (k - 1, k)):
            torn.append(k)
    for s in summaries:
        if s["intersection"] is not None:
            k = _pair_of(np.array(s["intersection"]["pts"]))
            if not any(abs(s["theta"] - thetas[j]) < 1e-12 for j in (k - 1, k)):
                torn.append(("summary", k))
    reads = len(tables)
    assert coord.shared_frame.intersection.epoch == pairs
    assert reads > 100
    assert not torn, f"{len(torn)} of {reads} reads mixed an intersection with a θ it was never held with"


def test_status_says_why_at_once_when_the_reason_changes(sessions):
    own, other, _ = sessions
    got: list[tuple[float, Status]] = []
    sub = other.declare_subscriber(key_status(ROOM, "b"),
                                   lambda s: got.append((time.monotonic(), Status.decode(s.payload.to_bytes()))))
    net = PeerNetwork(own, ROOM, "b")
    coord = CoordinationLoop(net, "collaboration")
    time.sleep(0.5)
    coord.set_local(_local(reason="waiting_for_marker", detail="show the marker to the camera"))
    coord.start()
    try:
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not got:
            time.sleep(0.02)
        assert got and got[0][1].reason == "waiting_for_marker"
        assert got[0][1].detail == "show the marker to the camera"
        time.sleep(0.2)
        t_change = time.monotonic()
        coord.set_local(_local(reason="ok"))
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and got[-1][1].reason != "ok":
            time.sleep(0.01)
        t_ok, status = got[-1]
        assert status.reason == "ok" and status.detail is None
        assert t_ok - t_change < 0.5, "the new reason waited for the 1 Hz tick"
        n = len(got)
        for _ in range(20):  # the same reason again is no news: no extra Status
            coord.set_local(_local(reason="ok"))
            time.sleep(0.01)
        assert len(got) <= n + 1  # at most the 1 Hz one
    finally:
        coord.stop()
        coord.join(5)
        sub.undeclare()
        net.close()


def test_events_are_bounded_unless_kept_and_local_state_checks_its_reason(sessions):
    own, _, _ = sessions
    net = PeerNetwork(own, ROOM, "b", events=object())  # an old caller's queue is accepted, not used
    coord = CoordinationLoop(net, "collaboration", keep_avatars=False)
    coord.start()
    try:
        for i in range(3 * EVENTS_KEPT):
            net.inbox.put_alive("x", i % 2 == 0, time.time())
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and net.inbox.entries:
            time.sleep(0.05)
        time.sleep(0.2)
        assert len(coord.stats.events) == EVENTS_KEPT
        assert len(coord.summary()["events"]) == EVENTS_KEPT
    finally:
        coord.stop()
        coord.join(5)
        net.close()
    kept = CoordinationLoop(net, "collaboration", keep_avatars=True)
    assert isinstance(kept.stats.events, list)
    # The thread runs the pure core that replay --offline runs too (tests/test_recording_offline.py).
    assert type(kept.core) is CoordinationCore and kept.stats is kept.core.stats
    with pytest.raises(ValueError, match="a-z"):
        _local(reason="Tracking Lost")


def test_a_spoofer_on_a_peers_key_does_not_displace_its_waiting_hull(sessions):
    own, other, port = sessions
    rogue = open_session(loopback_config(free_ports(1)[0], [port]))
    net = PeerNetwork(own, ROOM, "b")
    coord = CoordinationLoop(net, "collaboration")
    real = other.declare_publisher(key_hull(ROOM, "a"))
    fake = rogue.declare_publisher(key_hull(ROOM, "a"))
    _matched(real, fake)
    real.put(_circle_hull("a", 7, n=64).encode())
    time.sleep(0.1)
    fake.put(b"\xc1 not msgpack")  # arrives after a's real hull, before the coordination thread looks
    _settled(lambda: net.inbox.entries, quiet_s=1.0)
    coord.start()
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and ("a" not in coord.coord.hulls or coord.stats.rejected < 1):
            time.sleep(0.05)
        assert coord.coord.hulls["a"][2] == 7  # the real hull, seq 7, was kept
        assert coord.stats.rejected_by_sender["a"] == 1
    finally:
        coord.stop()
        coord.join(5)
        net.close()
        rogue.close()
