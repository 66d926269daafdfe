"""Request image decoding: header sizes, reduced JPEG decoding, answers at the request's size."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from coplanar.depth_worker.images import ImageRefused, decode_image, header_size, reduction_for
from coplanar.depth_worker.model import DepthModel
from coplanar.depth_worker.server import DepthPipeline
from coplanar.depth_worker.testmodel import TEST_MODEL_PATH, write_test_model
from coplanar.shared.protocol import DepthError, DepthReply, DepthRequest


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


def test_reduction_keeps_nine_tenths_of_the_network_size_a_side():
    assert reduction_for((480, 640), (256, 256)) == 2   # 240 rows for 256: 0.94 of them
    assert reduction_for((480, 640), (288, 288)) == 1   # 240 rows for 288: 0.83
    assert reduction_for((480, 640), (256, 256), min_cover=1.0) == 1
    assert reduction_for((480, 640), (192, 256)) == 2
    assert reduction_for((480, 640), (120, 160)) == 4
    assert reduction_for((1080, 1920), (518, 921)) == 2
    assert reduction_for((2160, 3840), (256, 256)) == 8


def test_reduced_decode_answers_at_full_size(tmp_path):
    path = write_test_model(tmp_path / "luma-dyn.onnx", size=None, name="luma-dyn", preset="midas_v21_small_256")
    model = DepthModel(path)
    img = textured(1080, 1920)
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    image, size = decode_image(data, "jpeg", model.network_size)
    assert size == (1080, 1920)
    assert image.shape[:2] == (135, 240)  # MiDaS small wants 256x128 (w x h): 1/8 scale has 240 of its 256 columns
    reply = DepthPipeline(model, "luma-dyn").process(DepthRequest("a", 5, time.time(), "jpeg", data)).reply
    assert isinstance(reply, DepthReply) and (reply.w, reply.h) == (1920, 1080)
    out = np.frombuffer(reply.data, "<f2").reshape(1080, 1920).astype(np.float32)
    full, _ = model.predict(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))
    # Same model input up to the decoder's downsampling filter: the outputs agree closely.
    assert np.median(np.abs(out - full)) < 0.01


def test_a_reduced_decode_short_of_the_network_input_gives_the_full_decodes_output():
    """The bundled 256x256 model on a 640x480 room frame: decoded at 1/2 (320x240), its output at full size is
    as close to the full decode's as the full decode's is to the output on the image before JPEG."""
    from coplanar.shared.sim import SequenceRenderer, room_spec

    model = DepthModel(TEST_MODEL_PATH)
    img = SequenceRenderer(room_spec("room-a", frames=30)).render(15).image
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
    image, size = decode_image(data, "jpeg", model.network_size)
    assert image.shape[:2] == (240, 320) and size == (480, 640)
    reduced, _ = model.predict(image, size)
    full, _ = model.predict(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))
    original, _ = model.predict(img)
    assert np.median(np.abs(reduced - full)) < 0.002
    assert np.median(np.abs(reduced - original)) < 1.5 * np.median(np.abs(full - original))


def test_oversized_image_is_refused_from_its_header(tmp_path):
    path = write_test_model(tmp_path / "luma-dyn.onnx", size=None, name="luma-dyn", preset="midas_v21_small_256")
    pipe = DepthPipeline(DepthModel(path), "luma-dyn")
    # A PNG header claiming 5000x5000: refused before anything is decoded.
    png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes()
    fake = png[:16] + (5000).to_bytes(4, "big") + (5000).to_bytes(4, "big") + png[24:]
    result = pipe.process(DepthRequest("a", 1, time.time(), "png", fake))
    assert isinstance(result.reply, DepthError) and "exceeds" in result.reply.error


def _junk_before_sof(jpeg: bytes, claim: tuple[int, int] | None = None) -> bytes:
    """One extraneous byte before the frame header (libjpeg warns and reads on), optionally a patched size."""
    j = jpeg.find(b"\xff\xc0")
    b = bytearray(jpeg)
    if claim is not None:
        b[j + 5:j + 7] = claim[0].to_bytes(2, "big")
        b[j + 7:j + 9] = claim[1].to_bytes(2, "big")
    return bytes(b[:j]) + b"\x00" + bytes(b[j:])


def _bomb() -> bytes:
    """632 bytes of JPEG whose frame header, hidden behind a junk byte, claims 20000x20000."""
    return _junk_before_sof(cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes(), (20000, 20000))


@pytest.fixture(scope="module")
def pipe(tmp_path_factory):
    path = write_test_model(tmp_path_factory.mktemp("m") / "luma-dyn.onnx", size=None, name="luma-dyn",
                            preset="midas_v21_small_256")
    return DepthPipeline(DepthModel(path), "luma-dyn")


def test_an_image_whose_header_cannot_be_read_is_refused_before_decoding(pipe):
    bomb = _bomb()
    assert len(bomb) < 1024 and header_size(bomb) is None
    result = pipe.process(DepthRequest("a", 1, time.time(), "jpeg", bomb))
    assert isinstance(result.reply, DepthError) and "header" in result.reply.error and result.reason == "image"
    # The same damage on an honest size is refused too: the worker never decodes what it cannot measure.
    tall = _junk_before_sof(cv2.imencode(".jpg", textured(5000, 64))[1].tobytes())
    with pytest.raises(ImageRefused, match="header"):
        decode_image(tall, "jpeg", pipe.model.network_size)


def test_the_image_must_be_the_format_its_enc_names(pipe):
    img = textured(48, 64)
    bmp = cv2.imencode(".bmp", img)[1].tobytes()
    png = cv2.imencode(".png", img)[1].tobytes()
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    for enc, data in (("png", bmp), ("jpeg", bmp), ("jpeg", png), ("png", jpg)):
        result = pipe.process(DepthRequest("a", 1, time.time(), enc, data))
        assert isinstance(result.reply, DepthError) and f"not a {enc} image" in result.reply.error, (enc, data[:4])
    for enc, data in (("png", png), ("jpeg", jpg)):
        assert isinstance(pipe.process(DepthRequest("a", 1, time.time(), enc, data)).reply, DepthReply)


def _python(code: str, stdin: bytes = b"") -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_IO_MAX_IMAGE_PIXELS"}
    run = subprocess.run([sys.executable, "-c", code], input=stdin, capture_output=True, timeout=60, env=env)
    assert run.returncode == 0, run.stderr.decode()
    return run.stdout.decode().split()


def test_importing_the_worker_changes_nothing_process_wide():
    # OpenCV reads its cap when cv2 loads: an import that sets it does nothing in a process that loaded
    # cv2 first (any process that imports peer code first) and changes what every other user of cv2 gets.
    out = _python("import os, sys, coplanar.depth_worker, coplanar.depth_worker.cli; print('cv2' in sys.modules); "
                  "import coplanar.depth_worker.server; print(os.environ.get('OPENCV_IO_MAX_IMAGE_PIXELS', 'unset'))")
    assert out == ["False", "unset"]  # the CLI loads no cv2 before run(); nothing sets the variable


def test_the_worker_entry_point_caps_opencv_before_cv2_loads():
    """The backstop: `coplanar depth-worker` sets OpenCV's cap first, so OpenCV itself refuses the bomb."""
    code = ("import sys, numpy as np; import coplanar.cli; import coplanar.depth_worker.cli as c; "
            "print(c.limit_opencv_decoder()); "
            "import cv2, os; print(os.environ['OPENCV_IO_MAX_IMAGE_PIXELS']); bomb = sys.stdin.buffer.read()"
            "\ntry:\n  out = cv2.imdecode(np.frombuffer(bomb, np.uint8), cv2.IMREAD_COLOR)\n"
            "  print('decoded' if out is not None else 'none')\nexcept cv2.error:\n  print('refused')")
    took, cap, outcome = _python(code, _bomb())
    assert took == "True" and int(cap) == 4096 * 4096 and outcome in ("refused", "none")
    # Too late once cv2 is loaded: it says so, and the worker's own header checks are the limit.
    assert _python("import cv2, coplanar.depth_worker.cli as c; print(c.limit_opencv_decoder())") == ["False"]


