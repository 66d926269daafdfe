"""MCAP recordings of coplanar traffic: the wire bytes, unchanged, one channel per key expression.

Layout of a recording (PROTOCOL.md, "Recording"):
- every publication under `coplanar/<room>/**` is a message on the channel whose topic is
  its key expression, `message_encoding = "msgpack"`, with the protocol's jsonschema
  `coplanar.<Type>` for its topic; the payload is the received bytes, never re-encoded;
- `log_time` is the receive time, `publish_time` the sender's `t` (the receive time when a
  message has none, e.g. a Seats without the optional `t`);
- a metadata record `coplanar` holds the protocol version, the room and the recorder config.

Three recorder-only channel kinds carry what is not a publication on the wire; their
payloads are msgpack maps too, with schemas defined here:
- liveliness: topic = the token's key `coplanar/<room>/alive/<peer>`, schema
  `coplanar.Liveliness` `{v, key, peer, alive}`: one message per token PUT (alive) or DELETE,
  so joins, leaves and hence leader changes are visible in the log;
- camera frames (`coplanar peer --record --frames`): topic `coplanar/<room>/peer/<peer>/frame`,
  schema `coplanar.Frame` `{v, peer, frame, t, enc, img}` with the JPEG bytes, so a session can
  be re-run offline;
- depth traffic seen by the querying peer: requests on `coplanar/depth/<model>` (schema
  `coplanar.DepthRequest`, the query payload) and replies on `coplanar/depth/<model>/reply`
  (schema `coplanar.DepthReply`, the reply payload). Zenoh shows queries and replies only to
  the querier and the queryable, so a third-party recorder cannot see them.

Each channel's metadata names its kind (`publication`, `liveliness`, `frame`,
`depth_request`, `depth_reply`). Reading is linear and damage-tolerant: a file cut off by
a SIGKILL (no footer) or corrupted in the middle is read up to the damage, and the reader
says where it stopped in one sentence instead of raising.
"""

from __future__ import annotations

import fnmatch
import json
import logging
import math
import os
import queue
import struct
import threading
import time
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import msgpack
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from coplanar.shared.errors import UserError
from coplanar.shared.protocol import (
    MAX_BYTES,
    SCHEMAS,
    TOPIC_SCHEMA,
    VERSION,
    Field,
    MessageSpec,
    ProtocolError,
    encode_fields,
    json_schema,
    parse_key,
)

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
METADATA_NAME = "coplanar"
MCAP_MAGIC = b"\x89MCAP0\r\n"
# opcode, length, summary start, summary offset start, summary CRC
FOOTER_RECORD_BYTES = 1 + 8 + 8 + 8 + 4

KIND_PUBLICATION = "publication"
KIND_LIVELINESS = "liveliness"
KIND_FRAME = "frame"
KIND_DEPTH_REQUEST = "depth_request"
KIND_DEPTH_REPLY = "depth_reply"

# A chunk reaches the file when it is full or this old, whichever comes first: a SIGKILL
# then loses at most this interval plus the writer's lag (bounded loss, at most ~1 s).
DEFAULT_FLUSH_INTERVAL_S = 0.5
DEFAULT_CHUNK_BYTES = 1024 * 1024
# What may wait for the writer thread before new messages are dropped (and counted): in bytes,
# because one depth reply is ~600 KiB where a pose is 150 bytes (200 000 replies would be
# 120 GB); 256 MiB is minutes of a room's poses and hulls, or ~400 depth replies. The entry
# bound caps the per-message overhead of tiny messages. Neither is reached unless the disk stalls.
DEFAULT_QUEUE_BYTES = 256 * 1024 * 1024
DEFAULT_QUEUE_LIMIT = 200_000
# Python objects a queued message holds besides its payload (the tuple, the key, the times).
QUEUED_ITEM_OVERHEAD = 200
DROP_LOG_PERIOD_S = 1.0

log = logging.getLogger("coplanar.recording")

