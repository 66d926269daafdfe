"""The depth worker over real Zenoh on loopback: round trip, bad requests, failover, the peer's client."""

from __future__ import annotations

import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time

import cv2
import msgpack
import numpy as np
import onnx
import pytest
import zenoh
from onnx import TensorProto, helper, numpy_helper

from coplanar.cli import main as coplanar_main
from coplanar.depth_worker.model import DepthModel
from coplanar.depth_worker.server import MAX_WAIT_MS, DepthServer
from coplanar.depth_worker.testmodel import TEST_MODEL_NAME, TEST_MODEL_PATH, ramp_image
from coplanar.peer.depth_client import DEFAULT_DEADLINE_MS, DepthClient, DepthResult, depth_for_render
from coplanar.shared.net import free_port, loopback_config, open_session
from coplanar.shared.procs import stop_processes, wait_until
from coplanar.shared.protocol import (
    MAX_BYTES,
    VERSION,
    DepthError,
    DepthReply,
    DepthRequest,
    decode_depth_reply,
    key_depth,
)

pytestmark = pytest.mark.timeout(90)
MODEL = TEST_MODEL_NAME




@pytest.fixture(scope="module")
def model():
    return DepthModel(TEST_MODEL_PATH, device="cpu")


@pytest.fixture
def network(model):
    """A worker session serving the test model and a peer session connected to it."""
    pw, pp = free_port(), free_port()
    worker = open_session(loopback_config(pw))
    peer = open_session(loopback_config(pp, [pw]))
    server = DepthServer(worker, model, MODEL)
    try:
        assert wait_until(lambda: _answers(peer), 10.0), "worker never became reachable"
        yield worker, peer, server
    finally:
        server.close()
        peer.close()
        worker.close()


def _answers(session) -> bool:
    return _query(session, DepthRequest("probe", 0, time.time(), "png", _png(np.zeros((8, 8, 3), np.uint8))).encode(),
                  timeout=1.0) is not None


def _png(img) -> bytes:
    return cv2.imencode(".png", img)[1].tobytes()


def _query(session, payload: bytes, timeout: float = 5.0):
    for reply in session.get(key_depth(MODEL), payload=payload, timeout=timeout):
        if reply.ok is not None:
            return decode_depth_reply(reply.ok.payload.to_bytes())
    return None


def test_round_trip_returns_the_model_output_at_request_size(network, model):
    _, peer, server = network
    img = ramp_image()
    ans = _query(peer, DepthRequest("alice", 42, time.time(), "png", _png(img)).encode())
    assert isinstance(ans, DepthReply)
    assert (ans.model, ans.frame, ans.w, ans.h, ans.kind, ans.dtype) == (MODEL, 42, 640, 480, "inverse_relative", "f16")
    assert ans.scale is None and ans.shift is None
    assert 0 < ans.infer_ms <= ans.total_ms
    got = np.frombuffer(ans.data, "<f2").reshape(480, 640).astype(np.float32)
    expected, _ = model.predict(img)
    np.testing.assert_allclose(got, expected, atol=2e-3)  # f16 on values in [0, 1]
    assert got[:, 600:].mean() > got[:, :40].mean() + 0.5


def test_sparse_points_give_a_metric_reply(network, model):
    """Points consistent with 1/z = s·pred + t: the worker's alignment must recover metric depth."""
    _, peer, _ = network
    img = ramp_image()
    pred, _ = model.predict(img)
    s, t = 2.0, 0.25
    rng = np.random.default_rng(1)
    u, v = rng.uniform(20, 620, 200), rng.uniform(20, 460, 200)
    z = 1.0 / (s * pred[v.astype(int), u.astype(int)] + t)
    pts = np.stack([np.floor(u), np.floor(v), z], axis=1)
    request = DepthRequest("alice", 7, time.time(), "png", _png(img), tuple(map(tuple, pts.tolist())))
    ans = _query(peer, request.encode())
    assert isinstance(ans, DepthReply) and ans.kind == "metric"
    assert ans.scale == pytest.approx(s, rel=0.01) and ans.shift == pytest.approx(t, rel=0.02)
    depth = np.frombuffer(ans.data, "<f2").reshape(480, 640).astype(np.float32)
    np.testing.assert_allclose(depth, 1.0 / (s * pred + t), rtol=0.01)
    # The data is exactly the reply's own scale and shift applied to the full-size prediction (to f16).
    np.testing.assert_allclose(depth, 1.0 / (ans.scale * pred + ans.shift), rtol=1e-3)


