"""Metric alignment: recover a known scale/shift from noisy inverse depth with outliers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coplanar.depth_worker.align import (
    FAR_FACTOR,
    RANSAC_POINTS,
    AlignmentError,
    disparity,
    fit_depth_scale,
    fit_inverse_depth,
    inverse_to_metric,
    sample_resized,
)

H, W = 240, 320


def scene_depth() -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W]
    z = 0.8 + 3.0 * v / H + 0.4 * np.sin(u / 25.0)
    z[60:120, 100:180] = 0.6  # a box in front
    return z


def sparse_points(z, rng, n=300, noise=0.01, outliers=0.2):
    u = rng.uniform(0, W - 1, n)
    v = rng.uniform(0, H - 1, n)
    zm = sample_resized(z, z.shape, u, v) * (1 + noise * rng.standard_normal(n))
    bad = rng.random(n) < outliers
    zm[bad] = rng.uniform(0.3, 8.0, bad.sum())
    return np.stack([u, v, zm], axis=1)


@pytest.mark.parametrize("seed", range(5))
def test_recovers_scale_and_shift_within_one_percent(seed):
    rng = np.random.default_rng(seed)
    z = scene_depth()
    s, t = 0.37, 0.12
    pred = (1.0 / z - t) / s
    pred_noisy = pred * (1 + 0.005 * rng.standard_normal(pred.shape))
    a = fit_inverse_depth(pred_noisy, sparse_points(z, rng), rng=rng)
    assert abs(a.scale - s) / s < 0.01
    assert abs(a.shift - t) / t < 0.01
    assert a.n_inliers >= 0.7 * a.n_points
    assert a.residual < 0.03 and a.median_rel_error < 0.02
    depth = inverse_to_metric(pred, a)
    assert np.median(np.abs(depth - z) / z) < 0.01


@settings(max_examples=25, deadline=None)
@given(s=st.floats(0.01, 100.0), t=st.floats(-0.2, 0.5), seed=st.integers(0, 2**16))
def test_recovers_any_positive_scale(s, t, seed):
    rng = np.random.default_rng(seed)
    z = scene_depth()
    pred = (1.0 / z - t) / s
    a = fit_inverse_depth(pred, sparse_points(z, rng, noise=0.005, outliers=0.1), rng=rng)
    assert abs(a.scale - s) / s < 0.02
    assert abs(a.shift - t) < 0.02 * (1.0 / z.min())


def test_guards_against_too_few_points_flat_prediction_and_negative_scale():
    rng = np.random.default_rng(0)
    z = scene_depth()
    pred = 1.0 / z
    with pytest.raises(AlignmentError, match="only 2"):
        fit_inverse_depth(pred, [[10, 10, 1.0], [20, 20, 2.0]])
    pts = sparse_points(z, rng, outliers=0.0)
    pts_outside = pts.copy()
    pts_outside[:, 0] += 10 * W
    with pytest.raises(AlignmentError):
        fit_inverse_depth(pred, pts_outside)
    with pytest.raises(AlignmentError, match="flat"):
        fit_inverse_depth(np.ones_like(z), pts)
    # Prediction that grows with depth (a depth map sent as if it were inverse depth): no positive scale fits.
    with pytest.raises(AlignmentError):
        fit_inverse_depth(z, pts)
    bad_z = pts.copy()
    bad_z[:, 2] = np.where(np.arange(len(pts)) % 2 == 0, -1.0, np.nan)
    with pytest.raises(AlignmentError):
        fit_inverse_depth(pred, bad_z)


def test_near_zero_and_negative_disparities_become_far_not_infinite():
    from coplanar.depth_worker.align import Alignment

    a = Alignment(scale=1.0, shift=-0.5, residual=0.0, median_rel_error=0.0, n_points=10, n_inliers=10,
                  space="disparity", near=0.01, far=100.0)
    pred = np.array([[0.5, 0.50001, 0.0, 2.5]], dtype=np.float32)
    depth = inverse_to_metric(pred, a)
    assert np.all(np.isfinite(depth))
    assert depth[0, 0] == 100.0 and depth[0, 2] == 100.0
    assert depth[0, 3] == pytest.approx(0.5)
    assert np.isfinite(depth.astype(np.float16)).all()


def test_scale_only_fit_for_metric_models():
    rng = np.random.default_rng(4)
    z = scene_depth()
    pred = z / 1.7
    a = fit_depth_scale(pred, sparse_points(z, rng))
    assert abs(a.scale - 1.7) / 1.7 < 0.01 and a.shift == 0.0 and a.space == "depth"


@pytest.mark.parametrize("low,size", [((256, 256), (480, 640)), ((60, 80), (480, 640)), ((256, 256), (100, 90)),
                                      ((48, 64), (48, 64))])
def test_sampling_at_the_model_resolution_is_the_resized_map(low, size):
    """At every pixel (borders included) the sampler gives what cv2.resize's bicubic gives, from pred alone."""
    rng = np.random.default_rng(2)
    pred = cv2.GaussianBlur(rng.random(low).astype(np.float32), (0, 0), 2.0)  # as smooth as a model's output
    resized = cv2.resize(pred, size[::-1], interpolation=cv2.INTER_CUBIC)
    v, u = np.mgrid[0:size[0], 0:size[1]]
    got = sample_resized(pred, size, u.ravel().astype(float), v.ravel().astype(float)).reshape(size)
    # OpenCV 5 remaps at float32 positions; OpenCV 4 places them to 1/32 of a pred pixel.
    tol = (1e-5 if int(cv2.__version__.split(".")[0]) >= 5 else 2e-3) * float(np.ptp(pred))
    np.testing.assert_allclose(got, resized, rtol=0, atol=tol)
    # Off the image (or not finite): NaN.
    off = sample_resized(pred, size, np.array([-0.1, size[1] - 1.0, np.nan]), np.array([0.0, size[0], 1.0]))
    assert np.isnan(off).all()


