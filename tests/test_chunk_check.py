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


def test_replay_checks_copied_chunks_by_their_record_crc(tmp_path, monkeypatch) -> None:
    """An intact recording is copied without decompressing a chunk; the replay's output holds
    the record CRCs of its chunks, copied ones included; damage is still found (the full
    check runs when a record's CRC differs)."""
    import json

    import pytest
    from mcap.reader import make_reader

    import inseg_log.mcap_chunks as mcap_chunks
    from inseg_log.errors import RecordingError
    from inseg_log.recorder.record import Recorder
    from inseg_log.replayer.replay import replay

    from stages_for_tests import REPLAY_TABLE, TinySource, make_replay_config

    rec = tmp_path / "run.mcap"
    Recorder(TinySource(6), make_replay_config(), rec, stage_classes=REPLAY_TABLE).run_all()
    full_checks: list[int] = []
    original = mcap_chunks._check_chunk
    monkeypatch.setattr(
        mcap_chunks, "_check_chunk", lambda p, r, o: (full_checks.append(o), original(p, r, o))
    )
    done = replay(rec, tmp_path / "out.mcap", "accum", stage_classes=REPLAY_TABLE)
    assert done.chunks_copied > 0 and full_checks == []
    data = (tmp_path / "out.mcap").read_bytes()
    with open(tmp_path / "out.mcap", "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        chunks = reader.get_summary().chunk_indexes
    rows = json.loads(meta[mcap_chunks.CHUNK_CRC_METADATA]["json"])
    assert len(rows) == len(chunks)
    for (offset, length, crc), c in zip(rows, chunks, strict=True):
        assert (offset, length) == (c.chunk_start_offset, c.chunk_length)
        assert crc == zlib.crc32(data[offset : offset + length])
    # a damaged chunk: its record CRC differs, the full check names it
    raw = bytearray(rec.read_bytes())
    with open(rec, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    first = json.loads(meta[mcap_chunks.CHUNK_CRC_METADATA]["json"])
    offset, length, _ = first[0]
    raw[offset + length - 3] ^= 0x40
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(RecordingError, match="corrupt data"):
        replay(bad, tmp_path / "out2.mcap", "accum", stage_classes=REPLAY_TABLE)
