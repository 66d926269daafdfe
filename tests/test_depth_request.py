"""DepthRequest.decode's two paths agree: the points read by numpy straight from the bytes (points_array=True)
are what the generic path, unpacking every value as a Python object, gives, request or error."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from coplanar.shared import protocol
from coplanar.shared.protocol import MAX_DEPTH_POINTS, VERSION, DepthRequest, ProtocolError


def _outcome(data: bytes):
    try:
        r = DepthRequest.decode(data)  # the generic path: points as tuples
    except ProtocolError as exc:
        return "error", str(exc)
    return "ok", r


def _same(data: bytes) -> None:
    kind, want = _outcome(data)
    if kind == "error":
        with pytest.raises(ProtocolError) as info:
            DepthRequest.decode(data, points_array=True)
        assert str(info.value) == want
        return
    got = DepthRequest.decode(data, points_array=True)
    assert (got.peer, got.frame, got.t, got.enc, got.img) == (want.peer, want.frame, want.t, want.enc, want.img)
    if want.points is None:
        assert got.points is None
    else:
        assert got.points.dtype == np.float64 and got.points.shape == (len(want.points), 3)
        assert not got.points.flags.writeable
        np.testing.assert_array_equal(got.points, np.asarray(want.points, dtype=np.float64).reshape(-1, 3))


def _map(points, **extra) -> bytes:
    m = {"v": VERSION, "peer": "alice", "frame": 3, "t": 1.5, "enc": "jpeg", "img": b"\xff\xd8" + bytes(100)}
    if points is not ...:
        m["points"] = points
    m.update(extra)
    return msgpack.packb(m, use_bin_type=True)


@pytest.mark.parametrize("n", [0, 1, 15, 16, 200, 65535, 65536])
def test_peers_points_decode_as_the_protocol_decodes_them(n):
    rng = np.random.default_rng(n)
    pts = np.column_stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n), rng.uniform(0.1, 9, n)])
    data = DepthRequest("alice", 7, 12.5, "jpeg", b"\xff\xd8" + bytes(5000), pts).encode()
    assert protocol._split_points(data) is not None  # the fast path, not the generic one
    _same(data)


def test_a_request_without_points_and_a_big_image():
    _same(DepthRequest("alice", 7, 12.5, "png", b"\x89PNG\r\n\x1a\n" + bytes(300_000)).encode())
    pts = np.ones((50, 3))
    _same(DepthRequest("alice", 7, 12.5, "png", b"\x89PNG\r\n\x1a\n" + bytes(300_000), pts).encode())


@pytest.mark.parametrize("points", [
    [[1, 2, 3.0]],                             # ints: packed otherwise, the protocol's path
    [[1.0, 2.0]], [[1.0, 2.0, 3.0, 4.0]], [1.0, 2.0, 3.0], [["a", 1.0, 2.0]],
    [[1.0, 2.0, math.nan]], [[1.0, math.inf, 2.0]], [[2e6, 1.0, 1.0]], [[-1e6, 1e6, 1.0]],
    [[1.0, 2.0, 3.0]] * (MAX_DEPTH_POINTS + 1), None, "points", {},
])
def test_points_packed_otherwise_or_invalid_get_the_protocols_answer(points):
    _same(_map(points))


def test_float32_points_and_mixed_tags():
    data = msgpack.packb({"v": VERSION, "peer": "a", "frame": 1, "t": 0.0, "enc": "jpeg", "img": b"\xff\xd8",
                          "points": [[1.0, 2.0, 3.0]] * 4}, use_bin_type=True, use_single_float=True)
    _same(data)


@pytest.mark.parametrize("data", [
    b"", b"\x80", b"\xc0", _map([[1.0, 2.0, 3.0]])[:-3], _map([[1.0, 2.0, 3.0]]) + b"\x00",
    _map([[1.0, 2.0, 3.0]], v=1), _map([[1.0, 2.0, 3.0]], peer="not an id!"), _map([[1.0, 2.0, 3.0]], enc="gif"),
    _map([[1.0, 2.0, 3.0]], extra={"x": [1, 2]}), _map([[1.0, 2.0, 3.0]], frame="x"),
    _map(...),
])
def test_malformed_requests_get_the_protocols_error(data):
    _same(data)


def test_a_key_given_twice_takes_the_protocols_path():
    one = _map([[1.0, 2.0, 3.0]])
    # Append a second "points" entry by hand (msgpack dicts cannot hold a key twice).
    body = one[1:] + msgpack.packb("points") + msgpack.packb([[4.0, 5.0, 6.0]])
    twice = bytes([one[0] + 1]) + body
    assert protocol._split_points(twice) is None
    _same(twice)


def test_random_corruptions_agree():
    base = DepthRequest("alice", 7, 12.5, "jpeg", b"\xff\xd8" + bytes(64), np.ones((20, 3))).encode()
    rng = np.random.default_rng(0)
    for _ in range(2000):
        b = bytearray(base)
        for _ in range(rng.integers(1, 4)):
            b[rng.integers(0, len(b))] = rng.integers(0, 256)
        _same(bytes(b))


def test_a_payload_over_the_size_limit_is_refused_though_it_fits_without_its_points():
    limit = protocol.MAX_BYTES["DepthRequest"]
    img = b"\xff\xd8" + bytes(limit - 1000)
    data = DepthRequest("alice", 7, 12.5, "jpeg", img, np.ones((MAX_DEPTH_POINTS, 3))).encode()
    assert len(data) > limit and len(protocol._split_points(data)[0]) <= limit
    _same(data)
