"""Compile the numba kernels ahead of their first use, so the first frame does not pay for it.

Every kernel is ``@njit(cache=True)``: numba compiles it on its first call with a new type
signature and stores the machine code in its cache, where every later process loads it in
milliseconds. On a fresh install the first frame would compile all of them (about 12 s); the
install script (``scripts/setup.sh``) therefore runs::

    python -m inseg_log.warmup          # or: inseg-log-warmup, see --help

which pushes three synthetic frames through the whole stage table without writing anything. The
kernels' argument types do not depend on the image size, so this compiles exactly the signatures
a real run at any resolution uses with the default configuration (a config that changes a
kernel's argument types compiles that one on first use, as before). It also leaves the U-Net's
ONNX export of the default frame size in its cache.

Where the cache lives (numba's rules): ``$NUMBA_CACHE_DIR`` when set; otherwise a ``__pycache__``
folder next to each source file when that folder is writable (an editable install: inside the
checkout, kept across runs, invalidated per kernel when its source file changes); otherwise
numba's per-user cache folder. :func:`cache_locations` reports which one is in use, and the
warm-up fails loudly when none is writable.

:func:`start_warmup` (called by ``demo`` and ``record``) says so once when the cache is cold,
and loads the cached kernels in a daemon thread while the command opens its source and loads
the network, so the first frame does not wait for that either.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

WARMUP_FRAMES = 3


@dataclass
class WarmupReport:
    """What a warm-up did.

    Attributes:
        seconds: wall time of the warm-up in seconds.
        kernels: numba kernels found in ``inseg_log.algorithms``.
        compiled: signatures compiled now (numba cache misses).
        loaded: signatures loaded from the cache (cache hits).
        unused: kernels with no cached code after the warm-up (inlined into their callers, or
            never called with the default configuration).
        cache_dirs: folders holding the cache files of the used kernels.
    """

    seconds: float
    kernels: int
    compiled: int
    loaded: int
    unused: list[str] = field(default_factory=list)
    cache_dirs: list[str] = field(default_factory=list)

    def format_text(self) -> str:
        where = ", ".join(self.cache_dirs) or "no cache"
        return (
            f"numba warm-up: {self.compiled} kernel signatures compiled, {self.loaded} loaded from "
            f"the cache, in {self.seconds:.1f} s (cache: {where})"
        )


def numba_kernels() -> Iterator[tuple[str, Any]]:
    """(qualified name, dispatcher) of every numba kernel defined in ``inseg_log.algorithms``."""
    from numba.core.dispatcher import Dispatcher

    import inseg_log.algorithms as algorithms

    for info in pkgutil.iter_modules(algorithms.__path__):
        module = importlib.import_module(f"{algorithms.__name__}.{info.name}")
        for name, value in vars(module).items():
            if isinstance(value, Dispatcher) and value.py_func.__module__ == module.__name__:
                yield f"{info.name}.{name}", value


def cache_locations(kernels: Sequence[tuple[str, Any]] | None = None) -> list[str]:
    """The folders numba's cache uses for ``kernels`` (default: all), each once."""
    folders: list[str] = []
    for _, dispatcher in kernels if kernels is not None else numba_kernels():
        path = dispatcher.stats.cache_path
        if path and str(path) not in folders:
            folders.append(str(path))
    return folders


def _counts(kernels: Sequence[tuple[str, Any]]) -> tuple[int, int]:
    hits = sum(sum(d.stats.cache_hits.values()) for _, d in kernels)
    misses = sum(sum(d.stats.cache_misses.values()) for _, d in kernels)
    return hits, misses


def _check_writable(folders: Sequence[str]) -> None:
    from inseg_log.errors import InputError

    for folder in folders:
        path = Path(folder)
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(
                f"numba cache folder {folder} cannot be created ({exc.strerror})"
            ) from None
        if not os.access(path, os.W_OK):
            raise InputError(
                f"numba cache folder {folder} is not writable: set NUMBA_CACHE_DIR to a "
                "writable folder"
            )


