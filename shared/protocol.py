"""The coplanar wire protocol, version 2 (docs/PROTOCOL.md): typed messages, key expressions, validation.

Every message is a msgpack map with string keys and `v: 2`. Version 2 is version 1 plus
`theta` on Pose and Hull — the seat rotation the sender applied, so a receiver knows
which P' a message is in while seats change — and a reserved room name `depth`. Each
message's keys are described once (`MESSAGES`): encoding, decoding, the size limits and the
MCAP schemas all follow that description. Decoding validates exactly
what the protocol says — required keys, types, finite numbers, unit quaternions,
positions within 1e4, polygons of at most 4096 points, a size limit per type — and
raises `ProtocolError`, and nothing else, for anything it rejects, so a caller can count
rejections with a single `except`. Unknown keys are ignored (forward compatibility).

Encoding is deterministic (fixed key order, floats always as float64), which is what
lets `tests/golden/` hold byte vectors a C# or C++ client can test against.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import msgpack
import numpy as np

from coplanar.shared.geometry import MODES

VERSION = 2

_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
MAX_POLYGON_POINTS = 4096
MAX_SEATS = 4096
MAX_MEMBERS = 4096
MAX_POSITION = 1e4
QUATERNION_NORM_TOLERANCE = 1e-3
MAX_DEPTH_POINTS = 65536
MAX_IMAGE_SIDE = 8192
UINT64_MAX = 2**64 - 1
MAX_THETA = 2.0 * math.pi + 1e-9  # seat angles are 2π·seat/n, in [0, 2π)

STATES = ("init", "ok", "lost")
IMAGE_ENCODINGS = ("jpeg", "png")
DEPTH_KINDS = ("inverse_relative", "metric")
DEPTH_DTYPES = ("f16",)

class ProtocolError(ValueError):
    """A message that does not follow PROTOCOL.md; the one error decoding raises."""


# ----------------------------------------------------------------------------- validation


def _require(m: dict, key: str) -> Any:
    if key not in m:
        raise ProtocolError(f"missing required key {key!r}")
    return m[key]


def _int(m: dict, key: str, lo: int = -(2**63), hi: int = UINT64_MAX) -> int:
    value = _require(m, key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"{key!r} must be an integer")
    if not lo <= value <= hi:
        raise ProtocolError(f"{key!r} out of range [{lo}, {hi}]")
    return value


def _opt_int(m: dict, key: str, lo: int, hi: int) -> int | None:
    """A key that must be present but may be nil."""
    if _require(m, key) is None:
        return None
    return _int(m, key, lo, hi)


def _finite(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(f"{what} must be a number")
    f = float(value)
    if not math.isfinite(f):
        raise ProtocolError(f"{what} must be finite")
    return f


def _float(m: dict, key: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    f = _finite(_require(m, key), repr(key))
    if not lo <= f <= hi:
        raise ProtocolError(f"{key!r} out of range [{lo}, {hi}]")
    return f


def _opt_float(m: dict, key: str, lo: float = -math.inf, hi: float = math.inf) -> float | None:
    """A key that must be present but may be nil."""
    if _require(m, key) is None:
        return None
    return _float(m, key, lo, hi)


def _bool(m: dict, key: str) -> bool:
    value = _require(m, key)
    if not isinstance(value, bool):
        raise ProtocolError(f"{key!r} must be a boolean")
    return value


def _str(m: dict, key: str, max_len: int = 256) -> str:
    value = _require(m, key)
    if not isinstance(value, str):
        raise ProtocolError(f"{key!r} must be a string")
    if len(value) > max_len:
        raise ProtocolError(f"{key!r} longer than {max_len} characters")
    return value


def _enum(m: dict, key: str, allowed: tuple[str, ...]) -> str:
    value = _str(m, key)
    if value not in allowed:
        raise ProtocolError(f"{key!r} must be one of {allowed}, got {value!r}")
    return value


def _ident(value: Any, what: str) -> str:
    if not isinstance(value, str) or not _ID_RE.match(value):
        raise ProtocolError(f"{what} must match [A-Za-z0-9_-]{{1,64}}")
    return value


def _bytes(m: dict, key: str) -> bytes:
    value = _require(m, key)
    if not isinstance(value, (bytes, bytearray)):
        raise ProtocolError(f"{key!r} must be binary")
    return bytes(value)


def _vector(m: dict, key: str, n: int, limit: float = math.inf) -> tuple[float, ...]:
    value = _require(m, key)
    if not isinstance(value, list) or len(value) != n:
        raise ProtocolError(f"{key!r} must be a list of {n} numbers")
    # The per-frame hot path (every Pose): exact type tests instead of _finite per element.
    out = []
    for x in value:
        kind = type(x)
        if kind is not float and kind is not int:
            raise ProtocolError(f"{key!r} element must be a number")
        x = float(x)
        if not math.isfinite(x):
            raise ProtocolError(f"{key!r} element must be finite")
        if abs(x) > limit:
            raise ProtocolError(f"{key!r} beyond {limit:g}")
        out.append(x)
    return tuple(out)


def _quaternion(m: dict, key: str) -> tuple[float, float, float, float]:
    q = _vector(m, key, 4)
    norm = math.sqrt(sum(x * x for x in q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ProtocolError(f"{key!r} is not a unit quaternion (norm {norm:.6f})")
    return q  # type: ignore[return-value]


def _points(m: dict, key: str, dim: int, max_points: int, limit: float) -> tuple[tuple[float, ...], ...]:
    arr = _points_array(m, key, dim, max_points, limit)
    return tuple(map(tuple, arr.tolist())) if len(arr) else ()


def _points_array(m: dict, key: str, dim: int, max_points: int, limit: float) -> np.ndarray:
    """The points of `key` validated, as an (n, dim) float64 array."""
    value = _require(m, key)
    if not isinstance(value, list):
        raise ProtocolError(f"{key!r} must be a list of points")
    if len(value) > max_points:
        raise ProtocolError(f"{key!r} has {len(value)} points, more than {max_points}")
    if not value:
        return np.empty((0, dim))
    # Type and shape checks by C-level passes over the lists, then one vectorised range check:
    # a 65536-point DepthRequest validates in milliseconds, not a third of a second.
    if set(map(type, value)) != {list} or set(map(len, value)) != {dim}:
        raise ProtocolError(f"{key!r} points must be lists of {dim} numbers")
    if not set(map(type, itertools.chain.from_iterable(value))) <= {float, int}:
        raise ProtocolError(f"{key!r} coordinates must be numbers")
    try:
        arr = np.fromiter(itertools.chain.from_iterable(value), dtype=np.float64, count=len(value) * dim)
    except OverflowError:
        raise ProtocolError(f"{key!r} coordinate beyond {limit:g}") from None
    if not np.isfinite(arr).all():
        raise ProtocolError(f"{key!r} coordinates must be finite")
    if (np.abs(arr) > limit).any():
        raise ProtocolError(f"{key!r} coordinate beyond {limit:g}")
    return arr.reshape(-1, dim)


def _polygon(m: dict, key: str, allow_empty: bool) -> tuple[tuple[float, float], ...]:
    """A convex CCW polygon in (x, z), as the protocol requires of hulls and intersections."""
    pts = _points(m, key, 2, MAX_POLYGON_POINTS, MAX_POSITION)
    if not pts and allow_empty:
        return pts  # type: ignore[return-value]
    if len(pts) < 3:
        raise ProtocolError(f"{key!r} needs at least 3 points")
    n = len(pts)
    area2 = sum(pts[i][0] * pts[(i + 1) % n][1] - pts[(i + 1) % n][0] * pts[i][1] for i in range(n))
    if not area2 > 0.0:
        raise ProtocolError(f"{key!r} is not counter-clockwise (shoelace area must be positive)")
    # Convexity: every turn is a left turn, up to rounding relative to the polygon's size.
    scale = max(max(abs(x), abs(z)) for x, z in pts) or 1.0
    eps = 1e-9 * scale * scale
    turning = 0.0
    for i in range(n):
        (ax, az), (bx, bz), (cx, cz) = pts[i], pts[(i + 1) % n], pts[(i + 2) % n]
        cross = (bx - ax) * (cz - bz) - (bz - az) * (cx - bx)
        if cross < -eps:
            raise ProtocolError(f"{key!r} is not convex")
        turning += math.atan2(cross, (bx - ax) * (cx - bx) + (bz - az) * (cz - bz))
    # Left turns alone admit a star that winds twice; a simple convex polygon turns once.
    if abs(turning - 2.0 * math.pi) > 1e-6:
        raise ProtocolError(f"{key!r} winds more than once (not a simple convex polygon)")
    return pts  # type: ignore[return-value]


# ----------------------------------------------------------------------------- message descriptions
#
# One description per message: its keys in wire order, each key's JSON schema, whether it may
# be absent, and how many bytes it may span on the wire; and the message's size limit. The
# encoders write exactly these keys in this order, the decoders read only these keys (all
# others are skipped without being built, so a small hostile payload cannot make the decoder
# allocate millions of objects) and refuse a message that lacks a required one, and the MCAP
# schemas are generated from it: a key cannot be in one of them and missing from another.


@dataclass(frozen=True, slots=True)
class Field:
    """One key of a message: the JSON schema of its value, whether it may be absent, its wire-byte budget."""

    name: str
    schema: dict
    optional: bool = False  # may be absent (a nullable key that must be present says so in its schema)
    # Bytes the value may span on the wire. Only binary blobs and point lists are big; the rest of
    # even a 40 MiB depth message is a few scalars.
    budget: int = 4096


@dataclass(frozen=True)
class MessageSpec:
    """The keys of one message type, in wire order (`v` first), and its size limit in bytes."""

    name: str
    max_bytes: int
    fields: tuple[Field, ...]
    description: str = ""

    @property
    def names(self) -> frozenset[str]:
        return frozenset(f.name for f in self.fields)

    @property
    def required(self) -> frozenset[str]:
        return frozenset(f.name for f in self.fields if not f.optional)

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(f"{self.name} has no field {name!r}")


_ID = {"type": "string", "pattern": "^[A-Za-z0-9_-]{1,64}$"}
_NUM = {"type": "number"}
_UINT = {"type": "integer", "minimum": 0}
_BOOL = {"type": "boolean"}
_PT2 = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}
_POLY = {"type": "array", "items": _PT2, "maxItems": MAX_POLYGON_POINTS}
_OPT_NUM = {"type": ["number", "null"]}
_STATE = {"enum": list(STATES)}
_V = Field("v", {"const": VERSION})

MAX_REASON_LEN = 32
MAX_DETAIL_CHARS = 200
# A sender trims `detail` to this many UTF-8 bytes as well, so that a Status with the longest ids
# and 200 four-byte characters still fits its 1 KiB limit.
MAX_DETAIL_BYTES = 600
REASON_PATTERN = f"^[a-z0-9_]{{1,{MAX_REASON_LEN}}}$"
_REASON_RE = re.compile(REASON_PATTERN)
# DepthReply.stage_ms: at most MAX_STAGES stage names, each matching STAGE_PATTERN.
MAX_STAGES = 16
STAGE_PATTERN = "^[a-z_]{1,32}$"
_STAGE_RE = re.compile(STAGE_PATTERN)

# Hull.table (optional): what the outline is (PROTOCOL.md, "Frames and units"): the table's fitted
# rectangle in its edge-aligned P; the hull of its points in the paper's P, final (a table that is no
# rectangle, or a peer with the paper's frame); or the hull of its points while the peer has not told yet.
TABLE_KINDS = ("rectangle", "points", "unknown")

# Size limits per message type (bytes on the wire). A Pose is ~150 bytes; a 4096-point
# polygon ~80 KiB; a 640x480 f16 depth map 600 KiB and a 4K PNG request a few MiB.
MESSAGES: dict[str, MessageSpec] = {spec.name: spec for spec in (
    MessageSpec("Pose", 1024, (
        _V, Field("peer", _ID), Field("seq", _UINT), Field("t", _NUM), Field("state", _STATE),
        Field("p", {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}),
        Field("q", {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 4}),
        Field("scaled", _BOOL), Field("mode", {"enum": list(MODES)}),
        Field("seat", {"type": ["integer", "null"], "minimum": 0}), Field("theta", _NUM),
    )),
    MessageSpec("Hull", 128 * 1024, (
        _V, Field("peer", _ID), Field("seq", _UINT), Field("t", _NUM), Field("pts", _POLY, budget=128 * 1024),
        Field("inliers", _UINT), Field("rms", _NUM), Field("scaled", _BOOL), Field("theta", _NUM),
        Field("table", {"enum": list(TABLE_KINDS)}, optional=True),
    )),
    MessageSpec("Status", 1024, (
        _V, Field("peer", _ID), Field("t", _NUM), Field("state", _STATE), Field("fps", _NUM),
        Field("scaled", _BOOL), Field("scale", _OPT_NUM), Field("leader", {"anyOf": [_ID, {"type": "null"}]}),
        Field("rejected", _UINT),
        Field("reason", {"type": "string", "pattern": REASON_PATTERN}, optional=True),
        Field("detail", {"type": "string", "maxLength": MAX_DETAIL_CHARS}, optional=True),
    )),
    MessageSpec("Seats", 64 * 1024, (
        _V, Field("leader", _ID), Field("epoch", _UINT), Field("n", _UINT),
        Field("seats", {"type": "object", "propertyNames": _ID, "additionalProperties": _UINT}, budget=64 * 1024),
        Field("t", _NUM, optional=True),
    )),
    MessageSpec("Intersection", 128 * 1024, (
        _V, Field("leader", _ID), Field("epoch", _UINT), Field("t", _NUM),
        Field("members", {"type": "array", "items": _ID}, budget=128 * 1024),
        Field("pts", _POLY, budget=128 * 1024), Field("area", _NUM),
        Field("hull_seqs", {"type": "array", "items": _UINT}, optional=True, budget=128 * 1024),
    )),
    MessageSpec("DepthRequest", 16 * 1024 * 1024, (
        _V, Field("peer", _ID), Field("frame", {"type": "integer"}), Field("t", _NUM),
        Field("enc", {"enum": list(IMAGE_ENCODINGS)}),
        Field("img", {"type": "string", "contentEncoding": "base64", "description": "msgpack bin"},
              budget=16 * 1024 * 1024),
        Field("points", {"type": "array", "items": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}},
              optional=True, budget=32 * MAX_DEPTH_POINTS),
    )),
    MessageSpec("DepthReply", 40 * 1024 * 1024, (
        _V, Field("model", _ID), Field("frame", {"type": "integer"}), Field("w", _UINT), Field("h", _UINT),
        Field("kind", {"enum": list(DEPTH_KINDS)}), Field("dtype", {"enum": list(DEPTH_DTYPES)}),
        Field("data", {"type": "string", "contentEncoding": "base64", "description": "msgpack bin, f16 h*w"},
              budget=40 * 1024 * 1024),
        Field("scale", _OPT_NUM), Field("shift", _OPT_NUM), Field("infer_ms", _NUM), Field("total_ms", _NUM),
        Field("stage_ms", {"type": "object", "maxProperties": MAX_STAGES, "propertyNames": {"pattern": STAGE_PATTERN},
                           "additionalProperties": {"type": "number", "minimum": 0}}, optional=True),
    )),
    MessageSpec("DepthError", 4096, (_V, Field("error", {"type": "string"}))),
)}

# A later, optional addition (PROTOCOL.md "Previews"): a peer's small JPEG of its AR view, sent
# only with `coplanar peer --preview HZ`. Peers neither send nor subscribe to it by default; a
# dashboard, a recorder and Foxglove read it. It is described like the others but kept out of
# MESSAGES, whose entries are the messages every peer exchanges (and the protocol tests' table).
MAX_PREVIEW_SIDE = 640
PREVIEW = MessageSpec("Preview", 64 * 1024, (
    _V, Field("peer", _ID), Field("seq", _UINT), Field("t", _NUM), Field("enc", {"enum": ["jpeg"]}),
    Field("w", _UINT), Field("h", _UINT),
    Field("img", {"type": "string", "contentEncoding": "base64", "description": "msgpack bin, a JPEG"},
          budget=64 * 1024),
))

MAX_BYTES: dict[str, int] = {name: spec.max_bytes for name, spec in MESSAGES.items()}
MAX_BYTES[PREVIEW.name] = PREVIEW.max_bytes


def _read_specs(type_name: str) -> tuple[MessageSpec, ...]:
    # A depth worker's reply payload is either form, so its reader knows the keys of both.
    if type_name == "DepthReply":
        return MESSAGES["DepthReply"], MESSAGES["DepthError"]
    return (MESSAGES[type_name],)


# The keys a reader of each type builds (and how many bytes each may span); derived, never edited.
FIELDS: dict[str, frozenset[str]] = {
    name: frozenset().union(*(s.names for s in _read_specs(name))) for name in MESSAGES
}
_FIELD_BUDGET: dict[str, dict[str, int]] = {
    name: {f.name: f.budget for s in reversed(_read_specs(name)) for f in s.fields} for name in MESSAGES
}


def encode_fields(spec: MessageSpec, values: dict[str, Any]) -> bytes:
    """The message's map in its description's key order; an optional key whose value is None is left out."""
    unknown = values.keys() - spec.names
    if unknown:
        raise TypeError(f"{spec.name} declares no field {sorted(unknown)[0]!r}")
    m: dict[str, Any] = {"v": VERSION}
    for f in spec.fields[1:]:
        value = values[f.name]
        if value is None and f.optional:
            continue
        m[f.name] = value
    return _pack(m)


def _check_required(m: dict, spec: MessageSpec) -> dict:
    for f in spec.fields:
        if not f.optional and f.name not in m:
            raise ProtocolError(f"missing required key {f.name!r}")
    return m


def check_reason(value: str) -> str:
    """A Status `reason`: a short machine-readable code; ValueError with the rule otherwise."""
    if not isinstance(value, str) or not _REASON_RE.match(value):
        raise ValueError(f"status reason {value!r} must be 1-{MAX_REASON_LEN} characters of a-z, 0-9 or '_'")
    return value


def trim_detail(text: str) -> str:
    """A Status `detail` as sent: at most MAX_DETAIL_CHARS characters and MAX_DETAIL_BYTES UTF-8 bytes."""
    return text[:MAX_DETAIL_CHARS].encode("utf-8")[:MAX_DETAIL_BYTES].decode("utf-8", errors="ignore")


def json_schema(spec: MessageSpec, title: str | None = None, description: str | None = None) -> dict:
    """The jsonschema of a message (MCAP schema encoding `jsonschema`), from its description."""
    title = title or f"coplanar.{spec.name}"
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description or spec.description
        or f"coplanar protocol v{VERSION} {title.split('.')[-1]}, msgpack-encoded on the wire",
        "type": "object",
        "properties": {f.name: f.schema for f in spec.fields},
        "required": [f.name for f in spec.fields if not f.optional],
    }


# Below this size a payload cannot hold more than ~128 k objects (a few MiB of Python
# objects), so it is unpacked whole — 15x faster for a Pose than the field-skipping path
# that large depth messages need.
_SMALL_PAYLOAD = 128 * 1024


def _unpack_small(data: bytes, type_name: str) -> dict:
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except msgpack.ExtraData:
        raise ProtocolError(f"{type_name} payload has trailing bytes after the map") from None
    except Exception as exc:  # msgpack raises several types for hostile input; all mean "malformed"
        raise ProtocolError(f"{type_name} payload is not a valid msgpack map ({type(exc).__name__})") from None
    if not isinstance(m, dict):
        raise ProtocolError(f"{type_name} payload must be a msgpack map")
    return _check_version(m)


def _check_version(m: dict) -> dict:
    v = m.get("v")
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError("missing or non-integer protocol version 'v'")
    if v != VERSION:
        raise ProtocolError(f"unsupported protocol version {v} (this build speaks {VERSION})")
    return m


def _unpack(data: bytes, type_name: str) -> dict:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"{type_name} payload must be bytes")
    data = bytes(data)
    if len(data) > MAX_BYTES[type_name]:
        raise ProtocolError(f"{type_name} payload of {len(data)} bytes exceeds {MAX_BYTES[type_name]}")
    if len(data) <= _SMALL_PAYLOAD:
        return _unpack_small(data, type_name)
    known = FIELDS[type_name]
    budgets = _FIELD_BUDGET[type_name]
    m: dict[str, Any] = {}
    try:
        up = msgpack.Unpacker(raw=False, strict_map_key=True, max_buffer_size=max(len(data), 1))
        up.feed(data)
        for _ in range(up.read_map_header()):
            start = up.tell()
            up.skip()
            if up.tell() - start > 70:  # a key is a short string; anything longer is not ours
                up.skip()
                continue
            key = msgpack.unpackb(data[start:up.tell()], raw=False)
            start = up.tell()
            up.skip()
            if not isinstance(key, str) or key not in known:
                continue
            if up.tell() - start > budgets[key]:
                raise ProtocolError(f"{type_name} field {key!r} is larger than its limit")
            m[key] = msgpack.unpackb(data[start:up.tell()], raw=False, strict_map_key=True)
        if up.tell() != len(data):
            raise ProtocolError(f"{type_name} payload has trailing bytes after the map")
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several types for hostile input; all mean "malformed"
        raise ProtocolError(f"{type_name} payload is not a valid msgpack map ({type(exc).__name__})") from None
    return _check_version(m)


def _pack(m: dict) -> bytes:
    return msgpack.packb(m, use_bin_type=True, use_single_float=False)


def _fl(xs) -> list[float]:
    return [float(x) for x in xs]


# ----------------------------------------------------------------------------- messages


@dataclass(frozen=True, slots=True)
class Pose:
    """The camera of `peer` in the shared frame P', every tracked frame."""

    TYPE: ClassVar[str] = "Pose"
    peer: str
    seq: int
    t: float
    state: str
    p: tuple[float, float, float]
    q: tuple[float, float, float, float]
    scaled: bool
    mode: str
    seat: int | None
    theta: float = 0.0  # radians: P' = R_y(theta) · P, the sender's seat rotation (0 in classroom mode)

    def encode(self) -> bytes:
        return encode_fields(MESSAGES[self.TYPE], {
            "peer": self.peer, "seq": int(self.seq), "t": float(self.t), "state": self.state,
            "p": _fl(self.p), "q": _fl(self.q), "scaled": bool(self.scaled), "mode": self.mode,
            "seat": None if self.seat is None else int(self.seat), "theta": float(self.theta),
        })

    @classmethod
    def decode(cls, data: bytes) -> Pose:
        m = _check_required(_unpack(data, cls.TYPE), MESSAGES[cls.TYPE])
        return cls(
            peer=_ident(_require(m, "peer"), "'peer'"),
            seq=_int(m, "seq", 0),
            t=_float(m, "t"),
            state=_enum(m, "state", STATES),
            p=_vector(m, "p", 3, MAX_POSITION),  # type: ignore[arg-type]
            q=_quaternion(m, "q"),
            scaled=_bool(m, "scaled"),
            mode=_enum(m, "mode", MODES),
            seat=_opt_int(m, "seat", 0, MAX_SEATS - 1),
            theta=_float(m, "theta", -MAX_THETA, MAX_THETA),
        )


