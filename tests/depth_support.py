"""Helpers the depth-worker tests share (tests/ is on sys.path; this is not a test module)."""

from __future__ import annotations

import time

import numpy as np


def wait_for(pred, timeout: float = 10.0, step: float = 0.02):
    """Poll `pred` until it gives something true or `timeout` passes; its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(step)
    return pred()


def ramp_image(h: int = 480, w: int = 640, seed: int = 0) -> np.ndarray:
    """Left-to-right brightness ramp with texture: the test model's output varies across it."""
    rng = np.random.default_rng(seed)
    ramp = np.linspace(30, 225, w)[None, :, None] * np.ones((h, 1, 3))
    return np.clip(ramp + rng.normal(0, 3, (h, w, 3)), 0, 255).astype(np.uint8)
