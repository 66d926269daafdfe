"""`coplanar export IN.mcap OUT.mcap --foxglove`: the session in Foxglove's own JSON schemas.

Foxglove opens a JSON channel with no plugin when the schema name is the title of one of
its schemas (e.g. `foxglove.SceneUpdate`), the schema encoding is `jsonschema`, the
channel's message encoding `json`, and timestamps are `{sec, nsec}`. The schemas used are
in recorder/foxglove_schemas/ (from the published definitions). Everything is in the
shared frame P' (frame id `shared`, y is the table normal):

| coplanar | Foxglove topic | schema |
|---|---|---|
| Pose (state ok) | `/tf` (child `<peer>_camera`) and `/coplanar/<peer>/pose` | FrameTransform, PoseInFrame |
| Hull | `/coplanar/tables` (entity `table/<peer>`, a line loop at y = 0) | SceneUpdate |
| Intersection | `/coplanar/shared_area` (entity `shared_area`; deleted when empty) | SceneUpdate |
| first ok Pose of a peer | `/coplanar/avatars` (`avatar/<peer>`: a frustum locked to `<peer>_camera`) | SceneUpdate |
| Preview | `/coplanar/<peer>/preview` (frame `<peer>_camera`) | CompressedImage |
| recorded frame | `/coplanar/<peer>/image` (frame `<peer>_camera`) | CompressedImage |

`FoxgloveMapping` is that table in code; the live Foxglove server (`coplanar view --foxglove`,
view/foxglove_live.py) uses the same one.

Timestamps are the senders' `t` (publish time); each message keeps its recorded log time.
"""

from __future__ import annotations

import argparse
import base64
import json
import signal
import sys
from pathlib import Path

from mcap.writer import Writer

from coplanar.shared.errors import UserError
from coplanar.shared.protocol import Hull, Intersection, Pose, Preview, ProtocolError, decode_for_key
from coplanar.shared.recording import KIND_FRAME, KIND_PUBLICATION, METADATA_NAME, Recording, decode_map

SCHEMA_DIR = Path(__file__).with_name("foxglove_schemas")
SHARED_FRAME = "shared"
TABLE_COLOURS = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
                 (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5)]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, metavar="IN.mcap", help="coplanar recording")
    parser.add_argument("output", type=Path, metavar="OUT.mcap", help="file to write")
    parser.add_argument("--foxglove", action="store_true", required=True,
                        help="write Foxglove JSON schemas (FrameTransform, PoseInFrame, SceneUpdate, CompressedImage)")


def load_schema(name: str) -> dict:
    """One of the Foxglove schemas shipped in recorder/foxglove_schemas/, by short name."""
    return json.loads((SCHEMA_DIR / f"{name}.json").read_text())


def stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _xyz(p) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _quat(q) -> dict[str, float]:
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _colour(c: tuple[float, float, float]) -> dict[str, float]:
    return {"r": float(c[0]), "g": float(c[1]), "b": float(c[2]), "a": 1.0}


def _line(kind: int, points, colour: tuple[float, float, float], thickness: float) -> dict:
    return {"type": kind, "pose": _IDENTITY, "thickness": thickness, "scale_invariant": True,
            "points": [_xyz(p) for p in points], "color": _colour(colour), "colors": [], "indices": []}


def _entity(ts: dict, entity_id: str, frame_id: str, lines: list[dict], frame_locked: bool = False) -> dict:
    return {
        "timestamp": ts, "frame_id": frame_id, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": frame_locked, "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "triangles": [], "texts": [], "models": [],
        "lines": lines,
    }


def _polygon_entity(ts: dict, entity_id: str, pts, colour: tuple[float, float, float], thickness: float) -> dict:
    # LINE_LOOP: the polygon closes by itself; polygons are (x, z) on the table plane y = 0.
    return _entity(ts, entity_id, SHARED_FRAME, [_line(1, [(x, 0.0, z) for x, z in pts], colour, thickness)])


