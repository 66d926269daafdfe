"""SLAM building blocks on synthetic geometry: random 3D points seen by known cameras."""

import numpy as np
import pytest

from coplanar.peer.slam.initializer import Initializer
from coplanar.peer.slam.matcher import (
    KeypointIndex,
    by_group_then_distance,
    first_of_runs,
    hamming_matrix,
    hamming_pairs,
    knn_ratio,
    rotation_consistent,
    search_by_projection,
)
from coplanar.peer.slam.optimizer import bundle_adjust, optimize_pose, project, rodrigues, rotvec

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])


def pose(rv, t):
    T = np.eye(4)
    T[:3, :3] = rodrigues(np.asarray(rv, float))[0]
    T[:3, 3] = t
    return T


def observe(T, X, rng, noise=0.5):
    return project(K, X @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, noise, (len(X), 2))


def rot_err_deg(Ra, Rb):
    return float(np.degrees(np.linalg.norm(rotvec(Ra.T @ Rb))))


def test_rotvec_inverts_rodrigues():
    r = np.array([[0.1, -0.2, 0.3], [2.9, 0.2, -0.1], [0.0, 0.0, 1e-14]])
    assert np.allclose(rotvec(rodrigues(r)), r, atol=1e-9)


def test_hamming_matches_bit_count():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (7, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (5, 32), dtype=np.uint8)
    ref = np.array([[np.unpackbits(x ^ y).sum() for y in b] for x in a])
    assert np.array_equal(hamming_matrix(a, b), ref)
    assert np.array_equal(hamming_pairs(a[:5], b), np.diag(ref[:5]))


def test_rotation_consistency_drops_odd_rotations():
    a = np.zeros(50)
    b = np.r_[np.full(47, 3.0), np.full(3, 180.0)]
    keep = rotation_consistent(a, b)
    assert keep[:47].all() and not keep[47:].any()


@pytest.mark.parametrize("planar", [False, True])
def test_initializer_recovers_two_view_motion(planar):
    rng = np.random.default_rng(3)
    n = 400
    if planar:
        X = np.c_[rng.uniform(-1.5, 1.5, (n, 2)), np.full(n, 3.0)]
        X = X @ rodrigues(np.array([0.4, 0.0, 0.0]))[0].T
        X[:, 2] += 0.5
    else:
        X = rng.uniform([-1.5, -1.0, 2.0], [1.5, 1.0, 5.0], (n, 3))
    T2 = pose([0.02, -0.08, 0.01], [-0.25, 0.02, 0.03])
    p1 = observe(np.eye(4), X, rng)
    p2 = observe(T2, X, rng)
    res = Initializer(K).initialize(p1, p2)
    assert res is not None
    assert res.model == ("H" if planar else "F")
    assert rot_err_deg(res.R, T2[:3, :3]) < 0.3
    t_true = T2[:3, 3] / np.linalg.norm(T2[:3, 3])
    assert np.dot(res.t / np.linalg.norm(res.t), t_true) > 0.99
    assert len(res.points) > 0.8 * n
    # Structure is right up to the unknown monocular scale.
    s = np.median(np.linalg.norm(X[res.match_idx], axis=1) / np.linalg.norm(res.points, axis=1))
    assert np.median(np.linalg.norm(res.points * s - X[res.match_idx], axis=1)) < 0.05


def test_initializer_refuses_pure_rotation():
    rng = np.random.default_rng(4)
    X = rng.uniform([-1.5, -1.0, 2.0], [1.5, 1.0, 5.0], (300, 3))
    T2 = pose([0.0, 0.05, 0.0], [0.0, 0.0, 0.0])
    assert Initializer(K).initialize(observe(np.eye(4), X, rng), observe(T2, X, rng)) is None


def _turning_views(seed: int, baseline: float):
    """A table-top scene 0.4-1.5 m away seen while the camera turns 4° and moves `baseline` metres:
    what a user holding the camera on a marker does (random room 2409's start had 1.7 cm)."""
    rng = np.random.default_rng(seed)
    n = 600
    X = rng.uniform([-0.6, -0.4, 0.4], [0.6, 0.4, 1.5], (n, 3))
    T2 = pose([0.01, 0.07, 0.0], baseline * np.array([0.99, -0.1, -0.13]) / np.linalg.norm([0.99, -0.1, -0.13]))
    ini = Initializer(K, 3.0)  # the tracker's parallax (Settings.init_min_parallax_deg)
    ini.initialize(observe(np.eye(4), X, rng), observe(T2, X, rng))  # the matches the check looks at
    return ini, T2


