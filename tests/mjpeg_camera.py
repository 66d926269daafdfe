"""An IP-camera app on 127.0.0.1 for tests: frames served as MJPEG over HTTP, as phone apps do.

The frames (JPEG bytes) go out at `fps`, looped, on the wall clock: a viewer that connects late,
or again after an outage, gets the frame of now, as from a camera whose scene went on. `stop()`
ends it as a closed app does (the port refuses, open connections end); `start()` again serves on
the same port.
"""

from __future__ import annotations

import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np


def jpegs(images: list[np.ndarray], quality: int = 90) -> list[bytes]:
    return [cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes() for im in images]


class MjpegCamera:
    """An MJPEG-over-HTTP camera on 127.0.0.1:`port`: `frames` (JPEG bytes) at `fps`, looped, on the
    wall clock (a viewer that connects late, or again, sees the frame of now, as from a camera)."""

    def __init__(self, frames: list[bytes], fps: float, port: int = 0) -> None:
        self.frames, self.fps, self.port = frames, fps, port
        self.connections = 0
        self._server: ThreadingHTTPServer | None = None
        self._running = threading.Event()
        self._t0 = time.monotonic()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/video.mjpg"

    def start(self) -> MjpegCamera:
        camera = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def do_GET(self) -> None:
                camera.connections += 1
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                period = 1.0 / camera.fps
                while camera._running.is_set():
                    i = int((time.monotonic() - camera._t0) / period)
                    jpeg = camera.frames[i % len(camera.frames)]
                    try:
                        self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n"
                                         % len(jpeg) + jpeg + b"\r\n")
                        self.wfile.flush()
                    except OSError:
                        return
                    time.sleep(max(0.0, camera._t0 + (i + 1) * period - time.monotonic()))

        server = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        server.daemon_threads = True
        self.port = server.server_address[1]
        self._server = server
        self._running.set()
        threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        return self

    def stop(self) -> None:
        """Stop as an app that was closed: refuse new connections and end the open ones."""
        self._running.clear()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