def test_malformed_and_oversized_requests_get_an_error_reply_and_the_worker_lives(network):
    _, peer, server = network
    good = DepthRequest("alice", 1, time.time(), "png", _png(ramp_image(60, 80))).encode()
    bad = {
        "not msgpack": b"\xc1\xc1\xc1 garbage",
        "wrong version": msgpack.packb({"v": 99, "peer": "a", "frame": 1, "t": 0.0, "enc": "png", "img": b""}),
        "missing image": msgpack.packb({"v": VERSION, "peer": "a", "frame": 1, "t": 0.0, "enc": "png"}),
        "bad encoding name": msgpack.packb(
            {"v": VERSION, "peer": "a", "frame": 1, "t": 0.0, "enc": "bmp", "img": b"x"}
        ),
        "not an image": DepthRequest("alice", 2, time.time(), "jpeg", b"\xff\xd8 definitely not a jpeg").encode(),
        "oversized": b"\x00" * (MAX_BYTES["DepthRequest"] + 1),
    }
    for what, payload in bad.items():
        ans = _query(peer, payload)
        assert isinstance(ans, DepthError), what
        assert ans.error, what
    assert server.stats.errors["malformed"] == 5 and server.stats.errors["image"] == 1
    assert "exceeds" in _query(peer, bad["oversized"]).error
    # An empty query (no payload at all) is an error too.
    empty = [decode_depth_reply(r.ok.payload.to_bytes()) for r in peer.get(key_depth(MODEL), timeout=5.0) if r.ok]
    assert len(empty) == 1 and isinstance(empty[0], DepthError)
    ans = _query(peer, good)
    assert isinstance(ans, DepthReply) and ans.frame == 1


def test_client_keeps_the_last_depth_when_the_worker_goes_and_resumes_when_one_answers(model, caplog):
    pw, pp = free_port(), free_port()
    worker = open_session(loopback_config(pw))
    peer = open_session(loopback_config(pp, [pw]))
    caplog.set_level(logging.INFO, logger="coplanar.depth_client")
    server = DepthServer(worker, model, MODEL)
    client = DepthClient(peer, MODEL, deadline_ms=300)
    try:
        img = ramp_image(120, 160)
        i = 0

        def pump(until, timeout=10.0):
            nonlocal i
            end = time.monotonic() + timeout
            while time.monotonic() < end and not until():
                i += 1
                client.submit(i, img)
                time.sleep(0.03)
            return until()

        assert pump(lambda: client.latest() is not None)
        first = client.latest()
        assert first.depth.shape == (120, 160) and client.answering
        server.close()  # the worker's queryable goes away: requests now find nobody
        assert pump(lambda: client.stats.timeouts >= 3)
        assert client.latest() is first  # kept, not cleared
        assert client.answering is False
        misses = [r for r in caplog.records if "no depth worker" in r.getMessage()]
        assert len(misses) == 1, "the miss is reported once, not per frame"
        server = DepthServer(worker, model, MODEL)
        assert pump(lambda: client.latest() is not first and client.answering)
        assert client.latest().frame > first.frame
        assert any("answers again" in r.getMessage() for r in caplog.records)
    finally:
        client.close()
        server.close()
        peer.close()
        worker.close()


def test_client_submit_never_waits_and_the_newest_frame_wins(network):
    _, peer, _ = network
    client = DepthClient(peer, MODEL, deadline_ms=1000)
    try:
        img = ramp_image()
        for k in range(30):
            client.submit(k, img)
        # Had submit() waited for replies, no frame would have been replaced before it was sent (superseded 0).
        assert wait_until(lambda: client.latest() is not None and client.latest().frame == 29 and not client.busy)
        st = client.stats
        assert st.submitted == 30 and st.superseded >= 25 and st.sent == st.replies <= 5
    finally:
        client.close()