def _false_motion(T2, turn_deg: float, swing_deg: float):
    """The true motion with rotation traded for translation: turned by `turn_deg` about the
    vertical, its baseline swung by `swing_deg` (the error of 2409's homography start)."""
    R = rodrigues(np.array([0.0, np.radians(turn_deg), 0.0]))[0] @ T2[:3, :3]
    t = T2[:3, 3] / np.linalg.norm(T2[:3, 3])
    t = rodrigues(np.array([np.radians(swing_deg), 0.0, 0.0]))[0] @ t
    return R, t


def test_refined_motion_recovers_a_small_baseline_from_a_false_start():
    from coplanar.peer.slam.initializer import SAMPSON_HUBER_PX, best_rotation, refine_motion

    ini, T2 = _turning_views(11, 0.02)
    x1, x2 = ini._last_rays()
    t_true = T2[:3, 3] / np.linalg.norm(T2[:3, 3])
    # From the best pure rotation and a baseline 50° off, the minimum is the true motion.
    start = rodrigues(np.array([np.radians(50.0), 0.0, 0.0]))[0] @ t_true
    R, t, _ = refine_motion(best_rotation(x1, x2), start, x1, x2, SAMPSON_HUBER_PX / K[0, 0])
    assert rot_err_deg(R, T2[:3, :3]) < 0.2
    assert abs(float(t @ t_true)) > np.cos(np.radians(5.0))


@pytest.mark.parametrize("baseline", [0.02, 0.08])
def test_motion_check_keeps_the_true_motion_and_gives_it_for_a_false_one(baseline):
    ini, T2 = _turning_views(12, baseline)
    assert ini.check_motion(T2[:3, :3], T2[:3, 3]) == (True, None)
    # Neither the monocular scale nor the baseline's sign (the same essential matrix) is its business.
    assert ini.check_motion(T2[:3, :3], -5.0 * T2[:3, 3]) == (True, None)
    held, better = ini.check_motion(*_false_motion(T2, 3.0, 60.0))
    assert not held and better is not None
    t_true = T2[:3, 3] / np.linalg.norm(T2[:3, 3])
    assert rot_err_deg(better[0], T2[:3, :3]) < 0.2 and abs(float(better[1] @ t_true)) > np.cos(np.radians(5.0))
    # Made from that motion, the start has the parallax the views have: at 8 cm enough, at 2 cm not.
    res = ini.from_motion(*better)
    if baseline >= 0.05:
        assert res is not None and res.model == "E" and float(res.t @ t_true) > 0.99
        assert rot_err_deg(res.R, T2[:3, :3]) < 0.2
    else:
        assert res is None  # for its parallax: the initializer's own 1° default takes it
        lenient = Initializer(K)
        lenient.initialize(*ini._matches)
        assert lenient.from_motion(*better) is not None


def test_motion_check_refuses_no_baseline_and_needs_matches():
    ini, T2 = _turning_views(13, 0.02)
    assert ini.check_motion(T2[:3, :3], np.zeros(3)) == (False, None)
    ini.reset()  # a new reference frame: the old matches are gone
    with pytest.raises(RuntimeError, match="initialize call"):
        ini.check_motion(T2[:3, :3], T2[:3, 3])


def test_motion_check_keeps_a_correct_start_on_a_bare_plane():
    """A plane's matches fit a family of essential matrices: the check must not refuse the motion the
    homography and the normal votes chose there (tests/test_slam_init.py runs the whole start)."""
    rng = np.random.default_rng(3)
    n = 400
    X = np.c_[rng.uniform(-1.5, 1.5, (n, 2)), np.full(n, 3.0)] @ rodrigues(np.array([0.4, 0.0, 0.0]))[0].T
    X[:, 2] += 0.5
    T2 = pose([0.02, -0.08, 0.01], [-0.25, 0.02, 0.03])
    ini = Initializer(K)
    res = ini.initialize(observe(np.eye(4), X, rng), observe(T2, X, rng))
    assert res is not None and res.model == "H"
    assert ini.check_motion(res.R, res.t) == (True, None)


