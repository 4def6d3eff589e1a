"""Stage contract and scheduler: dependency order, concurrency without effect on outputs,
snapshots that restore bit for bit."""

from __future__ import annotations

import itertools
import time
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import pytest

from inseg_log.arrays import header, pack_array, unpack_array
from inseg_log.camera import frame_messages
from inseg_log.pipeline import Pipeline, downstream_of, producers
from inseg_log.schemas.inseg.v1.geometry_pb2 import Superpixels
from inseg_log.stage import Channel, FrameContext, Stage

from stages_for_tests import (
    TEST_TABLE,
    ColorMean,
    Combine,
    DepthSum,
    MeanConfig,
    TinySource,
    make_config,
)


def _run(config, frames: int = 5) -> list[dict[str, bytes]]:
    out = []
    with Pipeline(TEST_TABLE, config) as pipeline:
        for frame in TinySource(frames):
            ctx = FrameContext(frame.index, frame.timestamp_ns)
            result = pipeline.process(ctx, frame_messages(frame, "16UC1"))
            out.append({t: m.SerializeToString() for t, m in result.outputs().items()})
    return out


def _submit_all(pipeline: Pipeline, frames: list) -> list:
    """Submit every source frame at once (they all run in flight); returns the jobs."""
    return [
        pipeline.submit(FrameContext(f.index, f.timestamp_ns), frame_messages(f, "16UC1"))
        for f in frames
    ]


def _streamed(frames: list, overrides: tuple[str, ...]) -> list[dict[str, bytes]]:
    """Serialized outputs of ``frames`` streamed through the test table (frames in flight)."""
    with Pipeline(TEST_TABLE, make_config(overrides)) as pipeline:
        items = (
            (FrameContext(f.index, f.timestamp_ns), frame_messages(f, "16UC1")) for f in frames
        )
        return [
            {t: m.SerializeToString() for t, m in r.outputs().items()}
            for r in pipeline.stream(items)
        ]


def test_concurrent_schedule_gives_the_sequential_outputs() -> None:
    sequential = _run(make_config(("recorder.concurrent=false",)))
    concurrent = _run(
        make_config(
            (
                "recorder.concurrent=true",
                "recorder.workers=3",
                "colormean.delay_s=0.01",
                "depthsum.delay_s=0.01",
            )
        )
    )
    assert sequential == concurrent
    combined = unpack_array(
        __import__("inseg_log.schemas.inseg.v1.geometry_pb2", fromlist=["x"])
        .Superpixels.FromString(concurrent[-1]["/test/combine"])
        .mean_lab
    )
    assert combined.shape == (4,) and combined[3] > 0


def test_critical_path_schedule_gives_the_table_schedule_outputs() -> None:
    """Only the order in which workers pick ready stages changes: outputs do not (frames in
    flight, fewer workers than ready stages, a slow stage that the critical path reorders)."""
    frames = list(TinySource(8))

    def outputs(*overrides: str) -> list[dict[str, bytes]]:
        return _streamed(frames, overrides)

    sequential = outputs("recorder.concurrent=false")
    table = outputs("recorder.schedule=table", "recorder.workers=3", "recorder.frames_in_flight=3")
    critical = outputs(
        "recorder.schedule=critical_path",
        "recorder.workers=2",
        "recorder.frames_in_flight=3",
        "depthsum.delay_s=0.01",
    )
    assert sequential == table == critical and len(critical) == len(frames)


def _longest_path(name: str, cost: dict[str, float], deps: dict[str, set[str]]) -> float:
    """Every path from ``name`` to a stage nobody reads, enumerated: the costliest one."""
    readers = [n for n, d in deps.items() if name in d]
    return cost[name] + max((_longest_path(r, cost, deps) for r in readers), default=0.0)


