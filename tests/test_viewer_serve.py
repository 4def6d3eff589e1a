"""Serving over gRPC: a real client receives the recording, Ctrl-C/SIGTERM stop cleanly and release
the port, 127.0.0.1 by default, a taken port is one line. Loopback addresses only."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
from test_viewer import FRAMES, RERUN, read_rrd, record_fake, verify

from inseg_log.errors import ConfigError
from inseg_log.replayer import viewer_blueprint as bp
from inseg_log.replayer.viewer_serve import (
    ServeOptions,
    check_memory_limit,
    exposure_warning,
    free_port,
    port_free,
    resolve_port,
    server_url,
)

VIEW_SERVE = (sys.executable, "-m", "inseg_log.cli", "view", "--serve")


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_fake(tmp_path_factory.mktemp("serve") / "fake.mcap")


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def _wait_for_line(proc: subprocess.Popen[str], needle: str, timeout: float = 120) -> list[str]:
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    assert proc.stderr is not None
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        lines.append(line)
        if needle in line:
            return lines
    proc.kill()
    raise AssertionError(f"no {needle!r} in server output: {''.join(lines)}")


class Download:
    """``rerun download URL``: a gRPC client that writes what it receives to an .rrd and exits when
    the server ends the stream (the rerun CLI, so nothing of ours on the client side)."""

    def __init__(self, url: str, out: Path) -> None:
        self.out = out
        self.proc = subprocess.Popen(
            [RERUN, "download", url, "-o", str(out)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )

    def wait_for(self, entity: str, timeout: float = 60) -> None:
        """Until the partial download holds ``entity`` (the last thing logged)."""
        deadline = time.monotonic() + timeout
        target = self.out / "output.rrd"
        while time.monotonic() < deadline:
            if target.exists() and target.stat().st_size:
                copy = self.out.parent / "partial.rrd"
                shutil.copy(target, copy)
                try:
                    with warnings.catch_warnings():  # no footer yet: expected mid-stream
                        warnings.simplefilter("ignore")
                        if entity in read_rrd(copy):
                            return
                except Exception:  # a chunk cut mid-write: read again later
                    pass
            time.sleep(0.3)
        raise AssertionError(f"{entity} never arrived")

    def finish(self, timeout: float = 30) -> Path:
        assert self.proc.wait(timeout=timeout) == 0, self.proc.stderr.read()  # type: ignore[union-attr]
        return self.out / "output.rrd"


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_view_serve_delivers_the_recording_and_stops_cleanly(
    recording: Path, tmp_path: Path, signum: int
) -> None:
    port = free_port()
    server = subprocess.Popen(
        [*VIEW_SERVE, str(recording), "--port", str(port)],
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "RERUN_STRICT": "0"},
    )
    lines = _wait_for_line(server, "all frames sent")
    startup = next(line for line in lines if line.startswith("serving on"))
    assert f"rerun+http://127.0.0.1:{port}/proxy" in startup
    assert "memory limit 1GiB" in startup
    assert not any("warning" in line for line in lines)
    # Bound to loopback only: the socket table shows 127.0.0.1:PORT, not 0.0.0.0:PORT.
    assert _listening(port)
    assert not port_free("127.0.0.1", port)
    client = Download(server_url("127.0.0.1", port), tmp_path / "dl")
    client.wait_for(bp.CENTROIDS)
    server.send_signal(signum)
    assert server.wait(timeout=30) == 0, server.stderr.read()  # type: ignore[union-attr]
    assert port_free("127.0.0.1", port) and not _listening(port)
    got = client.finish()
    verify(got)
    data = read_rrd(got)
    assert data[bp.RGB]["frames"] == set(range(FRAMES))
    assert data[f"{bp.IDS}/segmap/rendered"]["frames"] == set(range(FRAMES))
    assert data[bp.MAP_SEGMENT]["frames"] == {FRAMES - 1}


LIVE_SCRIPT = """
import sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from inseg_log.replayer.viewer import make_live_viewer
from inseg_log.replayer.viewer_serve import ServeOptions
from test_viewer import record_fake
viewer = make_live_viewer("serve", serve=ServeOptions(port={port}))
record_fake(Path({out!r}), frames=3, on_frame=viewer)
viewer.finish()
viewer.close(keep_serving=True)  # as record --rerun serve: serve on until SIGINT / SIGTERM
"""


def test_live_viewer_serves_the_run_until_stopped(tmp_path: Path) -> None:
    port = free_port()
    code = LIVE_SCRIPT.format(
        tests=str(Path(__file__).parent), port=port, out=str(tmp_path / "live.mcap")
    )
    server = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    lines = _wait_for_line(server, "still serving")
    assert any(f"127.0.0.1:{port}" in line for line in lines)
    client = Download(server_url("127.0.0.1", port), tmp_path / "dl")
    client.wait_for(bp.CENTROIDS)
    server.send_signal(signal.SIGTERM)
    assert server.wait(timeout=30) == 0, server.stderr.read()  # type: ignore[union-attr]
    assert port_free("127.0.0.1", port)
    data = read_rrd(client.finish())
    assert data[f"{bp.TIMING}/fake"]["frames"] == {0, 1, 2}
    assert data[bp.RGB]["frames"] == {0, 1, 2}


def test_taken_port_is_one_line_and_exit_1(recording: Path) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        t0 = time.monotonic()
        result = subprocess.run(
            [*VIEW_SERVE, str(recording), "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert time.monotonic() - t0 < 60
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 1, result.stderr
    assert len(lines) == 1 and "already in use" in lines[0] and "Traceback" not in result.stderr


def test_bind_and_port_defaults() -> None:
    assert ServeOptions().bind == "127.0.0.1"
    with socket.socket() as holder:  # 9876 taken: the default falls back to a free port
        with contextlib.suppress(OSError):  # already taken by something else: same situation
            holder.bind(("127.0.0.1", 9876))
        port = resolve_port(ServeOptions())
        assert port != 9876 and port_free("127.0.0.1", port)
    assert exposure_warning("127.0.0.1") is None and exposure_warning("::1") is None
    assert "anyone" in (exposure_warning("0.0.0.0") or "")
    assert "192.168.1.5" in (exposure_warning("192.168.1.5") or "")
    with pytest.raises(ConfigError):
        resolve_port(ServeOptions(bind="localhost"))
    with pytest.raises(ConfigError):
        resolve_port(ServeOptions(port=70000))
    for good in ("1GiB", "500MB", "25%", "2.5GB"):
        assert check_memory_limit(good) == good
    for bad in ("lots", "1 gigabyte", "-1GB", ""):
        with pytest.raises(ConfigError):
            check_memory_limit(bad)


@pytest.mark.slow
def test_record_rerun_serve_cli(tmp_path: Path) -> None:
    """The whole pipeline, live into a gRPC server; served until Ctrl-C after the run."""
    port = free_port()
    args = ["record", "synthetic:frames=3", "-o", str(tmp_path / "r.mcap"), "--no-progress"]
    args += ["--rerun", "serve", "--rerun-port", str(port)]
    args += ["--set", "camera.width=160", "--set", "camera.height=120"]
    server = subprocess.Popen(
        [*VIEW_SERVE[:3], *args],
        stderr=subprocess.PIPE,
        text=True,
    )
    lines = _wait_for_line(server, "still serving", timeout=300)
    assert any(line.startswith("serving on") and f":{port}/proxy" in line for line in lines)
    client = Download(server_url("127.0.0.1", port), tmp_path / "dl")
    client.wait_for(bp.CENTROIDS)
    server.send_signal(signal.SIGINT)
    assert server.wait(timeout=60) == 0, server.stderr.read()  # type: ignore[union-attr]
    assert port_free("127.0.0.1", port)
    data = read_rrd(client.finish())
    assert data[bp.RGB]["frames"] == {0, 1, 2}
    assert data[f"{bp.TIMING}/cluster"]["frames"] == {0, 1, 2}
