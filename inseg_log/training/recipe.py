"""The recipe of the shipped U-Net checkpoint: domain-randomised training on synthetic rooms.

Data: rooms rendered by ``inseg_log.training.recipe_data`` (class and instance images); every
training crop goes through ``inseg_log.training.augment.randomize`` (optionally with real photos
as textures, e.g. the unlabelled 7-Scenes sample). Validation: separate synthetic rooms (seeds
outside ``inseg_log.eval_seeds.RESERVED_EVAL_SEEDS`` and outside the training seeds), both as
rendered ("clean") and randomised with a fixed seed ("dr"); the checkpoint kept is the one with
the best mean of the two validation mIoUs. The real NYU frames are never read here.

After training, a softmax temperature is fitted on the clean + dr validation pixels
(``inseg_log.training.calibration``) and stored in the checkpoint as ``temperature``.

Usage::

    python -m inseg_log.training.recipe --train /tmp/train --val /tmp/val -o unet.pt \
        --steps 1600 [--init inseg_log/assets/unet_synthetic.pt] [--textures DIR] \
        [--geometry normal_depth|gravity]

With ``--geometry normal_depth`` the network also sees each pixel's camera-frame normal and depth
(``unet.geometry_input``, computed from the rendered depth exactly as the pipeline's surface
stage computes it); an RGB ``--init`` checkpoint gets zero-initialised geometry weights
(``unet.add_geometry_inputs``). Training depth gets real-sensor noise and holes
(``augment.randomize_depth``, share ``--p-depth-noise``) and a global scale drawn log-uniformly
in ``--depth-scale`` (synthetic rooms are smaller than real ones). ``--geometry gravity`` gives the
normal in a gravity-aligned frame estimated from the frame's own normals and the height above the
floor instead (``gravity.gravity_geometry``); a ``normal_depth`` ``--init`` keeps its weights and
gets a zero-initialised height channel.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from inseg_log.algorithms.unet import (
    CHECKPOINT_FORMAT,
    UNet,
    UNetConfig,
    add_geometry_inputs,
    file_sha256,
    load_checkpoint,
)
from inseg_log.classes import TRAINED_CLASSES
from inseg_log.training.augment import (
    DomainRandomConfig,
    TextureBank,
    randomize_depth,
    randomize_rgbd,
)
from inseg_log.training.dataset import class_ids_to_targets, sequence_seed
from inseg_log.training.geometry import frame_geometry, read_depth_file
from inseg_log.training.train import (
    confusion_matrix,
    inverse_sqrt_weights,
    iou_per_class,
    training_loss,
)


def list_frames(root: Path) -> list[Path]:
    """Colour images (``frame-*.color.png``) with class and instance images under ``root``."""
    frames = sorted(Path(root).rglob("frame-*.color.png"))
    return [
        f for f in frames
        if f.with_name(f.name.replace(".color.", ".class.")).is_file()
        and f.with_name(f.name.replace(".color.", ".instance.")).is_file()
    ]  # fmt: skip


def read_frame(color_path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 RGB, (H, W) uint8 targets, (H, W) uint16 instance ids of one frame."""
    color = cv2.imread(str(color_path), cv2.IMREAD_COLOR)[..., ::-1]
    cls = cv2.imread(str(color_path).replace(".color.", ".class."), cv2.IMREAD_UNCHANGED)
    inst = cv2.imread(str(color_path).replace(".color.", ".instance."), cv2.IMREAD_UNCHANGED)
    return np.ascontiguousarray(color), class_ids_to_targets(cls), inst


def network_item(color: np.ndarray, geometry: np.ndarray | None) -> np.ndarray:
    """(H, W, C) float32 network input of one crop: RGB in [0, 255] (then geometry)."""
    x = color.astype(np.float32)
    return x if geometry is None else np.concatenate([x, geometry], axis=2)


