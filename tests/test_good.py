"""Tests of the GOOD descriptor (Kasaei et al. 2016) and its batched form."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from inseg_log.algorithms.good import good_descriptor, good_descriptors


def _asymmetric_cloud(rng: np.random.Generator, n: int = 300) -> np.ndarray:
    """A skewed, anisotropic blob: distinct eigenvalues and non-zero sign sums on X and Y."""
    pts = rng.standard_normal((n, 3)) * [3.0, 1.5, 0.5]
    pts[:, 0] += 0.3 * pts[:, 0] ** 2
    pts[:, 1] += 0.5 * np.abs(pts[:, 1])
    return pts * 0.1  # tens of centimetres, like a segment


def test_hand_computed_descriptor() -> None:
    # Eight points, each on one axis, centroid at the origin:
    #   x in {-2, -2, 4}:  sum x|x| = -4 - 4 + 16 > 0      sum x^2 = 24
    #   y in {-0.8, -0.8, 1.6}: sum y|y| = 1.28 > 0         sum y^2 = 3.84
    #   z in {-0.4, 0.4}                                    sum z^2 = 0.32
    # No point has two non-zero coordinates, so C = diag(24, 3.84, 0.32) / 8: X = e_x, Y = e_y,
    # both signs positive and Z = X x Y = e_z. The LRF is the identity.
    pts = np.array(
        [
            [-2, 0, 0], [-2, 0, 0], [4, 0, 0],
            [0, -0.8, 0], [0, -0.8, 0], [0, 1.6, 0],
            [0, 0, -0.4], [0, 0, 0.4],
        ],
        dtype=np.float64,
    )  # fmt: skip
    # Largest bbox side is 6 (x from -2 to 4); margin 4 makes L = 10, bin width 2, the grid
    # centred on the centroid spans [-5, 5): bin edges at -5, -3, -1, 1, 3, 5.
    # Bin of a coordinate: -2 -> 1, 0 -> 2, 4 -> 4, -0.8 -> 2, 1.6 -> 3, +-0.4 -> 2.
    # Cells (bx, by, bz): 2x(1,2,2), (4,2,2), 2x(2,2,2), (2,3,2), 2x(2,2,2).
    # YoZ [by*5+bz]: 12 -> 7 points, 17 -> 1             entropy 0.544 bits
    # XoZ [bx*5+bz]:  7 -> 2, 12 -> 5, 22 -> 1            entropy 1.299 bits
    # XoY [bx*5+by]:  7 -> 2, 12 -> 4, 13 -> 1, 22 -> 1   entropy 1.750 bits  (largest: first)
    # Variance of the bin index k = idx + 1: YoZ mean 13.625, var 2.734; XoZ mean 13, var 18.75.
    # Ascending variance: YoZ then XoZ. Descriptor = [XoY, YoZ, XoZ].
    expected = np.zeros(75, dtype=np.float32)
    expected[[7, 12, 13, 22]] = [2 / 8, 4 / 8, 1 / 8, 1 / 8]  # XoY
    expected[25 + np.array([12, 17])] = [7 / 8, 1 / 8]  # YoZ
    expected[50 + np.array([7, 12, 22])] = [2 / 8, 5 / 8, 1 / 8]  # XoZ
    np.testing.assert_array_equal(good_descriptor(pts, bins=5, margin=4.0), expected)


@pytest.mark.parametrize("grid_center", ["centroid", "bbox"])
def test_invariant_to_rotation_and_translation(grid_center: str) -> None:
    rng = np.random.default_rng(7)
    pts = _asymmetric_cloud(rng)
    reference = good_descriptor(pts, grid_center=grid_center)
    for seed in range(10):
        rotation = Rotation.random(random_state=seed).as_matrix()
        moved = pts @ rotation.T + rng.uniform(-5, 5, size=3)
        np.testing.assert_allclose(
            good_descriptor(moved, grid_center=grid_center), reference, atol=1e-5
        )


def test_projections_each_sum_to_one_and_size_is_discarded() -> None:
    rng = np.random.default_rng(8)
    pts = _asymmetric_cloud(rng)
    desc = good_descriptor(pts)
    assert desc.shape == (75,) and desc.dtype == np.float32
    np.testing.assert_allclose(desc.reshape(3, 25).sum(axis=1), 1.0, rtol=1e-6)
    # The bins are relative to the segment's own extent: scaling the cloud and the margin
    # together gives the same descriptor, so GOOD alone cannot tell a wall from a picture.
    np.testing.assert_allclose(good_descriptor(pts * 5.0, margin=0.1), desc, atol=1e-6)
    # Only the fixed 2 cm margin leaves a trace of the size.
    assert not np.allclose(good_descriptor(pts * 0.1), desc)


def test_wall_and_picture_are_close_in_good_but_not_in_extent() -> None:
    rng = np.random.default_rng(11)
    wall = np.c_[rng.uniform(0, 3.0, 4000), rng.uniform(0, 2.0, 4000), np.zeros(4000)]
    picture = np.c_[rng.uniform(0, 0.6, 600), rng.uniform(0, 0.4, 600), np.zeros(600)]
    wall[:, 2] += rng.normal(0, 0.003, len(wall))
    picture[:, 2] += rng.normal(0, 0.003, len(picture))
    labels = np.r_[np.zeros(len(wall), int), np.ones(len(picture), int)]
    batch = good_descriptors(np.r_[wall, picture], labels, n_labels=2)
    good_distance = np.linalg.norm(batch.descriptors[0] - batch.descriptors[1])
    assert good_distance < 0.15  # same shape, 5x apart in size
    np.testing.assert_allclose(batch.extents[0, :2], [3.0, 2.0], rtol=0.05)
    np.testing.assert_allclose(batch.extents[1, :2], [0.6, 0.4], rtol=0.05)
    # The normal is the plane's (sign arbitrary) and the centroid the mean point.
    np.testing.assert_allclose(np.abs(batch.normals[:, 2]), 1.0, atol=1e-3)
    np.testing.assert_allclose(batch.centroids[1], picture.mean(axis=0), atol=1e-5)


def test_batched_equals_single_and_flags_small_segments() -> None:
    rng = np.random.default_rng(9)
    clouds = [_asymmetric_cloud(rng, n) + rng.uniform(-2, 2, 3) for n in (40, 120, 300, 15)]
    clouds.append(rng.standard_normal((5, 3)))  # too few points
    vertices = np.concatenate(clouds)
    labels = np.concatenate([np.full(len(c), i + 1) for i, c in enumerate(clouds)])
    order = rng.permutation(len(labels))  # interleaved vertices, as pixels of a frame are
    for grid_center in ("centroid", "bbox"):
        batch = good_descriptors(
            vertices[order], labels[order], n_labels=7, min_points=10, grid_center=grid_center
        )
        assert batch.descriptors.shape == (7, 75) and batch.descriptors.dtype == np.float32
        np.testing.assert_array_equal(batch.valid, [False, True, True, True, True, False, False])
        for label in range(1, 5):
            single = good_descriptor(clouds[label - 1], grid_center=grid_center)
            np.testing.assert_allclose(batch.descriptors[label], single, atol=1e-6)
        assert np.all(batch.descriptors[~batch.valid] == 0)


def test_float32_input_accepted() -> None:
    pts = _asymmetric_cloud(np.random.default_rng(10))
    np.testing.assert_allclose(
        good_descriptor(pts.astype(np.float32)), good_descriptor(pts), atol=1e-6
    )


def test_bad_input_raises() -> None:
    with pytest.raises(ValueError, match="shape"):
        good_descriptor(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="at least 3"):
        good_descriptor(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        good_descriptor(np.full((5, 3), np.nan))
    with pytest.raises(ValueError, match="labels must lie"):
        good_descriptors(np.zeros((4, 3)), np.array([0, 1, 2, 5]), n_labels=3)
    with pytest.raises(ValueError, match="labels must have shape"):
        good_descriptors(np.zeros((4, 3)), np.array([0, 1]), n_labels=3)
