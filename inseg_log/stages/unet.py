"""U-Net stage: per-pixel softmax over the trained classes and the 64-d deep feature map.

The full-resolution outputs stay in memory (``/unet/outputs`` is never recorded: 20 MB a frame);
the recorded ``/unet/prediction`` is the argmax class id image. Replaying a later stage re-runs
this one from the camera channels (it is stateless and deterministic for a fixed thread count).
A network with geometry inputs (``UNetConfig.geometry``, e.g. the shipped one) also reads the
frame's normals and depth from ``/surface/maps``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from pydantic import Field

from inseg_log.algorithms.unet import class_argmax, network_geometry
from inseg_log.arrays import header, pack_array, pack_image
from inseg_log.camera import COLOR, color_of
from inseg_log.classes import CLASS_ID, TRAINED_CLASSES
from inseg_log.config_model import StrictModel
from inseg_log.errors import ConfigError
from inseg_log.schemas.inseg.v1.learning_pb2 import NetworkOutputs
from inseg_log.stage import Channel, FrameContext, Record, Stage
from inseg_log.stages.surface import MAPS, surface_arrays

OUTPUTS = "/unet/outputs"
PREDICTION = "/unet/prediction"
FEATURES_DEBUG = "/unet/features"

ASSETS = Path(__file__).resolve().parents[1] / "assets"
#: The default network: RGB + camera-frame normal + depth, trained with outlier exposure on flat
#: appearance anomalies so that novel flat classes (pictures) stay uncertain (results.md).
BUILTIN_CHECKPOINT = ASSETS / "unet_geometry_oe.pt"
#: The RGB-only network (the default until session 5): worse on real images' trained classes.
BUILTIN_RGB_CHECKPOINT = ASSETS / "unet_synthetic.pt"
#: The geometry network without outlier exposure: confident on novel flat classes; results.md.
BUILTIN_GEOMETRY_CHECKPOINT = ASSETS / "unet_synthetic_geometry.pt"
BUILTIN_CHECKPOINTS = {
    "builtin": BUILTIN_CHECKPOINT,
    "builtin-rgb": BUILTIN_RGB_CHECKPOINT,
    "builtin-geometry": BUILTIN_GEOMETRY_CHECKPOINT,
}
#: network output index -> class id of inseg_log.classes
TRAINED_CLASS_IDS = np.array([CLASS_ID[c] for c in TRAINED_CLASSES], dtype=np.uint8)


class UNetStageConfig(StrictModel):
    checkpoint: str = Field(
        "builtin",
        description="'builtin' (shipped RGB + normal + depth network with outlier exposure, "
        "synthetic rooms), 'builtin-rgb' (shipped RGB-only network), 'builtin-geometry' (RGB + "
        "normal + depth without outlier exposure: confident on novel flat classes); see "
        "docs/results.md; or a path",
    )
    device: Literal["auto", "cpu", "cuda"] = Field(
        "auto", description="'auto' uses CUDA when available; the CPU otherwise"
    )
    threads: int = Field(1, ge=1, description="CPU threads of the runtime (fixed for determinism)")
    runtime: Literal["auto", "onnxruntime", "torch"] = Field(
        "auto",
        description="inference runtime: 'auto' = torch on CUDA when present, else ONNX Runtime "
        "on the CPU (exported from the checkpoint, cached), else torch; the recording's manifest "
        "names the one used (unet_runtime)",
    )
    precision: Literal["auto", "fp32", "int8"] = Field(
        "auto",
        description="'int8': ONNX Runtime on the CPU with a statically quantized graph "
        "(ranges from synthetic training rooms; ~0.55x the U-Net's CPU time on VNNI/AMX CPUs; "
        "outputs differ from fp32 but the discovery's accuracy holds, see docs/results.md); "
        "'auto' = int8 where ONNX Runtime runs on the CPU, fp32 elsewhere (torch, CUDA)",
    )
    full_resolution_features: bool = Field(
        False,
        description="upsample the 64-d map to the frame size (default: keep it at the "
        "network's 1/2 resolution, where the feature update pools it)",
    )
    debug_features: bool = Field(
        False, description="also record /unet/features (probabilities and 64-d map; large)"
    )


@dataclass(frozen=True)
class NetworkOutput:
    """In-memory outputs of one frame: probs (N, H, W) and features (S, h, w), float32; (h, w)
    is (H, W) or the network's feature resolution (ceil(H / s), ceil(W / s))."""

    probs: np.ndarray
    features: np.ndarray


