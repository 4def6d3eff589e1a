"""MCAP chunk layout for fast replays: one open chunk per channel group, and verbatim chunk copy.

A recording is written by ``GroupedWriter`` (an ``mcap`` Writer): every *group* of channels has
its own open chunk (``group_of_topic``: one group per channel), and Schema and Channel records go
to the data section outside chunks, so a chunk holds messages only. A replay then copies every chunk
whose channels it does not produce as bytes (``ChunkFile.raw`` + ``GroupedWriter.copy_chunk``):
no decompression, no protobuf decoding, no recompression. Chunks of channels it produces are not
read at all; only the chunks holding the replayed stages' inputs are decompressed and decoded.

Chunks of one file may overlap in time (one per group); MCAP readers that order by log time
(``mcap.reader.SeekingReader``, Foxglove) merge them. The layout is announced by the metadata
record ``inseg_log.chunk_layout`` so that a replay copies chunks verbatim only from files known
to hold no Schema or Channel records inside chunks (an older file is copied message by message,
still without decoding).
"""

from __future__ import annotations

import json
import mmap
import struct
import zlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import IO, Any

from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader, make_reader
from mcap.records import Chunk, ChunkIndex, Message, MessageIndex
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

#: Metadata record naming the layout (key ``layout``); its presence means "no Schema or Channel
#: records inside chunks, one group of channels (one channel) per chunk".
LAYOUT_METADATA = "inseg_log.chunk_layout"
LAYOUT = "one-channel-per-chunk/1"

_MESSAGE_INDEX_OPCODE = 0x07
#: Metadata record (key ``json``: [[chunk offset, record length, CRC32 of the record], ...]) that
#: ``GroupedWriter`` writes at the end: a chunk copied as bytes is checked by one CRC of its
#: record instead of a decompression (~3 ms a frame at 200 frames of 7-Scenes).
CHUNK_CRC_METADATA = "inseg_log.chunk_record_crc"
#: Private attributes of ``mcap.writer.Writer`` this module drives (checked at construction).
_PRIVATE = (
    "_Writer__chunk_builder",
    "_Writer__finalize_chunk",
    "_Writer__flush",
    "_Writer__stream",
    "_Writer__statistics",
    "_Writer__chunk_indices",
    "_Writer__enable_data_crcs",
    "_Writer__record_builder",
    "_Writer__compression",
)


#: zstd level of the chunks written in this process. The ``mcap`` writer calls
#: ``zstandard.compress(data)`` (level 3); level 1 costs ~2/3 of its CPU (7-Scenes frames:
#: 4.5 instead of 6.6 ms a frame) for ~3 % larger files. Readers see ordinary zstd chunks.
ZSTD_LEVEL = 1

#: A channel group whose first compressed chunk saves less than this fraction of its size is
#: stored uncompressed from its next chunk on: raw colour images shrink by ~6 % under zstd for
#: ~0.6 ms of the writer's CPU a frame (7-Scenes, 320x240). Readers see ordinary chunks with
#: compression "" (MCAP's "none"); the messages are the same bytes either way.
STORE_BELOW_SAVING = 0.10


class _LevelledZstd:
    """``zstandard`` with ``compress`` at ``ZSTD_LEVEL`` (every other attribute forwarded)."""

    def __init__(self, module: Any) -> None:
        self._module = module

    def compress(self, data: bytes) -> bytes:
        return self._module.compress(data, ZSTD_LEVEL)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)


def _use_levelled_zstd() -> None:
    """Make the ``mcap`` writer module compress at ``ZSTD_LEVEL`` (idempotent)."""
    import mcap.writer as writer_module

    zstd = getattr(writer_module, "zstandard", None)
    if zstd is not None and not isinstance(zstd, _LevelledZstd):
        writer_module.zstandard = _LevelledZstd(zstd)


try:  # ISA-L's CRC32 (the same polynomial and values as zlib's), ~30x faster
    from isal.isal_zlib import crc32 as _fast_crc32
