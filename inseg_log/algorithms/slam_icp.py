"""Depth-map geometry and projective point-to-plane ICP for frame-to-model tracking.

Implements the tracking half of KinectFusion (Newcombe et al., ISMAR 2011, sec. 3.5): the
current frame's vertices are associated to the model's ray-cast vertex/normal maps by
projection and the point-to-plane error is minimised by Gauss-Newton on SE(3). The normal
equations are accumulated serially in float64 so the result is bit-identical run to run.

An optional photometric term (:class:`PhotometricTerm`) adds, at the finest levels, the
intensity residuals of the model's points between the reference image (the frame at whose pose
the model was ray-cast) and the current image, as in dense RGB-D odometry (Steinbruecker et al.,
ICCV-W 2011; Kerl et al., ICRA 2013) and Open3D's hybrid odometry: texture constrains the
directions that planar geometry leaves free (a camera sliding along a wall).
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _vertex_normal_maps(depth, fx, fy, cx, cy, max_rel_jump):
    h, w = depth.shape
    vertex = np.zeros((h, w, 3), np.float32)
    normal = np.zeros((h, w, 3), np.float32)
    valid = np.zeros((h, w), np.bool_)
    for v in range(h):
        for u in range(w):
            z = depth[v, u]
            if z > 0.0:
                vertex[v, u, 0] = (u - cx) * z / fx
                vertex[v, u, 1] = (v - cy) * z / fy
                vertex[v, u, 2] = z
    for v in range(1, h - 1):
        for u in range(1, w - 1):
            z = depth[v, u]
            if z <= 0.0:
                continue
            zl, zr = depth[v, u - 1], depth[v, u + 1]
            zu, zd = depth[v - 1, u], depth[v + 1, u]
            if zl <= 0.0 or zr <= 0.0 or zu <= 0.0 or zd <= 0.0:
                continue
            lim = max_rel_jump * z
            if abs(zr - zl) > 2.0 * lim or abs(zd - zu) > 2.0 * lim:
                continue
            ax = vertex[v, u + 1, 0] - vertex[v, u - 1, 0]
            ay = vertex[v, u + 1, 1] - vertex[v, u - 1, 1]
            az = vertex[v, u + 1, 2] - vertex[v, u - 1, 2]
            bx = vertex[v + 1, u, 0] - vertex[v - 1, u, 0]
            by = vertex[v + 1, u, 1] - vertex[v - 1, u, 1]
            bz = vertex[v + 1, u, 2] - vertex[v - 1, u, 2]
            nx = ay * bz - az * by
            ny = az * bx - ax * bz
            nz = ax * by - ay * bx
            norm = np.sqrt(nx * nx + ny * ny + nz * nz)
            if norm <= 0.0:
                continue
            # Orient towards the camera (the normal faces the viewing ray's origin).
            if nx * vertex[v, u, 0] + ny * vertex[v, u, 1] + nz * z > 0.0:
                norm = -norm
            normal[v, u, 0] = nx / norm
            normal[v, u, 1] = ny / norm
            normal[v, u, 2] = nz / norm
            valid[v, u] = True
    return vertex, normal, valid


def vertex_normal_maps(
    depth: np.ndarray, intrinsics_matrix: np.ndarray, max_rel_jump: float = 0.05
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Back-project a depth map and estimate normals by central differences.

    Args:
        depth: (H, W) float32 depth in metres along the optical axis, 0 = missing.
        intrinsics_matrix: (3, 3) camera matrix K in pixels.
        max_rel_jump: neighbours whose depth differs by more than this fraction of the centre
            depth (per pixel step) are treated as a discontinuity: no normal there.

    Returns:
        vertex: (H, W, 3) float32 camera-frame points in metres (0 where depth is missing).
        normal: (H, W, 3) float32 unit normals in the camera frame, oriented towards the
            camera (0 where invalid).
        valid: (H, W) bool, True where both vertex and normal are defined (border excluded).
    """
    if depth.ndim != 2 or depth.dtype != np.float32:
        raise ValueError(f"depth must be (H, W) float32, got {depth.shape} {depth.dtype}")
    k = np.asarray(intrinsics_matrix, np.float64)
    return _vertex_normal_maps(depth, k[0, 0], k[1, 1], k[0, 2], k[1, 2], float(max_rel_jump))


