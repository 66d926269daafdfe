"""shared/recording.py: the MCAP SessionWriter and the damage-tolerant linear reader, on real files."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader

from coplanar.shared.errors import UserError
from coplanar.shared.net import free_port
from coplanar.shared.protocol import (
    SCHEMAS,
    VERSION,
    Hull,
    Pose,
    Seats,
    Status,
    key_alive,
    key_depth,
    key_hull,
    key_pose,
    key_seats,
    key_status,
)
from coplanar.shared.recording import (
    KIND_DEPTH_REPLY,
    KIND_DEPTH_REQUEST,
    KIND_FRAME,
    KIND_LIVELINESS,
    Recording,
    SessionWriter,
    decode_map,
    frame_topic,
    rotated_path,
)

ROOT = Path(__file__).resolve().parents[1]
ROOM = "unit"


def _pose(peer: str, seq: int, t: float | None = None) -> bytes:
    return Pose(peer, seq, time.time() if t is None else t, "ok", (0.01 * seq, 0.4, 1.0), (0.0, 0.0, 0.0, 1.0),
                True, "collaboration", 0).encode()


def test_round_trip_keeps_wire_bytes_order_schemas_times_and_metadata(tmp_path):
    path = tmp_path / "s.mcap"
    t_pose = 1_700_000_000.25
    hull = Hull("a", 0, t_pose, ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)), 10, 0.01, True).encode()
    status = Status("a", t_pose, "ok", 30.0, True, 1.0, "a", 0).encode()
    seats = Seats("a", 1, 1, {"a": 0}).encode()  # no `t`: publish time falls back to log time
    with SessionWriter(path, ROOM, {"who": "unit test"}) as w:
        assert w.write(key_pose(ROOM, "a"), _pose("a", 0, t_pose), 1_700_000_000_300_000_000)
        w.write(key_hull(ROOM, "a"), hull, 1_700_000_000_310_000_000)
        w.write(key_status(ROOM, "a"), status, 1_700_000_000_320_000_000)
        w.write(key_seats(ROOM), seats, 1_700_000_000_330_000_000)
        w.write_liveliness(key_alive(ROOM, "a"), True, 1_700_000_000_340_000_000)
        w.write_frame("a", 7, b"\xff\xd8\xff fake jpeg", t_pose, 1_700_000_000_350_000_000)
        w.write_depth_request(key_depth("tiny"), b"\x81\xa1v\x01", 1_700_000_000_360_000_000)
        w.write_depth_reply(key_depth("tiny"), b"\x81\xa1v\x01", 1_700_000_000_370_000_000)
        w.write("elsewhere/not/coplanar", b"\x01\x02", 1_700_000_000_380_000_000)
    rec = Recording(path)
    msgs = list(rec.messages())
    assert rec.complete and rec.damage is None
    assert [m.data for m in msgs[:4]] == [_pose("a", 0, t_pose), hull, status, seats]
    assert msgs[0].publish_time_ns == 1_700_000_000_250_000_000 and msgs[0].log_time_ns == 1_700_000_000_300_000_000
    assert msgs[3].publish_time_ns == msgs[3].log_time_ns
    kinds = {m.topic: (m.kind, m.channel.schema) for m in msgs}
    assert kinds[key_pose(ROOM, "a")] == ("publication", "coplanar.Pose")
    assert kinds[key_seats(ROOM)] == ("publication", "coplanar.Seats")
    assert kinds[key_alive(ROOM, "a")] == (KIND_LIVELINESS, "coplanar.Liveliness")
    assert kinds[frame_topic(ROOM, "a")] == (KIND_FRAME, "coplanar.Frame")
    assert kinds[key_depth("tiny")] == (KIND_DEPTH_REQUEST, "coplanar.DepthRequest")
    assert kinds[key_depth("tiny") + "/reply"] == (KIND_DEPTH_REPLY, "coplanar.DepthReply")
    assert kinds["elsewhere/not/coplanar"] == ("publication", None)
    frame = decode_map(msgs[5].data)
    assert frame["img"] == b"\xff\xd8\xff fake jpeg" and frame["frame"] == 7
    assert msgs[5].publish_time_ns == msgs[0].publish_time_ns
    assert decode_map(msgs[4].data) == {"v": VERSION, "key": key_alive(ROOM, "a"), "peer": "a", "alive": True}
    meta = rec.metadata["coplanar"]
    assert meta["protocol_version"] == str(VERSION) and meta["room"] == ROOM
    assert json.loads(meta["config"])["who"] == "unit test"
    # Interop: the mcap library's seeking reader sees the same file, schemas and encodings.
    with open(path, "rb") as f:
        reader = make_reader(f)
        seen = list(reader.iter_messages())
        assert len(seen) == len(msgs)
        schema, channel, _ = seen[0]
        assert schema.encoding == "jsonschema" and channel.message_encoding == "msgpack"
        assert json.loads(schema.data) == SCHEMAS["coplanar.Pose"]
        assert [m.name for m in reader.iter_metadata()] == ["coplanar"]


def test_writes_from_many_threads_keep_each_threads_order(tmp_path):
    path = tmp_path / "threads.mcap"
    peers = [f"p{i}" for i in range(6)]
    with SessionWriter(path, ROOM) as w:
        def publish(peer: str) -> None:
            for seq in range(500):
                w.write(key_pose(ROOM, peer), _pose(peer, seq))

        threads = [threading.Thread(target=publish, args=(p,)) for p in peers]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    stats = w.stats()
    assert stats.messages == 3000 and stats.dropped == 0
    per_peer: dict[str, list[int]] = {p: [] for p in peers}
    for m in Recording(path).messages():
        per_peer[m.topic.split("/")[3]].append(msgpack.unpackb(m.data)["seq"])
    assert all(seqs == list(range(500)) for seqs in per_peer.values())


def test_an_open_recording_is_on_disk_within_a_second(tmp_path):
    """What a SIGKILL would leave: the file as it is on disk while the writer still runs."""
    path = tmp_path / "open.mcap"
    w = SessionWriter(path, ROOM, flush_interval_s=0.5)
    try:
        for seq in range(50):
            w.write(key_pose(ROOM, "a"), _pose("a", seq))
        written_at = time.monotonic()
        snapshot = tmp_path / "snapshot.mcap"
        while True:
            shutil.copyfile(path, snapshot)
            rec = Recording(snapshot)
            n = sum(1 for _ in rec.messages())
            if n == 50 or time.monotonic() - written_at > 3.0:
                break
            time.sleep(0.05)
        assert n == 50 and time.monotonic() - written_at <= 1.0
        assert not rec.complete and "ends early" in rec.damage
    finally:
        w.close()


def test_rotation_by_size_gives_self_contained_parts(tmp_path):
    path = tmp_path / "big.mcap"
    with SessionWriter(path, ROOM, rotate_bytes=20_000, chunk_bytes=4096) as w:
        for seq in range(3000):
            w.write(key_pose(ROOM, "a"), _pose("a", seq))
    parts = w.files
    assert len(parts) >= 3 and parts[0] == rotated_path(path, 1) == tmp_path / "big-0001.mcap"
    assert not path.exists()
    seqs = []
    for i, part in enumerate(parts, start=1):
        rec = Recording(part)
        msgs = list(rec.messages())
        assert rec.complete and rec.metadata["coplanar"]["part"] == str(i)
        assert msgs[0].channel.schema == "coplanar.Pose"  # every part registers its own schema
        seqs += [msgpack.unpackb(m.data)["seq"] for m in msgs]
    assert seqs == list(range(3000))
    assert all(p.stat().st_size < 20_000 + 3 * 4096 + 64 * 1024 for p in parts)


def test_rotation_by_duration(tmp_path):
    path = tmp_path / "timed.mcap"
    with SessionWriter(path, ROOM, rotate_seconds=0.25) as w:
        for seq in range(40):
            w.write(key_pose(ROOM, "a"), _pose("a", seq))
            time.sleep(0.025)
    assert len(w.files) >= 3
    assert sum(sum(1 for _ in Recording(p).messages()) for p in w.files) == 40


@pytest.fixture(scope="module")
def chunky(tmp_path_factory) -> tuple[Path, list[bytes]]:
    """A closed recording of many small chunks."""
    path = tmp_path_factory.mktemp("chunky") / "chunky.mcap"
    payloads = []
    with SessionWriter(path, ROOM, chunk_bytes=2048) as w:
        for seq in range(600):
            payloads.append(_pose("a", seq))
            w.write(key_pose(ROOM, "a"), payloads[-1])
    return path, payloads


def test_a_cut_file_reads_up_to_the_cut_with_one_sentence(chunky, tmp_path):
    path, payloads = chunky
    data = path.read_bytes()
    cut_file = tmp_path / "cut.mcap"
    counts = []
    for cut in range(8, len(data), max(1, len(data) // 97)):
        cut_file.write_bytes(data[:cut])
        rec = Recording(cut_file)
        got = [m.data for m in rec.messages()]
        assert got == payloads[:len(got)]  # a clean prefix, never garbage
        assert rec.damage is not None and "ends early" in rec.damage and str(cut_file) in rec.damage
        counts.append(len(got))
    assert counts == sorted(counts) and counts[-1] > 500  # more of the file, more messages


def test_a_corrupted_chunk_stops_the_reading_there(chunky, tmp_path):
    path, payloads = chunky
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    middle = chunks[len(chunks) // 2]
    at = middle.chunk_start_offset + middle.chunk_length - 40  # inside its compressed records
    data[at:at + 16] = bytes(b ^ 0x5A for b in data[at:at + 16])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rec = Recording(bad)
    got = [m.data for m in rec.messages()]
    assert got == payloads[:len(got)] and 0 < len(got) < len(payloads)
    assert rec.damage is not None and f"damaged at byte {middle.chunk_start_offset}" in rec.damage


def test_missing_or_foreign_files_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        Recording(tmp_path / "nope.mcap")
    (tmp_path / "notes.mcap").write_text("just text")
    with pytest.raises(UserError, match="not an MCAP file"):
        Recording(tmp_path / "notes.mcap")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(UserError, match="pick a writable path"):
        SessionWriter(tmp_path / "afile" / "inside.mcap", ROOM)
    with pytest.raises(UserError, match="rotation size"):
        SessionWriter(tmp_path / "r.mcap", ROOM, rotate_bytes=0)


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    with SessionWriter(tmp_path / "q.mcap", ROOM, queue_limit=0) as w:
        assert not w.write(key_pose(ROOM, "a"), _pose("a", 0))
    assert w.stats().dropped == 1 and w.stats().messages == 0


def test_cli_tools_answer_bad_input_with_one_sentence(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "coplanar", *map(str, args)], cwd=ROOT, capture_output=True,
                              text=True, timeout=60)

    (tmp_path / "notes.mcap").write_text("just text")
    for argv in (("inspect", tmp_path / "nope.mcap"), ("replay", tmp_path / "notes.mcap", "--offline"),
                 ("export", tmp_path / "nope.mcap", tmp_path / "o.mcap", "--foxglove"),
                 ("record", tmp_path / "o.mcap", "--room", "bad room!")):
        result = run(*argv)
        assert result.returncode == 2, argv
        assert "Traceback" not in result.stderr and result.stderr.count("\n") == 1, result.stderr


def test_record_stops_cleanly_on_sigterm_and_closes_the_file(tmp_path):
    out = tmp_path / "term.mcap"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "coplanar", "record", str(out), "--room", ROOM, "--no-multicast",
                             "--listen", f"tcp/127.0.0.1:{port}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while "recording room" not in (proc.stderr.readline() or "") and time.monotonic() < deadline:
            pass
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "recorded 0 messages" in err
    rec = Recording(out)
    assert list(rec.messages()) == [] and rec.complete and rec.metadata["coplanar"]["room"] == ROOM


def _top_level_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of every record after the leading magic, walked from the lengths."""
    out, offset = [], 8
    while offset + 9 <= len(data) - 8:
        opcode, length = data[offset], int.from_bytes(data[offset + 1:offset + 9], "little")
        out.append((offset, opcode, length))
        offset += 9 + length
    return out


