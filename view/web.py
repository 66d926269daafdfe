"""The HTTP side of `coplanar view` and `coplanar peer --view`: aiohttp on its own thread.

One page (`page`: the room dashboard or a peer's AR view) with its scripts from
view/static/ (nothing from a CDN), and one WebSocket per open page at `/ws` carrying JSON
state as text messages and JPEG images as binary messages. Each client has a latest-only
outbox: the newest state and the newest image of each source replace what it has not sent
yet, so a slow page skips updates instead of queueing them and never slows the others or
the producer (which hands over from any thread with `publish_text`/`publish_image`).

Binary message layout (little endian): u8 kind (1 = a peer's preview, 2 = an AR frame),
u8 n, n bytes of the peer id (ASCII), f64 t (the sender's time of the image, s since the
epoch), u32 seq, then the JPEG.
"""

from __future__ import annotations

import asyncio
import logging
import struct
import threading
from importlib import resources
from pathlib import Path

from aiohttp import WSMsgType, web

log = logging.getLogger("coplanar.view")

KIND_PREVIEW = 1
KIND_AR_FRAME = 2
STATIC = Path(str(resources.files("coplanar.view") / "static"))
PAGES = {"dashboard": "dashboard.html", "ar": "ar.html"}
# Text a page sends is only ever a short report (see dashboard.js); anything longer is refused.
MAX_CLIENT_MESSAGE = 64 * 1024
STATIC_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html", ".svg": "image/svg+xml"}


def image_message(kind: int, peer: str, t: float, seq: int, jpeg: bytes) -> bytes:
    pid = peer.encode("ascii")
    return struct.pack("<BB", kind, len(pid)) + pid + struct.pack("<dI", float(t), int(seq) & 0xFFFFFFFF) + jpeg


class _Client:
    def __init__(self, ws: web.WebSocketResponse) -> None:
        self.ws = ws
        self.text: str | None = None
        self.images: dict[tuple[int, str], bytes] = {}
        self.wake = asyncio.Event()
        self.sent_text = 0
        self.sent_images = 0
        self.skipped = 0


class WebServer:
    """Serves `page` on host:port (port 0: any free one) until `stop()`; thread-safe publishing."""

    def __init__(self, page: str, host: str = "127.0.0.1", port: int = 8080, title: str = "coplanar",
                 state_json=lambda: "{}") -> None:
        if page not in PAGES:
            raise ValueError(f"page must be one of {sorted(PAGES)}")
        self.page, self.host, self.port, self.title = page, host, int(port), title
        self.state_json = state_json  # the current state for a page that just connected, and /state.json
        self.reports: list[dict] = []  # what pages reported back (draw times), newest last, bounded
        self._clients: set[_Client] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._last_images: dict[tuple[int, str], bytes] = {}

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self, timeout: float = 10.0) -> WebServer:
        self._thread = threading.Thread(target=self._serve, name=f"web-{self.page}", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout):
            raise RuntimeError(f"the {self.page} web server did not start within {timeout:g} s")
        if self._error is not None:
            raise self._error
        return self

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def _serve(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._open())
        except BaseException as exc:  # a port in use: reported to start()'s caller
            self._error = exc
            self._started.set()
            loop.close()
            return
        self._started.set()
        try:
            loop.run_forever()
        finally:
            loop.run_until_complete(self._close())
            loop.close()

    async def _open(self) -> None:
        app = web.Application(client_max_size=MAX_CLIENT_MESSAGE)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/state.json", self._state)
        app.router.add_get("/static/{name}", self._static)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, reuse_address=True)
        await site.start()
        self.port = site._server.sockets[0].getsockname()[1]  # the real one when port was 0

    async def _close(self) -> None:
        for c in list(self._clients):
            await c.ws.close()
        if self._runner is not None:
            await self._runner.cleanup()

    def stop(self) -> None:
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5.0)

    # --- publishing (any thread) ----------------------------------------------------------------
    def publish_text(self, text: str) -> None:
        if self._loop is not None and self._clients:
            self._loop.call_soon_threadsafe(self._set_text, text)

    def publish_image(self, kind: int, peer: str, t: float, seq: int, jpeg: bytes) -> None:
        msg = image_message(kind, peer, t, seq, jpeg)
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._set_image, (kind, peer), msg)

    def forget_image(self, kind: int, peer: str) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._last_images.pop, (kind, peer), None)

    @property
    def clients(self) -> int:
        return len(self._clients)

    def _set_text(self, text: str) -> None:
        for c in self._clients:
            if c.text is not None:
                c.skipped += 1
            c.text = text
            c.wake.set()

    def _set_image(self, key: tuple[int, str], msg: bytes) -> None:
        self._last_images[key] = msg
        for c in self._clients:
            if key in c.images:
                c.skipped += 1
            c.images[key] = msg
            c.wake.set()

    # --- handlers -------------------------------------------------------------------------------
    async def _index(self, _request: web.Request) -> web.Response:
        html = (STATIC / PAGES[self.page]).read_text(encoding="utf-8").replace("{{TITLE}}", _escape(self.title))
        return web.Response(text=html, content_type="text/html", headers={"Cache-Control": "no-store"})

    async def _static(self, request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        path = STATIC / name
        # Only plain files that ship in view/static/: no subfolders, no '..'.
        if "/" in name or name.startswith(".") or path.suffix not in STATIC_TYPES or not path.is_file():
            raise web.HTTPNotFound()
        return web.Response(body=path.read_bytes(), content_type=STATIC_TYPES[path.suffix],
                            headers={"Cache-Control": "no-store"})

    async def _state(self, _request: web.Request) -> web.Response:
        return web.Response(text=self.state_json(), content_type="application/json")

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=MAX_CLIENT_MESSAGE)
        await ws.prepare(request)
        client = _Client(ws)
        client.text = self.state_json()
        client.images = dict(self._last_images)
        client.wake.set()
        self._clients.add(client)
        sender = asyncio.ensure_future(self._send_loop(client))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._report(msg.data)
                elif msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._clients.discard(client)
            sender.cancel()
        return ws

    async def _send_loop(self, c: _Client) -> None:
        try:
            while not c.ws.closed:
                await c.wake.wait()
                c.wake.clear()
                if c.text is not None:
                    text, c.text = c.text, None
                    await c.ws.send_str(text)
                    c.sent_text += 1
                while c.images:
                    key = next(iter(c.images))
                    msg = c.images.pop(key)
                    await c.ws.send_bytes(msg)
                    c.sent_images += 1
        except (ConnectionResetError, RuntimeError, asyncio.CancelledError):
            return  # the page went away; its handler removes it

    def _report(self, data: str) -> None:
        import json

        try:
            report = json.loads(data)
        except ValueError:
            return  # a page sends only JSON reports; anything else is ignored
        if isinstance(report, dict):
            self.reports.append(report)
            del self.reports[:-10_000]


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")
