"""``inseg-log bench``: every JSON key with sane values on a short synthetic run; plot helpers;
stage levels; bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from inseg_log.replayer.benchmark import line_plot, stage_levels, time_stats


def test_time_stats_against_numpy_definitions() -> None:
    stats = time_stats([10.0, 20.0, 30.0, 40.0, 100.0])
    assert stats["median_ms"] == 30.0
    assert stats["p90_ms"] == pytest.approx(40.0 + 0.6 * 60.0)  # linear interpolation
    assert stats["mean_ms"] == 40.0 and stats["max_ms"] == 100.0
    assert math.isnan(time_stats([])["median_ms"])


def test_stage_levels_follow_the_table() -> None:
    from inseg_log.stages.table import STAGE_TABLE

    levels = stage_levels(STAGE_TABLE)
    assert levels["unet"] == 0 and levels["slic"] == 0  # read source channels only
    assert levels["merge"] == levels["slic"] + 1
    assert levels["cluster"] > levels["features"] > levels["segmap"]


def test_line_plot_writes_a_png(tmp_path: Path) -> None:
    out = line_plot(
        tmp_path / "p.png",
        {"a": ([0, 1, 2], [5.0, 7.0, 6.0])},
        "t",
        "x",
        "y",
        size=(400, 300),
        hlines={"ref": 6.5},
    )
    image = cv2.imread(str(out))
    assert image.shape == (300, 400, 3)
    assert (image != 255).any()  # something was drawn
    with pytest.raises(ValueError, match="nothing"):
        line_plot(tmp_path / "q.png", {}, "t", "x", "y")


@pytest.fixture(scope="module")
def random_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from inseg_log.algorithms.unet import UNet, UNetConfig
    from inseg_log.training.train import TrainConfig, save_checkpoint

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "random.pt"
    save_checkpoint(
        path, UNet(UNetConfig()), TrainConfig(train_dirs=(Path("/tmp"),)), {"note": "random"}, []
    )
    return path


def test_bench_json_has_every_key_with_sane_values(
    cli, random_checkpoint: Path, tmp_path: Path
) -> None:
    from inseg_log.stages.table import STAGE_TABLE

    out, plot = tmp_path / "bench.json", tmp_path / "time.png"
    result = cli(
        "bench",
        "synthetic:seed=3,frames=3",  # played forward and back to 4 frames (--loop)
        "--loop",
        "--frames",
        "4",
        "--warmup",
        "1",
        "--json",
        str(out),
        "--plot",
        str(plot),
        "--memory-plot",
        str(tmp_path / "mem.png"),
        "--markdown",
        str(tmp_path / "table3.md"),
        "--out",
        str(tmp_path / "work"),
        "--set",
        f"unet.checkpoint={random_checkpoint}",
    )
    assert result.returncode == 0, result.stderr
    assert "Deep feature extraction" in result.stdout
    js = json.loads(out.read_text())
    assert js["frames"] == 4 and "loaded 4 frames" in result.stderr
    assert set(js["stages"]) == {cls.name for cls in STAGE_TABLE}
    for name, stage in js["stages"].items():
        assert 0 < stage["median_ms"] <= stage["p90_ms"] <= stage["max_ms"], name
    total = js["total_median_ms"]
    assert total > 0 and js["hz"] == pytest.approx(1000 / total)
    # wall-clock per frame is at least the slowest stage and at most the sum of all stages
    medians = [s["median_ms"] for s in js["stages"].values()]
    assert max(medians) * 0.5 < total
    # a frame's latency (submission to end) covers at least its slowest stage, and with frames
    # overlapping it is no shorter than the time per frame
    assert js["frames_in_flight"] == 2
    assert js["latency_median_ms"] >= max(medians) * 0.9
    assert js["latency_median_ms"] >= total * 0.9
    assert len(js["per_frame_ms"]["recorded"]) == len(js["per_frame_ms"]["unrecorded"]) == 4
    assert 0.2 < js["recording_overhead"] < 5.0
    size = (tmp_path / "work" / "bench.mcap").stat().st_size
    assert js["bytes_per_frame"] == pytest.approx(size / 4)
    assert 0 < js["n_segments"] < js["n_elements"]
    assert 0 < js["feature_table_bytes"] < js["feature_baseline_bytes"]
    # the synthetic room has ground-truth poses; SLAM drift over 4 frames is small
    assert 0 <= js["ate_rmse_m"] < 0.1 and 0 <= js["ate_rmse_unaligned_m"] < 0.1
    assert js["replay_cluster_speedup"] > 1.0  # replaying the clustering only is faster
    # issue 15's figures: thread CPU per stage, CPU totals, critical path, growth, memory, replays
    for name, stage in js["stages"].items():
        assert 0 < stage["cpu_median_ms"] <= stage["cpu_p90_ms"], name
        assert len(js["stage_cpu_ms"][name]) == 4
    cpu = js["cpu_total"]
    assert cpu["stages_median_ms"] > 0 and cpu["process_mean_ms"] > 0
    assert len(js["per_frame_ms"]["process_cpu"]) == 4
    crit = js["critical_path"]
    assert crit["stages"] and crit["stages"][-1] == "cluster"  # the table's last stage
    levels = [js["stages"][n]["level"] for n in crit["stages"]]
    assert levels == sorted(levels) and len(set(levels)) == len(levels)  # a dependency chain
    chain_sum = sum(js["stages"][n]["median_ms"] for n in crit["stages"])
    assert crit["wall_median_ms"] >= max(s["median_ms"] for s in js["stages"].values()) * 0.5
    assert crit["wall_median_ms"] <= chain_sum * 2 + 1
    assert js["growth"]["ratio"] is None  # needs 500 frames
    mem = js["memory"]
    assert mem["rss_mb_at_frame"]["200"] is None and mem["rss_mb_last"] > 50
    assert mem["peak_rss_mb"] >= mem["rss_mb_last"] and mem["frames_in_memory_mb"] > 0
    assert set(js["replay"]) == {"cluster", "features"}
    assert js["replay"]["cluster"]["stages_run"] == ["cluster"]
    assert js["replay"]["features"]["stages_run"] == ["features", "cluster"]  # no U-Net: /pool
    assert js["replay"]["cluster"]["chunks_copied"] > 0
    assert js["replay"]["cluster"]["chunks_unpacked"] == 0
    assert js["replay"]["cluster"]["ms_per_frame"] == js["replay_cluster_ms_per_frame"]
    assert js["replay"]["cluster"]["frames_in_flight"] >= 2  # replay.REPLAY_MIN_IN_FLIGHT: 4
    assert all(len(r["load_1min"]) == 2 for r in js["replay"].values())
    assert len(js["load_average"]) == 2
    assert js["unet_runtime"].split()[0] in ("onnxruntime", "torch")
    assert "critical path:" in result.stdout and "replay from features" in result.stdout
    map_stages = ("surface", "slam", "slic", "merge", "segmap")
    slowest_map_stage = max(js["stages"][n]["median_ms"] for n in map_stages)
    assert js["map_building"]["median_ms"] >= slowest_map_stage
    assert js["map_building"]["growth_ratio"] is None  # needs 200 frames
    ids = js["cluster_id_changes"]
    assert ids["frames"] == js["frames"] - 1 and 0.0 <= ids["mean"] <= 1.0
    assert js["machine"] and js["device"] in ("cpu", "cuda", "cuda:0")
    if js["device"].startswith("cuda"):
        assert js["cuda_device"]
    image = cv2.imread(str(plot))
    assert image is not None and image.shape[2] == 3
    assert np.asarray(js["memory_curve"]["table_bytes"]).size == 4
    table3 = (tmp_path / "table3.md").read_text()
    assert "| `unet` | Deep feature extraction ** |" in table3 and "| **total**" in table3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["synthetic", "--frames", "0"], "--frames"),
        (["nosuchkind:abc"], "unknown source kind"),
        (["synthetic", "--set", "cluster.eta=-1"], "eta"),
    ],
)
def test_bench_bad_input_one_line_exit_2(cli, args: list[str], message: str) -> None:
    result = cli("bench", *args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr


def test_ping_pong_plays_a_short_sequence_forward_and_back() -> None:
    from inseg_log.frame import Frame, Intrinsics
    from inseg_log.replayer.benchmark import ping_pong

    k = Intrinsics(fx=100.0, fy=100.0, cx=8.0, cy=6.0, width=16, height=12)
    frames = [
        Frame(
            index=i,
            timestamp_ns=5_000 + 40_000 * i,
            color=np.full((12, 16, 3), i, np.uint8),
            depth=np.full((12, 16), 1.0 + i, np.float32),
            intrinsics=k,
            gt_pose=np.eye(4) * (i + 1),
        )
        for i in range(4)
    ]
    out = ping_pong(frames, 11)
    assert [int(f.color[0, 0, 0]) for f in out] == [0, 1, 2, 3, 2, 1, 0, 1, 2, 3, 2]
    assert [f.index for f in out] == list(range(11))
    assert [f.timestamp_ns for f in out] == [5_000 + 40_000 * i for i in range(11)]
    assert out[4].depth is frames[2].depth and out[4].gt_pose is frames[2].gt_pose  # shared
    assert frames[2].index == 2  # the originals are untouched
    assert ping_pong(frames, 3) == frames[:3]
    single = ping_pong(frames[:1], 3)
    assert [f.index for f in single] == [0, 1, 2] and single[2].color is frames[0].color
    assert [f.timestamp_ns for f in single] == [5_000, 5_000 + 33_333_333, 5_000 + 66_666_666]
