"""The pipeline: a declarative table of stages, run frame by frame.

Stages whose inputs are ready run concurrently (in threads) when the config allows it; each stage
sees only its declared inputs and its own state, so the outputs do not depend on the schedule.
"""

from __future__ import annotations

import time
from collections.abc import Collection, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

from inseg_log.arrays import header, pack_array
from inseg_log.camera import SOURCE_TOPICS
from inseg_log.errors import ConfigError, FrameSkipped, RecordingError
from inseg_log.schemas.inseg.v1.common_pb2 import NamedArray
from inseg_log.schemas.inseg.v1.pipeline_pb2 import StageTiming, StateSnapshot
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
    """

    def __init__(
        self,
        stage_classes: Sequence[type[Stage]],
        config: Any,
        run: RunContext | None = None,
        only: Collection[str] | None = None,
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
        self._executor = ThreadPoolExecutor(max_workers=workers) if workers > 1 else None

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

    # -- running ---------------------------------------------------------------------------
    def process(self, frame: FrameContext, inputs: Mapping[str, Any]) -> FrameResult:
        """Run every included stage on one frame; ``inputs`` holds the external inputs."""
        available: dict[str, Any] = dict(inputs)
        missing = [t for t in self.external_inputs() if t not in available]
        if missing:
            raise RecordingError(
                f"frame {frame.index}: missing input channels {', '.join(missing)}"
            )
        result = FrameResult(frame)
        if self._executor is None:
            for stage in self.stages:
                run = self._run_stage(stage, frame, available)
                available.update(run.outputs)
                result.runs[stage.name] = run
            return result

        pending = list(self.stages)
        running: dict[Future[StageRun], Stage] = {}
        finished: dict[str, StageRun] = {}
        try:
            while pending or running:
                for stage in list(pending):
                    if self._deps[stage.name] <= finished.keys():
                        pending.remove(stage)
                        running[
                            self._executor.submit(self._run_stage, stage, frame, dict(available))
                        ] = stage
                if not running:  # cannot happen for a table in topological order
                    raise RuntimeError(f"stages {[s.name for s in pending]} wait on each other")
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in done:
                    stage = running.pop(future)
                    run = future.result()
                    finished[stage.name] = run
                    available.update(run.outputs)
        except BaseException:
            wait(running)  # no stage keeps changing its state after the frame has failed
            raise
        for stage in self.stages:
            result.runs[stage.name] = finished[stage.name]
        return result

    def _run_stage(
        self, stage: Stage, frame: FrameContext, available: Mapping[str, Any]
    ) -> StageRun:
        view = {t: available[t] for t in stage.inputs}
        for topic in getattr(stage, "optional_inputs", ()):
            if topic in available:
                view[topic] = available[topic]
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        try:
            outputs = stage.step(frame, view)
        except ValueError as exc:  # a frame this stage cannot process (no depth, no segments)
            raise FrameSkipped(stage.name, str(exc).splitlines()[0] if str(exc) else "") from exc
        cpu_ms = (time.thread_time() - cpu0) * 1e3
        wall_ms = (time.perf_counter() - wall0) * 1e3
        declared = {c.topic for c in stage.outputs}
        unknown = set(outputs) - declared
        if unknown:
            raise RuntimeError(f"stage {stage.name} produced undeclared topics {sorted(unknown)}")
        return StageRun(outputs=outputs, wall_ms=wall_ms, cpu_ms=cpu_ms)

    # -- state -----------------------------------------------------------------------------
    def snapshot_messages(
        self, frame: FrameContext, states: Mapping[str, Mapping[str, Any]] | None = None
    ) -> dict[str, StateSnapshot]:
        """A StateSnapshot per stateful stage, holding its state after ``frame`` (``states``:
        stage name -> its ``snapshot()`` when the caller already took them)."""
        messages = {}
        for stage in self.stateful_stages():
            state = stage.snapshot() if states is None else states[stage.name]
            messages[snapshot_topic(stage.name)] = StateSnapshot(
                header=header(frame.index, frame.stamp_ns),
                stage=stage.name,
                arrays=[NamedArray(name=k, array=pack_array(v)) for k, v in sorted(state.items())],
            )
        return messages

    def close(self) -> None:
        try:
            for stage in self.stages:
                stage.close()
        finally:
            if self._executor is not None:
                self._executor.shutdown(wait=True)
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
