"""A TSDF voxel-block map (Open3D ``VoxelBlockGrid``).

Each voxel holds ``tsdf`` and ``weight`` (fusion of Curless & Levoy 1996 / KinectFusion).
Segment labels are not stored here: the 3D segmentation map keeps its own elements
(``inseg_log.algorithms.label_map``), so per-voxel label buffers would only double the map's
memory and snapshots. Voxels are addressed by a flat *element index*
``buf_index * 512 + voxel_offset`` into the hashmap's value buffers; element indices are valid
until the next integration (the hashmap may grow and move its buffers).

All per-voxel results (integration, ray casting) depend only on voxel values, never on the
hashmap's buffer layout, so a snapshot stores blocks sorted by block key and a restored map
reproduces every output bit for bit even though its buffer indices differ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import open3d as o3d
import open3d.core as o3c

_ATTRS = ("tsdf", "weight")
_DTYPES = (o3c.float32, o3c.float32)
_NP_DTYPES = (np.float32, np.float32)
BLOCK_RES = 8
VOXELS_PER_BLOCK = BLOCK_RES**3


@numba.njit(cache=True, nogil=True)
def _count_positive(values: np.ndarray, rows: np.ndarray) -> int:
    """Entries > 0 in the ``rows`` of ``values`` (R, C); rows may repeat (counted each time)."""
    total = 0
    n = values.shape[1]
    for r in rows:
        row = values[r]
        count = 0
        for k in range(n):  # a branch-free count per row vectorises (~4x the loop with an if)
            count += row[k] > 0
        total += count
    return total


@numba.njit(cache=True, nogil=True)
def finish_render(
    depth: np.ndarray,
    vertex: np.ndarray,
    normal: np.ndarray,
    index8: np.ndarray,
    ratio8: np.ndarray,
    tsdf: np.ndarray,
    trunc_m: np.float32,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Open3D's ray cast -> the surface at the projective TSDF's zero crossing, in one pass.

    Args:
        depth: (H, W) float32 ray-cast depth, m (0 = no hit).
        vertex, normal: (H, W, 3) float32 camera-frame vertex (m) and normal of the ray cast.
        index8, ratio8: (H, W, 8) int64 voxel indices and float32 trilinear weights of the hit.
        tsdf: (V,) float32 the grid's TSDF values (in truncation units).
        trunc_m: the truncation distance, m (float32).

    Returns:
        depth (H, W) float32 (0 = no hit), vertex and normal (H, W, 3) float32 (0 there; normals
        face the camera), element_index (H, W) int64 (the heaviest voxel, -1 = no hit).
        Per pixel: sdf = sum_k tsdf[index8_k] ratio8_k (numpy's pairwise order for 8 terms),
        depth' = depth + sdf trunc_m, vertex scaled by depth' / depth; all float32, the same
        values as the vectorised numpy expressions this replaces.
    """
    h, w = depth.shape
    out_depth = np.zeros((h, w), np.float32)
    out_vertex = np.zeros((h, w, 3), np.float32)
    out_normal = np.zeros((h, w, 3), np.float32)
    out_index = np.full((h, w), -1, np.int64)
    for y in range(h):
        for x in range(w):
            d = depth[y, x]
            if not d > 0:
                continue
            # eight float32 products as scalars (an 8-element array per pixel was an allocation
            # per pixel: half of this function's time)
            p0 = tsdf[index8[y, x, 0]] * ratio8[y, x, 0]
            p1 = tsdf[index8[y, x, 1]] * ratio8[y, x, 1]
            p2 = tsdf[index8[y, x, 2]] * ratio8[y, x, 2]
            p3 = tsdf[index8[y, x, 3]] * ratio8[y, x, 3]
            p4 = tsdf[index8[y, x, 4]] * ratio8[y, x, 4]
            p5 = tsdf[index8[y, x, 5]] * ratio8[y, x, 5]
            p6 = tsdf[index8[y, x, 6]] * ratio8[y, x, 6]
            p7 = tsdf[index8[y, x, 7]] * ratio8[y, x, 7]
            sdf = ((p0 + p1) + (p2 + p3)) + ((p4 + p5) + (p6 + p7))
            corrected = np.float32(d + np.float32(sdf * trunc_m))
            if not corrected > 0:
                continue
            scale = np.float32(corrected / d)
            out_depth[y, x] = corrected
            dot = np.float32(0.0)
            for c in range(3):
                v = np.float32(vertex[y, x, c] * scale)
                out_vertex[y, x, c] = v
                dot = np.float32(dot + np.float32(normal[y, x, c] * v))
            sign = np.float32(-1.0) if dot > 0 else np.float32(1.0)
            for c in range(3):
                out_normal[y, x, c] = normal[y, x, c] * sign
            best = 0
            for k in range(1, 8):
                if ratio8[y, x, k] > ratio8[y, x, best]:
                    best = k
            out_index[y, x] = index8[y, x, best]
    return out_depth, out_vertex, out_normal, out_index


