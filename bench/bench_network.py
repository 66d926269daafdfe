"""Pose latency and CPU of the peer network part alone, N = 2, 3, 8, 16 peers at 30 Hz on loopback.

Each peer is a separate process running exactly the peer's network code (peer/network.py:
PeerNetwork + the coordination thread that turns every received Pose into an avatar) with
a synthetic camera publishing a Pose every 1/30 s; no SLAM, no rendering. Latency is the
sender's `t` to the avatar computed at the receiver (one clock: same machine). CPU is the
process CPU time per second of wall time while publishing.

    .venv/bin/python bench/bench_network.py [--peers 2 3 8 16] [--seconds 5]

Prints a table and writes bench/results/network.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coplanar.peer.avatars import percentiles_ms  # noqa: E402
from coplanar.peer.network import CoordinationLoop, LocalState, PeerNetwork  # noqa: E402
from coplanar.shared.geometry import rot_y, se3, to_pq  # noqa: E402
from coplanar.shared.net import free_port, make_config, open_session  # noqa: E402
from coplanar.shared.protocol import Pose  # noqa: E402

RATE_HZ = 30.0


def worker(args: argparse.Namespace) -> None:
    conf = make_config(listen=[f"tcp/127.0.0.1:{args.port}"],
                       connect=[f"tcp/127.0.0.1:{p}" for p in args.connect], multicast=False)
    session = open_session(conf)
    net = PeerNetwork(session, "bench", args.id)
    coord = CoordinationLoop(net, "collaboration", keep_avatars=False)
    T_SP = se3(rot_y(0.3), np.array([0.1, -0.2, 1.0]))
    coord.set_local(LocalState(T_SP=T_SP, hull_xz=np.array([[-0.5, -0.4], [0.5, -0.4], [0.5, 0.4], [-0.5, 0.4]]),
                               hull_inliers=100, hull_rms=0.001, hull_version=1, state="ok", fps=RATE_HZ,
                               scaled=True, scale=1.0))
    coord.start()
    # Ready once every other peer's liveliness token is seen: then no pose is sent into the void.
    while len(coord.coord.live) < args.n:
        time.sleep(0.02)
    _wait_for_go(args)
    period = 1.0 / RATE_HZ
    # The synthetic camera's path is computed beforehand: CPU is measured for the network part only.
    path = []
    for k in range(int(args.seconds * RATE_HZ) + 2):
        phase = k * period
        p, q = to_pq(se3(rot_y(0.2 * math.sin(phase)),
                         np.array([0.8 * math.cos(phase), 0.5, 0.8 * math.sin(phase)])))
        path.append((tuple(map(float, p)), tuple(map(float, q))))
    cpu0, wall0 = time.process_time(), time.time()
    seq = 0
    next_t = time.monotonic()
    end = wall0 + args.seconds
    while time.time() < end:
        p, q = path[seq % len(path)]
        seq += 1
        sf = coord.shared_frame
        net.put_pose(Pose(peer=args.id, seq=seq, t=time.time(), state="ok", p=p, q=q, scaled=True,
                          mode="collaboration", seat=sf.seat, theta=sf.theta))
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    cpu = time.process_time() - cpu0
    wall = time.time() - wall0
    # Let the last poses of the others arrive before measuring stops.
    time.sleep(0.3)
    coord.stop()
    coord.join(timeout=2.0)
    lat = [x for v in coord.stats.latency_s.values() for x in v]
    inter = [x for v in coord.stats.interval_s.values() for x in v]
    out = {"id": args.id, "latency_s": lat, "interval_s": inter, "cpu_s": cpu, "wall_s": wall, "sent": seq,
           "received": coord.stats.poses_received, "senders": sorted(coord.stats.latency_s)}
    net.close()
    session.close()
    Path(args.out).write_text(json.dumps(out))


def _alive(session) -> list:
    return [r for r in session.liveliness().get("bench/alive/*", timeout=1.0) if r.ok is not None]


def _wait_for_go(args: argparse.Namespace) -> None:
    """Tell the parent this worker is meshed, then wait for the common start time it writes."""
    Path(args.out + ".ready").write_text("ready")
    go = Path(args.go)
    while not go.is_file():
        time.sleep(0.01)
    # Cameras are not phase-locked: each peer starts its 30 Hz clock at its own phase.
    start_at = float(go.read_text()) + (args.index / args.n) / RATE_HZ
    while time.time() < start_at:
        time.sleep(0.002)


def bare_worker(args: argparse.Namespace) -> None:
    """The floor: zenoh-python pub/sub alone, the subscriber callback taking `now - t` from 8 bytes."""
    conf = make_config(listen=[f"tcp/127.0.0.1:{args.port}"],
                       connect=[f"tcp/127.0.0.1:{p}" for p in args.connect], multicast=False)
    session = open_session(conf)
    lat: list[float] = []

    own = f"bench/bare/{args.id}"

    def on_sample(sample) -> None:
        if str(sample.key_expr) != own:
            (t,) = struct.unpack("<d", sample.payload.to_bytes()[:8])
            lat.append(time.time() - t)

    sub = session.declare_subscriber("bench/bare/*", on_sample)
    pub = session.declare_publisher(own, express=True)
    token = session.liveliness().declare_token(f"bench/alive/{args.id}")
    while len(_alive(session)) < args.n:
        time.sleep(0.05)
    _wait_for_go(args)
    period = 1.0 / RATE_HZ
    cpu0, wall0 = time.process_time(), time.time()
    next_t, seq = time.monotonic(), 0
    while time.time() < wall0 + args.seconds:
        seq += 1
        pub.put(struct.pack("<d", time.time()))
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    cpu, wall = time.process_time() - cpu0, time.time() - wall0
    time.sleep(0.3)
    sub.undeclare()
    pub.undeclare()
    token.undeclare()
    session.close()
    Path(args.out).write_text(json.dumps({"id": args.id, "latency_s": lat[:], "interval_s": [], "cpu_s": cpu,
                                          "wall_s": wall, "sent": seq, "received": len(lat),
                                          "senders": []}))


def run_n(n: int, seconds: float, tmp: Path, bare: bool = False) -> dict:
    ports = [free_port() for _ in range(n)]
    kind = "bare" if bare else "net"
    go = tmp / f"{kind}{n}.go"
    procs = []
    for i in range(n):
        out = tmp / f"{kind}{n}_p{i}.json"
        cmd = [sys.executable, __file__, "--bare-worker" if bare else "--worker", "--id", f"p{i:02d}",
               "--port", str(ports[i]),
               "--seconds", str(seconds), "--n", str(n), "--index", str(i), "--go", str(go), "--out", str(out),
               "--connect", *map(str, ports[:i])]
        procs.append((subprocess.Popen(cmd, cwd=ROOT), out))
    deadline = time.time() + 60.0 + 3.0 * n
    while not all(Path(str(out) + ".ready").is_file() for _, out in procs):
        if time.time() > deadline or any(p.poll() is not None for p, _ in procs):
            for p, _ in procs:
                p.kill()
            raise SystemExit(f"bench workers for N={n} did not all connect")
        time.sleep(0.05)
    go.write_text(repr(time.time() + 0.5))
    results = []
    for proc, out in procs:
        proc.wait(timeout=seconds + 60)
        if proc.returncode != 0 or not out.is_file():
            raise SystemExit(f"bench worker failed with status {proc.returncode}")
        results.append(json.loads(out.read_text()))
    lat = [x for r in results for x in r["latency_s"]]
    inter = [x for r in results for x in r["interval_s"]]
    expected = sum(r["sent"] for r in results) * (n - 1)
    received = sum(r["received"] for r in results)
    cpu = [r["cpu_s"] / r["wall_s"] for r in results]
    return {
        "peers": n,
        "kind": "bare zenoh-python pub/sub" if bare else "coplanar peer network",
        "latency_ms": percentiles_ms(lat),
        "interval_ms": percentiles_ms(inter),
        "delivered": received / expected if expected else 0.0,
        "cpu_per_peer_percent_median": 100.0 * float(np.median(cpu)),
        "cpu_per_peer_percent_max": 100.0 * float(np.max(cpu)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--peers", type=int, nargs="+", default=[2, 3, 8, 16])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "network.json"))
    ap.add_argument("--no-bare", action="store_true", help="skip the bare zenoh-python baseline rows")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--bare-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--id", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--connect", type=int, nargs="*", default=[], help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--go", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return 0
    if args.bare_worker:
        bare_worker(args)
        return 0
    rows, bare_rows = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.peers:
            print(f"bench_network: {n} peers, {args.seconds:g} s at {RATE_HZ:g} Hz ...", file=sys.stderr, flush=True)
            rows.append(run_n(n, args.seconds, Path(tmp)))
            if not args.no_bare and n <= 3:
                print(f"bench_network: bare zenoh-python, {n} peers ...", file=sys.stderr, flush=True)
                bare_rows.append(run_n(n, args.seconds, Path(tmp), bare=True))
    print("latency = sender t -> avatar computed at the receiver (bare: -> subscriber callback); ms")
    print(f"{'what':<24} {'peers':>5} {'lat p50':>8} {'lat p90':>8} {'lat p99':>8} {'interval p50':>12} "
          f"{'interval p99':>12} {'delivered':>9} {'cpu/peer':>8}")
    for r in rows + bare_rows:
        lat, iv = r["latency_ms"], r["interval_ms"]
        ivs = (f"{iv['p50']:>12.2f} {iv['p99']:>12.2f}" if iv.get("n") else f"{'-':>12} {'-':>12}")
        what = "bare zenoh-python" if r["kind"].startswith("bare") else "coplanar network"
        print(f"{what:<24} {r['peers']:>5} {lat['p50']:>8.3f} {lat['p90']:>8.3f} {lat['p99']:>8.3f} {ivs} "
              f"{100 * r['delivered']:>8.1f}% {r['cpu_per_peer_percent_median']:>7.1f}%")
    base = rows[0]["latency_ms"]["p50"] if rows else float("nan")
    result = {
        "rate_hz": RATE_HZ, "seconds": args.seconds, "cpus": os.cpu_count(),
        "note": "latency = sender Pose.t to avatar computed at the receiver; ms; loopback, one machine",
        "rows": rows,
        "bare_zenoh_rows": bare_rows,
        "p50_growth_vs_first": [r["latency_ms"]["p50"] / base for r in rows],
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
