"""Tests of the U-Net training data pipeline and training loop (tiny 64x48 fake sequences)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from inseg_log.algorithms.unet import SegmentationNetwork, UNetConfig, load_checkpoint
from inseg_log.classes import CLASS_ID, NOVEL_CLASSES, TRAINED_CLASSES
from inseg_log.training import (
    IGNORE_INDEX,
    AugmentConfig,
    TrainConfig,
    class_ids_to_targets,
    find_labelled_frames,
    train,
)
from inseg_log.training.dataset import augment, read_labelled_frame
from inseg_log.training.train import (
    confusion_matrix,
    describe_data,
    epoch_order,
    inverse_sqrt_weights,
    iou_per_class,
    masked_cross_entropy,
    split_train_val,
)

W, H = 64, 48
TINY = UNetConfig(channels=(8, 16, 24), feature_dim=16)
# One distinct colour per trained class, so the tiny task is learnable in a few steps.
PALETTE = np.random.default_rng(7).integers(0, 256, size=(14, 3)).astype(np.uint8)


def _write_sequence(folder: Path, seed: int, n_frames: int) -> None:
    folder.mkdir(parents=True)
    (folder / "sequence.json").write_text(json.dumps({"seed": seed}))
    rng = np.random.default_rng(seed)
    for i in range(n_frames):
        ids = np.zeros((H, W), dtype=np.uint16)
        for _ in range(6):
            x0, y0 = rng.integers(0, W - 8), rng.integers(0, H - 8)
            ids[y0 : y0 + rng.integers(8, 24), x0 : x0 + rng.integers(8, 32)] = rng.integers(1, 14)
        color = PALETTE[ids].astype(np.int16) + rng.integers(-10, 11, size=(H, W, 3))
        color = np.clip(color, 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"frame-{i:06d}.color.png"), color[..., ::-1])
        cv2.imwrite(str(folder / f"frame-{i:06d}.class.png"), ids)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("rooms")
    _write_sequence(root / "room-a", seed=1000, n_frames=3)
    _write_sequence(root / "room-b", seed=1001, n_frames=2)
    return root


def _config(root: Path, **kw: object) -> TrainConfig:
    base: dict[str, object] = dict(
        train_dirs=(root,),
        val_dirs=(root,),
        epochs=2,
        steps_per_epoch=3,
        batch_size=2,
        lr=1e-2,
        width=W,
        height=H,
        num_threads=1,
        unet=TINY,
    )
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


def test_class_mapping_trained_in_order_novel_and_unknown_ignored() -> None:
    ids = np.array([[CLASS_ID[n] for n in TRAINED_CLASSES + NOVEL_CLASSES] + [0]], np.uint16)
    expected = [*range(9), IGNORE_INDEX, IGNORE_INDEX, IGNORE_INDEX, IGNORE_INDEX, IGNORE_INDEX]
    assert class_ids_to_targets(ids).tolist() == [expected]
    with pytest.raises(ValueError, match="class ids"):
        class_ids_to_targets(np.array([[14]], np.uint16))
    with pytest.raises(ValueError, match="integer"):
        class_ids_to_targets(np.zeros((2, 2), np.float32))


def test_all_novel_target_gives_zero_loss_and_gradient() -> None:
    logits = torch.randn(1, 9, 4, 5, requires_grad=True)
    novel = torch.from_numpy(
        class_ids_to_targets(np.full((1, 4, 5), CLASS_ID["window"], np.uint16)).astype(np.int64)
    )
    loss = masked_cross_entropy(logits, novel)
    loss.backward()
    assert float(loss.detach()) == 0.0
    assert logits.grad is not None and torch.count_nonzero(logits.grad) == 0
    # Mixed target: equals the mean of -log softmax over the labelled pixels only.
    mixed = novel.clone()
    mixed[0, 0, 0], mixed[0, 2, 3] = 3, 8
    logp = torch.log_softmax(logits.detach(), 1)
    expected = -(logp[0, 3, 0, 0] + logp[0, 8, 2, 3]) / 2
    assert torch.allclose(masked_cross_entropy(logits.detach(), mixed), expected)


def test_uniform_cross_entropy_against_kl_to_uniform() -> None:
    from inseg_log.training.train import uniform_cross_entropy

    logits = torch.randn(2, 9, 4, 5, generator=torch.Generator().manual_seed(0)) * 3
    mask = torch.zeros(2, 4, 5, dtype=torch.bool)
    mask[0, 1:3, 2:] = True
    mask[1, 0, 0] = True
    log_p = torch.log_softmax(logits, dim=1).permute(0, 2, 3, 1)[mask]  # (N, 9)
    kl = (torch.full_like(log_p, 1 / 9) * (np.log(1 / 9) - log_p)).sum(1).mean()
    loss = uniform_cross_entropy(logits, mask)
    assert float(loss) == pytest.approx(float(kl) + np.log(9), rel=1e-5)
    flat = torch.zeros(1, 9, 2, 2, requires_grad=True)
    uniform_cross_entropy(flat, torch.ones(1, 2, 2, dtype=torch.bool)).backward()
    assert float(flat.grad.abs().max()) < 1e-7  # the uniform softmax is the minimum
    empty = torch.zeros(1, 2, 2, dtype=torch.bool)
    assert float(uniform_cross_entropy(logits[:1, :, :2, :2], empty)) == 0.0


def test_weighted_cross_entropy_and_inverse_sqrt_weights() -> None:
    logits = torch.randn(1, 3, 1, 4)
    targets = torch.tensor([[[0, 1, 1, IGNORE_INDEX]]])
    weight = torch.tensor([2.0, 0.5, 7.0])
    logp = torch.log_softmax(logits, 1)[0, :, 0]
    expected = -(2.0 * logp[0, 0] + 0.5 * logp[1, 1] + 0.5 * logp[1, 2]) / 3.0
    torch.testing.assert_close(masked_cross_entropy(logits, targets, weight), expected)
    w = inverse_sqrt_weights(np.array([900, 100, 0]), max_weight=5.0)
    # 1/sqrt(0.9) : 1/sqrt(0.1) = 1 : 3, scaled so that 0.9 w0 + 0.1 w1 = 1; absent -> cap.
    np.testing.assert_allclose(w, [1 / 1.2, 3 / 1.2, 5.0], rtol=1e-6)


def test_find_frames_nested_and_missing_color(data_root: Path, tmp_path: Path) -> None:
    frames = find_labelled_frames(data_root)
    assert [f.sequence.name for f in frames] == ["room-a"] * 3 + ["room-b"] * 2
    color, targets = read_labelled_frame(frames[0], W, H)
    assert color.shape == (H, W, 3) and color.dtype == np.uint8 and targets.dtype == np.uint8
    half_c, half_t = read_labelled_frame(frames[0], W // 2, H // 2)
    assert half_c.shape == (H // 2, W // 2, 3) and half_t.shape == (H // 2, W // 2)
    (tmp_path / "frame-000000.class.png").write_bytes(b"")
    with pytest.raises(ValueError, match="no colour image"):
        find_labelled_frames(tmp_path)
    with pytest.raises(FileNotFoundError):
        find_labelled_frames(tmp_path / "absent")


def test_split_holds_out_whole_sequences(data_root: Path) -> None:
    train_frames, val_frames = split_train_val(find_labelled_frames(data_root), 0.5)
    assert {f.sequence.name for f in train_frames} == {"room-a"}
    assert {f.sequence.name for f in val_frames} == {"room-b"}


def test_augment_keeps_color_label_correspondence() -> None:
    targets = np.tile(np.arange(W, dtype=np.uint8) % 9, (H, 1))
    color = np.repeat(targets[..., None] * 20, 3, axis=2).astype(np.uint8)
    cfg = AugmentConfig(brightness=0.0, contrast=0.0, channel_gain=0.0)
    flipped = 0
    for seed in range(8):
        out, t = augment(color, targets, cfg, np.random.default_rng(seed), crop=(32, 24))
        assert out.shape == (24, 32, 3) and t.shape == (24, 32)
        np.testing.assert_array_equal(out[..., 0], t.astype(np.float32) * 20)
        flipped += int(t[0, 1] < t[0, 0] or (t[0, 0] == 0 and t[0, 1] == 8))
    assert 0 < flipped < 8  # both flipped and unflipped draws occur
    a = augment(color, targets, AugmentConfig(), np.random.default_rng(3))
    b = augment(color, targets, AugmentConfig(), np.random.default_rng(3))
    np.testing.assert_array_equal(a[0], b[0])


def test_augment_anomalies_and_the_training_loss_with_outlier_exposure(data_root: Path) -> None:
    from inseg_log.training.augment import OUTLIER
    from inseg_log.training.dataset import LabelledFrameDataset
    from inseg_log.training.train import training_loss, uniform_cross_entropy

    frames = find_labelled_frames(data_root)
    plain = LabelledFrameDataset(frames, W, H, AugmentConfig(), seed=1)
    exposed = LabelledFrameDataset(frames, W, H, AugmentConfig(p_anomaly=1.0), seed=1)
    assert not any((plain.item(i, 0)[1] == OUTLIER).any() for i in range(len(frames)))
    marked = [exposed.item(i, 0)[1] == OUTLIER for i in range(len(frames))]
    # (a blob's noise mask can miss a tiny 64x48 frame's labelled pixels now and then)
    assert sum(m.any() for m in marked) >= len(marked) - 1
    assert max(m.mean() for m in marked) < 0.6
    # The loss: cross-entropy off the anomaly pixels plus oe_weight x the uniform term on them.
    images, targets = (torch.from_numpy(np.stack(a)) for a in zip(
        *(exposed.item(i, 0) for i in range(2)), strict=True))  # fmt: skip
    logits = torch.randn(2, 9, H, W, generator=torch.Generator().manual_seed(1))
    config = AugmentConfig(p_anomaly=1.0, oe_weight=0.3)
    outlier = targets == OUTLIER
    assert outlier.any()
    expected = masked_cross_entropy(logits, targets.masked_fill(outlier, IGNORE_INDEX)) + (
        0.3 * uniform_cross_entropy(logits, outlier))  # fmt: skip
    assert float(training_loss(logits, targets, None, config.oe_weight)) == pytest.approx(
        float(expected))  # fmt: skip
    assert images.shape[1] == 3
    clean = targets.masked_fill(outlier, IGNORE_INDEX)
    assert float(training_loss(logits, clean, None)) == pytest.approx(
        float(masked_cross_entropy(logits, clean)))  # fmt: skip
    result = train(_config(data_root, epochs=1, augment=config), progress=False)
    assert np.isfinite(result.metrics[-1].train_loss)


def test_metrics_against_hand_computation() -> None:
    targets = np.array([0, 0, 1, 1, 2, IGNORE_INDEX])
    predicted = np.array([0, 1, 1, 1, 0, 2])
    conf = confusion_matrix(predicted, targets, 3)
    assert conf.tolist() == [[1, 1, 0], [0, 2, 0], [1, 0, 0]]
    iou = iou_per_class(conf)
    np.testing.assert_allclose(iou, [1 / 3, 2 / 3, 0.0])
    assert np.isnan(iou_per_class(np.zeros((2, 2), np.int64))).all()


def test_epoch_order_is_seeded_and_covers_items() -> None:
    a = epoch_order(5, 12, seed=1, epoch=0)
    assert len(a) == 12 and sorted(a[:5].tolist()) == list(range(5))
    np.testing.assert_array_equal(a, epoch_order(5, 12, seed=1, epoch=0))
    assert not np.array_equal(a, epoch_order(5, 12, seed=1, epoch=1))


def test_training_lowers_loss_and_checkpoint_reloads(data_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "unet.pt"
    result = train(_config(data_root, epochs=3, output=out), progress=False)
    losses = [m.train_loss for m in result.metrics]
    assert losses[-1] < losses[0]
    assert result.metrics[-1].val_loss < result.metrics[0].val_loss
    assert 0.0 <= result.final_miou <= 1.0
    model, ckpt = load_checkpoint(out)
    assert ckpt["data"]["train"]["synthetic_seeds"] == [1000, 1001]
    assert ckpt["data"]["train"]["n_frames"] == 5
    assert ckpt["classes"] == list(TRAINED_CLASSES) and len(ckpt["metrics"]) == 3
    assert TrainConfig.model_validate(ckpt["train_config"]).seed == 0
    x = torch.rand(2, 3, H, W) * 255
    with torch.inference_mode():
        for a, b in zip(result.model(x), model(x), strict=True):
            assert torch.equal(a, b)
    net = SegmentationNetwork.from_checkpoint(out, device="cpu")
    probs, feats = net.predict(np.zeros((H, W, 3), np.uint8))
    assert probs.shape == (9, H, W) and feats.shape == (16, H, W)


def test_training_is_deterministic(data_root: Path) -> None:
    cfg = _config(data_root, epochs=1, steps_per_epoch=2, val_dirs=())
    a = train(cfg, progress=False).model.state_dict()
    b = train(cfg, progress=False).model.state_dict()
    c = train(cfg.model_copy(update={"seed": 1}), progress=False).model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_train_config_validation(data_root: Path) -> None:
    with pytest.raises(ValueError, match="train_dirs"):
        TrainConfig(train_dirs=())
    with pytest.raises(ValueError, match="crop"):
        _config(data_root, crop_width=32)
    with pytest.raises(ValueError, match="fit"):
        _config(data_root, crop_width=128, crop_height=24)


def test_reads_sequence_writer_output(tmp_path: Path) -> None:
    synthetic = pytest.importorskip("inseg_log.sources.synthetic")
    writer = pytest.importorskip("inseg_log.sources.sequence_writer")
    source = synthetic.SyntheticSource(
        synthetic.SyntheticConfig(seed=1042, frames=2, width=64, height=48)
    )
    writer.write_sequence(source, tmp_path / "room")
    frames = find_labelled_frames(tmp_path)
    assert len(frames) == 2
    color, targets = read_labelled_frame(frames[1], 64, 48)
    truth = source.frame(1)
    np.testing.assert_array_equal(color, truth.color)
    np.testing.assert_array_equal(targets, class_ids_to_targets(truth.gt_class))
    assert describe_data(frames, (tmp_path,))["synthetic_seeds"] == [1042]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA error")
def test_cuda_training_without_cuda_is_a_clear_error(data_root: Path) -> None:
    with pytest.raises(ValueError, match="CUDA"):
        train(_config(data_root, device="cuda"), progress=False)
