"""U-Net inference runtimes: ONNX Runtime equals the torch reference within TOLERANCE on the
shipped checkpoint and a random one, is deterministic, caches its export by checkpoint hash,
falls back to torch when ONNX Runtime is missing, and the recording's manifest names it."""

from __future__ import annotations

import builtins
from pathlib import Path

import numpy as np
import pytest
import torch

from inseg_log.algorithms.unet import UNet, UNetConfig
from inseg_log.algorithms.unet_runtime import (
    TOLERANCE,
    OnnxUNetRuntime,
    TorchUNetRuntime,
    load_runtime,
    runtime_description,
)
from inseg_log.stages.unet import BUILTIN_CHECKPOINT

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")


def _frame(height: int = 120, width: int = 160, seed: int = 0) -> np.ndarray:
    """A smooth random picture (blobs of colour, like a room), uint8 RGB."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (height // 8, width // 8, 3)).astype(np.float32)
    big = np.kron(small, np.ones((8, 8, 1), np.float32))
    big += rng.normal(0, 6, big.shape)
    return np.clip(big, 0, 255).astype(np.uint8)


def _geo(runtime, color: np.ndarray) -> np.ndarray | None:
    """Geometry inputs for ``color`` if the runtime's network has them: a tilted plane."""
    if runtime.geometry == "none":
        return None
    from inseg_log.training.geometry import frame_geometry

    h, w = color.shape[:2]
    depth = (1.5 + 0.8 * np.arange(h, dtype=np.float32) / h)[:, None].repeat(w, 1)
    return frame_geometry(depth, np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1.0]]))


def _random_checkpoint(path: Path) -> Path:
    from inseg_log.training.train import TrainConfig, save_checkpoint

    torch.manual_seed(1)
    save_checkpoint(
        path, UNet(UNetConfig()), TrainConfig(train_dirs=(Path("/tmp"),)), {"note": "r"}, []
    )
    return path


def _compare(onnx, ref, color: np.ndarray, full: bool) -> None:
    p1, f1 = onnx.predict(color, full, _geo(onnx, color))
    p0, f0 = ref.predict(color, full, _geo(ref, color))
    assert p1.shape == p0.shape and f1.shape == f0.shape
    assert p1.dtype == np.float32 and f1.dtype == np.float32
    assert np.abs(p1 - p0).max() <= TOLERANCE["probs_abs"]
    scale = max(float(np.abs(f0).max()), 1e-6)
    assert np.abs(f1 - f0).max() / scale <= TOLERANCE["features_rel"]
    agree = (p1.argmax(0) == p0.argmax(0)).mean()
    assert agree >= 0.999
    np.testing.assert_allclose(p1.sum(0), 1.0, atol=1e-5)


@pytest.mark.parametrize("full", [False, True])
def test_onnxruntime_matches_torch_on_shipped_checkpoint(tmp_path: Path, full: bool) -> None:
    onnx = load_runtime(BUILTIN_CHECKPOINT, "onnxruntime", "cpu", cache=tmp_path)
    ref = load_runtime(BUILTIN_CHECKPOINT, "torch", "cpu")
    assert isinstance(onnx, OnnxUNetRuntime) and isinstance(ref, TorchUNetRuntime)
    assert onnx.checkpoint_sha256 == ref.checkpoint_sha256
    _compare(onnx, ref, _frame(), full)
    # a size that is not a multiple of the network's stride (padding inside the graph)
    _compare(onnx, ref, _frame(60, 84, seed=2), full)


def test_onnxruntime_matches_torch_on_another_checkpoint(tmp_path: Path) -> None:
    path = _random_checkpoint(tmp_path / "random.pt")
    onnx = load_runtime(path, "onnxruntime", "cpu", cache=tmp_path / "cache")
    _compare(onnx, load_runtime(path, "torch", "cpu"), _frame(seed=3), False)