def resolve_checkpoint(name: str, option: str, hint: str) -> Path:
    """The file a checkpoint name means (a shipped network's name or a path); ConfigError
    naming ``option`` and ``hint`` when there is none."""
    path = BUILTIN_CHECKPOINTS.get(name) or Path(name)
    if not path.is_file():
        raise ConfigError(f"{option}: no checkpoint at {path} ({hint})")
    return path


def checkpoint_path(config: UNetStageConfig) -> Path:
    return resolve_checkpoint(config.checkpoint, "unet.checkpoint", "train one: inseg-log train")


class UNetStage(Stage):
    name = "unet"
    summary = "U-Net softmax over the 9 trained classes and the 64-d feature map"
    config_model = UNetStageConfig
    inputs = (COLOR,)
    #: read when the network has geometry inputs (a run without the surface stage cannot use one)
    optional_inputs = (MAPS,)
    outputs = (
        Channel(OUTPUTS, NetworkOutput, record=Record.NEVER, doc="probs and features, in memory"),
        Channel(
            PREDICTION,
            RawImage,
            doc="argmax class id (inseg_log.classes), 8UC1",
            view="class_image",
        ),
        Channel(
            FEATURES_DEBUG,
            NetworkOutputs,
            record=Record.OPTIONAL,
            doc="debug: softmax and 64-d feature map per pixel",
        ),
    )

    def __init__(self, config: UNetStageConfig, run: Any) -> None:
        super().__init__(config, run)
        import torch

        from inseg_log.algorithms.unet_runtime import load_runtime, runtime_description

        torch.set_num_threads(config.threads)
        path = checkpoint_path(config)
        try:
            self.network = load_runtime(
                path, config.runtime, config.device, config.threads, precision=config.precision
            )
        except (RuntimeError, ValueError) as exc:  # no runtime / not a usable checkpoint
            raise ConfigError(str(exc).splitlines()[0]) from None
        camera = getattr(getattr(run, "config", None), "camera", None)
        if camera is not None:  # export the ONNX graph of the processing size before frame 0
            self.network.prepare(camera.height, camera.width, config.full_resolution_features)
        run.extras["checkpoint_sha256"] = self.network.checkpoint_sha256
        run.extras["device"] = str(self.network.device)
        run.extras["unet_runtime"] = runtime_description(self.network)

    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        geometry = None
        if self.network.geometry != "none":
            if MAPS not in inputs:
                raise ConfigError(
                    f"unet: the network needs {self.network.geometry} inputs from the surface "
                    "stage, which this run does not include"
                )
            vertex, normal, valid = surface_arrays(inputs[MAPS])
            geometry = network_geometry(self.network.geometry, normal, vertex, valid)
        probs, features = self.network.predict(
            np.array(color_of(inputs)), self.config.full_resolution_features, geometry
        )
        prediction = TRAINED_CLASS_IDS[class_argmax(probs)]
        out: dict[str, Any] = {
            OUTPUTS: NetworkOutput(probs=probs, features=features),
            PREDICTION: pack_image(prediction, "8UC1", frame.stamp_ns),
        }
        if self.config.debug_features:
            out[FEATURES_DEBUG] = NetworkOutputs(
                header=header(frame.index, frame.stamp_ns),
                probs=pack_array(probs),
                features=pack_array(features),
            )
        return out
