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
