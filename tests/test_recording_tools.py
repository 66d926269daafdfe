"""The recorder CLI tools on small hand-made recordings: replay's window and clock, output paths, no-match."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from coplanar.shared.net import free_port, loopback_config
from coplanar.shared.protocol import Pose, key_pose, key_room_all
from coplanar.shared.recording import SessionWriter

ROOT = Path(__file__).resolve().parents[1]
ROOM = "tools"
T0 = 1_700_000_000_000_000_000
SKIPPED = 40_000  # messages in the first second, which --start 1 skips
KEPT = 25  # then one message every 20 ms
GAP_NS = 20_000_000


def _pose(peer: str, seq: int) -> bytes:
    return Pose(peer, seq, 1.7e9 + seq, "ok", (0.0, 0.4, 1.0), (0.0, 0.0, 0.0, 1.0), True, "collaboration",
                0).encode()


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """Many messages of peer a in the first second, then a few of peer b 20 ms apart."""
    path = tmp_path_factory.mktemp("tools") / "window.mcap"
    skipped = _pose("a", 0)
    with SessionWriter(path, ROOM) as w:
        for k in range(SKIPPED):
            w.write(key_pose(ROOM, "a"), skipped, T0 + k * (1_000_000_000 // SKIPPED))
        for k in range(KEPT):
            w.write(key_pose(ROOM, "b"), _pose("b", k), T0 + 1_000_000_000 + k * GAP_NS)
    return path


def _coplanar(*args, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "coplanar", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def _one_sentence(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr and result.stderr.count("\n") == 1, result.stderr
    return result.stderr


def test_replay_start_sends_on_schedule_not_in_a_burst(recording):
    port = free_port()
    arrivals: list[int] = []
    session = zenoh.open(loopback_config(port))
    sub = session.declare_subscriber(key_room_all(ROOM), lambda s: arrivals.append(time.monotonic_ns()))
    try:
        result = _coplanar("replay", recording, "--start", "1", "--delay", "0.5", "--no-multicast",
                           "--connect", f"tcp/127.0.0.1:{port}")
        time.sleep(0.2)
    finally:
        sub.undeclare()
        session.close()
    assert result.returncode == 0, result.stderr
    assert len(arrivals) == KEPT
    gaps_ms = np.diff(arrivals) / 1e6
    # Reading past the 40 000 skipped messages takes far longer than 20 ms: had the clock started
    # before it, the first messages would all be due at once and arrive together.
    assert gaps_ms[:5].min() > 10.0, gaps_ms[:5]
    assert abs(np.median(gaps_ms) - GAP_NS / 1e6) < 5.0


@pytest.mark.parametrize("flags", [("--loop", "--topics", "nomatch/*"), ("--start", "5"), ("--loop", "--start", "5")])
def test_replay_of_nothing_is_one_sentence_not_a_spin(recording, flags):
    result = _coplanar("replay", recording, *flags, "--delay", "0", "--no-multicast", "--listen",
                       f"tcp/127.0.0.1:{free_port()}", timeout=30)
    err = _one_sentence(result)
    assert "no message in" in err and str(recording) in err and "--topics/--start/--end" in err


@pytest.mark.parametrize("argv", [("inspect", "--json"), ("inspect", "--plot"), ("replay", "--offline", "--json")])
def test_unwritable_output_paths_are_one_sentence(recording, tmp_path, argv):
    tool, *flags = argv
    out = tmp_path / "missing-folder" / ("out.png" if flags[-1] == "--plot" else "out.json")
    err = _one_sentence(_coplanar(tool, recording, *flags, out))
    assert "cannot write the" in err and str(out) in err and "writable folder" in err


def test_a_plot_in_a_format_matplotlib_cannot_write_is_one_sentence(recording, tmp_path):
    out = tmp_path / "session.file"
    err = _one_sentence(_coplanar("inspect", recording, "--plot", out))
    assert str(out) in err and ".png" in err and not out.exists()
