"""The pool stage (per-label sums of the network outputs over R) and replay from `features`
without the U-Net."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from inseg_log.algorithms.features import pool_frame
from inseg_log.arrays import pack_image, unpack_array
from inseg_log.stage import FrameContext
from inseg_log.stages.pool import POOLED, PoolConfig, PoolStage, unpack_pool
from inseg_log.stages.unet import NetworkOutput


def _example(seed: int = 0, h: int = 12, w: int = 16, s: int = 5, n: int = 3):
    rng = np.random.default_rng(seed)
    rendered = rng.choice([0, 2, 3, 7], size=(h, w), p=[0.3, 0.3, 0.3, 0.1]).astype(np.uint16)
    rendered[0, 0] = 7  # label 7 present; labels 1, 4, 5, 6 absent
    features = rng.normal(size=(s, h, w)).astype(np.float32)
    probs = rng.dirichlet(np.ones(n), size=(h, w)).transpose(2, 0, 1).astype(np.float32)
    entropy = rng.uniform(0, 1, size=(h, w)).astype(np.float32)
    return rendered, features, probs, entropy


def _independent_sums(rendered, per_pixel, label):
    """(C,) sums of (C, H, W) ``per_pixel`` over the pixels of ``label``, by a boolean mask."""
    mask = rendered == label
    return np.array([float(np.sum(c[mask], dtype=np.float64)) for c in per_pixel])


def test_pool_sums_equal_an_independent_masked_sum() -> None:
    rendered, features, probs, entropy = _example()
    pooled = pool_frame(rendered, features, probs, entropy)
    expected = [int(v) for v in np.unique(rendered) if v != 0]
    assert pooled.labels.tolist() == expected == [2, 3, 7]
    for row, label in enumerate(expected):
        assert pooled.pixel_count[row] == int((rendered == label).sum())
        np.testing.assert_allclose(
            pooled.cnn_sum[row], _independent_sums(rendered, features, label), rtol=1e-12, atol=1e-9
        )
        np.testing.assert_allclose(
            pooled.prob_sum[row], _independent_sums(rendered, probs, label), rtol=1e-12, atol=1e-9
        )
        np.testing.assert_allclose(
            pooled.entropy_sum[row],
            _independent_sums(rendered, entropy[None], label)[0],
            rtol=1e-12,
            atol=1e-9,
        )
    # probabilities sum to one per pixel, so each label's class sums add up to its pixel count
    np.testing.assert_allclose(pooled.prob_sum.sum(axis=1), pooled.pixel_count, rtol=1e-5)


def test_pool_refuses_bad_input() -> None:
    rendered, features, probs, entropy = _example()
    with pytest.raises(ValueError, match="cnn_features"):
        pool_frame(rendered, features[:, :-1], probs, entropy)
    bad = features.copy()
    bad[0][rendered == 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        pool_frame(rendered, bad, probs, entropy)
    off = features.copy()
    off[0][rendered == 0] = np.nan  # unlabelled pixels are not pooled
    assert pool_frame(rendered, off, probs, entropy).labels.tolist() == [2, 3, 7]


def test_pool_stage_pools_every_stride_th_pixel_of_r() -> None:
    """At half feature resolution the stage pools R[::2, ::2] (where the features are)."""
    rendered, features, probs, entropy = _example(seed=1, h=12, w=16)
    half = features[:, ::2, ::2].copy()
    stage = PoolStage(PoolConfig(), None)
    out = stage.step(
        FrameContext(4, 123),
        {
            "/segmap/rendered": pack_image(rendered, "16UC1", 123),
            "/unet/outputs": NetworkOutput(probs=probs, features=half),
            "/entropy/image": pack_image(entropy, "32FC1", 123),
        },
    )
    message = out[POOLED]
    assert message.header.frame == 4
    pooled = unpack_pool(message)
    sub = rendered[::2, ::2]
    labels = [int(v) for v in np.unique(sub) if v != 0]
    assert pooled.labels.tolist() == labels
    assert unpack_array(message.labels).dtype == np.dtype("<u4")
    for row, label in enumerate(labels):
        assert pooled.pixel_count[row] == int((sub == label).sum())
        np.testing.assert_allclose(
            pooled.cnn_sum[row], _independent_sums(sub, half, label), rtol=1e-12, atol=1e-9
        )
        np.testing.assert_allclose(
            pooled.prob_sum[row],
            _independent_sums(sub, probs[:, ::2, ::2], label),
            rtol=1e-12,
            atol=1e-9,
        )


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory: pytest.TempPathFactory, unet_checkpoint: str) -> Path:
    from inseg_log.config import build_config
    from inseg_log.recorder.record import record
    from inseg_log.sources.spec import open_source

    config = build_config(
        overrides=[f"unet.checkpoint={unet_checkpoint}", "recorder.snapshot_interval=2"]
    )
    out = tmp_path_factory.mktemp("pool") / "short.mcap"
    record(open_source("synthetic:seed=3", 160, 120, frames=5), config, out)
    return out


def test_replay_from_features_runs_no_unet_and_reproduces_the_run(
    short_recording: Path, tmp_path: Path
) -> None:
    from inseg_log.replayer.replay import recording_payloads, replay

    done = replay(short_recording, tmp_path / "features.mcap", "features")
    assert done.plan.stages == ("features", "cluster")
    assert done.plan.recomputed == ()
    assert "/pool/segments" in done.plan.fed and "/unet/outputs" not in done.plan.fed
    original = recording_payloads(short_recording)
    replayed = recording_payloads(tmp_path / "features.mcap")
    assert replayed == original
    assert {t for t, _ in original} >= {"/pool/segments", "/features/segments", "/cluster/image"}
    # from a frame: the features and cluster stages restored from their snapshots
    part = replay(short_recording, tmp_path / "features-3.mcap", "features", frames="3:")
    assert part.restored == {"features": 1, "cluster": 1}
    later = recording_payloads(tmp_path / "features-3.mcap")
    assert {k: v for k, v in later.items() if k[1] >= 3} == {
        k: v for k, v in original.items() if k[1] >= 3
    }


def test_replay_from_pool_recomputes_the_unet(short_recording: Path, tmp_path: Path) -> None:
    from inseg_log.replayer.replay import recording_payloads, replay

    done = replay(short_recording, tmp_path / "pool.mcap", "pool")
    assert "unet" in done.plan.recomputed and "features" in done.plan.stages
    assert recording_payloads(tmp_path / "pool.mcap") == recording_payloads(short_recording)
