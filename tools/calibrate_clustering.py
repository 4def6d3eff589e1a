"""Score clustering settings on recorded training rooms without re-running the pipeline.

    python tools/calibrate_clustering.py RUN.mcap [RUN.mcap ...] \
        --grid "eta=4,6,10" --grid "knn=none,10" [--set mode=geo_only] [--every 5]

Reads each recording's per-segment feature tables (/features/segments), rendered label maps and
ground-truth classes at every ``--every``-th processed frame, clusters the tables with every
combination of the ``--grid`` values (cluster config keys, on top of the recording's own cluster
config and ``--set``), and prints the pooled Table 1/2 figures (majority and one-to-one mean IoU,
novel classes) per setting. Cluster ids are kept stable over the evaluated frames with the
stage's tracker, as in a recording.

Use it on training rooms only (synthetic seeds outside inseg_log.eval_seeds.EVAL_SEEDS): the
constants it selects are then results on the evaluation seeds, not fits to them.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from inseg_log.algorithms.mcl import ClusterTracker, MclConfig, cluster_image_u16, cluster_segments
from inseg_log.arrays import unpack_array, unpack_image
from inseg_log.eval_seeds import EVAL_SEEDS
from inseg_log.replayer.evaluate import (
    GT_CLASS,
    SEGMAP_RENDERED,
    SEGMENT_FEATURES,
    OverlapAccumulator,
    Scores,
    aggregate,
    hungarian_mapping,
    majority_mapping,
    mapped_confusion,
    select_frames,
)
from inseg_log.replayer.reader import Recording


@dataclass
class FrameData:
    labels: np.ndarray
    cnn: np.ndarray
    geo: np.ndarray
    entropy: np.ndarray
    shape: np.ndarray | None
    rendered: np.ndarray  # (H, W) uint16 segment labels
    gt: np.ndarray


def load(path: Path, every: int) -> tuple[list[FrameData], dict]:
    """Evaluated frames of one recording and its cluster config."""
    frames: list[FrameData] = []
    with Recording.open(path) as rec:
        manifest = rec.manifest
        seed = (manifest.source or {}).get("seed") if manifest else None
        if seed in EVAL_SEEDS:
            sys.exit(f"{path}: synthetic seed {seed} is an evaluation seed; calibrate elsewhere")
        chosen = select_frames(rec.processed_frames(), None, every)
        topics = [SEGMENT_FEATURES, SEGMAP_RENDERED, GT_CLASS]
        for _, _, group in rec.iter_frames(topics, frames=chosen):
            if not all(t in group for t in topics):
                continue
            table = group[SEGMENT_FEATURES].message
            shape = unpack_array(table.shape) if table.HasField("shape") else None
            frames.append(
                FrameData(
                    labels=unpack_array(table.labels).astype(np.int64),
                    cnn=unpack_array(table.cnn),
                    geo=unpack_array(table.geo),
                    entropy=unpack_array(table.entropy),
                    shape=shape if shape is not None and shape.size else None,
                    rendered=unpack_image(group[SEGMAP_RENDERED].message),
                    gt=unpack_image(group[GT_CLASS].message),
                )
            )
        config = dict(manifest.config.get("cluster", {})) if manifest else {}
    return frames, config


def score(sequences: list[list[FrameData]], config: MclConfig) -> dict[str, float]:
    """Pooled majority / one-to-one scores of ``config`` over the sequences."""
    majority, hungarian, clusters = [], [], []
    for frames in sequences:
        tracker = ClusterTracker()
        acc = OverlapAccumulator()
        for f in frames:
            result = cluster_segments(f.cnn, f.geo, f.entropy, config, f.shape)
            ids = tracker.update(f.labels, result.assignment)
            acc.add(cluster_image_u16(f.rendered, f.labels, ids), f.gt)
            clusters.append(result.n_clusters)
        for scores, fn, name in ((majority, majority_mapping, "majority"),
                                 (hungarian, hungarian_mapping, "hungarian")):  # fmt: skip
            scores.append(Scores(name, mapped_confusion(acc.counts, fn(acc.counts)), 1, name))
    m, h = aggregate(majority), aggregate(hungarian)
    return {
        "mean": m.mean_iou or 0.0,
        "novel": m.mean_iou_novel or 0.0,
        "trained": m.mean_iou_trained or 0.0,
        "hungarian": h.mean_iou or 0.0,
        "clusters_median": float(np.median(clusters)),
    }


def _value(text: str):
    if text.lower() in ("none", "null"):
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    if text.startswith("(") or text.startswith("["):
        return tuple(float(v) for v in text.strip("()[]").split(";"))
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recordings", nargs="+", type=Path)
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--every", type=int, default=5)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    sequences, base = [], {}
    for path in args.recordings:
        frames, base = load(path, args.every)
        sequences.append(frames)
    fixed = {k: _value(v) for k, v in (s.split("=", 1) for s in args.set)}
    grid = [
        (k, [_value(v) for v in vs.split(",")]) for k, vs in (g.split("=", 1) for g in args.grid)
    ]
    keys = [k for k, _ in grid]
    rows = []
    for values in itertools.product(*(vs for _, vs in grid)) if grid else [()]:
        setting = dict(zip(keys, values, strict=True))
        config = MclConfig(**{**base, **fixed, **setting})
        result = score(sequences, config)
        rows.append({"setting": setting, **result})
        print(
            f"{json.dumps(setting):60s} mean {result['mean']:5.1f}  novel {result['novel']:5.1f}  "
            f"trained {result['trained']:5.1f}  1:1 {result['hungarian']:5.1f}  "
            f"clusters {result['clusters_median']:.0f}",
            flush=True,
        )
    if args.json:
        args.json.write_text(json.dumps({"fixed": fixed, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