except ImportError:  # pragma: no cover - isal is a dependency; zlib is the fallback
    _fast_crc32 = zlib.crc32


def crc32(data: Any, value: int = 0) -> int:
    """zlib.crc32 of ``data`` (continuing ``value``), computed by ISA-L when installed."""
    return _fast_crc32(data, value)


class _FastCrcZlib:
    """``zlib`` with ``crc32`` from ISA-L (every other attribute forwarded)."""

    crc32 = staticmethod(crc32)

    def __getattr__(self, name: str) -> Any:
        return getattr(zlib, name)


def _use_fast_crc() -> None:
    """Make the ``mcap`` writer and stream reader compute chunk CRCs with ``crc32``
    (idempotent; the values are zlib's, so files are unchanged)."""
    import mcap.stream_reader as reader_module
    import mcap.writer as writer_module

    for module in (writer_module, reader_module):
        if not isinstance(getattr(module, "zlib", None), _FastCrcZlib):
            module.zlib = _FastCrcZlib()


_use_fast_crc()


class _JoinedRecords:
    """The ``mcap`` RecordBuilder interface over a list of byte strings joined once at ``end``.

    The ``mcap`` builder writes every record into a BytesIO that grows (and is copied) as the
    chunk fills; a chunk of 1-2 MB a frame cost ~1 ms of copying. Same bytes out.
    """

    def __init__(self, on_chunk: Callable[[int], None] | None = None) -> None:
        self._parts: list[bytes] = []
        self._count = 0
        self._start = 0
        self._start_count = 0
        self._opcode = 0
        #: Called with the CRC32 of every Chunk record's bytes (opcode to end) once it is built.
        self._on_chunk = on_chunk

    @property
    def count(self) -> int:
        return self._count

    def start_record(self, opcode: int) -> None:
        self._start, self._start_count, self._opcode = len(self._parts), self._count, opcode
        self._parts.append(b"")  # the opcode and length, set by finish_record
        self._count += 9

    def finish_record(self) -> None:
        length = self._count - self._start_count - 9
        self._parts[self._start] = struct.pack("<BQ", self._opcode, length)
        if self._opcode == _CHUNK_OPCODE and self._on_chunk is not None:
            crc = 0
            for part in self._parts[self._start :]:
                crc = crc32(part, crc)
            self._on_chunk(crc)

    def write(self, data: bytes | bytearray | memoryview) -> None:
        if not isinstance(data, bytes):
            data = bytes(data)  # keep no view of a buffer the caller may change
        self._parts.append(data)
        self._count += len(data)

    def write_prefixed_string(self, value: str) -> None:
        data = value.encode()
        self.write4(len(data))
        self.write(data)

    def write1(self, value: int) -> None:
        self.write(struct.pack("<B", value))

    def write2(self, value: int) -> None:
        self.write(struct.pack("<H", value))

    def write4(self, value: int) -> None:
        self.write(struct.pack("<I", value))

    def write8(self, value: int) -> None:
        self.write(struct.pack("<Q", value))

    def end(self) -> bytes:
        data = b"".join(self._parts)
        self._parts, self._count = [], 0
        return data


_MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_MESSAGE_OPCODE = 0x05
_CHUNK_OPCODE = 0x06


class _JoinedChunkBuilder(ChunkBuilder):
    """An ``mcap`` ChunkBuilder whose records are joined once (``_JoinedRecords``); a message
    record is packed in one call instead of six."""

    def __init__(self) -> None:
        super().__init__()
        self.record_writer = _JoinedRecords()  # type: ignore[assignment]

    def add_message(self, message: Message) -> None:
        if self.num_messages == 0:
            self.message_start_time = message.log_time
        else:
            self.message_start_time = min(self.message_start_time, message.log_time)
        self.message_end_time = max(self.message_end_time, message.log_time)
        index = self.message_indices.get(message.channel_id)
        if not index:
            index = self.message_indices[message.channel_id] = MessageIndex(
                channel_id=message.channel_id, records=[]
            )
        writer = self.record_writer
        index.records.append((message.log_time, writer.count))
        self.num_messages += 1
        data = message.data
        writer.write(
            _MESSAGE_HEADER.pack(
                _MESSAGE_OPCODE,
                22 + len(data),
                message.channel_id,
                message.sequence,
                message.log_time,
                message.publish_time,
            )
        )
        writer.write(data)