@njit(cache=True, nogil=True)
def _normal_equations(
    src_v, src_n, src_ok, stride, rot, trans, model_v, model_n, fx, fy, cx, cy, max_dist, min_cos
):
    hm, wm = model_v.shape[0], model_v.shape[1]
    ata = np.zeros((6, 6), np.float64)
    atb = np.zeros(6, np.float64)
    n_in = 0
    sse = 0.0
    h, w = src_v.shape[0], src_v.shape[1]
    j = np.zeros(6, np.float64)
    for v in range(0, h, stride):
        for u in range(0, w, stride):
            if not src_ok[v, u]:
                continue
            sx, sy, sz = src_v[v, u, 0], src_v[v, u, 1], src_v[v, u, 2]
            px = rot[0, 0] * sx + rot[0, 1] * sy + rot[0, 2] * sz + trans[0]
            py = rot[1, 0] * sx + rot[1, 1] * sy + rot[1, 2] * sz + trans[1]
            pz = rot[2, 0] * sx + rot[2, 1] * sy + rot[2, 2] * sz + trans[2]
            if pz <= 0.0:
                continue
            mu = int(np.floor(fx * px / pz + cx + 0.5))
            mv = int(np.floor(fy * py / pz + cy + 0.5))
            if mu < 0 or mv < 0 or mu >= wm or mv >= hm:
                continue
            mz = model_v[mv, mu, 2]
            if mz <= 0.0:
                continue
            nx, ny, nz = model_n[mv, mu, 0], model_n[mv, mu, 1], model_n[mv, mu, 2]
            dx = px - model_v[mv, mu, 0]
            dy = py - model_v[mv, mu, 1]
            dz = pz - mz
            if dx * dx + dy * dy + dz * dz > max_dist * max_dist:
                continue
            snx = (
                rot[0, 0] * src_n[v, u, 0] + rot[0, 1] * src_n[v, u, 1] + rot[0, 2] * src_n[v, u, 2]
            )
            sny = (
                rot[1, 0] * src_n[v, u, 0] + rot[1, 1] * src_n[v, u, 1] + rot[1, 2] * src_n[v, u, 2]
            )
            snz = (
                rot[2, 0] * src_n[v, u, 0] + rot[2, 1] * src_n[v, u, 1] + rot[2, 2] * src_n[v, u, 2]
            )
            if snx * nx + sny * ny + snz * nz < min_cos:
                continue
            r = nx * dx + ny * dy + nz * dz
            j[0] = py * nz - pz * ny
            j[1] = pz * nx - px * nz
            j[2] = px * ny - py * nx
            j[3] = nx
            j[4] = ny
            j[5] = nz
            for a in range(6):
                atb[a] -= j[a] * r
                for b in range(a, 6):
                    ata[a, b] += j[a] * j[b]
            n_in += 1
            sse += r * r
    for a in range(6):
        for b in range(a):
            ata[a, b] = ata[b, a]
    return ata, atb, n_in, sse


