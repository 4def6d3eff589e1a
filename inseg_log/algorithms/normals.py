"""Per-frame vertex and normal maps from a depth image (inputs of RGBD SLIC, paper eq. 1).

Convention: camera frame x right, y down, z forward (OpenCV); depth is metres along z.
Maps are NaN-free: invalid pixels hold zeros and a separate boolean mask says which are valid.
Normals are unit length and oriented towards the camera (n . v < 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

from inseg_log.frame import Intrinsics


class NormalConfig(BaseModel):
    """Settings for depth validity, optional smoothing and normal estimation."""

    model_config = ConfigDict(extra="forbid")

    min_depth: float = Field(0.1, ge=0, description="Depths below this (m) are invalid.")
    max_depth: float = Field(10.0, gt=0, description="Depths above this (m) are invalid.")
    bilateral: bool = Field(
        True,
        description="Bilateral-filter the depth before normals (applied by the caller through "
        "``smooth_depth``). On by default: with Nguyen-level noise at 2.5 m it halves the normal "
        "error (0.092 -> 0.049 rad with the 7x7 window), which RGBD SLIC needs because "
        "alpha=110 turns 0.1 rad of normal noise into ~11 units of D_s, more than the colour "
        "noise of a uniform surface.",
    )
    bilateral_diameter: int = Field(5, ge=3, description="Bilateral filter window (px, odd).")
    bilateral_sigma_depth: float = Field(
        0.03, gt=0, description="Bilateral range sigma in metres (keeps depth edges)."
    )
    bilateral_sigma_space: float = Field(2.0, gt=0, description="Bilateral spatial sigma (px).")
    normal_window: int = Field(
        7,
        ge=1,
        description="Side (px, odd) of the box window over which the raw cross-product normals "
        "of valid pixels are summed before renormalising; 1 disables. Per-pixel central "
        "differences at 320x240 are dominated by depth noise (pixel pitch ~ sigma_z at 2 m), "
        "summing 7x7 neighbours cuts the angular noise several-fold.",
    )
    edge_preserving: bool = Field(
        True,
        description="Choose, per pixel, the most coherent of five normal_window boxes (centred "
        "and the four with the pixel at a corner; Kuwahara-style) instead of always the centred "
        "one. A centred box blurs a crease over +-window/2 px; SLIC then cuts thin superpixels "
        "out of that band whose mean normals lie between the two surfaces, and merging chains "
        "the two walls of a concave corner through them. Coherence is the mean resultant length "
        "|sum n| / count: ~0.95-0.97 on a wall at 2.4 m, ~0.8 on a box that straddles a "
        "90-degree crease.",
    )
    max_depth_jump_ratio: float = Field(
        0.05,
        gt=0,
        description="A normal is invalid where a neighbour's depth differs from the centre by "
        "more than this fraction of the centre depth (depth discontinuity). 0.05 accepts "
        "planes up to ~80 deg incidence at 320x240.",
    )


def valid_depth_mask(depth: np.ndarray, config: NormalConfig | None = None) -> np.ndarray:
    """Pixels with a usable depth measurement.

    Args:
        depth: (H, W) float depth in metres, 0 = missing.
        config: depth range limits.

    Returns:
        (H, W) bool, True where depth is finite and within [min_depth, max_depth].
    """
    config = config or NormalConfig()
    _check_depth(depth)
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth >= config.min_depth) & (depth <= config.max_depth)


def smooth_depth(
    depth: np.ndarray, valid: np.ndarray, config: NormalConfig | None = None
) -> np.ndarray:
    """Edge-preserving bilateral smoothing of a depth map (cv2.bilateralFilter on float32).

    Missing pixels (0) differ from real depths by far more than the range sigma, so they get
    ~zero weight and do not bleed into valid ones; they stay 0 in the output.

    Args:
        depth: (H, W) float depth in metres.
        valid: (H, W) bool validity mask.
        config: filter parameters.

    Returns:
        (H, W) float32 smoothed depth in metres, 0 where ``valid`` is False.
    """
    config = config or NormalConfig()
    _check_depth(depth)
    _check_mask(valid, depth.shape, "valid")
    clean = np.where(valid, depth, 0.0).astype(np.float32)
    smoothed = cv2.bilateralFilter(
        clean,
        d=config.bilateral_diameter,
        sigmaColor=config.bilateral_sigma_depth,
        sigmaSpace=config.bilateral_sigma_space,
    )
    return np.where(valid, smoothed, 0.0).astype(np.float32)


def vertex_map(
    depth: np.ndarray, intrinsics: Intrinsics, valid: np.ndarray | None = None
) -> np.ndarray:
    """Back-project a depth map to camera-frame points (pinhole model).

    X = (u - cx) z / fx, Y = (v - cy) z / fy, Z = z for pixel centre (u, v).

    Args:
        depth: (H, W) float depth in metres, H/W must match the intrinsics.
        intrinsics: pinhole intrinsics at this resolution.
        valid: optional (H, W) bool mask; default ``valid_depth_mask(depth)``.

    Returns:
        (H, W, 3) float32 points in metres; exactly 0 where the depth is invalid.
    """
    _check_depth(depth)
    h, w = depth.shape
    if (intrinsics.width, intrinsics.height) != (w, h):
        raise ValueError(
            f"vertex_map: depth is {w}x{h} but intrinsics are "
            f"{intrinsics.width}x{intrinsics.height}"
        )
    if valid is None:
        valid = valid_depth_mask(depth)
    _check_mask(valid, depth.shape, "valid")
    z = np.where(valid, depth, 0.0).astype(np.float32)
    u = (np.arange(w, dtype=np.float32) - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx)
    v = (np.arange(h, dtype=np.float32) - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy)
    out = np.empty((h, w, 3), dtype=np.float32)
    out[..., 0] = z * u[None, :]
    out[..., 1] = z * v[:, None]
    out[..., 2] = z
    return out


def normal_map(
    vertices: np.ndarray, valid: np.ndarray, config: NormalConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals from central differences of the vertex map (cross product of neighbours).

    n = (V[y+1,x] - V[y-1,x]) x (V[y,x+1] - V[y,x-1]), normalised and flipped if needed so
    that n . V < 0 (towards the camera); the unit normals of valid pixels are then summed over a
    ``normal_window`` box and renormalised (noise reduction). A normal is invalid on the image
    border, where any of the four neighbours lacks depth, or across a depth jump (see
    ``NormalConfig.max_depth_jump_ratio``).

    Args:
        vertices: (H, W, 3) float32 camera-frame points in metres (``vertex_map``).
        valid: (H, W) bool depth-validity mask.
        config: jump threshold.

    Returns:
        normals: (H, W, 3) float32 unit normals, 0 where invalid.
        normal_valid: (H, W) bool.
    """
    config = config or NormalConfig()
    if vertices.ndim != 3 or vertices.shape[2] != 3:
        raise ValueError(f"normal_map: vertices must be (H, W, 3), got {vertices.shape}")
    _check_mask(valid, vertices.shape[:2], "valid")
    if config.normal_window % 2 == 0:
        raise ValueError(f"normal_window must be odd, got {config.normal_window}")
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    normals, ok = _point_normals(v, np.ascontiguousarray(valid), config.max_depth_jump_ratio)
    if config.normal_window > 1:
        normals = window_normals(normals, ok, v, config.normal_window, config.edge_preserving)
    return normals, ok


