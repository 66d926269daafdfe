"""`coplanar view --foxglove PORT`: the room in Foxglove, live, through the Foxglove SDK's WebSocket server.

It takes the RoomModel's snapshots and previews and logs them with recorder/export.py's
`FoxgloveMapping` (the one mapping `coplanar export --foxglove` uses, so a live session and
an exported recording look the same in Foxglove), as JSON on channels whose schema is the
published Foxglove JSON schema (schema name = its title, e.g. `foxglove.SceneUpdate`):

- each new pose: `/tf` (`shared` → `<peer>_camera`) and `/coplanar/<peer>/pose`;
- tables (`/coplanar/tables`), the shared area (`/coplanar/shared_area`) and the avatars
  (`/coplanar/avatars`: every live peer's camera frustum, locked to its camera frame, and
  deletions of the ones gone) when they change and once a second: the SDK's server keeps
  no history, so a Foxglove client that subscribes late gets the scene within a second;
- each preview: `/coplanar/<peer>/preview` (CompressedImage).

A private `foxglove.Context` keeps its channels apart from anything else in the process.
"""

from __future__ import annotations

import json
import logging
import threading
import time

from coplanar.recorder.export import FoxgloveMapping, load_schema, stamp
from coplanar.shared.protocol import Preview
from coplanar.shared.recording import seconds_to_ns

log = logging.getLogger("coplanar.view")

SCENE_PERIOD_S = 1.0


class FoxgloveLive:
    """A Foxglove WebSocket server on host:port fed by a RoomModel (add `on_snapshot`/`on_preview`)."""

    def __init__(self, room: str, host: str = "127.0.0.1", port: int = 8765) -> None:
        import foxglove

        self._foxglove = foxglove
        self.ctx = foxglove.Context()
        self.server = foxglove.start_server(name=f"coplanar room {room}", host=host, port=port, context=self.ctx)
        self.port = self.server.port
        self.mapping = FoxgloveMapping()
        self._channels: dict[str, object] = {}
        self._schemas: dict[str, dict] = {}
        self._lock = threading.Lock()  # snapshots and previews come from one thread, but close() from another
        self._seqs: dict[str, int] = {}
        self._scene_key: str | None = None
        self._scene_t = 0.0
        self._avatars: set[str] = set()
        self._tables: set[str] = set()
        self.logged: dict[str, int] = {}
        self._closed = False

    def _log(self, topic: str, schema: str, message: dict, log_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            doc = self._schemas.get(schema)
            if doc is None:
                doc = self._schemas[schema] = load_schema(schema)
            ch = self._channels[topic] = self._foxglove.Channel(topic, schema=doc, context=self.ctx)
        ch.log(message, log_time=log_ns)
        self.logged[topic] = self.logged.get(topic, 0) + 1

    def on_snapshot(self, snap: dict, _text: str) -> None:
        with self._lock:
            if self._closed:
                return
            now = time.time()
            now_ns = time.time_ns()
            for p in snap["peers"]:
                pose = p["pose"]
                if pose is None or self._seqs.get(p["id"]) == pose["seq"]:
                    continue
                self._seqs[p["id"]] = pose["seq"]
                ts = stamp(seconds_to_ns(pose["t"]))
                for topic, schema, message in self.mapping.pose(p["id"], (pose["x"], pose["y"], pose["z"]),
                                                                pose["q"], ts):
                    self._log(topic, schema, message, now_ns)
            tables = {p["id"]: p["hull"] for p in snap["peers"] if p["hull"] and p["alive"]}
            avatars = sorted(p["id"] for p in snap["peers"] if p["alive"] and p["pose"] is not None)
            area = snap["shared_area"]["pts"] if snap["shared_area"] else []
            key = json.dumps([tables, avatars, area])
            if key == self._scene_key and now - self._scene_t < SCENE_PERIOD_S:
                return
            self._scene_key, self._scene_t = key, now
            ts = stamp(now_ns)
            for peer, pts in tables.items():
                self._log(*self.mapping.table(peer, pts, ts), now_ns)
            for peer in sorted(self._tables - set(tables)):
                self._log(*self.mapping.table_gone(peer, ts), now_ns)
            self._tables = set(tables)
            self._log(*self.mapping.shared_area(area, ts), now_ns)
            self._log(*self.mapping.avatars(avatars, ts, gone=sorted(self._avatars - set(avatars))), now_ns)
            self._avatars = set(avatars)

    def on_preview(self, msg: Preview) -> None:
        with self._lock:
            if self._closed:
                return
            for topic, schema, message in self.mapping.message(msg, stamp(seconds_to_ns(msg.t))):
                self._log(topic, schema, message, time.time_ns())

    def close(self) -> None:
        with self._lock:
            self._closed = True
        self.server.stop()
