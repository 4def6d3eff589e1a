"""The recorder keeps the objects alive at its start out of the cyclic GC while it records
(no full-collection spikes over the interpreter's heap) and hands them back afterwards."""

from __future__ import annotations

import gc
from pathlib import Path
from typing import Any

from inseg_log.recorder.record import Recorder

from stages_for_tests import ColorMean, Combine, DepthSum, TinySource

TABLE = (ColorMean, DepthSum, Combine)


def test_heap_frozen_while_recording_only(tmp_path: Path) -> None:
    from inseg_log.config import build_config, pipeline_config_model

    config = build_config(model=pipeline_config_model(TABLE))
    assert gc.get_freeze_count() == 0
    frozen: list[int] = []

    def on_frame(*_: Any) -> None:
        frozen.append(gc.get_freeze_count())

    Recorder(
        TinySource(3), config, tmp_path / "run.mcap", stage_classes=TABLE, on_frame=on_frame
    ).run_all()
    assert len(frozen) == 3 and min(frozen) > 1000
    assert gc.get_freeze_count() == 0


def test_writer_thread_keeps_every_channel_in_frame_order(tmp_path: Path) -> None:
    """Frames are written by the writer thread while the next one runs: in file order, each
    channel's messages still come frame by frame, every frame is complete."""
    from mcap.reader import make_reader

    from inseg_log.config import build_config, pipeline_config_model

    config = build_config(
        overrides=["recorder.snapshot_interval=3"], model=pipeline_config_model(TABLE)
    )
    path = tmp_path / "run.mcap"
    summary = Recorder(TinySource(10), config, path, stage_classes=TABLE).run_all()
    assert summary.processed == 10 and len(summary.frame_ms) == 10
    seen: dict[str, list[int]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            seen.setdefault(channel.topic, []).append(message.sequence)
    for topic, frames in seen.items():
        assert frames == sorted(frames), topic
    assert seen["/pipeline/frame"] == list(range(10))
    assert seen["/test/combine"] == list(range(10))
    assert seen["/snapshot/depthsum"] == [2, 5, 8]
