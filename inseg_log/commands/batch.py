"""Run record, replay, diff, eval or bench over many inputs, on Ray or a local process pool.

inseg-log batch JOB --inputs GLOB|LIST|INPUT ... [--address ray://HOST:PORT|auto]
                [--workers N] [--backend auto|ray|process|serial] --out DIR [job options]

JOB: record (inputs: source specs), replay --from STAGE [--set ...], diff --goldens DIR,
eval [--frames A:B] [--every N], bench [--frames N]. Inputs and --out may be fsspec URLs.
Writes DIR/batch-JOB.json and DIR/batch-JOB.csv; exit code 1 when an input failed (or, for
diff, a recording diverged). See docs/batch.md.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from inseg_log.commands.common import add_config_options, config_from_args

if TYPE_CHECKING:
    from inseg_log.replayer.batch import JobSpec


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("job", choices=("record", "replay", "diff", "eval", "bench"))
    parser.add_argument(
        "--inputs",
        action="append",
        required=True,
        nargs="+",
        metavar="GLOB|LIST|INPUT",
        help="inputs: globs of recordings (paths or fsspec URLs), list files (@FILE or *.txt, "
        "one per line) or single inputs; record/bench take source specs (repeatable)",
    )
    parser.add_argument(
        "--out", required=True, metavar="DIR", help="output folder (path or fsspec URL)"
    )
    parser.add_argument(
        "--address",
        metavar="ray://HOST:PORT|auto",
        help="an existing Ray cluster (default: a local one, or a process pool without Ray)",
    )
    parser.add_argument(
        "--workers", type=int, help="tasks run at once (default: the number of cores)"
    )
    parser.add_argument(
        "--threads-per-task",
        type=int,
        metavar="N",
        help="thread pools per task (default: max(1, cores // workers))",
    )
    parser.add_argument(
        "--backend",
        choices=("auto", "ray", "process", "serial"),
        default="auto",
        help="auto: Ray if installed (or --address), else a process pool; serial: one by one",
    )
    parser.add_argument(
        "--force", action="store_true", help="redo inputs whose outputs are up to date"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    group = parser.add_argument_group("job options")
    group.add_argument(
        "--from", dest="from_stage", metavar="STAGE", help="replay: first stage to run again"
    )
    group.add_argument(
        "--frames",
        metavar="N | A:B",
        help="record/bench: frames per source (N); replay/eval/diff: frame range A:B",
    )
    group.add_argument("--goldens", metavar="DIR", help="diff: folder of reference recordings")
    group.add_argument("--rtol", type=float, default=0.0, help="diff: relative tolerance")
    group.add_argument("--atol", type=float, default=0.0, help="diff: absolute tolerance")
    group.add_argument(
        "--tol", action="append", default=[], metavar="TOPIC.FIELD=RTOL,ATOL", help="diff"
    )
    group.add_argument("--ignore", action="append", default=[], metavar="TOPIC[.FIELD]")
    group.add_argument("--stage", help="diff: compare only the channels of this stage")
    group.add_argument("--include-timing", action="store_true", help="diff: compare timing too")
    group.add_argument("--every", type=int, default=1, help="eval: every N-th processed frame")
    group.add_argument("--warmup", type=int, default=2, help="bench: unmeasured warm-up frames")
    group.add_argument(
        "--bench-replay", action="store_true", help="bench: also time a replay from cluster"
    )
    add_config_options(parser)


def _frame_count(text: str | None) -> int | None:
    from inseg_log.errors import ConfigError

    if text is None:
        return None
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"--frames {text!r}: record and bench take a frame count N") from None


def job_from_args(args: argparse.Namespace) -> JobSpec:
    from inseg_log.errors import ConfigError
    from inseg_log.replayer.batch import JobSpec

    kind = args.job
    if kind != "replay" and args.from_stage:
        raise ConfigError("--from is a replay option")
    if kind != "diff" and args.goldens:
        raise ConfigError("--goldens is a diff option")
    if kind in ("record", "bench"):
        config = config_from_args(args)
        return JobSpec(
            kind,
            config=config.model_dump(mode="json"),
            frames=_frame_count(args.frames),
            overrides=tuple(args.overrides),
            warmup=args.warmup,
            bench_replay=args.bench_replay,
            force=args.force,
        )
    if kind == "replay":
        overrides = list(args.overrides) + ([f"seed={args.seed}"] if args.seed is not None else [])
        return JobSpec(
            kind,
            from_stage=args.from_stage,
            frame_range=args.frames,
            overrides=tuple(overrides),
            config_path=str(args.config) if args.config else None,
            force=args.force,
        )
    if args.overrides or args.config or args.preset:
        raise ConfigError(f"batch {kind} takes no config options (--set/--config/--preset)")
    if kind == "diff":
        return JobSpec(
            kind,
            goldens=args.goldens,
            diff={
                "rtol": args.rtol,
                "atol": args.atol,
                "tol": list(args.tol),
                "ignore": list(args.ignore),
                "stage": args.stage,
                "frames": args.frames,
                "include_timing": args.include_timing,
            },
            force=args.force,
        )
    return JobSpec(kind, eval_frames=args.frames, every=args.every, force=args.force)


def run(args: argparse.Namespace) -> int:
    from inseg_log.errors import ConfigError
    from inseg_log.replayer import batch
    from inseg_log.replayer.batch_storage import expand_inputs

    counts = {"--workers": args.workers, "--threads-per-task": args.threads_per_task}
    for option, value in counts.items():
        if value is not None and value < 1:
            raise ConfigError(f"{option} must be >= 1, got {value}")
    job = job_from_args(args)
    items = [item for group in args.inputs for item in group]
    inputs = expand_inputs(items, globs=job.kind not in batch.SOURCE_JOBS)
    tasks = batch.make_tasks(job, inputs, str(args.out))
    backend = batch.make_backend(args.backend, args.workers, args.address, args.threads_per_task)
    try:
        config = getattr(job, "config", None)
        threads = (config or {}).get("recorder", {}).get("threads")
        if threads and threads > backend.threads_per_task:
            print(
                f"note: recorder.threads={threads} > {backend.threads_per_task} threads per task: "
                "the pipeline keeps its configured thread count (results depend on it), so "
                "cores are oversubscribed; lower --workers or set recorder.threads",
                file=sys.stderr,
            )
        report = batch.run_batch(tasks, job, backend, progress=not args.no_progress)
    finally:
        backend.close()
    agg = batch.aggregate(report)
    written = batch.write_report(report, str(args.out), agg)  # before printing: a closed pipe
    print(batch.format_report(report, agg))
    for path in written:
        print(f"wrote {path}")
    if report.interrupted:
        return 130
    if report.failed:
        return 1
    if job.kind == "diff" and agg.details.get("diverging"):
        return 1
    return 0