@dataclass(frozen=True, slots=True)
class Hull:
    """The table of `peer` as a convex CCW polygon in P' (x, z)."""

    TYPE: ClassVar[str] = "Hull"
    peer: str
    seq: int
    t: float
    pts: tuple[tuple[float, float], ...]
    inliers: int
    rms: float
    scaled: bool
    theta: float = 0.0  # radians: the seat rotation that took the table-frame hull into P'
    table: str | None = None  # optional: "rectangle", "points" or "unknown" (TABLE_KINDS); None: not said

    def encode(self) -> bytes:
        return encode_fields(MESSAGES[self.TYPE], {
            "peer": self.peer, "seq": int(self.seq), "t": float(self.t),
            "pts": [_fl(p) for p in self.pts], "inliers": int(self.inliers), "rms": float(self.rms),
            "scaled": bool(self.scaled), "theta": float(self.theta), "table": self.table,
        })

    @classmethod
    def decode(cls, data: bytes) -> Hull:
        m = _check_required(_unpack(data, cls.TYPE), MESSAGES[cls.TYPE])
        return cls(
            peer=_ident(_require(m, "peer"), "'peer'"),
            seq=_int(m, "seq", 0),
            t=_float(m, "t"),
            pts=_polygon(m, "pts", allow_empty=False),
            inliers=_int(m, "inliers", 0),
            rms=_float(m, "rms", 0.0),
            scaled=_bool(m, "scaled"),
            theta=_float(m, "theta", -MAX_THETA, MAX_THETA),
            table=_enum(m, "table", TABLE_KINDS) if m.get("table") is not None else None,
        )


