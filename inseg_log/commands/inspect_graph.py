"""Diagnose the clustering graph of a recording: distances, similarities, degrees, cluster purity.

    inseg-log inspect-graph run.mcap [--frame N] [--set cluster.eta=10] [--json]

Rebuilds the clustering input of one frame (the /features/segments table, default: the last
processed frame) with the recording's cluster config (or, with --defaults, this version's) plus
--set overrides, and prints the
distribution of every distance term and of the final distance and similarity, the node degree,
the cluster count and sizes, and, when the recording has /gt/class, how clusters relate to the
ground-truth classes (purity, coverage, classes per cluster, clusters per class, and each term's
distances between segments of the same and of different classes).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from inseg_log.errors import ConfigError, RecordingError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="an inseg-log recording with /features/segments")
    parser.add_argument("--frame", type=int, help="frame to inspect (default: the last one)")
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.add_argument(
        "--defaults",
        action="store_true",
        help="start from this version's cluster defaults instead of the recording's config",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="cluster.PARAM=VALUE",
        help="override one cluster setting (repeatable)",
    )


def inspect_frame(
    path: Path, frame: int | None, overrides: list[str], defaults: bool = False
) -> dict[str, Any]:
    """The graph statistics of one frame of ``path`` as JSON-able data."""
    from pydantic import ValidationError

    from inseg_log.algorithms import graph_stats as gs
    from inseg_log.algorithms.mcl import (
        MclConfig,
        entropy_weights,
        markov_cluster,
        segment_distances,
        similarity_graph,
        term_distances,
    )
    from inseg_log.arrays import unpack_array, unpack_image
    from inseg_log.classes import CLASS_NAMES
    from inseg_log.config import apply_overrides, format_validation_error
    from inseg_log.replayer.evaluate import GT_CLASS, SEGMAP_RENDERED, SEGMENT_FEATURES
    from inseg_log.replayer.reader import Recording

    with Recording.open(path) as rec:
        if SEGMENT_FEATURES not in rec.channels or not rec.channels[SEGMENT_FEATURES].message_count:
            raise RecordingError(f"{path}: no {SEGMENT_FEATURES} to inspect")
        processed = rec.processed_frames()
        if frame is None:
            frame = processed[-1]
        elif frame not in processed:
            raise ConfigError(
                f"--frame {frame}: not a processed frame of {path} "
                f"({processed[0]}..{processed[-1]})"
            )
        topics = [t for t in (SEGMENT_FEATURES, SEGMAP_RENDERED, GT_CLASS) if t in rec.channels]
        group = next(g for _, _, g in rec.iter_frames(topics, frames=[frame]))
        manifest = rec.manifest
        base = manifest.config if manifest and not defaults else {}
    cluster_overrides = []
    for text in overrides:
        if not text.startswith("cluster."):
            raise ConfigError(f"--set {text}: inspect-graph only takes cluster.* settings")
        cluster_overrides.append(text.removeprefix("cluster."))
    try:
        config = MclConfig.model_validate(
            apply_overrides(dict(base.get("cluster", {})), cluster_overrides)
        )
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, section="cluster")) from None
    if SEGMENT_FEATURES not in group:
        raise RecordingError(f"{path}: frame {frame} has no {SEGMENT_FEATURES}")
    table = group[SEGMENT_FEATURES].message
    labels = unpack_array(table.labels).astype(np.int64)
    cnn, geo, entropy = (unpack_array(table.cnn), unpack_array(table.geo),
                         unpack_array(table.entropy))  # fmt: skip
    shape = unpack_array(table.shape) if table.HasField("shape") else None
    if shape is not None and shape.shape[0] != labels.size:
        shape = None
    terms = term_distances(cnn, geo, entropy, config, shape)
    d = segment_distances(cnn, geo, entropy, config, shape)
    s = similarity_graph(d, config).toarray()
    result = markov_cluster(s, config)
    edges, weight = gs.degree(s)
    out: dict[str, Any] = {
        "file": str(path),
        "frame": frame,
        "segments": int(labels.size),
        "config": config.model_dump(mode="json"),
        "entropy_weight": gs.distribution(entropy_weights(entropy, config.n_trained_classes)),
        "terms": {name: gs.distribution(gs.upper(v)) for name, v in terms.items()},
        "distance": gs.distribution(gs.upper(d)),
        "similarity": gs.distribution(gs.upper(s)),
        "degree": {"edges": gs.distribution(edges), "weight": gs.distribution(weight)},
        "clusters": int(result.n_clusters),
        "cluster_sizes": gs.distribution(np.bincount(result.assignment)),
        "mcl": {"iterations": result.n_iter, "converged": result.converged},
    }
    if GT_CLASS in group and SEGMAP_RENDERED in group:
        counts, majority = gs.segment_classes(
            unpack_image(group[SEGMAP_RENDERED].message),
            unpack_image(group[GT_CLASS].message),
            labels,
            len(CLASS_NAMES),
        )
        quality = gs.cluster_quality(result.assignment, counts)
        out["ground_truth"] = {
            "purity": quality.purity,
            "coverage": quality.coverage,
            "classes_per_cluster": gs.distribution(quality.classes_per_cluster),
            "clusters_per_class": {
                CLASS_NAMES[c]: n for c, n in sorted(quality.clusters_per_class.items())
            },
            "terms_by_class": gs.same_class_split({**terms, "distance": d}, majority),
        }
    return out


def _row(name: str, stats: dict[str, float]) -> str:
    cells = " ".join(f"{stats[k]:8.3f}" for k in ("min", "p10", "median", "p90", "max"))
    return f"  {name:28s}{cells}"


def format_report(report: dict[str, Any]) -> str:
    head = " ".join(f"{k:>8s}" for k in ("min", "p10", "median", "p90", "max"))
    lines = [
        f"{report['file']} frame {report['frame']}: {report['segments']} segments, mode "
        f"{report['config']['mode']}, eta {report['config']['eta']}",
        f"  {'':28s}{head}",
        _row("entropy weight w (eq. 10)", report["entropy_weight"]),
    ]
    lines += [_row(f"term {name}", v) for name, v in report["terms"].items()]
    lines += [
        _row("distance d", report["distance"]),
        _row("similarity s", report["similarity"]),
        _row("degree (edges)", report["degree"]["edges"]),
        _row("degree (weight)", report["degree"]["weight"]),
        _row("cluster size (segments)", report["cluster_sizes"]),
        f"  clusters: {report['clusters']} (MCL {report['mcl']['iterations']} iterations, "
        f"{'converged' if report['mcl']['converged'] else 'NOT converged'})",
    ]
    gt = report.get("ground_truth")
    if gt:
        lines += [
            f"  ground truth: purity {gt['purity']:.3f}, coverage {gt['coverage']:.3f}",
            _row("classes per cluster", gt["classes_per_cluster"]),
            "  clusters per class: "
            + ", ".join(f"{k} {v}" for k, v in gt["clusters_per_class"].items()),
            "  distances, same class vs different class (median, p10-p90):",
        ]
        for name, split in gt["terms_by_class"].items():
            a, b = split["same"], split["different"]
            lines.append(
                f"    {name:10s} same {a['median']:.3f} ({a['p10']:.3f}-{a['p90']:.3f})   "
                f"different {b['median']:.3f} ({b['p10']:.3f}-{b['p90']:.3f})"
            )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    report = inspect_frame(args.file, args.frame, list(args.overrides), args.defaults)
    print(json.dumps(report, indent=1) if args.json else format_report(report))
    return 0
