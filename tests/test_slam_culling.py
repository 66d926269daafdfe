"""Keyframe culling on a rendered walk-in: it removes redundant keyframes, keeps the accuracy
(the local BA still fixes enough keyframes to hold a monocular map's scale), and leaves the
map consistent (no observation of an erased keyframe, symmetric covisibility, no bad point
in a good keyframe)."""

from collections import Counter

import numpy as np
import pytest

from coplanar.peer.slam import Settings, System
from coplanar.peer.slam import mapping as mapping_mod
from coplanar.shared.datasets import open_source, read_groundtruth
from coplanar.shared.metrics import evaluate
from coplanar.shared.sim import render_room, room_spec

N_FRAMES = 150  # the walk-in initialises after about 70 frames, then adds a keyframe every few frames


@pytest.fixture(scope="module")
def walk_in(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "walk-in"
    return render_room(room_spec("room-a", trajectory="walk-in", frames=N_FRAMES, seed=1), out)


@pytest.fixture(scope="module")
def culled_run(walk_in):
    """One inline-mapping pass with culling on; every local BA's count of fixed keyframes recorded."""
    fixed_counts = []
    real_ba = mapping_mod.bundle_adjust

    def counting_ba(poses, fixed, *args, **kwargs):
        fixed_counts.append(int(np.sum(fixed)))
        return real_ba(poses, fixed, *args, **kwargs)

    mp = pytest.MonkeyPatch()
    mp.setattr(mapping_mod, "bundle_adjust", counting_ba)
    src = open_source(walk_in)
    system = System(src.intrinsics, Settings(threaded_mapping=False, cull_keyframes=True))
    stamps, poses = [], []
    try:
        for fr in src:
            r = system.track(fr.image, fr.t)
            if r.state == "ok":
                stamps.append(fr.t)
                poses.append(r.T_SC)
    finally:
        system.close()
        mp.undo()
    gt_t, gt = read_groundtruth(walk_in / "groundtruth.txt")
    ev = evaluate(gt_t, gt, np.asarray(stamps), np.stack(poses), align="sim3")
    return {"system": system, "ev": ev, "fixed_counts": fixed_counts, "tracked": len(stamps)}


def test_culling_removes_redundant_keyframes(culled_run):
    system = culled_run["system"]
    m = system.map
    created = m.next_kf_id
    assert system.mapper.culled == created - len(m.keyframes)
    # Forward motion at 30 Hz: most keyframes are 90 % seen by three others.
    assert system.mapper.culled >= created // 3, (created, len(m.keyframes))
    assert 0 in m.keyframes  # the first keyframe is never culled
    newest = max(m.keyframes)
    assert all(k in m.keyframes for k in range(newest - system.settings.keep_recent_keyframes + 1, newest + 1))


def test_culling_keeps_the_accuracy(culled_run):
    assert culled_run["tracked"] >= N_FRAMES - 80
    assert culled_run["ev"].ate.rmse < 0.003  # SLAM units ≈ m / 3 here; off: 1.3 mm over these frames


def test_local_ba_always_fixes_two_keyframes(culled_run):
    # One fixed keyframe leaves a monocular BA free to rescale the local map (the walk-in's
    # scale drift with culling: only keyframe 0 was fixed in the first 40 BAs).
    counts = culled_run["fixed_counts"]
    assert counts and min(counts) >= 2, counts


def test_map_invariants_hold_after_culling(culled_run):
    m = culled_run["system"].map
    good_kfs = set(m.keyframes)
    erased = set(range(m.next_kf_id)) - good_kfs
    assert erased
    shared: dict[int, Counter] = {k: Counter() for k in good_kfs}
    for p in m.good_points().tolist():
        obs = m.obs[p]
        assert len(obs) >= 2, p
        assert not (set(obs) & erased), (p, obs)
        assert m.ref_kf[p] in obs
        for k, idx in obs.items():
            assert m.keyframes[k].mp[idx] == p
            for k2 in obs:
                if k2 != k:
                    shared[k][k2] += 1
    for k, kf in m.keyframes.items():
        slots = kf.mp[kf.mp >= 0]
        assert not m.bad[slots].any(), k  # every point of a good keyframe is good
        assert all(m.obs[p].get(k) == i for i, p in zip(np.flatnonzero(kf.mp >= 0), slots, strict=True))
        assert not ({n for n, _ in kf.neighbours} & erased), k
        # Covisibility weights: symmetric and equal to the shared points counted from scratch.
        weights = {n: w for n, w in m.covis[k].items() if w}
        assert weights == dict(shared[k]), k
        assert all(m.covis[n][k] == w for n, w in weights.items())
    assert not (set(m.covis) & erased)
    for kf_id in erased:
        assert all(kf_id not in m.covis[k] or m.covis[k][kf_id] == 0 for k in good_kfs)
