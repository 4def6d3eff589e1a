"""Markdown table of ``inseg-log eval --ablation --json`` results of single-frame recordings.

Usage: record and evaluate each labelled frame, then tabulate::

    for d in ../shared/data/nyuv2-test-8/nyu-*; do n=$(basename $d)
      inseg-log record 7scenes:$d -o out/$n.mcap && inseg-log eval out/$n.mcap --ablation \
          --json out/$n.json; done
    .venv/bin/python tools/real_frames_table.py out/nyu-*.json

One row per frame and a pooled row (confusions summed over the frames, each frame mapped
separately, as ``inseg-log eval`` pools sequences). Cluster rows show the mean IoU over all
classes present, with majority / one-to-one (Hungarian) mapping; U-Net and segment-level
semantic mapping the mean over trained classes (their only outputs). ``clusters``: distinct
cluster ids in ``/cluster/image`` of the frame (from the ``.mcap`` beside the ``.json``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from inseg_log.arrays import unpack_image
from inseg_log.replayer.evaluate import Scores
from inseg_log.replayer.reader import Recording

COLUMNS = (
    ("U-Net", "unet"),
    ("Seg. sem.", "segment_semantic"),
    ("Ours maj.", "ours"),
    ("Ours 1:1", "ours_hungarian"),
    ("GEO maj.", "ours_geo_only"),
    ("GEO 1:1", "ours_geo_only_hungarian"),
    ("CNN maj.", "ours_cnn_only"),
    ("CNN 1:1", "ours_cnn_only_hungarian"),
)


def load_scores(path: Path) -> dict[str, Scores]:
    """System key -> Scores of one ``--json`` result."""
    data = json.loads(Path(path).read_text())
    return {
        key: Scores(
            s["label"], np.array(s["confusion"], np.int64), s["frames"], s["mapping"],
            s["trained_only"],
        )
        for key, s in data["systems"].items()
    }


def cluster_count(mcap: Path) -> int | None:
    """Distinct non-zero cluster ids of the recording's last ``/cluster/image``."""
    if not mcap.is_file():
        return None
    ids = None
    with Recording.open(mcap) as rec:
        for msg in rec.messages(["/cluster/image"]):
            ids = unpack_image(msg.message)
    return None if ids is None else int(np.count_nonzero(np.unique(ids)))


def _value(scores: Scores) -> float | None:
    return scores.mean_iou_trained if scores.trained_only else scores.mean_iou


def table(paths: list[Path]) -> str:
    """The markdown table (see module docstring)."""
    head = "| frame | " + " | ".join(c for c, _ in COLUMNS) + " | clusters |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    pooled: dict[str, Scores] = {}
    for path in paths:
        scores = load_scores(path)
        for key, s in scores.items():
            pooled[key] = pooled[key] + s if key in pooled else s
        n = cluster_count(path.with_suffix(".mcap"))
        cells = [_fmt(_value(scores[key])) for _, key in COLUMNS]
        lines.append(f"| {path.stem} | " + " | ".join(cells) + f" | {'-' if n is None else n} |")
    cells = [_fmt(_value(pooled[key])) for _, key in COLUMNS]
    lines.append("| **pooled** | " + " | ".join(cells) + " | |")
    return "\n".join(lines)


def _fmt(value: float | None) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.1f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("json", nargs="+", type=Path)
    args = parser.parse_args()
    print(table(sorted(args.json)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
