"""Record a live three-peer session over real Zenoh, replay it, re-run its leader offline, export it.

Each peer is its own process (this file run as `python -m tests.test_record_replay PEER ...`,
see the bottom): it speaks protocol v1 over loopback Zenoh — a liveliness token, poses at
30 Hz, status at 1 Hz, a hull published with a one-sample cache and changed half-way — and
runs the leader logic of peer/leader.py, so the smallest live id publishes Seats and
Intersection. It stands in for `coplanar peer`, which needs a camera and SLAM, where only
the traffic matters. Peer `pa` leaves early, so the leadership passes to `pb`.
The recorder, the replayer and the other tools run as the real `coplanar` CLI.
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import zenoh
import zenoh.ext

from coplanar.peer.leader import Coordination
from coplanar.shared.net import free_ports, loopback_config, wait_listening
from coplanar.shared.protocol import (
    VERSION,
    Hull,
    Pose,
    ProtocolError,
    Status,
    decode_for_key,
    key_alive,
    key_alive_all,
    key_hull,
    key_intersection,
    key_peer_all,
    key_pose,
    key_room_all,
    key_seats,
    key_status,
    parse_key,
)
from coplanar.shared.recording import KIND_LIVELINESS, KIND_PUBLICATION, Recording, decode_map, seconds_to_ns

ROOT = Path(__file__).resolve().parents[1]
ROOM = "rectest"
POSE_HZ = 30.0
PEERS = {"pa": 3.0, "pb": 5.0, "pc": 5.0}  # peer -> seconds it runs


def _wait_listening(port: int, timeout: float = 20.0) -> None:
    if not wait_listening(port, timeout):
        raise AssertionError(f"nothing listens on port {port} after {timeout} s")


def _coplanar(*args: str | Path, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "coplanar", *map(str, args)], cwd=ROOT, **kw)


def _run_coplanar(*args: str | Path, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "coplanar", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def _start_peers(recorder_port: int | None, durations: dict[str, float]) -> tuple[list[subprocess.Popen], list[int]]:
    """The peer processes and the ports they listen on."""
    ports = free_ports(len(durations))
    procs = []
    for i, (peer, seconds) in enumerate(durations.items()):
        # Each peer connects to the recorder and to the peers started before it: a full mesh.
        connect = ([] if recorder_port is None else [recorder_port]) + ports[:i]
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "tests.test_record_replay", peer, ROOM, str(ports[i]), str(seconds),
             *map(str, connect)], cwd=ROOT, stdout=subprocess.PIPE, text=True))
    return procs, ports


def _wait_publishing(procs: list[subprocess.Popen], timeout: float = 60.0) -> None:
    """Until every peer says it has published its first hull. A fixed sleep is not enough: on a box
    loaded by other jobs starting Python and Zenoh took longer than the 2.5 s once allowed."""
    deadline = time.monotonic() + timeout
    for p in procs:
        ready = queue.SimpleQueue()
        threading.Thread(target=lambda p=p, ready=ready: ready.put(p.stdout.readline()), daemon=True).start()
        try:
            line = ready.get(timeout=max(deadline - time.monotonic(), 0.1))
        except queue.Empty:
            line = ""
        assert line.strip() == "publishing", f"peer process {p.args[3]} did not start publishing"


def _wait_all(procs: list[subprocess.Popen], timeout: float = 60.0) -> None:
    for p in procs:
        assert p.wait(timeout=timeout) == 0


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A closed recording of the three-peer session, made by `coplanar record`."""
    out = tmp_path_factory.mktemp("rec") / "session.mcap"
    (port,) = free_ports(1)
    rec = _coplanar("record", out, "--room", ROOM, "--no-multicast", "--listen", f"tcp/127.0.0.1:{port}",
                    stderr=subprocess.PIPE, text=True)
    try:
        _wait_listening(port)
        _wait_all(_start_peers(port, PEERS)[0])
        time.sleep(0.3)
        rec.send_signal(signal.SIGINT)
        _, err = rec.communicate(timeout=20)
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, err
    assert "recorded" in err and "messages" in err
    return out