def _batch(images: list[np.ndarray], targets: list[np.ndarray]) -> tuple[torch.Tensor, ...]:
    x = torch.from_numpy(np.stack(images).astype(np.float32)).permute(0, 3, 1, 2)
    return x.contiguous(memory_format=torch.channels_last), torch.from_numpy(
        np.stack(targets).astype(np.int64)
    )


def validation_sets(
    frames: list[Path],
    bank: TextureBank | None,
    config: DomainRandomConfig,
    geometry: str = "none",
) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """``clean`` (as rendered) and ``dr`` (randomised with seeds (999, i), full frame; depth
    noise and holes too) sets of (network input (H, W, C), targets) items."""
    clean, dr = [], []
    for i, path in enumerate(frames):
        color, targets, inst = read_frame(path)
        rng = np.random.default_rng([999, i])
        geo = geo_dr = None
        if geometry != "none":
            depth, k = read_depth_file(path, *color.shape[1::-1])
            geo = frame_geometry(depth, k, geometry)
            noisy = randomize_depth(depth, np.random.default_rng([998, i]))
            geo_dr = frame_geometry(noisy, k, geometry)
        clean.append((network_item(color, geo), targets))
        c, t, g = randomize_rgbd(color, targets, inst, geo_dr, rng, config, None, bank)
        dr.append((network_item(c, g), t))
    return {"clean": clean, "dr": dr}


