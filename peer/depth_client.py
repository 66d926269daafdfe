"""The peer's side of the depth service: one request in flight, newest frame wins.

`submit()` only stores the frame and wakes a sender thread, so the frame loop never
waits on the network. The sender encodes the newest frame, queries a depth worker and
publishes the reply as the latest result.

Which worker: the client watches the workers' liveliness tokens
`coplanar/depth/<model>/<worker>` (with history, so workers that started earlier count)
and sends each request to the next live worker in turn on its own key, starting at an
offset taken from a hash of the peer id so that peers spread over the workers. Zenoh
alone, on the shared key `coplanar/depth/<model>`, keeps one session's queries on one
worker; the shared key is used only while no worker token is known (older workers
announce none, and a client that knows a token leaves them out). A worker that timed
out or answered an error is skipped for `suspend_s` (SUSPEND_S), and returns sooner when
it answers (a late reply) or its token re-appears; a token's DELETE removes it at once
and cuts short the request waiting on it, which is then sent to the next worker unless
a newer frame is waiting. A refusal (busy, stale,
shutting down), or a deadline passed while another worker is ready, sends the request to
that one instead (cover); with no other worker ready the client waits on, as follows.

A reply due by `deadline_ms` that has not come is counted as a timeout, but the query
stays open (up to `late_ms`) and its reply is still used when it comes, counted as late;
the next frame is sent once it has. So a model slower than the deadline gives depth at a
lower rate instead of none (the worker's default --max-wait-ms is this deadline, so a
request does not also wait long in its queue). When no worker answers at all (dead,
absent, refusing) the last depth map stays the latest, the peer keeps rendering with it,
and the client says so once; it says so again when a worker answers.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import zlib
from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np
import zenoh

from coplanar.peer.render import ORACLE_LABEL
from coplanar.shared.errors import UserError
from coplanar.shared.protocol import (
    DepthError,
    DepthReply,
    DepthRequest,
    ProtocolError,
    check_id,
    decode_depth_reply,
    key_depth,
    key_depth_worker,
    key_depth_workers,
    parse_key,
)

log = logging.getLogger("coplanar.depth_client")

DEFAULT_DEADLINE_MS = 150.0
DEFAULT_LATE_MS = 2000.0
# 80, not 90: a third fewer bytes (94 -> 62 KiB for a rendered 640x480 frame) and 0.6 ms less JPEG decode on the
# worker, while the error JPEG adds to the network's 256-384 px input grows from 5.6 to 7.0 grey levels RMS
# RMS (bench/bench_depth.py's frame, after the preset's cubic resize to 256; that resize's own aliasing, against
# an area-averaged one, is 7.8).
JPEG_QUALITY = 80
ORACLE_WORKER = "oracle"
SLOW_LOG_INTERVAL_S = 60.0
# How long a worker that timed out or refused is left out of the rotation before it is tried again.
SUSPEND_S = 2.0
_ENDED = object()  # the query's end (its handler was dropped)
_STOP = object()   # close() wakes a sender waiting on a reply
_GONE = object()   # the worker the query waits on withdrew its liveliness token


@dataclass(frozen=True)
class _Miss:
    """Why a query brought no answer: "ended" (nobody replied), "gave up" (nothing even late),
    "gone" (its worker left), "cover" (past the deadline, and another worker is ready), "stopped" (close())."""
    why: str
    timed_out: bool  # the deadline passed (already counted in stats.timeouts)


@dataclass(frozen=True)
class DepthResult:
    frame: int
    depth: np.ndarray        # (h, w) float32 at the submitted image's size; see `in_model_metres`
    kind: str                # "metric" or "inverse_relative" (no alignment was possible)
    model: str
    scale: float | None
    shift: float | None
    infer_ms: float          # the worker's model time
    total_ms: float          # the worker's time from receipt to reply
    rtt_ms: float            # this client's round trip, encode to decoded reply
    received: float          # time.monotonic() when the reply was decoded
    worker: str              # zenoh id of the worker that answered
    fit_error: float | None  # median |depth − z| / z at the sparse points sent (metric replies only)
    reply_wh: tuple[int, int] = (0, 0)  # the worker's map size before resizing to the submitted frame
    late: bool = False       # the reply came after the client's deadline
    worker_id: str | None = None  # the worker asked on its own key; None when asked on the shared key
    stage_ms: dict[str, float] | None = None  # the worker's time per stage, when its reply says (PROTOCOL.md)

    @property
    def is_metric(self) -> bool:
        return self.kind == "metric"

    @property
    def in_model_metres(self) -> bool:
        """Metric depth in the model's own metres (no alignment to the points), not in the peer's SLAM units.

        PROTOCOL.md: after an alignment (`scale` set) the depth is in the units of the request's
        points; an unaligned metric model answers in metres. Oracle depth is already in SLAM units.
        """
        return self.is_metric and self.scale is None and self.worker != ORACLE_WORKER

    @property
    def label(self) -> str:
        """What this depth is, for every frame, log line and file that uses it."""
        if self.worker == ORACLE_WORKER:
            return ORACLE_LABEL
        return f"{self.model} ({self.kind}, frame {self.frame})"


def oracle_depth(frame_index: int, depth: np.ndarray | None, slam_units_per_metre: float = 1.0) -> DepthResult:
    """A rendered dataset's true depth (metres) in place of a model's, in SLAM units: labelled "oracle depth"."""
    if depth is None:
        raise UserError("this source has no true depth for --oracle-depth; use a rendered dataset "
                        "(coplanar sim writes depth/ and depth.txt) or a depth worker")
    d = np.asarray(depth, dtype=np.float32) * np.float32(slam_units_per_metre)
    return DepthResult(frame=int(frame_index), depth=d, kind="metric", model=ORACLE_LABEL, scale=None, shift=None,
                       infer_ms=0.0, total_ms=0.0, rtt_ms=0.0, received=time.monotonic(), worker=ORACLE_WORKER,
                       fit_error=None, reply_wh=(d.shape[1], d.shape[0]))


def depth_for_render(result: DepthResult | None, *, scaled: bool = False) -> tuple[np.ndarray | None, str]:
    """(depth in SLAM units for the occlusion test or None, label to draw).

    `scaled`: the peer's SLAM map is in metres (scale-calibrated). Relative depth cannot
    occlude; nor can a metric model's metres while the map is in arbitrary SLAM units.
    """
    if result is None:
        return None, "none yet (no occlusion)"
    if not result.is_metric:
        return None, f"{result.label}: relative only, no occlusion (send map points for metric alignment)"
    if result.in_model_metres and not scaled:
        return None, (f"{result.label}: in metres but this peer's map is not scale-calibrated yet, no occlusion "
                      "(calibrate on the marker, or send map points for alignment)")
    return result.depth, result.label


@dataclass
class DepthClientStats:
    submitted: int = 0
    sent: int = 0
    replies: int = 0
    superseded: int = 0      # frames replaced by a newer one before they were sent
    timeouts: int = 0        # no reply before the deadline (late or never)
    late: int = 0            # replies used although they came after the deadline
    errors: int = 0          # DepthError replies
    rejected: int = 0        # replies that did not decode
    lost: int = 0            # requests cut short because their worker left
    resent: int = 0          # requests sent again to another worker (their worker left or was too slow)
    # Replies per worker id; "" counts replies to the shared key (no worker token known).
    by_worker: Counter = field(default_factory=Counter)


class DepthClient:
    """Asks the depth workers of `model` for depth maps, in turn, without blocking the caller."""

    def __init__(self, session: zenoh.Session, model: str, deadline_ms: float = DEFAULT_DEADLINE_MS, *,
                 peer: str = "peer", enc: str = "jpeg", jpeg_quality: int = JPEG_QUALITY,
                 max_side: int | None = None, late_ms: float = DEFAULT_LATE_MS,
                 suspend_s: float = SUSPEND_S, recorder=None) -> None:
        if enc not in ("jpeg", "png"):
            raise ValueError(f"enc must be 'jpeg' or 'png', not {enc!r}")
        check_id(peer, "peer id")  # a bad id would have every request refused by the worker
        self.session = session
        self.model = model
        self.key = key_depth(model)
        self.deadline_ms = float(deadline_ms)
        # How long a reply is still waited for (and used) after the deadline.
        self.late_ms = max(float(late_ms), self.deadline_ms)
        self.peer = peer
        self.suspend_s = float(suspend_s)
        self.enc = enc
        self.jpeg_quality = int(jpeg_quality)
        self.max_side = max_side
        self.stats = DepthClientStats()
        # A shared.recording.SessionWriter (`coplanar peer --record`): queries and their replies are
        # seen only by the querier and the worker, so the querier records them. Writes only queue.
        self.recorder = recorder
        self._cond = threading.Condition()
        self._pending: tuple[int, np.ndarray, np.ndarray | None] | None = None
        self._latest: DepthResult | None = None
        self._in_flight = False
        self._answering: bool | None = None   # None until the first outcome
        self._stop = False
        self._last_refusal_log = -1e9
        self._last_slow_log = -1e9
        self._replies: queue.Queue | None = None  # the in-flight query's replies
        self._target: str | None = None           # the worker the in-flight query waits on
        # Worker bookkeeping under self._cond: the liveliness callback records token changes, the
        # sender thread reads them when it picks a worker.
        self._live: set[str] = set()
        self._suspended: dict[str, float] = {}    # worker id -> time.monotonic() when left out
        self._last_worker: str | None = None
        self._offset = zlib.crc32(peer.encode())
        self._thread = threading.Thread(target=self._run, name=f"depth-client-{model}", daemon=True)
        self._thread.start()
        self._tokens = session.liveliness().declare_subscriber(key_depth_workers(model), self._on_token,
                                                               history=True)

    # ------------------------------------------------------------------ caller side (frame loop)

    def submit(self, frame_index: int, image_bgr: np.ndarray, points_uvz=None) -> None:
        """Offer a frame; replaces any frame not sent yet. Returns at once."""
        pts = None if points_uvz is None else np.asarray(points_uvz, dtype=np.float64).reshape(-1, 3)
        with self._cond:
            if self._pending is not None:
                self.stats.superseded += 1
            self.stats.submitted += 1
            # The caller may reuse its buffer for the next frame.
            self._pending = (int(frame_index), np.array(image_bgr, copy=True), pts)
            self._cond.notify()

    def latest(self) -> DepthResult | None:
        """The newest depth map received so far (possibly old: compare `.frame` / `.received`)."""
        with self._cond:
            return self._latest

    @property
    def answering(self) -> bool | None:
        """True while workers answer, False after a miss, None before the first request finished."""
        with self._cond:
            return self._answering

    @property
    def busy(self) -> bool:
        with self._cond:
            return self._in_flight or self._pending is not None

    @property
    def workers(self) -> list[str]:
        """The ids of the workers whose liveliness tokens are up, sorted."""
        with self._cond:
            return sorted(self._live)

    def close(self) -> None:
        try:
            self._tokens.undeclare()
        except Exception as exc:  # the session may already be closed
            log.debug("undeclare failed: %s", exc)
        with self._cond:
            self._stop = True
            self._cond.notify()
            if self._replies is not None:
                self._replies.put(_STOP)
        self._thread.join(timeout=5.0)

    def __enter__(self) -> DepthClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ sender thread

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                frame, image, points = self._pending
                self._pending = None
                self._in_flight = True
            try:
                self._request(frame, image, points)
            except Exception:  # a bug here must not kill the thread the peer's occlusion depends on
                log.exception("depth request for frame %d failed", frame)
            finally:
                with self._cond:
                    self._in_flight = False

    def _request(self, frame: int, image: np.ndarray, points: np.ndarray | None) -> None:
        t0 = time.perf_counter()
        h0, w0 = image.shape[:2]
        send, pts = image, points
        if self.max_side is not None and max(h0, w0) > self.max_side:
            f = self.max_side / max(h0, w0)
            send = cv2.resize(image, (max(1, round(w0 * f)), max(1, round(h0 * f))), interpolation=cv2.INTER_AREA)
            if pts is not None:
                pts = pts.copy()
                pts[:, :2] *= (send.shape[1] / w0, send.shape[0] / h0)
        if self.enc == "jpeg":
            ok, buf = cv2.imencode(".jpg", send, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        else:
            ok, buf = cv2.imencode(".png", send)
        if not ok:
            raise ValueError(f"could not encode frame {frame} as {self.enc}")
        request = DepthRequest(
            peer=self.peer, frame=frame, t=time.time(), enc=self.enc, img=buf.tobytes(),
            points=None if pts is None or len(pts) == 0 else pts,  # the array encodes as the tuples would
        )
        payload = request.encode()
        tried: list[str] = []
        deadline = t0 + self.deadline_ms / 1e3  # the first try's deadline counts the encoding too
        worker = self._pick(tried, probe=True)
        while True:
            if worker is not None:
                tried.append(worker)
                self._last_worker = worker
            outcome = self._ask(worker, payload, deadline, tried)
            refused = not isinstance(outcome, _Miss) and isinstance(outcome[0], DepthError)
            if refused:
                with self._cond:
                    self.stats.errors += 1
                self._suspend(worker)
            elif not isinstance(outcome, _Miss):
                break
            elif outcome.why == "stopped":
                return  # close(): no loss to report
            with self._cond:
                self.stats.lost += int(not refused and outcome.why == "gone")
                superseded = self._pending is not None or self._stop
            if refused:
                # Busy, stale or shutting down: a ready worker gets the frame; none ready, the refusal stands.
                retry = None if worker is None or superseded else self._pick(tried, probe=False)
                if retry is None:
                    break
            else:
                retry = None if worker is None or outcome.why == "gave up" else self._pick(tried, probe=True)
                if retry is None:
                    if not superseded or outcome.why != "gone":
                        self._missed(frame, counted=outcome.timed_out)
                    return
                if superseded:
                    return  # a newer frame is waiting: that one goes next, to the next worker
            with self._cond:
                self.stats.resent += 1
            worker = retry
            deadline = time.perf_counter() + self.deadline_ms / 1e3
        answer, zid, late = outcome
        if isinstance(answer, DepthError):
            now = time.monotonic()
            if now - self._last_refusal_log >= 60.0:
                # A worker refusing every frame would otherwise log at the frame rate.
                self._last_refusal_log = now
                log.warning("depth worker refused frame %d: %s (further refusals within a minute are only counted)",
                            frame, answer.error)
            self._answered()
            return
        depth = reply_depth(answer)
        if depth.shape != (h0, w0):
            # Nearest, as the renderer does: blending across a depth edge would invent depths in between
            # (a halo of wrong occlusion around every foreground object).
            depth = cv2.resize(depth, (w0, h0), interpolation=cv2.INTER_NEAREST)
        fit_error = None
        if answer.kind == "metric" and points is not None and len(points):
            fit_error = _fit_error(depth, points)
        result = DepthResult(
            frame=answer.frame, depth=depth, kind=answer.kind, model=answer.model, scale=answer.scale,
            shift=answer.shift, infer_ms=answer.infer_ms, total_ms=answer.total_ms,
            rtt_ms=(time.perf_counter() - t0) * 1e3, received=time.monotonic(), worker=zid,
            fit_error=fit_error, reply_wh=(answer.w, answer.h), late=late, worker_id=worker,
            stage_ms=answer.stage_ms,
        )
        with self._cond:
            self.stats.replies += 1
            self.stats.late += int(late)
            self.stats.by_worker[worker or ""] += 1
            self._latest = result
        if late:
            self._slow(result)
        self._answered()

    def _ask(self, worker: str | None, payload: bytes, deadline: float, tried: list[str]):
        """One query: (decoded reply, worker zid, late) or a _Miss."""
        key = self.key if worker is None else key_depth_worker(self.model, worker)
        replies: queue.Queue = queue.Queue()
        with self._cond:
            if self._stop:
                return _Miss("stopped", False)
            self.stats.sent += 1
            self._replies = replies
            self._target = worker
        if self.recorder is not None:
            self.recorder.write_depth_request(self.key, payload)
        try:
            self.session.get(
                key, zenoh.handlers.Callback(replies.put, lambda: replies.put(_ENDED)), payload=payload,
                target=zenoh.QueryTarget.BEST_MATCHING,
                # One worker answers; NONE hands its reply over at once instead of waiting for the query's end.
                consolidation=zenoh.ConsolidationMode.NONE, timeout=self.late_ms / 1e3,
            )
            outcome = self._await_reply(replies, worker, deadline, tried)
        finally:
            with self._cond:
                self._replies = None
                self._target = None
        if isinstance(outcome, _Miss):
            if outcome.why != "gone":
                self._suspend(worker)
        else:
            self._unsuspend(worker)  # it answered (an error reply suspends it again)
        return outcome

    def _await_reply(self, replies: queue.Queue, worker: str | None, deadline: float, tried: list[str]):
        """(decoded reply, worker zid, whether it came after the deadline), or why there is none."""
        give_up = deadline + (self.late_ms - self.deadline_ms) / 1e3
        late = False
        while True:
            try:
                item = replies.get(timeout=max(0.0, (give_up if late else deadline) - time.perf_counter()))
            except queue.Empty:
                if late:
                    return _Miss("gave up", True)
                with self._cond:
                    self.stats.timeouts += 1
                if worker is not None:
                    self._suspend(worker)
                    if self._pick(tried, probe=False) is not None:
                        return _Miss("cover", True)  # another worker is ready: ask it, not wait on this one
                late = True
                continue
            if item is _GONE:
                return _Miss("gone", late)
            if item is _STOP:
                return _Miss("stopped", late)
            if item is _ENDED:
                return _Miss("ended", late)
            if item.ok is None:
                continue
            data = item.ok.payload.to_bytes()
            if self.recorder is not None:
                self.recorder.write_depth_reply(self.key, data)
            try:
                answer = decode_depth_reply(data)
            except ProtocolError as exc:
                with self._cond:
                    self.stats.rejected += 1
                log.warning("a depth worker sent a reply that does not decode (%s); ignored", exc)
                continue
            return answer, str(item.replier_id.zid) if item.replier_id is not None else "", late

    # ------------------------------------------------------------------ worker choice

    def _on_token(self, sample: zenoh.Sample) -> None:
        # Zenoh's thread: parse the key, record the change, wake a sender waiting on a worker that left.
        try:
            worker = parse_key(str(sample.key_expr)).worker
        except ProtocolError:
            return
        if worker is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            (self._live.add if alive else self._live.discard)(worker)
            # A token that (re)appears is a worker (re)started: it gets its turn at once.
            self._suspended.pop(worker, None)
            if not alive and self._target == worker and self._replies is not None:
                self._replies.put(_GONE)
        log.debug("depth worker %s on %s %s", worker, self.key, "is alive" if alive else "left")

    def _pick(self, exclude: list[str], *, probe: bool) -> str | None:
        """The next live worker in turn, not in `exclude` and not left out; None: no such worker.

        probe: when every candidate is left out, take the one left out longest ago rather than none.
        """
        now = time.monotonic()
        with self._cond:
            candidates = sorted(w for w in self._live if w not in exclude)
            suspended = {w: self._suspended[w] for w in candidates if w in self._suspended}
        if not candidates:
            return None
        ready = [w for w in candidates if w not in suspended or now - suspended[w] >= self.suspend_s]
        if not ready:
            return min(candidates, key=suspended.__getitem__) if probe else None
        if self._last_worker is None:
            return ready[self._offset % len(ready)]
        # The first after the last one asked, in id order: a fair turn however workers come and go.
        return next((w for w in ready if w > self._last_worker), ready[0])

    def _suspend(self, worker: str | None) -> None:
        if worker is not None:
            with self._cond:
                self._suspended[worker] = time.monotonic()

    def _unsuspend(self, worker: str | None) -> None:
        if worker is not None:
            with self._cond:
                self._suspended.pop(worker, None)

    def _slow(self, result: DepthResult) -> None:
        now = time.monotonic()
        if now - self._last_slow_log >= SLOW_LOG_INTERVAL_S:
            self._last_slow_log = now
            log.warning("depth from %s arrives after the %.0f ms deadline (%.0f ms for frame %d); using each "
                        "reply when it comes, at a lower depth rate (logged at most once a minute)",
                        self.key, self.deadline_ms, result.rtt_ms, result.frame)

    def _missed(self, frame: int, counted: bool) -> None:
        with self._cond:
            if not counted:  # the deadline had not passed yet: the query ended with nothing
                self.stats.timeouts += 1
            was = self._answering
            self._answering = False
            last = self._latest
        if was is not False:
            kept = f"keeping the depth map of frame {last.frame}" if last else "rendering without occlusion"
            log.warning("no depth worker on %s answered frame %d; %s until one answers", self.key, frame, kept)

    def _answered(self) -> None:
        with self._cond:
            was = self._answering
            self._answering = True
        if was is False:
            log.info("a depth worker on %s answers again", self.key)


def reply_depth(answer: DepthReply) -> np.ndarray:
    """The reply's f16 data as an (h, w) float32 map, read in place (no copy before the conversion)."""
    half = np.frombuffer(answer.data, dtype="<f2").reshape(answer.h, answer.w)
    # OpenCV's vectorised conversion is ten times numpy's astype here (0.06 vs 0.6 ms at 640x480).
    return cv2.multiply(half, 1.0, dtype=cv2.CV_32F) if half.dtype.isnative else half.astype(np.float32)


def _fit_error(depth: np.ndarray, points: np.ndarray) -> float | None:
    h, w = depth.shape
    u = np.round(points[:, 0]).astype(int)
    v = np.round(points[:, 1]).astype(int)
    z = points[:, 2]
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h) & np.isfinite(z) & (z > 0)
    if not ok.any():
        return None
    return float(np.median(np.abs(depth[v[ok], u[ok]] - z[ok]) / z[ok]))
