"""IoU evaluation: hand-made label images with hand-computed IoUs, the two cluster mappings,
unknown ground truth, segment-level labels, aggregation, and ``inseg-log eval`` end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from inseg_log.classes import CLASS_ID, NOVEL_CLASSES, TRAINED_CLASSES
from inseg_log.replayer.evaluate import (
    OverlapAccumulator,
    Scores,
    aggregate,
    class_iou,
    format_table,
    hungarian_mapping,
    majority_mapping,
    mapped_confusion,
    overlap_counts,
    segment_class_image,
    select_frames,
)

W, F, B = CLASS_ID["wall"], CLASS_ID["floor"], CLASS_ID["bed"]


def cluster_iou(pred: np.ndarray, gt: np.ndarray, mapping: str = "majority") -> np.ndarray:
    overlap = overlap_counts(pred, gt)
    fn = majority_mapping if mapping == "majority" else hungarian_mapping
    return class_iou(mapped_confusion(overlap, fn(overlap)))


def test_perfect_clusters_score_100_and_absent_classes_are_undefined() -> None:
    gt = np.array([[W, W, F, F], [B, B, F, F]], np.uint16)
    pred = np.array([[7, 7, 3, 3], [9, 9, 3, 3]], np.uint16)  # arbitrary cluster ids
    iou = cluster_iou(pred, gt)
    assert iou[W] == iou[F] == iou[B] == 100.0
    assert np.isnan(iou[CLASS_ID["sofa"]])  # neither in GT nor predicted
    assert np.isnan(iou[0])


def test_shifted_boundary() -> None:
    # 4 x 8: wall in columns 0-3, floor in 4-7; cluster 1 spreads one column too far (0-4).
    gt = np.zeros((4, 8), np.uint16)
    gt[:, :4], gt[:, 4:] = W, F
    pred = np.full((4, 8), 2, np.uint16)
    pred[:, :5] = 1
    iou = cluster_iou(pred, gt)
    # cluster 1: 16 wall + 4 floor -> wall; cluster 2: 12 floor -> floor
    assert iou[W] == pytest.approx(100 * 16 / (20 + 16 - 16))  # 80.0
    assert iou[F] == pytest.approx(100 * 12 / (12 + 16 - 12))  # 75.0


def test_merged_cluster_loses_the_minority_class() -> None:
    gt = np.array([[W] * 6 + [F] * 4], np.uint16)
    pred = np.ones_like(gt)  # one cluster over both: majority wall
    iou = cluster_iou(pred, gt)
    assert iou[W] == pytest.approx(60.0)  # 6 / (10 predicted + 6 GT - 6)
    assert iou[F] == 0.0  # in the GT, never predicted


def test_split_clusters_majority_vs_hungarian() -> None:
    gt = np.array([[W] * 6 + [F] * 4], np.uint16)
    pred = np.array([[1, 1, 1, 1, 2, 2, 3, 3, 3, 3]], np.uint16)
    # majority: both wall pieces -> wall: perfect
    assert cluster_iou(pred, gt)[W] == 100.0
    # one-to-one: only cluster 1 (4 px) keeps wall; cluster 2's 2 px are false negatives
    hun = cluster_iou(pred, gt, "hungarian")
    assert hun[W] == pytest.approx(100 * 4 / 6)
    assert hun[F] == 100.0


def test_majority_and_hungarian_differ_hand_computed() -> None:
    # GT:   W W W W W W F F F F  0 0   (two unknown pixels at the end)
    # pred: 1 1 1 1 2 2 2 3 3 3  3 4
    # overlaps: c1 = {W: 4}, c2 = {W: 2, F: 1}, c3 = {F: 3} (+1 unknown), c4 = {} (unknown only)
    gt = np.array([[W] * 6 + [F] * 4 + [0, 0]], np.uint16)
    pred = np.array([[1, 1, 1, 1, 2, 2, 2, 3, 3, 3, 3, 4]], np.uint16)
    overlap = overlap_counts(pred, gt)
    assert overlap[:, 0].sum() == 0  # unknown GT is not counted at all
    assert overlap[1, W] == 4 and overlap[2, W] == 2 and overlap[2, F] == 1 and overlap[3, F] == 3

    majority = majority_mapping(overlap)
    assert majority.tolist() == [0, W, W, F, 0]
    # majority: predicted wall = 7 px (6 W + 1 F), predicted floor = 3 px
    # wall IoU = 6 / (7 + 6 - 6) = 85.714; floor IoU = 3 / (3 + 4 - 3) = 75
    iou = class_iou(mapped_confusion(overlap, majority))
    assert iou[W] == pytest.approx(600 / 7)
    assert iou[F] == pytest.approx(75.0)

    hungarian = hungarian_mapping(overlap)
    # best one-to-one: c1 -> W, c3 -> F (4 + 3 = 7 > any other pairing); c2 and c4 unassigned
    assert hungarian.tolist() == [0, W, 0, F, 0]
    # wall IoU = 4 / (4 + 6 - 4) = 66.667; floor IoU = 3 / (3 + 4 - 3) = 75 (pixel 6 is a FN)
    iou = class_iou(mapped_confusion(overlap, hungarian))
    assert iou[W] == pytest.approx(200 / 3)
    assert iou[F] == pytest.approx(75.0)


def test_unknown_ground_truth_is_ignored_and_no_prediction_is_a_false_negative() -> None:
    gt = np.array([[W, W, W, W, 0, 0, 0]], np.uint16)
    pred = np.array([[1, 1, 0, 0, 1, 1, 1]], np.uint16)
    iou = cluster_iou(pred, gt)
    # cluster 1 over 3 unknown pixels adds no false positive; cluster 0 = no prediction: FN
    assert iou[W] == pytest.approx(50.0)


def test_accumulator_sums_frames_and_grows() -> None:
    acc = OverlapAccumulator()
    gt = np.array([[W, F]], np.uint16)
    acc.add(np.array([[1, 1]], np.uint16), gt)
    acc.add(np.array([[5, 1]], np.uint16), gt)
    assert acc.counts.shape == (6, 14)
    assert acc.counts[1, W] == 1 and acc.counts[1, F] == 2 and acc.counts[5, W] == 1


def test_scores_means_and_trained_only_rows() -> None:
    gt = np.array([[W, W, F, F, CLASS_ID["window"]]], np.uint16)
    pred_classes = np.array([[W, W, F, W, W]], np.int64)  # a supervised class prediction
    confusion = mapped_confusion(overlap_counts(pred_classes, gt, 14), np.arange(14))
    supervised = Scores("U-Net", confusion, 1, "argmax", trained_only=True)
    # wall: 2 / (4 + 2 - 2) = 50; floor: 1 / (1 + 2 - 1) = 50
    assert supervised.mean_iou_trained == pytest.approx(50.0)
    assert supervised.mean_iou is None and supervised.mean_iou_novel is None
    cluster_row = Scores("Ours", confusion, 1, "majority")
    assert cluster_row.mean_iou == pytest.approx((50 + 50 + 0) / 3)  # window: FN only
    assert cluster_row.mean_iou_novel == pytest.approx(0.0)
    text = format_table([supervised, cluster_row])
    unet_line = next(line for line in text.splitlines() if line.startswith("U-Net"))
    assert unet_line.split("|")[2].split() == ["-"] * len(NOVEL_CLASSES)
    assert "50.00" in unet_line
    js = cluster_row.to_json()
    assert js["iou"]["bed"] is None and js["iou"]["window"] == 0.0
    assert set(js) >= {"iou", "mean_iou", "mean_iou_trained", "mean_iou_novel", "frames", "mapping"}


def test_aggregate_weights_pixels_not_sequences() -> None:
    def scores(inter: int, extra_pred: int) -> Scores:
        confusion = np.zeros((14, 14), np.int64)
        confusion[W, W] = inter
        confusion[F, W] = extra_pred  # wall pixels predicted floor: wall FN
        return Scores("Ours", confusion, 1, "majority")

    total = aggregate([scores(1, 1), scores(90, 10)])
    assert total.iou["wall"] == pytest.approx(100 * 91 / 102)  # not the mean of 50 and 90
    assert total.frames == 2


def test_segment_class_image_uses_argmax_of_mean_softmax() -> None:
    labels = np.array([4, 9], np.uint32)
    probs = np.zeros((2, 9), np.float32)
    probs[0, TRAINED_CLASSES.index("sofa")] = 0.6
    probs[1, TRAINED_CLASSES.index("wall")] = 0.9
    rendered = np.array([[0, 4, 9, 12]], np.uint16)  # 12: not in the table
    image = segment_class_image(rendered, labels, probs)
    assert image.tolist() == [[0, CLASS_ID["sofa"], W, 0]]
    with pytest.raises(ValueError, match="mean_probs"):
        segment_class_image(rendered, labels, probs[:, :5])


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="equal 2-D"):
        overlap_counts(np.zeros((2, 3), np.uint16), np.zeros((3, 2), np.uint16))
    with pytest.raises(ValueError, match="integer"):
        overlap_counts(np.zeros((2, 2), np.float32), np.zeros((2, 2), np.uint16))
    with pytest.raises(ValueError, match=r"0\.\.13"):
        overlap_counts(np.zeros((2, 2), np.uint16), np.full((2, 2), 20, np.uint16))
    with pytest.raises(ValueError, match="mapping"):
        mapped_confusion(np.zeros((3, 14), np.int64), np.array([0, 1]))
    with pytest.raises(ValueError, match="every"):
        select_frames([0, 1], None, 0)


def test_select_frames_range_and_stride() -> None:
    from inseg_log.replayer.replay import FrameRange

    assert select_frames(list(range(10)), FrameRange(2, 9), 3) == [2, 5, 8]


# -- end to end through the CLI ---------------------------------------------------------------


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


@pytest.fixture(scope="module")
def tiny_recording(tmp_path_factory: pytest.TempPathFactory, random_checkpoint: Path) -> Path:
    from inseg_log.config import build_config
    from inseg_log.recorder.record import record
    from inseg_log.sources.spec import open_source

    config = build_config(overrides=[f"unet.checkpoint={random_checkpoint}"])
    out = tmp_path_factory.mktemp("rec") / "tiny.mcap"
    record(open_source("synthetic:seed=3", 320, 240, frames=3), config, out)
    return out


def _independent_unet_iou(path: Path, frames: list[int]) -> dict[str, float]:
    """Per-class IoU of /unet/prediction from plain boolean masks (no code under test)."""
    from inseg_log.arrays import unpack_image
    from inseg_log.replayer.reader import Recording

    inter: dict[int, int] = {}
    union: dict[int, int] = {}
    with Recording.open(path) as rec:
        for _, _, group in rec.iter_frames(["/gt/class", "/unet/prediction"], frames=frames):
            gt = unpack_image(group["/gt/class"].message).astype(int)
            pred = unpack_image(group["/unet/prediction"].message).astype(int)
            known = gt > 0
            for c in range(1, 14):
                p, g = (pred == c) & known, gt == c
                inter[c] = inter.get(c, 0) + int((p & g).sum())
                union[c] = union.get(c, 0) + int((p | g).sum())
    return {
        name: 100 * inter[CLASS_ID[name]] / union[CLASS_ID[name]]
        for name in TRAINED_CLASSES
        if union[CLASS_ID[name]]
    }


def test_eval_cli_end_to_end(cli, tiny_recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    result = cli(
        "eval",
        str(tiny_recording),
        "--every",
        "2",
        "--ablation",
        "--depth-only",
        str(tiny_recording),
        "--json",
        str(out),
        "--out",
        str(tmp_path / "work"),
    )
    assert result.returncode == 0, result.stderr
    assert "Table 1" in result.stdout and "Table 2" in result.stdout
    data = json.loads(out.read_text())
    systems = data["systems"]
    assert set(data["table1"]) == {"unet", "segment_semantic", "ours_depth_only", "ours"}
    assert data["table2"] == [
        "ours_geo_good_only", "ours_geo_only", "ours_cnn_only", "ours_good_only", "ours",
    ]  # fmt: skip
    for key in (
        "unet",
        "segment_semantic",
        "ours",
        "ours_hungarian",
        "ours_geo_only",
        "ours_cnn_only",
        "ours_geo_good_only",
        "ours_good_only",
    ):
        row = systems[key]
        assert row["frames"] == 2  # frames 0 and 2 of 3
        assert set(row["iou"]) == set(TRAINED_CLASSES) | set(NOVEL_CLASSES)
        assert row["mapping"] in ("argmax", "majority", "hungarian")
        for value in row["iou"].values():
            assert value is None or 0.0 <= value <= 100.0
    # the same recording as its own depth-only variant gives the same row
    assert systems["ours_depth_only"]["iou"] == systems["ours"]["iou"]
    assert systems["unet"]["mean_iou"] is None
    # majority never scores below one-to-one on the mean
    assert systems["ours"]["mean_iou"] >= systems["ours_hungarian"]["mean_iou"] - 1e-9
    expected = _independent_unet_iou(tiny_recording, [0, 2])
    for name, value in expected.items():
        assert math.isclose(systems["unet"]["iou"][name], value, rel_tol=1e-12)
    assert (tmp_path / "work" / "tiny.geo_only.mcap").is_file()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["/nonexistent/run.mcap"], "run.mcap"),
        ([], "give a recording"),
        (["x.mcap", "--every", "0"], "--every"),
        (["--benchmark", "--seeds", "5,200"], "0-99"),
        (["--benchmark", "--frames", "1:5"], "frame count"),
    ],
)
def test_eval_bad_input_one_line_exit_2(cli, args: list[str], message: str) -> None:
    result = cli("eval", *args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr


def test_tables_text_lists_the_rows_of_both_tables() -> None:
    from inseg_log.replayer.evaluate import tables_text

    confusion = np.zeros((14, 14), np.int64)
    confusion[W, W] = 3
    systems = {
        "unet": Scores("U-Net", confusion, 1, "argmax", trained_only=True),
        "ours": Scores("Ours", confusion, 1, "majority"),
        "ours_hungarian": Scores("Ours (Hungarian)", confusion, 1, "hungarian"),
        "ours_geo_only": Scores("Ours GEO-only", confusion, 1, "majority"),
    }
    text = tables_text(systems, ablation=True, markdown=True)
    table1, table1_h, table2, _ = text.split("**Table")[1:]

    def methods(block: str) -> list[str]:
        rows = [line for line in block.splitlines() if line.startswith("|")][2:]
        return [row.split("|")[1].strip() for row in rows]

    assert methods(table1) == ["U-Net", "Ours"]
    assert methods(table1_h) == ["Ours (Hungarian)"]
    assert methods(table2) == ["Ours GEO-only", "Ours"]
    assert "| Ours | - | - | - | - | - | - | - | - | 100.00 |" in table1