def group_of_topic(topic: str) -> str:
    """The chunk group of a topic: the topic itself (one open chunk per channel), so a replay
    reads only the chunks of the channels its stages read and copies all others whole, whatever
    the stage table's topic names."""
    return topic


def grouping_supported() -> bool:
    """Whether the installed ``mcap`` writer has the internals ``GroupedWriter`` drives."""
    probe = McapWriter(BytesIO())
    return all(hasattr(probe, name) for name in _PRIVATE)


@dataclass(frozen=True)
class RawChunk:
    """One chunk of a file as bytes: its Chunk record and the MessageIndex records after it.

    Attributes:
        index: the chunk's ChunkIndex in its file.
        record: the Chunk record (opcode, length, body).
        message_indexes: the MessageIndex records that follow it (empty when not contiguous).
        counts: messages per channel id.
    """

    index: ChunkIndex
    record: bytes | memoryview  # a view on the mapped file (ChunkFile.raw)
    message_indexes: bytes
    counts: dict[int, int]
    record_crc: int | None = None

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())


def _message_counts(data: bytes) -> dict[int, int]:
    """Messages per channel of a run of MessageIndex records."""
    counts: dict[int, int] = {}
    pos = 0
    while pos < len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode != _MESSAGE_INDEX_OPCODE:
            raise ValueError(f"expected a MessageIndex record, found opcode {opcode:#x}")
        channel, records = struct.unpack_from("<HI", data, pos + 9)
        counts[channel] = counts.get(channel, 0) + records // 16
        pos += 9 + length
    return counts