def _spawn_worker(listen: int, connect: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "coplanar", "depth-worker", "--model", str(TEST_MODEL_PATH), "--device", "cpu",
         "--threads", "1", "--status-every", "0", "--no-multicast", "--listen", f"tcp/127.0.0.1:{listen}",
         "--connect", f"tcp/127.0.0.1:{connect}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
    )


def _read_zid(proc: subprocess.Popen, lines: list[str], timeout: float = 30.0) -> str:
    found = threading.Event()
    zid: list[str] = []

    def reader():
        for line in proc.stderr:
            lines.append(line)
            m = re.search(r"as zenoh id ([0-9a-f]+)", line)
            if m and not zid:
                zid.append(m.group(1))
                found.set()

    threading.Thread(target=reader, daemon=True).start()
    assert found.wait(timeout), f"worker did not start: {''.join(lines)}"
    return zid[0]


def test_two_workers_one_killed_mid_run_the_other_answers():
    pp = free_port()
    peer = open_session(loopback_config(pp))
    procs, logs = [], [[], []]
    try:
        procs = [_spawn_worker(free_port(), pp) for _ in range(2)]
        zids = [_read_zid(p, lg) for p, lg in zip(procs, logs, strict=True)]
        client = DepthClient(peer, MODEL, deadline_ms=500)
        img = ramp_image(240, 320)
        answered_by: list[tuple[int, str]] = []
        frame = 0

        def pump_until(cond, timeout):
            nonlocal frame
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                frame += 1
                client.submit(frame, img)
                r = client.latest()
                if r is not None and (not answered_by or answered_by[-1][0] != r.frame):
                    answered_by.append((r.frame, r.worker))
                if cond():
                    return True
                time.sleep(0.02)
            return cond()

        assert pump_until(lambda: len(answered_by) >= 10, 30.0)
        serving = answered_by[-1][1]
        assert serving in zids
        victim = procs[zids.index(serving)]
        survivor = zids[1 - zids.index(serving)]
        victim.send_signal(signal.SIGKILL)  # mid-run: requests keep coming
        victim.wait(timeout=10)
        killed_at = len(answered_by)
        assert pump_until(lambda: any(w == survivor for _, w in answered_by[killed_at:]), 20.0)
        n = len(answered_by)
        pump_until(lambda: False, 1.0)
        assert len(answered_by) > n and all(w == survivor for _, w in answered_by[n:])
        assert procs[zids.index(survivor)].poll() is None
        frames = [f for f, _ in answered_by]
        assert frames == sorted(frames)
        # The survivor shuts down cleanly on SIGTERM and says what it served.
        survivor_proc = procs[zids.index(survivor)]
        survivor_proc.send_signal(signal.SIGTERM)
        assert survivor_proc.wait(timeout=15) == 0
        log = logs[zids.index(survivor)]
        assert wait_until(lambda: any("stopped;" in line for line in log), 5.0), "".join(log)
        client.close()
    finally:
        stop_processes(procs)
        peer.close()