def test_pose_optimisation_rejects_outliers():
    rng = np.random.default_rng(5)
    X = rng.uniform([-1, -1, 2], [1, 1, 4], (300, 3))
    T = pose([0.05, -0.1, 0.02], [0.1, 0.0, -0.05])
    uv = observe(T, X, rng)
    uv[:40] += rng.uniform(20, 60, (40, 2)) * rng.choice([-1, 1], (40, 2))
    start = pose([0.0, -0.08, 0.0], [0.08, 0.02, 0.0])
    est, inlier = optimize_pose(start, X, uv, np.ones(len(X)), K)
    assert not inlier[:40].any()
    assert inlier[40:].mean() > 0.95
    assert np.linalg.norm(est[:3, 3] - T[:3, 3]) < 2e-3
    assert rot_err_deg(est[:3, :3], T[:3, :3]) < 0.05


def test_bundle_adjustment_refines_poses_and_points():
    rng = np.random.default_rng(6)
    n_kf, n_pt = 6, 500
    truth = np.stack([pose(rng.normal(0, 0.03, 3), [0.15 * i, 0.02 * i, 0.0]) for i in range(n_kf)])
    X = rng.uniform([-1, -1, 2], [1.5, 1, 4], (n_pt, 3))
    obs_kf = np.repeat(np.arange(n_kf), n_pt)
    obs_pt = np.tile(np.arange(n_pt), n_kf)
    uv = np.vstack([observe(truth[k], X, rng) for k in range(n_kf)])
    uv[:25] += 40.0  # a few gross outliers, absorbed by the Huber loss
    noisy = truth.copy()
    noisy[2:, :3, 3] += rng.normal(0, 0.02, (n_kf - 2, 3))
    X0 = X + rng.normal(0, 0.03, X.shape)
    fixed = np.array([True, True] + [False] * (n_kf - 2))
    poses, Xo, chi2 = bundle_adjust(noisy, fixed, X0, obs_kf, obs_pt, uv, np.full(len(uv), 4.0), K, iterations=10)
    assert np.abs(poses[:, :3, 3] - truth[:, :3, 3]).max() < 3e-3
    assert np.median(np.linalg.norm(Xo - X, axis=1)) < np.median(np.linalg.norm(X0 - X, axis=1)) / 2
    assert np.median(chi2[25:]) < 3.0
    assert np.array_equal(poses[:2], noisy[:2])


