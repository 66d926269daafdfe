"""The canonical messages behind tests/golden/*.msgpack.

A foreign client (C# MessagePack, C++ msgpack-c) decodes each golden file and must get
these values, and encodes these values and must get the same bytes. Regenerate the files
with `python -m tests.golden_messages` only together with a protocol version bump
(these are version 2).
"""

from pathlib import Path

from shared.protocol import (
    DepthError,
    DepthReply,
    DepthRequest,
    Hull,
    Intersection,
    Pose,
    Seats,
    Status,
)

GOLDEN_DIR = Path(__file__).parent / "golden"

GOLDEN = {
    "Pose": Pose(peer="alice", seq=42, t=1765600000.125, state="ok", p=(0.5, 0.4, -0.25),
                 q=(0.0, 0.7071067811865476, 0.0, 0.7071067811865476), scaled=True,
                 mode="collaboration", seat=1, theta=2.0943951023931953),
    "Hull": Hull(peer="alice", seq=3, t=1765600000.5, pts=((-0.6, -0.4), (0.6, -0.4), (0.6, 0.4), (-0.6, 0.4)),
                 inliers=812, rms=0.0021, scaled=True, theta=2.0943951023931953),
    "Status": Status(peer="alice", t=1765600001.0, state="ok", fps=29.97, scaled=True, scale=0.2543,
                     leader="alice", rejected=0),
    "Seats": Seats(leader="alice", epoch=7, n=3, seats={"alice": 0, "bob": 1, "carol": 2}, t=1765600001.25),
    "Intersection": Intersection(leader="alice", epoch=7, t=1765600001.25, members=("alice", "bob"),
                                 pts=((-0.5, -0.4), (0.5, -0.4), (0.5, 0.4), (-0.5, 0.4)), area=0.8),
    "DepthRequest": DepthRequest(peer="bob", frame=120, t=1765600002.0, enc="png",
                                 img=bytes(range(16)), points=((320.0, 240.0, 1.25), (100.5, 80.25, 2.0))),
    "DepthReply": DepthReply(model="dpt_hybrid_384", frame=120, w=2, h=2, kind="metric", dtype="f16",
                             data=bytes([0x00, 0x3C, 0x00, 0x40, 0x00, 0x42, 0x00, 0x44]),
                             scale=1.5, shift=0.1, infer_ms=53.0, total_ms=61.5),
    "DepthError": DepthError(error="image could not be decoded"),
}


def write_golden() -> None:
    GOLDEN_DIR.mkdir(exist_ok=True)
    for name, msg in GOLDEN.items():
        (GOLDEN_DIR / f"{name}.msgpack").write_bytes(msg.encode())


if __name__ == "__main__":
    write_golden()