@dataclass(frozen=True, slots=True)
class Status:
    """About once a second, and at once when `reason` changes: how `peer` is doing and whom it believes leads.

    `reason` and `detail` are optional (absent: None): a machine-readable code (`[a-z0-9_]{1,32}`,
    e.g. `waiting_for_marker`, `no_table_plane`, `tracking_lost`, `ok`) and a human sentence of at
    most 200 characters saying why the peer is not (yet) metric and on its table.
    """

    TYPE: ClassVar[str] = "Status"
    peer: str
    t: float
    state: str
    fps: float
    scaled: bool
    scale: float | None
    leader: str | None
    rejected: int
    reason: str | None = None
    detail: str | None = None

    def encode(self) -> bytes:
        return encode_fields(MESSAGES[self.TYPE], {
            "peer": self.peer, "t": float(self.t), "state": self.state, "fps": float(self.fps),
            "scaled": bool(self.scaled), "scale": None if self.scale is None else float(self.scale),
            "leader": self.leader, "rejected": int(self.rejected), "reason": self.reason,
            "detail": None if self.detail is None else trim_detail(self.detail),
        })

    @classmethod
    def decode(cls, data: bytes) -> Status:
        m = _check_required(_unpack(data, cls.TYPE), MESSAGES[cls.TYPE])
        leader = _require(m, "leader")
        reason = m.get("reason")
        if reason is not None and (not isinstance(reason, str) or not _REASON_RE.match(reason)):
            raise ProtocolError(f"'reason' must match {REASON_PATTERN}")
        return cls(
            peer=_ident(_require(m, "peer"), "'peer'"),
            t=_float(m, "t"),
            state=_enum(m, "state", STATES),
            fps=_float(m, "fps", 0.0, 1e6),
            scaled=_bool(m, "scaled"),
            scale=_opt_float(m, "scale", 0.0, 1e9),
            leader=None if leader is None else _ident(leader, "'leader'"),
            rejected=_int(m, "rejected", 0),
            reason=reason,
            detail=None if m.get("detail") is None else _str(m, "detail", MAX_DETAIL_CHARS),
        )


