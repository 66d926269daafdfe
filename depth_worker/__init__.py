"""Depth worker: a Zenoh queryable running a monocular depth model with ONNX Runtime.

Importing the package changes nothing process-wide. What the worker's command line needs
before the heavy modules load (which import OpenCV) lives here, so `depth_worker.cli` can
build its parser and set process-wide settings first.
"""

DEVICES = ("auto", "cuda", "cpu")
# About the peers' default deadline (peer/depth_client.py DEFAULT_DEADLINE_MS): a request that
# waited longer in the queue would come back after its peer sent a newer frame.
MAX_WAIT_MS = 150.0
# The largest request image the worker decodes (depth_worker/images.py checks its header against
# these before decoding anything; depth_worker/cli.py caps OpenCV's own decoder at MAX_PIXELS).
MAX_SIDE = 4096
MAX_PIXELS = MAX_SIDE * MAX_SIDE
