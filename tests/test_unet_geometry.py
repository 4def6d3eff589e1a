"""The U-Net's optional geometry inputs (camera-frame normal and depth after RGB, issue 13).

Checked against independent computations: analytic plane normals, the RGB network the
geometry network was made from (zero geometry weights compute the same function), the torch
reference for ONNX Runtime, and the surface maps of the frame for the pipeline stage.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from inseg_log.algorithms.unet import (
    DEPTH_SCALE_M,
    SegmentationNetwork,
    UNet,
    UNetConfig,
    add_geometry_inputs,
    geometry_input,
    load_checkpoint,
    network_input,
)
from inseg_log.training.augment import DomainRandomConfig, randomize_rgbd
from inseg_log.training.geometry import crop_flip, frame_geometry, read_depth_file

W, H = 64, 48
TINY = UNetConfig(channels=(8, 16, 24), feature_dim=16)
K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])


def _floor_depth(camera_height: float = 1.2, pitch_deg: float = 20.0) -> tuple[np.ndarray, ...]:
    """Depth (H, W) m of a horizontal floor seen by a camera pitched down, and the floor's unit
    normal in the camera frame (x right, y down, z forward; facing the camera)."""
    pitch = np.radians(pitch_deg)
    # camera axes in a world with y down: the camera looks forward and pitch_deg downwards
    up_cam = np.array([0.0, -np.cos(pitch), -np.sin(pitch)])  # world "up" in camera coordinates
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    # points p = z * ray on the plane up . p = -camera_height
    denom = rays @ up_cam
    z = np.where(denom < -1e-3, -camera_height / np.minimum(denom, -1e-3), 0.0)
    z[z > 6.0] = 0.0
    return z.astype(np.float32), up_cam


def test_geometry_input_puts_normal_then_scaled_depth_and_zeroes_invalid() -> None:
    rng = np.random.default_rng(0)
    normal = rng.normal(size=(H, W, 3)).astype(np.float32)
    depth = rng.uniform(0.5, 4.0, (H, W)).astype(np.float32)
    valid = rng.random((H, W)) > 0.3
    out = geometry_input(normal, depth, valid)
    assert out.shape == (H, W, 4) and out.dtype == np.float32
    np.testing.assert_array_equal(out[valid, :3], normal[valid])
    np.testing.assert_allclose(out[valid, 3], depth[valid] / DEPTH_SCALE_M, rtol=1e-6)
    assert not out[~valid].any()
    with pytest.raises(ValueError):
        geometry_input(normal[:, :-1], depth, valid)


def test_frame_geometry_of_a_floor_gives_its_analytic_normal() -> None:
    depth, up = _floor_depth()
    geo = frame_geometry(depth, K)
    seen = geo[..., 3] > 0
    assert seen.mean() > 0.3
    cos = geo[seen, :3] @ up
    assert np.percentile(cos, 5) > 0.999  # facing the camera = pointing up
    np.testing.assert_allclose(geo[seen, 3] * DEPTH_SCALE_M, depth[seen], rtol=1e-5)


def test_zero_geometry_weights_compute_the_rgb_network() -> None:
    torch.manual_seed(0)
    rgb = UNet(TINY).eval()
    geo = add_geometry_inputs(rgb).eval()
    assert geo.config.in_channels == 7 and rgb.config.in_channels == 3
    x = torch.rand(2, 3, H, W) * 255
    g = torch.randn(2, 4, H, W)
    with torch.inference_mode():
        a_logits, a_feat = rgb(x)
        b_logits, b_feat = geo(torch.cat([x, g], 1))
    torch.testing.assert_close(b_logits, a_logits, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(b_feat, a_feat, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="already"):
        add_geometry_inputs(geo)
    with pytest.raises(ValueError, match=r"\(B, 7, H, W\)"):
        geo(x)


def test_network_input_needs_geometry_of_the_frame_size() -> None:
    cfg = TINY.model_copy(update={"geometry": "normal_depth"})
    color = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(ValueError, match="needs normal_depth"):
        network_input(color, None, cfg)
    with pytest.raises(ValueError, match="geometry must be"):
        network_input(color, np.zeros((H, W - 1, 4), np.float32), cfg)
    geo = np.random.default_rng(1).normal(size=(H, W, 4)).astype(np.float32)
    x = network_input(color + 7, geo, cfg)
    assert x.shape == (7, H, W)
    assert (x[:3] == 7).all()
    np.testing.assert_array_equal(x[3:], geo.transpose(2, 0, 1))
    assert network_input(color, None, TINY).shape == (3, H, W)


def _geometry_checkpoint(path: Path, seed: int = 2, mode: str = "normal_depth") -> Path:
    from inseg_log.training.train import TrainConfig, save_checkpoint

    torch.manual_seed(seed)
    model = UNet(TINY.model_copy(update={"geometry": mode}))
    with torch.no_grad():  # non-zero geometry weights, so the inputs matter
        model.encoder[0][0].weight[:, 3:] = torch.randn_like(model.encoder[0][0].weight[:, 3:])
    save_checkpoint(path, model, TrainConfig(train_dirs=(path.parent,)), {"note": "t"}, [])
    return path


def test_onnx_runtime_matches_torch_with_geometry(tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from inseg_log.algorithms.unet_runtime import TOLERANCE, load_runtime

    path = _geometry_checkpoint(tmp_path / "g.pt")
    onnx = load_runtime(path, "onnxruntime", "cpu", 1, cache=tmp_path / "cache")
    ref = load_runtime(path, "torch", "cpu", 1)
    assert onnx.geometry == ref.geometry == "normal_depth"
    rng = np.random.default_rng(3)
    color = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
    geo = frame_geometry(_floor_depth()[0], K)
    p1, f1 = onnx.predict(color, False, geo)
    p0, f0 = ref.predict(color, False, geo)
    assert np.abs(p1 - p0).max() <= TOLERANCE["probs_abs"]
    assert np.abs(f1 - f0).max() / max(float(np.abs(f0).max()), 1e-6) <= TOLERANCE["features_rel"]
    # the geometry changes the output (it is read, not ignored)
    p2, _ = ref.predict(color, False, np.zeros_like(geo))
    assert np.abs(p2 - p0).max() > 1e-3


def test_crop_flip_mirrors_and_negates_normal_x() -> None:
    geo = np.random.default_rng(4).normal(size=(H, W, 4)).astype(np.float32)
    out = crop_flip(geo, 3, 5, 20, 30, True)
    expect = geo[3:23, 5:35][:, ::-1]
    np.testing.assert_array_equal(out[..., 1:], expect[..., 1:])
    np.testing.assert_array_equal(out[..., 0], -expect[..., 0])
    np.testing.assert_array_equal(crop_flip(geo, 0, 0, H, W, False), geo)


def test_randomize_rgbd_keeps_geometry_aligned_with_labels() -> None:
    """Geometry that encodes the column index survives zoom/crop/flip in step with a target
    image that encodes it too (so a flip, crop or zoom of one and not the other would show)."""
    cols = np.tile(np.arange(W, dtype=np.float32), (H, 1))
    geo = np.zeros((H, W, 4), np.float32)
    geo[..., 0] = 1.0  # normal facing right
    geo[..., 1] = cols / W
    geo[..., 3] = 0.5
    targets = (np.arange(W)[None, :].repeat(H, 0) // 8).astype(np.uint8)  # 0..7 in stripes
    color = np.full((H, W, 3), 128, np.uint8)
    instance = np.zeros((H, W), np.uint16)
    cfg = DomainRandomConfig(clutter=(0, 0), p_border=0.0, scale=(1.0, 1.3))
    flips = set()
    for seed in range(12):
        _, t, g = randomize_rgbd(color, targets, instance, geo, np.random.default_rng(seed),
                                 cfg, (32, 24))  # fmt: skip
        assert g.shape == (24, 32, 4) and t.shape == (24, 32)
        stripe = np.floor(g[..., 1] * W / 8 + 1e-4).astype(np.uint8)
        assert (np.abs(stripe.astype(int) - t.astype(int)) <= 1).mean() > 0.95
        flipped = t[0, 0] > t[0, -1]
        flips.add(bool(flipped))
        assert np.all(g[..., 0] == (-1.0 if flipped else 1.0))
    assert flips == {True, False}


def _write_rgbd_folder(folder: Path, n: int = 2) -> None:
    folder.mkdir(parents=True)
    (folder / "sequence.json").write_text(json.dumps({"seed": 1000}))
    np.savetxt(folder / "camera-intrinsics.txt", K * np.array([[2], [2], [1]]))  # 128x96 K
    depth, _ = _floor_depth()
    big = cv2.resize(depth, (2 * W, 2 * H), interpolation=cv2.INTER_NEAREST)
    for i in range(n):
        ids = np.full((2 * H, 2 * W), 5, np.uint16)  # floor
        cv2.imwrite(
            str(folder / f"frame-{i:06d}.color.png"), np.full((2 * H, 2 * W, 3), 90, np.uint8)
        )
        cv2.imwrite(str(folder / f"frame-{i:06d}.class.png"), ids)
        cv2.imwrite(str(folder / f"frame-{i:06d}.depth.png"), (big * 1000).astype(np.uint16))


def test_dataset_reads_depth_and_intrinsics_as_geometry(tmp_path: Path) -> None:
    from inseg_log.training.dataset import LabelledFrameDataset, find_labelled_frames

    _write_rgbd_folder(tmp_path / "room")
    frames = find_labelled_frames(tmp_path)
    _, k = read_depth_file(frames[0].color, W, H)
    np.testing.assert_allclose(k, K, atol=1e-9)  # scaled from the 128x96 file to 64x48
    image, targets = LabelledFrameDataset(frames, W, H, geometry="normal_depth")[0]
    assert image.shape == (7, H, W) and targets.shape == (H, W)
    _, up = _floor_depth()
    seen = image[6] > 0
    assert seen.mean() > 0.3
    assert np.percentile(np.tensordot(up, image[3:6][:, seen], 1), 5) > 0.99
    assert LabelledFrameDataset(frames, W, H)[0][0].shape == (3, H, W)
    (tmp_path / "room" / "frame-000000.depth.png").unlink()
    with pytest.raises(ValueError, match="no readable depth") as info:
        LabelledFrameDataset(frames, W, H, geometry="normal_depth")[0]
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("mode", ["normal_depth", "gravity"])
def test_train_fine_tunes_a_geometry_checkpoint(tmp_path: Path, mode: str) -> None:
    from inseg_log.training import TrainConfig, train

    _write_rgbd_folder(tmp_path / "rooms" / "room")
    path = _geometry_checkpoint(tmp_path / "g.pt", mode=mode)
    config = TrainConfig(train_dirs=(tmp_path / "rooms",), epochs=1, steps_per_epoch=2,
                         batch_size=2, width=W, height=H, val_fraction=0.0, init=path,
                         output=tmp_path / "tuned.pt")  # fmt: skip
    result = train(config, progress=False)
    assert result.model.config.geometry == mode
    model, _ = load_checkpoint(tmp_path / "tuned.pt")
    assert model.config.in_channels == (7 if mode == "normal_depth" else 8)


@pytest.mark.parametrize("mode", ["normal_depth", "gravity"])
def test_unet_stage_feeds_the_surface_maps(tmp_path: Path, mode: str) -> None:
    """The stage's prediction equals the network run on geometry computed independently from
    the frame's depth."""
    from inseg_log.camera import frame_messages
    from inseg_log.config import build_config, pipeline_config_model
    from inseg_log.pipeline import Pipeline
    from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource
    from inseg_log.stage import FrameContext
    from inseg_log.stages.surface import SurfaceStage
    from inseg_log.stages.unet import PREDICTION, TRAINED_CLASS_IDS, UNetStage

    path = _geometry_checkpoint(tmp_path / "g.pt", mode=mode)
    table = (SurfaceStage, UNetStage)
    config = build_config(
        overrides=(f"unet.checkpoint={path}", "unet.runtime=torch", f"camera.width={W}",
                   f"camera.height={H}", "camera.depth_encoding=32FC1"),
        model=pipeline_config_model(table),
    )  # fmt: skip
    source = SyntheticSource(SyntheticConfig(seed=1000, frames=2, width=W, height=H))
    frame = source.frame(0)
    with Pipeline(table, config) as pipeline:
        result = pipeline.process(
            FrameContext(frame.index, frame.timestamp_ns), frame_messages(frame, "32FC1")
        )
    msg = result.runs["unet"].outputs[PREDICTION]
    got = np.frombuffer(msg.data, np.uint8).reshape(H, W)
    network = SegmentationNetwork.from_checkpoint(path, "cpu")
    geo = frame_geometry(frame.depth, frame.intrinsics.matrix(), mode)
    assert geo.shape[2] == (4 if mode == "normal_depth" else 5)
    probs, _ = network.predict(frame.color, False, geo)
    assert (TRAINED_CLASS_IDS[probs.argmax(0)] == got).mean() > 0.999


