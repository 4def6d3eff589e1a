"""The message classes this version knows, by full protobuf name, and schema comparison."""

from __future__ import annotations

from functools import cache

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.descriptor_pb2 import FileDescriptorProto, FileDescriptorSet

from inseg_log.schemas.inseg.v1 import geometry_pb2, learning_pb2, pipeline_pb2


@cache
def known_classes() -> dict[str, type]:
    classes: dict[str, type] = {}
    for cls in (CameraCalibration, FrameTransform, PointCloud, PoseInFrame, RawImage):
        classes[cls.DESCRIPTOR.full_name] = cls
    for module in (geometry_pb2, learning_pb2, pipeline_pb2):
        for name in module.DESCRIPTOR.message_types_by_name:
            cls = getattr(module, name)
            classes[cls.DESCRIPTOR.full_name] = cls
    return classes


def _message_descriptor(fds: FileDescriptorSet, full_name: str):
    package, _, name = full_name.rpartition(".")
    for file in fds.file:
        if file.package == package:
            for message in file.message_type:
                if message.name == name:
                    return message
    return None


def _local_message_descriptor(cls: type):
    proto = FileDescriptorProto()
    cls.DESCRIPTOR.file.CopyToProto(proto)
    for message in proto.message_type:
        if message.name == cls.DESCRIPTOR.name:
            return message
    raise KeyError(cls.DESCRIPTOR.full_name)


def schema_difference(full_name: str, schema_data: bytes) -> str | None:
    """How the embedded schema of ``full_name`` differs from this version's, or None if equal.

    Compares the message's fields (names, numbers, types, labels), which is what decoding needs.
    """
    cls = known_classes().get(full_name)
    if cls is None:
        return f"unknown message type {full_name}"
    fds = FileDescriptorSet.FromString(schema_data)
    theirs = _message_descriptor(fds, full_name)
    if theirs is None:
        return f"the embedded schema does not define {full_name}"
    ours = _local_message_descriptor(cls)

    def fields(message) -> dict[str, tuple[int, int, int, str]]:
        return {
            f.name: (f.number, f.type, f.label, f.type_name.rsplit(".", 1)[-1])
            for f in message.field
        }

    a, b = fields(ours), fields(theirs)
    if a == b:
        return None
    missing = sorted(set(a) - set(b))
    extra = sorted(set(b) - set(a))
    changed = sorted(k for k in set(a) & set(b) if a[k] != b[k])
    parts = []
    if missing:
        parts.append(f"lacks field(s) {', '.join(missing)}")
    if extra:
        parts.append(f"has unknown field(s) {', '.join(extra)}")
    if changed:
        parts.append(f"field(s) {', '.join(changed)} changed number or type")
    return "; ".join(parts)


@cache
def recorded_types() -> dict[str, str]:
    """Topic -> full message type name of every channel this version's recordings hold, from
    the source channels and the stage table (outputs, timing, snapshots, frame status)."""
    from inseg_log.camera import SOURCE_CHANNELS
    from inseg_log.pipeline import PIPELINE_FRAME, snapshot_topic, timing_topic
    from inseg_log.schemas.inseg.v1.pipeline_pb2 import FrameStatus, StageTiming, StateSnapshot
    from inseg_log.stages.table import STAGE_TABLE

    types = {c.topic: c.schema_name for c in SOURCE_CHANNELS}
    types[PIPELINE_FRAME] = FrameStatus.DESCRIPTOR.full_name
    for stage in STAGE_TABLE:
        types |= {c.topic: c.schema_name for c in stage.outputs if hasattr(c.schema, "DESCRIPTOR")}
        types[timing_topic(stage.name)] = StageTiming.DESCRIPTOR.full_name
        if stage.stateful:
            types[snapshot_topic(stage.name)] = StateSnapshot.DESCRIPTOR.full_name
    return types
