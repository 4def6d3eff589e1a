"""Grouped MCAP chunks and chunk-level copy in replays: untouched chunks are copied as bytes,
the output is a valid, self-contained MCAP (CRCs, statistics, indexes) equal to a replay that
decodes everything, and files of the older layout still replay (message by message)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import Writer as PlainWriter

from inseg_log.mcap_chunks import LAYOUT_METADATA, ChunkFile, group_of_topic
from inseg_log.recorder.record import Recorder
from inseg_log.replayer.replay import recording_payloads, replay

from stages_for_tests import REPLAY_TABLE, TinySource, make_replay_config

FRAMES = 8


def _record(path: Path) -> Path:
    config = make_replay_config(("recorder.snapshot_interval=3",))
    Recorder(TinySource(FRAMES), config, path, stage_classes=REPLAY_TABLE, command="t").run_all()
    return path


@pytest.fixture(scope="module")
def grouped(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _record(tmp_path_factory.mktemp("grouped") / "run.mcap")


def _check_valid(path: Path) -> Counter:
    """Read the whole file as a stream with CRC checks; compare with its summary. Returns the
    message count per topic."""
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        seen: Counter = Counter()
        for _, channel, _ in reader.iter_messages(log_time_order=False):
            seen[channel.topic] += 1
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        stats = summary.statistics
        assert stats.message_count == sum(seen.values())
        assert stats.chunk_count == len(summary.chunk_indexes)
        by_id = {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()}
        assert by_id == {t: n for t, n in seen.items()}
        # every chunk index points at its chunk and at message indexes of its channels
        for index in summary.chunk_indexes:
            f.seek(index.chunk_start_offset)
            assert f.read(1) == b"\x06"  # Chunk opcode
            for channel_id, offset in index.message_index_offsets.items():
                f.seek(offset)
                assert f.read(1) == b"\x07"  # MessageIndex opcode
                assert int.from_bytes(f.read(8), "little") > 0
                assert int.from_bytes(f.read(2), "little") == channel_id
    return seen


def test_group_of_topic_is_one_channel() -> None:
    assert group_of_topic("/camera/color") == "/camera/color"
    assert group_of_topic("/timing/slic") != group_of_topic("/slic/superpixels")


def test_recording_has_one_group_per_chunk_and_no_records_but_messages(grouped: Path) -> None:
    _check_valid(grouped)
    with ChunkFile(grouped) as source:
        assert source.grouped
        topic_of = {cid: t for t, cid in source.channel_ids.items()}
        for index in source.chunks:
            groups = {group_of_topic(topic_of[c]) for c in index.message_index_offsets}
            assert len(groups) == 1, groups
            assert source.copyable(index)
            raw = source.raw(index)
            assert raw.message_count == sum(1 for _ in source.messages(index))


@pytest.mark.parametrize("stage", ["accum", "scale", "colormean"])
def test_replay_copies_untouched_chunks_as_bytes(grouped: Path, tmp_path: Path, stage: str) -> None:
    out = tmp_path / "replay.mcap"
    summary = replay(grouped, out, stage, stage_classes=REPLAY_TABLE, command="t")
    assert summary.chunks_copied > 0
    assert summary.chunks_unpacked == 0  # every chunk is one group: copied whole or skipped
    assert recording_payloads(out) == recording_payloads(grouped)
    assert _check_valid(out) == _check_valid(grouped)
    with ChunkFile(out) as copy:
        assert copy.grouped  # the replay can itself be replayed chunk by chunk
    again = replay(out, tmp_path / "again.mcap", stage, stage_classes=REPLAY_TABLE)
    assert again.chunks_copied == summary.chunks_copied
    assert recording_payloads(tmp_path / "again.mcap") == recording_payloads(grouped)


def test_frame_range_copies_only_chunks_inside_it(grouped: Path, tmp_path: Path) -> None:
    out = tmp_path / "part.mcap"
    replay(grouped, out, "accum", frames="3:6", stage_classes=REPLAY_TABLE)
    expected = {k: v for k, v in recording_payloads(grouped).items() if 3 <= k[1] < 6}
    assert recording_payloads(out) == expected
    _check_valid(out)


def test_older_layout_replays_message_by_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import inseg_log.recorder.writer as writer_module

    with monkeypatch.context() as patch:
        patch.setattr(writer_module, "GroupedWriter", PlainWriter)
        old = _record(tmp_path / "old.mcap")
    with ChunkFile(old) as source:
        assert not source.grouped
    with open(old, "rb") as f:
        assert all(m.name != LAYOUT_METADATA for m in make_reader(f).iter_metadata())
    out = tmp_path / "replay.mcap"
    summary = replay(old, out, "accum", stage_classes=REPLAY_TABLE)
    assert summary.chunks_copied == 0 and summary.chunks_unpacked > 0
    assert recording_payloads(out) == recording_payloads(old)
    _check_valid(out)
