"""inseg-log batch: backends give the single-process results, failures stay local, reruns skip."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from inseg_log.cli import main
from inseg_log.config import build_config
from inseg_log.errors import ConfigError
from inseg_log.replayer import batch
from inseg_log.replayer import batch_storage as storage
from inseg_log.replayer.replay import recording_payloads

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "tests" / "goldens" / "unet_tiny.pt"
OVERRIDES = (
    "camera.width=160",
    "camera.height=120",
    f"unet.checkpoint={CHECKPOINT}",
    "recorder.threads=1",
    "recorder.snapshot_interval=2",
)
SPECS = [f"synthetic:seed={s},frames=4" for s in (0, 1, 2)]


def record_job(**kw) -> batch.JobSpec:
    config = build_config(overrides=OVERRIDES)
    return batch.JobSpec("record", config=config.model_dump(mode="json"), **kw)


def run(job, inputs, out, backend=None) -> batch.BatchReport:
    backend = backend or batch.SerialBackend(threads=1)
    return batch.run_batch(batch.make_tasks(job, inputs, str(out)), job, backend, progress=False)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, batch.BatchReport]:
    """The three sources recorded one by one in this process (the reference)."""
    out = tmp_path_factory.mktemp("serial")
    report = run(record_job(), SPECS, out)
    assert [r.status for r in report.results] == ["done"] * 3
    return out, report


def recordings(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.mcap"))


def same_payloads(a: Path, b: Path) -> bool:
    return recording_payloads(a) == recording_payloads(b)


def test_batch_record_equals_a_direct_recording(recorded, tmp_path):
    from inseg_log.recorder.record import Recorder
    from inseg_log.sources.spec import open_source
    from inseg_log.stages.context import make_run_context

    out, _ = recorded
    config = build_config(overrides=OVERRIDES)
    direct = tmp_path / "direct.mcap"
    source = open_source(SPECS[1], 160, 120, frames=None)
    Recorder(source, config, direct, run=make_run_context(config)).run_all()
    assert same_payloads(out / "synthetic_seed=1_frames=4.mcap", direct)
    assert len(recording_payloads(direct)) > 50  # 4 frames x ~23 channels


def eval_totals(report: batch.BatchReport) -> dict[str, np.ndarray]:
    details = batch.aggregate(report).details
    return {k: np.asarray(v["confusion"]) for k, v in details["systems"].items()}


def independent_eval(paths) -> dict[str, np.ndarray]:
    from inseg_log.replayer.evaluate import aggregate_systems, evaluate_files

    systems = aggregate_systems([evaluate_files(p)[0] for p in paths])
    return {k: np.asarray(v.confusion) for k, v in systems.items()}


def assert_same_confusions(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys() and "ours" in a
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.skipif(not batch.ray_available(), reason="ray is not installed (extra inseg-log[ray])")
def test_ray_two_workers_give_the_serial_results(recorded, tmp_path):
    out, serial = recorded
    backend = batch.RayBackend(workers=2, threads=1)
    try:
        assert backend.threads_per_task == 1
        report = run(record_job(), SPECS, tmp_path / "ray", backend)
        evaluated = run(
            batch.JobSpec("eval"), [str(p) for p in recordings(out)], tmp_path / "ev", backend
        )
    finally:
        backend.close()
    assert [r.status for r in report.results] == ["done"] * 3
    assert {r.host for r in report.results}  # ran somewhere, reported where
    for path in recordings(out):
        assert same_payloads(tmp_path / "ray" / path.name, path)
    rows = [{k: r[k] for k in ("frames", "processed")} for r in batch.aggregate(report).rows]
    assert rows == [
        {k: r[k] for k in ("frames", "processed")} for r in batch.aggregate(serial).rows
    ]
    assert_same_confusions(eval_totals(evaluated), independent_eval(recordings(out)))


def test_process_pool_with_a_corrupt_input(recorded, tmp_path):
    out, _ = recorded
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(b"\x89MCAP0\r\n" + b"garbage" * 100)
    inputs = [*map(str, recordings(out)), str(corrupt)]
    report = run(batch.JobSpec("eval"), inputs, tmp_path / "ev", batch.ProcessBackend(2, 1))
    status = {Path(r.input).name: r for r in report.results}
    assert status["corrupt.mcap"].status == "failed"
    assert "corrupt.mcap" in status["corrupt.mcap"].error
    assert "\n" not in status["corrupt.mcap"].error
    assert [r.status for r in report.results[:3]] == ["done"] * 3
    assert_same_confusions(eval_totals(report), independent_eval(recordings(out)))
    totals = batch.aggregate(report).totals
    assert totals["status"] == "3 done, 1 failed"
    assert totals["frames"] == 12  # 3 sequences x 4 frames, frames weighted


def test_rerun_skips_up_to_date_outputs_and_redoes_stale_ones(recorded, tmp_path):
    out, _ = recorded
    work = tmp_path / "rec"
    first = run(record_job(), SPECS[:2], work)
    assert [r.status for r in first.results] == ["done", "done"]
    again = run(record_job(), SPECS[:2], work)
    assert [r.status for r in again.results] == ["skipped", "skipped"]
    assert [r.result for r in again.results] == [r.result for r in first.results]
    # an output replaced by another recording is stale (its manifest hash changed)
    names = [p.name for p in recordings(work)]
    (work / names[0]).write_bytes((out / "synthetic_seed=2_frames=4.mcap").read_bytes())
    third = run(record_job(), SPECS[:2], work)
    assert [r.status for r in third.results] == ["done", "skipped"]
    assert same_payloads(work / names[0], out / names[0])
    # another config is another key
    changed = batch.JobSpec(
        "record",
        config=build_config(overrides=(*OVERRIDES, "cluster.eta=3.0")).model_dump(mode="json"),
    )
    assert [r.status for r in run(changed, SPECS[:1], work).results] == ["done"]
    assert [r.status for r in run(record_job(force=True), SPECS[1:2], work).results] == ["done"]


def test_replay_then_diff_against_goldens(recorded, tmp_path):
    out, _ = recorded
    inputs = [str(p) for p in recordings(out)]
    replay = batch.JobSpec("replay", from_stage="cluster", overrides=("cluster.eta=4.0",))
    replayed = run(replay, inputs, tmp_path / "eta")
    assert [r.status for r in replayed.results] == ["done"] * 3
    assert all(r.result["stages"] == ["cluster"] for r in replayed.results)
    diff = batch.JobSpec("diff", goldens=str(out))
    same = run(diff, inputs, tmp_path / "same")
    assert batch.aggregate(same).details["diverging"] == []
    changed = [str(p) for p in recordings(tmp_path / "eta")]
    report = run(diff, [*changed, str(tmp_path / "eta" / "missing.mcap")], tmp_path / "d")
    agg = batch.aggregate(report)
    assert [r["first_stage"] for r in agg.rows[:3]] == ["cluster"] * 3
    assert len(agg.details["diverging"]) == 3
    assert report.results[3].status == "failed" and "no golden" in report.results[3].error


def test_bench_job_gives_the_per_stage_distribution(tmp_path):
    job = record_job()
    bench = batch.JobSpec("bench", config=job.config, frames=2, warmup=0)
    report = run(bench, SPECS[:1], tmp_path)
    assert report.results[0].status == "done", report.results[0].error
    agg = batch.aggregate(report)
    stages = agg.details["stages"]
    assert set(stages) >= {"slam", "slic", "unet", "cluster"}
    assert all(s["frames"] == 2 and s["max_ms"] >= s["median_ms"] > 0 for s in stages.values())
    assert agg.totals["frames"] == 2


def test_ctrl_c_leaves_no_output_under_a_final_name(tmp_path, monkeypatch):
    from inseg_log.sources import spec

    real = spec.open_source

    class Interrupting:
        def __init__(self, source):
            self.source = source

        def __iter__(self):
            for i, frame in enumerate(self.source):
                if i == 2:
                    raise KeyboardInterrupt
                yield frame

        def describe(self):
            return self.source.describe()

    monkeypatch.setattr(spec, "open_source", lambda *a, **k: Interrupting(real(*a, **k)))
    job = record_job()
    task = batch.make_tasks(job, SPECS[:1], str(tmp_path))[0]
    with pytest.raises(KeyboardInterrupt):
        batch.run_task(task, job, 1)
    assert list(tmp_path.iterdir()) == []
    report = run(job, SPECS[:2], tmp_path / "b")
    assert report.interrupted and [r.status for r in report.results] == ["cancelled"] * 2
    assert not recordings(tmp_path / "b")


def test_fsspec_urls_for_inputs_and_outputs(recorded):
    pytest.importorskip("fsspec")
    import fsspec

    out, _ = recorded
    fs = fsspec.filesystem("memory")
    source = recordings(out)[0]
    fs.pipe(f"/batch-in/{source.name}", source.read_bytes())
    url = f"memory://batch-in/{source.name}"
    assert batch.manifest_sha256(url) == batch.manifest_sha256(str(source))
    (found,) = storage.expand_inputs(["memory://batch-in/*.mcap"])
    assert found.startswith("memory://") and found.endswith(source.name)
    replay = batch.JobSpec("replay", from_stage="cluster")
    report = run(replay, [url], "memory://batch-out")
    assert report.results[0].status == "done", report.results[0].error
    assert fs.exists(f"/batch-out/{source.stem}.mcap")
    assert not fs.glob("/batch-out/*.partial")
    assert [r.status for r in run(replay, [url], "memory://batch-out").results] == ["skipped"]
    batch.write_report(report, "memory://batch-out")
    assert json.loads(fs.cat("/batch-out/batch-replay.json"))["totals"]["frames_replayed"] == 4


def test_cli_eval_over_a_glob_writes_json_and_csv(recorded, tmp_path, capsys):
    out, _ = recorded
    code = main(
        ["batch", "eval", "--inputs", str(out / "*.mcap"), "--out", str(tmp_path),
         "--backend", "serial", "--no-progress"]
    )  # fmt: skip
    assert code == 0
    text = capsys.readouterr().out
    assert "total (3)" in text and "Ours" in text
    rows = list(csv.DictReader((tmp_path / "batch-eval.csv").open()))
    assert [r["status"] for r in rows] == ["done"] * 3 + ["3 done"]
    assert "iou_wall" in rows[0]
    data = json.loads((tmp_path / "batch-eval.json").read_text())
    assert data["totals"]["frames"] == 12 and data["backend"] == "serial"


def test_cli_record_reports_a_failing_input_with_exit_code_1(tmp_path, capsys):
    listing = tmp_path / "inputs.txt"
    listing.write_text("# sources\nnosuch:x\n")
    code = main(["batch", "record", "--inputs", str(listing), "--out", str(tmp_path / "o"),
                 "--backend", "serial", "--no-progress"])  # fmt: skip
    assert code == 1
    assert "unknown source kind 'nosuch'" in capsys.readouterr().out


def test_inputs_names_and_threads(tmp_path):
    (tmp_path / "a.mcap").write_bytes(b"")
    (tmp_path / "b.mcap").write_bytes(b"")
    listing = tmp_path / "list.txt"
    listing.write_text(f"{tmp_path}/b.mcap  # second\n\n{tmp_path}/*.mcap\n")
    assert storage.expand_inputs([f"@{listing}"]) == [
        str(tmp_path / n) for n in ("b.mcap", "a.mcap")
    ]
    with pytest.raises(Exception, match="matches no file"):
        storage.expand_inputs([str(tmp_path / "*.nothing")])
    with pytest.raises(ConfigError, match=r"two inputs named a\.mcap"):
        batch.make_tasks(batch.JobSpec("eval"), [str(tmp_path / "a.mcap"), "/x/a.mcap"], "o")
    tasks = batch.make_tasks(record_job(), ["synthetic:seed=1", "synthetic:seed=1 "], "o")
    assert len({t.name for t in tasks}) == 2
    assert batch.threads_per_task(2, cores=16) == 8
    assert batch.threads_per_task(4, cores=2) == 1
    with pytest.raises(ConfigError, match="--from"):
        batch.JobSpec("replay")