def _range_factor(width: int, height: int) -> int:
    # Open3D's ray cast can hang when the range-map factor does not divide the image size.
    return next(f for f in (8, 4, 2, 1) if width % f == 0 and height % f == 0)


@dataclass
class ModelRender:
    """The map ray-cast into one view (camera frame), at the render resolution.

    Attributes:
        depth: (h, w) float32 metres, 0 = no surface.
        vertex: (h, w, 3) float32 camera-frame points in metres (0 where no surface).
        normal: (h, w, 3) float32 unit normals in the camera frame, towards the camera.
        element_index: (h, w) int64 flat index of the voxel nearest to the surface hit, -1 = none.
    """

    depth: np.ndarray
    vertex: np.ndarray
    normal: np.ndarray
    element_index: np.ndarray


class TsdfMap:
    """Voxel-block TSDF; a thin stateful wrapper over Open3D."""

    def __init__(self, voxel_size: float, block_count: int, device: o3c.Device) -> None:
        self.voxel_size = float(voxel_size)
        self.block_count = int(block_count)
        self.device = device
        self.grid = self._new_grid()
        self.n_observed = 0  # voxels with weight > 0
        self._warm = False

    def _new_grid(self) -> o3d.t.geometry.VoxelBlockGrid:
        return o3d.t.geometry.VoxelBlockGrid(
            list(_ATTRS), list(_DTYPES), [1] * len(_ATTRS), self.voxel_size, BLOCK_RES,
            self.block_count, self.device,
        )  # fmt: skip

    def _flat(self, name: str) -> np.ndarray:
        # A view of the hashmap's value buffer (CPU); re-fetched each time since it can move.
        return self.grid.attribute(name).numpy().reshape(-1)

    def frustum_blocks(
        self,
        depth: np.ndarray,
        k: o3c.Tensor,
        extrinsic: o3c.Tensor,
        depth_max: float,
        trunc: float,
    ) -> o3c.Tensor:
        """Block coordinates (N, 3) int32 touched by the truncation band of ``depth``."""
        return self.grid.compute_unique_block_coordinates(
            o3d.t.geometry.Image(depth), k, extrinsic, 1.0, depth_max, trunc
        )

    def integrate(
        self,
        blocks: o3c.Tensor,
        depth: np.ndarray,
        k: o3c.Tensor,
        extrinsic: o3c.Tensor,
        depth_max: float,
        trunc: float,
    ) -> None:
        """Fuse ``depth`` (H, W) float32 metres seen with world-to-camera ``extrinsic``."""
        hm = self.grid.hashmap()
        buf, found = hm.find(blocks)
        found_np = found.numpy()
        weight = self._flat("weight").reshape(-1, VOXELS_PER_BLOCK)
        before = _count_positive(weight, buf.numpy()[found_np].reshape(-1))
        self.grid.integrate(
            blocks, o3d.t.geometry.Image(depth), k, extrinsic, 1.0, depth_max, trunc
        )
        buf, _ = hm.find(blocks)
        buf_np = buf.numpy().reshape(-1)
        weight = self._flat("weight").reshape(-1, VOXELS_PER_BLOCK)
        self.n_observed += _count_positive(weight, buf_np) - before

    def render(
        self,
        blocks: o3c.Tensor,
        k: np.ndarray,
        extrinsic: o3c.Tensor,
        width: int,
        height: int,
        depth_min: float,
        depth_max: float,
        weight_threshold: float,
        trunc: float,
    ) -> ModelRender:
        """Ray-cast the surface into a ``width`` x ``height`` view with camera matrix ``k``."""
        if not self._warm:
            self._prewarm(k, width, height)
        out = self.grid.ray_cast(
            blocks, o3c.Tensor(k, o3c.float64), extrinsic, width, height,
            render_attributes=["depth", "vertex", "normal", "index", "interp_ratio"],
            depth_scale=1.0, depth_min=depth_min, depth_max=depth_max,
            weight_threshold=weight_threshold, trunc_voxel_multiplier=trunc,
            range_map_down_factor=_range_factor(width, height),
        )  # fmt: skip
        # Open3D's zero crossing is off by up to a voxel (it doubles the offset of the surface
        # from the last voxel plane). One Newton step on the trilinear projective TSDF along
        # the pixel's ray fixes it: the projective sdf is the depth difference itself.
        depth, vertex, normal, index = finish_render(
            out["depth"].numpy()[..., 0],
            out["vertex"].numpy(),
            out["normal"].numpy(),
            out["index"].numpy(),
            out["interp_ratio"].numpy(),
            self._flat("tsdf"),
            np.float32(trunc * self.voxel_size),
        )
        return ModelRender(depth=depth, vertex=vertex, normal=normal, element_index=index)

    def _prewarm(self, k: np.ndarray, width: int, height: int) -> None:
        # Open3D sizes its range-map fragment buffer from the previous ray cast and silently
        # renders an incomplete image when a call needs more fragments than that (so a first
        # render, or one after restore, would differ from an uninterrupted run). A dummy ray cast
        # through a column of 44100 fake blocks (not in the map) reserves ~35k fragments once.
        x, y, z = np.meshgrid(np.arange(-10, 11), np.arange(-10, 11), np.arange(1, 101))
        fake = np.stack([x.ravel(), y.ravel(), z.ravel()], 1).astype(np.int32)
        self.grid.ray_cast(
            o3c.Tensor(fake), o3c.Tensor(k, o3c.float64), o3c.Tensor(np.eye(4)), width, height,
            render_attributes=["depth"], depth_scale=1.0, depth_min=0.01, depth_max=100.0,
            weight_threshold=1.0, trunc_voxel_multiplier=1.0,
            range_map_down_factor=_range_factor(width, height),
        )  # fmt: skip
        self._warm = True

    def size_blocks(self) -> int:
        """Number of allocated voxel blocks."""
        return int(self.grid.hashmap().size())

    def snapshot(self) -> dict[str, np.ndarray]:
        """All blocks as arrays sorted by block key: ``keys`` (N, 3) int32 and one array per
        attribute (N, 8, 8, 8) of its dtype, plus ``n_observed``."""
        hm = self.grid.hashmap()
        active = hm.active_buf_indices().to(o3c.int64).numpy()
        keys = hm.key_tensor().numpy()[active]
        order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
        rows = active[order]  # one gather per attribute (a snapshot of a grown map is ~40 MB)
        out = {"keys": np.ascontiguousarray(keys[order])}
        for name in _ATTRS:
            values = self.grid.attribute(name).numpy()
            flat = np.take(values.reshape(values.shape[0], -1), rows, axis=0)  # 3x fancy indexing
            out[name] = flat.reshape((len(rows), *values.shape[1:-1]))
        out["n_observed"] = np.array(self.n_observed, np.int64)
        return out

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Rebuild the map from :meth:`snapshot` output."""
        keys = np.ascontiguousarray(state["keys"], np.int32)
        self.grid = self._new_grid()
        self._warm = False
        hm = self.grid.hashmap()
        if len(keys):
            buf, ok = hm.activate(o3c.Tensor(keys))
            if not bool(ok.numpy().all()):
                raise ValueError("restore: duplicate block keys in snapshot")
            buf_np = buf.to(o3c.int64).numpy()
            for name, dt in zip(_ATTRS, _NP_DTYPES, strict=True):
                vals = self.grid.attribute(name).numpy()
                vals[buf_np] = np.asarray(state[name], dt)[..., None]
        self.n_observed = int(state["n_observed"])
