"""`coplanar peer --view PORT [--preview HZ]`: this device's AR view, live, in the browser and as previews.

The frame loop (peer/frame_loop.py) takes what the AR frame shows — the camera image, its pose, the
table, the others' avatars, the shared area, the depth — into a `ComposeRequest` (copies of
small arrays; the image is the frame's own) and hands it over with `ARView.submit_compose`, into
a one-slot mailbox. This module's thread sends the newest request to the compositor's own process
(view/composer.py: on a thread, composing would hold the GIL against the frame loop for a quarter
of its CPU time), which composes and encodes it as JPEG; the thread sends the JPEG to every open
page (view/web.py, latest-only per page). A request that comes while the previous one is being
composed replaces the one waiting (counted as dropped): a slow compose costs the view frames,
never the frame loop its time, and a frame reaches the page at most two composes after the camera
took it (one waiting, one composing). With
--ar-video the frame loop composes every frame itself (the video must have them all) and hands
the result over with `ARView.submit`. With --preview a small JPEG is also published on
`coplanar/<room>/peer/<peer>/preview` at most HZ times a second (PROTOCOL.md, "Previews").

Times: an image's `t` on the wire is when the frame loop took the camera frame, so the page shows
how far its view is behind the camera (hand-over, compose, encode, send, decode and draw);
`compose_s` and `behind_s` keep the peer's own part of that.

`compose_ar` is the one compositor: the frame loop's (--ar-video, and the compositor process,
view/composer.py) and `coplanar demo`'s AR videos, drawn after the session from each peer's report.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
import zenoh

from coplanar.shared.protocol import MAX_BYTES, Preview, key_preview

log = logging.getLogger("coplanar.view")

JPEG_QUALITY = 80
PREVIEW_WIDTH = 320
PREVIEW_QUALITIES = (60, 40, 25)  # tried in turn until the preview fits its 64 KiB
PREVIEW_ENVELOPE = 256  # a Preview's bytes besides the JPEG (keys, a 64-character id, numbers), rounded up
COMPOSER_RESTART_S = 5.0  # a compositor process that died is started again at most this often
WARN_EVERY_S = 10.0


@dataclass
class ComposeRequest:
    """One AR frame to compose, everything in it as the frame loop had it when it took the frame."""

    image: np.ndarray                 # the camera frame, BGR
    T_SC: np.ndarray | None           # the camera in S; None: not tracked
    T_SP: np.ndarray | None           # the table in S; None: no table yet
    avatars: list                     # peer.avatars.Avatar, in S
    area_xz: np.ndarray | None        # the shared area (else this peer's table) in P, or None
    depth: np.ndarray | None          # the occlusion depth (SLAM units), or None
    depth_label: str | None
    note: str = ""                    # written on the bare frame when there is no pose or no table
    preview: bool = False             # also make a preview JPEG (set by ARView)
    lost: frozenset[str] = frozenset()  # the avatars drawn as lost (no pose for STALE_S at the frame's time)


def compose_ar(renderer, req: ComposeRequest) -> np.ndarray:
    """The AR frame of `req` (BGR): the house on the shared area, the avatars, occluded by the depth."""
    if req.T_SC is None or req.T_SP is None:
        out = req.image.copy()
        cv2.putText(out, req.note, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 255, 255), 2)
        return out
    return renderer.render(req.image, req.T_SC, req.T_SP, req.avatars, req.area_xz, depth=req.depth,
                           depth_label=req.depth_label, lost=req.lost).image


def encode_jpeg(image: np.ndarray) -> bytes:
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("OpenCV could not encode the AR frame as JPEG")
    return jpeg.tobytes()


def preview_jpeg(image: np.ndarray) -> tuple[bytes, int, int] | None:
    """(JPEG, w, h) of the frame at most PREVIEW_WIDTH wide, small enough for a Preview; None if it never fits."""
    h, w = image.shape[:2]
    scale = min(1.0, PREVIEW_WIDTH / w)
    small = cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    for quality in PREVIEW_QUALITIES:
        ok, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok and len(jpeg) + PREVIEW_ENVELOPE <= MAX_BYTES["Preview"]:
            return jpeg.tobytes(), small.shape[1], small.shape[0]
    return None


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--view", type=int, metavar="PORT",
                        help="serve this peer's AR view live at http://127.0.0.1:PORT/ (0: any free port)")
    parser.add_argument("--view-host", default="127.0.0.1", help="address --view listens on (default 127.0.0.1)")
    parser.add_argument("--preview", type=float, metavar="HZ",
                        help="publish a small JPEG of the AR view HZ times a second (off by default), "
                             "for the room dashboard's thumbnails")


class _Composer:
    """The compositor process (view/composer.py), started with the view; one that died is started again
    with the first request `restart_s` after."""

    def __init__(self, intrinsics, peer: str) -> None:
        self.intrinsics = intrinsics
        self.peer = peer
        self.proc: subprocess.Popen | None = None
        self.started = 0
        self._failed_at = -1e9
        self._closed = False
        self.restart_s = COMPOSER_RESTART_S

    def start(self) -> None:
        """Start the process if it is not running (and was not just found dead)."""
        from coplanar.view.composer import write_message

        if self.proc is None:
            if self._closed:
                raise RuntimeError("the AR view is closing")
            if time.monotonic() - self._failed_at < self.restart_s:
                raise RuntimeError("the AR compositor process is down; it is started again shortly")
            self.proc = subprocess.Popen([sys.executable, "-m", "coplanar.view.composer"], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE)
            self.started += 1
            # Plain numbers: unpickling the Intrinsics class would import shared.datasets (and scipy) there.
            k = self.intrinsics
            write_message(self.proc.stdin, {"fx": float(k.fx), "fy": float(k.fy), "cx": float(k.cx),
                                            "cy": float(k.cy), "width": int(k.width), "height": int(k.height)})

    def compose(self, req: ComposeRequest) -> tuple[bytes, tuple[bytes, int, int] | None, float, float, float]:
        from coplanar.view.composer import read_message, write_message

        self.start()
        try:
            write_message(self.proc.stdin, req)
            return read_message(self.proc.stdout)
        except (EOFError, OSError) as exc:
            self._failed_at = time.monotonic()
            rc = self.close()
            raise RuntimeError(f"the AR compositor process ended (exit status {rc}): {exc}") from None

    def close(self, final: bool = False) -> int | None:
        self._closed = self._closed or final
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        try:
            proc.stdin.close()  # EOF: the process ends by itself
        except OSError:
            pass
        try:
            return proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()


class ARView:
    def __init__(self, session: zenoh.Session | None, room: str, peer: str, *, port: int | None = None,
                 host: str = "127.0.0.1", preview_hz: float | None = None, intrinsics=None) -> None:
        self.peer = peer
        self.preview_hz = float(preview_hz) if preview_hz else None
        if self.preview_hz is not None and not 0 < self.preview_hz <= 30:
            from coplanar.shared.errors import UserError

            raise UserError(f"--preview must be in (0, 30] Hz, got {preview_hz:g}")
        self.frames_in = 0  # frames handed over
        self.frames_dropped = 0  # replaced by a newer one before this view's thread took them
        self.frames_sent = 0
        self.previews_sent = 0
        self.encode_s = 0.0
        self.compose_s: deque = deque(maxlen=300)  # composing one frame (in the compositor process)
        self.compose_cpu_s: deque = deque(maxlen=300)  # the CPU time of it (the wall time, less any waiting for a core)
        self.behind_s: deque = deque(maxlen=300)  # the camera frame to its JPEG handed to the pages
        self._composer = None if intrinsics is None else _Composer(intrinsics, peer)
        self._cond = threading.Condition()
        # (a ComposeRequest or an already composed BGR image, the camera frame's time)
        self._slot: tuple[ComposeRequest | np.ndarray, float] | None = None
        self._stopped = False
        self._warned: dict[str, float] = {}
        self._last_preview = 0.0
        self._preview_seq = 0
        self.web = None
        if port is not None:
            from coplanar.view.web import WebServer

            self.web = WebServer("ar", host, port, title=f"coplanar · {peer}'s AR view",
                                 state_json=self._state_json)
            try:
                self.web.start()
            except OSError as exc:
                from coplanar.shared.errors import UserError

                raise UserError(f"cannot serve the AR view on {host}:{port} ({exc}); pick a free --view port") from None
            log.warning("%s: AR view at %s", peer, self.web.url)
        self._pub = None
        if self.preview_hz is not None:
            # A stale preview is worth nothing: drop rather than queue when the link is busy.
            self._pub = session.declare_publisher(key_preview(room, peer),
                                                  congestion_control=zenoh.CongestionControl.DROP)
        self._thread = threading.Thread(target=self._run, name=f"ar-view-{peer}", daemon=True)
        self._thread.start()

    def _state_json(self) -> str:
        def p50_ms(samples: deque) -> float | None:
            ordered = sorted(samples)
            return 1e3 * ordered[len(ordered) // 2] if ordered else None

        return json.dumps({"peer": self.peer, "frames": self.frames_sent, "frames_in": self.frames_in,
                           "frames_dropped": self.frames_dropped, "previews": self.previews_sent,
                           "compose_ms_p50": p50_ms(self.compose_s),
                           "compose_cpu_ms_p50": p50_ms(self.compose_cpu_s), "behind_ms_p50": p50_ms(self.behind_s),
                           "composer_starts": None if self._composer is None else self._composer.started})

    @property
    def wanted(self) -> bool:
        """Whether a frame is worth composing now: a page is open or a preview is due."""
        if self.web is not None and self.web.clients:
            return True
        return self.preview_hz is not None and time.monotonic() - self._last_preview >= 1.0 / self.preview_hz

    def submit(self, image: np.ndarray, t: float | None = None) -> None:
        """An AR frame (BGR) composed by the caller; `t` the time of the camera frame it shows (default: now)."""
        self._offer(image, time.time() if t is None else float(t))

    def submit_compose(self, req: ComposeRequest, t: float) -> None:
        """A frame to compose in the compositor process, of the camera frame taken at `t`. Returns at once;
        a frame still waiting is replaced (the newest is what counts)."""
        if self._composer is None:
            raise RuntimeError("this ARView was made without intrinsics: it cannot compose; use submit()")
        self._offer(req, float(t))

    def _offer(self, item, t: float) -> None:
        with self._cond:
            if self._slot is not None:
                self.frames_dropped += 1
            self._slot = (item, t)
            self.frames_in += 1
            self._cond.notify()

    def _run(self) -> None:
        if self._composer is not None:
            try:
                self._composer.start()  # now, so that the first page to open need not wait for its imports
            except OSError as exc:
                log.warning("%s: could not start the AR compositor process (%s); trying again with the first frame",
                            self.peer, exc)
        while True:
            with self._cond:
                while self._slot is None and not self._stopped:
                    self._cond.wait()
                if self._stopped:
                    return
                (item, t), self._slot = self._slot, None
            try:
                self._send(item, t)
            except Exception as exc:  # a frame that cannot be composed or encoded is skipped, never the view
                if not self._stopped:
                    self._warn(f"{self.peer}: AR view frame skipped: {exc}")

    def _warn(self, text: str) -> None:
        """Log a warning at most once every WARN_EVERY_S per text (a dead compositor fails every frame)."""
        now = time.monotonic()
        if now - self._warned.get(text, -1e9) >= WARN_EVERY_S:
            self._warned[text] = now
            log.warning("%s", text)

    def _send(self, item: ComposeRequest | np.ndarray, t: float) -> None:
        from coplanar.view.web import KIND_AR_FRAME

        preview_due = self._pub is not None and time.monotonic() - self._last_preview >= 1.0 / self.preview_hz
        if isinstance(item, ComposeRequest):
            item.preview = preview_due
            jpeg, preview, compose_s, compose_cpu_s, encode_s = self._composer.compose(item)
            self.compose_s.append(compose_s)
            self.compose_cpu_s.append(compose_cpu_s)
        else:
            started = time.perf_counter()
            jpeg = encode_jpeg(item)
            preview = preview_jpeg(item) if preview_due else None
            encode_s = time.perf_counter() - started
        self.encode_s += encode_s
        if self.web is not None and self.web.clients:
            self.frames_sent += 1
            self.web.publish_image(KIND_AR_FRAME, self.peer, t, self.frames_sent, jpeg)
            self.behind_s.append(time.time() - t)
        if preview_due:
            self._last_preview = time.monotonic()
            self._publish_preview(preview, t)

    def _publish_preview(self, preview: tuple[bytes, int, int] | None, t: float) -> None:
        if preview is None:
            log.warning("%s: a preview did not fit %d bytes even at JPEG quality %d; skipped", self.peer,
                        MAX_BYTES["Preview"], PREVIEW_QUALITIES[-1])
            return
        jpeg, w, h = preview
        payload = Preview(peer=self.peer, seq=self._preview_seq + 1, t=t, w=w, h=h, img=jpeg).encode()
        self._pub.put(payload)
        self._preview_seq += 1
        self.previews_sent += 1

    def close(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        self._thread.join(timeout=5.0)
        if self._composer is not None:
            self._composer.close(final=True)
        if self.web is not None:
            self.web.stop()
        if self._pub is not None:
            self._pub.undeclare()