def evaluate_set(
    model: UNet, items: list[tuple[np.ndarray, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Confusion (9, 9) over the labelled pixels of ``items``, and the (N, 9) logits and (N,)
    targets of every 7th labelled pixel (for calibration)."""
    model.eval()
    n = len(TRAINED_CLASSES)
    confusion = np.zeros((n, n), np.int64)
    logits_all, targets_all = [], []
    with torch.inference_mode():
        for start in range(0, len(items), 8):
            chunk = items[start : start + 8]
            x, t = _batch([c for c, _ in chunk], [tg for _, tg in chunk])
            logits, _ = model(x)
            pred = logits.argmax(1).numpy()
            confusion += confusion_matrix(pred, t.numpy(), n)
            valid = t.numpy() != 255
            logits_all.append(logits.permute(0, 2, 3, 1).numpy()[valid][::7])
            targets_all.append(t.numpy()[valid][::7])
    return confusion, np.concatenate(logits_all), np.concatenate(targets_all)


def _miou(confusion: np.ndarray) -> float:
    iou = iou_per_class(confusion)
    return float(np.nanmean(iou))


def save(path: Path, model: UNet, info: dict[str, Any]) -> None:
    """Checkpoint in the ``inseg_log.algorithms.unet.load_checkpoint`` format plus ``info``."""
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model_state": state,
        "unet_config": model.config.model_dump(mode="json"),
        "classes": list(TRAINED_CLASSES),
        "torch_version": str(torch.__version__),
        **info,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def write_calibrated(path: Path, temperature: float) -> None:
    """Fold ``temperature`` into the classifier of checkpoint ``path`` (in place) and record it
    as ``temperature`` (with ``temperature_folded: True``)."""
    from inseg_log.training.calibration import fold_temperature

    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    if checkpoint.get("temperature_folded"):
        raise ValueError(f"{path} already has a folded temperature")
    checkpoint["model_state"] = fold_temperature(checkpoint["model_state"], temperature)
    checkpoint["temperature"] = float(temperature)
    checkpoint["temperature_folded"] = True
    tmp = path.with_suffix(".tmp")
    torch.save(checkpoint, tmp)
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--train", type=Path)
    p.add_argument("--val", type=Path, required=True)
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--steps", type=int, default=1600)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--crop", type=int, nargs=2, default=(160, 120))
    p.add_argument("--lr", type=float, default=1.5e-3)
    p.add_argument("--init", type=Path, default=None, help="start from this checkpoint")
    p.add_argument("--textures", type=Path, default=None, help="folder of photos for textures")
    p.add_argument("--eval-every", type=int, default=200)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--val-stride", type=int, default=1, help="use every N-th validation frame")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--p-rendered", type=float, default=0.0,
                   help="share of crops that keep their rendered appearance (see augment.py)")
    p.add_argument("--geometry", choices=("none", "normal_depth", "gravity"), default=None,
                   help="network geometry inputs (default: those of --init, else none)")
    p.add_argument("--p-depth-noise", type=float, default=0.7,
                   help="share of training crops whose depth gets sensor noise and holes")
    p.add_argument("--depth-scale", type=float, nargs=2, default=(0.8, 2.0),
                   help="range of the global depth scale (log-uniform) of training crops")
    p.add_argument("--p-anomaly", type=float, default=0.0,
                   help="share of training crops with flat appearance anomalies (outlier "
                   "exposure, augment.OUTLIER)")
    p.add_argument("--p-color-dropout", type=float, default=0.0,
                   help="share of training crops whose colour is replaced by its mean "
                   "(modality dropout; needs geometry inputs)")
    p.add_argument("--oe-weight", type=float, default=0.5,
                   help="weight of the outlier-exposure loss on anomaly pixels")
    p.add_argument("--calibrate-only", action="store_true",
                   help="only fit and fold the temperature of OUTPUT (a finished run)")
    args = p.parse_args(argv)
    if args.calibrate_only:
        bank = TextureBank.from_folder(args.textures) if args.textures else None
        geometry = load_checkpoint(args.output)[0].config.geometry
        val = validation_sets(list_frames(args.val)[:: args.val_stride], bank,
                              DomainRandomConfig(), geometry)
        print(f"temperature {calibrate(args.output, val):.3f}")
        return 0
    if args.train is None:
        p.error("--train is required")

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    config = DomainRandomConfig()
    train_config = DomainRandomConfig(p_rendered=args.p_rendered, p_anomaly=args.p_anomaly,
                                      p_color_dropout=args.p_color_dropout)
    bank = TextureBank.from_folder(args.textures) if args.textures else None
    train_frames = list_frames(args.train)
    val_frames = list_frames(args.val)[:: args.val_stride]
    train_seeds = sorted({s for s in (sequence_seed(f.parent) for f in train_frames) if s})
    val_seeds = sorted({s for s in (sequence_seed(f.parent) for f in val_frames) if s})
    if set(train_seeds) & set(val_seeds):
        raise SystemExit("training and validation rooms overlap")
    counts = np.zeros(len(TRAINED_CLASSES), np.int64)
    for f in train_frames[::5]:
        t = read_frame(f)[1]
        counts += np.bincount(t.ravel(), minlength=256)[: len(counts)]
    weight = torch.from_numpy(inverse_sqrt_weights(counts, 10.0))
    init_info = None
    if args.init is not None:
        model, init_ckpt = load_checkpoint(args.init)
        model.train()
        init_info = {"sha256": file_sha256(args.init), "data": init_ckpt.get("data"),
                     "train_config": init_ckpt.get("train_config")}  # fmt: skip
        if args.geometry not in (None, model.config.geometry):
            try:
                model = add_geometry_inputs(model, args.geometry).train()
            except ValueError:
                raise SystemExit(
                    f"--init has {model.config.geometry} inputs, not {args.geometry}"
                ) from None
    else:
        model = UNet(UNetConfig(geometry=args.geometry or "none"))
    use_geometry = model.config.geometry != "none"
    val = validation_sets(val_frames, bank, config, model.config.geometry)
    model = model.to(memory_format=torch.channels_last)
    optimiser = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    warmup = max(1, args.steps // 20)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, args.steps - warmup)))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, factor)
    info: dict[str, Any] = {
        "train_config": {
            "recipe": "inseg_log.training.recipe", "steps": args.steps, "batch_size": args.batch,
            "crop": list(args.crop), "lr": args.lr, "seed": args.seed,
            "init": str(args.init) if args.init else None,
            "textures": str(args.textures) if args.textures else None,
            "geometry": model.config.geometry,
            "p_depth_noise": args.p_depth_noise if use_geometry else None,
            "depth_scale": list(args.depth_scale) if use_geometry else None,
            "oe_weight": args.oe_weight if args.p_anomaly > 0 else None,
        },
        "augment": train_config.model_dump(mode="json"),
        "data": {
            "train": {"roots": [str(args.train)], "n_frames": len(train_frames),
                      "synthetic_seeds": train_seeds},
            "val": {"roots": [str(args.val)], "n_frames": len(val_frames),
                    "synthetic_seeds": val_seeds},
            "class_weights": dict(zip(TRAINED_CLASSES, weight.tolist(), strict=True)),
        },
        "metrics": [],
        "init_checkpoint": init_info,
    }  # fmt: skip
    best = -1.0
    started = time.perf_counter()
    losses: list[float] = []
    order = np.random.default_rng(args.seed).permutation(
        np.resize(np.arange(len(train_frames)), args.steps * args.batch)
    )
    for step in range(args.steps):
        model.train()
        images, targets = [], []
        for k in range(args.batch):
            index = int(order[step * args.batch + k])
            color, tg, inst = read_frame(train_frames[index])
            rng = np.random.default_rng([args.seed, step, k])
            geo = None
            if use_geometry:
                depth, kmat = read_depth_file(train_frames[index], *color.shape[1::-1])
                if rng.random() < args.p_depth_noise:
                    depth = randomize_depth(depth, rng)
                geo = frame_geometry(depth, kmat, model.config.geometry)
                # depth and height (gravity) scale together: the room seen larger or smaller
                geo[..., 3:] *= np.float32(np.exp(rng.uniform(*np.log(args.depth_scale))))
            c, t, g = randomize_rgbd(color, tg, inst, geo, rng, train_config, tuple(args.crop),
                                     bank)  # fmt: skip
            images.append(network_item(c, g))
            targets.append(t)
        x, t = _batch(images, targets)
        logits, _ = model(x)
        loss = training_loss(logits, t, weight, args.oe_weight if args.p_anomaly > 0 else 0.0)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        scheduler.step()
        losses.append(float(loss.detach()))
        if (step + 1) % args.eval_every == 0 or step + 1 == args.steps:
            row: dict[str, Any] = {"step": step + 1, "train_loss": float(np.mean(losses)),
                                   "seconds": time.perf_counter() - started}  # fmt: skip
            losses = []
            for name, items in val.items():
                confusion, _, _ = evaluate_set(model, items)
                row[f"val_{name}_miou"] = _miou(confusion)
                row[f"val_{name}_iou"] = [None if np.isnan(v) else float(v)
                                          for v in iou_per_class(confusion)]  # fmt: skip
            row["val_miou"] = (row["val_clean_miou"] + row["val_dr_miou"]) / 2
            info["metrics"].append(row)
            print(json.dumps({k: v for k, v in row.items() if not k.endswith("_iou")}), flush=True)
            save(args.output.with_suffix(".last.pt"), model, info)
            if row["val_miou"] > best:
                best = row["val_miou"]
                info["selected_step"] = step + 1
                save(args.output, model, info)
    temperature = calibrate(args.output, val)
    print(f"selected step {info.get('selected_step')}, temperature {temperature:.3f}")
    return 0


def calibrate(path: Path, val: dict[str, list[tuple[np.ndarray, np.ndarray]]]) -> float:
    """Fit the softmax temperature of checkpoint ``path`` on the validation sets (clean + dr
    pixels pooled) and fold it into the checkpoint; returns T."""
    from inseg_log.training.calibration import fit_temperature

    model, _ = load_checkpoint(path)
    logits, labels = [], []
    for items in val.values():
        _, lg, lb = evaluate_set(model, items)
        logits.append(lg)
        labels.append(lb)
    temperature = fit_temperature(np.concatenate(logits), np.concatenate(labels))
    write_calibrated(path, temperature)
    return temperature


if __name__ == "__main__":
    raise SystemExit(main())
