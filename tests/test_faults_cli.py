"""Misuse and hostile environments at the command line: one line, the right exit code, no
traceback, and the input's bytes unchanged, for every command.

Permission errors are real: the commands run as user ``nobody`` (``setpriv``) when the tests run
as root, since root's override capabilities would ignore the file modes.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from inseg_log.recorder.record import Recorder

from stages_for_tests import TEST_TABLE, TinySource, make_config

SETPRIV = shutil.which("setpriv")
NOBODY = 65534


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _one_line_error(result: subprocess.CompletedProcess[str], code: int, *words: str) -> None:
    lines = result.stderr.strip().splitlines()
    assert result.returncode == code, (result.returncode, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr, result.stderr
    errors = [line for line in lines if "error:" in line]
    assert len(errors) == 1 and lines[-1] == errors[0], result.stderr  # notes may come first
    err = errors[0]
    for word in words:
        assert word in err, err


@pytest.fixture(scope="module")
def world() -> Iterator[Path]:
    """A folder every user may enter, holding a tiny recording readable by all."""
    root = Path(tempfile.mkdtemp(prefix="inseg-faults-", dir="/tmp"))
    root.chmod(0o777)
    rec = root / "run.mcap"
    Recorder(TinySource(4), make_config(), rec, stage_classes=TEST_TABLE).run_all()
    rec.chmod(0o644)
    yield root
    shutil.rmtree(root, ignore_errors=True)


def _as_user(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``inseg-log ARGS`` as ``nobody`` when we are root, else as ourselves."""
    command = [sys.executable, "-m", "inseg_log.cli", *args]
    if os.geteuid() == 0:
        if SETPRIV is None:
            pytest.skip("running as root without setpriv: cannot drop the override capabilities")
        command = [SETPRIV, f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups", *command]
    env = {**os.environ, "HOME": str(cwd), "NUMBA_CACHE_DIR": str(cwd / ".numba")}
    return subprocess.run(command, capture_output=True, text=True, cwd=cwd, env=env, timeout=300)


def test_unreadable_input_is_one_line_exit_2_for_every_reader(world: Path) -> None:
    secret = world / "secret.mcap"
    shutil.copy(world / "run.mcap", secret)
    secret.chmod(0o000)
    try:
        for args in (
            ("info", str(secret)),
            ("check", str(secret)),
            ("recover", str(secret), "-o", str(world / "r.mcap")),
            ("view", str(secret), "--save", str(world / "v.rrd")),
            ("diff", str(secret), str(world / "run.mcap")),
        ):
            _one_line_error(_as_user(*args, cwd=world), 2, "secret.mcap")
    finally:
        secret.chmod(0o644)
    assert not (world / "r.mcap").exists() and not (world / "v.rrd").exists()


def test_read_only_output_folder_is_one_line_exit_1(world: Path) -> None:
    locked = world / "locked"
    locked.mkdir(exist_ok=True)
    locked.chmod(0o555)
    sha = _sha(world / "run.mcap")
    for args in (
        ("recover", "run.mcap", "-o", "locked/r.mcap"),
        ("view", "run.mcap", "--save", "locked/v.rrd"),
        ("record", "synthetic:frames=1", "-o", "locked/x.mcap", "--no-progress"),
    ):
        _one_line_error(_as_user(*args, cwd=world), 1, "locked")
    assert list(locked.iterdir()) == []
    assert _sha(world / "run.mcap") == sha


def test_output_that_is_a_folder_or_the_input(world: Path, cli) -> None:
    sha = _sha(world / "run.mcap")
    folder = world / "folder.mcap"
    folder.mkdir(exist_ok=True)
    _one_line_error(
        cli("record", "synthetic:frames=1", "-o", str(folder), "--no-progress"), 2, "directory"
    )
    link = world / "alias.mcap"
    if not link.exists():
        link.symlink_to(world / "run.mcap")
    for args in (
        ("record", f"mcap:{link}", "-o", str(world / "run.mcap"), "--force"),
        ("export", str(world / "run.mcap"), "--ply", str(link), "--force"),
        ("view", str(world / "run.mcap"), "--save", str(link), "--force"),
        ("replay", str(link), "--from", "colormean", "-o", str(world / "run.mcap"), "--force"),
        ("recover", str(world / "run.mcap"), "-o", str(link), "--force"),
    ):
        _one_line_error(cli(*args), 2, "input")
    assert _sha(world / "run.mcap") == sha


def test_view_without_a_display(world: Path, cli) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run(
        [sys.executable, "-m", "inseg_log.cli", "view", str(world / "run.mcap")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    _one_line_error(result, 2, "display", "--save")


def test_view_rejects_empty_and_out_of_range_frames(world: Path, cli) -> None:
    for frames, word in (("5:2", "empty"), ("40:50", "out of range"), ("-3:", "non-negative")):
        out = world / f"f{frames.replace(':', '_')}.rrd"
        result = cli("view", str(world / "run.mcap"), f"--frames={frames}", "--save", str(out))
        _one_line_error(result, 2, word)
        assert not out.exists()


def test_no_half_written_rrd_on_failure(world: Path, cli) -> None:
    """An error while viewing leaves neither the final name nor a temporary file."""
    bad = world / "bad.mcap"
    data = bytearray((world / "run.mcap").read_bytes())
    from mcap.reader import make_reader

    with open(world / "run.mcap", "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data[chunk.chunk_start_offset + chunk.chunk_length - 8] ^= 0xFF
    bad.write_bytes(bytes(data))
    out = world / "half.rrd"
    result = cli("view", str(bad), "--save", str(out))
    _one_line_error(result, 2, "chunk 0")
    assert not out.exists()
    assert not [p for p in world.iterdir() if p.name.startswith(".half.rrd")]


def test_frames_never_extends_a_shorter_source(tmp_path: Path, cli, unet_checkpoint: str) -> None:
    out = tmp_path / "short.mcap"
    result = cli(
        "record", "synthetic:frames=3", "--frames", "8", "-o", str(out), "--no-progress",
        "--set", "camera.width=64", "--set", "camera.height=48",
        "--set", f"unet.checkpoint={unet_checkpoint}",
    )
    assert result.returncode == 0, result.stderr
    assert "ended after 3 frames" in result.stdout
    from inseg_log.replayer.reader import Recording

    with Recording.open(out) as rec:
        assert rec.frames == [0, 1, 2]


def test_sigterm_exits_143_with_a_finished_file(tmp_path: Path, unet_checkpoint: str) -> None:
    import signal
    import time

    out = tmp_path / "term.mcap"
    proc = subprocess.Popen(
        [
            sys.executable, "-m", "inseg_log.cli", "record", "synthetic:frames=500", "-o",
            str(out), "--no-progress", "--set", "camera.width=64", "--set", "camera.height=48",
            "--set", f"unet.checkpoint={unet_checkpoint}", "--set", "recorder.snapshot_interval=0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        partial = tmp_path / "term.mcap.partial"
        deadline = time.monotonic() + 240
        while not (partial.exists() and partial.stat().st_size > 150_000):  # a few frames flushed
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr
    from inseg_log.replayer.reader import Recording

    with Recording.open(out) as rec:
        assert rec.run_summary["interrupted"] == "True" and 0 < len(rec.frames) < 500


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 1 MiB tmpfs (root only; skipped where mounting is not allowed)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True
    )
    if made.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    yield mount
    subprocess.run(["umount", str(mount)], capture_output=True)


def test_a_real_full_disk_keeps_a_recoverable_partial(
    tiny_disk: Path, tmp_path: Path, cli, unet_checkpoint: str
) -> None:
    out = tiny_disk / "run.mcap"
    result = cli(
        "record", "synthetic:frames=400", "-o", str(out), "--no-progress",
        "--set", "camera.width=64", "--set", "camera.height=48",
        "--set", f"unet.checkpoint={unet_checkpoint}", "--set", "recorder.snapshot_interval=0",
    )
    _one_line_error(result, 1, "No space left on device", "run.mcap.partial", "recover")
    partial = tiny_disk / "run.mcap.partial"
    assert partial.exists() and not out.exists()
    fixed = tmp_path / "fixed.mcap"
    recovered = cli("recover", str(partial), "-o", str(fixed))
    assert recovered.returncode == 3, recovered.stdout + recovered.stderr
    from inseg_log.replayer.reader import Recording

    with Recording.open(fixed) as rec:
        frames = rec.frames
    assert len(frames) >= 2 and frames == list(range(len(frames)))
