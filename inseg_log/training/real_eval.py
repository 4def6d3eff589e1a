"""U-Net per-pixel IoU and calibration on labelled frames (e.g. the 8 real NYU frames).

Reproduces the figures of docs/results.md ("Real frames: the network"). Each folder holds
``frame-*.color.png|jpg`` and ``frame-*.class.png`` (``inseg_log.classes`` ids) in the 7-Scenes
layout. Frames are resampled to the processing resolution the pipeline uses (colour
``INTER_AREA``, labels nearest, ``inseg_log.sources.resize``), so the numbers equal the "U-Net" row
of ``inseg-log eval`` on a recording of the same frame.

IoU per trained class = TP / (TP + FP + FN) over pixels whose ground truth is a class
(unknown = 0 ignored; a pixel of a novel class predicted as a trained class counts as a false
positive, as in ``inseg_log.replayer.evaluate``). The per-frame and pooled means run over the
trained classes **present in the ground truth** (of that frame / of all frames pooled).

Calibration (labelled pixels of trained classes only): expected calibration error, NLL, and the
mean entropy of correctly and wrongly classified pixels and the entropy's AUROC for the wrong
ones (is the entropy high where the network is wrong?), at T = 1 and at the checkpoint's
``temperature`` (``inseg_log.training.calibration``). Novelty (pixels of novel classes against
those of trained classes): the mean entropy of each and the entropy's AUROC for novel pixels
(``calibration.novelty_report``), as shipped.

Usage::

    python -m inseg_log.training.real_eval ../shared/data/nyuv2-test-8/nyu-* [--checkpoint PT]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import torch

from inseg_log.classes import CLASS_ID, NOVEL_CLASSES, TRAINED_CLASSES
from inseg_log.sources.resize import resize_color, resize_nearest
from inseg_log.training.calibration import calibration_report, novelty_report

_TRAINED_IDS = np.array([CLASS_ID[c] for c in TRAINED_CLASSES])
_NOVEL_IDS = np.array([CLASS_ID[c] for c in NOVEL_CLASSES])
_N = 14  # class ids 0..13


def frame_paths(folder: Path) -> list[tuple[Path, Path]]:
    """(colour, class) image pairs of one folder, sorted."""
    pairs = []
    for label in sorted(Path(folder).glob("frame-*.class.png")):
        stem = label.name[: -len(".class.png")]
        color = next((label.with_name(stem + s) for s in (".color.png", ".color.jpg")
                      if label.with_name(stem + s).is_file()), None)  # fmt: skip
        if color is not None:
            pairs.append((color, label))
    return pairs


def class_confusion(pred_ids: np.ndarray, gt_ids: np.ndarray) -> np.ndarray:
    """(14, 14) int64 [predicted id, gt id] over pixels with gt != 0."""
    valid = gt_ids > 0
    index = pred_ids[valid].astype(np.int64) * _N + gt_ids[valid].astype(np.int64)
    return np.bincount(index, minlength=_N * _N).reshape(_N, _N)


def trained_iou(confusion: np.ndarray) -> dict[str, float | None]:
    """IoU percent per trained class; None where the class is absent from the ground truth."""
    out: dict[str, float | None] = {}
    for name in TRAINED_CLASSES:
        c = CLASS_ID[name]
        gt = confusion[:, c].sum()
        if gt == 0:
            out[name] = None
            continue
        tp = confusion[c, c]
        out[name] = 100.0 * tp / (gt + confusion[c, :].sum() - tp)
    return out


def mean_present(iou: dict[str, float | None]) -> float:
    """Mean over the trained classes present in the ground truth."""
    values = [v for v in iou.values() if v is not None]
    return float(np.mean(values)) if values else float("nan")


def mean_eval(confusion: np.ndarray) -> float:
    """Mean over the trained classes in the ground truth **or** the prediction (union > 0): the
    definition of ``inseg-log eval``'s U-Net row (a class predicted but absent scores 0)."""
    values = []
    for name in TRAINED_CLASSES:
        c = CLASS_ID[name]
        union = confusion[:, c].sum() + confusion[c, :].sum() - confusion[c, c]
        if union > 0:
            values.append(100.0 * confusion[c, c] / union)
    return float(np.mean(values)) if values else float("nan")


