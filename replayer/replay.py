"""Replay a recording from any stage and any frame, bit for bit.

    from inseg_log.replayer.replay import replay

    replay("runs/demo.mcap", "runs/eta3.mcap", "cluster", overrides=["cluster.eta=3.0"])

The replayed pipeline is the chosen stage, every stage after it in the table, and (transitively)
the producers of inputs that are never recorded (``Record.NEVER``, e.g. ``/unet/outputs``), which
must be stateless. Everything the replayed stages read that upstream stages recorded is fed from
the recording; everything the replayed stages do not produce is copied byte for byte. With a start
frame, each stateful replayed stage is restored from its last snapshot before that frame and
rolled forward over the processed frames in between, fed with recorded inputs. See docs/replay.md.
"""

from __future__ import annotations

import gc
import hashlib
import os
import struct
import time
from collections import deque
from collections.abc import Collection, Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError

from inseg_log.arrays import unpack_array
from inseg_log.camera import SOURCE_TOPICS
from inseg_log.config import (
    build_config,
    keep_recorded_paths,
    pipeline_config_model,
    refuse_unreplayed_changes,
)
from inseg_log.errors import ConfigError, InputError, RecordingError
from inseg_log.frame_notes import FrameNotes
from inseg_log.manifest import (
    MANIFEST_METADATA,
    SUMMARY_METADATA,
    ReplayInfo,
    RunManifest,
    StageInfo,
    git_revision,
    host_info,
    package_versions,
)
from inseg_log.mcap_chunks import ChunkFile
from inseg_log.pipeline import (
    PIPELINE_FRAME,
    FrameJob,
    Pipeline,
    pipeline_channels,
    producers,
    snapshot_topic,
    stage_names,
    timing_topic,
)
from inseg_log.recorder.writer import INDEX_TOPIC, RecordingWriter, check_output, partial_path
from inseg_log.registry import known_classes
from inseg_log.replayer.reader import RecordedMessage, Recording
from inseg_log.stage import Channel, FrameContext, Record, RunContext, Stage

_MCAP_ERRORS = (McapError, struct.error, EOFError, KeyError, IndexError)

# -- frame ranges -----------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameRange:
    """Frames ``start <= f < stop``; either end may be open (None)."""

    start: int | None = None
    stop: int | None = None

    @classmethod
    def parse(cls, text: str) -> FrameRange:
        """Parse ``A:B``, ``A:`` or ``:B`` (A inclusive, B exclusive, non-negative integers)."""
        first, sep, last = text.partition(":")
        if not sep:
            raise ConfigError(f"invalid frame range {text!r}: expected A:B, A: or :B")
        try:
            start = int(first) if first.strip() else None
            stop = int(last) if last.strip() else None
        except ValueError:
            raise ConfigError(f"invalid frame range {text!r}: A and B must be integers") from None
        if (start is not None and start < 0) or (stop is not None and stop < 0):
            raise ConfigError(f"invalid frame range {text!r}: frames are non-negative")
        if start is not None and stop is not None and stop <= start:
            raise ConfigError(f"invalid frame range {text!r}: empty (B must be greater than A)")
        return cls(start, stop)

    def __contains__(self, frame: object) -> bool:
        if not isinstance(frame, int):
            return False
        return (self.start is None or frame >= self.start) and (
            self.stop is None or frame < self.stop
        )

    def __str__(self) -> str:
        return (
            f"{'' if self.start is None else self.start}:{'' if self.stop is None else self.stop}"
        )


# -- planning ---------------------------------------------------------------------------------


def _stage_inputs(cls: type[Stage]) -> tuple[str, ...]:
    return tuple(cls.inputs)


def _optional_inputs(cls: type[Stage]) -> tuple[str, ...]:
    return tuple(getattr(cls, "optional_inputs", ()))