@dataclass(frozen=True, slots=True)
class Seats:
    """The leader's seat assignment: peer id -> seat index in 0..n-1.

    `t` is optional: the leader's send time, so recordings can give Seats a real
    publish_time (this implementation always sends it).
    """

    TYPE: ClassVar[str] = "Seats"
    leader: str
    epoch: int
    n: int
    seats: dict[str, int] = field(default_factory=dict)
    t: float | None = None

    def encode(self) -> bytes:
        return encode_fields(MESSAGES[self.TYPE], {
            "leader": self.leader, "epoch": int(self.epoch), "n": int(self.n),
            "seats": {k: int(self.seats[k]) for k in sorted(self.seats)},
            "t": None if self.t is None else float(self.t),
        })

    @classmethod
    def decode(cls, data: bytes) -> Seats:
        m = _check_required(_unpack(data, cls.TYPE), MESSAGES[cls.TYPE])
        n = _int(m, "n", 0, MAX_SEATS)
        raw = _require(m, "seats")
        if not isinstance(raw, dict):
            raise ProtocolError("'seats' must be a map of peer id to seat index")
        seats: dict[str, int] = {}
        for peer, idx in raw.items():
            _ident(peer, "seat peer id")
            if isinstance(idx, bool) or not isinstance(idx, int) or not 0 <= idx < n:
                raise ProtocolError(f"seat index of {peer!r} must be an integer in [0, {n})")
            seats[peer] = idx
        if len(set(seats.values())) != len(seats):
            raise ProtocolError("two peers share one seat")
        return cls(
            leader=_ident(_require(m, "leader"), "'leader'"),
            epoch=_int(m, "epoch", 0),
            n=n,
            seats=seats,
            t=None if m.get("t") is None else _float(m, "t"),
        )


