"""Recordings are written with zstd at ``mcap_chunks.ZSTD_LEVEL`` and read back unchanged."""

from __future__ import annotations

import json
import zlib
from io import BytesIO

import numpy as np
import zstandard
from mcap.reader import make_reader
from mcap.writer import CompressionType

from inseg_log.mcap_chunks import ZSTD_LEVEL, GroupedWriter


def test_chunks_are_zstd_at_the_chosen_level_and_decode_to_the_messages() -> None:
    rng = np.random.default_rng(0)
    payloads = [rng.integers(0, 4, 50_000, dtype=np.uint8).tobytes() for _ in range(3)]
    out = BytesIO()
    writer = GroupedWriter(out, compression=CompressionType.ZSTD, enable_crcs=True)
    writer.start(profile="test")
    schema = writer.register_schema("raw", "", b"")
    channel = writer.register_channel("/raw", "raw", schema)
    for i, data in enumerate(payloads):
        writer.add_message(channel, log_time=i, data=data, publish_time=i, sequence=i)
    writer.finish()
    out.seek(0)
    reader = make_reader(out)
    got = [m.data for _, _, m in reader.iter_messages()]
    assert got == payloads
    (chunk,) = reader.get_summary().chunk_indexes
    assert chunk.compression == "zstd"
    # the chunk body is what zstd at ZSTD_LEVEL makes of the uncompressed chunk, not level 3
    out.seek(chunk.chunk_start_offset + 9)
    body = out.read(chunk.chunk_length - 9)
    raw = zstandard.decompress(body[-chunk.compressed_size :], chunk.uncompressed_size)
    assert chunk.compressed_size == len(zstandard.compress(raw, ZSTD_LEVEL))
    assert ZSTD_LEVEL == 3 or chunk.compressed_size != len(zstandard.compress(raw, 3))


def _write(messages: list[tuple[int, bytes]]) -> bytes:
    out = BytesIO()
    writer = GroupedWriter(out, compression=CompressionType.ZSTD, enable_crcs=True, chunk_size=4096)
    writer.start(profile="test")
    schema = writer.register_schema("raw", "", b"")
    channels = [writer.register_channel(f"/raw{i}", "raw", schema) for i in range(3)]
    for i, (channel, data) in enumerate(messages):
        writer.add_message(
            channels[channel], log_time=10 * i, data=data, publish_time=i, sequence=i
        )
    writer.finish()
    return out.getvalue()


def test_joined_builders_write_the_bytes_of_mcaps_own(monkeypatch) -> None:
    from mcap._chunk_builder import ChunkBuilder
    from mcap.data_stream import RecordBuilder

    import inseg_log.mcap_chunks as mcap_chunks

    rng = np.random.default_rng(1)
    messages = [
        (int(c), rng.integers(0, 255, int(n), np.uint8).tobytes())
        for c, n in zip(rng.integers(0, 3, 40), rng.integers(0, 3000, 40), strict=True)
    ]
    messages.append((1, bytearray(b"mutable")))
    ours = _write(messages)
    monkeypatch.setattr(mcap_chunks, "_JoinedChunkBuilder", ChunkBuilder)
    monkeypatch.setattr(mcap_chunks, "_JoinedRecords", lambda on_chunk=None: RecordBuilder())
    theirs = _write(messages)

    def chunks(data: bytes) -> list[tuple[int, bytes]]:
        summary = make_reader(BytesIO(data)).get_summary()
        spans = [(c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes]
        return [(o, data[o : o + n]) for o, n in spans]

    assert len(chunks(ours)) > 3 and chunks(ours) == chunks(theirs)
    # ours adds one metadata record: each chunk record's CRC32 (offset, length, crc)
    reader = make_reader(BytesIO(ours))
    meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    rows = json.loads(meta[mcap_chunks.CHUNK_CRC_METADATA]["json"])
    assert rows == [[o, len(r), zlib.crc32(r)] for o, r in chunks(ours)]
    got = sorted((m.sequence, bytes(m.data)) for _, _, m in reader.iter_messages())
    assert got == [(i, bytes(d)) for i, (_, d) in enumerate(messages)]


def test_incompressible_channel_is_stored_after_its_first_chunk() -> None:
    from inseg_log.mcap_chunks import STORE_BELOW_SAVING

    rng = np.random.default_rng(2)
    noise = [rng.integers(0, 256, 20_000, dtype=np.uint8).tobytes() for _ in range(4)]
    flat = [bytes(20_000) for _ in range(4)]  # zeros: compresses to almost nothing
    out = BytesIO()
    writer = GroupedWriter(out, compression=CompressionType.ZSTD, enable_crcs=True)
    writer.start(profile="test")
    schema = writer.register_schema("raw", "", b"")
    noisy, zeros = (writer.register_channel(t, "raw", schema) for t in ("/noise", "/zeros"))
    for i in range(4):
        writer.add_message(noisy, log_time=i, data=noise[i], publish_time=i, sequence=i)
        writer.add_message(zeros, log_time=i, data=flat[i], publish_time=i, sequence=i)
        writer.flush()  # one chunk per channel and frame
    writer.finish()
    out.seek(0)
    reader = make_reader(out)
    summary = reader.get_summary()
    by_channel: dict[int, list[str]] = {}
    for chunk in summary.chunk_indexes:
        (channel,) = chunk.message_index_offsets
        by_channel.setdefault(channel, []).append(chunk.compression)
        if chunk.compression == "zstd" and channel == noisy:  # the first: it saved too little
            assert chunk.compressed_size > (1 - STORE_BELOW_SAVING) * chunk.uncompressed_size
    assert by_channel[noisy] == ["zstd", "", "", ""]
    assert by_channel[zeros] == ["zstd"] * 4
    got = {(c.topic, m.sequence): m.data for _, c, m in reader.iter_messages()}
    assert [got["/noise", i] for i in range(4)] == noise
    assert [got["/zeros", i] for i in range(4)] == flat
