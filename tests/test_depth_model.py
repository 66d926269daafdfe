"""Presets, the checked-in test model and the ONNX Runtime wrapper, with real ONNX files."""

from __future__ import annotations

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from coplanar.depth_worker.model import DepthModel, providers_for
from coplanar.depth_worker.presets import PRESETS, get_preset, guess_preset, resolve_preset, round_to_multiple
from coplanar.depth_worker.testmodel import (
    TEST_MODEL_NAME,
    TEST_MODEL_PATH,
    build_test_model_bytes,
    reference_output,
    write_test_model,
)
from coplanar.shared.errors import UserError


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


# FACTS.md "Monocular depth models", row by row: (size, keep aspect, resize mode, multiple, mean, std, output).
IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
HALF = ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
FACTS_TABLE = {
    "midas_v21_small_256": (256, True, "upper_bound", 32, *IMAGENET, "inverse_relative"),
    "dpt_hybrid_384": (384, True, "minimal", 32, *HALF, "inverse_relative"),
    "dpt_large_384": (384, True, "minimal", 32, *HALF, "inverse_relative"),
    "dpt_swin2_tiny_256": (256, False, None, 32, *HALF, "inverse_relative"),
    "dpt_swin2_large_384": (384, False, None, 32, *HALF, "inverse_relative"),
    "depth_anything_v2_small": (518, True, "lower_bound", 14, *IMAGENET, "inverse_relative"),
    "depth_anything_v2_metric_small": (518, True, "lower_bound", 14, *IMAGENET, "metric"),
}


@pytest.mark.parametrize("name", sorted(FACTS_TABLE))
def test_each_preset_is_the_facts_table_row(name):
    size, keep, mode, multiple, mean, std, kind = FACTS_TABLE[name]
    p = get_preset(name)
    assert (p.size, p.keep_aspect, p.multiple, p.mean, p.std, p.kind) == (size, keep, multiple, mean, std, kind)
    if keep:  # without the aspect kept the resize mode only picks the rounding, not the size
        assert p.resize_mode == mode


def test_the_presets_are_exactly_the_facts_table():
    assert set(PRESETS) == set(FACTS_TABLE)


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
    rgb = cv2.resize(img, (256, 256), interpolation=cv2.INTER_CUBIC)[:, :, ::-1].astype(np.float64) / 255.0
    # MiDaS v2.1 small normalises with the ImageNet mean and std (FACTS.md), written out, not read from the preset.
    expected = ((rgb - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])).transpose(2, 0, 1)[None]
    np.testing.assert_allclose(x, expected, atol=1e-4)


def test_metric_models_pass_through_or_get_a_scale_fit(tmp_path):
    import time

    from coplanar.depth_worker.server import DepthPipeline
    from coplanar.shared.protocol import DepthReply, DepthRequest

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
    # The reply's data is exactly z = scale·pred (PROTOCOL.md: scale set, shift nil), nothing clipped.
    expected = (pred * np.float32(fitted.scale)).astype("<f2").tobytes()
    assert fitted.data == expected


def _model(path, nodes, in_type, in_shape, out_shape, initializers=(), preset="midas_v21_small_256"):
    """A small real ONNX file: `nodes` from "input" to "output"."""
    graph = helper.make_graph(
        nodes, path.stem, [helper.make_tensor_value_info("input", in_type, in_shape)],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, out_shape)], initializer=list(initializers))
    model = helper.make_model(graph, ir_version=8, opset_imports=[helper.make_opsetid("", 13)])
    helper.set_model_props(model, {"coplanar.preset": preset})
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _red_channel_nodes(source: str, scale: float):
    """Conv picking channel 0 (R in the model's RGB order), times scale: (1,1,H,W) "red"."""
    w = np.zeros((1, 3, 1, 1), np.float32)
    w[0, 0] = scale
    return [helper.make_node("Conv", [source, "pick_w"], ["red"])], [numpy_helper.from_array(w, "pick_w")]