@dataclass(frozen=True, slots=True)
class Intersection:
    """The leader's intersection of all members' hulls in P'; empty when they do not overlap.

    `hull_seqs` is optional: the `seq` of each member's Hull that was intersected, in the
    order of `members`, so a recording can be checked against exactly the leader's inputs
    (the recorder gets those hulls over other links, and may get them late).
    """

    TYPE: ClassVar[str] = "Intersection"
    leader: str
    epoch: int
    t: float
    members: tuple[str, ...]
    pts: tuple[tuple[float, float], ...]
    area: float
    hull_seqs: tuple[int, ...] | None = None

    def encode(self) -> bytes:
        return encode_fields(MESSAGES[self.TYPE], {
            "leader": self.leader, "epoch": int(self.epoch), "t": float(self.t),
            "members": list(self.members), "pts": [_fl(p) for p in self.pts], "area": float(self.area),
            "hull_seqs": None if self.hull_seqs is None else [int(s) for s in self.hull_seqs],
        })

    @classmethod
    def decode(cls, data: bytes) -> Intersection:
        m = _check_required(_unpack(data, cls.TYPE), MESSAGES[cls.TYPE])
        members = _require(m, "members")
        if not isinstance(members, list) or len(members) > MAX_MEMBERS:
            raise ProtocolError("'members' must be a list of peer ids")
        return cls(
            leader=_ident(_require(m, "leader"), "'leader'"),
            epoch=_int(m, "epoch", 0),
            t=_float(m, "t"),
            members=tuple(_ident(x, "member id") for x in members),
            pts=_polygon(m, "pts", allow_empty=True),
            area=_float(m, "area", 0.0, (2 * MAX_POSITION) ** 2),
            hull_seqs=_hull_seqs(m, len(members)),
        )


def _hull_seqs(m: dict, n_members: int) -> tuple[int, ...] | None:
    if "hull_seqs" not in m:
        return None
    raw = m["hull_seqs"]
    if not isinstance(raw, list) or len(raw) != n_members:
        raise ProtocolError("'hull_seqs' must be a list with one hull seq per member")
    if any(isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= UINT64_MAX for s in raw):
        raise ProtocolError("'hull_seqs' must hold unsigned integers")
    return tuple(raw)


