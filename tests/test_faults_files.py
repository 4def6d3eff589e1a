"""Damaged files: flipped bits, corrupt zstd chunks, truncation, foreign writers.

``check`` finds every damaged chunk, readers stop with one line naming the first one, ``recover``
keeps every intact message, reports what it dropped and exits 3; a complete file from any writer
recovers with exit 0. The input's bytes never change (sha256 before == after).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from inseg_log.camera import COLOR
from inseg_log.errors import RecordingError
from inseg_log.recorder.check import check_file
from inseg_log.recorder.record import Recorder
from inseg_log.recorder.recover import recover
from inseg_log.replayer.reader import Recording

from stages_for_tests import TEST_TABLE, TinySource, make_config


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 tiny frames in many small chunks."""
    path = tmp_path_factory.mktemp("faults") / "run.mcap"
    config = make_config(("recorder.chunk_size=3000",))
    Recorder(TinySource(12), config, path, stage_classes=TEST_TABLE).run_all()
    return path


def _chunks(path: Path):
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)


def _messages_per_chunk(path: Path) -> list[int]:
    """Independent count: messages in each chunk, from the chunk indexes' message index sizes."""
    from mcap.records import MessageIndex
    from mcap.stream_reader import StreamReader

    counts: list[int] = []
    with open(path, "rb") as f:
        last_was_chunk = False
        for record in StreamReader(f, emit_chunks=True).records:
            if type(record).__name__ == "Chunk":
                counts.append(0)
                last_was_chunk = True
            elif isinstance(record, MessageIndex) and last_was_chunk:
                counts[-1] += len(record.records)
            else:
                last_was_chunk = False
    return counts


