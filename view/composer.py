"""The AR compositor's own process: `coplanar peer --view` composes its live AR frames here.

Composing a 640×480 AR frame (peer/render.py: rasterising the house and the avatars, the shared
area, the occlusion test) is numpy in many small steps, which hold the GIL. On a thread of the
peer's process it took the GIL from the frame loop: on this 2-core box a peer that tracked at
14 frames/s with no page open fell to 4 with one open (bench/bench_view.py). In a process of its
own it costs the frame loop only the hand-over (pickling the frame: a copy).

Wire, both ways over the process's stdin/stdout: u64 LE length, then a pickle. The parent sends
the camera intrinsics first (a dict: fx, fy, cx, cy, width, height), then one
`view.ar.ComposeRequest` at a time, and waits for its reply `(jpeg, preview or None, compose_s,
encode_s)`; EOF on stdin ends the process (so it never outlives its peer, however the peer
ends). Only its parent writes to it: the pickles are trusted.
"""

from __future__ import annotations

import os
import pickle
import signal
import struct
import sys
import time
from types import SimpleNamespace
from typing import BinaryIO

_LEN = struct.Struct("<Q")


def write_message(out: BinaryIO, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    out.write(_LEN.pack(len(data)))
    out.write(data)
    out.flush()


def read_message(inp: BinaryIO):
    """The next message, or raises EOFError when the other side has gone."""
    head = inp.read(_LEN.size)
    if len(head) < _LEN.size:
        raise EOFError("the other side closed the pipe")
    (n,) = _LEN.unpack(head)
    data = inp.read(n)
    if len(data) < n:
        raise EOFError("the other side closed the pipe mid-message")
    return pickle.loads(data)


def main() -> int:
    # Ctrl-C reaches the whole process group: the peer ends this process (EOF) when it stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # The protocol owns the real stdout; anything a library prints goes to stderr instead.
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    inp = sys.stdin.buffer
    from peer.render import ARRenderer
    from view.ar import compose_ar, encode_jpeg, preview_jpeg

    try:
        renderer = ARRenderer(SimpleNamespace(**read_message(inp)))
        while True:
            req = read_message(inp)
            started = time.perf_counter()
            image = compose_ar(renderer, req)
            composed = time.perf_counter()
            jpeg = encode_jpeg(image)
            preview = preview_jpeg(image) if req.preview else None
            write_message(out, (jpeg, preview, composed - started, time.perf_counter() - composed))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        return 0


if __name__ == "__main__":
    sys.exit(main())
