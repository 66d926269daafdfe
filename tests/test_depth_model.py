"""Presets, the checked-in test model and the ONNX Runtime wrapper, with real ONNX files."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from depth_worker.model import DepthModel, providers_for
from depth_worker.presets import PRESETS, get_preset, guess_preset, resolve_preset, round_to_multiple
from depth_worker.testmodel import (
    TEST_MODEL_NAME,
    TEST_MODEL_PATH,
    build_test_model_bytes,
    reference_output,
    write_test_model,
)
from shared.errors import UserError


def test_checked_in_test_model_equals_a_fresh_build():
    assert TEST_MODEL_PATH.is_file()
    assert TEST_MODEL_PATH.read_bytes() == build_test_model_bytes()
    assert TEST_MODEL_PATH.stat().st_size < 8192


def test_test_model_has_midas_small_signature_and_says_what_it_is():
    s = ort.InferenceSession(str(TEST_MODEL_PATH), providers=["CPUExecutionProvider"])
    (inp,), (out,) = s.get_inputs(), s.get_outputs()
    assert (inp.shape, inp.type) == ([1, 3, 256, 256], "tensor(float)")
    assert out.shape == [1, 256, 256]
    meta = s.get_modelmeta().custom_metadata_map
    assert meta["coplanar.preset"] == "midas_v21_small_256"
    assert "not a depth estimator" in meta["coplanar.what"]
    assert meta["coplanar.model"] == TEST_MODEL_NAME
    x = np.random.default_rng(3).normal(size=(1, 3, 256, 256)).astype(np.float32)
    np.testing.assert_allclose(s.run(None, {"input": x})[0], reference_output(x), atol=1e-5)


def test_preset_sizes_follow_the_reference_resize_rules():
    # MiDaS small: upper bound 256, multiple of 32, aspect kept -> 640x480 becomes 256x192 (w x h).
    assert get_preset("midas_v21_small_256").network_size(480, 640) == (192, 256)
    # DPT hybrid: "minimal" keeps the side whose scale is nearest 1: 480 -> 384, 640 -> 512.
    assert get_preset("dpt_hybrid_384").network_size(480, 640) == (384, 512)
    # Swin2 does not keep the aspect ratio.
    assert get_preset("dpt_swin2_tiny_256").network_size(480, 640) == (256, 256)
    assert get_preset("dpt_swin2_large_384").network_size(480, 640) == (384, 384)
    # Depth Anything V2: lower bound 518, multiple of 14 -> both sides >= 518.
    h, w = get_preset("depth_anything_v2_small").network_size(480, 640)
    assert h % 14 == 0 and w % 14 == 0 and min(h, w) >= 518 and (h, w) == (518, 686)
    for p in PRESETS.values():
        for hw in ((480, 640), (720, 1280), (1080, 1920), (300, 301)):
            nh, nw = p.network_size(*hw)
            assert nh % p.multiple == 0 and nw % p.multiple == 0
            if p.resize_mode == "upper_bound":
                assert max(nh, nw) <= p.size
    assert round_to_multiple(250.0, 32, max_val=256) == 256
    assert round_to_multiple(270.0, 32, max_val=256) == 256


def test_preset_guessing_from_file_names():
    assert guess_preset("weights/dpt_hybrid_384.onnx").name == "dpt_hybrid_384"
    assert guess_preset("midas_v21_small_256.onnx").name == "midas_v21_small_256"
    assert guess_preset("model-small.onnx").name == "midas_v21_small_256"
    assert guess_preset("dpt_swin2_tiny_256.onnx").name == "dpt_swin2_tiny_256"
    assert guess_preset("depth_anything_v2_vits.onnx").name == "depth_anything_v2_small"
    assert guess_preset("yolo.onnx") is None
    with pytest.raises(UserError, match="--preset"):
        resolve_preset("yolo.onnx", None)
    with pytest.raises(UserError, match="unknown depth model preset"):
        resolve_preset("x.onnx", "midas_huge")
    assert resolve_preset("yolo.onnx", None, "dpt_large_384").name == "dpt_large_384"


def test_model_wrapper_runs_the_test_model_on_cpu_and_resizes_back():
    m = DepthModel(TEST_MODEL_PATH, device="auto")
    assert m.provider == "CPUExecutionProvider"  # this machine's onnxruntime has no GPU providers
    assert m.fixed_size == (256, 256) and m.preset.name == "midas_v21_small_256"
    assert m.warm_up() > 0
    img = np.zeros((480, 640, 3), np.uint8)
    img[:, 320:] = 255  # right half white: the blurred luminance is high there
    out, times = m.predict(img)
    assert out.shape == (480, 640) and out.dtype == np.float32
    assert out[:, :300].mean() < 0.05 and out[:, 340:].mean() > 0.95
    assert times.infer_ms > 0
    assert "not a depth estimator" in m.describe()


def test_dynamic_model_gets_preset_sizes(tmp_path):
    path = write_test_model(tmp_path / "luma-dynamic.onnx", size=None, name="coplanar-test-luma-dynamic",
                            preset="depth_anything_v2_small")
    m = DepthModel(path)
    assert m.fixed_size is None
    x = m.preprocess(np.zeros((480, 640, 3), np.uint8))
    assert x.shape == (1, 3, 518, 686)
    out, _ = m.predict(np.full((480, 640, 3), 200, np.uint8))
    assert out.shape == (480, 640)
    np.testing.assert_allclose(out[100:380, 100:540], 200 / 255, atol=2e-3)


def test_bad_model_files_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        DepthModel(tmp_path / "missing.onnx")
    junk = tmp_path / "dpt_hybrid_384.onnx"
    junk.write_bytes(b"not an onnx file")
    with pytest.raises(UserError, match="could not load"):
        DepthModel(junk)
    with pytest.raises(UserError, match="no CUDA provider"):
        providers_for("cuda", ["CPUExecutionProvider"])
    assert providers_for("auto", ["CUDAExecutionProvider", "CPUExecutionProvider"]) == [
        "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert providers_for("cpu", ["CUDAExecutionProvider", "CPUExecutionProvider"]) == ["CPUExecutionProvider"]


def test_preprocessing_is_rgb_normalised_nchw():
    m = DepthModel(TEST_MODEL_PATH)
    img = np.random.default_rng(5).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    x = m.preprocess(img)
    assert x.shape == (1, 3, 256, 256) and x.dtype == np.float32 and x.flags["C_CONTIGUOUS"]
    import cv2

    rgb = cv2.resize(img, (256, 256), interpolation=cv2.INTER_CUBIC)[:, :, ::-1].astype(np.float64) / 255.0
    expected = ((rgb - np.array(m.preset.mean)) / np.array(m.preset.std)).transpose(2, 0, 1)[None]
    np.testing.assert_allclose(x, expected, atol=1e-4)


def test_metric_models_pass_through_or_get_a_scale_fit(tmp_path):
    import time

    import cv2

    from depth_worker.server import DepthPipeline
    from shared.protocol import DepthReply, DepthRequest

    path = write_test_model(tmp_path / "luma-metric.onnx", size=None, name="luma-metric",
                            preset="depth_anything_v2_metric_small")
    model = DepthModel(path)
    assert model.kind == "metric"
    ramp = np.linspace(40, 220, 320)[None, :, None] * np.ones((240, 1, 3))
    img = np.clip(ramp, 0, 255).astype(np.uint8)
    pred, _ = model.predict(img)
    rng = np.random.default_rng(2)
    u, v = rng.integers(10, 310, 100), rng.integers(10, 230, 100)
    pts = tuple((float(a), float(b), 2.0 * float(pred[b, a])) for a, b in zip(u, v, strict=True))
    req = DepthRequest("a", 1, time.time(), "png", cv2.imencode(".png", img)[1].tobytes(), pts)
    plain = DepthPipeline(model, "luma-metric").process(req).reply
    assert isinstance(plain, DepthReply) and plain.kind == "metric" and plain.scale is None
    fitted = DepthPipeline(model, "luma-metric", metric_scale_fit=True).process(req).reply
    assert fitted.kind == "metric" and fitted.scale == pytest.approx(2.0, rel=0.01) and fitted.shift is None
