"""Depth service benchmark: what a request with a peer's sparse points costs, stage by stage, against bare Zenoh.

    .venv/bin/python bench/bench_depth.py [--baseline-root DIR] [--runs 3] [--rounds 6] [--per-round 8]

- requests as peers send them: a 640x480 JPEG (q80, a rendered room) with 0, 200, PEER_POINTS
  (a real `coplanar peer` run's median, see below), 2000 and 20000 sparse points, each
  (u, v, z) at a corner the way a SLAM map point projects (ORB keypoints of the frame,
  sub-pixel, then random pixels once they run out), as the peer's DepthClient encodes them;
  z is the depth the model's own prediction implies (1/(2·pred + 0.25)), with 1 % noise and
  10 % outliers, so that the worker aligns (the test model is no depth estimator: true depths
  would not fit it, and a failed fit is not the path peers take);
- worker side, from each reply's own `stage_ms` (PROTOCOL.md): queue wait, request decode,
  image decode, preprocess, inference, postprocess, alignment, encode; `total_ms` − inference;
- the client's round trip (a querier sending the encoded request, until the reply is
  decoded) − inference, against a bare zenoh-python queryable in another process that
  answers the same request bytes with a reply of the same size, in the same run;
- with --baseline-root (a checkout of older code, e.g. `git worktree add /tmp/base <commit>`)
  the same requests go to that code's worker too, in the same rounds, interleaved: before /
  after on the same box at the same time. An older worker that sends no `stage_ms` is read
  from its own per-stage medians (its last log line; one worker process per point count);
- a peer's DepthClient end to end (its JPEG encode included) with PEER_POINTS points;
- one wildcard query on coplanar/depth/** is answered once (the model runs once);
- fairness (three peers on one worker), sharing (two workers, six peers), failover.

The rounds interleave every target (bare, this code, the baseline) and point count, so a
change in the box's load hits them alike. Prints tables and writes bench/results/depth.json
(medians; ratios this code / baseline). Timings on a shared machine are inflated by the other
processes: the JSON records the load average.
"""

from __future__ import annotations

import argparse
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

from coplanar.depth_worker.testmodel import TEST_MODEL_PATH  # noqa: E402
from coplanar.peer.depth_client import JPEG_QUALITY, DepthClient  # noqa: E402
from coplanar.shared.net import free_port, loopback_config, open_session  # noqa: E402
from coplanar.shared.procs import stop_processes  # noqa: E402
from coplanar.shared.protocol import DepthReply, DepthRequest, decode_depth_reply, key_depth  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "depth.json"
# Points a peer sends with a frame: `coplanar peer --id alice --source <room-a orbit, 630 frames> --depth-model
# coplanar-test-luma-256 --ar-video ... --record peer.mcap` against `coplanar depth-worker` (SLAM tracker, the
# marker-anchored start), its recorded DepthRequests: 316 requests, all with points, median 546 (p10 394,
# p90 731, max 802).
PEER_POINTS = 546
POINT_COUNTS = (0, 200, PEER_POINTS, 2000, 20000)
WORKER_STAGES = ("wait", "request", "decode", "preprocess", "infer", "postprocess", "align", "encode")
BARE_KEY = "bench/bare-depth"


def room_frame() -> np.ndarray:
    """A rendered room frame (a realistic JPEG size)."""
    from coplanar.shared.sim import SequenceRenderer, room_spec

    return SequenceRenderer(room_spec("room-a", frames=30)).render(15).image


def model_depth(model: Path, jpeg: bytes) -> np.ndarray:
    """Depth the model's own prediction for the request implies, 1/(2·pred + 0.25): what a map point's depth is
    to a model that gets the scene right (the test model does not estimate depth; its points must still fit)."""
    from coplanar.depth_worker.model import DepthModel

    pred, _ = DepthModel(model, device="cpu").predict(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR))
    return 1.0 / (2.0 * pred.astype(np.float64) + 0.25)


def peer_points(image: np.ndarray, depth: np.ndarray, n: int, seed: int = 0) -> np.ndarray | None:
    """(n, 3) float64 [u, v, z] as a peer's map points give them: at corners, sub-pixel, z with noise and outliers."""
    if n == 0:
        return None
    rng = np.random.default_rng(seed)
    kps = cv2.ORB_create(nfeatures=n).detect(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), None)
    uv = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)[:n].astype(np.float64)
    h, w = depth.shape
    if len(uv) < n:
        uv = np.concatenate([uv, rng.uniform((0, 0), (w - 1, h - 1), (n - len(uv), 2))])
    z = depth[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)].astype(np.float64)
    z *= 1.0 + 0.01 * rng.standard_normal(n)
    bad = rng.random(n) < 0.1  # wrong matches
    z[bad] = rng.uniform(0.3, 5.0, int(bad.sum()))
    return np.column_stack([uv, z])


