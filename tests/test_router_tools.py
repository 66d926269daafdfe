"""Everything but the peers through one `coplanar router` (mTLS, usrpwd, the roster's ACL) on loopback.

- a depth query: alice's credentials ask the depth worker gpu1 (its own credentials, a real
  `coplanar depth-worker` process with the project's test model) and get its reply; a queryable
  and a token that bob declares on the depth service never reach alice;
- `coplanar record` (the observer `rec`) records the room, `coplanar view` (the observer
  `viewer`) shows it live, and `coplanar replay` (the replayer `replay`) republishes the
  recording into it: the view shows the same peers again. Nobody was denied anything on the way
  (the router's own denial count), and a peer's credentials cannot replay other peers.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from coplanar.depth_worker.testmodel import TEST_MODEL_NAME, TEST_MODEL_PATH
from coplanar.peer.depth_client import DepthClient
from coplanar.shared.net import free_ports, wait_listening
from coplanar.shared.procs import stop_processes, wait_until
from coplanar.shared.protocol import key_depth_worker
from coplanar.shared.recording import Recording
from coplanar.shared.sim import render_room, room_spec

ROOT = Path(__file__).resolve().parents[1]
# The table as the paper estimates it (plane, hull): these tests are about the network and the views,
# not the table's rectangle (issue 14's --table-frame edges, tested on its own), which gives no hull on
# these short rooms for many seconds.
TABLE = ("--table-frame", "paper")
ROOM = "tools"
PEERS = {"alice": "room-a", "bob": "room-b"}

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> tuple[Path, int]:
    out = tmp_path_factory.mktemp("toolkeys") / "room"
    (port,) = free_ports(1)
    result = subprocess.run([sys.executable, "-m", "coplanar", "keys", ROOM, "--peers", *PEERS, "--workers", "gpu1",
                             "--observers", "rec", "viewer", "--replayers", "replay", "--router-host", "127.0.0.1",
                             "--port", str(port), "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                            timeout=30)
    assert result.returncode == 0, result.stderr
    assert "replayer replay" in result.stdout
    return out, port


class Router:
    """`coplanar router` with the roster's ACL, counting denials per identity (--deny-detail)."""

    def __init__(self, keys: Path, port: int, stats: Path) -> None:
        self.stats = stats
        self.proc = subprocess.Popen([sys.executable, "-m", "coplanar",
                                      "router", "--config", str(keys / "router.json5"),
                                      "--listen", f"tls/127.0.0.1:{port}", "--deny-detail", "--stats-json",
                                      str(stats)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        assert "listening on" in line, line + self.proc.stderr.read()

    def stop(self) -> dict[str, int]:
        """Stops the router; its denial counts by identity."""
        self.proc.send_signal(signal.SIGTERM)
        self.proc.communicate(timeout=15)
        return json.loads(self.stats.read_text())["denials"]


def _session(keys: Path, ident: str) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_file(str(keys / f"{ident}.json5")))


def test_a_depth_query_through_the_router(keys, tmp_path):
    out, port = keys
    router = Router(out, port, tmp_path / "router.json")
    worker = subprocess.Popen([sys.executable, "-m", "coplanar", "depth-worker", "--model", str(TEST_MODEL_PATH),
                               "--device", "cpu", "--threads", "1", "--status-every", "0", "--worker-id", "gpu1",
                               "--config", str(out / "gpu1.json5")], cwd=ROOT, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)
    sessions: list[zenoh.Session] = []
    client = None
    try:
        alice, bob = _session(out, "alice"), _session(out, "bob")
        sessions += [alice, bob]
        # bob tries to serve depth: its queryable and its worker token are dropped at the router.
        fake = [bob.declare_queryable(key_depth_worker(TEST_MODEL_NAME, "bob"), lambda q: q.reply(q.key_expr, b"x")),
                bob.liveliness().declare_token(key_depth_worker(TEST_MODEL_NAME, "bob"))]
        client = DepthClient(alice, TEST_MODEL_NAME, deadline_ms=3000, peer="alice")
        assert wait_until(lambda: client.workers == ["gpu1"], 40.0, 0.1), (client.workers, worker.poll())
        image = np.tile(np.linspace(0, 255, 320, dtype=np.uint8), (240, 1))
        image = np.dstack([image, image[:, ::-1], np.full_like(image, 128)])

        def answered():
            client.submit(1, image)
            r = client.latest()
            return r if r is not None and r.worker_id == "gpu1" else None

        result = wait_until(answered, 20.0, 0.2)
        assert result is not None, client.stats
        assert result.depth.shape == (240, 320) and np.isfinite(result.depth).all()
        replies = list(alice.get(key_depth_worker(TEST_MODEL_NAME, "bob"), timeout=1.0))
        assert replies == [] and client.workers == ["gpu1"]
        for f in fake:
            f.undeclare()
    finally:
        if client is not None:
            client.close()
        for s in sessions:
            s.close()
        stop_processes([worker])
        denials = router.stop()
    assert set(denials) == {"bob"}, denials  # bob's queryable and token, dropped at the router; nobody else


def _state(port: int) -> dict:
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/state.json", timeout=5) as r:
        return json.loads(r.read())


def _shown(port: int) -> dict[str, str]:
    return {p["id"]: p["shown"] for p in _state(port).get("peers", [])}


def test_record_view_and_replay_through_the_router(keys, tmp_path):
    out, port = keys
    router = Router(out, port, tmp_path / "router.json")
    rooms = ROOT / ".cache" / "coplanar" / "test-rooms"
    for name in PEERS.values():
        render_room(room_spec(name, frames=45), rooms / f"{name}-45")
    (web,) = free_ports(1)
    mcap = tmp_path / "room.mcap"
    view = subprocess.Popen([sys.executable, "-m", "coplanar", "view", "--room", ROOM, "--port", str(web), "--config",
                             str(out / "viewer.json5")], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    rec = subprocess.Popen([sys.executable, "-m", "coplanar", "record", str(mcap), "--room", ROOM, "--config",
                            str(out / "rec.json5")], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    peers = {p: subprocess.Popen([sys.executable, "-m", "coplanar",
                                  "peer", "--id", p, "--source", str(rooms / f"{r}-45"),
                                  "--tracker", "groundtruth", *TABLE, "--room", ROOM, "--realtime", "--loop",
                                  "--config", str(out / f"{p}.json5")], cwd=ROOT, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True)
             for p, r in PEERS.items()}
    replay = None
    try:
        assert wait_listening(web, 30.0), view.stderr.read() if view.poll() is not None else "view not listening"
        # Live: the viewer's dashboard shows both peers tracking, and their shared area.
        def together():
            s = _state(web)
            # (the page's state is "{}" until the view's first snapshot)
            return (all(v == "ok" for v in _shown(web).values()) and len(s.get("peers", [])) == 2
                    and s.get("shared_area") is not None and sorted(s["shared_area"]["members"]) == sorted(PEERS))

        assert wait_until(together, 40.0, 0.2), (_state(web), {p: q.poll() for p, q in peers.items()})
        time.sleep(2.0)  # a little of the session for the recording
        stop_processes(peers.values())
        assert wait_until(lambda: set(_shown(web).values()) == {"lost"}, 10.0, 0.1), _shown(web)
        rec.send_signal(signal.SIGINT)
        assert rec.wait(timeout=20) == 0, rec.stderr.read()
        topics = Recording(mcap).topics()
        for p in PEERS:
            assert f"coplanar/{ROOM}/peer/{p}/pose" in topics and f"coplanar/{ROOM}/peer/{p}/hull" in topics, topics
        # Replay with a peer's credentials: alice may speak only for herself, so bob never comes back.
        replay = subprocess.Popen([sys.executable, "-m", "coplanar", "replay", str(mcap), "--config",
                                   str(out / "alice.json5")], cwd=ROOT, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)
        assert wait_until(lambda: _shown(web).get("alice") == "ok", 20.0, 0.1), _state(web)
        assert _shown(web)["bob"] == "lost"
        stop_processes([replay])
        assert wait_until(lambda: _shown(web)["alice"] == "lost", 10.0, 0.1), _shown(web)
        # The replayer's credentials: both peers come back.
        t_replay = time.time()
        replay = subprocess.Popen([sys.executable, "-m", "coplanar", "replay", str(mcap), "--config",
                                   str(out / "replay.json5")], cwd=ROOT, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)

        def back():
            s = _state(web)
            fresh = {p["id"] for p in s.get("peers", []) if p["shown"] == "ok" and p["pose"]
                     and p["pose"]["recv"] > t_replay}
            return fresh == set(PEERS)

        assert wait_until(back, 30.0, 0.1), _state(web)
        assert replay.wait(timeout=60) == 0, replay.stderr.read()
    finally:
        stop_processes([*peers.values(), rec, view, *([replay] if replay else [])])
        denials = router.stop()
    # Only alice's replay of bob's keys was dropped: the recorder, the viewer, the replayer and the peers
    # themselves had every right they used.
    assert set(denials) == {"alice"}, denials


def test_a_stopping_router_does_not_wait_forever_for_its_session():
    """zenoh's close once hung a CI run's router past SIGTERM; the router closes it on a helper
    thread with a deadline. A real session closes within it; a close that never returns is left."""
    import threading

    from coplanar.peer.router import _close_within

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{free_ports(1)[0]}"]))
    session = zenoh.open(conf)
    assert _close_within(session, 5.0)

    gate = threading.Event()

    class Stuck:  # a close that does not return (what zenoh's did once)
        def close(self):
            gate.wait()

    t0 = time.monotonic()
    assert not _close_within(Stuck(), 0.2)
    assert time.monotonic() - t0 < 1.0
    gate.set()