def test_shipped_geometry_network_is_a_builtin_choice(tmp_path: Path) -> None:
    """``unet.checkpoint=builtin-geometry`` names the shipped geometry network: <= 10 MB, the 9
    trained classes, trained and validated on rooms outside the evaluation seeds, and it sees
    geometry (a floor and a wall in front of the same grey give different classes)."""
    from inseg_log.eval_seeds import RESERVED_EVAL_SEEDS
    from inseg_log.stages.unet import BUILTIN_GEOMETRY_CHECKPOINT, UNetStageConfig, checkpoint_path

    path = checkpoint_path(UNetStageConfig(checkpoint="builtin-geometry"))
    assert path == BUILTIN_GEOMETRY_CHECKPOINT and path.stat().st_size <= 10 * 1024 * 1024
    model, ckpt = load_checkpoint(path)
    assert model.config.geometry == "normal_depth"
    seeds = set(ckpt["data"]["train"]["synthetic_seeds"]) | set(
        ckpt["data"]["val"]["synthetic_seeds"]
    )
    assert seeds and not seeds & set(RESERVED_EVAL_SEEDS)
    net = SegmentationNetwork(model, torch.device("cpu"))
    grey = np.full((240, 320, 3), 128, np.uint8)
    k = np.array([[285.0, 0, 159.5], [0, 285.0, 119.5], [0, 0, 1]])
    wall = frame_geometry(np.full((240, 320), 2.0, np.float32), k)
    v = np.arange(240, dtype=np.float64)[:, None].repeat(320, 1)
    floor_depth = np.where(v > 125, 1.2 * 285.0 / np.maximum(v - 119.5, 1e-3), 0).astype(np.float32)
    floor = frame_geometry(np.where(floor_depth < 5, floor_depth, 0).astype(np.float32), k)
    a = net.predict(grey, False, wall)[0][:, 150:230].argmax(0)
    b = net.predict(grey, False, floor)[0][:, 150:230].argmax(0)
    assert (a != b).mean() > 0.5
