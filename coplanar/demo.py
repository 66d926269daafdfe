"""`coplanar demo`: three users in three rooms share one virtual table — end to end, on this machine.

Renders (once, cached) three rooms whose tables differ in size, starts three
`coplanar peer` processes on loopback Zenoh (explicit endpoints, no multicast) in
collaboration mode, lets them run, then scores the session against the rooms' ground
truth (coplanar/session_eval.py) and writes, under --out:

    report.json                 every number of the table below, per user
    <user>_ar.mp4               each user's AR view: the others' avatars, the shared area, the house
                                (drawn after the session from what each peer recorded, at 10 fps)
    topdown.png                 tables, hulls, intersection and users in the shared frame P'
    <user>.json                 each peer's own stats (poses, avatars, timings, plane): its PeerReport

and records the session (`coplanar record`, depth traffic included) to
recordings/demo-<time>.mcap; `--view PORT` serves the room's live dashboard while it runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh.ext as zext

from coplanar.peer.config import TABLE_FRAMES, TRACKERS
from coplanar.peer.report import AvatarRecord, PeerReport
from coplanar.shared.errors import UserError
from coplanar.shared.geometry import MODES
from coplanar.shared.net import free_port, free_ports, loopback_config, open_session, wait_listening
from coplanar.shared.procs import stop_processes
from coplanar.shared.protocol import Intersection, Pose, ProtocolError, Status, key_intersection, key_peer_all

# (user, room, trajectory). Carol wanders in front of her square table (handheld): on the
# room-c orbit the map initialises only after the camera has leaned away from the marker,
# so the scale never calibrated and her table never joined the shared area.
USERS = (("alice", "room-a", "orbit"), ("bob", "room-b", "orbit"), ("carol", "room-c", "handheld"))
DEMO_ROOM = "demo"
FPS = 30.0
# The demo stops every peer itself at the same moment; --duration is only a safety net.
STOP_GRACE_S = 60.0
# The session stops once every peer has tracked this much of its video (at FPS) with every table
# shared and the shared area within SETTLED_CHANGE (of its area) of what it was when that began.
SHARED_S = 4.0
SETTLED_CHANGE = 0.02
VIDEO_FPS = 10.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    parser.add_argument("--seconds", type=float, default=20.0,
                        help="how long the peers run at least (default 20); the session goes on until "
                             "every table has been in the shared area for --shared-seconds")
    parser.add_argument("--shared-seconds", type=float, default=SHARED_S,
                        help=f"how much of its video every peer must have tracked with every table shared and the "
                             f"shared area settled before the stop (default {SHARED_S:g} s of video)")
    parser.add_argument("--max-seconds", type=float, default=240.0,
                        help="stop the peers after this long even if a table is missing or the shared area still "
                             "grows (default 240)")
    parser.add_argument("--tracker", choices=TRACKERS, default="slam",
                        help="slam (default) or the rooms' ground truth poses (network and plane only)")
    parser.add_argument("--mode", choices=MODES, default="collaboration",
                        help="seats around the table (default) or everyone on one side")
    parser.add_argument("--table-frame", choices=TABLE_FRAMES, default="edges",
                        help="the peers' table frame: their table's fitted rectangle (default) or the paper's")
    parser.add_argument("--cache", type=Path, default=Path(".cache/coplanar/rooms"),
                        help="where rendered rooms are kept between runs (default .cache/coplanar/rooms)")
    parser.add_argument("--frames", type=int, help="frames per room (default: enough for --seconds at 30 fps)")
    parser.add_argument("--no-video", action="store_true", help="skip the AR videos (faster)")
    parser.add_argument("--recording", type=Path,
                        help="record the session to this .mcap (default recordings/demo-<time>.mcap)")
    parser.add_argument("--no-record", action="store_true", help="do not record the session")
    parser.add_argument("--view", type=int, metavar="PORT",
                        help="serve the room's live dashboard at http://127.0.0.1:PORT/ while the demo runs")


def _progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def render_rooms(cache: Path, frames: int) -> dict[str, Path]:
    """Render (or reuse) the three rooms; returns user -> TUM folder."""
    from coplanar.shared.sim import render_room, room_spec

    out = {}
    for user, name, trajectory in USERS:
        d = cache / f"{name}-{trajectory}-{frames}"
        started = time.monotonic()
        last = [0.0]

        def progress(i: int, n: int, _eta: float, name=name, last=last) -> None:
            now = time.monotonic()
            if now - last[0] >= 2.0 or i == n:
                last[0] = now
                _progress(f"demo: rendering {name}: frame {i}/{n}")

        render_room(room_spec(name, trajectory=trajectory, frames=frames), d, progress=progress)
        if time.monotonic() - started > 1.0:
            _progress(f"demo: {name} rendered in {time.monotonic() - started:.0f} s ({d})")
        out[user] = d
    return out


class StatusBoard:
    """The demo's own Zenoh session: the peers' 1 Hz Status, how far each is through its video (the
    seq of its Poses: one a frame) and the leader's shared area."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.latest: dict[str, Status] = {}
        self.members: tuple[str, ...] = ()
        self.area = 0.0
        self.t_all_members: float | None = None  # monotonic time the shared area first had every user
        self.frames: dict[str, int] = {}  # per peer, the frames it has tracked (its last Pose's seq)
        # Each peer's frame count when the shared area last changed by more than SETTLED_CHANGE (or
        # first had every user): the tables' rectangles grow as the peers see more of them, which
        # takes video, not wall time (a slow machine tracks fewer frames a second).
        self.settled_at: dict[str, int] | None = None
        self._settled_area = 0.0
        self.subs = [
            session.declare_subscriber(key_peer_all(DEMO_ROOM, "status"), self._on_status),
            session.declare_subscriber(key_peer_all(DEMO_ROOM, "pose"), self._on_pose),
            zext.declare_advanced_subscriber(session, key_intersection(DEMO_ROOM), self._on_intersection,
                                             history=zext.HistoryConfig(detect_late_publishers=True,
                                                                        max_samples=1)),
        ]

    def _on_status(self, sample) -> None:
        try:
            st = Status.decode(sample.payload.to_bytes())
        except ProtocolError:
            return
        with self.lock:
            self.latest[st.peer] = st

    def _on_pose(self, sample) -> None:
        try:
            pose = Pose.decode(sample.payload.to_bytes())
        except ProtocolError:
            return
        with self.lock:
            self.frames[pose.peer] = int(pose.seq)

    def _on_intersection(self, sample) -> None:
        try:
            inter = Intersection.decode(sample.payload.to_bytes())
        except ProtocolError:
            return
        with self.lock:
            now = time.monotonic()
            everyone = len(inter.members) == len(USERS)
            if not everyone:
                self.settled_at = None
            elif self.settled_at is None or abs(inter.area - self._settled_area) > SETTLED_CHANGE * self._settled_area:
                self.settled_at, self._settled_area = dict(self.frames), float(inter.area)
            self.members = tuple(inter.members)
            self.area = float(inter.area)
            if self.t_all_members is None and everyone:
                self.t_all_members = now

    def line(self) -> str:
        with self.lock:
            parts = [f"{p} {s.state} {s.fps:4.1f} fps" for p, s in sorted(self.latest.items())]
            leaders = {s.leader for s in self.latest.values()}
            tables = len(self.members)
            area = self.area
        lead = f" | leader {leaders.pop()}" if len(leaders) == 1 else ""
        shared = f" | tables in the shared area: {tables}/{len(USERS)}, {area:.2f} m²"
        return " · ".join(parts) + lead + shared if parts else "waiting for the peers' status"

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()