# The recorder-only messages, described like the protocol's (shared/protocol.py MESSAGES): their
# encoders and their MCAP schemas both follow these descriptions.
LIVELINESS = MessageSpec("Liveliness", 1024, (
    Field("v", {"const": VERSION}), Field("key", {"type": "string"}), Field("peer", {"type": ["string", "null"]}),
    Field("alive", {"type": "boolean"}),
), description="recorder-only: a liveliness token appeared (alive) or disappeared")
FRAME = MessageSpec("Frame", MAX_BYTES["DepthRequest"], (
    Field("v", {"const": VERSION}), Field("peer", {"type": "string", "pattern": "^[A-Za-z0-9_-]{1,64}$"}),
    Field("frame", {"type": "integer", "minimum": 0}), Field("t", {"type": "number"}),
    Field("enc", {"enum": ["jpeg", "png"]}),
    Field("img", {"type": "string", "contentEncoding": "base64", "description": "msgpack bin"}),
), description="recorder-only: one camera frame of a peer, compressed, for offline re-runs")
_RECORDER_SCHEMAS: dict[str, dict] = {f"coplanar.{spec.name}": json_schema(spec) for spec in (LIVELINESS, FRAME)}
ALL_SCHEMAS: dict[str, dict] = {**SCHEMAS, **_RECORDER_SCHEMAS}

_KIND_SCHEMA = {
    KIND_LIVELINESS: "coplanar.Liveliness",
    KIND_FRAME: "coplanar.Frame",
    KIND_DEPTH_REQUEST: "coplanar.DepthRequest",
    KIND_DEPTH_REPLY: "coplanar.DepthReply",
}


def frame_topic(room: str, peer: str) -> str:
    """The recorder-only channel of a peer's camera frames."""
    return f"coplanar/{room}/peer/{peer}/frame"


def depth_reply_topic(model_key: str) -> str:
    """The recorder-only channel of the replies to queries on `model_key`."""
    return f"{model_key}/reply"


def schema_for(kind: str, topic: str) -> str | None:
    """The schema name a channel of this kind and topic carries (None: a key the protocol does not know)."""
    if kind != KIND_PUBLICATION:
        return _KIND_SCHEMA[kind]
    try:
        return TOPIC_SCHEMA.get(parse_key(topic).topic)
    except ProtocolError:
        return None


def sender_time_ns(payload: bytes) -> int | None:
    """The sender's `t` of a msgpack message in ns since the epoch, or None when it carries none."""
    try:
        m = msgpack.unpackb(payload, raw=False)
    except Exception:  # msgpack raises several types for malformed input; all mean "no usable t"
        return None
    if not isinstance(m, dict):
        return None
    t = m.get("t")
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or not 0 < t < 1e11:
        return None
    return seconds_to_ns(t)


def seconds_to_ns(t: float) -> int:
    """Seconds since the epoch (a float) to integer ns, without float64's 256 ns rounding at 1e18."""
    whole = math.floor(t)
    return int(whole) * 1_000_000_000 + int(round((t - whole) * 1e9))


def encode_liveliness(key: str, alive: bool) -> bytes:
    try:
        peer = parse_key(key).peer
    except ProtocolError:
        peer = None
    return encode_fields(LIVELINESS, {"key": key, "peer": peer, "alive": bool(alive)})


def encode_frame(peer: str, frame_index: int, image_bytes: bytes, t: float, enc: str = "jpeg") -> bytes:
    return encode_fields(FRAME, {"peer": peer, "frame": int(frame_index), "t": float(t), "enc": enc,
                                 "img": bytes(image_bytes)})


def decode_map(payload: bytes) -> dict | None:
    """A recorder-only payload (liveliness, frame) as a dict, None when it is not a msgpack map."""
    try:
        m = msgpack.unpackb(payload, raw=False)
    except Exception:  # malformed msgpack of any kind
        return None
    return m if isinstance(m, dict) else None


# ----------------------------------------------------------------------------- writing


@dataclass(frozen=True, slots=True)
class WriterStats:
    messages: int  # written to the file(s)
    payload_bytes: int  # sum of payload sizes written
    dropped: int  # refused because the queue was full
    files: tuple[Path, ...]
    file_bytes: int  # bytes on disk over all parts so far (flushed chunks only)
    queued_bytes: int = 0  # waiting for the writer thread now (payloads and their overhead)


