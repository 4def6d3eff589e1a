"""Reading an MCAP file record by record, trusting nothing: the basis of ``check`` and ``recover``.

Every record is read with its byte offset. Chunks are decompressed and their CRC (MCAP's
``uncompressed_crc``) checked one by one, so one damaged chunk does not hide the others; the data
section CRC (``DataEnd``) and the summary CRC (``Footer``) are checked too. When a record header
itself is damaged (the stream loses its place), reading resumes at the next chunk the file's
summary section lists, if that summary is readable.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk

from inseg_log.errors import InputError, os_error_line

MAGIC = b"\x89MCAP0\r\n"
_KNOWN_OPCODES = {int(op) for op in Opcode}


@dataclass
class BadChunk:
    """A chunk whose data cannot be trusted (CRC mismatch, undecodable compression)."""

    ordinal: int  # 0-based among the file's chunks
    offset: int  # byte offset of the chunk record
    reason: str
    start_ns: int = 0
    end_ns: int = 0
    #: channel id -> log times of the messages the chunk held (from its message indexes)
    lost: dict[int, list[int]] = field(default_factory=dict)

    def describe(self) -> str:
        return f"chunk {self.ordinal} at byte {self.offset}: {self.reason}"


@dataclass
class ScanEvent:
    """One usable record (schemas, channels, messages from good chunks, metadata...)."""

    offset: int
    record: Any


@dataclass
class ScanState:
    """What a scan found besides the records it yielded."""

    size: int = 0
    chunks: int = 0
    bad_chunks: list[BadChunk] = field(default_factory=list)
    #: (offset, reason) where the stream lost its place (truncated or damaged record header)
    breaks: list[tuple[int, str]] = field(default_factory=list)
    saw_data_end: bool = False
    saw_footer: bool = False
    data_crc_error: str | None = None
    summary_crc_error: str | None = None
    summary_channels: dict[int, Channel] = field(default_factory=dict)
    summary_schemas: dict[int, Schema] = field(default_factory=dict)

    @property
    def problems(self) -> list[str]:
        out = [b.describe() for b in self.bad_chunks]
        out += [f"byte {off}: {reason}" for off, reason in self.breaks]
        if self.data_crc_error:
            out.append(self.data_crc_error)
        if self.summary_crc_error:
            out.append(self.summary_crc_error)
        if not self.saw_footer and not self.breaks:
            out.append("no footer: the file was never finished")
        return out


def open_input(path: Path) -> IO[bytes]:
    """Open an MCAP input for reading; InputError with one line when it is not one."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not an MCAP file")
    if not path.exists():
        raise InputError(f"{path}: no such file")
    try:
        f = open(path, "rb")  # noqa: SIM115 - the caller closes it
    except OSError as exc:
        raise InputError(os_error_line(exc, "cannot read")) from None
    if f.read(8) != MAGIC:
        f.close()
        raise InputError(f"{path}: not an MCAP file")
    return f


def _summary_of(f: IO[bytes]) -> Any:
    """The file's summary section, or None when it is missing or unreadable."""
    from mcap.reader import SeekingReader

    try:
        f.seek(0)
        return SeekingReader(f).get_summary()
    except Exception:  # damaged in any way: read without it
        return None


def _parse(opcode: int, body: bytes) -> Any:
    stream = ReadDataStream(BytesIO(body))
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    if opcode == Opcode.CHUNK:
        return Chunk.read(stream)
    if opcode == Opcode.MESSAGE_INDEX:
        return MessageIndex.read(stream)
    if opcode == Opcode.METADATA:
        return Metadata.read(stream)
    if opcode == Opcode.ATTACHMENT:
        return Attachment.read(stream)
    if opcode == Opcode.DATA_END:
        return DataEnd.read(stream)
    if opcode == Opcode.FOOTER:
        return Footer.read(stream)
    return None  # header, indexes, statistics: rebuilt by a writer, not needed here