@dataclass(frozen=True, slots=True)
class DepthRequest:
    """A camera frame sent to a depth worker, with optional sparse metric depths (u, v, z).

    `points` may also be an (n, 3) array: it encodes to the same bytes as the tuples, without
    building them. `decode(data, points_array=True)` gives them as a read-only (n, 3) float64
    array (the depth worker's way: what it computes with, without a tuple per point); such a
    request does not compare equal with `==`.
    """

    TYPE: ClassVar[str] = "DepthRequest"
    peer: str
    frame: int
    t: float
    enc: str
    img: bytes
    points: tuple[tuple[float, float, float], ...] | np.ndarray | None = None

    def encode(self) -> bytes:
        return encode_fields(MESSAGES[self.TYPE], {
            "peer": self.peer, "frame": int(self.frame), "t": float(self.t), "enc": self.enc,
            "img": bytes(self.img), "points": None if self.points is None else _point_rows(self.points),
        })

    @classmethod
    def decode(cls, data: bytes, *, points_array: bool = False) -> DepthRequest:
        """The request in `data`, or ProtocolError.

        With `points_array`, points packed as peers pack them are read by numpy straight from
        the bytes (`_split_points`, `_packed_points`): unpacking them as Python objects first
        costs 3 ms at 2000 points, 36 ms at 20000, more than the worker's whole alignment. Any
        payload that path does not know takes the generic one (msgpack's unpacker, then the
        checks of every value) whole, so the request, or the ProtocolError, is the generic
        path's either way (tests/test_depth_request.py).
        """
        if points_array and isinstance(data, bytes) and len(data) <= MAX_BYTES[cls.TYPE]:
            found = _split_points(data)
            if found is not None:
                rest, at, count = found
                points = _packed_points(data, at, count)
                if points is not None:
                    return replace(cls._decode_generic(rest, points_array=True), points=points)
        return cls._decode_generic(data, points_array=points_array)

    @classmethod
    def _decode_generic(cls, data: bytes, *, points_array: bool) -> DepthRequest:
        """The generic path: the whole map unpacked to Python objects, then every value checked."""
        m = _check_required(_unpack(data, cls.TYPE), MESSAGES[cls.TYPE])
        points = None
        if m.get("points") is not None:
            if points_array:
                points = _points_array(m, "points", 3, MAX_DEPTH_POINTS, _POINT_LIMIT)
                points.flags.writeable = False
            else:
                points = _points(m, "points", 3, MAX_DEPTH_POINTS, _POINT_LIMIT)
        return cls(
            peer=_ident(_require(m, "peer"), "'peer'"),
            frame=_int(m, "frame"),
            t=_float(m, "t"),
            enc=_enum(m, "enc", IMAGE_ENCODINGS),
            img=_bytes(m, "img"),
            points=points,  # type: ignore[arg-type]
        )


def _point_rows(points) -> list[list[float]]:
    if isinstance(points, np.ndarray):
        return np.asarray(points, dtype=np.float64).reshape(-1, 3).tolist()
    return [_fl(p) for p in points]


# A DepthRequest's points read straight from its bytes. A peer packs each point as the same
# 28 bytes (a 3-array of float64: 0x93, then 0xcb and 8 big-endian bytes three times), so one
# walk over the map's top level finds the points' bytes, a structured numpy view checks every
# point's tags and reads its coordinates, and the rest of the map (the points left out) is
# decoded the generic way. Points packed otherwise (ints, float32), a key twice, a value type
# the walk does not know, non-finite or out-of-range coordinates, trailing bytes: the walk
# gives up and the generic path decodes the whole payload.
_POINT_LIMIT = 1e6  # |coordinate| at most this, in both paths
_POINT_BYTES = 28
_POINT = np.dtype({"names": ["a", "tu", "u", "tv", "v", "tz", "z"],
                   "formats": ["u1", "u1", ">f8", "u1", ">f8", "u1", ">f8"],
                   "offsets": [0, 1, 2, 10, 11, 19, 20], "itemsize": _POINT_BYTES})
_FIXARRAY_3, _FLOAT64 = 0x93, 0xCB
# Sizes of the scalar types a request's other values have: marker -> bytes after it.
_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8,
          0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8}
_LENGTH = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xD9: 1, 0xDA: 2, 0xDB: 4}  # bin 8/16/32, str 8/16/32: length bytes


def _split_points(data: bytes) -> tuple[bytes, int, int] | None:
    """(the map without its "points" entry, the offset of the first point, their count), or None when the
    walk does not know the map's layout or it has no "points" key, or two."""
    n = len(data)
    if not n:
        return None
    first = data[0]
    if 0x80 <= first <= 0x8F:
        entries, i = first & 0x0F, 1
    elif first == 0xDE and n >= 3:
        entries, i = int.from_bytes(data[1:3], "big"), 3
    else:
        return None
    points_at: tuple[int, int, int, int] | None = None  # its key's start, its value's end, first point, count
    for _ in range(entries):
        if i >= n or not 0xA0 <= data[i] <= 0xBF:  # our keys are short strings
            return None
        key_start = i
        i += 1 + (data[i] & 0x1F)
        key = data[key_start + 1:i]
        if i >= n:
            return None
        m = data[i]
        if key == b"points":
            if points_at is not None:
                return None
            if 0x90 <= m <= 0x9F:
                count, at = m & 0x0F, i + 1
            elif m == 0xDC:
                count, at = int.from_bytes(data[i + 1:i + 3], "big"), i + 3
            elif m == 0xDD:
                count, at = int.from_bytes(data[i + 1:i + 5], "big"), i + 5
            else:
                return None
            if count > MAX_DEPTH_POINTS:
                return None
            i = at + _POINT_BYTES * count
            points_at = (key_start, i, at, count)
            continue
        if m <= 0x7F or m >= 0xE0:          # fixint
            i += 1
        elif 0xA0 <= m <= 0xBF:             # fixstr
            i += 1 + (m & 0x1F)
        elif m in _FIXED:
            i += 1 + _FIXED[m]
        elif m in _LENGTH:
            k = _LENGTH[m]
            i += 1 + k + int.from_bytes(data[i + 1:i + 1 + k], "big")
        else:
            return None
    if i != n or points_at is None:
        return None
    key_start, end, at, count = points_at
    header = bytes([0x80 | (entries - 1)]) if entries - 1 <= 0x0F else b"\xde" + (entries - 1).to_bytes(2, "big")
    head = 1 if first != 0xDE else 3
    return header + data[head:key_start] + data[end:], at, count


def _packed_points(data: bytes, at: int, count: int) -> np.ndarray | None:
    """The (count, 3) points packed at `at` as 3-arrays of float64, validated and read-only; None when packed
    otherwise or when a coordinate is not finite or beyond the limit (the generic path then says which)."""
    rec = np.frombuffer(data, _POINT, count, at)
    if not ((rec["a"] == _FIXARRAY_3).all() and (rec["tu"] == _FLOAT64).all()
            and (rec["tv"] == _FLOAT64).all() and (rec["tz"] == _FLOAT64).all()):
        return None
    points = np.empty((count, 3))
    points[:, 0], points[:, 1], points[:, 2] = rec["u"], rec["v"], rec["z"]
    flat = points.reshape(-1)
    if not (np.isfinite(flat).all() and np.abs(flat).max(initial=0.0) <= _POINT_LIMIT):
        return None
    points.flags.writeable = False
    return points




def _stage_ms(m: dict) -> dict[str, float] | None:
    """DepthReply's optional `stage_ms`: {stage name: milliseconds}, or None when absent."""
    raw = m.get("stage_ms")
    if raw is None:
        return None
    if not isinstance(raw, dict) or len(raw) > MAX_STAGES:
        raise ProtocolError(f"'stage_ms' must be a map of at most {MAX_STAGES} stages")
    out = {}
    for name, ms in raw.items():
        if not isinstance(name, str) or not _STAGE_RE.match(name):
            raise ProtocolError("'stage_ms' names must match [a-z_]{1,32}")
        out[name] = _finite(ms, f"'stage_ms' {name!r}")
        if out[name] < 0.0:
            raise ProtocolError(f"'stage_ms' {name!r} must not be negative")
    return out