def start_peers(args, rooms: dict[str, Path], out: Path,
                connect: tuple[int, ...] = ()) -> tuple[dict[str, subprocess.Popen], list[int]]:
    """The peers; each also connects to the `connect` ports (the recorder's, the dashboard's)."""
    ports = [p for p in free_ports(len(USERS) + len(connect)) if p not in connect][:len(USERS)]
    procs = {}
    for i, (user, _, _) in enumerate(USERS):
        cmd = [sys.executable, "-m", "coplanar", "peer", "--id", user, "--source", str(rooms[user]),
               "--tracker", args.tracker, "--mode", args.mode, "--table-frame", args.table_frame, "--room", DEMO_ROOM,
               "--duration", str(args.max_seconds + STOP_GRACE_S), "--no-multicast",
               "--listen", f"tcp/127.0.0.1:{ports[i]}", "--stats-json", str(out / f"{user}.json")]
        for p in [*connect, *ports[:i]]:
            cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
        if args.tracker == "groundtruth":
            # Ground truth keeps up with the camera's pace (and may replay a short room from its
            # start). SLAM on a few shared cores does not: paced, it would drop most frames and
            # lose track, so it takes every frame of one pass instead.
            cmd += ["--realtime", "--loop"]
        log = open(out / f"{user}.log", "w")
        procs[user] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                       env={**os.environ, "PYTHONUNBUFFERED": "1"})
        log.close()
    return procs, ports


