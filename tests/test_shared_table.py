"""Three real `coplanar peer` processes share one table (issue 14): edge-aligned table frames, seats at
the edges, on loopback Zenoh (explicit endpoints, no multicast).

The rooms are planar tables (tests/planar_table.py) of the demo's sizes, 1.2 × 0.8, 1.6 × 0.9 and
1.0 × 1.0 m, each user seated at an edge, swaying; the peers run the ground-truth tracker (true poses,
the plane from the rendered depth), so the session tests the table frames, the seats and the
network, not SLAM. `coplanar record`, started first, records the room; `replay --offline` must
re-decide the leader's seats and intersections exactly.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh.ext as zext

from coplanar.peer.leader import EDGE_SEATS
from coplanar.peer.report import PeerReport
from coplanar.recorder.offline import check_recording
from coplanar.session_eval import evaluate_peer, load_truth, shared_area_scores, true_intersection
from coplanar.shared.net import free_port, loopback_config, open_session, wait_listening
from coplanar.shared.protocol import Intersection, ProtocolError, Seats, key_intersection, key_seats
from coplanar.shared.recording import Recording
from tests.planar_table import Scene, seated_views, write_tum

ROOT = Path(__file__).resolve().parents[1]
ROOM = "sharedtable"
TABLES = {"a": ((1.2, 0.8), 15.0), "b": ((1.6, 0.9), -30.0), "c": ((1.0, 1.0), 5.0)}

pytestmark = pytest.mark.timeout(240)


class Observer:
    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.seats: list[tuple[float, Seats]] = []
        self.inters: list[Intersection] = []
        history = zext.HistoryConfig(detect_late_publishers=True, max_samples=1)
        self.subs = [zext.declare_advanced_subscriber(session, key, self._on, history=history)
                     for key in (key_seats(ROOM), key_intersection(ROOM))]

    def _on(self, sample) -> None:
        data = sample.payload.to_bytes()
        try:
            msg = (Seats if str(sample.key_expr).endswith("/seats") else Intersection).decode(data)
        except ProtocolError:
            return
        with self.lock:
            if isinstance(msg, Seats):
                self.seats.append((time.time(), msg))
            else:
                self.inters.append(msg)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _room(tmp: Path, peer: str) -> Path:
    size, yaw = TABLES[peer]
    scene = Scene(size=size, yaw_deg=yaw, centre=(0.05, -0.1), seed=ord(peer))
    return write_tum(scene, seated_views(scene, n=90), tmp / f"room-{peer}")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("shared")
    rooms = {p: _room(tmp, p) for p in TABLES}
    ports = {p: free_port() for p in TABLES}
    obs_session = open_session(loopback_config(free_port(), list(ports.values())))
    obs = Observer(obs_session)
    procs = {}
    stats = {p: tmp / f"{p}.json" for p in TABLES}
    recording = tmp / "room.mcap"
    rport = free_port()
    rec = subprocess.Popen([sys.executable, "-m", "coplanar",
                            "record", str(recording), "--room", ROOM, "--no-multicast",
                            "--listen", f"tcp/127.0.0.1:{rport}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_listening(rport), f"the recorder never listened on port {rport}"
        for i, p in enumerate(TABLES):
            cmd = [sys.executable, "-m", "coplanar", "peer", "--id", p, "--source", str(rooms[p]), "--tracker",
                   "groundtruth", "--mode", "collaboration", "--table-frame", "edges", "--room", ROOM, "--realtime",
                   "--loop", "--duration", "150", "--no-multicast", "--listen", f"tcp/127.0.0.1:{ports[p]}",
                   "--stats-json", str(stats[p])]
            for port in [rport] + [ports[q] for q in list(TABLES)[:i]]:
                cmd += ["--connect", f"tcp/127.0.0.1:{port}"]
            procs[p] = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                        env={**os.environ, "PYTHONUNBUFFERED": "1"})
        smallest = min(w * d for (w, d), _ in TABLES.values())
        end = time.time() + 150
        reached = False
        while time.time() < end and not reached:
            with obs.lock:
                # Every table a rectangle on its edge seat (a table is seated once it is known to be one),
                # and the shared area the demo's target.
                seated = any(s.n == EDGE_SEATS and set(s.seats) == set(TABLES) for _, s in obs.seats)
                reached = seated and any(set(i.members) == set(TABLES) and i.area >= 0.6 * smallest
                                         for i in obs.inters[-1:])
            if any(p.poll() is not None for p in procs.values()):
                break
            time.sleep(0.2)
        time.sleep(2.0)  # poses flow under the final seats
        t_stop = time.time()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        errs = {}
        for name, p in procs.items():
            try:
                _, err = p.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                _, err = p.communicate()
            errs[name] = err.decode(errors="replace")
        time.sleep(0.3)
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=20)
    finally:
        for p in [rec, *procs.values()]:
            if p.poll() is None:
                p.kill()
        obs.close()
        obs_session.close()
    return {"rooms": rooms, "reached": reached, "errs": errs, "rc": {p: q.returncode for p, q in procs.items()},
            "stats": {p: json.loads(f.read_text()) for p, f in stats.items() if f.is_file()}, "obs": obs,
            "t_stop": t_stop, "recording": recording}


def test_the_peers_reach_the_shared_area_the_tables_allow(session):
    assert all(rc == 0 for rc in session["rc"].values()), session["errs"]
    assert session["reached"], [(i.members, i.area) for i in session["obs"].inters[-5:]]
    stats = {p: PeerReport.from_dict(d) for p, d in session["stats"].items()}
    truths = {p: load_truth(session["rooms"][p]) for p in TABLES}
    at = session["t_stop"] - 0.5
    evals = {p: evaluate_peer(stats[p], truths[p], at=at)[0] for p in TABLES}
    scores = shared_area_scores(stats, evals, truths, true_intersection(list(evals.values())), "collaboration", at)
    assert scores["members"] == sorted(TABLES)
    assert scores["best_seated"] == pytest.approx(1.0 * 0.8, rel=0.02)  # min widths × min depths, aligned
    assert scores["of_smallest"] >= 0.6
    assert scores["of_best"] >= 0.85 and scores["valid_of_best"] >= 0.85
    assert scores["iou"] >= 0.85


def test_every_table_is_a_rectangle_framed_at_the_users_edge(session):
    for p, st in session["stats"].items():
        assert st["plane"]["shape"] == "rectangle" and st["plane"]["frame"] == "edges"
        hull = np.asarray(st["plane"]["hull_xz"])
        (w, d), _ = TABLES[p]
        # Seated at a long edge (planar_table.seated_views): depth along x, width along z.
        assert 2 * hull[:, 0].max() == pytest.approx(d, abs=0.03)
        assert 2 * hull[:, 1].max() == pytest.approx(w, abs=0.03)


def test_seats_are_the_edges_and_nobody_seated_moves(session):
    # The seats while everyone was in the session (they leave when the test stops them).
    seats = [s for t, s in session["obs"].seats if s.leader == "a" and t < session["t_stop"]]
    final = seats[-1]
    assert final.n == EDGE_SEATS and sorted(final.seats) == sorted(TABLES)
    assert len(set(final.seats.values())) == 3
    for before, after in zip(seats, seats[1:], strict=False):
        assert all(after.seats[p] == s for p, s in before.seats.items() if p in after.seats)
    # The demo's three tables: a and b (both at a long edge) face each other, c at the side.
    assert (final.seats["a"] - final.seats["b"]) % 4 == 2, [s.seats for s in seats]


def test_offline_replay_re_decides_the_seats_and_intersections(session):
    report = check_recording(Recording(session["recording"]))
    assert report.seats >= 1 and report.seats_equal == report.seats and report.leader_differs == 0
    # Every Intersection whose inputs the recording holds is re-decided bit for bit. On a loaded box
    # zenoh may drop a Hull on the recorder's link (puts drop under congestion), and an Intersection
    # made from it cannot be re-run; those are counted as such, never more.
    assert report.intersections >= 1 and report.membership_differs == 0
    exact = report.intersections_exact + report.intersections_exact_with_racing_hull \
        + report.intersections_exact_with_earlier_hull
    assert exact >= report.intersections - report.named_hulls_not_recorded, report.as_dict()