def window_normals(
    point_normals: np.ndarray,
    ok: np.ndarray,
    vertices: np.ndarray,
    window: int,
    edge_preserving: bool = True,
) -> np.ndarray:
    """Box-window smoothing of per-pixel normals, optionally crease-preserving (Kuwahara-style).

    For every pixel the unit normals of valid pixels are summed over a ``window`` x ``window``
    box and renormalised. With ``edge_preserving`` five boxes are candidates: the centred one
    and the four that have the pixel at a corner (offsets (+-w/2, +-w/2)); the pixel takes the
    box of largest mean resultant length |sum n| / count (the most coherent one; ties to the
    centred box, then in the order (-,-), (-,+), (+,-), (+,+)). Near a crease at least one
    corner box lies on the pixel's own side, so the crease stays sharp instead of being blurred
    over +-w/2 px (Kuwahara et al. 1976 select the least-variance quadrant the same way).
    Boxes need at least ``window`` valid normals to compete (the centred one always competes).

    Args:
        point_normals: (H, W, 3) float32 per-pixel unit normals, 0 where invalid.
        ok: (H, W) bool normal validity; pixels whose chosen sum vanishes become invalid
            (updated in place).
        vertices: (H, W, 3) float32 camera-frame points (m), to orient normals to the camera.
        window: odd box side in pixels (>= 1; 1 returns the input normals).
        edge_preserving: False uses only the centred box.

    Returns:
        (H, W, 3) float32 unit normals facing the camera (n . v < 0), 0 where invalid.
    """
    if window % 2 == 0 or window < 1:
        raise ValueError(f"window must be a positive odd number, got {window}")
    if window == 1:
        return np.where(ok[..., None], point_normals, 0.0).astype(np.float32)
    k = int(window)
    border = cv2.BORDER_CONSTANT
    summed = cv2.boxFilter(point_normals, -1, (k, k), normalize=False, borderType=border)
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    if not edge_preserving:
        return _renormalise(summed, ok, v)
    counts = cv2.boxFilter(ok.astype(np.float32), -1, (k, k), normalize=False, borderType=border)
    return _most_coherent_unit_normals(summed, counts, ok, v, k // 2, float(k))


@njit(cache=True, nogil=True, inline="always")
def _unit_facing_camera(n0, n1, n2, v0, v1, v2) -> tuple[bool, float, float, float]:
    """The unit vector of (n0, n1, n2) flipped to face the camera at point (v0, v1, v2)
    (n . v < 0), and whether it exists (False: the sum vanishes). Scalars in and out: a helper
    taking the arrays costs ~2x the whole pixel loop in numba (2.7 vs 1.1 ms at 320x240)."""
    norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if norm <= 1e-6:
        return False, n0, n1, n2
    if n0 * v0 + n1 * v1 + n2 * v2 > 0:
        norm = -norm
    return True, n0 / norm, n1 / norm, n2 / norm


@njit(cache=True, nogil=True)
def _most_coherent_unit_normals(
    summed: np.ndarray,
    counts: np.ndarray,
    ok: np.ndarray,
    v: np.ndarray,
    half: int,
    min_count: float,
) -> np.ndarray:
    """Per valid pixel, the unit camera-facing normal of the candidate box with the largest
    |sum|^2 / count^2 (same order as |sum| / count, without square roots); ok updated."""
    h, w = ok.shape
    coherence = np.full((h, w), -1.0, dtype=np.float32)
    for y in range(h):
        for x in range(w):
            c = counts[y, x]
            if c >= min_count:
                s0, s1, s2 = summed[y, x, 0], summed[y, x, 1], summed[y, x, 2]
                coherence[y, x] = (s0 * s0 + s1 * s1 + s2 * s2) / (c * c)
    out = np.zeros((h, w, 3), dtype=np.float32)
    one = np.float32(1.0)
    # Scalars only in the loop (no array views per pixel: ~3x faster); candidates in the order
    # centred, (-,-), (-,+), (+,-), (+,+), a later one winning only when strictly better.
    for y in range(h):
        ya, yb = y - half, y + half
        for x in range(w):
            if not ok[y, x]:
                continue
            xa, xb = x - half, x + half
            by, bx = y, x
            b0, b1, b2 = summed[y, x, 0], summed[y, x, 1], summed[y, x, 2]
            c = max(counts[y, x], one)
            best = (b0 * b0 + b1 * b1 + b2 * b2) / (c * c)  # the centred box always competes
            if ya >= 0:
                if xa >= 0 and coherence[ya, xa] > best:
                    best, by, bx = coherence[ya, xa], ya, xa
                if xb < w and coherence[ya, xb] > best:
                    best, by, bx = coherence[ya, xb], ya, xb
            if yb < h:
                if xa >= 0 and coherence[yb, xa] > best:
                    best, by, bx = coherence[yb, xa], yb, xa
                if xb < w and coherence[yb, xb] > best:
                    best, by, bx = coherence[yb, xb], yb, xb
            good, u0, u1, u2 = _unit_facing_camera(
                summed[by, bx, 0], summed[by, bx, 1], summed[by, bx, 2],
                v[y, x, 0], v[y, x, 1], v[y, x, 2],
            )  # fmt: skip
            if good:
                out[y, x, 0], out[y, x, 1], out[y, x, 2] = u0, u1, u2
            else:
                ok[y, x] = False
    return out


@njit(cache=True, nogil=True)
def _point_normals(
    v: np.ndarray, valid: np.ndarray, jump_ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel camera-facing unit normals from central differences, and their validity."""
    h, w = valid.shape
    normals = np.zeros((h, w, 3), dtype=np.float32)
    ok = np.zeros((h, w), dtype=np.bool_)
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            if not (valid[y, x] and valid[y, x + 1] and valid[y, x - 1]):
                continue
            if not (valid[y + 1, x] and valid[y - 1, x]):
                continue
            zc = v[y, x, 2]
            limit = jump_ratio * zc
            if (
                abs(v[y, x + 1, 2] - zc) > limit
                or abs(v[y, x - 1, 2] - zc) > limit
                or abs(v[y + 1, x, 2] - zc) > limit
                or abs(v[y - 1, x, 2] - zc) > limit
            ):
                continue
            dx0 = v[y, x + 1, 0] - v[y, x - 1, 0]
            dx1 = v[y, x + 1, 1] - v[y, x - 1, 1]
            dx2 = v[y, x + 1, 2] - v[y, x - 1, 2]
            dy0 = v[y + 1, x, 0] - v[y - 1, x, 0]
            dy1 = v[y + 1, x, 1] - v[y - 1, x, 1]
            dy2 = v[y + 1, x, 2] - v[y - 1, x, 2]
            n0 = dy1 * dx2 - dy2 * dx1  # dy x dx
            n1 = dy2 * dx0 - dy0 * dx2
            n2 = dy0 * dx1 - dy1 * dx0
            norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            if norm <= 0:
                continue
            if n0 * v[y, x, 0] + n1 * v[y, x, 1] + n2 * v[y, x, 2] > 0:
                norm = -norm
            normals[y, x, 0] = n0 / norm
            normals[y, x, 1] = n1 / norm
            normals[y, x, 2] = n2 / norm
            ok[y, x] = True
    return normals, ok


@njit(cache=True, nogil=True)
def _renormalise(summed: np.ndarray, ok: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit, camera-facing normals from window sums; 0 where ``ok`` is False (ok updated)."""
    h, w = ok.shape
    out = np.zeros((h, w, 3), dtype=np.float32)
    for y in range(h):
        for x in range(w):
            if not ok[y, x]:
                continue
            good, u0, u1, u2 = _unit_facing_camera(
                summed[y, x, 0], summed[y, x, 1], summed[y, x, 2],
                v[y, x, 0], v[y, x, 1], v[y, x, 2],
            )  # fmt: skip
            if good:
                out[y, x, 0], out[y, x, 1], out[y, x, 2] = u0, u1, u2
            else:
                ok[y, x] = False
    return out


@dataclass(frozen=True)
class FrameGeometry:
    """Per-frame geometry maps for RGBD SLIC and merging.

    Attributes:
        valid: (H, W) bool depth validity.
        vertices: (H, W, 3) float32 camera-frame points (m) of the (optionally smoothed) depth.
        normals: (H, W, 3) float32 window-smoothed unit normals (SLIC's N_t in eq. 1),
            crease-preserving by default (``window_normals``).
        normal_valid: (H, W) bool.
        point_normals: (H, W, 3) float32 per-pixel normals without the window (same validity),
            to average per superpixel for eqs. 2-3: windowed normals blend across creases over
            +-window/2 px, and thin superpixels on a crease then carry intermediate normals
            that chain the two sides of a concave corner into one segment.
    """

    valid: np.ndarray
    vertices: np.ndarray
    normals: np.ndarray
    normal_valid: np.ndarray
    point_normals: np.ndarray


def frame_geometry(
    depth: np.ndarray, intrinsics: Intrinsics, config: NormalConfig | None = None
) -> FrameGeometry:
    """Validity, (bilateral-smoothed) vertex map and both normal maps of one depth frame.

    Args:
        depth: (H, W) float depth in metres, 0 = missing.
        intrinsics: intrinsics at this resolution.
        config: normal settings.

    Returns:
        FrameGeometry (see its attributes).
    """
    config = config or NormalConfig()
    valid = valid_depth_mask(depth, config)
    if config.bilateral:
        depth = smooth_depth(depth, valid, config)
    vertices = vertex_map(depth, intrinsics, valid)
    v = np.ascontiguousarray(vertices)
    point_normals, normal_valid = _point_normals(v, valid, config.max_depth_jump_ratio)
    normals = point_normals
    if config.normal_window > 1:
        normals = window_normals(
            point_normals, normal_valid, v, config.normal_window, config.edge_preserving
        )
        point_normals[~normal_valid] = 0.0  # pixels the window dropped (ours: a fresh array)
    return FrameGeometry(valid, vertices, normals, normal_valid, point_normals)


def _check_depth(depth: np.ndarray) -> None:
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D array (H, W), got {getattr(depth, 'shape', None)}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth must be float metres, got dtype {depth.dtype}")


def _check_mask(mask: np.ndarray, shape: tuple[int, ...], name: str) -> None:
    if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != tuple(shape):
        raise ValueError(
            f"{name} must be a bool array of shape {tuple(shape)}, got "
            f"{getattr(mask, 'dtype', None)} {getattr(mask, 'shape', None)}"
        )
