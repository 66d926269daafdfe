"""The AR compositor's own process: `coplanar peer --view` composes its live AR frames here.

Composing a 640×480 AR frame (peer/render.py: rasterising the house and the avatars, the shared
area, the occlusion test) takes 12-18 ms of CPU on this 2-core box, and its JPEG 6-7 ms (it took
52-125 ms before the rasteriser's spans and OpenCV's masked copies, issue 11), much of it in numpy
calls that hold the GIL: on a thread of the peer's process that is time the frame loop cannot run.
In a process of its own it takes no GIL from the frame loop; the hand-over costs the peer one pickle
of the frame and its depth (2.1 MB, 3-4 ms), and only for frames this process takes, never for those
replaced. The loop is strictly one frame at a time: the parent sends the next request only after
this reply, taking the newest frame then (view/ar.py), so nothing queues here.

Wire, both ways over the process's stdin/stdout: u64 LE length, then a pickle. The parent sends
the camera intrinsics first (a dict: fx, fy, cx, cy, width, height), then one
`view.ar.ComposeRequest` at a time, and waits for its reply `(jpeg, preview or None, compose_s,
compose_cpu_s, encode_s)` (composing's wall and CPU time: on a shared box they differ); EOF on
stdin ends the process (so it never outlives its peer, however the peer ends). Only its parent
writes to it: the pickles are trusted.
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
            started, cpu = time.perf_counter(), time.process_time()
            image = compose_ar(renderer, req)
            composed, composed_cpu = time.perf_counter(), time.process_time()
            jpeg = encode_jpeg(image)
            preview = preview_jpeg(image) if req.preview else None
            write_message(out, (jpeg, preview, composed - started, composed_cpu - cpu, time.perf_counter() - composed))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        return 0


if __name__ == "__main__":
    sys.exit(main())