class GroupedWriter(McapWriter):
    """An ``mcap`` Writer with one open chunk per channel group (see the module docstring).

    Args:
        output: the stream written (as for ``mcap.writer.Writer``).
        group_of: topic -> group name (default ``group_of_topic``).
        **kwargs: ``mcap.writer.Writer`` options (chunking stays on; no data-section CRC).
    """

    def __init__(
        self, output: IO[bytes], group_of: Callable[[str], str] = group_of_topic, **kwargs: Any
    ) -> None:
        kwargs["use_chunking"] = True
        kwargs["enable_data_crcs"] = False
        _use_levelled_zstd()
        super().__init__(output, **kwargs)
        missing = [name for name in _PRIVATE if not hasattr(self, name)]
        if missing:  # pragma: no cover - another mcap version
            raise RuntimeError(f"mcap writer internals changed: no {', '.join(missing)}")
        #: CRC32 of every chunk record written or copied, in chunk-index order (see
        #: ``CHUNK_CRC_METADATA``): a replay checks a chunk it copies by this CRC alone.
        self._record_crcs: list[int] = []
        # chunk records copied once, not grown
        self._Writer__record_builder = _JoinedRecords(on_chunk=self._record_crcs.append)
        self._group_of = group_of
        self._idle: ChunkBuilder = self._Writer__chunk_builder  # stays empty
        self._builders: dict[str, ChunkBuilder] = {}
        self._group_of_channel: dict[int, str] = {}
        self._compression = self._Writer__compression
        #: groups whose first chunk was compressed, and those stored uncompressed since then
        #: (``STORE_BELOW_SAVING``)
        self._judged: set[str] = set()
        self._stored: set[str] = set()

    def start(self, profile: str = "", library: str = "") -> None:
        super().start(profile=profile, library=library)
        self.add_metadata(LAYOUT_METADATA, {"layout": LAYOUT})

    # -- schemas and channels: in the data section, outside chunks ---------------------------
    def _unchunked(self, register: Callable[[], int]) -> int:
        self._Writer__chunk_builder = None
        try:
            return register()
        finally:
            self._Writer__chunk_builder = self._idle

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        return self._unchunked(
            lambda: super(GroupedWriter, self).register_schema(name, encoding, data)
        )

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: Any = None
    ) -> int:
        channel_id = self._unchunked(
            lambda: super(GroupedWriter, self).register_channel(
                topic, message_encoding, schema_id, metadata or {}
            )
        )
        self._group_of_channel[channel_id] = self._group_of(topic)
        return channel_id

    # -- messages: into their group's chunk -------------------------------------------------
    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        group = self._group_of_channel.get(channel_id, "")
        builder = self._builders.get(group)
        if builder is None:
            builder = self._builders[group] = _JoinedChunkBuilder()
        chunks = len(self._Writer__chunk_indices)
        self._select(group, builder)
        try:
            super().add_message(
                channel_id=channel_id,
                log_time=log_time,
                data=data,
                publish_time=publish_time,
                sequence=sequence,
            )
        finally:
            self._deselect()
        self._judge(group, chunks)

    def _select(self, group: str, builder: ChunkBuilder) -> None:
        """Make ``builder`` the mcap writer's open chunk, with the group's compression."""
        self._Writer__chunk_builder = builder
        if group in self._stored:
            self._Writer__compression = CompressionType.NONE

    def _deselect(self) -> None:
        self._Writer__chunk_builder = self._idle
        self._Writer__compression = self._compression

    def _judge(self, group: str, chunks_before: int) -> None:
        """After the group's first chunk is written: store the group's later chunks
        uncompressed if compression saved less than ``STORE_BELOW_SAVING`` of its size."""
        indices = self._Writer__chunk_indices
        if group in self._judged or len(indices) == chunks_before:
            return
        self._judged.add(group)
        chunk = indices[-1]
        if chunk.compression and chunk.compressed_size > (
            1.0 - STORE_BELOW_SAVING
        ) * chunk.uncompressed_size:
            self._stored.add(group)

    def _finalize_all(self) -> None:
        for group, builder in self._builders.items():
            chunks = len(self._Writer__chunk_indices)
            self._select(group, builder)
            try:
                self._Writer__finalize_chunk()
            finally:
                self._deselect()
            self._judge(group, chunks)

    def flush(self) -> None:
        self._finalize_all()
        super().flush()

    def finish(self) -> None:
        self._finalize_all()
        indices = self._Writer__chunk_indices
        if indices and len(self._record_crcs) == len(indices):
            rows = [
                [c.chunk_start_offset, c.chunk_length, crc]
                for c, crc in zip(indices, self._record_crcs, strict=True)
            ]
            self.add_metadata(CHUNK_CRC_METADATA, {"json": json.dumps(rows, separators=(",", ":"))})
        super().finish()

    # -- verbatim copy ----------------------------------------------------------------------
    def copy_chunk(self, chunk: RawChunk) -> None:
        """Append ``chunk`` (from a file whose channel ids equal this file's) unchanged, with
        its message indexes, and account for it in the chunk index and statistics."""
        self._Writer__flush()
        stream = self._Writer__stream
        start = stream.tell()
        stream.write(chunk.record)
        known = chunk.record_crc
        self._record_crcs.append(known if known is not None else crc32(chunk.record))
        stream.write(chunk.message_indexes)
        old = chunk.index
        shift = start - old.chunk_start_offset
        self._Writer__chunk_indices.append(
            ChunkIndex(
                message_start_time=old.message_start_time,
                message_end_time=old.message_end_time,
                chunk_start_offset=start,
                chunk_length=old.chunk_length,
                message_index_offsets=(
                    {c: o + shift for c, o in old.message_index_offsets.items()}
                    if chunk.message_indexes
                    else {}
                ),
                message_index_length=len(chunk.message_indexes),
                compression=old.compression,
                compressed_size=old.compressed_size,
                uncompressed_size=old.uncompressed_size,
            )
        )
        stats = self._Writer__statistics
        if stats.message_count == 0:
            stats.message_start_time = old.message_start_time
        else:
            stats.message_start_time = min(stats.message_start_time, old.message_start_time)
        stats.message_end_time = max(stats.message_end_time, old.message_end_time)
        for channel, count in chunk.counts.items():
            stats.channel_message_counts[channel] += count
        stats.message_count += chunk.message_count
        stats.chunk_count += 1