def _session_done(board: StatusBoard, t0: float, args) -> bool:
    """--seconds have passed and the shared area has had every table, changing by less than
    SETTLED_CHANGE, while every peer tracked --shared-seconds of its video (SLAM must first calibrate
    the scale and lock its table, and each table's rectangle grows as its peer sees more of it), or
    --max-seconds have passed."""
    now = time.monotonic()
    if now - t0 >= args.max_seconds:
        return True
    with board.lock:
        since, frames = board.settled_at, dict(board.frames)
    if now - t0 < args.seconds or since is None:
        return False
    need = args.shared_seconds * FPS
    return all(frames.get(u, 0) - since.get(u, 0) >= need for u, _, _ in USERS)


def start_observers(args, out: Path) -> tuple[dict[str, subprocess.Popen], tuple[int, ...]]:
    """`coplanar record` (with the depth traffic a third party sees) and, with --view, `coplanar view`:
    Zenoh subscribers like any other, started before the peers and listening, so that the peers
    connect to them and nothing of the session is missed."""
    procs, ports = {}, []
    common = ["--room", DEMO_ROOM, "--no-multicast"]
    if args.recording is not None:
        port = free_port()
        log = open(out / "record.log", "w")
        procs["record"] = subprocess.Popen([sys.executable, "-m", "coplanar", "record", str(args.recording), "--depth",
                                            *common, "--listen", f"tcp/127.0.0.1:{port}"],
                                           stdout=log, stderr=subprocess.STDOUT)
        log.close()
        ports.append(port)
    if args.view is not None:
        port = free_port()
        log = open(out / "view.log", "w")
        procs["view"] = subprocess.Popen([sys.executable, "-m", "coplanar", "view", *common, "--port", str(args.view),
                                          "--listen", f"tcp/127.0.0.1:{port}"], stdout=log, stderr=subprocess.STDOUT)
        log.close()
        ports.append(port)
    for name, port in zip(procs, ports, strict=True):
        if not wait_listening(port, timeout=30.0):
            stop_processes(procs.values(), timeout=10)
            raise UserError(f"coplanar {name} did not start; see {out / (name + '.log')}")
    if args.view is not None:
        _progress(f"demo: the room's live dashboard is at http://127.0.0.1:{args.view}/")
    return procs, tuple(ports)


def run_session(args, rooms: dict[str, Path], out: Path) -> tuple[dict[str, PeerReport], float]:
    """Run the peers for --seconds, stop them together; (each user's report, wall time of the stop)."""
    observers, observer_ports = start_observers(args, out)
    procs, ports = start_peers(args, rooms, out, observer_ports)
    session = open_session(loopback_config(free_port(), ports))
    board = StatusBoard(session)
    t0 = time.monotonic()
    t_stop = time.time()
    try:
        while not _session_done(board, t0, args):
            if any(p.poll() is not None for p in procs.values()):
                break
            time.sleep(2.0)
            _progress(f"demo: [{time.monotonic() - t0:5.1f} s] {board.line()}")
        if board.t_all_members is None:
            _progress(f"demo: not every table made it into the shared area within {args.max_seconds:g} s; "
                      "scoring what there is (a slow machine: try --seconds 40, or --tracker groundtruth)")
        t_stop = time.time()
        stop_processes(procs.values(), timeout=60)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        # The recorder and the dashboard outlive the peers by a moment, so the last tokens' DELETEs
        # are recorded; SIGTERM makes the recorder finish its file.
        time.sleep(0.3)
        stop_processes(observers.values(), timeout=30)
        board.close()
        session.close()
    failed = [u for u, p in procs.items() if p.returncode != 0]
    if failed:
        tail = (out / f"{failed[0]}.log").read_text(errors="replace").strip().splitlines()[-3:]
        raise UserError(f"peer {failed[0]} failed ({' / '.join(tail)}); see {out / (failed[0] + '.log')}")
    return {u: PeerReport.load(out / f"{u}.json") for u, _, _ in USERS}, t_stop