def test_cli_bad_model_is_one_sentence(tmp_path, capsys):
    assert coplanar_main(["depth-worker", "--model", str(tmp_path / "none.onnx"), "--no-multicast"]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err
    junk = tmp_path / "weights.onnx"
    junk.write_bytes(b"junk")
    assert coplanar_main(["depth-worker", "--model", str(junk), "--no-multicast"]) == 2
    assert "could not load" in capsys.readouterr().err
    assert coplanar_main(["depth-worker", "--name", "bad/name", "--no-multicast"]) == 2
    assert "--name" in capsys.readouterr().err
    # coplanar/depth/<model>/reply is where recordings keep a model's replies.
    assert coplanar_main(["depth-worker", "--worker-id", "reply", "--no-multicast"]) == 2
    err = capsys.readouterr().err
    assert "--worker-id 'reply' is reserved" in err and "pick another --worker-id" in err


def test_worker_replies_use_the_reply_key_and_zenoh_query_target(network):
    """A foreign client using plain BEST_MATCHING with default consolidation gets exactly one answer."""
    _, peer, _ = network
    payload = DepthRequest("bob", 3, time.time(), "png", _png(ramp_image(48, 64))).encode()
    replies = [r for r in peer.get(key_depth(MODEL), payload=payload, target=zenoh.QueryTarget.BEST_MATCHING,
                                   timeout=5.0) if r.ok is not None]
    assert len(replies) == 1
    assert str(replies[0].ok.key_expr) == key_depth(MODEL)


@pytest.mark.parametrize("wildcard", ["coplanar/depth/**", f"coplanar/depth/{MODEL}/**"])
def test_a_wildcard_query_on_both_of_a_workers_keys_is_answered_once_and_runs_the_model_once(network, model,
                                                                                            wildcard):
    """Both queryables (the shared key and the worker's own) match the wildcard; the worker's own answers."""
    _, peer, server = network
    runs, duplicates = model.runs, server.stats.duplicates
    payload = DepthRequest("bob", 5, time.time(), "png", _png(ramp_image(48, 64))).encode()
    # Every reply until the query ends (each queryable that got it has finished), none merged.
    replies = list(peer.get(wildcard, payload=payload, timeout=5.0, consolidation=zenoh.ConsolidationMode.NONE))
    assert len(replies) == 1 and replies[0].ok is not None
    assert str(replies[0].ok.key_expr) == server.worker_key  # the key that names the worker, not the wildcard
    ans = decode_depth_reply(replies[0].ok.payload.to_bytes())
    assert isinstance(ans, DepthReply) and ans.frame == 5
    assert model.runs - runs == 1
    assert server.stats.duplicates - duplicates == 1
    # The exact keys are each answered on themselves, once, as before.
    for key in (key_depth(MODEL), server.worker_key):
        replies = list(peer.get(key, payload=payload, timeout=5.0, consolidation=zenoh.ConsolidationMode.NONE))
        assert [str(r.ok.key_expr) for r in replies] == [key]
    assert model.runs - runs == 3


def test_the_pipeline_warm_up_runs_the_alignment_path(model):
    """What `coplanar depth-worker` serves first: a request with points that the model's output aligns to."""
    from coplanar.depth_worker.server import DepthPipeline

    runs = model.runs
    result = DepthPipeline(model, MODEL).warm_up(runs=2)
    assert model.runs - runs == 1 + 2  # the prediction its points are taken from, then the two requests
    assert isinstance(result.reply, DepthReply) and result.reply.kind == "metric" and result.alignment is not None
    assert result.alignment.n_inliers == result.alignment.n_points


def test_a_reply_says_its_time_per_stage(network):
    _, peer, _ = network
    img = ramp_image()
    pts = [(10.5 + 3 * i, 20.25 + 2 * i, 1.0 + 0.01 * i) for i in range(100)]
    ans = _query(peer, DepthRequest("alice", 9, time.time(), "png", _png(img), tuple(pts)).encode())
    assert isinstance(ans, DepthReply) and ans.stage_ms is not None
    stages = ("wait", "request", "decode", "preprocess", "infer", "postprocess", "align", "encode")
    assert tuple(ans.stage_ms) == stages and all(v >= 0 for v in ans.stage_ms.values())
    assert ans.stage_ms["infer"] == ans.infer_ms
    # The stages are the worker's time from receipt to the reply's data, in order and without overlap.
    assert sum(ans.stage_ms.values()) <= ans.total_ms + 1e-6


def test_client_downscales_on_request_and_answers_at_the_submitted_size(network):
    _, peer, server = network
    client = DepthClient(peer, MODEL, deadline_ms=2000, max_side=320)
    try:
        img = ramp_image()
        client.submit(1, img, np.array([[320.0, 240.0, 1.0]] * 3))
        assert wait_until(lambda: client.latest() is not None)
        r = client.latest()
        assert r.depth.shape == (480, 640) and r.reply_wh == (320, 240)
        assert r.depth[:, 600:].mean() > r.depth[:, :40].mean() + 0.5
        # Upscaled by nearest neighbour (each 2x2 block one reply pixel): no depths invented across edges.
        for dv, du in ((0, 1), (1, 0), (1, 1)):
            np.testing.assert_array_equal(r.depth[dv::2, du::2], r.depth[0::2, 0::2])
    finally:
        client.close()


def test_depth_for_render_labels_oracle_relative_and_missing_depth():
    from coplanar.peer.depth_client import depth_for_render, oracle_depth
    from coplanar.peer.render import ORACLE_LABEL
    from coplanar.shared.errors import UserError

    depth, label = depth_for_render(None)
    assert depth is None and "no occlusion" in label
    truth = np.full((4, 4), 2.0, np.float32)
    oracle = oracle_depth(3, truth)
    depth, label = depth_for_render(oracle)
    assert label == ORACLE_LABEL and depth is not None and oracle.is_metric
    relative = DepthResult(frame=1, depth=truth, kind="inverse_relative", model=MODEL, scale=None, shift=None,
                           infer_ms=1.0, total_ms=2.0, rtt_ms=3.0, received=0.0, worker="w", fit_error=None)
    depth, label = depth_for_render(relative)
    assert depth is None and "relative only" in label and MODEL in label
    with pytest.raises(UserError, match="no true depth"):
        oracle_depth(0, None)


def test_requests_that_waited_too_long_are_dropped_with_an_error(model):
    pw, pp = free_port(), free_port()
    worker = open_session(loopback_config(pw))
    peer = open_session(loopback_config(pp, [pw]))
    server = DepthServer(worker, model, MODEL, max_wait_ms=1e-6)
    try:
        payload = DepthRequest("alice", 9, time.time(), "png", _png(ramp_image(32, 32))).encode()
        ans = wait_until(lambda: _query(peer, payload, timeout=1.0), 10.0)
        assert isinstance(ans, DepthError) and "dropped" in ans.error
        assert server.stats.errors["stale"] >= 1 and server.stats.replies == 0
    finally:
        server.close()
        peer.close()
        worker.close()


def test_a_full_queue_answers_busy_at_once(model):
    pw, pp = free_port(), free_port()
    worker = open_session(loopback_config(pw))
    peer = open_session(loopback_config(pp, [pw]))
    server = DepthServer(worker, model, MODEL, queue_size=1)
    try:
        assert wait_until(lambda: _answers(peer), 10.0)
        answers: list = []
        lock = threading.Lock()

        def on_reply(reply):
            if reply.ok is not None:
                with lock:
                    answers.append(decode_depth_reply(reply.ok.payload.to_bytes()))

        payload = DepthRequest("alice", 1, time.time(), "png", _png(ramp_image(240, 320))).encode()
        for _ in range(20):  # all at once, without waiting for replies
            peer.get(key_depth(MODEL), on_reply, payload=payload, timeout=10.0)
        assert wait_until(lambda: len(answers) == 20, 20.0)
        busy = [a for a in answers if isinstance(a, DepthError)]
        assert busy and all("busy" in a.error for a in busy)
        assert any(isinstance(a, DepthReply) for a in answers)
        assert server.stats.errors["busy"] == len(busy)
    finally:
        server.close()
        peer.close()
        worker.close()


def _result(kind, scale=None, shift=None, worker="w") -> DepthResult:
    return DepthResult(frame=1, depth=np.full((4, 4), 2.0, np.float32), kind=kind, model=MODEL, scale=scale,
                       shift=shift, infer_ms=1.0, total_ms=2.0, rtt_ms=3.0, received=0.0, worker=worker,
                       fit_error=None)


def test_depth_for_render_refuses_model_metres_until_the_peer_is_scaled():
    metres = _result("metric")  # an unaligned metric model: its own metres
    depth, label = depth_for_render(metres)
    assert depth is None and "not scale-calibrated" in label and MODEL in label
    depth, label = depth_for_render(metres, scaled=False)
    assert depth is None and "no occlusion" in label
    depth, _ = depth_for_render(metres, scaled=True)
    assert depth is metres.depth
    # Aligned to the request's points (disparity fit, or a metric model's scale fit): the peer's own units.
    for aligned in (_result("metric", 2.0, 0.1), _result("metric", 1.3)):
        assert depth_for_render(aligned)[0] is aligned.depth and depth_for_render(aligned, scaled=True)[0] is not None


def test_worker_default_max_wait_is_the_clients_default_deadline():
    assert MAX_WAIT_MS == DEFAULT_DEADLINE_MS
    assert f"default {MAX_WAIT_MS:.0f}" in _spawn_help()


def _spawn_help() -> str:
    run = subprocess.run([sys.executable, "-m", "coplanar", "depth-worker", "--help"], capture_output=True,
                         text=True, timeout=60)
    return " ".join(run.stdout.split())


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def _slow_model(path, layers: int = 8, channels: int = 16):
    """A real ONNX model with MiDaS small's signature and a deliberately heavy body (3x3 convolutions)."""
    rng = np.random.default_rng(0)
    inits, nodes, prev, cin = [], [], "input", 3
    for k in range(layers):
        w = (rng.standard_normal((channels, cin, 3, 3)) / np.sqrt(9 * cin)).astype(np.float32)
        inits.append(numpy_helper.from_array(w, f"w{k}"))
        nodes.append(helper.make_node("Conv", [prev, f"w{k}"], [f"c{k}"], pads=[1, 1, 1, 1]))
        prev, cin = f"c{k}", channels
    inits.append(numpy_helper.from_array(np.full((1, channels, 1, 1), 1.0 / channels, np.float32), "w_out"))
    nodes.append(helper.make_node("Conv", [prev, "w_out"], ["output"]))
    graph = helper.make_graph(
        nodes, "heavy", [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, 256, 256])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 1, 256, 256])], initializer=inits)
    model = helper.make_model(graph, ir_version=8, opset_imports=[helper.make_opsetid("", 13)])
    helper.set_model_props(model, {"coplanar.preset": "midas_v21_small_256"})
    onnx.save(model, str(path))
    return path


