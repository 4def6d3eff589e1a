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


#: Topic -> full message type name of every channel this version's recordings hold. Kept as a
#: table (reading it must not import the stages, i.e. torch); tests/test_registry_types.py checks
#: it against the stage table, so a new or changed channel fails there until it is listed here.
RECORDED_TYPES: dict[str, str] = {
    "/camera/calibration": "foxglove.CameraCalibration",
    "/camera/color": "foxglove.RawImage",
    "/camera/depth": "foxglove.RawImage",
    "/cluster/assignments": "inseg.v1.ClusterAssignments",
    "/cluster/image": "foxglove.RawImage",
    "/entropy/image": "foxglove.RawImage",
    "/features/segments": "inseg.v1.SegmentFeatures",
    "/good/descriptors": "inseg.v1.GeometricDescriptors",
    "/gt/class": "foxglove.RawImage",
    "/gt/instance": "foxglove.RawImage",
    "/gt/pose": "foxglove.FrameTransform",
    "/merge/mapping": "inseg.v1.SegmentMerge",
    "/merge/segments": "foxglove.RawImage",
    "/pipeline/frame": "inseg.v1.FrameStatus",
    "/pool/segments": "inseg.v1.SegmentPool",
    "/segmap/labels": "inseg.v1.SegmentLabels",
    "/segmap/rendered": "foxglove.RawImage",
    "/slam/pose": "foxglove.FrameTransform",
    "/slam/status": "inseg.v1.SlamStatus",
    "/slic/labels": "foxglove.RawImage",
    "/slic/superpixels": "inseg.v1.Superpixels",
    "/surface/vertex_normal": "inseg.v1.SurfaceMaps",
    "/unet/features": "inseg.v1.NetworkOutputs",
    "/unet/prediction": "foxglove.RawImage",
}
#: Per-stage channels: /timing/STAGE (every stage) and /snapshot/STAGE (stateful stages).
TIMING_TYPE = "inseg.v1.StageTiming"
SNAPSHOT_TYPE = "inseg.v1.StateSnapshot"


def recorded_type(topic: str) -> str | None:
    """The message type this version records on ``topic`` (None: not one of its channels)."""
    if topic.startswith("/timing/"):
        return TIMING_TYPE
    if topic.startswith("/snapshot/"):
        return SNAPSHOT_TYPE
    return RECORDED_TYPES.get(topic)


def stage_table_types() -> dict[str, str]:
    """The same map derived from the source channels and the stage table (imports the stages)."""
    from inseg_log.camera import SOURCE_CHANNELS
    from inseg_log.pipeline import PIPELINE_FRAME
    from inseg_log.schemas.inseg.v1.pipeline_pb2 import FrameStatus
    from inseg_log.stages.table import STAGE_TABLE

    types = {c.topic: c.schema_name for c in SOURCE_CHANNELS}
    types[PIPELINE_FRAME] = FrameStatus.DESCRIPTOR.full_name
    for stage in STAGE_TABLE:
        types |= {c.topic: c.schema_name for c in stage.outputs if hasattr(c.schema, "DESCRIPTOR")}
    return types