def score(stats: dict[str, PeerReport], rooms: dict[str, Path], at: float, mode: str = "collaboration") -> dict:
    """The demo table, scored at wall time `at` (all users still in the session)."""
    from coplanar.session_eval import (
        avatar_errors,
        evaluate_peer,
        intersection_at,
        intersection_iou,
        load_truth,
        shared_area_scores,
        true_intersection,
    )
    from coplanar.shared.geometry import polygon_area

    truths = {u: load_truth(rooms[u]) for u in stats}
    evals, rows = {}, {}
    for u, st in stats.items():
        evals[u], rows[u] = evaluate_peer(st, truths[u], at=at)
    truth_inter = true_intersection([evals[u] for u in stats])
    for u, st in stats.items():
        row = rows[u]
        row["intersection_iou"] = intersection_iou(st, truth_inter, at=at)
        others = {s: (stats[s], evals[s], truths[s]) for s in stats if s != u}
        row["avatars"] = avatar_errors(st, evals[u], others, skip_s=1.0, until=at)
        net = st.network
        sent = np.asarray([p.t for p in st.poses if p.t <= at], dtype=float)
        row["frame_period_ms"] = float(np.median(np.diff(sent)) * 1e3) if len(sent) > 2 else None
        row["latency_ms"] = net.latency_ms_all
        row["interval_ms"] = dict(net.interval_ms)
        row["leader"] = net.leader
        row["seat"] = net.seat
        row["rejected"] = net.rejected
        held = intersection_at(st, at)
        if held:
            row["intersection_area"] = held["area"]
            row["intersection_members"] = held["members"]
    return {"rows": rows, "true_intersection": truth_inter.tolist(),
            "true_intersection_area": abs(polygon_area(truth_inter)), "evals": evals,
            "shared": shared_area_scores(stats, evals, truths, truth_inter, mode, at)}


def _fmt(v, spec: str, none: str = "—") -> str:
    return none if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def _pct(v) -> str:
    return _fmt(None if v is None else 100 * v, ".0f") + " %"


def print_table(result: dict) -> None:
    rows = result["rows"]
    print(f"{'user':<6} {'track ok':>8} {'fps':>5} {'scale err':>9} {'normal°':>7} {'hull IoU':>8} {'∩ IoU':>6} "
          f"{'latency p50/p99 ms':>18} {'interval p50 ms':>15}")
    for u, r in rows.items():
        lat = r["latency_ms"]
        iv = [v["p50"] for v in r["interval_ms"].values() if v.get("n")]
        print(f"{u:<6} {100 * r['ok_fraction']:>7.0f}% {_fmt(r.get('fps'), '5.1f'):>5} "
              f"{_fmt(r.get('scale_error'), '9.3f'):>9} {_fmt(r.get('normal_error_deg'), '7.2f'):>7} "
              f"{_fmt(r.get('hull_iou'), '8.2f'):>8} {_fmt(r.get('intersection_iou'), '6.2f'):>6} "
              f"{_fmt(lat.get('p50'), '.2f') + ' / ' + _fmt(lat.get('p99'), '.2f'):>18} "
              f"{_fmt(float(np.median(iv)) if iv else None, '15.1f'):>15}")
    print()
    print("avatar error of every other user (median / p95), pose inter-arrival vs the sender's frame period:")
    for u, r in rows.items():
        for other, e in r["avatars"].items():
            iv = r["interval_ms"].get(other, {})
            period = rows[other].get("frame_period_ms")
            print(f"  {u:<6} sees {other:<6} {e['pos_cm_median']:6.3f} / {e['pos_cm_p95']:6.3f} cm   "
                  f"{e['rot_deg_median']:6.3f} / {e['rot_deg_p95']:6.3f} °   ({e['n']} poses)   "
                  f"interval p50 {_fmt(iv.get('p50'), '.1f')} ms (frame period {_fmt(period, '.1f')} ms)")
        if not r["avatars"]:
            print(f"  {u}: no avatars scored (no table frame or no poses from the others)")
    print()
    print(f"true intersection area {result['true_intersection_area']:.3f} m²; "
          + ", ".join(f"{u}: {_fmt(r.get('intersection_area'), '.3f')} m²" for u, r in rows.items()))
    sh = result.get("shared")
    if sh:
        print(f"shared area {sh['area']:.3f} m²: {_pct(sh['of_smallest'])} of the smallest table "
              f"({_fmt(sh['smallest_table'], '.3f')} m²), {_pct(sh['of_best'])} of the best the true tables allow "
              f"with these seats ({_fmt(sh['best_seated'], '.3f')} m²; turned freely "
              f"{_fmt(sh['best_any'], '.3f')} m²); {sh['valid_area']:.3f} m² of it on every true table; "
              f"IoU with the true intersection {_fmt(sh['iou'], '.2f')}")


