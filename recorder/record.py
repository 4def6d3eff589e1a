"""Recording: source -> pipeline -> MCAP.

Offline sources are processed in frame order, ``recorder.frames_in_flight`` frames at once (a
stage starts frame i+1 when it has finished frame i, see ``inseg_log.pipeline``). Live sources
(cameras, or a dataset played at its native rate with ``paced``) are read by their own thread:
every raw frame is written as it arrives, whatever the pipeline's speed; the pipeline takes the
newest frame when it is free and every frame it skipped is recorded as skipped on
``/pipeline/frame``, so a replay processes exactly the same frames.
"""

from __future__ import annotations

import gc
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from queue import Full, Queue
from typing import Any, Protocol

import numpy as np

from inseg_log.arrays import header
from inseg_log.camera import SOURCE_CHANNELS, frame_messages
from inseg_log.errors import FrameSkipped, InputError, InsegError, RecordFailedError
from inseg_log.frame import Frame
from inseg_log.frame_notes import FrameNotes
from inseg_log.frame_timing import frame_timing_metadata
from inseg_log.manifest import (
    MANIFEST_METADATA,
    SUMMARY_METADATA,
    RunManifest,
    StageInfo,
    git_revision,
    host_info,
    package_versions,
)
from inseg_log.pipeline import (
    PIPELINE_FRAME,
    FrameJob,
    FrameResult,
    Pipeline,
    pipeline_channels,
    stage_state,
)
from inseg_log.recorder.writer import RecordingWriter
from inseg_log.schemas.inseg.v1.pipeline_pb2 import FrameStatus
from inseg_log.sources.errors import SourceError
from inseg_log.stage import FrameContext, RunContext, Stage


class Source(Protocol):
    """What the recorder needs of a source."""

    def __iter__(self) -> Iterator[Frame]: ...

    def describe(self) -> dict[str, Any]: ...


@dataclass
class RecordSummary:
    """What a recording run did."""

    path: Path
    frames: int = 0
    processed: int = 0
    skipped: int = 0
    wall_s: float = 0.0
    bytes: int = 0
    channels: list[str] = field(default_factory=list)
    interrupted: bool = False
    #: The signal that stopped the recording (SIGINT, SIGTERM), 0 when none.
    signal: int = 0
    #: The error that stopped the recording (one line), "" when none.
    failed: str = ""
    #: (frame, "stage: reason") of frames a stage could not process (recorded as skipped).
    failed_frames: list[tuple[int, str]] = field(default_factory=list)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    #: Wall ms per processed frame: since the previous frame was done, or since its own start
    #: when that was later (frames overlap; the first one is the warm-up).
    frame_ms: list[float] = field(default_factory=list)
    #: Wall ms of each processed frame from its submission to the pipeline to its end.
    latency_ms: list[float] = field(default_factory=list)
    #: What the stages said about processed frames (``Stage.frame_note``), e.g. tracking lost.
    notes: FrameNotes = field(default_factory=FrameNotes)

    @property
    def ms_per_frame(self) -> float:
        return 1e3 * self.wall_s / max(self.frames, 1)


FrameCallback = Callable[[FrameContext, dict[str, Any], FrameResult | None], None]


def build_manifest(
    config: Any, source: Source, pipeline: Pipeline, command: str, run: RunContext
) -> RunManifest:
    import hashlib

    config_json = config.model_dump_json()
    return RunManifest(
        command=command,
        config=config.model_dump(mode="json"),
        config_sha256=hashlib.sha256(config_json.encode()).hexdigest(),
        versions=package_versions(),
        git_revision=git_revision(),
        seed=config.seed,
        checkpoint_sha256=run.extras.get("checkpoint_sha256"),
        unet_runtime=run.extras.get("unet_runtime"),
        source=source.describe(),
        host=host_info(),
        stages=[
            StageInfo(
                name=s.name,
                inputs=list(s.inputs),
                outputs=[c.topic for c in s.recorded_outputs()],
                stateful=s.stateful,
            )
            for s in pipeline.stages
        ],
    )


