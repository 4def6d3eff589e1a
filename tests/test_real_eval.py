"""U-Net IoU/calibration report on labelled frames (inseg_log.training.real_eval)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from inseg_log.algorithms.unet import UNet, UNetConfig
from inseg_log.classes import CLASS_ID
from inseg_log.training.calibration import fold_temperature
from inseg_log.training.real_eval import class_confusion, evaluate, mean_eval, trained_iou
from inseg_log.training.recipe import save, write_calibrated


def test_iou_by_hand() -> None:
    wall, floor, ceiling = CLASS_ID["wall"], CLASS_ID["floor"], CLASS_ID["ceiling"]
    gt = np.array([[wall, wall, floor, floor, ceiling, 0]])
    pred = np.array([[wall, floor, floor, floor, wall, floor]])
    iou = trained_iou(class_confusion(pred, gt))
    # wall: TP 1, FN 1, FP 1 (the ceiling pixel) -> 1/3; floor: TP 2, FP 1 -> 2/3; unknown ignored.
    assert iou["wall"] == pytest.approx(100 / 3) and iou["floor"] == pytest.approx(200 / 3)
    assert iou["bed"] is None
    bed_pred = pred.copy()
    bed_pred[0, 0] = CLASS_ID["bed"]
    # eval's mean also counts a class only predicted (bed: IoU 0).
    assert mean_eval(class_confusion(bed_pred, gt)) == pytest.approx((0 + 0 + 200 / 3) / 3)


def test_evaluate_and_folded_temperature(tmp_path: Path) -> None:
    frame = tmp_path / "f"
    frame.mkdir()
    rng = np.random.default_rng(0)
    cv2.imwrite(str(frame / "frame-000000.color.png"), rng.integers(0, 255, (48, 64, 3), np.uint8))
    labels = np.full((48, 64), CLASS_ID["wall"], np.uint16)
    labels[24:] = CLASS_ID["floor"]
    cv2.imwrite(str(frame / "frame-000000.class.png"), labels)
    torch.manual_seed(0)
    model = UNet(UNetConfig(channels=(4, 8), feature_dim=8)).eval()
    ckpt = tmp_path / "m.pt"
    save(ckpt, model, {})
    before = evaluate([frame], ckpt, 32, 24)
    write_calibrated(ckpt, 2.0)
    after = evaluate([frame], ckpt, 32, 24)
    assert after["pooled"] == before["pooled"]  # argmax unchanged by a temperature
    shipped = after["calibration"]["as shipped"]
    undone = after["calibration"]["without T=2.000"]
    assert undone["nll"] == pytest.approx(before["calibration"]["as shipped"]["nll"], rel=1e-4)
    assert shipped["entropy_wrong"] > undone["entropy_wrong"]  # T > 1 softens
    state = fold_temperature(model.state_dict(), 4.0)
    assert torch.allclose(state["classifier.bias"] * 4.0, model.state_dict()["classifier.bias"])
    with pytest.raises(ValueError):
        write_calibrated(ckpt, 2.0)


def test_main_names_shipped_networks_and_fails_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from inseg_log.training.real_eval import main

    frame = tmp_path / "f"
    frame.mkdir()
    cv2.imwrite(str(frame / "frame-000000.color.png"), np.full((48, 64, 3), 99, np.uint8))
    wall = np.full((48, 64), CLASS_ID["wall"], np.uint16)
    cv2.imwrite(str(frame / "frame-000000.class.png"), wall)
    report = str(tmp_path / "r.json")
    assert main([str(frame), "--checkpoint", "builtin-rgb", "--json", report]) == 0
    assert "pooled" in capsys.readouterr().out and (tmp_path / "r.json").is_file()
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    junk = [str(frame), "--checkpoint", str(tmp_path / "junk.pt")]
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "frame-000000.color.png").write_bytes(b"not a png")
    cv2.imwrite(str(broken / "frame-000000.class.png"), wall)
    bad_image = [str(broken), "--checkpoint", "builtin-rgb"]
    cases = ([str(frame), "--checkpoint", "nope.pt"], [str(tmp_path / "empty")], junk, bad_image)
    for argv in cases:
        with pytest.raises(SystemExit) as info:
            main(argv)
        err = capsys.readouterr().err
        assert info.value.code == 2 and err.count("\n") == 1 and "error:" in err
