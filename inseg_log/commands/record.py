"""Record a source through the pipeline into an MCAP file."""

from __future__ import annotations

import argparse
import math
import signal
import sys
from pathlib import Path

from inseg_log.commands.common import add_config_options, command_line, config_from_args
from inseg_log.commands.progress import FrameProgress, print_summary
from inseg_log.errors import ConfigError
from inseg_log.sources.spec import open_source, parse_spec


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "source",
        help="synthetic[:seed=N,frames=F] | tum:PATH | icl:PATH | "
        "7scenes:PATH | mcap:PATH | bag:PATH | realsense | nyuv2:FILE.mat[,split=test] | "
        "sunrgbd:PATH | scannet:PATH (docs/datasets.md)",
    )
    parser.add_argument("-o", "--output", type=Path, required=True, help="output .mcap")
    parser.add_argument("--frames", type=int, help="record only the first N frames")
    parser.add_argument(
        "--paced",
        action="store_true",
        help="play the source at its native frame rate (live behaviour)",
    )
    parser.add_argument("--speed", type=float, default=1.0, help="speed factor with --paced")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--rerun",
        nargs="?",
        const="spawn",
        metavar="PATH.rrd|spawn|serve",
        help="also show the run in rerun: spawn a viewer (default), write an .rrd, or serve it "
        "over gRPC (127.0.0.1 unless --rerun-bind; kept serving after the run until Ctrl-C)",
    )
    from inseg_log.commands.view import add_serve_options

    add_serve_options(parser, prefix="rerun-")
    add_config_options(parser)


def run(args: argparse.Namespace) -> int:
    from inseg_log.recorder.record import Recorder
    from inseg_log.recorder.writer import check_output

    config = config_from_args(args)
    from inseg_log.warmup import start_warmup

    start_warmup(say=lambda text: print(f"inseg-log record: {text}", file=sys.stderr))
    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"--frames must be >= 1, got {args.frames}")
    if not (math.isfinite(args.speed) and args.speed > 0):
        raise ConfigError(f"--speed must be a positive number, got {args.speed}")
    _, source_path, _ = parse_spec(args.source)
    check_output(args.output, args.force, inputs=[source_path] if source_path else [])
    source = open_source(
        args.source,
        config.camera.width,
        config.camera.height,
        frames=args.frames,
        paced=args.paced,
        speed=args.speed,
    )
    live = bool(getattr(source, "live", False))
    progress = FrameProgress(total=_length(source), enabled=not args.no_progress)
    on_frame = progress.update
    viewer = None
    if args.rerun:
        from inseg_log.replayer.viewer import make_live_viewer

        if args.rerun not in ("spawn", "serve"):
            check_output(Path(args.rerun), args.force)
        if args.rerun == "spawn":
            from inseg_log.commands.common import require_display

            require_display()
        from inseg_log.commands.view import serve_options_from

        viewer = make_live_viewer(args.rerun, serve=serve_options_from(args, "rerun-"))

        def on_frame(ctx, inputs, result):  # type: ignore[no-redef]
            progress.update(ctx, inputs, result)
            viewer(ctx, inputs, result)

    recorder = Recorder(
        source,
        config,
        args.output,
        command=command_line(),
        force=args.force,
        live=live,
        on_frame=on_frame,
        run=_run_context(config),
    )
    with progress:
        try:
            summary = recorder.run_all()
        finally:
            if viewer is not None:
                viewer.finish()
    print_summary(summary, progress.first_done)
    if viewer is not None:  # a gRPC server keeps serving the finished run until Ctrl-C
        viewer.close(keep_serving=not summary.interrupted)
    if summary.failed_frames:  # frames a stage could not process: recorded as skipped
        failed = summary.failed_frames
        shown = "; ".join(f"frame {f}: {why}" for f, why in failed[:3])
        more = f" (+{len(failed) - 3} more)" if len(failed) > 3 else ""
        print(f"  skipped by a stage: {shown}{more}")
    if args.frames is not None and summary.frames < args.frames and not summary.interrupted:
        print(f"  the source ended after {summary.frames} frames (--frames {args.frames})")
    if summary.signal == signal.SIGTERM:
        return 143  # 128 + SIGTERM, as a shell reports a terminated process
    if summary.interrupted:
        return 0 if live else 130
    return 0


def _length(source: object) -> int | None:
    try:
        return len(source)  # type: ignore[arg-type]
    except TypeError:
        return None


def _run_context(config):
    from inseg_log.stages.context import make_run_context

    return make_run_context(config)
