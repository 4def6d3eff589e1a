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
    for batch in (frames[0:2], frames[2:5]):  # a batch of 2, then the remainder joins the last
        y = _first_bn_input(model, torch.from_numpy(np.stack(batch))).double()
        means.append(y.mean(dim=(0, 2, 3)))
        variances.append(y.var(dim=(0, 2, 3), unbiased=True))
    torch.testing.assert_close(bn.running_mean.double(), torch.stack(means).mean(0), rtol=1e-5,
                               atol=1e-4)  # fmt: skip
    torch.testing.assert_close(bn.running_var.double(), torch.stack(variances).mean(0),
                               rtol=1e-4, atol=1e-4)  # fmt: skip
    assert int(bn.num_batches_tracked) == 2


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


def test_no_frames_or_mixed_sizes_are_refused_and_leave_the_network_as_it_was() -> None:
    torch.manual_seed(0)
    model = UNet(TINY).eval()
    adapt_batch_norm(model, iter(_inputs(3, seed=4)))  # statistics that are not the defaults
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match="no frames"):
        adapt_batch_norm(model, iter(()))
    mixed = [*_inputs(9, seed=5), np.zeros((3, H // 2, W), np.float32)]  # one batch ran
    with pytest.raises(ValueError, match="the first was"):
        adapt_batch_norm(model, iter(mixed))
    assert not model.training
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_the_checkpoint_records_the_adaptation_and_keeps_the_earlier_one() -> None:
    model = UNet(TINY).eval()
    base = {"format": CHECKPOINT_FORMAT, "model_state": {}, "temperature": 0.8}
    first = adapted_checkpoint(base, model, {"sources": ["a"], "frames": 3})
    second = adapted_checkpoint(first, model, {"sources": ["b"], "frames": 5})
    assert first["adaptation"] == {"method": "adabn", "sources": ["a"], "frames": 3}
    assert second["adaptation"]["previous"] == first["adaptation"]
    assert second["temperature"] == 0.8 and "adaptation" not in base
    state = model.state_dict()
    assert set(second["model_state"]) == set(state)
    for key, value in second["model_state"].items():
        assert torch.equal(value, state[key]) and value.data_ptr() != state[key].data_ptr()


def _save_tiny(path: Path, config: UNetConfig) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    model = UNet(config).eval()
    torch.save({"format": CHECKPOINT_FORMAT, "model_state": model.state_dict(),
                "unet_config": config.model_dump(mode="json"),
                "classes": list(TRAINED_CLASSES), "temperature": 1.0}, path)  # fmt: skip
    return {k: v.clone() for k, v in model.state_dict().items()}


def _adapted_directly(init: Path, spec: str, frames: list[int]) -> dict[str, torch.Tensor]:
    """The statistics ``adapt_batch_norm`` gives on exactly ``frames`` of ``spec``."""
    from inseg_log.sources.spec import open_source
    from inseg_log.training.adapt import frame_inputs

    model, _ = load_checkpoint(init)
    chosen = [f for f in open_source(spec, W, H) if f.index in frames]
    assert [f.index for f in chosen] == frames
    adapt_batch_norm(model, frame_inputs(chosen, model))
    return model.state_dict()


def test_cli_adapts_a_geometry_network_and_record_uses_it(tmp_path: Path, capsys) -> None:
    from inseg_log.replayer.reader import Recording

    init = tmp_path / "tiny.pt"
    before = _save_tiny(init, TINY_GEOMETRY)
    spec = "synthetic:seed=1000,frames=5"
    out = tmp_path / "new" / "adapted.pt"  # the folder is created
    argv = ["adapt", spec, "--every", "2", "--init", str(init), "--width", str(W),
            "--height", str(H)]  # fmt: skip
    assert cli.main([*argv, "-o", str(out)]) == 0, capsys.readouterr().err
    assert "3 frames" in capsys.readouterr().out
    model, checkpoint = load_checkpoint(out)
    record = checkpoint["adaptation"]
    assert record["method"] == "adabn" and record["frames"] == 3 and record["every"] == 2
    assert record["sources"] == [spec] and record["size"] == [W, H]
    state = model.state_dict()
    expected = _adapted_directly(init, spec, [0, 2, 4])  # --every 2 of 5 frames
    for key, value in state.items():
        assert torch.equal(value, expected[key]), key
    assert not torch.equal(state["encoder.0.1.running_mean"], before["encoder.0.1.running_mean"])
    assert torch.equal(state["encoder.0.0.weight"], before["encoder.0.0.weight"])
    again = tmp_path / "again.pt"
    assert cli.main([*argv, "-o", str(again)]) == 0
    assert again.read_bytes() == out.read_bytes()  # same inputs, same file
    run = tmp_path / "run.mcap"
    code = cli.main(["record", "synthetic:seed=1000,frames=2", "-o", str(run), "--no-progress",
                     "--set", f"unet.checkpoint={out}", "--set", f"camera.width={W}",
                     "--set", f"camera.height={H}"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    from inseg_log.algorithms.unet import file_sha256

    with Recording.open(run) as rec:
        assert rec.manifest is not None and rec.manifest.checkpoint_sha256 == file_sha256(out)


def test_cli_errors_are_one_line_and_keep_the_output(tmp_path: Path, capsys, monkeypatch) -> None:
    init = tmp_path / "tiny.pt"
    _save_tiny(init, TINY)
    init_bytes = init.read_bytes()
    out = tmp_path / "adapted.pt"
    out.write_bytes(b"keep me")
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint\n")
    room = tmp_path / "room"  # three frames on disk, the last one's depth cut short
    assert cli.main(["synth", "--seed", "1000", "--frames", "3", "--out", str(room), "--width",
                     str(W), "--height", str(H)]) == 0  # fmt: skip
    (depth,) = room.glob("frame-000002.depth.png")
    depth.write_bytes(depth.read_bytes()[:40])
    empty = tmp_path / "empty"
    empty.mkdir()
    src = "synthetic:seed=1000,frames=2"
    size = ["--width", str(W), "--height", str(H)]
    cases = [
        (["adapt", src, "--init", str(init), "-o", str(out)], "exists; pass --force"),
        (["adapt", src, "--init", str(init), "-o", str(init), "--force"], "is the input"),
        (["adapt", src, "--init", str(junk), "-o", str(tmp_path / "a.pt")], "not a readable"),
        (["adapt", src, "--init", str(tmp_path / "no.pt"), "-o", str(tmp_path / "b.pt")],
         "no checkpoint at"),
        (["adapt", src, "--every", "0", "-o", str(tmp_path / "c.pt")], "--every must be"),
        (["adapt", src, "--width", "4096", "-o", str(tmp_path / "c.pt")], "16-2048"),
        (["adapt", "7scenes:" + str(tmp_path / "none"), "--init", str(init), "-o",
          str(tmp_path / "d.pt")], "does not exist"),
        (["adapt", "7scenes:" + str(room), "--init", str(init), *size, "-o",
          str(tmp_path / "e.pt")], "frame-000002.depth.png"),
        (["adapt", "7scenes:" + str(empty), "--init", str(init), "-o", str(tmp_path / "g.pt")],
         "empty sequence"),
    ]  # fmt: skip
    for argv, message in cases:
        code = cli.main(argv)
        err = capsys.readouterr().err
        assert code == 2, (argv, err)
        assert message in err and len(err.strip().splitlines()) == 1, err
        assert "internal error" not in err and err.count("inseg-log adapt") == 1, err

    class Live:  # a camera: it never ends by itself
        live = True

        def __iter__(self):
            raise AssertionError("a live source without --frames must not be read")

    import inseg_log.sources.spec as spec_module

    monkeypatch.setattr(spec_module, "open_source", lambda *a, **k: Live())
    assert cli.main(["adapt", "realsense", "--init", str(init), "-o", str(tmp_path / "f.pt")]) == 2
    assert "pass --frames N" in capsys.readouterr().err
    monkeypatch.setattr(spec_module, "open_source", lambda *a, **k: [])  # opens, gives nothing
    code = cli.main(["adapt", "mcap:x.mcap", "--init", str(init), "-o", str(tmp_path / "h.pt")])
    assert code == 2
    assert "no frames in mcap:x.mcap" in capsys.readouterr().err
    assert out.read_bytes() == b"keep me" and init.read_bytes() == init_bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "adapted.pt", "empty", "junk.pt", "room", "tiny.pt"
    ]
