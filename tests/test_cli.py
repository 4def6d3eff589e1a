"""The command line as a user meets it: info, record, recover; bad input gives one line."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from inseg_log.recorder.writer import RecordingWriter
from inseg_log.replayer.reader import Recording

from conftest import run_cli
from stages_for_tests import TEST_TABLE, TinySource, make_config


def _assert_one_line_error(
    result: subprocess.CompletedProcess[str], code: int | None = None, match: str = ""
) -> None:
    assert result.returncode != 0
    if code is not None:
        assert result.returncode == code, result.stderr
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    assert match in lines[0], lines[0]


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from inseg_log.recorder.record import Recorder

    path = tmp_path_factory.mktemp("rec") / "small.mcap"
    Recorder(TinySource(4), make_config(), path, stage_classes=TEST_TABLE).run_all()
    return path


def test_info_text_and_json(small_recording: Path) -> None:
    result = run_cli("info", str(small_recording))
    assert result.returncode == 0, result.stderr
    assert "/camera/color" in result.stdout and "foxglove.RawImage" in result.stdout
    assert "median" in result.stdout
    data = json.loads(run_cli("info", str(small_recording), "--json").stdout)
    assert data["frames"] == 4
    assert data["stages"] == ["colormean", "depthsum", "combine"]
    assert data["channels"]["/camera/depth"]["messages"] == 4
    assert set(data["timing"]["depthsum"]) >= {"median_ms", "p90_ms"}
    assert data["manifest"]["versions"]["numpy"]


@pytest.mark.parametrize("kind", ["missing", "not_mcap", "truncated", "directory"])
def test_info_bad_input(kind: str, tmp_path: Path, small_recording: Path) -> None:
    path = tmp_path / "x.mcap"
    if kind == "not_mcap":
        path.write_text("hello")
    elif kind == "truncated":
        path.write_bytes(small_recording.read_bytes()[:5000])
    elif kind == "directory":
        path.mkdir()
    before = path.read_bytes() if path.is_file() else None
    _assert_one_line_error(run_cli("info", str(path)), code=2)
    if before is not None:
        assert path.read_bytes() == before  # never modified


@pytest.mark.parametrize(
    "override, field",
    [
        ("recorder.workers=abc", "recorder.workers"),
        ("recorder.nope=1", "recorder.nope"),
        ("camera.width=-5", "camera.width"),
        ("nosuchstage.x=1", "nosuchstage"),
    ],
)
def test_record_rejects_bad_overrides(override: str, field: str, tmp_path: Path) -> None:
    out = tmp_path / "o.mcap"
    result = run_cli("record", "synthetic:frames=2", "-o", str(out), "--set", override)
    _assert_one_line_error(result, code=2, match=field)
    assert not out.exists()


def test_record_bad_sources(tmp_path: Path) -> None:
    _assert_one_line_error(
        run_cli("record", "tum:/no/such/dir", "-o", str(tmp_path / "a.mcap")), code=2
    )
    _assert_one_line_error(
        run_cli("record", "kinect", "-o", str(tmp_path / "a.mcap")),
        code=2,
        match="unknown source kind",
    )
    _assert_one_line_error(
        run_cli("record", "synthetic:frames=0", "-o", str(tmp_path / "a.mcap")),
        code=2,
        match="frames",
    )
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"keep")
    _assert_one_line_error(
        run_cli("record", "synthetic:frames=1", "-o", str(existing)), code=2, match="--force"
    )
    assert existing.read_bytes() == b"keep"


def test_writer_flushes_within_the_interval(tmp_path: Path) -> None:
    """kill -9 loses at most the flush interval: data older than it is on disk."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    from inseg_log.camera import SOURCE_CHANNELS, frame_messages

    path = tmp_path / "w.mcap"
    writer = RecordingWriter(path, SOURCE_CHANNELS, flush_interval_s=0.05)
    frame = next(iter(TinySource(1)))
    for topic, msg in frame_messages(frame, "16UC1").items():
        writer.write(topic, 0, frame.timestamp_ns, msg)
    time.sleep(0.06)
    writer.end_frame()
    partial = tmp_path / "w.mcap.partial"
    n = 0
    # the file has no footer yet: reading stops with EndOfFile after the flushed chunk
    with open(partial, "rb") as f, contextlib.suppress(EndOfFile):
        for r in StreamReader(f).records:
            n += isinstance(r, Message)
    assert n == 5
    writer.finish()


def _start_live_recording(out: Path, checkpoint: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "inseg_log.cli",
            "record",
            "synthetic:frames=3000",
            "--paced",
            "-o",
            str(out),
            "--no-progress",
            "--set",
            "camera.width=160",
            "--set",
            "camera.height=120",
            "--set",
            f"unet.checkpoint={checkpoint}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_data(partial: Path, proc: subprocess.Popen[str], timeout: float = 240) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if partial.exists() and partial.stat().st_size > 50_000:
            return
        if proc.poll() is not None:
            raise AssertionError(proc.stderr.read() if proc.stderr else "recorder exited")
        time.sleep(0.1)
    raise AssertionError("recorder wrote nothing")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_finalizes_a_valid_file(sig: signal.Signals, tmp_path: Path,
                                       unet_checkpoint: str) -> None:
    out = tmp_path / "live.mcap"
    proc = _start_live_recording(out, unet_checkpoint)
    try:
        _wait_for_data(tmp_path / "live.mcap.partial", proc)
        time.sleep(1.0)
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    # Ctrl-C is how a live recording ends (0); SIGTERM reports 128 + 15 like a shell does
    assert proc.returncode == (143 if sig == signal.SIGTERM else 0), stderr
    assert "Traceback" not in stderr
    with Recording.open(out) as rec:
        assert rec.channels["/camera/color"].message_count >= 2
        assert rec.run_summary["interrupted"] == "True"
        assert len(rec.frames) == rec.channels["/pipeline/frame"].message_count


def test_sigkill_then_recover(tmp_path: Path, unet_checkpoint: str) -> None:
    out = tmp_path / "live.mcap"
    partial = tmp_path / "live.mcap.partial"
    proc = _start_live_recording(out, unet_checkpoint)
    try:
        _wait_for_data(partial, proc)
        time.sleep(2.0)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert not out.exists() and partial.exists()
    fixed = tmp_path / "fixed.mcap"
    size_before = partial.stat().st_size
    result = run_cli("recover", str(partial), "-o", str(fixed))
    assert result.returncode == 3, result.stdout + result.stderr  # lossy: never finished
    assert "lossy" in result.stdout
    assert partial.stat().st_size == size_before  # input untouched
    with Recording.open(fixed) as rec:
        n = rec.channels["/camera/color"].message_count
        assert n >= 10
        assert rec.manifest is not None  # written first, so it survives
        assert len(rec.frames) == n  # every raw frame that reached the disk
    again = run_cli("recover", str(fixed), "-o", str(tmp_path / "again.mcap"))
    assert again.returncode == 3 or again.returncode == 0


def test_recover_complete_file_is_lossless(tmp_path: Path, small_recording: Path) -> None:
    out = tmp_path / "copy.mcap"
    result = run_cli("recover", str(small_recording), "-o", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    with Recording.open(small_recording) as a, Recording.open(out) as b:
        assert [m.data for m in a.messages()] == [m.data for m in b.messages()]
