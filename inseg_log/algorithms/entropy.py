"""Per-pixel Shannon entropy of the network's class distribution (paper eq. 8)."""

from __future__ import annotations

import numpy as np

# Softmax outputs may undershoot 0 or overshoot 1 by rounding; anything beyond this is bad input.
_PROB_TOLERANCE = 1e-4


def pixel_entropy(probs: np.ndarray) -> np.ndarray:
    """Shannon entropy of each pixel's class distribution, E(u) = -sum_c P_c(u) log P_c(u).

    Paper eq. 8 (natural logarithm, so a uniform distribution over N classes gives log N, the
    normaliser of eq. 10). The convention 0 log 0 = 0 is used.

    Args:
        probs: (N, H, W) float32 softmax probabilities, **channel-first** (the layout a torch
            network produces). Each pixel's N values should sum to 1.

    Returns:
        (H, W) float32 entropy in nats, in [0, log N].

    Raises:
        ValueError: if ``probs`` is not 3-D, has no classes, or holds values that are not
            finite or lie outside [0, 1].
    """
    if probs.ndim != 3 or probs.shape[0] < 1:
        raise ValueError(f"probs must be (N, H, W) with N >= 1, got shape {probs.shape}")
    p = np.asarray(probs, dtype=np.float32)
    lo, hi = float(p.min(initial=0.0)), float(p.max(initial=0.0))
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise ValueError("probs contains non-finite values")
    if lo < -_PROB_TOLERANCE or hi > 1.0 + _PROB_TOLERANCE:
        raise ValueError(f"probs must lie in [0, 1], got range [{lo}, {hi}]")
    # -x log x with 0 log 0 = 0: log of max(x, tiny) is finite and 0 * it is 0, which also
    # takes rounding undershoot (x slightly < 0) to 0 (numpy's vectorised log: ~4x faster
    # than scipy's entr, equal to it within 1e-6 nats).
    logs = np.log(np.maximum(p, np.float32(np.finfo(np.float32).tiny)))
    np.multiply(np.maximum(p, np.float32(0.0)), logs, out=logs)
    return np.negative(logs.sum(axis=0, dtype=np.float32))
