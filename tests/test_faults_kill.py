"""kill -9 at random points of a live recording loses at most the last second, and every command
leaves its input's bytes unchanged."""

from __future__ import annotations

import hashlib
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from inseg_log.recorder.recover import recover
from inseg_log.replayer.reader import Recording

TESTS = Path(__file__).resolve().parent

_CHILD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    from stages_for_tests import TEST_TABLE, TinySource, make_config
    from inseg_log.recorder.record import Recorder
    from inseg_log.sources.live import PacedSource

    def said(ctx, inputs, result):  # the frame's messages are handed to the writer
        print(ctx.index, time.monotonic(), flush=True)

    Recorder(PacedSource(TinySource(100000)), make_config(), {out!r},
             stage_classes=TEST_TABLE, live=True, on_frame=said).run_all()
""")


@pytest.mark.parametrize("run", range(3))
def test_kill_9_at_a_random_point_loses_at_most_a_second(tmp_path: Path, run: int) -> None:
    delay = random.Random(1000 + run).uniform(0.5, 3.0)  # seconds after the first frame
    out = tmp_path / "live.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD.format(tests=str(TESTS), out=str(out))],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    said: list[tuple[int, float]] = []
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first, proc.stderr.read() if proc.stderr else "no output"
        index, stamp = first.split()
        said.append((int(index), float(stamp)))
        kill_at = float(stamp) + delay
        while time.monotonic() < kill_at:
            line = proc.stdout.readline()
            if not line:
                break
            index, stamp = line.split()
            said.append((int(index), float(stamp)))
        killed = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    partial = tmp_path / "live.mcap.partial"
    assert partial.exists() and not out.exists()
    report = recover(partial, tmp_path / "fixed.mcap")
    assert not report.finished
    with Recording.open(tmp_path / "fixed.mcap") as rec:
        kept = set(rec.processed_frames())
    # every frame processed more than a second (+ one frame and scheduling slack) before the
    # kill is on disk
    old = {i for i, t in said if t < killed - 1.0 - 0.3}
    assert old and old <= kept, sorted(old - kept)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_no_command_changes_its_input(demo_recording: Path, tmp_path: Path, cli) -> None:
    """Every command that reads a recording, run on a copy: its bytes are the same after."""
    import shutil

    rec = tmp_path / "in.mcap"
    shutil.copy(demo_recording, rec)
    sha = _sha(rec)
    commands = [
        ("info", str(rec)),
        ("check", str(rec)),
        ("recover", str(rec), "-o", str(tmp_path / "r.mcap")),
        ("replay", str(rec), "--from", "cluster", "-o", str(tmp_path / "p.mcap")),
        ("diff", str(rec), str(tmp_path / "p.mcap")),
        ("view", str(rec), "--save", str(tmp_path / "v.rrd")),
        ("export", str(rec), "--ply", str(tmp_path / "m.ply")),
        ("record", f"mcap:{rec}", "-o", str(tmp_path / "again.mcap"), "--no-progress"),
        # and the ones that must refuse, even with --force
        ("record", f"mcap:{rec}", "-o", str(rec), "--force", "--no-progress"),
        ("export", str(rec), "--ply", str(rec), "--force"),
        ("view", str(rec), "--save", str(rec), "--force"),
        ("replay", str(rec), "--from", "cluster", "-o", str(rec), "--force"),
        ("recover", str(rec), "-o", str(rec), "--force"),
    ]
    for command in commands:
        result = cli(*command)
        assert "Traceback" not in result.stderr, (command, result.stderr)
        assert result.returncode in (0, 2), (command, result.returncode, result.stderr)
        assert _sha(rec) == sha, command
