"""Three real `coplanar peer` processes on rendered rooms, on loopback (explicit endpoints, no multicast).

One scripted session, observed by a separate Zenoh session in the test:
  a and b start while a rogue publisher floods the room's keys with hostile messages;
  c joins late; everyone agrees; then a (the leader) is killed with SIGKILL.
Each test below asserts one property of that session.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
import zenoh.ext as zext
from shapely.geometry import Polygon

from coplanar.peer.report import PeerReport
from coplanar.session_eval import avatar_errors, evaluate_peer, intersection_at, load_truth, state_at
from coplanar.shared.geometry import hull_to_shared
from coplanar.shared.net import free_port, loopback_config, open_session
from coplanar.shared.protocol import (
    Hull,
    Intersection,
    Pose,
    ProtocolError,
    Seats,
    key_hull,
    key_intersection,
    key_pose,
    key_seats,
)
from coplanar.shared.sim import render_room, room_spec

ROOT = Path(__file__).resolve().parents[1]
ROOM = "nettest"
FRAMES = 45
PEERS = {"a": "room-a", "b": "room-b", "c": "room-c"}

pytestmark = pytest.mark.timeout(240)


def _rooms() -> dict[str, Path]:
    cache = ROOT / ".cache" / "coplanar" / "test-rooms"
    out = {}
    for peer, name in PEERS.items():
        d = cache / f"{name}-{FRAMES}"
        render_room(room_spec(name, frames=FRAMES), d)
        out[peer] = d
    return out


def _start_peer(peer: str, room_dir: Path, port: int, connect: list[int], stats: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "coplanar",
           "peer", "--id", peer, "--source", str(room_dir), "--tracker", "groundtruth",
           "--mode", "collaboration", "--room", ROOM, "--realtime", "--loop", "--duration", "120",
           "--no-multicast", "--listen", f"tcp/127.0.0.1:{port}", "--stats-json", str(stats)]
    for p in connect:
        cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


class Observer:
    """The test's own view of the room: what the leader published, when."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.seats: list[tuple[float, Seats]] = []
        self.inters: list[tuple[float, Intersection]] = []
        history = zext.HistoryConfig(detect_late_publishers=True, max_samples=1)
        self.subs = [
            zext.declare_advanced_subscriber(session, key_seats(ROOM), self._on, history=history),
            zext.declare_advanced_subscriber(session, key_intersection(ROOM), self._on, history=history),
        ]

    def _on(self, sample: zenoh.Sample) -> None:
        now = time.time()
        data = sample.payload.to_bytes()
        try:
            msg = (Seats if str(sample.key_expr).endswith("/seats") else Intersection).decode(data)
        except ProtocolError:
            return  # the rogue's own forgeries
        with self.lock:
            (self.seats if isinstance(msg, Seats) else self.inters).append((now, msg))

    def wait(self, cond, timeout: float, what: str) -> None:
        end = time.time() + timeout
        while time.time() < end:
            with self.lock:
                if cond(self):
                    return
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _rogue(session: zenoh.Session, stop: threading.Event, counts: dict) -> None:
    """Malformed, oversized, NaN-filled and spoofed-sender messages on the room's keys."""
    good = Pose(peer="a", seq=1, t=time.time(), state="ok", p=(0.0, 0.5, 1.0), q=(0.0, 0.0, 0.0, 1.0),
                scaled=True, mode="collaboration", seat=0)
    nan_pose = msgpack.packb({**msgpack.unpackb(good.encode()), "p": [math.nan, 0.0, 0.0]})
    nan_hull = msgpack.packb({"v": 1, "peer": "b", "seq": 1, "t": 0.0, "pts": [[0, 0], [1, math.nan], [0, 1]],
                              "inliers": 3, "rms": 0.0, "scaled": True})
    huge_hull = Hull(peer="b", seq=1, t=0.0, pts=tuple((math.cos(k), math.sin(k)) for k in range(3)),
                     inliers=1, rms=0.0, scaled=True).encode() + b"\0" * 200_000
    bad_seats = msgpack.packb({"v": 1, "leader": "a", "epoch": 10**6, "n": 2, "seats": {"a": 5}})
    bad_inter = msgpack.packb({"v": 1, "leader": "a", "epoch": 10**6, "t": 0.0, "members": ["a"],
                               "pts": [[0, 0], [1, 0], [math.inf, 1]], "area": 1.0})
    msgs = [
        (key_pose(ROOM, "b"), good.encode()),  # a's pose on b's key: spoofed sender
        (key_pose(ROOM, "a"), nan_pose),
        (key_pose(ROOM, "a"), b"\xc1\xff not msgpack"),
        (key_hull(ROOM, "b"), nan_hull),
        (key_hull(ROOM, "b"), huge_hull),
        (key_seats(ROOM), bad_seats),
        (key_intersection(ROOM), bad_inter),
    ]
    pubs = {k: session.declare_publisher(k) for k in {k for k, _ in msgs}}
    while not stop.is_set():
        for k, m in msgs:
            pubs[k].put(m)
            counts["sent"] += 1
        # A well-formed pose from a peer with no liveliness token: not an avatar.
        pubs.setdefault(key_pose(ROOM, "zz"), session.declare_publisher(key_pose(ROOM, "zz")))
        pubs[key_pose(ROOM, "zz")].put(Pose(peer="zz", seq=counts["sent"], t=time.time(), state="ok",
                                            p=(0.0, 0.5, 1.0), q=(0.0, 0.0, 0.0, 1.0), scaled=True,
                                            mode="collaboration", seat=None).encode())
        stop.wait(0.1)
    for p in pubs.values():
        p.undeclare()


