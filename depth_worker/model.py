"""One ONNX Runtime session running a monocular depth model, with its preset's pre/post-processing.

Execution providers in the order FACTS.md gives: TensorRT, CUDA, CPU. `onnxruntime-gpu`
brings the first two and replaces `onnxruntime` (install one, never both: the `gpu`
extra of this package). The input size comes from the model: a fixed-size export is fed
exactly its size, a dynamic one gets the preset's size rules applied to each image.

The input is float32 or float16 (normalised as the preset says) or uint8 (an export with
the normalisation baked in: it gets the resized RGB bytes). The output may carry any
singleton axes around its two spatial ones ((1,H,W), (1,1,H,W), (1,H,W,1)); which axes are
spatial is read from the declared output shape when the model loads.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from coplanar.depth_worker import DEVICES
from coplanar.depth_worker.presets import Preset, resolve_preset
from coplanar.shared.errors import UserError

INPUT_TYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(uint8)": np.uint8}
TRT_CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "coplanar" / "tensorrt"
GPU_INSTALL_HINT = (
    "install the GPU build of ONNX Runtime in place of the CPU one "
    "(pip uninstall onnxruntime && pip install 'coplanar[gpu]'; never both)"
)


@dataclass(frozen=True)
class StageTimes:
    preprocess_ms: float
    infer_ms: float
    postprocess_ms: float


def providers_for(device: str, available: list[str] | None = None) -> list:
    """The provider list to ask ONNX Runtime for, best first."""
    if device not in DEVICES:
        raise UserError(f"unknown --device {device!r}; use one of: {', '.join(DEVICES)}")
    available = list(ort.get_available_providers() if available is None else available)
    if device == "cpu":
        return ["CPUExecutionProvider"]
    chosen: list = []
    if "TensorrtExecutionProvider" in available:
        TRT_CACHE_DIR.mkdir(parents=True, exist_ok=True)
        # Building an engine takes minutes; the cache makes the second start fast.
        chosen.append(("TensorrtExecutionProvider", {
            "trt_engine_cache_enable": True,
            "trt_engine_cache_path": str(TRT_CACHE_DIR),
        }))
    if "CUDAExecutionProvider" in available:
        chosen.append("CUDAExecutionProvider")
    if device == "cuda" and not chosen:
        raise UserError(f"--device cuda was asked for but this ONNX Runtime has no CUDA provider; {GPU_INSTALL_HINT}")
    chosen.append("CPUExecutionProvider")
    return chosen


def spatial_axes(shape: list) -> tuple[int, int] | None:
    """The two spatial axes of a declared output shape, or None when they cannot be told apart.

    Axes declared 1 are dropped, and so is a symbolic first axis of a 3-D or 4-D output (the
    batch: the worker feeds one image).
    """
    keep = [i for i, d in enumerate(shape)
            if not (d == 1 or (i == 0 and len(shape) > 2 and not isinstance(d, int)))]
    return (keep[0], keep[1]) if len(keep) == 2 else None


class DepthModel:
    """A loaded model: `predict(image_bgr)` returns its raw output resized to the image, float32."""

    def __init__(self, path: Path | str, preset: str | None = None, device: str = "auto",
                 threads: int = 0) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise UserError(f"depth model file {self.path} does not exist; pass an .onnx file to --model")
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = int(threads)
        options.log_severity_level = 3
        # ORT threads busy-wait after a run by default, starving the cv2 pre/post-processing that follows.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        providers = providers_for(device)
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=options, providers=providers)
        except Exception as exc:  # ORT raises several error types (InvalidProtobuf, Fail, ...) with a message
            raise UserError(
                f"ONNX Runtime could not load {self.path} ({str(exc).splitlines()[0]}); pass a valid .onnx model"
            ) from exc
        self.providers = self.session.get_providers()
        self.provider = self.providers[0]
        if device == "cuda" and self.provider not in ("CUDAExecutionProvider", "TensorrtExecutionProvider"):
            raise UserError(
                f"ONNX Runtime fell back to {self.provider} for {self.path.name} although --device cuda was asked "
                f"for (CUDA or cuDNN libraries missing?); fix the CUDA install or use --device cpu"
            )
        meta = self.session.get_modelmeta().custom_metadata_map
        self.metadata = dict(meta)
        self.preset: Preset = resolve_preset(self.path, preset, meta.get("coplanar.preset"))
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise UserError(
                f"{self.path.name} takes {len(inputs)} input(s) of shape "
                f"{[i.shape for i in inputs]}; a depth model takes one N×3×H×W image"
            )
        inp = inputs[0]
        self.input_name = inp.name
        if inp.type not in INPUT_TYPES:
            raise UserError(
                f"{self.path.name} takes its image as {inp.type}; this worker feeds float, float16 or uint8 "
                f"(normalisation baked in) N×3×H×W: re-export the model with one of those input types"
            )
        self.input_dtype = INPUT_TYPES[inp.type]
        output = self.session.get_outputs()[0]
        self.output_name = output.name
        self.output_shape = list(output.shape)
        axes = spatial_axes(self.output_shape)
        if axes is None:
            raise UserError(
                f"{self.path.name} outputs {output.name} of shape {self.output_shape}; a depth model outputs one "
                f"H×W map, possibly with singleton axes around it (1×H×W, 1×1×H×W, 1×H×W×1)"
            )
        self._spatial = axes
        channels = inp.shape[1]
        if isinstance(channels, int) and channels != 3:
            raise UserError(f"{self.path.name} takes {channels} channels; a depth model takes 3 (RGB)")
        h, w = inp.shape[2], inp.shape[3]
        self.fixed_size: tuple[int, int] | None = (h, w) if isinstance(h, int) and isinstance(w, int) else None
        # An export may fix one side only: that side is what it accepts.
        self._fixed_h = h if isinstance(h, int) and h > 0 else None
        self._fixed_w = w if isinstance(w, int) and w > 0 else None
        self.input_shape = inp.shape
        self.kind = self.preset.kind
        self.runs = 0  # inferences run, warm-up included
        self._blob_params = cv2.dnn.Image2BlobParams()
        self._blob_params.mean = tuple(float(m) * 255.0 for m in self.preset.mean)  # RGB, as is the output
        self._blob_params.scalefactor = tuple(1.0 / (float(sd) * 255.0) for sd in self.preset.std)
        self._blob_params.swapRB = True
        self._blob_params.ddepth = cv2.CV_32F

    @property
    def is_gpu(self) -> bool:
        return self.provider in ("CUDAExecutionProvider", "TensorrtExecutionProvider")

    def describe(self) -> str:
        size = "x".join(str(d) for d in self.input_shape)
        what = self.metadata.get("coplanar.what")
        text = (f"{self.path.name}: preprocessing preset {self.preset.name} ({self.preset.description}), "
                f"input {self.input_name} {size}, output {self.kind}, provider {self.provider}")
        return f"{text}; {what}" if what else text

    def network_size(self, height: int, width: int) -> tuple[int, int]:
        if self.fixed_size is not None:
            return self.fixed_size
        net_h, net_w = self.preset.network_size(height, width)
        return self._fixed_h or net_h, self._fixed_w or net_w

    def preprocess(self, image_bgr: np.ndarray) -> np.ndarray:
        h, w = image_bgr.shape[:2]
        net_h, net_w = self.network_size(h, w)
        resized = cv2.resize(image_bgr, (net_w, net_h), interpolation=cv2.INTER_CUBIC)
        if self.input_dtype == np.uint8:
            return np.ascontiguousarray(resized[:, :, ::-1].transpose(2, 0, 1)[None])
        # One pass for BGR->RGB, mean, the per-channel 1/std and HWC->NCHW (8x faster than numpy).
        x = cv2.dnn.blobFromImageWithParams(resized, self._blob_params)
        return x if self.input_dtype == np.float32 else x.astype(self.input_dtype)

    def infer(self, x: np.ndarray) -> np.ndarray:
        self.runs += 1
        out = np.asarray(self.session.run([self.output_name], {self.input_name: x})[0], dtype=np.float32)
        a, b = self._spatial
        if out.ndim != len(self.output_shape) or out.size != out.shape[a] * out.shape[b]:
            raise RuntimeError(f"{self.path.name} returned shape {out.shape}, not its declared {self.output_shape} "
                               f"with singleton axes besides {a} and {b}")
        return np.ascontiguousarray(out.reshape(out.shape[a], out.shape[b]))

    @staticmethod
    def postprocess(pred: np.ndarray, height: int, width: int, out: np.ndarray | None = None) -> np.ndarray:
        """pred at (height, width), cubic; into `out` (float32, that shape) when given, else a new array.

        At the model's own size pred itself comes back (no copy).
        """
        if pred.shape == (height, width):
            return pred
        return cv2.resize(pred, (width, height), dst=out, interpolation=cv2.INTER_CUBIC)

    def predict(self, image_bgr: np.ndarray, out_hw: tuple[int, int] | None = None) -> tuple[np.ndarray, StageTimes]:
        """Raw model output resized to out_hw (default: the image's size)."""
        t0 = time.perf_counter()
        x = self.preprocess(image_bgr)
        t1 = time.perf_counter()
        pred = self.infer(x)
        t2 = time.perf_counter()
        h, w = out_hw if out_hw is not None else image_bgr.shape[:2]
        out = self.postprocess(pred, h, w)
        t3 = time.perf_counter()
        return out, StageTimes((t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3)

    def warm_up(self, height: int = 480, width: int = 640, runs: int = 2) -> float:
        """Run the model on a blank image so the first real request does not pay for allocation/engine build."""
        blank = np.full((height, width, 3), 127, dtype=np.uint8)
        t0 = time.perf_counter()
        try:
            for _ in range(runs):
                self.predict(blank)
        except Exception as exc:  # ORT raises several types; whatever it is, the model cannot serve
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise UserError(
                f"{self.path.name} failed its warm-up run on a {width}x{height} image ({first[:300]}); "
                f"check that --preset {self.preset.name} matches the model's input"
            ) from exc
        return (time.perf_counter() - t0) * 1e3
