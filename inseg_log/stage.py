"""The stage contract: what every row of the stage table declares and implements.

A stage is a thin stateful wrapper over pure functions. It declares the topics it reads, the
channels it writes (with their message types), its config model and whether it carries state.
The recorder, the replayer and the viewer only ever use these declarations.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel


class Record(enum.Enum):
    """Whether a channel is written to the recording."""

    ALWAYS = "always"
    #: A debug channel, written only when the stage's config enables it (``debug_<name>``).
    OPTIONAL = "optional"
    #: In-memory only (e.g. the 64-channel feature map); replay recomputes it from its producer.
    NEVER = "never"


@dataclass(frozen=True)
class Channel:
    """One output channel of a stage.

    Attributes:
        topic: MCAP topic, e.g. ``/slic/labels``.
        schema: the protobuf message class (or, for ``Record.NEVER``, any Python type).
        record: whether and when the channel is written.
        doc: one line on what the channel holds, with units.
        view: how the viewer shows it (a key of ``inseg_log.viewer``'s mapping), or "".
    """

    topic: str
    schema: type
    record: Record = Record.ALWAYS
    doc: str = ""
    view: str = ""

    @property
    def schema_name(self) -> str:
        descriptor = getattr(self.schema, "DESCRIPTOR", None)
        return descriptor.full_name if descriptor is not None else self.schema.__qualname__

    @property
    def debug_flag(self) -> str:
        """Config field that turns an optional channel on: ``debug_`` + the topic's last part."""
        return "debug_" + self.topic.rsplit("/", 1)[-1]


@dataclass(frozen=True)
class FrameContext:
    """What a stage knows about the frame it is processing."""

    index: int
    stamp_ns: int


@dataclass
class RunContext:
    """Run-wide facts shared by all stages (read-only for them)."""

    config: Any
    extras: dict[str, Any] = field(default_factory=dict)


State = dict[str, np.ndarray]


class Stage(ABC):
    """Base class of a pipeline stage (one row of the stage table).

    Subclasses set the class attributes and implement ``step``; stateful ones also implement
    ``snapshot`` and ``restore`` such that a restored stage continues bit for bit.
    """

    name: ClassVar[str]
    #: Field of PipelineConfig holding this stage's config (defaults to ``name``).
    config_key: ClassVar[str] = ""
    config_model: ClassVar[type[BaseModel]]
    inputs: ClassVar[tuple[str, ...]] = ()
    outputs: ClassVar[tuple[Channel, ...]] = ()
    stateful: ClassVar[bool] = False
    #: One line for docs and ``info``.
    summary: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if not cls.config_key and getattr(cls, "name", ""):
            cls.config_key = cls.name

    def __init__(self, config: BaseModel, run: RunContext) -> None:
        self.config = config
        self.run = run

    @abstractmethod
    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        """Process one frame: ``inputs`` maps each declared input topic to its message.

        Returns a mapping of output topic -> message for the channels produced this frame
        (optional channels may be left out; the pipeline drops the ones not enabled).
        """

    def snapshot(self) -> State:
        """The complete state as a flat mapping of arrays (scalars as 0-d arrays)."""
        return {}

    def restore(self, state: Mapping[str, np.ndarray]) -> None:  # noqa: B027 - optional
        """Reset the state to a ``snapshot()``."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (threads, devices)."""

    def frame_note(self, outputs: Mapping[str, Any]) -> str | None:
        """What a user should hear about a frame this stage processed, from its ``outputs``
        (topic -> message), e.g. ``"tracking lost (too few valid depth pixels)"``; None (the
        default) when there is nothing to say. The run's summary lists each distinct note once
        with its frames (``inseg_log.frame_notes``), so keep per-frame numbers out of it."""
        return None

    @classmethod
    def output(cls, topic: str) -> Channel:
        for channel in cls.outputs:
            if channel.topic == topic:
                return channel
        raise KeyError(topic)

    def recorded_outputs(self) -> tuple[Channel, ...]:
        """Channels this instance writes to the recording, given its config."""
        return tuple(
            c
            for c in self.outputs
            if c.record is Record.ALWAYS
            or (c.record is Record.OPTIONAL and bool(getattr(self.config, c.debug_flag, False)))
        )
