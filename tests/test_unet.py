"""Tests of the segmentation U-Net and its inference wrapper."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from inseg_log.algorithms.unet import (
    DEPTH_SCALE_M,
    SegmentationNetwork,
    UNet,
    UNetConfig,
    load_checkpoint,
)
from inseg_log.classes import TRAINED_CLASSES

SHIPPED = Path(__file__).resolve().parents[1] / "inseg_log/assets/unet_synthetic.pt"
EVAL_SEEDS = range(100)


def _model(seed: int = 0, **kw: object) -> UNet:
    torch.manual_seed(seed)
    return UNet(UNetConfig(**kw)).eval()  # type: ignore[arg-type]


@pytest.mark.parametrize(("h", "w"), [(48, 64), (37, 50)])
def test_forward_shapes_any_size(h: int, w: int) -> None:
    with torch.inference_mode():
        logits, feats = _model()(torch.rand(2, 3, h, w) * 255)
    assert logits.shape == (2, 9, h, w) and feats.shape == (2, 64, h, w)
    assert bool((feats >= 0).all())


def test_logits_are_classifier_of_returned_features() -> None:
    model = _model()
    with torch.inference_mode():
        logits, feats = model(torch.rand(1, 3, 48, 64) * 255)
        direct = model.classifier(feats)
    torch.testing.assert_close(logits, direct, atol=1e-4, rtol=1e-4)


def test_stride_one_variant_and_config_validation() -> None:
    with torch.inference_mode():
        logits, feats = _model(channels=(8, 16), stem_stride=1, feature_dim=12)(
            torch.zeros(1, 3, 16, 24)
        )
    assert logits.shape == (1, 9, 16, 24) and feats.shape == (1, 12, 16, 24)
    with pytest.raises(ValueError, match="2 levels"):
        UNetConfig(channels=(16,))
    with pytest.raises(ValueError):
        UNetConfig(feature_dim=0)
    with pytest.raises(ValueError):
        UNetConfig(stem_stride=3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="B, 3, H, W"):
        _model()(torch.zeros(1, 4, 16, 16))


def test_predict_softmax_and_determinism() -> None:
    net = SegmentationNetwork(_model(), torch.device("cpu"))
    color = np.random.default_rng(0).integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    torch.set_num_threads(1)
    probs, feats = net.predict(color)
    assert probs.shape == (9, 48, 64) and probs.dtype == np.float32
    assert feats.shape == (64, 48, 64) and feats.dtype == np.float32
    np.testing.assert_allclose(probs.sum(0), 1.0, atol=1e-5)
    assert probs.min() >= 0.0
    probs2, feats2 = net.predict(color.copy())
    np.testing.assert_array_equal(probs, probs2)
    np.testing.assert_array_equal(feats, feats2)
    for bad in (color[..., :2], color.astype(np.float32), color[..., 0]):
        with pytest.raises(ValueError, match="uint8 RGB"):
            net.predict(bad)


def test_from_checkpoint_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        SegmentationNetwork.from_checkpoint(tmp_path / "missing.pt")
    bogus = tmp_path / "bogus.pt"
    torch.save({"something": 1}, bogus)
    with pytest.raises(ValueError, match="not an inseg-log"):
        load_checkpoint(bogus)
    with pytest.raises(ValueError, match="device"):
        SegmentationNetwork.from_checkpoint(bogus, device="tpu")  # type: ignore[arg-type]


@pytest.mark.skipif(not SHIPPED.is_file(), reason="shipped checkpoint not present")
def test_shipped_checkpoint() -> None:
    assert SHIPPED.stat().st_size <= 10 * 1024 * 1024
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        net = SegmentationNetwork.from_checkpoint(SHIPPED, device="cuda")
    assert net.device.type in ("cpu", "cuda")
    assert len(net.checkpoint_sha256) == 64
    net = SegmentationNetwork.from_checkpoint(SHIPPED, device="cpu")
    geometry = None
    if net.config.geometry != "none":  # a wall 2 m ahead
        geometry = np.zeros((240, 320, 4), np.float32)
        geometry[..., 2] = -1.0
        geometry[..., 3] = 2.0 / DEPTH_SCALE_M
    probs, feats = net.predict(np.full((240, 320, 3), 128, np.uint8), True, geometry)
    assert probs.shape == (9, 240, 320) and feats.shape == (64, 240, 320)
    np.testing.assert_allclose(probs.sum(0), 1.0, atol=1e-5)
    _, ckpt = load_checkpoint(SHIPPED)
    assert ckpt["classes"] == list(TRAINED_CLASSES)
    seeds = set(ckpt["data"]["train"]["synthetic_seeds"]) | set(
        ckpt["data"]["val"]["synthetic_seeds"]
    )
    assert seeds and not seeds & set(EVAL_SEEDS)  # training rooms disjoint from evaluation rooms
