"""Compare two recordings channel by channel, frame by frame, field by field."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", type=Path, help="recording A")
    parser.add_argument("b", type=Path, help="recording B (the reference for --rtol)")
    parser.add_argument("--stage", help="compare only the channels of this stage")
    parser.add_argument(
        "--frames", metavar="A:B", help="compare only frames A (incl.) to B (excl.)"
    )
    parser.add_argument(
        "--rtol", type=float, default=0.0, help="relative tolerance of float values (default 0)"
    )
    parser.add_argument(
        "--atol", type=float, default=0.0, help="absolute tolerance of float values (default 0)"
    )
    parser.add_argument(
        "--tol",
        action="append",
        default=[],
        metavar="PATTERN=SPEC",
        help="tolerance of a channel or field (fnmatch pattern; repeatable, the last match "
        "wins). SPEC: RTOL,ATOL (floats); partition[:MIN_ARI[,MAX_CHANGED]] (label images and "
        "id arrays as partitions, whatever the id numbering: e.g. /cluster/image=partition:0.99);"
        " pose:METRES[,ANGLE[deg|rad]] (e.g. /slam/pose=pose:0.001,0.1deg)",
    )
    parser.add_argument(
        "--ignore",
        action="append",
        default=[],
        metavar="TOPIC[.FIELD]",
        help="leave a channel or field out (fnmatch pattern; repeatable)",
    )
    parser.add_argument(
        "--include-timing",
        action="store_true",
        help="also compare /timing/* channels and wall_ms/cpu_ms fields",
    )
    parser.add_argument("--json", action="store_true", help="machine-readable report")


def run(args: argparse.Namespace) -> int:
    from inseg_log.replayer.diff import DiffOptions, diff_recordings, parse_tolerance, report_json
    from inseg_log.replayer.replay import FrameRange

    options = DiffOptions(
        rtol=args.rtol,
        atol=args.atol,
        tolerances=dict(parse_tolerance(t) for t in args.tol),
        ignore=tuple(args.ignore),
        stage=args.stage,
        frames=FrameRange.parse(args.frames) if args.frames else None,
        include_timing=args.include_timing,
    )
    report = diff_recordings(args.a, args.b, options)
    print(report_json(report) if args.json else report.format_text())
    return 0 if report.equal else 1
