"""Depth service benchmark: per-stage times, transport overhead, fairness, CPU throughput, failover.

    .venv/bin/python bench/bench_depth.py [--seconds 8] [--model PATH.onnx] [--threads 1]

- stages: one 640×480 JPEG request through the worker's pipeline in this process
  (decode, preprocess, infer, postprocess, align, encode), medians;
- many points: a request with the protocol's maximum 65536 points: decoding it (on the
  worker's serving thread, not Zenoh's) and aligning to them;
- transport: a worker in its own process (`coplanar depth-worker`), one peer querying it
  over Zenoh on loopback back to back; transport = round trip − worker total, overhead =
  round trip − inference (the paper's "data transmission", 27 ms);
- fairness: three peers (three sessions) sharing one worker, each with a DepthClient
  submitting as fast as it gets answers; replies per peer vs. their mean (target ±10 %);
- throughput: replies per second of one worker on this CPU with the test model;
- sharing: two workers on one key, six peer sessions: which worker serves each peer;
- failover: two workers, the serving one SIGKILLed, time until the other answers.

Prints a table and writes bench/results/depth.json. Timings on a shared machine are
inflated by the other processes: the JSON records the load average.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from depth_worker.model import DepthModel  # noqa: E402
from depth_worker.server import DepthPipeline  # noqa: E402
from depth_worker.testmodel import TEST_MODEL_PATH  # noqa: E402
from peer.depth_client import JPEG_QUALITY, DepthClient  # noqa: E402
from shared.net import free_port, loopback_config, open_session  # noqa: E402
from shared.procs import stop_processes  # noqa: E402
from shared.protocol import DepthReply, DepthRequest, decode_depth_reply, key_depth  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "depth.json"


def frame_640x480() -> np.ndarray:
    """A rendered room frame when the simulator is there (realistic JPEG size), else textured noise."""
    try:
        from shared.sim import SequenceRenderer, room_spec

        return SequenceRenderer(room_spec("room-a", frames=30)).render(15).image
    except ImportError:
        rng = np.random.default_rng(0)
        return cv2.GaussianBlur((rng.random((480, 640, 3)) * 255).astype(np.uint8), (0, 0), 2)


def stats(values) -> dict:
    a = np.asarray(values, dtype=np.float64)
    return {"n": int(a.size), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "mean": float(a.mean()), "min": float(a.min()), "max": float(a.max())}


def spawn_worker(model: Path, name: str, listen: int, connect: list[int], threads: int,
                 worker_id: str | None = None) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "peer.cli", "depth-worker", "--model", str(model), "--name", name,
           "--device", "auto", "--threads", str(threads), "--status-every", "0", "--no-multicast",
           "--listen", f"tcp/127.0.0.1:{listen}"]
    if worker_id is not None:
        cmd += ["--worker-id", worker_id]
    for p in connect:
        cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    zid: list[str] = []
    ready = threading.Event()
    provider: list[str] = []

    lines: list[str] = []

    def read():
        for line in proc.stderr:
            lines.append(line)
            m = re.search(r"provider (\w+) \(available", line)
            if m:
                provider.append(m.group(1))
            m = re.search(r"as zenoh id ([0-9a-f]+)", line)
            if m:
                zid.append(m.group(1))
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    if not ready.wait(60):
        proc.kill()
        raise RuntimeError("depth worker did not start")
    proc.provider = provider[0] if provider else "?"  # type: ignore[attr-defined]
    proc.lines = lines  # type: ignore[attr-defined]
    return proc, zid[0]


def stop(proc: subprocess.Popen) -> dict[str, float]:
    """Stop a worker; the per-stage medians (ms) it served with, from its last line."""
    stop_processes([proc])
    time.sleep(0.2)  # the reader thread takes the last line
    last = next((line for line in reversed(proc.lines) if "stopped;" in line), "")  # type: ignore[attr-defined]
    medians = last.split("median ms:", 1)[1] if "median ms:" in last else ""
    return {k: float(v) for k, v in re.findall(r"(\w+) ([0-9.]+|nan)", medians)}


def bench_stages(model_path: Path, jpeg: bytes, n: int) -> dict:
    model = DepthModel(model_path, device="auto")
    model.warm_up()
    pipe = DepthPipeline(model, "bench")
    req = DepthRequest("bench", 0, time.time(), "jpeg", jpeg)
    acc: dict[str, list[float]] = {}
    for _ in range(n):
        r = pipe.process(req)
        for k, v in r.stage_ms.items():
            acc.setdefault(k, []).append(v)
    return {"provider": model.provider, **{k: stats(v) for k, v in acc.items()}}


def bench_many_points(model_path: Path, image: np.ndarray, jpeg: bytes, n: int) -> dict:
    model = DepthModel(model_path, device="auto")
    pred, _ = model.predict(image)
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 639, 65536), rng.uniform(0, 479, 65536)
    z = 1.0 / (2.0 * pred[v.astype(int), u.astype(int)] + 0.25)
    bad = rng.random(65536) < 0.2  # outliers, as wrong map-point matches give
    z[bad] = rng.uniform(0.3, 8.0, int(bad.sum()))
    payload = DepthRequest("bench", 0, time.time(), "jpeg", jpeg,
                           tuple(map(tuple, np.stack([u, v, z], axis=1).tolist()))).encode()
    pipe = DepthPipeline(model, "bench")
    decode, align = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        req = DepthRequest.decode(payload)
        decode.append((time.perf_counter() - t0) * 1e3)
        align.append(pipe.process(req).stage_ms["align"])
    return {"points": 65536, "request_bytes": len(payload), "decode_request_ms": stats(decode),
            "align_ms": stats(align)}


def bench_transport(session, name: str, payload: bytes, seconds: float) -> dict:
    rtt, transport, overhead, infer, worker_rest = [], [], [], [], []
    querier = session.declare_querier(key_depth(name), timeout=5.0)
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            t0 = time.perf_counter()
            got = None
            for reply in querier.get(payload=payload):
                if reply.ok is not None:
                    t1 = time.perf_counter()
                    got = decode_depth_reply(reply.ok.payload.to_bytes())
                    break
            if not isinstance(got, DepthReply):
                continue
            ms = (t1 - t0) * 1e3
            rtt.append(ms)
            transport.append(ms - got.total_ms)
            overhead.append(ms - got.infer_ms)
            infer.append(got.infer_ms)
            worker_rest.append(got.total_ms - got.infer_ms)
    finally:
        querier.undeclare()
    return {"round_trip_ms": stats(rtt), "transport_ms": stats(transport),
            "overhead_ms": stats(overhead), "worker_infer_ms": stats(infer),
            "worker_total_minus_infer_ms": stats(worker_rest), "throughput_hz": len(rtt) / seconds}


@contextlib.contextmanager
def served(model: Path, name: str, threads: int, worker_stages: dict | None = None):
    """A Zenoh session connected to a fresh worker process serving `name`; the worker's own
    per-stage medians go into `worker_stages` when it is stopped."""
    wp = free_port()
    worker, _ = spawn_worker(model, name, wp, [], threads)
    try:
        s = open_session(loopback_config(free_port(), [wp]))
        try:
            time.sleep(1.0)
            yield s, worker
        finally:
            s.close()
    finally:
        medians = stop(worker)
        if worker_stages is not None:
            worker_stages.update(medians)


def bench_transport_in_fresh_worker(model: Path, name: str, jpeg: bytes, threads: int, seconds: float) -> float:
    """The overhead p50 (rtt - inference, ms) against a worker process of its own.

    On this 2-core VM a worker process serves in one of two modes, the same code either
    way (older commits re-run show both): its own stages at hot-loop speed, or 30-80 %
    slower (decode 2.5 instead of 1.9 ms). One process is one draw; these are several.
    """
    with served(model, name, threads) as (s, _):
        payload = DepthRequest("bench", 1, time.time(), "jpeg", jpeg).encode()
        return bench_transport(s, name, payload, seconds)["overhead_ms"]["median"]


def bench_client_stages(image: np.ndarray, reply: bytes, n: int) -> dict:
    """The peer's own costs around a round trip: JPEG encode + request encode, reply decode + f16 -> f32."""
    from peer.depth_client import reply_depth

    enc, dec = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1]
        DepthRequest("bench", 0, time.time(), "jpeg", buf.tobytes()).encode()
        t1 = time.perf_counter()
        reply_depth(decode_depth_reply(reply))
        t2 = time.perf_counter()
        enc.append((t1 - t0) * 1e3)
        dec.append((t2 - t1) * 1e3)
    return {"encode_request_ms": stats(enc), "decode_reply_ms": stats(dec)}


