"""Compare our SLAM with Open3D's tensor SLAM side by side: aligned ATE, time per frame, ratio.

inseg-log bench-slam SOURCE [SOURCE ...] [--frames N] [--json OUT] [--no-open3d] [--set slam.K=V]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from inseg_log.commands.common import add_config_options, command_line, config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "sources",
        nargs="+",
        metavar="SOURCE",
        help="sources with ground-truth poses: 7scenes:PATH | tum:PATH | icl:PATH | "
        "synthetic:seed=N (use training seeds, >= 1000)",
    )
    parser.add_argument("--frames", type=int, default=200, help="frames per source (default 200)")
    parser.add_argument("--width", type=int, default=320, help="processing width (default 320)")
    parser.add_argument("--height", type=int, default=240, help="processing height (default 240)")
    parser.add_argument("--json", type=Path, metavar="OUT", help="write the results as JSON")
    parser.add_argument(
        "--no-open3d", action="store_true", help="run our SLAM only (no Open3D baseline)"
    )
    add_config_options(parser)


def run(args: argparse.Namespace) -> int:
    from inseg_log.errors import InputError, InsegError
    from inseg_log.replayer.slam_benchmark import compare, format_results
    from inseg_log.sources.spec import open_source

    if args.frames <= 0:
        raise InputError("--frames must be > 0")
    config = config_from_args(args).slam
    results = []
    for spec in args.sources:
        source = open_source(spec, args.width, args.height, frames=args.frames)
        frames = list(source)
        try:
            results.append(
                compare(spec, frames, config, open3d=not args.no_open3d,
                        log=lambda m: print(m, file=sys.stderr))
            )  # fmt: skip
        except ValueError as exc:
            raise InputError(str(exc)) from None
        except RuntimeError as exc:
            raise InsegError(str(exc)) from None
    print(format_results(results))
    if args.json:
        doc = {
            "command": command_line(),
            "load_average": list(os.getloadavg()),
            "cpu_count": os.cpu_count(),
            "slam_config": config.model_dump(mode="json"),
            "sequences": results,
        }
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 0