class _Flush:
    __slots__ = ("done",)

    def __init__(self) -> None:
        self.done = threading.Event()


_STOP = object()


def rotated_path(path: Path, index: int) -> Path:
    """OUT.mcap -> OUT-0001.mcap, OUT-0002.mcap, ... (parts of a rotated recording)."""
    return path.with_name(f"{path.stem}-{index:04d}{path.suffix}")


class SessionWriter:
    """Records coplanar traffic to MCAP from any thread; a writer thread owns the file.

    Every `write*` call only puts `(kind, key, payload, times)` on a queue and returns at
    once (safe from a Zenoh callback); the writer thread registers schemas and channels,
    writes the messages and closes a chunk when it is full or `flush_interval_s` old, so a
    SIGKILL loses at most about a second. With `rotate_bytes` or `rotate_seconds` the
    recording is split into self-contained parts OUT-0001.mcap, OUT-0002.mcap, ...
    (each with its own header, metadata, schemas and channels).
    """

    def __init__(
        self,
        path: str | Path,
        room: str,
        config: dict[str, Any] | None = None,
        *,
        rotate_bytes: int | None = None,
        rotate_seconds: float | None = None,
        compression: str = "zstd",
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        queue_limit: int = DEFAULT_QUEUE_LIMIT,
        queue_bytes: int = DEFAULT_QUEUE_BYTES,
    ) -> None:
        self.path = Path(path)
        self.room = room
        self.config = dict(config or {})
        if rotate_bytes is not None and rotate_bytes <= 0:
            raise UserError(f"rotation size must be positive, got {rotate_bytes} bytes; pass a size in MB above 0")
        if rotate_seconds is not None and rotate_seconds <= 0:
            raise UserError(f"rotation interval must be positive, got {rotate_seconds} s; pass seconds above 0")
        self.rotate_bytes = rotate_bytes
        self.rotate_seconds = rotate_seconds
        try:
            self._compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                                 "none": CompressionType.NONE}[compression]
        except KeyError:
            raise UserError(f"unknown MCAP compression {compression!r}; use zstd, lz4 or none") from None
        self._compression_name = compression
        self._flush_interval = float(flush_interval_s)
        self._chunk_bytes = int(chunk_bytes)
        self._queue_limit = int(queue_limit)
        if queue_bytes <= 0:
            raise UserError(f"the recorder's queue size must be positive, got {queue_bytes} bytes")
        self._queue_bytes = int(queue_bytes)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._drop_lock = threading.Lock()  # guards the counts below, taken by every writing thread
        self._dropped = 0
        self._queued_items = 0
        self._queued_bytes = 0
        self._drops_logged_at = -DROP_LOG_PERIOD_S
        self._drops_logged = 0
        self._closed = False
        self.error: str | None = None  # set by the writer thread when the disk refuses a write

        # Owned by the writer thread once it runs.
        self._files: list[Path] = []
        self._done_bytes = 0  # bytes of finished parts
        self._stream: BinaryIO | None = None
        self._mcap: Writer | None = None
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._part_started = 0.0
        self._messages = 0
        self._payload_bytes = 0

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"cannot create the folder {self.path.parent} for the recording ({exc.strerror}); "
                            "pick a writable path") from None
        self._open_part()  # in the caller's thread, so a bad path fails here as a UserError
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    # --- the API every thread may call --------------------------------------------------
    def write(self, key: str, payload: bytes, log_time_ns: int | None = None,
              publish_time_ns: int | None = None) -> bool:
        """A publication received on `key`; publish time defaults to the payload's `t`. False when dropped."""
        return self._put(KIND_PUBLICATION, key, payload, log_time_ns, publish_time_ns)

    def write_liveliness(self, key: str, alive: bool, log_time_ns: int | None = None) -> bool:
        """A liveliness token on `key` appeared (alive=True) or disappeared."""
        return self._put(KIND_LIVELINESS, key, encode_liveliness(key, alive), log_time_ns, None)

    def write_frame(self, peer: str, frame_index: int, jpeg_bytes: bytes, t: float,
                    log_time_ns: int | None = None) -> bool:
        """One camera frame (JPEG) of `peer` taken at sender time `t` (s since the epoch)."""
        data = encode_frame(peer, frame_index, jpeg_bytes, t)
        return self._put(KIND_FRAME, frame_topic(self.room, peer), data, log_time_ns, seconds_to_ns(t))

    def write_depth_request(self, key: str, payload: bytes, log_time_ns: int | None = None) -> bool:
        """A DepthRequest this process sent as a query on `key` (coplanar/depth/<model>)."""
        return self._put(KIND_DEPTH_REQUEST, key, payload, log_time_ns, None)

    def write_depth_reply(self, key: str, payload: bytes, log_time_ns: int | None = None) -> bool:
        """The reply payload this process received for a query on `key`."""
        return self._put(KIND_DEPTH_REPLY, depth_reply_topic(key), payload, log_time_ns, None)

    def flush(self, timeout: float = 10.0) -> None:
        """Write everything queued so far and end the open chunk (blocks until done).

        Raises UserError at once when the writer has failed: nothing more reaches the disk.
        """
        if self._closed:
            return
        if self.error is None and self._thread.is_alive():
            marker = _Flush()
            self._queue.put(marker)
            deadline = time.monotonic() + timeout
            # A writer thread that fails after taking its last marker never sets this one: watch it.
            while not marker.done.wait(0.05):
                if not self._thread.is_alive() or time.monotonic() >= deadline:
                    break
        if self.error is not None:
            raise UserError(self.error)

    def stats(self) -> WriterStats:
        stream = self._stream
        current = 0
        if stream is not None:
            try:
                current = stream.tell()
            except (ValueError, OSError):  # closed between the check and the call
                current = 0
        return WriterStats(self._messages, self._payload_bytes, self._dropped, tuple(self._files),
                           self._done_bytes + current, self._queued_bytes)

    @property
    def files(self) -> tuple[Path, ...]:
        return tuple(self._files)

    def close(self) -> WriterStats:
        """Write what is queued, finish the file (summary, footer) and stop the writer thread."""
        if not self._closed:
            self._closed = True
            self._queue.put(_STOP)
            self._thread.join()
        if self.error is not None:
            raise UserError(self.error)
        return self.stats()

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _put(self, kind: str, key: str, payload: bytes, log_time_ns: int | None,
             publish_time_ns: int | None) -> bool:
        if self._closed or self.error is not None:
            return False
        if log_time_ns is None:
            log_time_ns = time.time_ns()
        cost = len(payload) + QUEUED_ITEM_OVERHEAD
        with self._drop_lock:
            if self._queued_items >= self._queue_limit or self._queued_bytes + cost > self._queue_bytes:
                self._dropped += 1
                self._log_drops()
                return False
            self._queued_items += 1
            self._queued_bytes += cost
        self._queue.put((kind, key, bytes(payload), int(log_time_ns), publish_time_ns, cost))
        return True

    def _log_drops(self) -> None:
        """Say at most once a second that messages are being dropped (the caller holds _drop_lock)."""
        now = time.monotonic()
        if now - self._drops_logged_at < DROP_LOG_PERIOD_S:
            return
        log.warning("recording %s: the writer is %.0f MiB / %d messages behind (limit %.0f MiB / %d messages), "
                    "so new messages are dropped: %d since the last warning, %d in all", self.path,
                    self._queued_bytes / 2**20, self._queued_items, self._queue_bytes / 2**20, self._queue_limit,
                    self._dropped - self._drops_logged, self._dropped)
        self._drops_logged_at = now
        self._drops_logged = self._dropped

    # --- the writer thread --------------------------------------------------------------
    def _run(self) -> None:
        pending = False  # a chunk holds messages not yet on disk
        deadline = 0.0
        try:
            while True:
                timeout = max(0.0, deadline - time.monotonic()) if pending else None
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    self._end_chunk()
                    pending = False
                    continue
                if item is _STOP:
                    break
                if isinstance(item, _Flush):
                    self._end_chunk()
                    pending = False
                    item.done.set()
                    continue
                try:
                    self._write_item(*item[:5])
                finally:
                    with self._drop_lock:
                        self._queued_items -= 1
                        self._queued_bytes -= item[5]
                now = time.monotonic()
                if not pending:
                    pending = True
                    deadline = now + self._flush_interval
                elif now >= deadline:
                    self._end_chunk()
                    pending = False
            self._finish_part()
        except OSError as exc:
            self.error = f"could not write the recording {self.path} ({exc}); free disk space or pick another path"
            self._abandon_part()
            self._drain_flush_markers()
        except Exception as exc:  # the writer thread must never die silently: the owner polls .error
            self.error = f"the recording writer for {self.path} failed ({type(exc).__name__}: {exc})"
            self._abandon_part()
            self._drain_flush_markers()

    def _drain_flush_markers(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if isinstance(item, _Flush):
                item.done.set()

    def _write_item(self, kind: str, key: str, payload: bytes, log_ns: int, pub_ns: int | None) -> None:
        if self.rotate_seconds is not None and time.monotonic() - self._part_started >= self.rotate_seconds:
            self._rotate()
        if pub_ns is None:
            pub_ns = sender_time_ns(payload) if kind in (KIND_PUBLICATION, KIND_DEPTH_REQUEST) else None
            if pub_ns is None:
                pub_ns = log_ns
        channel_id = self._channels.get((kind, key))
        assert self._mcap is not None
        if channel_id is None:
            channel_id = self._register_channel(kind, key)
        self._mcap.add_message(channel_id=channel_id, log_time=log_ns, data=payload, publish_time=pub_ns)
        self._messages += 1
        self._payload_bytes += len(payload)
        if self.rotate_bytes is not None and self._stream is not None and self._stream.tell() >= self.rotate_bytes:
            self._rotate()

    def _register_channel(self, kind: str, topic: str) -> int:
        assert self._mcap is not None
        schema_name = schema_for(kind, topic)
        schema_id = 0
        if schema_name is not None:
            schema_id = self._schemas.get(schema_name, 0)
            if schema_id == 0:
                data = json.dumps(ALL_SCHEMAS[schema_name], sort_keys=True).encode()
                schema_id = self._mcap.register_schema(name=schema_name, encoding=SCHEMA_ENCODING, data=data)
                self._schemas[schema_name] = schema_id
        channel_id = self._mcap.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING,
                                                 schema_id=schema_id, metadata={"kind": kind})
        self._channels[(kind, topic)] = channel_id
        return channel_id

    def _end_chunk(self) -> None:
        if self._mcap is not None:
            self._mcap.flush()  # ends the open chunk and flushes the stream to the OS

    def _part_path(self) -> Path:
        if self.rotate_bytes is None and self.rotate_seconds is None:
            return self.path
        return rotated_path(self.path, len(self._files) + 1)

    def _open_part(self) -> None:
        path = self._part_path()
        try:
            self._stream = open(path, "wb")  # noqa: SIM115 - closed by _finish_part
        except OSError as exc:
            raise UserError(f"cannot create the recording {path} ({exc.strerror}); pick a writable path") from None
        self._files.append(path)
        self._mcap = Writer(self._stream, chunk_size=self._chunk_bytes, compression=self._compression)
        try:
            self._mcap.start(profile="", library=f"coplanar (protocol v{VERSION})")
            self._mcap.add_metadata(METADATA_NAME, self._metadata())
            self._mcap.flush()
        except OSError as exc:  # a full disk refuses the header already
            self._abandon_part()
            raise UserError(f"cannot write the recording {path} ({exc.strerror or exc}); free disk space or "
                            "pick another path") from None
        self._channels = {}
        self._schemas = {}
        self._part_started = time.monotonic()

    def _metadata(self) -> dict[str, str]:
        return {
            "protocol_version": str(VERSION),
            "room": self.room,
            "part": str(len(self._files)),
            "started_unix_ns": str(time.time_ns()),
            "config": json.dumps(
                {**self.config, "compression": self._compression_name, "flush_interval_s": self._flush_interval,
                 "rotate_bytes": self.rotate_bytes, "rotate_seconds": self.rotate_seconds},
                sort_keys=True, default=str),
        }

    def _finish_part(self) -> None:
        if self._mcap is None or self._stream is None:
            return
        self._mcap.finish()
        self._stream.flush()
        self._done_bytes += self._stream.tell()
        self._stream.close()
        self._mcap = None
        self._stream = None

    def _abandon_part(self) -> None:
        if self._stream is not None:
            try:
                self._stream.close()
            except OSError:
                pass  # the disk already refused; the part stays as far as it was written
        self._mcap = None
        self._stream = None

    def _rotate(self) -> None:
        self._finish_part()
        try:
            self._open_part()
        except UserError as exc:
            raise OSError(str(exc)) from None


