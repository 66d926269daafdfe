"""Pose latency and loss through one `coplanar router`, against the same devices as direct peers.

N devices (8 and 32) publish a real Pose (shared.protocol, express, drop on congestion: what
a peer sends) at 30 Hz each; they are Zenoh sessions spread over WORKERS processes. One
receiver process (a device that subscribes to every pose, decoding each) measures sender
`t` → its callback (one clock: same machine) and counts every sequence number it got.
Set-ups:
- direct: every device is a peer connected straight to the receiver (no hop);
- router tcp: devices and receiver are clients of `coplanar router --listen tcp/…`;
- router tls: clients of `coplanar router --config router.json5` from `coplanar keys`
  (mTLS, usrpwd, the ACL, denials counted), and `tls detail`: the same with --deny-detail
  (denials per identity, for which zenoh formats a trace line for every message the ACL checks).
The router's CPU is its process's CPU time over the measured window, per device.

    .venv/bin/python bench/bench_router.py [--devices 8 32] [--seconds 6]

Prints a table and writes bench/results/router.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coplanar.peer.avatars import percentiles_ms  # noqa: E402
from coplanar.shared.net import free_ports, make_config, wait_listening  # noqa: E402
from coplanar.shared.protocol import Pose, key_peer_all, key_pose  # noqa: E402
from coplanar.shared.security import Roster, write_bundle  # noqa: E402

RATE_HZ = 30.0
WARM_S = 1.5  # discovery and first-put effects: sequence numbers sent in this time are not counted
WORKERS = 4
ROOM = "bench"
SETUPS = ("direct", "router tcp", "router tls", "router tls detail")


def _device_ids(n: int) -> list[str]:
    return [f"d{i:02d}" for i in range(n)]


def _conf(args, ident: str):
    if args.keys:
        import zenoh

        return zenoh.Config.from_file(str(Path(args.keys) / f"{ident}.json5"))
    if args.mode == "direct":
        return make_config(mode="peer", connect=[args.endpoint], multicast=False)
    return make_config(mode="client", connect=[args.endpoint], multicast=False)


def worker(args: argparse.Namespace) -> None:
    import zenoh

    ids = args.ids.split(",")
    sessions = []
    pubs = []
    for ident in ids:
        conf = _conf(args, ident)
        conf.insert_json5("scouting/gossip/enabled", "false")  # direct means one hop, not a mesh
        s = zenoh.open(conf)
        sessions.append(s)
        pubs.append(s.declare_publisher(key_pose(ROOM, ident), express=True,
                                        congestion_control=zenoh.CongestionControl.DROP))
    print("ready", flush=True)
    sys.stdin.readline()  # go
    t0 = time.time()
    n_total = int((WARM_S + args.seconds) * RATE_HZ)
    warm_n = int(WARM_S * RATE_HZ)
    sent = {i: 0 for i in ids}
    # Device j of this process sends its k-th pose at t0 + k/30 + j/(30·len): spread, not in bursts.
    schedule = sorted((k / RATE_HZ + j / (RATE_HZ * len(ids)), k, j) for k in range(n_total) for j in range(len(ids)))
    for offset, k, j in schedule:
        delay = t0 + offset - time.time()
        if delay > 0:
            time.sleep(delay)
        pose = Pose(peer=ids[j], seq=k, t=time.time(), state="ok", p=(0.1, 0.3, 0.5), q=(0.0, 0.0, 0.0, 1.0),
                    scaled=True, mode="collaboration", seat=j, theta=0.0)
        pubs[j].put(pose.encode())
        if k >= warm_n:
            sent[ids[j]] += 1
    time.sleep(0.5)
    print(json.dumps({"sent": sent}), flush=True)
    for s in sessions:
        s.close()


def receiver(args: argparse.Namespace) -> None:
    import zenoh

    conf = _conf(args, "rx")
    if args.mode == "direct":
        conf = make_config(mode="peer", listen=[args.endpoint], multicast=False)
    conf.insert_json5("scouting/gossip/enabled", "false")
    s = zenoh.open(conf)
    warm_n = int(WARM_S * RATE_HZ)
    lock = threading.Lock()
    lat: list[float] = []
    got: dict[str, set[int]] = {}

    def on_pose(sample) -> None:
        now = time.time()
        p = Pose.decode(sample.payload.to_bytes())
        if p.seq >= warm_n:
            with lock:
                lat.append(now - p.t)
                got.setdefault(p.peer, set()).add(p.seq)

    sub = s.declare_subscriber(key_peer_all(ROOM, "pose"), on_pose)
    print("ready", flush=True)
    sys.stdin.readline()  # stop
    sub.undeclare()
    with lock:
        print(json.dumps({"lat": lat, "got": {k: len(v) for k, v in got.items()}}), flush=True)
    s.close()


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_setup(setup: str, n: int, seconds: float, tmp: Path) -> dict:
    port, = free_ports(1)
    ids = _device_ids(n)
    procs: list[subprocess.Popen] = []
    router = None
    keys = None
    if setup == "direct":
        endpoint, mode = f"tcp/127.0.0.1:{port}", "direct"
    elif setup == "router tcp":
        endpoint, mode = f"tcp/127.0.0.1:{port}", "client"
        router = subprocess.Popen([sys.executable, "-m", "coplanar", "router", "--listen", endpoint], cwd=ROOT,
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    else:
        endpoint, mode = f"tls/127.0.0.1:{port}", "client"
        keys = tmp / f"keys-{n}"
        write_bundle(keys, Roster(ROOM, tuple(ids), observers=("rx",)), hosts=["127.0.0.1"], port=port, new_ca=True)
        cmd = [sys.executable, "-m", "coplanar", "router", "--config", str(keys / "router.json5"), "--listen", endpoint]
        if setup.endswith("detail"):
            cmd.append("--deny-detail")
        router = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        if router is not None:
            assert "listening" in router.stdout.readline()
        common = ["--mode", mode, "--endpoint", endpoint, "--seconds", str(seconds)]
        if keys is not None:
            common += ["--keys", str(keys)]
        rx = subprocess.Popen([sys.executable, __file__, "--receiver", *common], cwd=ROOT, stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
        procs.append(rx)
        assert rx.stdout.readline().strip() == "ready"
        if mode == "direct":
            wait_listening(port)
        groups = [ids[i::WORKERS] for i in range(WORKERS) if ids[i::WORKERS]]
        workers = [subprocess.Popen([sys.executable, __file__, "--worker", "--ids", ",".join(g), *common], cwd=ROOT,
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for g in groups]
        procs += workers
        for w in workers:
            assert w.stdout.readline().strip() == "ready"
        time.sleep(0.5)  # declarations settle
        for w in workers:
            w.stdin.write("go\n")
            w.stdin.flush()
        time.sleep(WARM_S)
        cpu0, t0 = (_cpu_s(router.pid), time.monotonic()) if router else (0.0, time.monotonic())
        time.sleep(seconds)
        cpu1, t1 = (_cpu_s(router.pid), time.monotonic()) if router else (0.0, time.monotonic())
        sent: dict[str, int] = {}
        for w in workers:
            sent.update(json.loads(w.stdout.readline())["sent"])
            w.wait(timeout=20)
        rx.stdin.write("stop\n")
        rx.stdin.flush()
        res = json.loads(rx.stdout.readline())
        rx.wait(timeout=20)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        if router is not None:
            router.terminate()
            router.wait(timeout=10)
    total_sent = sum(sent.values())
    total_got = sum(res["got"].values())
    router_cpu = (cpu1 - cpu0) / (t1 - t0) if router else None
    return {"setup": setup, "devices": n, "sent": total_sent, "received": total_got,
            "lost": total_sent - total_got, "latency_ms": percentiles_ms(res["lat"]),
            "router_cpu_core": router_cpu, "router_cpu_per_device_pct": None if router_cpu is None
            else 100.0 * router_cpu / n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--devices", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--setups", nargs="+", default=list(SETUPS), choices=SETUPS)
    ap.add_argument("--runs", type=int, default=1,
                    help="repeat every case this many times (the set-ups of one size back to back in each run); "
                         "the table shows medians over runs")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--receiver", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--ids", help=argparse.SUPPRESS)
    ap.add_argument("--mode", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--keys", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    if args.receiver:
        return receiver(args)
    runs: list[list[dict]] = []
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for run in range(args.runs):
            rows = []
            for n in args.devices:
                for setup in args.setups:
                    row = run_setup(setup, n, args.seconds, Path(tmp))
                    row["run"] = run + 1
                    rows.append(row)
                    lat = row["latency_ms"]
                    cpu = "" if row["router_cpu_per_device_pct"] is None else f"{row['router_cpu_per_device_pct']:.2f}"
                    print(f"run {run + 1} {n:>3} {setup:<18} p50 {lat['p50']:6.2f} ms  p99 {lat['p99']:7.2f} ms  "
                          f"lost {row['lost']:>5} of {row['sent']:>6}  router CPU/device {cpu:>5} %", flush=True)
            direct = {r["devices"]: r["latency_ms"]["p50"] for r in rows if r["setup"] == "direct"}
            for r in rows:
                r["p50_vs_direct"] = r["latency_ms"]["p50"] / direct[r["devices"]] if r["devices"] in direct else None
            runs.append(rows)
    medians = []
    for n in args.devices:
        for setup in args.setups:
            same = [r for rows in runs for r in rows if r["devices"] == n and r["setup"] == setup]

            def med(get, rows=same):
                vals = [v for v in map(get, rows) if v is not None]
                return float(np.median(vals)) if vals else None

            medians.append({"setup": setup, "devices": n, "runs": len(same),
                            "p50_ms": med(lambda r: r["latency_ms"]["p50"]),
                            "p99_ms": med(lambda r: r["latency_ms"]["p99"]),
                            "p50_vs_direct": med(lambda r: r["p50_vs_direct"]),
                            "lost": [r["lost"] for r in same], "sent": [r["sent"] for r in same],
                            "router_cpu_per_device_pct": med(lambda r: r["router_cpu_per_device_pct"])})
    print(f"\n| devices | set-up | p50 ms | p99 ms | p50 / direct | lost / sent | router CPU per device |  "
          f"(medians of {args.runs} run{'s' if args.runs != 1 else ''}; lost: every run)")
    print("|---|---|---|---|---|---|---|")
    for m in medians:
        cpu = "—" if m["router_cpu_per_device_pct"] is None else f"{m['router_cpu_per_device_pct']:.2f} % of a core"
        ratio = "—" if m["p50_vs_direct"] is None else f"{m['p50_vs_direct']:.2f}×"
        lost = ", ".join(f"{lo} / {se}" for lo, se in zip(m["lost"], m["sent"], strict=True))
        print(f"| {m['devices']} | {m['setup']} | {m['p50_ms']:.2f} | {m['p99_ms']:.2f} | {ratio} | {lost} | {cpu} |")
    out = ROOT / "bench" / "results" / "router.json"
    out.write_text(json.dumps({"rate_hz": RATE_HZ, "seconds": args.seconds, "warm_s": WARM_S, "workers": WORKERS,
                               "cpus": os.cpu_count(), "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
                               "note": "one machine, loopback; the receiver decodes every pose in Python; the 2 cores "
                                       "were shared with other engineers' jobs",
                               "medians": medians, "rows": [r for rows in runs for r in rows]}, indent=2) + "\n")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
