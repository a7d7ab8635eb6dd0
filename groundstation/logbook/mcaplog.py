"""The MCAP log: typed channels Foxglove opens, written crash-safe, read back tolerantly.

Channels
    * mocap poses: schema ``geometry_msgs/msg/PoseStamped`` (encoding ``ros2msg``, the
      ``.msg`` text with dependencies), messages CDR (``cdr``), see :mod:`.poses`;
    * everything else: messages JSON (``json``) with a JSON Schema (``jsonschema``), floats
      exact and non-finite ones as the strings ``"NaN"``, ``"Infinity"``, ``"-Infinity"``
      (:mod:`.jsoncodec`); such channels carry the metadata
      ``logbook.nonfinite_floats = "strings"`` so a reader knows to turn them back.

Writing mode, and why
    Chunked (the ``mcap`` package's ``Writer``), each chunk with the CRC-32 of its
    uncompressed records, zstd-compressed, and the schema and channel records written inside
    the chunk where they first appear, so they are CRC-checked too. A chunk is closed (then
    its message index follows) when it reaches ``chunk_size_bytes`` or at every flush; a
    flush happens on the first write at least ``flush_interval_s`` after the previous one, on
    :meth:`McapLogWriter.flush` and on close, and hands the file buffer to the OS
    (``fsync=True`` also forces it to the disk). So a SIGKILL loses only the open chunk, at
    most one flush interval of records, and every record on disk is inside a closed chunk
    whose CRC detects a flipped bit. Unchunked writing was rejected: its messages carry no
    checksum at all. The data-section CRC (in ``DataEnd``) and the summary CRC (in the
    footer) are written at close, so in a finished file any flipped bit anywhere is noticed.

Segments
    The writer keeps one index entry per chunk in memory until close, for the summary: about
    0.6 KiB a chunk, 4 MiB an hour at a 0.5 s flush. With ``segment_s``, the first write
    after a flush that comes that long after the file was opened finishes the file and goes
    to the next one (``run.mcap``, ``run.0001.mcap``, ``run.0002.mcap``, ...). Each is a
    finished MCAP with its own summary and the schemas and channels declared again; the
    per-channel sequence numbers run on. So the index held stays bounded, as with rosbag2's
    split bags.
    :func:`segment_paths` lists a log's files in order.

Reading
    :func:`iter_mcap` / :func:`read_mcap` scan the data section record by record with bounds
    checks on every length, decompress each chunk with its declared size as a cap, verify its
    CRC, and stop at the first problem (truncated record, CRC mismatch, unknown record,
    message outside a chunk, undecodable payload) with a ``CorruptLogWarning`` naming the
    file and offset. What they return is therefore a prefix of what was written, and every
    record in it passed its chunk's CRC. A file that ends without ``DataEnd`` (the writer
    was killed, or is still writing) is read to its last complete chunk, with a warning.
    :func:`recover_mcap` rewrites such a file as a finished one (for tools that need the
    summary).
"""

from __future__ import annotations

import io
import json
import os
import struct
import time
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.opcode import Opcode
from mcap.writer import CompressionType, Writer

from groundstation.logbook.errors import Reporter, warning_reporter
from groundstation.logbook.jsoncodec import decode_record, encode_record
from groundstation.logbook.poses import POSE_TYPE, decode_pose, pose_msgdef

__all__ = [
    "NONFINITE_METADATA",
    "McapLogWriter",
    "Record",
    "iter_mcap",
    "read_mcap",
    "recover_mcap",
    "segment_path",
    "segment_paths",
]

_MAGIC = b"\x89MCAP0\r\n"
#: Channel metadata marking JSON channels whose non-finite floats are strings.
NONFINITE_METADATA = {"logbook.nonfinite_floats": "strings"}
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": None}
_LIBRARY = "l1-knode-mpc logbook"


def _check_time_ns(t_ns: object) -> int:
    if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
        raise TypeError(f"t_ns must be an int count of nanoseconds, got {type(t_ns).__name__}")
    t = int(t_ns)
    if not 0 <= t < 2**64:
        raise ValueError(f"t_ns={t} is outside MCAP's unsigned 64-bit range")
    return t


