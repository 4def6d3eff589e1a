"""First frame: numba kernels cached ahead (warm-up), summaries that report the median per frame
and the warm-up apart, in the record/demo print-out and in ``info``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from inseg_log import cli
from inseg_log.frame_timing import FrameTiming, process_start
from inseg_log.recorder.record import Recorder
from inseg_log.replayer.reader import Recording

from conftest import ROOT
from stages_for_tests import TEST_TABLE, TinySource, make_config


def test_frame_timing_separates_the_first_frame() -> None:
    ms = [5000.0, 90.0, 110.0, 100.0, 95.0]
    timing = FrameTiming.of(ms)
    assert timing.first_ms == 5000.0
    assert timing.median_ms == pytest.approx(97.5)  # median of the 4 after the first
    assert timing.p90_ms == pytest.approx(np.percentile(ms[1:], 90))
    back = FrameTiming.from_metadata({**timing.to_metadata(), "processed": "5"})
    assert back == FrameTiming(5, 5000.0, pytest.approx(97.5), pytest.approx(timing.p90_ms))
    assert FrameTiming.from_metadata({"frames": "3"}) is None
    one = FrameTiming.of([42.0])
    assert one.median_ms is None and "one frame" in one.format_line()
    line = timing.format_line(after_start_s=2.5)
    assert "median 97.5 ms (10.3 Hz)" in line and "first frame 5.00 s" in line
    assert "2.50 s after start" in line


def test_process_start_is_before_now() -> None:
    import time

    age = time.perf_counter() - process_start()
    assert 0 < age < 3600  # this pytest process started a while ago, not in the future
    # one value per process: /proc/uptime's 10 ms steps made fresh estimates flicker
    assert all(process_start() == process_start() for _ in range(200))


def test_recording_carries_the_median_and_warm_up(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run.mcap"
    summary = Recorder(TinySource(6), make_config(), out, stage_classes=TEST_TABLE).run_all()
    assert len(summary.frame_ms) == summary.processed == 6
    assert all(ms > 0 for ms in summary.frame_ms)
    with Recording.open(out) as rec:
        meta = rec.run_summary
    assert float(meta["first_frame_ms"]) == pytest.approx(summary.frame_ms[0], abs=1e-3)
    assert float(meta["frame_median_ms"]) == pytest.approx(
        float(np.median(summary.frame_ms[1:])), abs=1e-3
    )
    assert cli.main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)["frame_timing"]
    assert info["median_ms"] == pytest.approx(float(np.median(summary.frame_ms[1:])), abs=1e-3)
    assert info["first_ms"] == pytest.approx(summary.frame_ms[0], abs=1e-3)
    assert cli.main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "per frame: median" in text and "warm-up: first frame" in text


def test_summary_print_out_reports_median_and_warm_up(tmp_path: Path, capsys) -> None:
    from inseg_log.commands.progress import print_summary

    summary = Recorder(
        TinySource(4), make_config(), tmp_path / "r.mcap", stage_classes=TEST_TABLE
    ).run_all()
    summary.frame_ms = [3000.0, 10.0, 30.0, 20.0]  # a slow first frame must not move the median
    print_summary(summary, first_done=process_start() + 4.0)
    text = capsys.readouterr().out
    assert "per frame: median 20.0 ms (50.0 Hz)" in text
    assert "warm-up: first frame 3.00 s (done 4.00 s after start)" in text
    assert "ms/frame" not in text  # no mean over all frames any more


def test_every_kernel_is_cached() -> None:
    """The warm-up only helps kernels numba caches on disk (``cache=True``)."""
    from numba.core.caching import NullCache

    from inseg_log.warmup import numba_kernels

    kernels = list(numba_kernels())
    assert len(kernels) > 20
    uncached = [name for name, d in kernels if isinstance(d._cache, NullCache)]
    assert not uncached, f"kernels without cache=True: {uncached}"


KERNEL = """
import numba, numpy as np

@numba.njit(cache=True)
def twice(x):
    return x * 2.0
"""


def _python(code: str, tmp_path: Path, cache: Path) -> str:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(tmp_path)}
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_cached_signatures_load_in_a_new_process(tmp_path: Path) -> None:
    """Compile in one process; a second one finds the signature and loads it without compiling."""
    (tmp_path / "kernelmod.py").write_text(KERNEL)
    cache = tmp_path / "cache"
    probe = """
        import kernelmod
        from inseg_log.warmup import cache_is_cold, cached_signatures, preload_cached
        kernels = [("twice", kernelmod.twice)]
        print(cache_is_cold(kernels), len(cached_signatures(kernelmod.twice)))
    """
    assert _python(probe, tmp_path, cache) == "True 0"
    _python("import kernelmod, numpy as np; kernelmod.twice(np.ones(3))", tmp_path, cache)
    assert _python(probe, tmp_path, cache) == "False 1"
    loaded = _python(
        """
        import kernelmod
        from inseg_log.warmup import preload_cached
        n = preload_cached([("twice", kernelmod.twice)])
        s = kernelmod.twice.stats
        print(n, sum(s.cache_hits.values()), sum(s.cache_misses.values()))
        """,
        tmp_path,
        cache,
    )
    assert loaded == "1 1 0"


@pytest.mark.slow
def test_warm_up_leaves_nothing_to_compile_for_a_real_run(tmp_path: Path) -> None:
    """After ``python -m inseg_log.warmup`` into a fresh cache, a 320x240 run compiles nothing."""
    cache = tmp_path / "cache"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    subprocess.run(
        [sys.executable, "-m", "inseg_log.warmup", "--quiet"], env=env, check=True, timeout=900
    )
    code = f"""
        from inseg_log.cli import main
        from inseg_log.warmup import numba_kernels
        main(["demo", "--frames", "3", "-o", {str(tmp_path / "d.mcap")!r}, "--no-progress"])
        print([n for n, d in numba_kernels() if sum(d.stats.cache_misses.values())])
    """
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env={**env, "INSEG_NO_WARMUP": "1"},
        capture_output=True,
        text=True,
        timeout=900,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]"  # no kernel compiled (cache misses)
