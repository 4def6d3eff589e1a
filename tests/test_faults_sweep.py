"""Defects a bad-input sweep of every command found (session 9), each now one line, the right
exit code, no traceback and no file changed: outputs over inputs given as lists or checkpoints,
damaged MCAP sources, source and config errors in the benchmarks, bad numbers, a diverged
checkpoint, an estimate taken for ground truth."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch

from conftest import run_cli

TINY_TRAIN = ("--rooms", "1", "--frames", "2", "--epochs", "1", "--set", "steps_per_epoch=1",
              "--set", "batch_size=1", "--set", "width=64", "--set", "height=48")  # fmt: skip


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _one_line(result, code: int, *words: str) -> str:
    assert result.returncode == code, (result.returncode, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr and "internal error" not in result.stderr
    errors = [line for line in result.stderr.strip().splitlines() if "error:" in line]
    assert len(errors) == 1, result.stderr
    for word in words:
        assert word in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module")
def damaged(tmp_path_factory: pytest.TempPathFactory, demo_recording: Path) -> Path:
    """The demo recording with one byte flipped inside a chunk that holds /camera/color."""
    from mcap.reader import make_reader

    with demo_recording.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    color = next(cid for cid, ch in summary.channels.items() if ch.topic == "/camera/color")
    chunk = next(c for c in summary.chunk_indexes if color in c.message_index_offsets)
    data = bytearray(demo_recording.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    path = tmp_path_factory.mktemp("damaged") / "flipped.mcap"
    path.write_bytes(bytes(data))
    return path


def test_a_damaged_chunk_of_an_mcap_source_is_an_error_not_data(damaged: Path, tmp_path: Path):
    out = tmp_path / "x.mcap"
    result = run_cli("record", f"mcap:{damaged}", "-o", str(out), "--no-progress")
    _one_line(result, 2, "not a readable MCAP file", str(damaged.name))  # CRC or zstd damage
    result = run_cli("bench", f"mcap:{damaged}", "--frames", "2", "--warmup", "0",
                     "--no-replay", "--no-unrecorded")  # fmt: skip
    _one_line(result, 2, str(damaged.name))  # a SourceError in bench: not an internal error


def test_bench_slam_json_over_its_input_recording_is_refused(demo_recording: Path, tmp_path):
    copy = tmp_path / "run.mcap"
    copy.write_bytes(demo_recording.read_bytes())
    before = _sha(copy)
    result = run_cli("bench-slam", f"mcap:{copy}", "--frames", "2", "--no-open3d",
                     "--width", "64", "--height", "48", "--json", str(copy))  # fmt: skip
    _one_line(result, 2, "is the input")
    assert _sha(copy) == before


def test_train_output_over_its_init_checkpoint_is_refused_even_with_force(tmp_path: Path,
                                                                          unet_checkpoint: str):
    init = tmp_path / "init.pt"
    init.write_bytes(Path(unet_checkpoint).read_bytes())
    before = _sha(init)
    result = run_cli("train", *TINY_TRAIN, "--init", str(init), "-o", str(init), "--force")
    _one_line(result, 2, "is the input")
    assert _sha(init) == before


@pytest.mark.parametrize("speed", ["0", "-1", "nan"])
def test_record_paced_speed_must_be_positive(speed: str, tmp_path: Path):
    out = tmp_path / "x.mcap"
    result = run_cli("record", "synthetic:seed=1000,frames=1", "-o", str(out), "--no-progress",
                     "--paced", "--speed", speed)  # fmt: skip
    _one_line(result, 2, "--speed")
    assert not out.exists()


def test_train_config_errors_are_one_line(tmp_path: Path):
    out = tmp_path / "t.pt"
    _one_line(run_cli("train", "--rooms", "1", "--frames", "0", "-o", str(out)), 2, "frames")
    _one_line(run_cli("train", *TINY_TRAIN, "--set", "lr=inf", "-o", str(out)), 2, "lr", "finite")
    assert not out.exists()


def test_a_checkpoint_with_non_finite_weights_is_refused(tmp_path: Path, unet_checkpoint: str):
    from inseg_log.algorithms.unet import load_checkpoint

    checkpoint = torch.load(unet_checkpoint, map_location="cpu", weights_only=True)
    name = next(k for k, v in checkpoint["model_state"].items() if v.is_floating_point())
    checkpoint["model_state"][name] = torch.full_like(checkpoint["model_state"][name], torch.nan)
    path = tmp_path / "diverged.pt"
    torch.save(checkpoint, path)
    with pytest.raises(ValueError, match="non-finite weights"):
        load_checkpoint(path)
    out = tmp_path / "x.mcap"
    result = run_cli("record", "synthetic:seed=1000,frames=1", "-o", str(out), "--no-progress",
                     "--set", f"unet.checkpoint={path}")  # fmt: skip
    _one_line(result, 2, "non-finite weights")
    assert not out.exists()


def test_an_estimate_is_never_taken_for_ground_truth(demo_recording: Path, tmp_path: Path):
    """A recording's /slam/pose is the old run's estimate: without /gt/pose the source has no
    ground-truth pose (unless asked for by name), so bench-slam cannot score against it."""
    from inseg_log.replayer.reader import Recording
    from inseg_log.sources.mcap_input import open_mcap_source

    stripped = tmp_path / "nogt.mcap"
    result = run_cli("replay", str(demo_recording), "--from", "cluster", "-o", str(stripped))
    assert result.returncode == 0, result.stderr
    _drop_topic(stripped, "/gt/pose")
    with Recording.open(stripped) as rec:
        assert "/slam/pose" in rec.channels and "/gt/pose" not in rec.channels
    source = open_mcap_source(stripped, 320, 240)
    assert source.pose_topic is None
    result = run_cli("bench-slam", f"mcap:{stripped}", "--frames", "2", "--no-open3d")
    _one_line(result, 2, "ground-truth pose")


def _drop_topic(path: Path, topic: str) -> None:
    """Rewrite ``path`` without ``topic``."""
    _rewrite(path, path, drop=topic)


def _rewrite(
    path: Path,
    out: Path,
    drop: str = "",
    swap: dict[str, str] | None = None,
    metadata: bool = True,
) -> None:
    """Copy ``path`` to ``out`` with a plain mcap writer (schemas, channels and, unless told
    otherwise, metadata kept), without the topic ``drop`` and with the topics of ``swap``
    registered under another of the file's schemas (by name), as a careless tool would."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    swap = swap or {}
    with path.open("rb") as stream:
        reader = make_reader(stream)
        header = reader.get_header()
        by_name = {s.name: s for s in reader.get_summary().schemas.values()}
        kept = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()] if metadata else []
        records = [(by_name[swap[c.topic]] if c.topic in swap else s, c, m)
                   for s, c, m in reader.iter_messages() if c.topic != drop]  # fmt: skip
    with out.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile=header.profile, library=header.library)
        for name, values in kept:
            writer.add_metadata(name, values)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in records:
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding,
                                                            schema.data)  # fmt: skip
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            writer.add_message(channels[channel.id], message.log_time, message.data,
                               message.publish_time, message.sequence)  # fmt: skip
        writer.finish()