class McapLogWriter:
    """Writes an MCAP log (see the module docstring). Not thread-safe; ``RunLog`` locks.

    No I/O until :meth:`open`; usable as a context manager.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        compression: str = "zstd",
        chunk_size_bytes: int = 1 << 20,
        flush_interval_s: float | None = 0.5,
        fsync: bool = False,
        segment_s: float | None = None,
    ) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(
                f"compression must be one of {sorted(_COMPRESSION)}, not {compression!r}"
            )
        if flush_interval_s is not None and not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0 or None, got {flush_interval_s!r}")
        if segment_s is not None and not segment_s > 0:
            raise ValueError(f"segment_s must be > 0 or None, got {segment_s!r}")
        self.path = Path(path)
        self.compression = compression
        self.chunk_size_bytes = chunk_size_bytes
        self.flush_interval_s = flush_interval_s
        """Flush on the first write this long after the last flush, s (None: on demand)."""
        self.fsync = fsync
        self.segment_s = segment_s
        """Go on in a new file at the first write after a flush this long after opening one, s
        (None: never)."""
        self.segments: list[Path] = []
        """The files written so far, in order (the open one last)."""
        self.message_counts: dict[str, int] = {}
        """Messages written per topic."""
        self._fh: BinaryIO | None = None
        self._writer: Writer | None = None
        # topic -> (channel id, "json" or "pose", schema text, schema name)
        self._channels: dict[str, tuple[int, str, Any, str]] = {}
        self._pose_schema_id: int | None = None
        self._last_flush_s = 0.0
        self._segment_start_s = 0.0
        self._segment_due = False
        self._library: str | None = None
        self._dirty = False

    # -- lifecycle -------------------------------------------------------------------------

    def open(self) -> McapLogWriter:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._open_file(self.path)
        return self

    def _open_file(self, path: Path) -> None:
        fh = path.open("xb")  # never overwrite a log
        kind = _COMPRESSION[self.compression]
        writer = Writer(
            fh,
            chunk_size=self.chunk_size_bytes,
            compression=kind if kind is not None else CompressionType.NONE,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        if self._library is None:  # looked up once: a new segment is opened in the loop
            from groundstation.logbook.manifest import package_versions

            version = package_versions(("l1-knode-mpc",)).get("l1-knode-mpc", "unknown")
            self._library = f"{_LIBRARY} {version}"
        writer.start(profile="", library=self._library)
        fh.flush()  # the header reaches the file even if the run dies at once
        self._fh, self._writer = fh, writer
        self.segments.append(path)
        # A segment is a file of its own: declare every channel in it again.
        channels, self._channels, self._pose_schema_id = self._channels, {}, None
        for topic, (_, kind_, schema_text, name) in channels.items():
            if kind_ == "json":
                self._register_json(topic, schema_text, name)
            else:
                self._pose_channel(topic)
        self._last_flush_s = self._segment_start_s = time.monotonic()
        self._segment_due = False

    def _finish_file(self) -> None:
        self._writer.finish()
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self._fh.close()
        self._writer = None
        self._fh = None

    @property
    def is_open(self) -> bool:
        return self._writer is not None

    def close(self) -> None:
        """Close the open chunk and write ``DataEnd``, the summary and the footer."""
        if self._writer is None:
            return
        self._finish_file()

    def __enter__(self) -> McapLogWriter:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def flush(self) -> None:
        """Close the open chunk (if it has messages) and hand the bytes to the OS."""
        if self._writer is None:
            return
        if self._dirty:
            self._writer.flush()
            if self.fsync:
                os.fsync(self._fh.fileno())
            self._dirty = False
        self._last_flush_s = now = time.monotonic()
        if self.segment_s is not None and now - self._segment_start_s >= self.segment_s:
            self._segment_due = True  # the next write goes to a new file (none if none comes)

    # -- channels --------------------------------------------------------------------------

    def _require_open(self) -> Writer:
        if self._writer is None:
            raise RuntimeError(f"McapLogWriter({self.path}): open() first")
        return self._writer

    def add_json_channel(self, topic: str, schema: Mapping[str, Any]) -> None:
        """Declare a JSON channel on ``topic`` whose records follow the JSON Schema ``schema``.

        The schema must be an object schema (``"type": "object"``, as Foxglove expects).
        Declaring the same topic again with the same schema does nothing; with another
        schema it is a ``ValueError``.
        """
        self._require_open()
        _check_topic(topic)
        if not isinstance(schema, Mapping) or schema.get("type") != "object":
            raise ValueError(
                f"topic {topic!r}: the schema must be a JSON Schema dict with "
                f'"type": "object", got {schema!r:.80}'
            )
        try:
            schema_text = json.dumps(schema, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError(f"topic {topic!r}: the schema is not plain JSON: {e}") from e
        if topic in self._channels:
            _, kind, existing, _ = self._channels[topic]
            if kind == "json" and existing == schema_text:
                return
            raise ValueError(f"topic {topic!r} already has a channel with another schema")
        self._register_json(
            topic, schema_text, str(schema.get("title") or topic.strip("/").replace("/", "."))
        )
        self.message_counts.setdefault(topic, 0)

    def _register_json(self, topic: str, schema_text: str, name: str) -> None:
        writer = self._require_open()
        schema_id = writer.register_schema(
            name=name, encoding="jsonschema", data=schema_text.encode()
        )
        channel_id = writer.register_channel(
            topic=topic, message_encoding="json", schema_id=schema_id, metadata=NONFINITE_METADATA
        )
        self._channels[topic] = (channel_id, "json", schema_text, name)

    def _pose_channel(self, topic: str) -> int:
        entry = self._channels.get(topic)
        if entry is not None:
            if entry[1] != "pose":
                raise ValueError(f"topic {topic!r} is a JSON channel, not a pose channel")
            return entry[0]
        writer = self._require_open()
        _check_topic(topic)
        if self._pose_schema_id is None:
            self._pose_schema_id = writer.register_schema(
                name=POSE_TYPE, encoding="ros2msg", data=pose_msgdef().encode()
            )
        channel_id = writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._pose_schema_id
        )
        self._channels[topic] = (channel_id, "pose", None, POSE_TYPE)
        self.message_counts.setdefault(topic, 0)
        return channel_id

    # -- messages --------------------------------------------------------------------------

    def _add(self, topic: str, channel_id: int, t_ns: int, data: bytes) -> None:
        self._require_open()
        if self._segment_due:  # the last flush closed this file's last chunk
            self._finish_file()
            self._open_file(segment_path(self.path, len(self.segments)))
            channel_id = self._channels[topic][0]
        writer = self._writer
        seq = self.message_counts[topic]
        writer.add_message(
            channel_id=channel_id,
            log_time=t_ns,
            publish_time=t_ns,
            data=data,
            sequence=seq % 2**32,
        )
        self.message_counts[topic] = seq + 1
        self._dirty = True
        if (
            self.flush_interval_s is not None
            and time.monotonic() - self._last_flush_s >= self.flush_interval_s
        ):
            self.flush()

    def write_json(self, topic: str, t_ns: int, record: Any) -> None:
        """Log ``record`` (a dict or dataclass; see :mod:`.jsoncodec`) at ``t_ns`` on ``topic``."""
        t = _check_time_ns(t_ns)
        entry = self._channels.get(topic)
        if entry is None:
            raise KeyError(f"topic {topic!r} has no channel: call add_json_channel() first")
        if entry[1] != "json":
            raise ValueError(f"topic {topic!r} is a pose channel: use write_pose()")
        data = encode_record(record)
        if not data.startswith(b"{"):
            raise TypeError(
                f"topic {topic!r}: a record must be a dict or dataclass, "
                f"got {type(record).__name__}"
            )
        self._add(topic, entry[0], t, data)

    def write_pose_cdr(self, topic: str, t_ns: int, payload: bytes) -> None:
        """Log a CDR ``PoseStamped`` as received (checked by decoding it first)."""
        t = _check_time_ns(t_ns)
        payload = bytes(payload)
        decode_pose(payload)  # raises ValueError: never log what cannot be read back
        self._add(topic, self._pose_channel(topic), t, payload)

    def write_pose(
        self,
        topic: str,
        t_ns: int,
        p_m,
        q_wxyz,
        frame_id: str = "world",
        *,
        stamp_ns: int | None = None,
    ) -> None:
        """Log a pose (world ENU, m; body -> world, scalar first) at ``t_ns``.

        ``stamp_ns`` is the header stamp (the measurement time); it defaults to ``t_ns``.
        """
        from groundstation.logbook.poses import encode_pose

        t = _check_time_ns(t_ns)
        payload = encode_pose(t if stamp_ns is None else stamp_ns, p_m, q_wxyz, frame_id)
        self._add(topic, self._pose_channel(topic), t, payload)


def _check_topic(topic: object) -> None:
    if not isinstance(topic, str) or not topic:
        raise ValueError(f"a topic must be a non-empty str, got {topic!r}")


def segment_path(first: str | Path, index: int) -> Path:
    """File ``index`` of the log whose first file is ``first`` (0: ``first`` itself;
    then ``run.0001.mcap``, ``run.0002.mcap``, ... for ``run.mcap``)."""
    first = Path(first)
    return first if index == 0 else first.with_name(f"{first.stem}.{index:04d}{first.suffix}")


def segment_paths(first: str | Path) -> list[Path]:
    """A log's files in order: ``first`` and each next segment, up to the first one missing."""
    out: list[Path] = []
    while (path := segment_path(first, len(out))).exists():
        out.append(path)
    return out


