"""Picture of one recorded frame: colour | 3D segments | clusters | U-Net | ground truth.

Usage (a recording of a labelled frame, e.g. ``inseg-log record 7scenes:.../nyu-0009``)::

    .venv/bin/python tools/real_frame_figure.py f.mcap out.png [--frame N]

Segments and clusters get a fixed pseudo-random colour per id (0 = none: black); U-Net and
ground truth use the class colours of ``inseg_log.classes`` (unknown: black).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from inseg_log.arrays import unpack_image
from inseg_log.classes import CLASS_COLORS, CLASS_NAMES
from inseg_log.replayer.reader import Recording

TOPICS = ("/camera/color", "/segmap/rendered", "/cluster/image", "/unet/prediction", "/gt/class")
_CLASS_LUT = np.array([CLASS_COLORS[n] for n in CLASS_NAMES], np.uint8)


def id_colors(ids: np.ndarray) -> np.ndarray:
    """(H, W) integer ids -> (H, W, 3) uint8 RGB, a hash colour per id, 0 black."""
    ids = ids.astype(np.uint64)
    h = (ids * np.uint64(2654435761)) & np.uint64(0xFFFFFF)
    rgb = np.stack([(h >> np.uint64(s)) & np.uint64(255) for s in (0, 8, 16)], -1)
    rgb = (rgb.astype(np.float32) * 0.7 + 60).astype(np.uint8)
    rgb[ids == 0] = 0
    return rgb


def class_colors(ids: np.ndarray) -> np.ndarray:
    """(H, W) class ids -> (H, W, 3) uint8 RGB class colours."""
    return _CLASS_LUT[np.clip(ids.astype(np.int64), 0, len(CLASS_NAMES) - 1)]


def frame_panels(path: Path, frame: int | None = None) -> np.ndarray:
    """The five panels side by side, (H, 5 W, 3) uint8 RGB."""
    with Recording.open(path) as rec:
        frames = rec.processed_frames()
        wanted = frames[0] if frame is None else frame
        images = {}
        for _, _, group in rec.iter_frames(TOPICS, frames=[wanted]):
            images = {t: unpack_image(m.message) for t, m in group.items()}
    missing = [t for t in TOPICS if t not in images]
    if missing:
        raise ValueError(f"{path}: frame {wanted} lacks {missing}")
    color = images["/camera/color"]
    h, w = images["/gt/class"].shape[:2]
    color = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA) if color.shape[:2] != (h, w) \
        else color  # fmt: skip
    panels = [
        color,
        id_colors(images["/segmap/rendered"]),
        id_colors(images["/cluster/image"]),
        class_colors(images["/unet/prediction"]),
        class_colors(images["/gt/class"]),
    ]
    gap = np.full((h, 4, 3), 255, np.uint8)
    row = [panels[0]]
    for p in panels[1:]:
        row += [gap, p[..., :3] if p.ndim == 3 else p]
    return np.hstack(row)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("output", type=Path)
    parser.add_argument("--frame", type=int, default=None)
    args = parser.parse_args()
    image = frame_panels(args.recording, args.frame)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.output), image[..., ::-1])
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
