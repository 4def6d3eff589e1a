"""Camera intrinsics are checked where they enter: NaN or zero focal lengths used to record junk
with exit 0, or divide by zero mid-run (session 11 audit, finding 7)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from inseg_log.frame import Intrinsics
from inseg_log.sources.datasets import read_intrinsics_file
from inseg_log.sources.errors import SourceError


@pytest.mark.parametrize(
    "values",
    [
        (math.nan, 50.0, 31.5, 23.5, 64, 48),
        (50.0, math.inf, 31.5, 23.5, 64, 48),
        (0.0, 50.0, 31.5, 23.5, 64, 48),
        (50.0, -1.0, 31.5, 23.5, 64, 48),
        (50.0, 50.0, math.nan, 23.5, 64, 48),
        (50.0, 50.0, 31.5, 23.5, 0, 48),
        (50.0, 50.0, 31.5, 23.5, 64, 0),
    ],
)
def test_invalid_intrinsics_are_refused(values: tuple) -> None:
    with pytest.raises(SourceError):
        Intrinsics(*values)


def test_valid_intrinsics_still_scale() -> None:
    k = Intrinsics(50.0, 51.0, 31.5, 23.5, 64, 48).scaled(32, 24)
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (25.0, 25.5, 15.5, 11.5, 32, 24)


@pytest.mark.parametrize(
    "text", ["nan 0 31.5\n0 nan 23.5\n0 0 1\n", "0 0 31.5 23.5\n", "50 50 31.5 23.5\nnan inf\n"]
)
def test_a_camera_file_with_bad_values_is_named(tmp_path: Path, text: str) -> None:
    path = tmp_path / "camera-intrinsics.txt"
    path.write_text(text)
    expected = r"camera-intrinsics\.txt: (camera intrinsics|image size) must be"
    with pytest.raises(SourceError, match=expected):
        read_intrinsics_file(path, 64, 48)


def test_record_refuses_a_folder_with_nan_intrinsics(tmp_path: Path, cli) -> None:
    folder = tmp_path / "seq"
    made = cli("synth", "--seed", "1", "--frames", "2", "--width", "64", "--height", "48",
               "--out", str(folder))  # fmt: skip
    assert made.returncode == 0, made.stderr
    (folder / "camera-intrinsics.txt").write_text("nan 0 31.5\n0 nan 23.5\n0 0 1\n")
    out = tmp_path / "r.mcap"
    result = cli("record", f"7scenes:{folder}", "-o", str(out), "--no-progress")
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().count("\n") == 0 and "fx=nan" in result.stderr
    assert not out.exists()
