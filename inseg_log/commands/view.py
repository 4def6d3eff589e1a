"""View a recording in rerun: save an .rrd, spawn a viewer or serve it over gRPC."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_serve_options(parser: argparse.ArgumentParser, prefix: str = "") -> None:
    """``--bind``, ``--port`` and ``--server-memory-limit`` (``prefix`` e.g. "rerun-")."""
    from inseg_log.replayer.viewer_serve import DEFAULT_BIND, DEFAULT_MEMORY_LIMIT, DEFAULT_PORT

    parser.add_argument(
        f"--{prefix}bind",
        default=DEFAULT_BIND,
        metavar="ADDRESS",
        help=f"address the gRPC server listens on (default {DEFAULT_BIND}: this machine only; "
        "anything else exposes the recording, unauthenticated, to that network)",
    )
    parser.add_argument(
        f"--{prefix}port",
        type=int,
        metavar="PORT",
        help=f"gRPC server port (default {DEFAULT_PORT} when free, else a free port; "
        "0: any free port)",
    )
    parser.add_argument(
        f"--{prefix}server-memory-limit" if prefix else "--server-memory-limit",
        default=DEFAULT_MEMORY_LIMIT,
        metavar="SIZE",
        help=f"data the server buffers for late viewers at most, oldest dropped first "
        f"(default {DEFAULT_MEMORY_LIMIT}; e.g. 500MB, 25%%)",
    )


def serve_options_from(args: argparse.Namespace, prefix: str = ""):
    from inseg_log.replayer.viewer_serve import ServeOptions, check_bind

    key = prefix.replace("-", "_")
    return ServeOptions(
        bind=check_bind(getattr(args, f"{key}bind")),
        port=getattr(args, f"{key}port"),
        memory_limit=getattr(args, f"{key}server_memory_limit"),
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from inseg_log.replayer.viewer import ViewerConfig

    parser.add_argument("recording", type=Path, help="an inseg-log .mcap recording")
    target = parser.add_mutually_exclusive_group()
    target.add_argument("--save", type=Path, metavar="OUT.rrd", help="write an .rrd file")
    target.add_argument("--spawn", action="store_true", help="open a rerun viewer (default)")
    target.add_argument(
        "--serve",
        action="store_true",
        help="host a gRPC server viewers connect to (127.0.0.1 unless --bind), until Ctrl-C",
    )
    parser.add_argument(
        "--frames", metavar="A:B", help="frame indices A (inclusive) to B (exclusive); A: and :B"
    )
    defaults = ViewerConfig()
    parser.add_argument(
        "--every",
        type=int,
        default=1,
        metavar="N",
        help="log every N-th frame of the selection (long recordings; the map still fuses all)",
    )
    parser.add_argument(
        "--max-points",
        type=int,
        default=defaults.map_points,
        metavar="N",
        help=f"points of each map colouring logged at most (default {defaults.map_points})",
    )
    parser.add_argument(
        "--map-every",
        type=int,
        default=defaults.map_every,
        metavar="N",
        help=f"log the map every N-th logged frame and on the last (default {defaults.map_every})",
    )
    parser.add_argument(
        "--label-budget",
        type=int,
        default=defaults.label_budget,
        metavar="N",
        help=f"text labels in the 3D view at most, largest first (default {defaults.label_budget})",
    )
    parser.add_argument(
        "--segment-labels",
        action="store_true",
        help="label every segment centroid with its cluster (default: one label per cluster)",
    )
    parser.add_argument(
        "--timeline",
        choices=("auto", "frame", "source_time"),
        default="auto",
        help="timeline shown first; auto: source_time when the source has real timestamps",
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing --save file")
    add_serve_options(parser)


def viewer_config_from(args: argparse.Namespace):
    from inseg_log.errors import ConfigError
    from inseg_log.replayer.viewer import ViewerConfig

    if args.label_budget < 0:
        raise ConfigError(f"--label-budget {args.label_budget}: expected >= 0")
    for name in ("every", "max_points", "map_every"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')} {getattr(args, name)}: expected >= 1")
    return ViewerConfig(
        every=args.every,
        map_points=args.max_points,
        map_every=args.map_every,
        segment_labels=args.segment_labels,
        label_budget=args.label_budget,
        timeline=args.timeline,
    )


def run(args: argparse.Namespace) -> int:
    from inseg_log.replayer.viewer import Sink, parse_frame_range, view_recording
    from inseg_log.replayer.viewer_serve import wait_for_stop

    frames = parse_frame_range(args.frames)
    _check_frames(args.recording, args.frames, frames)
    config = viewer_config_from(args)
    tmp = None
    if args.save is not None:
        from inseg_log.errors import OutputError
        from inseg_log.recorder.writer import check_output, temporary_path
        from inseg_log.replayer.reader import Recording

        check_output(args.save, args.force, inputs=[args.recording])
        Recording.open(args.recording).close()  # a bad recording leaves no folder behind
        try:  # as every other output: a missing folder is made
            args.save.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"cannot write {args.save}: {exc.strerror or exc}") from None
        tmp = temporary_path(args.save)  # renamed to --save once complete
        sink = Sink(save=tmp)
    elif args.serve:
        sink = Sink(serve=serve_options_from(args))
    else:
        from inseg_log.commands.common import require_display

        require_display()
        sink = Sink(spawn=True)
    try:
        summary = view_recording(args.recording, sink, frames, config)
    except BaseException:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise
    if tmp is not None:
        tmp.replace(args.save)
    print(
        f"{summary.frames} frames in {summary.seconds:.1f} s "
        + (f"({summary.logged} logged, --every {args.every}) " if args.every > 1 else "")
        + f"({summary.frames_per_second:.1f} frames/s)"
        + (f" -> {args.save}" if args.save else ""),
        file=sys.stderr,
    )
    if summary.stream is not None:
        try:
            url = summary.server.url if summary.server else ""
            wait_for_stop(f"all frames sent; serving {url} until Ctrl-C (or SIGTERM)")
        finally:
            # rerun stops the server here once no viewer is connected; exiting closes it anyway.
            summary.stream.disconnect()
        print("server stopped", file=sys.stderr)
    return 0


def _check_frames(recording: Path, text: str | None, selection: slice) -> None:
    """Refuse empty or out-of-range ``--frames`` as replay, diff and eval do (ConfigError)."""
    from inseg_log.errors import ConfigError, RecordingError
    from inseg_log.replayer.reader import Recording
    from inseg_log.replayer.viewer import select_frames

    if text is None:
        return
    if ":" in text:
        from inseg_log.replayer.replay import FrameRange

        FrameRange.parse(text)  # empty (B <= A) or negative ranges
    with Recording.open(recording) as rec:
        frames = rec.frames
    if frames and not select_frames(frames, selection):
        raise RecordingError(
            f"--frames {text}: out of range: the recording's frames are "
            f"{frames[0]}..{frames[-1]} ({len(frames)} frames)"
        )
    if not frames:
        raise ConfigError(f"--frames {text}: {recording} has no frames")
