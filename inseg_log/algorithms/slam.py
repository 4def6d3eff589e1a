"""Dense RGB-D SLAM with a TSDF map (paper sec. 3.1, "Dense SLAM").

The paper uses InfiniTAM v3 with a surfel map. Here the map is a voxel-block TSDF
(:class:`~inseg_log.algorithms.slam_map.TsdfMap`, Open3D's hashed ``VoxelBlockGrid``;
segment labels live in the 3D segmentation map's own elements), and tracking is
KinectFusion-style frame-to-model projective point-to-plane ICP
(:mod:`~inseg_log.algorithms.slam_icp`) against the map ray-cast at the previous pose, with a
photometric term (intensity residuals against the frame the render was made for) that steps in
where the geometry is weakly constrained. Open3D's own odometry is not used because its
multi-threaded reductions are not bit-reproducible run to run; integration and
ray casting are per-voxel/per-pixel and are.

Per frame (:meth:`DenseSlam.step`):
1. depth outside [depth_min, depth_max] is dropped; vertex and normal maps are computed;
2. the pose is tracked against the previous model render (or taken from ground truth);
3. if tracking is accepted the frame is fused into the TSDF and the map is ray-cast at the new
   pose (half resolution by default); that render is both the next frame's tracking target and
   the label view used by the 3D segmentation map.
On tracking failure the previous pose is kept (constant-position model), the frame is not fused
and the previous render is reused (map and pose are unchanged, so it is still exact).
Frame 0 uses the ground-truth pose when one is given (so trajectories live in the GT world
frame), else the identity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import open3d as o3d
import open3d.core as o3c
from pydantic import BaseModel, ConfigDict, Field, model_validator

from inseg_log.algorithms.slam_global import PointFeatures, frame_features, map_features, register
from inseg_log.algorithms.slam_icp import (
    PhotometricTerm,
    icp_point_to_plane,
    intensity,
    vertex_normal_maps,
)
from inseg_log.algorithms.slam_keyframes import KeyframeStore, frame_code, pose_distance
from inseg_log.algorithms.slam_map import ModelRender, TsdfMap
from inseg_log.frame import Intrinsics

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


class SlamConfig(BaseModel):
    """Dense SLAM settings (distances in metres)."""

    model_config = ConfigDict(extra="forbid")

    voxel_size: float = Field(0.02, gt=0, description="TSDF voxel edge length.")
    trunc_voxels: float = Field(4.0, gt=0, description="TSDF truncation in voxels.")
    depth_scale: float = Field(
        1.0,
        gt=0.5,
        lt=2.0,
        description="Depth-scale calibration: input depth is multiplied by this before anything "
        "else (for sensors whose depth is biased against the true scale; 1 = off). Measure it "
        "with `inseg-log bench-slam` on a sequence with ground truth (the similarity alignment's "
        "scale).",
    )
    depth_min: float = Field(0.1, ge=0, description="Nearer depth is ignored.")
    depth_max: float = Field(3.5, gt=0, description="Farther depth is ignored.")
    block_count: int = Field(20000, gt=0, description="Initial hashmap capacity in 8^3 blocks.")
    render_stride: int = Field(
        2, ge=1, le=4, description="Model ray-cast at 1/stride resolution (speed vs. detail)."
    )
    icp_strides: tuple[int, ...] = Field(
        (8, 4, 2), description="Source pixel subsampling per ICP level, coarse first."
    )
    icp_iterations: tuple[int, ...] = Field((10, 5, 4), description="Iterations per level.")
    icp_max_dist: tuple[float, ...] = Field(
        (0.10, 0.06, 0.04), description="Association distance per level."
    )
    icp_min_cos: float = Field(0.8, ge=-1, le=1, description="Min cosine between normals.")
    icp_min_step: float = Field(
        1e-5, ge=0, description="An ICP level stops once its update norm is below this."
    )
    icp_damping: float = Field(
        1e-3, ge=0, description="Levenberg-Marquardt damping (x inlier count) of the ICP steps."
    )
    motion_model: Literal["constant_velocity", "static"] = Field(
        "constant_velocity",
        description="ICP starts from the last frame-to-frame motion (constant velocity) or from "
        "no motion; with planar views (a wall meeting the floor) the start decides where the "
        "unconstrained directions end up.",
    )
    photometric_weight: float = Field(
        1.0,
        ge=0,
        description="Weight (per correspondence, relative to point-to-plane) of the photometric "
        "term of tracking: intensity residuals of the model's points between the frame the "
        "model was rendered for and the current frame (dense RGB-D odometry, Kerl et al. 2013). "
        "Texture holds the directions planar geometry leaves free. 0 = geometric ICP only.",
    )
    photometric_levels: int = Field(
        3, ge=1, description="The photometric term is used at this many finest ICP levels."
    )
    photometric_max_residual: float = Field(
        0.2, gt=0, le=1, description="Intensity residuals (0-1 scale) above this are outliers."
    )
    photometric_blur: float = Field(
        0.5,
        ge=0,
        description="At source stride s both images are smoothed by a Gaussian of this x s "
        "pixels (a blurred pyramid: coarse levels see coarse texture).",
    )
    photometric_mask_edges: bool = Field(
        True,
        description="Leave out of the photometric term the model points within two blur sigmas "
        "of a depth discontinuity (`normal_max_rel_jump`) or hole of the render: colour there "
        "mixes foreground and background.",
    )
    photometric_below_eig: float | None = Field(
        1e-2,
        gt=0,
        description="The photometric term is weighted by max(0, 1 - e / this), e = smallest "
        "eigenvalue of the point-to-plane J^T J / n at that iteration: it comes in only where "
        "the geometry is weakly constrained (a wall, a floor edge). None = always at full weight.",
    )
    normal_max_rel_jump: float = Field(
        0.05, gt=0, description="Depth jump (fraction of depth) that breaks a normal."
    )
    pose_source: Literal["track", "ground_truth"] = Field(
        "track", description="Track by ICP, or use the source's ground-truth poses."
    )
    min_valid_pixels: int = Field(500, ge=6, description="Fewer valid depth pixels = failure.")
    min_inlier_fraction: float = Field(
        0.25, ge=0, le=1, description="Fewer ICP inliers (fraction of valid pixels) = failure."
    )
    max_inlier_rmse: float = Field(0.02, gt=0, description="Larger ICP RMSE = failure.")
    max_translation_jump: float = Field(0.2, gt=0, description="Larger motion per frame = failure.")
    max_rotation_jump_deg: float = Field(20.0, gt=0, description="Larger rotation = failure.")
    min_hessian_eig: float = Field(
        1e-4, ge=0, description="Smaller min eigenvalue of J^T J / n = degenerate = failure."
    )
    relocalisation: bool = Field(
        True,
        description="After `lost_after` rejected frames in a row tracking is lost: the map is "
        "kept, nothing is fused, and each frame is re-localised against the keyframe store.",
    )
    lost_after: int = Field(3, ge=1, description="Rejected frames in a row that mean 'lost'.")
    max_keyframes: int = Field(
        600, ge=1, description="Keyframe store capacity (2536 bytes of code + pose per keyframe)."
    )
    keyframe_min_translation: float = Field(
        0.10, gt=0, description="A fused frame becomes a keyframe when every stored keyframe is "
        "farther than this (m) or `keyframe_min_rotation_deg` away.",
    )
    keyframe_min_rotation_deg: float = Field(10.0, gt=0, description="See above (degrees).")
    reloc_candidates: int = Field(
        4, ge=1, description="Most similar keyframes tried per lost frame (plus the last pose)."
    )
    reloc_icp_max_dist: tuple[float, ...] = Field(
        (0.30, 0.15, 0.06, 0.03), description="Association distance per relocalisation ICP level."
    )
    reloc_icp_iterations: tuple[int, ...] = Field(
        (10, 10, 6, 4), description="Iterations per relocalisation ICP level."
    )
    reloc_icp_strides: tuple[int, ...] = Field(
        (8, 8, 4, 2), description="Source subsampling per relocalisation ICP level."
    )
    reloc_min_inlier_fraction: float = Field(
        0.6, ge=0, le=1, description="A relocalisation is accepted only above this inlier "
        "fraction (at 3 cm) and below `reloc_max_rmse`; fusion resumes one tracked frame later.",
    )
    reloc_max_rmse: float = Field(0.012, gt=0, description="See above (metres).")
    reloc_min_hessian_eig: float = Field(
        5e-3, ge=0, description="Relocalisation and its verification need a well-constrained "
        "ICP (min eigenvalue of J^T J / n): a view sliding along a wall waits for a better one.",
    )
    reloc_verify_translation: float = Field(
        0.02, gt=0, description="After a relocalisation, frames are tracked but not fused until "
        "one's ICP moves the motion-model prediction by less than this (m) and "
        "`reloc_verify_rotation_deg`, with a well-constrained ICP: the pose is verified.",
    )
    reloc_verify_rotation_deg: float = Field(3.0, gt=0, description="See above (degrees).")
    reloc_global: bool = Field(
        False,
        description="When no keyframe (nor the last pose) re-localises a frame, register it "
        "against the whole map (FPFH matches, seeded RANSAC; inseg_log.algorithms.slam_global) "
        "and refine that guess by the same ICP: for a camera carried away from every keyframe. "
        "Off by default: in symmetric synthetic rooms it found 180-degree-wrong poses that "
        "matched as well as right ones do on real frames (docs/results.md, session 10).",
    )
    reloc_global_every: int = Field(
        4, ge=1, description="While lost, the registration runs on every n-th frame (by the "
        "frame count) only: ~0.3-0.5 s each on two cores, growing with the map.",
    )
    reloc_global_voxel: float = Field(
        0.03, gt=0, description="Grid (m) of the points described by FPFH for the registration."
    )
    reloc_global_hypotheses: int = Field(
        2000, ge=10, description="RANSAC hypotheses (three matches each) per registration."
    )
    reloc_global_min_coverage: float = Field(
        0.3, gt=0, le=1, description="A view only partly mapped is accepted when at least this "
        "fraction of its pixels sees the map and `reloc_global_min_overlap_fitness` of those "
        "match it (with `reloc_max_rmse` and `reloc_min_hessian_eig` as for any candidate).",
    )
    reloc_global_min_overlap_fitness: float = Field(
        0.6, gt=0, le=1, description="See above: the inlier fraction among the pixels that "
        "see the map. 0.6 is above every wrong candidate measured (<= 0.555, training rooms) "
        "and below the right ones on the 7-Scenes sample (>= 0.61).",
    )

    @model_validator(mode="after")
    def _check(self) -> SlamConfig:
        n = len(self.icp_strides)
        if n == 0 or len(self.icp_iterations) != n or len(self.icp_max_dist) != n:
            raise ValueError("icp_strides, icp_iterations, icp_max_dist need equal, >0 lengths")
        m = len(self.reloc_icp_max_dist)
        if m == 0 or len(self.reloc_icp_iterations) != m or len(self.reloc_icp_strides) != m:
            raise ValueError("reloc_icp_* need equal, >0 lengths")
        if self.depth_max <= self.depth_min:
            raise ValueError("depth_max must exceed depth_min")
        return self


@dataclass
class SlamResult:
    """One frame's SLAM output.

    Attributes:
        pose: (4, 4) float64 camera-to-world.
        tracking_ok: False when tracking was rejected (frame not fused, pose kept).
        reason: "" when ok, else why tracking was rejected; "ground_truth" for GT poses.
        fitness: ICP inlier fraction of valid pixels (nan when not tracked).
        inlier_rmse: point-to-plane RMSE of inliers in metres (nan when not tracked).
        vertex_map: (H, W, 3) float32 measured points, camera frame, metres.
        normal_map: (H, W, 3) float32 measured unit normals, camera frame, towards the camera.
        valid: (H, W) bool where vertex_map/normal_map are defined.
        map_size: number of voxels with weight > 0.
        model: the map ray-cast at ``pose`` after fusion, at 1/``render_stride`` resolution.
        render_stride: model pixel (j, i) corresponds to frame pixel (stride*j, stride*i).
        state: "tracking" (tracked or initialised; fused when ``tracking_ok``), "lost" (tracking
            lost: not fused, pose kept) or "relocalised" (pose found again against a stored
            keyframe this frame; not fused until the next frame tracks); "ground_truth".
        keyframe: id of the keyframe a relocalisation used (-1: none, or the last pose).
        keyframes: keyframes stored after this frame.
    """

    pose: np.ndarray
    tracking_ok: bool
    reason: str
    fitness: float
    inlier_rmse: float
    vertex_map: np.ndarray
    normal_map: np.ndarray
    valid: np.ndarray
    map_size: int
    model: ModelRender
    render_stride: int
    state: str = "tracking"
    keyframe: int = -1
    keyframes: int = 0


_STATES = ("tracking", "lost", "relocalised", "ground_truth")


def _rotation_angle_deg(rot: np.ndarray) -> float:
    c = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def render_intrinsics(k: np.ndarray, stride: int) -> np.ndarray:
    """Camera matrix (3, 3) for pixels (j, i) sampling frame pixels (stride*j, stride*i)."""
    out = np.array(k, np.float64)
    out[0, 0] /= stride
    out[1, 1] /= stride
    out[0, 2] /= stride
    out[1, 2] /= stride
    return out


class DenseSlam:
    """Frame-to-model dense SLAM over a TSDF (see module docstring)."""

    def __init__(self, config: SlamConfig | None = None) -> None:
        self.config = config or SlamConfig()
        self._device = o3c.Device("CPU:0")
        self.map = TsdfMap(self.config.voxel_size, self.config.block_count, self._device)
        self._pose: np.ndarray | None = None
        self._velocity = np.eye(4)  # last tracked motion: current camera -> previous camera
        self._frames = 0  # frames processed
        self._fused = 0  # frames fused
        self._model: ModelRender | None = None  # render at self._pose
        self._blocks = np.zeros((0, 3), np.int32)  # blocks of the last fused frame
        self._k = np.eye(3)  # camera matrix and (width, height) of the last frame
        self._size = (0, 0)
        self.keyframes = KeyframeStore(
            self.config.max_keyframes, self.config.keyframe_min_translation,
            self.config.keyframe_min_rotation_deg,
        )  # fmt: skip
        self._state = "tracking"  # tracking | lost | relocalised
        self._fails = 0  # rejected frames in a row
        #: Derived: FPFH descriptors of the map for the global relocalisation, computed on the
        #: first attempt and dropped whenever the map changes (a frame fused, a restore).
        self._map_features: PointFeatures | None = None
        # Of the last tracking ICP (per frame, not state): min eigenvalue, and how far (m, deg)
        # the ICP moved the motion model's prediction.
        self._last_min_eig = 0.0
        self._last_correction = (0.0, 0.0)
        # Intensity (H, W) of the frame at whose pose self._model was ray-cast: the reference of
        # the photometric term (None = no such frame).
        self._ref_intensity: np.ndarray | None = None
        # Intensity of the frame being stepped (None outside step or when the term is off).
        self._photo: np.ndarray | None = None

    # -- main step ---------------------------------------------------------------------------
    def step(
        self,
        color: np.ndarray,
        depth: np.ndarray,
        intrinsics: Intrinsics,
        gt_pose: np.ndarray | None = None,
    ) -> SlamResult:
        """Track and fuse one RGB-D frame.

        Args:
            color: (H, W, 3) uint8 RGB (the photometric term of tracking, keyframe codes).
            depth: (H, W) float32 metres, 0 = missing.
            intrinsics: camera intrinsics with width W and height H.
            gt_pose: (4, 4) camera-to-world ground truth, used for frame 0 and when
                ``pose_source == "ground_truth"`` (then required).
        """
        cfg = self.config
        h, w = depth.shape[:2] if depth.ndim == 2 else (-1, -1)
        if depth.ndim != 2 or depth.dtype != np.float32:
            raise ValueError(f"depth must be (H, W) float32, got {depth.shape} {depth.dtype}")
        if color.shape != (h, w, 3) or color.dtype != np.uint8:
            raise ValueError(f"color must be ({h}, {w}, 3) uint8, got {color.shape} {color.dtype}")
        if (intrinsics.width, intrinsics.height) != (w, h):
            raise ValueError(
                f"intrinsics are {intrinsics.width}x{intrinsics.height}, frame {w}x{h}"
            )
        if gt_pose is not None:
            gt_pose = np.asarray(gt_pose, np.float64)
            if gt_pose.shape != (4, 4) or not np.all(np.isfinite(gt_pose)):
                raise ValueError("gt_pose must be a finite (4, 4) matrix")
        if cfg.pose_source == "ground_truth" and gt_pose is None:
            raise ValueError("pose_source='ground_truth' needs gt_pose for every frame")
        if not np.all(np.isfinite(depth)):
            raise ValueError("depth contains non-finite values")

        if cfg.depth_scale != 1.0:
            depth = depth * np.float32(cfg.depth_scale)
        depth = np.where((depth >= cfg.depth_min) & (depth <= cfg.depth_max), depth, 0)
        depth = depth.astype(np.float32)
        k = intrinsics.matrix()
        vertex, normal, valid = vertex_normal_maps(depth, k, cfg.normal_max_rel_jump)
        n_valid = int(valid.sum())
        self._photo = intensity(color) if cfg.photometric_weight > 0 else None

        fitness, rmse = float("nan"), float("nan")
        ok, reason, keyframe = True, "", -1
        relocalised = False
        if cfg.pose_source == "ground_truth":
            pose, reason = gt_pose, "ground_truth"
        elif self._fused == 0:  # nothing mapped yet: (re)initialise
            pose = gt_pose if gt_pose is not None else np.eye(4)
            if self._pose is not None and gt_pose is None:
                pose = self._pose
        elif self._state == "lost":
            pose, relocalised, reason, fitness, rmse, keyframe = self._relocalise(
                color, depth, vertex, normal, valid, n_valid, k
            )
            ok = False  # a relocalised frame is not fused: the next tracked frame verifies it
        else:
            pose, ok, reason, fitness, rmse = self._track(vertex, normal, valid, n_valid, k)
            if ok and self._state == "relocalised":
                jump_t, jump_r = self._last_correction
                if (
                    jump_t > cfg.reloc_verify_translation
                    or jump_r > cfg.reloc_verify_rotation_deg
                    or self._last_min_eig < cfg.reloc_min_hessian_eig
                ):
                    ok, relocalised = False, True  # still settling: track on, do not fuse yet
                    reason = f"relocalised, verifying (ICP moved {jump_t:.3f} m, {jump_r:.1f} deg)"
        if ok and n_valid < cfg.min_valid_pixels:
            ok, reason = False, f"too few valid depth pixels ({n_valid})"
        self._frames += 1
        self._k, self._size = k, (w, h)
        if cfg.pose_source == "ground_truth":
            state = "ground_truth"
        elif relocalised:
            state = "relocalised"
        elif ok:
            state, self._fails = "tracking", 0
        else:
            self._fails += 1
            lost = self._state in ("lost", "relocalised") or self._fails >= cfg.lost_after
            state = "lost" if (cfg.relocalisation and lost and self._fused > 0) else "tracking"
        prev_state, self._state = self._state, state
        if ok:
            self._fuse_and_render(depth, pose, k, w, h)
            if state == "tracking" and self.keyframes.wants(self._pose):
                self.keyframes.add(frame_code(color, depth), self._pose, self._frames - 1)
        elif relocalised:
            if prev_state == "lost":  # found from a keyframe: no motion model yet
                self._velocity = np.eye(4)
            self._pose = np.array(pose, np.float64)
            self._blocks = self._view_blocks(depth, k, self._pose)
            self._model = self._render(w, h, k)
            self._set_reference()
        elif self._model is None:
            self._pose = np.array(pose, np.float64)
            self._model = self._empty_render(w, h)
            self._ref_intensity = None
        self._photo = None
        assert self._model is not None and self._pose is not None
        return SlamResult(
            pose=self._pose.copy(),
            tracking_ok=ok,
            reason=reason,
            fitness=fitness,
            inlier_rmse=rmse,
            vertex_map=vertex,
            normal_map=normal,
            valid=valid,
            map_size=self.map.n_observed,
            model=self._model,
            render_stride=cfg.render_stride,
            state=state,
            keyframe=keyframe,
            keyframes=len(self.keyframes),
        )

    def _empty_render(self, w: int, h: int) -> ModelRender:
        s = self.config.render_stride
        hh, ww = -(-h // s), -(-w // s)
        return ModelRender(
            depth=np.zeros((hh, ww), np.float32),
            vertex=np.zeros((hh, ww, 3), np.float32),
            normal=np.zeros((hh, ww, 3), np.float32),
            element_index=np.full((hh, ww), -1, np.int64),
        )

    def _set_reference(self) -> None:
        """The current frame becomes the photometric reference of the render just made."""
        if self._photo is None or self._model is None:
            self._ref_intensity = None
            return
        self._ref_intensity = self._photo

    def _photometric_term(self, k: np.ndarray) -> PhotometricTerm | None:
        cfg = self.config
        model, ref = self._model, self._ref_intensity
        if self._photo is None or model is None or ref is None or ref.shape != self._photo.shape:
            return None
        return PhotometricTerm(
            model.vertex, ref, self._photo, k, cfg.photometric_weight, cfg.photometric_levels,
            cfg.photometric_max_residual, cfg.render_stride,
            below_eig=cfg.photometric_below_eig, blur=cfg.photometric_blur,
            max_rel_jump=cfg.normal_max_rel_jump if cfg.photometric_mask_edges else None,
        )  # fmt: skip

    def _track(
        self, vertex: np.ndarray, normal: np.ndarray, valid: np.ndarray, n_valid: int, k: np.ndarray
    ) -> tuple[np.ndarray, bool, str, float, float]:
        cfg = self.config
        assert self._pose is not None and self._model is not None
        prev = self._pose
        if n_valid < cfg.min_valid_pixels:
            return prev, False, f"too few valid depth pixels ({n_valid})", 0.0, float("inf")
        if not np.any(self._model.depth > 0):
            return prev, False, "empty model render", 0.0, float("inf")
        init = self._velocity if cfg.motion_model == "constant_velocity" else np.eye(4)
        rel, n_in, n_src, rmse, min_eig = icp_point_to_plane(
            vertex, normal, valid, self._model.vertex, self._model.normal,
            render_intrinsics(k, cfg.render_stride), init, cfg.icp_strides,
            cfg.icp_iterations, cfg.icp_max_dist, cfg.icp_min_cos, cfg.icp_min_step,
            cfg.icp_damping, self._photometric_term(k),
        )  # fmt: skip
        fitness = n_in / max(n_src, 1)
        self._last_min_eig = min_eig
        self._last_correction = pose_distance(init, rel)
        jump_t = float(np.linalg.norm(rel[:3, 3]))
        jump_r = _rotation_angle_deg(rel[:3, :3])
        reason = ""
        if fitness < cfg.min_inlier_fraction:
            reason = f"inlier fraction {fitness:.3f} < {cfg.min_inlier_fraction}"
        elif rmse > cfg.max_inlier_rmse:
            reason = f"inlier rmse {rmse:.4f} m > {cfg.max_inlier_rmse}"
        elif min_eig < cfg.min_hessian_eig:
            reason = f"degenerate geometry (min eigenvalue {min_eig:.2e})"
        elif jump_t > cfg.max_translation_jump:
            reason = f"translation jump {jump_t:.3f} m"
        elif jump_r > cfg.max_rotation_jump_deg:
            reason = f"rotation jump {jump_r:.1f} deg"
        if reason:
            self._velocity = np.eye(4)
            return prev, False, reason, fitness, rmse
        self._velocity = rel
        return prev @ rel, True, "", fitness, rmse

    def _view_blocks(self, depth: np.ndarray, k: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Allocated map blocks (N, 3) int32, canonical order, touched by ``depth`` at ``pose``."""
        cfg = self.config
        ext = o3c.Tensor(np.linalg.inv(pose), o3c.float64)
        blocks = self.map.frustum_blocks(
            depth, o3c.Tensor(k, o3c.float64), ext, cfg.depth_max, cfg.trunc_voxels
        )
        if blocks.shape[0] == 0:
            return np.zeros((0, 3), np.int32)
        _, found = self.map.grid.hashmap().find(blocks)
        keys = blocks.numpy()[found.numpy()]
        return np.ascontiguousarray(keys[np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))])

    def _relocalise(
        self, color: np.ndarray, depth: np.ndarray, vertex: np.ndarray, normal: np.ndarray,
        valid: np.ndarray, n_valid: int, k: np.ndarray,
    ) -> tuple[np.ndarray, bool, str, float, float, int]:  # fmt: skip
        """Try the most similar keyframes (and the last pose): ICP against the map rendered at
        each; accept the best one passing the strict checks. Returns (pose, found, reason,
        fitness, rmse, keyframe id)."""
        cfg = self.config
        assert self._pose is not None
        prev = self._pose
        if n_valid < cfg.min_valid_pixels:
            return prev, False, f"lost: too few valid depth pixels ({n_valid})", 0.0, 0.0, -1
        ids, _ = self.keyframes.nearest(frame_code(color, depth), cfg.reloc_candidates)
        candidates = [(int(i), self.keyframes.poses[i]) for i in ids] + [(-1, prev)]
        best: tuple[float, float, int, np.ndarray] | None = None
        for kf, start in candidates:
            pose, fitness, rmse, min_eig, _ = self._refine(start, depth, vertex, normal, valid, k)
            if (
                fitness >= cfg.reloc_min_inlier_fraction
                and rmse <= cfg.reloc_max_rmse
                and min_eig >= cfg.reloc_min_hessian_eig
                and (best is None or fitness > best[0])
            ):
                best = (fitness, rmse, kf, pose)
        if best is not None:
            fitness, rmse, kf, pose = best
            return pose, True, f"relocalised (keyframe {kf})", fitness, rmse, kf
        if cfg.reloc_global and self._frames % cfg.reloc_global_every == 0:
            found = self._relocalise_globally(depth, vertex, normal, valid, k)
            if found is not None:
                pose, fitness, rmse = found
                return pose, True, "relocalised (global registration)", fitness, rmse, -1
        return prev, False, "lost: no keyframe verified", float("nan"), float("nan"), -1

    def _refine(
        self, start: np.ndarray, depth: np.ndarray, vertex: np.ndarray, normal: np.ndarray,
        valid: np.ndarray, k: np.ndarray,
    ) -> tuple[np.ndarray, float, float, float, float]:  # fmt: skip
        """Relocalisation ICP from ``start``: against the map rendered at ``start``, then again
        (finest levels) against the map rendered at the pose found, which shows what the frame
        sees. Returns (pose, inlier fraction (-1: nothing rendered), rmse, min eigenvalue,
        coverage: the fraction of the frame's valid pixels at which the last render sees the
        map)."""
        cfg = self.config
        h, w = depth.shape
        s = cfg.render_stride
        kr = render_intrinsics(k, s)
        pose, fitness, rmse, min_eig, coverage = start, -1.0, float("nan"), 0.0, 0.0
        for first in (True, False):
            blocks = self._view_blocks(depth, k, pose)
            model = self._render(w, h, k, blocks, pose) if len(blocks) else None
            if model is None or not np.any(model.depth > 0):
                return pose, -1.0, float("nan"), 0.0, 0.0
            lv = slice(0, None) if first else slice(-2, None)
            rel, n_in, n_src, rmse, min_eig = icp_point_to_plane(
                vertex, normal, valid, model.vertex, model.normal, kr, np.eye(4),
                cfg.reloc_icp_strides[lv], cfg.reloc_icp_iterations[lv],
                cfg.reloc_icp_max_dist[lv], cfg.icp_min_cos, cfg.icp_min_step,
                cfg.icp_damping,
            )  # fmt: skip
            fitness = n_in / max(n_src, 1)
            sees = valid[::s, ::s][: model.depth.shape[0], : model.depth.shape[1]]
            coverage = float(np.mean(model.depth[sees] > 0)) if sees.any() else 0.0
            pose = pose @ rel
        return pose, fitness, rmse, min_eig, coverage

    def _relocalise_globally(
        self, depth: np.ndarray, vertex: np.ndarray, normal: np.ndarray, valid: np.ndarray,
        k: np.ndarray,
    ) -> tuple[np.ndarray, float, float] | None:  # fmt: skip
        """The frame registered against the whole map (``slam_global``), refined by ICP and
        accepted when it matches the map as a keyframe candidate must, or, for a view only
        partly mapped, when enough of it sees the map and nearly all of that matches.
        Returns (pose, fitness, rmse) or None."""
        cfg = self.config
        voxel = cfg.reloc_global_voxel
        if self._map_features is None:
            self._map_features = map_features(self.map.grid, voxel)
        frame = frame_features(vertex, valid, voxel)
        guess = register(frame, self._map_features, 2 * voxel, cfg.reloc_global_hypotheses,
                         seed=self._frames)  # fmt: skip
        if guess is None:
            return None
        pose, fitness, rmse, min_eig, coverage = self._refine(
            guess[0], depth, vertex, normal, valid, k
        )
        matches = fitness >= cfg.reloc_min_inlier_fraction or (
            coverage >= cfg.reloc_global_min_coverage
            and fitness >= cfg.reloc_global_min_overlap_fitness * coverage
        )
        if matches and rmse <= cfg.reloc_max_rmse and min_eig >= cfg.reloc_min_hessian_eig:
            return pose, fitness, rmse
        return None

    def _fuse_and_render(self, depth: np.ndarray, pose: np.ndarray, k: np.ndarray, w: int, h: int):
        cfg = self.config
        kt = o3c.Tensor(k, o3c.float64)
        ext = o3c.Tensor(np.linalg.inv(pose), o3c.float64)
        # Open3D's integration projects voxels with floor(), i.e. treats pixel u as covering
        # [u, u + 1); shifting the principal point by half a pixel makes it round to nearest.
        k_int = k.copy()
        k_int[:2, 2] += 0.5
        kt_int = o3c.Tensor(k_int, o3c.float64)
        blocks = self.map.frustum_blocks(depth, kt, ext, cfg.depth_max, cfg.trunc_voxels)
        self.map.integrate(blocks, depth, kt_int, ext, cfg.depth_max, cfg.trunc_voxels)
        self._map_features = None  # the map changed
        self._fused += 1
        self._pose = np.array(pose, np.float64)
        keys = blocks.numpy()
        # Open3D returns the frustum blocks in a thread-dependent order: keep a canonical one.
        self._blocks = np.ascontiguousarray(keys[np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))])
        self._model = self._render(w, h, k)
        self._set_reference()

    def _render(
        self, w: int, h: int, k: np.ndarray, blocks: np.ndarray | None = None,
        pose: np.ndarray | None = None,
    ) -> ModelRender:  # fmt: skip
        cfg = self.config
        s = cfg.render_stride
        blocks = self._blocks if blocks is None else blocks
        pose = self._pose if pose is None else pose
        assert pose is not None
        if len(blocks) == 0:
            return self._empty_render(w, h)
        return self.map.render(
            o3c.Tensor(blocks), render_intrinsics(k, s),
            o3c.Tensor(np.linalg.inv(pose), o3c.float64), -(-w // s), -(-h // s),
            cfg.depth_min, cfg.depth_max, float(min(self._fused, 3)), cfg.trunc_voxels,
        )  # fmt: skip

    # -- state -------------------------------------------------------------------------------
    def snapshot(self) -> dict[str, np.ndarray]:
        """Complete state as a flat dict of numpy arrays (scalars are 0-d arrays)."""
        out = {f"map/{k}": v for k, v in self.map.snapshot().items()}
        out["has_pose"] = np.array(self._pose is not None)
        out["pose"] = np.array(self._pose if self._pose is not None else np.eye(4), np.float64)
        out["velocity"] = self._velocity.copy()
        out["frames"] = np.array(self._frames, np.int64)
        out["fused"] = np.array(self._fused, np.int64)
        out["blocks"] = self._blocks.copy()
        out["k"] = np.array(self._k, np.float64)
        out["size"] = np.array(self._size, np.int64)
        out["state"] = np.array(_STATES.index(self._state), np.int8)
        out["fails"] = np.array(self._fails, np.int64)
        out.update({f"keyframes/{k}": v for k, v in self.keyframes.snapshot().items()})
        out["has_model"] = np.array(self._model is not None)
        if self._model is not None:
            out["model/depth"] = self._model.depth.copy()
            out["model/vertex"] = self._model.vertex.copy()
            out["model/normal"] = self._model.normal.copy()
        out["has_ref_intensity"] = np.array(self._ref_intensity is not None)
        if self._ref_intensity is not None:
            out["ref_intensity"] = self._ref_intensity.copy()
        return out

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Replace the state by a :meth:`snapshot` (of an object with the same config).

        Element indices depend on the hashmap layout, which is rebuilt here, so the render's
        element indices are recomputed by ray-casting again at the stored pose; depth, vertex
        and normal maps are taken from the snapshot.
        """
        self.map.restore({k[4:]: v for k, v in state.items() if k.startswith("map/")})
        self._map_features = None
        self._pose = np.array(state["pose"], np.float64) if bool(state["has_pose"]) else None
        self._velocity = np.array(state["velocity"], np.float64)
        self._frames = int(state["frames"])
        self._fused = int(state["fused"])
        self._blocks = np.array(state["blocks"], np.int32).reshape(-1, 3)
        self._k = np.array(state["k"], np.float64)
        self._size = (int(state["size"][0]), int(state["size"][1]))
        # Snapshots written before the keyframe store existed restore with an empty one.
        self._state = _STATES[int(state["state"])] if "state" in state else "tracking"
        self._fails = int(state["fails"]) if "fails" in state else 0
        self.keyframes.restore({k[10:]: v for k, v in state.items() if k.startswith("keyframes/")})
        # Snapshots from before the photometric term restore without a reference: the next
        # frame is then tracked geometrically only.
        has_ref = "has_ref_intensity" in state and bool(state["has_ref_intensity"])
        self._ref_intensity = np.array(state["ref_intensity"], np.float32) if has_ref else None
        self._photo = None
        self._model = None
        if bool(state["has_model"]):
            depth = np.array(state["model/depth"], np.float32)
            index = np.full(depth.shape, -1, np.int64)
            if self._fused > 0:
                index = self._render(self._size[0], self._size[1], self._k).element_index
            self._model = ModelRender(
                depth=depth,
                vertex=np.array(state["model/vertex"], np.float32),
                normal=np.array(state["model/normal"], np.float32),
                element_index=index,
            )