def test_onnxruntime_is_deterministic_and_caches_by_checkpoint(tmp_path: Path) -> None:
    color = _frame(seed=4)
    first = load_runtime(BUILTIN_CHECKPOINT, "onnxruntime", "cpu", cache=tmp_path)
    a = first.predict(color, False, _geo(first, color))
    assert a[0].tobytes() == first.predict(color, False, _geo(first, color))[0].tobytes()
    (exported,) = first.exported
    assert exported is not None and exported.parent == tmp_path
    assert first.checkpoint_sha256[:12] in exported.name and "120x160" in exported.name
    mtime = exported.stat().st_mtime_ns
    second = load_runtime(BUILTIN_CHECKPOINT, "onnxruntime", "cpu", cache=tmp_path)
    b = second.predict(color, False, _geo(second, color))
    assert exported.stat().st_mtime_ns == mtime  # loaded from the cache, not exported again
    assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
    other = load_runtime(_random_checkpoint(tmp_path / "r.pt"), "onnxruntime", cache=tmp_path)
    other.predict(color, False, _geo(other, color))
    assert other.exported[0] != exported  # another checkpoint, another export


def test_read_only_cache_exports_into_memory(tmp_path: Path) -> None:
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    onnx = load_runtime(BUILTIN_CHECKPOINT, "onnxruntime", "cpu", cache=blocked / "onnx")
    small = _frame(48, 64)
    probs, _ = onnx.predict(small, False, _geo(onnx, small))
    assert probs.shape[1:] == (48, 64) and onnx.exported == [None]