# ----------------------------------------------------------------------------- reading


@dataclass(frozen=True, slots=True)
class RecordedChannel:
    id: int
    topic: str
    kind: str
    schema: str | None
    message_encoding: str


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    channel: RecordedChannel
    log_time_ns: int
    publish_time_ns: int
    data: bytes

    @property
    def topic(self) -> str:
        return self.channel.topic

    @property
    def kind(self) -> str:
        return self.channel.kind


# What a damaged file makes mcap's stream reader (or the codecs under it) raise: a short read
# (EndOfFile, struct.error), a bad record (McapError, ValueError incl. CRC and UTF-8 errors),
# a broken compressed chunk (zstd/lz4 raise RuntimeError subclasses / their own errors).
_DAMAGE_ERRORS: tuple[type[BaseException], ...] = (McapError, struct.error, ValueError, EOFError, RuntimeError,
                                                  KeyError, IndexError, zlib.error, MemoryError)
try:
    import zstandard

    _DAMAGE_ERRORS += (zstandard.ZstdError,)
except ImportError:  # zstd chunks then cannot be read at all, which mcap reports as McapError
    pass


class Recording:
    """One MCAP file read linearly (never seeking, never needing the footer).

    `messages()` yields messages in file order (the order the recorder wrote them) and stops
    at the first damage; `damage` then holds one sentence saying where and why, and
    `metadata` holds the metadata records seen. A file that is not MCAP at all, or missing,
    is a UserError at open time.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise UserError(f"recording {self.path} does not exist; pass the path of an .mcap file")
        self.size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            raise UserError(f"{self.path} is not an MCAP file (bad magic bytes); pass a recording made by "
                            "`coplanar record` or `coplanar peer --record`")
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[int, RecordedChannel] = {}
        self.damage: str | None = None
        self.complete = False  # the footer was reached
        self.messages_read = 0

    def messages(self, topics: Sequence[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[RecordedMessage]:
        """Messages in file order; `topics` are glob patterns on the topic, times bound log_time."""
        self.damage = None
        self.complete = False
        self.messages_read = 0
        schemas: dict[int, str] = {}
        wanted: dict[int, bool] = {}
        with open(self.path, "rb") as f:
            reader = StreamReader(f, emit_chunks=True, record_size_limit=max(self.size, 1024))
            records = reader.records
            while True:
                # The end of the last good record; the first call also reads the leading magic.
                offset = max(f.tell(), len(MCAP_MAGIC))
                try:
                    record = next(records)
                except StopIteration:
                    self.complete = True
                    return
                except _DAMAGE_ERRORS as exc:
                    self._set_damage(f, offset, exc)
                    return
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except _DAMAGE_ERRORS as exc:
                        self._set_damage(f, offset, exc)
                        return
                else:
                    inner = [record]
                for rec in inner:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec.name
                    elif isinstance(rec, Channel):
                        ch = RecordedChannel(rec.id, rec.topic, rec.metadata.get("kind", KIND_PUBLICATION),
                                             schemas.get(rec.schema_id), rec.message_encoding)
                        self.channels[rec.id] = ch
                        wanted[rec.id] = topics is None or any(fnmatch.fnmatchcase(ch.topic, g) for g in topics)
                    elif isinstance(rec, Message):
                        ch = self.channels.get(rec.channel_id)
                        if ch is None:
                            self.damage = (f"{self.path} has a message on unknown channel {rec.channel_id} at byte "
                                           f"{offset}; read {self.messages_read} messages before it")
                            return
                        self.messages_read += 1
                        if not wanted[rec.channel_id]:
                            continue
                        if start_ns is not None and rec.log_time < start_ns:
                            continue
                        if end_ns is not None and rec.log_time > end_ns:
                            continue
                        yield RecordedMessage(ch, rec.log_time, rec.publish_time, rec.data)
                    elif isinstance(rec, Metadata):
                        self.metadata[rec.name] = dict(rec.metadata)
                    elif isinstance(rec, Footer):
                        self.complete = True

    def topics(self, kind: str | None = None, globs: Sequence[str] | None = None) -> list[str]:
        """The channel topics (of one kind, matching the globs), from the summary when the file has one."""
        channels: list[tuple[str, str]] | None = None
        try:
            with open(self.path, "rb") as f:
                summary = make_reader(f).get_summary()
            if summary is not None and summary.channels:
                channels = [(c.topic, c.metadata.get("kind", KIND_PUBLICATION)) for c in summary.channels.values()]
        except _DAMAGE_ERRORS:
            channels = None  # no usable footer or summary: fall back to reading the file through
        if channels is None:
            for _ in self.messages():
                pass
            channels = [(c.topic, c.kind) for c in self.channels.values()]
        out = []
        for topic, k in channels:
            if (kind is None or k == kind) and (globs is None or any(fnmatch.fnmatchcase(topic, g) for g in globs)):
                if topic not in out:
                    out.append(topic)
        return out

    def _set_damage(self, f: BinaryIO, offset: int, exc: BaseException) -> None:
        n = self.messages_read
        if self.complete:
            # Every record up to the footer was read; only the 8 closing magic bytes are cut or wrong.
            if self.size - offset < len(MCAP_MAGIC):
                self.damage = (f"{self.path} ends early at byte {self.size}, inside its closing magic bytes after "
                               f"an intact footer (an interrupted copy?); all {n} messages were read")
            else:
                self.damage = (f"{self.path} has damaged closing magic bytes at byte {offset} after an intact "
                               f"footer; all {n} messages were read")
            return
        if self._runs_past_the_end(f, offset):
            # The file stops inside this record (SIGKILL, full disk, copy in progress), not garbage.
            self.damage = (f"{self.path} ends early at byte {offset} of {self.size} (no footer: the recorder was "
                           f"stopped without closing it); read the {n} messages before that point")
        else:
            detail = str(exc) or type(exc).__name__
            self.damage = (f"{self.path} is damaged at byte {offset} of {self.size} ({detail}); read the "
                           f"{n} messages before that point")

    def _runs_past_the_end(self, f: BinaryIO, offset: int) -> bool:
        """The record at `offset` is cut by the end of an unclosed file (a truncation, not a corruption).

        A closed file (footer record and closing magic at its end) is never truncated: a record
        claiming to run past its end has a corrupted length.
        """
        tail = os.pread(f.fileno(), FOOTER_RECORD_BYTES + len(MCAP_MAGIC),
                        max(0, self.size - FOOTER_RECORD_BYTES - len(MCAP_MAGIC)))
        closed = (self.size >= 2 * len(MCAP_MAGIC) + FOOTER_RECORD_BYTES and tail.endswith(MCAP_MAGIC)
                  and tail[0] == Opcode.FOOTER and int.from_bytes(tail[1:9], "little") == FOOTER_RECORD_BYTES - 9)
        if closed:
            return False
        header = os.pread(f.fileno(), 9, offset)
        return len(header) < 9 or offset + 9 + int.from_bytes(header[1:9], "little") > self.size
