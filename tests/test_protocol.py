"""The wire protocol: round trips, golden bytes, every validation rule, and decoding fuzz.

The golden messages below are what tests/golden/*.msgpack decode to. A foreign client
(C# MessagePack, C++ msgpack-c) decodes each golden file and must get these values, and
encodes these values and must get the same bytes. Regenerate the files with
`python -m tests.test_protocol` only together with a protocol version bump, or when a
message gains optional keys (these are version 2; Status carries its optional `reason`
and `detail`, added in version 2 without a bump).
"""

import dataclasses
import math
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from coplanar.shared import protocol as P

GOLDEN_DIR = Path(__file__).parent / "golden"

GOLDEN = {
    "Pose": P.Pose(peer="alice", seq=42, t=1765600000.125, state="ok", p=(0.5, 0.4, -0.25),
                 q=(0.0, 0.7071067811865476, 0.0, 0.7071067811865476), scaled=True,
                 mode="collaboration", seat=1, theta=2.0943951023931953),
    "Hull": P.Hull(peer="alice", seq=3, t=1765600000.5, pts=((-0.6, -0.4), (0.6, -0.4), (0.6, 0.4), (-0.6, 0.4)),
                 inliers=812, rms=0.0021, scaled=True, theta=2.0943951023931953),
    "Status": P.Status(peer="alice", t=1765600001.0, state="ok", fps=29.97, scaled=True, scale=0.2543,
                     leader="alice", rejected=0, reason="no_table_plane",
                     detail="tracking at metric scale; looking for the table plane (12 of 25 points)"),
    "Seats": P.Seats(leader="alice", epoch=7, n=3, seats={"alice": 0, "bob": 1, "carol": 2}, t=1765600001.25),
    "Intersection": P.Intersection(leader="alice", epoch=7, t=1765600001.25, members=("alice", "bob"),
                                 pts=((-0.5, -0.4), (0.5, -0.4), (0.5, 0.4), (-0.5, 0.4)), area=0.8),
    "DepthRequest": P.DepthRequest(peer="bob", frame=120, t=1765600002.0, enc="png",
                                 img=bytes(range(16)), points=((320.0, 240.0, 1.25), (100.5, 80.25, 2.0))),
    "DepthReply": P.DepthReply(model="dpt_hybrid_384", frame=120, w=2, h=2, kind="metric", dtype="f16",
                             data=bytes([0x00, 0x3C, 0x00, 0x40, 0x00, 0x42, 0x00, 0x44]),
                             scale=1.5, shift=0.1, infer_ms=53.0, total_ms=61.5,
                             stage_ms={"decode": 1.75, "preprocess": 0.5, "infer": 53.0, "align": 0.25}),
    "DepthError": P.DepthError(error="image could not be decoded"),
    "Preview": P.Preview(peer="alice", seq=7, t=1700000000.25, w=4, h=3, img=b"\xff\xd8\xff\xe0JFIF\xff\xd9"),
}


def write_golden() -> None:
    GOLDEN_DIR.mkdir(exist_ok=True)
    for name, msg in GOLDEN.items():
        (GOLDEN_DIR / f"{name}.msgpack").write_bytes(msg.encode())

DECODERS = [P.Pose, P.Hull, P.Status, P.Seats, P.Intersection, P.DepthRequest, P.DepthReply, P.DepthError,
            P.Preview]


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_bytes_match_encoder_and_decoder(name):
    msg = GOLDEN[name]
    golden = (GOLDEN_DIR / f"{name}.msgpack").read_bytes()
    assert msg.encode() == golden, f"{name} encoding drifted from the golden vector"
    assert type(msg).decode(golden) == msg


def test_every_message_carries_the_version():
    for msg in GOLDEN.values():
        assert msgpack.unpackb(msg.encode())["v"] == P.VERSION == 2


def test_version_1_messages_are_rejected():
    m = _raw("Pose")
    m["v"] = 1
    with pytest.raises(P.ProtocolError, match="unsupported protocol version 1"):
        P.Pose.decode(_pack(m))


def _raw(name):
    return msgpack.unpackb(GOLDEN[name].encode(), raw=False)


def _pack(m):
    return msgpack.packb(m, use_bin_type=True)


def _rejects(cls, m):
    with pytest.raises(P.ProtocolError):
        cls.decode(_pack(m))


def test_unknown_keys_are_ignored():
    m = _raw("Pose")
    m["future_field"] = {"anything": [1, 2, 3]}
    assert P.Pose.decode(_pack(m)) == GOLDEN["Pose"]


