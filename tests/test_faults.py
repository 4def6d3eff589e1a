"""Fault injection for the recorder: nothing recorded is lost, nothing fails silently.

Faults: a stage that cannot process a frame (skipped, never fatal), a stage that crashes, a source
that cannot be read mid-sequence, a disk that fills up (ENOSPC injected into the writer's file).
Ground truth is the tiny source itself (``TinySource``), never the recorder's own output.
"""

from __future__ import annotations

import errno
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict

from inseg_log.arrays import header, pack_array, unpack_array
from inseg_log.camera import COLOR, DEPTH
from inseg_log.errors import OutputExistsError, RecordFailedError
from inseg_log.recorder import writer as writer_module
from inseg_log.recorder.record import Recorder
from inseg_log.recorder.recover import recover
from inseg_log.replayer.reader import Recording
from inseg_log.schemas.inseg.v1.geometry_pb2 import Superpixels
from inseg_log.stage import Channel, FrameContext, Stage

from stages_for_tests import ColorMean, Combine, DepthSum, TinySource


class PickyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    empty_on: list[int] = []  # frames it "cannot process" (ValueError, like GOOD with 0 segments)
    crash_on: list[int] = []  # frames it crashes on (RuntimeError: a bug, fatal)


class Picky(Stage):
    """Reads DepthSum's running total (so a stateful stage ran before it fails)."""

    name = "picky"
    config_model = PickyConfig
    inputs = ("/test/depthsum",)
    outputs = (Channel("/test/picky", Superpixels),)

    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        if frame.index in self.config.empty_on:
            raise ValueError("n_labels must be >= 1, got 0")
        if frame.index in self.config.crash_on:
            raise RuntimeError("kernel exploded")
        total = unpack_array(inputs["/test/depthsum"].superpixel_to_segment)
        return {
            "/test/picky": Superpixels(
                header=header(frame.index, frame.stamp_ns), mean_lab=pack_array(total)
            )
        }


class BadClose(Picky):
    """Picky whose ``close`` fails too: a second error while cleaning up after the first."""

    def close(self) -> None:
        raise OSError(5, "Input/output error while releasing the device")


TABLE = (ColorMean, DepthSum, Picky, Combine)


def _config(*overrides: str) -> Any:
    from inseg_log.config import build_config, pipeline_config_model

    return build_config(overrides=overrides, model=pipeline_config_model(TABLE))


def _recorder(path: Path, source: Any = None, *overrides: str) -> Recorder:
    return Recorder(source or TinySource(6), _config(*overrides), path, stage_classes=TABLE)


def _statuses(path: Path) -> dict[int, tuple[bool, str]]:
    with Recording.open(path) as rec:
        return {
            m.frame: (m.message.processed, m.message.skip_reason)
            for m in rec.messages(["/pipeline/frame"])
        }


def _depth_sums(frames: list[int]) -> dict[int, float]:
    """Ground truth: DepthSum's running total over ``frames`` of TinySource(6), from the depth
    as it travels on the wire (16UC1 millimetres)."""
    from inseg_log.camera import decode_depth, frame_messages

    depth = {f.index: decode_depth(frame_messages(f, "16UC1")[DEPTH]) for f in TinySource(6)}
    total, out = 0.0, {}
    for f in frames:
        total += float(depth[f].sum(dtype=np.float64))
        out[f] = total
    return out