def stats(values) -> dict:
    a = np.asarray(values, dtype=np.float64)
    if not a.size:
        return {"n": 0}
    return {"n": int(a.size), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "mean": float(a.mean()), "min": float(a.min()), "max": float(a.max())}


def spawn_worker(model: Path, name: str, listen: int, connect: list[int], threads: int,
                 worker_id: str | None = None, root: Path = ROOT) -> tuple[subprocess.Popen, str]:
    """`coplanar depth-worker` of the checkout at `root` (its own code: it runs there)."""
    cmd = [sys.executable, "-m", "coplanar", "depth-worker", "--model", str(model), "--name", name,
           "--device", "auto", "--threads", str(threads), "--status-every", "0", "--no-multicast",
           "--listen", f"tcp/127.0.0.1:{listen}"]
    if worker_id is not None:
        cmd += ["--worker-id", worker_id]
    for p in connect:
        cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
    proc = subprocess.Popen(cmd, cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(root)))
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

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    if not ready.wait(60):
        proc.kill()
        raise RuntimeError(f"depth worker ({root}) did not start: {''.join(lines)[-2000:]}")
    proc.provider = provider[0] if provider else "?"  # type: ignore[attr-defined]
    proc.lines = lines  # type: ignore[attr-defined]
    proc.reader = reader  # type: ignore[attr-defined]
    return proc, zid[0]


def stop(proc: subprocess.Popen) -> dict[str, float]:
    """Stop a worker; the per-stage medians (ms) it served with, from its last line."""
    stop_processes([proc])
    proc.reader.join(timeout=10.0)  # type: ignore[attr-defined]  # until it has read the last line
    last = next((line for line in reversed(proc.lines) if "stopped;" in line), "")  # type: ignore[attr-defined]
    medians = last.split("median ms:", 1)[1].split(";", 1)[0] if "median ms:" in last else ""
    return {k: float(v) for k, v in re.findall(r"(\w+) ([0-9.]+|nan)", medians)}


def bare_child(port: int, reply_bytes: int) -> None:
    """A bare zenoh-python queryable: answers every query on BARE_KEY with reply_bytes bytes, nothing else."""
    session = open_session(loopback_config(port))
    reply = bytes(reply_bytes)
    q = session.declare_queryable(BARE_KEY, lambda query: query.reply(BARE_KEY, reply), complete=True)
    try:
        sys.stdin.read()  # until the parent closes our stdin
    finally:
        q.undeclare()
        session.close()


def spawn_bare(port: int, reply_bytes: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, "--bare-child", str(port), str(reply_bytes)],
                            stdin=subprocess.PIPE, cwd=ROOT)


def ask(querier, payload: bytes) -> tuple[float, bytes | None]:
    """(round trip ms, the reply's bytes): the request already encoded, until the reply is in hand."""
    t0 = time.perf_counter()
    for reply in querier.get(payload=payload):
        if reply.ok is not None:
            data = reply.ok.payload.to_bytes()
            return (time.perf_counter() - t0) * 1e3, data
    return (time.perf_counter() - t0) * 1e3, None


class Target:
    """Somewhere to send the requests: a worker (of this code or the baseline's) or the bare queryable."""

    def __init__(self, name: str, session, key: str, proc=None) -> None:
        import zenoh

        self.name, self.key, self.proc = name, key, proc
        # As the DepthClient asks: no consolidation, so a reply is handed over when it comes, not at the query's end.
        self.querier = session.declare_querier(key, timeout=10.0, consolidation=zenoh.ConsolidationMode.NONE)

    def close(self) -> None:
        self.querier.undeclare()


