"""`coplanar export --foxglove` on a recording with every kind it converts, frames included."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from pathlib import Path

import jsonschema
from mcap.reader import make_reader

from coplanar.recorder.export import load_schema
from coplanar.shared.protocol import Hull, Intersection, Pose, key_hull, key_intersection, key_pose
from coplanar.shared.recording import SessionWriter

ROOT = Path(__file__).resolve().parents[1]
ROOM = "fox"
T0 = 1_800_000_000.0
JPEG = b"\xff\xd8\xff\xe0 not really a jpeg, Foxglove only needs the bytes \xff\xd9"


def _recording(path: Path) -> None:
    table = ((-0.6, -0.4), (0.6, -0.4), (0.6, 0.4), (-0.6, 0.4))
    with SessionWriter(path, ROOM) as w:
        for i in range(5):
            state = "lost" if i == 3 else "ok"
            pose = Pose("alice", i, T0 + i / 30, state, (0.5, 0.4, 0.1 * i), (0.0, 0.0, 0.0, 1.0), True,
                        "collaboration", 0)
            w.write(key_pose(ROOM, "alice"), pose.encode(), int((T0 + i / 30 + 0.002) * 1e9))
            w.write_frame("alice", i, JPEG, T0 + i / 30, int((T0 + i / 30 + 0.003) * 1e9))
        w.write(key_hull(ROOM, "alice"), Hull("alice", 0, T0, table, 400, 0.003, True).encode())
        w.write(key_intersection(ROOM), Intersection("alice", 2, T0, ("alice",), table, 0.96).encode())
        w.write(key_intersection(ROOM), Intersection("alice", 3, T0 + 1, (), (), 0.0).encode())


def test_export_converts_poses_tables_areas_and_frames_and_validates(tmp_path):
    src, out = tmp_path / "session.mcap", tmp_path / "foxglove.mcap"
    _recording(src)
    result = subprocess.run([sys.executable, "-m", "coplanar", "export", str(src), str(out), "--foxglove"], cwd=ROOT,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    validators = {}
    for name in ("FrameTransform", "PoseInFrame", "SceneUpdate", "CompressedImage"):
        doc = load_schema(name)
        jsonschema.Draft202012Validator.check_schema(doc)
        validators[doc["title"]] = jsonschema.Draft202012Validator(doc)
    by_topic: dict[str, list[tuple[str, dict, int]]] = {}
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert [m.name for m in reader.iter_metadata()] == ["coplanar"]
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            body = json.loads(message.data)
            validators[schema.name].validate(body)
            by_topic.setdefault(channel.topic, []).append((schema.name, body, message.publish_time))
    # The lost pose says nothing about where the camera is: 4 of 5 poses exported.
    assert [s for s, _, _ in by_topic["/tf"]] == ["foxglove.FrameTransform"] * 4
    assert [s for s, _, _ in by_topic["/coplanar/alice/pose"]] == ["foxglove.PoseInFrame"] * 4
    _, tf, publish_ns = by_topic["/tf"][1]
    assert tf["parent_frame_id"] == "shared" and tf["child_frame_id"] == "alice_camera"
    assert tf["translation"] == {"x": 0.5, "y": 0.4, "z": 0.1}
    assert tf["timestamp"]["sec"] * 10**9 + tf["timestamp"]["nsec"] == publish_ns
    images = by_topic["/coplanar/alice/image"]
    assert len(images) == 5 and images[0][0] == "foxglove.CompressedImage"
    assert base64.b64decode(images[0][1]["data"]) == JPEG and images[0][1]["format"] == "jpeg"
    (_, table, _), = by_topic["/coplanar/tables"]
    line = table["entities"][0]["lines"][0]
    assert line["type"] == 1 and [(p["x"], p["z"]) for p in line["points"]] == [(-0.6, -0.4), (0.6, -0.4),
                                                                               (0.6, 0.4), (-0.6, 0.4)]
    (_, area, _), (_, gone, _) = by_topic["/coplanar/shared_area"]
    assert area["entities"][0]["id"] == "shared_area" and area["deletions"] == []
    assert gone["entities"] == [] and gone["deletions"][0]["id"] == "shared_area"  # empty intersection: removed
