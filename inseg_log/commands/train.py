"""Train the U-Net on labelled frames (synthetic rooms by default) and write a checkpoint."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from inseg_log.config import apply_overrides, format_validation_error
from inseg_log.errors import ConfigError, InputError, OutputExistsError

#: Synthetic training rooms use seeds from here on; evaluation seeds are below 1000.
TRAIN_SEED_BASE = 1000

_DATA_HELP = (
    "training data, repeatable: a folder of labelled sequences (7-Scenes layout with "
    ".class.png), nyuv2:FILE.mat[,split=train], sunrgbd:FOLDER, scannet:SCENE (or a folder of "
    "scenes), or synthetic[:rooms=N,frames=M] (rooms with seeds 1000, 1001, ...); "
    "default: synthetic with --rooms and --frames"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", nargs="*", type=str,
                        help="folders or dataset specs (same as --data)")
    parser.add_argument("--data", dest="data_specs", action="append", default=[],
                        metavar="SPEC", help=_DATA_HELP)
    parser.add_argument("--val", dest="val_specs", action="append", default=[], metavar="SPEC",
                        help="validation data (same forms as --data); default: hold out "
                        "val_fraction of the training sequences")
    parser.add_argument("-o", "--output", type=Path, required=True, help="checkpoint (.pt)")
    parser.add_argument("--init", type=Path, metavar="CHECKPOINT",
                        help="start from this checkpoint's weights (fine-tune on your data)")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run from OUTPUT.resume")
    parser.add_argument("--checkpoint-every", type=int, metavar="STEPS",
                        help="optimiser steps between writes of OUTPUT.resume (default 200)")
    parser.add_argument("--rooms", type=int, default=24, help="synthetic rooms (default data)")
    parser.add_argument("--frames", type=int, default=40, help="frames per synthetic room")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="TrainConfig field, e.g. --set lr=0.001")
    parser.add_argument("--force", action="store_true",
                        help="overwrite the checkpoint (and discard an interrupted run)")
    parser.epilog = (
        "examples:\n"
        "  inseg-log train -o unet.pt                                  # synthetic rooms\n"
        "  inseg-log train --data nyuv2:nyu_depth_v2_labeled.mat,split=train "
        "--val nyuv2:nyu_depth_v2_labeled.mat,split=test --init unet.pt -o nyu.pt\n"
        "  inseg-log train --data scannet:scans --data synthetic:rooms=8 -o mixed.pt\n"
        "  inseg-log train ... --resume        # after Ctrl-C or a crash: same options"
    )
    parser.formatter_class = argparse.RawDescriptionHelpFormatter


def _synthesize(root: Path, rooms: int, frames: int) -> list[Path]:
    from inseg_log.sources.sequence_writer import write_sequence
    from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource

    folders = []
    for i in range(rooms):
        seed = TRAIN_SEED_BASE + i
        folder = root / f"room-{seed}"
        config = SyntheticConfig(seed=seed, frames=frames, loop_frames=max(150, frames))
        write_sequence(SyntheticSource(config), folder)
        folders.append(folder)
        print(f"synthesized room {seed} ({i + 1}/{rooms})", flush=True)
    return folders


def _synthetic_options(spec: str, rooms: int, frames: int) -> tuple[int, int]:
    """``synthetic[:rooms=N,frames=M]`` -> (rooms, frames)."""
    _, _, rest = spec.partition(":")
    options: dict[str, Any] = {"rooms": rooms, "frames": frames}
    for part in filter(None, (p.strip() for p in rest.split(","))):
        key, sep, value = part.partition("=")
        if not sep or key not in options or not value.strip().isdigit() or int(value) < 1:
            raise ConfigError(f"invalid synthetic data option {part!r} in {spec!r}: use "
                              "synthetic:rooms=N,frames=M (positive integers)")
        options[key] = int(value)
    return options["rooms"], options["frames"]


def _resolve(specs: list[str], tmp: Path, rooms: int, frames: int, what: str) -> list[str]:
    """Check every spec and synthesize ``synthetic`` rooms; returns folder paths and specs."""
    from inseg_log.training.dataset import is_source_spec

    out: list[str] = []
    for n, spec in enumerate(specs):
        if spec.split(":", 1)[0].strip().lower() == "synthetic":
            r, f = _synthetic_options(spec, rooms, frames)
            out += [str(d) for d in _synthesize(tmp / f"{what}-{n}", r, f)]
        elif is_source_spec(spec):
            out.append(spec)
        elif not Path(spec).is_dir():
            raise InputError(f"training data folder not found: {spec} (a folder, or "
                             "nyuv2:/sunrgbd:/scannet:/synthetic: spec)")
        else:
            out.append(spec)
    return out


def run(args: argparse.Namespace) -> int:
    from inseg_log.recorder.writer import check_output
    from inseg_log.training.resume import resume_path
    from inseg_log.training.train import TrainConfig, train

    resume_file = resume_path(args.output)
    check_output(args.output, args.force)  # before hours of training, not after
    if args.resume and not resume_file.is_file():
        raise InputError(f"nothing to resume: {resume_file} does not exist")
    if resume_file.is_file() and not args.resume:
        if not args.force:
            raise OutputExistsError(
                f"{resume_file} holds an interrupted run: pass --resume to continue it or "
                "--force to start over"
            )
        resume_file.unlink()
    if args.init is not None and not args.init.is_file():
        raise InputError(f"checkpoint not found: {args.init}")
    if args.init is not None and any(o.strip().startswith("unet.") for o in args.overrides):
        raise InputError("--set unet.*: with --init the network is the checkpoint's (its "
                         "architecture and inputs); drop the unet overrides or --init")
    specs = list(args.data) + list(args.data_specs)
    with tempfile.TemporaryDirectory(prefix="inseg-train-") as tmp:
        train_dirs = _resolve(specs or ["synthetic"], Path(tmp), args.rooms, args.frames, "train")
        val_dirs = _resolve(args.val_specs, Path(tmp), args.rooms, args.frames, "val")
        # the nested sections exist so that --set unet.KEY=... / augment.KEY=... find them
        base: dict[str, Any] = {"train_dirs": train_dirs, "val_dirs": val_dirs,
                                "output": str(args.output), "epochs": args.epochs,
                                "unet": {}, "augment": {}}
        if args.init is not None:
            base["init"] = str(args.init)
        if args.checkpoint_every is not None:
            base["checkpoint_every"] = args.checkpoint_every
        try:
            config = TrainConfig.model_validate(apply_overrides(base, args.overrides))
        except ValidationError as exc:
            raise ConfigError(format_validation_error(exc, "train: ")) from None
        try:
            result = train(config, progress=True, resume=args.resume)
        except (ValueError, FileNotFoundError) as exc:
            raise InputError(str(exc).splitlines()[0]) from None
        except KeyboardInterrupt:
            print(f"interrupted; state saved in {resume_file}: rerun the same command with "
                  "--resume to continue", file=sys.stderr)
            raise
    summary = f", validation mIoU {result.final_miou:.3f}" if result.metrics else ""
    print(f"wrote {args.output}{summary}")
    return 0
