"""Golden-recording regression tests: replaying a golden from any stage reproduces it exactly.

``pipeline.mcap`` holds 4 frames of ``synthetic:seed=7`` at 160x120 through STAGE_TABLE (with the
small seeded checkpoint ``unet_tiny.pt``); ``tiny.mcap`` the replay test table. After an intended
change of a stage's output: ``pytest tests/test_goldens.py --update-goldens``. Recreate them from
scratch with ``python tests/goldens/make_goldens.py`` (see docs/replay.md).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from inseg_log.replayer.pytest_plugin import update_golden
from inseg_log.replayer.replay import recording_payloads
from inseg_log.stages.table import STAGE_TABLE

from stages_for_tests import REPLAY_TABLE

GOLDENS = Path(__file__).resolve().parent / "goldens"
PIPELINE = GOLDENS / "pipeline.mcap"
#: The golden's config names the checkpoint relative to the repository root; pin it absolutely
#: so the tests pass from any working directory (the file, hence the outputs, are the same).
PIPELINE_OVERRIDES = (f"unet.checkpoint={GOLDENS / 'unet_tiny.pt'}",)


@pytest.mark.parametrize("stage", [cls.name for cls in REPLAY_TABLE])
def test_test_table_golden(golden_replay, stage: str) -> None:
    golden_replay("tiny", stage, stage_classes=REPLAY_TABLE)


def test_test_table_golden_from_a_frame(golden_replay) -> None:
    golden_replay("tiny", "depthsum", frames="3:", stage_classes=REPLAY_TABLE)


@pytest.mark.skipif(not PIPELINE.is_file(), reason="tests/goldens/pipeline.mcap not recorded")
@pytest.mark.parametrize("stage", [cls.name for cls in STAGE_TABLE])
def test_pipeline_golden(golden_replay, stage: str) -> None:
    golden_replay("pipeline", stage, overrides=PIPELINE_OVERRIDES)


def test_goldens_stay_small() -> None:
    total = sum(p.stat().st_size for p in GOLDENS.iterdir() if p.is_file())
    assert total <= 5 * 1024 * 1024


def test_update_golden_rewrites_payloads_with_current_code(tmp_path: Path) -> None:
    golden = tmp_path / "tiny.mcap"
    golden.write_bytes((GOLDENS / "tiny.mcap").read_bytes())
    before = recording_payloads(golden)
    update_golden(golden, REPLAY_TABLE, overrides=["accum.gain=3.0"])
    after = recording_payloads(golden)
    assert not golden.with_name("tiny.updating.mcap").exists()
    changed = {
        topic for (topic, frame), data in after.items() if before.get((topic, frame)) != data
    }
    assert changed == {"/test/accum", "/snapshot/accum"}
    assert after.keys() == before.keys()


@pytest.mark.skipif(not PIPELINE.is_file(), reason="tests/goldens/pipeline.mcap not recorded")
def test_update_keeps_the_recorded_checkpoint_path(tmp_path: Path, monkeypatch) -> None:
    """Updating with the absolute checkpoint override keeps the golden's repository-relative
    path in its manifest (an absolute one would make a clone refuse the golden)."""
    from inseg_log.replayer.reader import Recording

    monkeypatch.chdir(GOLDENS.parents[1])  # the recorded path is relative to the repository
    golden = tmp_path / "pipeline.mcap"
    golden.write_bytes(PIPELINE.read_bytes())
    with Recording.open(PIPELINE) as rec:
        recorded = rec.manifest.config["unet"]["checkpoint"]
    assert not Path(recorded).is_absolute()
    update_golden(golden, STAGE_TABLE, overrides=PIPELINE_OVERRIDES)
    with Recording.open(golden) as rec:
        assert rec.manifest.config["unet"]["checkpoint"] == recorded
    assert recording_payloads(golden) == recording_payloads(PIPELINE)


@pytest.mark.skipif(not PIPELINE.is_file(), reason="tests/goldens/pipeline.mcap not recorded")
def test_replay_says_when_the_network_is_not_the_recorded_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The golden was recorded in fp32: replaying its network at int8 is reported (one stderr
    line per changed fact), replaying it as recorded reports no runtime change."""
    from inseg_log import cli
    from inseg_log.replayer.replay import replay

    as_recorded = replay(PIPELINE, tmp_path / "a.mcap", "unet", overrides=PIPELINE_OVERRIDES)
    assert not [c for c in as_recorded.changed if "int8" in c]
    args = ["replay", str(PIPELINE), "--from", "unet", "-o", str(tmp_path / "b.mcap"),
            *(f"--set={o}" for o in (*PIPELINE_OVERRIDES, "unet.precision=int8"))]  # fmt: skip
    assert cli.main(args) == 0
    err = capsys.readouterr().err
    notes = [line for line in err.splitlines() if line.startswith("inseg-log replay: note:")]
    assert len(notes) == 1 and "unet_runtime" in notes[0] and notes[0].endswith(
        "int8 (its outputs will differ)"
    )
