"""Keyframe store for relocalisation: compact image codes per keyframe (Glocker et al. 2015).

Glocker, Shotton, Criminisi, Izadi, "Real-Time RGB-D Camera Relocalization via Randomized Ferns
for Keyframe Encoding" (TVCG 2015), and InfiniTAM's relocaliser, encode each keyframe by a tiny
downsampled, normalised depth + intensity image and look the current frame up by code
dissimilarity; the best keyframe's pose then seeds ICP against the map. Here a code is the frame
block-averaged to ``CODE_W x CODE_H`` cells: depth and intensity each normalised to zero mean and
unit standard deviation over the valid cells and quantised to int8 (``INVALID`` = no depth in
the cell). One keyframe costs ``2 * CODE_W * CODE_H`` bytes of code plus its (4, 4) float64 pose,
so the store stays small and bounded (``max_keyframes``); no frame is kept.
"""

from __future__ import annotations

import numpy as np

CODE_W, CODE_H = 40, 30
INVALID = np.int8(-128)
_QUANT = 24.0  # int8 steps per standard deviation (clipped at +-127 = 5.3 sigma)


def _block_mean(image: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean of ``image`` (H, W) over ``valid`` pixels in CODE_H x CODE_W blocks (crops edges)."""
    h, w = image.shape
    bh, bw = h // CODE_H, w // CODE_W
    if bh == 0 or bw == 0:
        raise ValueError(f"frame {w}x{h} is smaller than the {CODE_W}x{CODE_H} code")
    img = image[: bh * CODE_H, : bw * CODE_W].reshape(CODE_H, bh, CODE_W, bw)
    ok = valid[: bh * CODE_H, : bw * CODE_W].reshape(CODE_H, bh, CODE_W, bw)
    count = ok.sum(axis=(1, 3))
    total = np.where(ok, img, 0).sum(axis=(1, 3), dtype=np.float64)
    mean = np.divide(total, count, out=np.zeros_like(total), where=count > 0)
    return mean, count >= (bh * bw + 1) // 2


def _normalise(values: np.ndarray, ok: np.ndarray) -> np.ndarray:
    out = np.full(values.shape, INVALID, np.int8)
    if ok.sum() < 2:
        return out
    v = values[ok]
    std = float(v.std())
    z = (values - float(v.mean())) / (std if std > 1e-6 else 1.0)
    q = np.clip(np.rint(z * _QUANT), -127, 127).astype(np.int8)
    out[ok] = q[ok]
    return out


def frame_code(color: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Code of one frame: (2 * CODE_H * CODE_W,) int8, depth cells then intensity cells.

    Args:
        color: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 metres, 0 = missing.
    """
    valid = depth > 0
    d, ok = _block_mean(depth, valid)
    gray = color.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    g, _ = _block_mean(gray, valid)
    dc, gc = _normalise(d, ok), _normalise(g, ok)
    return np.concatenate([dc.ravel(), gc.ravel()])


def code_dissimilarity(code: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """Mean absolute difference (in standard deviations) of ``code`` (D,) to ``codes`` (K, D).

    Cells invalid in exactly one of the two count as a difference of 2 sigma; cells invalid in
    both are ignored. Returns (K,) float64 (inf where no cell is comparable).
    """
    if len(codes) == 0:
        return np.zeros(0)
    a = code[None, :].astype(np.int32)
    b = codes.astype(np.int32)
    va, vb = a != INVALID, b != INVALID
    both = va & vb
    diff = np.where(both, np.abs(a - b) / _QUANT, 0.0).sum(axis=1)
    one = (va ^ vb).sum(axis=1)
    n = both.sum(axis=1) + one
    return np.divide(diff + 2.0 * one, n, out=np.full(len(codes), np.inf), where=n > 0)


def pose_distance(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (deg) between camera-to-world poses ``a``, ``b``."""
    rel = np.linalg.inv(a) @ b
    c = np.clip((np.trace(rel[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(rel[:3, 3])), float(np.degrees(np.arccos(c)))


class KeyframeStore:
    """Keyframe codes and poses; bounded (oldest-first replacement is never needed below the cap:
    once ``max_keyframes`` are stored no more are added)."""

    def __init__(self, max_keyframes: int, min_translation: float, min_rotation_deg: float) -> None:
        self.max_keyframes = int(max_keyframes)
        self.min_translation = float(min_translation)
        self.min_rotation_deg = float(min_rotation_deg)
        d = 2 * CODE_W * CODE_H
        self.codes = np.zeros((0, d), np.int8)
        self.poses = np.zeros((0, 4, 4), np.float64)
        self.frames = np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def nbytes(self) -> int:
        """Bytes of the stored state (codes, poses, frame numbers)."""
        return int(self.codes.nbytes + self.poses.nbytes + self.frames.nbytes)

    def wants(self, pose: np.ndarray) -> bool:
        """True when ``pose`` is far enough from every stored keyframe (and there is room)."""
        if len(self) >= self.max_keyframes:
            return False
        if len(self) == 0:
            return True
        rel = np.linalg.inv(self.poses) @ pose  # (K, 4, 4)
        trans = np.linalg.norm(rel[:, :3, 3], axis=1)
        cos = np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        rot = np.degrees(np.arccos(cos))
        near = (trans < self.min_translation) & (rot < self.min_rotation_deg)
        return not bool(near.any())

    def add(self, code: np.ndarray, pose: np.ndarray, frame: int) -> int:
        """Store a keyframe; returns its id (0-based, in insertion order)."""
        self.codes = np.concatenate([self.codes, code[None].astype(np.int8)])
        self.poses = np.concatenate([self.poses, np.asarray(pose, np.float64)[None]])
        self.frames = np.concatenate([self.frames, np.array([frame], np.int64)])
        return len(self) - 1

    def nearest(self, code: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Ids (k,) of the ``k`` most similar keyframes, best first, and their dissimilarities."""
        dist = code_dissimilarity(code, self.codes)
        order = np.argsort(dist, kind="stable")[:k]
        return order, dist[order]

    def snapshot(self) -> dict[str, np.ndarray]:
        """The store as arrays (bit-exact with :meth:`restore`)."""
        return {
            "codes": self.codes.copy(),
            "poses": self.poses.copy(),
            "frames": self.frames.copy(),
        }

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Replace the store by a :meth:`snapshot` (an empty dict gives an empty store)."""
        d = 2 * CODE_W * CODE_H
        self.codes = np.array(state.get("codes", np.zeros((0, d))), np.int8).reshape(-1, d)
        self.poses = np.array(state.get("poses", np.zeros((0, 4, 4))), np.float64).reshape(-1, 4, 4)
        self.frames = np.array(state.get("frames", np.zeros(0)), np.int64).reshape(-1)
