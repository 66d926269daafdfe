"""The AR compositor's own process: `coplanar peer --view` composes its live AR frames here.

Composing a 640×480 AR frame (peer/render.py: rasterising the house and the avatars, the shared
area, the occlusion test) takes 12-18 ms of CPU on this 2-core box, and its JPEG 6-7 ms (it took
52-125 ms before the rasteriser's spans and OpenCV's masked copies, issue 11), much of it in numpy
calls that hold the GIL: on a thread of the peer's process that is time the frame loop cannot run.
In a process of its own it takes no GIL from the frame loop; the hand-over costs the peer one pickle
of the frame and its depth (2.1 MB, written to the pipe from the arrays: 0.15 ms of pickling, was
3.7 ms copied into the pickle), and only for frames this process takes, never for those replaced.
The loop is strictly one frame at a time: the parent sends the next request only after this reply,
taking the newest frame then (view/ar.py), so nothing queues here.

Wire, both ways over the process's stdin/stdout: u64 LE length of a pickle (protocol 5), u32 LE
count of its out-of-band buffers and u64 LE length of each, the pickle, the buffers. The parent sends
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
_COUNT = struct.Struct("<I")


def write_message(out: BinaryIO, obj) -> None:
    # Pickle 5's out-of-band buffers: the frame's and the depth's bytes go to the pipe from the arrays
    # themselves, not copied into the pickle first (3.7 ms of the sender's time, holding the GIL, for
    # a 640x480 frame and its depth; 0.15 ms so).
    buffers: list[pickle.PickleBuffer] = []
    data = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
    raws = [b.raw() for b in buffers]
    out.write(_LEN.pack(len(data)) + _COUNT.pack(len(raws)) + b"".join(_LEN.pack(r.nbytes) for r in raws))
    out.write(data)
    for r in raws:
        out.write(r)
    out.flush()


def _read_exactly(inp: BinaryIO, n: int) -> bytearray:
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = inp.readinto(view[got:])
        if not k:
            raise EOFError("the other side closed the pipe mid-message")
        got += k
    return buf


def read_message(inp: BinaryIO):
    """The next message, or raises EOFError when the other side has gone."""
    head = inp.read(_LEN.size + _COUNT.size)
    if len(head) < _LEN.size + _COUNT.size:
        raise EOFError("the other side closed the pipe")
    n, count = _LEN.unpack_from(head)[0], _COUNT.unpack_from(head, _LEN.size)[0]
    sizes = struct.unpack(f"<{count}Q", _read_exactly(inp, _LEN.size * count))
    data = _read_exactly(inp, n)
    # bytearrays: the arrays unpickled over them are writable, as in-band ones are.
    return pickle.loads(data, buffers=[_read_exactly(inp, size) for size in sizes])


def main() -> int:
    # Ctrl-C reaches the whole process group: the peer ends this process (EOF) when it stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # The protocol owns the real stdout; anything a library prints goes to stderr instead.
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    inp = sys.stdin.buffer
    from coplanar.peer.render import ARRenderer
    from coplanar.view.ar import compose_ar, encode_jpeg, preview_jpeg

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