def stage_of_topic(stage_classes: Sequence[type[Stage]], topic: str) -> str:
    """The stage of a topic: its producer, ``source``, ``pipeline``, or X for /timing/X."""
    if topic in SOURCE_TOPICS:
        return "source"
    if topic == PIPELINE_FRAME:
        return "pipeline"
    for prefix in ("/timing/", "/snapshot/"):
        if topic.startswith(prefix):
            return topic.removeprefix(prefix)
    for cls in stage_classes:
        if any(c.topic == topic for c in cls.outputs):
            return cls.name
    return "unknown"


@dataclass(frozen=True)
class ReplayPlan:
    """What a replay runs, reads and copies.

    Attributes:
        from_stage: the stage named by ``--from``.
        stages: names of the stages run, in table order (from_stage, those after it, and the
            producers of never-recorded inputs).
        recomputed: the subset of ``stages`` upstream of from_stage (never-recorded producers).
        fed: topics the run reads from the recording (required and optional inputs).
        copied: topics copied byte for byte (everything the run does not produce).
    """

    from_stage: str
    stages: tuple[str, ...]
    recomputed: tuple[str, ...]
    fed: tuple[str, ...]
    copied: tuple[str, ...]

    def produced_topics(self, stage_classes: Sequence[type[Stage]]) -> set[str]:
        """Every topic the replayed stages own (outputs, timing and snapshot channels)."""
        owned: set[str] = set()
        for cls in stage_classes:
            if cls.name in self.stages:
                owned.update(c.topic for c in cls.outputs)
                owned.update((timing_topic(cls.name), snapshot_topic(cls.name)))
        return owned


def plan_replay(
    stage_classes: Sequence[type[Stage]], from_stage: str, recorded: Collection[str]
) -> ReplayPlan:
    """Choose the stages to run and the topics to read and copy for a replay from ``from_stage``.

    Args:
        stage_classes: the stage table, in topological order.
        from_stage: first replayed stage.
        recorded: topics present in the recording (with messages).

    Raises ConfigError for an unknown stage, RecordingError when the recording lacks an input
    (naming each missing topic and its producer) or when a never-recorded input comes from a
    stateful stage (which cannot be recomputed without replaying it from the start).
    """
    table = list(stage_classes)
    names = stage_names(table)
    if from_stage not in names:
        known = ", ".join(names) or "(none: the stage table is empty)"
        raise ConfigError(f"unknown stage {from_stage!r}; known stages: {known}")
    by_name = {cls.name: cls for cls in table}
    producer = producers(table)
    chosen = set(names[names.index(from_stage) :])
    fed: list[str] = []
    missing: list[str] = []
    pending = [by_name[n] for n in names if n in chosen]
    while pending:
        cls = pending.pop(0)
        for topic in _stage_inputs(cls) + _optional_inputs(cls):
            required = topic in _stage_inputs(cls)
            source = producer.get(topic)
            if source is not None and source.name in chosen:
                continue
            if topic in recorded:
                if topic not in fed:
                    fed.append(topic)
                continue
            if source is not None and source.output(topic).record is Record.NEVER:
                if source.stateful:
                    raise RecordingError(
                        f"stage {cls.name} reads {topic}, which is never recorded and comes "
                        f"from the stateful stage {source.name}; replay from {source.name} instead"
                    )
                chosen.add(source.name)
                pending.append(source)
                continue
            if required:
                origin = f"stage {source.name}" if source is not None else "the source"
                missing.append(f"{topic} (from {origin}, needed by {cls.name})")
    if missing:
        raise RecordingError(
            f"the recording lacks channels needed to replay from {from_stage}: "
            + "; ".join(dict.fromkeys(missing))
        )
    ordered = tuple(n for n in names if n in chosen)
    first = names.index(from_stage)
    plan = ReplayPlan(
        from_stage=from_stage,
        stages=ordered,
        recomputed=tuple(n for n in ordered if names.index(n) < first),
        fed=tuple(t for t in recorded if t in fed),
        copied=(),
    )
    owned = plan.produced_topics(table)
    copied = tuple(t for t in recorded if t not in owned)
    return ReplayPlan(plan.from_stage, plan.stages, plan.recomputed, plan.fed, copied)