def bench_fairness(worker_port: int, name: str, image: np.ndarray, seconds: float, peers: int = 3) -> dict:
    sessions = [open_session(loopback_config(free_port(), [worker_port])) for _ in range(peers)]
    try:
        time.sleep(1.0)
        clients = [DepthClient(s, name, deadline_ms=2000, peer=f"peer{i}") for i, s in enumerate(sessions)]
        stop_at = time.monotonic() + seconds
        frame = 0
        counts = [0] * peers
        last = [None] * peers
        while time.monotonic() < stop_at:
            frame += 1
            for i, c in enumerate(clients):
                r = c.latest()
                if r is not last[i]:
                    counts[i] += 1
                    last[i] = r
                if not c.busy:
                    c.submit(frame, image)
            time.sleep(0.001)
        rtts = [c.latest().rtt_ms for c in clients if c.latest() is not None]
        for c in clients:
            c.close()
        mean = float(np.mean(counts))
        return {"replies": counts, "share_vs_mean": [c / mean - 1.0 for c in counts] if mean else [],
                "max_deviation": max(abs(c / mean - 1.0) for c in counts) if mean else None,
                "total_hz": sum(counts) / seconds, "last_rtt_ms": rtts}
    finally:
        for s in sessions:
            s.close()


def bench_sharing(model: Path, image: np.ndarray, threads: int, seconds: float, peers_list=(3, 6)) -> dict:
    """Two workers on one key: which worker serves each peer.

    Baseline: plain queries on the shared key (what a client that ignores the worker tokens
    gets: Zenoh's routing). Then `peers` DepthClients at once, each submitting as fast as it
    is answered: requests each worker served, in total and per peer.
    """
    ports = [free_port(), free_port()]
    ids = ["wa", "wb"]
    workers = [spawn_worker(model, "bench-sharing", ports[0], [], threads, ids[0]),
               spawn_worker(model, "bench-sharing", ports[1], [ports[0]], threads, ids[1])]
    zids = [z for _, z in workers]
    out: dict = {"workers": ids}
    try:
        payload = DepthRequest("bench", 0, time.time(), "jpeg",
                               cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1].tobytes()
                               ).encode()
        pinned = []
        for _ in range(6):
            s = open_session(loopback_config(free_port(), ports))
            try:
                time.sleep(0.5)
                seen = []
                for _ in range(12):
                    for reply in s.get(key_depth("bench-sharing"), payload=payload, timeout=5.0):
                        if reply.ok is not None and reply.replier_id is not None:
                            seen.append(ids[zids.index(str(reply.replier_id.zid))])
                            break
                pinned.append(seen)
            finally:
                s.close()
        out["shared_key_only_6_peers"] = {
            "worker_of_each_reply": pinned,
            "replies_per_worker": {w: sum(seen.count(w) for seen in pinned) for w in ids},
            "peers_pinned_to_one_worker": sum(1 for seen in pinned if len(set(seen)) == 1)}
        for peers in peers_list:
            sessions = [open_session(loopback_config(free_port(), ports)) for _ in range(peers)]
            try:
                clients = [DepthClient(s, "bench-sharing", deadline_ms=2000, peer=f"peer{i}")
                           for i, s in enumerate(sessions)]
                end = time.monotonic() + 10
                while time.monotonic() < end and not all(c.workers == ids for c in clients):
                    time.sleep(0.01)
                frame = 0
                stop_at = time.monotonic() + seconds
                while time.monotonic() < stop_at:
                    frame += 1
                    for c in clients:
                        if not c.busy:
                            c.submit(frame, image)
                    time.sleep(0.001)
                for c in clients:
                    c.close()
                per_peer = [{w: c.stats.by_worker.get(w, 0) for w in [*ids, ""]} for c in clients]
                total = {w: sum(p[w] for p in per_peer) for w in [*ids, ""]}
                served = sum(total.values())
                out[f"clients_{peers}_peers"] = {
                    "replies_per_worker": total, "per_peer": per_peer,
                    "share": {w: total[w] / served if served else None for w in ids},
                    "min_peer_share": min(min(p[w] for w in ids) / max(1, sum(p.values())) for p in per_peer),
                    "timeouts": sum(c.stats.timeouts for c in clients),
                    "refusals": sum(c.stats.errors for c in clients),
                    "resent": sum(c.stats.resent for c in clients), "total_hz": served / seconds}
            finally:
                for s in sessions:
                    s.close()
    finally:
        for p, _ in workers:
            stop(p)
    return out


