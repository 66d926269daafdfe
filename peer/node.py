"""`coplanar peer`: one AR device as a Zenoh peer — one frame's way from source to publish.

    source ─▶ tracker ─▶ plane ─▶ pose in P' ─▶ Zenoh        (this module, the frame loop)
                                   ▲ seat θ          │
              coordination thread ─┴─ avatars ◀──────┘        (peer/network.py)

The frame loop reads a frame, tracks it (`--tracker slam`: monocular SLAM with marker
scale; `--tracker groundtruth`: the dataset's groundtruth.txt, so the network can be
tested apart from SLAM quality), feeds the frame's 3-D points to the plane estimator,
publishes its camera in the shared frame P' every frame, and draws the other users'
avatars and the shared table area into its AR view. SIGUSR1 forces a new table estimate;
SIGTERM/SIGINT stop it cleanly (stats written, Zenoh session closed).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from coplanar.peer.depth_client import depth_for_render
from coplanar.peer.marker import DETECT_EVERY_CALIBRATED, DETECT_EVERY_UNCALIBRATED, PRIOR_GOOD_PX, MarkerPlane
from coplanar.peer.network import CoordinationLoop, LocalState, PeerNetwork
from coplanar.peer.plane import PlaneConfig
from coplanar.peer.render import ORACLE_LABEL, ARRenderer
from coplanar.peer.render import Avatar as RenderAvatar
from coplanar.peer.report import (
    DepthReport,
    IntrinsicsReport,
    NetworkSummary,
    PeerReport,
    PlaneChange,
    PlaneReport,
    PoseRecord,
    StageSummary,
    StatusReport,
)
from coplanar.peer.table import TableConfig, TableEstimator
from coplanar.shared.datasets import Intrinsics, open_source, read_groundtruth
from coplanar.shared.errors import UserError
from coplanar.shared.geometry import camera_in_shared, inv_se3, polygon_area, to_pq
from coplanar.shared.net import add_zenoh_arguments, config_from_args, open_session
from coplanar.shared.protocol import Pose, check_id, check_room
from coplanar.view.ar import ComposeRequest, add_view_arguments, compose_ar, open_ar_view

log = logging.getLogger("coplanar.peer")

# Pixels sampled from rendered depth for the plane (groundtruth tracker): every STRIDE-th
# pixel; until the plane locks only the central part of the image, where the table is.
DEPTH_STRIDE = 10
CENTRE_FRACTION = 0.6
MAX_DROPS_IN_ROW = 4
GIL_SWITCH_S = 0.0005
# The frame loop's stages, in order (--stats-json "stages"): what one frame costs beyond tracking.
STAGES = ("read", "track", "plane", "publish", "ar", "other")


class StageClock:
    """CPU time of the frame loop's thread (time.thread_time) and wall time per stage of each frame.

    `lap(stage)` charges the time since the previous lap to `stage`; `frame_done()` closes a frame
    (what was not charged goes to "other"). Two clock reads a lap: cheap enough to run always. The
    per-frame values are kept only with `keep` (--stats-json), like the pose records. CPU spent on
    other threads of the process (the source's prefetch, Zenoh's, the coordination thread) is not a
    stage's: `summary()` gives the whole process's CPU per frame beside them.
    """

    def __init__(self, keep: bool) -> None:
        self.keep = keep
        self.cpu: dict[str, list[float]] = {s: [] for s in STAGES}
        self.wall: dict[str, list[float]] = {s: [] for s in STAGES}
        self.frames = 0
        self._cpu_now = dict.fromkeys(STAGES, 0.0)
        self._wall_now = dict.fromkeys(STAGES, 0.0)
        self._process0 = time.process_time()
        self._process_s = 0.0
        self.start()

    def start(self) -> None:
        self._c, self._w = time.thread_time(), time.perf_counter()

    def lap(self, stage: str) -> None:
        c, w = time.thread_time(), time.perf_counter()
        self._cpu_now[stage] += c - self._c
        self._wall_now[stage] += w - self._w
        self._c, self._w = c, w

    def frame_done(self) -> None:
        self.lap("other")
        self.frames += 1
        self._process_s = time.process_time() - self._process0
        for s in STAGES:
            if self.keep:
                self.cpu[s].append(self._cpu_now[s])
                self.wall[s].append(self._wall_now[s])
            self._cpu_now[s] = self._wall_now[s] = 0.0

    def summary(self) -> dict:
        """Per stage: median, p95 and mean CPU and wall ms a frame; the process's CPU ms a frame."""
        def stats(values: list[float]) -> dict[str, float]:
            if not values:
                return {}
            a = np.asarray(values) * 1e3
            return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "mean": float(a.mean())}

        out = {"frames": self.frames, "process_cpu_ms_per_frame": 1e3 * self._process_s / max(self.frames, 1),
               "cpu_ms": {s: stats(self.cpu[s]) for s in STAGES},
               "wall_ms": {s: stats(self.wall[s]) for s in STAGES}}
        if self.keep and self.frames:
            beyond = np.sum([self.cpu[s] for s in STAGES if s != "track"], axis=0)
            out["cpu_ms"]["beyond_tracking"] = stats(list(beyond))
            out["cpu_ms"]["total"] = stats(list(np.sum([self.cpu[s] for s in STAGES], axis=0)))
            out["cpu_ms_per_frame"] = {s: [round(1e3 * v, 4) for v in self.cpu[s]] for s in STAGES}
        return out