@pytest.mark.parametrize("byte", [1, 3, 7])
def test_a_flipped_length_byte_mid_file_is_damage_at_the_last_good_record_not_truncation(chunky, tmp_path, byte):
    path, payloads = chunky
    data = bytearray(path.read_bytes())
    indexes = [r for r in _top_level_records(bytes(data)) if r[1] == 0x07]  # MessageIndex records
    offset = indexes[len(indexes) // 2][0]
    data[offset + 1 + byte] ^= 0xFF  # the record now claims to run far past the end of the file
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    rec = Recording(bad)
    got = [m.data for m in rec.messages()]
    assert got == payloads[:len(got)] and 0 < len(got) < len(payloads)
    assert not rec.complete and "ends early" not in rec.damage and "no footer" not in rec.damage
    assert f"damaged at byte {offset} of {len(data)}" in rec.damage


def test_a_magic_only_file_ends_early_after_its_magic(tmp_path):
    magic_only = tmp_path / "magic-only.mcap"
    magic_only.write_bytes(b"\x89MCAP0\r\n")
    rec = Recording(magic_only)
    assert list(rec.messages()) == []
    assert "ends early at byte 8 of 8" in rec.damage


def test_a_file_cut_in_its_closing_magic_is_complete_and_says_only_that(chunky, tmp_path):
    path, payloads = chunky
    cut = tmp_path / "nomagic.mcap"
    cut.write_bytes(path.read_bytes()[:-3])
    rec = Recording(cut)
    assert [m.data for m in rec.messages()] == payloads
    assert rec.complete
    assert "no footer" not in rec.damage and "closing magic" in rec.damage and f"all {len(payloads)}" in rec.damage


def test_flush_after_a_writer_failure_raises_at_once(tmp_path):
    path = tmp_path / "fail.mcap"
    (tmp_path / "fail-0002.mcap").mkdir()  # the second part cannot be created: the writer thread fails there
    w = SessionWriter(path, ROOM, rotate_bytes=2000, chunk_bytes=512)
    try:
        for seq in range(200):
            w.write(key_pose(ROOM, "a"), _pose("a", seq))
        deadline = time.monotonic() + 10
        while w.error is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert w.error is not None and "fail-0002.mcap" in w.error
        started = time.monotonic()
        with pytest.raises(UserError, match="could not write the recording"):
            w.flush(timeout=5.0)
        assert time.monotonic() - started < 1.0
    finally:
        with pytest.raises(UserError):
            w.close()


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs Linux's always-full /dev/full")
def test_a_full_disk_at_open_is_a_user_error():
    with pytest.raises(UserError, match="free disk space"):
        SessionWriter("/dev/full", ROOM)
