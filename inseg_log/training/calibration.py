"""Calibration of the U-Net's softmax: temperature scaling, expected calibration error, entropy of
correct vs wrong pixels (issue 13.3).

Temperature scaling (Guo et al., "On Calibration of Modern Neural Networks", ICML 2017):
``P = softmax(z / T)`` with one scalar ``T > 0`` fitted by minimising the negative log-likelihood
of held-out pixels; it leaves the argmax (and so every IoU) unchanged and only rescales the
confidence, hence the entropy (paper eq. 8) that routes pixels between the CNN and GEO terms.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import log_softmax, softmax


def fit_temperature(
    logits: np.ndarray, labels: np.ndarray, bounds: tuple[float, float] = (0.25, 10.0)
) -> float:
    """Temperature minimising the mean NLL of ``labels`` under ``softmax(logits / T)``.

    Args:
        logits: (N, C) float class scores of N labelled pixels.
        labels: (N,) int true class indices in 0..C-1.
        bounds: search interval of T (bounded Brent search on log T).

    Returns:
        T (float).
    """
    z = np.asarray(logits, np.float64)
    y = np.asarray(labels, np.int64)
    if z.ndim != 2 or y.shape != (z.shape[0],) or z.shape[0] == 0:
        raise ValueError(f"logits must be (N, C) and labels (N,), got {z.shape} and {y.shape}")

    def nll(log_t: float) -> float:
        lp = log_softmax(z / np.exp(log_t), axis=1)
        return float(-lp[np.arange(len(y)), y].mean())

    result = minimize_scalar(nll, bounds=np.log(bounds), method="bounded")
    return float(np.exp(result.x))


def expected_calibration_error(
    confidence: np.ndarray, correct: np.ndarray, bins: int = 15
) -> float:
    """ECE: sum over equal-width confidence bins of (share of pixels) * |accuracy - confidence|.

    Args:
        confidence: (N,) max softmax probability per pixel, in [0, 1].
        correct: (N,) bool, argmax equals the label.
    """
    conf = np.asarray(confidence, np.float64)
    hit = np.asarray(correct, np.float64)
    index = np.minimum((conf * bins).astype(np.int64), bins - 1)
    count = np.bincount(index, minlength=bins)
    acc = np.bincount(index, hit, minlength=bins)
    mean_conf = np.bincount(index, conf, minlength=bins)
    used = count > 0
    return float(np.abs(acc[used] - mean_conf[used]).sum() / max(1, conf.size))


def calibration_report(logits: np.ndarray, labels: np.ndarray, temperature: float = 1.0) -> dict:
    """ECE, NLL, accuracy, the mean entropy (nats) of correct and of wrong pixels, and
    ``error_auroc``: the entropy's AUROC as a detector of wrong pixels (the probability that a
    wrongly classified pixel has a higher entropy than a correct one; 0.5 = no signal).

    Args:
        logits: (N, C) class scores; labels: (N,) true indices; temperature: T of the softmax.
    """
    z = np.asarray(logits, np.float64) / temperature
    y = np.asarray(labels, np.int64)
    p = softmax(z, axis=1)
    pred = p.argmax(1)
    correct = pred == y
    entropy = -(p * np.log(np.clip(p, 1e-12, None))).sum(1)
    lp = log_softmax(z, axis=1)
    return {
        "pixels": int(y.size),
        "accuracy": float(correct.mean()),
        "ece": expected_calibration_error(p.max(1), correct),
        "nll": float(-lp[np.arange(y.size), y].mean()),
        "entropy_correct": float(entropy[correct].mean()) if correct.any() else float("nan"),
        "entropy_wrong": float(entropy[~correct].mean()) if (~correct).any() else float("nan"),
        "error_auroc": entropy_auroc(entropy, ~correct),
    }


def entropy_auroc(entropy: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``entropy`` as a detector of ``positive`` pixels: the
    probability that a random positive pixel has a higher entropy than a random negative one
    (ties count half; Mann-Whitney U from average ranks). NaN without both kinds of pixels.

    Args:
        entropy: (N,) float scores; positive: (N,) bool.
    """
    from scipy.stats import rankdata

    positive = np.asarray(positive, bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(np.asarray(entropy, np.float64))
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def novelty_report(logits: np.ndarray, novel: np.ndarray, temperature: float = 1.0) -> dict:
    """How well the softmax entropy marks pixels of classes the network was not trained on
    (what the discovery's entropy weighting relies on, paper eq. 10).

    Args:
        logits: (N, C) class scores of labelled pixels; novel: (N,) bool, the pixel's true class
            is a novel one (else a trained one); temperature: T of the softmax.

    Returns:
        mean entropy (nats) of novel and of trained pixels, and the entropy's AUROC for novel.
    """
    z = np.asarray(logits, np.float64) / temperature
    p = softmax(z, axis=1)
    entropy = -(p * np.log(np.clip(p, 1e-12, None))).sum(1)
    novel = np.asarray(novel, bool)
    return {
        "novel_pixels": int(novel.sum()),
        "entropy_novel": float(entropy[novel].mean()) if novel.any() else float("nan"),
        "entropy_trained": float(entropy[~novel].mean()) if (~novel).any() else float("nan"),
        "auroc": entropy_auroc(entropy, novel),
    }


def apply_temperature(probs: np.ndarray, temperature: float) -> np.ndarray:
    """Re-temper softmax probabilities: ``softmax(log(probs) / T)`` equals ``softmax(z / T)`` for
    ``probs = softmax(z)``. probs: (C, H, W) float32 (channel-first); returns the same shape."""
    if temperature == 1.0:
        return probs
    logp = np.log(np.clip(probs, 1e-30, None)) / np.float32(temperature)
    logp -= logp.max(axis=0, keepdims=True)
    out = np.exp(logp, dtype=np.float32)
    out /= out.sum(axis=0, keepdims=True)
    return out


def fold_temperature(state: dict, temperature: float) -> dict:
    """Fold ``1 / T`` into the U-Net's 1x1 classifier: ``(W / T) f + b / T = (W f + b) / T``.

    The network then outputs calibrated logits itself, so every consumer (the PyTorch stage, an
    exported ONNX model, the entropy) gets ``softmax(z / T)`` with no extra code or time; the
    argmax and the 64-d features are unchanged.

    Args:
        state: the checkpoint's ``model_state`` (tensor dict with ``classifier.weight`` (C, S, 1,
            1) and ``classifier.bias`` (C,)).
        temperature: T > 0.

    Returns:
        A new state dict with the classifier scaled.
    """
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    out = dict(state)
    for key in ("classifier.weight", "classifier.bias"):
        out[key] = state[key] / float(temperature)
    return out
