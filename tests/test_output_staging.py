"""An output's staging file (``X.partial``, where a recording is written before it is renamed)
never overwrites an input or a killed recording's frames (session 11 audit, findings 1-3)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import pytest

from inseg_log.errors import SameFileError
from inseg_log.recorder.record import Recorder
from inseg_log.recorder.recover import recover
from inseg_log.replayer.reader import Recording
from inseg_log.replayer.replay import replay

from stages_for_tests import ColorMean, Combine, DepthSum, TinySource

TABLE = (ColorMean, DepthSum, Combine)


def _config(*overrides: str) -> Any:
    from inseg_log.config import build_config, pipeline_config_model

    return build_config(overrides=overrides, model=pipeline_config_model(TABLE))


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _killed_recording(folder: Path, frames: int = 12) -> tuple[Path, int]:
    """``run.mcap.partial`` as ``kill -9`` leaves it (a finished recording cut short: no
    summary, the last frames lost), and the frames a recovery of it keeps (counted from a
    recovery into another name)."""
    whole = folder / "whole.mcap"
    Recorder(TinySource(frames), _config("recorder.chunk_size=2000"), whole,
             stage_classes=TABLE).run_all()  # fmt: skip
    partial = folder / "run.mcap.partial"
    data = whole.read_bytes()
    for share in (0.7, 0.5, 0.35):  # the first cut that loses frames (the tail is the index)
        partial.write_bytes(data[: int(len(data) * share)])
        kept = recover(partial, folder / "elsewhere.mcap", force=True).frames
        if kept < frames:
            break
    assert 0 < kept < frames  # a real loss of the tail, not an empty file
    return partial, kept


def test_recover_into_the_name_the_partial_was_for(tmp_path: Path) -> None:
    """The documented use, ``recover run.mcap.partial -o run.mcap``: it used to write through
    run.mcap.partial itself, truncating it, and left 0 frames."""
    partial, kept = _killed_recording(tmp_path)
    before = _sha(partial)
    report = recover(partial, tmp_path / "run.mcap")
    assert report.frames == kept
    with Recording.open(tmp_path / "run.mcap") as rec:
        assert rec.frames == list(range(kept))
    assert _sha(partial) == before  # the input is never written
    assert not list(tmp_path.glob(".run.mcap.*.tmp"))


def test_recover_leaves_another_recordings_partial_alone(tmp_path: Path) -> None:
    partial, _ = _killed_recording(tmp_path)
    before = _sha(partial)
    other = tmp_path / "other.mcap"
    Recorder(TinySource(3), _config(), other, stage_classes=TABLE).run_all()
    recover(other, tmp_path / "run.mcap")  # run.mcap.partial belongs to a killed run.mcap
    assert _sha(partial) == before


def test_replay_refuses_an_output_whose_partial_is_the_input(tmp_path: Path) -> None:
    recording = tmp_path / "run.mcap.partial"
    Recorder(TinySource(3), _config(), tmp_path / "a.mcap", stage_classes=TABLE).run_all()
    recording.write_bytes((tmp_path / "a.mcap").read_bytes())
    before = _sha(recording)
    with pytest.raises(SameFileError, match="written through"):
        replay(recording, tmp_path / "run.mcap", "combine", stage_classes=TABLE, force=True)
    assert _sha(recording) == before and not (tmp_path / "run.mcap").exists()


@pytest.mark.parametrize(
    "command",
    [
        ["replay", "{p}", "--from", "cluster", "-o", "{o}", "--force"],
        ["record", "mcap:{p}", "-o", "{o}", "--force", "--no-progress"],
    ],
)
def test_cli_refuses_an_input_named_like_the_outputs_partial(
    tmp_path: Path, cli, command: list[str]
) -> None:
    """``--force`` allows replacing the output, never the input: these truncated and then deleted
    their own input, blaming it as corrupt."""
    partial = tmp_path / "run.mcap.partial"
    partial.write_bytes(b"frames of a recording killed mid-way")
    args = [a.format(p=partial, o=tmp_path / "run.mcap") for a in command]
    result = cli(*args)
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().count("\n") == 0 and "Traceback" not in result.stderr
    assert "is the input" in result.stderr and "written through" in result.stderr
    assert partial.read_bytes() == b"frames of a recording killed mid-way"
    assert not (tmp_path / "run.mcap").exists()


def test_cli_recover_into_the_partials_own_name(tmp_path: Path, cli) -> None:
    partial, kept = _killed_recording(tmp_path)
    before = _sha(partial)
    result = cli("recover", str(partial), "-o", str(tmp_path / "run.mcap"))
    assert result.returncode in (0, 3), result.stderr  # 3: frames were lost, as they were
    assert f"{kept} frames" in result.stdout, result.stdout
    assert _sha(partial) == before


@pytest.mark.parametrize(
    "command, code, words",
    [
        (["train", "--rooms", "1", "--frames", "2", "-o", "{d}", "--force"], 2, "is a directory"),
        (["train", "--rooms", "1", "--frames", "2", "-o", "{f}/t.pt"], 1, "is not a directory"),
        (["bench-slam", "synthetic:seed=1", "--frames", "2", "--json", "{f}/j.json"], 1,
         "is not a directory"),
    ],
)  # fmt: skip
def test_an_output_that_cannot_be_written_is_refused_before_the_run(
    tmp_path: Path, cli, command: list[str], code: int, words: str
) -> None:
    """These used to run to the end (a whole training) and then fail with an internal error."""
    folder, file = tmp_path / "d", tmp_path / "f"
    folder.mkdir()
    file.write_text("mine")
    result = cli(*[a.format(d=folder, f=file) for a in command])
    assert result.returncode == code, result.stderr
    assert result.stderr.strip().count("\n") == 0 and words in result.stderr
    assert "internal error" not in result.stderr and "Traceback" not in result.stderr
    assert file.read_text() == "mine" and not any(folder.iterdir())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d", "f"]  # no resume file, nothing


@pytest.mark.parametrize(
    "command, first, second",
    [
        (["record", "synthetic:frames=2", "--no-progress", "-o", "{x}", "--rerun", "{x}"],
         "--output", "--rerun"),
        (["eval", "run.mcap", "--json", "{x}", "--markdown", "{x}"], "--json", "--markdown"),
    ],
)  # fmt: skip
def test_two_outputs_of_one_command_must_differ(
    tmp_path: Path, cli, command: list[str], first: str, second: str
) -> None:
    """`record -o X --rerun X` wrote the .rrd and then replaced it by the MCAP, silently."""
    target = tmp_path / "x.out"
    result = cli(*[a.format(x=target) for a in command])
    assert result.returncode == 2, result.stderr
    assert f"{first} and {second} are the same file" in result.stderr
    assert result.stderr.strip().count("\n") == 0 and not target.exists()


def test_devices_and_non_recording_outputs_are_not_refused(tmp_path: Path, cli) -> None:
    """Review of the checks above: /dev/null twice is not "the same file" to protect, and only a
    recording's --output is written through X.partial (export's --ply is not)."""
    result = cli("eval", str(tmp_path / "none.mcap"), "--json", "/dev/null", "--markdown",
                 "/dev/null")  # fmt: skip
    assert result.returncode == 2 and "same file" not in result.stderr, result.stderr
    partial = tmp_path / "x.mcap.partial"
    partial.write_bytes(b"not a recording")
    result = cli("export", str(partial), "--ply", str(tmp_path / "x.mcap"))
    assert result.returncode == 2 and "written through" not in result.stderr, result.stderr
    assert partial.read_bytes() == b"not a recording"
