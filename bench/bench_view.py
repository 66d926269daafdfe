"""bench_view: a pose's way from its sender to the room dashboard's screen, and what `coplanar view` costs.

N sender processes (3 and 8) each act as a peer on the wire: a liveliness token, a Hull, a Status
a second and a Pose every 1/30 s moving round its table (t = the sender's clock when it sends).
`coplanar view` subscribes to the room; a real headless Chromium opens its page, which records for
every pose it draws for the first time the pose's t and performance.timeOrigin + performance.now()
at the draw (window.coplanarView.drawn). Latency = draw time − t (one machine, one clock). CPU is
the view process's user+system time over the measured window (/proc), per peer.

    .venv/bin/python bench/bench_view.py [--seconds 10] [--peers 3 8]

Prints a table and writes bench/results/bench_view.json (with the load average: the machine is
shared).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shared.net import free_ports, make_config, wait_listening  # noqa: E402
from shared.procs import stop_processes, wait_until  # noqa: E402

ROOM = "benchview"
RATE_HZ = 30.0


def sender(peer: str, connect: list[str], seconds: float, index: int) -> int:
    """One peer on the wire (no tracking): token, hull, 1 Hz status, poses at RATE_HZ."""
    import zenoh
    import zenoh.ext as zext

    from shared.protocol import Hull, Pose, Status, key_alive, key_hull, key_pose, key_status

    session = zenoh.open(make_config(connect=connect, multicast=False))
    token = session.liveliness().declare_token(key_alive(ROOM, peer))
    pose_pub = session.declare_publisher(key_pose(ROOM, peer), express=True,
                                         congestion_control=zenoh.CongestionControl.DROP)
    status_pub = session.declare_publisher(key_status(ROOM, peer))
    hull_pub = zext.declare_advanced_publisher(session, key_hull(ROOM, peer), cache=zext.CacheConfig(max_samples=1),
                                               publisher_detection=True)
    table = ((-0.5, -0.4), (0.5, -0.4), (0.5, 0.4), (-0.5, 0.4))
    hull_pub.put(Hull(peer, 1, time.time(), table, 500, 0.002, True, 0.0).encode())
    start = time.monotonic()
    seq = 0
    last_status = 0.0
    phase = 2 * math.pi * index / 8
    while time.monotonic() - start < seconds:
        seq += 1
        a = phase + 0.5 * (time.monotonic() - start)
        p = (0.9 * math.cos(a), 0.45, -0.9 * math.sin(a))
        # Looking at the table centre: yaw about y only.
        yaw = math.atan2(-p[0], -p[2])
        q = (0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2))
        now = time.time()
        pose_pub.put(Pose(peer, seq, now, "ok", p, q, True, "collaboration", None, 0.0).encode())
        if now - last_status >= 1.0:
            last_status = now
            status_pub.put(Status(peer, now, "ok", RATE_HZ, True, 1.0, None, 0, "ok", "bench sender").encode())
        time.sleep(max(0.0, start + seq / RATE_HZ - time.monotonic()))
    token.undeclare()
    session.close()
    return 0


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="coplanar-bench-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium") or "chromium"
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
                 "--window-size=1400,1000", "--disable-dev-shm-usage"):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(shutil.which("chromedriver") or "chromedriver"), options=opts), profile


def run_case(n: int, seconds: float) -> dict:
    zport, web, *sport = free_ports(2 + n)
    view = subprocess.Popen([sys.executable, "-m", "peer", "view", "--room", ROOM, "--port", str(web),
                             "--no-multicast", "--listen", f"tcp/127.0.0.1:{zport}"], cwd=ROOT,
                            stderr=subprocess.DEVNULL)
    senders = []
    driver, profile = None, None
    try:
        assert wait_listening(zport) and wait_listening(web), "coplanar view did not start"
        for i in range(n):
            senders.append(subprocess.Popen([sys.executable, __file__, "--sender", f"p{i}", "--seconds",
                                             str(seconds + 12), "--index", str(i),
                                             "--connect", f"tcp/127.0.0.1:{zport}"], cwd=ROOT))
        driver, profile = _browser()
        driver.get(f"http://127.0.0.1:{web}/")
        ok = wait_until(lambda: driver.execute_script(
            "return window.coplanarView && window.coplanarView.state ? "
            "window.coplanarView.state.peers.filter(p => p.shown === 'ok').length : 0") == n, 20.0, 0.2)
        assert ok, "not every sender reached the page"
        time.sleep(1.0)
        t0, cpu0 = time.time() * 1e3, _cpu_s(view.pid)
        time.sleep(seconds)
        t1, cpu1 = time.time() * 1e3, _cpu_s(view.pid)
        drawn = driver.execute_script("return window.coplanarView.drawn")
        updates = driver.execute_script("return window.coplanarView.updates")
    finally:
        if driver is not None:
            driver.quit()
            shutil.rmtree(profile, ignore_errors=True)
        stop_processes([*senders, view], timeout=10)
    lat = np.array([d["t_draw_ms"] - d["t_pose_ms"] for d in drawn if t0 <= d["t_draw_ms"] <= t1])
    per_peer = len(lat) / n / (seconds)
    return {"peers": n, "seconds": seconds, "poses_drawn": int(len(lat)), "drawn_per_peer_hz": per_peer,
            "latency_ms": {"p50": float(np.percentile(lat, 50)), "p90": float(np.percentile(lat, 90)),
                           "p99": float(np.percentile(lat, 99)), "max": float(lat.max())},
            "view_cpu_percent": 100.0 * (cpu1 - cpu0) / seconds,
            "view_cpu_percent_per_peer": 100.0 * (cpu1 - cpu0) / seconds / n,
            "page_updates": updates}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--peers", type=int, nargs="+", default=[3, 8])
    ap.add_argument("--sender", help=argparse.SUPPRESS)
    ap.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--connect", action="append", default=[], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.sender:
        return sender(args.sender, args.connect, args.seconds, args.index)
    load_before = os.getloadavg()
    rows = [run_case(n, args.seconds) for n in args.peers]
    print(f"{'peers':>5} {'drawn/peer/s':>12} {'p50 ms':>7} {'p90 ms':>7} {'p99 ms':>7} {'max ms':>7} "
          f"{'view CPU %':>10} {'CPU %/peer':>10}")
    for r in rows:
        lat = r["latency_ms"]
        print(f"{r['peers']:>5} {r['drawn_per_peer_hz']:>12.1f} {lat['p50']:>7.1f} {lat['p90']:>7.1f} "
              f"{lat['p99']:>7.1f} {lat['max']:>7.1f} {r['view_cpu_percent']:>10.1f} "
              f"{r['view_cpu_percent_per_peer']:>10.2f}")
    print("target: p50 <= 50 ms, p99 <= 150 ms (pose t at the sender -> drawn in the browser)")
    out = ROOT / "bench" / "results" / "bench_view.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "rate_hz": RATE_HZ, "loadavg_before": load_before,
                               "loadavg_after": os.getloadavg(), "cpus": os.cpu_count(),
                               "note": "shared, loaded machine: other jobs ran on the same 2 cores"}, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