def plot_topdown(stats: dict[str, PeerReport], result: dict, path: Path, at: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from coplanar.shared.geometry import camera_in_shared, hull_to_shared

    fig, ax = plt.subplots(figsize=(7, 7))
    colors = {"alice": "tab:blue", "bob": "tab:orange", "carol": "tab:purple"}
    for u, st in stats.items():
        ev = result["evals"][u]
        c = colors.get(u, "k")
        theta = ev.theta
        if len(ev.true_table_xz) >= 3:
            t = hull_to_shared(ev.true_table_xz, theta)
            ax.fill(t[:, 0], t[:, 1], fill=False, ls="--", ec=c, lw=1, label=f"{u}: true table")
        hull = st.plane.hull
        if len(hull) >= 3:
            h = hull_to_shared(hull, theta)
            ax.fill(h[:, 0], h[:, 1], fill=False, ec=c, lw=2, label=f"{u}: hull")
        T_SP = st.plane.T_SP_array
        last = [p for p in st.poses if p.state == "ok" and p.T_SC is not None and p.t <= at]
        if T_SP is not None and last:
            T = camera_in_shared(T_SP, last[-1].T_SC_array, last[-1].theta)
            pos, fwd = T[:3, 3], T[:3, 2]
            ax.plot(pos[0], pos[2], "o", color=c, ms=9)
            ax.arrow(pos[0], pos[2], 0.25 * fwd[0], 0.25 * fwd[2], color=c, width=0.008)
            ax.annotate(u, (pos[0], pos[2]), textcoords="offset points", xytext=(8, 8), color=c)
    from coplanar.session_eval import intersection_at

    inter = next((i for i in (intersection_at(s, at) for s in stats.values()) if i), None)
    if inter and len(inter["pts"]) >= 3:
        p = np.asarray(inter["pts"])
        ax.fill(p[:, 0], p[:, 1], color="tab:green", alpha=0.35, label="shared area (leader)")
    ti = np.asarray(result["true_intersection"]).reshape(-1, 2)
    if len(ti) >= 3:
        ax.fill(ti[:, 0], ti[:, 1], fill=False, ec="k", ls=":", lw=1.5, label="true intersection")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, shared frame P')")
    ax.set_ylabel("z (m, shared frame P')")
    ax.set_title("coplanar demo: tables, shared area and users in P'")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _frames_at(src, indices):
    """The frames of a file source at `indices`, in turn; a new pass over the source whenever an index goes
    back (a peer that loops over its room starts again from the first frame). Their colour images are
    decoded only when read (the source is opened with `deferred_image`)."""
    frames, frame = None, None
    try:
        for i in indices:
            if frames is None or i < frame.index:
                if frames is not None:
                    frames.close()
                frames, frame = iter(src), None
            while frame is None or frame.index < i:
                frame = next(frames)
            yield frame
    finally:
        if frames is not None:
            frames.close()


def render_ar_videos(stats: dict[str, PeerReport], rooms: dict[str, Path], out: Path, until: float) -> list[Path]:
    """Each user's AR view, rendered after the session from what that peer had at each frame.

    The peers run at the camera's pace on this machine's few cores, so they record (poses,
    table frames, received avatars, accepted intersections) and the views are drawn here, by the
    compositor the live view uses (view.ar.compose_ar): the frame image, the user's camera pose, the
    avatars it had computed by then (lost after 1 s without a pose), the shared area it held,
    occluded by the room's rendered depth.
    """
    import cv2

    from coplanar.peer.avatars import STALE_S, Avatar
    from coplanar.peer.render import ORACLE_LABEL, ARRenderer
    from coplanar.shared.datasets import open_source
    from coplanar.shared.geometry import hull_from_shared
    from coplanar.view.ar import ComposeRequest, compose_ar

    written = []
    for user, st in stats.items():
        path = out / f"{user}_ar.mp4"
        with open_source(rooms[user], deferred_image=True) as src:
            renderer = ARRenderer(src.intrinsics)
            video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), VIDEO_FPS,
                                    (src.intrinsics.width, src.intrinsics.height))
            if not video.isOpened():
                raise UserError(f"cannot write the AR video {path}; check that {out} is writable")
            avatars = sorted(st.network.avatars, key=lambda a: a.t_recv)
            inters = st.network.events_of("intersection")
            chosen, last_t = [], -math.inf
            for rec in st.poses:
                if rec.t <= until and rec.t - last_t >= 1.0 / VIDEO_FPS:
                    chosen.append(rec)
                    last_t = rec.t
            latest: dict[str, AvatarRecord] = {}
            ai = 0
            for k, (rec, frame) in enumerate(zip(chosen, _frames_at(src, [r.frame for r in chosen]), strict=True)):
                if k % 20 == 0:
                    _progress(f"demo: AR view of {user}: frame {k + 1}/{len(chosen)}")
                while ai < len(avatars) and avatars[ai].t_recv <= rec.t:
                    latest[avatars[ai].peer] = avatars[ai]
                    ai += 1
                planes = [h for h in st.plane.history if h.t <= rec.t]
                T_SP = planes[-1].T_SP_array if planes else None
                T_SC = rec.T_SC_array
                held = [e for e in inters if e["t"] <= rec.t]
                area = None
                if T_SC is not None and T_SP is not None and held and len(held[-1]["pts"]) >= 3:
                    area = hull_from_shared(np.asarray(held[-1]["pts"], dtype=float), rec.theta)
                avs = [Avatar(peer=p, T_SC=a.T_SC_array, t_sent=a.t_sent, t_recv=a.t_recv, seq=a.seq)
                       for p, a in sorted(latest.items())]
                req = ComposeRequest(frame.image, T_SC, T_SP, avs, area, frame.depth,
                                     ORACLE_LABEL if frame.depth is not None else None,
                                     note=f"{user}: {rec.state}, no table yet",
                                     lost=frozenset(a.peer for a in avs if rec.t - a.t_recv > STALE_S))
                video.write(compose_ar(renderer, req))
            video.release()
        written.append(path)
    return written


