"""The peer's frame loop: one frame's way from source to publish, and what it measured.

    source ─▶ tracker ─▶ plane ─▶ pose in P' ─▶ Zenoh        (FrameLoop.run)
                                   ▲ seat θ          │
              coordination thread ─┴─ avatars ◀──────┘        (peer/network.py)

Per frame: track it (peer/trackers.py), feed its 3-D points to the table estimator while the
tracker is metric, hand the plane and tracking state to the coordination thread, publish the
camera in the shared frame P', and draw the AR view (the other users' avatars and the shared
table area) for --ar-video or the live view. `report()` gives everything measured as a
PeerReport (--stats-json). Everything it uses is opened and closed by its caller (node.py).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np

from coplanar.peer.config import PeerConfig
from coplanar.peer.depth_client import depth_for_render
from coplanar.peer.network import CoordinationLoop, LocalState, PeerNetwork
from coplanar.peer.render import ORACLE_LABEL, ARRenderer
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
from coplanar.peer.trackers import Tracked, Tracker, TrackState
from coplanar.shared.errors import UserError
from coplanar.shared.geometry import camera_in_shared, inv_se3, polygon_area, to_pq
from coplanar.shared.protocol import Pose
from coplanar.view.ar import ComposeRequest, compose_ar

log = logging.getLogger("coplanar.peer")

MAX_DROPS_IN_ROW = 4
# The frame loop's stages, in order (--stats-json "stages"): what one frame costs beyond tracking.
STAGES = ("read", "track", "plane", "publish", "ar", "other")


class StageClock:
    """CPU time of the frame loop's thread (time.thread_time) and wall time per stage of each frame.

    `lap(stage)` charges the time since the previous lap to `stage`; `frame_done()` closes a frame
    (what was not charged goes to "other"). Two clock reads a lap: cheap enough to run always. The
    per-frame values are kept only with `keep` (--stats-json), like the pose records. CPU spent on
    other threads of the process (the source's prefetch, Zenoh's, the coordination thread) is not a
    stage's, except a stage's own helper's that it reports (`lap`'s `other_threads_cpu`: the ORB
    extractor's worker for "track"): `summary()` gives the whole process's CPU per frame beside them.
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

    def lap(self, stage: str, other_threads_cpu: float = 0.0) -> None:
        """`other_threads_cpu`: seconds the stage also spent on threads of its own (the tracker's)."""
        c, w = time.thread_time(), time.perf_counter()
        self._cpu_now[stage] += c - self._c + other_threads_cpu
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

    def summary(self) -> StageSummary:
        """Per stage: median, p95 and mean CPU and wall ms a frame; the process's CPU ms a frame."""
        def stats(values: list[float]) -> dict[str, float]:
            if not values:
                return {}
            a = np.asarray(values) * 1e3
            return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "mean": float(a.mean())}

        out = StageSummary(frames=self.frames, process_cpu_ms_per_frame=1e3 * self._process_s / max(self.frames, 1),
                           cpu_ms={s: stats(self.cpu[s]) for s in STAGES},
                           wall_ms={s: stats(self.wall[s]) for s in STAGES})
        if self.keep and self.frames:
            beyond = np.sum([self.cpu[s] for s in STAGES if s != "track"], axis=0)
            out.cpu_ms["beyond_tracking"] = stats(list(beyond))
            out.cpu_ms["total"] = stats(list(np.sum([self.cpu[s] for s in STAGES], axis=0)))
            out.cpu_ms_per_frame = {s: [round(1e3 * v, 4) for v in self.cpu[s]] for s in STAGES}
        return out