def test_batch_counts_must_be_positive(demo_recording: Path, tmp_path: Path):
    for option in ("--workers", "--threads-per-task"):
        result = run_cli("batch", "eval", "--inputs", str(demo_recording), "--out",
                         str(tmp_path / "out"), option, "0")  # fmt: skip
        _one_line(result, 2, option)


def test_view_save_makes_a_missing_folder(demo_recording: Path, tmp_path: Path):
    out = tmp_path / "new" / "folder" / "run.rrd"
    result = run_cli("view", str(demo_recording), "--save", str(out))
    assert result.returncode == 0, result.stderr
    assert out.is_file() and out.stat().st_size > 0


def test_bench_plot_must_be_a_png_before_anything_runs(tmp_path: Path):
    result = run_cli("bench", "synthetic:seed=1000", "--frames", "2", "--plot",
                     str(tmp_path / "times.rrd"))  # fmt: skip
    _one_line(result, 2, "--plot", "PNG")
    assert "loaded" not in result.stderr + result.stdout


def test_eval_benchmark_checks_its_settings_before_recording(tmp_path: Path):
    out = tmp_path / "bench"
    result = run_cli("eval", "--benchmark", "--seeds", "1", "--frames", "2", "--out", str(out),
                     "--set", "cluster.bogus=1")  # fmt: skip
    _one_line(result, 2, "cluster.bogus")
    assert "recording" not in result.stderr  # no seed was started
    assert not out.exists() or not any(out.iterdir())


def test_inspect_graph_names_the_cluster_setting(demo_recording: Path):
    result = run_cli("inspect-graph", str(demo_recording), "--set", "cluster.bogus=1")
    line = _one_line(result, 2)
    assert "invalid config: cluster.bogus" in line, line


