"""The chunk check of a verbatim copy: decompression and CRC, without parsing the records."""

from __future__ import annotations

import zlib

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import Chunk

from inseg_log.mcap_chunks import _chunk_damage


def _record(data: bytes, compression: str, crc: int | None = None) -> bytes:
    payload = {"zstd": zstandard.compress, "": bytes}[compression](data)
    builder = RecordBuilder()
    Chunk(
        message_start_time=1,
        message_end_time=2,
        uncompressed_size=len(data),
        uncompressed_crc=zlib.crc32(data) if crc is None else crc,
        compression=compression,
        data=payload,
    ).write(builder)
    return builder.end()


def test_intact_chunks_pass_and_damage_is_named() -> None:
    data = bytes(range(256)) * 40
    for compression in ("zstd", ""):
        record = _record(data, compression)
        assert _chunk_damage(record) is None
        flipped = bytearray(record)
        flipped[-100] ^= 0x10
        assert _chunk_damage(bytes(flipped)) in (
            "CRC mismatch (the chunk's data is damaged)",
            "cannot decompress zstd data (ZstdError)",
        )
    assert _chunk_damage(_record(data, "", crc=0)) == ""  # no CRC: left to record decoding
    assert _chunk_damage(_record(data, "zstd")[:40]).startswith("unreadable chunk header")
    wrong = _record(data, "", crc=zlib.crc32(data) ^ 1)
    assert _chunk_damage(wrong) == "CRC mismatch (the chunk's data is damaged)"


def test_fast_crc32_is_zlibs_and_drives_mcaps_chunk_crcs() -> None:
    import os

    import mcap.stream_reader
    import mcap.writer

    from inseg_log.mcap_chunks import crc32

    data = os.urandom(100_003)
    assert crc32(data) == zlib.crc32(data)
    assert crc32(data[5000:], crc32(data[:5000])) == zlib.crc32(data)
    assert crc32(memoryview(data)[7:]) == zlib.crc32(data[7:])
    assert mcap.writer.zlib.crc32(data) == zlib.crc32(data)
    assert mcap.stream_reader.zlib.crc32(data) == zlib.crc32(data)
    assert mcap.writer.zlib.compress(b"x" * 100) == zlib.compress(b"x" * 100)  # rest: zlib's
