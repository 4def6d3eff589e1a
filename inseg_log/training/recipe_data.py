"""Synthetic training data for the shipped U-Net: rooms rendered with a varied camera.

Each room seed renders ``frames`` views spread evenly over one loop of its camera path (so a
room's views differ), with the focal length drawn per room in ``focal_range`` (pixels at
``width``; NYU's Kinect is ~259 px at 320 wide, the synthetic default 285). Frames are written
in the 7-Scenes layout with ``.class.png`` and ``.instance.png``
(``inseg_log.sources.sequence_writer``).

Seeds: training rooms must lie outside ``inseg_log.eval_seeds.RESERVED_EVAL_SEEDS``.

Usage::

    python -m inseg_log.training.recipe_data OUT --seeds 1000:1100 [--frames 25]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from inseg_log.eval_seeds import RESERVED_EVAL_SEEDS


def render_room(
    seed: int,
    out_dir: Path,
    frames: int = 25,
    width: int = 320,
    height: int = 240,
    loop_frames: int = 150,
    focal_range: tuple[float, float] = (245.0, 300.0),
) -> int:
    """Render ``frames`` views of room ``seed`` evenly spaced over one camera loop into
    ``out_dir``; returns the number of frames written."""
    from inseg_log.sources.sequence_writer import write_frame
    from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource

    if seed in RESERVED_EVAL_SEEDS:
        raise ValueError(f"seed {seed} is reserved for evaluation")
    rng = np.random.default_rng([seed, 77])
    focal = float(rng.uniform(*focal_range)) * width / 320.0
    config = SyntheticConfig(
        seed=seed, frames=loop_frames, loop_frames=loop_frames, width=width, height=height,
        focal_px=focal,
    )  # fmt: skip
    source = SyntheticSource(config)
    out_dir.mkdir(parents=True, exist_ok=True)
    np.savetxt(out_dir / "camera-intrinsics.txt", source.intrinsics.matrix())
    step = loop_frames / frames
    for k in range(frames):
        write_frame(source.frame(int(k * step)), out_dir)
    (out_dir / "sequence.json").write_text(json.dumps(source.describe(), indent=2) + "\n")
    return frames


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--seeds", required=True, help="FIRST:STOP (stop exclusive)")
    parser.add_argument("--frames", type=int, default=25)
    args = parser.parse_args(argv)
    first, stop = (int(s) for s in args.seeds.split(":"))
    for seed in range(first, stop):
        folder = args.out / f"room-{seed}"
        if (folder / "sequence.json").is_file():
            continue
        render_room(seed, folder, args.frames)
        print(f"room {seed} done", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