def run_warmup(
    frames: int = WARMUP_FRAMES, width: int | None = None, height: int | None = None
) -> WarmupReport:
    """Run ``frames`` synthetic frames of ``width`` x ``height`` (default: the configuration's
    camera size, 320x240) through every stage, in memory.

    Compiles (or loads from numba's cache) every kernel signature the default pipeline uses, and
    leaves the U-Net's ONNX export of that frame size in its cache (``unet_runtime``), which is
    per frame size: the default size is the one a first ``demo`` uses.
    """
    from inseg_log.camera import frame_messages
    from inseg_log.config import build_config
    from inseg_log.pipeline import Pipeline
    from inseg_log.sources.spec import open_source
    from inseg_log.stage import FrameContext
    from inseg_log.stages.context import make_run_context
    from inseg_log.stages.table import STAGE_TABLE

    t0 = time.perf_counter()
    kernels = list(numba_kernels())
    _check_writable(cache_locations(kernels))
    before = _counts(kernels)
    size = [f"camera.width={width}"] if width else []
    size += [f"camera.height={height}"] if height else []
    # a tiny element table, so the label map grows (and rehashes) in the warm-up too
    config = build_config(overrides=[*size, "segmap.initial_capacity=16"])
    cam = config.camera
    source = open_source(f"synthetic:seed=1,frames={frames}", cam.width, cam.height, frames=frames)
    with Pipeline(STAGE_TABLE, config, run=make_run_context(config)) as pipeline:
        for frame in source:
            inputs = frame_messages(frame, config.camera.depth_encoding)
            pipeline.process(FrameContext(frame.index, frame.timestamp_ns), inputs)
        for stage in pipeline.stateful_stages():  # the kernels a replay's restore uses
            stage.restore(stage.snapshot())
    after = _counts(kernels)
    used = [(n, d) for n, d in kernels if d.signatures or cached_signatures(d)]
    return WarmupReport(
        seconds=time.perf_counter() - t0,
        kernels=len(kernels),
        compiled=after[1] - before[1],
        loaded=after[0] - before[0],
        unused=[n for n, d in kernels if (n, d) not in used],
        cache_dirs=cache_locations(used),
    )


def cached_signatures(dispatcher: Any) -> list[Any]:
    """Signatures of ``dispatcher`` that numba's cache holds fresh machine code for, on this
    machine's CPU (empty when the kernel's source changed since, or it was never compiled)."""
    try:
        index = dispatcher._cache._cache_file._load_index()  # numba's own (private) reader
        magic = dispatcher.targetctx.codegen().magic_tuple()
    except Exception:  # another numba version's layout: nothing known
        return []
    return [key[0] for key in index if len(key) > 1 and key[1] == magic]


def preload_cached(kernels: Sequence[tuple[str, Any]] | None = None) -> int:
    """Load every cached signature of ``kernels`` (default: all) now; returns how many.

    Loading is what a kernel's first call would do (about 0.4 s of CPU for all of them); doing
    it ahead lets it overlap with other start-up work. Nothing is compiled that is not cached.
    """
    loaded = 0
    for _, dispatcher in kernels if kernels is not None else numba_kernels():
        for sig in cached_signatures(dispatcher):
            if sig not in dispatcher.overloads:
                dispatcher.compile(sig)
                loaded += 1
    return loaded


def cache_is_cold(kernels: Sequence[tuple[str, Any]] | None = None) -> bool:
    """True when no kernel has fresh code in numba's cache (a fresh install that skipped the
    warm-up, a new NUMBA_CACHE_DIR, a new numba): the first frame will compile them all."""
    return not any(cached_signatures(d) for _, d in (kernels or list(numba_kernels())))


class BackgroundWarmup:
    """A daemon thread that loads the cached kernels (:func:`preload_cached`) while the
    caller opens its source and builds its stages; ``wait`` joins it.

    Errors in the thread are kept, never raised: a kernel not loaded here is loaded (or
    compiled) on its first call as usual.
    """

    def __init__(self) -> None:
        self.loaded = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="inseg-warmup", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self.loaded = preload_cached()
        except BaseException as exc:  # the real run will surface real problems
            self.error = exc

    def wait(self, timeout: float | None = None) -> int:
        self._thread.join(timeout)
        return self.loaded


def start_warmup(say: Any = None) -> BackgroundWarmup | None:
    """At the start of a recording command: tell the user when the kernels will be compiled
    (``say(text)``, once, when the cache is cold) and start loading the cached ones in the
    background. ``INSEG_NO_WARMUP=1`` turns both off; returns None then."""
    if os.environ.get("INSEG_NO_WARMUP"):
        return None
    if say is not None:
        try:
            cold = cache_is_cold()
        except Exception:
            cold = False
        if cold:
            say(
                "first run with an empty numba cache: the first frame compiles the kernels "
                "(10-20 s, once; `python -m inseg_log.warmup` or scripts/setup.sh does it ahead)"
            )
    return BackgroundWarmup()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m inseg_log.warmup",
        description="Compile the numba kernels into numba's cache, so the first frame of the "
        "first run is fast (scripts/setup.sh runs this once).",
        epilog="example: python -m inseg_log.warmup --quiet",
    )
    parser.add_argument("--quiet", action="store_true", help="print nothing on success")
    args = parser.parse_args(argv)
    from inseg_log.errors import InsegError

    try:
        report = run_warmup()
    except InsegError as exc:
        print(f"inseg-log warm-up: error: {exc}", file=sys.stderr)
        return exc.exit_code
    if not args.quiet:
        print(report.format_text(), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