def _by_channel(path: Path) -> dict[str, list]:
    out: dict[str, list] = defaultdict(list)
    for m in Recording(path).messages():
        out[m.topic].append(m)
    return out


def test_recording_is_complete_with_schemas_metadata_and_wire_bytes(recording):
    rec = Recording(recording)
    msgs = list(rec.messages())
    assert rec.complete and rec.damage is None
    meta = rec.metadata["coplanar"]
    assert meta["protocol_version"] == str(VERSION) and meta["room"] == ROOM
    assert json.loads(meta["config"])["tool"] == "coplanar record"
    channels = {c.topic: c for c in rec.channels.values()}
    for peer in PEERS:
        assert channels[key_pose(ROOM, peer)].schema == "coplanar.Pose"
        assert channels[key_hull(ROOM, peer)].schema == "coplanar.Hull"
        assert channels[key_status(ROOM, peer)].schema == "coplanar.Status"
        assert channels[key_alive(ROOM, peer)].kind == KIND_LIVELINESS
    assert channels[key_seats(ROOM)].schema == "coplanar.Seats"
    assert channels[key_intersection(ROOM)].schema == "coplanar.Intersection"
    assert all(c.message_encoding == "msgpack" for c in channels.values())
    by_topic: dict[str, list] = defaultdict(list)
    for m in msgs:
        by_topic[m.topic].append(m)
        if m.kind == KIND_PUBLICATION:
            decoded = decode_for_key(m.topic, m.data)  # the wire bytes, still valid protocol
            if isinstance(decoded, (Pose, Hull, Status)):
                assert m.publish_time_ns == seconds_to_ns(decoded.t)
            assert 0 <= m.log_time_ns - m.publish_time_ns < 2e9  # received after it was sent, same clock
    for peer, seconds in PEERS.items():
        poses = [decode_for_key(m.topic, m.data) for m in by_topic[key_pose(ROOM, peer)]]
        # Nothing lost on loopback: consecutive sequence numbers, about 30 Hz for the whole run.
        seqs = [p.seq for p in poses]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert len(poses) >= 0.85 * seconds * POSE_HZ
        alive = [decode_map(m.data)["alive"] for m in by_topic[key_alive(ROOM, peer)]]
        assert alive == [True, False]
    # The mcap library's own (seeking, footer-based) reader agrees on the closed file.
    from mcap.reader import make_reader

    with open(recording, "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == len(msgs)


def test_replay_is_byte_identical_in_order_with_original_timing(recording):
    received, tokens, err = _replay_into_subscriber(recording, "--delay", "1.0", tokens_of=key_alive_all(ROOM))
    assert "replayed" in err
    recorded = {t: ms for t, ms in _by_channel(recording).items() if ms[0].kind == KIND_PUBLICATION}
    got: dict[str, list[tuple[bytes, int]]] = defaultdict(list)
    for key, data, t in received:
        got[key].append((data, t))
    assert set(got) == set(recorded)
    errors_ms = []
    for topic, ms in recorded.items():
        assert [d for d, _ in got[topic]] == [m.data for m in ms], f"{topic}: payloads differ or out of order"
        want = np.diff([m.log_time_ns for m in ms]) / 1e6
        have = np.diff([t for _, t in got[topic]]) / 1e6
        errors_ms.extend(np.abs(have - want))
    # The median, not a tail: on a loaded 2-core CI box single gaps stretch, while a replay
    # that ignored the timing would be off by whole frame periods (33 ms) nearly everywhere.
    p50 = float(np.median(errors_ms))
    assert p50 <= 3.0, f"inter-message timing error p50 {p50:.2f} ms"
    for peer in PEERS:
        assert (key_alive(ROOM, peer), True) in tokens and (key_alive(ROOM, peer), False) in tokens


def _replay_into_subscriber(recording: Path, *flags: str, stop_after: float | None = None,
                            tokens_of: str | None = None):
    """Run `coplanar replay` against a fresh subscriber; (received [(key, bytes, t_ns)], stderr), and
    with `tokens_of` also the liveliness changes [(key, alive)] seen under that key expression."""
    port = free_ports(1)[0]
    received: list[tuple[str, bytes, int]] = []
    tokens: list[tuple[str, bool]] = []
    session = zenoh.open(loopback_config(port))
    subs = [session.declare_subscriber(
        key_room_all(ROOM), lambda s: received.append((str(s.key_expr), s.payload.to_bytes(), time.monotonic_ns())))]
    if tokens_of is not None:
        subs.append(session.liveliness().declare_subscriber(
            tokens_of, lambda s: tokens.append((str(s.key_expr), s.kind == zenoh.SampleKind.PUT))))
    try:
        proc = _coplanar("replay", recording, "--no-multicast", "--connect", f"tcp/127.0.0.1:{port}", *flags,
                         stderr=subprocess.PIPE, text=True)
        try:
            if stop_after is not None:
                time.sleep(stop_after)
                proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        time.sleep(0.3)
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()
    assert proc.returncode == 0, err
    return (received, err) if tokens_of is None else (received, tokens, err)


def test_replay_window_topics_and_speed(recording):
    msgs = list(Recording(recording).messages())
    t0 = msgs[0].log_time_ns
    wanted = [m for m in msgs if m.topic.startswith(f"coplanar/{ROOM}/peer/pb/") and m.kind == KIND_PUBLICATION
              and t0 + 1e9 <= m.log_time_ns <= t0 + 3e9]
    received, _ = _replay_into_subscriber(recording, "--topics", f"coplanar/{ROOM}/peer/pb/*", "--start", "1",
                                          "--end", "3", "--speed", "2", "--delay", "1.0")
    assert [d for _, d, _ in received] == [m.data for m in wanted]
    span_s = (received[-1][2] - received[0][2]) / 1e9
    recorded_span_s = (wanted[-1].log_time_ns - wanted[0].log_time_ns) / 1e9
    assert abs(span_s - recorded_span_s / 2) < 0.1  # twice as fast


def test_replay_loops_until_interrupted(recording):
    msgs = list(Recording(recording).messages())
    one_pass = [m for m in msgs if m.kind == KIND_PUBLICATION and m.log_time_ns <= msgs[0].log_time_ns + 0.5e9]
    received, err = _replay_into_subscriber(recording, "--loop", "--end", "0.5", "--delay", "0.5", stop_after=5.0)
    assert len(received) >= 2 * len(one_pass) > 0
    assert [d for _, d, _ in received[:2 * len(one_pass)]] == [m.data for m in one_pass] * 2
    assert "replayed" in err


def test_offline_rerun_reproduces_recorded_intersections_and_seats(recording, tmp_path):
    report_path = tmp_path / "offline.json"
    result = _run_coplanar("replay", recording, "--offline", "--json", report_path)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(report_path.read_text())
    # At least: the first intersection, one per hull change, and the new leader's after pa left.
    assert report["intersections"] >= 3
    assert (report["intersections_exact"] + report["intersections_exact_with_earlier_hull"]
            + report["intersections_exact_with_racing_hull"]) == report["intersections"]
    assert report["seats"] >= 2 and report["seats_equal"] == report["seats"]
    assert report["ok"] and report["differences"] == []
    leaders = {decode_for_key(m.topic, m.data).leader for m in _by_channel(recording)[key_intersection(ROOM)]}
    assert {"pa", "pb"} <= leaders  # the leadership passed when pa left


def test_offline_reports_a_tampered_intersection(recording, tmp_path):
    """Change one recorded Intersection's area; the offline re-run must point at it."""
    from coplanar.shared.protocol import Intersection
    from coplanar.shared.recording import SessionWriter

    tampered = tmp_path / "tampered.mcap"
    changed = False
    with SessionWriter(tampered, ROOM) as w:
        for m in Recording(recording).messages():
            data = m.data
            if m.topic == key_intersection(ROOM) and not changed:
                i = decode_for_key(m.topic, m.data)
                data = Intersection(i.leader, i.epoch, i.t, i.members, i.pts, i.area + 1e-3).encode()
                changed = True
            if m.kind == KIND_LIVELINESS:
                w.write_liveliness(decode_map(m.data)["key"], decode_map(m.data)["alive"], m.log_time_ns)
            else:
                w.write(m.topic, data, m.log_time_ns, m.publish_time_ns)
    result = _run_coplanar("replay", tampered, "--offline")
    assert result.returncode == 1
    assert "difference:" in result.stdout and '"what": "intersection"' in result.stdout


def test_inspect_reports_channels_peers_leaders_and_plots(recording, tmp_path):
    out_json, out_png = tmp_path / "inspect.json", tmp_path / "session.png"
    result = _run_coplanar("inspect", recording, "--json", out_json, "--plot", out_png)
    assert result.returncode == 0, result.stderr
    report = json.loads(out_json.read_text())
    counts = {t: len(ms) for t, ms in _by_channel(recording).items()}
    assert {c["topic"]: c["count"] for c in report["channels"]} == counts
    pose_channel = next(c for c in report["channels"] if c["topic"] == key_pose(ROOM, "pb"))
    assert 25 <= pose_channel["rate_hz"] <= 35 and pose_channel["max_gap_s"] < 0.5
    for peer in PEERS:
        p = report["peers"][peer]
        assert p["states"][0]["state"] == "ok" and p["rejected"] == 0
        assert 0 <= p["pose_latency_ms"]["p50"] < 100
    # Startup may show each peer leading itself for a moment; when pa leaves, pb takes over.
    announced = [ld["leader"] for ld in report["leaders"]]
    last_pa = len(announced) - 1 - announced[::-1].index("pa")
    assert announced[last_pa + 1] == "pb" and report["leader_changes"] >= 1
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out_png.stat().st_size > 20_000
    assert "pb" in result.stdout and "leaders" in result.stdout


def test_foxglove_export_validates_against_the_published_schemas(recording, tmp_path):
    import jsonschema
    from mcap.reader import make_reader

    from coplanar.recorder.export import load_schema

    out = tmp_path / "foxglove.mcap"
    result = _run_coplanar("export", recording, out, "--foxglove")
    assert result.returncode == 0, result.stderr
    validators = {}
    for name in ("FrameTransform", "PoseInFrame", "SceneUpdate", "CompressedImage"):
        doc = load_schema(name)
        jsonschema.Draft202012Validator.check_schema(doc)
        validators[doc["title"]] = jsonschema.Draft202012Validator(doc)
    counts: dict[str, int] = defaultdict(int)
    with open(out, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            assert json.loads(schema.data)["title"] == schema.name
            validators[schema.name].validate(json.loads(message.data))
            counts[channel.topic] += 1
    recorded = _by_channel(recording)
    for peer in PEERS:
        assert counts[f"/coplanar/{peer}/pose"] == len(recorded[key_pose(ROOM, peer)])
    assert counts["/tf"] == sum(len(recorded[key_pose(ROOM, p)]) for p in PEERS)
    assert counts["/coplanar/tables"] == sum(len(recorded[key_hull(ROOM, p)]) for p in PEERS)
    assert counts["/coplanar/shared_area"] == len(recorded[key_intersection(ROOM)])


def test_a_late_recorder_gets_the_last_hull_seats_and_intersection_from_history(tmp_path):
    out = tmp_path / "late.mcap"
    rec = None
    peers, ports = _start_peers(None, {"pa": 20.0, "pb": 20.0})  # their hulls change at 10 s
    try:
        _wait_publishing(peers)
        time.sleep(1.0)  # the seats and intersection follow the hulls: published too, before the recorder exists
        started_ns = time.time_ns()
        connect = [arg for p in ports for arg in ("--connect", f"tcp/127.0.0.1:{p}")]
        rec = _coplanar("record", out, "--room", ROOM, "--no-multicast", *connect, "--duration", "3.0",
                        stderr=subprocess.DEVNULL)
        assert rec.wait(timeout=30) == 0
    finally:
        for p in [*peers, *([rec] if rec else [])]:
            if p.poll() is None:
                p.kill()
    channels = _by_channel(out)
    for peer in ("pa", "pb"):
        first = channels[key_hull(ROOM, peer)][0]
        # The hull each peer published when it started, long before the recorder: from the cache.
        assert decode_for_key(first.topic, first.data).seq == 0 and first.publish_time_ns < started_ns
    assert channels[key_seats(ROOM)] and channels[key_intersection(ROOM)]
    assert {decode_map(m.data)["peer"] for m in channels[key_alive(ROOM, "pa")]} == {"pa"}


def test_sigkilled_recorder_leaves_a_readable_file_missing_at_most_one_second(tmp_path):
    out = tmp_path / "killed.mcap"
    (port,) = free_ports(1)
    rec = _coplanar("record", out, "--room", ROOM, "--no-multicast", "--listen", f"tcp/127.0.0.1:{port}",
                    stderr=subprocess.DEVNULL)
    peers = []
    try:
        _wait_listening(port)
        peers, _ = _start_peers(port, {"pa": 8.0, "pb": 8.0})
        _wait_publishing(peers)
        time.sleep(1.5)
        killed_at = time.time_ns()
        os.kill(rec.pid, signal.SIGKILL)
        rec.wait(timeout=10)
        _wait_all(peers)
    finally:
        for p in [rec, *peers]:
            if p.poll() is None:
                p.kill()
    r = Recording(out)
    msgs = list(r.messages())
    assert not r.complete and r.damage is not None and "ends early" in r.damage
    poses = [m for m in msgs if m.topic.endswith("/pose")]
    assert poses, "nothing of the session reached the file"
    missing_s = (killed_at - max(m.log_time_ns for m in msgs)) / 1e9
    assert missing_s <= 1.0, f"the last {missing_s:.2f} s before the SIGKILL are missing"
    # The tools read it up to the damage with one sentence, never a traceback.
    result = _run_coplanar("inspect", out)
    assert result.returncode == 0
    assert "ends early" in result.stderr and "Traceback" not in result.stderr


# ----------------------------------------------------------------------------- one peer process


def _table(peer_index: int, grown: bool) -> tuple[tuple[float, float], ...]:
    """A 1.2 x 0.8 m table, shifted per peer so the tables overlap partly; CCW in (x, z)."""
    x0 = -0.6 + 0.1 * peer_index
    x1 = x0 + (1.4 if grown else 1.2)
    return ((x0, -0.4), (x1, -0.4), (x1, 0.4), (x0, 0.4))


def run_peer(peer: str, room: str, port: int, duration: float, connect_ports: list[int]) -> None:
    index = ord(peer[-1]) - ord("a")
    conf = loopback_config(port, connect_ports)
    conf.insert_json5("timestamping/enabled", "true")  # advanced publishers (history) need timestamps
    session = zenoh.open(conf)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    # Classroom mode: these peers publish their tables unrotated (theta 0), as protocol v2 says a
    # classroom peer does; the real-peer test (test_record_replay_peers.py) covers collaboration.
    coord = Coordination(peer, mode="classroom")
    cache = zenoh.ext.CacheConfig(max_samples=1)

    def history_pub(key: str):
        return zenoh.ext.declare_advanced_publisher(session, key, cache=cache, publisher_detection=True)

    pose_pub = session.declare_publisher(key_pose(room, peer))
    status_pub = session.declare_publisher(key_status(room, peer))
    hull_pub = history_pub(key_hull(room, peer))
    seats_pub = history_pub(key_seats(room))
    inter_pub = history_pub(key_intersection(room))
    # Callbacks only hand over; the loop below owns the coordination state.
    live_sub = session.liveliness().declare_subscriber(
        key_alive_all(room), lambda s: inbox.put(("live", str(s.key_expr), s.kind == zenoh.SampleKind.PUT)),
        history=True)
    # No max_samples: on a wildcard key it bounds the whole history reply, not one per peer.
    hull_sub = zenoh.ext.declare_advanced_subscriber(
        session, key_peer_all(room, "hull"), lambda s: inbox.put(("hull", str(s.key_expr), s.payload.to_bytes())),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
    token = session.liveliness().declare_token(key_alive(room, peer))
    live = {peer}

    def publish_hull(seq: int, grown: bool) -> None:
        hull = Hull(peer, seq, time.time(), _table(index, grown), 500 + seq, 0.004, True)
        coord.set_hull(peer, hull.pts)
        hull_pub.put(hull.encode())

    start = time.monotonic()
    publish_hull(0, grown=False)
    print("publishing", flush=True)  # the tests wait for this, not for a fixed time
    grown = False
    seq = 0
    next_status = start
    try:
        while (now := time.monotonic()) - start < duration:
            while True:
                try:
                    kind, key, value = inbox.get_nowait()
                except queue.Empty:
                    break
                if kind == "live":
                    (live.add if value else live.discard)(parse_key(key).peer)
                    coord.set_live(live)
                else:
                    try:
                        hull = decode_for_key(key, value)
                    except ProtocolError:
                        continue
                    coord.set_hull(hull.peer, hull.pts)
            if not grown and now - start >= duration / 2:
                grown = True
                publish_hull(1, grown=True)
            t = time.time()
            seats = coord.leader_seats(t)
            if seats is not None:
                seats_pub.put(seats.encode())
            inter = coord.leader_intersection(t)
            if inter is not None:
                inter_pub.put(inter.encode())
            angle = 0.5 * (now - start) + 2.0 * index
            pose = Pose(peer, seq, t, "ok", (math.cos(angle), 0.4, math.sin(angle)),
                        (0.0, math.sin(angle / 2), 0.0, math.cos(angle / 2)), True, "classroom",
                        coord.seat_of(peer), 0.0)
            pose_pub.put(pose.encode())
            seq += 1
            if now >= next_status:
                next_status += 1.0
                status_pub.put(Status(peer, t, "ok", POSE_HZ, True, 1.0, coord.leader, 0).encode())
            time.sleep(max(0.0, start + seq / POSE_HZ - time.monotonic()))
    finally:
        token.undeclare()
        for d in (live_sub, hull_sub, pose_pub, status_pub, hull_pub, seats_pub, inter_pub):
            d.undeclare()
        session.close()


if __name__ == "__main__":
    run_peer(sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), [int(p) for p in sys.argv[5:]])


def test_replay_declares_recorded_peer_tokens_but_not_depth_worker_tokens(tmp_path):
    """A replayed worker token would send live depth clients to a worker that is not there."""
    from coplanar.shared.protocol import key_depth_worker
    from coplanar.shared.recording import SessionWriter

    path = tmp_path / "with-worker.mcap"
    t0 = time.time_ns()
    worker_key = key_depth_worker("midas_small_256", "gpu-box-1")
    with SessionWriter(path, ROOM) as w:
        w.write_liveliness(key_alive(ROOM, "pa"), True, t0)
        w.write_liveliness(worker_key, True, t0 + 1_000_000)
        w.write(key_pose(ROOM, "pa"), Pose("pa", 0, t0 / 1e9, "ok", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0),
                                           True, "classroom", None, 0.0).encode(), t0 + 200_000_000)
        w.write_liveliness(key_alive(ROOM, "pa"), False, t0 + 400_000_000)
    _, changes, _ = _replay_into_subscriber(path, "--delay", "1.0", tokens_of="coplanar/**")
    tokens = [key for key, _ in changes]
    assert key_alive(ROOM, "pa") in tokens
    assert worker_key not in tokens
