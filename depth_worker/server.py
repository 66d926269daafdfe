"""The depth worker's queryable: DepthRequest in, DepthReply (or DepthError) out.

The Zenoh callback only checks the payload's size and hands the query and its raw bytes
to a bounded queue (decoding a request's points, even by numpy, is not Zenoh's thread's
work); one serving thread decodes the request and the image, runs
the model, aligns to metric and replies. A malformed, oversized or undecodable request gets a `DepthError` reply and
is counted; nothing a client sends stops the worker.

Several workers may serve one model. Each declares two queryables, both `complete`: the
shared `coplanar/depth/<model>` (a BEST_MATCHING query there reaches exactly one worker,
but Zenoh keeps routing one client's queries to the same one) and its own
`coplanar/depth/<model>/<worker>`, announced by a liveliness token on that key. Clients
that watch the tokens pick a worker per request and so spread the load themselves
(peer/depth_client.py); older clients still use the shared key.
"""

from __future__ import annotations

import itertools
import logging
import os
import queue
import re
import socket
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import cv2
import numpy as np
import zenoh

from coplanar.depth_worker import MAX_WAIT_MS
from coplanar.depth_worker.align import (
    Alignment,
    AlignmentError,
    clamp_disparity,
    disparity,
    fit_depth_scale,
    fit_inverse_depth,
    scale_depth,
)
from coplanar.depth_worker.images import ImageRefused, decode_image
from coplanar.depth_worker.model import DepthModel
from coplanar.depth_worker.presets import INVERSE_RELATIVE, METRIC
from coplanar.shared.protocol import (
    MAX_BYTES,
    DepthError,
    DepthReply,
    DepthRequest,
    ProtocolError,
    check_worker_id,
    key_depth,
    key_depth_worker,
)

log = logging.getLogger("coplanar.depth_worker")

QUEUE_SIZE = 16
WARN_INTERVAL_S = 60.0
# A served request's way, in order: queue wait, DepthRequest decode, the pipeline's stages, handing the
# reply to Zenoh; `total` is receipt to reply handed over.
STAGES = ("wait", "request", "decode", "preprocess", "infer", "postprocess", "align", "encode", "reply", "total")


_DEFAULT_IDS = itertools.count()


def default_worker_id(index: int = 0) -> str:
    """`<host>-<pid>` (then `-<index>` for a process's further servers): unique, readable, within the id rule."""
    suffix = f"{os.getpid()}" + (f"-{index}" if index else "")
    host = re.sub(r"[^A-Za-z0-9_-]+", "-", socket.gethostname()).strip("-")[:63 - len(suffix)] or "worker"
    return f"{host}-{suffix}"


def f16_bytes(depth: np.ndarray, out: np.ndarray | None = None, *, reciprocal: bool = False) -> bytes:
    """The reply's `data`: little-endian IEEE half floats, row-major; of 1/depth with `reciprocal`.

    OpenCV's vectorised conversion takes 0.13 ms at 640x480 where numpy's astype takes 1.2 ms,
    and rounds the same way to the bit, inf and NaN included; its reciprocal into half floats
    is numpy's float32 reciprocal rounded to half, to the bit, in the same one pass
    (tests/test_depth_worker.py). `out`: a float16 array of depth's shape to convert into.
    """
    src = np.ascontiguousarray(depth, dtype=np.float32)
    if reciprocal:
        half = cv2.divide(1.0, src, dst=out, dtype=cv2.CV_16F)
    else:
        half = cv2.multiply(src, 1.0, dst=out, dtype=cv2.CV_16F)
    return (half if sys.byteorder == "little" else half.byteswap()).tobytes()


@dataclass
class _Job:
    query: zenoh.Query
    received: float
    data: bytes | None      # the raw DepthRequest, decoded on the serving thread
    error: str | None       # why it is refused before decoding
    reply_key: zenoh.KeyExpr  # the key of the queryable that answers it


@dataclass
class ServerStats:
    replies: int = 0
    errors: Counter = field(default_factory=Counter)  # reason -> count
    # Queries that reached the shared key and this worker's own key at once (a wildcard such as
    # coplanar/depth/**): answered once, on the worker's own key; the shared key's copy is dropped.
    duplicates: int = 0
    aligned: int = 0
    alignment_failures: int = 0
    last_alignment: Alignment | None = None
    stage_ms: dict[str, deque] = field(default_factory=lambda: {
        k: deque(maxlen=512) for k in STAGES
    })

    def median_ms(self, stage: str) -> float:
        values = self.stage_ms[stage]
        return float(np.median(values)) if values else float("nan")


