"""tools/calibrate_clustering.py: re-clustering recorded feature tables scores as `inseg-log eval`
scores the recorded clusters, and evaluation seeds are refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT, run_cli

TOOL = ROOT / "tools" / "calibrate_clustering.py"


def _tool(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(TOOL), *args], capture_output=True, text=True, cwd=ROOT, timeout=300
    )


@pytest.fixture(scope="module")
def training_room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("calib") / "room1000.mcap"
    result = run_cli("record", "synthetic:seed=1000,frames=3", "-o", str(path), "--no-progress")
    assert result.returncode == 0, result.stderr
    return path


def test_recorded_setting_scores_as_eval(training_room: Path, tmp_path: Path) -> None:
    """With the recording's own cluster config the tool re-clusters every frame and must find
    the scores `inseg-log eval` computes from the recorded /cluster/image (an independent path:
    the recorded images, not a re-clustering)."""
    evaluated = tmp_path / "eval.json"
    result = run_cli("eval", str(training_room), "--every", "1", "--json", str(evaluated))
    assert result.returncode == 0, result.stderr
    systems = json.loads(evaluated.read_text())["systems"]
    calibrated = tmp_path / "calib.json"
    result = _tool(str(training_room), "--every", "1", "--grid", "eta=1.5,6",
                   "--json", str(calibrated))  # fmt: skip
    assert result.returncode == 0, result.stderr
    rows = {row["setting"]["eta"]: row for row in json.loads(calibrated.read_text())["rows"]}
    from inseg_log.replayer.reader import Recording

    with Recording.open(training_room) as rec:
        recorded_eta = rec.manifest.config["cluster"]["eta"]
    assert recorded_eta == 1.5, "the grid below holds the recorded eta and a sharper one"
    recorded = rows[recorded_eta]
    assert recorded["mean"] == pytest.approx(systems["ours"]["mean_iou"], abs=1e-9)
    assert recorded["hungarian"] == pytest.approx(systems["ours_hungarian"]["mean_iou"], abs=1e-9)
    # a sharper kernel (eta 6) splits the graph into more clusters on this room
    assert rows[6]["clusters_median"] > recorded["clusters_median"]


def test_evaluation_seed_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "eval_room.mcap"
    result = run_cli("record", "synthetic:seed=3,frames=1", "-o", str(path), "--no-progress")
    assert result.returncode == 0, result.stderr
    result = _tool(str(path))
    assert result.returncode != 0
    assert "evaluation seed" in result.stderr
    assert "Traceback" not in result.stderr
