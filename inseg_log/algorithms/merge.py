"""Agglomerative merging of neighbouring superpixels (paper section 3.1, eqs. 2-3).

For neighbouring superpixels r_a, r_b with mean colour c, vertex v and normal n:

    Lambda = ||c_a - c_b||,  Psi_ab = |(v_b - v_a) . n_a|,
    Phi_ab = 1 if the pair is convex seen from a, else n_a . n_b
    merge  iff  Lambda < sigma_Lambda  and  Psi < sigma_Psi  and  Phi > sigma_Phi   (eq. 3)

Conventions chosen here (documented decisions):

* Convexity sign. Our normals point towards the camera (``normals.normal_map``). With that
  orientation a convex pair (box edge) has (v_b - v_a) . n_a < 0 and a concave pair (room
  corner) has it > 0; the paper's "> 0 means convex" corresponds to normals pointing away from
  the camera. So Phi_ab = 1 if (v_b - v_a) . n_a < 0, else n_a . n_b: the same geometric test.
* Asymmetry. Psi and Phi depend on which side is a. An edge is accepted only if eq. 3 holds in
  *both* orders, i.e. max(Psi_ab, Psi_ba) < sigma_Psi and min(Phi_ab, Phi_ba) > sigma_Phi.
  This is order independent and conservative (under-merging is repaired by the 3D map, a wrong
  merge is not).
* sigma_Psi = k * sigma_z(z, theta) from the Nguyen et al. 2012 model at the mean centroid
  depth of the pair and the larger incidence angle of the two. Psi between the centroids of two
  coplanar superpixels is not a single-pixel depth error: it is (angular error of the mean
  normal) x (centroid distance). The mean normal of ~S^2 pixels has error ~ sigma_z / (S * px)
  over a lever arm ~ S * px (px = metric pixel size), so Psi ~ c * sigma_z with c of order 1
  and independent of depth and resolution. Measured on noisy synthetic planes (Nguyen noise,
  1-4 m, 0-60 deg, default normals; ``tests/test_merge.py`` checks it): max(Psi_ab, Psi_ba) /
  sigma_z has a median of 0.4, a 99th percentile of 2.5 and a maximum of 4.8 over ~4000
  edges; real Kinect frames add quantisation artefacts (7-Scenes: larger ratios). Hence the
  default k = 6: every coplanar edge of those tests passes,
  while the smallest separable depth step is k * sigma_z = 1.1 cm at 1 m, 3.7 cm at 2 m,
  8.4 cm at 3 m (a box face against the floor, ~10+ cm between centroids, is far above).
* Normals for eqs. 2-3 are superpixel means of the *unwindowed* per-pixel normals
  (``normals.FrameGeometry.point_normals``); SLIC itself uses the window-smoothed ones. With
  smoothed normals, thin superpixels on a 90-degree concave crease get intermediate normals
  (Phi ~ 0.85 to either side) and chain the two walls into one segment. The same chain formed
  through superpixels that *straddle* the crease (60-75 % of their pixels on one wall, mean
  normal 25-35 degrees from either wall, so Phi 0.82-0.91 along the chain); it is prevented
  upstream: SLIC's window normals are crease-preserving (``normals.window_normals``), so
  superpixel boundaries snap to creases and no superpixel carries an in-between normal.
* Superpixels without depth (fewer than ``min_valid_fraction`` depth-valid pixels or no
  defined mean normal) never merge with superpixels that have depth; two depthless neighbours
  merge by colour alone (Lambda < sigma_Lambda) when ``use_color`` is True, never otherwise.
* Depth-only variant (``use_color=False``, Tateno et al. 2015): Lambda is ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from inseg_log.algorithms.noise_model import axial_noise_sigma, incidence_angle
from inseg_log.algorithms.slic import SuperpixelStats


class MergeConfig(BaseModel):
    """Merge thresholds of eq. 3; defaults are the paper's constants."""

    model_config = ConfigDict(extra="forbid")

    sigma_lambda: float = Field(7.0, gt=0, description="Lab colour distance threshold.")
    sigma_phi: float = Field(0.8, ge=-1, le=1, description="Convexity threshold (cosine).")
    sigma_psi_multiplier: float = Field(
        6.0,
        gt=0,
        description="k in sigma_Psi = k * sigma_z(depth, angle) (Nguyen et al. 2012); see the "
        "module docstring for the calibration.",
    )
    min_valid_fraction: float = Field(
        0.5,
        ge=0,
        le=1,
        description="A superpixel has depth when at least this fraction of its pixels is valid.",
    )
    use_color: bool = Field(True, description="False ignores Lambda (depth-only variant).")