def measure_round(target: Target, payload: bytes, k: int, acc: dict) -> None:
    """k requests back to back; per request: round trip, and from a depth reply its own timings."""
    for _ in range(k):
        ms, data = ask(target.querier, payload)
        if data is None:
            acc.setdefault("lost", []).append(1)
            continue
        acc.setdefault("rtt", []).append(ms)
        if target.name == "bare":
            continue
        t0 = time.perf_counter()
        reply = decode_depth_reply(data)
        acc.setdefault("client_decode", []).append((time.perf_counter() - t0) * 1e3)
        if not isinstance(reply, DepthReply):
            acc.setdefault("errors", []).append(reply.error)
            continue
        acc.setdefault("infer", []).append(reply.infer_ms)
        acc.setdefault("total", []).append(reply.total_ms)
        acc.setdefault("total_minus_infer", []).append(reply.total_ms - reply.infer_ms)
        acc.setdefault("rtt_minus_infer", []).append(ms - reply.infer_ms)
        acc.setdefault("rtt_minus_total", []).append(ms - reply.total_ms)
        acc.setdefault("kind", []).append(reply.kind)
        for stage, v in (reply.stage_ms or {}).items():
            acc.setdefault(f"stage_{stage}", []).append(v)


def summarize(acc: dict) -> dict:
    out = {k: stats(v) for k, v in acc.items() if k not in ("kind", "errors", "lost")}
    out["kinds"] = sorted(set(acc.get("kind", [])))
    out["errors"] = len(acc.get("errors", []))
    out["lost"] = len(acc.get("lost", []))
    return out


def bench_requests(model: Path, threads: int, baseline: Path | None, rounds: int, per_round: int,
                   payloads: dict[int, bytes], reply_bytes: int) -> dict:
    """Every point count against bare Zenoh, this code's worker and the baseline's, interleaved in rounds."""
    own_port, bare_port = free_port(), free_port()
    procs: list[tuple[str, int, subprocess.Popen]] = []
    result: dict = {"rounds": rounds, "per_round": per_round}
    bare = spawn_bare(bare_port, reply_bytes)
    try:
        new_proc, _ = spawn_worker(model, "bench-new", free_port(), [own_port], threads, "new")
        procs.append(("new", -1, new_proc))
        if baseline is not None:
            # One baseline worker per point count: its own per-stage medians are then that count's.
            for n in payloads:
                p, _ = spawn_worker(model, f"bench-base-{n}", free_port(), [own_port], threads, f"base{n}",
                                    root=baseline)
                procs.append(("base", n, p))
        session = open_session(loopback_config(own_port, [bare_port]))
        try:
            time.sleep(1.5)
            targets = {"bare": Target("bare", session, BARE_KEY), "new": Target("new", session, key_depth("bench-new"))}
            base_targets = {n: Target("base", session, key_depth(f"bench-base-{n}")) for _, n, _ in procs if n >= 0}
            acc: dict = {}
            # Warm every path (first replies pay for lazy set-up on both sides).
            for n, payload in payloads.items():
                for t in [targets["bare"], targets["new"], *([base_targets[n]] if n in base_targets else [])]:
                    measure_round(t, payload, 2, {})
            for r in range(rounds):
                print(f"  round {r + 1}/{rounds}", file=sys.stderr)
                for n, payload in payloads.items():
                    order = [targets["bare"], targets["new"], *([base_targets[n]] if n in base_targets else [])]
                    if r % 2:
                        order.reverse()
                    for t in order:
                        measure_round(t, payload, per_round, acc.setdefault((t.name, n), {}))
            for t in [*targets.values(), *base_targets.values()]:
                t.close()
        finally:
            session.close()
    finally:
        stopped = {}
        for who, n, p in procs:
            stopped[(who, n)] = stop(p)
        bare.stdin.close()
        bare.wait(timeout=10)
    result["provider"] = new_proc.provider  # type: ignore[attr-defined]
    for n in payloads:
        row = {"request_bytes": len(payloads[n]), "bare": summarize(acc[("bare", n)]),
               "new": summarize(acc[("new", n)])}
        if baseline is not None:
            row["base"] = summarize(acc[("base", n)])
            # The baseline's replies carry no stages: its worker's own medians over this count's requests.
            row["base"]["worker_log_stage_medians_ms"] = stopped[("base", n)]
        result[str(n)] = row
    result["new_worker_log_stage_medians_ms_all_counts"] = stopped[("new", -1)]
    return result


