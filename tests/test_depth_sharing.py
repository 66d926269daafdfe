"""Several depth workers on one model over real Zenoh on loopback: the clients share them out and cover for them.

Zenoh alone routes every query of one session on the shared key to the same worker; the
client picks a worker per request from the workers' liveliness tokens instead.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from contextlib import ExitStack

import numpy as np
import pytest

from coplanar.depth_worker.model import DepthModel
from coplanar.depth_worker.server import DepthServer
from coplanar.depth_worker.testmodel import TEST_MODEL_NAME, TEST_MODEL_PATH, ramp_image
from coplanar.peer.depth_client import DepthClient
from coplanar.shared.net import free_ports, loopback_config, open_session
from coplanar.shared.procs import stop_processes, wait_until
from coplanar.shared.protocol import key_depth_worker

pytestmark = pytest.mark.timeout(120)
MODEL = TEST_MODEL_NAME


def image() -> np.ndarray:
    return ramp_image(120, 160)


def reply_to(client: DepthClient, frame: int, timeout: float = 5.0):
    """The result for `frame` once it has come, or None when it has not within `timeout`."""
    return wait_until(lambda: (r := client.latest()) is not None and r.frame == frame and r, timeout, 0.002) or None


def ask(client: DepthClient, frame: int, img: np.ndarray, timeout: float = 5.0):
    """Submit one frame and wait for its reply; the result, or None when it never came."""
    client.submit(frame, img)
    return reply_to(client, frame, timeout)


@pytest.fixture(scope="module")
def model():
    return DepthModel(TEST_MODEL_PATH, device="cpu", threads=1)


class Workers:
    """In-process workers, each with its own Zenoh session listening on its own port."""

    def __init__(self, stack: ExitStack, model: DepthModel, n: int, **server_args) -> None:
        self.stack, self.model, self.server_args = stack, model, server_args
        self.ports: list[int] = []
        self.servers: list[DepthServer] = []
        for _ in range(n):
            self.add()

    def add(self, worker_id: str | None = None, **server_args) -> DepthServer:
        (port,) = free_ports(1)
        session = open_session(loopback_config(port, self.ports))
        self.stack.callback(session.close)
        server = DepthServer(session, self.model, MODEL, worker_id=worker_id or f"w{len(self.servers)}",
                             **{**self.server_args, **server_args})
        self.stack.callback(server.close)
        self.ports.append(port)
        self.servers.append(server)
        return server

    def client(self, peer: str, **client_args) -> DepthClient:
        (port,) = free_ports(1)
        session = open_session(loopback_config(port, self.ports))
        self.stack.callback(session.close)
        client = DepthClient(session, MODEL, peer=peer, **client_args)
        self.stack.callback(client.close)
        return client


def test_two_workers_share_one_clients_requests(model):
    n = 40
    with ExitStack() as stack:
        workers = Workers(stack, model, 2)
        client = workers.client("alice", deadline_ms=2000)
        assert wait_until(lambda: client.workers == ["w0", "w1"]), "the client never saw both workers' tokens"
        img = image()
        results = [ask(client, f, img) for f in range(n)]
        assert all(r is not None for r in results)
        by_id = Counter(r.worker_id for r in results)
        served = [s.stats.replies for s in workers.servers]
        assert sum(served) == n and by_id == {"w0": served[0], "w1": served[1]}
        assert min(served) >= 0.35 * n, served
        # In turn, not by chance: consecutive requests go to different workers.
        assert all(a.worker_id != b.worker_id for a, b in zip(results, results[1:], strict=False))
        assert len({r.worker for r in results}) == 2  # two Zenoh ids answered, not one
        assert client.stats.by_worker == by_id


def test_three_clients_two_workers_each_worker_gets_about_half(model):
    per_client = 30
    with ExitStack() as stack:
        workers = Workers(stack, model, 2)
        clients = [workers.client(f"peer{i}", deadline_ms=2000) for i in range(3)]
        assert wait_until(lambda: all(c.workers == ["w0", "w1"] for c in clients))
        img = image()
        got: list[list] = [[] for _ in clients]

        def run(i: int) -> None:
            got[i] = [ask(clients[i], f, img, 10.0) for f in range(per_client)]

        threads = [threading.Thread(target=run, args=(i,)) for i in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert all(r is not None for rs in got for r in rs)
        served = [s.stats.replies for s in workers.servers]
        total = 3 * per_client
        assert sum(served) == total
        assert all(abs(c / total - 0.5) <= 0.1 for c in served), served
        for rs in got:  # every peer, not only the sum, is spread over both workers
            counts = Counter(r.worker_id for r in rs)
            assert set(counts) == {"w0", "w1"} and min(counts.values()) >= 0.35 * per_client, counts


def test_a_late_worker_joins_the_rotation(model):
    n = 30
    with ExitStack() as stack:
        workers = Workers(stack, model, 1)
        client = workers.client("alice", deadline_ms=2000)
        img = image()
        assert wait_until(lambda: client.workers == ["w0"])
        assert all(ask(client, f, img).worker_id == "w0" for f in range(5))
        late = workers.add("w-late")
        assert wait_until(lambda: client.workers == ["w-late", "w0"]), client.workers
        results = [ask(client, 100 + f, img) for f in range(n)]
        counts = Counter(r.worker_id for r in results)
        assert min(counts["w0"], counts["w-late"]) >= 0.35 * n, counts
        assert late.stats.replies == counts["w-late"]


def test_a_refusing_worker_is_skipped_and_its_frame_goes_to_the_other(model):
    """A worker whose every request is stale (max_wait ~0) refuses; the client resends to the good one, then
    leaves the refusing one out for suspend_s."""
    n = 20
    with ExitStack() as stack:
        workers = Workers(stack, model, 0)
        good = workers.add("good")
        bad = workers.add("bad", max_wait_ms=1e-6)
        client = workers.client("alice", deadline_ms=2000, suspend_s=60.0)
        assert wait_until(lambda: client.workers == ["bad", "good"])
        img = image()
        results = [ask(client, f, img) for f in range(n)]
        assert all(r is not None and r.worker_id == "good" for r in results)
        assert good.stats.replies == n and bad.stats.errors["stale"] <= 1
        assert client.stats.errors == bad.stats.errors["stale"] and client.stats.resent == client.stats.errors


def test_a_hung_worker_costs_one_deadline_then_the_other_covers(model):
    """A worker that never answers (its queryable declared, nothing served) keeps its token; the client moves
    the request to the other worker at the deadline instead of waiting out late_ms, and skips the hung one."""
    with ExitStack() as stack:
        workers = Workers(stack, model, 1)
        (port,) = free_ports(1)
        hung = open_session(loopback_config(port, workers.ports))
        stack.callback(hung.close)
        held = []  # queries kept unanswered (dropping them would end the query at once)
        hung_key = key_depth_worker(MODEL, "hung")
        queryable = hung.declare_queryable(hung_key, held.append, complete=True)
        stack.callback(queryable.undeclare)
        token = hung.liveliness().declare_token(hung_key)
        stack.callback(token.undeclare)
        workers.ports.append(port)
        client = workers.client("alice", deadline_ms=200, late_ms=5000, suspend_s=60.0)
        assert wait_until(lambda: client.workers == ["hung", "w0"])
        img = image()
        t0 = time.monotonic()
        results = [ask(client, f, img) for f in range(10)]
        elapsed = time.monotonic() - t0
        assert all(r is not None and r.worker_id == "w0" for r in results)
        assert len(held) <= 1 and client.stats.timeouts == len(held)
        assert elapsed < 4.0, f"{elapsed:.1f} s: the client waited on the hung worker"
        held.clear()


def _spawn(listen: int, connect: list[int], worker_id: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "coplanar", "depth-worker", "--model", str(TEST_MODEL_PATH), "--device", "cpu",
           "--threads", "1", "--status-every", "0", "--no-multicast", "--listen", f"tcp/127.0.0.1:{listen}",
           "--worker-id", worker_id]
    for p in connect:
        cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _started(proc: subprocess.Popen, timeout: float = 60.0) -> bool:
    done = threading.Event()

    def read():
        for line in proc.stderr:
            if re.search(r"as zenoh id [0-9a-f]+", line):
                done.set()

    threading.Thread(target=read, daemon=True).start()
    return done.wait(timeout)


def test_a_worker_killed_mid_run_loses_at_most_the_request_in_flight():
    peer_port, *worker_ports = free_ports(4)
    peer = open_session(loopback_config(peer_port))
    ids = ["wa", "wb", "wc"]
    procs = [_spawn(p, [peer_port], w) for p, w in zip(worker_ports, ids, strict=True)]
    try:
        assert all(_started(p) for p in procs), "a worker did not start"
        client = DepthClient(peer, MODEL, deadline_ms=1000, peer="alice")
        try:
            assert wait_until(lambda: client.workers == ids, 20.0), client.workers
            img = image()
            answered, unanswered = [], []
            victim = None
            for f in range(60):
                if f == 20:
                    # The worker whose turn frame 20 is: killed while it holds that request.
                    victim_id = ids[(ids.index(answered[-1].worker_id) + 1) % len(ids)]
                    victim = procs[ids.index(victim_id)]
                    client.submit(f, img)
                    time.sleep(0.002)  # the request is out
                    victim.send_signal(signal.SIGKILL)
                    r = reply_to(client, f)
                else:
                    r = ask(client, f, img)
                (answered if r else unanswered).append(r or f)
            assert victim.wait(timeout=10) == -signal.SIGKILL
            assert len(unanswered) <= 1, unanswered
            st = client.stats
            assert st.lost <= 1 and st.resent >= st.lost, st  # the request it held went to the next worker
            after = [r.worker_id for r in answered if r.frame > 20]
            survivors = [w for w in ids if w != victim_id]
            assert victim_id not in after and set(after) == set(survivors)  # the rest keep the rotation
            assert min(Counter(after).values()) >= 0.35 * len(after)
            assert wait_until(lambda: client.workers == survivors, 5.0)
            assert client.answering is True
        finally:
            client.close()
    finally:
        stop_processes(procs)
        peer.close()


def test_a_token_under_the_reserved_worker_id_is_never_chosen(model):
    """An old worker may still call itself `reply`; no key can be built for it, so it is skipped."""
    from coplanar.shared.protocol import key_depth

    with ExitStack() as stack:
        workers = Workers(stack, model, 1)
        (port,) = free_ports(1)
        old = open_session(loopback_config(port, workers.ports))
        stack.callback(old.close)
        token = old.liveliness().declare_token(f"{key_depth(MODEL)}/reply")
        stack.callback(token.undeclare)
        client = workers.client("alice", deadline_ms=2000)
        assert wait_until(lambda: client.workers == ["w0"])
        time.sleep(0.2)  # the reserved token has had time to arrive too
        img = image()
        results = [ask(client, f, img) for f in range(6)]
        assert all(r is not None and r.worker_id == "w0" for r in results)
        assert client.workers == ["w0"] and client.stats.by_worker == {"w0": 6}
