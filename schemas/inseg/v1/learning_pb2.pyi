from . import common_pb2 as _common_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class GeometricDescriptors(_message.Message):
    __slots__ = ("header", "labels", "descriptors", "valid", "point_counts", "extents", "normals", "centroids")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTORS_FIELD_NUMBER: _ClassVar[int]
    VALID_FIELD_NUMBER: _ClassVar[int]
    POINT_COUNTS_FIELD_NUMBER: _ClassVar[int]
    EXTENTS_FIELD_NUMBER: _ClassVar[int]
    NORMALS_FIELD_NUMBER: _ClassVar[int]
    CENTROIDS_FIELD_NUMBER: _ClassVar[int]
    header: _common_pb2.Header
    labels: _common_pb2.NdArray
    descriptors: _common_pb2.NdArray
    valid: _common_pb2.NdArray
    point_counts: _common_pb2.NdArray
    extents: _common_pb2.NdArray
    normals: _common_pb2.NdArray
    centroids: _common_pb2.NdArray
    def __init__(self, header: _Optional[_Union[_common_pb2.Header, _Mapping]] = ..., labels: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., descriptors: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., valid: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., point_counts: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., extents: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., normals: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., centroids: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ...) -> None: ...

class SegmentPool(_message.Message):
    __slots__ = ("header", "labels", "pixel_counts", "cnn_sums", "entropy_sums", "prob_sums")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    PIXEL_COUNTS_FIELD_NUMBER: _ClassVar[int]
    CNN_SUMS_FIELD_NUMBER: _ClassVar[int]
    ENTROPY_SUMS_FIELD_NUMBER: _ClassVar[int]
    PROB_SUMS_FIELD_NUMBER: _ClassVar[int]
    header: _common_pb2.Header
    labels: _common_pb2.NdArray
    pixel_counts: _common_pb2.NdArray
    cnn_sums: _common_pb2.NdArray
    entropy_sums: _common_pb2.NdArray
    prob_sums: _common_pb2.NdArray
    def __init__(self, header: _Optional[_Union[_common_pb2.Header, _Mapping]] = ..., labels: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., pixel_counts: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., cnn_sums: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., entropy_sums: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., prob_sums: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ...) -> None: ...

class SegmentFeatures(_message.Message):
    __slots__ = ("header", "frame_labels", "frame_pixel_counts", "frame_cnn_sums", "frame_entropy_sums", "frame_prob_sums", "labels", "cnn", "geo", "entropy", "pixel_counts", "geo_counts", "mean_probs", "table_bytes", "baseline_bytes", "shape")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    FRAME_LABELS_FIELD_NUMBER: _ClassVar[int]
    FRAME_PIXEL_COUNTS_FIELD_NUMBER: _ClassVar[int]
    FRAME_CNN_SUMS_FIELD_NUMBER: _ClassVar[int]
    FRAME_ENTROPY_SUMS_FIELD_NUMBER: _ClassVar[int]
    FRAME_PROB_SUMS_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    CNN_FIELD_NUMBER: _ClassVar[int]
    GEO_FIELD_NUMBER: _ClassVar[int]
    ENTROPY_FIELD_NUMBER: _ClassVar[int]
    PIXEL_COUNTS_FIELD_NUMBER: _ClassVar[int]
    GEO_COUNTS_FIELD_NUMBER: _ClassVar[int]
    MEAN_PROBS_FIELD_NUMBER: _ClassVar[int]
    TABLE_BYTES_FIELD_NUMBER: _ClassVar[int]
    BASELINE_BYTES_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    header: _common_pb2.Header
    frame_labels: _common_pb2.NdArray
    frame_pixel_counts: _common_pb2.NdArray
    frame_cnn_sums: _common_pb2.NdArray
    frame_entropy_sums: _common_pb2.NdArray
    frame_prob_sums: _common_pb2.NdArray
    labels: _common_pb2.NdArray
    cnn: _common_pb2.NdArray
    geo: _common_pb2.NdArray
    entropy: _common_pb2.NdArray
    pixel_counts: _common_pb2.NdArray
    geo_counts: _common_pb2.NdArray
    mean_probs: _common_pb2.NdArray
    table_bytes: int
    baseline_bytes: int
    shape: _common_pb2.NdArray
    def __init__(self, header: _Optional[_Union[_common_pb2.Header, _Mapping]] = ..., frame_labels: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., frame_pixel_counts: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., frame_cnn_sums: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., frame_entropy_sums: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., frame_prob_sums: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., labels: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., cnn: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., geo: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., entropy: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., pixel_counts: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., geo_counts: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., mean_probs: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., table_bytes: _Optional[int] = ..., baseline_bytes: _Optional[int] = ..., shape: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ...) -> None: ...

class ClusterAssignments(_message.Message):
    __slots__ = ("header", "labels", "clusters", "n_clusters", "iterations", "converged", "mode")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    CLUSTERS_FIELD_NUMBER: _ClassVar[int]
    N_CLUSTERS_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    CONVERGED_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    header: _common_pb2.Header
    labels: _common_pb2.NdArray
    clusters: _common_pb2.NdArray
    n_clusters: int
    iterations: int
    converged: bool
    mode: str
    def __init__(self, header: _Optional[_Union[_common_pb2.Header, _Mapping]] = ..., labels: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., clusters: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., n_clusters: _Optional[int] = ..., iterations: _Optional[int] = ..., converged: _Optional[bool] = ..., mode: _Optional[str] = ...) -> None: ...

class NetworkOutputs(_message.Message):
    __slots__ = ("header", "probs", "features")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    PROBS_FIELD_NUMBER: _ClassVar[int]
    FEATURES_FIELD_NUMBER: _ClassVar[int]
    header: _common_pb2.Header
    probs: _common_pb2.NdArray
    features: _common_pb2.NdArray
    def __init__(self, header: _Optional[_Union[_common_pb2.Header, _Mapping]] = ..., probs: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ..., features: _Optional[_Union[_common_pb2.NdArray, _Mapping]] = ...) -> None: ...
