"""Adapt the U-Net to your camera from unlabelled frames (batch-norm statistics, AdaBN)."""

from __future__ import annotations

import argparse
import itertools
import os
import sys
from pathlib import Path

from inseg_log.errors import ConfigError, InputError, OutputError

#: Fewer adaptation frames than this get a note: per-batch statistics of a handful of views are
#: noisy (AdaBN estimates them over the whole target domain).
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


def _load_init(name: str):  # type: ignore[no-untyped-def]
    from inseg_log.algorithms.unet import file_sha256, load_checkpoint
    from inseg_log.stages.unet import BUILTIN_CHECKPOINTS

    path = BUILTIN_CHECKPOINTS.get(name) or Path(name)
    if not path.is_file():
        raise InputError(
            f"--init: no checkpoint at {path} (builtin, builtin-rgb, "
            "builtin-geometry or a .pt file)"
        )
    try:
        model, checkpoint = load_checkpoint(path)
    except ValueError as exc:
        raise InputError(f"--init: {exc}") from None
    return model, checkpoint, path, file_sha256(path)


def run(args: argparse.Namespace) -> int:
    import torch

    from inseg_log.recorder.writer import check_output, temporary_path
    from inseg_log.sources.spec import open_source, parse_spec
    from inseg_log.training.adapt import adapt_batch_norm, adapted_checkpoint, frame_inputs

    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"--frames must be >= 1, got {args.frames}")
    if args.every < 1:
        raise ConfigError(f"--every must be >= 1, got {args.every}")
    if args.width < 16 or args.height < 16:
        raise ConfigError(f"--width and --height must be >= 16, got {args.width}x{args.height}")
    paths = [parse_spec(s)[1] for s in args.sources]
    check_output(args.output, args.force, inputs=[p for p in paths if p])
    model, checkpoint, init_path, init_sha = _load_init(args.init)
    counts: list[int] = []

    def frames():  # type: ignore[no-untyped-def]
        for spec in args.sources:
            source = open_source(spec, args.width, args.height, frames=args.frames)
            counts.append(0)
            for frame in itertools.islice(source, 0, args.frames, args.every):
                counts[-1] += 1
                yield frame

    try:
        used = adapt_batch_norm(model, frame_inputs(frames(), model))
    except ValueError as exc:
        raise InputError(f"inseg-log adapt: {exc}") from None
    empty = [s for s, n in zip(args.sources, counts, strict=False) if n == 0]
    if empty:
        raise InputError(f"inseg-log adapt: no frames in {empty[0]}")
    out = adapted_checkpoint(
        checkpoint,
        model,
        {
            "sources": list(args.sources),
            "frames": used,
            "frames_per_source": counts,
            "every": args.every,
            "size": [args.width, args.height],
            "init": args.init if args.init.startswith("builtin") else str(init_path),
            "init_sha256": init_sha,
        },
    )
    tmp = temporary_path(args.output)
    try:
        torch.save(out, tmp)
        os.replace(tmp, args.output)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"cannot write {args.output}: {exc.strerror or exc}") from None
    per_source = ", ".join(f"{n} of {s}" for s, n in zip(args.sources, counts, strict=True))
    print(
        f"wrote {args.output}: batch-norm statistics of {args.init} re-estimated on {used} "
        f"frame{'s' if used != 1 else ''} ({per_source})"
    )
    if used < FEW_FRAMES:
        print(
            f"inseg-log adapt: note: only {used} frame{'s' if used != 1 else ''}: the statistics "
            f"are those of very few views (a few hundred frames of the camera moving through a "
            "room are better)",
            file=sys.stderr,
        )
    print(f"use it: inseg-log record SOURCE --set unet.checkpoint={args.output} -o run.mcap")
    return 0