@pytest.mark.parametrize("name", ["Pose", "Hull", "Status", "Seats", "Intersection", "DepthRequest", "DepthReply"])
def test_missing_required_key_is_rejected(name):
    # Nullable keys (Pose.seat, Status.scale/leader, DepthReply.scale/shift) are still required;
    # only the keys the description marks optional (DepthRequest.points, Seats.t,
    # Intersection.hull_seqs, Status.reason/detail) may be absent.
    cls = getattr(P, name)
    optional = {f.name for f in P.MESSAGES[name].fields if f.optional} & set(_raw(name))
    for key in _raw(name):
        if key in optional:
            continue
        m = _raw(name)
        del m[key]
        _rejects(cls, m)
    for key in optional:
        m = _raw(name)
        del m[key]
        assert getattr(cls.decode(_pack(m)), key) is None


@pytest.mark.parametrize("key,bad", [
    ("seq", -1), ("seq", 1.5), ("seq", True), ("t", "now"), ("t", math.nan), ("t", math.inf),
    ("state", "flying"), ("mode", "party"), ("scaled", 1), ("peer", "no spaces"), ("peer", "x" * 65),
    ("p", [0.0, 0.0]), ("p", [0.0, math.nan, 0.0]), ("p", [1e4 + 1, 0.0, 0.0]),
    ("q", [0.0, 0.0, 0.0, 1.01]), ("q", [0.0, 0.0, 0.0]), ("seat", -1), ("v", 3), ("v", "2"),
    ("theta", 7.0), ("theta", math.nan), ("theta", None),
])
def test_pose_field_rules(key, bad):
    m = _raw("Pose")
    m[key] = bad
    _rejects(P.Pose, m)


def test_quaternion_tolerance_is_1e3():
    m = _raw("Pose")
    m["q"] = [0.0, 0.0, 0.0, 1.0009]
    assert P.Pose.decode(_pack(m)).q[3] == pytest.approx(1.0009)


def test_polygon_rules():
    m = _raw("Hull")
    m["pts"] = m["pts"][::-1]  # clockwise
    _rejects(P.Hull, m)
    m["pts"] = [[0.0, 0.0], [1.0, 0.0], [0.2, 0.2], [0.0, 1.0]]  # not convex
    _rejects(P.Hull, m)
    m["pts"] = [[0.0, 0.0], [1.0, 0.0]]
    _rejects(P.Hull, m)
    m["pts"] = [[math.cos(a), math.sin(a)] for a in [2 * math.pi * i / 4097 for i in range(4097)]]
    _rejects(P.Hull, m)
    m["pts"] = [[math.cos(a), math.sin(a)] for a in [2 * math.pi * i / 4096 for i in range(4096)]]
    assert len(P.Hull.decode(_pack(m)).pts) == 4096
    inter = _raw("Intersection")
    inter["pts"] = []
    inter["area"] = 0.0
    assert P.Intersection.decode(_pack(inter)).pts == ()


def test_oversized_payload_is_rejected():
    m = _raw("Pose")
    m["padding"] = "x" * 2000
    _rejects(P.Pose, m)


def test_unknown_values_are_skipped_not_built():
    # 1 MiB of empty maps under an unknown key would be a million Python dicts if unpacked.
    m = _raw("DepthRequest")
    m["junk"] = [{}] * (1 << 20)
    payload = _pack(m)
    assert P.DepthRequest.decode(payload) == GOLDEN["DepthRequest"]
    m = _raw("DepthRequest")
    m["peer"] = [{}] * 10_000  # a known scalar field far beyond its budget
    _rejects(P.DepthRequest, m)


def test_trailing_bytes_are_rejected():
    with pytest.raises(P.ProtocolError, match="trailing"):
        P.Pose.decode(GOLDEN["Pose"].encode() + b"\x00")