def bench_wildcard(model: Path, threads: int, payload: bytes) -> dict:
    """One query on coplanar/depth/** to a worker: how many replies, and how many inferences the worker ran."""
    import zenoh

    own = free_port()
    proc, _ = spawn_worker(model, "bench-wild", free_port(), [own], threads, "wild")
    try:
        s = open_session(loopback_config(own))
        try:
            time.sleep(1.0)
            replies = list(s.get("coplanar/depth/**", payload=payload, timeout=10.0,
                                 consolidation=zenoh.ConsolidationMode.NONE))
            keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        finally:
            s.close()
    finally:
        medians = stop(proc)
    last = next((line for line in reversed(proc.lines) if "stopped;" in line), "")  # type: ignore[attr-defined]
    m = re.search(r"(\d+) replies", last)
    return {"replies": len(replies), "reply_keys": keys, "worker_replies": int(m.group(1)) if m else None,
            "duplicates_dropped": "wildcard duplicates dropped" in last, "worker_stage_medians_ms": medians}


def bench_client_stages(image: np.ndarray, reply: bytes, n: int) -> dict:
    """The peer's own costs around a round trip: JPEG encode + request encode, reply decode + f16 -> f32."""
    from coplanar.peer.depth_client import reply_depth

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


def bench_depth_client(session_port_of: dict, image: np.ndarray, points: np.ndarray, n: int) -> dict:
    """A peer's DepthClient per worker, its JPEG and request encode included, submitting a frame with points and
    waiting for its depth, n times each, the workers taking turns frame by frame."""
    sessions, clients = [], {}
    try:
        for name, port in session_port_of.items():
            sessions.append(s := open_session(loopback_config(free_port(), [port])))
            clients[name] = DepthClient(s, name, deadline_ms=2000, peer="bench")
        time.sleep(1.0)
        rtts: dict[str, list[float]] = {name: [] for name in clients}
        rest: dict[str, list[float]] = {name: [] for name in clients}
        for i in range(n):
            for name, client in clients.items():
                client.submit(i, image, points)
                t0 = time.monotonic()
                while time.monotonic() - t0 < 5 and (client.latest() is None or client.latest().frame != i):
                    time.sleep(0.0005)
                r = client.latest()
                if r is not None and r.frame == i and i > 0:  # the first pays for the client's set-up
                    rtts[name].append(r.rtt_ms)
                    rest[name].append(r.rtt_ms - r.infer_ms)
        return {name: {"round_trip_ms": stats(rtts[name]), "round_trip_minus_infer_ms": stats(rest[name])}
                for name in clients}
    finally:
        for client in clients.values():
            client.close()
        for s in sessions:
            s.close()


def combine(runs: list[dict]) -> dict:
    """Several runs of bench_requests as one: each figure the median of the runs' medians, with the runs'."""
    out: dict = {"runs": len(runs), "provider": runs[0]["provider"]}
    for n in POINT_COUNTS:
        row: dict = {"request_bytes": runs[0][str(n)]["request_bytes"]}
        for who in ("bare", "new", "base"):
            if who not in runs[0][str(n)]:
                continue
            rows = [r[str(n)][who] for r in runs]
            keys = {k for r in rows for k, v in r.items() if isinstance(v, dict) and "median" in v}
            agg: dict = {k: {"median": float(np.median([r[k]["median"] for r in rows if k in r])),
                             "per_run": [r[k]["median"] for r in rows if k in r],
                             "min": float(min(r[k]["min"] for r in rows if k in r)),
                             "n": int(sum(r[k]["n"] for r in rows if k in r))} for k in sorted(keys)}
            agg["kinds"] = sorted({k for r in rows for k in r["kinds"]})
            agg["errors"] = sum(r["errors"] for r in rows)
            agg["lost"] = sum(r["lost"] for r in rows)
            if who == "base":
                logs = [r["worker_log_stage_medians_ms"] for r in rows]
                agg["worker_log_stage_medians_ms"] = {
                    k: float(np.median([m[k] for m in logs if k in m])) for k in logs[0]}
            row[who] = agg
        out[str(n)] = row
    return out


def med(row: dict, key: str) -> float:
    v = row.get(key, {})
    return v.get("median", float("nan")) if isinstance(v, dict) else float("nan")


