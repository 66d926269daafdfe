"""The peer's side of the depth service: one request in flight, newest frame wins.

`submit()` only stores the frame and wakes a sender thread, so the frame loop never
waits on the network. The sender encodes the newest frame, queries
`coplanar/depth/<model>` with a deadline, and publishes the reply as the latest result.
When no worker answers in time (dead, overloaded, absent) the last depth map stays the
latest, the peer keeps rendering with it, and the client says so once; it says so again
when a worker answers.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np
import zenoh

from peer.render import ORACLE_LABEL
from shared.errors import UserError
from shared.protocol import DepthError, DepthRequest, ProtocolError, check_id, decode_depth_reply, key_depth

log = logging.getLogger("coplanar.depth_client")

DEFAULT_DEADLINE_MS = 150.0
JPEG_QUALITY = 90
ORACLE_WORKER = "oracle"


@dataclass(frozen=True)
class DepthResult:
    frame: int
    depth: np.ndarray        # (h, w) float32 at the submitted image's size; metres when kind == "metric"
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

    @property
    def is_metric(self) -> bool:
        return self.kind == "metric"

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


def depth_for_render(result: DepthResult | None) -> tuple[np.ndarray | None, str]:
    """(metric depth for the occlusion test or None, label to draw): relative depth cannot occlude."""
    if result is None:
        return None, "none yet (no occlusion)"
    if not result.is_metric:
        return None, f"{result.label}: relative only, no occlusion (send map points for metric alignment)"
    return result.depth, result.label


@dataclass
class DepthClientStats:
    submitted: int = 0
    sent: int = 0
    replies: int = 0
    superseded: int = 0      # frames replaced by a newer one before they were sent
    timeouts: int = 0        # no reply before the deadline
    errors: int = 0          # DepthError replies
    rejected: int = 0        # replies that did not decode


class DepthClient:
    """Asks the depth workers on `coplanar/depth/<model>` for depth maps without blocking the caller."""

    def __init__(self, session: zenoh.Session, model: str, deadline_ms: float = DEFAULT_DEADLINE_MS, *,
                 peer: str = "peer", enc: str = "jpeg", jpeg_quality: int = JPEG_QUALITY,
                 max_side: int | None = None) -> None:
        if enc not in ("jpeg", "png"):
            raise ValueError(f"enc must be 'jpeg' or 'png', not {enc!r}")
        check_id(peer, "peer id")  # a bad id would have every request refused by the worker
        self.session = session
        self.model = model
        self.key = key_depth(model)
        self.deadline_ms = float(deadline_ms)
        self.peer = peer
        self.enc = enc
        self.jpeg_quality = int(jpeg_quality)
        self.max_side = max_side
        self.stats = DepthClientStats()
        self._cond = threading.Condition()
        self._pending: tuple[int, np.ndarray, np.ndarray | None] | None = None
        self._latest: DepthResult | None = None
        self._in_flight = False
        self._answering: bool | None = None   # None until the first outcome
        self._stop = False
        self._last_refusal_log = -1e9
        self._thread = threading.Thread(target=self._run, name=f"depth-client-{model}", daemon=True)
        self._thread.start()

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

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout=self.deadline_ms / 1e3 + 2.0)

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
            points=None if pts is None or len(pts) == 0 else tuple(map(tuple, pts.tolist())),
        )
        payload = request.encode()
        with self._cond:
            self.stats.sent += 1
        replies = self.session.get(
            self.key, payload=payload, target=zenoh.QueryTarget.BEST_MATCHING,
            # One worker answers; NONE hands its reply over at once instead of waiting for the query's end.
            consolidation=zenoh.ConsolidationMode.NONE, timeout=self.deadline_ms / 1e3,
        )
        answer = None
        worker = ""
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                answer = decode_depth_reply(reply.ok.payload.to_bytes())
            except ProtocolError as exc:
                with self._cond:
                    self.stats.rejected += 1
                log.warning("a depth worker sent a reply that does not decode (%s); ignored", exc)
                continue
            worker = str(reply.replier_id.zid) if reply.replier_id is not None else ""
            break
        if answer is None:
            self._missed(frame)
            return
        if isinstance(answer, DepthError):
            with self._cond:
                self.stats.errors += 1
            now = time.monotonic()
            if now - self._last_refusal_log >= 60.0:
                # A worker refusing every frame would otherwise log at the frame rate.
                self._last_refusal_log = now
                log.warning("depth worker refused frame %d: %s (further refusals within a minute are only counted)",
                            frame, answer.error)
            self._answered()
            return
        depth = np.frombuffer(answer.data, dtype="<f2").reshape(answer.h, answer.w).astype(np.float32)
        if depth.shape != (h0, w0):
            depth = cv2.resize(depth, (w0, h0), interpolation=cv2.INTER_LINEAR)
        fit_error = None
        if answer.kind == "metric" and points is not None and len(points):
            fit_error = _fit_error(depth, points)
        result = DepthResult(
            frame=answer.frame, depth=depth, kind=answer.kind, model=answer.model, scale=answer.scale,
            shift=answer.shift, infer_ms=answer.infer_ms, total_ms=answer.total_ms,
            rtt_ms=(time.perf_counter() - t0) * 1e3, received=time.monotonic(), worker=worker,
            fit_error=fit_error, reply_wh=(answer.w, answer.h),
        )
        with self._cond:
            self.stats.replies += 1
            self._latest = result
        self._answered()

    def _missed(self, frame: int) -> None:
        with self._cond:
            self.stats.timeouts += 1
            was = self._answering
            self._answering = False
            last = self._latest
        if was is not False:
            kept = f"keeping the depth map of frame {last.frame}" if last else "rendering without occlusion"
            log.warning("no depth worker on %s answered frame %d within %.0f ms; %s until one answers",
                        self.key, frame, self.deadline_ms, kept)

    def _answered(self) -> None:
        with self._cond:
            was = self._answering
            self._answering = True
        if was is False:
            log.info("a depth worker on %s answers again", self.key)


def _fit_error(depth: np.ndarray, points: np.ndarray) -> float | None:
    h, w = depth.shape
    u = np.round(points[:, 0]).astype(int)
    v = np.round(points[:, 1]).astype(int)
    z = points[:, 2]
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h) & np.isfinite(z) & (z > 0)
    if not ok.any():
        return None
    return float(np.median(np.abs(depth[v[ok], u[ok]] - z[ok]) / z[ok]))