#: Most processed frames between two restore points (see ``Recorder._rewind``): a frame that
#: a stage cannot process re-runs at most this many frames; the inputs of as many are held.
RESTORE_INTERVAL = 25


class _Terminate(BaseException):
    """A stop requested by a signal while the recorder could not finish the frame."""


class Recorder:
    """Writes one recording of ``source`` through the pipeline of ``stage_classes``.

    Args:
        source: frames to record.
        config: a PipelineConfig.
        out: output MCAP path.
        stage_classes: the stage table (default: the package's).
        command: the command line, for the manifest.
        force: overwrite an existing ``out``.
        live: read the source in its own thread and skip frames while the pipeline is busy.
        on_frame: called after each frame with its inputs and result (viewer, progress).
    """

    def __init__(
        self,
        source: Source,
        config: Any,
        out: Path,
        stage_classes: Sequence[type[Stage]] | None = None,
        command: str = "",
        force: bool = False,
        live: bool = False,
        on_frame: FrameCallback | None = None,
        run: RunContext | None = None,
    ) -> None:
        if stage_classes is None:
            from inseg_log.stages.table import STAGE_TABLE

            stage_classes = STAGE_TABLE
        self.source = source
        self.config = config
        self.live = live
        self.on_frame = on_frame
        self.pipeline = Pipeline(stage_classes, config, run=run)
        self.run = self.pipeline.run
        self.channels = list(SOURCE_CHANNELS) + pipeline_channels(self.pipeline)
        self.manifest = build_manifest(config, source, self.pipeline, command, self.run)
        rec = config.recorder
        self.writer = RecordingWriter(
            out, self.channels, compression=rec.compression, chunk_size=rec.chunk_size, force=force
        )
        self.writer.add_metadata(MANIFEST_METADATA, {"json": self.manifest.model_dump_json()})
        self.summary = RecordSummary(path=Path(out))
        self._lock = threading.Lock()
        self._processed_count = 0
        #: State of every stateful stage before the frames of ``_since_restore`` (taken when a
        #: snapshot is written, at most ``RESTORE_INTERVAL`` processed frames apart), and those
        #: frames' contexts and inputs: a frame a stage cannot process rewinds to it and re-runs
        #: them, instead of copying every stage's state before every frame.
        self._restore_point: dict[str, dict[str, np.ndarray]] | None = None
        self._since_restore: list[tuple[FrameContext, dict[str, Any]]] = []
        self._recorded_topics = {c.topic for c in self.pipeline.recorded_channels()}
        #: Frames submitted to the pipeline and not yet written, oldest first: context,
        #: inputs (kept for a resubmission after a rewind) and the pipeline's job.
        self._queue: deque[tuple[FrameContext, dict[str, Any], FrameJob]] = deque()
        self._since_capture = 0  # frames submitted since the last planned state capture
        self._submitted_at: dict[int, float] = {}  # frame index -> perf_counter at submission
        self._last_done: float | None = None  # perf_counter when the last frame was done
        self._writes: ThreadPoolExecutor | None = None  # the writer thread, see _complete_oldest
        self._pending: Future[None] | None = None  # the last processed frame being written
        self._closed = False
        self._stop = threading.Event()

    # -- writing ---------------------------------------------------------------------------
    def _write_raw(self, frame: Frame) -> tuple[FrameContext, dict[str, Any]]:
        ctx = FrameContext(frame.index, frame.timestamp_ns)
        try:
            messages = frame_messages(frame, self.config.camera.depth_encoding)
        except (ValueError, ArithmeticError) as exc:  # e.g. a NaN pose: bad source data
            text = str(exc).splitlines()[0] if str(exc) else ""
            raise InputError(
                f"source frame {frame.index} cannot be recorded ({type(exc).__name__}: {text}; "
                "a NaN or invalid pose, image or depth?)"
            ) from exc
        with self._lock:
            if self._closed:  # a live source thread that outlived the recording
                return ctx, messages
            for topic, message in messages.items():
                self.writer.write(topic, frame.index, frame.timestamp_ns, message)
            self.summary.frames += 1
        return ctx, messages

    def _write_status(self, ctx: FrameContext, processed: bool, reason: str = "") -> None:
        status = FrameStatus(
            header=header(ctx.index, ctx.stamp_ns), processed=processed, skip_reason=reason
        )
        with self._lock:
            if self._closed:
                return
            self.writer.write(PIPELINE_FRAME, ctx.index, ctx.stamp_ns, status)
            if processed:
                self.summary.processed += 1
            else:
                self.summary.skipped += 1

    def _submit(self, ctx: FrameContext, inputs: dict[str, Any]) -> None:
        """Start ``ctx`` in the pipeline behind the frames in flight.

        Whether its stage states are taken (a snapshot frame, or a restore point every
        ``RESTORE_INTERVAL`` frames) is decided now, counting the frames in flight as processed:
        a later frame may already be running when this one ends. If one of them is skipped
        after all, the frames behind it are submitted again and decided again.
        """
        if self._restore_point is None:  # the first frame: nothing in flight
            self._restore_point, self._since_restore = self._stage_states(), []
        self._since_capture += 1
        interval = self.config.recorder.snapshot_interval
        processed = self._processed_count + len(self._queue) + 1
        capture = bool(interval and processed % interval == 0)
        if capture or self._since_capture >= RESTORE_INTERVAL:
            capture, self._since_capture = True, 0
        self._submitted_at.setdefault(ctx.index, time.perf_counter())
        self._queue.append((ctx, inputs, self.pipeline.submit(ctx, inputs, capture)))

    def _complete_oldest(self) -> tuple[FrameContext, dict[str, Any], FrameResult | None]:
        """Wait for the oldest frame in flight and write its outputs, then its processed status
        (in the writer thread; a frame interrupted half-way is recorded as skipped instead, see
        ``run_all``). Returns its context, inputs and result.

        A frame a stage cannot process (``FrameSkipped``: no valid depth, no segments) is
        recorded as skipped with the stage's reason, and every stateful stage is put back to
        its state before the frame, as if the frame had never been offered (a replay, which
        processes only processed frames, then reproduces the run); the frames behind it are
        run again. Its result is None.
        """
        ctx, inputs, job = self._queue[0]
        try:
            result = self.pipeline.result(job)
        except FrameSkipped as exc:
            later = [(c, i) for c, i, _ in list(self._queue)[1:]]  # discarded by the pipeline
            self._queue.clear()
            self._rewind()
            self.wait_written()  # the status channel keeps frame order
            self._write_status(ctx, processed=False, reason=f"stage {exc}"[:500])
            self.summary.failed_frames.append((ctx.index, str(exc)))
            self._submitted_at.pop(ctx.index, None)
            self._since_capture = len(self._since_restore)
            for c, i in later:
                self._submit(c, i)
            return ctx, inputs, None
        self._queue.popleft()
        # A frame's time: since the previous frame was done, or since its own start when that
        # was later (frames overlap: this is the time per frame of the run, not its latency).
        done = time.perf_counter()
        started = self._submitted_at.pop(ctx.index)
        frame_ms = (done - max(started, self._last_done or started)) * 1e3
        self.summary.latency_ms.append((done - started) * 1e3)
        self._last_done = done
        self._processed_count += 1
        self._since_restore.append((ctx, inputs))
        notes = self.pipeline.frame_notes(result)
        interval = self.config.recorder.snapshot_interval
        states = None
        if job.states:
            self._restore_point, self._since_restore = job.states, []
            if interval and self._processed_count % interval == 0:
                states = job.states
        elif interval and self._processed_count % interval == 0:
            raise RuntimeError(f"frame {ctx.index}: a snapshot is due, its states were not taken")
        # Serialising, compressing and writing the frame (~8 ms a 7-Scenes frame) overlap the
        # next frames' stages in the writer thread; one frame at a time, in frame order, so
        # every channel's messages keep their order.
        # only the recorded messages go to the writer thread (not e.g. the U-Net's 20 MB a
        # frame of in-memory outputs, freed with the result)
        recorded = self._recorded_topics
        messages = [(t, m) for t, m in result.outputs().items() if t in recorded]
        messages += list(result.timing_messages().items())
        walls = [(name, run.wall_ms) for name, run in result.runs.items()]
        self.wait_written()
        self._pending = self._writer_thread().submit(
            self._write_outputs, ctx, messages, walls, states, frame_ms, notes
        )
        return ctx, inputs, result

    def _mark_unfinished(self, reason: str) -> None:
        """Record every frame still in flight as skipped with ``reason`` (after the pipeline
        has stopped running them)."""
        with suppress(Exception):
            self.pipeline.abandon()
        for ctx, _, _ in self._queue:
            self._write_status(ctx, processed=False, reason=reason)
        self._queue.clear()
        self._submitted_at.clear()

    def _write_outputs(
        self,
        ctx: FrameContext,
        messages: list[tuple[str, Any]],
        walls: list[tuple[str, float]],
        states: dict[str, dict[str, np.ndarray]] | None,
        frame_ms: float,
        notes: dict[str, str | None],
    ) -> None:
        """Write one processed frame's recorded outputs and timings (``messages``) and its
        snapshots, then its processed status (in the writer thread; see ``_complete_oldest``);
        its ``notes`` (stage -> ``frame_note``) count once the frame is written."""
        if states is not None:
            messages = messages + list(self.pipeline.snapshot_messages(ctx, states).items())
        with self._lock:
            for topic, message in messages:
                self.writer.write(topic, ctx.index, ctx.stamp_ns, message)
            self.writer.end_frame()
            for name, wall_ms in walls:
                self.summary.stage_ms.setdefault(name, []).append(wall_ms)
        self._write_status(ctx, processed=True)
        self.summary.frame_ms.append(frame_ms)
        self.summary.notes.collect(ctx.index, notes)

    def _writer_thread(self) -> ThreadPoolExecutor:
        if self._writes is None:
            self._writes = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inseg-writer")
        return self._writes

    def wait_written(self) -> None:
        """Wait until the last processed frame is written; re-raise its writing error (kept:
        every later call raises it again, so ``_drain`` reports it even after a quiet wait)."""
        if self._pending is not None:
            self._pending.result()
            self._pending = None

    def _stage_states(self) -> dict[str, dict[str, np.ndarray]]:
        """Every stateful stage's state now (the first restore point of ``_rewind``; later ones
        are taken by the pipeline as the frames run, see ``_submit``). A SLAM + label-map
        snapshot of a grown map costs several ms: one per frame was ~7 ms of the recorder's CPU.
        """
        return {stage.name: stage_state(stage) for stage in self.pipeline.stateful_stages()}

    def _rewind(self) -> None:
        """Put every stateful stage back to its state before the frame that just failed: restore
        the restore point and re-run the frames processed since (stages are deterministic, so
        this reproduces their state exactly; their outputs are not written again)."""
        assert self._restore_point is not None
        for stage in self.pipeline.stateful_stages():
            stage.restore(self._restore_point[stage.name])
        for ctx, inputs in self._since_restore:
            self.pipeline.process(ctx, inputs)

    # -- running ---------------------------------------------------------------------------
    def _on_signal(self, signum: int, frame: Any) -> None:
        if self._stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt  # second Ctrl-C: stop now
        self.summary.signal = self.summary.signal or signum
        self._stop.set()

    def run_all(self) -> RecordSummary:
        """Record until the source ends or SIGINT/SIGTERM; always leaves a finished file.

        The first SIGINT or SIGTERM asks the loop to stop after the current frame (so no message
        is cut in half); a second SIGINT interrupts at once.

        Any other error (a source that cannot be read, a stage failure, a full disk) stops the
        recording but keeps what it holds: the file is finished under its final name with every
        frame written so far (the frame being processed recorded as skipped, with the error as
        its reason), or, when the file itself cannot be written any more, ``<out>.partial`` is
        left cut after its last complete chunk for ``inseg-log recover``; an error before the
        first frame writes nothing (a file ``--force`` would have replaced stays as it was). Then
        ``RecordFailedError`` (one line naming the kept file) is raised.
        """
        # The objects alive now (modules, the network, the stage tables) stay for the whole run:
        # out of the cyclic collector's generations, a full collection no longer walks them
        # (~100 ms per full collection mid-recording otherwise, a frame-time spike). Undone
        # when the frames are done.
        gc.freeze()
        previous: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, self._on_signal)
        t0 = time.perf_counter()
        failure: BaseException | None = None
        try:
            try:
                if self.live:
                    self._run_live()
                else:
                    self._run_offline()
            finally:
                self._drain()
        except (KeyboardInterrupt, _Terminate):
            self._stop.set()
        except BaseException as exc:
            failure = exc
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            gc.unfreeze()  # back to the oldest generation: collected as usual after the run
        if failure is not None:
            self._fail(failure, t0)
        self.summary.interrupted = self._stop.is_set()
        if self._queue:  # interrupted inside the pipeline: outputs incomplete
            self._mark_unfinished("interrupted")
        try:
            self.pipeline.close()
        except Exception as exc:
            self._fail(exc, t0)
        try:
            self._finish(t0)
        except Exception as exc:  # e.g. the disk filled up while writing the index
            self._fail(exc, t0)
        return self.summary

    def _drain(self) -> None:
        """Finish writing the last processed frame and stop the writer thread; its writing
        error, if any, is raised (after the thread has stopped)."""
        try:
            self.wait_written()
        finally:
            if self._writes is not None:
                self._writes.shutdown(wait=True)
                self._writes = None

    def _finish(self, t0: float, failed: str = "") -> Path:
        self.summary.wall_s = time.perf_counter() - t0
        meta = {
            "frames": str(self.summary.frames),
            "processed": str(self.summary.processed),
            "skipped": str(self.summary.skipped),
            "interrupted": str(self.summary.interrupted),
        }
        meta.update(frame_timing_metadata(self.summary.frame_ms))  # per-frame median, warm-up
        meta.update(self.summary.notes.to_metadata())
        if failed:
            meta["failed"] = failed
        self.writer.add_metadata(SUMMARY_METADATA, meta)
        with self._lock:
            self._closed = True
            path = self.writer.finish()
        self.summary.bytes = path.stat().st_size
        self.summary.channels = [c.topic for c in self.channels]
        return path

    def _fail(self, failure: BaseException, t0: float) -> None:
        """Keep what was recorded after ``failure``, then raise RecordFailedError."""
        reason = _one_line(failure)
        code = failure.exit_code if isinstance(failure, InsegError) else 1
        if isinstance(failure, SourceError):  # bad input, as when the first frame fails
            code = 2
        self.summary.failed = reason
        if self._queue and self.writer.broken is None:
            with suppress(Exception):
                self._mark_unfinished(f"failed: {reason}")
        with suppress(Exception):  # a second error while cleaning up must not hide the first
            self.pipeline.close()
        with self._lock:  # a live source's thread may still be writing frames
            kept = self.summary.frames
            if kept == 0:  # nothing of this run to keep: leave no empty file (nor replace one)
                self._closed = True
                self.writer.abort()
        if kept == 0:
            existing = self.writer.path.exists()
            raise RecordFailedError(
                f"{reason}; recording stopped before its first frame, nothing written"
                + (f" ({self.writer.path} is unchanged)" if existing else ""),
                exit_code=code,
            ) from failure
        if self.writer.broken is None:
            try:
                path = self._finish(t0, failed=reason)
            except Exception:
                path = None
            if path is not None:
                raise RecordFailedError(
                    f"{reason}; recording stopped, {kept} frames kept in {path}",
                    kept=str(path),
                    exit_code=code,
                ) from failure
        with self._lock:
            self._closed = True
            partial = self.writer.keep_partial()
        raise RecordFailedError(
            f"{reason}; recording stopped, the frames written so far are in {partial}: "
            f"run `inseg-log recover {partial} -o FIXED.mcap`",
            kept=str(partial),
            exit_code=code,
        ) from failure

    def _run_offline(self) -> None:
        depth = self.config.recorder.frames_in_flight
        frames = _prefetched(self.source, depth=2)
        source_error: Exception | None = None
        try:
            while not self._stop.is_set():
                try:
                    raw = self._write_raw(next(frames))
                except StopIteration:
                    break
                except Exception as exc:  # a frame the source cannot give: keep those before it
                    source_error = exc
                    break
                self._submit(*raw)
                while len(self._queue) >= depth:
                    self._deliver(*self._complete_oldest())
            # the source ended, failed or a stop was asked: finish the frames running
            while self._queue:
                self._deliver(*self._complete_oldest())
        finally:
            frames.close()
        if source_error is not None:
            raise source_error

    def _deliver(
        self, ctx: FrameContext, inputs: dict[str, Any], result: FrameResult | None
    ) -> None:
        if self.on_frame is not None and result is not None:
            self.on_frame(ctx, inputs, result)

    def _run_live(self) -> None:
        slot: list[tuple[FrameContext, dict[str, Any]]] = []
        cond = threading.Condition()
        done = threading.Event()
        errors: list[BaseException] = []

        def read() -> None:
            try:
                for frame in self.source:
                    if done.is_set() or self._stop.is_set():
                        break
                    ctx, inputs = self._write_raw(frame)
                    with cond:
                        if slot:
                            dropped, _ = slot.pop()
                            self._write_status(dropped, processed=False, reason="pipeline busy")
                        slot.append((ctx, inputs))
                        cond.notify()
            except BaseException as exc:  # reported in the main thread
                errors.append(exc)
            finally:
                done.set()
                with cond:
                    cond.notify()

        reader = threading.Thread(target=read, name="inseg-source", daemon=True)
        reader.start()
        depth = self.config.recorder.frames_in_flight
        try:
            while not self._stop.is_set():
                with cond:
                    # wait for a new frame, unless frames in flight can be finished meanwhile
                    while not slot and not self._queue and not done.is_set():
                        if self._stop.is_set():
                            break
                        cond.wait(timeout=0.1)
                    newest = slot.pop() if slot and not self._stop.is_set() else None
                if newest is not None:
                    self._submit(*newest)
                elif not self._queue:
                    break  # the source ended (or a stop was asked) and nothing is in flight
                if newest is None or len(self._queue) >= depth:
                    self._deliver(*self._complete_oldest())
            while self._queue:  # a stop was asked: finish the frames running
                self._deliver(*self._complete_oldest())
        finally:
            done.set()
            reader.join(timeout=10.0)
            with suppress(Exception):  # statuses in frame order; an error is raised by _drain
                self.wait_written()
            with cond:  # a frame still waiting when the recording stops was not processed
                for ctx, _ in slot:
                    self._write_status(ctx, processed=False, reason="recording stopped")
                slot.clear()
        if errors:
            raise errors[0]