def print_requests(res: dict, baseline: bool) -> None:
    head = (f"\n{'points':>6s} {'req KiB':>7s} {'bare rtt':>8s} | {'worker total-infer':>18s} {'rtt-infer':>10s} "
            f"{'(rtt-infer)-bare':>16s} {'kind':>8s}")
    print(head + ("   [baseline: total-infer, rtt-infer, new/base]" if baseline else ""))
    for n in POINT_COUNTS:
        row = res[str(n)]
        bare = med(row["bare"], "rtt")
        new = row["new"]
        line = (f"{n:6d} {row['request_bytes'] / 1024:7.0f} {bare:8.2f} | {med(new, 'total_minus_infer'):18.2f} "
                f"{med(new, 'rtt_minus_infer'):10.2f} {med(new, 'rtt_minus_infer') - bare:16.2f} "
                f"{','.join(k[:8] for k in new['kinds']):>8s}")
        if baseline:
            base = row["base"]
            line += (f"   [{med(base, 'total_minus_infer'):6.2f}, {med(base, 'rtt_minus_infer'):6.2f}, "
                     f"{med(new, 'total_minus_infer') / med(base, 'total_minus_infer'):.2f}x]")
        print(line)
    print("\nworker stages, medians (ms): this code from each reply's stage_ms"
          + ("; baseline from its worker's own log (one process per count)" if baseline else ""))
    print(f"{'points':>6s} {'code':>4s} " + " ".join(f"{s:>11s}" for s in WORKER_STAGES))
    for n in POINT_COUNTS:
        row = res[str(n)]
        print(f"{n:6d} {'new':>4s} " + " ".join(f"{med(row['new'], 'stage_' + s):11.2f}" for s in WORKER_STAGES))
        if baseline:
            logm = row["base"]["worker_log_stage_medians_ms"]
            print(f"{n:6d} {'base':>4s} " + " ".join(f"{logm.get(s, float('nan')):11.2f}" for s in WORKER_STAGES))


