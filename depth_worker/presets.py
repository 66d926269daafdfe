"""Preprocessing and output meaning of each monocular depth model family.

The numbers follow the models' reference code (FACTS.md, "Monocular depth models"):
input size, whether the aspect ratio is kept and how the size is bounded, the multiple
the network needs, the normalisation, and what the output means. A fixed-size ONNX
export overrides the size rules: its input shape is what it accepts.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from coplanar.shared.errors import UserError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HALF = (0.5, 0.5, 0.5)

# Output kinds, as DepthReply.kind names them.
INVERSE_RELATIVE = "inverse_relative"
METRIC = "metric"

# How the size is chosen when the aspect ratio is kept (MiDaS reference resize modes):
# upper_bound: the image fits inside size×size; lower_bound: it covers size×size;
# minimal: the side whose scale is closest to 1 decides.
RESIZE_MODES = ("upper_bound", "lower_bound", "minimal")


@dataclass(frozen=True)
class Preset:
    name: str
    size: int
    keep_aspect: bool
    resize_mode: str
    multiple: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    kind: str
    description: str
    # File-name fragments (lower case) that identify an export of this family.
    aliases: tuple[str, ...] = ()

    def network_size(self, height: int, width: int) -> tuple[int, int]:
        """(net_h, net_w) for an image of height×width when the model accepts any size."""
        scale_h = self.size / height
        scale_w = self.size / width
        if self.keep_aspect:
            if self.resize_mode == "upper_bound":
                scale_h = scale_w = min(scale_h, scale_w)
            elif self.resize_mode == "lower_bound":
                scale_h = scale_w = max(scale_h, scale_w)
            elif abs(1.0 - scale_w) < abs(1.0 - scale_h):
                scale_h = scale_w
            else:
                scale_w = scale_h
        if self.resize_mode == "upper_bound":
            bounds = {"max_val": self.size}
        elif self.resize_mode == "lower_bound":
            bounds = {"min_val": self.size}
        else:
            bounds = {}
        net_h = round_to_multiple(scale_h * height, self.multiple, **bounds)
        net_w = round_to_multiple(scale_w * width, self.multiple, **bounds)
        return net_h, net_w


def round_to_multiple(x: float, multiple: int, min_val: int = 0, max_val: int | None = None) -> int:
    """Nearest multiple of `multiple`, pushed down under max_val or up over min_val."""
    y = int(round(x / multiple) * multiple)
    if max_val is not None and y > max_val:
        y = int(math.floor(x / multiple) * multiple)
    if y < min_val:
        y = int(math.ceil(x / multiple) * multiple)
    return max(y, multiple)


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset("midas_v21_small_256", 256, True, "upper_bound", 32, IMAGENET_MEAN, IMAGENET_STD,
               INVERSE_RELATIVE, "MiDaS v2.1 small (EfficientNet-Lite3), 256",
               ("midas_v21_small", "midas-v21-small", "model-small", "midas_small")),
        Preset("dpt_hybrid_384", 384, True, "minimal", 32, HALF, HALF, INVERSE_RELATIVE,
               "DPT hybrid (ViT-Hybrid + ResNet-50), 384", ("dpt_hybrid", "dpt-hybrid")),
        Preset("dpt_large_384", 384, True, "minimal", 32, HALF, HALF, INVERSE_RELATIVE,
               "DPT large (ViT-L/16), 384", ("dpt_large", "dpt-large")),
        Preset("dpt_swin2_tiny_256", 256, False, "minimal", 32, HALF, HALF, INVERSE_RELATIVE,
               "DPT Swin2 tiny, 256", ("swin2_tiny", "swin2-tiny")),
        Preset("dpt_swin2_large_384", 384, False, "minimal", 32, HALF, HALF, INVERSE_RELATIVE,
               "DPT Swin2 large, 384", ("swin2_large", "swin2-large")),
        Preset("depth_anything_v2_small", 518, True, "lower_bound", 14, IMAGENET_MEAN, IMAGENET_STD,
               INVERSE_RELATIVE, "Depth Anything V2 small (ViT-S), 518, relative disparity",
               ("depth_anything_v2_vits", "depth_anything_v2_small", "depth-anything-v2-small",
                "depth_anything_v2", "depth-anything-v2", "depthanythingv2")),
        Preset("depth_anything_v2_metric_small", 518, True, "lower_bound", 14, IMAGENET_MEAN, IMAGENET_STD,
               METRIC, "Depth Anything V2 metric (Hypersim indoor / VKITTI outdoor) small, 518, metres",
               ("depth_anything_v2_metric", "depth-anything-v2-metric", "metric_hypersim_vits",
                "metric_vkitti_vits", "depth_anything_v2_metric_hypersim", "depth_anything_v2_metric_vkitti")),
    )
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise UserError(
            f"unknown depth model preset {name!r}; use one of: {', '.join(sorted(PRESETS))}"
        ) from None


def guess_preset(model_path: Path | str) -> Preset | None:
    """The preset whose alias appears in the model's file name, or None."""
    stem = re.sub(r"[\s.]+", "_", Path(model_path).name.lower())
    # Longer aliases first so "depth_anything_v2_vits" wins over "depth_anything_v2".
    candidates = sorted(
        ((alias, preset) for preset in PRESETS.values() for alias in (preset.aliases + (preset.name,))),
        key=lambda ap: -len(ap[0]),
    )
    for alias, preset in candidates:
        if alias.replace("-", "_") in stem.replace("-", "_"):
            return preset
    return None


def resolve_preset(model_path: Path | str, name: str | None, embedded: str | None = None) -> Preset:
    """The preset named on the command line, else the one the model file declares, else from its name."""
    if name:
        return get_preset(name)
    if embedded:
        return get_preset(embedded)
    guessed = guess_preset(model_path)
    if guessed is None:
        raise UserError(
            f"cannot tell which model family {Path(model_path).name} belongs to from its name; "
            f"pass --preset with one of: {', '.join(sorted(PRESETS))}"
        )
    return guessed