def run(args: argparse.Namespace) -> int:
    if args.seconds <= 0:
        raise UserError(f"--seconds must be positive, got {args.seconds}")
    if args.max_seconds < args.seconds:
        raise UserError(f"--max-seconds ({args.max_seconds:g}) must be at least --seconds ({args.seconds:g})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.no_record:
        args.recording = None
    elif args.recording is None:
        args.recording = Path("recordings") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
    if args.recording is not None:
        args.recording.parent.mkdir(parents=True, exist_ok=True)
    frames = args.frames or int(math.ceil(args.seconds * FPS)) + 30
    _progress(f"demo: rooms ({frames} frames each) in {args.cache}")
    rooms = render_rooms(Path(args.cache), frames)
    _progress(f"demo: starting {len(USERS)} peers ({args.tracker} tracker, {args.mode} mode, {args.table_frame} table "
              f"frames) for {args.seconds:g} s")
    stats, t_stop = run_session(args, rooms, out)
    # Scored just before the first peer stopped publishing (the demo's stop, or a source that
    # ran out): every user still in the session, seats unchanged.
    last_pose = min(max((p.t for p in st.poses), default=t_stop) for st in stats.values())
    at = min(t_stop, last_pose) - 0.2
    result = score(stats, rooms, at, args.mode)
    print_table(result)
    report = {"tracker": args.tracker, "mode": args.mode, "table_frame": args.table_frame, "seconds": args.seconds,
              "frames": frames, "rows": result["rows"], "true_intersection": result["true_intersection"],
              "true_intersection_area": result["true_intersection_area"], "shared": result["shared"]}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    plot_topdown(stats, result, out / "topdown.png", at)
    written = [out / "report.json", out / "topdown.png"]
    if not args.no_video:
        written += render_ar_videos(stats, rooms, out, at)
    _progress(f"demo: wrote {', '.join(str(w) for w in written)}")
    if args.recording is not None and args.recording.is_file():
        rec = args.recording
        print()
        print(f"the session is recorded in {rec}; look at it with:")
        print(f"  coplanar inspect {rec}")
        # Explicit endpoints: multicast scouting does not work in every container or Wi-Fi.
        print(f"  coplanar view --room {DEMO_ROOM} --port 8080 --no-multicast --listen tcp/127.0.0.1:7450 &"
              "   # then open http://127.0.0.1:8080/")
        print(f"  coplanar replay {rec} --no-multicast --connect tcp/127.0.0.1:7450   # republished with its timing")
    return 0
