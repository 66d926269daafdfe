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
| recorded frame | `/coplanar/<peer>/image` (frame `<peer>_camera`) | CompressedImage |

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

from shared.errors import UserError
from shared.protocol import Hull, Intersection, Pose, ProtocolError, decode_for_key
from shared.recording import KIND_FRAME, KIND_PUBLICATION, METADATA_NAME, Recording, decode_map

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


def _entity(ts: dict, entity_id: str, pts, colour: tuple[float, float, float], thickness: float) -> dict:
    return {
        "timestamp": ts, "frame_id": SHARED_FRAME, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False, "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "triangles": [], "texts": [], "models": [],
        "lines": [{
            "type": 1,  # LINE_LOOP: the polygon closes by itself
            "pose": _IDENTITY, "thickness": thickness, "scale_invariant": True,
            "points": [{"x": float(x), "y": 0.0, "z": float(z)} for x, z in pts],
            "color": {"r": colour[0], "g": colour[1], "b": colour[2], "a": 1.0}, "colors": [], "indices": [],
        }],
    }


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
    colours: dict[str, tuple[float, float, float]] = {}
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
                fox.put(f"/coplanar/{m['peer']}/image", "CompressedImage", {
                    "timestamp": ts, "frame_id": f"{m['peer']}_camera",
                    "data": base64.b64encode(m["img"]).decode("ascii"), "format": str(m.get("enc", "jpeg")),
                }, msg.log_time_ns, msg.publish_time_ns)
                continue
            if msg.kind != KIND_PUBLICATION:
                continue
            try:
                decoded = decode_for_key(msg.topic, msg.data)
            except ProtocolError:
                continue
            if isinstance(decoded, Pose):
                if decoded.state != "ok":
                    continue  # p and q of a peer that is not tracking say nothing
                fox.put("/tf", "FrameTransform", {
                    "timestamp": ts, "parent_frame_id": SHARED_FRAME, "child_frame_id": f"{decoded.peer}_camera",
                    "translation": _xyz(decoded.p), "rotation": _quat(decoded.q),
                }, msg.log_time_ns, msg.publish_time_ns)
                fox.put(f"/coplanar/{decoded.peer}/pose", "PoseInFrame", {
                    "timestamp": ts, "frame_id": SHARED_FRAME,
                    "pose": {"position": _xyz(decoded.p), "orientation": _quat(decoded.q)},
                }, msg.log_time_ns, msg.publish_time_ns)
            elif isinstance(decoded, Hull):
                colour = colours.setdefault(decoded.peer, TABLE_COLOURS[len(colours) % len(TABLE_COLOURS)])
                fox.put("/coplanar/tables", "SceneUpdate", {
                    "deletions": [], "entities": [_entity(ts, f"table/{decoded.peer}", decoded.pts, colour, 2.0)],
                }, msg.log_time_ns, msg.publish_time_ns)
            elif isinstance(decoded, Intersection):
                if decoded.pts:
                    update = {"deletions": [], "entities": [_entity(ts, "shared_area", decoded.pts, (0, 0, 0), 4.0)]}
                else:
                    update = {"deletions": [{"timestamp": ts, "type": 0, "id": "shared_area"}], "entities": []}
                fox.put("/coplanar/shared_area", "SceneUpdate", update, msg.log_time_ns, msg.publish_time_ns)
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
