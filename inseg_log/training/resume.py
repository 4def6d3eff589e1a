"""Interruptible training: the resume file ``train`` writes periodically, and fine-tuning init.

``OUTPUT.resume`` (next to the checkpoint ``OUTPUT``) holds the model, optimiser and scheduler
states, the position (epoch, next step), the losses of the epoch so far and the finished
epochs' metrics. It is written atomically (temporary file + rename) every ``checkpoint_every``
optimiser steps, after every epoch and when training is interrupted (Ctrl-C), and removed once
the final checkpoint is written. Because data order and augmentation are seeded per (seed,
epoch[, item]) and training draws nothing from torch's RNG, a resumed run ends with the weights
an uninterrupted run would have had (bit-identical on the CPU).

A resume file is only accepted for the same training: the config must match except for the
folder paths (synthesized rooms live in a new temporary folder each run) and
``checkpoint_every``, and the data must have the same frame counts and synthetic seeds.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

RESUME_FORMAT = 1
#: Config fields that may differ between the interrupted and the resumed run.
_PATH_FIELDS = ("train_dirs", "val_dirs", "checkpoint_every")


def resume_path(output: Path) -> Path:
    """Where the resume file of checkpoint ``output`` lives (``OUTPUT.resume``)."""
    output = Path(output)
    return output.with_name(output.name + ".resume")


def _comparable_config(config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in _PATH_FIELDS}


def _comparable_data(data: dict[str, Any]) -> dict[str, Any]:
    return {
        split: (part.get("n_frames"), sorted(part.get("frames_per_sequence", {}).values()),
                part.get("synthetic_seeds"))
        for split, part in data.items()
        if isinstance(part, dict) and "n_frames" in part
    }  # fmt: skip


def save_resume(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` (plain Python values and tensors) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": RESUME_FORMAT, **state}, tmp)
    os.replace(tmp, path)


def load_resume(path: Path, config: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
    """Read a resume file and check it belongs to this training.

    Args:
        path: the resume file.
        config: ``TrainConfig.model_dump(mode="json")`` of the run that resumes.
        data: its data description (``train.describe_data`` per split).

    Raises:
        FileNotFoundError: no resume file.
        ValueError: not a resume file, or one written for a different config or data
            (one line naming the differing fields).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"nothing to resume: {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        raise ValueError(f"{path} is not an inseg-log training resume file") from None
    if not isinstance(state, dict) or state.get("format") != RESUME_FORMAT:
        raise ValueError(f"{path} is not an inseg-log training resume file")
    old, new = _comparable_config(state["config"]), _comparable_config(config)
    differ = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if differ:
        raise ValueError(
            f"{path} was written by a training with other settings ({', '.join(differ)}); "
            "resume with the same options or pass --force to start over"
        )
    if _comparable_data(state["data"]) != _comparable_data(data):
        raise ValueError(
            f"{path} was written for other training data (frame counts or seeds differ); "
            "resume with the same data or pass --force to start over"
        )
    return state
