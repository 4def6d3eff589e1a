"""Supervised training of the segmentation U-Net on the 9 trained classes (paper section 4,
"U-Net Training"; we train from scratch on synthetic rooms instead of fine-tuning VGG on SUN RGB-D).

Cross-entropy over ``TRAINED_CLASSES`` with novel classes and unknown ignored (``IGNORE_INDEX``),
AdamW with linear warm-up then cosine decay, seeded data order and augmentation, validation mIoU
per epoch. ``train`` writes a checkpoint read by ``inseg_log.algorithms.unet.load_checkpoint``.

Determinism: with the same config (including ``num_threads``) two runs on the CPU give
bit-identical weights. ``train`` seeds torch inside ``torch.random.fork_rng`` (the caller's global
RNG state is restored), enables ``torch.use_deterministic_algorithms`` and sets the thread count
for its duration only.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, model_validator
from tqdm import tqdm

from inseg_log.algorithms.unet import CHECKPOINT_FORMAT, UNet, UNetConfig, non_finite_tensors
from inseg_log.classes import CLASS_NAMES, NOVEL_CLASSES, TRAINED_CLASSES
from inseg_log.training.dataset import (
    IGNORE_INDEX,
    AugmentConfig,
    LabelledFrame,
    LabelledFrameDataset,
    find_labelled_frames,
    read_labelled_frame,
    sequence_seed,
)
from inseg_log.training.resume import load_resume, resume_path, save_resume


class TrainConfig(BaseModel):
    """What to train on and how."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    train_dirs: tuple[Path, ...] = Field(description="Roots of labelled sequences (recursive).")
    val_dirs: tuple[Path, ...] = Field(
        default=(), description="Separate validation roots; empty: split off val_fraction."
    )
    val_fraction: float = Field(
        default=0.1,
        ge=0.0,
        lt=1.0,
        description="Share of sequences (whole sequences when there are >= 2) held out for "
        "validation when val_dirs is empty.",
    )
    output: Path | None = Field(default=None, description="Checkpoint path; None: not saved.")
    epochs: int = Field(default=10, gt=0)
    steps_per_epoch: int | None = Field(
        default=None, gt=0, description="Optimiser steps per epoch; None: one pass over the data."
    )
    batch_size: int = Field(default=8, gt=0)
    lr: float = Field(default=3e-3, gt=0.0, description="Peak AdamW learning rate.")
    weight_decay: float = Field(default=1e-4, ge=0.0)
    warmup_fraction: float = Field(default=0.05, ge=0.0, lt=1.0, description="Linear warm-up.")
    seed: int = Field(default=0, ge=0)
    width: int = Field(default=320, gt=0, description="Frames are resampled to this width.")
    height: int = Field(default=240, gt=0, description="Frames are resampled to this height.")
    crop_width: int | None = Field(default=None, gt=0, description="Random training crop width.")
    crop_height: int | None = Field(default=None, gt=0, description="Random training crop height.")
    num_threads: int = Field(default=1, gt=0, description="torch CPU threads while training.")
    device: Literal["cpu", "cuda"] = "cpu"
    max_val_frames: int | None = Field(
        default=None, gt=0, description="Validate on an evenly spaced subset of this size."
    )
    unet: UNetConfig = Field(default_factory=UNetConfig)
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    class_weighting: Literal["none", "inverse_sqrt"] = Field(
        default="inverse_sqrt",
        description="Loss weight per class: 'inverse_sqrt' uses 1/sqrt(pixel frequency in the "
        "training frames), normalised to a pixel-weighted mean of 1 and capped at "
        "max_class_weight; 'none' is plain cross-entropy.",
    )
    max_class_weight: float = Field(default=10.0, ge=1.0)
    init: Path | None = Field(
        default=None,
        description="Checkpoint whose weights start the training (fine-tuning); its "
        "architecture replaces unet.",
    )
    checkpoint_every: int = Field(
        default=200, gt=0, description="Optimiser steps between writes of OUTPUT.resume."
    )

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if not self.train_dirs:
            raise ValueError("train_dirs is empty")
        if (self.crop_width is None) != (self.crop_height is None):
            raise ValueError("set both crop_width and crop_height or neither")
        if self.crop_width is not None and (
            self.crop_width > self.width or self.crop_height > self.height  # type: ignore[operator]
        ):
            raise ValueError("the crop must fit in width x height")
        return self


