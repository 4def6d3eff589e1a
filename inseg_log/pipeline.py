"""The pipeline: a declarative table of stages, run frame by frame.

Stages whose inputs are ready run concurrently (in threads) when the config allows it; each stage
sees only its declared inputs and its own state, so the outputs do not depend on the schedule.

Frames overlap too (``Pipeline.submit``): a stage may run on frame i+1 as soon as its inputs of
frame i+1 are ready and it has finished frame i, so SLAM, SLIC and the U-Net of the next frame
run while the label map, GOOD, the feature update and the clustering finish this one. Every stage
still sees its frames one at a time and in order, so its state and outputs are those of the
frame-by-frame run.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable, Collection, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from inseg_log.arrays import header
from inseg_log.camera import SOURCE_TOPICS
from inseg_log.errors import ConfigError, FrameSkipped, RecordingError
from inseg_log.schemas.inseg.v1.pipeline_pb2 import StageTiming, StateSnapshot
from inseg_log.snapshot_wire import SerializedStateSnapshot, serialized_state_snapshot
from inseg_log.stage import Channel, FrameContext, RunContext, Stage

PIPELINE_FRAME = "/pipeline/frame"


def timing_topic(stage: str) -> str:
    return f"/timing/{stage}"


def snapshot_topic(stage: str) -> str:
    return f"/snapshot/{stage}"


@dataclass
class StageRun:
    """Outcome of one stage on one frame."""

    outputs: dict[str, Any]
    wall_ms: float
    cpu_ms: float


@dataclass
class FrameResult:
    """Outputs of every stage for one frame, in table order."""

    frame: FrameContext
    runs: dict[str, StageRun] = field(default_factory=dict)

    def outputs(self) -> dict[str, Any]:
        merged: dict[str, Any] = {}
        for run in self.runs.values():
            merged.update(run.outputs)
        return merged

    def timing_messages(self) -> dict[str, StageTiming]:
        return {
            timing_topic(name): StageTiming(
                header=header(self.frame.index, self.frame.stamp_ns),
                stage=name,
                wall_ms=run.wall_ms,
                cpu_ms=run.cpu_ms,
            )
            for name, run in self.runs.items()
        }


@dataclass
class FrameJob:
    """One frame in flight through the pipeline (``Pipeline.submit``; ``Pipeline.result``).

    Attributes:
        frame: the frame.
        available: the frame's external inputs and the outputs of its finished stages.
        capture_states: take every stateful stage's state right after its step on this frame.
        finished: stage name -> its run, for the stages done.
        started: stages submitted to a worker (or done).
        states: stage name -> its state after this frame (``capture_states`` only).
        failure: the first error of a stage on this frame.
    """

    frame: FrameContext
    available: dict[str, Any]
    capture_states: bool = False
    serial: int = 0  # submission order (the workers' priority)
    finished: dict[str, StageRun] = field(default_factory=dict)
    started: set[str] = field(default_factory=set)
    states: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    failure: BaseException | None = None
    preparing: set[str] = field(default_factory=set)  # prepare-ahead tasks submitted
    prepared: dict[str, tuple[Any, float, float]] = field(default_factory=dict)  # value, ms


class StageWorkers:
    """Worker threads that run the most urgent ready stage first: the oldest frame's, then by
    the pipeline's rank of its stages (table order, or the critical path first: see
    ``recorder.schedule``). (A first-in first-out pool lets the next frame's network, SLAM and
    SLIC hold every worker while this frame's label map, GOOD, features and clustering wait.)

    Args:
        count: threads.
    """

    def __init__(self, count: int) -> None:
        self._heap: list[tuple[tuple[int, int], int, Callable[[], None]]] = []
        self._cv = threading.Condition()
        self._closed = False
        self._order = itertools.count()
        self._threads = [
            threading.Thread(target=self._loop, name=f"inseg-stage-{i}", daemon=True)
            for i in range(count)
        ]
        for thread in self._threads:
            thread.start()

    def submit(self, priority: tuple[int, int], task: Callable[[], None]) -> None:
        """Queue ``task`` (it must not raise); lower ``priority`` runs first."""
        with self._cv:
            if self._closed:
                raise RuntimeError("the stage workers are shut down")
            heapq.heappush(self._heap, (priority, next(self._order), task))
            self._cv.notify()

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._heap and not self._closed:
                    self._cv.wait()
                if not self._heap:
                    return
                _, _, task = heapq.heappop(self._heap)
            task()

    def shutdown(self) -> None:
        """Run what is queued, then stop the threads."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        for thread in self._threads:
            thread.join()


#: ``FrameJob.prepared`` value of a prepare that failed (the step runs without it).
_UNPREPARED = object()


def has_prepare(stage: Stage) -> bool:
    """Whether ``stage`` splits its step into a pure part and the rest (optional protocol):

    - ``prepare(frame, inputs)`` returns a value computed from this frame's inputs alone (no
      state the stage's steps change; it may keep a derived cache that cannot change a result),
      safe to call from any thread, concurrently with the stage's steps of other frames and
      other ``prepare`` calls;
    - ``step_prepared(frame, inputs, value)`` returns exactly what ``step(frame, inputs)``
      returns.

    A pipeline built with ``prepare_ahead`` runs ``prepare`` for the frames in flight as soon
    as their inputs are ready, then the steps in frame order (replays: the pure clustering of
    the next frames runs beside this frame's tracker)."""
    return callable(getattr(stage, "prepare", None)) and callable(
        getattr(stage, "step_prepared", None)
    )


def stage_state(stage: Stage) -> dict[str, np.ndarray]:
    """``stage``'s state now, as arrays the stage will not modify (views into live state are
    copied; the shipped stages already return copies, as replay snapshots need)."""
    return {
        k: v if isinstance(v, np.ndarray) and v.base is None else np.array(v, copy=True)
        for k, v in stage.snapshot().items()
    }


def producers(stage_classes: Sequence[type[Stage]]) -> dict[str, type[Stage]]:
    """Map each output topic to the stage class that produces it."""
    table: dict[str, type[Stage]] = {}
    for cls in stage_classes:
        for channel in cls.outputs:
            if channel.topic in table or channel.topic in SOURCE_TOPICS:
                raise ValueError(f"topic {channel.topic} is produced twice")
            table[channel.topic] = cls
    return table


def stage_names(stage_classes: Sequence[type[Stage]]) -> list[str]:
    return [cls.name for cls in stage_classes]


def downstream_of(stage_classes: Sequence[type[Stage]], first: str) -> list[type[Stage]]:
    """``first`` and every stage after it in the table."""
    names = stage_names(stage_classes)
    if first not in names:
        raise ConfigError(f"unknown stage {first!r}; known stages: {', '.join(names)}")
    return list(stage_classes[names.index(first) :])


class Pipeline:
    """Runs a subset of the stage table over frames.

    Args:
        stage_classes: the stage table (rows in topological order).
        config: a PipelineConfig.
        run: shared run context; built from ``config`` when omitted.
        only: names of the stages to instantiate (default: all). Inputs of these stages that no
            included stage produces must be supplied to ``process`` (from a source or a recording).
        prepare_ahead: run the pure part of stages that have one (``Stage.prepare``, see
            :func:`has_prepare`) for a frame as soon as its inputs are ready, without waiting
            for the stage's earlier frames (replays; a recording's cores are busy anyway).
    """

    def __init__(
        self,
        stage_classes: Sequence[type[Stage]],
        config: Any,
        run: RunContext | None = None,
        only: Collection[str] | None = None,
        prepare_ahead: bool = False,
    ) -> None:
        from inseg_log.determinism import configure_threads

        configure_threads(config.recorder.threads)
        self.config = config
        self.run = run or RunContext(config=config)
        self.table = tuple(stage_classes)
        self._producer = producers(self.table)
        selected = [cls for cls in self.table if only is None or cls.name in only]
        self.stages: list[Stage] = [
            cls(getattr(config, cls.config_key), self.run) for cls in selected
        ]
        self._by_name = {stage.name: stage for stage in self.stages}
        self._deps: dict[str, set[str]] = {}
        for stage in self.stages:
            self._deps[stage.name] = {
                self._producer[t].name
                for t in self._all_inputs(stage)
                if t in self._producer and self._producer[t].name in self._by_name
            }
        workers = config.recorder.workers if config.recorder.concurrent else 1
        self._executor = StageWorkers(workers) if workers > 1 else None
        self._ahead = (
            {s.name for s in self.stages if has_prepare(s)}
            if prepare_ahead and self._executor is not None
            else set()
        )
        self._cond = threading.Condition()  # guards the frames in flight (re-entrant lock)
        self._jobs: list[FrameJob] = []  # in flight, oldest first
        self._running = 0  # stage runs handed to the workers and not done
        self._serials = itertools.count()
        self._order = {stage.name: i for i, stage in enumerate(self.stages)}
        # Order of a frame's ready stages: table order, or (``recorder.schedule =
        # "critical_path"``) the longest remaining path first, by each stage's thread CPU
        # (an exponential moving average, prepare-ahead part included, re-ranked as frames end).
        # Scheduling only: outputs never depend on it.
        self._critical_path = config.recorder.schedule == "critical_path"
        self._cost: dict[str, float] = {}
        self._rank = dict(self._order)
        self._readers = {
            s.name: [n for n, deps in self._deps.items() if s.name in deps] for s in self.stages
        }

    @staticmethod
    def _all_inputs(stage: Stage | type[Stage]) -> tuple[str, ...]:
        return tuple(stage.inputs) + tuple(getattr(stage, "optional_inputs", ()))

    # -- what the pipeline needs and writes -------------------------------------------------
    def external_inputs(self) -> list[str]:
        """Topics the included stages read that no included stage produces."""
        produced = {c.topic for s in self.stages for c in s.outputs}
        needed: list[str] = []
        for stage in self.stages:
            for topic in stage.inputs:
                if topic not in produced and topic not in needed:
                    needed.append(topic)
        return needed

    def recorded_channels(self) -> list[Channel]:
        """Every channel the included stages write, in table order."""
        return [c for stage in self.stages for c in stage.recorded_outputs()]

    def stateful_stages(self) -> list[Stage]:
        return [s for s in self.stages if s.stateful]

    def stage(self, name: str) -> Stage:
        return self._by_name[name]

    def frame_notes(self, result: FrameResult) -> dict[str, str | None]:
        """Stage name -> its ``frame_note`` on the frame of ``result`` (None: nothing to say)."""
        return {
            name: self._by_name[name].frame_note(run.outputs) for name, run in result.runs.items()
        }

    # -- running ---------------------------------------------------------------------------
    def process(self, frame: FrameContext, inputs: Mapping[str, Any]) -> FrameResult:
        """Run every included stage on one frame; ``inputs`` holds the external inputs."""
        if self._jobs:
            raise RuntimeError("process() while frames are in flight; use result()")
        return self.result(self.submit(frame, inputs))

    def submit(
        self, frame: FrameContext, inputs: Mapping[str, Any], capture_states: bool = False
    ) -> FrameJob:
        """Start ``frame`` behind the frames in flight; ``result`` returns it (in order).

        With ``capture_states`` every stateful stage's state is taken right after its step on
        this frame, before it starts the next one (``FrameJob.states``: a snapshot or restore
        point of exactly this frame while later frames are already running). A frame submitted
        behind a failed one never starts (``result`` of the failed one discards it).
        """
        available: dict[str, Any] = dict(inputs)
        missing = [t for t in self.external_inputs() if t not in available]
        if missing:
            raise RecordingError(
                f"frame {frame.index}: missing input channels {', '.join(missing)}"
            )
        job = FrameJob(frame, available, capture_states, serial=next(self._serials))
        with self._cond:
            self._jobs.append(job)
            if self._executor is None:
                self._run_sequentially(job)
            else:
                self._schedule()
        return job

    def in_flight(self) -> list[FrameContext]:
        """The frames submitted and not yet returned by ``result``, oldest first."""
        with self._cond:
            return [job.frame for job in self._jobs]

    def result(self, job: FrameJob) -> FrameResult:
        """Wait for ``job`` (the oldest frame in flight) and return its outputs.

        When a stage failed on it, wait until no stage runs any more, discard it and every frame
        submitted after it (their stages saw state this frame changed: the caller resubmits
        them, after putting the stages back), and raise the stage's error.
        """
        with self._cond:
            if not self._jobs or self._jobs[0] is not job:
                raise RuntimeError("result() must be asked for the oldest frame in flight")
            while not self._done(job):
                self._cond.wait()
            if job.failure is None:
                self._jobs.pop(0)
                result = FrameResult(job.frame)
                for stage in self.stages:
                    result.runs[stage.name] = job.finished[stage.name]
                return result
            self._jobs.clear()
        raise job.failure

    def abandon(self) -> None:
        """Stop starting stages, wait for the running ones and discard every frame in flight
        (an interrupted or failed recording; the recorder marks those frames skipped)."""
        with self._cond:
            stop = RuntimeError("abandoned")
            for job in self._jobs:
                job.failure = job.failure or stop
            while self._running:
                self._cond.wait()
            self._jobs.clear()

    def stream(
        self, frames: Iterable[tuple[FrameContext, Mapping[str, Any]]], depth: int | None = None
    ) -> Iterator[FrameResult]:
        """Results of ``frames`` in order, ``depth`` frames in flight (default: the config's
        ``recorder.frames_in_flight``); a stage's error is raised at its frame."""
        depth = max(1, depth or self.config.recorder.frames_in_flight)
        window: list[FrameJob] = []
        for frame, inputs in frames:
            window.append(self.submit(frame, inputs))
            if len(window) >= depth:
                yield self.result(window.pop(0))
        while window:
            yield self.result(window.pop(0))

    def _done(self, job: FrameJob) -> bool:
        if job.failure is not None:
            return self._running == 0
        return len(job.finished) == len(self.stages)

    def _run_sequentially(self, job: FrameJob) -> None:
        """One worker: run ``job``'s stages now, in table order (under ``_cond``)."""
        if any(j.failure is not None for j in self._jobs):
            return  # behind a failed frame: never started
        for stage in self.stages:
            try:
                run = self._run_stage(stage, job.frame, self._view(stage, job.available))
                if job.capture_states and stage.stateful:
                    job.states[stage.name] = stage_state(stage)
            except BaseException as exc:
                job.failure = exc
                return
            job.finished[stage.name] = run
            job.available.update(run.outputs)

    def _schedule(self) -> None:
        """Hand every stage run that is ready to the workers (under ``_cond``).

        Ready: its inputs of that frame are done, it has finished every earlier frame in
        flight, and no frame up to this one has failed.
        """
        assert self._executor is not None
        for index, job in enumerate(self._jobs):
            if job.failure is not None:
                return
            earlier = self._jobs[:index]
            for stage in self.stages:
                name = stage.name
                if name in job.started or not self._deps[name] <= job.finished.keys():
                    continue
                if name in self._ahead and name not in job.prepared:
                    if name not in job.preparing:  # its pure part: no wait for earlier frames
                        self._executor.submit(
                            (job.serial, self._rank[name]),
                            partial(self._prepare, job, stage, self._view(stage, job.available)),
                        )
                        job.preparing.add(name)
                        self._running += 1
                    continue
                if any(name not in prior.finished for prior in earlier):
                    continue
                view = self._view(stage, job.available)
                self._executor.submit(
                    (job.serial, self._rank[name]), partial(self._run_job_stage, job, stage, view)
                )
                job.started.add(name)
                self._running += 1

    def _prepare(self, job: FrameJob, stage: Stage, view: dict[str, Any]) -> None:
        """Run ``stage.prepare`` on one frame (in a worker) and keep its result for the step.
        An error is not the frame's: the step then runs without it and meets the error itself
        (a skipped frame is named by the step, as without preparing)."""
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        try:
            value: Any = stage.prepare(job.frame, view)  # type: ignore[attr-defined]
        except BaseException:  # never lose the worker: the step meets the error itself
            value = _UNPREPARED
        cpu_ms = (time.thread_time() - cpu0) * 1e3
        wall_ms = (time.perf_counter() - wall0) * 1e3
        with self._cond:
            try:
                self._running -= 1
                job.prepared[stage.name] = (value, wall_ms, cpu_ms)
                self._schedule()
            except BaseException as exc:  # e.g. workers shut down: fail the frame, never hang
                job.failure = job.failure or exc
            finally:
                self._cond.notify_all()

    def _run_job_stage(self, job: FrameJob, stage: Stage, view: dict[str, Any]) -> None:
        """Run one stage on one frame (in a worker), then record it (``_on_done``)."""
        run, error = None, None
        try:
            run = self._run_stage(stage, job.frame, view, job.prepared.pop(stage.name, None))
            if job.capture_states and stage.stateful:  # before it can start the next frame
                job.states[stage.name] = stage_state(stage)
        except BaseException as exc:
            error = exc
        self._on_done(job, stage, run, error)

    def _on_done(
        self, job: FrameJob, stage: Stage, run: StageRun | None, error: BaseException | None
    ) -> None:
        """A stage run ended (in its worker): record it and start what it made ready."""
        with self._cond:
            try:
                self._running -= 1
                if error is not None or run is None:
                    job.failure = job.failure or error or RuntimeError("no result")
                else:
                    job.finished[stage.name] = run
                    job.available.update(run.outputs)
                    if self._critical_path:
                        self._update_rank(stage.name, run.cpu_ms, len(job.finished))
                self._schedule()
            except BaseException as exc:  # e.g. workers shut down: fail the frame, never hang
                job.failure = job.failure or exc
            finally:
                self._cond.notify_all()

    def _update_rank(self, name: str, cpu_ms: float, finished: int) -> None:
        """Fold one run's thread CPU into the stage's cost (an exponential moving average, weight
        0.1, seeded by its first run); once a frame has finished
        every stage, re-rank: a stage's path is its cost plus the longest path of the stages
        that read its outputs (ties: table order). Under ``_cond``."""
        old = self._cost.get(name)
        self._cost[name] = cpu_ms if old is None else 0.9 * old + 0.1 * cpu_ms
        if finished < len(self.stages):
            return
        path: dict[str, float] = {}
        for stage in reversed(self.stages):  # readers come after the stages they read
            path[stage.name] = self._cost.get(stage.name, 0.0) + max(
                (path[n] for n in self._readers[stage.name]), default=0.0
            )
        ranked = sorted(self._order, key=lambda n: (-path[n], self._order[n]))
        self._rank = {n: i for i, n in enumerate(ranked)}

    def _view(self, stage: Stage, available: Mapping[str, Any]) -> dict[str, Any]:
        view = {t: available[t] for t in stage.inputs}
        for topic in getattr(stage, "optional_inputs", ()):
            if topic in available:
                view[topic] = available[topic]
        return view

    def _run_stage(
        self,
        stage: Stage,
        frame: FrameContext,
        view: Mapping[str, Any],
        prepared: tuple[Any, float, float] | None = None,
    ) -> StageRun:
        """One step; with ``prepared`` (``Stage.prepare``'s value and its wall and CPU ms,
        counted in the stage's time) the stage finishes from it (``Stage.step_prepared``)."""
        if prepared is not None and prepared[0] is _UNPREPARED:
            prepared = None  # the prepare failed: the step meets the error itself
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        try:
            if prepared is not None:
                outputs = stage.step_prepared(frame, view, prepared[0])  # type: ignore[attr-defined]
            else:
                outputs = stage.step(frame, view)
        except ValueError as exc:  # a frame this stage cannot process (no depth, no segments)
            raise FrameSkipped(stage.name, str(exc).splitlines()[0] if str(exc) else "") from exc
        cpu_ms = (time.thread_time() - cpu0) * 1e3
        wall_ms = (time.perf_counter() - wall0) * 1e3
        if prepared is not None:
            wall_ms, cpu_ms = wall_ms + prepared[1], cpu_ms + prepared[2]
        declared = {c.topic for c in stage.outputs}
        unknown = set(outputs) - declared
        if unknown:
            raise RuntimeError(f"stage {stage.name} produced undeclared topics {sorted(unknown)}")
        return StageRun(outputs=outputs, wall_ms=wall_ms, cpu_ms=cpu_ms)

    # -- state -----------------------------------------------------------------------------
    def snapshot_messages(
        self, frame: FrameContext, states: Mapping[str, Mapping[str, Any]] | None = None
    ) -> dict[str, SerializedStateSnapshot]:
        """A StateSnapshot per stateful stage, holding its state after ``frame`` (``states``:
        stage name -> its ``snapshot()`` when the caller already took them), serialized with
        one copy of each array (``inseg_log.snapshot_wire``; the writer takes it as a message,
        and its attributes read like one)."""
        messages = {}
        for stage in self.stateful_stages():
            state = stage.snapshot() if states is None else states[stage.name]
            messages[snapshot_topic(stage.name)] = serialized_state_snapshot(
                frame.index, frame.stamp_ns, stage.name, state
            )
        return messages

    def close(self) -> None:
        if self._jobs:
            self.abandon()
        try:
            for stage in self.stages:
                stage.close()
        finally:
            if self._executor is not None:
                self._executor.shutdown()
                self._executor = None

    def __enter__(self) -> Pipeline:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def pipeline_channels(pipeline: Pipeline) -> list[Channel]:
    """All channels a recording of ``pipeline`` holds besides the source ones."""
    from inseg_log.schemas.inseg.v1.pipeline_pb2 import FrameStatus

    channels = [Channel(PIPELINE_FRAME, FrameStatus, doc="processed or skipped, per source frame")]
    channels += pipeline.recorded_channels()
    channels += [
        Channel(timing_topic(s.name), StageTiming, doc=f"time of stage {s.name}", view="timing")
        for s in pipeline.stages
    ]
    channels += [
        Channel(snapshot_topic(s.name), StateSnapshot, doc=f"state of stage {s.name}")
        for s in pipeline.stateful_stages()
    ]
    return channels