@dataclass(frozen=True)
class PairMeasures:
    """Eq. 2 terms for each adjacency edge (a, b), a < b, both evaluation orders.

    Attributes:
        edges: (E, 2) int32 superpixel pairs.
        lam: (E,) float64 Lambda (Lab distance).
        psi_ab, psi_ba: (E,) float64 Psi with n_a resp. n_b (metres).
        phi_ab, phi_ba: (E,) float64 Phi seen from a resp. b.
        sigma_psi: (E,) float64 threshold sigma_Psi (metres).
        has_depth: (E, 2) bool, whether each side has depth.
        accepted: (E,) bool, eq. 3 decision under the rules of this module.
    """

    edges: np.ndarray
    lam: np.ndarray
    psi_ab: np.ndarray
    psi_ba: np.ndarray
    phi_ab: np.ndarray
    phi_ba: np.ndarray
    sigma_psi: np.ndarray
    has_depth: np.ndarray
    accepted: np.ndarray


@numba.njit(cache=True, nogil=True)
def _neighbour_flags(lab: np.ndarray, k: int) -> np.ndarray:
    """(K*K,) bool, True at a*K + b (a < b) for every 4-neighbouring pixel pair of labels a, b."""
    h, w = lab.shape
    seen = np.zeros(k * k, dtype=np.bool_)
    for y in range(h):
        for x in range(w):
            a = lab[y, x]
            if x + 1 < w:
                b = lab[y, x + 1]
                if a != b:
                    seen[min(a, b) * k + max(a, b)] = True
            if y + 1 < h:
                b = lab[y + 1, x]
                if a != b:
                    seen[min(a, b) * k + max(a, b)] = True
    return seen