class EpochMetrics(BaseModel):
    """Training and validation figures after one epoch."""

    epoch: int
    train_loss: float
    val_loss: float
    val_miou: float = Field(description="Mean IoU over the trained classes present in val.")
    val_iou: dict[str, float | None] = Field(description="IoU per class; None: absent in val.")
    seconds: float = Field(description="Wall-clock seconds of the epoch (not used for control).")


@dataclass
class TrainResult:
    """Outcome of ``train``."""

    model: UNet
    metrics: list[EpochMetrics]
    checkpoint: Path | None
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def final_miou(self) -> float:
        """Validation mIoU after the last epoch."""
        return self.metrics[-1].val_miou


def split_train_val(
    frames: list[LabelledFrame], val_fraction: float
) -> tuple[list[LabelledFrame], list[LabelledFrame]]:
    """Hold out the last ``val_fraction`` of sequences (sorted by path), or of frames when there is
    one sequence. Returns (train, val); val is empty when ``val_fraction == 0``."""
    if val_fraction == 0.0:
        return list(frames), []
    sequences = sorted({f.sequence for f in frames})
    if len(sequences) >= 2:
        n_val = max(1, round(val_fraction * len(sequences)))
        held = set(sequences[-n_val:])
        return [f for f in frames if f.sequence not in held], [
            f for f in frames if f.sequence in held
        ]
    n_val = max(1, round(val_fraction * len(frames)))
    if n_val >= len(frames):
        raise ValueError(f"cannot hold out {n_val} of {len(frames)} frames for validation")
    return list(frames[:-n_val]), list(frames[-n_val:])


def confusion_matrix(predicted: np.ndarray, targets: np.ndarray, n_classes: int) -> np.ndarray:
    """(n_classes, n_classes) int64 counts [target, predicted] over pixels whose target is not
    ``IGNORE_INDEX``. ``predicted`` and ``targets`` are integer arrays of the same shape."""
    valid = targets != IGNORE_INDEX
    index = targets[valid].astype(np.int64) * n_classes + predicted[valid].astype(np.int64)
    return np.bincount(index, minlength=n_classes * n_classes).reshape(n_classes, n_classes)


def iou_per_class(confusion: np.ndarray) -> np.ndarray:
    """IoU = TP / (TP + FP + FN) per class (float64); NaN where the class is absent from both
    targets and predictions."""
    tp = np.diag(confusion).astype(np.float64)
    union = confusion.sum(0) + confusion.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / union, np.nan)


