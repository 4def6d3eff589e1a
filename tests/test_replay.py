"""Replay: from every stage and from any frame it reproduces the original bit for bit; changed
parameters change only what they should; bad input fails with one line and leaves files alone."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from recording_edits import drop_field, rewrite

from inseg_log import cli
from inseg_log.errors import ConfigError, OutputExistsError, RecordingError, SchemaMismatchError
from inseg_log.recorder.record import Recorder
from inseg_log.replayer.diff import DiffOptions, diff_recordings
from inseg_log.replayer.reader import Recording
from inseg_log.replayer.replay import FrameRange, plan_replay, recording_payloads, replay
from inseg_log.sources.live import PacedSource
from inseg_log.stages import table as stage_table

from stages_for_tests import (
    BAD_REPLAY_TABLE,
    REPLAY_TABLE,
    TEST_TABLE,
    TinySource,
    make_replay_config,
)

FRAMES = 8
SNAPSHOT_INTERVAL = 3  # snapshots after the 3rd and 6th processed frames: frames 2 and 5
NAMES = [cls.name for cls in REPLAY_TABLE]


def _record(path: Path, frames: int = FRAMES, overrides=(), table=REPLAY_TABLE, **kw) -> Path:
    config = make_replay_config((f"recorder.snapshot_interval={SNAPSHOT_INTERVAL}", *overrides))
    if table is not REPLAY_TABLE:
        from inseg_log.config import build_config, pipeline_config_model

        config = build_config(
            base=config.model_dump(include={"recorder"}), model=pipeline_config_model(table)
        )
    source = kw.pop("source", None) or TinySource(frames)
    Recorder(source, config, path, stage_classes=table, command="test", **kw).run_all()
    return path


@pytest.fixture(scope="module")
def original(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _record(tmp_path_factory.mktemp("orig") / "run.mcap")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _frames_at_least(payloads: dict, first: int, stop: int | None = None) -> dict:
    return {k: v for k, v in payloads.items() if k[1] >= first and (stop is None or k[1] < stop)}


@pytest.mark.parametrize("stage", NAMES)
def test_replay_from_each_stage_reproduces_every_payload(
    original: Path, tmp_path: Path, stage: str
) -> None:
    before = _sha(original)
    out = tmp_path / "replay.mcap"
    summary = replay(original, out, stage, stage_classes=REPLAY_TABLE, command="test replay")
    assert summary.frames_replayed == FRAMES
    assert recording_payloads(out) == recording_payloads(original)
    assert diff_recordings(out, original, stage_classes=REPLAY_TABLE).equal
    assert _sha(original) == before
    with Recording.open(out) as rec, Recording.open(original) as orig:
        manifest = rec.manifest
        assert manifest is not None and manifest.replay is not None
        assert manifest.replay.from_stage == stage
        assert manifest.replay.input_manifest_sha256 == orig.manifest.sha256()
        assert manifest.config == orig.manifest.config
        assert rec.stages == NAMES
        assert rec.processed_frames() == list(range(FRAMES))
        # the replayed stages' timing is new, the others' copied byte for byte
        first = NAMES.index(stage)
        timing = {
            name: [m.data for m in r.messages([f"/timing/{name}"])]
            for r in (rec, orig)
            for name in NAMES
        }
        assert set(timing) == set(NAMES)
        for name in NAMES[:first]:
            if name not in summary.plan.stages:
                new = [m.data for m in rec.messages([f"/timing/{name}"])]
                assert new == [m.data for m in orig.messages([f"/timing/{name}"])]


def test_plan_recomputes_never_recorded_input_and_feeds_recorded_ones() -> None:
    recorded = [
        "/camera/color", "/camera/depth", "/test/colormean", "/test/depthsum",
        "/test/combine", "/test/scalemax",
    ]  # fmt: skip
    plan = plan_replay(REPLAY_TABLE, "accum", recorded)
    assert plan.stages == ("scale", "accum") and plan.recomputed == ("scale",)
    assert set(plan.fed) == {"/camera/color", "/test/combine"}
    assert "/test/scalemax" not in plan.copied and "/test/combine" in plan.copied
    full = plan_replay(REPLAY_TABLE, "colormean", recorded)
    assert full.stages == tuple(NAMES) and set(full.fed) == {"/camera/color", "/camera/depth"}


@pytest.mark.parametrize(
    ("start", "restored", "rolled"),
    [(7, 5, 1), (6, 5, 0), (5, 2, 2), (2, None, 2), (1, None, 1)],
)
def test_replay_from_frame_restores_snapshot_and_equals_uninterrupted_run(
    original: Path, tmp_path: Path, start: int, restored: int | None, rolled: int
) -> None:
    out = tmp_path / "part.mcap"
    summary = replay(original, out, "depthsum", frames=f"{start}:", stage_classes=REPLAY_TABLE)
    assert summary.restored == {"depthsum": restored, "accum": restored}
    assert summary.frames_rolled == rolled
    assert recording_payloads(out) == _frames_at_least(recording_payloads(original), start)
    with Recording.open(out) as rec:
        assert rec.manifest.replay.frames == list(range(start, FRAMES))


def test_bounded_frame_range_writes_only_those_frames(original: Path, tmp_path: Path) -> None:
    out = tmp_path / "mid.mcap"
    replay(original, out, "combine", frames=FrameRange(3, 6), stage_classes=REPLAY_TABLE)
    assert recording_payloads(out) == _frames_at_least(recording_payloads(original), 3, 6)
    with Recording.open(out) as rec:
        assert rec.frames == [3, 4, 5]


def test_restored_state_is_used_not_recomputed(original: Path, tmp_path: Path) -> None:
    """Corrupting the snapshot changes the replay: the state really comes from it."""
    import numpy as np

    from inseg_log.arrays import pack_array
    from inseg_log.schemas.inseg.v1.pipeline_pb2 import StateSnapshot

    def bump(topic: str, frame: int, data: bytes) -> bytes:
        if topic != "/snapshot/depthsum" or frame != 5:
            return data
        snap = StateSnapshot.FromString(data)
        snap.arrays[0].array.CopyFrom(pack_array(np.array([1.0e6])))
        return snap.SerializeToString()

    edited = rewrite(original, tmp_path / "edited.mcap", payload=bump)
    out = tmp_path / "out.mcap"
    replay(edited, out, "depthsum", frames="7:", stage_classes=REPLAY_TABLE)
    options = DiffOptions(frames=FrameRange(7, None))
    report = diff_recordings(out, original, options, stage_classes=REPLAY_TABLE)
    assert report.first is not None and report.first.channel == "/test/depthsum"
    assert report.first.frame == 7


def test_changed_parameter_diverges_at_that_stage_only(original: Path, tmp_path: Path) -> None:
    out = tmp_path / "gain.mcap"
    replay(original, out, "depthsum", overrides=["accum.gain=2.0"], stage_classes=REPLAY_TABLE)
    report = diff_recordings(out, original, stage_classes=REPLAY_TABLE)
    assert report.first is not None
    assert (report.first.frame, report.first.stage) == (0, "accum")
    assert report.first.channel == "/test/accum"
    differing = {s.stage for s in report.stages if s.frames_differing}
    assert differing == {"accum"}
    with Recording.open(out) as rec:
        assert rec.manifest.config["accum"]["gain"] == 2.0
        assert rec.manifest.replay.overrides == ["accum.gain=2.0"]


def test_optional_channel_enabled_by_override(original: Path, tmp_path: Path) -> None:
    out = tmp_path / "debug.mcap"
    replay(
        original, out, "accum", overrides=["accum.debug_accum_raw=true"], stage_classes=REPLAY_TABLE
    )
    with Recording.open(out) as rec:
        assert rec.channels["/test/accum_raw"].message_count == FRAMES


def test_replay_of_live_recording_processes_only_processed_frames(tmp_path: Path) -> None:
    path = _record(
        tmp_path / "live.mcap",
        source=PacedSource(TinySource(16), speed=1.0),
        live=True,
        overrides=("depthsum.delay_s=0.08", "recorder.concurrent=false"),
    )
    out = tmp_path / "replayed.mcap"
    summary = replay(
        path, out, "colormean", overrides=["depthsum.delay_s=0"], stage_classes=REPLAY_TABLE
    )
    with Recording.open(path) as rec:
        processed = rec.processed_frames()
    assert 0 < len(processed) < 16 and summary.frames_replayed == len(processed)
    assert recording_payloads(out) == recording_payloads(path)


# -- bad input ----------------------------------------------------------------------------------


@pytest.fixture
def cli_on_replay_table(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]):
    """Run ``inseg-log ARGS`` in-process on REPLAY_TABLE; returns (exit code, stdout, stderr)."""
    monkeypatch.setattr(stage_table, "STAGE_TABLE", REPLAY_TABLE)

    def run(*args: str) -> tuple[int, str, str]:
        code = cli.main([str(a) for a in args])
        out, err = capsys.readouterr()
        return code, out, err

    return run


def _one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err


def test_cli_replay_and_diff_roundtrip(original: Path, tmp_path: Path, cli_on_replay_table) -> None:
    out = tmp_path / "cli.mcap"
    code, stdout, _ = cli_on_replay_table("replay", original, "--from", "accum", "-o", out)
    assert code == 0 and "recomputed scale" in stdout
    code, stdout, _ = cli_on_replay_table("diff", out, original)
    assert code == 0 and "equal within tolerance" in stdout


def test_unknown_stage_lists_known_ones(original: Path, tmp_path: Path, cli_on_replay_table):
    code, _, err = cli_on_replay_table("replay", original, "--from", "nope", "-o", tmp_path / "o")
    _one_line_error(code, err, "unknown stage 'nope'", "colormean, depthsum, combine")


def test_missing_channels_name_their_producer(tmp_path: Path, cli_on_replay_table) -> None:
    partial = _record(tmp_path / "partial.mcap", frames=3, table=TEST_TABLE[:2])
    code, _, err = cli_on_replay_table("replay", partial, "--from", "scale", "-o", tmp_path / "o")
    _one_line_error(code, err, "/test/combine (from stage combine, needed by accum)")
    with pytest.raises(RecordingError, match="lacks channels"):
        plan_replay(REPLAY_TABLE, "accum", ["/camera/color"])


def test_schema_mismatch_names_type_and_difference(
    original: Path, tmp_path: Path, cli_on_replay_table
):
    old = rewrite(original, tmp_path / "old.mcap", schema=drop_field("inseg.v1.Superpixels"))
    code, _, err = cli_on_replay_table("replay", old, "--from", "combine", "-o", tmp_path / "o")
    _one_line_error(code, err, "inseg.v1.Superpixels", "lacks field(s)")
    with pytest.raises(SchemaMismatchError):
        replay(old, tmp_path / "o2.mcap", "combine", stage_classes=REPLAY_TABLE)


def test_stateful_never_recorded_producer_is_refused(original: Path, tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="stateful stage scale; replay from scale"):
        replay(original, tmp_path / "o.mcap", "accum", stage_classes=BAD_REPLAY_TABLE)


@pytest.mark.parametrize(
    ("frames", "needle"),
    [("50:60", "out of range"), ("5", "expected A:B"), ("4:2", "empty"), ("a:b", "integers")],
)
def test_bad_frame_ranges(original: Path, tmp_path: Path, cli_on_replay_table, frames, needle):
    out = tmp_path / "o.mcap"
    code, _, err = cli_on_replay_table(
        "replay", original, "--from", "combine", "--frames", frames, "-o", out
    )
    _one_line_error(code, err, needle)
    assert not out.exists()


def test_bad_override_is_one_line(original: Path, tmp_path: Path, cli_on_replay_table) -> None:
    out = tmp_path / "o.mcap"
    code, _, err = cli_on_replay_table(
        "replay", original, "--from", "accum", "--set", "accum.nope=1", "-o", out
    )
    _one_line_error(code, err, "accum.nope")


def test_never_overwrites_without_force_nor_the_input(
    original: Path, tmp_path: Path, cli_on_replay_table
) -> None:
    before = _sha(original)
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"precious")
    code, _, err = cli_on_replay_table("replay", original, "--from", "accum", "-o", existing)
    _one_line_error(code, err, "--force")
    assert existing.read_bytes() == b"precious"
    code, _, err = cli_on_replay_table(
        "replay", original, "--from", "accum", "-o", original, "--force"
    )
    _one_line_error(code, err, "must not be the input")
    assert _sha(original) == before
    code, _, _ = cli_on_replay_table(
        "replay", original, "--from", "accum", "-o", existing, "--force"
    )
    assert code == 0 and existing.read_bytes()[:5] == b"\x89MCAP"
    with pytest.raises(OutputExistsError):
        replay(original, existing, "accum", stage_classes=REPLAY_TABLE)
    assert _sha(original) == before


def test_config_errors_are_config_errors(original: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="known stages"):
        replay(original, tmp_path / "o.mcap", "slic", stage_classes=REPLAY_TABLE)


def test_replay_depth_keeps_the_workers_busy_only_when_there_are_workers() -> None:
    from inseg_log.config import build_config
    from inseg_log.replayer.replay import REPLAY_MIN_IN_FLIGHT, replay_depth

    assert replay_depth(build_config()) == max(REPLAY_MIN_IN_FLIGHT, 2)
    assert replay_depth(build_config(overrides=["recorder.frames_in_flight=6"])) == 6
    assert replay_depth(build_config(overrides=["recorder.workers=5"])) == 5
    for sequential in (["recorder.concurrent=false"], ["recorder.workers=1"]):
        assert replay_depth(build_config(overrides=sequential)) == 2  # frames_in_flight
