"""The reader's table of recorded channel types agrees with the stage table it mirrors."""

from __future__ import annotations

from inseg_log.registry import (
    RECORDED_TYPES,
    SNAPSHOT_TYPE,
    TIMING_TYPE,
    recorded_type,
    stage_table_types,
)


def test_recorded_types_match_the_stage_table() -> None:
    """A channel added to or changed in the stage table must be listed in RECORDED_TYPES."""
    assert stage_table_types() == RECORDED_TYPES


def test_per_stage_channels_have_their_types() -> None:
    from inseg_log.pipeline import snapshot_topic, timing_topic
    from inseg_log.schemas.inseg.v1.pipeline_pb2 import StageTiming, StateSnapshot
    from inseg_log.stages.table import STAGE_TABLE

    assert StageTiming.DESCRIPTOR.full_name == TIMING_TYPE
    assert StateSnapshot.DESCRIPTOR.full_name == SNAPSHOT_TYPE
    for stage in STAGE_TABLE:
        assert recorded_type(timing_topic(stage.name)) == TIMING_TYPE
        if stage.stateful:
            assert recorded_type(snapshot_topic(stage.name)) == SNAPSHOT_TYPE
    assert recorded_type("/not/ours") is None
