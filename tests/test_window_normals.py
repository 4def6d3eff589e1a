"""Crease-preserving window normals against a brute-force per-pixel reference (tiny image):
box sums over the five candidate boxes, the most coherent one chosen, camera-facing."""

from __future__ import annotations

import numpy as np

from inseg_log.algorithms.normals import window_normals


def _reference(normals: np.ndarray, ok: np.ndarray, v: np.ndarray, k: int) -> tuple:
    h, w = ok.shape
    half = k // 2

    def box(y: int, x: int) -> tuple[np.ndarray, float]:
        y0, y1 = max(0, y - half), min(h, y + half + 1)
        x0, x1 = max(0, x - half), min(w, x + half + 1)
        return normals[y0:y1, x0:x1].astype(np.float64).sum(axis=(0, 1)), float(
            ok[y0:y1, x0:x1].sum()
        )

    out = np.zeros((h, w, 3))
    ok_out = ok.copy()
    for y in range(h):
        for x in range(w):
            if not ok[y, x]:
                continue
            s, c = box(y, x)
            best, best_sum = s @ s / max(c, 1.0) ** 2, s
            for dy, dx in ((-half, -half), (-half, half), (half, -half), (half, half)):
                yy, xx = y + dy, x + dx
                if 0 <= yy < h and 0 <= xx < w:
                    s2, c2 = box(yy, xx)
                    if c2 >= k and s2 @ s2 / c2**2 > best * (1 + 1e-9):
                        best, best_sum = s2 @ s2 / c2**2, s2
            norm = np.linalg.norm(best_sum)
            if norm <= 1e-6:
                ok_out[y, x] = False
                continue
            n = best_sum / norm
            out[y, x] = -n if n @ v[y, x] > 0 else n
    return out, ok_out


def test_window_normals_match_a_brute_force_reference() -> None:
    rng = np.random.default_rng(7)
    h, w, k = 14, 18, 5
    # two planes meeting at a crease, noisy, with holes
    n = np.zeros((h, w, 3), np.float32)
    n[:, : w // 2] = (0.0, 0.0, -1.0)
    n[:, w // 2 :] = (-0.7071, 0.0, -0.7071)
    n += rng.normal(scale=0.2, size=n.shape).astype(np.float32)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    ok = rng.random((h, w)) > 0.25
    n[~ok] = 0
    v = np.dstack([rng.normal(size=(h, w)), rng.normal(size=(h, w)), 1 + rng.random((h, w))])
    v = v.astype(np.float32)
    ok_got = ok.copy()
    got = window_normals(n, ok_got, v, k, edge_preserving=True)
    want, ok_want = _reference(n, ok, v, k)
    np.testing.assert_array_equal(ok_got, ok_want)
    np.testing.assert_allclose(got, want, atol=2e-6)
    assert (got[~ok_got] == 0).all()