class FrameLoop:
    """The frame loop of one peer (see the module docstring); `run()` returns when the source ends,
    at --frames or --duration, or when `stop` is set. `reestimate` (SIGUSR1) forces a new table."""

    def __init__(self, config: PeerConfig, source, tracker: Tracker, coord: CoordinationLoop, net: PeerNetwork, *,
                 depth=None, view=None, stop: threading.Event | None = None,
                 reestimate: threading.Event | None = None) -> None:
        self.config = config
        self.peer_id = config.peer_id
        self.source = source
        self.intrinsics = source.intrinsics
        self.tracker = tracker
        self.coord = coord
        self.net = net
        self.depth = depth  # DepthClient with --depth-model
        self.view = view  # view.ar.ARView with --view/--preview: the AR frames go there live
        self.stop_event = stop or threading.Event()
        self.reestimate = reestimate or threading.Event()
        # The table frame: the table's rectangle (edges; in classroom mode its origin on the user's edge, so
        # the tables line up there) or the paper's.
        self.plane = TableEstimator(tracker.plane_config, TableConfig(
            frame=config.table_frame, anchor="front" if config.mode == "classroom" else "centre"))
        tracker.on_rescale(self._rescaled)
        self.records: list[PoseRecord] = []
        self.states = {s.value: 0 for s in TrackState}
        self.frames_done = 0
        self.frames_dropped = 0
        self.t_lock: float | None = None
        self.wall_s = 0.0
        self.renderer: ARRenderer | None = None
        self.plane_history: list[PlaneChange] = []  # every (re)lock of T_SP, for scoring and offline AR views
        self._status: tuple[str | None, str | None] = (None, None)  # (reason, sentence) of the last frame
        self.clock = StageClock(keep=config.keep_records)
        # Never silent, not even before the first frame: the source and tracker are starting.
        self._local = LocalState(
            T_SP=None, hull_xz=np.zeros((0, 2)), hull_inliers=0, hull_rms=0.0, hull_version=self.plane.hull_version,
            frame_version=self.plane.frame_version, state=TrackState.INIT.value, fps=0.0, scaled=False, scale=None,
            reason="starting",
            detail=f"starting: reading {config.source} and starting the {tracker.name} tracker"[:200])
        coord.set_local(self._local)

    # --- the tracker's and the user's changes to the table ------------------------------------
    def _rescaled(self, factor: float) -> None:
        """The map changed units (calibration, or its refinement from later views): the table goes with it."""
        self.plane.rescale(factor)
        T_SP = self.plane.T_SP
        self.plane_history.append(PlaneChange(t=time.time(), T_SP=None if T_SP is None else T_SP.tolist()))

    def _reestimate(self) -> None:
        self.plane.reset()
        self.plane_history.append(PlaneChange(t=time.time(), T_SP=None))
        log.warning("%s: table re-estimate forced (SIGUSR1)", self.peer_id)

    # --- the frames ------------------------------------------------------------------------
    def _frames(self):
        """Frames of the source, looped with --loop, paced at the source's fps with --realtime."""
        cfg = self.config
        fps = self.intrinsics.fps if self.intrinsics.fps and self.intrinsics.fps > 0 else 30.0
        period = 1.0 / fps
        wall0 = time.monotonic()
        offset = 0.0
        dropped_in_row = 0
        while True:
            first_t = None
            last_t = 0.0
            for frame in self.source.frames(self.stop_event, self._source_idle):
                if first_t is None:
                    first_t = frame.t
                rel = offset + frame.t - first_t
                last_t = rel
                if self.stop_event.is_set():
                    return
                if cfg.realtime:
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
            if not cfg.loop or first_t is None:
                return
            offset = last_t + period

    def run(self) -> None:
        cfg = self.config
        coord = self.coord
        video = None
        t_start = time.monotonic()
        seq = 0
        fps_window: list[float] = []
        clock = self.clock
        clock.start()
        try:
            for frame in self._frames():
                clock.lap("read")
                t_frame = time.time()  # when the loop took the frame: the AR view's lag counts from here
                if cfg.frames is not None and self.frames_done >= cfg.frames:
                    break
                if cfg.duration is not None and time.monotonic() - t_start >= cfg.duration:
                    break
                clock.lap("other")
                tr = self.tracker.track(frame)  # a rescale of the map reaches the table through _rescaled
                clock.lap("track", tr.helper_cpu_s)
                if self.reestimate.is_set():
                    self.reestimate.clear()
                    self._reestimate()
                state = tr.state
                self.states[state.value] += 1
                clock.lap("other")
                if state is TrackState.OK and self.tracker.ready_for_plane:
                    upd = self.plane.update(tr.points_S, tr.T_SC[:3, 3], prior=self.tracker.plane_prior,
                                            image=lambda f=frame: f.image, K=self.intrinsics.K,
                                            dist=self.intrinsics.dist, T_SC=tr.T_SC)
                    if upd.frame_changed:
                        T_SP_now = self.plane.T_SP
                        self.plane_history.append(PlaneChange(
                            t=time.time(), T_SP=None if T_SP_now is None else T_SP_now.tolist(),
                            event=self.plane.last_event))
                        log.warning("%s: table %s", self.peer_id, self.plane.last_event)
                        if self.t_lock is None and T_SP_now is not None:
                            self.t_lock = time.time()
                    if self.plane.locked:
                        self.tracker.table_locked()
                clock.lap("plane")
                reason, detail = self._status_reason(state)
                if reason != self._status[0]:
                    (log.info if reason == "ok" else log.warning)("%s: %s", self.peer_id, detail)
                self._status = (reason, detail[:200])
                now_m = time.monotonic()
                fps_window = [t for t in fps_window if now_m - t < 2.0] + [now_m]
                fps = (len(fps_window) - 1) / max(fps_window[-1] - fps_window[0], 1e-6) if len(fps_window) > 1 else 0.0
                T_SP = self.plane.T_SP
                scaled = bool(self.tracker.scaled)
                self._local = LocalState(
                    T_SP=None if T_SP is None else T_SP.copy(), hull_xz=self.plane.hull.copy(),
                    hull_inliers=self.plane.inliers, hull_rms=self.plane.rms, hull_version=self.plane.hull_version,
                    frame_version=self.plane.frame_version, state=state.value, fps=fps, scaled=scaled,
                    scale=self.tracker.scale, reason=reason, detail=detail[:200], table=self.plane.table_kind)
                coord.set_local(self._local)
                sf = coord.shared_frame
                seq += 1
                if state is TrackState.OK and T_SP is not None:
                    p, q = to_pq(camera_in_shared(T_SP, tr.T_SC, sf.theta))
                    wire_state = TrackState.OK.value
                else:
                    p, q = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])
                    wire_state = TrackState.INIT.value if state is TrackState.OK else state.value
                t_send = time.time()
                self.net.put_pose(Pose(peer=self.peer_id, seq=seq, t=t_send, state=wire_state,
                                       p=tuple(float(x) for x in p), q=tuple(float(x) for x in q),
                                       scaled=scaled, mode=cfg.mode, seat=sf.seat, theta=float(sf.theta)))
                self.frames_done += 1
                if cfg.keep_records:
                    self.records.append(PoseRecord(seq=seq, t=t_send, frame=frame.index, frame_t=frame.t,
                                                   state=wire_state, seat=sf.seat, n=sf.n, theta=sf.theta,
                                                   scaled=scaled, T_SC=None if tr.T_SC is None else tr.T_SC.tolist()))
                clock.lap("publish")
                # The AR view. --ar-video needs every frame: composed here. The live view (only while a
                # page is open or a preview is due) is composed in a process of its own (view/ar.py), the
                # newest frame first, so that a slow compose costs it frames, never the frame loop its time.
                if cfg.ar_video is not None:
                    if self.renderer is None:
                        self.renderer = ARRenderer(self.intrinsics)
                    image = compose_ar(self.renderer, self._ar_request(frame, tr))
                    if video is None:
                        video = _open_video(cfg.ar_video, frame.image.shape[1], frame.image.shape[0],
                                            self.intrinsics.fps or 30.0)
                    video.write(image)
                    if self.view is not None and self.view.wanted:
                        self.view.submit(image, t_frame)
                elif self.view is not None and self.view.wanted:
                    self.view.submit_compose(self._ar_request(frame, tr), t_frame)
                clock.lap("ar")
                clock.frame_done()
        finally:
            self.wall_s = time.monotonic() - t_start
            if video is not None:
                video.release()

    def _source_idle(self, why: tuple[str, str] | None) -> None:
        """No frame is coming (a camera or stream that dropped and is being reconnected): the peer keeps
        running and its Status says why, logged once per change; the next frame's state replaces it."""
        if why is None:
            return
        reason, detail = why[0], why[1][:200]
        if reason != self._status[0]:
            log.warning("%s: %s", self.peer_id, detail)
        self._status = (reason, detail)
        self.coord.set_local(replace(self._local, state=TrackState.LOST.value, fps=0.0, reason=reason,
                                     detail=detail))

    def _status_reason(self, state: TrackState) -> tuple[str, str]:
        """Why this peer is not (yet) metric and on its table, as (code, sentence); ("ok", …) when it is.
        The user reads the sentence in the log and other peers in its Status, once per change."""
        if state is TrackState.LOST:
            return ("tracking_lost", "tracking lost: move the camera back toward where tracking last worked, "
                                     "slowly, over a textured part of the scene")
        why = self.tracker.status()
        if why is not None and why[0] != "no_marker":
            return why
        if state is not TrackState.OK:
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

    def _ar_request(self, frame, tr: Tracked) -> ComposeRequest:
        """What the AR view shows of this frame (house on the shared area, the others' avatars, occluded by
        real depth), taken now; view.ar.compose_ar draws it, here (--ar-video) or in the view's process."""
        T_SP = self.plane.T_SP
        if tr.T_SC is None or T_SP is None:
            return ComposeRequest(frame.image, None, None, [], None, None, None,
                                  note=f"{self.peer_id}: {'tracking' if tr.T_SC is not None else tr.state.value}, "
                                       "no table yet")
        now = time.time()
        avatars = list(self.coord.avatars.values())
        lost = frozenset(a.peer for a in avatars if a.lost(now))
        area = self.coord.intersection_in_table()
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
                              depth, label, lost=lost)

    # --- what it measured --------------------------------------------------------------------
    def report(self, network: dict) -> PeerReport:
        """Everything measured (--stats-json), with the coordination loop's `network` summary."""
        cfg = self.config
        T_SP = self.plane.T_SP
        K = self.intrinsics
        return PeerReport(
            id=self.peer_id, room=cfg.room, mode=cfg.mode, tracker=self.tracker.name, source=cfg.source,
            intrinsics=IntrinsicsReport(fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy, width=K.width, height=K.height,
                                        fps=K.fps),
            frames=self.frames_done, dropped=self.frames_dropped, states=self.states,
            source_stats=self.source.stats(),
            wall_s=self.wall_s, fps=self.frames_done / self.wall_s if self.wall_s > 0 else 0.0,
            scaled=bool(self.tracker.scaled), scale=self.tracker.scale,
            status=StatusReport(reason=self._status[0], detail=self._status[1]),
            anchored_frame=self.tracker.anchored_frame,
            plane=PlaneReport(
                locked=T_SP is not None, T_SP=None if T_SP is None else T_SP.tolist(),
                hull_xz=self.plane.hull.tolist(), inliers=self.plane.inliers, rms=self.plane.rms,
                estimates=self.plane.estimates, relocks=self.plane.relocks, refines=self.plane.refines,
                t_lock=self.t_lock, history=self.plane_history, frame=cfg.table_frame, shape=self.plane.shape),
            network=NetworkSummary.from_dict(network),
            # CPU of the frame loop's thread per frame, by stage (StageClock), ms: median, p95, mean.
            stages=self.clock.summary(),
            depth=None if self.depth is None else DepthReport.from_dict(
                {"model": self.depth.model, **asdict(self.depth.stats), "by_worker": dict(self.depth.stats.by_worker)}),
            poses=self.records,
        )


def _open_video(path: Path, w: int, h: int, fps: float):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not video.isOpened():
        raise UserError(f"cannot write the AR video {path}; choose a writable .mp4 path")
    return video