def test_batched_point_update_picks_the_median_descriptor_and_mean_normal():
    from coplanar.peer.slam.map import Map

    class _Frame:
        def __init__(self, i, desc):
            self.id, self.t = i, float(i)
            self.kps = np.tile([[320.0, 240.0]], (len(desc), 1))
            self.kps_raw = self.kps
            self.octave = np.arange(len(desc)) % 3
            self.angle = np.zeros(len(desc))
            self.desc = desc

    rng = np.random.default_rng(3)
    n_pts, n_kf = 40, 6
    base = rng.integers(0, 256, (n_pts, 32), dtype=np.uint8)
    m = Map(1.2, 8)
    kfs = []
    for k in range(n_kf):
        noisy = base ^ (rng.random((n_pts, 32)) < 0.05 * (k + 1)).astype(np.uint8) * rng.integers(1, 256, (n_pts, 32),
                                                                                                  dtype=np.uint8)
        T = np.eye(4)
        T[:3, 3] = rng.normal(size=3)
        kf = m.new_keyframe(_Frame(k, noisy), T)
        m.add_keyframe(kf)
        kfs.append(kf)
    pids = []
    for j in range(n_pts):
        seen = [k for k in range(n_kf) if rng.random() < 0.7] or [0]
        pid = m.add_point(rng.normal(size=3) + [0, 0, 5], kfs[seen[0]], j)
        for k in seen[1:]:
            m.add_observation(pid, kfs[k], j)
        pids.append(pid)
    m.update_points(np.asarray(pids))
    for pid in pids:
        obs = sorted(m.obs[pid].items())
        descs = np.stack([kfs[k].desc[i] for k, i in obs])
        if len(descs) >= 3:
            med = np.sort(hamming_matrix(descs, descs), axis=1)[:, (len(descs) - 1) // 2]
            # Any descriptor with the least median distance is right (ties may go either way).
            assert any(np.array_equal(m.desc[pid], d) for d in descs[med == med.min()])
        else:
            assert np.array_equal(m.desc[pid], descs[-1])
        v = np.stack([m.pos[pid] - kfs[k].center for k, _ in obs])
        n = (v / np.linalg.norm(v, axis=1, keepdims=True)).mean(axis=0)
        assert np.allclose(m.normal[pid], n / np.linalg.norm(n))
        ref = kfs[m.ref_kf[pid]]
        level = ref.octave[m.obs[pid][ref.id]]
        assert np.isclose(m.max_d[pid], np.linalg.norm(m.pos[pid] - ref.center) * 1.2**level)


def test_guided_search_with_candidates_but_no_good_descriptor_returns_nothing():
    """Relocalization's guided search on a frame where every candidate near the projections has a
    far descriptor: no match, not an IndexError (a walk-up room crashed the tracker here)."""
    rng = np.random.default_rng(3)
    kps = np.array([[100.0, 100.0], [300.0, 200.0]])
    frame_desc = rng.integers(0, 256, (2, 32), dtype=np.uint8)
    mp_desc = np.bitwise_not(frame_desc)  # 256 bits apart: over any threshold
    uv = kps + 1.0
    q, kp, d = search_by_projection(KeypointIndex(kps), frame_desc, np.zeros(2, np.int64), np.zeros(2, bool), uv,
                                    np.full(2, 5.0), None, mp_desc)
    assert len(q) == len(kp) == len(d) == 0
    # The same search with matching descriptors finds both.
    q, kp, d = search_by_projection(KeypointIndex(kps), frame_desc, np.zeros(2, np.int64), np.zeros(2, bool), uv,
                                    np.full(2, 5.0), None, frame_desc.copy())
    assert sorted(zip(q.tolist(), kp.tolist(), strict=True)) == [(0, 0), (1, 1)] and np.all(d == 0)


def test_brute_force_matching_with_no_descriptor_under_the_threshold_returns_nothing():
    """The two-view start and the reference-keyframe step match by brute force; a view that
    shares nothing with the last one (every nearest descriptor over the threshold) gives no
    match, not an IndexError from an empty array's first-of-runs mask."""
    rng = np.random.default_rng(5)
    a = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    b = np.bitwise_not(a[:40])  # 256 bits from their twins, ~128 from the rest: over 50
    i1, i2 = knn_ratio(a, b, ratio=0.9, th=50)
    assert len(i1) == len(i2) == 0
    # The same frame against itself: every descriptor matches its twin.
    i1, i2 = knn_ratio(a, a.copy(), ratio=0.9, th=50)
    assert np.array_equal(i1, np.arange(50)) and np.array_equal(i2, np.arange(50))


def test_sort_and_run_helpers_give_lexsort_and_np_r_results():
    """The matchers' one-key sort orders as lexsort((distance, group)) does, ties in place,
    and first_of_runs marks what np.r_[True, a[1:] != a[:-1]] marks."""
    rng = np.random.default_rng(6)
    for n in (0, 1, 2, 50, 3000):
        group = np.sort(rng.integers(0, max(n // 4, 1), n)) if n % 2 else rng.integers(0, 900, n)
        dist = rng.integers(0, 257, n).astype(np.int32)
        assert np.array_equal(by_group_then_distance(group, dist), np.lexsort((dist, group)))
        as_float = by_group_then_distance(group.astype(np.float64), dist.astype(np.float64))
        assert np.array_equal(as_float, np.lexsort((dist, group)))
        s = np.sort(group)
        expected = np.r_[True, s[1:] != s[:-1]] if n else np.zeros(0, bool)
        assert np.array_equal(first_of_runs(s), expected)