@dataclass(frozen=True, slots=True)
class DepthReply:
    """A depth map for one request: f16, row-major h×w, metric after alignment."""

    TYPE: ClassVar[str] = "DepthReply"
    model: str
    frame: int
    w: int
    h: int
    kind: str
    dtype: str
    data: bytes
    scale: float | None
    shift: float | None
    infer_ms: float
    total_ms: float
    # Optional: the worker's time per stage of this request, {name: ms} (PROTOCOL.md); None: not said.
    stage_ms: dict[str, float] | None = None

    def encode(self) -> bytes:
        return encode_fields(MESSAGES[self.TYPE], {
            "model": self.model, "frame": int(self.frame), "w": int(self.w), "h": int(self.h),
            "kind": self.kind, "dtype": self.dtype, "data": bytes(self.data),
            "scale": None if self.scale is None else float(self.scale),
            "shift": None if self.shift is None else float(self.shift),
            "infer_ms": float(self.infer_ms), "total_ms": float(self.total_ms),
            "stage_ms": None if self.stage_ms is None else {str(k): float(v) for k, v in self.stage_ms.items()},
        })

    @classmethod
    def decode(cls, data: bytes) -> DepthReply:
        m = _unpack(data, cls.TYPE)
        return cls._from_map(m)

    @classmethod
    def _from_map(cls, m: dict) -> DepthReply:
        _check_required(m, MESSAGES[cls.TYPE])
        w = _int(m, "w", 1, MAX_IMAGE_SIDE)
        h = _int(m, "h", 1, MAX_IMAGE_SIDE)
        payload = _bytes(m, "data")
        if len(payload) != w * h * 2:
            raise ProtocolError(f"'data' holds {len(payload)} bytes, expected {w}x{h} f16 = {w * h * 2}")
        return cls(
            model=_ident(_require(m, "model"), "'model'"),
            frame=_int(m, "frame"),
            w=w,
            h=h,
            kind=_enum(m, "kind", DEPTH_KINDS),
            dtype=_enum(m, "dtype", DEPTH_DTYPES),
            data=payload,
            scale=_opt_float(m, "scale"),
            shift=_opt_float(m, "shift"),
            infer_ms=_float(m, "infer_ms", 0.0),
            total_ms=_float(m, "total_ms", 0.0),
            stage_ms=_stage_ms(m),
        )


@dataclass(frozen=True, slots=True)
class DepthError:
    """The failure form of DepthReply: `v, error`."""

    TYPE: ClassVar[str] = "DepthError"
    error: str

    def encode(self) -> bytes:
        # Truncate by UTF-8 bytes, not characters, so the result always fits MAX_BYTES["DepthError"].
        text = self.error.encode("utf-8")[:1024].decode("utf-8", errors="ignore")
        return encode_fields(MESSAGES[self.TYPE], {"error": text})

    @classmethod
    def decode(cls, data: bytes) -> DepthError:
        m = _check_required(_unpack(data, cls.TYPE), MESSAGES[cls.TYPE])
        return cls(error=_str(m, "error", 1024))


def decode_depth_reply(data: bytes) -> DepthReply | DepthError:
    """A worker answers either a DepthReply or, on failure, `{v, error}`."""
    m = _unpack(data, "DepthReply")
    if "error" in m:
        if len(data) > MAX_BYTES["DepthError"]:
            raise ProtocolError("DepthError payload too large")
        return DepthError(error=_str(m, "error", 1024))
    return DepthReply._from_map(m)


@dataclass(frozen=True, slots=True)
class Preview:
    """A thumbnail of `peer`'s AR view (optional, `coplanar peer --preview HZ`): a JPEG of w×h pixels.

    64 KiB at most, sides at most MAX_PREVIEW_SIDE; the image bytes are not decoded here (a
    reader that shows them decodes them with its own limits).
    """

    TYPE: ClassVar[str] = "Preview"
    peer: str
    seq: int
    t: float
    w: int
    h: int
    img: bytes
    enc: str = "jpeg"

    def encode(self) -> bytes:
        return encode_fields(PREVIEW, {"peer": self.peer, "seq": int(self.seq), "t": float(self.t), "enc": self.enc,
                                       "w": int(self.w), "h": int(self.h), "img": bytes(self.img)})

    @classmethod
    def decode(cls, data: bytes) -> Preview:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise ProtocolError("Preview payload must be bytes")
        data = bytes(data)
        if len(data) > PREVIEW.max_bytes:  # below _SMALL_PAYLOAD: always unpacked whole
            raise ProtocolError(f"Preview payload of {len(data)} bytes exceeds {PREVIEW.max_bytes}")
        m = _check_required(_unpack_small(data, cls.TYPE), PREVIEW)
        return cls(
            peer=_ident(_require(m, "peer"), "'peer'"),
            seq=_int(m, "seq", 0),
            t=_float(m, "t"),
            w=_int(m, "w", 1, MAX_PREVIEW_SIDE),
            h=_int(m, "h", 1, MAX_PREVIEW_SIDE),
            img=_bytes(m, "img"),
            enc=_enum(m, "enc", ("jpeg",)),
        )


# ----------------------------------------------------------------------------- key expressions

PREFIX = "coplanar"
TOPICS = ("alive", "pose", "hull", "status", "preview", "seats", "intersection", "depth")
MESSAGE_CLASSES: dict[str, type] = {
    "pose": Pose,
    "hull": Hull,
    "status": Status,
    "seats": Seats,
    "intersection": Intersection,
    "preview": Preview,
}


PEER_TOPICS = ("pose", "hull", "status", "preview")  # coplanar/<room>/peer/<peer>/<topic>
RESERVED_ROOMS = frozenset({"depth"})  # coplanar/depth/<model> is the depth service, not a room
RESERVED_WORKER_IDS = frozenset({"reply"})  # coplanar/depth/<model>/reply: recorded depth replies


def _check_ident(value: str, what: str) -> str:
    if not isinstance(value, str) or not _ID_RE.match(value):
        raise ValueError(f"{what} {value!r} must be 1-64 characters of A-Z, a-z, 0-9, '_' or '-'")
    return value


