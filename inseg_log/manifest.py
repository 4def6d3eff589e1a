"""The run manifest: everything needed to know how a recording was made.

Stored as MCAP metadata named ``inseg_log.manifest`` (key ``json``) at the start of every
recording, so even a recovered, truncated file keeps it.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import os
import platform
import socket
import subprocess
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

MANIFEST_METADATA = "inseg_log.manifest"
SUMMARY_METADATA = "inseg_log.summary"
#: (frame, stamp_ns) of every frame with a color image, written when a file is finished, so
#: readers need not decompress the whole file to list its frames.
FRAME_INDEX_METADATA = "inseg_log.frame_index"

_VERSIONED = (
    "inseg-log",
    "numpy",
    "torch",
    "open3d",
    "opencv-python-headless",
    "mcap",
    "mcap-protobuf-support",
    "protobuf",
    "foxglove-schemas-protobuf",
    "rerun-sdk",
    "pydantic",
    "scipy",
    "numba",
)


class HostInfo(BaseModel):
    hostname: str
    platform: str
    machine: str
    cpu: str
    cpu_count: int
    threads: dict[str, int] = Field(default_factory=dict)


class StageInfo(BaseModel):
    name: str
    inputs: list[str]
    outputs: list[str]
    stateful: bool


class ReplayInfo(BaseModel):
    """How a replayed recording was derived."""

    input: str
    input_manifest_sha256: str
    from_stage: str
    frames: list[int] | None = None
    overrides: list[str] = Field(default_factory=list)


class RunManifest(BaseModel):
    """What a recording was made from and with."""

    tool: str = "inseg-log"
    command: str
    config: dict[str, Any]
    config_sha256: str
    versions: dict[str, str]
    git_revision: str | None
    seed: int
    checkpoint_sha256: str | None = None
    #: The U-Net's inference runtime, e.g. "onnxruntime 1.32.0 CPUExecutionProvider".
    unet_runtime: str | None = None
    source: dict[str, Any]
    host: HostInfo
    stages: list[StageInfo]
    replay: ReplayInfo | None = None

    def sha256(self) -> str:
        return hashlib.sha256(self.model_dump_json().encode()).hexdigest()


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return versions


def git_revision() -> str | None:
    """The package checkout's git revision (with ``-dirty``), or None outside a checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("-dirty" if dirty else "")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def host_info() -> HostInfo:
    threads: dict[str, int] = {}
    try:
        import torch

        threads["torch"] = torch.get_num_threads()
    except ImportError:
        pass
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        if var in os.environ and os.environ[var].isdigit():
            threads[var] = int(os.environ[var])
    return HostInfo(
        hostname=socket.gethostname(),
        platform=platform.platform(),
        machine=platform.machine(),
        cpu=_cpu_model(),
        cpu_count=os.cpu_count() or 1,
        threads=threads,
    )


def machine_description() -> str:
    """One line naming this machine for benchmark figures."""
    host = host_info()
    return f"{host.cpu}, {host.cpu_count} cores, {platform.system()} {platform.machine()}"