@dataclass
class Tracked:
    """One tracked frame: state, camera in S (or None), the frame's 3-D points in S and their pixels."""

    state: str
    T_SC: np.ndarray | None
    points_S: np.ndarray
    pixels: np.ndarray


class GroundTruthTracker:
    """The dataset's true camera poses, with S = the first camera's frame (as a SLAM would start).

    The plane is still estimated from measurements: the rendered depth back-projected at
    sampled pixels, so the table frame carries a real (small) estimation error.
    """

    name = "groundtruth"
    scaled = True

    def __init__(self, root: Path, intrinsics: Intrinsics, marker: Path | None = None,
                 marker_width: float | None = None) -> None:
        gt = root / "groundtruth.txt"
        if not gt.is_file():
            raise UserError(f"--tracker groundtruth needs {gt}; use a TUM folder with ground truth or --tracker slam")
        self.t, T_WC = read_groundtruth(gt)
        self.T_WS = T_WC[0].copy()
        self.T_SC_all = np.einsum("ij,njk->nik", inv_se3(self.T_WS), T_WC)
        self.K_inv = np.linalg.inv(intrinsics.K)
        self.scale: float | None = 1.0
        self.plane_centre_only = True
        self.ready_for_plane = True
        # With --marker the table is the plane the marker lies on (found in the frames and put
        # in S through the true pose); without one the plane estimator's own rule picks it.
        self.finder = None
        if marker is not None:
            from coplanar.peer.marker import MarkerFinder
            from coplanar.peer.track import load_marker

            cal = load_marker(Path(marker), marker_width)
            self.finder = MarkerFinder(cal.image, cal.width_m, intrinsics.K, intrinsics.dist,
                                       (int(intrinsics.width), int(intrinsics.height)))
        self.plane_prior = None
        self._frames = 0

    def close(self) -> None:
        """Nothing to release: the poses are an array."""

    def status(self) -> tuple[str, str] | None:
        return None  # metric from the start: the dataset's poses are in metres

    def track(self, frame) -> Tracked:
        i = int(np.argmin(np.abs(self.t - frame.t)))
        if abs(self.t[i] - frame.t) > 0.02:
            return Tracked("lost", None, np.zeros((0, 3)), np.zeros((0, 2)))
        T_SC = self.T_SC_all[i]
        self._frames += 1
        if self.finder is not None and (self.plane_prior is None or self.plane_prior.size_px < PRIOR_GOOD_PX
                                        or self._frames % DETECT_EVERY_CALIBRATED == 0):
            s = self.finder.find(frame.image, detect=self._frames % DETECT_EVERY_UNCALIBRATED == 0)
            if s is not None and (self.plane_prior is None or self.plane_prior.improved_by(s)):
                self.plane_prior = MarkerPlane.seen(self.finder, s, T_SC, self._frames)
        if frame.depth is None:
            return Tracked("ok", T_SC, np.zeros((0, 3)), np.zeros((0, 2)))
        h, w = frame.depth.shape
        if self.plane_centre_only:
            m = (1.0 - CENTRE_FRACTION) / 2
            vs = np.arange(int(h * m), int(h * (1 - m)), DEPTH_STRIDE)
            us = np.arange(int(w * m), int(w * (1 - m)), DEPTH_STRIDE)
        else:
            vs = np.arange(DEPTH_STRIDE // 2, h, DEPTH_STRIDE)
            us = np.arange(DEPTH_STRIDE // 2, w, DEPTH_STRIDE)
        uu, vv = np.meshgrid(us, vs)
        z = frame.depth[vv, uu].astype(float).ravel()
        uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(float)
        ok = z > 0
        uv, z = uv[ok], z[ok]
        rays = (self.K_inv @ np.column_stack([uv, np.ones(len(uv))]).T).T
        pts_C = rays * z[:, None]
        pts_S = pts_C @ T_SC[:3, :3].T + T_SC[:3, 3]
        return Tracked("ok", T_SC, pts_S, uv)


class SlamTracker:
    """Monocular SLAM (peer/slam) with the paper's one-off marker scale calibration.

    The marker's part is `coplanar track`'s (`peer.calibration.MarkerScale`): the map starts
    from the marker when it is in view (metric from that frame), else it is calibrated once
    from marker views measured against the settled map; frames are counted as this peer
    tracked them (a real-time peer skips frames it has no time for).
    """

    name = "slam"

    def __init__(self, intrinsics: Intrinsics, marker: Path | None, marker_width: float | None,
                 anchor: bool = True) -> None:
        # The SLAM stack is heavy; the groundtruth tracker never loads it.
        from coplanar.peer.calibration import MarkerScale
        from coplanar.peer.slam import System
        from coplanar.peer.track import load_marker

        self.intrinsics = intrinsics
        self.system = System(intrinsics)
        self.scale: float | None = None
        self.scaled = False
        self.plane_centre_only = False
        self._frames = 0
        self.calibration = None if marker is None else MarkerScale(load_marker(Path(marker), marker_width), intrinsics,
                                                                   anchor=anchor)

    @property
    def ready_for_plane(self) -> bool:
        # A plane locked in SLAM units would be thrown away at calibration: wait for metres.
        return self.scaled or self.calibration is None

    @property
    def last_factor(self) -> float:
        """What the map's units were last multiplied by (after a "rescaled" frame)."""
        return 1.0 if self.calibration is None else self.calibration.last_factor

    @property
    def plane_prior(self):
        """The plane the marker lies on, in S (metric), once seen; the table is that plane."""
        return None if self.calibration is None else self.calibration.plane

    def status(self) -> tuple[str, str] | None:
        """(reason, sentence) while this tracker keeps the peer from being metric, else None."""
        if self.calibration is None:
            return ("no_marker", "no marker given: lengths stay in SLAM units; pass --marker and --marker-width")
        return self.calibration.status()

    def track(self, frame) -> Tracked:
        if self.calibration is None:
            res, applied = self.system.track(frame.image, frame.t), False
        else:
            res, applied = self.calibration.track(self.system, self._frames, frame.image, frame.t)
        self._frames += 1
        if self.calibration is not None and self.calibration.scale is not None:
            self.scale = self.calibration.scale  # refinements change it after the first calibration
            self.scaled = True
        if applied:
            return Tracked("rescaled", None, np.zeros((0, 3)), np.zeros((0, 2)))
        if res.state != "ok" or res.T_SC is None:
            return Tracked(res.state, None, np.zeros((0, 3)), np.zeros((0, 2)))
        pts = np.asarray(res.points_S, dtype=float).reshape(-1, 3)
        px = np.asarray(res.keypoints, dtype=float).reshape(-1, 2)
        return Tracked("ok", np.asarray(res.T_SC, dtype=float), pts, px)

    def close(self) -> None:
        self.system.close()


def plane_config_for(tracker_name: str) -> PlaneConfig:
    if tracker_name == "slam":
        # Map points are sparse and noisier than rendered depth: wider inlier band, and cells
        # linked across 15 cm, since a plain table top gives few points and the largest group of
        # cells linked across 6 cm held a fifth of the table (generalization suite, tuning
        # seeds 1000-1007: hull IoU median 0.35 → 0.78 with 5 cm cells linked by 3).
        return PlaneConfig(threshold=0.015, min_points=25, stable_estimates=4, cell=0.05, link_cells=3,
                           check_every=3)
    return PlaneConfig()


class PeerProcess:
    """The frame loop of one peer (see the module docstring); `run()` returns when the source ends."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.peer_id = check_id(args.id, "peer id")
        self.room = check_room(args.room)
        # Depth is read only where it is used: the groundtruth tracker's plane and the live AR
        # view's oracle occlusion (a depth worker replaces the latter with --depth-model).
        wants_ar = args.ar_video is not None or args.view is not None or bool(args.preview)  # --view: view/ar.py
        needs_depth = args.tracker == "groundtruth" or (wants_ar and args.depth_model is None)
        # A ground-truth peer without a marker or an AR view reads a frame's colour only for the table's
        # mosaic views (every few frames): a TUM folder's colour PNGs are decoded then, not every frame.
        now_and_then = args.tracker == "groundtruth" and args.marker is None and not wants_ar
        self.source = open_source(args.source, args.camera, with_depth=needs_depth, deferred_image=now_and_then)
        self.intrinsics = self.source.intrinsics
        root = Path(args.source)
        if args.tracker == "groundtruth":
            if not root.is_dir():
                raise UserError("--tracker groundtruth needs a TUM folder as --source (with groundtruth.txt)")
            self.tracker = GroundTruthTracker(root, self.intrinsics, args.marker, args.marker_width)
        else:
            marker = args.marker
            width = args.marker_width
            if marker is None and root.is_dir() and (root / "marker.png").is_file() and (root / "scene.json").is_file():
                # A rendered room says which marker lies on its table and how wide it is.
                marker = root / "marker.png"
                width = width or json.loads((root / "scene.json").read_text()).get("marker", {}).get("width_m")
            self.tracker = SlamTracker(self.intrinsics, marker, width)
        # The table frame: the table's rectangle (edges; in classroom mode its origin on the user's edge, so
        # the tables line up there) or the paper's.
        self.plane = TableEstimator(plane_config_for(self.tracker.name), TableConfig(
            frame=args.table_frame, anchor="front" if args.mode == "classroom" else "centre"))
        self.hull_version = 0
        self.stop_event = threading.Event()
        self.records: list[PoseRecord] = []
        self.states = {"init": 0, "ok": 0, "lost": 0}
        self.frames_done = 0
        self.frames_dropped = 0
        self.t_lock: float | None = None
        self.wall_s = 0.0
        self.renderer: ARRenderer | None = None
        self.depth = None  # DepthClient with --depth-model
        self.view = None  # view.ar.ARView with --view/--preview: the AR frames go there live
        self.reestimate = threading.Event()  # set by SIGUSR1: the user forces a new table estimate
        self.plane_history: list[PlaneChange] = []  # every (re)lock of T_SP, for scoring and offline AR views
        self._status: tuple[str | None, str | None] = (None, None)  # (reason, sentence) of the last frame
        self._local: LocalState | None = None  # the last state handed to the coordination thread
        self.clock = StageClock(keep=args.stats_json is not None)

    def run(self) -> int:
        try:
            self._run_session()
        finally:
            self.source.close()
            self.tracker.close()
        return 0

    def _run_session(self) -> None:
        args = self.args
        session = open_session(config_from_args(args))
        t_open = time.time()
        recorder = None
        try:
            net = PeerNetwork(session, self.room, self.peer_id)
            # Per-pose records are for --stats-json only: a live session of hours must not grow.
            coord = CoordinationLoop(net, args.mode, t_open=t_open, keep_avatars=args.stats_json is not None,
                                     seating=args.table_frame)
            if args.record is not None:
                recorder = _start_recorder(session, self.room, args.record, self.peer_id)
            if args.depth_model is not None:
                from coplanar.peer.depth_client import DepthClient

                self.depth = DepthClient(session, args.depth_model, peer=self.peer_id,
                                         recorder=None if recorder is None else recorder[0])
            self.view = open_ar_view(args, session, self.room, self.peer_id, self.intrinsics)
            # Never silent, not even before the first frame: the source and tracker are starting.
            self._local = LocalState(
                T_SP=None, hull_xz=np.zeros((0, 2)), hull_inliers=0, hull_rms=0.0, hull_version=0, state="init",
                fps=0.0, scaled=False, scale=None, reason="starting",
                detail=f"starting: reading {self.args.source} and starting the {self.tracker.name} tracker"[:200])
            coord.set_local(self._local)
            coord.start()
            try:
                self._loop(net, coord)
            finally:
                coord.stop()
                coord.join(timeout=2.0)
                if args.stats_json is not None:
                    self._write_stats(args.stats_json, coord)
                net.close()
        finally:
            if self.view is not None:
                self.view.close()
            if self.depth is not None:
                self.depth.close()
            if recorder is not None:
                recorder[1].undeclare()
                recorder[2].undeclare()
                recorder[0].close()
            session.close()

    # --- the frame loop --------------------------------------------------------------------
    def _frames(self, coord: CoordinationLoop):
        """Frames of the source, looped with --loop, paced at the source's fps with --realtime."""
        args = self.args
        fps = self.intrinsics.fps if self.intrinsics.fps and self.intrinsics.fps > 0 else 30.0
        period = 1.0 / fps
        wall0 = time.monotonic()
        offset = 0.0
        dropped_in_row = 0
        while True:
            first_t = None
            last_t = 0.0
            for frame in self.source.frames(self.stop_event, lambda why: self._source_idle(coord, why)):
                if first_t is None:
                    first_t = frame.t
                rel = offset + frame.t - first_t
                last_t = rel
                if self.stop_event.is_set():
                    return
                if args.realtime:
                    due = wall0 + rel
                    lag = time.monotonic() - due
                    # A live camera would have moved on: drop frames we are too late for, but
                    # never all of them (reading a frame may itself take longer than a period).
                    if lag > period and dropped_in_row < MAX_DROPS_IN_ROW:
                        self.frames_dropped += 1
                        dropped_in_row += 1
                        continue
                    dropped_in_row = 0
                    if lag < 0:
                        if self.stop_event.wait(-lag):
                            return
                yield frame
                if self.stop_event.is_set():
                    return
            if not args.loop or first_t is None:
                return
            offset = last_t + period

    def _loop(self, net: PeerNetwork, coord: CoordinationLoop) -> None:
        args = self.args
        video = None
        t_start = time.monotonic()
        seq = 0
        fps_window: list[float] = []
        clock = self.clock
        clock.start()
        try:
            for frame in self._frames(coord):
                clock.lap("read")
                t_frame = time.time()  # when the loop took the frame: the AR view's lag counts from here
                if args.frames is not None and self.frames_done >= args.frames:
                    break
                if args.duration is not None and time.monotonic() - t_start >= args.duration:
                    break
                clock.lap("other")
                tr = self.tracker.track(frame)
                clock.lap("track")
                if tr.state == "rescaled":
                    # The map changed units (calibration, or its refinement from later views): the
                    # table goes with it.
                    self.plane.rescale(self.tracker.last_factor)
                    self.hull_version += 1
                    T_SP_now = self.plane.T_SP
                    self.plane_history.append(PlaneChange(t=time.time(),
                                                          T_SP=None if T_SP_now is None else T_SP_now.tolist()))
                    tr = Tracked("init", None, np.zeros((0, 3)), np.zeros((0, 2)))
                if self.reestimate.is_set():
                    self.reestimate.clear()
                    self.plane.reset()
                    self.hull_version += 1
                    self.plane_history.append(PlaneChange(t=time.time(), T_SP=None))
                    log.warning("%s: table re-estimate forced (SIGUSR1)", self.peer_id)
                state = tr.state if tr.state in self.states else "init"
                self.states[state] += 1
                clock.lap("other")
                if state == "ok" and self.tracker.ready_for_plane:
                    upd = self.plane.update(tr.points_S, tr.T_SC[:3, 3], prior=self.tracker.plane_prior,
                                            image=lambda f=frame: f.image, K=self.intrinsics.K,
                                            dist=self.intrinsics.dist,
                                            T_SC=tr.T_SC)
                    if upd.frame_changed or upd.hull_changed:
                        self.hull_version += 1
                    if upd.frame_changed:
                        T_SP_now = self.plane.T_SP
                        self.plane_history.append(PlaneChange(t=time.time(),
                                                              T_SP=None if T_SP_now is None else T_SP_now.tolist(),
                                                              event=self.plane.last_event))
                        log.warning("%s: table %s", self.peer_id, self.plane.last_event)
                        if self.t_lock is None and T_SP_now is not None:
                            self.t_lock = time.time()
                    if self.plane.locked:
                        self.tracker.plane_centre_only = False
                clock.lap("plane")
                reason, detail = self._status_reason(state)
                if reason != self._status[0]:
                    (log.info if reason == "ok" else log.warning)("%s: %s", self.peer_id, detail)
                self._status = (reason, detail[:200])
                now_m = time.monotonic()
                fps_window = [t for t in fps_window if now_m - t < 2.0] + [now_m]
                fps = (len(fps_window) - 1) / max(fps_window[-1] - fps_window[0], 1e-6) if len(fps_window) > 1 else 0.0
                T_SP = self.plane.T_SP
                self._local = LocalState(
                    T_SP=None if T_SP is None else T_SP.copy(), hull_xz=self.plane.hull.copy(),
                    hull_inliers=self.plane.inliers, hull_rms=self.plane.rms, hull_version=self.hull_version,
                    state=state, fps=fps, scaled=bool(self.tracker.scaled), scale=self.tracker.scale,
                    reason=reason, detail=detail[:200], table=self.plane.table_kind)
                coord.set_local(self._local)
                sf = coord.shared_frame
                seq += 1
                if state == "ok" and T_SP is not None:
                    p, q = to_pq(camera_in_shared(T_SP, tr.T_SC, sf.theta))
                    wire_state = "ok"
                else:
                    p, q = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])
                    wire_state = "init" if state == "ok" else state
                t_send = time.time()
                net.put_pose(Pose(peer=self.peer_id, seq=seq, t=t_send, state=wire_state,
                                  p=tuple(float(x) for x in p), q=tuple(float(x) for x in q),
                                  scaled=bool(self.tracker.scaled), mode=args.mode, seat=sf.seat,
                                  theta=float(sf.theta)))
                self.frames_done += 1
                if args.stats_json is not None:
                    self.records.append(PoseRecord(seq=seq, t=t_send, frame=frame.index, frame_t=frame.t,
                                                   state=wire_state, seat=sf.seat, n=sf.n, theta=sf.theta,
                                                   scaled=bool(self.tracker.scaled),
                                                   T_SC=None if tr.T_SC is None else tr.T_SC.tolist()))
                clock.lap("publish")
                # The AR view. --ar-video needs every frame: composed here. The live view (only while a
                # page is open or a preview is due) is composed in a process of its own (view/ar.py), the
                # newest frame first, so that a slow compose costs it frames, never the frame loop its time.
                if args.ar_video is not None:
                    if self.renderer is None:
                        self.renderer = ARRenderer(self.intrinsics)
                    image = compose_ar(self.renderer, self._ar_request(frame, tr, coord))
                    if video is None:
                        video = _open_video(args.ar_video, frame.image.shape[1], frame.image.shape[0],
                                            self.intrinsics.fps or 30.0)
                    video.write(image)
                    if self.view is not None and self.view.wanted:
                        self.view.submit(image, t_frame)
                elif self.view is not None and self.view.wanted:
                    self.view.submit_compose(self._ar_request(frame, tr, coord), t_frame)
                clock.lap("ar")
                clock.frame_done()
        finally:
            self.wall_s = time.monotonic() - t_start
            if video is not None:
                video.release()

    def _source_idle(self, coord: CoordinationLoop, why: tuple[str, str] | None) -> None:
        """No frame is coming (a camera or stream that dropped and is being reconnected): the peer keeps
        running and its Status says why, logged once per change; the next frame's state replaces it."""
        if why is None or self._local is None:
            return
        reason, detail = why[0], why[1][:200]
        if reason != self._status[0]:
            log.warning("%s: %s", self.peer_id, detail)
        self._status = (reason, detail)
        coord.set_local(replace(self._local, state="lost", fps=0.0, reason=reason, detail=detail))

    def _status_reason(self, state: str) -> tuple[str, str]:
        """Why this peer is not (yet) metric and on its table, as (code, sentence); ("ok", …) when it is.
        The user reads the sentence in the log and other peers in its Status, once per change."""
        if state == "lost":
            return ("tracking_lost", "tracking lost: move the camera back toward where tracking last worked, "
                                     "slowly, over a textured part of the scene")
        why = self.tracker.status()
        if why is not None and why[0] != "no_marker":
            return why
        if state != "ok":
            return ("not_initialised", "starting the map: move the camera sideways a little over the table"
                    + ("" if why is None else "; " + why[1]))
        if not self.plane.locked:
            if self.plane.last_event is not None and self.plane.last_event.startswith("refused"):
                return ("no_table_plane", f"no table yet: {self.plane.last_event}")
            return ("no_table_plane", "no table plane in view: point the camera at the table top")
        if len(self.plane.hull) < 3:
            return ("table_growing", "table found: look around the table top so its outline can be measured")
        if why is not None:
            return why
        return ("ok", f"metric and on its table ({polygon_area(self.plane.hull):.2f} m² seen)")

    def _ar_request(self, frame, tr: Tracked, coord: CoordinationLoop) -> ComposeRequest:
        """What the AR view shows of this frame (house on the shared area, the others' avatars, occluded by
        real depth), taken now; view.ar.compose_ar draws it, here (--ar-video) or in the view's process."""
        T_SP = self.plane.T_SP
        if tr.T_SC is None or T_SP is None:
            return ComposeRequest(frame.image, None, None, [], None, None, None,
                                  note=f"{self.peer_id}: {'tracking' if tr.T_SC is not None else tr.state}, "
                                       "no table yet")
        now = time.time()
        avatars = [RenderAvatar(peer=a.peer, T_SC=a.T_SC, lost=a.lost(now)) for a in coord.avatars.values()]
        area = coord.intersection_in_table()
        if len(area) < 3:
            area = self.plane.hull.copy()
        scaled = bool(self.tracker.scaled)
        # The rendered rooms carry their true depth: the occlusion test's oracle (a depth worker's
        # model replaces it with --depth-model in the depth helper's pipeline).
        if self.depth is not None:
            # Sparse metric depths of this frame's points let the worker align its relative depth.
            T_CS = inv_se3(tr.T_SC)
            z = tr.points_S @ T_CS[2, :3] + T_CS[2, 3]
            ok = z > 0
            self.depth.submit(frame.index, frame.image, np.column_stack([tr.pixels[ok], z[ok]]) if scaled else None)
            depth, label = depth_for_render(self.depth.latest(), scaled=scaled)
        else:
            depth = frame.depth if scaled else None
            label = ORACLE_LABEL if depth is not None else None
        return ComposeRequest(frame.image, tr.T_SC, T_SP.copy(), avatars, area if len(area) >= 3 else None,
                              depth, label)

    # --- stats -------------------------------------------------------------------------------
    def _write_stats(self, path: Path, coord: CoordinationLoop) -> None:
        T_SP = self.plane.T_SP
        K = self.intrinsics
        PeerReport(
            id=self.peer_id, room=self.room, mode=self.args.mode, tracker=self.tracker.name,
            source=str(self.args.source),
            intrinsics=IntrinsicsReport(fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy, width=K.width, height=K.height,
                                        fps=K.fps),
            frames=self.frames_done, dropped=self.frames_dropped, states=self.states,
            source_stats=self.source.stats(),
            wall_s=self.wall_s, fps=self.frames_done / self.wall_s if self.wall_s > 0 else 0.0,
            scaled=bool(self.tracker.scaled), scale=self.tracker.scale,
            status=StatusReport(reason=self._status[0], detail=self._status[1]),
            anchored_frame=getattr(getattr(self.tracker, "calibration", None), "anchored_frame", None),
            plane=PlaneReport(
                locked=T_SP is not None, T_SP=None if T_SP is None else T_SP.tolist(),
                hull_xz=self.plane.hull.tolist(), inliers=self.plane.inliers, rms=self.plane.rms,
                estimates=self.plane.estimates, relocks=self.plane.relocks, refines=self.plane.refines,
                t_lock=self.t_lock, history=self.plane_history, frame=self.args.table_frame,
                shape=self.plane.shape),
            network=NetworkSummary.from_dict(coord.summary()),
            # CPU of the frame loop's thread per frame, by stage (StageClock), ms: median, p95, mean.
            stages=StageSummary.from_dict(self.clock.summary()),
            depth=None if self.depth is None else DepthReport.from_dict(
                {"model": self.depth.model, **asdict(self.depth.stats), "by_worker": dict(self.depth.stats.by_worker)}),
            poses=self.records,
        ).write(path)