@pytest.fixture(scope="module")
def session_run(tmp_path_factory):
    rooms = _rooms()
    tmp = tmp_path_factory.mktemp("net")
    ports = {p: free_port() for p in PEERS}
    obs_port = free_port()
    obs_session = open_session(loopback_config(obs_port, [ports["a"], ports["b"]]))
    obs = Observer(obs_session)
    stop = threading.Event()
    counts = {"sent": 0}
    rogue = threading.Thread(target=_rogue, args=(obs_session, stop, counts), daemon=True)
    procs: dict[str, subprocess.Popen] = {}
    info: dict = {"rooms": rooms, "stats": {p: tmp / f"{p}.json" for p in PEERS}}
    try:
        procs["a"] = _start_peer("a", rooms["a"], ports["a"], [], info["stats"]["a"])
        procs["b"] = _start_peer("b", rooms["b"], ports["b"], [ports["a"]], info["stats"]["b"])
        rogue.start()
        obs.wait(lambda o: any(i.leader == "a" and set(i.members) == {"a", "b"} and i.area > 0
                               for _, i in o.inters), 60, "a's intersection of a and b")
        info["t_c_start"] = time.time()
        procs["c"] = _start_peer("c", rooms["c"], ports["c"], [ports["a"], ports["b"]], info["stats"]["c"])
        obs.wait(lambda o: any(i.leader == "a" and set(i.members) == set(PEERS) for _, i in o.inters), 60,
                 "an intersection of all three tables")
        # With seats at the edges a peer is seated once its table is known to be a rectangle.
        obs.wait(lambda o: any(s.leader == "a" and set(s.seats) == set(PEERS) for _, s in o.seats), 60,
                 "seats for all three")
        time.sleep(3.0)  # poses and avatars flow between all three
        with obs.lock:
            info["before_kill"] = (list(obs.seats), list(obs.inters))
        info["t_kill"] = time.time()
        procs["a"].send_signal(signal.SIGKILL)
        obs.wait(lambda o: any(s.leader == "b" for _, s in o.seats), 10, "seats from the new leader b")
        time.sleep(1.5)
        with obs.lock:
            info["after_kill"] = (list(obs.seats), list(obs.inters))
    finally:
        stop.set()
        rogue.join(timeout=5)
        info["t_term"] = time.time()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for name, p in procs.items():
            try:
                _, err = p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                _, err = p.communicate()
            info.setdefault("stderr", {})[name] = err.decode(errors="replace")
            info.setdefault("rc", {})[name] = p.returncode
        obs.close()
        obs_session.close()
    info["rogue_sent"] = counts["sent"]
    # The raw files (their keys are the format under test) and the same files as the typed report readers take.
    info["peer_stats"] = {p: json.loads(f.read_text()) for p, f in info["stats"].items() if f.is_file()}
    info["reports"] = {p: PeerReport.from_dict(d) for p, d in info["peer_stats"].items()}
    return info


def test_survivors_exit_cleanly_and_leader_was_killed(session_run):
    assert session_run["rc"]["a"] == -signal.SIGKILL
    for p in ("b", "c"):
        assert session_run["rc"][p] == 0, session_run["stderr"][p]
        assert p in session_run["peer_stats"]