def test_a_frame_a_stage_cannot_process_is_skipped_and_state_rolled_back(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    summary = _recorder(path, None, "picky.empty_on=[2]").run_all()
    assert (summary.frames, summary.processed, summary.skipped) == (6, 5, 1)
    status = _statuses(path)
    assert status[2] == (False, "stage picky: n_labels must be >= 1, got 0")
    assert all(status[f][0] for f in (0, 1, 3, 4, 5))
    truth = _depth_sums([0, 1, 3, 4, 5])  # frame 2 never happened for the stateful stage
    with Recording.open(path) as rec:
        got = {
            m.frame: float(unpack_array(m.message.superpixel_to_segment)[0])
            for m in rec.messages(["/test/depthsum"])
        }
        assert rec.frames == list(range(6))  # the raw frame is kept
    assert set(got) == {0, 1, 3, 4, 5}
    for f, value in truth.items():
        assert got[f] == pytest.approx(value, rel=1e-9)


def test_a_crashing_stage_keeps_every_frame_before_it(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with pytest.raises(RecordFailedError) as info:
        _recorder(path, None, "picky.crash_on=[3]").run_all()
    message = str(info.value)
    assert "\n" not in message and "kernel exploded" in message and str(path) in message
    assert info.value.exit_code == 1
    assert not (tmp_path / "run.mcap.partial").exists()
    status = _statuses(path)
    assert [f for f, (ok, _) in status.items() if ok] == [0, 1, 2]
    assert status[3] == (False, "failed: RuntimeError: kernel exploded")
    with Recording.open(path) as rec:
        assert rec.run_summary["failed"] == "RuntimeError: kernel exploded"


class BrokenSource(TinySource):
    """TinySource whose frame ``bad`` raises ``error(bad)``; by default it cannot be read (like an
    unreadable colour file)."""

    def __init__(self, bad: int, frames: int = 6, error: Any = None) -> None:
        super().__init__(frames)
        self.bad = bad
        self.error = error or (
            lambda i: PermissionError(errno.EACCES, "Permission denied", f"frame-{i}.png")
        )

    def __iter__(self):
        for frame in super().__iter__():
            if frame.index == self.bad:
                raise self.error(self.bad)
            yield frame


def test_an_unreadable_source_frame_keeps_the_frames_before_it(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with pytest.raises(RecordFailedError) as info:
        _recorder(path, BrokenSource(bad=4)).run_all()
    assert "frame-4.png: Permission denied" in str(info.value)
    truth = [f.color for f in TinySource(4)]
    with Recording.open(path) as rec:
        assert rec.frames == [0, 1, 2, 3]
        assert rec.processed_frames() == [0, 1, 2, 3]
        from inseg_log.arrays import unpack_image

        for m in rec.messages([COLOR]):
            np.testing.assert_array_equal(unpack_image(m.message), truth[m.frame])


def _misfit(frame: int) -> Exception:
    """Bad input in a frame (a resized colour image, a broken pose), as a source reports it."""
    from inseg_log.sources.errors import SourceError

    return SourceError(f"seq frame {frame}: color is 80x60, expected 32x24")


def test_bad_input_in_mid_sequence_is_bad_input(tmp_path: Path) -> None:
    """Exit 2 without a class-name prefix, as the same error at the first frame gives."""
    path = tmp_path / "run.mcap"
    with pytest.raises(RecordFailedError) as info:
        _recorder(path, BrokenSource(bad=3, error=_misfit)).run_all()
    assert info.value.exit_code == 2
    assert str(info.value).startswith("seq frame 3: color is 80x60, expected 32x24; recording")
    with Recording.open(path) as rec:
        assert rec.frames == [0, 1, 2]


@pytest.mark.parametrize("existing", [False, True])
def test_a_source_failing_at_its_first_frame_writes_nothing(tmp_path: Path, existing: bool) -> None:
    path = tmp_path / "run.mcap"
    if existing:
        path.write_bytes(b"an earlier recording")
    with pytest.raises(RecordFailedError) as info:
        Recorder(BrokenSource(bad=0), _config(), path, stage_classes=TABLE, force=True).run_all()
    message = str(info.value)
    assert "frame-0.png: Permission denied" in message and "nothing written" in message
    assert ("is unchanged" in message) == existing and "\n" not in message
    assert not (tmp_path / "run.mcap.partial").exists()
    if existing:  # --force replaces a file with a new recording, never with nothing
        assert path.read_bytes() == b"an earlier recording"
    else:
        assert not path.exists()


def test_an_unfinished_recording_is_not_overwritten_without_force(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    partial = tmp_path / "run.mcap.partial"
    partial.write_bytes(b"frames of a recording killed mid-way")
    with pytest.raises(OutputExistsError) as info:
        _recorder(path).run_all()
    message = str(info.value)
    assert str(partial) in message and "recover" in message and "\n" not in message
    assert partial.read_bytes() == b"frames of a recording killed mid-way" and not path.exists()
    Recorder(TinySource(6), _config(), path, stage_classes=TABLE, force=True).run_all()
    assert path.exists() and not partial.exists()


class _FillingFile:
    """A file that accepts ``room`` bytes, then fails every write with ENOSPC (a full disk)."""

    def __init__(self, f: Any, room: int) -> None:
        self._f, self.room = f, room

    def write(self, data: bytes) -> int:
        if len(data) > self.room:
            self._f.write(bytes(data[: self.room]))  # a partial write, as a real disk does
            self.room = 0
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= len(data)
        return self._f.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)


@pytest.fixture
def small_disk(monkeypatch: pytest.MonkeyPatch):
    """Make the recorder's output file hold at most ``room`` bytes."""
    real = writer_module.open_output

    def install(room: int) -> None:
        monkeypatch.setattr(writer_module, "open_output", lambda p: _FillingFile(real(p), room))

    return install


def test_a_full_disk_keeps_a_recoverable_partial(tmp_path: Path, small_disk) -> None:
    path = tmp_path / "run.mcap"
    small_disk(60_000)  # a few flushed chunks fit, the rest does not
    source = TinySource(40)
    with pytest.raises(RecordFailedError) as info:
        Recorder(
            source, _config("recorder.chunk_size=4000"), path, stage_classes=TABLE
        ).run_all()
    partial = tmp_path / "run.mcap.partial"
    message = str(info.value)
    assert "No space left on device" in message and str(partial) in message
    assert "inseg-log recover" in message and "\n" not in message
    assert partial.exists() and not path.exists()
    report = recover(partial, tmp_path / "fixed.mcap")
    assert not report.complete and report.frames >= 2
    truth = {f.index: f.color for f in source}
    from inseg_log.arrays import unpack_image

    with Recording.open(tmp_path / "fixed.mcap") as rec:
        assert rec.frames == list(range(len(rec.frames)))  # a prefix, no hole
        for m in rec.messages([COLOR]):
            np.testing.assert_array_equal(unpack_image(m.message), truth[m.frame])


def test_record_cli_reports_the_kept_file_in_one_line(tmp_path: Path, cli) -> None:
    out = tmp_path / "run.mcap"
    bad = tmp_path / "ro"
    bad.mkdir()
    result = cli("record", "synthetic:frames=2", "-o", str(bad), "--no-progress")
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().count("\n") == 0 and "directory" in result.stderr
    assert "Traceback" not in result.stderr
    assert not out.exists()


def test_a_disk_that_fills_while_finishing_keeps_the_partial(tmp_path: Path, small_disk) -> None:
    full = tmp_path / "full.mcap"
    _recorder(full, TinySource(6), "recorder.chunk_size=4000").run_all()
    size = full.stat().st_size
    small_disk(size - 40)  # everything but the end of the summary section fits
    path = tmp_path / "run.mcap"
    with pytest.raises(RecordFailedError) as info:
        _recorder(path, TinySource(6), "recorder.chunk_size=4000").run_all()
    assert "No space left on device" in str(info.value) and "run.mcap.partial" in str(info.value)
    assert not path.exists() and (tmp_path / "run.mcap.partial").exists()
    report = recover(tmp_path / "run.mcap.partial", tmp_path / "fixed.mcap")
    with Recording.open(tmp_path / "fixed.mcap") as rec:
        assert rec.frames == list(range(len(rec.frames))) and report.frames == len(rec.frames)


class NanPoseSource(TinySource):
    """TinySource whose frame 3 has a NaN ground-truth pose."""

    def __iter__(self):
        for frame in super().__iter__():
            if frame.index == 3:
                frame.gt_pose[:] = np.nan
            yield frame


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy on the NaN pose
def test_a_nan_pose_in_the_source_keeps_the_frames_before_it(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with pytest.raises(RecordFailedError) as info:
        _recorder(path, NanPoseSource(6)).run_all()
    assert "source frame 3 cannot be recorded" in str(info.value)
    assert info.value.exit_code == 2  # bad input
    with Recording.open(path) as rec:
        assert rec.frames == [0, 1, 2] and rec.processed_frames() == [0, 1, 2]


def test_an_error_while_cleaning_up_does_not_hide_the_first(tmp_path: Path) -> None:
    from inseg_log.config import build_config, pipeline_config_model

    table = (ColorMean, DepthSum, BadClose, Combine)
    config = build_config(
        overrides=["picky.crash_on=[2]"], model=pipeline_config_model(table)
    )
    path = tmp_path / "run.mcap"
    with pytest.raises(RecordFailedError) as info:
        Recorder(TinySource(5), config, path, stage_classes=table).run_all()
    assert "kernel exploded" in str(info.value) and "Input/output" not in str(info.value)
    with Recording.open(path) as rec:
        assert rec.processed_frames() == [0, 1]