def _open_video(path: Path, w: int, h: int, fps: float):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not video.isOpened():
        raise UserError(f"cannot write the AR video {path}; choose a writable .mp4 path")
    return video


def _start_recorder(session, room: str, path: Path, peer_id: str):
    """Record everything this peer sees in its room (wire bytes, liveliness) to MCAP; its DepthClient
    adds the depth queries it sends and the replies it gets."""
    from coplanar.shared.protocol import key_alive_all, key_room_all
    from coplanar.shared.recording import SessionWriter

    writer = SessionWriter(path, room, {"recorder": f"coplanar peer {peer_id}"})
    sub = session.declare_subscriber(
        key_room_all(room), lambda s: writer.write(str(s.key_expr), s.payload.to_bytes()))
    import zenoh

    live = session.liveliness().declare_subscriber(
        key_alive_all(room), lambda s: writer.write_liveliness(str(s.key_expr), s.kind == zenoh.SampleKind.PUT),
        history=True)
    return writer, sub, live


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", required=True, help="this peer's id (A-Z a-z 0-9 _ -, at most 64)")
    parser.add_argument("--source", required=True,
                        help="TUM RGB-D folder, image folder, video file, camera index or stream URL "
                             "(http://…/video.mjpg, rtsp://…: reconnected when it drops)")
    parser.add_argument("--camera", type=Path, help="camera intrinsics yaml (ORB-SLAM2 or OpenCV format)")
    parser.add_argument("--marker", type=Path, help="marker image for the one-off scale calibration")
    parser.add_argument("--marker-width", type=float, help="printed marker width in metres")
    parser.add_argument("--room", default="default", help="room id: peers in one room see each other")
    parser.add_argument("--tracker", choices=("slam", "groundtruth"), default="slam",
                        help="slam (default) or the dataset's groundtruth.txt (tests the network apart from SLAM)")
    parser.add_argument("--realtime", action="store_true", help="pace a file source at its fps (drop late frames)")
    parser.add_argument("--loop", action="store_true", help="restart a file source when it ends")
    parser.add_argument("--frames", type=int, help="stop after this many frames")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--ar-video", type=Path, help="write the AR view (avatars, shared area) to this .mp4")
    parser.add_argument("--depth-model", metavar="NAME",
                        help="depth worker model for the AR view's occlusion (default: the source's own depth, "
                             "if it has one)")
    parser.add_argument("--record", type=Path,
                        help="record this peer's room traffic, and its depth queries and replies, to this .mcap")
    parser.add_argument("--stats-json", type=Path, help="write timings, poses, avatars and plane to this JSON")
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    parser.add_argument("--mode", choices=("classroom", "collaboration"), default="collaboration",
                        help="classroom: everyone on one side; collaboration: seats around the table (default)")
    parser.add_argument("--table-frame", choices=("edges", "paper"), default="edges",
                        help="edges: the table frame of the table's fitted rectangle (default); paper: origin at "
                             "the plane's centroid, x toward the camera")
    add_view_arguments(parser)
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    try:
        check_id(args.id, "peer id")
        check_room(args.room)
        if args.depth_model is not None:
            check_id(args.depth_model, "depth model")
    except ValueError as exc:
        raise UserError(f"{exc}; choose another --id/--room/--depth-model") from None
    # The coordination thread must turn a pose into an avatar within about a millisecond, but a
    # thread waiting for the GIL waits up to the switch interval (5 ms by default) while the
    # frame loop runs Python code; SLAM's heavy lifting is in C and releases the GIL anyway.
    sys.setswitchinterval(GIL_SWITCH_S)
    proc = PeerProcess(args)
    _install_stop_handlers(proc.stop_event, proc.reestimate)
    return proc.run()


def _install_stop_handlers(stop: threading.Event, reestimate: threading.Event) -> None:
    def handler(signum, _frame):
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGUSR1, lambda _s, _f: reestimate.set())


