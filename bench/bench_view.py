"""bench_view: a pose's way from its sender to the room dashboard's screen, and what `coplanar view` costs.

N sender processes (3 and 8) each act as a peer on the wire: a liveliness token, a Hull, a Status
a second and a Pose every 1/30 s moving round its table (t = the sender's clock when it sends).
`coplanar view` subscribes to the room; a real headless Chromium opens its page, which records for
every pose it draws for the first time the pose's t and performance.timeOrigin + performance.now()
at the draw (window.coplanarView.drawn). Latency = draw time − t (one machine, one clock). CPU is
the view process's user+system time over the measured window (/proc), per peer.

The AR view of `coplanar peer --view` (run_ar_case): a ground-truth peer on room-a at 30 frames/s
(--realtime) and Chromium on its AR page: page frames/s and how far each drawn frame is behind its
camera frame, with the peer's own rate with and without the page. --ar-feed HZ (run_ar_feed_case):
the AR view alone (view.ar.ARView, its compositor process, its web server, Chromium), fed a frame of
room-a with its true depth, 3 avatars and the shared area every 1/HZ s, as by a peer that tracks at
HZ: what the view does at that rate, apart from how fast this box lets a peer track.

    .venv/bin/python bench/bench_view.py [--seconds 10] [--peers 3 8] [--no-ar] [--ar-feed 15 30] [--runs N]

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

from coplanar.shared.net import free_ports, make_config, wait_listening  # noqa: E402
from coplanar.shared.procs import stop_processes, wait_until  # noqa: E402

ROOM = "benchview"
RATE_HZ = 30.0


def sender(peer: str, connect: list[str], seconds: float, index: int, room: str = ROOM) -> int:
    """One peer on the wire (no tracking): token, hull, 1 Hz status, poses at RATE_HZ."""
    import zenoh
    import zenoh.ext as zext

    from coplanar.shared.protocol import Hull, Pose, Status, key_alive, key_hull, key_pose, key_status

    session = zenoh.open(make_config(connect=connect, multicast=False))
    token = session.liveliness().declare_token(key_alive(room, peer))
    pose_pub = session.declare_publisher(key_pose(room, peer), express=True,
                                         congestion_control=zenoh.CongestionControl.DROP)
    status_pub = session.declare_publisher(key_status(room, peer))
    hull_pub = zext.declare_advanced_publisher(session, key_hull(room, peer), cache=zext.CacheConfig(max_samples=1),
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


STAGES = (("network", "t_pose_ms", "t_recv_ms"), ("batching", "t_recv_ms", "t_snap_ms"),
          ("websocket", "t_snap_ms", "t_msg_ms"), ("frame_wait", "t_msg_ms", "t_draw_ms"),
          ("drawing", "t_draw_ms", "t_done_ms"))


def _pcts(values) -> dict:
    a = np.asarray(values, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    """Every live descendant of `pid` (from /proc: each process's parent)."""
    parent: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent[int(stat.parent.name)] = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def _cpus_s(pids: list[int]) -> dict[int, float]:
    out = {}
    for pid in pids:
        try:
            out[pid] = _cpu_s(pid)
        except OSError:
            pass  # ended
    return out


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
    view = subprocess.Popen([sys.executable, "-m", "coplanar", "view", "--room", ROOM, "--port", str(web),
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
    window = [d for d in drawn if t0 <= d["t_draw_ms"] <= t1]
    lat = np.array([d["t_draw_ms"] - d["t_pose_ms"] for d in window])
    per_peer = len(lat) / n / (seconds)
    # Where the time goes, one pose at a time: sender -> the view's Zenoh callback -> the snapshot
    # that carried it -> the page's WebSocket handler -> the animation frame that drew it -> drawn.
    stages = {name: _pcts([d[b] - d[a] for d in window]) for name, a, b in STAGES}
    return {"peers": n, "seconds": seconds, "poses_drawn": int(len(lat)), "drawn_per_peer_hz": per_peer,
            "latency_ms": _pcts(lat), "stages_ms": stages,
            "latency_to_drawn_ms": _pcts([d["t_done_ms"] - d["t_pose_ms"] for d in window]),
            "view_cpu_percent": 100.0 * (cpu1 - cpu0) / seconds,
            "view_cpu_percent_per_peer": 100.0 * (cpu1 - cpu0) / seconds / n,
            "page_updates": updates}


# --- the AR view of `coplanar peer --view` ----------------------------------------------------

AR_ROOM = "room-a"
AR_FRAMES = 90


def _jpeg_room(tmp: Path) -> Path:
    """The rendered room with its colour frames as JPEG (q95): a camera hands over decoded frames, while
    decoding the renders' PNGs alone took this box 30 ms a frame, so with PNGs the peer could not track
    at the 15 frames/s the target is stated for. Depth and ground truth stay as rendered."""
    import cv2

    from coplanar.shared.sim import render_room, room_spec

    src = render_room(room_spec(AR_ROOM, frames=AR_FRAMES), ROOT / ".cache" / "coplanar" / "test-rooms"
                      / f"{AR_ROOM}-{AR_FRAMES}")
    out = tmp / f"{AR_ROOM}-jpeg"
    (out / "rgb").mkdir(parents=True)
    lines = []
    for line in (src / "rgb.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            lines.append(line)
            continue
        t, name = line.split()[:2]
        jpg = Path(name).with_suffix(".jpg")
        cv2.imwrite(str(out / jpg), cv2.imread(str(src / name), cv2.IMREAD_COLOR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        lines.append(f"{t} {jpg}")
    (out / "rgb.txt").write_text("\n".join(lines) + "\n")
    for name in ("depth", "depth.txt", "groundtruth.txt", "camera.yaml", "scene.json", "marker.png"):
        if (src / name).exists():
            (out / name).symlink_to(src / name)
    return out


def _rate(times_s: list[float], t0: float, t1: float) -> float:
    return sum(t0 <= t < t1 for t in times_s) / (t1 - t0)


def run_ar_case(seconds: float, baseline_s: float = 5.0) -> dict:
    """`coplanar peer --view` on a 640x480 room at 30 frames/s (ground-truth tracker, --realtime) with one
    other peer on the wire (a bench sender: its avatar and table are in the AR frame). First `baseline_s`
    with no page open (the peer's own rate), then a headless Chromium on the AR page for `seconds`:
    frames drawn per second there and how far each is behind its camera frame (the moment the peer's
    frame loop took it -> drawn on the page's canvas: compose, encode, send, decode, draw)."""
    import urllib.request

    import zenoh

    from coplanar.shared.protocol import Pose, key_pose

    zport, ar_port, sport = free_ports(3)
    tmp = Path(tempfile.mkdtemp(prefix="coplanar-bench-ar-"))
    room = _jpeg_room(tmp)
    common = ["--room", ROOM + "-ar", "--no-multicast"]
    peer = subprocess.Popen([sys.executable, "-m", "coplanar", "peer", "--id", "ar", "--source", str(room), *common,
                             # the paper's table (plane and hull): this measures the view, not the table
                             "--tracker", "groundtruth", "--table-frame", "paper", "--realtime", "--loop",
                             "--view", str(ar_port), "--listen", f"tcp/127.0.0.1:{zport}"], cwd=ROOT,
                            stderr=subprocess.DEVNULL)
    other = None
    driver, profile = None, None
    poses: list[float] = []
    session = None
    try:
        assert wait_listening(zport) and wait_listening(ar_port), "coplanar peer --view did not start"
        other = subprocess.Popen([sys.executable, __file__, "--sender", "p0", "--room", ROOM + "-ar",
                                  "--seconds", str(baseline_s + seconds + 30), "--connect",
                                  f"tcp/127.0.0.1:{zport}"], cwd=ROOT)
        session = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{zport}"], multicast=False))
        sub = session.declare_subscriber(key_pose(ROOM + "-ar", "ar"),
                                         lambda s: poses.append(Pose.decode(s.payload.to_bytes()).t))
        assert wait_until(lambda: len(poses) > 30, 20.0, 0.2), "the peer sends no poses"
        time.sleep(1.0)
        b0, bcpu0 = time.time(), _cpu_s(peer.pid)
        time.sleep(baseline_s)
        b1, bcpu1 = time.time(), _cpu_s(peer.pid)
        driver, profile = _browser()
        driver.get(f"http://127.0.0.1:{ar_port}/")
        assert wait_until(lambda: driver.execute_script("return window.coplanarAR.drawn") >= 10, 20.0, 0.2), \
            "the AR page draws no frames"
        time.sleep(1.0)
        composer = _children(peer.pid)  # view/composer.py, the peer's only child
        browser = _children(driver.service.process.pid)
        t0, cpu0 = time.time(), _cpus_s([peer.pid, *composer, *browser])
        time.sleep(seconds)
        t1, cpu1 = time.time(), _cpus_s([peer.pid, *composer, *browser])
        drawn = driver.execute_script("const c = document.getElementById('arview'); return {times: "
                                      "window.coplanarAR.times, delays: window.coplanarAR.delays, "
                                      "size: [c.width, c.height], bad: coplanar.bad}")
        with urllib.request.urlopen(f"http://127.0.0.1:{ar_port}/state.json", timeout=5) as r:
            state = json.loads(r.read())
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        if driver is not None:
            driver.quit()
            shutil.rmtree(profile, ignore_errors=True)
        stop_processes([p for p in (peer, other) if p is not None], timeout=10)
        shutil.rmtree(tmp, ignore_errors=True)
    times = [t / 1e3 for t in drawn["times"]]
    delays = [d for t, d in zip(times, drawn["delays"], strict=True) if t0 <= t < t1]

    def cpu_percent(pids: list[int]) -> float:
        return 100.0 * sum(cpu1[p] - cpu0[p] for p in pids if p in cpu0 and p in cpu1) / (t1 - t0)
    fps_no_page, fps_page = _rate(poses, b0, b1), _rate(poses, t0, t1)
    cpu_no_page, cpu_page = 100.0 * (bcpu1 - bcpu0) / (b1 - b0), cpu_percent([peer.pid])
    return {"size": drawn["size"], "seconds": seconds, "source_fps": 30.0,
            # The peer's own CPU per frame it tracked: what the AR view costs the frame loop, whatever the
            # box's load leaves it (its rate falls when the compositor and the browser take a core's share).
            "peer_cpu_ms_per_frame_no_page": 10.0 * cpu_no_page / fps_no_page if fps_no_page else None,
            "peer_cpu_ms_per_frame_page_open": 10.0 * cpu_page / fps_page if fps_page else None,
            "peer_fps_no_page": fps_no_page, "peer_fps_page_open": fps_page,
            "page_fps": _rate(times, t0, t1), "behind_frame_ms": _pcts(delays),
            "peer_compose_ms_p50": state.get("compose_ms_p50"),
            "peer_compose_cpu_ms_p50": state.get("compose_cpu_ms_p50"),
            "peer_behind_ms_p50": state.get("behind_ms_p50"),
            "frames_in": state.get("frames_in"), "frames_dropped": state.get("frames_dropped"),
            "frames_sent": state.get("frames"), "composer_starts": state.get("composer_starts"),
            # CPU over the measured window, in % of one core: the box has two, shared with other jobs.
            "peer_cpu_percent_no_page": cpu_no_page, "peer_cpu_percent": cpu_page,
            "composer_cpu_percent": cpu_percent(composer), "browser_cpu_percent": cpu_percent(browser),
            "loadavg": os.getloadavg(), "page_bad_frames": drawn["bad"]}


def _orbit_frames(n: int):
    """(k, T_SP, frames [(image, depth, T_SC)], avatars, area) of room-a seen from a camera orbiting its table
    0.9 m out and 0.45 m up: the world frame is the SLAM frame, the table frame P has y up."""
    from coplanar.peer.avatars import Avatar
    from coplanar.shared.sim import SequenceRenderer, room_spec
    from coplanar.shared.sim.sequence import intrinsics
    from coplanar.shared.sim.trajectories import pose_looking_at as look_at


    seq = SequenceRenderer(room_spec(AR_ROOM, frames=2))
    k, z = intrinsics(seq.spec), seq.spec.table_height
    T_SP = np.eye(4)
    T_SP[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    T_SP[:3, 3] = (0.0, 0.0, z)
    frames = []
    for i in range(n):
        a = 0.6 * np.pi * i / n
        T_SC = look_at((0.9 * np.cos(a), 0.9 * np.sin(a), z + 0.45), (0.0, 0.0, z + 0.05))
        image, depth = seq.renderer.render(T_SC)
        frames.append((image, depth, T_SC))
    avatars = [Avatar(f"p{i}", look_at((1.0 * np.cos(b), 1.0 * np.sin(b), z + 0.4), (0.0, 0.0, z)))
               for i, b in enumerate((2.2, 3.4, 4.6))]
    area = np.array([(-0.4, -0.3), (0.4, -0.3), (0.4, 0.3), (-0.4, 0.3)])
    return k, T_SP, frames, avatars, area


def run_ar_feed_case(rate_hz: float, seconds: float) -> dict:
    """The AR view alone, fed like a peer that tracks at `rate_hz`: view.ar.ARView in this process (as in the
    peer's) with its compositor process and its web server, a frame of room-a (its true depth as the occlusion
    depth, 3 avatars, the shared area) handed over every 1/rate_hz s with t = now, a headless Chromium on the
    page. What the view does with frames that come at that rate, whatever the peer's own speed on this box."""
    from coplanar.peer.render import ORACLE_LABEL
    from coplanar.view.ar import ARView, ComposeRequest

    k, T_SP, frames, avatars, area = _orbit_frames(30)
    (ar_port,) = free_ports(1)
    view = ARView(None, ROOM + "-feed", "feed", port=ar_port, intrinsics=k)
    driver, profile = None, None

    def feed(until: float, sent: list[float]) -> None:
        i = 0
        start = time.monotonic()
        while time.monotonic() < until:
            image, depth, T_SC = frames[i % len(frames)]
            t = time.time()
            view.submit_compose(ComposeRequest(image, T_SC, T_SP, avatars, area, depth, ORACLE_LABEL), t)
            sent.append(t)
            i += 1
            time.sleep(max(0.0, start + i / rate_hz - time.monotonic()))

    try:
        driver, profile = _browser()
        driver.get(f"http://127.0.0.1:{ar_port}/")
        assert wait_until(lambda: view.wanted, 20.0, 0.1), "the AR page did not connect"
        feed(time.monotonic() + 2.0, [])  # warm up: the compositor's imports, the page's first frames
        composer = [view._composer.proc.pid]
        browser = _children(driver.service.process.pid)
        in0, sent0, drop0 = view.frames_in, view.frames_sent, view.frames_dropped
        sent: list[float] = []
        t0, cpu0 = time.time(), _cpus_s([os.getpid(), *composer, *browser])
        feed(time.monotonic() + seconds, sent)
        t1, cpu1 = time.time(), _cpus_s([os.getpid(), *composer, *browser])
        time.sleep(0.5)  # the last frames' way to the page
        drawn = driver.execute_script("return {times: window.coplanarAR.times, delays: window.coplanarAR.delays, "
                                      "bad: coplanar.bad}")
        state = json.loads(view._state_json())
    finally:
        if driver is not None:
            driver.quit()
            shutil.rmtree(profile, ignore_errors=True)
        view.close()
    times = [t / 1e3 for t in drawn["times"]]
    delays = [d for t, d in zip(times, drawn["delays"], strict=True) if t0 <= t < t1 + 0.5]

    def cpu_percent(pids: list[int]) -> float:
        return 100.0 * sum(cpu1[p] - cpu0[p] for p in pids if p in cpu0 and p in cpu1) / (t1 - t0)
    return {"size": [k.width, k.height], "seconds": seconds, "fed_fps": len(sent) / (t1 - t0),
            "page_fps": _rate(times, t0, t1), "behind_frame_ms": _pcts(delays),
            "peer_compose_ms_p50": state.get("compose_ms_p50"),
            "peer_compose_cpu_ms_p50": state.get("compose_cpu_ms_p50"),
            "peer_behind_ms_p50": state.get("behind_ms_p50"),
            "frames_in": view.frames_in - in0, "frames_sent": view.frames_sent - sent0,
            "frames_dropped": view.frames_dropped - drop0,
            # % of one core: this process (the feeder, the view's thread, its web server), the compositor, the browser
            "feeder_cpu_percent": cpu_percent([os.getpid()]), "composer_cpu_percent": cpu_percent(composer),
            "browser_cpu_percent": cpu_percent(browser), "loadavg": os.getloadavg(), "page_bad_frames": drawn["bad"]}


def _median_row(runs: list[dict], keys: list[tuple[str, ...]]) -> dict:
    """The median over runs of each numeric field named by a key path."""
    out: dict = {}
    for path in keys:
        vals = []
        for r in runs:
            v = r
            for k in path:
                v = v.get(k) if isinstance(v, dict) else None
            if isinstance(v, (int, float)):
                vals.append(float(v))
        node = out
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = float(np.median(vals)) if vals else None
    return out


DASH_KEYS = [("drawn_per_peer_hz",), ("latency_ms", "p50"), ("latency_ms", "p90"), ("latency_ms", "p99"),
             ("latency_to_drawn_ms", "p50"), ("latency_to_drawn_ms", "p99"), ("view_cpu_percent",),
             ("view_cpu_percent_per_peer",), *((("stages_ms", name, "p50")) for name, _, _ in STAGES)]
AR_KEYS = [("peer_fps_no_page",), ("peer_fps_page_open",), ("page_fps",), ("behind_frame_ms", "p50"),
           ("behind_frame_ms", "p90"), ("behind_frame_ms", "p99"), ("peer_compose_ms_p50",),
           ("peer_compose_cpu_ms_p50",), ("peer_behind_ms_p50",), ("peer_cpu_percent_no_page",), ("peer_cpu_percent",),
           ("peer_cpu_ms_per_frame_no_page",), ("peer_cpu_ms_per_frame_page_open",),
           ("composer_cpu_percent",), ("browser_cpu_percent",)]


def _print_dashboard(title: str, rows: list[dict]) -> None:
    print(f"{title}\n{'peers':>5} {'drawn/peer/s':>12} {'p50 ms':>7} {'p90 ms':>7} {'p99 ms':>7} {'drawn p50':>9} "
          f"{'view CPU %':>10} {'CPU %/peer':>10}   p50 ms: " + " ".join(f"{n:>10}" for n, _, _ in STAGES))
    for r in rows:
        lat = r["latency_ms"]
        print(f"{r['peers']:>5} {r['drawn_per_peer_hz']:>12.1f} {lat['p50']:>7.1f} {lat['p90']:>7.1f} "
              f"{lat['p99']:>7.1f} {r['latency_to_drawn_ms']['p50']:>9.1f} {r['view_cpu_percent']:>10.1f} "
              f"{r['view_cpu_percent_per_peer']:>10.2f}           "
              + " ".join(f"{r['stages_ms'][n]['p50']:>10.1f}" for n, _, _ in STAGES))


def _num(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


FEED_KEYS = [("fed_fps",), ("page_fps",), ("behind_frame_ms", "p50"), ("behind_frame_ms", "p90"),
             ("behind_frame_ms", "p99"), ("peer_compose_ms_p50",), ("peer_compose_cpu_ms_p50",),
             ("peer_behind_ms_p50",), ("frames_dropped",), ("feeder_cpu_percent",), ("composer_cpu_percent",),
             ("browser_cpu_percent",)]


def _print_feed(title: str, rows: list[dict]) -> None:
    print(f"{title}\n{'fed fps':>7} {'page fps':>8} {'behind p50':>10} {'p90':>6} {'p99':>6} {'compose p50':>11} "
          f"{'(CPU)':>6} {'dropped':>7}   CPU % of a core: {'feeder':>6} {'composer':>8} {'browser':>7}")
    for r in rows:
        b = r["behind_frame_ms"]
        print(f"{r['fed_fps']:>7.1f} {r['page_fps']:>8.1f} {b['p50']:>10.1f} {b['p90']:>6.1f} {b['p99']:>6.1f} "
              f"{_num(r['peer_compose_ms_p50']):>11} {_num(r['peer_compose_cpu_ms_p50']):>6} "
              f"{r['frames_dropped']:>7.0f}                    {r['feeder_cpu_percent']:>6.0f} "
              f"{r['composer_cpu_percent']:>8.0f} {r['browser_cpu_percent']:>7.0f}")


def _print_ar(title: str, rows: list[dict]) -> None:
    print(f"{title}\n{'peer fps, no page':>17} {'page open':>9} {'page fps':>8} {'behind p50':>10} {'p90':>6} "
          f"{'p99':>6} {'compose p50':>11} {'(CPU)':>6}   CPU % of a core: {'peer':>5} {'composer':>8} {'browser':>7}"
          f"   peer CPU ms/frame: {'no page':>7} {'page':>5}")
    for r in rows:
        b = r["behind_frame_ms"]
        compose = r["peer_compose_ms_p50"]
        print(f"{r['peer_fps_no_page']:>17.1f} {r['peer_fps_page_open']:>9.1f} {r['page_fps']:>8.1f} "
              f"{b['p50']:>10.1f} {b['p90']:>6.1f} {b['p99']:>6.1f} "
              f"{'-' if compose is None else f'{compose:.1f}':>11} {_num(r['peer_compose_cpu_ms_p50']):>6}"
              f"                    {r['peer_cpu_percent']:>5.0f} {r['composer_cpu_percent']:>8.0f} "
              f"{r['browser_cpu_percent']:>7.0f}                      {_num(r['peer_cpu_ms_per_frame_no_page']):>7} "
              f"{_num(r['peer_cpu_ms_per_frame_page_open']):>5}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per case (default 10)")
    ap.add_argument("--peers", type=int, nargs="*", default=[3, 8], help="dashboard cases (default 3 8; none: skip)")
    ap.add_argument("--no-ar", action="store_true", help="skip the AR view case")
    ap.add_argument("--ar-feed", type=float, nargs="*", default=[], metavar="HZ",
                    help="also the AR view alone, fed frames at each HZ as by a peer tracking at that rate")
    ap.add_argument("--runs", type=int, default=1, help="repeat every case this many times; medians are reported")
    ap.add_argument("--sender", help=argparse.SUPPRESS)
    ap.add_argument("--room", default=ROOM, help=argparse.SUPPRESS)
    ap.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--connect", action="append", default=[], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.sender:
        return sender(args.sender, args.connect, args.seconds, args.index, args.room)
    load_before = os.getloadavg()
    runs: list[dict] = []
    for run in range(args.runs):
        # The cases of one run back to back, so that 3 and 8 peers (and the AR view) meet the same load.
        rows = [run_case(n, args.seconds) for n in args.peers]
        ar = None if args.no_ar else run_ar_case(args.seconds)
        feeds = [run_ar_feed_case(hz, args.seconds) for hz in args.ar_feed]
        runs.append({"dashboard": rows, "ar": ar, "ar_feed": feeds, "loadavg": os.getloadavg()})
        if rows:
            _print_dashboard(f"run {run + 1}: room dashboard (pose t at the sender -> drawn in the browser)", rows)
        if ar is not None:
            _print_ar(f"run {run + 1}: AR view of coplanar peer --view, 640x480 at 30 frames/s", [ar])
        if feeds:
            _print_feed(f"run {run + 1}: the AR view alone, fed at {', '.join(f'{hz:g}' for hz in args.ar_feed)} "
                        "frames/s", feeds)
    medians = {"dashboard": [{"peers": n, **_median_row([r["dashboard"][i] for r in runs], DASH_KEYS)}
                             for i, n in enumerate(args.peers)],
               "ar": None if args.no_ar else _median_row([r["ar"] for r in runs], AR_KEYS),
               "ar_feed": [{"rate_hz": hz, **_median_row([r["ar_feed"][i] for r in runs], FEED_KEYS)}
                           for i, hz in enumerate(args.ar_feed)]}
    if args.runs > 1:
        print(f"\nmedians of {args.runs} runs")
        if medians["dashboard"]:
            _print_dashboard("room dashboard", medians["dashboard"])
        if medians["ar"] is not None:
            _print_ar("AR view", [medians["ar"]])
        if medians["ar_feed"]:
            _print_feed("the AR view alone", medians["ar_feed"])
    print("targets: dashboard p50 <= 50 ms, p99 <= 150 ms; AR view >= 15 frames/s when the peer tracks at >= 15, "
          "<= 100 ms behind the frame")
    out = ROOT / "bench" / "results" / "bench_view.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"medians": medians, "runs": runs, "rate_hz": RATE_HZ, "seconds": args.seconds,
              "loadavg_before": load_before, "loadavg_after": os.getloadavg(), "cpus": os.cpu_count(),
              "note": "shared machine: other engineers' jobs ran on the same 2 cores"}
    if not args.peers and out.exists():
        # An AR-only run keeps the dashboard's last measured medians, marked as such, rather than losing them.
        try:
            before = json.loads(out.read_text())
        except ValueError:
            before = {}
        kept = before.get("medians", {}).get("dashboard") or before.get("dashboard_kept", {}).get("medians")
        if kept:
            result["dashboard_kept"] = {"medians": kept, "note": "not re-run with this AR-only run (--peers with "
                                        "no cases): the dashboard's medians from the file's previous run"}
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