# A camera frustum in the camera's own frame (OpenCV: x right, y down, z forward): the apex at the
# optical centre, a 4:3 rectangle FRUSTUM_DEPTH_M ahead, drawn as a LINE_LIST (pairs of points).
FRUSTUM_DEPTH_M = 0.12
_FX, _FY, _FZ = 0.08, 0.06, FRUSTUM_DEPTH_M
_CORNERS = [(-_FX, -_FY, _FZ), (_FX, -_FY, _FZ), (_FX, _FY, _FZ), (-_FX, _FY, _FZ)]
FRUSTUM_SEGMENTS = ([p for c in _CORNERS for p in ((0.0, 0.0, 0.0), c)]
                    + [p for i in range(4) for p in (_CORNERS[i], _CORNERS[(i + 1) % 4])]
                    + [(-_FX / 2, -_FY, _FZ), (0.0, -1.6 * _FY, _FZ), (0.0, -1.6 * _FY, _FZ), (_FX / 2, -_FY, _FZ)])


def camera_frame(peer: str) -> str:
    return f"{peer}_camera"


class FoxgloveMapping:
    """The one mapping from coplanar's messages to Foxglove's, for `export --foxglove` and `view --foxglove`.

    Each method returns `(topic, schema, message)` triples, `schema` a short name of
    recorder/foxglove_schemas/ and `message` the JSON object. It keeps one colour per peer
    (in the order peers first appear), so a table and an avatar of one peer match.
    """

    AVATARS = "/coplanar/avatars"
    TABLES = "/coplanar/tables"
    SHARED_AREA = "/coplanar/shared_area"

    def __init__(self) -> None:
        self.colours: dict[str, tuple[float, float, float]] = {}

    def colour(self, peer: str) -> tuple[float, float, float]:
        return self.colours.setdefault(peer, TABLE_COLOURS[len(self.colours) % len(TABLE_COLOURS)])

    def pose(self, peer: str, p, q, ts: dict) -> list[tuple[str, str, dict]]:
        """A tracked camera: its transform under `shared` on /tf and its pose; the caller skips poses not `ok`."""
        return [
            ("/tf", "FrameTransform", {"timestamp": ts, "parent_frame_id": SHARED_FRAME,
                                       "child_frame_id": camera_frame(peer), "translation": _xyz(p),
                                       "rotation": _quat(q)}),
            (f"/coplanar/{peer}/pose", "PoseInFrame", {"timestamp": ts, "frame_id": SHARED_FRAME,
                                                       "pose": {"position": _xyz(p), "orientation": _quat(q)}}),
        ]

    def avatar_entity(self, peer: str, ts: dict) -> dict:
        """A peer's avatar: its camera frustum, locked to its camera frame (it follows the /tf transforms)."""
        return _entity(ts, f"avatar/{peer}", camera_frame(peer),
                       [_line(2, FRUSTUM_SEGMENTS, self.colour(peer), 3.0)], frame_locked=True)

    def avatars(self, peers, ts: dict, gone=()) -> tuple[str, str, dict]:
        """One SceneUpdate with the avatars of `peers` and deletions of the `gone` ones."""
        return (self.AVATARS, "SceneUpdate", {
            "deletions": [{"timestamp": ts, "type": 0, "id": f"avatar/{p}"} for p in gone],
            "entities": [self.avatar_entity(p, ts) for p in peers]})

    def table(self, peer: str, pts, ts: dict) -> tuple[str, str, dict]:
        """A peer's table hull in P' (entity `table/<peer>`, a line loop at y = 0)."""
        return (self.TABLES, "SceneUpdate", {
            "deletions": [], "entities": [_polygon_entity(ts, f"table/{peer}", pts, self.colour(peer), 2.0)]})

    def table_gone(self, peer: str, ts: dict) -> tuple[str, str, dict]:
        return (self.TABLES, "SceneUpdate", {"deletions": [{"timestamp": ts, "type": 0, "id": f"table/{peer}"}],
                                             "entities": []})

    def shared_area(self, pts, ts: dict) -> tuple[str, str, dict]:
        """The leader's intersection (entity `shared_area`), deleted when the tables do not overlap."""
        if pts:
            return (self.SHARED_AREA, "SceneUpdate",
                    {"deletions": [], "entities": [_polygon_entity(ts, "shared_area", pts, (0, 0, 0), 4.0)]})
        return (self.SHARED_AREA, "SceneUpdate",
                {"deletions": [{"timestamp": ts, "type": 0, "id": "shared_area"}], "entities": []})

    def image(self, topic: str, peer: str, img: bytes, enc: str, ts: dict) -> tuple[str, str, dict]:
        return (topic, "CompressedImage", {"timestamp": ts, "frame_id": camera_frame(peer),
                                           "data": base64.b64encode(img).decode("ascii"), "format": str(enc)})

    def message(self, decoded, ts: dict) -> list[tuple[str, str, dict]]:
        """What a decoded publication becomes as it was sent (no re-expression under newer seats)."""
        if isinstance(decoded, Pose):
            # p and q of a peer that is not tracking say nothing.
            return self.pose(decoded.peer, decoded.p, decoded.q, ts) if decoded.state == "ok" else []
        if isinstance(decoded, Hull):
            return [self.table(decoded.peer, decoded.pts, ts)]
        if isinstance(decoded, Intersection):
            return [self.shared_area(decoded.pts, ts)]
        if isinstance(decoded, Preview):
            return [self.image(f"/coplanar/{decoded.peer}/preview", decoded.peer, decoded.img, decoded.enc, ts)]
        return []


