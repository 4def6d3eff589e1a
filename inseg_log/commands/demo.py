"""Run the whole pipeline on the embedded synthetic room and record it to runs/demo.mcap."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from inseg_log.commands.common import add_config_options, command_line, config_from_args
from inseg_log.commands.progress import FrameProgress, print_summary

DEFAULT_OUTPUT = Path("runs/demo.mcap")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "-o",
        "--output",
        type=Path,
        default=DEFAULT_OUTPUT,
        help=f"output recording (default {DEFAULT_OUTPUT}, replaced by each demo; any other "
        "existing file needs --force)",
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing --output")
    parser.add_argument("--frames", type=int, default=90, help="frames to record (default 90)")
    parser.add_argument("--room-seed", type=int, default=0, help="synthetic room seed")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_options(parser)


def run(args: argparse.Namespace) -> int:
    from inseg_log.recorder.record import Recorder
    from inseg_log.recorder.writer import check_output
    from inseg_log.sources.spec import open_source
    from inseg_log.stages.context import make_run_context

    config = config_from_args(args)
    from inseg_log.warmup import start_warmup

    start_warmup(say=lambda text: print(f"inseg-log demo: {text}", file=sys.stderr))
    force = args.force or args.output == DEFAULT_OUTPUT
    check_output(args.output, force)
    source = open_source(
        f"synthetic:seed={args.room_seed}",
        config.camera.width,
        config.camera.height,
        frames=args.frames,
    )
    print(
        f"inseg-log demo: synthetic room (seed {args.room_seed}), {args.frames} frames at "
        f"{config.camera.width}x{config.camera.height}"
    )
    progress = FrameProgress(total=args.frames, enabled=not args.no_progress)
    recorder = Recorder(
        source,
        config,
        args.output,
        command=command_line(),
        force=force,
        on_frame=progress.update,
        run=make_run_context(config),
    )
    with progress:
        summary = recorder.run_all()
    print_summary(summary, progress.first_done)
    print(f"next: inseg-log info {args.output}  |  inseg-log view {args.output} --save demo.rrd")
    if summary.signal == 15:  # SIGTERM: 128 + 15, as a shell reports it
        return 143
    return 130 if summary.interrupted else 0
