"""A map point's descriptor and the Hamming distance, against plain per-point reference code.

Local mapping computes both over whole arrays (hundreds of thousands of descriptor pairs a
keyframe); these tests hold the array code to ORB-SLAM2's rule written the obvious way.
"""

from __future__ import annotations

import numpy as np

from coplanar.peer.slam.map import Map
from coplanar.peer.slam.matcher import hamming_matrix, hamming_pairs


def popcount_distance(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.unpackbits(a ^ b).sum())


def orbslam2_descriptor(observations: list[np.ndarray]) -> np.ndarray:
    """ORB-SLAM2's ComputeDistinctiveDescriptors: the observation with the least median
    distance to all of them (itself included), the first one on a tie; with fewer than
    three observations there is no median to speak of and the newest one is kept."""
    if len(observations) < 3:
        return observations[-1]
    n = len(observations)
    medians = []
    for a in observations:
        d = sorted(popcount_distance(a, b) for b in observations)
        medians.append(d[(n - 1) // 2])
    return observations[int(np.argmin(medians))]


def test_hamming_pairs_is_the_bit_count_of_the_xor():
    rng = np.random.default_rng(7)
    a = rng.integers(0, 256, (500, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (500, 32), dtype=np.uint8)
    # The extremes: equal descriptors, and every one of the 256 bits different.
    b[0] = a[0]
    a[1], b[1] = 0, 255
    d = hamming_pairs(a, b)
    assert d.dtype == np.int32
    assert d.tolist() == [popcount_distance(x, y) for x, y in zip(a, b, strict=True)]
    assert d[0] == 0 and d[1] == 256
    assert np.array_equal(hamming_matrix(a[:20], b[:30])[np.arange(20), np.arange(20)], d[:20])
    assert hamming_pairs(a[:0], b[:0]).shape == (0,)


def test_a_points_descriptor_is_the_one_with_the_least_median_distance():
    rng = np.random.default_rng(11)
    m = Map(1.2, 8)
    # Points with 1 to 12 observations; descriptors near a per-point prototype, so medians
    # differ, plus points whose observations are copies of two descriptors (ties).
    counts = list(range(1, 13)) * 3 + [4, 4, 6, 6]
    rows, desc, expected = [], [], []
    for p, k in enumerate(counts):
        proto = rng.integers(0, 256, 32, dtype=np.uint8)
        if p >= 36:
            two = [proto, proto ^ np.uint8(0x0F)]
            obs = [two[i % 2] for i in range(k)]
        else:
            flips = rng.integers(0, 256, (k, 32), dtype=np.uint8) & rng.integers(0, 256, (k, 32), dtype=np.uint8)
            obs = [proto ^ (f & np.uint8(rng.integers(0, 256))) for f in flips]
        rows += [p] * k
        desc += obs
        expected.append(orbslam2_descriptor(obs))
    rows = np.array(rows)
    desc = np.array(desc, np.uint8)
    # The map receives observations grouped by keyframe, not by point: interleave the points
    # at random, keeping each point's own order (the reference's "first on a tie", "newest").
    slot_point = rows[rng.permutation(len(rows))]
    interleaved = np.empty(len(rows), np.int64)
    for p in range(len(counts)):
        interleaved[slot_point == p] = np.flatnonzero(rows == p)
    assert np.array_equal(rows[interleaved], slot_point)
    pids = np.arange(len(counts))
    m._update_descriptors(pids, rows[interleaved], desc[interleaved])
    for p in range(len(counts)):
        assert np.array_equal(m.desc[p], expected[p]), f"point {p} with {counts[p]} observations"