def test_a_model_slower_than_the_deadline_gives_late_depth_not_none(tmp_path, caplog):
    """Eight 16-channel convolutions at 256x256 on one thread take tens of ms; the client's deadline is 5 ms.

    Before, the client stopped listening at its deadline and never had depth; now each late reply is used.
    """
    slow = DepthModel(_slow_model(tmp_path / "heavy.onnx"), device="cpu", threads=1)
    img = ramp_image(120, 160)
    # Frames come three times per inference, however fast this machine runs the model: a fixed
    # 30 ms period raced a ~31 ms inference on a quiet box (no frame then came while one was out).
    infer_s = float(np.median([_timed(slow.predict, img) for _ in range(5)]))
    assert infer_s > 0.010, f"the heavy model took {1e3 * infer_s:.1f} ms: not slower than the 5 ms deadline"
    period = infer_s / 3.0
    pw, pp = free_port(), free_port()
    worker = open_session(loopback_config(pw))
    peer = open_session(loopback_config(pp, [pw]))
    caplog.set_level(logging.INFO, logger="coplanar.depth_client")
    server = DepthServer(worker, slow, "heavy")  # the default --max-wait-ms
    client = DepthClient(peer, "heavy", deadline_ms=5)
    try:
        frame = 0
        end = time.monotonic() + 30.0
        while time.monotonic() < end and client.stats.late < 3:
            frame += 1
            client.submit(frame, img)
            time.sleep(period)
        st = client.stats
        assert st.late >= 3, st
        r = client.latest()
        assert r is not None and r.late and r.depth.shape == (120, 160)
        assert client.answering is True and st.timeouts >= st.late
        assert st.sent < st.submitted  # frames that came while a request was out were replaced, not queued
        assert server.stats.errors["stale"] == 0 and server.stats.replies >= 3
        slow_logs = [rec for rec in caplog.records if "after the 5 ms deadline" in rec.getMessage()]
        assert len(slow_logs) == 1, "slowness is said once, not per frame"
        assert not any("no depth worker" in rec.getMessage() for rec in caplog.records)
    finally:
        client.close()
        server.close()
        peer.close()
        worker.close()


