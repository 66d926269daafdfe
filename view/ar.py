"""`coplanar peer --view PORT [--preview HZ]`: this device's AR view, live, in the browser and as previews.

The frame loop (peer/node.py) composes the AR frame it already draws for --ar-video and hands
it over with `ARView.submit` — a one-slot mailbox, the newest frame replacing one not yet
taken, so the frame loop never waits for the browser or the encoder. This module's thread
encodes the frame as JPEG (OpenCV releases the GIL while it does) and sends it to every open
page (view/web.py, latest-only per page), and with --preview publishes a small JPEG of it on
`coplanar/<room>/peer/<peer>/preview` at most HZ times a second (PROTOCOL.md, "Previews").
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections import deque

import cv2
import numpy as np
import zenoh

from shared.protocol import MAX_BYTES, Preview, key_preview

log = logging.getLogger("coplanar.view")

JPEG_QUALITY = 80
PREVIEW_WIDTH = 320
PREVIEW_QUALITIES = (60, 40, 25)  # tried in turn until the preview fits its 64 KiB


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--view", type=int, metavar="PORT",
                        help="serve this peer's AR view live at http://127.0.0.1:PORT/ (0: any free port)")
    parser.add_argument("--view-host", default="127.0.0.1", help="address --view listens on (default 127.0.0.1)")
    parser.add_argument("--preview", type=float, metavar="HZ",
                        help="publish a small JPEG of the AR view HZ times a second (off by default), "
                             "for the room dashboard's thumbnails")


def open_ar_view(args: argparse.Namespace, session: zenoh.Session, room: str, peer: str) -> ARView | None:
    """The ARView the flags ask for, or None (then the peer draws no AR frame for it)."""
    port = getattr(args, "view", None)
    hz = getattr(args, "preview", None)
    if port is None and not hz:
        return None
    return ARView(session, room, peer, port=port, host=getattr(args, "view_host", "127.0.0.1"), preview_hz=hz)


class ARView:
    def __init__(self, session: zenoh.Session, room: str, peer: str, *, port: int | None = None,
                 host: str = "127.0.0.1", preview_hz: float | None = None) -> None:
        self.peer = peer
        self.preview_hz = float(preview_hz) if preview_hz else None
        if self.preview_hz is not None and not 0 < self.preview_hz <= 30:
            from shared.errors import UserError

            raise UserError(f"--preview must be in (0, 30] Hz, got {preview_hz:g}")
        self.frames_in = 0
        self.frames_sent = 0
        self.previews_sent = 0
        self.encode_s = 0.0
        self.compose_s: deque = deque(maxlen=300)
        self._cond = threading.Condition()
        self._slot: tuple[np.ndarray, float] | None = None
        self._stopped = False
        self._last_preview = 0.0
        self._preview_seq = 0
        self.web = None
        if port is not None:
            from view.web import WebServer

            self.web = WebServer("ar", host, port, title=f"coplanar · {peer}'s AR view",
                                 state_json=self._state_json)
            try:
                self.web.start()
            except OSError as exc:
                from shared.errors import UserError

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
        compose = sorted(self.compose_s)
        return json.dumps({"peer": self.peer, "frames": self.frames_sent, "previews": self.previews_sent,
                           "compose_ms_p50": 1e3 * compose[len(compose) // 2] if compose else None})

    @property
    def wanted(self) -> bool:
        """Whether a frame is worth composing now: a page is open or a preview is due."""
        if self.web is not None and self.web.clients:
            return True
        return self.preview_hz is not None and time.monotonic() - self._last_preview >= 1.0 / self.preview_hz

    def submit(self, image: np.ndarray, t: float | None = None) -> None:
        """The newest AR frame (BGR), `t` the time of the camera frame it shows (default: now).

        Pages get the time of the hand-over (so they show how far the stream is behind the composed
        frame); how long composing took after `t` is kept in `compose_s`, the peer's own cost."""
        now = time.time()
        with self._cond:
            self._slot = (image, now)
            self.frames_in += 1
            if t is not None:
                self.compose_s.append(now - float(t))
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._stopped:
                    self._cond.wait()
                if self._stopped:
                    return
                (image, t), self._slot = self._slot, None
            try:
                self._send(image, t)
            except Exception:  # a frame that cannot be encoded is skipped, never the end of the view
                log.exception("%s: AR view frame skipped", self.peer)

    def _send(self, image: np.ndarray, t: float) -> None:
        from view.web import KIND_AR_FRAME

        started = time.perf_counter()
        if self.web is not None and self.web.clients:
            ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if ok:
                self.frames_sent += 1
                self.web.publish_image(KIND_AR_FRAME, self.peer, t, self.frames_sent, jpeg.tobytes())
        now = time.monotonic()
        if self._pub is not None and now - self._last_preview >= 1.0 / self.preview_hz:
            self._last_preview = now
            self._publish_preview(image, t)
        self.encode_s += time.perf_counter() - started

    def _publish_preview(self, image: np.ndarray, t: float) -> None:
        h, w = image.shape[:2]
        scale = min(1.0, PREVIEW_WIDTH / w)
        small = cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        for quality in PREVIEW_QUALITIES:
            ok, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, quality])
            if not ok:
                return
            msg = Preview(peer=self.peer, seq=self._preview_seq + 1, t=t, w=small.shape[1], h=small.shape[0],
                          img=jpeg.tobytes())
            payload = msg.encode()
            if len(payload) <= MAX_BYTES["Preview"]:
                self._pub.put(payload)
                self._preview_seq += 1
                self.previews_sent += 1
                return
        log.warning("%s: a preview did not fit %d bytes even at JPEG quality %d; skipped", self.peer,
                    MAX_BYTES["Preview"], PREVIEW_QUALITIES[-1])

    def close(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        self._thread.join(timeout=2.0)
        if self.web is not None:
            self.web.stop()
        if self._pub is not None:
            self._pub.undeclare()