class FoxgloveWriter:
    """Registers each Foxglove schema and channel once and writes JSON messages."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def put(self, topic: str, schema: str, message: dict, log_time: int, publish_time: int) -> None:
        channel = self.channels.get(topic)
        if channel is None:
            schema_id = self.schemas.get(schema)
            if schema_id is None:
                doc = load_schema(schema)
                schema_id = self.writer.register_schema(name=doc["title"], encoding="jsonschema",
                                                        data=json.dumps(doc).encode())
                self.schemas[schema] = schema_id
            channel = self.writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
            self.channels[topic] = channel
        self.writer.add_message(channel_id=channel, log_time=log_time, publish_time=publish_time,
                                data=json.dumps(message, separators=(",", ":")).encode())
        self.counts[topic] = self.counts.get(topic, 0) + 1


def export_foxglove(recording: Recording, out: Path) -> dict[str, int]:
    """Write `out`; returns the message count per Foxglove topic."""
    try:
        stream = open(out, "wb")  # noqa: SIM115 - closed below, after finish()
    except OSError as exc:
        raise UserError(f"cannot create {out} ({exc.strerror}); pick a writable path") from None
    mapping = FoxgloveMapping()
    with_avatar: set[str] = set()
    with stream:
        writer = Writer(stream)
        writer.start(profile="", library="coplanar export --foxglove")
        fox = FoxgloveWriter(writer)
        metadata_written = False
        for msg in recording.messages():
            if not metadata_written and METADATA_NAME in recording.metadata:
                writer.add_metadata(METADATA_NAME, recording.metadata[METADATA_NAME])
                metadata_written = True
            ts = stamp(msg.publish_time_ns)
            if msg.kind == KIND_FRAME:
                m = decode_map(msg.data)
                if m is None or not isinstance(m.get("img"), bytes) or not isinstance(m.get("peer"), str):
                    continue
                fox.put(*mapping.image(f"/coplanar/{m['peer']}/image", m["peer"], m["img"],
                                       str(m.get("enc", "jpeg")), ts), msg.log_time_ns, msg.publish_time_ns)
                continue
            if msg.kind != KIND_PUBLICATION:
                continue
            try:
                decoded = decode_for_key(msg.topic, msg.data)
            except ProtocolError:
                continue
            out = mapping.message(decoded, ts)
            if out and isinstance(decoded, Pose) and decoded.peer not in with_avatar:
                # The avatar is locked to the peer's camera frame: one entity follows every /tf after it.
                with_avatar.add(decoded.peer)
                out.append(mapping.avatars([decoded.peer], ts))
            for topic, schema, message in out:
                fox.put(topic, schema, message, msg.log_time_ns, msg.publish_time_ns)
        writer.finish()
    return fox.counts


def run(args: argparse.Namespace) -> int:
    # A table piped into `head` should end quietly, not with a BrokenPipeError traceback.
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    recording = Recording(args.input)
    if args.output.resolve() == recording.path.resolve():
        raise UserError(f"the export would overwrite its input {args.output}; pick another output path")
    counts = export_foxglove(recording, args.output)
    if recording.damage:
        print(f"coplanar export: warning: {recording.damage}", file=sys.stderr)
    for topic, n in sorted(counts.items()):
        print(f"{topic:<40} {n:>7}")
    print(f"wrote {args.output}: {sum(counts.values())} messages on {len(counts)} Foxglove channels", file=sys.stderr)
    return 0
