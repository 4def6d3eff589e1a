"""Time the pipeline per stage (the paper's Table 3), its throughput, recording overhead,
memory, trajectory error and replay speed-up.

inseg-log bench SOURCE [--frames N] [--json OUT] [--plot OUT.png] [--memory-plot OUT.png]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from inseg_log.commands.common import add_config_options, config_from_args, human_bytes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "source",
        help="synthetic[:seed=N] | tum:PATH | icl:PATH | 7scenes:PATH "
        "| mcap:PATH (loaded into memory first)",
    )
    parser.add_argument("--frames", type=int, default=100, help="frames to run (default 100)")
    parser.add_argument("--json", type=Path, metavar="OUT", help="write the results as JSON")
    parser.add_argument(
        "--plot", type=Path, metavar="OUT.png", help="time-per-frame curve over the sequence (PNG)"
    )
    parser.add_argument(
        "--memory-plot",
        type=Path,
        metavar="OUT.png",
        help="feature memory per frame, per segment vs per element (PNG)",
    )
    parser.add_argument(
        "--markdown", type=Path, metavar="OUT.md", help="write Table 3 and the figures as markdown"
    )
    parser.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="keep the recording and the replay here (default: temporary)",
    )
    parser.add_argument(
        "--warmup",
        type=int,
        default=2,
        help="unmeasured warm-up frames before the runs (default 2)",
    )
    parser.add_argument(
        "--loop",
        action="store_true",
        help="a source shorter than --frames is played forward and back up to --frames "
        "(0..n-1, n-2..0, ...: continuous motion; for the growth window on short real sequences)",
    )
    parser.add_argument("--no-replay", action="store_true", help="skip the replay measurements")
    parser.add_argument(
        "--replay-from",
        default="cluster,features",
        metavar="STAGES",
        help="comma-separated stages to replay the recording from (default cluster,features)",
    )
    parser.add_argument(
        "--no-unrecorded",
        action="store_true",
        help="skip the two runs without recording (no overhead ratio; a third of the time)",
    )
    add_config_options(parser)


def run(args: argparse.Namespace) -> int:
    from inseg_log.errors import ConfigError
    from inseg_log.replayer.benchmark import (
        format_table3,
        markdown_table3,
        plot_memory,
        plot_times,
        run_bench,
    )

    if args.frames < 1:
        raise ConfigError(f"--frames must be >= 1, got {args.frames}")
    if args.warmup < 0:
        raise ConfigError(f"--warmup must be >= 0, got {args.warmup}")
    for option, path in (("--plot", args.plot), ("--memory-plot", args.memory_plot)):
        if path is not None and path.suffix.lower() != ".png":  # found before the run, not after
            raise ConfigError(f"{option} {path}: the plot is a PNG; give a .png file name")
    config = config_from_args(args)
    from inseg_log.stages.table import STAGE_TABLE

    stages = [s.strip() for s in args.replay_from.split(",") if s.strip()]
    known = [cls.name for cls in STAGE_TABLE]
    unknown = [s for s in stages if s not in known]
    if unknown:
        raise ConfigError(f"--replay-from: unknown stage {unknown[0]!r}; known: {', '.join(known)}")
    with tempfile.TemporaryDirectory(prefix="inseg-bench-") as tmp:
        out = args.out if args.out is not None else Path(tmp)
        result = run_bench(
            args.source,
            config,
            out,
            frames=args.frames,
            overrides=args.overrides,
            warmup=args.warmup,
            replay=not args.no_replay,
            progress=lambda text: print(text, file=sys.stderr, flush=True),
            unrecorded=not args.no_unrecorded,
            replay_from=stages,
            loop=args.loop,
        )
        js = result.to_json()
        device = js["device"] + (f" ({js['cuda_device']})" if js["cuda_device"] else "")
        print(
            f"{args.source}: {js['frames']} frames at {config.camera.width}x"
            f"{config.camera.height}; {js['machine']}; torch device {device}"
        )
        print(format_table3(result))
        print(
            f"without recording: {js['unrecorded_median_ms']:.1f} ms median "
            f"({js['unrecorded_hz']:.2f} Hz); recording overhead x{js['recording_overhead']:.3f}"
        )
        print(f"bytes per frame: {human_bytes(js['bytes_per_frame'])}")
        ratio = js["feature_baseline_bytes"] / max(js["feature_table_bytes"], 1)
        print(
            f"features: N_l = {js['n_segments']} segments, N_s = {js['n_elements']} elements; "
            f"{human_bytes(js['feature_table_bytes'])} per segment vs "
            f"{human_bytes(js['feature_baseline_bytes'])} per element (x{ratio:.0f})"
        )
        if js["ate_rmse_m"] is not None:
            print(
                f"ATE RMSE: {100 * js['ate_rmse_m']:.2f} cm aligned, "
                f"{100 * js['ate_rmse_unaligned_m']:.2f} cm unaligned"
            )
        else:
            print("ATE RMSE: no ground-truth poses in the source")
        if args.plot:
            print(f"wrote {plot_times(result, args.plot)}")
        if args.memory_plot:
            print(f"wrote {plot_memory(result, args.memory_plot)}")
        if args.markdown:
            args.markdown.parent.mkdir(parents=True, exist_ok=True)
            args.markdown.write_text(markdown_table3(result) + "\n")
            print(f"wrote {args.markdown}")
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(js, indent=2) + "\n")
            print(f"wrote {args.json}")
    return 0