def _prefetched(source: Iterable[Frame], depth: int) -> Iterator[Frame]:
    """Iterate ``source`` in a helper thread, ``depth`` frames ahead (rendering or decoding the
    next frame overlaps with the pipeline; the frames and their order are unchanged)."""
    queue: Queue[tuple[Frame | None, BaseException | None]] = Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: tuple[Frame | None, BaseException | None]) -> bool:
        """Queue ``item`` unless the consumer has stopped; False when it has."""
        while not stop.is_set():
            try:
                queue.put(item, timeout=0.1)
                return True
            except Full:
                continue
        return False

    def produce() -> None:
        try:
            for frame in source:
                if not put((frame, None)):
                    return
            put((None, None))
        except BaseException as exc:  # handed to the consumer
            put((None, exc))

    thread = threading.Thread(target=produce, name="inseg-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            frame, error = queue.get()
            if error is not None:
                raise error
            if frame is None:
                return
            yield frame
    finally:
        stop.set()
        thread.join(timeout=5.0)


def _one_line(exc: BaseException) -> str:
    """An exception as one short line (OSErrors without their errno tuple)."""
    if isinstance(exc, OSError):
        from inseg_log.errors import os_error_line

        return os_error_line(exc)
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, InsegError | SourceError):  # one-line messages that name the file
        return text or type(exc).__name__
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def record(source: Source, config: Any, out: Path, **kwargs: Any) -> RecordSummary:
    """Record ``source`` through the pipeline into ``out``; see ``Recorder``."""
    return Recorder(source, config, out, **kwargs).run_all()
