"""The worker's DepthRequest decoder: the points as peers pack them read by numpy, not as Python objects.

`DepthRequest.decode` unpacks the points into one Python list and float per coordinate and
then validates them: 3 ms of the worker's time at 2000 points, 36 ms at 20000, more than
the whole alignment. A peer packs each point as the same 28 bytes (a 3-array of float64:
0x93, then 0xcb and 8 big-endian bytes three times), so here one walk over the map's
top level finds the points' bytes, a structured numpy view checks every point's tags and
reads its coordinates, and the rest of the map (the points left out) goes to
`DepthRequest.decode` as usual. Anything else — points packed otherwise (ints, float32), a
key twice, a value type this walk does not know, non-finite or out-of-range coordinates,
trailing bytes — takes `DepthRequest.decode` on the whole payload, so the result, or the
ProtocolError, is exactly the protocol's (tests/test_depth_request.py).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from coplanar.shared.protocol import MAX_DEPTH_POINTS, DepthRequest

POINT_LIMIT = 1e6  # |coordinate| at most this: DepthRequest.decode's limit
_POINT_BYTES = 28
_POINT = np.dtype({"names": ["a", "tu", "u", "tv", "v", "tz", "z"],
                   "formats": ["u1", "u1", ">f8", "u1", ">f8", "u1", ">f8"],
                   "offsets": [0, 1, 2, 10, 11, 19, 20], "itemsize": _POINT_BYTES})
_FIXARRAY_3, _FLOAT64 = 0x93, 0xCB
# Sizes of the scalar types a request's other values have: marker -> bytes after it.
_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8,
          0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8}
_LENGTH = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xD9: 1, 0xDA: 2, 0xDB: 4}  # bin 8/16/32, str 8/16/32: length bytes


def decode_request(data: bytes) -> DepthRequest:
    """DepthRequest.decode(data, points_array=True): the same request (points a read-only (n, 3) float64
    array) or the same ProtocolError."""
    found = _split(data)
    if found is not None:
        rest, at, count = found
        points = _packed_points(data, at, count)
        if points is not None:
            return dataclasses.replace(DepthRequest.decode(rest, points_array=True), points=points)
    return DepthRequest.decode(data, points_array=True)


def _split(data: bytes) -> tuple[bytes, int, int] | None:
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
    """The (count, 3) points packed at `at` as 3-arrays of float64, validated; None when packed otherwise or
    when a coordinate is not finite or beyond the limit (the protocol's decoder then says which)."""
    rec = np.frombuffer(data, _POINT, count, at)
    if not ((rec["a"] == _FIXARRAY_3).all() and (rec["tu"] == _FLOAT64).all()
            and (rec["tv"] == _FLOAT64).all() and (rec["tz"] == _FLOAT64).all()):
        return None
    points = np.empty((count, 3))
    points[:, 0], points[:, 1], points[:, 2] = rec["u"], rec["v"], rec["z"]
    flat = points.reshape(-1)
    if not (np.isfinite(flat).all() and np.abs(flat).max(initial=0.0) <= POINT_LIMIT):
        return None
    points.flags.writeable = False
    return points