def superpixel_adjacency(labels: np.ndarray) -> np.ndarray:
    """Pairs of 4-neighbouring superpixels (horizontal and vertical pixel pairs).

    Args:
        labels: (H, W) integer superpixel ids 0..K-1.

    Returns:
        (E, 2) int32 unique pairs (a, b), a < b, sorted lexicographically.
    """
    if not isinstance(labels, np.ndarray) or labels.ndim != 2:
        raise ValueError(f"labels must be (H, W), got {getattr(labels, 'shape', None)}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels must be integers, got {labels.dtype}")
    lab = np.ascontiguousarray(labels, dtype=np.int64)
    k = int(lab.max()) + 1 if lab.size else 0
    if lab.size and lab.min() < 0:
        raise ValueError("labels must be non-negative")
    # K^2 ~ 6e4 flags: cheaper than sorting ~1.5e5 codes
    codes = np.flatnonzero(_neighbour_flags(lab, k))
    return np.stack([codes // max(k, 1), codes % max(k, 1)], axis=1).astype(np.int32)


def has_depth(stats: SuperpixelStats, config: MergeConfig | None = None) -> np.ndarray:
    """(K,) bool: enough depth-valid pixels and a defined mean normal."""
    config = config or MergeConfig()
    enough = stats.valid_count >= config.min_valid_fraction * stats.pixel_count
    return enough & (stats.valid_count > 0) & (np.linalg.norm(stats.normal, axis=1) > 0.5)


def pair_measures(
    stats: SuperpixelStats, edges: np.ndarray, config: MergeConfig | None = None
) -> PairMeasures:
    """Eq. 2 terms and the eq. 3 decision for every edge (rules in the module docstring).

    Args:
        stats: per-superpixel means (``slic.superpixel_stats``).
        edges: (E, 2) int pairs from ``superpixel_adjacency``.
        config: thresholds.

    Returns:
        PairMeasures for the edges (terms of depthless pairs are 0 / 1 placeholders).
    """
    config = config or MergeConfig()
    edges = np.asarray(edges)
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise ValueError(f"edges must be (E, 2), got {edges.shape}")
    if edges.size and (edges.min() < 0 or edges.max() >= stats.n_superpixels):
        raise ValueError("edges reference superpixels outside the statistics")
    ia, ib = edges[:, 0], edges[:, 1]
    c = stats.color_lab.astype(np.float64)
    v = stats.vertex.astype(np.float64)
    n = stats.normal.astype(np.float64)
    depth = has_depth(stats, config)

    lam = np.linalg.norm(c[ia] - c[ib], axis=1)
    d = v[ib] - v[ia]
    s_ab = np.sum(d * n[ia], axis=1)  # (v_b - v_a) . n_a
    s_ba = np.sum(-d * n[ib], axis=1)  # (v_a - v_b) . n_b
    cos_ab = np.sum(n[ia] * n[ib], axis=1)
    phi_ab = np.where(s_ab < 0, 1.0, cos_ab)  # camera-facing normals: < 0 is convex
    phi_ba = np.where(s_ba < 0, 1.0, cos_ab)
    psi_ab, psi_ba = np.abs(s_ab), np.abs(s_ba)

    both = depth[ia] & depth[ib]
    z = np.where(both, 0.5 * (v[ia, 2] + v[ib, 2]), 1.0)
    theta = np.maximum(incidence_angle(v[ia], n[ia]), incidence_angle(v[ib], n[ib]))
    sigma_psi = config.sigma_psi_multiplier * axial_noise_sigma(np.maximum(z, 1e-3), theta)

    color_ok = lam < config.sigma_lambda if config.use_color else np.ones(lam.shape, bool)
    geometry_ok = (np.maximum(psi_ab, psi_ba) < sigma_psi) & (
        np.minimum(phi_ab, phi_ba) > config.sigma_phi
    )
    neither = ~depth[ia] & ~depth[ib]
    accepted = (both & color_ok & geometry_ok) | (neither & config.use_color & color_ok)
    return PairMeasures(
        edges=edges.astype(np.int32),
        lam=lam,
        psi_ab=np.where(both, psi_ab, 0.0),
        psi_ba=np.where(both, psi_ba, 0.0),
        phi_ab=np.where(both, phi_ab, 1.0),
        phi_ba=np.where(both, phi_ba, 1.0),
        sigma_psi=np.where(both, sigma_psi, 0.0),
        has_depth=np.stack([depth[ia], depth[ib]], axis=1),
        accepted=accepted,
    )


def merge_superpixels(
    labels: np.ndarray, stats: SuperpixelStats, config: MergeConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Object-level 2D segments: connected components of accepted superpixel edges (eq. 3).

    Args:
        labels: (H, W) int32 superpixel ids 0..K-1 (``slic.slic_rgbd``).
        stats: their statistics (K rows).
        config: thresholds.

    Returns:
        segments: (H, W) int32 segment ids 0..M-1, contiguous; segment ids are ordered by the
            smallest superpixel id they contain (deterministic).
        superpixel_to_segment: (K,) int32.
    """
    config = config or MergeConfig()
    edges = superpixel_adjacency(labels)
    k = stats.n_superpixels
    if int(labels.max()) + 1 != k:
        raise ValueError(f"labels have {int(labels.max()) + 1} superpixels, stats have {k}")
    measures = pair_measures(stats, edges, config)
    keep = edges[measures.accepted]
    graph = coo_matrix(
        (np.ones(len(keep), dtype=np.int8), (keep[:, 0], keep[:, 1])), shape=(k, k)
    ).tocsr()
    _, component = connected_components(graph, directed=False)
    sp_to_seg = component.astype(np.int32)
    return sp_to_seg[labels], sp_to_seg