@pytest.mark.parametrize("name,key,bad", [
    ("Hull", "seq", -3), ("Hull", "inliers", 1.0), ("Hull", "rms", math.nan), ("Hull", "scaled", "yes"),
    ("Hull", "pts", [[0.0, 0.0], [2e4, 0.0], [0.0, 1.0]]), ("Hull", "t", None),
    ("Status", "fps", -1.0), ("Status", "scale", math.inf), ("Status", "rejected", -1), ("Status", "leader", 5),
    ("Status", "state", "OK"),
    ("Intersection", "members", ["ok", "not ok"]), ("Intersection", "area", -1.0), ("Intersection", "epoch", -1),
    ("Intersection", "hull_seqs", [1]), ("Intersection", "hull_seqs", [1, -2]),
    ("Intersection", "hull_seqs", [1, True]), ("Intersection", "hull_seqs", {"alice": 1, "bob": 2}),
    ("Intersection", "hull_seqs", [1, 2, 3]), ("Intersection", "hull_seqs", None),
    ("Seats", "n", 1.5), ("Seats", "seats", [["alice", 0]]), ("Seats", "leader", ""),
    ("DepthRequest", "enc", "gif"), ("DepthRequest", "img", "not bytes"),
    ("DepthRequest", "points", [[1.0, 2.0, math.nan]]), ("DepthRequest", "frame", "7"),
    ("DepthReply", "kind", "absolute"), ("DepthReply", "dtype", "f32"), ("DepthReply", "h", 0),
    ("DepthReply", "stage_ms", [1.0]), ("DepthReply", "stage_ms", {"decode": "1"}),
    ("DepthReply", "stage_ms", {"decode": -1.0}), ("DepthReply", "stage_ms", {"decode": math.inf}),
    ("DepthReply", "stage_ms", {"Decode!": 1.0}),
    ("DepthReply", "stage_ms", {f"s{chr(97 + i)}": 1.0 for i in range(17)}),
])
def test_field_rules_of_every_message(name, key, bad):
    m = _raw(name)
    m[key] = bad
    _rejects(getattr(P, name), m)


def test_star_polygon_that_winds_twice_is_rejected():
    star = [[math.cos(math.radians(a)), math.sin(math.radians(a))] for a in (0, 144, 288, 72, 216)]
    m = _raw("Hull")
    m["pts"] = star
    _rejects(P.Hull, m)


def test_intersection_may_name_the_hull_seqs_it_used_one_per_member():
    named = dataclasses.replace(GOLDEN["Intersection"], hull_seqs=(3, 2**64 - 1))
    assert P.Intersection.decode(named.encode()) == named
    assert msgpack.unpackb(named.encode())["hull_seqs"] == [3, 2**64 - 1]
    assert "hull_seqs" not in msgpack.unpackb(GOLDEN["Intersection"].encode())  # absent: the golden bytes hold


def test_large_but_valid_intersection_and_long_errors():
    m = _raw("Intersection")
    m["pts"] = [[-1e4, -1e4], [1e4, -1e4], [1e4, 1e4], [-1e4, 1e4]]
    m["area"] = 4e8
    assert P.Intersection.decode(_pack(m)).area == 4e8
    err = P.DepthError(error="\N{GRINNING FACE}" * 2000)
    assert isinstance(P.decode_depth_reply(err.encode()), P.DepthError)


def test_room_named_depth_is_reserved():
    with pytest.raises(ValueError, match="reserved"):
        P.key_seats("depth")
    # The rule belongs to rooms, whatever a caller calls its argument, and never to other ids.
    for label in ("room", "--room", "recorder room"):
        with pytest.raises(ValueError, match="reserved"):
            P.check_room("depth", label)
    assert P.check_room("lab") == "lab"
    assert P.check_id("depth", "peer id") == "depth"
    with pytest.raises(ValueError, match="A-Z"):
        P.check_room("a/b")
    for build in (P.key_alive, P.key_pose, P.key_hull, P.key_status):
        with pytest.raises(ValueError, match="reserved"):
            build("depth", "alice")
    for build in (P.key_alive_all, P.key_seats, P.key_intersection, P.key_room_all):
        with pytest.raises(ValueError, match="reserved"):
            build("depth")


# Every message with every optional key set: what a full encoding holds.
FULL = {
    **GOLDEN,
    "Seats": GOLDEN["Seats"],
    "Intersection": dataclasses.replace(GOLDEN["Intersection"], hull_seqs=(3, 4)),
    "Hull": dataclasses.replace(GOLDEN["Hull"], table="rectangle"),
}


