"""The bar for pose latency: bare zenoh-python, P publishers at 30 Hz to one subscriber.

Every process is separate (as peers are), on loopback with explicit endpoints and no
multicast. Each publisher puts a 150-byte payload carrying its send time every 1/30 s;
the subscriber records receive time − send time (one clock: same machine) and the
interval between two samples of the same publisher. No coplanar code is on the path
except the config helper, so this is what zenoh-python itself costs here; compare
`bench/bench_network.py` (the peer's network code) against it.

    .venv/bin/python bench/bench_zenoh_baseline.py [--publishers 3] [--seconds 10]

Prints a table and writes bench/results/zenoh_baseline.json.
"""

from __future__ import annotations

import argparse
import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coplanar.shared.net import free_port, loopback_config, open_session  # noqa: E402

KEY = "bench/baseline/{}"
RATE_HZ = 30.0
HEADER = struct.Struct("<Id")  # publisher index, send time


def publisher(index: int, port: int, sub_port: int, seconds: float) -> None:
    session = open_session(loopback_config(port, [sub_port]))
    pub = session.declare_publisher(KEY.format(index))
    time.sleep(1.0)  # let the subscriber's declaration reach us before timing starts
    pad = b"x" * (150 - HEADER.size)
    period = 1.0 / RATE_HZ
    next_t = time.monotonic()
    end = next_t + seconds
    while next_t < end:
        pub.put(HEADER.pack(index, time.time()) + pad)
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    session.close()


def run(publishers: int, seconds: float) -> dict:
    sub_port = free_port()
    session = open_session(loopback_config(sub_port))
    samples: list[tuple[int, float, float]] = []

    def on_sample(sample) -> None:
        now = time.time()
        index, sent = HEADER.unpack_from(sample.payload.to_bytes())
        samples.append((index, sent, now))

    sub = session.declare_subscriber("bench/baseline/*", on_sample)
    procs = [
        subprocess.Popen([sys.executable, __file__, "--child", str(i), str(free_port()), str(sub_port), str(seconds)])
        for i in range(publishers)
    ]
    for p in procs:
        p.wait(timeout=seconds + 30)
    time.sleep(0.2)
    sub.undeclare()
    session.close()
    arr = np.array(samples)
    lat_ms = (arr[:, 2] - arr[:, 1]) * 1e3
    intervals = []
    for i in range(publishers):
        recv = np.sort(arr[arr[:, 0] == i, 2])
        intervals.extend(np.diff(recv) * 1e3)
    intervals = np.array(intervals)
    return {
        "publishers": publishers,
        "samples": len(arr),
        "expected": int(publishers * seconds * RATE_HZ),
        "latency_ms": {"p50": float(np.percentile(lat_ms, 50)), "p99": float(np.percentile(lat_ms, 99)),
                       "max": float(lat_ms.max())},
        "interval_ms": {"p50": float(np.percentile(intervals, 50)), "mean": float(intervals.mean()),
                        "p99": float(np.percentile(intervals, 99))},
    }


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        publisher(int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--publishers", type=int, nargs="+", default=[3])
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    rows = [run(n, args.seconds) for n in args.publishers]
    print(f"{'publishers':>10} {'received':>9} {'lat p50 ms':>11} {'lat p99 ms':>11} {'interval p50 ms':>16}")
    for r in rows:
        print(f"{r['publishers']:>10} {r['samples']:>4}/{r['expected']:<4} {r['latency_ms']['p50']:>11.3f} "
              f"{r['latency_ms']['p99']:>11.3f} {r['interval_ms']['p50']:>16.2f}")
    out = ROOT / "bench" / "results" / "zenoh_baseline.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rate_hz": RATE_HZ, "seconds": args.seconds, "runs": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
