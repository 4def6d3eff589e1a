"""Domain randomisation of synthetic training frames aimed at real RGB-D cameras (issue 13.2).

The synthetic rooms have few, class-typical palettes, flat lighting and a noise-free camera; on
real images (NYU Depth v2) a network trained on them keys on colour and predicts whole walls as
bed. ``randomize`` perturbs one training crop so that colour and texture stop identifying the
class and the image looks like a real consumer camera's, while the labels stay correct:

1. geometry: random scale (zoom in/out) then a random crop, horizontal flip;
2. appearance per instance (``instance`` ids from the renderer): keep, tint, a solid random
   colour, a procedural texture (multi-octave value noise, stripes, checker) or a
   photographic-like texture (crops of real photos from ``TextureBank``), each multiplied by the
   rendered shading so edges and lighting survive;
3. clutter: textured blobs (ellipses, rotated boxes) on support surfaces, labelled ``objects``;
   optionally (``p_anomaly``) flat appearance anomalies on any surface, targets ``OUTLIER``
   (outlier exposure: the loss asks for the uniform distribution there);
4. lighting: exposure, a smooth multiplicative illumination field, vignetting, gamma,
   white balance (warm/cool and green/magenta gains), saturation, contrast and sensor
   saturation (clipping in linear light);
5. borders: the white/black frame of registered Kinect images (NYU's labelled frames have one;
   its pixels are ignored by the loss);
6. camera: Gaussian or motion blur, down/up-sampling, Gaussian + shot + chroma noise, JPEG.

``randomize_depth`` adds depth noise and holes (multiplicative noise, dropped blobs, missing
edges) for networks that take depth (the shipped default does: RGB + normal + depth).

Everything is vectorised (numpy LUTs over instance ids, OpenCV filters); one 160x120 crop takes a
few milliseconds. Determinism: the output depends only on the inputs and the generator state.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from inseg_log.classes import TRAINED_CLASSES

#: Target value of pixels the loss ignores (same as ``inseg_log.training.dataset.IGNORE_INDEX``).
IGNORE = 255
#: Target value of synthetic anomaly pixels (``p_anomaly``): the loss asks for the uniform
#: distribution there (outlier exposure), not for a class.
OUTLIER = 254
_OBJECTS = TRAINED_CLASSES.index("objects")
_SUPPORT = np.array([TRAINED_CLASSES.index(c) for c in ("floor", "table", "furniture", "bed",
                                                        "sofa")])  # fmt: skip


class DomainRandomConfig(BaseModel):
    """Probabilities and ranges of the randomisations (defaults: the shipped recipe)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    scale: tuple[float, float] = Field((0.6, 1.25), description="Zoom factor range before crop.")
    hflip: bool = True
    p_rendered: float = Field(
        0.0, ge=0, le=1, description="Whole crop keeps its rendered appearance (no retexture or "
        "clutter; lighting and camera still apply)."
    )
    p_keep: float = Field(0.3, ge=0, le=1, description="Instance keeps its rendered colours.")
    p_solid: float = Field(0.2, ge=0, le=1, description="Instance gets one random colour.")
    p_photo: float = Field(0.25, ge=0, le=1, description="Photo texture (when a bank is given).")
    clutter: tuple[int, int] = Field((0, 6), description="Number of clutter blobs (inclusive).")
    exposure: float = Field(0.6, ge=0, description="log gain in +- this.")
    illumination: float = Field(0.5, ge=0, description="Max log amplitude of the smooth field.")
    vignette: float = Field(0.4, ge=0, lt=1)
    white_balance: float = Field(0.15, ge=0, description="Sigma of log R/B gains.")
    saturation: tuple[float, float] = (0.4, 1.3)
    p_border: float = Field(0.25, ge=0, le=1, description="Per crop edge: a Kinect border band.")
    p_blur: float = Field(0.5, ge=0, le=1)
    p_motion_blur: float = Field(0.2, ge=0, le=1)
    p_resample: float = Field(0.3, ge=0, le=1)
    noise_sigma: tuple[float, float] = Field((0.0, 7.0), description="Gaussian noise, 8-bit units.")
    p_jpeg: float = Field(0.6, ge=0, le=1)
    jpeg_quality: tuple[int, int] = (30, 95)
    p_anomaly: float = Field(
        0.0, ge=0, le=1, description="Crop gets flat appearance anomalies (targets ``OUTLIER``)."
    )
    anomalies: tuple[int, int] = Field((1, 2), description="Anomalies per such crop (inclusive).")
    p_color_dropout: float = Field(
        0.0, ge=0, le=1, description="Crop's colour replaced by its mean colour (modality "
        "dropout: the network must label it from the geometry alone; no anomalies then)."
    )