def test_seats_and_intersection_agree_and_match_hulls(session_run):
    seats_msgs, inters = session_run["before_kill"]
    last_seats = [s for _, s in seats_msgs if s.leader == "a"][-1]
    # Rectangular tables: seats at the table's edges (peer/leader.py), one each.
    assert sorted(last_seats.seats) == ["a", "b", "c"] and last_seats.n == 4
    assert len(set(last_seats.seats.values())) == 3
    last_inter = [i for _, i in inters if i.leader == "a"][-1]
    t_kill = session_run["t_kill"]
    # b and c accepted exactly what a published last before it died.
    for p in ("b", "c"):
        ev = session_run["peer_stats"][p]["network"]["events"]
        got = [e for e in ev if e["kind"] == "intersection" and e["leader"] == "a" and e["t"] < t_kill][-1]
        assert got["epoch"] == last_inter.epoch
        np.testing.assert_allclose(np.asarray(got["pts"]), np.asarray(last_inter.pts))
        seats = [e for e in ev if e["kind"] == "seats" and e["leader"] == "a" and e["t"] < t_kill][-1]
        assert seats["seats"] == last_seats.seats
    # After the kill (and before the test stops them) the survivors agree on the new leader's
    # seats: a's seat freed, nobody moved.
    t_term = session_run["t_term"]
    for p in ("b", "c"):
        ev = session_run["peer_stats"][p]["network"]["events"]
        seats = [e for e in ev if e["kind"] == "seats" and t_kill < e["t"] < t_term][-1]
        assert seats["leader"] == "b" and seats["seats"] == {q: last_seats.seats[q] for q in ("b", "c")}
    # The last intersection is the intersection of b's and c's hulls in P'.
    hulls = []
    for p in ("b", "c"):
        st = session_run["reports"][p]
        _, theta = state_at(st, t_term)
        hulls.append(Polygon(hull_to_shared(st.plane.hull, theta)))
    expected = hulls[0].intersection(hulls[1])
    last = intersection_at(session_run["reports"]["c"], t_term)
    assert last["leader"] == "b" and last["members"] == ["b", "c"]
    got = Polygon(last["pts"])
    assert got.symmetric_difference(expected).area < 0.02 * expected.area


def test_hulls_lie_on_the_true_tables(session_run):
    for p in ("b", "c"):
        st = session_run["reports"][p]
        _, row = evaluate_peer(st, load_truth(session_run["rooms"][p]))
        assert row["normal_error_deg"] < 0.5
        hull = Polygon(st.plane.hull)
        assert hull.area > 0.1
        # The hull grows over the table as the camera sees it; what it claims is on the table.
        assert row["hull_iou"] is not None and row["hull_iou"] > 0.25


def test_avatars_within_1cm_1deg_of_truth(session_run):
    stats = session_run["reports"]
    evals = {p: evaluate_peer(stats[p], load_truth(session_run["rooms"][p]))[0] for p in ("b", "c")}
    truths = {p: load_truth(session_run["rooms"][p]) for p in ("b", "c")}
    for r, s in (("b", "c"), ("c", "b")):
        errs = avatar_errors(stats[r], evals[r], {s: (stats[s], evals[s], truths[s])})
        assert s in errs and errs[s]["n"] > 10, errs
        assert errs[s]["pos_cm_p95"] < 1.0 and errs[s]["rot_deg_p95"] < 1.0, errs
    for p in ("b", "c"):
        peers_seen = {a.peer for a in stats[p].network.avatars}
        assert "zz" not in peers_seen and "a" in peers_seen


def test_new_leader_epoch_within_1s_of_sigkill(session_run):
    t_kill = session_run["t_kill"]
    seats_before, inters_before = session_run["before_kill"]
    max_a = max([s.epoch for _, s in seats_before] + [i.epoch for _, i in inters_before])
    for p in ("b", "c"):
        ev = session_run["peer_stats"][p]["network"]["events"]
        new = [e for e in ev if e["kind"] in ("seats", "intersection") and e["leader"] == "b" and e["t"] > t_kill]
        assert new, f"{p} never took a message from the new leader"
        assert new[0]["t"] - t_kill < 1.0
        assert new[0]["epoch"] > max_a


def test_late_joiner_has_state_within_200ms(session_run):
    st = session_run["peer_stats"]["c"]
    t0 = st["network"]["t_open"]
    ev = st["network"]["events"]

    def first(pred):
        return min((e["t"] for e in ev if pred(e)), default=math.inf) - t0

    assert first(lambda e: e["kind"] == "seats" and e["leader"] == "a") < 0.2
    assert first(lambda e: e["kind"] == "intersection" and e["leader"] == "a") < 0.2
    assert first(lambda e: e["kind"] == "hull" and e["peer"] == "a") < 0.2
    assert first(lambda e: e["kind"] == "hull" and e["peer"] == "b") < 0.2


def test_rogue_messages_rejected_and_counted(session_run):
    assert session_run["rogue_sent"] > 20
    for p in ("b", "c"):
        net = session_run["peer_stats"][p]["network"]
        assert net["rejected"] > 10
        # Rejections are attributed to the keys they came on; seats/intersection have no sender.
        assert {"a", "b"} <= set(net["rejected_by_sender"])
        # The rogue's forged seats (epoch 10**6) never replaced the leader's.
        assert all(e["epoch"] < 10**6 for e in net["events"] if e["kind"] in ("seats", "intersection"))