@njit(cache=True, nogil=True)
def _photometric_equations(
    ref_v, ref_i, stride, rot, trans, image, grad_x, grad_y, fx, fy, cx, cy, max_residual
):
    # ref_v: reference points in the target camera; (rot, trans) maps source -> target, so a
    # reference point p is q = rot^T (p - trans) in the source (current) camera. Residual
    # I_cur(pi(q)) - I_ref, bilinear; twist = left perturbation of the source -> target map.
    h, w = image.shape
    ata = np.zeros((6, 6), np.float64)
    atb = np.zeros(6, np.float64)
    j = np.zeros(6, np.float64)
    n = 0
    for v in range(0, ref_v.shape[0], stride):
        for u in range(0, ref_v.shape[1], stride):
            pz = ref_v[v, u, 2]
            if pz <= 0.0:
                continue
            px, py = ref_v[v, u, 0], ref_v[v, u, 1]
            dx, dy, dz = px - trans[0], py - trans[1], pz - trans[2]
            qx = rot[0, 0] * dx + rot[1, 0] * dy + rot[2, 0] * dz
            qy = rot[0, 1] * dx + rot[1, 1] * dy + rot[2, 1] * dz
            qz = rot[0, 2] * dx + rot[1, 2] * dy + rot[2, 2] * dz
            if qz <= 0.0:
                continue
            x = fx * qx / qz + cx
            y = fy * qy / qz + cy
            if not (0.0 <= x < w - 1.0 and 0.0 <= y < h - 1.0):
                continue
            x0, y0 = int(x), int(y)
            ax, ay = x - x0, y - y0
            w00, w10 = (1.0 - ax) * (1.0 - ay), ax * (1.0 - ay)
            w01, w11 = (1.0 - ax) * ay, ax * ay
            ic = (
                w00 * image[y0, x0] + w10 * image[y0, x0 + 1]
                + w01 * image[y0 + 1, x0] + w11 * image[y0 + 1, x0 + 1]
            )  # fmt: skip
            r = ic - ref_i[v, u]
            if abs(r) > max_residual:
                continue
            gx = (
                w00 * grad_x[y0, x0] + w10 * grad_x[y0, x0 + 1]
                + w01 * grad_x[y0 + 1, x0] + w11 * grad_x[y0 + 1, x0 + 1]
            )  # fmt: skip
            gy = (
                w00 * grad_y[y0, x0] + w10 * grad_y[y0, x0 + 1]
                + w01 * grad_y[y0 + 1, x0] + w11 * grad_y[y0 + 1, x0 + 1]
            )  # fmt: skip
            iz = 1.0 / qz
            jq0 = gx * fx * iz  # d r / d q
            jq1 = gy * fy * iz
            jq2 = -(gx * fx * qx + gy * fy * qy) * iz * iz
            # dq/dxi = rot^T [p^ | -I]; with a = rot jq: dr/domega = a x p, dr/dupsilon = -a.
            a0 = rot[0, 0] * jq0 + rot[0, 1] * jq1 + rot[0, 2] * jq2
            a1 = rot[1, 0] * jq0 + rot[1, 1] * jq1 + rot[1, 2] * jq2
            a2 = rot[2, 0] * jq0 + rot[2, 1] * jq1 + rot[2, 2] * jq2
            j[0] = a1 * pz - a2 * py
            j[1] = a2 * px - a0 * pz
            j[2] = a0 * py - a1 * px
            j[3] = -a0
            j[4] = -a1
            j[5] = -a2
            for a in range(6):
                atb[a] -= j[a] * r
                for b in range(a, 6):
                    ata[a, b] += j[a] * j[b]
            n += 1
    for a in range(6):
        for b in range(a):
            ata[a, b] = ata[b, a]
    return ata, atb, n


