"""The recorder's queue is bounded in bytes: depth replies of ~600 KiB faster than its disk takes them."""

from __future__ import annotations

import logging
import os
import tracemalloc

import pytest

from coplanar.shared.errors import UserError
from coplanar.shared.protocol import key_depth
from coplanar.shared.recording import Recording, SessionWriter

ROOM = "queuetest"
REPLY = 600 * 1024  # a 640x480 f16 depth map


def test_a_flood_of_large_payloads_is_bounded_in_bytes_and_counted(tmp_path, caplog):
    cap = 16 * 1024 * 1024
    offered = 400  # 234 MiB: far more than the writer compresses and writes in the time they are offered
    block = os.urandom(REPLY)  # incompressible, so the writer's zstd and disk are the slow side
    caplog.set_level(logging.WARNING, logger="coplanar.recording")
    w = SessionWriter(tmp_path / "flood.mcap", ROOM, queue_bytes=cap)
    most = 0
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        for _ in range(offered):
            w.write_depth_reply(key_depth("m"), bytearray(block))  # a fresh payload each time, as Zenoh's are
            most = max(most, w.stats().queued_bytes)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    stats = w.close()
    assert most <= cap
    assert peak - base < cap + 8 * REPLY, f"the queue held {(peak - base) / 2**20:.0f} MiB"
    assert stats.dropped > offered // 2, f"only {stats.dropped} of {offered} dropped: the flood did not outpace"
    assert stats.messages + stats.dropped == offered and stats.queued_bytes == 0
    # Counted and said, once a second at most (this flood takes well under a second: once).
    warnings = [r for r in caplog.records if "dropped" in r.getMessage()]
    assert len(warnings) == 1 and "16 MiB" in warnings[0].getMessage()
    assert sum(1 for _ in Recording(tmp_path / "flood.mcap").messages()) == stats.messages


def test_the_queue_size_must_be_positive(tmp_path):
    with pytest.raises(UserError, match="must be positive"):
        SessionWriter(tmp_path / "q.mcap", ROOM, queue_bytes=0)
