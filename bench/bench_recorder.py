"""Recorder benchmark: throughput it sustains without loss, and file size per peer-minute.

    .venv/bin/python bench/bench_recorder.py [--seconds 3] [--rates 1000,10000,20000,30000,40000]

- writer: the SessionWriter alone (no network), Pose messages written as fast as one
  thread can call `write`, until closed: messages/s and payload MB/s the writer thread
  drains (the ceiling for any recorder in this process);
- live: `coplanar record` in its own process, one publisher process on loopback Zenoh
  putting real Pose messages from 10 peers at a fixed total rate for `--seconds`; the
  messages found in the file against those sent. The highest rate with nothing lost is
  what the recorder sustains here (the publisher's own send rate is reported too: a
  Python publisher on this machine may be the limit);
- size: one minute of one peer's traffic (30 Hz poses, 1 Hz status, a 24-vertex hull every
  2 s) written with 0.5 s chunks as the live recorder makes them, zstd; bytes per
  peer-minute, for 1 and 3 peers (with the leader's seats and intersections).

Prints a table and writes bench/results/recorder.json. Timings on a shared machine are
inflated by the other processes: the JSON records the load average.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coplanar.shared.net import free_port, loopback_config, wait_listening  # noqa: E402
from coplanar.shared.protocol import (  # noqa: E402
    Hull,
    Intersection,
    Pose,
    Seats,
    Status,
    key_hull,
    key_intersection,
    key_pose,
    key_seats,
    key_status,
)
from coplanar.shared.recording import Recording, SessionWriter  # noqa: E402

ROOM = "bench"
PEERS = [f"peer{i:02d}" for i in range(10)]


def _pose(peer: str, seq: int, t: float) -> bytes:
    a = 0.01 * seq
    return Pose(peer, seq, t, "ok", (math.cos(a), 0.4, math.sin(a)), (0.0, math.sin(a / 2), 0.0, math.cos(a / 2)),
                True, "collaboration", 0).encode()


def bench_writer(n: int, tmp: Path) -> dict:
    payload = _pose("peer00", 1, time.time())
    key = key_pose(ROOM, "peer00")
    t0 = time.perf_counter()
    w = SessionWriter(tmp / "writer.mcap", ROOM)
    for _ in range(n):
        w.write(key, payload)
    st = w.close()
    dt = time.perf_counter() - t0
    return {"messages": st.messages, "dropped": st.dropped, "seconds": dt, "messages_per_s": st.messages / dt,
            "payload_mb_per_s": st.payload_bytes / dt / 1e6, "file_mb": st.file_bytes / 1e6}


def publish_main(port: int, recorder_port: int, rate: float, seconds: float) -> None:
    """The publisher process: `rate` poses per second over PEERS for `seconds`; prints what it sent."""
    import zenoh

    session = zenoh.open(loopback_config(port, [recorder_port]))
    pubs = [session.declare_publisher(key_pose(ROOM, p)) for p in PEERS]
    time.sleep(1.0)  # let the recorder's subscription arrive
    sent = 0
    nbytes = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        due = int(elapsed * rate)
        while sent < due:
            data = _pose(PEERS[sent % len(PEERS)], sent // len(PEERS), time.time())
            pubs[sent % len(PEERS)].put(data)
            sent += 1
            nbytes += len(data)
        time.sleep(0.001)
    elapsed = time.perf_counter() - start
    for p in pubs:
        p.undeclare()
    session.close()
    print(json.dumps({"sent": sent, "bytes": nbytes, "seconds": elapsed}))


def _wait_listening(port: int, timeout: float = 20.0) -> None:
    if not wait_listening(port, timeout):
        raise RuntimeError(f"the recorder never listened on port {port}")


def bench_live(rate: float, seconds: float, tmp: Path) -> dict:
    out = tmp / f"live-{int(rate)}.mcap"
    rport, pport = free_port(), free_port()
    rec = subprocess.Popen([sys.executable, "-m", "coplanar", "record", str(out), "--room", ROOM, "--no-multicast",
                            "--listen", f"tcp/127.0.0.1:{rport}"], cwd=ROOT, stderr=subprocess.DEVNULL)
    try:
        _wait_listening(rport)
        pub = subprocess.run([sys.executable, str(Path(__file__)), "--publish", str(pport), str(rport), str(rate),
                              str(seconds)], cwd=ROOT, capture_output=True, text=True, timeout=seconds + 60)
        sent = json.loads(pub.stdout.strip().splitlines()[-1])
        time.sleep(1.0)  # the last chunk is flushed within 0.5 s
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=30)
    finally:
        if rec.poll() is None:
            rec.kill()
    recorded = sum(1 for m in Recording(out).messages() if m.topic.endswith("/pose"))
    return {"target_rate": rate, "sent": sent["sent"], "send_rate": sent["sent"] / sent["seconds"],
            "recorded": recorded, "lost": sent["sent"] - recorded,
            "payload_mb_per_s": sent["bytes"] / sent["seconds"] / 1e6, "file_mb": out.stat().st_size / 1e6}


def bench_size(peers: int, tmp: Path) -> dict:
    """One minute of `peers` peers' traffic, chunked every 0.5 s of session time as live."""
    out = tmp / f"size-{peers}.mcap"
    t0 = 1_800_000_000.0
    names = PEERS[:peers]
    hull_pts = tuple((0.6 * math.cos(2 * math.pi * k / 24), 0.4 * math.sin(2 * math.pi * k / 24)) for k in range(24))
    w = SessionWriter(out, ROOM, flush_interval_s=3600)  # chunks are ended by hand below, on session time
    for frame in range(60 * 30):
        t = t0 + frame / 30
        log_ns = int(t * 1e9) + 2_000_000
        for i, p in enumerate(names):
            w.write(key_pose(ROOM, p), _pose(p, frame, t + 0.001 * i), log_ns)
            if frame % 30 == 0:
                w.write(key_status(ROOM, p), Status(p, t, "ok", 30.0, True, 1.0, names[0], 0).encode(), log_ns)
            if frame % 60 == 0:
                hull = Hull(p, frame // 60, t, hull_pts, 800, 0.004, True).encode()
                w.write(key_hull(ROOM, p), hull, log_ns)
                if i == 0 and peers > 1:
                    w.write(key_seats(ROOM), Seats(names[0], frame + 1, peers, {n: k for k, n in enumerate(names)},
                                                   t).encode(), log_ns)
                    w.write(key_intersection(ROOM), Intersection(names[0], frame + 2, t, tuple(names), hull_pts,
                                                                 0.75).encode(), log_ns)
        if frame % 15 == 14:
            w.flush()
    st = w.close()
    size = out.stat().st_size
    return {"peers": peers, "messages": st.messages, "payload_bytes": st.payload_bytes, "file_bytes": size,
            "bytes_per_peer_minute": size / peers, "compression_ratio": st.payload_bytes / size}


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--publish":
        publish_main(int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds per live rate (default 3)")
    ap.add_argument("--rates", default="1000,10000,20000,30000,40000", help="total publish rates to try, msgs/s")
    ap.add_argument("--writer-messages", type=int, default=100_000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        writer = bench_writer(args.writer_messages, tmp)
        live = [bench_live(float(r), args.seconds, tmp) for r in args.rates.split(",")]
        size = [bench_size(1, tmp), bench_size(3, tmp)]
    lossless = [r for r in live if r["lost"] == 0]
    best = max(lossless, key=lambda r: r["send_rate"]) if lossless else None
    print(f"\nSessionWriter alone: {writer['messages_per_s']:,.0f} msg/s, {writer['payload_mb_per_s']:.1f} MB/s "
          f"payload ({writer['messages']} Pose messages, {writer['dropped']} dropped)")
    print(f"\n{'target msg/s':>12} {'sent msg/s':>11} {'sent':>8} {'recorded':>9} {'lost':>6} {'MB/s':>6}")
    for r in live:
        print(f"{r['target_rate']:>12,.0f} {r['send_rate']:>11,.0f} {r['sent']:>8} {r['recorded']:>9} "
              f"{r['lost']:>6} {r['payload_mb_per_s']:>6.2f}")
    if best:
        print(f"sustained without loss: {best['send_rate']:,.0f} msg/s, {best['payload_mb_per_s']:.2f} MB/s payload")
    print(f"\n{'peers':>5} {'messages':>9} {'file KiB':>9} {'KiB per peer-minute':>20} {'compression':>11}")
    for s in size:
        print(f"{s['peers']:>5} {s['messages']:>9} {s['file_bytes'] / 1024:>9.1f} "
              f"{s['bytes_per_peer_minute'] / 1024:>20.1f} {s['compression_ratio']:>10.1f}x")
    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average": os.getloadavg()},
        "writer": writer, "live": live,
        "sustained_without_loss": None if best is None else {
            "messages_per_s": best["send_rate"], "payload_mb_per_s": best["payload_mb_per_s"]},
        "size": size,
    }
    out = ROOT / "bench" / "results" / "recorder.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