def test_critical_path_ranks_the_longest_remaining_cpu_first() -> None:
    from inseg_log.config import build_config
    from inseg_log.stages.table import STAGE_TABLE

    cost = {"surface": 1.4, "slam": 24.0, "slic": 15.0, "merge": 2.5, "segmap": 12.7,
            "unet": 19.5, "entropy": 2.4, "pool": 2.4, "good": 4.6, "features": 2.4,
            "cluster": 4.8}  # fmt: skip
    with Pipeline(STAGE_TABLE, build_config(overrides=["recorder.schedule=critical_path"])) as p:
        names = [s.name for s in p.stages]
        assert p._rank == {n: i for i, n in enumerate(names)}  # before any cost: table order
        for n in names:
            p._update_rank(n, cost[n], finished=0)  # a frame half done: no re-ranking yet
        assert p._rank == {n: i for i, n in enumerate(names)}
        p._update_rank("cluster", cost["cluster"], finished=len(names))  # the frame's end
        # the running mean: cluster's second observation of the same cost keeps it
        expected = sorted(names, key=lambda n: (-_longest_path(n, cost, p._deps), names.index(n)))
        assert sorted(p._rank, key=p._rank.get) == expected
        assert expected[:4] == ["slam", "slic", "surface", "unet"]  # the U-Net before merging


def test_independent_stages_run_in_parallel_threads() -> None:
    DepthSum.threads.clear()
    _run(make_config(("recorder.workers=2", "colormean.delay_s=0.02")), frames=3)
    assert DepthSum.threads
    assert all(name.startswith("inseg-stage-") for name in DepthSum.threads)


def test_snapshot_restore_continues_bit_for_bit() -> None:
    config = make_config(("recorder.concurrent=false",))
    frames = list(TinySource(6))
    with Pipeline(TEST_TABLE, config) as a:
        outputs_a = []
        snap = None
        for frame in frames:
            ctx = FrameContext(frame.index, frame.timestamp_ns)
            outputs_a.append(a.process(ctx, frame_messages(frame, "16UC1")).outputs())
            if frame.index == 2:
                snap = a.snapshot_messages(ctx)
    assert snap is not None and list(snap) == ["/snapshot/depthsum"]
    with Pipeline(TEST_TABLE, config) as b:
        state = {n.name: unpack_array(n.array) for n in snap["/snapshot/depthsum"].arrays}
        b.stage("depthsum").restore(state)
        for frame in frames[3:]:
            ctx = FrameContext(frame.index, frame.timestamp_ns)
            out = b.process(ctx, frame_messages(frame, "16UC1")).outputs()
            assert out["/test/depthsum"] == outputs_a[frame.index]["/test/depthsum"]


def test_partial_pipeline_declares_its_external_inputs() -> None:
    config = make_config()
    with Pipeline(TEST_TABLE, config, only={"combine"}) as pipeline:
        assert pipeline.external_inputs() == ["/test/colormean", "/test/depthsum"]
        with pytest.raises(Exception, match="missing input channels"):
            pipeline.process(FrameContext(0, 0), {})


def test_table_helpers() -> None:
    assert producers(TEST_TABLE)["/test/combine"] is Combine
    assert [c.name for c in downstream_of(TEST_TABLE, "depthsum")] == ["depthsum", "combine"]
    with pytest.raises(Exception, match="known stages: colormean, depthsum, combine"):
        downstream_of(TEST_TABLE, "nope")
    assert ColorMean.config_key == "colormean"


def test_timing_messages_cover_every_stage() -> None:
    config = make_config()
    frame = next(iter(TinySource(1)))
    with Pipeline(TEST_TABLE, config) as pipeline:
        result = pipeline.process(
            FrameContext(0, frame.timestamp_ns), frame_messages(frame, "16UC1")
        )
    timing = result.timing_messages()
    assert sorted(timing) == ["/timing/colormean", "/timing/combine", "/timing/depthsum"]
    assert all(m.wall_ms >= 0 and np.isfinite(m.cpu_ms) for m in timing.values())


