"""Adapt the U-Net to your camera from unlabelled frames (batch-norm statistics, AdaBN)."""

from __future__ import annotations

import argparse
import itertools
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from inseg_log.errors import ConfigError, InputError, OutputError

#: Fewer adaptation frames than this get a note: per-batch statistics of a handful of views are
#: noisy (AdaBN means statistics of the target domain, not of a few views).
FEW_FRAMES = 32


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "sources",
        nargs="+",
        metavar="SOURCE",
        help="unlabelled frames of your camera, any source `record` reads "
        "(7scenes:PATH, tum:PATH, bag:FILE, mcap:FILE, realsense, ...)",
    )
    parser.add_argument("-o", "--output", type=Path, required=True, help="checkpoint (.pt)")
    parser.add_argument(
        "--init",
        default="builtin",
        metavar="CHECKPOINT",
        help="the network to adapt: builtin, builtin-rgb, builtin-geometry or "
        "a .pt file (default builtin)",
    )
    parser.add_argument(
        "--frames",
        type=int,
        metavar="N",
        help="read at most the first N frames of each source (default all)",
    )
    parser.add_argument(
        "--every",
        type=int,
        default=1,
        metavar="K",
        help="of those, use every K-th frame (default 1)",
    )
    parser.add_argument("--width", type=int, default=320, help="processing width (default 320)")
    parser.add_argument("--height", type=int, default=240, help="processing height (default 240)")
    parser.add_argument("--force", action="store_true", help="overwrite the checkpoint")
    parser.epilog = (
        "Only the network's normalisation statistics change (no labels, no training): then\n"
        "  inseg-log record SOURCE --set unet.checkpoint=OUTPUT -o run.mcap\n"
        "examples (the first after `inseg-log demo`):\n"
        "  inseg-log adapt mcap:runs/demo.mcap -o runs/adapted.pt\n"
        "  inseg-log adapt 7scenes:../shared/data/7scenes-redkitchen -o runs/kinect.pt\n"
        "  inseg-log adapt bag:capture.bag --every 5 -o runs/d435.pt"
    )
    parser.formatter_class = argparse.RawDescriptionHelpFormatter


def _init_path(name: str) -> Path:
    """The checkpoint file ``--init`` names (a shipped network's name or a path)."""
    from inseg_log.stages.unet import resolve_checkpoint

    return resolve_checkpoint(
        name, "--init", "builtin, builtin-rgb, builtin-geometry or a .pt file"
    )


def _frames(args: argparse.Namespace, counts: list[int]) -> Iterator[Any]:
    """The frames of every source in turn (``--frames``, ``--every``), counted in ``counts``;
    a source that cannot give a frame, gives none, or never ends is a one-line error."""
    from inseg_log.sources.errors import SourceError
    from inseg_log.sources.spec import open_source

    for spec in args.sources:
        source = open_source(spec, args.width, args.height, frames=args.frames)
        if getattr(source, "live", False) and args.frames is None:
            raise ConfigError(f"{spec} is a live camera: pass --frames N to say when to stop")
        counts.append(0)
        try:
            for frame in itertools.islice(source, 0, args.frames, args.every):
                counts[-1] += 1
                yield frame
        except SourceError as exc:
            raise InputError(f"{spec}: {exc}") from None
        if counts[-1] == 0:
            raise InputError(f"no frames in {spec}")


def _save(checkpoint: dict[str, Any], path: Path) -> None:
    """Write ``checkpoint`` atomically (a temporary file renamed into place; the folder is
    created). Through a file object, so the archive's inner name is fixed and the same
    checkpoint gives the same bytes (torch names it after the file name otherwise)."""
    import torch

    from inseg_log.recorder.writer import temporary_path

    tmp = temporary_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as handle:
            torch.save(checkpoint, handle)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:  # torch reports a failed write as RuntimeError
        raise OutputError(f"cannot write {path}: {getattr(exc, 'strerror', None) or exc}") from None
    finally:
        tmp.unlink(missing_ok=True)


def run(args: argparse.Namespace) -> int:
    from inseg_log.algorithms.unet import file_sha256, load_checkpoint
    from inseg_log.config import MAX_SIDE, MIN_SIDE
    from inseg_log.recorder.writer import check_output
    from inseg_log.sources.spec import parse_spec
    from inseg_log.stages.unet import BUILTIN_CHECKPOINTS
    from inseg_log.training.adapt import adapt_batch_norm, adapted_checkpoint, frame_inputs

    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"--frames must be >= 1, got {args.frames}")
    if args.every < 1:
        raise ConfigError(f"--every must be >= 1, got {args.every}")
    if not all(MIN_SIDE <= side <= MAX_SIDE for side in (args.width, args.height)):
        raise ConfigError(
            f"--width and --height must be {MIN_SIDE}-{MAX_SIDE}, got {args.width}x{args.height}"
        )
    init_path = _init_path(args.init)
    inputs: list[Path | str] = [p for p in (parse_spec(s)[1] for s in args.sources) if p]
    check_output(args.output, args.force, inputs=[*inputs, init_path])
    try:
        model, checkpoint = load_checkpoint(init_path)
    except ValueError as exc:
        raise InputError(f"--init: {exc}") from None
    counts: list[int] = []
    try:
        used = adapt_batch_norm(model, frame_inputs(_frames(args, counts), model))
    except ValueError as exc:  # frames of different sizes, or too small for the network
        raise InputError(str(exc)) from None
    record = {
        "sources": list(args.sources),
        "frames": used,
        "frames_per_source": counts,
        "every": args.every,
        "size": [args.width, args.height],
        "init": args.init if args.init in BUILTIN_CHECKPOINTS else str(init_path),
        "init_sha256": file_sha256(init_path),
    }
    _save(adapted_checkpoint(checkpoint, model, record), args.output)
    plural = "s" if used != 1 else ""
    per_source = ", ".join(f"{n} of {s}" for s, n in zip(args.sources, counts, strict=True))
    print(
        f"wrote {args.output}: batch-norm statistics of {args.init} re-estimated on {used} "
        f"frame{plural} ({per_source})"
    )
    if used < FEW_FRAMES:
        print(
            f"inseg-log adapt: note: only {used} frame{plural}: the statistics are those of very "
            "few views (a few hundred frames of the camera moving through a room are better)",
            file=sys.stderr,
        )
    print(f"use it: inseg-log record SOURCE --set unet.checkpoint={args.output} -o run.mcap")
    return 0