@dataclass
class PipelineResult:
    reply: DepthReply | DepthError
    payload: bytes                          # the encoded reply
    stage_ms: dict[str, float]              # the reply's stage_ms: the ones given, then decode ... encode
    reason: str | None = None               # why a DepthError (for counting)
    alignment: Alignment | None = None
    alignment_error: str | None = None


class DepthPipeline:
    """One request's way through the worker: image decode, model, metric alignment, f16 encode.

    The alignment works at the model's resolution: it reads the model's output at the points
    as resized to the request (align.sample_resized) and takes the fitted disparity
    `s·pred + t` there (affine: it commutes with the resize). Then the map is resized once,
    into a float32 buffer kept for the request size, the disparity is clamped in place, and
    the f16 conversion takes its reciprocal in the same pass, into a kept buffer. So a request
    of a size seen before allocates no image-sized array here but the reply's bytes. Stages:
    `postprocess` is the resize; `align` the fit, the disparity and the clamp; `encode` the
    f16 data (the reciprocal of an aligned map included). One pipeline serves one thread.
    """

    def __init__(self, model: DepthModel, name: str, metric_scale_fit: bool = False) -> None:
        self.model = model
        self.name = name
        self.metric_scale_fit = metric_scale_fit
        self._size: tuple[int, int] | None = None
        self._map = np.empty((0, 0), np.float32)
        self._half = np.empty((0, 0), np.float16)

    def _buffers(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        if self._size != (h, w):  # a new request size: the last one's buffers go
            self._size = (h, w)
            self._map = np.empty((h, w), np.float32)
            self._half = np.empty((h, w), np.float16)
        return self._map, self._half

    def process(self, req: DepthRequest, received: float | None = None,
                before: dict[str, float] | None = None) -> PipelineResult:
        """`received`: perf_counter() when the request arrived (total_ms counts from there); `before`: the
        stages already spent on it (queue wait, request decode), which lead the reply's stage_ms."""
        t0 = time.perf_counter()
        received = t0 if received is None else received
        try:
            image, (h, w) = decode_image(req.img, req.enc, self.model.network_size)
        except ImageRefused as exc:
            return self._error(f"frame {req.frame}: {exc}", "image")
        t1 = time.perf_counter()
        x = self.model.preprocess(image)
        t2 = time.perf_counter()
        pred = self.model.infer(x)
        t3 = time.perf_counter()
        fit = self._fit(pred, req.points, (h, w))
        t4 = time.perf_counter()
        full, half = self._buffers(h, w)
        full = self.model.postprocess(fit.map, h, w, out=full)
        t5 = time.perf_counter()
        if fit.disparity:
            clamp_disparity(full, fit.alignment)
        t6 = time.perf_counter()
        data = f16_bytes(full, half, reciprocal=fit.disparity)
        t7 = time.perf_counter()
        stage_ms = {**(before or {}), "decode": (t1 - t0) * 1e3, "preprocess": (t2 - t1) * 1e3,
                    "infer": (t3 - t2) * 1e3, "postprocess": (t5 - t4) * 1e3,
                    "align": (t4 - t3 + t6 - t5) * 1e3, "encode": (t7 - t6) * 1e3}
        reply = DepthReply(model=self.name, frame=req.frame, w=w, h=h, kind=fit.kind, dtype="f16", data=data,
                           scale=fit.scale, shift=fit.shift, infer_ms=stage_ms["infer"],
                           total_ms=(t7 - received) * 1e3, stage_ms=stage_ms)
        return PipelineResult(reply, reply.encode(), stage_ms, None, fit.alignment, fit.error)

    def warm_up(self, height: int = 480, width: int = 640, runs: int = 2) -> PipelineResult:
        """Serve synthetic requests with points (a JPEG ramp, points on the model's own output), so that the
        first peer's request does not pay for the alignment path's first run; the last one's result."""
        ramp = np.linspace(30, 225, width)[None, :, None] * np.ones((height, 1, 3))
        image = (ramp + 20 * np.sin(np.arange(height) / 9.0)[:, None, None]).clip(0, 255).astype(np.uint8)
        jpeg = cv2.imencode(".jpg", image)[1].tobytes()
        pred, _ = self.model.predict(image)
        v, u = np.mgrid[10:height - 10:20, 10:width - 10:20].reshape(2, -1).astype(np.float64)
        p = pred[v.astype(int), u.astype(int)].astype(np.float64)
        z = p if self.model.kind == METRIC else 1.0 / (2.0 * (p - p.min()) + 0.25)
        request = DepthRequest("warm-up", 0, time.time(), "jpeg", jpeg, np.column_stack([u, v, z]))
        for _ in range(runs):
            result = self.process(request)
        return result

    def _error(self, message: str, reason: str) -> PipelineResult:
        err = DepthError(message)
        return PipelineResult(err, err.encode(), {}, reason)

    def _fit(self, pred: np.ndarray, points, size: tuple[int, int]) -> _Fit:
        """The alignment of the model's output `pred` (its resolution) to the points of an image of `size`.

        The map comes back in pred's own buffer: the disparity s·pred + t, the rescaled metric
        depth, or pred as it was."""
        if points is not None and len(points) == 0:
            points = None
        if self.model.kind == METRIC:
            if self.metric_scale_fit and points is not None:
                try:
                    a = fit_depth_scale(pred, points, size=size)
                except AlignmentError as exc:
                    return _Fit(pred, METRIC, error=str(exc))
                return _Fit(scale_depth(pred, a, out=pred), METRIC, a.scale, None, a)
            return _Fit(pred, METRIC)
        if points is not None:
            try:
                a = fit_inverse_depth(pred, points, size=size)
            except AlignmentError as exc:
                return _Fit(pred, INVERSE_RELATIVE, error=str(exc))
            return _Fit(disparity(pred, a, out=pred), METRIC, a.scale, a.shift, a, disparity=True)
        return _Fit(pred, INVERSE_RELATIVE)


@dataclass
class _Fit:
    map: np.ndarray                 # at the model's resolution: what gets resized to the request's size
    kind: str                       # the reply's kind
    scale: float | None = None
    shift: float | None = None
    alignment: Alignment | None = None
    disparity: bool = False         # map is a disparity: the reply's data is its (clamped) reciprocal
    error: str | None = None        # why no alignment


class DepthServer:
    """Serves `coplanar/depth/<name>` and `coplanar/depth/<name>/<worker_id>` with one model until `close()`."""

    def __init__(self, session: zenoh.Session, model: DepthModel, name: str, *,
                 worker_id: str | None = None, metric_scale_fit: bool = False, queue_size: int = QUEUE_SIZE,
                 max_wait_ms: float = MAX_WAIT_MS, warm_up: bool = False) -> None:
        """warm_up: serve synthetic requests with points first (DepthPipeline.warm_up), before serving."""
        self.session = session
        self.model = model
        self.name = name
        if worker_id is None:
            worker_id = default_worker_id(next(_DEFAULT_IDS))
        self.worker_id = check_worker_id(worker_id)
        self.key = key_depth(name)
        self.worker_key = key_depth_worker(name, self.worker_id)
        self._key_expr = zenoh.KeyExpr(self.key)
        self._worker_key_expr = zenoh.KeyExpr(self.worker_key)
        self.pipeline = DepthPipeline(model, name, metric_scale_fit)
        t0 = time.perf_counter()
        if warm_up:
            self.pipeline.warm_up()
        self.warm_up_ms = (time.perf_counter() - t0) * 1e3
        self.max_wait_ms = float(max_wait_ms)
        self.stats = ServerStats()
        self._queue: queue.Queue[_Job] = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._warned: dict[str, float] = {}
        self._thread = threading.Thread(target=self._serve, name=f"depth-{name}", daemon=True)
        self._thread.start()
        # Both queryables feed one queue: a worker serves its requests in arrival order, whichever key.
        self._queryables = [session.declare_queryable(self._key_expr, self._on_shared_query, complete=True),
                            session.declare_queryable(self._worker_key_expr, self._on_own_query, complete=True)]
        # Announced last, so a client that sees the token can already reach the queryable.
        self._token = session.liveliness().declare_token(self.worker_key)

    # Zenoh threads: check the size, hand over the bytes.
    def _on_shared_query(self, query: zenoh.Query) -> None:
        key = query.key_expr
        if str(key) != self.key and key.intersects(self._worker_key_expr):
            # A wildcard (coplanar/depth/**) that reaches this worker's own queryable too: that one
            # answers it. One request, one inference.
            with self._lock:
                self.stats.duplicates += 1
            query.drop()
            return
        self._on_query(query, self._key_expr)

    def _on_own_query(self, query: zenoh.Query) -> None:
        self._on_query(query, self._worker_key_expr)

    def _on_query(self, query: zenoh.Query, reply_key: zenoh.KeyExpr) -> None:
        received = time.perf_counter()
        payload = query.payload
        data: bytes | None = None
        error: str | None = None
        if payload is None:
            error = "empty query: a DepthRequest payload is required"
        elif len(payload) > MAX_BYTES["DepthRequest"]:
            error = f"DepthRequest of {len(payload)} bytes exceeds the {MAX_BYTES['DepthRequest']}-byte limit"
        else:
            data = payload.to_bytes()
        try:
            self._queue.put_nowait(_Job(query, received, data, error, reply_key))
        except queue.Full:
            # Replying here is one small encode; blocking Zenoh's thread on a full queue would be worse.
            self._reply_error(query, reply_key, f"depth worker {self.name} is busy ({self._queue.maxsize} "
                              "requests queued)", "busy")
            query.drop()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                job = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self._serve_one(job)
            except Exception as exc:  # a bug on one request must not stop the worker; say it, count it
                log.exception("depth worker failed on a request")
                self._reply_error(job.query, job.reply_key, f"depth worker internal error: {type(exc).__name__}: "
                                  f"{exc}", "internal")
            finally:
                job.query.drop()

    def _serve_one(self, job: _Job) -> None:
        if job.error is not None:
            self._reply_error(job.query, job.reply_key, job.error, "malformed")
            return
        # Time in the queue only: decoding a request with many points is the worker's work, not waiting.
        waited_ms = (time.perf_counter() - job.received) * 1e3
        if waited_ms > self.max_wait_ms:
            # Its peer has a newer frame by now; spend the model on that, not even decoding this one.
            self._reply_error(job.query, job.reply_key, f"the request waited {waited_ms:.0f} ms in the queue of "
                              f"depth worker {self.name} (--max-wait-ms {self.max_wait_ms:.0f}); dropped", "stale")
            return
        t0 = time.perf_counter()
        try:
            # The points as one float64 array: what the alignment computes with, no tuple per point.
            request = DepthRequest.decode(job.data, points_array=True)
        except ProtocolError as exc:
            self._reply_error(job.query, job.reply_key, f"malformed DepthRequest: {exc}", "malformed")
            return
        self._handle(job, request, {"wait": waited_ms, "request": (time.perf_counter() - t0) * 1e3})

    def _handle(self, job: _Job, request: DepthRequest, before: dict[str, float]) -> None:
        result = self.pipeline.process(request, job.received, before)
        if isinstance(result.reply, DepthError):
            self._reply_error(job.query, job.reply_key, result.reply.error, result.reason or "image")
            return
        t0 = time.perf_counter()
        job.query.reply(job.reply_key, result.payload)
        t1 = time.perf_counter()
        with self._lock:
            self.stats.replies += 1
            for stage, ms in (*result.stage_ms.items(), ("reply", (t1 - t0) * 1e3)):
                self.stats.stage_ms[stage].append(ms)
            self.stats.stage_ms["total"].append((t1 - job.received) * 1e3)
            if result.alignment is not None:
                self.stats.aligned += 1
                self.stats.last_alignment = result.alignment
            if result.alignment_error is not None:
                self.stats.alignment_failures += 1
        if result.alignment_error is not None:
            self._warn_once(f"align:{request.peer}",
                            f"frame {request.frame} from {request.peer}: metric alignment failed "
                            f"({result.alignment_error}); replying relative inverse depth")

    def _reply_error(self, query: zenoh.Query, key: zenoh.KeyExpr, message: str, reason: str) -> None:
        with self._lock:
            self.stats.errors[reason] += 1
        self._warn_once(reason, f"rejected a request: {message}")
        try:
            query.reply(key, DepthError(message).encode())
        except Exception as exc:  # the querier may have gone away meanwhile; nothing else to do for it
            log.debug("could not send the error reply: %s", exc)

    def _warn_once(self, topic: str, message: str) -> None:
        # PROTOCOL.md: rejections are counted and logged at most once per minute per kind.
        now = time.monotonic()
        if now - self._warned.get(topic, -WARN_INTERVAL_S) >= WARN_INTERVAL_S:
            self._warned[topic] = now
            log.warning("%s (more within a minute are counted, not logged)", message)

    def summary(self) -> str:
        with self._lock:
            s = self.stats
            errors = ", ".join(f"{k} {v}" for k, v in sorted(s.errors.items())) or "none"
            dup = f", {s.duplicates} wildcard duplicates dropped" if s.duplicates else ""
            text = (f"{s.replies} replies{dup}, errors: {errors}; median ms: "
                    + ", ".join(f"{k} {s.median_ms(k):.2f}" for k in STAGES))
            if s.last_alignment is not None:
                a = s.last_alignment
                text += (f"; aligned {s.aligned} (failed {s.alignment_failures}), last fit residual "
                         f"{a.residual:.3f} on {a.n_inliers}/{a.n_points} points")
            return text

    def close(self) -> None:
        """Stop serving: undeclare, then answer what is still queued with an error."""
        if self._stop.is_set():
            return
        # The token first: clients stop choosing this worker before its queryables go.
        for declared in (self._token, *self._queryables):
            try:
                declared.undeclare()
            except Exception as exc:  # the session may already be closed at interpreter shutdown
                log.debug("undeclare failed: %s", exc)
        self._stop.set()
        self._thread.join(timeout=5.0)
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                break
            self._reply_error(job.query, job.reply_key, f"depth worker {self.name} is shutting down", "shutdown")
            job.query.drop()

    def __enter__(self) -> DepthServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