@pytest.mark.parametrize("name", sorted(P.MESSAGES))
def test_encoded_keys_are_the_declared_fields(name):
    spec = P.MESSAGES[name]
    full = FULL[name]
    assert list(msgpack.unpackb(full.encode())) == [f.name for f in spec.fields]  # the same keys, in wire order
    bare = dataclasses.replace(full, **{f.name: None for f in spec.fields if f.optional})
    assert set(msgpack.unpackb(bare.encode())) == spec.required
    assert type(full).decode(bare.encode()) == bare
    assert P.FIELDS[name] >= spec.names
    schema = P.SCHEMAS.get(f"coplanar.{name}")
    if schema is not None and name != "DepthReply":
        assert list(schema["properties"]) == [f.name for f in spec.fields]
        assert set(schema["required"]) == spec.required


@pytest.mark.parametrize("name", sorted(P.MESSAGES))
def test_the_field_skipping_reader_keeps_every_declared_field(name, monkeypatch):
    # Large payloads are read key by key, keeping only the declared keys; every message must survive
    # that path too (Intersection.hull_seqs did not: the reader's key table lacked it).
    monkeypatch.setattr(P, "_SMALL_PAYLOAD", 0)
    full = FULL[name]
    assert type(full).decode(full.encode()) == full


def test_status_reason_and_detail_are_optional():
    m = _raw("Status")
    del m["reason"], m["detail"]
    old = P.Status.decode(_pack(m))  # what a sender without the keys sends
    assert old.reason is None and old.detail is None
    assert old == dataclasses.replace(GOLDEN["Status"], reason=None, detail=None)
    m["reason"], m["detail"] = None, None
    assert P.Status.decode(_pack(m)) == old


@pytest.mark.parametrize("key,bad", [
    ("reason", "Not_OK"), ("reason", ""), ("reason", "x" * 33), ("reason", "tracking lost"), ("reason", 3),
    ("detail", "x" * 201), ("detail", b"bytes"), ("detail", 1.0),
])
def test_status_reason_and_detail_rules(key, bad):
    m = _raw("Status")
    m[key] = bad
    _rejects(P.Status, m)


