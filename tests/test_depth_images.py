"""Request image decoding: header sizes, reduced JPEG decoding, answers at the request's size."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from depth_worker.images import decode_image, header_size, reduction_for
from depth_worker.model import DepthModel
from depth_worker.server import DepthPipeline
from depth_worker.testmodel import write_test_model
from shared.protocol import DepthError, DepthReply, DepthRequest


def textured(h, w, seed=0):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (0, 0), 1.5)


@pytest.mark.parametrize("h,w", [(480, 640), (1, 1), (719, 1281), (1080, 1920)])
def test_header_size_of_jpeg_progressive_jpeg_and_png(h, w):
    img = textured(h, w)
    for ext, params in ((".jpg", []), (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]), (".png", [])):
        data = cv2.imencode(ext, img, params)[1].tobytes()
        assert header_size(data) == (h, w), ext


def test_header_size_rejects_garbage():
    assert header_size(b"") is None
    assert header_size(b"\xff\xd8\xff\xda\x00\x02") is None
    assert header_size(b"GIF89a....") is None
    assert header_size(b"\xff\xd8" + b"\x00" * 40) is None


def test_reduction_never_goes_below_the_network_size():
    assert reduction_for((480, 640), (256, 256)) == 1   # 240 rows would be fewer than 256
    assert reduction_for((480, 640), (192, 256)) == 2
    assert reduction_for((1080, 1920), (518, 921)) == 2
    assert reduction_for((2160, 3840), (256, 256)) == 8


def test_reduced_decode_answers_at_full_size(tmp_path):
    path = write_test_model(tmp_path / "luma-dyn.onnx", size=None, name="luma-dyn", preset="midas_v21_small_256")
    model = DepthModel(path)
    img = textured(1080, 1920)
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    image, size = decode_image(data, model.network_size)
    assert size == (1080, 1920)
    assert image.shape[:2] == (270, 480)  # MiDaS small wants 256x160 (w x h): 1/4 scale still covers it
    reply = DepthPipeline(model, "luma-dyn").process(DepthRequest("a", 5, time.time(), "jpeg", data)).reply
    assert isinstance(reply, DepthReply) and (reply.w, reply.h) == (1920, 1080)
    out = np.frombuffer(reply.data, "<f2").reshape(1080, 1920).astype(np.float32)
    full, _ = model.predict(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))
    # Same model input up to the decoder's downsampling filter: the outputs agree closely.
    assert np.median(np.abs(out - full)) < 0.01


def test_oversized_image_is_refused_from_its_header(tmp_path):
    path = write_test_model(tmp_path / "luma-dyn.onnx", size=None, name="luma-dyn", preset="midas_v21_small_256")
    pipe = DepthPipeline(DepthModel(path), "luma-dyn")
    # A PNG header claiming 5000x5000: refused before anything is decoded.
    png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes()
    fake = png[:16] + (5000).to_bytes(4, "big") + (5000).to_bytes(4, "big") + png[24:]
    result = pipe.process(DepthRequest("a", 1, time.time(), "png", fake))
    assert isinstance(result.reply, DepthError) and "exceeds" in result.reply.error