# -- frames and snapshots ---------------------------------------------------------------------


def select_frames(
    all_frames: Sequence[int], processed: Sequence[int], frames: FrameRange | None
) -> tuple[list[int], list[int]]:
    """(source frames written, processed frames replayed) for ``frames``; RecordingError when
    the range holds no processed frame of the recording."""
    if not processed:
        raise RecordingError("the recording has no processed frames")
    if frames is None:
        return list(all_frames), list(processed)
    written = [f for f in all_frames if f in frames]
    replayed = [f for f in processed if f in frames]
    if not replayed:
        raise RecordingError(
            f"frames {frames} out of range: the recording's processed frames are "
            f"{processed[0]}..{processed[-1]} ({len(processed)} frames)"
        )
    return written, replayed


def _state_of(message: Any) -> dict[str, Any]:
    return {named.name: unpack_array(named.array).copy() for named in message.arrays}


def restore_points(
    rec: Recording, stateful: Iterable[str], start: int
) -> dict[str, tuple[int | None, dict[str, Any] | None]]:
    """Per stateful stage: (frame k, state after k) of its last snapshot before ``start``, or
    (None, None) when it has none (roll forward from the first processed frame)."""
    points: dict[str, tuple[int | None, dict[str, Any] | None]] = {}
    for name in stateful:
        topic = snapshot_topic(name)
        best: RecordedMessage | None = None
        if topic in rec.channels:
            for msg in rec.messages([topic]):
                if msg.frame < start and (best is None or msg.frame > best.frame):
                    best = msg
        points[name] = (best.frame, _state_of(best.message)) if best else (None, None)
    return points


# -- the replay -------------------------------------------------------------------------------


@dataclass
class ReplaySummary:
    """What a replay did."""

    path: Path
    plan: ReplayPlan
    frames_written: int = 0
    frames_replayed: int = 0
    frames_rolled: int = 0
    restored: dict[str, int | None] = field(default_factory=dict)
    wall_s: float = 0.0
    rolled_s: float = 0.0
    bytes: int = 0
    chunks_copied: int = 0  # copied as bytes
    chunks_unpacked: int = 0  # decompressed to copy some of their messages
    #: "field: recorded -> now" for each run fact a replayed stage reported (e.g. the network's
    #: checkpoint or runtime) that differs from the recording's manifest: payloads will differ.
    changed: list[str] = field(default_factory=list)
    #: What the replayed stages said about the replayed frames (``Stage.frame_note``), and the
    #: recording's notes of the stages not run again.
    notes: FrameNotes = field(default_factory=FrameNotes)

    @property
    def ms_per_frame(self) -> float:
        """Wall time of the replayed frames (rolling forward excluded), ms per frame."""
        return 1e3 * (self.wall_s - self.rolled_s) / max(self.frames_replayed, 1)


def changed_run_facts(source: RunManifest, extras: dict[str, Any]) -> list[str]:
    """ "field: recorded -> now" for each run extra that is also a manifest field (set by a
    stage when it starts, e.g. ``checkpoint_sha256``, ``unet_runtime``) and differs from the
    recording's value; facts the recording did not have are not compared."""
    out = []
    for key in sorted(extras):
        if key in RunManifest.model_fields:
            recorded = getattr(source, key)
            if recorded is not None and recorded != extras[key]:
                out.append(f"{key}: {recorded} -> {extras[key]}")
    return out


def replay_config(
    manifest: RunManifest,
    stage_classes: Sequence[type[Stage]],
    overrides: Sequence[str] = (),
    config_path: Path | None = None,
) -> Any:
    """The recording's config, then the file at ``config_path``, then ``overrides``; validated.
    A setting that names the recorded file by another path keeps the recorded spelling."""
    config = build_config(
        base=manifest.config,
        path=config_path,
        overrides=overrides,
        model=pipeline_config_model(stage_classes),
    )
    return keep_recorded_paths(manifest.config, config)


