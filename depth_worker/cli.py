"""`coplanar depth-worker`: serve a monocular depth model on `coplanar/depth/<model>`.

Without --model it serves the project's test model (blurred luminance, not a depth
estimator), so a demo runs end to end on any machine; it says so when it starts.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import sys
import threading
import time

# Nothing here imports OpenCV: run() sets its process-wide cap before the worker's modules load it.
from coplanar.depth_worker import DEVICES, MAX_PIXELS, MAX_WAIT_MS
from coplanar.depth_worker.presets import PRESETS
from coplanar.depth_worker.testmodel import TEST_MODEL_PATH
from coplanar.shared.errors import UserError
from coplanar.shared.net import add_zenoh_arguments, config_from_args, open_session
from coplanar.shared.protocol import check_id, check_worker_id, key_depth, key_depth_worker


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None, metavar="PATH.onnx",
                        help="ONNX depth model (default: the project's test model, blurred luminance)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None,
                        help="model family: preprocessing and output meaning (default: from the model "
                             "file's metadata or name)")
    parser.add_argument("--device", choices=DEVICES, default="auto",
                        help="auto: TensorRT/CUDA when this ONNX Runtime has them, else CPU (default auto)")
    parser.add_argument("--name", default=None, metavar="MODEL_KEY",
                        help="model name in the key coplanar/depth/<name> (default: the file name)")
    parser.add_argument("--worker-id", default=None, metavar="ID",
                        help="this worker's id in coplanar/depth/<name>/<id>, where clients address it and see "
                             "it alive (default: <host>-<pid>; two workers must not share one; `reply` is reserved)")
    parser.add_argument("--threads", type=int, default=0,
                        help="ONNX Runtime intra-op threads on CPU (default 0: ONNX Runtime decides)")
    parser.add_argument("--cv-threads", type=int, default=1, metavar="N",
                        help="OpenCV threads for decoding and resizing (default 1: each call is under a "
                             "millisecond, and splitting it waits on a second core that the model, Zenoh and "
                             "other processes want; 0: OpenCV decides)")
    parser.add_argument("--metric-scale-fit", action="store_true",
                        help="for metric models: also fit a scale to the request's sparse points")
    parser.add_argument("--max-wait-ms", type=float, default=MAX_WAIT_MS, metavar="MS",
                        help=f"drop requests that waited longer in the queue (default {MAX_WAIT_MS:.0f}, the peers' "
                             "default deadline: its peer then gets an error and sends its newest frame instead)")
    parser.add_argument("--status-every", type=float, default=10.0, metavar="SECONDS",
                        help="print a status line this often (0: never; default 10)")
    add_zenoh_arguments(parser)


def model_key_name(model_path: str, name: str | None) -> str:
    if name is not None:
        try:
            return check_id(name, "--name")
        except ValueError as exc:
            raise UserError(f"{exc}; pick another --name") from None
    stem = re.sub(r"[^A-Za-z0-9_-]+", "-", model_path.rsplit("/", 1)[-1].rsplit(".", 1)[0]).strip("-")
    return stem[:64] or "model"


def limit_opencv_decoder() -> bool:
    """Cap OpenCV's image decoder at MAX_PIXELS for this process; False when it is too late.

    OpenCV reads OPENCV_IO_MAX_IMAGE_PIXELS once, when cv2 loads, so only a process entry point
    that runs before that can set it (a smaller cap already set is kept). It backs up, and never
    replaces, decode_image's own check of the header, which holds in any process.
    """
    current = os.environ.get("OPENCV_IO_MAX_IMAGE_PIXELS", "")
    if not (current.isdigit() and int(current) <= MAX_PIXELS):
        os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] = str(MAX_PIXELS)
    return "cv2" not in sys.modules


def run(args: argparse.Namespace) -> int:
    limit_opencv_decoder()
    from coplanar.depth_worker.model import DepthModel
    from coplanar.depth_worker.server import DepthServer, default_worker_id

    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    model_path = args.model or str(TEST_MODEL_PATH)
    if args.model is None:
        print(f"depth-worker: no --model given; serving the test model {TEST_MODEL_PATH.name} "
              "(blurred luminance, not a depth estimator)", file=sys.stderr, flush=True)
    if args.threads < 0:
        raise UserError(f"--threads {args.threads} is negative; pass 0 (automatic) or a thread count")
    if args.cv_threads < 0:
        raise UserError(f"--cv-threads {args.cv_threads} is negative; pass 0 (automatic) or a thread count")
    if not args.max_wait_ms > 0:
        raise UserError(f"--max-wait-ms {args.max_wait_ms} must be positive")
    name = model_key_name(model_path, args.name)
    worker_id = args.worker_id if args.worker_id is not None else default_worker_id()
    try:
        check_worker_id(worker_id, "--worker-id")
    except ValueError as exc:
        raise UserError(f"{exc}; pick another --worker-id") from None
    model = DepthModel(model_path, preset=args.preset, device=args.device, threads=args.threads)
    import cv2

    # A process-wide setting, so the entry point's to make, once the model has loaded: OpenCV's default is
    # every core.
    cv2.setNumThreads(args.cv_threads if args.cv_threads else -1)
    warm_ms = model.warm_up()
    print(f"depth-worker: {model.describe()}", file=sys.stderr, flush=True)
    print(f"depth-worker: provider {model.provider} (available: {', '.join(model.providers)}); "
          f"warm-up {warm_ms:.0f} ms", file=sys.stderr, flush=True)

    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(config_from_args(args))
    try:
        # Warmed up with requests with points, so the first peer's request is served at speed.
        server = DepthServer(session, model, name, worker_id=worker_id, metric_scale_fit=args.metric_scale_fit,
                             max_wait_ms=args.max_wait_ms, warm_up=True)
        try:
            print(f"depth-worker: serving {key_depth(name)} and {key_depth_worker(name, worker_id)} "
                  f"as zenoh id {session.info.zid()} (pipeline warm-up {server.warm_up_ms:.0f} ms); Ctrl-C stops",
                  file=sys.stderr, flush=True)
            last, last_text = time.monotonic(), ""
            while not stop.wait(0.2):
                if args.status_every > 0 and time.monotonic() - last >= args.status_every:
                    last = time.monotonic()
                    text = server.summary()
                    if text != last_text:  # an idle worker stays quiet
                        print(f"depth-worker {name}: {text}", file=sys.stderr, flush=True)
                        last_text = text
        except KeyboardInterrupt:
            pass
        finally:
            server.close()
            print(f"depth-worker {name}: stopped; {server.summary()}", file=sys.stderr, flush=True)
    finally:
        session.close()
        signal.signal(signal.SIGTERM, previous)
    return 0