def bench_failover(model: Path, image: np.ndarray, threads: int) -> dict:
    pp = free_port()
    peer = open_session(loopback_config(pp))
    procs = []
    try:
        workers = [spawn_worker(model, "bench-failover", free_port(), [pp], threads) for _ in range(2)]
        procs = [p for p, _ in workers]
        zids = [z for _, z in workers]
        time.sleep(1.0)
        client = DepthClient(peer, "bench-failover", deadline_ms=500)
        frame = 0
        serving = None
        end = time.monotonic() + 20
        while serving is None and time.monotonic() < end:
            frame += 1
            client.submit(frame, image)
            time.sleep(0.02)
            r = client.latest()
            serving = r.worker if r is not None else None
        victim = procs[zids.index(serving)]
        other = zids[1 - zids.index(serving)]
        killed = time.monotonic()
        victim.send_signal(signal.SIGKILL)
        recovered = None
        while time.monotonic() - killed < 20:
            frame += 1
            client.submit(frame, image)
            time.sleep(0.005)
            r = client.latest()
            if r is not None and r.worker == other:
                recovered = r.received - killed
                break
        misses = client.stats.timeouts
        client.close()
        return {"recovered_s": recovered, "timeouts": misses}
    finally:
        for p in procs:
            stop(p)
        peer.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=TEST_MODEL_PATH)
    ap.add_argument("--seconds", type=float, default=8.0, help="length of each network measurement")
    ap.add_argument("--threads", type=int, default=1, help="ONNX Runtime threads of the worker process")
    ap.add_argument("--process-runs", type=int, default=5,
                    help="more worker processes the transport overhead is measured against, one after another")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--note", default="", help="stored in the JSON: the conditions of this run (machine, load)")
    args = ap.parse_args()

    image = frame_640x480()
    jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1].tobytes()
    print(f"request: 640x480 JPEG, {len(jpeg) / 1024:.0f} KiB; model {args.model.name}", file=sys.stderr)
    result: dict = {"note": args.note, "model": args.model.name, "jpeg_bytes": len(jpeg), "image": [640, 480],
                    "host": {"cpus": os.cpu_count(), "load_avg_start": os.getloadavg(),
                             "python": platform.python_version()}}
    result["stages_in_process"] = bench_stages(args.model, jpeg, 60)
    model = DepthModel(args.model, device="auto")
    reply = DepthPipeline(model, "bench").process(DepthRequest("bench", 0, time.time(), "jpeg", jpeg)).payload
    result["client_stages_in_process"] = bench_client_stages(image, reply, 60)
    result["many_points"] = bench_many_points(args.model, image, jpeg, 5)

    name = "bench-depth"
    # The worker's own medians over the transport and DepthClient runs: where its non-inference time goes.
    result["worker_process_stages_ms"] = {}
    with served(args.model, name, args.threads, result["worker_process_stages_ms"]) as (s, worker):
        result["worker_provider"] = worker.provider  # type: ignore[attr-defined]
        payload = DepthRequest("bench", 1, time.time(), "jpeg", jpeg).encode()
        print("transport ...", file=sys.stderr)
        result["transport"] = bench_transport(s, name, payload, args.seconds)
        client = DepthClient(s, name, deadline_ms=1000)
        rtts = []
        for i in range(40):
            client.submit(i, image)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 2 and (client.latest() is None or client.latest().frame != i):
                time.sleep(0.001)
            if client.latest() is not None and client.latest().frame == i:
                rtts.append(client.latest().rtt_ms)
        client.close()
        result["depth_client_round_trip_ms"] = stats(rtts)
    print(f"transport in {args.process_runs} more worker processes ...", file=sys.stderr)
    result["overhead_p50_per_process_ms"] = [
        bench_transport_in_fresh_worker(args.model, name, jpeg, args.threads, args.seconds / 2)
        for _ in range(args.process_runs)]
    wp = free_port()
    worker, _ = spawn_worker(args.model, name, wp, [], args.threads)
    try:
        print("fairness ...", file=sys.stderr)
        result["fairness_3_peers"] = bench_fairness(wp, name, image, args.seconds)
    finally:
        stop(worker)
    print("sharing ...", file=sys.stderr)
    result["sharing_2_workers"] = bench_sharing(args.model, image, args.threads, args.seconds)
    print("failover ...", file=sys.stderr)
    result["failover"] = bench_failover(args.model, image, args.threads)
    result["host"]["load_avg_end"] = os.getloadavg()

    st = result["stages_in_process"]
    tr = result["transport"]
    fa = result["fairness_3_peers"]
    rows = [(k, f"{st[k]['median']:.2f}", f"{st[k]['p90']:.2f}")
            for k in ("decode", "preprocess", "infer", "postprocess", "align", "encode")]
    mp = result["many_points"]
    rows += [("65536 points: DepthRequest.decode", f"{mp['decode_request_ms']['median']:.2f}",
              f"{mp['decode_request_ms']['p90']:.2f}"),
             ("65536 points: align", f"{mp['align_ms']['median']:.2f}", f"{mp['align_ms']['p90']:.2f}")]
    cs = result["client_stages_in_process"]
    rows += [("peer: JPEG + request encode", f"{cs['encode_request_ms']['median']:.2f}",
              f"{cs['encode_request_ms']['p90']:.2f}"),
             ("peer: reply decode + f16 -> f32", f"{cs['decode_reply_ms']['median']:.2f}",
              f"{cs['decode_reply_ms']['p90']:.2f}")]
    rows += [("worker process: total - inference", f"{tr['worker_total_minus_infer_ms']['median']:.2f}",
              f"{tr['worker_total_minus_infer_ms']['p90']:.2f}"),
             ("transport (rtt - worker total)", f"{tr['transport_ms']['median']:.2f}",
              f"{tr['transport_ms']['p90']:.2f}"),
             ("overhead (rtt - inference)", f"{tr['overhead_ms']['median']:.2f}", f"{tr['overhead_ms']['p90']:.2f}"),
             ("round trip (querier)", f"{tr['round_trip_ms']['median']:.2f}", f"{tr['round_trip_ms']['p90']:.2f}"),
             ("round trip (DepthClient, incl. JPEG encode)",
              f"{result['depth_client_round_trip_ms']['median']:.2f}",
              f"{result['depth_client_round_trip_ms']['p90']:.2f}")]
    print(f"\ndepth service, {args.model.name}, provider {st['provider']}, 640x480 JPEG q{JPEG_QUALITY} "
          f"({len(jpeg) // 1024} KiB), load avg {result['host']['load_avg_start'][0]:.1f} at start, "
          f"{result['host']['load_avg_end'][0]:.1f} at end (2-core machine: others' load inflates every number)")
    print(f"{'stage':46s} {'p50 ms':>8s} {'p90 ms':>8s}")
    for name_, p50, p90 in rows:
        print(f"{name_:46s} {p50:>8s} {p90:>8s}")
    ws = result["worker_process_stages_ms"]
    print("worker process, medians over the transport runs (ms): "
          + ", ".join(f"{k} {v:.2f}" for k, v in ws.items()))
    runs = result["overhead_p50_per_process_ms"]
    if runs:
        print(f"overhead p50 against {len(runs)} more worker processes: "
              f"{', '.join(f'{v:.2f}' for v in runs)} ms (median {float(np.median(runs)):.2f})")
    print(f"\nthroughput, one worker, one peer back to back: {tr['throughput_hz']:.1f} replies/s")
    print(f"three peers sharing one worker: replies {fa['replies']}, max deviation from mean "
          f"{100 * fa['max_deviation']:.1f} % (target 10 %), total {fa['total_hz']:.1f} replies/s")
    sh = result["sharing_2_workers"]
    base = sh["shared_key_only_6_peers"]
    print(f"two workers, shared key only (Zenoh's routing), 6 peers x 12 queries: replies per worker "
          f"{base['replies_per_worker']}, {base['peers_pinned_to_one_worker']} of 6 peers always on one worker")
    for peers in (3, 6):
        c = sh[f"clients_{peers}_peers"]
        print(f"two workers, {peers} DepthClients: replies per worker {c['replies_per_worker']} "
              f"(share {', '.join(f'{w} {100 * v:.1f} %' for w, v in c['share'].items())}), smallest per-peer "
              f"share {100 * c['min_peer_share']:.1f} %, {c['total_hz']:.1f} replies/s, {c['timeouts']} timeouts, "
              f"{c['refusals']} refusals")
    fo = result["failover"]
    rec = "never" if fo["recovered_s"] is None else f"{1e3 * fo['recovered_s']:.0f} ms"
    print(f"failover: serving worker SIGKILLed, other worker answered after {rec} ({fo['timeouts']} timeouts)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
