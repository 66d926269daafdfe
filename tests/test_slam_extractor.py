"""The ORB extractor's levels, run one level per cv2.ORB call on two threads, against one
multi-level cv2.ORB call: the same keypoints, angles, responses and descriptors, to the bit.

The per-level split exists for speed alone (issue 17); every setting downstream was tuned on the
multi-level call's output, so the two must not part on any picture: textured rendered frames, a
low-contrast one (the lower FAST threshold's path), blank and tiny ones, other sizes and settings.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from coplanar.peer.slam.frame import ExtractorSettings, OrbExtractor, level_quotas
from coplanar.shared.datasets import open_source
from coplanar.shared.sim import render_room, room_spec


def multi_level_orb(s: ExtractorSettings, threshold: int):
    """One cv2.ORB over the whole pyramid, as the extractor used before its levels were split."""
    return cv2.ORB_create(nfeatures=int(s.n_features * s.oversample), scaleFactor=s.scale_factor,
                          nlevels=s.n_levels, edgeThreshold=19, fastThreshold=threshold,
                          scoreType=cv2.ORB_FAST_SCORE)


def multi_level(ex: OrbExtractor, gray: np.ndarray):
    """What the extractor gave before its levels were split: one cv2.ORB over the pyramid, the
    lower threshold when too few, then the same grid bucketing."""
    s = ex.s
    kps, desc = multi_level_orb(s, s.fast_threshold).detectAndCompute(gray, None)
    if len(kps) < s.n_features // 2:
        kps, desc = multi_level_orb(s, max(3, s.fast_threshold // 2)).detectAndCompute(gray, None)
    if not kps:
        return None
    pts = cv2.KeyPoint.convert(kps).astype(np.float32)
    octave = np.array([k.octave for k in kps], np.int32)
    angle = np.array([k.angle for k in kps], np.float32)
    resp = np.array([k.response for k in kps], np.float32)
    keep = ex._bucket(pts, octave, resp)
    return pts[keep], octave[keep], angle[keep], resp[keep], desc[keep]


def assert_same(ex: OrbExtractor, gray: np.ndarray) -> int:
    want = multi_level(ex, gray)
    got = ex.extract(gray)
    if want is None:
        assert all(len(a) == 0 for a in got)
        return 0
    for name, a, b in zip(("pixels", "octave", "angle", "response", "descriptors"), got, want, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b), f"{name} differ"
    return len(got[0])


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "room"
    spec = room_spec("room-b", trajectory="walk-in", frames=24, seed=3)
    src = open_source(render_room(spec, out), with_depth=False)
    try:
        return [cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY) for f in src][::4]
    finally:
        src.close()


def test_split_levels_give_the_multi_level_orbs_features_on_rendered_frames(frames):
    ex = OrbExtractor(ExtractorSettings(), frames[0].shape[1], frames[0].shape[0])
    try:
        counts = [assert_same(ex, g) for g in frames]
        # Every level took part (the walk-in has texture at every scale) and the worker did work.
        assert min(counts) >= ExtractorSettings().n_features * 0.9
        assert ex._there and ex.worker_cpu_s > 0
    finally:
        ex.close()


def test_split_levels_on_low_contrast_blank_and_odd_pictures(frames):
    g = frames[0]
    h, w = g.shape
    ex = OrbExtractor(ExtractorSettings(), w, h)
    try:
        # Contrast divided by 10: under half the features at the normal threshold, so the low one runs.
        faint = (g.astype(np.float32) / 10 + 100).astype(np.uint8)
        assert len(multi_level_kps(ex, faint, ExtractorSettings().fast_threshold)) < ExtractorSettings().n_features // 2
        assert assert_same(ex, faint) > 0
        assert assert_same(ex, np.full((h, w), 128, np.uint8)) == 0
        noise = np.random.default_rng(0).integers(0, 256, (h, w), dtype=np.uint8)
        assert assert_same(ex, noise) > 0
    finally:
        ex.close()
    # Another size (odd, so every level's rounding is tested) and other settings.
    small = cv2.resize(g, (333, 251), interpolation=cv2.INTER_AREA)
    for settings in (ExtractorSettings(), ExtractorSettings(n_features=500, n_levels=5, scale_factor=1.3)):
        ex = OrbExtractor(settings, small.shape[1], small.shape[0])
        try:
            assert assert_same(ex, small) > 0
        finally:
            ex.close()


def multi_level_kps(ex: OrbExtractor, gray: np.ndarray, threshold: int):
    return multi_level_orb(ex.s, threshold).detect(gray, None)


def test_level_quotas_sum_to_the_features_and_match_orbs_counts(frames):
    s = ExtractorSettings()
    n = int(s.n_features * s.oversample)
    q = level_quotas(n, s.scale_factor, s.n_levels)
    assert sum(q) == n and q == sorted(q, reverse=True)
    kps = multi_level_kps(OrbExtractor(s, 640, 480), frames[0], s.fast_threshold)
    # A textured frame fills every level's share: cv2.ORB keeps the `quota` strongest of a level
    # and every other one as strong as the weakest of them (a tie on FAST's whole-number scores).
    for level, quota in enumerate(q):
        resp = np.sort([k.response for k in kps if k.octave == level])[::-1]
        assert len(resp) >= quota and np.count_nonzero(resp > resp[quota - 1]) < quota
        assert np.all(resp[quota - 1:] == resp[quota - 1])


def test_an_error_on_either_thread_is_raised_and_the_next_frame_is_extracted_as_before(frames):
    g = frames[0]
    ex = OrbExtractor(ExtractorSettings(), g.shape[1], g.shape[0])
    try:
        want = multi_level(ex, g)
        # cv2.ORB refuses a float image on this thread and on the worker alike: the error is raised
        # here, and the worker's task is not left behind to delay the next frame.
        with pytest.raises(cv2.error):
            ex.extract(g.astype(np.float64))
        got = ex.extract(g)
        assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
    finally:
        ex.close()
    with pytest.raises(RuntimeError, match="closed"):
        ex.extract(g)