class TextureBank:
    """Photographic textures: real photos (no labels needed) cut into random crops.

    Args:
        images: list of (H, W, 3) uint8 RGB photos (any sizes >= 32 px).
    """

    def __init__(self, images: list[np.ndarray]) -> None:
        if not images:
            raise ValueError("texture bank is empty")
        self.images = images

    @classmethod
    def from_folder(cls, folder: Path, limit: int = 60, width: int = 320) -> TextureBank:
        """Every ``k``-th ``*.jpg|*.png`` colour image (not depth/label) of ``folder``, resized to
        ``width`` wide; at most ``limit`` images."""
        files = sorted(
            p
            for p in Path(folder).rglob("*")
            if p.suffix in (".jpg", ".png") and ".depth" not in p.name and ".class" not in p.name
            and ".instance" not in p.name
        )  # fmt: skip
        if not files:
            raise ValueError(f"no images under {folder}")
        step = max(1, len(files) // limit)
        images = []
        for path in files[::step][:limit]:
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                continue
            h, w = bgr.shape[:2]
            size = (width, max(1, round(h * width / w)))
            bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
            images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        return cls(images)

    def sample(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        """A random crop at a random scale, resized to (height, width, 3) float32 in [0, 1]."""
        image = self.images[int(rng.integers(len(self.images)))]
        h, w = image.shape[:2]
        frac = rng.uniform(0.15, 0.6)
        ch, cw = max(8, int(h * frac)), max(8, int(w * frac * rng.uniform(0.7, 1.4)))
        ch, cw = min(ch, h), min(cw, w)
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        crop = image[y0 : y0 + ch, x0 : x0 + cw]
        if rng.random() < 0.5:
            crop = crop.transpose(1, 0, 2)
        out = cv2.resize(crop, (width, height), interpolation=cv2.INTER_LINEAR)
        return out.astype(np.float32) / 255.0


def value_noise_field(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """(height, width) float32 multi-octave value noise in [0, 1] (random cell sizes)."""
    out = np.zeros((height, width), np.float32)
    total = 0.0
    cell = rng.uniform(2.0, 40.0)
    for octave in range(3):
        gw, gh = max(2, int(width / cell) + 2), max(2, int(height / cell) + 2)
        grid = rng.random((gh, gw), dtype=np.float32)
        amp = 0.5**octave
        out += amp * cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        total += amp
        cell /= 2.0
    out /= total
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def procedural_texture(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """(height, width, 3) float32 texture in [0, 1]: two random colours mixed by noise, stripes
    or a checker pattern."""
    kind = int(rng.integers(3))
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    if kind == 0:
        t = value_noise_field(rng, width, height)
    else:
        angle = rng.uniform(0, np.pi)
        period = rng.uniform(3.0, 30.0)
        u = (xx * np.cos(angle) + yy * np.sin(angle)) / period
        if kind == 1:
            t = (np.sin(2 * np.pi * u) > rng.uniform(-0.6, 0.6)).astype(np.float32)
        else:
            v = (-xx * np.sin(angle) + yy * np.cos(angle)) / period
            t = ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)
        t = cv2.GaussianBlur(t, (0, 0), 0.7)
    c1, c2 = rng.random(3).astype(np.float32), rng.random(3).astype(np.float32)
    return c1 + (c2 - c1) * t[..., None]


def _retexture(
    color: np.ndarray,
    instance: np.ndarray,
    config: DomainRandomConfig,
    rng: np.random.Generator,
    bank: TextureBank | None,
) -> np.ndarray:
    """Per-instance appearance change (see module docstring). color: (H, W, 3) float32 [0, 1]."""
    height, width = instance.shape
    ids, inverse = np.unique(instance, return_inverse=True)
    inverse = inverse.reshape(height, width)
    n = len(ids)
    gray = color.mean(axis=2)
    mean = np.bincount(inverse.ravel(), gray.ravel(), minlength=n) / np.maximum(
        np.bincount(inverse.ravel(), minlength=n), 1
    )
    shading = np.clip(gray / np.maximum(mean[inverse], 1e-3), 0.0, 3.0)[..., None]
    # Modes: 0 keep, 1 tint, 2 solid, 3.. textures (procedural or photo).
    n_tex = 3
    p_photo = config.p_photo if bank is not None else 0.0
    p_tex = max(0.0, 1.0 - config.p_keep - config.p_solid - 0.15)
    probs = np.array([config.p_keep, 0.15, config.p_solid, p_tex], dtype=np.float64)
    probs /= probs.sum()
    mode = rng.choice(4, size=n, p=probs)
    tex_index = rng.integers(n_tex, size=n)
    textures = [
        bank.sample(rng, width, height) if (bank is not None and rng.random() < p_photo / max(
            p_tex, 1e-6)) else procedural_texture(rng, width, height)
        for _ in range(n_tex)
    ]  # fmt: skip
    solid = rng.random((n, 3)).astype(np.float32) ** 0.8
    tint = np.exp(rng.normal(0.0, 0.25, (n, 3))).astype(np.float32)
    pm = mode[inverse]
    out = color.copy()
    sel = pm == 1
    out[sel] = np.clip(color[sel] * tint[inverse[sel]], 0.0, 1.0)
    sel = pm == 2
    out[sel] = np.clip(solid[inverse[sel]] * shading[sel], 0.0, 1.0)
    for k in range(n_tex):
        sel = (pm == 3) & (tex_index[inverse] == k)
        if sel.any():
            strength = np.float32(rng.uniform(0.5, 1.0))
            base = textures[k][sel] * strength + (1 - strength) * solid[inverse[sel]]
            out[sel] = np.clip(base * shading[sel], 0.0, 1.0)
    return out


def _blob_texture(
    rng: np.random.Generator, width: int, height: int, bank: TextureBank | None
) -> np.ndarray:
    """(height, width, 3) float32 texture of a pasted blob: a photo crop (half of the time, with a
    bank) or a procedural texture."""
    if bank is not None and rng.random() < 0.5:
        return bank.sample(rng, width, height)
    return procedural_texture(rng, width, height)


def _clutter(
    color: np.ndarray,
    targets: np.ndarray,
    config: DomainRandomConfig,
    rng: np.random.Generator,
    bank: TextureBank | None,
    geometry: np.ndarray | None = None,
) -> None:
    """Paste textured blobs labelled ``objects`` on support surfaces (in place). With
    ``geometry`` (H, W, G) each blob also gets one random normal facing the camera, so a blob's
    geometry is not the floor's; with ``normal_depth`` channels (G = 4) it also becomes a surface
    nearer the camera (depth x 0.85-0.97). ``gravity`` channels (G = 5) keep their depth and
    height, which stay consistent only together (a nearer point is also higher or lower)."""
    height, width = targets.shape
    count = int(rng.integers(config.clutter[0], config.clutter[1] + 1))
    if count == 0:
        return
    support = np.flatnonzero(np.isin(targets.ravel(), _SUPPORT))
    if support.size == 0:
        return
    for _ in range(count):
        centre = int(support[int(rng.integers(support.size))])
        cy, cx = divmod(centre, width)
        size = rng.uniform(0.03, 0.15) * width
        ax = (max(2, int(size * rng.uniform(0.4, 1.0))), max(2, int(size * rng.uniform(0.3, 1.0))))
        mask = np.zeros((height, width), np.uint8)
        cy = max(0, cy - ax[1] // 2)
        if rng.random() < 0.5:
            cv2.ellipse(mask, (cx, cy), ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        else:
            box = cv2.boxPoints(((cx, cy), (2 * ax[0], 2 * ax[1]), float(rng.uniform(0, 90))))
            cv2.fillPoly(mask, [np.round(box).astype(np.int32)], 1)
        sel = mask.astype(bool)
        if not sel.any():
            continue
        texture = _blob_texture(rng, width, height, bank)
        yy = np.nonzero(sel)[0].astype(np.float32)
        shade = 1.0 - 0.35 * (yy - yy.min()) / max(1.0, float(yy.max() - yy.min()))
        color[sel] = texture[sel] * shade[:, None] * np.float32(rng.uniform(0.5, 1.1))
        targets[sel] = _OBJECTS
        if geometry is not None:
            normal = np.array([*rng.uniform(-0.7, 0.7, 2), -1.0], np.float32)
            seen = sel & (geometry[..., 3] > 0)
            geometry[seen, :3] = normal / np.linalg.norm(normal)
            nearer = np.float32(rng.uniform(0.85, 0.97))  # drawn for every G: same rng stream
            if geometry.shape[2] == 4:
                geometry[seen, 3] *= nearer


def paste_anomalies(
    color: np.ndarray,
    targets: np.ndarray,
    config: DomainRandomConfig,
    rng: np.random.Generator,
    bank: TextureBank | None = None,
) -> None:
    """Paste flat appearance anomalies (in place): irregular blobs (thresholded value noise
    inside an ellipse, as DRAEM's synthetic anomalies) of a foreign texture, multiplied by the
    rendered shading, on any labelled surface; geometry is left as it is, so the network sees a
    surface whose appearance does not fit its shape. Their targets become ``OUTLIER``; a blob
    centred on a labelled pixel may reach over ignored ones (unknown or novel classes), whose
    appearance it then replaces too (the shipped network was trained so).

    color: (H, W, 3) float32 in [0, 1]; targets: (H, W) uint8.
    """
    height, width = targets.shape
    labelled = np.flatnonzero(targets.ravel() < len(TRAINED_CLASSES))
    if labelled.size == 0:
        return
    gray = color.mean(axis=2)
    count = int(rng.integers(config.anomalies[0], config.anomalies[1] + 1))
    for _ in range(count):
        cy, cx = divmod(int(labelled[int(rng.integers(labelled.size))]), width)
        size = rng.uniform(0.08, 0.3) * width
        axes = (max(3, int(size * rng.uniform(0.5, 1.0))),
                max(3, int(size * rng.uniform(0.5, 1.0))))  # fmt: skip
        region = np.zeros((height, width), np.uint8)
        cv2.ellipse(region, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        sel = region.astype(bool) & (value_noise_field(rng, width, height) > rng.uniform(0.2, 0.5))
        if not sel.any():
            continue
        texture = _blob_texture(rng, width, height, bank)
        shading = np.clip(gray[sel] / max(float(gray[sel].mean()), 1e-3), 0.0, 3.0)
        color[sel] = np.clip(texture[sel] * shading[:, None], 0.0, 1.0)
        targets[sel] = OUTLIER


def _lighting(
    color: np.ndarray, config: DomainRandomConfig, rng: np.random.Generator
) -> np.ndarray:
    """Exposure, illumination field, vignetting, white balance, saturation, gamma (in [0, 1])."""
    height, width = color.shape[:2]
    linear = np.power(np.clip(color, 0.0, 1.0), 2.2)
    gain = np.exp(rng.uniform(-config.exposure, config.exposure))
    grid = rng.normal(0.0, 1.0, (int(rng.integers(2, 5)), int(rng.integers(2, 6))))
    field = cv2.resize(grid.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
    field = np.exp(np.float32(rng.uniform(0.0, config.illumination)) * field)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx - width / 2) / (width / 2)) ** 2 + ((yy - height / 2) / (height / 2)) ** 2
    field *= 1.0 - np.float32(rng.uniform(0.0, config.vignette)) * r2 / 2.0
    wb = np.exp(np.array([rng.normal(0, config.white_balance), rng.normal(0, 0.04),
                          rng.normal(0, config.white_balance)])).astype(np.float32)  # fmt: skip
    linear = linear * (np.float32(gain) * field)[..., None] * wb
    out = np.power(np.clip(linear, 0.0, 1.0), 1.0 / 2.2)
    gray = out.mean(axis=2, keepdims=True)
    out = gray + (out - gray) * np.float32(rng.uniform(*config.saturation))
    contrast = np.float32(rng.uniform(0.75, 1.2))
    out = (out - 0.5) * contrast + 0.5
    return np.power(np.clip(out, 0.0, 1.0), np.float32(rng.uniform(0.8, 1.25)))


def _borders(
    color: np.ndarray, targets: np.ndarray, config: DomainRandomConfig, rng: np.random.Generator
) -> None:
    """Kinect registration borders on crop edges (in place; their labels become IGNORE)."""
    value = 1.0 if rng.random() < 0.7 else rng.uniform(0.0, 0.2)
    for edge in range(4):
        if rng.random() >= config.p_border:
            continue
        w = int(rng.integers(2, 8))
        sl = [(slice(0, w), slice(None)), (slice(-w, None), slice(None)),
              (slice(None), slice(0, w)), (slice(None), slice(-w, None))][edge]  # fmt: skip
        color[sl] = value
        targets[sl] = IGNORE


def _camera(color: np.ndarray, config: DomainRandomConfig, rng: np.random.Generator) -> np.ndarray:
    """Blur, resampling, noise and JPEG; returns uint8 RGB."""
    height, width = color.shape[:2]
    if rng.random() < config.p_blur:
        color = cv2.GaussianBlur(color, (0, 0), float(rng.uniform(0.3, 1.4)))
    if rng.random() < config.p_motion_blur:
        length = int(rng.integers(3, 8))
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2] = 1.0 / length
        rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), rng.uniform(0, 180), 1)
        kernel = cv2.warpAffine(kernel, rot, (length, length))
        color = cv2.filter2D(color, -1, kernel / max(kernel.sum(), 1e-6))
    if rng.random() < config.p_resample:
        f = rng.uniform(0.45, 0.85)
        small = cv2.resize(color, (max(8, int(width * f)), max(8, int(height * f))),
                           interpolation=cv2.INTER_AREA)  # fmt: skip
        color = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)
    sigma = rng.uniform(*config.noise_sigma) / 255.0
    if sigma > 0:
        shot = np.sqrt(np.clip(color, 0.0, 1.0)) * np.float32(rng.uniform(0.0, 0.04))
        noise = rng.standard_normal(color.shape, dtype=np.float32) * (np.float32(sigma) + shot)
        chroma = cv2.resize(rng.standard_normal((height // 4, width // 4, 3), dtype=np.float32),
                            (width, height)) * np.float32(sigma * 0.7)  # fmt: skip
        color = color + noise + chroma
    out = np.clip(color * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < config.p_jpeg:
        quality = int(rng.integers(config.jpeg_quality[0], config.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return np.ascontiguousarray(out)


def randomize(
    color: np.ndarray,
    targets: np.ndarray,
    instance: np.ndarray,
    rng: np.random.Generator,
    config: DomainRandomConfig | None = None,
    crop: tuple[int, int] | None = None,
    bank: TextureBank | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Domain-randomise one labelled frame.

    Args:
        color: (H, W, 3) uint8 RGB render.
        targets: (H, W) uint8 training targets (0..8 or ``IGNORE``).
        instance: (H, W) integer instance ids of the render (same shape).
        rng: the caller-seeded generator.
        config: strengths (default ``DomainRandomConfig()``).
        crop: (width, height) of the output crop; None keeps the size.
        bank: optional photographic textures.

    Returns:
        color (h, w, 3) uint8 RGB and targets (h, w) uint8 (clutter as ``objects``, borders
        ``IGNORE``).
    """
    color, targets, _ = randomize_rgbd(color, targets, instance, None, rng, config, crop, bank)
    return color, targets


def randomize_rgbd(
    color: np.ndarray,
    targets: np.ndarray,
    instance: np.ndarray,
    geometry: np.ndarray | None,
    rng: np.random.Generator,
    config: DomainRandomConfig | None = None,
    crop: tuple[int, int] | None = None,
    bank: TextureBank | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``randomize`` with the frame's geometry channels carried along.

    ``geometry`` is (H, W, G) float32 ``unet.network_geometry`` channels (G = 4: camera-frame
    normal, depth / scale; G = 5: gravity-frame normal, depth, height; zeros where missing), or
    None. It gets the same zoom (nearest neighbour, so
    missing pixels stay missing), crop and horizontal flip as the colour (a flip negates the
    normal's x); its noise and holes come from ``randomize_depth`` before the normals are
    computed. Returns (color, targets, geometry or None) of the crop.
    """
    config = config or DomainRandomConfig()
    if color.shape[:2] != targets.shape or instance.shape != targets.shape:
        raise ValueError("color, targets and instance must have the same height and width")
    if geometry is not None and geometry.shape[:2] != targets.shape:
        raise ValueError("geometry must have the frame's height and width")
    height, width = targets.shape
    cw, ch = crop if crop is not None else (width, height)
    scale = max(rng.uniform(*config.scale), cw / width, ch / height)
    if abs(scale - 1.0) > 1e-3:
        size = (max(cw, round(width * scale)), max(ch, round(height * scale)))
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        color = cv2.resize(color, size, interpolation=interp)
        targets = cv2.resize(targets, size, interpolation=cv2.INTER_NEAREST)
        instance = cv2.resize(instance.astype(np.uint16), size, interpolation=cv2.INTER_NEAREST)
        if geometry is not None:
            geometry = cv2.resize(geometry, size, interpolation=cv2.INTER_NEAREST)
        height, width = targets.shape
    y0, x0 = int(rng.integers(0, height - ch + 1)), int(rng.integers(0, width - cw + 1))
    color = color[y0 : y0 + ch, x0 : x0 + cw].astype(np.float32) / 255.0
    targets = targets[y0 : y0 + ch, x0 : x0 + cw].copy()
    instance = instance[y0 : y0 + ch, x0 : x0 + cw]
    if geometry is not None:
        geometry = geometry[y0 : y0 + ch, x0 : x0 + cw].copy()
    if rng.random() >= config.p_rendered:
        color = _retexture(color, instance, config, rng, bank)
        _clutter(color, targets, config, rng, bank, geometry)
    # Drawn only when enabled, so the other settings keep their random stream.
    drop = config.p_color_dropout > 0 and rng.random() < config.p_color_dropout
    if not drop and config.p_anomaly > 0 and rng.random() < config.p_anomaly:
        paste_anomalies(color, targets, config, rng, bank)
    color = _lighting(color, config, rng)
    _borders(color, targets, config, rng)
    out = _camera(color, config, rng)
    if drop:
        out = np.broadcast_to(out.reshape(-1, 3).mean(0).round().astype(out.dtype), out.shape)
    if config.hflip and rng.random() < 0.5:
        out, targets = out[:, ::-1], targets[:, ::-1]
        if geometry is not None:
            geometry = geometry[:, ::-1].copy()
            geometry[..., 0] *= -1.0
    if geometry is not None:
        geometry = np.ascontiguousarray(geometry)
    return np.ascontiguousarray(out), np.ascontiguousarray(targets), geometry


def randomize_depth(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Depth noise and holes of a real sensor on a (H, W) float32 depth map in metres (0 = none):
    multiplicative noise growing with depth, dropped blobs, and holes along depth edges."""
    height, width = depth.shape
    out = depth * (1.0 + rng.normal(0.0, 0.004, depth.shape).astype(np.float32) * (1 + depth))
    holes = value_noise_field(rng, width, height) > rng.uniform(0.85, 1.0)
    gx = np.abs(cv2.Sobel(depth, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(depth, cv2.CV_32F, 0, 1))
    edges = gx > rng.uniform(0.1, 0.4) * np.maximum(depth, 0.1)
    out[holes | edges] = 0.0
    out[depth <= 0] = 0.0
    return out.astype(np.float32)
