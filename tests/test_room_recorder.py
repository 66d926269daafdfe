"""One room recorder (shared/room_recorder.py) for `coplanar record` and `coplanar peer --record`."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
import zenoh.ext

from coplanar.shared import net
from coplanar.shared.protocol import Hull, Pose, key_alive, key_hull, key_pose, key_status
from coplanar.shared.recording import KIND_LIVELINESS, KIND_PUBLICATION, Recording
from coplanar.shared.room_recorder import RoomRecorder
from coplanar.shared.sim import render_room, room_spec

ROOT = Path(__file__).resolve().parents[1]
ROOM = "rooms"


def _wait(cond, timeout=5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.05)
    return cond()


def test_it_records_the_room_with_history_and_liveliness_and_closes_cleanly(tmp_path):
    a, b = net.free_ports(2)
    peer = net.open_session(net.loopback_config(a))
    rec_session = net.open_session(net.loopback_config(b, [a]))
    path = tmp_path / "room.mcap"
    try:
        token = peer.liveliness().declare_token(key_alive(ROOM, "p"))
        hull_pub = zenoh.ext.declare_advanced_publisher(peer, key_hull(ROOM, "p"),
                                                        cache=zenoh.ext.CacheConfig(max_samples=1),
                                                        publisher_detection=True)
        hull = Hull("p", 1, time.time(), ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)), 10, 0.01, True)
        hull_pub.put(hull.encode())  # before the recorder exists: it comes from the publisher's cache
        elsewhere = "coplanar/otherroom/p/pose"
        with RoomRecorder(rec_session, ROOM, path, {"tool": "test"}) as rec:
            seq = 0

            def poses_seen():
                nonlocal seq
                seq += 1
                peer.put(key_pose(ROOM, "p"), Pose("p", seq, time.time(), "ok", (0.0, 0.0, 0.0),
                                                   (0.0, 0.0, 0.0, 1.0), True, "collaboration", 0).encode())
                peer.put(elsewhere, b"not this room")
                return rec.writer.stats().messages >= 4

            assert _wait(poses_seen)
            token.undeclare()
            assert _wait(lambda: rec.writer.stats().messages >= 5)
        assert rec.stats is not None and rec.close() is rec.stats  # closed once, the stats kept
        hull_pub.undeclare()
    finally:
        rec_session.close()
        peer.close()
    recording = Recording(path)
    msgs = list(recording.messages())
    assert recording.complete and recording.metadata["coplanar"]["room"] == ROOM
    topics = {(m.kind, m.topic) for m in msgs}
    assert (KIND_PUBLICATION, key_hull(ROOM, "p")) in topics and (KIND_PUBLICATION, key_pose(ROOM, "p")) in topics
    assert (KIND_LIVELINESS, key_alive(ROOM, "p")) in topics
    assert all(m.topic != elsewhere for m in msgs)


@pytest.mark.timeout(180)
def test_the_peers_own_recording_is_the_room_recorders(tmp_path):
    """`coplanar peer --record`: its own poses, hull and token, and the recorder's metadata naming it."""
    room = render_room(room_spec("room-a", frames=30), ROOT / ".cache" / "coplanar" / "test-rooms" / "room-a-30")
    out = tmp_path / "a.mcap"
    (port,) = net.free_ports(1)
    subprocess.run([sys.executable, "-m", "coplanar", "peer", "--id", "a", "--room", ROOM, "--source", str(room),
                    "--tracker", "groundtruth", "--frames", "30", "--record", str(out), "--no-multicast",
                    "--listen", f"tcp/127.0.0.1:{port}"], cwd=ROOT, check=True, timeout=150,
                   stdout=subprocess.DEVNULL)
    recording = Recording(out)
    msgs = list(recording.messages())
    assert recording.complete and recording.metadata["coplanar"]["room"] == ROOM
    assert json.loads(recording.metadata["coplanar"]["config"])["recorder"] == "coplanar peer a"
    poses = [Pose.decode(m.data) for m in msgs if m.topic == key_pose(ROOM, "a")]
    assert 0 < len(poses) <= 30 and any(m.topic == key_hull(ROOM, "a") for m in msgs)
    assert any(m.kind == KIND_LIVELINESS and m.topic == key_alive(ROOM, "a") for m in msgs)


def test_nothing_is_lost_or_doubled_when_one_session_publishes_from_two_threads(tmp_path):
    """`coplanar peer --record`: the peer records on the session it publishes from, poses from its
    frame thread and statuses from another, so their timestamps race. zenoh.ext's advanced
    subscriber alone dropped some of them (92 of 4 000 in one run here, a pose in a CI run); the
    recorder must keep every one, and the hull from the publisher's cache exactly once."""
    (port,) = net.free_ports(1)
    session = net.open_session(net.loopback_config(port))
    path = tmp_path / "room.mcap"
    n = 2000
    # BLOCK: the test is about the subscriber; a full transmit queue must not drop either.
    block = zenoh.CongestionControl.BLOCK
    try:
        hull_pub = zenoh.ext.declare_advanced_publisher(session, key_hull(ROOM, "p"),
                                                        cache=zenoh.ext.CacheConfig(max_samples=1),
                                                        publisher_detection=True)
        hull_pub.put(Hull("p", 1, time.time(), ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)), 10, 0.01, True).encode())
        pose_pub = session.declare_publisher(key_pose(ROOM, "p"), express=True, congestion_control=block)
        status_pub = session.declare_publisher(key_status(ROOM, "p"), congestion_control=block)
        with RoomRecorder(session, ROOM, path, {"tool": "test"}) as rec:
            assert _wait(lambda: rec.writer.stats().messages >= 1)  # the cached hull, from history

            def put_all(pub, tag: bytes) -> None:
                for i in range(n):
                    pub.put(tag + str(i).encode())

            threads = [threading.Thread(target=put_all, args=(pub, tag))
                       for pub, tag in ((pose_pub, b"pose "), (status_pub, b"status "))]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            assert _wait(lambda: rec.writer.stats().messages >= 2 * n + 1, timeout=10)
            time.sleep(0.3)  # a late duplicate would land now
        hull_pub.undeclare()
    finally:
        session.close()
    msgs = [m for m in Recording(path).messages() if m.kind == KIND_PUBLICATION]
    by_topic = {k: [m.data for m in msgs if m.topic == k] for k in (key_pose(ROOM, "p"), key_status(ROOM, "p"),
                                                                     key_hull(ROOM, "p"))}
    assert sorted(by_topic[key_pose(ROOM, "p")]) == sorted(b"pose " + str(i).encode() for i in range(n))
    assert sorted(by_topic[key_status(ROOM, "p")]) == sorted(b"status " + str(i).encode() for i in range(n))
    assert len(by_topic[key_hull(ROOM, "p")]) == 1
