"""Inference runtimes for the U-Net: ONNX Runtime on the CPU (default), torch as the fallback.

torch stays the training framework and the reference: ``OnnxUNetRuntime`` runs the same network
exported from the shipped ``.pt`` checkpoint, so any checkpoint works without a separate
``.onnx`` file. The export happens on first use of a frame size and is cached in the user cache
directory (``$INSEG_LOG_CACHE``, else ``$XDG_CACHE_HOME/inseg-log``, else ``~/.cache/inseg-log``,
subfolder ``onnx/``), keyed by the checkpoint's SHA-256, the frame size, the feature resolution,
the torch version and ``EXPORT_VERSION``; a new checkpoint gets a new export, a read-only cache
exports into memory. The softmax is applied by torch to the runtime's logits, exactly as in the
torch path, so the two runtimes differ only by the network's float rounding (tested:
``TOLERANCE``).

``load_runtime`` chooses: with ``runtime="auto"``, CUDA (torch) when a CUDA device is present
and ``device`` allows it, else ONNX Runtime on the CPU, else torch on the CPU (when ONNX Runtime
or the exporter is missing; the reason is kept in ``UNetRuntime.note``). The runtime's ``name``
goes into the recording's manifest (``RunManifest.unet_runtime``).

``precision="int8"`` (ONNX Runtime on the CPU only; what ``precision="auto"``, the pipeline's
default ``unet.precision``, gives there, fp32 elsewhere: torch, CUDA) quantizes the exported
graph statically (``quantize_int8``: QDQ, per-channel int8 weights, uint8 activations whose
ranges come from ``CALIBRATION_FRAMES`` frames of synthetic training rooms, never evaluation
rooms or real frames); the quantized graph is cached like the float one. On CPUs with VNNI/AMX
it halves the U-Net's CPU time; it changes the outputs by more than ``TOLERANCE`` (measured
accuracy in ``docs/results.md``), so the manifest's ``unet_runtime`` says ``int8``.

Determinism: both runtimes run on the calling thread with a fixed thread count; ONNX Runtime
runs its graph sequentially without spinning threads, so a frame gives the same bits every run
on the same machine.
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import os
import warnings
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
import torch

from inseg_log.algorithms.unet import (
    SegmentationNetwork,
    UNet,
    file_sha256,
    load_checkpoint,
    network_input,
)

RuntimeName = Literal["auto", "onnxruntime", "torch"]
DeviceName = Literal["auto", "cpu", "cuda"]
#: Bump when the exported graph changes (invalidates cached exports).
EXPORT_VERSION = 2
#: Bump when the int8 quantization changes (its recipe or calibration frames).
QUANT_VERSION = 1
#: Synthetic training rooms and frames whose activations set the int8 ranges.
CALIBRATION_SEEDS = (1000, 1001, 1002, 1003)
CALIBRATION_FRAMES = 16
Precision = Literal["auto", "fp32", "int8"]
OPSET = 17
#: Largest differences between the ONNX Runtime and torch outputs on the shipped checkpoint
#: (absolute on the probabilities; on the features relative to their largest magnitude).
TOLERANCE = {"probs_abs": 1e-4, "features_rel": 1e-4}


class UNetRuntime(Protocol):
    """What the U-Net stage needs of a runtime."""

    name: str  # e.g. "onnxruntime 1.32.0 CPUExecutionProvider" or "torch 2.13.0 cpu"
    device: str  # "cpu" or "cuda[:N]"
    checkpoint_sha256: str
    note: str  # why a fallback was taken ("" when none)

    def prepare(self, height: int, width: int, full_resolution_features: bool) -> None:
        """Get ready for frames of this size (ONNX: export or load the graph)."""
        ...

    @property
    def geometry(self) -> str:
        """The network's geometry inputs (``UNetConfig.geometry``)."""
        ...

    def predict(
        self,
        color: np.ndarray,
        full_resolution_features: bool = True,
        geometry: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(probs (n_classes, H, W), features (S, h, w)) float32 of an (H, W, 3) uint8 RGB frame
        and its (H, W, G) geometry channels; see ``SegmentationNetwork.predict``."""
        ...


def cache_dir() -> Path:
    """Where exported ONNX graphs are cached (see the module docstring)."""
    root = os.environ.get("INSEG_LOG_CACHE")
    if root:
        return Path(root) / "onnx"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "inseg-log" / "onnx"


class TorchUNetRuntime:
    """The torch reference path (CPU or CUDA)."""

    def __init__(self, network: SegmentationNetwork, note: str = "") -> None:
        self.network = network
        self.device = str(network.device)
        self.name = f"torch {torch.__version__} {self.device}"
        self.checkpoint_sha256 = network.checkpoint_sha256
        self.note = note

    @property
    def geometry(self) -> str:
        return self.network.config.geometry

    def prepare(self, height: int, width: int, full_resolution_features: bool) -> None:
        """Nothing to prepare (kept for the runtime interface)."""

    def predict(
        self,
        color: np.ndarray,
        full_resolution_features: bool = True,
        geometry: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        return self.network.predict(color, full_resolution_features, geometry)


class _Export(torch.nn.Module):
    """The network as exported: (1, C, H, W) float (RGB in [0, 255], then any geometry channels)
    -> logits, features."""

    def __init__(self, model: UNet, full_resolution_features: bool) -> None:
        super().__init__()
        self.model = model
        self.full = full_resolution_features

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model(x, self.full)


def _input_name(model: UNet) -> str:
    return "rgb" if model.config.geometry == "none" else "rgb_geometry"


def export_onnx(model: UNet, height: int, width: int, full_resolution_features: bool) -> bytes:
    """The ONNX graph (bytes) of ``model`` for one (height, width) frame size.

    Uses torch's TorchScript-based exporter (needs the ``onnx`` package; fast, static shapes),
    else the ``torch.export``-based one (also needs ``onnxscript``)."""
    wrapper = _Export(model.eval(), full_resolution_features)
    example = torch.zeros(1, model.config.in_channels, height, width)
    errors = []
    for dynamo in (False, True):
        buffer = io.BytesIO()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(
                    wrapper,
                    (example,),
                    buffer,
                    input_names=[_input_name(model)],
                    output_names=["logits", "features"],
                    opset_version=OPSET if not dynamo else max(OPSET, 18),
                    dynamo=dynamo,
                    **({"verbose": False} if dynamo else {}),
                )
            return buffer.getvalue()
        except Exception as exc:  # try the other exporter, then report both
            errors.append(f"{'dynamo' if dynamo else 'torchscript'} exporter: {exc}".split("\n")[0])
    raise RuntimeError("; ".join(errors))


def calibration_inputs(model: UNet, height: int, width: int) -> list[np.ndarray]:
    """``CALIBRATION_FRAMES`` (1, C, H, W) float32 network inputs rendered from the synthetic
    training rooms ``CALIBRATION_SEEDS`` (colour, and geometry when the network has it)."""
    from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource
    from inseg_log.training.geometry import frame_geometry

    per_room = -(-CALIBRATION_FRAMES // len(CALIBRATION_SEEDS))
    out: list[np.ndarray] = []
    for seed in CALIBRATION_SEEDS:
        source = SyntheticSource(
            SyntheticConfig(seed=seed, frames=150, loop_frames=150, width=width, height=height)
        )
        for k in range(per_room):
            frame = source.frame(k * 150 // per_room)
            geometry = None
            if model.config.geometry != "none":
                geometry = frame_geometry(
                    frame.depth, frame.intrinsics.matrix(), model.config.geometry
                )
            out.append(network_input(frame.color, geometry, model.config)[None])
    return out[:CALIBRATION_FRAMES]


def quantize_int8(model: UNet, graph: bytes, height: int, width: int) -> bytes:
    """The int8 (QDQ) graph of an exported float ``graph`` (see the module docstring)."""
    import tempfile

    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    name = _input_name(model)
    inputs = calibration_inputs(model, height, width)

    class _Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._items = iter(inputs)

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self._items, None)
            return None if x is None else {name: x}

    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fp32, pre, int8 = (Path(tmp) / f"{n}.onnx" for n in ("fp32", "pre", "int8"))
        fp32.write_bytes(graph)
        quant_pre_process(str(fp32), str(pre))
        quantize_static(
            str(pre), str(int8), _Reader(), quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
        )  # fmt: skip
        return int8.read_bytes()


class OnnxUNetRuntime:
    """The network on ONNX Runtime, exported from the torch checkpoint per frame size.

    Args:
        model: the loaded torch network (eval mode, CPU, float32).
        checkpoint_sha256: hex SHA-256 of the checkpoint file (the cache key).
        threads: intra-op threads (fixed for determinism).
        providers: ONNX Runtime execution providers, in order of preference.
        cache: the export cache folder (None: ``cache_dir()``).
    """

    def __init__(
        self,
        model: UNet,
        checkpoint_sha256: str,
        threads: int = 1,
        providers: tuple[str, ...] = ("CPUExecutionProvider",),
        cache: Path | None = None,
        precision: Precision = "fp32",
    ) -> None:
        import onnxruntime as ort

        self._ort = ort
        self.model = model.eval()
        self.checkpoint_sha256 = checkpoint_sha256
        self.threads = threads
        self.providers = providers
        self.cache = cache if cache is not None else cache_dir()
        self.device = "cuda" if providers[0] == "CUDAExecutionProvider" else "cpu"
        self.precision = precision
        suffix = " int8" if precision == "int8" else ""
        self.name = f"onnxruntime {ort.__version__} {providers[0]}{suffix}"
        self.note = ""
        self._sessions: dict[tuple[int, int, bool], Any] = {}
        self.exported: list[Path | None] = []  # what each new session was built from

    def cache_path(self, height: int, width: int, full: bool) -> Path:
        """The cached export of one frame size."""
        quant = f"|int8-{QUANT_VERSION}" if self.precision == "int8" else ""
        key = hashlib.sha256(
            f"{self.checkpoint_sha256}|{height}x{width}|{full}|{EXPORT_VERSION}|"
            f"{OPSET}|{torch.__version__}{quant}".encode()
        ).hexdigest()[:16]
        res = ("full" if full else "half") + ("-int8" if self.precision == "int8" else "")
        return self.cache / f"unet-{self.checkpoint_sha256[:12]}-{height}x{width}-{res}-{key}.onnx"

    def _graph(self, height: int, width: int, full: bool) -> tuple[bytes, Path | None]:
        path = self.cache_path(height, width, full)
        try:
            return path.read_bytes(), path
        except OSError:
            pass
        data = export_onnx(self.model, height, width, full)
        if self.precision == "int8":
            data = quantize_int8(self.model, data, height, width)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.write_bytes(data)
            os.replace(tmp, path)
        except OSError:
            return data, None  # a read-only cache: use the export from memory
        return data, path

    def _session(self, height: int, width: int, full: bool) -> Any:
        key = (height, width, full)
        session = self._sessions.get(key)
        if session is None:
            ort = self._ort
            data, path = self._graph(height, width, full)
            options = ort.SessionOptions()
            options.intra_op_num_threads = self.threads
            options.inter_op_num_threads = 1
            options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
            options.log_severity_level = 3
            session = ort.InferenceSession(data, options, providers=list(self.providers))
            self._sessions[key] = session
            self.exported.append(path)
        return session

    def prepare(self, height: int, width: int, full_resolution_features: bool) -> None:
        """Export (or load from the cache) the graph of one frame size now, not on a frame."""
        self._session(height, width, full_resolution_features)

    @property
    def geometry(self) -> str:
        return self.model.config.geometry

    def predict(
        self,
        color: np.ndarray,
        full_resolution_features: bool = True,
        geometry: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        x = network_input(color, geometry, self.model.config)[None]
        height, width = color.shape[:2]
        session = self._session(height, width, full_resolution_features)
        logits, features = session.run(None, {_input_name(self.model): x})
        with torch.inference_mode():
            probs = torch.softmax(torch.from_numpy(logits[0]), dim=0).numpy()
        return (
            np.ascontiguousarray(probs, dtype=np.float32),
            np.ascontiguousarray(features[0], dtype=np.float32),
        )


def _cuda_wanted(device: DeviceName | None) -> bool:
    if device == "cuda" and not torch.cuda.is_available():
        warnings.warn("CUDA requested but not available; using the CPU", stacklevel=3)
    return device != "cpu" and torch.cuda.is_available()


def load_runtime(
    path: Path | str,
    runtime: RuntimeName = "auto",
    device: DeviceName | None = "auto",
    threads: int = 1,
    cache: Path | None = None,
    precision: Precision = "fp32",
) -> UNetRuntime:
    """The U-Net of checkpoint ``path`` on the chosen runtime (see the module docstring).

    ``precision="int8"`` needs ONNX Runtime on the CPU (RuntimeError otherwise, naming why);
    ``precision="auto"`` is int8 where ONNX Runtime runs on the CPU and fp32 elsewhere.

    ``runtime="onnxruntime"`` uses the CUDA execution provider when onnxruntime-gpu offers it
    and ``device`` allows CUDA, the CPU otherwise; it raises RuntimeError when ONNX Runtime or
    the exporter is missing. ``runtime="torch"`` is the reference path. ``device="cpu"`` never
    touches CUDA.
    """
    path = Path(path)
    if runtime not in ("auto", "onnxruntime", "torch"):
        raise ValueError(f"runtime must be 'auto', 'onnxruntime' or 'torch', got {runtime!r}")
    if precision not in ("auto", "fp32", "int8"):
        raise ValueError(f"precision must be 'auto', 'fp32' or 'int8', got {precision!r}")
    use_cuda = _cuda_wanted(device)
    if precision == "int8":
        if runtime == "torch":
            raise RuntimeError("unet.precision=int8 needs unet.runtime onnxruntime or auto")
        use_cuda = False  # the quantized graph is for the CPU
    if runtime == "torch" or (runtime == "auto" and use_cuda):
        return TorchUNetRuntime(SegmentationNetwork.from_checkpoint(path, device=device))
    try:
        import onnxruntime as ort
    except ImportError as exc:
        if runtime == "onnxruntime" or precision == "int8":
            raise RuntimeError(f"unet.runtime=onnxruntime: {exc}") from None
        network = SegmentationNetwork.from_checkpoint(path, device="cpu")
        return TorchUNetRuntime(network, note=f"onnxruntime not importable ({exc})")
    if importlib.util.find_spec("onnx") is None:  # the exporter needs it (imported on export:
        # importing it costs ~0.6 s at start even when the export is cached)
        if runtime == "onnxruntime" or precision == "int8":
            raise RuntimeError(
                "unet.runtime=onnxruntime: cannot export the network: No module named 'onnx'"
            ) from None
        network = SegmentationNetwork.from_checkpoint(path, device="cpu")
        return TorchUNetRuntime(network, note="onnx (the exporter) not importable")
    model, _ = load_checkpoint(path)
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    if use_cuda and "CUDAExecutionProvider" in ort.get_available_providers():
        providers = ("CUDAExecutionProvider", "CPUExecutionProvider")
    if precision == "auto":
        precision = "int8" if providers[0] == "CPUExecutionProvider" else "fp32"
    return OnnxUNetRuntime(model, file_sha256(path), threads, providers, cache, precision)


def runtime_description(runtime: UNetRuntime) -> str:
    """The manifest's ``unet_runtime``: the runtime's name and why a fallback was taken."""
    return runtime.name + (f" (fallback: {runtime.note})" if runtime.note else "")