def masked_cross_entropy(
    logits: torch.Tensor, targets: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """Weighted mean cross-entropy over pixels whose target is not ``IGNORE_INDEX``.

    Args:
        logits: (B, C, H, W) float scores.
        targets: (B, H, W) int64 in 0..C-1 or ``IGNORE_INDEX``.
        weight: optional (C,) per-class weights (as ``torch.nn.functional.cross_entropy``).

    Returns:
        Scalar ``sum_u w[t_u] * -log softmax(logits_u)[t_u] / sum_u w[t_u]`` over labelled pixels;
        0 (with zero gradient, not NaN) when every pixel is ignored.
    """
    total = F.cross_entropy(
        logits, targets, weight=weight, ignore_index=IGNORE_INDEX, reduction="sum"
    )
    valid = targets != IGNORE_INDEX
    norm = valid.sum() if weight is None else weight[targets[valid]].sum()
    return total / norm.clamp(min=1e-12)  # total is 0 when no pixel is labelled


def uniform_cross_entropy(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Outlier exposure (Hendrycks et al. 2019): mean cross-entropy to the uniform distribution
    over the pixels of ``mask``.

    Args:
        logits: (B, C, H, W) float scores.
        mask: (B, H, W) bool, the outlier pixels.

    Returns:
        Scalar ``mean_u (logsumexp(logits_u) - mean_c logits_uc)``: at least log C, reached by
        the uniform softmax (minus log C it is the KL divergence from uniform); 0 with zero
        gradient when the mask is empty.
    """
    per_pixel = torch.logsumexp(logits, dim=1) - logits.mean(dim=1)
    count = mask.sum()
    return (per_pixel * mask).sum() / count.clamp(min=1)


def training_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    weight: torch.Tensor | None,
    oe_weight: float = 0.0,
) -> torch.Tensor:
    """Weighted cross-entropy on labelled pixels, plus (``oe_weight`` > 0) ``oe_weight`` x the
    outlier-exposure term on the anomaly pixels (targets ``augment.OUTLIER``, which the
    cross-entropy ignores). The loss of ``inseg-log train`` and of the shipped recipe."""
    from inseg_log.training.augment import OUTLIER

    outlier = targets == OUTLIER
    loss = masked_cross_entropy(logits, targets.masked_fill(outlier, IGNORE_INDEX), weight)
    if oe_weight > 0:
        loss = loss + oe_weight * uniform_cross_entropy(logits, outlier)
    return loss


def class_pixel_counts(dataset: LabelledFrameDataset) -> np.ndarray:
    """(n_trained,) int64 pixel count per trained class over all frames of ``dataset``."""
    counts = np.zeros(len(TRAINED_CLASSES), dtype=np.int64)
    for frame in dataset.frames:
        _, targets = read_labelled_frame(frame, dataset.width, dataset.height)
        counts += np.bincount(targets.ravel(), minlength=IGNORE_INDEX + 1)[: len(counts)]
    return counts


def inverse_sqrt_weights(counts: np.ndarray, max_weight: float) -> np.ndarray:
    """Class weights w_c = 1 / sqrt(f_c) with f_c the pixel frequency, scaled so that
    ``sum_c f_c w_c = 1`` and capped at ``max_weight`` (classes with no pixels get
    ``max_weight``). counts: (C,) int; returns (C,) float32."""
    freq = counts / max(1, counts.sum())
    with np.errstate(divide="ignore"):
        raw = np.where(freq > 0, 1.0 / np.sqrt(freq), np.inf)
    finite = np.isfinite(raw)
    raw = raw / (freq[finite] * raw[finite]).sum() if finite.any() else np.ones_like(freq)
    return np.minimum(raw, max_weight).astype(np.float32)


def _load_batch(
    dataset: LabelledFrameDataset, indices: np.ndarray, epoch: int, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    items = [dataset.item(int(i), epoch) for i in indices]
    images = torch.from_numpy(np.stack([im for im, _ in items]))
    targets = torch.from_numpy(np.stack([t for _, t in items]))
    return images.to(device).contiguous(memory_format=torch.channels_last), targets.to(device)


def epoch_order(n_items: int, n_needed: int, seed: int, epoch: int) -> np.ndarray:
    """Indices of the items of one epoch: concatenated seeded permutations of ``range(n_items)``
    truncated to ``n_needed``."""
    passes = math.ceil(n_needed / n_items)
    perms = [np.random.default_rng([seed, epoch, p]).permutation(n_items) for p in range(passes)]
    return np.concatenate(perms)[:n_needed]


def evaluate(
    model: UNet, dataset: LabelledFrameDataset, batch_size: int, device: torch.device
) -> tuple[float, np.ndarray]:
    """Mean masked cross-entropy (per batch, averaged) and the (9, 9) confusion matrix of
    ``model`` on ``dataset`` (no augmentation)."""
    model.eval()
    n_classes = model.config.n_classes
    confusion = np.zeros((n_classes, n_classes), dtype=np.int64)
    losses = []
    with torch.inference_mode():
        for start in range(0, len(dataset), batch_size):
            indices = np.arange(start, min(start + batch_size, len(dataset)))
            images, targets = _load_batch(dataset, indices, 0, device)
            logits, _ = model(images)
            losses.append(float(masked_cross_entropy(logits, targets)))
            predicted = logits.argmax(1).cpu().numpy()
            confusion += confusion_matrix(predicted, targets.cpu().numpy(), n_classes)
    return float(np.mean(losses)), confusion


def describe_data(frames: list[LabelledFrame], roots: tuple[Path, ...]) -> dict[str, Any]:
    """Folders, frame counts per sequence and synthetic seeds (from ``sequence.json``)."""
    counts: dict[str, int] = {}
    for frame in frames:
        counts[str(frame.sequence)] = counts.get(str(frame.sequence), 0) + 1
    seeds = sorted(s for s in (sequence_seed(Path(p)) for p in counts) if s is not None)
    return {
        "roots": [str(r) for r in roots],
        "n_frames": len(frames),
        "frames_per_sequence": counts,
        "synthetic_seeds": seeds,
    }


def save_checkpoint(
    path: Path,
    model: UNet,
    config: TrainConfig,
    data: dict[str, Any],
    metrics: list[EpochMetrics],
) -> None:
    """Write the checkpoint dictionary (float32 weights; see ``unet.load_checkpoint``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "model_state": state,
            "unet_config": model.config.model_dump(mode="json"),
            "train_config": config.model_dump(mode="json"),
            "data": data,
            "metrics": [m.model_dump(mode="json") for m in metrics],
            "classes": list(TRAINED_CLASSES),
            "class_names": list(CLASS_NAMES),  # the 13 GT ids (inseg_log.classes)
            "ignored_classes": ["unknown", *NOVEL_CLASSES],  # never seen by the loss
            "augment": config.augment.model_dump(mode="json"),
            "init": None if config.init is None else str(config.init),
            "torch_version": str(torch.__version__),
        },
        path,
    )


def _lr_factor(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def train(
    config: TrainConfig,
    progress: bool = True,
    resume: bool = False,
    on_step: Callable[[int], None] | None = None,
) -> TrainResult:
    """Train a U-Net on labelled frames and optionally save a checkpoint.

    Args:
        config: data, optimisation and architecture settings.
        progress: show a tqdm bar (loss, validation mIoU) and print per-epoch metrics.
        resume: continue from ``OUTPUT.resume`` (``inseg_log.training.resume``); needs
            ``config.output``.
        on_step: called with the number of optimiser steps done after each step.

    Returns:
        The trained model (eval mode, CPU), the per-epoch metrics and the checkpoint path.
    """
    if config.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("TrainConfig.device is 'cuda' but CUDA is not available")
    frames = [f for root in config.train_dirs for f in find_labelled_frames(root)]
    if not frames:
        roots = ", ".join(str(r) for r in config.train_dirs)
        raise ValueError(f"no labelled frames (frame-*.class.png with a colour image) in {roots}")
    if config.val_dirs:
        train_frames = frames
        val_frames = [f for root in config.val_dirs for f in find_labelled_frames(root)]
    else:
        train_frames, val_frames = split_train_val(frames, config.val_fraction)
    if not train_frames:
        raise ValueError(f"no labelled training frames under {config.train_dirs}")
    crop = None
    if config.crop_width is not None and config.crop_height is not None:
        crop = (config.crop_width, config.crop_height)
    geometry = _network_geometry(config)
    train_set = LabelledFrameDataset(
        train_frames, config.width, config.height, config.augment, crop, config.seed, geometry
    )
    if config.max_val_frames is not None and len(val_frames) > config.max_val_frames:
        keep = np.linspace(0, len(val_frames) - 1, config.max_val_frames).round().astype(int)
        val_frames = [val_frames[i] for i in keep]
    val_set = (
        LabelledFrameDataset(val_frames, config.width, config.height, geometry=geometry)
        if val_frames
        else None
    )
    data: dict[str, Any] = {
        "train": describe_data(train_frames, config.train_dirs),
        "val": describe_data(val_frames, config.val_dirs or config.train_dirs),
    }
    device = torch.device(config.device)
    steps = config.steps_per_epoch or math.ceil(len(train_set) / config.batch_size)
    weight = None
    counts = class_pixel_counts(train_set)
    if counts.sum() == 0:
        raise ValueError(
            f"the {len(train_set)} training frames hold no pixel of the trained classes "
            f"({', '.join(TRAINED_CLASSES)}): their labels do not fit inseg_log.classes"
        )
    if config.class_weighting == "inverse_sqrt":
        weights = inverse_sqrt_weights(counts, config.max_class_weight)
        data["train"]["class_pixels"] = dict(zip(TRAINED_CLASSES, counts.tolist(), strict=True))
        data["class_weights"] = dict(zip(TRAINED_CLASSES, weights.tolist(), strict=True))
        weight = torch.from_numpy(weights).to(device)
    oe_weight = config.augment.oe_weight if config.augment.p_anomaly > 0 else 0.0
    total_steps = steps * config.epochs

    threads_before = torch.get_num_threads()
    deterministic_before = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(config.num_threads)
    torch.use_deterministic_algorithms(True)
    metrics: list[EpochMetrics] = []
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            model = UNet(config.unet)
        if config.init is not None:
            model, config = _init_from(config)
        model = model.to(device=device, memory_format=torch.channels_last)
        optimiser = torch.optim.AdamW(
            model.parameters(), lr=config.lr, weight_decay=config.weight_decay
        )
        warmup = round(config.warmup_fraction * total_steps)
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimiser, lambda s: _lr_factor(s, total_steps, warmup)
        )
        resume_file = None if config.output is None else resume_path(config.output)
        start_epoch, start_step, start_losses = 0, 0, []
        if resume:
            if resume_file is None:
                raise ValueError("resuming needs the checkpoint path (output)")
            state = load_resume(resume_file, config.model_dump(mode="json"), data)
            model.load_state_dict(state["model_state"])
            optimiser.load_state_dict(state["optimiser_state"])
            scheduler.load_state_dict(state["scheduler_state"])
            metrics = [EpochMetrics.model_validate(m) for m in state["metrics"]]
            start_epoch, start_step = int(state["epoch"]), int(state["step"])
            start_losses = list(state["losses"])

        def snapshot(epoch: int, step: int, losses: list[float]) -> None:
            if resume_file is not None:
                save_resume(resume_file, {
                    "config": config.model_dump(mode="json"), "data": data,
                    "model_state": model.state_dict(), "optimiser_state": optimiser.state_dict(),
                    "scheduler_state": scheduler.state_dict(), "epoch": epoch, "step": step,
                    "losses": list(losses), "metrics": [m.model_dump(mode="json") for m in metrics],
                })  # fmt: skip

        bar = tqdm(
            total=total_steps, initial=start_epoch * steps + start_step, disable=not progress,
            desc="train", unit="step", dynamic_ncols=True,
        )  # fmt: skip
        val_text = "-"
        position = (start_epoch, start_step, start_losses)
        try:
            for epoch in range(start_epoch, config.epochs):
                started = time.perf_counter()
                model.train()
                order = epoch_order(len(train_set), steps * config.batch_size, config.seed, epoch)
                first = start_step if epoch == start_epoch else 0
                losses = list(start_losses) if epoch == start_epoch else []
                position = (epoch, first, losses)
                for step in range(first, steps):
                    indices = order[step * config.batch_size : (step + 1) * config.batch_size]
                    images, targets = _load_batch(train_set, indices, epoch, device)
                    logits, _ = model(images)
                    loss = training_loss(logits, targets, weight, oe_weight)
                    optimiser.zero_grad(set_to_none=True)
                    loss.backward()
                    optimiser.step()
                    scheduler.step()
                    losses.append(float(loss.detach()))
                    position = (epoch, step + 1, losses)
                    bar.update(1)
                    bar.set_postfix(loss=f"{losses[-1]:.3f}", val_miou=val_text, epoch=epoch)
                    done = epoch * steps + step + 1
                    if done % config.checkpoint_every == 0:
                        snapshot(epoch, step + 1, losses)
                    if on_step is not None:
                        on_step(done)
                metrics.append(
                    _epoch_metrics(model, val_set, config, device, epoch, losses, started)
                )
                position = (epoch + 1, 0, [])
                snapshot(epoch + 1, 0, [])
                miou = metrics[-1].val_miou
                val_text = "-" if math.isnan(miou) else f"{100 * miou:.1f}"
                bar.set_postfix(loss=f"{losses[-1]:.3f}", val_miou=val_text, epoch=epoch)
                if progress:
                    tqdm.write(_format_metrics(metrics[-1]))
        except KeyboardInterrupt:
            snapshot(*position)
            raise
        finally:
            bar.close()
    finally:
        torch.set_num_threads(threads_before)
        torch.use_deterministic_algorithms(deterministic_before)
    model = model.cpu().to(memory_format=torch.contiguous_format).eval()
    broken = non_finite_tensors(model.state_dict())
    if broken:  # load_checkpoint would refuse it: say so now and write nothing
        raise ValueError(
            f"training diverged: {len(broken)} tensors hold non-finite values (e.g. {broken[0]}); "
            "no checkpoint written: lower --set lr"
        )
    if config.output is not None:
        save_checkpoint(config.output, model, config, data, metrics)
        resume_path(config.output).unlink(missing_ok=True)
    return TrainResult(model=model, metrics=metrics, checkpoint=config.output, data=data)


def _network_geometry(config: TrainConfig) -> str:
    """The geometry inputs of the network trained (``--init``'s, else ``config.unet``'s)."""
    if config.init is None:
        return config.unet.geometry
    return _init_from(config)[0].config.geometry


def _init_from(config: TrainConfig) -> tuple[UNet, TrainConfig]:
    """The network of checkpoint ``config.init`` (fine-tuning) and the config with its
    architecture; one-line ValueError for a checkpoint of other classes or format."""
    from inseg_log.algorithms.unet import load_checkpoint

    assert config.init is not None
    try:
        model, _ = load_checkpoint(config.init)
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from None
    except (KeyError, RuntimeError) as exc:
        message = f"{config.init}: not a usable U-Net checkpoint ({exc})"
        raise ValueError(message.splitlines()[0]) from None
    return model, config.model_copy(update={"unet": model.config})


def _epoch_metrics(
    model: UNet,
    val_set: LabelledFrameDataset | None,
    config: TrainConfig,
    device: torch.device,
    epoch: int,
    losses: list[float],
    started: float,
) -> EpochMetrics:
    if val_set is None:
        val_loss, iou = float("nan"), np.full(len(TRAINED_CLASSES), np.nan)
    else:
        val_loss, confusion = evaluate(model, val_set, config.batch_size, device)
        iou = iou_per_class(confusion)
    present = iou[~np.isnan(iou)]
    return EpochMetrics(
        epoch=epoch,
        train_loss=float(np.mean(losses)),
        val_loss=val_loss,
        val_miou=float(present.mean()) if present.size else float("nan"),
        val_iou={
            name: None if np.isnan(v) else float(v)
            for name, v in zip(TRAINED_CLASSES, iou, strict=True)
        },
        seconds=time.perf_counter() - started,
    )


def _format_metrics(m: EpochMetrics) -> str:
    per_class = " ".join(
        f"{name}={'-' if v is None else f'{100 * v:.1f}'}" for name, v in m.val_iou.items()
    )
    return (
        f"epoch {m.epoch}: train loss {m.train_loss:.3f} val loss {m.val_loss:.3f} "
        f"val mIoU {100 * m.val_miou:.1f} [{per_class}]"
    )
