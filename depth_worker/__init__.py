"""Depth worker: a Zenoh queryable running a monocular depth model with ONNX Runtime."""

import os

# OpenCV reads its decoder's pixel cap once, when cv2 is loaded, so it is set here, before any
# module of the worker imports cv2. 4096² matches images.MAX_SIDE: a hostile header that slips
# past the worker's own check still cannot make OpenCV allocate gigabytes.
MAX_IMAGE_PIXELS = 4096 * 4096
_set = os.environ.get("OPENCV_IO_MAX_IMAGE_PIXELS", "")
if not (_set.isdigit() and int(_set) <= MAX_IMAGE_PIXELS):
    os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] = str(MAX_IMAGE_PIXELS)
