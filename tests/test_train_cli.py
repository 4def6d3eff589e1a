"""Tests of ``inseg-log train``'s user features: dataset readers as training data, --init
(fine-tuning), resume after interruption, the checkpoint record and the one-line errors.

Tiny 64x48 images, a tiny U-Net and a few optimiser steps each.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_labelled_datasets import RAW_KNOWN, write_nyu_mat, write_scannet_scene, write_sun_frame

from inseg_log.algorithms.unet import UNetConfig, load_checkpoint
from inseg_log.classes import CLASS_ID, CLASS_NAMES, NOVEL_CLASSES, TRAINED_CLASSES
from inseg_log.cli import main
from inseg_log.training import TrainConfig, class_ids_to_targets, find_labelled_frames, train
from inseg_log.training.dataset import SourceFrame, read_labelled_frame
from inseg_log.training.resume import resume_path

W, H = 64, 48
TINY = UNetConfig(channels=(8, 16, 24), feature_dim=16)
PALETTE = np.random.default_rng(7).integers(0, 256, size=(14, 3)).astype(np.uint8)
RAW_FOR_13 = {}
for _raw, (_, _, _name) in RAW_KNOWN.items():
    RAW_FOR_13.setdefault(CLASS_ID[_name], _raw)


def _ids(rng: np.random.Generator) -> np.ndarray:
    ids = np.zeros((H, W), dtype=np.uint16)
    for _ in range(6):
        x0, y0 = rng.integers(0, W - 8), rng.integers(0, H - 8)
        ids[y0 : y0 + rng.integers(8, 24), x0 : x0 + rng.integers(8, 32)] = rng.integers(1, 14)
    return ids


def _write_folder(folder: Path, seed: int, n: int, ids_fn=None) -> None:
    folder.mkdir(parents=True)
    (folder / "sequence.json").write_text(json.dumps({"seed": seed}))
    rng = np.random.default_rng(seed)
    for i in range(n):
        ids = _ids(rng) if ids_fn is None else ids_fn(i)
        cv2.imwrite(str(folder / f"frame-{i:06d}.color.png"), PALETTE[ids % 14][..., ::-1])
        cv2.imwrite(str(folder / f"frame-{i:06d}.class.png"), ids)


@pytest.fixture(scope="module")
def rooms(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("rooms")
    _write_folder(root / "room-a", 1000, 3)
    _write_folder(root / "room-b", 1001, 2)
    return root


@pytest.fixture(scope="module")
def nyu(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """A 4-frame NYU labelled .mat whose raw ids stand for known 13-class ids."""
    root = tmp_path_factory.mktemp("nyu")
    rng = np.random.default_rng(3)
    ids13 = np.stack([_ids(rng) for _ in range(4)])
    to_raw = np.zeros(14, np.int64)
    for cls, raw in RAW_FOR_13.items():
        to_raw[cls] = raw
    write_nyu_mat(root / "nyu.mat", PALETTE[ids13], np.ones((4, H, W)), to_raw[ids13])
    from scipy.io import savemat

    savemat(root / "splits.mat", {"trainNdxs": np.array([[1.0], [2.0], [3.0]]),
                                  "testNdxs": np.array([[4.0]])})
    return root / "nyu.mat", ids13


def _config(train_dirs, **kw) -> TrainConfig:
    base = dict(train_dirs=tuple(train_dirs), epochs=2, steps_per_epoch=3, batch_size=2,
                lr=1e-2, width=W, height=H, num_threads=1, unet=TINY, val_fraction=0.0)
    base.update(kw)
    return TrainConfig(**base)


def _state_equal(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def test_dataset_specs_give_the_13_class_targets(nyu, tmp_path: Path) -> None:
    path, ids13 = nyu
    frames = find_labelled_frames(Path(f"nyuv2:{path},split=train"))
    assert len(frames) == 3 and all(isinstance(f, SourceFrame) for f in frames)
    color, targets = read_labelled_frame(frames[2], W, H)
    np.testing.assert_array_equal(color, PALETTE[ids13[2]])
    np.testing.assert_array_equal(targets, class_ids_to_targets(ids13[2]))
    # ScanNet: a folder of scenes stands for each scene
    write_scannet_scene(tmp_path / "scans")
    scenes = find_labelled_frames(Path(f"scannet:{tmp_path / 'scans'}"))
    assert len(scenes) == 3 and scenes[0].spec == f"scannet:{tmp_path / 'scans/scene0000_00'}"
    # SUN RGB-D without labels cannot be trained on
    write_sun_frame(tmp_path / "sun" / "f1", (8, 6), (5, 5, 3.5, 2.5), 0)
    with pytest.raises(ValueError, match="no class labels to train on"):
        find_labelled_frames(Path(f"sunrgbd:{tmp_path / 'sun'}"))


def test_training_on_readers_mixed_with_rooms_records_its_data(nyu, rooms, tmp_path) -> None:
    path, _ = nyu
    sun = tmp_path / "sun"
    write_sun_frame(sun / "f1", (W, H), (50, 50, 31.5, 23.5), 1, np.full((H, W), 4))  # bed
    out = tmp_path / "mixed.pt"
    specs = [f"nyuv2:{path},split=train", f"sunrgbd:{sun}", str(rooms)]
    result = train(_config(specs, epochs=1, output=out,
                           val_dirs=(f"nyuv2:{path},split=test",)), progress=False)
    _, ckpt = load_checkpoint(out)
    assert ckpt["data"]["train"]["n_frames"] == 3 + 1 + 5
    assert ckpt["data"]["train"]["roots"] == specs
    assert ckpt["data"]["val"]["n_frames"] == 1
    assert ckpt["data"]["train"]["synthetic_seeds"] == [1000, 1001]
    assert ckpt["classes"] == list(TRAINED_CLASSES)
    assert ckpt["class_names"] == list(CLASS_NAMES)
    assert ckpt["ignored_classes"] == ["unknown", *NOVEL_CLASSES]
    assert ckpt["augment"] == ckpt["train_config"]["augment"] and "brightness" in ckpt["augment"]
    assert ckpt["train_config"]["train_dirs"] == specs
    assert ckpt["data"]["train"]["class_pixels"]["bed"] >= H * W  # the SUN frame is all bed
    assert 0.0 <= result.final_miou <= 1.0
    assert not resume_path(out).exists()  # removed once the checkpoint is written


def test_resume_after_interruption_gives_the_uninterrupted_weights(rooms, tmp_path) -> None:
    kw = dict(checkpoint_every=2, val_dirs=(rooms,))
    full = train(_config([rooms], output=tmp_path / "a.pt", **kw), progress=False)
    out = tmp_path / "b.pt"
    cfg = _config([rooms], output=out, **kw)
    seen = {}

    def interrupt(done: int) -> None:
        if done == 2:  # periodic write after step 2
            seen["periodic"] = torch.load(resume_path(out), weights_only=True)["step"]
        if done == 4:  # second step of epoch 1
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(cfg, progress=False, on_step=interrupt)
    assert seen["periodic"] == 2
    state = torch.load(resume_path(out), weights_only=True)
    assert (state["epoch"], state["step"], len(state["metrics"])) == (1, 1, 1)
    assert not out.exists()
    resumed = train(cfg, progress=False, resume=True)
    assert _state_equal(full.model.state_dict(), resumed.model.state_dict())
    assert [m.train_loss for m in resumed.metrics] == [m.train_loss for m in full.metrics]
    assert [m.val_miou for m in resumed.metrics] == [m.val_miou for m in full.metrics]
    assert not np.isnan(full.metrics[-1].val_miou)
    assert not resume_path(out).exists() and out.is_file()


def test_resume_refuses_other_settings_and_missing_files(rooms, tmp_path) -> None:
    out = tmp_path / "c.pt"
    cfg = _config([rooms], output=out)

    def stop(done: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(cfg, progress=False, on_step=stop)
    with pytest.raises(ValueError, match=r"other settings \(lr\)"):
        train(cfg.model_copy(update={"lr": 0.5}), progress=False, resume=True)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train(cfg.model_copy(update={"output": tmp_path / "d.pt"}), progress=False, resume=True)


def test_init_fine_tunes_from_a_checkpoint(rooms, tmp_path) -> None:
    base = train(_config([rooms], epochs=1, output=tmp_path / "base.pt"), progress=False)
    # the checkpoint's architecture replaces the config's; a tiny lr keeps the weights close
    tuned = train(_config([rooms], epochs=1, steps_per_epoch=1, lr=1e-9, unet=UNetConfig(),
                          init=tmp_path / "base.pt", output=tmp_path / "tuned.pt"),
                  progress=False)
    assert tuned.model.config == TINY
    a, b = base.model.state_dict(), tuned.model.state_dict()
    fresh = train(_config([rooms], epochs=1, steps_per_epoch=1, lr=1e-9), progress=False)
    c = fresh.model.state_dict()
    w = "enc.0.0.weight" if "enc.0.0.weight" in a else next(k for k in a if k.endswith("weight"))
    assert torch.allclose(a[w], b[w], atol=1e-6)
    assert not torch.allclose(c[w], b[w], atol=1e-3)
    _, ckpt = load_checkpoint(tmp_path / "tuned.pt")
    assert ckpt["init"] == str(tmp_path / "base.pt")
    # a checkpoint of other classes is refused in one line
    other = torch.load(tmp_path / "base.pt", weights_only=True)
    other["classes"] = ["wall", "floor"]
    torch.save(other, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="trained on classes") as info:
        train(_config([rooms], init=tmp_path / "other.pt"), progress=False)
    assert "\n" not in str(info.value)


def test_classes_that_do_not_fit_are_one_line_errors(tmp_path) -> None:
    _write_folder(tmp_path / "nyu40", 5, 2, lambda i: np.full((H, W), 40, np.uint16))
    with pytest.raises(ValueError, match=r"frame-000000\.class\.png: class ids must lie in "
                       r"\[0, 13\].*13 classes of inseg_log\.classes") as info:
        train(_config([tmp_path / "nyu40"]), progress=False)
    assert "\n" not in str(info.value)
    novel = CLASS_ID["ceiling"]
    _write_folder(tmp_path / "novel", 6, 2, lambda i: np.full((H, W), novel, np.uint16))
    with pytest.raises(ValueError, match="no pixel of the trained classes"):
        train(_config([tmp_path / "novel"]), progress=False)


# --------------------------------------------------------------------------- the command


def _tiny_checkpoint(rooms: Path, path: Path) -> Path:
    if not path.exists():
        train(_config([rooms], epochs=1, steps_per_epoch=1, output=path), progress=False)
    return path


def _cli(*args: str) -> list[str]:
    return ["train", *args, "--set", f"width={W}", "--set", f"height={H}", "--set",
            "steps_per_epoch=1", "--set", "batch_size=2", "--set", "val_fraction=0.0"]


def test_cli_trains_on_a_dataset_with_init_and_resume_rules(nyu, rooms, tmp_path, capsys):
    init = _tiny_checkpoint(rooms, tmp_path / "init.pt")
    path, _ = nyu
    out = tmp_path / "nyu.pt"
    code = main(_cli("--data", f"nyuv2:{path},split=train", "--val", f"nyuv2:{path},split=test",
                     "--init", str(init), "-o", str(out), "--epochs", "1"))
    assert code == 0 and out.is_file()
    assert "wrote" in capsys.readouterr().out
    _, ckpt = load_checkpoint(out)
    assert ckpt["data"]["train"]["n_frames"] == 3 and ckpt["init"] == str(init)
    # an interrupted run blocks a fresh start until --resume or --force
    resume_path(out).write_bytes(b"")
    out2 = tmp_path / "nyu2.pt"
    resume_path(out2).write_bytes(b"x")
    cases = [
        (_cli("--data", f"nyuv2:{path}", "-o", str(out)), "exists; pass --force"),
        (_cli("--data", f"nyuv2:{path}", "-o", str(out2)), "pass --resume to continue"),
        (_cli("--data", f"nyuv2:{path}", "-o", str(tmp_path / "x.pt"), "--resume"),
         "nothing to resume"),
        (_cli("--data", str(tmp_path / "absent"), "-o", str(tmp_path / "y.pt")),
         "training data folder not found"),
        (_cli("--data", f"nyuv2:{tmp_path / 'absent.mat'}", "-o", str(tmp_path / "y.pt")),
         "does not exist"),
        (_cli("--data", "synthetic:rooms=x", "-o", str(tmp_path / "y.pt")),
         "invalid synthetic data option"),
        (_cli("--data", str(rooms), "--init", str(tmp_path / "none.pt"),
              "-o", str(tmp_path / "y.pt")), "checkpoint not found"),
        (_cli("--data", f"nyuv2:{path},split=train", "--resume", "-o", str(out2)),
         "not an inseg-log training resume file"),
        (_cli("--data", str(rooms), "--init", str(init), "--set", "unet.feature_dim=8",
              "-o", str(tmp_path / "y.pt")), "with --init the network is the checkpoint's"),
    ]
    for argv, message in cases:
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err, (argv, err)


def test_cli_sets_nested_sections_outlier_exposure_and_geometry(rooms, tmp_path, capsys):
    out = tmp_path / "oe.pt"
    argv = _cli(str(rooms), "-o", str(out), "--epochs", "1", "--set", "augment.p_anomaly=0.5",
                "--set", "unet.channels=[8,16,24]", "--set", "unet.feature_dim=16")
    assert main(argv) == 0
    model, ckpt = load_checkpoint(out)
    assert ckpt["augment"]["p_anomaly"] == 0.5 and model.config.channels == (8, 16, 24)
    capsys.readouterr()
    assert main(_cli(str(rooms), "-o", str(tmp_path / "bad.pt"), "--set",
                     "augment.p_anomaly=2")) == 2  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert "augment.p_anomaly" in err and "\n" not in err


def test_cli_class_misfit_is_one_line(rooms, tmp_path, capsys) -> None:
    _write_folder(tmp_path / "raw", 9, 1, lambda i: np.full((H, W), 200, np.uint16))
    init = _tiny_checkpoint(rooms, tmp_path / "init.pt")
    assert main(_cli(str(tmp_path / "raw"), "--init", str(init), "-o", str(tmp_path / "z.pt"))) == 2
    err = capsys.readouterr().err.strip()
    assert "class ids must lie in [0, 13]" in err and "\n" not in err
    assert not (tmp_path / "z.pt").exists()


def test_synthetic_data_spec_options() -> None:
    from inseg_log.commands.train import _synthetic_options
    from inseg_log.errors import ConfigError

    assert _synthetic_options("synthetic", 24, 40) == (24, 40)
    assert _synthetic_options("synthetic:rooms=3", 24, 40) == (3, 40)
    assert _synthetic_options("synthetic:frames=5,rooms=2", 24, 40) == (2, 5)
    for bad in ("synthetic:rooms=0", "synthetic:seed=3", "synthetic:rooms"):
        with pytest.raises(ConfigError, match="invalid synthetic data option"):
            _synthetic_options(bad, 24, 40)