def test_uint8_input_gets_the_resized_rgb_bytes(tmp_path):
    """An export with the normalisation baked in takes uint8 NCHW: the worker feeds RGB bytes, not floats."""
    conv, inits = _red_channel_nodes("f", 1.0 / 255.0)
    nodes = [helper.make_node("Cast", ["input"], ["f"], to=TensorProto.FLOAT), *conv,
             helper.make_node("Squeeze", ["red", "axis1"], ["output"])]
    inits.append(numpy_helper.from_array(np.array([1], np.int64), "axis1"))
    path = _model(tmp_path / "baked.onnx", nodes, TensorProto.UINT8, [1, 3, 256, 256], [1, 256, 256], inits)
    m = DepthModel(path)
    assert m.input_dtype == np.uint8 and m.warm_up() > 0
    img = np.random.default_rng(1).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    x = m.preprocess(img)
    assert x.dtype == np.uint8 and x.shape == (1, 3, 256, 256)
    out, _ = m.predict(img)
    np.testing.assert_allclose(out, cv2.resize(img, (256, 256), interpolation=cv2.INTER_CUBIC)[:, :, 2] / 255.0,
                               atol=1e-6)


def test_other_input_types_are_a_user_error_naming_the_type(tmp_path):
    nodes = [helper.make_node("Cast", ["input"], ["f"], to=TensorProto.FLOAT),
             helper.make_node("ReduceMean", ["f"], ["output"], axes=[1], keepdims=0)]
    path = _model(tmp_path / "ints.onnx", nodes, TensorProto.INT32, [1, 3, 256, 256], [1, 256, 256])
    with pytest.raises(UserError, match=r"tensor\(int32\)"):
        DepthModel(path)


def test_a_model_that_fails_its_warm_up_is_a_user_error(tmp_path):
    """Loads (dynamic input), but its fixed Reshape cannot take the preset's 192x256 input."""
    nodes = [helper.make_node("ReduceMean", ["input"], ["m"], axes=[1], keepdims=0),
             helper.make_node("Reshape", ["m", "shape"], ["output"])]
    inits = [numpy_helper.from_array(np.array([1, 256, 256], np.int64), "shape")]
    path = _model(tmp_path / "rigid.onnx", nodes, TensorProto.FLOAT, [1, 3, "h", "w"], [1, 256, 256], inits)
    m = DepthModel(path)
    with pytest.raises(UserError, match="failed its warm-up run.*--preset midas_v21_small_256"):
        m.warm_up()


@pytest.mark.parametrize("layout", ["1HW1", "11HW", "1HW", "NHW"])
def test_output_layouts_with_singleton_axes_give_the_same_map(tmp_path, layout):
    conv, inits = _red_channel_nodes("input", 1.0)
    tail = {
        "1HW1": ([helper.make_node("Transpose", ["red"], ["output"], perm=[0, 2, 3, 1])], [1, 64, 64, 1]),
        "11HW": ([helper.make_node("Identity", ["red"], ["output"])], [1, 1, 64, 64]),
        "1HW": ([helper.make_node("Squeeze", ["red", "axis1"], ["output"])], [1, 64, 64]),
        "NHW": ([helper.make_node("Squeeze", ["red", "axis1"], ["output"])], ["batch", 64, 64]),
    }[layout]
    inits.append(numpy_helper.from_array(np.array([1], np.int64), "axis1"))
    path = _model(tmp_path / f"{layout}.onnx", conv + tail[0], TensorProto.FLOAT, [1, 3, 64, 64], tail[1], inits)
    m = DepthModel(path)
    # A gradient that differs along rows and columns: a swapped or sliced layout cannot match it.
    v, u = np.mgrid[0:64, 0:64]
    img = np.zeros((64, 64, 3), np.uint8)
    img[:, :, 2] = (u * 3 + v).astype(np.uint8)  # BGR: channel 2 is red
    x = m.preprocess(img)
    out, _ = m.predict(img)
    assert out.shape == (64, 64)
    np.testing.assert_allclose(out, x[0, 0], atol=1e-6)


def test_output_without_two_spatial_axes_is_a_user_error(tmp_path):
    nodes = [helper.make_node("Identity", ["input"], ["output"])]  # (1, 3, H, W): three maps, not one
    path = _model(tmp_path / "rgb.onnx", nodes, TensorProto.FLOAT, [1, 3, 64, 64], [1, 3, 64, 64])
    with pytest.raises(UserError, match=r"outputs output of shape \[1, 3, 64, 64\]"):
        DepthModel(path)