def _damage(src: Path, dst: Path, chunk: int, how: str) -> int:
    """Copy ``src`` to ``dst`` with chunk number ``chunk`` damaged; returns its offset."""
    data = bytearray(src.read_bytes())
    ci = _chunks(src)[chunk]
    if how == "flip":  # one bit in the middle of the compressed data
        data[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0x04
    elif how == "zstd":  # the compressed payload overwritten: zstd cannot decode it
        start = ci.chunk_start_offset + ci.chunk_length - ci.compressed_size
        data[start : start + 16] = b"\xff" * 16
    dst.write_bytes(bytes(data))
    return ci.chunk_start_offset


@pytest.mark.parametrize("how", ["flip", "zstd"])
def test_damaged_chunk_is_found_reported_and_salvaged(
    recording: Path, tmp_path: Path, how: str, cli
) -> None:
    bad = tmp_path / "bad.mcap"
    offset = _damage(recording, bad, 3, how)
    sha = _sha(bad)
    per_chunk = _messages_per_chunk(recording)
    total = sum(per_chunk)

    report = check_file(bad)
    assert not report.ok and len(report.problems) == 1
    assert report.problems[0].startswith(f"chunk 3 at byte {offset}:")
    assert check_file(recording).ok

    with Recording.open(bad) as rec, pytest.raises(RecordingError) as info:
        list(rec.messages())
    assert f"chunk 3 at byte {offset}" in str(info.value) and "\n" not in str(info.value)

    fixed = tmp_path / "fixed.mcap"
    result = cli("recover", str(bad), "-o", str(fixed))
    assert result.returncode == 3, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    assert f"dropped {per_chunk[3]} messages" in result.stdout
    assert _sha(bad) == sha  # the input is only read
    assert check_file(fixed).ok
    with Recording.open(fixed) as rec:
        kept = sum(c.message_count for c in rec.channels.values())
        assert kept == total - per_chunk[3]
        assert "inseg_log.recovery" in rec.metadata
        colors = [m.frame for m in rec.messages([COLOR])]
    with Recording.open(recording) as rec:
        original = [m.frame for m in rec.messages([COLOR])]
    # one channel per chunk (inseg_log/mcap_chunks.py): at most the damaged chunk's messages
    assert set(colors) <= set(original) and len(colors) >= len(original) - per_chunk[3]

    for command in (("info", str(bad)), ("check", str(bad))):
        out = cli(*command)
        assert out.returncode in (1, 2) and "chunk 3" in (out.stdout + out.stderr)
        assert "Traceback" not in out.stderr
    assert _sha(bad) == sha


def test_recover_of_a_plain_mcap_writer_file_is_lossless(tmp_path: Path, cli) -> None:
    path = tmp_path / "plain.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD, chunk_size=200)
        writer.start(profile="", library="plain")
        sid = writer.register_schema("raw", "jsonschema", b"{}")
        cid = writer.register_channel("/data", "json", sid)
        for i in range(50):
            writer.add_message(cid, log_time=i, data=b'{"i": %d}' % i, publish_time=i)
        writer.finish()
    assert check_file(path).ok
    out = tmp_path / "out.mcap"
    result = cli("recover", str(path), "-o", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    with open(out, "rb") as f:
        got = [m.data for _, _, m in make_reader(f).iter_messages()]
    assert got == [b'{"i": %d}' % i for i in range(50)]


def test_unchunked_file_recovers(tmp_path: Path) -> None:
    path = tmp_path / "flat.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, use_chunking=False)
        writer.start()
        cid = writer.register_channel("/x", "raw", 0)
        for i in range(5):
            writer.add_message(cid, log_time=i, data=bytes([i]), publish_time=i)
        writer.finish()
    report = recover(path, tmp_path / "out.mcap")
    assert report.complete and report.messages == 5


def test_truncated_file_keeps_the_prefix(recording: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    chunks = _chunks(recording)
    end = chunks[6].chunk_start_offset + 20  # inside chunk 6
    cut.write_bytes(recording.read_bytes()[:end])
    report = recover(cut, tmp_path / "out.mcap")
    assert not report.complete and not report.finished
    assert report.messages == sum(_messages_per_chunk(recording)[:6])
    assert any("truncated" in p for p in report.problems)


def test_damaged_record_header_resyncs_from_the_index(recording: Path, tmp_path: Path) -> None:
    """A chunk whose record length is destroyed: reading resumes at the next indexed chunk."""
    data = bytearray(recording.read_bytes())
    ci = _chunks(recording)[2]
    data[ci.chunk_start_offset] = 0xEE  # opcode of chunk 2
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    per_chunk = _messages_per_chunk(recording)
    report = recover(bad, tmp_path / "out.mcap")
    assert report.messages == sum(per_chunk) - per_chunk[2]
    assert report.finished and not report.complete


def test_recover_refuses_its_input_and_non_mcap(recording: Path, tmp_path: Path, cli) -> None:
    sha = _sha(recording)
    link = tmp_path / "link.mcap"
    link.symlink_to(recording)
    result = cli("recover", str(recording), "-o", str(link), "--force")
    assert result.returncode == 2 and "input" in result.stderr
    assert _sha(recording) == sha
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    result = cli("check", str(text))
    assert result.returncode == 2 and "not an MCAP file" in result.stderr


def test_replay_never_copies_a_damaged_chunk_on(tmp_path: Path) -> None:
    """Replay copies untouched chunks as bytes: a damaged one is refused, not propagated."""
    from inseg_log.replayer.replay import replay

    from stages_for_tests import REPLAY_TABLE, make_replay_config

    rec = tmp_path / "run.mcap"
    Recorder(TinySource(6), make_replay_config(), rec, stage_classes=REPLAY_TABLE).run_all()
    with open(rec, "rb") as f:
        summary = make_reader(f).get_summary()
    color = next(cid for cid, c in summary.channels.items() if c.topic == COLOR)
    target = next(ci for ci in summary.chunk_indexes if set(ci.message_index_offsets) == {color})
    data = bytearray(rec.read_bytes())
    data[target.chunk_start_offset + target.chunk_length // 2] ^= 0x08
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=f"chunk at byte {target.chunk_start_offset}"):
        replay(bad, tmp_path / "out.mcap", "accum", stage_classes=REPLAY_TABLE)
    assert not (tmp_path / "out.mcap").exists()
    replay(rec, tmp_path / "ok.mcap", "accum", stage_classes=REPLAY_TABLE)  # intact: fine
    assert check_file(tmp_path / "ok.mcap").ok


def _with_undecodable_message(src: Path, dst: Path, topic: str, frame: int) -> None:
    """A copy of ``src`` with one message of ``topic`` replaced by bytes that are not that
    message type, the file otherwise intact (valid CRCs: another tool's bad rewrite)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader, writer = make_reader(f), Writer(g)
        writer.start()
        summary = reader.get_summary()
        schemas = {sid: writer.register_schema(s.name, s.encoding, s.data)
                   for sid, s in summary.schemas.items()}  # fmt: skip
        channels = {cid: writer.register_channel(c.topic, c.message_encoding,
                                                 schemas[c.schema_id], c.metadata)
                    for cid, c in summary.channels.items()}  # fmt: skip
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, record.metadata)
        for _, channel, message in reader.iter_messages():
            data = message.data
            if channel.topic == topic and message.sequence == frame:
                data = b"\xff" * 40
            writer.add_message(channels[channel.id], message.log_time, data,
                               message.publish_time, message.sequence)  # fmt: skip
        writer.finish()


def test_an_undecodable_message_is_named_not_an_internal_error(
    recording: Path, tmp_path: Path, cli
) -> None:
    bad = tmp_path / "bad.mcap"
    _with_undecodable_message(recording, bad, "/pipeline/frame", 2)
    before = _sha(bad)
    with Recording.open(bad) as rec, pytest.raises(RecordingError) as info:
        list(rec.messages(["/pipeline/frame"]))
    message = str(info.value)
    assert "/pipeline/frame frame 2" in message and "inseg.v1.FrameStatus" in message
    result = cli("info", str(bad))
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().count("\n") == 0 and "internal error" not in result.stderr
    assert "/pipeline/frame frame 2: the message does not decode" in result.stderr
    checked = cli("check", str(bad))  # CRCs hold: only decoding finds it
    assert checked.returncode == 1, checked.stdout + checked.stderr
    lines = [ln for ln in checked.stdout.splitlines() if "undecodable:" in ln]
    assert lines == ["  undecodable: /pipeline/frame: 1 message does not decode as "
                     "inseg.v1.FrameStatus (first: frame 2)"]  # fmt: skip
    assert "recover" not in checked.stdout
    assert cli("check", str(recording)).returncode == 0
    assert _sha(bad) == before
