"""Tests of the label-free camera adaptation (AdaBN): ``inseg_log.training.adapt`` and
``inseg-log adapt``. Tiny networks and 64x48 frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from inseg_log import cli
from inseg_log.algorithms.unet import CHECKPOINT_FORMAT, UNet, UNetConfig, load_checkpoint
from inseg_log.classes import TRAINED_CLASSES
from inseg_log.training.adapt import adapt_batch_norm, adapted_checkpoint, batch_norm_layers

W, H = 64, 48
TINY = UNetConfig(channels=(8, 16, 24), feature_dim=16)
TINY_GEOMETRY = UNetConfig(channels=(8, 16, 24), feature_dim=16, geometry="normal_depth")


def _inputs(n: int, seed: int, brightness: float = 1.0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [
        np.clip(rng.uniform(0, 255, (3, H, W)) * brightness, 0, 255).astype(np.float32)
        for _ in range(n)
    ]


def _first_bn_input(model: UNet, x: torch.Tensor) -> torch.Tensor:
    """What the stem's first batch-norm layer sees, computed outside the model's forward."""
    conv = model.encoder[0][0]
    normalised = (x - model.mean) * model.inv_std
    return F.conv2d(normalised, conv.weight, None, conv.stride, conv.padding)


def test_statistics_are_the_averages_over_the_batches() -> None:
    torch.manual_seed(0)
    model = UNet(TINY).eval()
    frames = _inputs(5, seed=1)
    assert adapt_batch_norm(model, iter(frames), batch_size=2) == 5
    bn = model.encoder[0][1]
    assert isinstance(bn, torch.nn.BatchNorm2d)
    means, variances = [], []
    for batch in (frames[0:2], frames[2:4], frames[4:5]):  # batches of 2, 2 and the last 1
        y = _first_bn_input(model, torch.from_numpy(np.stack(batch))).double()
        means.append(y.mean(dim=(0, 2, 3)))
        variances.append(y.var(dim=(0, 2, 3), unbiased=True))
    torch.testing.assert_close(bn.running_mean.double(), torch.stack(means).mean(0), rtol=1e-5,
                               atol=1e-4)  # fmt: skip
    torch.testing.assert_close(bn.running_var.double(), torch.stack(variances).mean(0),
                               rtol=1e-4, atol=1e-4)  # fmt: skip
    assert int(bn.num_batches_tracked) == 3


def test_only_the_statistics_change_and_the_model_is_left_ready() -> None:
    torch.manual_seed(0)
    model = UNet(TINY).eval()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    momenta = [layer.momentum for layer in batch_norm_layers(model)]
    adapt_batch_norm(model, iter(_inputs(4, seed=2)))
    after = model.state_dict()
    for name, value in model.named_parameters():
        assert torch.equal(value, before[name]), name  # weights untouched
    changed = [k for k in after if not torch.equal(after[k], before[k])]
    assert changed and all(k.endswith(("running_mean", "running_var", "num_batches_tracked"))
                           for k in changed)  # fmt: skip
    assert not model.training and not any(m.training for m in model.modules())
    assert [layer.momentum for layer in batch_norm_layers(model)] == momenta


def test_a_brighter_camera_moves_the_statistics_deterministically() -> None:
    torch.manual_seed(0)
    base = UNet(TINY).eval()
    a, b, c = (UNet(TINY) for _ in range(3))
    for m in (a, b, c):
        m.load_state_dict(base.state_dict())
    adapt_batch_norm(a, iter(_inputs(6, seed=3)))
    adapt_batch_norm(b, iter(_inputs(6, seed=3)))
    adapt_batch_norm(c, iter(_inputs(6, seed=3, brightness=0.4)))
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key  # same frames, same statistics
    # darker frames: the normalised RGB is lower, so the stem's input statistics move
    assert not torch.allclose(a.encoder[0][1].running_mean, c.encoder[0][1].running_mean)
    x = torch.from_numpy(np.stack(_inputs(1, seed=9, brightness=0.4)))
    with torch.no_grad():
        assert not torch.allclose(a(x)[0], c(x)[0])  # and so does the prediction


def test_no_frames_or_mixed_sizes_are_refused() -> None:
    model = UNet(TINY).eval()
    with pytest.raises(ValueError, match="no frames"):
        adapt_batch_norm(model, iter(()))
    mixed = [np.zeros((3, H, W), np.float32), np.zeros((3, H // 2, W), np.float32)]
    with pytest.raises(ValueError, match="the first was"):
        adapt_batch_norm(model, iter(mixed))
    assert not model.training


def test_the_checkpoint_records_the_adaptation_and_keeps_the_earlier_one() -> None:
    model = UNet(TINY).eval()
    base = {"format": CHECKPOINT_FORMAT, "model_state": {}, "temperature": 0.8}
    first = adapted_checkpoint(base, model, {"sources": ["a"], "frames": 3})
    second = adapted_checkpoint(first, model, {"sources": ["b"], "frames": 5})
    assert first["adaptation"] == {"method": "adabn", "sources": ["a"], "frames": 3}
    assert second["adaptation"]["previous"] == first["adaptation"]
    assert second["temperature"] == 0.8 and "adaptation" not in base
    assert set(second["model_state"]) == set(model.state_dict())


def _save_tiny(path: Path, config: UNetConfig) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    model = UNet(config).eval()
    torch.save({"format": CHECKPOINT_FORMAT, "model_state": model.state_dict(),
                "unet_config": config.model_dump(mode="json"),
                "classes": list(TRAINED_CLASSES), "temperature": 1.0}, path)  # fmt: skip
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_cli_adapts_a_geometry_network_and_record_uses_it(tmp_path: Path, capsys) -> None:
    init = tmp_path / "tiny.pt"
    before = _save_tiny(init, TINY_GEOMETRY)
    out = tmp_path / "adapted.pt"
    size = ["--width", str(W), "--height", str(H)]
    code = cli.main(["adapt", "synthetic:seed=1000,frames=5", "--every", "2", "--init",
                     str(init), "-o", str(out), *size])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert "3 frames" in capsys.readouterr().out  # frames 0, 2, 4
    model, checkpoint = load_checkpoint(out)
    record = checkpoint["adaptation"]
    assert record["method"] == "adabn" and record["frames"] == 3 and record["every"] == 2
    assert record["sources"] == ["synthetic:seed=1000,frames=5"] and record["size"] == [W, H]
    state = model.state_dict()
    assert not torch.equal(state["encoder.0.1.running_mean"], before["encoder.0.1.running_mean"])
    assert torch.equal(state["encoder.0.0.weight"], before["encoder.0.0.weight"])
    run = tmp_path / "run.mcap"
    code = cli.main(["record", "synthetic:seed=1000,frames=2", "-o", str(run), "--no-progress",
                     "--set", f"unet.checkpoint={out}", "--set", f"camera.width={W}",
                     "--set", f"camera.height={H}"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert run.is_file()


def test_cli_errors_are_one_line_and_keep_the_output(tmp_path: Path, capsys) -> None:
    init = tmp_path / "tiny.pt"
    _save_tiny(init, TINY)
    out = tmp_path / "adapted.pt"
    out.write_bytes(b"keep me")
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint\n")
    src = "synthetic:seed=1000,frames=2"
    cases = [
        (["adapt", src, "--init", str(init), "-o", str(out)], "exists; pass --force"),
        (["adapt", src, "--init", str(junk), "-o", str(tmp_path / "a.pt")], "not a readable"),
        (["adapt", src, "--init", str(tmp_path / "no.pt"), "-o", str(tmp_path / "b.pt")],
         "no checkpoint at"),
        (["adapt", src, "--every", "0", "-o", str(tmp_path / "c.pt")], "--every must be"),
        (["adapt", "7scenes:" + str(tmp_path / "none"), "--init", str(init), "-o",
          str(tmp_path / "d.pt")], "does not exist"),
    ]  # fmt: skip
    for argv, message in cases:
        code = cli.main(argv)
        err = capsys.readouterr().err
        assert code == 2, (argv, err)
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert out.read_bytes() == b"keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adapted.pt", "junk.pt", "tiny.pt"]