class ChunkFile:
    """The chunks of a finished MCAP file, in file order, read as bytes or as raw messages."""

    def __init__(
        self, path: str | Path, summary: Any = None, metadata: Mapping[str, Any] | None = None
    ) -> None:
        """Open ``path``; ``summary`` (its mcap Summary) and ``metadata`` (name -> key-value
        dict) when already read, e.g. by ``Recording``, are not read again."""
        self.path = Path(path)
        self._stream = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        self._map: mmap.mmap | None = None  # the file mapped for raw(), on first use
        self._view: memoryview | None = None
        try:
            if summary is None or metadata is None:
                reader = make_reader(self._stream)
                if not isinstance(reader, SeekingReader):  # pragma: no cover - files seek
                    raise ValueError(f"{path}: cannot seek")
                summary = reader.get_summary()
                metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            if summary is None:
                raise ValueError(f"{path}: no summary section")
            self.chunks: list[ChunkIndex] = sorted(
                summary.chunk_indexes, key=lambda c: c.chunk_start_offset
            )
            self.channel_ids: dict[str, int] = {
                ch.topic: cid for cid, ch in summary.channels.items()
            }
            self.grouped = metadata.get(LAYOUT_METADATA, {}).get("layout") == LAYOUT
            self.record_crcs = _record_crcs(metadata)
        except BaseException:
            self._stream.close()
            raise

    def close(self) -> None:
        if self._map is not None:
            try:
                self._view.release()  # type: ignore[union-attr]
                self._map.close()
            except BufferError:  # a chunk's view is still referenced: closed when collected
                pass
            self._map = self._view = None
        self._stream.close()

    def _mapped(self) -> memoryview | None:
        """The whole file as a read-only memoryview (None where it cannot be mapped)."""
        if self._view is None:
            try:
                self._map = mmap.mmap(self._stream.fileno(), 0, access=mmap.ACCESS_READ)
            except (OSError, ValueError):
                return None
            self._view = memoryview(self._map)
        return self._view

    def __enter__(self) -> ChunkFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @staticmethod
    def copyable(index: ChunkIndex) -> bool:
        """Whether the chunk's message indexes follow it contiguously (so both copy as bytes)."""
        offsets = index.message_index_offsets
        end = index.chunk_start_offset + index.chunk_length
        return bool(offsets) and min(offsets.values()) == end

    def raw(self, index: ChunkIndex) -> RawChunk:
        """The chunk and its message indexes as bytes (no decompression); the chunk record is
        a view on the mapped file (no copy), valid until ``close``."""
        offsets = index.message_index_offsets
        end = index.chunk_start_offset + index.chunk_length
        contiguous = bool(offsets) and min(offsets.values()) == end
        view = self._mapped()
        indexes = b""
        if view is not None:
            record: bytes | memoryview = view[index.chunk_start_offset : end]
            if contiguous:
                indexes = bytes(view[end : end + index.message_index_length])
        else:
            self._stream.seek(index.chunk_start_offset)
            record = self._stream.read(index.chunk_length)
            if contiguous:
                indexes = self._stream.read(index.message_index_length)
        counts = _message_counts(indexes) if indexes else {}
        if len(record) != index.chunk_length:
            raise ValueError(f"{self.path}: truncated chunk at {index.chunk_start_offset}")
        # never copy damage on: the record's CRC as written when the file has it, else (or when
        # it differs: a file rewritten by another tool) decompression and the data CRC
        known = self.record_crcs.get(index.chunk_start_offset)
        crc = crc32(record) if known is not None and known[0] == len(record) else None
        if crc is None or crc != known[1]:
            _check_chunk(self.path, bytes(record), index.chunk_start_offset)
            crc = None
        return RawChunk(
            index=index, record=record, message_indexes=indexes, counts=counts, record_crc=crc
        )

    def messages(self, index: ChunkIndex) -> Iterator[Message]:
        """The chunk's Message records (decompressed, payloads not decoded), in file order."""
        self._stream.seek(index.chunk_start_offset + 9)  # opcode and record length
        body = self._stream.read(index.chunk_length - 9)
        chunk = Chunk.read(ReadDataStream(BytesIO(body)))
        for record in breakup_chunk(chunk, validate_crc=True):
            if isinstance(record, Message):
                yield record