def intensity(color: np.ndarray) -> np.ndarray:
    """(H, W) float32 intensity in [0, 1]: Rec. 601 luma of an (H, W, 3) uint8 RGB image."""
    gray = (color.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0
    return np.ascontiguousarray(gray, np.float32)


def intensity_gradients(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x and y gradients (H, W) float32 per pixel of an intensity image (3x3 Sobel / 8)."""
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / np.float32(8.0)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / np.float32(8.0)
    return gx, gy


def blurred(gray: np.ndarray, sigma: float) -> np.ndarray:
    """``gray`` smoothed by a Gaussian of ``sigma`` pixels (returned as is for sigma 0)."""
    if sigma <= 0:
        return gray
    return cv2.GaussianBlur(gray, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)


def smooth_surface_mask(depth: np.ndarray, max_rel_jump: float, radius: int = 0) -> np.ndarray:
    """(h, w) bool: pixels farther than ``radius`` pixels from any hole or depth discontinuity.

    A discontinuity is a pair of 8-neighbours whose depths differ by more than ``max_rel_jump``
    x depth; image borders count as holes. Next to an occlusion boundary a pixel's (blurred)
    colour mixes foreground and background, which move differently: no photometric constancy.
    """
    h, w = depth.shape
    ok = np.zeros((h, w), np.uint8)
    if h < 3 or w < 3:
        return ok.astype(bool)
    c = depth[1:-1, 1:-1]
    inner = c > 0
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv or du:
                nb = depth[1 + dv : h - 1 + dv, 1 + du : w - 1 + du]
                inner &= (nb > 0) & (np.abs(nb - c) <= max_rel_jump * c)
    ok[1:-1, 1:-1] = inner
    if radius > 0:
        size = 2 * radius + 1
        ok = cv2.erode(ok, np.ones((size, size), np.uint8), borderValue=0)
    return ok.astype(bool)


class PhotometricTerm:
    """The photometric term of :func:`icp_point_to_plane`.

    Coarse to fine like the geometric levels: at source stride ``s`` both images are smoothed
    by a Gaussian of ``blur * s`` pixels (a blurred image pyramid at full resolution: the
    linearisation of the intensity only holds within about a texture period), built lazily the
    first time a level needs it. Reference points within two sigmas of a hole or a depth
    discontinuity of the reference view (:func:`smooth_surface_mask`) are left out.

    Args:
        ref_vertex: (h, w, 3) float32 reference points in the target (model) camera, 0 = none
            (the model render's vertex map); reference pixel (j, i) is image pixel
            (``ref_step`` * j, ``ref_step`` * i).
        ref_image: (H, W) float32 intensity in [0, 1] of the reference frame (the frame at
            whose pose the model was ray-cast).
        image: (H, W) float32 current intensity in [0, 1] (:func:`intensity`).
        intrinsics: (3, 3) camera matrix of both images.
        weight: weight per correspondence relative to the point-to-plane term: the
            photometric normal equations are scaled by ``weight * n_geometric / n_photometric``.
        levels: applied at the last (finest) ``levels`` ICP levels.
        max_residual: intensity residuals larger than this are outliers (occlusion, specular).
        ref_step: image pixels per reference pixel; at source stride ``s`` every
            ``max(s // ref_step, 1)``-th reference pixel is used.
        min_count: fewer photometric correspondences than this = the term is left out.
        below_eig: ``None``, or the term's weight is scaled by ``max(0, 1 - e / below_eig)``
            where ``e`` is the smallest eigenvalue of the point-to-plane normal matrix / inliers
            at that iteration: texture then only steps in where geometry is weakly constrained.
        blur: Gaussian sigma per unit of source stride (0 = no smoothing).
        max_rel_jump: depth jump (fraction of depth) between neighbouring reference pixels
            that marks an occlusion boundary (``None`` = no masking).
    """

    def __init__(
        self, ref_vertex: np.ndarray, ref_image: np.ndarray, image: np.ndarray,
        intrinsics: np.ndarray, weight: float, levels: int = 1, max_residual: float = 0.2,
        ref_step: int = 1, min_count: int = 100, below_eig: float | None = None,
        blur: float = 0.0, max_rel_jump: float | None = None,
    ) -> None:  # fmt: skip
        self.ref_vertex, self.ref_image, self.image = ref_vertex, ref_image, image
        self.intrinsics = np.asarray(intrinsics, np.float64)
        self.weight, self.levels, self.max_residual = float(weight), int(levels), max_residual
        self.ref_step, self.min_count, self.below_eig = int(ref_step), min_count, below_eig
        self.blur, self.max_rel_jump = float(blur), max_rel_jump
        self._pyramid: dict[int, tuple[np.ndarray, ...]] = {}

    def replace(self, **changes: object) -> PhotometricTerm:
        """A copy with some constructor arguments changed."""
        args = {k: getattr(self, k) for k in (
            "ref_vertex", "ref_image", "image", "intrinsics", "weight", "levels",
            "max_residual", "ref_step", "min_count", "below_eig", "blur", "max_rel_jump",
        )}  # fmt: skip
        args.update(changes)
        return PhotometricTerm(**args)  # type: ignore[arg-type]

    def gate(self, ata: np.ndarray, n_in: int) -> float:
        """Weight factor in [0, 1] of the term for point-to-plane normal matrix ``ata``."""
        if self.below_eig is None:
            return 1.0
        min_eig = float(np.linalg.eigvalsh(ata)[0]) / max(n_in, 1)
        return max(0.0, 1.0 - min_eig / self.below_eig)

    def level(self, stride: int) -> tuple[np.ndarray, ...]:
        """(reference points (h, w, 3), their intensities (h, w), image, grad x, grad y) for
        source stride ``stride``."""
        if stride not in self._pyramid:
            sigma = self.blur * stride
            img = blurred(self.image, sigma)
            ref = blurred(self.ref_image, sigma)[:: self.ref_step, :: self.ref_step]
            h, w = self.ref_vertex.shape[:2]
            vertex = self.ref_vertex
            if self.max_rel_jump is not None:
                radius = int(np.ceil(2.0 * sigma / self.ref_step))
                keep = smooth_surface_mask(vertex[..., 2], self.max_rel_jump, radius)
                vertex = np.where(keep[..., None], vertex, np.float32(0))
            self._pyramid[stride] = (vertex, np.ascontiguousarray(ref[:h, :w]), img,
                                     *intensity_gradients(img))  # fmt: skip
        return self._pyramid[stride]

    def equations(self, stride: int, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Normal equations (6, 6), (6,) and correspondence count at source->target ``t``."""
        k = self.intrinsics
        vertex, ref, img, gx, gy = self.level(stride)
        return _photometric_equations(
            vertex, ref, max(stride // self.ref_step, 1), t[:3, :3].copy(),
            t[:3, 3].copy(), img, gx, gy, k[0, 0], k[1, 1], k[0, 2], k[1, 2],
            float(self.max_residual),
        )  # fmt: skip


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential map of a twist ``xi = (omega, upsilon)`` (6,) float64 to a (4, 4) transform."""
    omega, ups = xi[:3], xi[3:]
    theta = float(np.linalg.norm(omega))
    wx = np.array(
        [[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]]
    )
    if theta < 1e-12:
        rot = np.eye(3) + wx
        vmat = np.eye(3) + 0.5 * wx
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta**2
        c = (1.0 - a) / theta**2
        rot = np.eye(3) + a * wx + b * (wx @ wx)
        vmat = np.eye(3) + b * wx + c * (wx @ wx)
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = vmat @ ups
    return out


def icp_point_to_plane(
    src_vertex: np.ndarray,
    src_normal: np.ndarray,
    src_valid: np.ndarray,
    model_vertex: np.ndarray,
    model_normal: np.ndarray,
    model_intrinsics: np.ndarray,
    init: np.ndarray,
    strides: tuple[int, ...],
    iterations: tuple[int, ...],
    max_dist: tuple[float, ...],
    min_cos: float,
    min_step: float = 1e-6,
    damping: float = 0.0,
    photometric: PhotometricTerm | None = None,
) -> tuple[np.ndarray, int, int, float, float]:
    """Coarse-to-fine projective point-to-plane ICP (KinectFusion, Newcombe 2011, eq. 16-17).

    Args:
        src_vertex, src_normal: (H, W, 3) float32 current-frame points/normals, camera frame.
        src_valid: (H, W) bool mask of usable source pixels.
        model_vertex, model_normal: (h, w, 3) float32 model maps ray-cast in the model camera
            frame (0 where empty), projected with ``model_intrinsics`` (3, 3).
        init: (4, 4) float64 initial source-camera -> model-camera transform.
        strides, iterations, max_dist: per level (coarse first) pixel subsampling of the
            source, Gauss-Newton iterations and association distance in metres.
        min_cos: minimum cosine between associated normals.
        min_step: a level stops early once the update's norm (rad and m mixed) is below this.
        damping: Levenberg-Marquardt damping, as a multiple of the inlier count added to the
            normal matrix's diagonal: directions the geometry does not constrain (a camera
            sliding along a wall-floor edge) stay at ``init`` instead of drifting with noise.
        photometric: optional intensity term added at the finest levels (``None`` = geometric
            only, bit-identical to before the term existed).

    Returns:
        (transform (4, 4) float64, n_inliers at the final level, n_source at the final level,
        inlier RMSE in metres, smallest eigenvalue of the final normal matrix / n_inliers).
    """
    if not (len(strides) == len(iterations) == len(max_dist)):
        raise ValueError("strides, iterations and max_dist must have one entry per level")
    k = np.asarray(model_intrinsics, np.float64)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    t = np.array(init, np.float64)
    n_in, sse, ata = 0, 0.0, np.zeros((6, 6))
    n_levels = len(strides)
    for level, (stride, iters, dist) in enumerate(zip(strides, iterations, max_dist, strict=True)):
        photo = photometric if photometric and level >= n_levels - photometric.levels else None
        for _ in range(iters):
            ata, atb, n_in, sse = _normal_equations(
                src_vertex, src_normal, src_valid, stride, t[:3, :3].copy(), t[:3, 3].copy(),
                model_vertex, model_normal, fx, fy, cx, cy, dist, min_cos,
            )  # fmt: skip
            if n_in < 6:
                break
            gate = photo.gate(ata, n_in) if photo is not None and photo.weight > 0 else 0.0
            if photo is not None and gate > 0:
                p_ata, p_atb, p_n = photo.equations(stride, t)
                if p_n >= photo.min_count:
                    scale = gate * photo.weight * n_in / p_n
                    ata = ata + scale * p_ata
                    atb = atb + scale * p_atb
            try:
                xi = np.linalg.solve(ata + damping * n_in * np.eye(6), atb)
            except np.linalg.LinAlgError:
                break
            t = se3_exp(xi) @ t
            if float(np.linalg.norm(xi)) < min_step:
                break
    # Final statistics at the finest level with the final transform.
    stride, dist = strides[-1], max_dist[-1]
    ata, _, n_in, sse = _normal_equations(
        src_vertex, src_normal, src_valid, stride, t[:3, :3].copy(), t[:3, 3].copy(),
        model_vertex, model_normal, fx, fy, cx, cy, dist, min_cos,
    )  # fmt: skip
    n_src = int(src_valid[::stride, ::stride].sum())
    rmse = float(np.sqrt(sse / n_in)) if n_in > 0 else float("inf")
    min_eig = float(np.linalg.eigvalsh(ata)[0] / n_in) if n_in > 0 else 0.0
    return t, int(n_in), n_src, rmse, min_eig
