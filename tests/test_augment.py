"""Domain randomisation (inseg_log.training.augment) and calibration (training.calibration)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import softmax

from inseg_log.classes import TRAINED_CLASSES
from inseg_log.training.augment import (
    IGNORE,
    OUTLIER,
    DomainRandomConfig,
    TextureBank,
    randomize,
    randomize_depth,
    randomize_rgbd,
)
from inseg_log.training.calibration import (
    apply_temperature,
    calibration_report,
    entropy_auroc,
    expected_calibration_error,
    fit_temperature,
    novelty_report,
)

OBJECTS = TRAINED_CLASSES.index("objects")


def _frame(h: int = 60, w: int = 80) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two instances: wall (left, target 8) and floor (right, target 3)."""
    color = np.zeros((h, w, 3), np.uint8)
    color[:, : w // 2] = (200, 180, 160)
    color[:, w // 2 :] = (90, 60, 40)
    targets = np.full((h, w), 8, np.uint8)
    targets[:, w // 2 :] = 3
    instance = np.ones((h, w), np.uint16)
    instance[:, w // 2 :] = 2
    return color, targets, instance


def test_randomize_is_deterministic_and_keeps_labels() -> None:
    color, targets, instance = _frame()
    config = DomainRandomConfig(scale=(1.0, 1.0), hflip=False)
    outs = [randomize(color, targets, instance, np.random.default_rng(s), config) for s in (3, 3)]
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])
    changed = False
    for seed in range(12):
        image, labels = randomize(color, targets, instance, np.random.default_rng(seed), config)
        assert image.dtype == np.uint8 and image.shape == color.shape
        # Labels change only to clutter (objects, on the floor = support) or border (ignore).
        differs = labels != targets
        assert set(np.unique(labels[differs]).tolist()) <= {OBJECTS, IGNORE}
        assert not (labels[:, : 40 - 13] == OBJECTS).any()  # blobs centred on the floor (<= 12 px)
        changed |= bool(np.abs(image.astype(int) - color).mean() > 5)
    assert changed


def test_randomize_crop_flip_and_bank() -> None:
    color, targets, instance = _frame()
    bank = TextureBank([np.random.default_rng(0).integers(0, 255, (50, 70, 3), dtype=np.uint8)])
    image, labels = randomize(color, targets, instance, np.random.default_rng(1),
                              DomainRandomConfig(), crop=(40, 30), bank=bank)  # fmt: skip
    assert image.shape == (30, 40, 3) and labels.shape == (30, 40)
    assert set(np.unique(labels).tolist()) <= {3, 8, OBJECTS, IGNORE}
    with pytest.raises(ValueError):
        randomize(color, targets[:10], instance, np.random.default_rng(0))


def test_anomalies_are_flat_outliers_and_off_by_default() -> None:
    color, targets, instance = _frame()
    geometry = np.random.default_rng(5).random((60, 80, 4)).astype(np.float32)
    still = DomainRandomConfig(scale=(1.0, 1.0), hflip=False, clutter=(0, 0), p_border=0.0)
    seen = 0
    for seed in range(8):
        _, labels, _ = randomize_rgbd(color, targets, instance, None,
                                      np.random.default_rng(seed), still)  # fmt: skip
        assert not (labels == OUTLIER).any()  # p_anomaly defaults to 0: the shipped recipe
        config = still.model_copy(update={"p_anomaly": 1.0})
        _, labels, geo = randomize_rgbd(color, targets, instance, geometry,
                                        np.random.default_rng(seed), config)  # fmt: skip
        outlier = labels == OUTLIER
        assert outlier.any() and outlier.mean() < 0.5
        # Only labels change, and only to OUTLIER; the geometry stays that of the surface.
        np.testing.assert_array_equal(labels[~outlier], targets[~outlier])
        np.testing.assert_array_equal(geo, geometry)
        seen += int(outlier[:, :40].any()) + 2 * int(outlier[:, 40:].any())
    assert seen >= 3  # on both surfaces over the seeds


def test_color_dropout_flattens_the_crop_and_leaves_the_rest_alone() -> None:
    color, targets, instance = _frame()
    geometry = np.random.default_rng(5).random((60, 80, 5)).astype(np.float32)
    base = DomainRandomConfig(p_anomaly=1.0)
    for seed in range(6):
        plain = randomize_rgbd(color, targets, instance, geometry, np.random.default_rng(seed),
                               base, (40, 30))  # fmt: skip
        # Off (the default), nothing is drawn: a setting that draws and never drops shifts the
        # random stream, so the shipped recipe's crops stay what they were.
        drawn = base.model_copy(update={"p_color_dropout": 1e-12})
        shifted = randomize_rgbd(color, targets, instance, geometry, np.random.default_rng(seed),
                                 drawn, (40, 30))  # fmt: skip
        assert not np.array_equal(plain[0], shifted[0])
        on = base.model_copy(update={"p_color_dropout": 1.0})
        image, labels, geo = randomize_rgbd(color, targets, instance, geometry,
                                            np.random.default_rng(seed), on, (40, 30))  # fmt: skip
        assert image.shape == (30, 40, 3) and image.dtype == np.uint8
        assert (image == image[0, 0]).all()  # one colour: nothing to see but the geometry
        assert not (labels == OUTLIER).any()  # no appearance anomaly on a crop without one
        assert geo is not None and geo.shape == (30, 40, 5)
    with pytest.raises(ValueError):
        DomainRandomConfig(p_color_dropout=1.5)


def test_randomize_depth_adds_holes_and_keeps_scale() -> None:
    depth = np.full((60, 80), 2.0, np.float32)
    depth[:, 40:] = 3.0
    depth[0, 0] = 0.0
    out = randomize_depth(depth, np.random.default_rng(0))
    assert out[0, 0] == 0.0
    assert (out[:, 39:41] == 0).all()  # the depth edge is a hole
    valid = out > 0
    assert np.abs(out[valid] - depth[valid]).max() < 0.2


def test_fit_temperature_recovers_the_generating_temperature() -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(0.0, 3.0, (20000, 9))
    true_t = 2.5
    p = softmax(z / true_t, axis=1)
    labels = (p.cumsum(1) > rng.random((len(z), 1))).argmax(1)  # sampled from softmax(z / T)
    assert fit_temperature(z, labels) == pytest.approx(true_t, rel=0.05)
    calibrated = calibration_report(z, labels, true_t)
    assert calibrated["ece"] < 0.02
    assert calibration_report(z, labels, 1.0)["ece"] > calibrated["ece"]
    assert calibrated["entropy_wrong"] > calibrated["entropy_correct"]
    assert 0.5 < calibrated["error_auroc"] < 1.0  # calibrated: wrong pixels are less certain


def test_error_auroc_counts_wrong_pixels_above_right_ones() -> None:
    # Four pixels of class 0: two right with peaked logits, two wrong, one of them flat (high
    # entropy) and one confidently wrong (low entropy): of the 2 x 2 (wrong, right) pairs, the
    # flat one beats both right ones and the confident one neither -> AUROC 2 / 4.
    logits = np.zeros((4, 9))
    logits[0, 0] = logits[1, 0] = 6.0  # right, confident
    logits[2, 1] = 0.1  # wrong, nearly flat
    logits[3, 1] = 9.0  # wrong, more confident still
    report = calibration_report(logits, np.zeros(4, np.int64))
    assert report["accuracy"] == 0.5
    assert report["error_auroc"] == pytest.approx(0.5)
    logits[3, 1] = 0.0  # now flat as well
    logits[3, 2] = 0.1
    assert calibration_report(logits, np.zeros(4, np.int64))["error_auroc"] == pytest.approx(1.0)


def test_ece_and_apply_temperature_match_direct_computations() -> None:
    # Two bins: confidence 0.95 all right (gap 0.05), 0.55 half right (gap 0.05).
    conf = np.array([0.95, 0.95, 0.55, 0.55])
    assert expected_calibration_error(conf, np.array([1, 1, 1, 0], bool)) == pytest.approx(0.05)
    z = np.random.default_rng(1).normal(0, 2, (9, 4, 5))
    np.testing.assert_allclose(
        apply_temperature(softmax(z, axis=0).astype(np.float32), 1.7),
        softmax(z / 1.7, axis=0), atol=1e-5,
    )  # fmt: skip


def test_entropy_auroc_against_pairwise_count_and_novelty_report() -> None:
    rng = np.random.default_rng(4)
    scores = np.round(rng.normal(size=60), 1)  # ties on purpose
    positive = rng.random(60) < 0.3
    pos, neg = scores[positive], scores[~positive]
    pairs = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    assert entropy_auroc(scores, positive) == pytest.approx(pairs / (pos.size * neg.size))
    assert np.isnan(entropy_auroc(scores, np.zeros(60, bool)))
    # Flat logits on the novel pixels, peaked on the trained ones: a perfect detector.
    logits = np.zeros((10, 9))
    logits[:6, 0] = 8.0
    report = novelty_report(logits, np.arange(10) >= 6)
    assert report["auroc"] == 1.0 and report["novel_pixels"] == 4
    assert report["entropy_novel"] == pytest.approx(np.log(9))
    assert report["entropy_trained"] < 0.1