def test_status_detail_is_trimmed_to_fit_the_size_limit():
    longest = dataclasses.replace(GOLDEN["Status"], peer="p" * 64, leader="l" * 64, rejected=2**64 - 1,
                                  reason="r" * 32, detail="\N{GRINNING FACE}" * 300)
    payload = longest.encode()
    assert len(payload) <= P.MAX_BYTES["Status"]
    decoded = P.Status.decode(payload)
    assert decoded.detail == "\N{GRINNING FACE}" * (P.MAX_DETAIL_BYTES // 4)
    assert P.check_reason("waiting_for_marker") == "waiting_for_marker"
    with pytest.raises(ValueError, match="a-z"):
        P.check_reason("Waiting")


def test_depth_worker_keys_build_and_parse():
    assert P.parse_key("coplanar/depth/dpt_hybrid_384/reply").worker is None  # a recorded channel, not a worker
    assert P.key_depth_worker("dpt_hybrid_384", "gpu-box-1") == "coplanar/depth/dpt_hybrid_384/gpu-box-1"
    assert P.key_depth_workers("dpt_hybrid_384") == "coplanar/depth/dpt_hybrid_384/*"
    parsed = P.parse_key(P.key_depth_worker("dpt_hybrid_384", "gpu-box-1"))
    assert parsed == P.ParsedKey(None, None, "depth", "dpt_hybrid_384", "gpu-box-1")
    # A worker key names no room peer: callers take `peer` for the sender (a recorded worker token must
    # not join a room's live peers), and it carries no publication to decode.
    assert parsed.peer is None and parsed.room is None
    with pytest.raises(P.ProtocolError, match="no publication"):
        P.decode_for_key(P.key_depth_worker("m", "w"), GOLDEN["Pose"].encode())
    for bad in ["coplanar/depth", "coplanar/depth/m/w/x", "coplanar/depth/m/bad id", "coplanar/depth//w",
                "coplanar/depth/peer/alice/pose", "coplanar/depth/alive/x/y"]:
        with pytest.raises(P.ProtocolError):
            P.parse_key(bad)
    for model, worker in (("m", "a/b"), ("m", ""), ("m", "x" * 65), ("bad model", "w")):
        with pytest.raises(ValueError):
            P.key_depth_worker(model, worker)


def test_seats_rules():
    m = _raw("Seats")
    m["seats"] = {"alice": 0, "bob": 0}
    _rejects(P.Seats, m)
    m["seats"] = {"alice": 3}
    _rejects(P.Seats, m)
    m["seats"] = {"bad id!": 0}
    _rejects(P.Seats, m)


def test_depth_reply_data_length_must_match_shape():
    m = _raw("DepthReply")
    m["w"] = 3
    _rejects(P.DepthReply, m)


def test_depth_request_points_as_an_array_are_the_same_bytes_and_decode_to_one():
    req = GOLDEN["DepthRequest"]
    as_array = dataclasses.replace(req, points=np.array(req.points))
    assert as_array.encode() == req.encode()
    got = P.DepthRequest.decode(req.encode(), points_array=True).points
    assert isinstance(got, np.ndarray) and got.dtype == np.float64 and not got.flags.writeable
    np.testing.assert_array_equal(got, np.array(req.points))
    m = _raw("DepthRequest")
    m["points"] = []
    assert P.DepthRequest.decode(_pack(m), points_array=True).points.shape == (0, 3)
    m["points"] = [[1.0, 2.0, "3"]]
    with pytest.raises(P.ProtocolError):
        P.DepthRequest.decode(_pack(m), points_array=True)


def test_depth_reply_or_error():
    assert isinstance(P.decode_depth_reply(GOLDEN["DepthReply"].encode()), P.DepthReply)
    err = P.decode_depth_reply(GOLDEN["DepthError"].encode())
    assert isinstance(err, P.DepthError) and "decoded" in err.error


def test_keys_build_and_parse():
    assert P.key_pose("lab", "alice") == "coplanar/lab/peer/alice/pose"
    assert P.parse_key("coplanar/lab/peer/alice/hull") == P.ParsedKey("lab", "alice", "hull")
    assert P.parse_key("coplanar/lab/alive/bob") == P.ParsedKey("lab", "bob", "alive")
    assert P.parse_key("coplanar/lab/seats") == P.ParsedKey("lab", None, "seats")
    assert P.parse_key(P.key_depth("dpt_hybrid_384")) == P.ParsedKey(None, None, "depth", "dpt_hybrid_384")
    assert P.key_room_all("lab") == "coplanar/lab/**"
    for bad in ["other/lab/seats", "coplanar/lab/peer/alice", "coplanar/l a b/seats", "coplanar/lab/peer/a/x"]:
        with pytest.raises(P.ProtocolError):
            P.parse_key(bad)
    with pytest.raises(ValueError):
        P.key_pose("lab", "a/b")


@pytest.mark.parametrize("name,topic", [("Pose", "pose"), ("Hull", "hull"), ("Status", "status")])
def test_spoofed_sender_is_rejected(name, topic):
    payload = GOLDEN[name].encode()  # peer "alice"
    assert P.decode_for_key(f"coplanar/lab/peer/alice/{topic}", payload) == GOLDEN[name]
    with pytest.raises(P.ProtocolError, match="published on"):
        P.decode_for_key(f"coplanar/lab/peer/bob/{topic}", payload)


def test_schemas_cover_every_topic():
    for topic, name in P.TOPIC_SCHEMA.items():
        schema = P.SCHEMAS[name]
        assert schema["title"] == name
        assert set(schema["required"]) <= set(schema["properties"])
        assert P.MESSAGE_CLASSES[topic].TYPE == name.split(".")[1]


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=512), cls=st.sampled_from(DECODERS))
def test_random_bytes_only_raise_protocol_error(data, cls):
    try:
        cls.decode(data)
    except P.ProtocolError:
        pass


_json_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**64), max_value=2**64), st.floats(allow_nan=True),
    st.text(max_size=8), st.binary(max_size=8),
)
_values = st.recursive(_json_leaf, lambda c: st.one_of(st.lists(c, max_size=5),
                                                        st.dictionaries(st.text(max_size=5), c, max_size=5)),
                       max_leaves=20)


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(sorted(GOLDEN)), key_choice=st.integers(0, 100), value=_values,
       flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=4))
def test_mutated_messages_only_raise_protocol_error(name, key_choice, value, flips):
    cls = type(GOLDEN[name])
    m = _raw(name)
    keys = sorted(m)
    m[keys[key_choice % len(keys)]] = value
    try:
        payload = bytearray(_pack(m))
    except (OverflowError, ValueError, TypeError):
        return  # the value itself cannot be msgpack-encoded; nothing reaches the wire
    for pos, byte in flips:
        payload[pos % len(payload)] = byte
    for decode in (cls.decode, P.decode_depth_reply, lambda b: P.decode_for_key("coplanar/r/peer/alice/pose", b)):
        try:
            decode(bytes(payload))
        except P.ProtocolError:
            pass


if __name__ == "__main__":
    write_golden()
