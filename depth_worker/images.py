"""Request image decoding: read the size from the header, decode JPEG no larger than the network needs.

A 640×480 JPEG takes a few milliseconds to decode, more than a small model takes to run.
libjpeg can decode at 1/2, 1/4 or 1/8 scale for less (the IDCT scaling is itself a proper
downsampling filter), so when the network's input is about that small, the worker decodes
reduced and still answers at the request's full size. A reduced image may fall short of
the network input by up to MIN_COVER a side (a 640×480 frame at 1/2 is 320×240, for a
256×256 model): the model then sees 240 band-limited rows stretched to 256, where a full
decode would give it 480 rows cubic-sampled to 256 without a low-pass (OpenCV's cubic
resize does not filter when it shrinks). On the bundled test model the two outputs differ
by a median 0.0012 on values in [0.05, 0.97], against 0.0015 between the full decode's and
the original image's (tests/test_depth_images.py); the decode and resize cost a third less.

Nothing is decoded before its header has been read and found within MAX_SIDE a side and
MAX_PIXELS in all: an image whose header this reader cannot parse is refused, since libjpeg
reads past damage a strict parser stops at (a junk byte before the frame header) and would
then allocate whatever size the frame header claims. These checks are the limit, in any
process: OpenCV's own cap (OPENCV_IO_MAX_IMAGE_PIXELS) is read once when cv2 loads, so it
backs them up only where an entry point set it first (the worker's CLI does). The bytes
must also be the format `enc` names; OpenCV would decode any format it knows. The decode
ignores EXIF orientation: the reply and the request's points are in the stored pixel grid,
which is what the peer encoded.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from coplanar.depth_worker import MAX_PIXELS, MAX_SIDE

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8"
MAGIC = {"png": PNG_MAGIC, "jpeg": JPEG_MAGIC}
# Start-of-frame markers carry the image size (baseline, progressive, lossless, arithmetic).
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_STANDALONE = {0x01, 0xD8, *range(0xD0, 0xD8)}
_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
_KEEP_GRID = cv2.IMREAD_IGNORE_ORIENTATION
MIN_COVER = 0.9  # a reduced decode has at least this share of the network input's rows and columns


class ImageRefused(ValueError):
    """The request's image is not decoded: wrong format for its `enc`, unreadable header, or too large."""


def header_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a PNG or JPEG header, or None when it cannot be read."""
    if data[:8] == PNG_MAGIC and len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _STANDALONE:
            i += 2
            continue
        if marker == 0xDA:  # scan data before any frame header: not a usable JPEG
            return None
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in _SOF and i + 9 <= n:
            return int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
        if seg < 2:
            return None
        i += 2 + seg
    return None


def reduction_for(size: tuple[int, int], network_hw: tuple[int, int], min_cover: float = MIN_COVER) -> int:
    """The largest JPEG decode scale 1/r whose image has at least min_cover of the network input a side."""
    h, w = size
    for r in (8, 4, 2):
        if math.ceil(h / r) >= min_cover * network_hw[0] and math.ceil(w / r) >= min_cover * network_hw[1]:
            return r
    return 1


def decode_image(data: bytes, enc: str, network_size: Callable[[int, int], tuple[int, int]],
                 max_side: int = MAX_SIDE, max_pixels: int = MAX_PIXELS) -> tuple[np.ndarray, tuple[int, int]]:
    """(image to feed the model, (height, width) to answer at); raises ImageRefused."""
    magic = MAGIC.get(enc)
    if magic is None or not data.startswith(magic):
        raise ImageRefused(f"img is not a {enc} image (its first bytes are not the {enc} signature)")
    size = header_size(data)
    if size is None or min(size) <= 0:
        raise ImageRefused(f"img has no {enc} header this worker can read")
    h, w = size
    if h > max_side or w > max_side:
        raise ImageRefused(f"image {w}x{h} exceeds {max_side} pixels a side")
    if h * w > max_pixels:
        raise ImageRefused(f"image {w}x{h} has {h * w} pixels, more than the {max_pixels} this worker decodes")
    buf = np.frombuffer(data, dtype=np.uint8)
    r = reduction_for(size, network_size(h, w)) if enc == "jpeg" else 1
    expected = (math.ceil(h / r), math.ceil(w / r))
    try:
        image = cv2.imdecode(buf, (_REDUCED[r] if r > 1 else cv2.IMREAD_COLOR) | _KEEP_GRID)
    except cv2.error as exc:  # OpenCV's own pixel cap (OPENCV_IO_MAX_IMAGE_PIXELS), where set, raises
        raise ImageRefused(f"img could not be decoded as {enc} ({str(exc).strip().splitlines()[-1]})") from None
    if image is None:
        raise ImageRefused(f"img is not a decodable {enc} image")
    if image.shape[:2] != expected:
        # The decoder read another frame size than the header says: trust neither.
        raise ImageRefused(f"img decodes to {image.shape[1]}x{image.shape[0]} but its header says {w}x{h}")
    return image, size