def targets(res: dict) -> dict:
    """The issue's targets, from this run's medians."""
    out = {}
    for n, bound in ((200, 4.0), (2000, 6.0)):
        v = med(res[str(n)]["new"], "total_minus_infer")
        out[f"worker_total_minus_infer_{n}_points_ms"] = {"median": v, "target": bound, "met": bool(v <= bound)}
    for n in POINT_COUNTS:
        row = res[str(n)]
        v, bare = med(row["new"], "rtt_minus_infer"), med(row["bare"], "rtt")
        out[f"rtt_minus_infer_vs_bare_{n}_points_ms"] = {"median": v, "bare_median": bare, "target": bare + 5.0,
                                                          "met": bool(v <= bare + 5.0)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bare-child", nargs=2, type=int, help=argparse.SUPPRESS)
    ap.add_argument("--model", type=Path, default=TEST_MODEL_PATH)
    ap.add_argument("--baseline-root", type=Path, default=None,
                    help="a checkout of older code whose worker gets the same requests, interleaved (before/after)")
    ap.add_argument("--runs", type=int, default=3,
                    help="runs of the request measurements, each with fresh worker processes; figures are the "
                         "median of the runs' medians")
    ap.add_argument("--rounds", type=int, default=6, help="rounds over every target and point count, per run")
    ap.add_argument("--per-round", type=int, default=8, help="requests per target, point count and round")
    ap.add_argument("--seconds", type=float, default=8.0, help="length of the fairness and sharing runs")
    ap.add_argument("--threads", type=int, default=1, help="ONNX Runtime threads of the worker processes")
    ap.add_argument("--requests-only", action="store_true", help="skip fairness, sharing and failover")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--note", default="", help="stored in the JSON: the conditions of this run (machine, load)")
    args = ap.parse_args()
    if args.bare_child:
        bare_child(*args.bare_child)
        return 0

    image = room_frame()
    jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1].tobytes()
    depth = model_depth(args.model, jpeg)
    points = {n: peer_points(image, depth, n) for n in POINT_COUNTS}
    payloads = {n: DepthRequest("bench", 1, time.time(), "jpeg", jpeg, points[n]).encode() for n in POINT_COUNTS}
    reply_bytes = len(DepthReply("bench-new", 1, 640, 480, "metric", "f16", bytes(640 * 480 * 2), 1.0, 0.0, 1.0, 2.0,
                                 {s: 1.0 for s in WORKER_STAGES}).encode())
    baseline_commit = None
    if args.baseline_root is not None:
        baseline_commit = subprocess.run(["git", "-C", str(args.baseline_root), "rev-parse", "HEAD"],
                                         capture_output=True, text=True).stdout.strip() or None
    own_commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
                                ).stdout.strip()
    print(f"requests: 640x480 JPEG q{JPEG_QUALITY}, {len(jpeg) / 1024:.0f} KiB, with "
          f"{', '.join(map(str, POINT_COUNTS))} points; replies {reply_bytes / 1024:.0f} KiB; model {args.model.name}",
          file=sys.stderr)
    result: dict = {"note": args.note, "model": args.model.name, "jpeg_bytes": len(jpeg), "image": [640, 480],
                    "jpeg_quality": JPEG_QUALITY, "peer_points": PEER_POINTS, "point_counts": list(POINT_COUNTS),
                    "reply_bytes": reply_bytes, "commit": own_commit, "baseline_root": str(args.baseline_root),
                    "baseline_commit": baseline_commit,
                    "host": {"cpus": os.cpu_count(), "load_avg_start": os.getloadavg(),
                             "python": platform.python_version()}}
    print("requests: bare zenoh, this code" + (", the baseline" if args.baseline_root else "") + " ...",
          file=sys.stderr)
    runs = []
    for run in range(args.runs):
        print(f" run {run + 1}/{args.runs} (fresh worker processes)", file=sys.stderr)
        runs.append(bench_requests(args.model, args.threads, args.baseline_root, args.rounds, args.per_round,
                                   payloads, reply_bytes))
    res = combine(runs)
    result["requests"] = res
    result["requests_each_run"] = runs
    result["targets"] = targets(res)
    if args.baseline_root is not None:
        ratios = {}
        for n in POINT_COUNTS:
            new, base = res[str(n)]["new"], res[str(n)]["base"]
            logm = base["worker_log_stage_medians_ms"]
            ratios[str(n)] = {k: med(new, k) / med(base, k) for k in ("total_minus_infer", "rtt_minus_infer", "rtt")}
            ratios[str(n)].update({f"stage_{s}": med(new, f"stage_{s}") / logm[s] for s in WORKER_STAGES
                                   if logm.get(s, 0) > 0.05})  # stages that take no time have no ratio
        result["ratios_new_over_base"] = ratios
    print("wildcard ...", file=sys.stderr)
    result["wildcard"] = bench_wildcard(args.model, args.threads, payloads[PEER_POINTS])

    # A peer's DepthClient with a peer's points, against this code's worker (and the baseline's).
    ports: dict[str, int] = {}
    procs = []
    try:
        p, _ = spawn_worker(args.model, "bench-client-new", (port := free_port()), [], args.threads, "cnew")
        procs.append(p)
        ports["bench-client-new"] = port
        if args.baseline_root is not None:
            p, _ = spawn_worker(args.model, "bench-client-base", (port := free_port()), [], args.threads, "cbase",
                                root=args.baseline_root)
            procs.append(p)
            ports["bench-client-base"] = port
        print("DepthClient ...", file=sys.stderr)
        result["depth_client_peer_points"] = bench_depth_client(ports, image, points[PEER_POINTS], 40)
    finally:
        for p in procs:
            stop(p)
    reply = DepthReply("x", 0, 640, 480, "metric", "f16", bytes(640 * 480 * 2), 1.0, 0.0, 1.0, 2.0).encode()
    result["client_stages_in_process"] = bench_client_stages(image, reply, 60)

    if not args.requests_only:
        name = "bench-depth"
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

    print(f"\ndepth service, {args.model.name}, provider {res['provider']}, load avg "
          f"{result['host']['load_avg_start'][0]:.1f} at start, {result['host']['load_avg_end'][0]:.1f} at end "
          "(2-core machine: others' load inflates every number); medians of "
          f"{args.runs} runs' medians over {args.rounds} x {args.per_round} requests per row")
    print_requests(res, args.baseline_root is not None)
    print("\ntargets (this run):")
    for k, v in result["targets"].items():
        print(f"  {k}: {v['median']:.2f} ms (target {v['target']:.2f}) {'met' if v['met'] else 'NOT met'}")
    wc = result["wildcard"]
    print(f"wildcard coplanar/depth/**: {wc['replies']} reply ({', '.join(wc['reply_keys'])}), the worker served "
          f"{wc['worker_replies']} request(s)")
    for name, v in result["depth_client_peer_points"].items():
        print(f"DepthClient, {PEER_POINTS} points, worker {name}: round trip "
              f"{v['round_trip_ms'].get('median', 0):.2f} ms, minus inference "
              f"{v['round_trip_minus_infer_ms'].get('median', 0):.2f} ms (its JPEG encode included)")
    cs = result["client_stages_in_process"]
    print(f"peer side: JPEG + request encode {cs['encode_request_ms']['median']:.2f} ms, reply decode + f16 -> f32 "
          f"{cs['decode_reply_ms']['median']:.2f} ms")
    if not args.requests_only:
        fa = result["fairness_3_peers"]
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