def check_id(value: str, what: str = "id") -> str:
    """Validate a peer, model or worker id for key building; ValueError with the rule otherwise.

    A room is more than an id (some names are reserved): check it with `check_room`.
    """
    if what == "room":
        # Callers written before check_room existed label a room "room"; they keep its reserved-name rule.
        return check_room(value)
    return _check_ident(value, what)


def check_room(value: str, what: str = "room") -> str:
    """A room name: an id that is not reserved (`depth` keys are the depth service's); ValueError otherwise."""
    _check_ident(value, what)
    if value in RESERVED_ROOMS:
        raise ValueError(f"{what} {value!r} is reserved for the depth service; choose another room name")
    return value


def check_worker_id(value: str, what: str = "worker id") -> str:
    """A depth worker id: an id that is not `reply`, which names the recorder's reply channel of a model."""
    check_id(value, what)
    if value in RESERVED_WORKER_IDS:
        raise ValueError(f"{what} {value!r} is reserved for recorded depth replies")
    return value


def key_alive(room: str, peer: str) -> str:
    return f"{PREFIX}/{check_room(room)}/alive/{check_id(peer, 'peer id')}"


def key_alive_all(room: str) -> str:
    return f"{PREFIX}/{check_room(room)}/alive/*"


def key_pose(room: str, peer: str) -> str:
    return f"{PREFIX}/{check_room(room)}/peer/{check_id(peer, 'peer id')}/pose"


def key_hull(room: str, peer: str) -> str:
    return f"{PREFIX}/{check_room(room)}/peer/{check_id(peer, 'peer id')}/hull"


def key_status(room: str, peer: str) -> str:
    return f"{PREFIX}/{check_room(room)}/peer/{check_id(peer, 'peer id')}/status"


def key_preview(room: str, peer: str) -> str:
    return f"{PREFIX}/{check_room(room)}/peer/{check_id(peer, 'peer id')}/preview"


def key_peer_all(room: str, topic: str) -> str:
    if topic not in PEER_TOPICS:
        raise ValueError(f"per-peer topic must be one of {', '.join(PEER_TOPICS)}, not {topic!r}")
    return f"{PREFIX}/{check_room(room)}/peer/*/{topic}"


def key_seats(room: str) -> str:
    return f"{PREFIX}/{check_room(room)}/seats"


def key_intersection(room: str) -> str:
    return f"{PREFIX}/{check_room(room)}/intersection"


def key_room_all(room: str) -> str:
    return f"{PREFIX}/{check_room(room)}/**"


def key_depth(model: str) -> str:
    """The key every worker of `model` serves: Zenoh picks one of them for each query."""
    return f"{PREFIX}/depth/{check_id(model, 'model name')}"


def key_depth_worker(model: str, worker: str) -> str:
    """One worker's own queryable and liveliness token, so a client can choose the worker itself."""
    return f"{PREFIX}/depth/{check_id(model, 'model name')}/{check_worker_id(worker)}"


def key_depth_workers(model: str) -> str:
    """The liveliness tokens of all workers of `model`."""
    return f"{PREFIX}/depth/{check_id(model, 'model name')}/*"


@dataclass(frozen=True, slots=True)
class ParsedKey:
    room: str | None  # None for depth keys, which are not per room
    # The room peer the key belongs to (alive/pose/hull/status); never a model or a worker, because
    # callers take it for the sender (spoofing check, rejection counts, recorded liveliness).
    peer: str | None
    topic: str
    model: str | None = None   # depth keys: the model name
    worker: str | None = None  # depth keys: the worker id, for coplanar/depth/<model>/<worker>


def parse_key(key: str) -> ParsedKey:
    """Split a coplanar key expression; ProtocolError for anything that is not one."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        raise ProtocolError(f"not a coplanar key: {key!r}")
    if parts[1] == "depth":  # a reserved room name: the depth service's keys
        if len(parts) in (3, 4) and all(_ID_RE.match(p) for p in parts[2:]):
            # `reply` names a recorded reply channel (shared.recording), never a worker.
            worker = parts[3] if len(parts) == 4 and parts[3] not in RESERVED_WORKER_IDS else None
            return ParsedKey(None, None, "depth", parts[2], worker)
        raise ProtocolError(f"not a coplanar depth key: {key!r}")
    room = parts[1]
    if not _ID_RE.match(room):
        raise ProtocolError(f"bad room in key {key!r}")
    if len(parts) == 3 and parts[2] in ("seats", "intersection"):
        return ParsedKey(room, None, parts[2])
    if len(parts) == 4 and parts[2] == "alive" and _ID_RE.match(parts[3]):
        return ParsedKey(room, parts[3], "alive")
    if len(parts) == 5 and parts[2] == "peer" and _ID_RE.match(parts[3]) and parts[4] in PEER_TOPICS:
        return ParsedKey(room, parts[3], parts[4])
    raise ProtocolError(f"not a coplanar key: {key!r}")


def decode_for_key(key: str, payload: bytes):
    """Decode a publication by its key, rejecting a sender that is not the key's peer (spoofing)."""
    parsed = parse_key(key)
    cls = MESSAGE_CLASSES.get(parsed.topic)
    if cls is None:
        raise ProtocolError(f"key {key!r} carries no publication payload")
    msg = cls.decode(payload)
    if parsed.peer is not None and msg.peer != parsed.peer:
        raise ProtocolError(f"sender {msg.peer!r} published on {parsed.peer!r}'s key")
    return msg


# ----------------------------------------------------------------------------- schemas (MCAP)


def _either_schema(title: str, *specs: MessageSpec) -> dict:
    """One schema for a channel whose payload is any of `specs`: their keys, only the common ones required."""
    schema = json_schema(specs[0], title)
    for spec in specs[1:]:
        schema["properties"].update({f.name: f.schema for f in spec.fields})
        schema["required"] = [k for k in schema["required"] if k in spec.required]
    return schema


SCHEMAS: dict[str, dict] = {
    **{f"coplanar.{name}": json_schema(MESSAGES[name])
       for name in ("Pose", "Hull", "Status", "Seats", "Intersection", "DepthRequest")},
    # The reply channel carries a DepthReply or its error form.
    "coplanar.DepthReply": _either_schema("coplanar.DepthReply", MESSAGES["DepthReply"], MESSAGES["DepthError"]),
    "coplanar.Preview": json_schema(PREVIEW),
}

TOPIC_SCHEMA: dict[str, str] = {
    "pose": "coplanar.Pose",
    "hull": "coplanar.Hull",
    "status": "coplanar.Status",
    "seats": "coplanar.Seats",
    "intersection": "coplanar.Intersection",
    "preview": "coplanar.Preview",
}