def evaluate(folders: list[Path], checkpoint: Path, width: int = 320, height: int = 240) -> dict:
    """Per-frame and pooled IoU and calibration of ``checkpoint`` on the labelled frames."""
    from inseg_log.algorithms.unet import load_checkpoint, network_input
    from inseg_log.training.geometry import frame_geometry, read_depth_file

    torch.set_num_threads(1)
    model, ckpt = load_checkpoint(checkpoint)
    temperature = float(ckpt.get("temperature", 1.0))
    folded = bool(ckpt.get("temperature_folded", False))
    pooled = np.zeros((_N, _N), np.int64)
    frames, logits_all, labels_all, novel_all = [], [], [], []
    for folder in folders:
        for color_path, label_path in frame_paths(folder):
            bgr = cv2.imread(str(color_path), cv2.IMREAD_COLOR)
            gt = cv2.imread(str(label_path), cv2.IMREAD_UNCHANGED)
            if bgr is None or gt is None:
                raise ValueError(f"cannot read {color_path} or {label_path}")
            color = bgr[..., ::-1]
            color = resize_color(np.ascontiguousarray(color), width, height)
            gt = resize_nearest(gt, width, height)
            geometry = None
            if model.config.geometry != "none":
                geometry = frame_geometry(
                    *read_depth_file(color_path, width, height), model.config.geometry
                )
            x = torch.from_numpy(network_input(color, geometry, model.config))[None]
            with torch.inference_mode():
                logits = model(x)[0][0].permute(1, 2, 0).numpy()
            pred = _TRAINED_IDS[logits.argmax(2)]
            confusion = class_confusion(pred, gt)
            pooled += confusion
            iou = trained_iou(confusion)
            frames.append({"frame": str(color_path.parent.name), "iou": iou,
                           "mean_iou": mean_present(iou),
                           "mean_iou_eval": mean_eval(confusion)})  # fmt: skip
            lut = np.full(_N, -1)
            lut[_TRAINED_IDS] = np.arange(len(_TRAINED_IDS))
            target = lut[gt]
            keep = target >= 0
            logits_all.append(logits[keep])
            labels_all.append(target[keep])
            novel_all.append(logits[np.isin(gt, _NOVEL_IDS)])
    if not frames:
        raise ValueError("no labelled frames (frame-*.class.png with a colour image) found")
    logits = np.concatenate(logits_all)
    labels = np.concatenate(labels_all)
    novel_logits = np.concatenate(novel_all)
    iou = trained_iou(pooled)
    novelty = novelty_report(np.concatenate([logits, novel_logits]),
                             np.arange(len(logits) + len(novel_logits)) >= len(logits))  # fmt: skip
    return {
        "checkpoint": str(checkpoint),
        "frames": frames,
        "pooled": {"iou": iou, "mean_iou": mean_present(iou), "mean_iou_eval": mean_eval(pooled)},
        "novelty": novelty,
        # A folded temperature is already in the logits: undo it for the uncalibrated row.
        "calibration": {
            "as shipped": calibration_report(logits, labels, 1.0),
            f"without T={temperature:.3f}": calibration_report(logits, labels, 1.0 / temperature),
        }
        if folded
        else {
            "as shipped": calibration_report(logits, labels, 1.0),
            f"with T={temperature:.3f}": calibration_report(logits, labels, temperature),
        },
    }


def format_report(result: dict) -> str:
    """Plain-text table of ``evaluate``'s result."""
    short = [c[:5] for c in TRAINED_CLASSES]
    header = f"{'frame':<10}" + "".join(f"{s:>7}" for s in short) + f"{'mIoU':>7}{'eval':>7}"
    lines = [f"checkpoint {result['checkpoint']}", header]

    def row(name: str, entry: dict) -> str:
        cells = "".join("      -" if v is None else f"{v:7.1f}" for v in entry["iou"].values())
        return f"{name:<10}{cells}{entry['mean_iou']:7.1f}{entry['mean_iou_eval']:7.1f}"

    lines += [row(f["frame"], f) for f in result["frames"]]
    lines.append(row("pooled", result["pooled"]))
    lines.append("mIoU: over the trained classes in the ground truth; eval: also classes only "
                 "predicted (inseg-log eval's U-Net row)")
    for key, cal in result["calibration"].items():
        lines.append(
            f"calibration {key}: pixel acc {100 * cal['accuracy']:.1f}%, ECE "
            f"{100 * cal['ece']:.1f}%, NLL {cal['nll']:.3f}, entropy correct "
            f"{cal['entropy_correct']:.3f} / wrong {cal['entropy_wrong']:.3f} nats, wrong-pixel "
            f"AUROC {cal['error_auroc']:.3f}"
        )
    nov = result.get("novelty")
    if nov is not None:
        lines.append(
            f"novelty: {nov['novel_pixels']} novel-class pixels, entropy novel "
            f"{nov['entropy_novel']:.3f} / trained {nov['entropy_trained']:.3f} nats, AUROC "
            f"{nov['auroc']:.3f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from inseg_log.stages.unet import BUILTIN_CHECKPOINTS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--checkpoint", default="builtin",
                        help=f"a checkpoint file or a shipped network: "
                        f"{', '.join(BUILTIN_CHECKPOINTS)} (default builtin)")  # fmt: skip
    parser.add_argument("--json", type=Path, default=None, help="also write the result here")
    args = parser.parse_args(argv)
    checkpoint = BUILTIN_CHECKPOINTS.get(args.checkpoint) or Path(args.checkpoint)
    if not checkpoint.is_file():
        parser.exit(2, f"real_eval: error: no checkpoint at {checkpoint}\n")
    try:
        result = evaluate(args.folders, checkpoint)
    except (OSError, ValueError) as exc:
        parser.exit(2, f"real_eval: error: {str(exc).splitlines()[0]}\n")
    print(format_report(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