def test_a_request_with_the_most_points_the_protocol_allows_is_aligned(network, model):
    """65536 points: decoded on the serving thread, RANSAC on a strided sample, refined on all."""
    _, peer, server = network
    img = ramp_image(240, 320)
    pred, _ = model.predict(img)
    rng = np.random.default_rng(3)
    u, v = rng.integers(0, 320, 65536), rng.integers(0, 240, 65536)
    z = 1.0 / (2.0 * pred[v, u] + 0.25)
    pts = np.stack([u, v, z], axis=1).astype(np.float64)
    request = DepthRequest("alice", 8, time.time(), "png", _png(img), tuple(map(tuple, pts.tolist())))
    ans = _query(peer, request.encode(), timeout=20.0)
    assert isinstance(ans, DepthReply) and ans.kind == "metric"
    assert ans.scale == pytest.approx(2.0, rel=0.01) and ans.shift == pytest.approx(0.25, rel=0.02)
    assert server.stats.last_alignment.n_points == 65536


def test_f16_bytes_rounds_exactly_as_numpy_does():
    """The reply's half floats come from OpenCV's conversion; they must be numpy's '<f2', bit for bit."""
    from coplanar.depth_worker.server import f16_bytes

    rng = np.random.default_rng(5)
    special = [0.0, -0.0, 1e-8, 6e-5, 65504.0, 65519.0, 65520.0, 1e9, -1e9, np.inf, -np.inf, np.nan]
    values = np.concatenate([rng.random(20000) * 10, rng.standard_normal(20000) * 1e3, special]).astype(np.float32)
    depth = np.resize(values, (137, 301))  # odd sizes: no help from a vector-friendly width
    with np.errstate(over="ignore"):  # numpy warns where values overflow half floats (to inf, as OpenCV does)
        expected = depth.astype("<f2")
        assert f16_bytes(depth) == expected.tobytes()
        assert f16_bytes(depth[:, ::2]) == expected[:, ::2].tobytes()  # a strided view
        assert f16_bytes(depth.astype(np.float64)) == expected.tobytes()
    # An aligned map's data: the reciprocal of the clamped disparity, taken in the same pass, is numpy's
    # float32 reciprocal rounded to half, bit for bit.
    disp = np.resize(np.exp(rng.uniform(np.log(1e-3), np.log(1e3), 40000)).astype(np.float32), (137, 301))
    assert f16_bytes(disp, reciprocal=True) == (np.float32(1.0) / disp).astype("<f2").tobytes()