def test_a_fit_at_the_model_resolution_equals_the_fit_on_the_resized_map():
    """What the worker does (fit on the model's output, read as resized) is the fit on the full-size map."""
    rng = np.random.default_rng(8)
    z = scene_depth()
    s, t = 0.37, 0.12
    pred_low = cv2.resize(((1.0 / z - t) / s).astype(np.float32), (80, 60), interpolation=cv2.INTER_AREA)
    full = cv2.resize(pred_low, (W, H), interpolation=cv2.INTER_CUBIC)
    pts = sparse_points(z, rng)
    pts[:, :2] = np.floor(pts[:, :2])  # at pixels, where both read the same values
    a_low = fit_inverse_depth(pred_low, pts, size=(H, W))
    a_full = fit_inverse_depth(full, pts)
    assert a_low.n_inliers == a_full.n_inliers
    assert a_low.scale == pytest.approx(a_full.scale, rel=1e-4) and a_low.shift == pytest.approx(a_full.shift, rel=1e-4)
    # Between pixels the two interpolants differ a little, the fits hardly.
    pts = sparse_points(z, rng)
    a_low, a_full = fit_inverse_depth(pred_low, pts, size=(H, W)), fit_inverse_depth(full, pts)
    assert a_low.scale == pytest.approx(a_full.scale, rel=2e-3) and a_low.shift == pytest.approx(a_full.shift, rel=2e-3)
    # The disparity taken at the model's resolution and then resized is the resized map's disparity.
    disp = cv2.resize(disparity(pred_low, a_low), (W, H), interpolation=cv2.INTER_CUBIC)
    np.testing.assert_allclose(disp, a_low.scale * full + a_low.shift, rtol=1e-5, atol=1e-6)


def test_non_finite_predictions_become_far():
    from coplanar.depth_worker.align import Alignment

    a = Alignment(scale=2.0, shift=0.1, residual=0.0, median_rel_error=0.0, n_points=10, n_inliers=10,
                  space="disparity", near=0.01, far=100.0)
    depth = inverse_to_metric(np.array([[np.nan, -np.inf, np.inf, 0.2]], dtype=np.float32), a)
    assert depth[0, 0] == 100.0 and depth[0, 1] == 100.0 and depth[0, 2] == 100.0
    assert depth[0, 3] == pytest.approx(2.0)


@pytest.mark.parametrize("units_per_metre", [1e-3, 1.0, 1e3])
def test_points_in_any_slam_units_align_and_the_range_follows_them(units_per_metre):
    """Points are in the requester's units (SLAM units before the peer is scaled), not metres."""
    rng = np.random.default_rng(7)
    z = scene_depth() * units_per_metre
    s, t = 0.37 / units_per_metre, 0.12 / units_per_metre
    pred = (1.0 / z - t) / s
    pts = sparse_points(z, rng, outliers=0.0)
    a = fit_inverse_depth(pred, pts, rng=rng)
    assert abs(a.scale - s) / s < 0.01 and abs(a.shift - t) / t < 0.01
    assert a.n_points == len(pts) and a.far == pytest.approx(FAR_FACTOR * np.median(pts[:, 2]))
    depth = inverse_to_metric(pred, a)
    assert np.median(np.abs(depth - z) / z) < 0.01
    a = fit_depth_scale(z / 1.7, sparse_points(z, rng))
    assert abs(a.scale - 1.7) / 1.7 < 0.01


def test_many_points_are_subsampled_for_ransac_deterministically_and_all_refine():
    rng = np.random.default_rng(11)
    z = scene_depth()
    s, t = 0.37, 0.12
    pred = (1.0 / z - t) / s
    pts = sparse_points(z, rng, n=65536, outliers=0.3)
    a = fit_inverse_depth(pred, pts)
    assert a.n_points > RANSAC_POINTS and a.n_inliers > 0.6 * a.n_points  # refined on all inliers, not the sample
    assert abs(a.scale - s) / s < 0.005 and abs(a.shift - t) / t < 0.005
    assert fit_inverse_depth(pred, pts) == a
