"""Record three real `coplanar peer` processes (rendered rooms, groundtruth tracker) and re-run their leader.

The recording is made by `coplanar record`; peer `a` also records itself with
`coplanar peer --record` (the SessionWriter inside the peer). `a` leads first and leaves
early, so `b` takes over. The offline re-run must reproduce every Intersection the real
leaders published, bit for bit.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

from coplanar.shared.net import free_ports, wait_listening
from coplanar.shared.protocol import Pose, decode_for_key, key_hull, key_intersection, key_pose, key_status
from coplanar.shared.recording import KIND_PUBLICATION, Recording
from coplanar.shared.sim import render_room, room_spec

ROOT = Path(__file__).resolve().parents[1]
ROOM = "recpeers"
FRAMES = 45
PEERS = {"a": ("room-a", 6.0), "b": ("room-b", 8.0), "c": ("room-c", 8.0)}

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("peers")
    out, own = tmp / "room.mcap", tmp / "peer-a.mcap"
    cache = ROOT / ".cache" / "coplanar" / "test-rooms"
    rooms = {}
    for peer, (name, _) in PEERS.items():
        rooms[peer] = cache / f"{name}-{FRAMES}"
        render_room(room_spec(name, frames=FRAMES), rooms[peer])
    rport, *ports = free_ports(1 + len(PEERS))
    rec = subprocess.Popen([sys.executable, "-m", "coplanar", "record", str(out), "--room", ROOM, "--no-multicast",
                            "--listen", f"tcp/127.0.0.1:{rport}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    procs = []
    try:
        assert wait_listening(rport), f"the recorder never listened on port {rport}"
        for i, (peer, (_, seconds)) in enumerate(PEERS.items()):
            cmd = [sys.executable, "-m", "coplanar", "peer", "--id", peer, "--source", str(rooms[peer]),
                   "--tracker", "groundtruth", "--room", ROOM, "--realtime", "--loop", "--duration", str(seconds),
                   "--no-multicast", "--listen", f"tcp/127.0.0.1:{ports[i]}"]
            for p in [rport, *ports[:i]]:
                cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
            if peer == "a":
                cmd += ["--record", str(own)]
            procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                          text=True))
        for p in procs:
            _, err = p.communicate(timeout=90)
            assert p.returncode == 0, err
        time.sleep(0.3)
        rec.send_signal(signal.SIGINT)
        _, err = rec.communicate(timeout=20)
        assert rec.returncode == 0, err
    finally:
        for p in [rec, *procs]:
            if p.poll() is None:
                p.kill()
    return out, own


def test_real_peers_are_recorded_complete_and_decodable(session):
    out, _ = session
    rec = Recording(out)
    by_topic: dict[str, list] = defaultdict(list)
    for m in rec.messages():
        by_topic[m.topic].append(m)
        if m.kind == KIND_PUBLICATION:
            decode_for_key(m.topic, m.data)
    assert rec.complete and rec.damage is None
    for peer in PEERS:
        assert by_topic[key_pose(ROOM, peer)] and by_topic[key_hull(ROOM, peer)] and by_topic[key_status(ROOM, peer)]
    assert by_topic[key_intersection(ROOM)]


def test_offline_reproduces_the_real_leaders_intersections(session, tmp_path):
    out, _ = session
    report_path = tmp_path / "offline.json"
    result = subprocess.run([sys.executable, "-m", "coplanar", "replay", str(out), "--offline", "--json",
                             str(report_path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(report_path.read_text())
    assert report["intersections"] >= 2 and report["differences"] == []
    # Real peers name the hulls they intersected, so no timing window decides the check.
    assert report["intersections_named_inputs"] == report["intersections"]
    assert (report["intersections_exact"] + report["intersections_exact_with_earlier_hull"]
            + report["intersections_exact_with_racing_hull"]) == report["intersections"]
    leaders = [decode_for_key(m.topic, m.data).leader for m in Recording(out).messages()
               if m.topic == key_intersection(ROOM)]
    last_a = len(leaders) - 1 - leaders[::-1].index("a")
    assert leaders[last_a + 1] == "b"  # a led, left, b took over


def test_the_peers_own_recording_holds_its_wire_bytes(session):
    out, own = session
    mine = Recording(own)
    own_poses = [m.data for m in mine.messages() if m.topic == key_pose(ROOM, "a")]
    assert mine.complete and mine.metadata["coplanar"]["room"] == ROOM and own_poses
    room_poses = {m.data for m in Recording(out).messages() if m.topic == key_pose(ROOM, "a")}
    # What the room recorder got from a over the wire, a recorded itself byte for byte.
    assert room_poses and room_poses <= set(own_poses)
    assert all(Pose.decode(d).peer == "a" for d in own_poses)