def test_a_peer_renders_with_a_depth_worker_and_records_its_queries_and_replies(model, tmp_path):
    """`coplanar peer --depth-model --record`: a query and its reply reach only the querier and
    the worker, so the peer's own recording is the only place they can be kept."""
    import json
    from pathlib import Path

    from coplanar.shared.recording import KIND_DEPTH_REPLY, KIND_DEPTH_REQUEST, Recording
    from coplanar.shared.sim import render_room, room_spec

    root = Path(__file__).resolve().parents[1]
    room = render_room(room_spec("room-a", frames=30), root / ".cache" / "coplanar" / "test-rooms" / "room-a-30")
    pw, pp = free_port(), free_port()
    worker = open_session(loopback_config(pw))
    server = DepthServer(worker, model, MODEL, worker_id="w0")
    try:
        rec, stats = tmp_path / "alice.mcap", tmp_path / "alice.json"
        result = subprocess.run(
            [sys.executable, "-m", "coplanar",
             "peer", "--id", "alice", "--source", str(room), "--tracker", "groundtruth",
             "--depth-model", MODEL, "--ar-video", str(tmp_path / "ar.mp4"), "--record", str(rec),
             "--stats-json", str(stats), "--realtime", "--loop", "--duration", "3", "--no-multicast",
             "--listen", f"tcp/127.0.0.1:{pp}",
             "--connect", f"tcp/127.0.0.1:{pw}"],
            cwd=root, capture_output=True, text=True, timeout=80)
        assert result.returncode == 0, result.stderr
    finally:
        server.close()
        worker.close()
    depth = json.loads(stats.read_text())["depth"]
    # Replies at whatever rate the box allows (4 a second with both cores busy elsewhere).
    assert depth["model"] == MODEL and depth["replies"] >= 3 and depth["by_worker"]["w0"] == depth["replies"]
    recording = Recording(rec)
    requests = [DepthRequest.decode(m.data) for m in recording.messages() if m.kind == KIND_DEPTH_REQUEST]
    replies = [decode_depth_reply(m.data) for m in recording.messages() if m.kind == KIND_DEPTH_REPLY]
    assert recording.complete and len(requests) == depth["sent"] and len(replies) >= depth["replies"]
    assert {r.peer for r in requests} == {"alice"} and all(r.points for r in requests)  # scaled: points to align
    assert {r.frame for r in replies if isinstance(r, DepthReply)} <= {r.frame for r in requests}
    assert all(isinstance(r, DepthReply) and r.kind == "metric" for r in replies)
