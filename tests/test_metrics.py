"""The numpy core of `coplanar eval`: association as TUM's associate.py, Umeyama, ATE/RPE."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from coplanar.shared import metrics


def _associate_py(first, second, offset, max_difference):
    """TUM associate.py, written out as it is (quadratic), to pin our vectorised version."""
    potential = [(abs(a - (b + offset)), a, b) for a in first for b in second if abs(a - (b + offset)) < max_difference]
    potential.sort()
    fk, sk, out = list(first), list(second), []
    for _, a, b in potential:
        if a in fk and b in sk:
            fk.remove(a)
            sk.remove(b)
            out.append((a, b))
    out.sort()
    return out


stamps = st.lists(st.floats(0, 5, allow_nan=False).map(lambda x: round(x, 3)), min_size=0, max_size=40, unique=True)


@settings(max_examples=200, deadline=None)
@given(stamps, stamps, st.sampled_from([0.0, 0.01, -0.02]), st.sampled_from([0.02, 0.05, 0.2]))
def test_associate_is_tums_associate_py(a, b, offset, maxd):
    a, b = sorted(a), sorted(b)
    ours = metrics.associate(np.array(a), np.array(b), offset=offset, max_difference=maxd)
    theirs = _associate_py(a, b, offset, maxd)
    assert [(a[i], b[j]) for i, j in ours] == theirs


def _random_poses(n, rng):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3))
    return T


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_recovers_a_known_similarity(with_scale):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3))
    R = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    s = 2.7 if with_scale else 1.0
    t = np.array([1.0, -2.0, 0.5])
    y = s * x @ R.T + t
    R2, t2, s2 = metrics.umeyama(x, y, with_scale)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    assert s2 == pytest.approx(s)
    # A mirror image is not a rotation: the best proper rotation is returned.
    R3, _, _ = metrics.umeyama(x, y * [1, 1, -1], False)
    assert np.linalg.det(R3) == pytest.approx(1.0)


def test_umeyama_rejects_degenerate_input():
    with pytest.raises(metrics.MetricsError, match="at least 3"):
        metrics.umeyama(np.zeros((2, 3)), np.zeros((2, 3)), False)
    line = np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)]
    with pytest.raises(metrics.MetricsError, match="collinear"):
        metrics.umeyama(line, line, True)


def test_umeyama_relative_rank_test_is_scale_free():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(20, 3))
    R = Rotation.from_rotvec([0.5, 0.1, -0.7]).as_matrix()
    y = 3.0 * x @ R.T + [0.2, 0.0, 1.0]
    # Where both tests pass, the fit is the same to the bit.
    for a, b in zip(metrics.umeyama(x, y, True), metrics.umeyama(x, y, True, rank_rtol=1e-12), strict=True):
        np.testing.assert_array_equal(a, b)
    # Points in tiny units: the absolute test calls them degenerate, the relative one fits them.
    tiny_x, tiny_y = 1e-9 * x, 1e-9 * y
    with pytest.raises(metrics.MetricsError, match="collinear"):
        metrics.umeyama(tiny_x, tiny_y, True)
    R2, _, s2 = metrics.umeyama(tiny_x, tiny_y, True, rank_rtol=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    assert s2 == pytest.approx(3.0)
    line = np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)]
    with pytest.raises(metrics.MetricsError, match="collinear"):
        metrics.umeyama(line, line, True, rank_rtol=1e-12)


def test_rpe_and_ate_of_known_errors():
    rng = np.random.default_rng(4)
    ref = _random_poses(30, rng)
    # A constant body-frame offset on every pose: RPE rotation is 0 only if the offset is
    # a pure translation; ATE equals the offset length.
    off = np.eye(4)
    off[:3, 3] = [0.03, 0.0, 0.04]
    est = ref @ off
    assert metrics.ate(ref, est) == pytest.approx(np.full(30, 0.05))
    tr, rot = metrics.rpe(ref, est, metrics.pairs_by_frames(30, 1))
    assert np.all(rot < 1e-6)
    # A single rotation of 2 degrees about z inserted into the estimate's motion at step 10.
    est2 = ref.copy()
    bump = np.eye(4)
    bump[:3, :3] = Rotation.from_euler("z", 2.0, degrees=True).as_matrix()
    est2[10:] = ref[9] @ bump @ np.linalg.inv(ref[9]) @ ref[10:]
    tr, rot = metrics.rpe(ref, est2, metrics.pairs_by_frames(30, 1))
    assert rot[9] == pytest.approx(2.0, abs=1e-9)
    assert np.all(np.delete(rot, 9) < 1e-6)


def test_rotation_angle_is_accurate_for_tiny_and_large_angles():
    for ang in (1e-9, 1e-5, 0.3, 3.0, np.pi - 1e-6):
        R = Rotation.from_rotvec(np.array([0.2, -0.5, 0.84]) / np.linalg.norm([0.2, -0.5, 0.84]) * ang).as_matrix()
        assert metrics.rotation_angle(R) == pytest.approx(ang, rel=1e-6, abs=1e-12)


def test_pairs():
    np.testing.assert_array_equal(metrics.pairs_by_frames(7, 3), [[0, 3], [3, 6]])
    np.testing.assert_array_equal(metrics.pairs_by_frames(5, 2, all_pairs=True), [[0, 2], [1, 3], [2, 4]])
    t = np.array([0.0, 0.4, 0.98, 1.02, 1.5, 2.1])
    np.testing.assert_array_equal(metrics.pairs_by_seconds(t, 1.0), [[0, 2], [1, 4], [2, 5], [3, 5]])


def test_stats_table():
    s = metrics.Stats.of(np.array([1.0, 2.0, 3.0, 10.0]))
    assert (s.mean, s.median, s.max, s.min, s.n) == (4.0, 2.5, 10.0, 1.0, 4)
    assert s.rmse == pytest.approx(np.sqrt(114 / 4))
    assert s.std == pytest.approx(np.std([1, 2, 3, 10]))
    with pytest.raises(metrics.MetricsError):
        metrics.Stats.of(np.array([]))


def _tum_find_closest_index(stamps, t):
    """TUM evaluate_rpe.py find_closest_index, as written there (binary search, strict <)."""
    beginning, difference, best, end = 0, abs(stamps[0] - t), 0, len(stamps)
    while beginning < end:
        middle = int((end + beginning) / 2)
        if abs(stamps[middle] - t) < difference:
            difference = abs(stamps[middle] - t)
            best = middle
        if t == stamps[middle]:
            return middle
        elif stamps[middle] > t:
            end = middle
        else:
            beginning = middle + 1
    return best


def _tum_fixed_delta_pairs(stamps, delta):
    """TUM evaluate_rpe.py's pairing loop for --fixed_delta with delta in seconds."""
    pairs = []
    for i in range(len(stamps)):
        j = _tum_find_closest_index(stamps, stamps[i] + delta)
        if j != len(stamps) - 1:
            pairs.append((i, j))
    return pairs


@pytest.mark.parametrize("seed", range(5))
def test_per_second_pairs_differ_from_tums_only_at_the_last_pose_and_self_pairs(seed):
    """Our documented rule: TUM's pairs, minus j == i, plus the in-range pairs that end on the last pose."""
    rng = np.random.default_rng(seed)
    t = np.arange(200) / 30 + rng.uniform(-0.004, 0.004, 200)
    t = t[rng.random(200) > 0.1]
    t[len(t) // 2:] += 2.5  # a gap longer than 2 s: TUM pairs the pose before it with itself
    t = np.append(t, t[-25] + 1.0)  # a last pose exactly one second after another one
    ours = {tuple(p) for p in metrics.pairs_by_seconds(t, 1.0).tolist()}
    tum = set(_tum_fixed_delta_pairs(list(t), 1.0))
    last = len(t) - 1
    assert {p for p in tum if p[0] == p[1]}, "the gap must give TUM a self pair"
    assert tum - ours == {p for p in tum if p[0] == p[1]}
    assert ours - tum == {(i, last) for i in range(len(t)) if t[i] + 1.0 <= t[-1]
                          and _tum_find_closest_index(list(t), t[i] + 1.0) == last}
    assert ours - tum  # the last pose does end pairs of ours
