"""The recorder's rewind: a frame a stage cannot process puts the stateful stages back to their
state before it by restoring the last restore point and re-running the frames since (no copy of
every stage's state before every frame). Ground truth: running sums recomputed from the source."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_faults import Picky

from inseg_log.arrays import unpack_array
from inseg_log.camera import DEPTH, decode_depth, frame_messages
from inseg_log.recorder import record as record_module
from inseg_log.recorder.record import Recorder
from inseg_log.replayer.reader import Recording

from stages_for_tests import ColorMean, Combine, DepthSum, TinySource

TABLE = (ColorMean, DepthSum, Picky, Combine)


def _config(*overrides: str) -> Any:
    from inseg_log.config import build_config, pipeline_config_model

    return build_config(overrides=overrides, model=pipeline_config_model(TABLE))


def _truth(n: int, skipped: set[int]) -> dict[int, float]:
    """DepthSum's running total over the processed frames of TinySource(n) (wire depth)."""
    total, out = 0.0, {}
    for f in TinySource(n):
        if f.index in skipped:
            continue
        total += float(decode_depth(frame_messages(f, "16UC1")[DEPTH]).sum(dtype=np.float64))
        out[f.index] = total
    return out


@pytest.mark.parametrize(
    ("interval", "restore_every", "skipped"),
    [
        (4, 25, {5, 6, 11}),  # restore points at the snapshots; two skips in a row
        (0, 3, {2, 7, 8, 13}),  # no snapshots: restore points every 3 frames
        (0, 25, {0, 14}),  # the first frame, and a skip 14 frames after the restore point
    ],
)
def test_skipped_frames_leave_the_state_of_the_processed_ones(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, interval: int, restore_every: int,
    skipped: set[int],
) -> None:  # fmt: skip
    monkeypatch.setattr(record_module, "RESTORE_INTERVAL", restore_every)
    calls = {"snapshot": 0}
    original = DepthSum.snapshot

    def counted(self: DepthSum) -> dict[str, np.ndarray]:
        calls["snapshot"] += 1
        return original(self)

    monkeypatch.setattr(DepthSum, "snapshot", counted)
    path = tmp_path / "run.mcap"
    config = _config(f"picky.empty_on={sorted(skipped)}", f"recorder.snapshot_interval={interval}")
    summary = Recorder(TinySource(16), config, path, stage_classes=TABLE).run_all()
    assert (summary.processed, summary.skipped) == (16 - len(skipped), len(skipped))
    with Recording.open(path) as rec:
        got = {
            m.frame: float(unpack_array(m.message.superpixel_to_segment)[0])
            for m in rec.messages(["/test/depthsum"])
        }
    truth = _truth(16, skipped)
    assert set(got) == set(truth)
    for f, value in truth.items():
        assert got[f] == pytest.approx(value, rel=1e-12)
    # far fewer snapshots than one per frame
    assert calls["snapshot"] <= 1 + 16 // (interval or restore_every) + 16 // restore_every


@pytest.mark.parametrize("in_flight", [2, 3])
def test_frames_in_flight_record_the_frame_by_frame_payloads(
    tmp_path: Path, in_flight: int
) -> None:
    """Frames overlapping in the pipeline, skipped frames among them (the frames behind a
    skipped one ran on state it changed) and snapshots taken while later frames run: every
    message but the timings is byte for byte the one-frame-at-a-time recording's."""

    def payloads(path: Path, *overrides: str) -> dict[str, list[tuple[int, bytes]]]:
        config = _config(
            "picky.empty_on=[3, 4, 9]",
            "recorder.snapshot_interval=2",
            "depthsum.delay_s=0.003",
            *overrides,
        )
        summary = Recorder(TinySource(12), config, path, stage_classes=TABLE).run_all()
        assert (summary.processed, summary.skipped) == (9, 3)
        out: dict[str, list[tuple[int, bytes]]] = {}
        with Recording.open(path) as rec:
            for m in rec.messages():
                if not m.topic.startswith("/timing/"):
                    out.setdefault(m.topic, []).append((m.frame, m.message.SerializeToString()))
        return out

    one = payloads(tmp_path / "one.mcap", "recorder.frames_in_flight=1")
    many = payloads(tmp_path / "many.mcap", f"recorder.frames_in_flight={in_flight}")
    assert one.keys() == many.keys() and "/snapshot/depthsum" in many
    for topic in one:
        assert sorted(one[topic]) == sorted(many[topic]), topic