def test_frames_in_flight_overlap_and_give_the_frame_by_frame_outputs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With 3 frames in flight the stateless stage runs ahead onto later frames (it starts
    frame i+1 before the last stage of frame i has ended), and every output is the one of the
    frame-by-frame run."""
    spans: list[tuple[str, int, float, float]] = []
    original = Pipeline._run_stage

    def timed(self, stage, frame, view, prepared=None):
        t0 = time.perf_counter()
        run = original(self, stage, frame, view, prepared)
        spans.append((stage.name, frame.index, t0, time.perf_counter()))
        return run

    frames = list(TinySource(8))

    def outputs(*overrides: str) -> list[dict[str, bytes]]:
        return _streamed(frames, ("recorder.workers=3", "depthsum.delay_s=0.01", *overrides))

    one = outputs("recorder.frames_in_flight=1")
    monkeypatch.setattr(Pipeline, "_run_stage", timed)
    three = outputs("recorder.frames_in_flight=3")
    assert one == three and len(three) == len(frames)
    start = {(s, i): t0 for s, i, t0, _ in spans}
    end = {(s, i): t1 for s, i, _, t1 in spans}
    ahead = [i for i in range(len(frames) - 1) if start["colormean", i + 1] < end["combine", i]]
    assert ahead, "no frame started before the previous one ended"
    # each stage still sees its frames one at a time, in order
    for name in ("colormean", "depthsum", "combine"):
        for i in range(len(frames) - 1):
            assert end[name, i] <= start[name, i + 1]


def test_a_failed_frame_discards_the_frames_behind_it() -> None:
    from test_faults import Picky

    from inseg_log.config import build_config, pipeline_config_model
    from inseg_log.errors import FrameSkipped

    table = (ColorMean, DepthSum, Picky, Combine)
    config = build_config(
        overrides=("picky.empty_on=[1]", "recorder.frames_in_flight=3"),
        model=pipeline_config_model(table),
    )
    frames = list(TinySource(3))
    with Pipeline(table, config) as pipeline:
        jobs = _submit_all(pipeline, frames)
        assert pipeline.result(jobs[0]).frame.index == 0
        with pytest.raises(FrameSkipped, match="picky"):
            pipeline.result(jobs[1])
        assert pipeline.in_flight() == []  # frame 2 ran on state frame 1 changed: discarded
        with pytest.raises(RuntimeError, match="oldest frame in flight"):
            pipeline.result(jobs[2])


def test_states_captured_with_frames_in_flight_are_those_after_their_frame() -> None:
    """A state taken while later frames already run is the state after exactly its frame (the
    frame-by-frame run's snapshot)."""
    frames = list(TinySource(6))
    items = [(FrameContext(f.index, f.timestamp_ns), frame_messages(f, "16UC1")) for f in frames]
    expected = {}
    with Pipeline(TEST_TABLE, make_config(("recorder.concurrent=false",))) as pipeline:
        for ctx, inputs in items:
            pipeline.process(ctx, inputs)
            expected[ctx.index] = pipeline.stage("depthsum").snapshot()["total"].copy()
    config = make_config(
        ("recorder.workers=3", "recorder.frames_in_flight=3", "colormean.delay_s=0.01")
    )
    with Pipeline(TEST_TABLE, config) as pipeline:
        jobs = [pipeline.submit(ctx, inputs, ctx.index in (1, 4)) for ctx, inputs in items]
        for job in jobs:
            pipeline.result(job)
    captured = {job.frame.index: job.states for job in jobs if job.states}
    assert sorted(captured) == [1, 4]
    for index, states in captured.items():
        np.testing.assert_array_equal(states["depthsum"]["total"], expected[index])
    assert not np.array_equal(expected[1], expected[4])


class Prepared(Stage):
    """Stateful, with a pure part (``prepare``: the colour mean of the frame, slowly) and a
    state update (``step_prepared``: the running sum of those means)."""

    name = "prepared"
    config_model = MeanConfig
    inputs = ("/test/colormean",)
    outputs = (Channel("/test/prepared", Superpixels),)
    stateful = True
    spans: ClassVar[list[tuple[int, float, float]]] = []
    fail_on: ClassVar[set[int]] = set()

    def __init__(self, config: Any, run: Any) -> None:
        super().__init__(config, run)
        self.total = np.zeros(3, np.float64)

    def prepare(self, frame: FrameContext, inputs: Mapping[str, Any]) -> np.ndarray:
        t0 = time.perf_counter()
        if frame.index in Prepared.fail_on:
            raise ValueError("no colour")
        time.sleep(self.config.delay_s)
        value = unpack_array(inputs["/test/colormean"].mean_lab).astype(np.float64).ravel()
        Prepared.spans.append((frame.index, t0, time.perf_counter()))
        return value

    def step_prepared(
        self, frame: FrameContext, inputs: Mapping[str, Any], value: np.ndarray
    ) -> dict[str, Any]:
        self.total = self.total + value
        return {
            "/test/prepared": Superpixels(
                header=header(frame.index, frame.stamp_ns), mean_lab=pack_array(self.total)
            )
        }

    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        return self.step_prepared(frame, inputs, self.prepare(frame, inputs))

    def snapshot(self) -> dict[str, np.ndarray]:
        return {"total": self.total.copy()}

    def restore(self, state: Mapping[str, np.ndarray]) -> None:
        self.total = np.array(state["total"], dtype=np.float64)


PREPARED_TABLE = (ColorMean, Prepared)


def _prepared_outputs(
    overrides: tuple[str, ...], prepare_ahead: bool, frames: int = 6
) -> list[dict[str, bytes]]:
    from inseg_log.config import build_config, pipeline_config_model

    config = build_config(overrides=overrides, model=pipeline_config_model(PREPARED_TABLE))
    with Pipeline(PREPARED_TABLE, config, prepare_ahead=prepare_ahead) as pipeline:
        items = (
            (FrameContext(f.index, f.timestamp_ns), frame_messages(f, "16UC1"))
            for f in TinySource(frames)
        )
        results = pipeline.stream(items)
        return [{t: m.SerializeToString() for t, m in r.outputs().items()} for r in results]


def test_prepare_ahead_runs_pure_parts_of_several_frames_at_once() -> None:
    """With ``prepare_ahead`` the pure parts of the frames in flight overlap in time (the
    stage's steps cannot: they change its state), and the outputs are the frame-by-frame run's
    (the running sums, computed here independently from the colour means)."""
    Prepared.spans.clear()
    Prepared.fail_on = set()
    one = _prepared_outputs(("recorder.concurrent=false", "prepared.delay_s=0.02"), False)
    Prepared.spans.clear()
    ahead = _prepared_outputs(
        ("recorder.workers=3", "recorder.frames_in_flight=3", "prepared.delay_s=0.02"), True
    )
    assert ahead == one and len(ahead) == 6
    means = [
        unpack_array(Superpixels.FromString(o["/test/colormean"]).mean_lab).astype(np.float64)
        for o in ahead
    ]
    last = unpack_array(Superpixels.FromString(ahead[-1]["/test/prepared"]).mean_lab)
    np.testing.assert_allclose(last, np.sum(means, axis=0).ravel(), rtol=1e-12)
    spans = sorted(Prepared.spans, key=lambda s: s[1])
    assert sorted(i for i, _, _ in spans) == list(range(6))
    overlapping = [a for a, b in itertools.pairwise(spans) if b[1] < a[2]]
    assert overlapping, "no two frames' pure parts ran at the same time"


def test_a_failing_prepare_leaves_the_error_to_the_step() -> None:
    """A prepare that raises is not the frame's failure by itself: the step runs without its
    value and meets the same error, named by the stage as a skipped frame."""
    from inseg_log.config import build_config, pipeline_config_model
    from inseg_log.errors import FrameSkipped

    Prepared.fail_on = {1}
    try:
        config = build_config(
            overrides=("recorder.workers=3", "recorder.frames_in_flight=3"),
            model=pipeline_config_model(PREPARED_TABLE),
        )
        frames = list(TinySource(3))
        with Pipeline(PREPARED_TABLE, config, prepare_ahead=True) as pipeline:
            jobs = _submit_all(pipeline, frames)
            assert pipeline.result(jobs[0]).frame.index == 0
            with pytest.raises(FrameSkipped, match="prepared"):
                pipeline.result(jobs[1])
    finally:
        Prepared.fail_on = set()