def scan(f: IO[bytes], state: ScanState) -> Iterator[ScanEvent]:
    """Yield every usable record of ``f`` in file order; fill ``state`` with what is damaged.

    Messages of good chunks are yielded one by one (as ``Message``), schemas and channels of
    chunks too; damaged chunks are recorded in ``state.bad_chunks`` and skipped.
    """
    f.seek(0, os.SEEK_END)
    state.size = size = f.tell()
    summary = _summary_of(f)
    chunk_offsets: list[int] = []
    if summary is not None:
        chunk_offsets = sorted(ci.chunk_start_offset for ci in summary.chunk_indexes)
        state.summary_channels = dict(summary.channels)
        state.summary_schemas = dict(summary.schemas)
    pos = 8
    crc = zlib.crc32(MAGIC)
    crc_valid = True  # false once a part of the data section could not be read
    last_bad: BadChunk | None = None
    while pos < size:
        f.seek(pos)
        head = f.read(9)
        problem = None
        if len(head) < 9:
            problem = "truncated record header"
        else:
            opcode, length = struct.unpack("<BQ", head)
            if opcode not in _KNOWN_OPCODES:
                problem = f"damaged record header (opcode 0x{opcode:02x})"
            elif pos + 9 + length > size:
                problem = "truncated record (the file ends inside it)"
        if problem is not None:
            state.breaks.append((pos, problem))
            crc_valid = False
            following = [o for o in chunk_offsets if o > pos]
            if not following:
                return
            pos = following[0]
            last_bad = None
            continue
        body = f.read(length)
        start = pos
        pos += 9 + length
        if opcode == Opcode.FOOTER:
            _check_footer(f, start, head + body, state)
            state.saw_footer = True
            return
        if opcode == Opcode.DATA_END:
            data_end = _safe_parse(opcode, body)
            state.saw_data_end = True
            expected = getattr(data_end, "data_section_crc", 0)
            if crc_valid and expected and expected != crc:
                state.data_crc_error = (
                    "data section CRC mismatch: a record outside the chunks (schema, channel, "
                    "metadata or index) is damaged"
                )
            crc_valid = False  # the summary section follows
            continue
        if crc_valid:
            crc = zlib.crc32(head, crc)
            crc = zlib.crc32(body, crc)
        if opcode == Opcode.MESSAGE_INDEX:
            if last_bad is not None:
                index = _safe_parse(opcode, body)
                if index is not None:
                    last_bad.lost.setdefault(index.channel_id, []).extend(
                        t for t, _ in index.records
                    )
            continue
        last_bad = None
        if opcode == Opcode.CHUNK:
            ordinal = state.chunks
            state.chunks += 1
            records, bad = open_chunk(body, ordinal, start)
            if bad is not None:
                state.bad_chunks.append(bad)
                last_bad = bad
                continue
            for record in records:
                yield ScanEvent(start, record)
            continue
        record = _safe_parse(opcode, body)
        if record is not None:
            yield ScanEvent(start, record)


def _safe_parse(opcode: int, body: bytes) -> Any:
    try:
        return _parse(opcode, body)
    except Exception:  # a damaged record is skipped, reported by the CRC checks
        return None


def open_chunk(body: bytes, ordinal: int, offset: int) -> tuple[list[Any], BadChunk | None]:
    try:
        chunk = Chunk.read(ReadDataStream(BytesIO(body)))
    except Exception as exc:
        return [], BadChunk(ordinal, offset, f"unreadable chunk header ({type(exc).__name__})")
    try:  # a chunk written without a CRC (0) is only checked by decoding it
        records = breakup_chunk(chunk, validate_crc=True)
    except Exception as exc:  # CRC mismatch, zstd/lz4 errors, garbage records
        name = type(exc).__name__
        if name == "CRCValidationError":
            reason = "CRC mismatch (the chunk's data is damaged)"
        elif "zstd" in name.lower() or "lz4" in name.lower() or "compress" in str(exc).lower():
            reason = f"cannot decompress {chunk.compression} data ({name})"
        else:
            reason = f"undecodable chunk data ({name})"
        return [], BadChunk(
            ordinal, offset, reason, chunk.message_start_time, chunk.message_end_time
        )
    return records, None


def _check_footer(f: IO[bytes], start: int, record: bytes, state: ScanState) -> None:
    footer = _safe_parse(Opcode.FOOTER, record[9:])
    if footer is None or not footer.summary_crc or not footer.summary_start:
        return
    if footer.summary_start > start:
        state.summary_crc_error = "footer points past itself: the footer is damaged"
        return
    f.seek(footer.summary_start)
    covered = f.read(start - footer.summary_start) + record[:-4]
    if zlib.crc32(covered) != footer.summary_crc:
        state.summary_crc_error = "summary section CRC mismatch: the index at the end is damaged"
