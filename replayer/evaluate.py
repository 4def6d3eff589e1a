"""Per-class IoU of a recording against its ground truth: the rows of the paper's Tables 1 and 2.

Every system is reduced to one **class confusion matrix** ``C`` (14, 14) int64 over the
evaluated pixels: ``C[p, g]`` counts pixels predicted as class ``p`` (0 = no prediction) whose
ground truth is class ``g`` (column 0, GT "unknown", is always zero: those pixels are ignored).
IoU of class c = C[c, c] / (row c + column c - C[c, c]) (intersection over union; pixels without
a prediction count as false negatives of their GT class). Confusions of several recordings are
summed before the IoU is taken, so a benchmark over sequences weights every pixel equally (as the
paper evaluates over all test frames).

Systems (rows of Table 1, the paper's sec. 4):

- ``unet``: per-pixel argmax of the network (``/unet/prediction``); trained classes only.
- ``segment_semantic``: segment-level semantic mapping after Nakajima et al. 2018 -- each 3D
  segment of ``/segmap/rendered`` takes the argmax of its incrementally averaged softmax
  (``/features/segments`` ``mean_probs``); trained classes only.
- ``ours`` (and ``ours_depth_only``, the paper's "Ours + 3D Map [Tateno]"): the unlabelled
  clusters of ``/cluster/image``, mapped to classes by their overlap with the GT over all
  evaluated frames of the recording, either **majority** (each cluster -> the GT class it
  overlaps most; many clusters may share a class) or **hungarian** (one-to-one, scipy's
  ``linear_sum_assignment`` maximising the total overlap; unassigned clusters predict nothing, so
  their pixels count as false negatives).

IoU values are in **percent** (like the paper); classes that neither occur in the GT nor are
predicted have an undefined IoU (NaN, ``null`` in JSON) and are left out of the means.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.optimize import linear_sum_assignment

from inseg_log.arrays import unpack_array, unpack_image
from inseg_log.classes import CLASS_ID, CLASS_NAMES, NOVEL_CLASSES, TABLE_ORDER, TRAINED_CLASSES
from inseg_log.errors import RecordingError

N_CLASSES = len(CLASS_NAMES)  # 14: unknown + 13
GT_CLASS = "/gt/class"
CLUSTER_IMAGE = "/cluster/image"
UNET_PREDICTION = "/unet/prediction"
SEGMAP_RENDERED = "/segmap/rendered"
SEGMENT_FEATURES = "/features/segments"
#: network output index -> class id (TRAINED_CLASSES order)
TRAINED_CLASS_IDS = np.array([CLASS_ID[c] for c in TRAINED_CLASSES], dtype=np.int64)

ClusterMapping = Literal["majority", "hungarian"]

#: Short column headers of the paper's tables, in TABLE_ORDER.
SHORT_NAMES: dict[str, str] = {
    "bed": "bed",
    "books": "book",
    "chair": "chair",
    "floor": "floor",
    "furniture": "furn.",
    "objects": "obj.",
    "sofa": "sofa",
    "table": "table",
    "wall": "wall",
    "ceiling": "ceil.",
    "picture": "pict.",
    "tv": "tv",
    "window": "wind.",
}

#: The paper's numbers (NYUDv2, percent), Tables 1 and 2, for the comparison in docs/results.md.
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "U-Net": dict(
        zip(
            TABLE_ORDER[:9],
            (50.32, 22.42, 36.55, 55.62, 36.85, 27.27, 48.44, 33.78, 55.14),
            strict=True,
        )
    ),
    "Nakajima et al. 2018": dict(
        zip(
            TABLE_ORDER[:9],
            (62.82, 27.27, 42.56, 68.43, 44.62, 24.63, 45.04, 42.30, 26.82),
            strict=True,
        )
    ),
    "Ours + 3D Map [Tateno]": dict(
        zip(
            TABLE_ORDER,
            (
                62.80,
                23.96,
                33.10,
                63.41,
                50.58,
                27.28,
                58.68,
                40.23,
                54.53,
                31.42,
                19.37,
                43.98,
                31.30,
            ),
            strict=True,
        )
    ),
    "Ours": dict(
        zip(
            TABLE_ORDER,
            (
                64.22,
                22.28,
                41.79,
                67.38,
                56.15,
                28.61,
                49.31,
                40.95,
                63.18,
                29.30,
                28.69,
                52.20,
                53.92,
            ),
            strict=True,
        )
    ),
}
PAPER_MEAN: dict[str, float] = {
    "Ours + 3D Map [Tateno]": 41.59,
    "Ours": 46.05,
    "Ours GEO-only": 42.24,
    "Ours CNN-only": 42.22,
}


# -- overlaps and confusions ------------------------------------------------------------------


def _check_pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.ndim != 2 or pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} must be equal 2-D")
    if not (np.issubdtype(pred.dtype, np.integer) and np.issubdtype(gt.dtype, np.integer)):
        raise ValueError(f"label images must be integer, got {pred.dtype} and {gt.dtype}")
    if gt.size and (gt.min() < 0 or gt.max() >= N_CLASSES):
        raise ValueError(f"ground-truth class ids must be in 0..{N_CLASSES - 1}")
    if pred.size and pred.min() < 0:
        raise ValueError("prediction ids must be non-negative")
    return pred, gt


def overlap_counts(pred: np.ndarray, gt: np.ndarray, n_pred: int | None = None) -> np.ndarray:
    """Joint histogram of prediction ids and GT classes over pixels with known GT.

    Args:
        pred: (H, W) non-negative integer ids (a class id, a cluster id or a segment label;
            0 = no prediction).
        gt: (H, W) integer class ids of inseg_log.classes, 0 = unknown (ignored).
        n_pred: number of rows (default ``pred.max() + 1``); must exceed every id.

    Returns (n_pred, 14) int64: ``[p, g]`` = pixels with prediction p and GT class g >= 1
    (column 0 is zero).
    """
    pred, gt = _check_pair(pred, gt)
    top = int(pred.max(initial=0)) + 1
    n = top if n_pred is None else n_pred
    if n < top:
        raise ValueError(f"n_pred={n} is not above the largest prediction id {top - 1}")
    known = gt.ravel() > 0
    key = pred.ravel()[known].astype(np.int64) * N_CLASSES + gt.ravel()[known]
    return np.bincount(key, minlength=n * N_CLASSES).reshape(n, N_CLASSES)


class OverlapAccumulator:
    """Sums ``overlap_counts`` over frames; rows grow with the largest id seen."""

    def __init__(self) -> None:
        self.counts = np.zeros((1, N_CLASSES), np.int64)

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """Add one frame: ``pred`` (H, W) ids, ``gt`` (H, W) class ids (see overlap_counts)."""
        frame = overlap_counts(pred, gt)
        if len(frame) > len(self.counts):
            grown = np.zeros((len(frame), N_CLASSES), np.int64)
            grown[: len(self.counts)] = self.counts
            self.counts = grown
        self.counts[: len(frame)] += frame


def majority_mapping(overlap: np.ndarray) -> np.ndarray:
    """Each prediction id -> the GT class it overlaps most (many ids may share one class).

    Args:
        overlap: (P, 14) int64 from ``overlap_counts``; row 0 is "no prediction".

    Returns (P,) int64 class ids; row 0 and ids that never overlap known GT map to 0 (none).
    Ties go to the smaller class id (deterministic).
    """
    overlap = _check_overlap(overlap)
    mapping = np.argmax(overlap[:, 1:], axis=1) + 1
    mapping[overlap[:, 1:].sum(axis=1) == 0] = 0
    mapping[0] = 0
    return mapping.astype(np.int64)


def hungarian_mapping(overlap: np.ndarray) -> np.ndarray:
    """One-to-one prediction id -> class maximising the total overlap (Kuhn-Munkres).

    Args:
        overlap: (P, 14) int64 from ``overlap_counts``; row 0 is "no prediction".

    Returns (P,) int64 class ids; at most one id per class; row 0, unassigned ids and ids
    assigned to a class they do not overlap map to 0 (their pixels become false negatives).
    """
    overlap = _check_overlap(overlap)
    mapping = np.zeros(len(overlap), np.int64)
    if len(overlap) > 1:
        rows, cols = linear_sum_assignment(overlap[1:, 1:], maximize=True)
        gain = overlap[1:, 1:][rows, cols]
        mapping[rows[gain > 0] + 1] = cols[gain > 0] + 1
    return mapping


def _check_overlap(overlap: np.ndarray) -> np.ndarray:
    overlap = np.asarray(overlap)
    if overlap.ndim != 2 or overlap.shape[1] != N_CLASSES or len(overlap) == 0:
        raise ValueError(f"overlap must be (P >= 1, {N_CLASSES}), got {overlap.shape}")
    return overlap


def mapped_confusion(overlap: np.ndarray, mapping: np.ndarray) -> np.ndarray:
    """Class confusion (14, 14) of the ids of ``overlap`` relabelled by ``mapping``.

    Args:
        overlap: (P, 14) int64 overlaps of prediction ids with GT classes.
        mapping: (P,) class id of every prediction id (0 = none).
    """
    overlap = _check_overlap(overlap)
    mapping = np.asarray(mapping, np.int64)
    if mapping.shape != (len(overlap),) or mapping.min() < 0 or mapping.max() >= N_CLASSES:
        raise ValueError(f"mapping must be ({len(overlap)},) class ids in 0..{N_CLASSES - 1}")
    confusion = np.zeros((N_CLASSES, N_CLASSES), np.int64)
    np.add.at(confusion, mapping, overlap)
    return confusion


# -- scores -----------------------------------------------------------------------------------


def class_iou(confusion: np.ndarray) -> np.ndarray:
    """IoU per class id (14,) float64 in percent from a (14, 14) confusion (rows predicted,
    columns GT); NaN where the class is neither in the GT nor predicted; entry 0 is NaN."""
    confusion = np.asarray(confusion, np.float64)
    if confusion.shape != (N_CLASSES, N_CLASSES):
        raise ValueError(f"confusion must be ({N_CLASSES}, {N_CLASSES}), got {confusion.shape}")
    inter = np.diag(confusion)
    union = confusion.sum(axis=0) + confusion.sum(axis=1) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = 100.0 * inter / union
    iou[union == 0] = np.nan
    iou[0] = np.nan
    return iou


def _mean(values: Iterable[float]) -> float | None:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else None


@dataclass(frozen=True)
class Scores:
    """One row of Table 1 or 2.

    Attributes:
        label: row name as printed.
        confusion: (14, 14) int64 class confusion summed over the evaluated frames.
        frames: number of evaluated frames.
        mapping: "majority" | "hungarian" for cluster rows, "argmax" for supervised rows.
        trained_only: the system predicts only TRAINED_CLASSES (novel columns print "-").
    """

    label: str
    confusion: np.ndarray
    frames: int
    mapping: str
    trained_only: bool = False

    @property
    def iou(self) -> dict[str, float]:
        """Class name -> IoU percent (NaN = undefined), in TABLE_ORDER."""
        values = class_iou(self.confusion)
        return {c: float(values[CLASS_ID[c]]) for c in TABLE_ORDER}

    @property
    def mean_iou_trained(self) -> float | None:
        iou = self.iou
        return _mean(iou[c] for c in TRAINED_CLASSES)

    @property
    def mean_iou_novel(self) -> float | None:
        if self.trained_only:
            return None
        iou = self.iou
        return _mean(iou[c] for c in NOVEL_CLASSES)

    @property
    def mean_iou(self) -> float | None:
        """Mean over the 13 classes (None for trained-only systems, like the paper's "-")."""
        if self.trained_only:
            return None
        return _mean(self.iou.values())

    def __add__(self, other: Scores) -> Scores:
        """Pixel-weighted aggregate of two evaluations of the same system."""
        if (self.mapping, self.trained_only) != (other.mapping, other.trained_only):
            raise ValueError(f"cannot add scores of {self.label!r} and {other.label!r}")
        return Scores(
            self.label,
            self.confusion + other.confusion,
            self.frames + other.frames,
            self.mapping,
            self.trained_only,
        )

    def to_json(self) -> dict[str, Any]:
        """The JSON form: label, iou {class: percent or null}, mean_iou, mean_iou_trained,
        mean_iou_novel, frames, mapping, trained_only, confusion (14 x 14 list)."""
        return {
            "label": self.label,
            "iou": {c: (v if np.isfinite(v) else None) for c, v in self.iou.items()},
            "mean_iou": self.mean_iou,
            "mean_iou_trained": self.mean_iou_trained,
            "mean_iou_novel": self.mean_iou_novel,
            "frames": self.frames,
            "mapping": self.mapping,
            "trained_only": self.trained_only,
            "confusion": self.confusion.tolist(),
        }


# -- one recording ----------------------------------------------------------------------------

#: system key -> printed label, Table 1 order
TABLE1_ROWS: dict[str, str] = {
    "unet": "U-Net",
    "segment_semantic": "Segment-level semantic mapping (Nakajima 2018 style)",
    "ours_depth_only": "Ours + depth-only map",
    "ours": "Ours",
}
#: Table 2 rows
TABLE2_ROWS: dict[str, str] = {
    "ours_geo_good_only": "Ours GEO-only, GOOD alone (paper)",
    "ours_geo_only": "Ours GEO-only",
    "ours_cnn_only": "Ours CNN-only",
    "ours_good_only": "Ours, GOOD alone (paper)",
    "ours": "Ours",
}


@dataclass
class RecordingOverlaps:
    """Accumulated overlaps of one recording's evaluated frames.

    Attributes:
        frames: evaluated frame indices.
        unet: (14, 14) confusion of /unet/prediction (None when the channel is absent).
        segment_semantic: (14, 14) confusion of the per-segment mean-softmax argmax (None when
            /segmap/rendered or /features/segments is absent).
        clusters: (P, 14) overlaps of cluster ids of /cluster/image (None when absent).
    """

    frames: list[int] = field(default_factory=list)
    unet: np.ndarray | None = None
    segment_semantic: np.ndarray | None = None
    clusters: np.ndarray | None = None

    def cluster_scores(self, label: str, mapping: ClusterMapping) -> Scores:
        """Scores of the clusters under ``mapping`` (majority or hungarian)."""
        if self.clusters is None:
            raise RecordingError(f"no {CLUSTER_IMAGE} in the recording to evaluate")
        fn = majority_mapping if mapping == "majority" else hungarian_mapping
        confusion = mapped_confusion(self.clusters, fn(self.clusters))
        return Scores(label, confusion, len(self.frames), mapping)

    def supervised_scores(self, key: Literal["unet", "segment_semantic"]) -> Scores | None:
        confusion = getattr(self, key)
        if confusion is None:
            return None
        return Scores(TABLE1_ROWS[key], confusion, len(self.frames), "argmax", trained_only=True)


def segment_class_image(
    rendered: np.ndarray, labels: np.ndarray, mean_probs: np.ndarray
) -> np.ndarray:
    """Segment-level semantic labels (Nakajima et al. 2018): each 3D segment's class is the
    argmax of its mean softmax.

    Args:
        rendered: (H, W) integer map labels per pixel (0 = no segment).
        labels: (L,) segment labels of the feature table.
        mean_probs: (L, 9) mean softmax per segment, TRAINED_CLASSES order.

    Returns (H, W) int64 class ids; pixels of label 0 or of labels absent from the table -> 0.
    """
    labels = np.asarray(labels, np.int64)
    mean_probs = np.asarray(mean_probs)
    if mean_probs.shape != (len(labels), len(TRAINED_CLASSES)):
        raise ValueError(
            f"mean_probs must be ({len(labels)}, {len(TRAINED_CLASSES)}), got {mean_probs.shape}"
        )
    rendered = np.asarray(rendered, np.int64)
    top = int(max(rendered.max(initial=0), labels.max(initial=0))) + 1
    lut = np.zeros(top, np.int64)
    if len(labels):
        lut[labels] = TRAINED_CLASS_IDS[np.argmax(mean_probs, axis=1)]
    lut[0] = 0
    return lut[rendered]


def select_frames(processed: Sequence[int], frames: Any = None, every: int = 1) -> list[int]:
    """Evaluated frames: the processed frames in ``frames`` (a FrameRange or None = all),
    then every ``every``-th of them (starting with the first)."""
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    chosen = [f for f in processed if frames is None or f in frames]
    return chosen[::every]


def accumulate_recording(path: str | Path, frames: Any = None, every: int = 1) -> RecordingOverlaps:
    """Read a recording and accumulate every system's overlaps over the evaluated frames.

    Args:
        path: an inseg-log recording with ``/gt/class``.
        frames: a FrameRange (``A:B``) or None (all processed frames).
        every: evaluate every N-th of those frames.

    Raises RecordingError when the recording has no ground truth or no evaluated frames.
    """
    from inseg_log.replayer.reader import Recording

    with Recording.open(path) as rec:
        if GT_CLASS not in rec.channels or not rec.channels[GT_CLASS].message_count:
            raise RecordingError(
                f"{path}: no {GT_CLASS} ground truth to evaluate against (record a source with "
                "ground-truth classes, e.g. synthetic)"
            )
        chosen = select_frames(rec.processed_frames(), frames, every)
        if not chosen:
            raise RecordingError(f"{path}: no processed frames in the evaluated range")
        present = {t for t, c in rec.channels.items() if c.message_count}
        topics = [
            t
            for t in (GT_CLASS, CLUSTER_IMAGE, UNET_PREDICTION, SEGMAP_RENDERED, SEGMENT_FEATURES)
            if t in present
        ]
        has_segments = SEGMAP_RENDERED in present and SEGMENT_FEATURES in present
        unet = OverlapAccumulator() if UNET_PREDICTION in present else None
        segment = OverlapAccumulator() if has_segments else None
        clusters = OverlapAccumulator() if CLUSTER_IMAGE in present else None
        seen: list[int] = []
        for frame, _, group in rec.iter_frames(topics, frames=chosen):
            if GT_CLASS not in group:
                continue
            gt = unpack_image(group[GT_CLASS].message)
            seen.append(frame)
            if clusters is not None and CLUSTER_IMAGE in group:
                clusters.add(unpack_image(group[CLUSTER_IMAGE].message), gt)
            if unet is not None and UNET_PREDICTION in group:
                unet.add(unpack_image(group[UNET_PREDICTION].message), gt)
            if segment is not None and SEGMAP_RENDERED in group and SEGMENT_FEATURES in group:
                table = group[SEGMENT_FEATURES].message
                image = segment_class_image(
                    unpack_image(group[SEGMAP_RENDERED].message),
                    unpack_array(table.labels),
                    unpack_array(table.mean_probs),
                )
                segment.add(image, gt)
    if not seen:
        raise RecordingError(f"{path}: none of the evaluated frames has {GT_CLASS}")

    def as_confusion(acc: OverlapAccumulator | None) -> np.ndarray | None:
        if acc is None:
            return None
        confusion = np.zeros((N_CLASSES, N_CLASSES), np.int64)
        rows = min(len(acc.counts), N_CLASSES)
        confusion[:rows] = acc.counts[:rows]
        return confusion

    return RecordingOverlaps(
        frames=seen,
        unet=as_confusion(unet),
        segment_semantic=as_confusion(segment),
        clusters=clusters.counts if clusters is not None else None,
    )


# -- tables -----------------------------------------------------------------------------------


def _cell(value: float | None, width: int) -> str:
    if value is None or not np.isfinite(value):
        return "-".rjust(width)
    return f"{value:.2f}".rjust(width)


def format_table(rows: Sequence[Scores], title: str = "") -> str:
    """The paper's Table 1/2 layout as text: 9 trained, 4 novel classes, mean IoU (percent),
    then the means over the trained and over the novel classes."""
    width = 6
    name_w = max([len(r.label) for r in rows] + [len("Method")])
    head_trained = " ".join(SHORT_NAMES[c].rjust(width) for c in TRAINED_CLASSES)
    head_novel = " ".join(SHORT_NAMES[c].rjust(width) for c in NOVEL_CLASSES)
    means = " ".join(h.rjust(width) for h in ("mean", "tr.", "nov."))
    header = f"{'Method'.ljust(name_w)} | {head_trained} | {head_novel} | {means}"
    lines = [title] if title else []
    lines += [header, "-" * len(header)]
    for row in rows:
        iou = row.iou
        trained = " ".join(_cell(iou[c], width) for c in TRAINED_CLASSES)
        novel = " ".join(_cell(None if row.trained_only else iou[c], width) for c in NOVEL_CLASSES)
        summary = " ".join(
            _cell(v, width) for v in (row.mean_iou, row.mean_iou_trained, row.mean_iou_novel)
        )
        lines.append(f"{row.label.ljust(name_w)} | {trained} | {novel} | {summary}")
    return "\n".join(lines)


def markdown_table(rows: Sequence[Scores]) -> str:
    """The same table as GitHub markdown (for docs/results.md)."""
    cols = [SHORT_NAMES[c] for c in TABLE_ORDER] + ["**mean**", "mean tr.", "mean nov."]
    lines = ["| Method | " + " | ".join(cols) + " |", "|---" + "|---:" * len(cols) + "|"]
    for row in rows:
        iou = row.iou
        cells = [
            _cell(None if (row.trained_only and c in NOVEL_CLASSES) else iou[c], 0).strip()
            for c in TABLE_ORDER
        ]
        cells += [
            _cell(v, 0).strip() for v in (row.mean_iou, row.mean_iou_trained, row.mean_iou_novel)
        ]
        lines.append(f"| {row.label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def tables_text(systems: Mapping[str, Scores], ablation: bool, markdown: bool = False) -> str:
    """Table 1 (majority, then Hungarian cluster rows) and with ``ablation`` Table 2 (both
    mappings), as text or markdown."""
    parts = [
        ("Table 1: IoU (%), clusters -> majority class", table1_rows(systems)),
        (
            "Table 1, one-to-one (Hungarian) cluster mapping",
            [r for r in table1_rows(systems, "hungarian") if not r.trained_only],
        ),
    ]
    if ablation:
        parts += [
            ("Table 2: ablation, IoU (%), majority mapping", table2_rows(systems)),
            ("Table 2, one-to-one (Hungarian) cluster mapping", table2_rows(systems, "hungarian")),
        ]
    blocks = []
    for title, rows in parts:
        if rows:
            blocks.append(
                f"**{title}**\n\n{markdown_table(rows)}" if markdown else format_table(rows, title)
            )
    return "\n\n".join(blocks)


def aggregate(scores: Iterable[Scores]) -> Scores:
    """Pixel-weighted sum of evaluations of one system over several recordings."""
    items = list(scores)
    if not items:
        raise ValueError("nothing to aggregate")
    total = items[0]
    for item in items[1:]:
        total = total + item
    return total


def system_scores(
    overlaps: RecordingOverlaps, key: str, label: str | None = None
) -> dict[str, Scores]:
    """The Scores of one cluster system (``key`` e.g. "ours") under both mappings:
    {key: majority, key + "_hungarian": hungarian}."""
    name = label or TABLE1_ROWS.get(key) or TABLE2_ROWS.get(key) or key
    return {
        key: overlaps.cluster_scores(name, "majority"),
        f"{key}_hungarian": overlaps.cluster_scores(f"{name} (Hungarian)", "hungarian"),
    }


def supervised_systems(overlaps: RecordingOverlaps) -> dict[str, Scores]:
    """The U-Net and segment-level semantic mapping rows of a recording (where present)."""
    out: dict[str, Scores] = {}
    for key in ("unet", "segment_semantic"):
        scores = overlaps.supervised_scores(key)  # type: ignore[arg-type]
        if scores is not None:
            out[key] = scores
    return out


def results_json(
    systems: Mapping[str, Scores], recordings: Mapping[str, Any] | None = None, **extra: Any
) -> dict[str, Any]:
    """The eval JSON: {"units": "percent", "systems": {key: Scores.to_json()}, "table1": [keys],
    "table2": [keys], "recordings": {...}, ...extra}."""
    return {
        "units": "percent",
        "systems": {k: v.to_json() for k, v in systems.items()},
        "table1": [k for k in TABLE1_ROWS if k in systems],
        "table1_hungarian": [f"{k}_hungarian" for k in TABLE1_ROWS if f"{k}_hungarian" in systems],
        "table2": [k for k in TABLE2_ROWS if k in systems],
        "recordings": dict(recordings or {}),
        **extra,
    }


# -- evaluation runs: depth-only variant, ablation replays, the synthetic benchmark -----------

#: The depth-only segmentation variant ("Ours + 3D Map [Tateno]"): no colour in SLIC or merging,
#: SLIC's pixel-distance weight raised to keep superpixels compact (see SlicConfig.depth_only).
DEPTH_ONLY_OVERRIDES: tuple[str, ...] = (
    "slic.use_color=false",
    "slic.beta=2.0",
    "merge.use_color=false",
)
#: Ablations of the clustering similarity (Table 2): system key -> (file suffix, overrides).
#: "GOOD alone" drops the metric shape cues from the geometric term, as the paper has it.
ABLATIONS: dict[str, tuple[str, tuple[str, ...]]] = {
    "ours_geo_only": ("geo_only", ("cluster.mode=geo_only",)),
    "ours_cnn_only": ("cnn_only", ("cluster.mode=cnn_only",)),
    "ours_geo_good_only": ("geo_good", ("cluster.mode=geo_only", "cluster.shape_weight=0")),
    "ours_good_only": ("good", ("cluster.shape_weight=0",)),
}


def ablation_replays(
    path: str | Path, out_dir: str | Path, force: bool = True
) -> dict[str, tuple[Path, float]]:
    """Replay ``path`` from the clustering stage with each of :data:`ABLATIONS`.

    Returns {system key: (replayed recording, replay ms per frame)}; files are
    ``out_dir/<stem>.<suffix>.mcap``.
    """
    from inseg_log.replayer.replay import replay

    path, out_dir = Path(path), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    out: dict[str, tuple[Path, float]] = {}
    for key, (suffix, overrides) in ABLATIONS.items():
        target = out_dir / f"{path.stem}.{suffix}.mcap"
        summary = replay(
            path,
            target,
            "cluster",
            overrides=list(overrides),
            force=force,
            command=f"eval --ablation ({' '.join(overrides)})",
        )
        out[key] = (target, summary.ms_per_frame)
    return out


def evaluate_files(
    recording: str | Path,
    depth_only: str | Path | None = None,
    ablation: Mapping[str, str | Path] | None = None,
    frames: Any = None,
    every: int = 1,
) -> tuple[dict[str, Scores], dict[str, str]]:
    """Every Table 1/2 system of one sequence.

    Args:
        recording: the full method's recording (also gives the U-Net and segment-level rows).
        depth_only: the depth-only variant's recording of the same source, or None.
        ablation: {"ours_geo_only": path, "ours_cnn_only": path} replays, or None.
        frames, every: the evaluated frames (see ``select_frames``).

    Returns ({system key: Scores}, {system key: recording path}).
    """
    main = accumulate_recording(recording, frames, every)
    systems = supervised_systems(main)
    systems.update(system_scores(main, "ours"))
    sources = {k: str(recording) for k in systems}
    others: dict[str, str | Path] = dict(ablation or {})
    if depth_only is not None:
        others["ours_depth_only"] = depth_only
    for key, path in others.items():
        scores = system_scores(accumulate_recording(path, frames, every), key)
        systems.update(scores)
        sources.update({k: str(path) for k in scores})
    return _ordered(systems), sources


def _ordered(systems: Mapping[str, Scores]) -> dict[str, Scores]:
    order = [
        "unet",
        "segment_semantic",
        "ours_depth_only",
        "ours",
        "ours_geo_good_only",
        "ours_geo_only",
        "ours_cnn_only",
        "ours_good_only",
    ]
    keys = [k for base in order for k in (base, f"{base}_hungarian") if k in systems]
    return {k: systems[k] for k in keys + [k for k in systems if k not in keys]}


def aggregate_systems(per_sequence: Sequence[Mapping[str, Scores]]) -> dict[str, Scores]:
    """Sum every system's confusion over sequences (pixel-weighted, as the paper evaluates)."""
    keys = [k for k in per_sequence[0] if all(k in s for s in per_sequence)]
    return _ordered({k: aggregate(s[k] for s in per_sequence) for k in keys})


def table1_rows(
    systems: Mapping[str, Scores], mapping: ClusterMapping = "majority"
) -> list[Scores]:
    """Rows of Table 1 (U-Net, segment-level, Ours + depth-only map, Ours) that are present."""
    suffix = "" if mapping == "majority" else "_hungarian"
    rows = []
    for key in TABLE1_ROWS:
        name = key if key in ("unet", "segment_semantic") else key + suffix
        if name in systems and (suffix == "" or key not in ("unet", "segment_semantic")):
            rows.append(systems[name])
    return rows


def table2_rows(
    systems: Mapping[str, Scores], mapping: ClusterMapping = "majority"
) -> list[Scores]:
    """Rows of Table 2 (GEO-only, CNN-only, Ours) that are present."""
    suffix = "" if mapping == "majority" else "_hungarian"
    return [systems[k + suffix] for k in TABLE2_ROWS if k + suffix in systems]