def test_auto_falls_back_to_torch_without_onnxruntime(monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def no_ort(name, *args, **kwargs):
        if name == "onnxruntime":
            raise ImportError("No module named 'onnxruntime'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ort)
    runtime = load_runtime(BUILTIN_CHECKPOINT, "auto", "cpu")
    assert isinstance(runtime, TorchUNetRuntime)
    assert "onnxruntime not importable" in runtime.note
    assert runtime_description(runtime).startswith("torch ")
    assert "fallback: onnxruntime not importable" in runtime_description(runtime)
    with pytest.raises(RuntimeError, match="onnxruntime"):
        load_runtime(BUILTIN_CHECKPOINT, "onnxruntime", "cpu")


def test_auto_uses_torch_on_cuda_when_present(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tested by construction only (no CUDA device here): with CUDA reported present, 'auto'
    picks the torch path and asks it for CUDA."""
    asked = {}

    def fake_from_checkpoint(path, device=None):
        asked["device"] = device
        raise RuntimeError("stop here")

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(
        "inseg_log.algorithms.unet_runtime.SegmentationNetwork.from_checkpoint",
        fake_from_checkpoint,
    )
    with pytest.raises(RuntimeError, match="stop here"):
        load_runtime(BUILTIN_CHECKPOINT, "auto", "auto")
    assert asked["device"] == "auto"


def test_recording_manifest_names_the_runtime(tmp_path: Path) -> None:
    from inseg_log.config import build_config, pipeline_config_model
    from inseg_log.recorder.record import Recorder
    from inseg_log.replayer.reader import Recording
    from inseg_log.stages.surface import SurfaceStage
    from inseg_log.stages.unet import UNetStage

    from stages_for_tests import TinySource

    table = (SurfaceStage, UNetStage)  # the surface maps: the shipped network reads geometry
    for runtime, prefix in (("onnxruntime", "onnxruntime "), ("torch", "torch ")):
        config = build_config(
            overrides=[f"unet.runtime={runtime}", "unet.device=cpu"],
            model=pipeline_config_model(table),
        )
        out = tmp_path / f"{runtime}.mcap"
        Recorder(TinySource(2), config, out, stage_classes=table, command="t").run_all()
        with Recording.open(out) as rec:
            assert rec.manifest.unet_runtime.startswith(prefix)
            assert rec.manifest.config["unet"]["runtime"] == runtime


def test_int8_graph_agrees_with_fp32_and_is_cached_apart(tmp_path: Path) -> None:
    """The statically quantized graph: same classes on >= 95 % of the pixels of a synthetic
    frame (an evaluation room, not one of the calibration rooms), deterministic, its own cache
    entry, named in the runtime's name; int8 on torch is refused."""
    from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource

    frame = SyntheticSource(SyntheticConfig(seed=3, frames=4, width=160, height=120)).frame(2)
    fp32 = load_runtime(BUILTIN_CHECKPOINT, "onnxruntime", "cpu", cache=tmp_path)
    int8 = load_runtime(BUILTIN_CHECKPOINT, "onnxruntime", "cpu", cache=tmp_path, precision="int8")
    assert "int8" in int8.name and "int8" not in fp32.name
    geo = None
    if fp32.geometry != "none":
        from inseg_log.training.geometry import frame_geometry

        geo = frame_geometry(frame.depth, frame.intrinsics.matrix())
    p0, f0 = fp32.predict(frame.color, False, geo)
    p1, f1 = int8.predict(frame.color, False, geo)
    assert p1.shape == p0.shape and f1.shape == f0.shape
    assert (p1.argmax(0) == p0.argmax(0)).mean() >= 0.95
    np.testing.assert_allclose(p1.sum(0), 1.0, atol=1e-5)
    assert np.abs(p1 - p0).max() > TOLERANCE["probs_abs"]  # it is a different graph
    again = load_runtime(BUILTIN_CHECKPOINT, "onnxruntime", "cpu", cache=tmp_path, precision="int8")
    assert again.predict(frame.color, False, geo)[0].tobytes() == p1.tobytes()
    assert fp32.exported[0] != int8.exported[0] and again.exported == int8.exported
    with pytest.raises(RuntimeError, match="int8"):
        load_runtime(BUILTIN_CHECKPOINT, "torch", "cpu", precision="int8")
    # the stage's default, "auto": int8 on ONNX Runtime on the CPU, fp32 on torch
    auto = load_runtime(BUILTIN_CHECKPOINT, "onnxruntime", "cpu", cache=tmp_path, precision="auto")
    assert auto.predict(frame.color, False, geo)[0].tobytes() == p1.tobytes()
    assert auto.name == int8.name and auto.exported == int8.exported
    torch_auto = load_runtime(BUILTIN_CHECKPOINT, "torch", "cpu", precision="auto")
    assert torch_auto.predict(frame.color, False, geo)[0].tobytes() != p1.tobytes()


def test_class_argmax_is_numpy_argmax_over_classes() -> None:
    from inseg_log.algorithms.unet import class_argmax

    rng = np.random.default_rng(5)
    probs = rng.random((13, 24, 32), dtype=np.float32)
    probs[3, 0, 0] = probs[7, 0, 0] = 2.0  # a tie: the first class wins
    probs[:, 1, 1] = 0.5  # all equal: class 0
    probs[4, 2, 2] = np.nan  # NaN counts as the maximum
    probs[2, 3, 3] = probs[9, 3, 3] = np.nan  # the first NaN
    got = class_argmax(probs)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, np.argmax(probs, axis=0))


def test_a_corrupt_checkpoint_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Not a torch file, or a cut one: ``load_checkpoint`` says so in one line, and a recording
    with it stops before writing anything (it was an "internal error")."""
    from inseg_log import cli
    from inseg_log.algorithms.unet import load_checkpoint

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    cut = tmp_path / "cut.pt"
    cut.write_bytes(BUILTIN_CHECKPOINT.read_bytes()[:5000])
    text = tmp_path / "text.pt"  # the weights-only unpickler raised IndexError on this one
    text.write_text("root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1::/usr/sbin:/bin/sh\n")
    for path in (junk, cut, text):
        with pytest.raises(ValueError, match="not a readable checkpoint") as info:
            load_checkpoint(path)
        assert "\n" not in str(info.value)
    out = tmp_path / "run.mcap"
    code = cli.main(["record", "synthetic:seed=1000,frames=1", "-o", str(out),
                     "--set", f"unet.checkpoint={junk}", "--set", "camera.width=64",
                     "--set", "camera.height=48"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "not a readable checkpoint" in err and "internal error" not in err
    assert not out.exists() and not list(tmp_path.glob("run.mcap*"))
