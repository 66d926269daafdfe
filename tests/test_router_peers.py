"""Three real `coplanar peer` processes behind one `coplanar router` (mTLS, usrpwd, ACL) on loopback.

- a peer frozen with SIGSTOP (lease 1 s) is seen dead within 1.5 s, the next peer leads with
  its own epoch, and after SIGCONT the frozen one is back in the room;
- the router SIGKILLed and started again on the same port: within 5 s every peer is back,
  with the same leader and the same seats, and no peer restarted.
An observer session (the `rec` identity: read-only) watches tokens, Seats and Status.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
import zenoh.ext as zext

from coplanar.shared.net import free_ports
from coplanar.shared.procs import stop_processes, wait_until
from coplanar.shared.protocol import Seats, Status, key_alive_all, key_peer_all, key_seats, parse_key
from coplanar.shared.sim import render_room, room_spec

ROOT = Path(__file__).resolve().parents[1]
# The table as the paper estimates it (plane, hull): these tests are about the network and the views,
# not the table's rectangle (issue 14's --table-frame edges, tested on its own), which gives no hull on
# these short rooms for many seconds.
TABLE = ("--table-frame", "paper")
ROOM = "bldg"
PEERS = {"alice": "room-a", "bob": "room-b", "carol": "room-c"}

pytestmark = pytest.mark.timeout(90)


class Observer:
    """What a read-only client of the router sees: tokens, the newest Seats, Status by peer, with times."""

    def __init__(self, conf: Path) -> None:
        self.session = zenoh.open(zenoh.Config.from_file(str(conf)))
        self.lock = threading.Lock()
        self.alive: dict[str, bool] = {}
        self.alive_log: list[tuple[float, str, bool]] = []
        self.seats: list[tuple[float, Seats]] = []
        self.status: dict[str, tuple[float, Status]] = {}
        s = self.session
        self.subs = [
            s.liveliness().declare_subscriber(key_alive_all(ROOM), self._on_alive, history=True),
            zext.declare_advanced_subscriber(s, key_seats(ROOM), self._on_seats,
                                             history=zext.HistoryConfig(detect_late_publishers=True)),
            s.declare_subscriber(key_peer_all(ROOM, "status"), self._on_status),
        ]

    def _on_alive(self, sample) -> None:
        peer = parse_key(str(sample.key_expr)).peer
        alive = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            self.alive[peer] = alive
            self.alive_log.append((time.monotonic(), peer, alive))

    def _on_seats(self, sample) -> None:
        with self.lock:
            self.seats.append((time.monotonic(), Seats.decode(sample.payload.to_bytes())))

    def _on_status(self, sample) -> None:
        st = Status.decode(sample.payload.to_bytes())
        with self.lock:
            self.status[st.peer] = (time.monotonic(), st)

    def all_alive(self) -> bool:
        with self.lock:
            return all(self.alive.get(p) for p in PEERS)

    def latest_seats(self) -> Seats | None:
        with self.lock:
            return self.seats[-1][1] if self.seats else None

    def leaders_since(self, t: float) -> dict[str, str | None]:
        with self.lock:
            return {p: st.leader for p, (ts, st) in self.status.items() if ts >= t}

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.session.close()


def start_router(keys: Path, port: int) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "coplanar", "router", "--config", str(keys / "router.json5"),
                             "--listen", f"tls/127.0.0.1:{port}"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    assert "listening on" in proc.stdout.readline()
    return proc


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bldg")
    keys = tmp / "keys"
    (port,) = free_ports(1)
    subprocess.run([sys.executable, "-m", "coplanar", "keys", ROOM, "--peers", *PEERS, "--observers", "rec",
                    "--router-host", "127.0.0.1", "--port", str(port), "--out", str(keys)],
                   cwd=ROOT, check=True, capture_output=True, timeout=30)
    cache = ROOT / ".cache" / "coplanar" / "test-rooms"
    for name in PEERS.values():
        render_room(room_spec(name, frames=45), cache / f"{name}-45")
    state = {"router": start_router(keys, port), "keys": keys, "port": port, "tmp": tmp}
    observer = Observer(keys / "rec.json5")
    procs = {}
    try:
        for peer, name in PEERS.items():
            procs[peer] = subprocess.Popen(
                [sys.executable, "-m", "coplanar", "peer", "--id", peer, "--source", str(cache / f"{name}-45"),
                 "--tracker", "groundtruth", *TABLE, "--room", ROOM, "--realtime", "--loop", "--config",
                 str(keys / f"{peer}.json5"), "--lease-ms", "1000", "--stats-json", str(tmp / f"{peer}.json")],
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        state.update(procs=procs, observer=observer)
        yield state
    finally:
        for p in procs.values():
            p.send_signal(signal.SIGCONT)
        stop_processes([*procs.values(), state["router"]])
        observer.close()


def settled(obs: Observer, leader: str, members: int) -> Seats | None:
    """The newest Seats when `leader` sent them for `members` peers and everyone who should be is alive."""
    s = obs.latest_seats()
    everyone = obs.all_alive() if members == len(PEERS) else True
    return s if everyone and s is not None and s.leader == leader and len(s.seats) == members else None


def test_router_restart_keeps_leader_and_seats(room):
    obs: Observer = room["observer"]
    assert wait_until(lambda: settled(obs, "alice", 3), 30.0, 0.05), (obs.alive, obs.latest_seats())
    time.sleep(1.0)  # past the joins' reseating
    before = obs.latest_seats()
    room["router"].kill()
    room["router"].wait()
    assert wait_until(lambda: not obs.all_alive(), 5.0, 0.02)  # the router's loss reached everyone
    t_restart = time.monotonic()
    room["router"] = start_router(room["keys"], room["port"])

    def back() -> bool:
        leaders = obs.leaders_since(t_restart)
        return obs.all_alive() and len(leaders) == 3 and set(leaders.values()) == {"alice"}

    assert wait_until(back, 5.0, 0.02), (obs.alive, obs.leaders_since(t_restart))
    took = time.monotonic() - t_restart
    # The same seats: re-fetched from alice's cache by the observer, unchanged by anyone.
    after = wait_until(lambda: settled(obs, "alice", 3), 2.0, 0.05)
    assert after is not None and after.seats == before.seats and after.epoch == before.epoch, (before, after)
    assert all(p.poll() is None for p in room["procs"].values()), "a peer exited"
    print(f"room back {took:.2f} s after the router restarted")


def test_silent_loss_is_seen_within_the_lease_and_the_frozen_peer_rejoins(room):
    obs: Observer = room["observer"]
    before = wait_until(lambda: settled(obs, "alice", 3), 20.0, 0.05)
    assert before is not None, (obs.alive, obs.latest_seats())
    alice = room["procs"]["alice"]
    t_stop = time.monotonic()
    alice.send_signal(signal.SIGSTOP)
    try:
        assert wait_until(lambda: obs.alive.get("alice") is False, 3.0, 0.01)
        with obs.lock:
            t_dead = next(t for t, p, a in reversed(obs.alive_log) if p == "alice" and not a)
        assert t_dead - t_stop <= 1.5, f"alice seen dead {t_dead - t_stop:.2f} s after SIGSTOP"
        new = wait_until(lambda: settled(obs, "bob", 2), 5.0, 0.02)
        assert new is not None and new.epoch > before.epoch, (before, obs.latest_seats())
    finally:
        alice.send_signal(signal.SIGCONT)
    t_cont = time.monotonic()
    assert wait_until(lambda: obs.all_alive(), 10.0, 0.02), obs.alive
    # Rejoined: alice speaks again, and the room agrees on one leader.
    assert wait_until(lambda: "alice" in obs.leaders_since(t_cont) and len(set(obs.leaders_since(t_cont + 1.5)
                                                                              .values())) == 1
                      and len(obs.leaders_since(t_cont + 1.5)) == 3, 10.0, 0.05), obs.leaders_since(t_cont)
    print(f"alice dead {t_dead - t_stop:.2f} s after SIGSTOP; bob led with epoch {new.epoch}")


def test_peers_kept_their_room_through_the_router_restart(room):
    procs = room["procs"]
    stop_processes(procs.values())
    for peer in PEERS:
        stats = json.loads((room["tmp"] / f"{peer}.json").read_text())
        net = stats.get("network", stats)
        held = [e for e in net["events"] if e["kind"] == "held"]
        assert held, f"{peer} never held its room while the router was away"
        assert net["rejected"] == 0