def _record_crcs(metadata: Mapping[str, Any]) -> dict[int, tuple[int, int]]:
    """chunk offset -> (record length, CRC32) from ``CHUNK_CRC_METADATA``; {} when absent or
    unreadable (then every copied chunk is checked by decompression)."""
    text = metadata.get(CHUNK_CRC_METADATA, {}).get("json")
    if not text:
        return {}
    try:
        return {int(o): (int(n), int(c)) for o, n, c in json.loads(text)}
    except (ValueError, TypeError):
        return {}


def _check_chunk(path: Path, record: bytes, offset: int) -> None:
    """RecordingError (one line) when the chunk record's data fails its CRC or decompression
    (see ``inseg_log.recorder.scan``); costs one decompression and one CRC, no record parsing
    (a chunk written without a CRC is checked by decoding its records, as ``scan`` does)."""
    from inseg_log.errors import RecordingError

    reason = _chunk_damage(record)
    if reason == "":  # no CRC to check: decode the records
        from inseg_log.recorder.scan import open_chunk

        _, bad = open_chunk(record[9:], -1, offset)
        reason = bad.reason if bad is not None else None
    if reason is not None:
        raise RecordingError(
            f"{path}: corrupt data: chunk at byte {offset}: {reason}; "
            f"`inseg-log recover {path} -o FIXED.mcap` salvages the intact chunks"
        )


_CHUNK_HEAD = struct.Struct("<QQQIi")  # start, end, uncompressed size, CRC, compression length


def _chunk_damage(record: bytes) -> str | None:
    """Why a Chunk record (opcode, length, body) is damaged, None when its data decompresses to
    its size and CRC, "" when it has no CRC (then only decoding can tell)."""
    try:
        _, _, size, crc, name_len = _CHUNK_HEAD.unpack_from(record, 9)
        pos = 9 + _CHUNK_HEAD.size
        compression = record[pos : pos + name_len].decode()
        (data_len,) = struct.unpack_from("<Q", record, pos + name_len)
        start = pos + name_len + 8
        data = memoryview(record)[start : start + data_len]
        if name_len < 0 or len(data) != data_len:
            raise ValueError("truncated")
    except (struct.error, ValueError, UnicodeDecodeError) as exc:
        return f"unreadable chunk header ({type(exc).__name__})"
    if crc == 0:
        return ""
    try:
        if compression == "zstd":
            import zstandard

            raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        elif compression == "lz4":
            import lz4.frame

            raw = lz4.frame.decompress(data)
        elif compression == "":
            raw = data
        else:
            return f"unknown compression {compression!r}"
    except Exception as exc:  # zstd/lz4 errors
        return f"cannot decompress {compression} data ({type(exc).__name__})"
    if len(raw) != size or crc32(raw) != crc & 0xFFFFFFFF:
        return "CRC mismatch (the chunk's data is damaged)"
    return None
