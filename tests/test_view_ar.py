"""`coplanar peer --view`'s AR view apart from a peer: view.ar.ARView with its real compositor process
(view/composer.py), its real web server, and a WebSocket client reading the JPEG frames it serves.

- a frame composed in the compositor's process is the frame composed here (the house on the table,
  an avatar), and reaches the page as a 640x480 JPEG;
- the frame loop's hand-over never waits: of a burst of frames handed over while one is composed,
  the waiting one is replaced by the newer (counted as dropped), the page gets frames in order and
  always the newest one;
- a compositor process that dies is started again, and the frames flow again.
"""

from __future__ import annotations

import asyncio
import os
import signal
import struct
import time
from types import SimpleNamespace

import aiohttp
import cv2
import numpy as np
import pytest

from coplanar.peer.avatars import Avatar
from coplanar.peer.render import ARRenderer
from coplanar.shared.procs import wait_until
from coplanar.shared.sim.trajectories import pose_looking_at
from coplanar.view.ar import ARView, ComposeRequest, compose_ar

pytestmark = pytest.mark.timeout(60)

K = SimpleNamespace(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)


def _look_at(C, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A camera at C in the table frame (y up), looking at `target`."""
    return pose_looking_at(C, target, up=(0.0, 1.0, 0.0))


def _request(shade: int = 90) -> ComposeRequest:
    image = np.full((480, 640, 3), shade, np.uint8)
    other = Avatar(peer="bob", T_SC=_look_at((-0.6, 0.4, 0.1)))
    area = np.array([[-0.3, -0.2], [0.3, -0.2], [0.3, 0.2], [-0.3, 0.2]])
    return ComposeRequest(image, _look_at((0.7, 0.5, 0.05)), np.eye(4), [other], area, None, None)


class _Page:
    """A WebSocket client of the AR page on its own thread: every frame's (seq, JPEG)."""

    def __init__(self, port: int) -> None:
        import threading

        self.frames: list[tuple[int, bytes]] = []
        self.connected = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run(port)), daemon=True)
        self._thread.start()

    async def _run(self, port: int) -> None:
        async with aiohttp.ClientSession() as http, http.ws_connect(f"ws://127.0.0.1:{port}/ws") as ws:
            self.connected.set()
            async for msg in ws:  # until the view's server closes the socket
                if msg.type == aiohttp.WSMsgType.BINARY:
                    n = msg.data[1]
                    _t, seq = struct.unpack_from("<dI", msg.data, 2 + n)
                    self.frames.append((seq, msg.data[2 + n + 12:]))

    def join(self) -> None:
        self._thread.join(timeout=10)


@pytest.fixture
def view():
    v = ARView(None, "artest", "alice", port=0, intrinsics=K)
    page = _Page(v.web.port)
    try:
        assert page.connected.wait(10) and wait_until(lambda: v.wanted, 5.0)
        yield v, page
    finally:
        v.close()
        page.join()


def _decode(jpeg: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img


def test_a_frame_composed_in_the_compositor_process_is_the_frame_composed_here(view):
    v, page = view
    req = _request()
    v.submit_compose(req, time.time())
    assert wait_until(lambda: page.frames, 20.0), "no frame reached the page"
    got = _decode(page.frames[0][1])
    assert got.shape == (480, 640, 3)
    here = compose_ar(ARRenderer(K), req)
    changed = np.abs(here.astype(int) - req.image).max(axis=2) > 30
    assert changed.mean() > 0.01  # the house, the avatar and the shared area are drawn
    # The same picture, up to the JPEG's loss.
    assert np.abs(got.astype(float) - here).mean() < 4.0


def test_frames_handed_over_while_one_is_composed_replace_the_waiting_one(view):
    v, page = view
    n = 40
    for i in range(n):  # far faster than frames are composed: the hand-over must never wait
        v.submit_compose(_request(shade=4 * i + 20), time.time())
    assert v.frames_in == n
    # Idle again: every frame was either sent or replaced while waiting, and the newest was sent.
    assert wait_until(lambda: v.frames_sent + v.frames_dropped == n, 30.0), (v.frames_sent, v.frames_dropped)
    assert wait_until(lambda: len(page.frames) == v.frames_sent, 5.0)
    assert v.frames_dropped > 0
    seqs = [s for s, _ in page.frames]
    assert seqs == sorted(seqs)
    # The page's frames come in the order they were handed over, the last of them last: the background
    # shade (a corner the house never covers) says which frame each one was.
    shades = [int(_decode(jpeg)[5:40, 600:635].mean()) for _, jpeg in page.frames]
    assert shades == sorted(shades) and abs(shades[-1] - (4 * (n - 1) + 20)) <= 3, shades


def test_a_compositor_process_that_died_is_started_again(view):
    v, page = view
    v._composer.restart_s = 0.0
    v.submit_compose(_request(), time.time())
    assert wait_until(lambda: page.frames, 20.0)
    os.kill(v._composer.proc.pid, signal.SIGKILL)
    before = len(page.frames)

    def flowing():
        v.submit_compose(_request(), time.time())
        return len(page.frames) > before

    assert wait_until(flowing, 20.0, 0.1), "no frame after the compositor process was killed"
    assert v._composer.started == 2