def test_the_pixel_limit_holds_where_cv2_was_loaded_first(pipe):
    # This process loaded cv2 long before (at the top of this file) without any cap of its own.
    png = cv2.imencode(".png", textured(48, 64))[1].tobytes()
    with pytest.raises(ImageRefused, match="3072 pixels, more than the 3000"):
        decode_image(png, "png", pipe.model.network_size, max_pixels=3000)
    assert decode_image(png, "png", pipe.model.network_size, max_pixels=3072)[1] == (48, 64)
    bomb = _bomb()
    with pytest.raises(ImageRefused, match="header"):
        decode_image(bomb, "jpeg", pipe.model.network_size)


def _with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """The JPEG with an APP1 Exif segment whose one IFD entry is Orientation (tag 0x0112)."""
    tiff = (b"MM\x00\x2a\x00\x00\x00\x08" + (1).to_bytes(2, "big")
            + b"\x01\x12\x00\x03" + (1).to_bytes(4, "big") + orientation.to_bytes(2, "big") + b"\x00\x00"
            + (0).to_bytes(4, "big"))
    body = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body + jpeg[2:]


def test_exif_orientation_is_ignored_the_reply_is_in_the_stored_pixel_grid(pipe):
    img = textured(120, 200)
    data = _with_exif_orientation(cv2.imencode(".jpg", img)[1].tobytes(), 6)  # 6: "rotate 90° clockwise"
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (200, 120)  # it is honoured
    assert header_size(data) == (120, 200)
    image, size = decode_image(data, "jpeg", pipe.model.network_size)
    assert size == (120, 200) and image.shape[:2] == (120, 200)
    reply = pipe.process(DepthRequest("a", 1, time.time(), "jpeg", data)).reply
    assert isinstance(reply, DepthReply) and (reply.w, reply.h) == (200, 120)
