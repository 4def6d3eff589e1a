"""Label-free adaptation of the network to a camera: re-estimated batch-norm statistics (AdaBN).

Li, Wang, Shi, Liu, Hou, "Revisiting Batch Normalization For Practical Domain Adaptation"
(ICLR workshop 2017). A network normalises each layer's activations with statistics of the
domain it was trained on (here: synthetic rooms). Re-estimating those statistics on unlabelled
frames of the target camera moves the normalisation to that domain. No labels, no gradient, and
no weight changes: only each ``BatchNorm2d``'s running mean and variance.

The frames go through exactly the U-Net stage's input path (``frame_geometry`` computes the
geometry channels as the surface stage does, ``network_input`` stacks them after the RGB).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import torch
from torch import nn

from inseg_log.algorithms.unet import UNet, network_input
from inseg_log.training.geometry import frame_geometry

#: Frames per forward pass while the statistics are estimated.
ADAPT_BATCH = 8


def batch_norm_layers(model: nn.Module) -> list[nn.BatchNorm2d]:
    """The model's ``BatchNorm2d`` layers, in module order."""
    return [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]


def frame_inputs(frames: Iterable[Any], model: UNet) -> Iterator[np.ndarray]:
    """The (C, H, W) float32 network input of each frame (``inseg_log.frame.Frame``: colour,
    depth in metres, intrinsics), as the U-Net stage builds it for ``model``."""
    mode = model.config.geometry
    for frame in frames:
        geometry = None
        if mode != "none":
            geometry = frame_geometry(frame.depth, frame.intrinsics.matrix(), mode)
        yield network_input(frame.color, geometry, model.config)


def adapt_batch_norm(
    model: UNet, inputs: Iterable[np.ndarray], batch_size: int = ADAPT_BATCH
) -> int:
    """Replace every batch-norm layer's running statistics by those of ``inputs``.

    Args:
        model: the network; its weights are left as they are.
        inputs: (C, H, W) float32 network inputs (``frame_inputs``), all of one size, in order.
        batch_size: frames per forward pass.

    The frames go through the network in batches of ``batch_size`` in order (a shorter
    remainder joins the last full batch, so no batch is smaller than ``batch_size`` unless all
    frames are fewer). Each layer's running mean becomes the average of its per-batch means and
    its running variance the average of its per-batch (unbiased) variances: PyTorch's
    cumulative average (``momentum=None``). That variance is the within-batch one, a few per cent
    below the variance over all frames when consecutive frames look alike. The model is left in
    eval mode with its momenta as they were. Returns the number of frames used; raises
    ValueError (the statistics then unchanged) when there is none or two differ in shape.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    layers = batch_norm_layers(model)
    if not layers:
        raise ValueError("the network has no batch-norm layers to adapt")
    saved = [
        (layer.momentum, layer.running_mean.clone(), layer.running_var.clone(),
         layer.num_batches_tracked.clone())
        for layer in layers
    ]  # fmt: skip
    for layer in layers:
        layer.reset_running_stats()
        layer.momentum = None  # cumulative average over the batches
    model.eval()
    for layer in layers:
        layer.train()
    used = 0
    shape: tuple[int, ...] | None = None
    pending: list[np.ndarray] = []

    def forward(batch: list[np.ndarray]) -> None:
        with torch.no_grad():
            model(torch.from_numpy(np.stack(batch)))

    done = False
    try:
        for x in inputs:
            if shape is None:
                shape = x.shape
            elif x.shape != shape:
                raise ValueError(f"frame {used} is {x.shape[1:]}, the first was {shape[1:]}")
            pending.append(x)
            used += 1
            if len(pending) == 2 * batch_size:  # keep one batch back for a short remainder
                forward(pending[:batch_size])
                del pending[:batch_size]
        if used == 0:
            raise ValueError("no frames to adapt on")
        forward(pending)
        done = True
    finally:
        model.eval()
        for layer, (momentum, mean, var, count) in zip(layers, saved, strict=True):
            layer.momentum = momentum
            if not done:  # leave the network as it was
                layer.running_mean.copy_(mean)
                layer.running_var.copy_(var)
                layer.num_batches_tracked.copy_(count)
    return used


def adapted_checkpoint(
    checkpoint: dict[str, Any], model: UNet, adaptation: dict[str, Any]
) -> dict[str, Any]:
    """The checkpoint dictionary ``checkpoint`` (as ``load_checkpoint`` returns it) with the
    adapted model's state and an ``adaptation`` record (method, sources, frames, ...); a
    previous adaptation is kept under ``adaptation.previous``."""
    out = dict(checkpoint)
    out["model_state"] = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    record = {"method": "adabn", **adaptation}
    if "adaptation" in checkpoint:
        record["previous"] = checkpoint["adaptation"]
    out["adaptation"] = record
    return out
