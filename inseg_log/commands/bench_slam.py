"""Compare our SLAM with Open3D's tensor SLAM side by side: aligned ATE, time per frame, ratio.

inseg-log bench-slam SOURCE [SOURCE ...] [--first N] [--frames N] [--calibrate-depth-scale N|A-B]
    [--also-raw] [--json OUT] [--no-open3d] [--set slam.K=V]
inseg-log bench-slam SOURCE [SOURCE ...] --blackout START:LENGTH[:RESUME] [--frames N] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from inseg_log.commands.common import add_config_options, command_line, config_from_args

if TYPE_CHECKING:
    from inseg_log.algorithms.slam import SlamConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "sources",
        nargs="+",
        metavar="SOURCE",
        help="sources with ground-truth poses: 7scenes:PATH | tum:PATH | icl:PATH | "
        "synthetic:seed=N (use training seeds, >= 1000)",
    )
    parser.add_argument(
        "--first",
        type=int,
        default=0,
        metavar="N",
        help="start at the source's frame N (0-based; both systems start at its ground-truth "
        "pose); with N > 0 the window of --frames frames must lie inside the sequence",
    )
    parser.add_argument(
        "--frames", type=int, default=200, help="frames per source from --first (default 200)"
    )
    parser.add_argument(
        "--calibrate-depth-scale",
        metavar="N|A-B",
        help="estimate slam.depth_scale per source on its frames 0..N-1 (or A..B) (our SLAM "
        "against the ground truth, similarity-alignment scale, iterated) and run the comparison "
        "with it; report on other frames (--first, --frames) for a held-out figure",
    )
    parser.add_argument(
        "--also-raw",
        action="store_true",
        help="where the depth scale is not 1, also run both systems on the unscaled depth",
    )
    parser.add_argument("--width", type=int, default=320, help="processing width (default 320)")
    parser.add_argument("--height", type=int, default=240, help="processing height (default 240)")
    parser.add_argument("--json", type=Path, metavar="OUT", help="write the results as JSON")
    parser.add_argument(
        "--no-open3d", action="store_true", help="run our SLAM only (no Open3D baseline)"
    )
    parser.add_argument(
        "--blackout",
        metavar="START:LENGTH[:RESUME]",
        help="instead: tracking loss and relocalisation. Frames 0..START-1 tracked, LENGTH dark "
        "frames (colour and depth zero), then on from frame RESUME (default START+LENGTH; "
        "earlier: back to a mapped view). Reports when tracking came back and the error after it "
        "against the ground truth and an uninterrupted run (our SLAM only)",
    )
    add_config_options(parser)


def _frame_range(text: str) -> tuple[int, int]:
    """``N`` -> (0, N - 1), ``A-B`` -> (A, B): an inclusive range of frames; InputError if bad."""
    from inseg_log.errors import InputError

    bad = InputError(
        f"--calibrate-depth-scale {text!r}: give N (frames 0..N-1) or A-B (frames A..B, A < B)"
    )
    try:
        parts = [int(p) for p in text.split("-")] if text.count("-") <= 1 else []
    except ValueError:
        raise bad from None
    if len(parts) == 1 and parts[0] > 0:
        return 0, parts[0] - 1
    if len(parts) == 2 and 0 <= parts[0] < parts[1]:
        return parts[0], parts[1]
    raise bad


def _window(
    spec: str, frames: list, first: int, count: int, calibrate: tuple[int, int] | None
) -> list:
    """The frames [first, first + count) of a source's ``frames``; InputError when outside."""
    from inseg_log.errors import InputError

    n = len(frames)
    if first >= n:
        raise InputError(f"{spec}: --first {first} is outside the sequence ({n} frames)")
    if first > 0 and first + count > n:
        raise InputError(
            f"{spec}: frames {first}-{first + count - 1} are outside the sequence ({n} frames)"
        )
    if calibrate is not None and calibrate[1] >= n:
        raise InputError(
            f"{spec}: calibration frames {calibrate[0]}-{calibrate[1]} are outside the "
            f"sequence ({n} frames)"
        )
    return frames[first : first + count]


def run(args: argparse.Namespace) -> int:
    from inseg_log.errors import InputError, InsegError
    from inseg_log.replayer.slam_benchmark import calibrate_depth_scale, compare, format_results
    from inseg_log.sources.spec import open_source

    if args.frames <= 0:
        raise InputError("--frames must be > 0")
    if args.first < 0:
        raise InputError("--first must be >= 0")
    calibrate = None
    if args.calibrate_depth_scale is not None:
        calibrate = _frame_range(args.calibrate_depth_scale)
    config = config_from_args(args).slam
    results = []

    def log(message: str) -> None:
        print(message, file=sys.stderr)

    if args.blackout is not None:
        return _run_blackouts(args, config)

    for spec in args.sources:
        need = max(args.first + args.frames, calibrate[1] + 1 if calibrate else 0)
        frames = list(open_source(spec, args.width, args.height, frames=need))
        window = _window(spec, frames, args.first, args.frames, calibrate)
        cfg, calibration = config, None
        try:
            if calibrate is not None:
                a, b = calibrate
                calibration = calibrate_depth_scale(spec, frames[a : b + 1], config, log=log)
                last = args.first + len(window) - 1
                calibration.update(
                    first_frame=a,
                    last_frame=b,
                    held_out=b < args.first or a > last,  # no reported frame chose the scale
                )
                cfg = config.model_copy(update={"depth_scale": calibration["depth_scale"]})
                scale = calibration["depth_scale"]
                print(
                    f"{spec}: depth_scale {scale} (calibrated on frames {a}-{b}; "
                    f"--set slam.depth_scale={scale})"
                )
            result = compare(spec, window, cfg, open3d=not args.no_open3d, log=log,
                             also_raw=args.also_raw)  # fmt: skip
        except ValueError as exc:
            raise InputError(str(exc)) from None
        except RuntimeError as exc:
            raise InsegError(str(exc)) from None
        if calibration is not None:
            result["calibration"] = calibration
        results.append(result)
    print(format_results(results))
    if args.json:
        _write_json(args.json, config, "sequences", results)
    return 0


def _write_json(path: Path, config: SlamConfig, key: str, results: list) -> None:
    """The JSON document: the command, the load, the SLAM config and ``results`` under ``key``."""
    doc = {
        "command": command_line(),
        "load_average": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
        "slam_config": config.model_dump(mode="json"),
        key: results,
    }
    path.write_text(json.dumps(doc, indent=2) + "\n")


def _run_blackouts(args: argparse.Namespace, config: SlamConfig) -> int:
    """``--blackout``: the tracking-loss measure on every source (replayer/slam_blackout.py)."""
    from inseg_log.errors import InputError
    from inseg_log.replayer.slam_blackout import Blackout, blackout_run, format_blackout
    from inseg_log.sources.spec import open_source

    if args.first != 0 or args.calibrate_depth_scale is not None or args.also_raw:
        raise InputError("--blackout runs from frame 0: no --first, --calibrate-depth-scale "
                         "or --also-raw with it")  # fmt: skip
    try:
        blackout = Blackout.parse(args.blackout)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    results = []
    for spec in args.sources:
        frames = list(open_source(spec, args.width, args.height, frames=args.frames))
        try:
            result = blackout_run(spec, frames, config, blackout)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        print(format_blackout(result))
        results.append(result)
    if args.json:
        _write_json(args.json, config, "blackouts", results)
    return 0