def _same_file(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def _copy_channels(rec: Recording, topics: Iterable[str]) -> list[Channel]:
    channels = []
    classes = known_classes()
    for topic in topics:
        name = rec.channels[topic].schema_name
        if name not in classes:
            raise RecordingError(f"{rec.path}: cannot copy {topic}: unknown message type {name}")
        channels.append(Channel(topic, classes[name]))
    return channels


def _output_channels(
    rec: Recording, copied: Sequence[str], produced: Sequence[Channel]
) -> list[Channel]:
    """The output's channels: the input's in its channel-id order (copied ones with their
    recorded type, produced ones with the pipeline's), then produced channels the input lacks.

    Keeping the input's order gives the copied channels the input's MCAP channel ids, which is
    what lets whole chunks be copied as bytes (``inseg_log.mcap_chunks``)."""
    by_topic = {c.topic: c for c in produced}
    copied_channels = {c.topic: c for c in _copy_channels(rec, copied)}
    classes = known_classes()
    out: list[Channel] = []
    for topic, info in rec.channels.items():
        if topic in by_topic:
            out.append(by_topic[topic])
        elif topic in copied_channels:
            out.append(copied_channels[topic])
        elif info.schema_name in classes:  # an empty channel of the input: kept, still empty
            out.append(Channel(topic, classes[info.schema_name]))
    seen = {c.topic for c in out}
    return out + [c for c in produced if c.topic not in seen]


def _stage_infos(
    manifest: RunManifest, pipeline: Pipeline, stage_classes: Sequence[type[Stage]]
) -> list[StageInfo]:
    fresh = {
        s.name: StageInfo(
            name=s.name,
            inputs=list(s.inputs),
            outputs=[c.topic for c in s.recorded_outputs()],
            stateful=s.stateful,
        )
        for s in pipeline.stages
    }
    old = {s.name: s for s in manifest.stages}
    order = [cls.name for cls in stage_classes]
    names = [n for n in order if n in fresh or n in old] + [n for n in old if n not in order]
    return [fresh.get(n) or old[n] for n in names]


class Replayer:
    """One replay of ``input`` into ``output``; ``run()`` does the work (see ``replay``)."""

    def __init__(
        self,
        input: str | Path,
        output: str | Path,
        from_stage: str,
        *,
        frames: FrameRange | str | None = None,
        overrides: Sequence[str] = (),
        config_path: Path | None = None,
        stage_classes: Sequence[type[Stage]] | None = None,
        force: bool = False,
        command: str = "",
        run: RunContext | None = None,
    ) -> None:
        if stage_classes is None:
            from inseg_log.stages.table import STAGE_TABLE

            stage_classes = STAGE_TABLE
        self.input, self.output = Path(input), Path(output)
        if _same_file(self.input, self.output):
            raise InputError(f"{self.output}: the output must not be the input recording")
        check_output(self.output, force, inputs=[self.input], staging=partial_path(self.output))
        self.table = tuple(stage_classes)
        self.frames = FrameRange.parse(frames) if isinstance(frames, str) else frames
        self.overrides = list(overrides)
        self.force, self.command = force, command
        self.rec = Recording.open(self.input)
        try:
            manifest = self.rec.manifest
            if manifest is None:
                raise RecordingError(f"{self.input}: no run manifest, so its config is unknown")
            self.source_manifest = manifest
            self.config = replay_config(manifest, self.table, self.overrides, config_path)
            recorded = [t for t, c in self.rec.channels.items() if c.message_count]
            self.plan = plan_replay(self.table, from_stage, recorded)
            refuse_unreplayed_changes(  # a --set for a stage not replayed would do nothing
                replay_config(manifest, self.table), self.config, self.table, self.plan.stages
            )
            self.rec.check_schemas([*self.plan.fed, *self.plan.copied])
            self.written, self.replayed = select_frames(
                self.rec.frames, self.rec.processed_frames(), self.frames
            )
            self._processed = self.rec.processed_frames()
            if run is None:
                from inseg_log.stages.context import make_run_context

                run = make_run_context(self.config)
            self.run_context = run
        except BaseException:
            self.rec.close()
            raise

    # -- pieces -----------------------------------------------------------------------------
    def _manifest(self, pipeline: Pipeline) -> RunManifest:
        config_json = self.config.model_dump_json()
        frames = self.replayed if self.frames is not None else None
        return RunManifest(
            command=self.command or f"replay --from {self.plan.from_stage}",
            config=self.config.model_dump(mode="json"),
            config_sha256=hashlib.sha256(config_json.encode()).hexdigest(),
            versions=package_versions(),
            git_revision=git_revision(),
            seed=self.config.seed,
            checkpoint_sha256=self.run_context.extras.get(
                "checkpoint_sha256", self.source_manifest.checkpoint_sha256
            ),
            unet_runtime=self.run_context.extras.get(
                "unet_runtime", self.source_manifest.unet_runtime
            ),
            source=self.source_manifest.source,
            host=host_info(),
            stages=_stage_infos(self.source_manifest, pipeline, self.table),
            replay=ReplayInfo(
                input=str(self.input),
                input_manifest_sha256=self.source_manifest.sha256(),
                from_stage=self.plan.from_stage,
                frames=frames,
                overrides=self.overrides,
            ),
        )

    def _snapshot_due(self, frame: int) -> bool:
        """Snapshots fall on the same processed frames as in an uninterrupted run."""
        interval = self.config.recorder.snapshot_interval
        if not interval:
            return False
        return (self._processed.index(frame) + 1) % interval == 0

    def _roll_forward(self, pipeline: Pipeline, summary: ReplaySummary) -> None:
        """Restore stateful stages from snapshots and step them up to the first replayed frame."""
        start = self.replayed[0]
        stateful = [s.name for s in pipeline.stateful_stages()]
        if start == self._processed[0] or not stateful:
            return
        t0 = time.perf_counter()
        points = restore_points(self.rec, stateful, start)
        for name, (frame, state) in points.items():
            summary.restored[name] = frame
            if state is not None:
                pipeline.stage(name).restore(state)
        earliest = min((k if k is not None else -1) for k, _ in points.values())
        frames = [f for f in self._processed if earliest < f < start]
        if not frames:
            return
        producer = producers(self.table)
        by_name = {s.name: s for s in pipeline.stages}

        def needed(names: set[str]) -> list[Stage]:
            """``names`` plus the stateless producers of their never-recorded inputs."""
            todo, seen = list(names), set(names)
            while todo:
                stage = by_name[todo.pop()]
                for topic in _stage_inputs(type(stage)):
                    source = producer.get(topic)
                    if (
                        source is not None
                        and source.name in by_name
                        and source.name not in seen
                        and topic not in self.rec.channels
                    ):
                        seen.add(source.name)
                        todo.append(source.name)
            return [s for s in pipeline.stages if s.name in seen]

        wanted = {
            t for s in pipeline.stages for t in _stage_inputs(type(s)) + _optional_inputs(type(s))
        }
        read = [t for t, c in self.rec.channels.items() if c.message_count and t in wanted]
        for frame, stamp, group in self.rec.iter_frames(read, frames=frames):
            active = {n for n, (k, _) in points.items() if k is None or frame > k}
            ctx = FrameContext(frame, stamp)
            available: dict[str, Any] = {t: m.message for t, m in group.items()}
            for stage in needed(active):
                view = {}
                for topic in _stage_inputs(type(stage)):
                    if topic not in available:
                        raise RecordingError(
                            f"frame {frame}: rolling {stage.name} forward needs {topic}, "
                            "which the recording lacks"
                        )
                    view[topic] = available[topic]
                for topic in _optional_inputs(type(stage)):
                    if topic in available:
                        view[topic] = available[topic]
                for topic, message in stage.step(ctx, view).items():
                    available.setdefault(topic, message)
            summary.frames_rolled += 1
        summary.rolled_s = time.perf_counter() - t0

    # -- running ----------------------------------------------------------------------------
    def run(self) -> ReplaySummary:
        """Write the replayed recording; the input is only read."""
        t0 = time.perf_counter()
        summary = ReplaySummary(path=self.output, plan=self.plan)
        pipeline = Pipeline(
            self.table,
            self.config,
            run=self.run_context,
            only=self.plan.stages,
            prepare_ahead=True,
        )
        summary.changed = changed_run_facts(self.source_manifest, dict(self.run_context.extras))
        writer: RecordingWriter | None = None
        gc.freeze()  # as the recorder: no full collection over the long-lived heap mid-replay
        try:
            copied = set(self.plan.copied)
            produced = [c for c in pipeline_channels(pipeline) if c.topic not in copied]
            channels = _output_channels(self.rec, self.plan.copied, produced)
            rec_cfg = self.config.recorder
            writer = RecordingWriter(
                self.output,
                channels,
                compression=rec_cfg.compression,
                chunk_size=rec_cfg.chunk_size,
                force=self.force,
            )
            writer.add_metadata(
                MANIFEST_METADATA, {"json": self._manifest(pipeline).model_dump_json()}
            )
            self._roll_forward(pipeline, summary)
            # One writer thread does all the writing, in file order: first the copy of the
            # untouched channels, then each replayed frame's messages; meanwhile the main thread
            # reads and runs the frames (their writes wait in its queue, a bounded number).
            writes = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inseg-replay-writer")
            try:
                copying = writes.submit(self._copy, writer, summary)
                try:
                    self._replay_frames(pipeline, writer, summary, writes, copying)
                except RecordingError:
                    copying.result()  # a damaged chunk the copy meets too: name it as the copy
                    raise
            finally:
                writes.shutdown(wait=True, cancel_futures=True)
            pipeline.close()
            kept = [name for name in self.rec.stages if name not in self.plan.stages]
            recorded_notes = FrameNotes.from_metadata(self.rec.run_summary)
            summary.notes.keep_stages(recorded_notes, kept, self.written)
            writer.add_metadata(
                SUMMARY_METADATA,
                {
                    "frames": str(len(self.written)),
                    "processed": str(len(self.replayed)),
                    "skipped": str(len(self.written) - len(self.replayed)),
                    "interrupted": "False",
                    **summary.notes.to_metadata(),
                },
            )
            writer.finish()
        except BaseException:
            pipeline.close()
            if writer is not None:
                writer.abort()
            raise
        finally:
            gc.unfreeze()
            self.rec.close()
        summary.wall_s = time.perf_counter() - t0
        summary.bytes = self.output.stat().st_size
        return summary

    def _copy(self, writer: RecordingWriter, summary: ReplaySummary) -> None:
        """Copy every channel the replay does not produce, chunk by chunk, without decoding.

        A chunk whose channels are all copied and whose messages all lie in the written frames
        is copied as bytes (recordings written with grouped chunks, ``inseg_log.mcap_chunks``);
        a chunk mixing copied and produced channels is decompressed and its copied messages are
        written as they are; a chunk of produced channels only is not read."""
        stamps = dict(self.rec.frame_index)
        written = set(self.written)
        times = [stamps[f] for f in self.written if f in stamps]
        lo, hi = (min(times), max(times)) if times else (0, -1)
        copied = set(self.plan.copied)
        try:
            source = ChunkFile(self.input, self.rec.summary, self.rec.metadata)
        except (ValueError, OSError, *_MCAP_ERRORS) as exc:
            raise RecordingError(f"{self.input}: cannot read its chunks ({exc})") from None
        with source:
            topic_of = {cid: t for t, cid in source.channel_ids.items()}
            same_id = {
                cid for cid, t in topic_of.items() if t in copied and writer.channel_id(t) == cid
            }
            wanted = {cid for cid, t in topic_of.items() if t in copied}
            index_id = source.channel_ids.get(INDEX_TOPIC)
            try:
                for index in source.chunks:
                    ids = set(index.message_index_offsets)
                    if ids and not ids & wanted:
                        continue  # only channels this replay produces
                    inside = lo <= index.message_start_time and index.message_end_time <= hi
                    if (
                        source.grouped
                        and ids
                        and ids <= same_id
                        and inside
                        and source.copyable(index)
                    ):
                        frames = (
                            {
                                f: s
                                for f, s in stamps.items()
                                if f in written
                                and index.message_start_time <= s <= index.message_end_time
                            }
                            if index_id in ids
                            else {}
                        )
                        writer.copy_chunk(source.raw(index), frames)
                        summary.chunks_copied += 1
                        continue
                    summary.chunks_unpacked += 1
                    for message in source.messages(index):
                        topic = topic_of.get(message.channel_id)
                        if topic in copied and message.sequence in written:
                            writer.write_bytes(
                                topic, message.sequence, message.log_time, message.data
                            )
            except (ValueError, *_MCAP_ERRORS) as exc:
                raise RecordingError(
                    f"{self.input}: corrupt data ({type(exc).__name__}: {exc})"
                ) from None
        writer.sync()  # the copied bytes go to the disk while the frames run

    def _replay_frames(
        self,
        pipeline: Pipeline,
        writer: RecordingWriter,
        summary: ReplaySummary,
        writes: ThreadPoolExecutor,
        copying: Future[None],
    ) -> None:
        """Run the replayed stages on the replayed frames, fed (decoded) from the recording;
        their messages are written by ``writes`` (after ``copying``, the copy of the untouched
        channels), at most ``_FRAMES_QUEUED`` frames behind; a writing error is raised here."""
        recorded = [c.topic for c in pipeline.recorded_channels()]
        stamps = dict(self.rec.frame_index)
        fed = self.plan.fed
        groups = self.rec.iter_frames(fed, frames=self.replayed) if fed else iter(())
        pending = next(groups, None)
        summary.frames_written = len(self.written)
        lost = [f for f in self.replayed if f not in stamps]
        if lost:
            raise RecordingError(f"frame {lost[0]}: no recorded messages to replay it from")
        queued: deque[Future[None]] = deque([copying])
        in_flight: deque[FrameJob] = deque()
        depth = replay_depth(self.config)

        def finish(job: FrameJob) -> None:
            result = pipeline.result(job)
            ctx = job.frame
            outputs = result.outputs()
            batch = [(t, outputs[t]) for t in recorded if t in outputs]
            batch += result.timing_messages().items()
            summary.notes.collect(ctx.index, pipeline.frame_notes(result))
            if job.capture_states:  # the states after exactly this frame
                batch += pipeline.snapshot_messages(ctx, job.states).items()
            queued.append(writes.submit(_write_frame, writer, ctx.index, ctx.stamp_ns, batch))
            while queued and (queued[0].done() or len(queued) > _FRAMES_QUEUED):
                queued.popleft().result()
            summary.frames_replayed += 1

        for frame in self.replayed:
            while pending is not None and pending[0] < frame:
                pending = next(groups, None)
            group = pending[2] if pending is not None and pending[0] == frame else {}
            ctx = FrameContext(frame, stamps[frame])
            inputs = {t: group[t].message for t in fed if t in group}
            # Frames overlap as in a recording (every stage still sees them in order); the next
            # frames' inputs are read and their stages' pure parts run meanwhile.
            in_flight.append(pipeline.submit(ctx, inputs, capture_states=self._snapshot_due(frame)))
            if len(in_flight) >= depth:
                finish(in_flight.popleft())
        while in_flight:
            finish(in_flight.popleft())
        while queued:
            queued.popleft().result()


#: Fewest frames a concurrent replay keeps in flight. A replay's stages are cheap and its frames
#: many: with two in flight a worker that has prepared the next frame's clustering waits for
#: this frame's step; with four both workers stay busy (7-Scenes sample, replay from `cluster`:
#: 3.7 against 4.5-5.0 ms a frame; six: no faster; docs/results.md, issue 15 session 7).
REPLAY_MIN_IN_FLIGHT = 4


def replay_depth(config: Any) -> int:
    """Frames a replay keeps in flight: the recording's ``recorder.frames_in_flight`` and
    ``recorder.workers``, and at least ``REPLAY_MIN_IN_FLIGHT``; without stage workers
    (``recorder.concurrent=false`` or one worker: each frame runs inside ``submit``) only
    ``recorder.frames_in_flight``, since nothing could be prepared ahead."""
    rec = config.recorder
    if not rec.concurrent or rec.workers <= 1:
        return max(1, rec.frames_in_flight)
    return max(rec.frames_in_flight, rec.workers, REPLAY_MIN_IN_FLIGHT)


#: Replayed frames whose messages may wait for the writer thread (their memory is bounded by
#: this many frames' recorded outputs, e.g. ~25 MB at 320x240 from `cluster`).
_FRAMES_QUEUED = 64


def _write_frame(
    writer: RecordingWriter, frame: int, stamp: int, batch: Sequence[tuple[str, Any]]
) -> None:
    """Write one replayed frame's messages and end the frame (in the writer thread)."""
    for topic, message in batch:
        writer.write(topic, frame, stamp, message)
    writer.end_frame()


def replay(
    input: str | Path,
    output: str | Path,
    from_stage: str,
    *,
    frames: FrameRange | str | None = None,
    overrides: Sequence[str] = (),
    config_path: Path | None = None,
    stage_classes: Sequence[type[Stage]] | None = None,
    force: bool = False,
    command: str = "",
    run: RunContext | None = None,
) -> ReplaySummary:
    """Replay ``input`` from ``from_stage`` into ``output`` (a complete recording).

    Args:
        input: the recording to replay (never modified).
        output: the new recording; must not exist unless ``force``, and must not be ``input``.
        from_stage: the first stage to run again (a name in ``stage_classes``).
        frames: ``A:B`` (A inclusive, B exclusive) or a FrameRange; only the recording's
            processed frames are replayed; source frames in the range are written.
        overrides: ``stage.param=value`` changes to the recording's config.
        config_path: a config file applied over the recording's config, before ``overrides``.
        stage_classes: the stage table (default: the package's STAGE_TABLE).
        force: overwrite an existing ``output``.
        command: the command line, for the manifest.
        run: the shared run context (default: built from the config).

    Raises ConfigError, RecordingError (both exit code 2) or OutputExistsError with a one-line
    message on bad input; the input file is never written.
    """
    return Replayer(
        input,
        output,
        from_stage,
        frames=frames,
        overrides=overrides,
        config_path=config_path,
        stage_classes=stage_classes,
        force=force,
        command=command,
        run=run,
    ).run()


def recording_payloads(
    path: str | Path, skip_prefixes: Sequence[str] = ("/timing/",)
) -> dict[tuple[str, int], bytes]:
    """(topic, frame) -> serialized payload of every message, timing channels left out.

    The bit-exactness check of tests and goldens: two replays are identical when these agree.
    """
    out: dict[tuple[str, int], bytes] = {}
    with Recording.open(path) as rec:
        for msg in rec.messages():
            if not msg.topic.startswith(tuple(skip_prefixes)):
                out[(msg.topic, msg.frame)] = msg.data
    return out
