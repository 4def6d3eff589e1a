"""Forward-pass time of the segmentation U-Net at 320x240 on the CPU.

Run: ``.venv/bin/pytest tests/bench_unet.py --benchmark-enable -q``
(target: <= 40 ms with 2 threads; the paper quotes 36 ms on a GTX 1080).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from inseg_log.algorithms.unet import SegmentationNetwork, UNet, UNetConfig

SHIPPED = Path(__file__).resolve().parents[1] / "inseg_log/assets/unet_synthetic.pt"


def _network() -> SegmentationNetwork:
    if SHIPPED.is_file():
        return SegmentationNetwork.from_checkpoint(SHIPPED, device="cpu")
    torch.manual_seed(0)
    return SegmentationNetwork(UNet(UNetConfig()), torch.device("cpu"))


@pytest.mark.parametrize("threads", [1, 2])
def test_bench_forward_320x240(benchmark, threads: int) -> None:  # type: ignore[no-untyped-def]
    net = _network()
    color = np.random.default_rng(0).integers(0, 256, size=(240, 320, 3), dtype=np.uint8)
    geometry = None
    if net.config.geometry != "none":
        from inseg_log.training.geometry import frame_geometry

        depth = np.random.default_rng(1).uniform(1.0, 3.0, (240, 320)).astype(np.float32)
        k = np.array([[285.0, 0, 160], [0, 285.0, 120], [0, 0, 1]])
        geometry = frame_geometry(depth, k, net.config.geometry)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        net.predict(color, True, geometry)
        benchmark.pedantic(net.predict, args=(color, True, geometry), rounds=20, warmup_rounds=3)
    finally:
        torch.set_num_threads(before)
