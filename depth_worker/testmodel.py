"""The project's own small ONNX test model: blurred luminance, not a depth estimator.

No weights can be downloaded here, so tests, benchmarks and the demo need a model that
ONNX Runtime really runs and that has a real preset's signature. This graph takes what
MiDaS v2.1 small takes (1×3×256×256 float, ImageNet-normalised RGB) and returns what it
returns (1×256×256 float), computing the Rec. 601 luminance of the de-normalised image
followed by a 5×5 Gaussian blur. It is deterministic, a few kilobytes, and says what it
is in its name and metadata.

The generated file is checked in under depth_worker/models/ so the runtime needs only
onnxruntime; the `onnx` package is needed only to rebuild it
(`python -m coplanar.depth_worker.testmodel`), and a test checks the file equals a fresh build.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from coplanar.depth_worker.presets import IMAGENET_MEAN, IMAGENET_STD

MODELS_DIR = Path(__file__).resolve().parent / "models"
TEST_MODEL_NAME = "coplanar-test-luma-256"
TEST_MODEL_PATH = MODELS_DIR / f"{TEST_MODEL_NAME}.onnx"
TEST_MODEL_PRESET = "midas_v21_small_256"
WHAT = "blurred luminance (Rec. 601 luma, 5x5 Gaussian); a test model, not a depth estimator"

LUMA = np.array([0.299, 0.587, 0.114])  # applied to RGB channels, in the input's channel order
# Pinned so the bytes do not change with the installed onnx version.
IR_VERSION = 8
OPSET = 13


def gaussian_kernel(size: int = 5, sigma: float = 1.0) -> np.ndarray:
    ax = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    g = np.exp(-(ax**2) / (2.0 * sigma**2))
    k = np.outer(g, g)
    return k / k.sum()


def reference_output(x: np.ndarray) -> np.ndarray:
    """What the graph computes, in numpy, for a (1, 3, H, W) input: (1, H, W)."""
    mean = np.asarray(IMAGENET_MEAN).reshape(1, 3, 1, 1)
    std = np.asarray(IMAGENET_STD).reshape(1, 3, 1, 1)
    rgb = x.astype(np.float64) * std + mean
    luma = np.tensordot(LUMA, rgb[0], axes=(0, 0))
    k = gaussian_kernel()
    padded = np.pad(luma, 2)
    h, w = luma.shape
    out = np.zeros_like(luma)
    for dy in range(5):
        for dx in range(5):
            out += k[dy, dx] * padded[dy:dy + h, dx:dx + w]
    return out[None].astype(np.float32)


def ramp_image(h: int = 480, w: int = 640, seed: int = 0) -> np.ndarray:
    """A BGR left-to-right brightness ramp with a little texture: the test model's output
    (luminance) varies across it, so a reply shows whether the image came through whole."""
    rng = np.random.default_rng(seed)
    ramp = np.linspace(30, 225, w)[None, :, None] * np.ones((h, 1, 3))
    return np.clip(ramp + rng.normal(0, 3, (h, w, 3)), 0, 255).astype(np.uint8)


def build_test_model(size: int | None = 256, name: str = TEST_MODEL_NAME, preset: str = TEST_MODEL_PRESET):
    """The test model as an onnx.ModelProto; size None gives dynamic height and width."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if size is None:
        in_shape: list[int | str] = [1, 3, "height", "width"]
        out_shape: list[int | str] = [1, "height", "width"]
    else:
        in_shape = [1, 3, size, size]
        out_shape = [1, size, size]
    std = np.asarray(IMAGENET_STD)
    mean = np.asarray(IMAGENET_MEAN)
    # Luma of the de-normalised image: sum_c w_c * (x_c * std_c + mean_c), as one 1×1 convolution.
    luma_w = (LUMA * std).reshape(1, 3, 1, 1).astype(np.float32)
    luma_b = np.array([float(np.dot(LUMA, mean))], dtype=np.float32)
    blur_w = gaussian_kernel().reshape(1, 1, 5, 5).astype(np.float32)
    initializers = [
        numpy_helper.from_array(luma_w, "luma_weight"),
        numpy_helper.from_array(luma_b, "luma_bias"),
        numpy_helper.from_array(blur_w, "blur_weight"),
        numpy_helper.from_array(np.array([1], dtype=np.int64), "channel_axis"),
    ]
    nodes = [
        helper.make_node("Conv", ["input", "luma_weight", "luma_bias"], ["luma"], name="luma"),
        helper.make_node("Conv", ["luma", "blur_weight"], ["blurred"], name="blur", pads=[2, 2, 2, 2]),
        helper.make_node("Squeeze", ["blurred", "channel_axis"], ["output"], name="squeeze"),
    ]
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, in_shape)],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, out_shape)],
        initializer=initializers,
        doc_string=WHAT,
    )
    model = helper.make_model(
        graph,
        producer_name="coplanar",
        producer_version="1",
        ir_version=IR_VERSION,
        opset_imports=[helper.make_opsetid("", OPSET)],
        doc_string=WHAT,
    )
    helper.set_model_props(model, {"coplanar.preset": preset, "coplanar.model": name, "coplanar.what": WHAT})
    onnx.checker.check_model(model)
    return model


def build_test_model_bytes(size: int | None = 256, name: str = TEST_MODEL_NAME,
                           preset: str = TEST_MODEL_PRESET) -> bytes:
    return build_test_model(size, name, preset).SerializeToString()


def write_test_model(path: Path = TEST_MODEL_PATH, size: int | None = 256, name: str = TEST_MODEL_NAME,
                     preset: str = TEST_MODEL_PRESET) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(build_test_model_bytes(size, name, preset))
    return path


if __name__ == "__main__":
    out = write_test_model(Path(sys.argv[1]) if len(sys.argv) > 1 else TEST_MODEL_PATH)
    print(f"wrote {out} ({out.stat().st_size} bytes): {WHAT}")
