from . import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SlamStatus(_message.Message):
    __slots__ = ("header", "tracking_ok", "failure_reason", "fitness", "inlier_rmse", "map_size", "pose_source", "state", "keyframe", "keyframes", "keyframe_store_bytes")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    TRACKING_OK_FIELD_NUMBER: _ClassVar[int]
    FAILURE_REASON_FIELD_NUMBER: _ClassVar[int]
    FITNESS_FIELD_NUMBER: _ClassVar[int]
    INLIER_RMSE_FIELD_NUMBER: _ClassVar[int]
    MAP_SIZE_FIELD_NUMBER: _ClassVar[int]
    POSE_SOURCE_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_STORE_BYTES_FIELD_NUMBER: _ClassVar[int]
    header: _common_pb2.Header
    tracking_ok: bool
    failure_reason: str
    fitness: float
    inlier_rmse: float
    map_size: int
    pose_source: str
    state: str
    keyframe: int
    keyframes: int
    keyframe_store_bytes: int
    def __init__(self, header: _Optional[_Union[_common_pb2.Header, _Mapping]] = ..., tracking_ok: _Optional[bool] = ..., failure_reason: _Optional[str] = ..., fitness: _Optional[float] = ..., inlier_rmse: _Optional[float] = ..., map_size: _Optional[int] = ..., pose_source: _Optional[str] = ..., state: _Optional[str] = ..., keyframe: _Optional[int] = ..., keyframes: _Optional[int] = ..., keyframe_store_bytes: _Optional[int] = ...) -> None: ...

class SurfaceMaps(_message.Message):
    __slots__ = ("header", "vertex_map", "normal_map", "valid")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    VERTEX_MAP_FIELD_NUMBER: _ClassVar[int]
    NORMAL_MAP_FIELD_NUMBER: _ClassVar[int]
    VALID_FIELD_NUMBER: _ClassVar[int]
    header: _common_pb2.Header
    vertex_map: _common_pb2.NdArray
    normal_map: _common_pb2.NdArray
    valid: _common_pb2.NdArray
    def __init__(self, header: _Optional[_Union[_common_pb2.Header, _Mapping]] = ..., vertex_map: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., normal_map: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., valid: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ...) -> None: ...

class Superpixels(_message.Message):
    __slots__ = ("header", "count", "mean_lab", "mean_vertex", "mean_normal", "pixel_count", "valid_count")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    MEAN_LAB_FIELD_NUMBER: _ClassVar[int]
    MEAN_VERTEX_FIELD_NUMBER: _ClassVar[int]
    MEAN_NORMAL_FIELD_NUMBER: _ClassVar[int]
    PIXEL_COUNT_FIELD_NUMBER: _ClassVar[int]
    VALID_COUNT_FIELD_NUMBER: _ClassVar[int]
    header: _common_pb2.Header
    count: int
    mean_lab: _common_pb2.NdArray
    mean_vertex: _common_pb2.NdArray
    mean_normal: _common_pb2.NdArray
    pixel_count: _common_pb2.NdArray
    valid_count: _common_pb2.NdArray
    def __init__(self, header: _Optional[_Union[_common_pb2.Header, _Mapping]] = ..., count: _Optional[int] = ..., mean_lab: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., mean_vertex: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., mean_normal: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., pixel_count: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., valid_count: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ...) -> None: ...

class SegmentMerge(_message.Message):
    __slots__ = ("header", "count", "superpixel_to_segment")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    SUPERPIXEL_TO_SEGMENT_FIELD_NUMBER: _ClassVar[int]
    header: _common_pb2.Header
    count: int
    superpixel_to_segment: _common_pb2.NdArray
    def __init__(self, header: _Optional[_Union[_common_pb2.Header, _Mapping]] = ..., count: _Optional[int] = ..., superpixel_to_segment: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ...) -> None: ...

class LabelMerge(_message.Message):
    __slots__ = ("absorbed", "survivor")
    ABSORBED_FIELD_NUMBER: _ClassVar[int]
    SURVIVOR_FIELD_NUMBER: _ClassVar[int]
    absorbed: int
    survivor: int
    def __init__(self, absorbed: _Optional[int] = ..., survivor: _Optional[int] = ...) -> None: ...

class SegmentLabels(_message.Message):
    __slots__ = ("header", "labels", "element_counts", "segment_to_label", "merges", "n_elements")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    ELEMENT_COUNTS_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_TO_LABEL_FIELD_NUMBER: _ClassVar[int]
    MERGES_FIELD_NUMBER: _ClassVar[int]
    N_ELEMENTS_FIELD_NUMBER: _ClassVar[int]
    header: _common_pb2.Header
    labels: _common_pb2.NdArray
    element_counts: _common_pb2.NdArray
    segment_to_label: _common_pb2.NdArray
    merges: _containers.RepeatedCompositeFieldContainer[LabelMerge]
    n_elements: int
    def __init__(self, header: _Optional[_Union[_common_pb2.Header, _Mapping]] = ..., labels: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., element_counts: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., segment_to_label: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., merges: _Optional[_Iterable[_Union[LabelMerge, _Mapping]]] = ..., n_elements: _Optional[int] = ...) -> None: ...