# -- reading -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Record:
    """One message read back from an MCAP log."""

    topic: str
    log_time_ns: int
    """When it was logged, ns (the writer's ``t_ns``)."""
    data: Any
    """A dict for JSON channels, a :class:`PoseStamped` for poses, else the raw bytes."""
    sequence: int = 0
    """Per-channel counter from 0 (gaps would mean lost records)."""
    payload: bytes = field(default=b"", repr=False)
    """The message's bytes as stored."""


@dataclass(frozen=True)
class _Channel:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    metadata: dict
    schema_data: bytes = b""
    schema_id: int = 0


class _Corrupt(Exception):
    pass


class _Cursor:
    """Strict little-endian reads from a record body: any overrun is corruption."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise _Corrupt(f"field of {n} bytes overruns its record")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return struct.unpack("<H", self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack("<I", self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack("<Q", self.take(8))[0]

    def string(self) -> str:
        try:
            return self.take(self.u32()).decode()
        except UnicodeDecodeError as e:
            raise _Corrupt(f"string is not UTF-8: {e}") from None

    def rest(self) -> bytes:
        return self.take(len(self.data) - self.pos)


def _parse_schema(body: bytes) -> tuple[int, str, str, bytes]:
    c = _Cursor(body)
    schema_id, name, encoding = c.u16(), c.string(), c.string()
    return schema_id, name, encoding, c.take(c.u32())


def _parse_channel(body: bytes) -> tuple[int, int, str, str, dict]:
    c = _Cursor(body)
    channel_id, schema_id, topic, encoding = c.u16(), c.u16(), c.string(), c.string()
    meta = _Cursor(c.take(c.u32()))
    metadata = {}
    while meta.pos < len(meta.data):
        key = meta.string()
        metadata[key] = meta.string()
    return channel_id, schema_id, topic, encoding, metadata


def _parse_message(body: bytes) -> tuple[int, int, int, int, bytes]:
    c = _Cursor(body)
    channel_id, sequence, log_time, publish_time = c.u16(), c.u32(), c.u64(), c.u64()
    return channel_id, sequence, log_time, publish_time, c.rest()


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        # Read through a stream capped at the declared size: a damaged frame header cannot
        # make us allocate more than the chunk says it holds.
        out = bytearray()
        with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data)) as r:
            while len(out) <= size:
                piece = r.read(size + 1 - len(out))
                if not piece:
                    break
                out += piece
        return bytes(out)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
    raise _Corrupt(f"unknown compression {compression[:20]!r}")


def _chunk_records(body: bytes, max_chunk_bytes: int) -> tuple[bytes, bool]:
    """The verified uncompressed records of a chunk body, and whether a CRC was present."""
    c = _Cursor(body)
    c.u64(), c.u64()  # message start/end times: not needed, not trusted
    size, crc = c.u64(), c.u32()
    compression = c.string()
    data = c.take(c.u64())
    if c.pos != len(body):
        raise _Corrupt("chunk fields do not add up to the record length")
    if size > max_chunk_bytes:
        raise _Corrupt(f"declared uncompressed size {size} exceeds {max_chunk_bytes}")
    try:
        records = _decompress(compression, data, size)
    except _Corrupt:
        raise
    except Exception as e:  # zstd/lz4 errors on damaged frames
        raise _Corrupt(f"{compression} decompression failed: {e}") from None
    if len(records) != size:
        raise _Corrupt(f"decompressed to {len(records)} bytes, the chunk says {size}")
    if crc and zlib.crc32(records) != crc:
        raise _Corrupt("CRC mismatch (damaged)")
    return records, bool(crc)


@dataclass
class _Scan:
    name: str
    report: Reporter
    max_chunk_bytes: int
    schemas: dict = field(default_factory=dict)  # id -> (name, encoding, data)
    channels: dict = field(default_factory=dict)  # id -> _Channel
    messages: int = 0
    warned_no_crc: bool = False

    def schema(self, body: bytes) -> None:
        schema_id, name, encoding, data = _parse_schema(body)
        if self.schemas.get(schema_id, (name, encoding, data)) != (name, encoding, data):
            raise _Corrupt(f"schema {schema_id} is redefined differently")
        self.schemas[schema_id] = (name, encoding, data)

    def channel(self, body: bytes) -> None:
        channel_id, schema_id, topic, encoding, metadata = _parse_channel(body)
        if schema_id and schema_id not in self.schemas:
            raise _Corrupt(f"channel {topic!r} names unknown schema {schema_id}")
        name, schema_encoding, data = self.schemas.get(schema_id, ("", "", b""))
        channel = _Channel(
            channel_id, topic, encoding, name, schema_encoding, metadata, data, schema_id
        )
        if self.channels.get(channel_id, channel) != channel:
            raise _Corrupt(f"channel {channel_id} is redefined differently")
        self.channels[channel_id] = channel


def _scan_raw(
    source: str | Path | bytes, report: Reporter, max_chunk_bytes: int
) -> Iterator[tuple[_Channel, int, int, int, bytes]]:
    """(channel, sequence, log_time, publish_time, data) of every verified message."""
    # The whole file is read into memory (logs are tens of MB per hour): a memory map would
    # crash the reader with SIGBUS if the file were truncated while it reads.
    if isinstance(source, bytes | bytearray | memoryview):
        name, buf = "<bytes>", bytes(source)
    else:
        name, buf = str(source), Path(source).read_bytes()
    yield from _scan_buffer(name, buf, report, max_chunk_bytes)


def _scan_buffer(name, buf, report: Reporter, max_chunk_bytes: int):
    n = len(buf)
    if n < len(_MAGIC) or buf[: len(_MAGIC)] != _MAGIC:
        report(f"{name}: not an MCAP file (no magic at offset 0, {n} bytes); read nothing")
        return
    scan = _Scan(name, report, max_chunk_bytes)
    data_crc = zlib.crc32(buf[: len(_MAGIC)])
    pos = len(_MAGIC)
    first = True

    def kept() -> str:
        return f"kept {scan.messages} messages"

    while True:
        if pos == n:
            report(
                f"{name}: ends at offset {pos} without a DataEnd record (the writer did not "
                f"finish: killed, or still writing); {kept()}"
            )
            return
        if n - pos < 9:
            report(f"{name}: record header at offset {pos} truncated; {kept()}")
            return
        opcode = buf[pos]
        (length,) = struct.unpack("<Q", buf[pos + 1 : pos + 9])
        if length > n - pos - 9:
            report(
                f"{name}: record at offset {pos} (opcode 0x{opcode:02x}) needs {length} bytes, "
                f"the file has {n - pos - 9} more: truncated or damaged; {kept()}"
            )
            return
        end = pos + 9 + length
        body = buf[pos + 9 : end]
        try:
            if first:
                if opcode != Opcode.HEADER:
                    raise _Corrupt("the first record is not a Header")
                first = False
            elif opcode == Opcode.CHUNK:
                records, had_crc = _chunk_records(body, max_chunk_bytes)
                if not had_crc and not scan.warned_no_crc:
                    scan.warned_no_crc = True
                    report(f"{name}: chunk at offset {pos} has no CRC: its records are unverified")
                # The whole chunk is parsed before any of it is yielded: a prefix stays one.
                yield from _chunk_messages(scan, records)
            elif opcode == Opcode.MESSAGE_INDEX:
                pass  # not needed for a linear read; its damage shows in the data CRC
            elif opcode == Opcode.SCHEMA:
                scan.schema(body)
            elif opcode == Opcode.CHANNEL:
                scan.channel(body)
            elif opcode in (Opcode.METADATA, Opcode.ATTACHMENT):
                pass
            elif opcode == Opcode.DATA_END:
                (expected,) = struct.unpack("<I", _Cursor(body).take(4))
                if expected and expected != data_crc:
                    report(
                        f"{name}: data section CRC mismatch at offset {pos}: the file is "
                        "damaged outside the chunks (e.g. a message index); every record "
                        f"returned passed its chunk CRC; {kept()}"
                    )
                _check_summary(name, buf, end, report)
                return
            elif opcode == Opcode.MESSAGE:
                raise _Corrupt("message outside a chunk (no CRC, not written by this logbook)")
            else:
                raise _Corrupt(f"unexpected record opcode 0x{opcode:02x} in the data section")
        except _Corrupt as e:
            report(f"{name}: record at offset {pos} (opcode 0x{opcode:02x}): {e}; {kept()}")
            return
        data_crc = zlib.crc32(body, zlib.crc32(buf[pos : pos + 9], data_crc))
        pos = end


def _chunk_messages(scan: _Scan, records: bytes):
    c = _Cursor(records)
    out = []
    while c.pos < len(records):
        opcode = c.take(1)[0]
        body = c.take(c.u64())
        if opcode == Opcode.SCHEMA:
            scan.schema(body)
        elif opcode == Opcode.CHANNEL:
            scan.channel(body)
        elif opcode == Opcode.MESSAGE:
            channel_id, sequence, log_time, publish_time, data = _parse_message(body)
            channel = scan.channels.get(channel_id)
            if channel is None:
                raise _Corrupt(f"message on unknown channel {channel_id}")
            out.append((channel, sequence, log_time, publish_time, data))
    scan.messages += len(out)
    return out


def _check_summary(name: str, buf, data_end: int, report: Reporter) -> None:
    """Check the summary section and footer of a finished file (their CRC and the magic)."""
    n = len(buf)
    footer = n - len(_MAGIC) - 29  # opcode 1 + length 8 + three fields 20
    if footer < data_end or buf[n - len(_MAGIC) :] != _MAGIC or buf[footer] != Opcode.FOOTER:
        report(f"{name}: the footer after offset {data_end} is missing or damaged")
        return
    length, summary_start, _offset_start, summary_crc = struct.unpack(
        "<QQQI", buf[footer + 1 : footer + 29]
    )
    start = summary_start or footer
    if length != 20 or not data_end <= start <= footer:
        report(f"{name}: the footer at offset {footer} is damaged")
        return
    if summary_crc and zlib.crc32(buf[start : footer + 25]) != summary_crc:
        report(f"{name}: summary section (offset {start}) CRC mismatch: the index is damaged")


def _decode(channel: _Channel, data: bytes) -> Any:
    if channel.message_encoding == "json":
        if channel.metadata.get("logbook.nonfinite_floats") == "strings":
            return decode_record(data)
        return json.loads(data)
    if channel.message_encoding == "cdr" and channel.schema_name == POSE_TYPE:
        return decode_pose(data)
    return data


def iter_mcap(
    source: str | Path | bytes,
    *,
    problems: list[str] | None = None,
    max_chunk_bytes: int = 256 << 20,
) -> Iterator[Record]:
    """Every valid :class:`Record` of an MCAP log in file order, stopping at damage.

    Never raises for a damaged file: problems are warned (``CorruptLogWarning``, naming the
    file and offset) and appended to ``problems``. ``source`` is a path or the file's bytes.
    """
    report = warning_reporter(problems)
    name = "<bytes>" if isinstance(source, bytes | bytearray | memoryview) else str(source)
    for channel, sequence, log_time, _publish, data in _scan_raw(source, report, max_chunk_bytes):
        try:
            value = _decode(channel, data)
        except Exception as e:  # CRC-valid but undecodable: a foreign or buggy writer
            report(f"{name}: message {sequence} on {channel.topic!r} does not decode: {e}")
            return
        yield Record(channel.topic, log_time, value, sequence, data)


def read_mcap(source: str | Path | bytes, *, problems: list[str] | None = None) -> list[Record]:
    """:func:`iter_mcap` as a list."""
    return list(iter_mcap(source, problems=problems))


def recover_mcap(
    source: str | Path | bytes, out_path: str | Path, *, problems: list[str] | None = None
) -> int:
    """Rewrite the valid prefix of ``source`` as a finished MCAP at ``out_path``.

    For a log whose writer was killed: the copy has ``DataEnd``, the summary and the index,
    so tools that want them (and seek by time) open it. Returns the number of messages.
    """
    report = warning_reporter(problems)
    count = 0
    with Path(out_path).open("xb") as fh:
        writer = Writer(fh, enable_crcs=True, enable_data_crcs=True)
        writer.start(profile="", library=f"{_LIBRARY} recover_mcap")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for channel, sequence, log_time, publish_time, data in _scan_raw(source, report, 256 << 20):
            if channel.id not in channel_ids:
                if channel.schema_id and channel.schema_id not in schema_ids:
                    schema_ids[channel.schema_id] = writer.register_schema(
                        channel.schema_name, channel.schema_encoding, channel.schema_data
                    )
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schema_ids.get(channel.schema_id, 0),
                    channel.metadata,
                )
            writer.add_message(channel_ids[channel.id], log_time, data, publish_time, sequence)
            count += 1
        writer.finish()
    return count