def test_demo_force_overwrites_another_output(tmp_path: Path, unet_checkpoint: str):
    out = tmp_path / "mine.mcap"
    out.write_bytes(b"not a recording")
    args = ("demo", "--frames", "1", "-o", str(out), "--no-progress",
            "--set", f"unet.checkpoint={unet_checkpoint}")  # fmt: skip
    _one_line(run_cli(*args), 2, "--force")
    assert out.read_bytes() == b"not a recording"
    result = run_cli(*args, "--force")
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_a_channel_holding_another_message_type_is_one_line_for_every_reader(
    demo_recording: Path, tmp_path: Path
):
    """/features/segments rewritten to carry RawImage messages (another tool's rewrite): every
    command that reads recordings names the channel instead of failing on a missing field."""
    swapped = tmp_path / "swapped.mcap"
    _rewrite(demo_recording, swapped, swap={"/features/segments": "foxglove.RawImage"})
    before = _sha(swapped)
    for args in (
        ("info", str(swapped)),
        ("eval", str(swapped)),
        ("replay", str(swapped), "--from", "cluster", "-o", str(tmp_path / "r.mcap")),
        ("export", str(swapped), "--ply", str(tmp_path / "x.ply")),
        ("view", str(swapped), "--save", str(tmp_path / "x.rrd")),
        ("diff", str(swapped), str(demo_recording)),
        ("inspect-graph", str(swapped)),
    ):
        _one_line(run_cli(*args), 2, "/features/segments", "foxglove.RawImage",
                  "inseg.v1.SegmentFeatures")  # fmt: skip
    assert _sha(swapped) == before
    assert not any(p.name != "swapped.mcap" for p in tmp_path.iterdir())


def test_check_names_channels_of_another_type(demo_recording: Path, tmp_path: Path):
    """`check` reads every byte: a rewritten file is intact but no command can read it, and
    `check` says which channels and that `recover` is not the answer; another tool's file with
    the same rewrite (no manifest) is fine."""
    import json

    swapped = tmp_path / "swapped.mcap"
    _rewrite(demo_recording, swapped, swap={"/features/segments": "foxglove.RawImage",
                                            "/cluster/image": "inseg.v1.SlamStatus"})  # fmt: skip
    result = run_cli("check", str(swapped))
    assert result.returncode == 1, result.stdout + result.stderr
    lines = [ln for ln in result.stdout.splitlines() if "wrong type:" in ln]
    assert len(lines) == 2
    assert "/features/segments holds foxglove.RawImage" in lines[0] + lines[1]
    assert "/cluster/image holds inseg.v1.SlamStatus" in lines[0] + lines[1]
    assert "recover" not in result.stdout and "damaged" not in result.stdout
    report = json.loads(run_cli("check", str(swapped), "--json").stdout)
    assert not report["ok"] and report["problems"] == [] and len(report["wrong_types"]) == 2

    foreign = tmp_path / "foreign.mcap"
    _rewrite(demo_recording, foreign, swap={"/features/segments": "foxglove.RawImage"},
             metadata=False)  # fmt: skip
    result = run_cli("check", str(foreign))
    assert result.returncode == 0 and "ok:" in result.stdout, result.stdout
    assert run_cli("check", str(demo_recording)).returncode == 0


def test_train_on_a_folder_without_labels_says_so(tmp_path: Path):
    import cv2
    import numpy as np

    data = tmp_path / "frames"
    data.mkdir()
    cv2.imwrite(str(data / "frame-000000.color.png"), np.zeros((48, 64, 3), np.uint8))
    result = run_cli("train", "--data", str(data), "--epochs", "1", "-o", str(tmp_path / "t.pt"))
    _one_line(result, 2, "no labelled frames", str(data))


def test_files_of_other_tools_may_use_our_topic_names_with_their_types(
    demo_recording: Path, tmp_path: Path
):
    """Without an inseg-log manifest the file is another tool's: its types are its own, and
    `info` / `diff` read it (docs/replay.md: diff compares any two MCAP files)."""
    foreign = tmp_path / "foreign.mcap"
    _rewrite(demo_recording, foreign, swap={"/features/segments": "foxglove.RawImage"},
             metadata=False)  # fmt: skip
    result = run_cli("info", str(foreign))
    assert result.returncode == 0, result.stderr
    result = run_cli("diff", str(foreign), str(foreign))
    assert result.returncode == 0, result.stderr



def test_a_diverged_training_run_writes_no_checkpoint(tmp_path: Path):
    out = tmp_path / "t.pt"
    result = run_cli("train", "--rooms", "1", "--frames", "2", "--epochs", "1",
                     "--set", "steps_per_epoch=3", "--set", "batch_size=1", "--set", "width=64",
                     "--set", "height=48", "--set", "lr=1e30", "--set", "warmup_fraction=0",
                     "-o", str(out))  # fmt: skip
    _one_line(result, 2, "training diverged", "no checkpoint written")
    assert not out.exists()
