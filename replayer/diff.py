"""Compare two recordings message by message, field by field, with tolerances.

    from inseg_log.replayer.diff import DiffOptions, diff_recordings, parse_tolerance

    report = diff_recordings("a.mcap", "b.mcap", DiffOptions(rtol=1e-6))
    print(report.format_text())        # first divergence and a per-stage table
    assert report.equal

    # label images as partitions (ids may be renumbered), poses by their error
    options = DiffOptions(tolerances=dict(map(parse_tolerance, [
        "/cluster/image=partition:0.99", "/slam/pose=pose:0.001,0.1deg"])))

Messages of inseg-log recordings are matched by (channel, frame); recordings without a frame
index (foreign MCAP files) are compared message by message in log-time order: the n-th message
of a channel in A against the n-th of the same channel in B, log times included. Messages are
compared recursively through their protobuf fields. ``inseg.v1.NdArray`` fields compare as
NumPy arrays (dtype, shape, then values) and ``foxglove.RawImage`` data as the image array of its
encoding; float scalars and arrays pass when ``|a - b| <= atol + rtol * |b|`` (NaN equals NaN);
everything else must be equal. A message present in one file only is a divergence. Timing
channels and ``wall_ms``/``cpu_ms`` fields are ignored unless ``include_timing``. Field names in
options are ``TOPIC.FIELD[.SUB...]`` patterns (``fnmatch``; ``*`` matches across ``/`` and
``.``), and a pattern also covers the sub-fields of the field it names.

Two label-aware modes replace the element-wise comparison where a pattern selects them:

* ``partition[:MIN_ARI[,MAX_CHANGED]]``: integer arrays (label images, id lists) compare as
  partitions of their elements, whatever the id numbering: ids are matched one to one by overlap
  (largest overlaps first), the elements outside matched pairs are "changed", and the adjusted
  Rand index (ARI) of the two partitions is computed. It passes when ARI >= MIN_ARI and the
  changed fraction <= MAX_CHANGED (bare ``partition``: the same partition, ARI 1 and nothing
  changed; with MIN_ARI alone any changed fraction).
* ``pose:METRES[,ANGLE]`` (ANGLE in radians, or with a ``deg``/``rad`` suffix): poses
  (``translation``/``rotation`` or ``position``/``orientation`` messages) compare by translation
  distance and rotation angle between them.

The report carries the worst ARI, changed fraction and pose errors of every channel compared
in one of these modes. See docs/replay.md.
"""

from __future__ import annotations

import fnmatch
import json
import math
import re
from collections import Counter, deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from inseg_log.arrays import IMAGE_ENCODINGS, unpack_image
from inseg_log.errors import ConfigError, RecordingError
from inseg_log.manifest import FRAME_INDEX_METADATA, MANIFEST_METADATA
from inseg_log.replayer.reader import RecordedMessage, Recording
from inseg_log.replayer.replay import FrameRange, stage_of_topic
from inseg_log.stage import Stage

TIMING_IGNORES = ("/timing/*", "*.wall_ms", "*.cpu_ms")
_NDARRAY = "inseg.v1.NdArray"
_RAW_IMAGE = "foxglove.RawImage"
_INDEX = re.compile(r"\[\d+\]")
#: (translation field, rotation field) pairs of pose-like messages.
_POSE_FIELDS = (("translation", "rotation"), ("position", "orientation"))
_TOL_FORMS = (
    "expected TOPIC.FIELD=RTOL,ATOL, TOPIC=partition[:MIN_ARI[,MAX_CHANGED]] "
    "or TOPIC=pose:METRES[,ANGLE[deg|rad]]"
)


@dataclass(frozen=True)
class Tolerance:
    """``|a - b| <= atol + rtol * |b|`` (element-wise, B is the reference)."""

    rtol: float = 0.0
    atol: float = 0.0


@dataclass(frozen=True)
class PartitionTolerance:
    """Integer arrays compare as partitions: pass when ARI >= ``min_ari`` and the fraction of
    elements outside the overlap-matched id pairs is <= ``max_changed``."""

    min_ari: float = 1.0
    max_changed: float = 0.0


@dataclass(frozen=True)
class PoseTolerance:
    """Poses compare by translation distance (m) and rotation angle (rad) between them."""

    translation_m: float = 0.0
    rotation_rad: float = 0.0


FieldTolerance = Tolerance | PartitionTolerance | PoseTolerance


@dataclass(frozen=True)
class DiffOptions:
    """What to compare and how closely.

    Attributes:
        rtol, atol: default tolerance of float values (0: bit-exact except NaN == NaN, -0 == 0).
        tolerances: ``TOPIC.FIELD`` pattern -> Tolerance, PartitionTolerance or PoseTolerance;
            among the numeric ones the last matching pattern wins, and likewise among the
            label-aware (partition/pose) ones.
        ignore: ``TOPIC`` or ``TOPIC.FIELD`` patterns left out of the comparison.
        stage: compare only the channels of this stage ("source", "pipeline" or a table name).
        frames: compare only these frames (recordings with a frame index only).
        include_timing: also compare timing channels and wall_ms/cpu_ms fields.
    """

    rtol: float = 0.0
    atol: float = 0.0
    tolerances: Mapping[str, FieldTolerance] = field(default_factory=dict)
    ignore: Sequence[str] = ()
    stage: str | None = None
    frames: FrameRange | None = None
    include_timing: bool = False

    def __post_init__(self) -> None:
        for name, value in (("rtol", self.rtol), ("atol", self.atol)):
            if not (value >= 0 and math.isfinite(value)):
                raise ConfigError(f"--{name} must be a finite number >= 0 (got {value})")

    @property
    def ignore_patterns(self) -> tuple[str, ...]:
        return tuple(self.ignore) + (() if self.include_timing else TIMING_IGNORES)


def _numbers(text: str, value: str, count: range) -> list[float]:
    parts = [p.strip() for p in value.split(",")] if value else []
    if len(parts) not in count:
        raise ConfigError(f"invalid --tol {text!r}: {_TOL_FORMS}")
    try:
        numbers = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"invalid --tol {text!r}: tolerances must be numbers") from None
    if not all(x >= 0 and math.isfinite(x) for x in numbers):
        raise ConfigError(f"invalid --tol {text!r}: tolerances must be finite and >= 0")
    return numbers


def parse_tolerance(text: str) -> tuple[str, FieldTolerance]:
    """Parse one ``--tol``: ``TOPIC.FIELD=RTOL,ATOL``, ``TOPIC[.FIELD]=partition[:MIN_ARI[,
    MAX_CHANGED]]`` or ``TOPIC[.FIELD]=pose:METRES[,ANGLE]`` (ANGLE in rad, or ``0.1deg``)."""
    key, sep, value = text.rpartition("=")
    if not sep or not key:
        raise ConfigError(f"invalid --tol {text!r}: {_TOL_FORMS}")
    mode, colon, params = value.partition(":")
    mode = mode.strip().lower()
    if mode == "partition":
        if colon and not params.strip():
            raise ConfigError(f"invalid --tol {text!r}: {_TOL_FORMS}")
        numbers = _numbers(text, params, range(0, 3))
        if numbers and numbers[0] > 1:
            raise ConfigError(f"invalid --tol {text!r}: MIN_ARI must be <= 1")
        if not numbers:
            return key, PartitionTolerance()
        max_changed = numbers[1] if len(numbers) == 2 else 1.0
        return key, PartitionTolerance(min_ari=numbers[0], max_changed=max_changed)
    if mode == "pose":
        parts = [p.strip() for p in params.split(",")] if params.strip() else []
        scale = 1.0
        if len(parts) == 2:
            angle = parts[1].lower()
            for suffix, factor in (("deg", math.pi / 180.0), ("rad", 1.0)):
                if angle.endswith(suffix):
                    parts[1], scale = angle.removesuffix(suffix).strip(), factor
                    break
        metres, *angle_value = _numbers(text, ",".join(parts), range(1, 3))
        return key, PoseTolerance(metres, angle_value[0] * scale if angle_value else 0.0)
    rtol, atol = _numbers(text, value, range(2, 3))
    return key, Tolerance(rtol, atol)


def _covers(pattern: str, path: str) -> bool:
    """``pattern`` names ``path`` or a parent of it (``a.b`` covers ``a.b.c`` and ``a.b[2]``)."""
    return (
        fnmatch.fnmatchcase(path, pattern)
        or fnmatch.fnmatchcase(path, pattern + ".*")
        or fnmatch.fnmatchcase(path, pattern + "[[]*")
    )


# -- partitions and poses ---------------------------------------------------------------------


@dataclass(frozen=True)
class PartitionComparison:
    """Two labellings of the same N elements compared as partitions.

    Attributes:
        total: N.
        changed: elements outside the one-to-one id matching (ids paired by largest overlap
            first): 0 exactly when the partitions are equal whatever the numbering.
        ari: adjusted Rand index (1: equal partitions; about 0: unrelated).
        ids_a, ids_b: distinct ids in A and in B.
    """

    total: int
    changed: int
    ari: float
    ids_a: int
    ids_b: int

    @property
    def changed_fraction(self) -> float:
        return self.changed / self.total if self.total else 0.0


def compare_partitions(a: np.ndarray, b: np.ndarray) -> PartitionComparison:
    """Compare the integer labellings ``a`` and ``b`` (same shape, any ids) as partitions.

    Builds the sparse contingency table n_ij (elements with id i in A and j in B), matches ids
    greedily by overlap (largest n_ij first, each id used once; ties by id), and computes
    ``ARI = (sum C(n_ij, 2) - E) / ((sum C(a_i, 2) + sum C(b_j, 2)) / 2 - E)`` with
    ``E = sum C(a_i, 2) * sum C(b_j, 2) / C(N, 2)`` (Hubert and Arabie 1985); when the
    denominator vanishes (both partitions trivial) ARI is 1 for equal partitions, else 0.
    """
    fa, fb = np.asarray(a).ravel(), np.asarray(b).ravel()
    if fa.shape != fb.shape:
        raise ValueError(f"partitions of different sizes: {fa.size} vs {fb.size}")
    n = int(fa.size)
    if n == 0:
        return PartitionComparison(0, 0, 1.0, 0, 0)
    ids_a, inv_a = np.unique(fa, return_inverse=True)
    ids_b, inv_b = np.unique(fb, return_inverse=True)
    pair_keys, overlap = np.unique(
        inv_a.astype(np.int64) * len(ids_b) + inv_b.astype(np.int64), return_counts=True
    )
    rows, cols = pair_keys // len(ids_b), pair_keys % len(ids_b)
    used_a = np.zeros(len(ids_a), bool)
    used_b = np.zeros(len(ids_b), bool)
    matched = 0
    for k in np.lexsort((pair_keys, -overlap)):  # one step per id pair (never per element)
        i, j = rows[k], cols[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            matched += int(overlap[k])
    changed = n - matched

    def pairs(counts: np.ndarray) -> float:
        c = counts.astype(np.float64)
        return float(np.sum(c * (c - 1.0) / 2.0))

    index = pairs(overlap)
    sum_a, sum_b = pairs(np.bincount(inv_a.ravel())), pairs(np.bincount(inv_b.ravel()))
    expected = sum_a * sum_b / (n * (n - 1) / 2.0) if n > 1 else 0.0
    maximum = (sum_a + sum_b) / 2.0
    if maximum == expected:
        ari = 1.0 if changed == 0 else 0.0
    else:
        ari = (index - expected) / (maximum - expected)
    return PartitionComparison(n, changed, float(ari), len(ids_a), len(ids_b))


def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions."""
    px, py, pz, pw = p
    qx, qy, qz, qw = q
    return np.array(
        [
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
            pw * qw - px * qx - py * qy - pz * qz,
        ]
    )


def pose_error(
    t_a: Sequence[float], q_a: Sequence[float], t_b: Sequence[float], q_b: Sequence[float]
) -> tuple[float, float]:
    """(translation distance, rotation angle in rad) between poses (t, q), q = (x, y, z, w).

    The angle is that of the relative rotation conj(q_a) * q_b, ``2 atan2(|v|, |w|)`` in
    [0, pi] (q and -q are the same rotation). A zero quaternion gives NaN.
    """
    ta, tb = np.asarray(t_a, np.float64), np.asarray(t_b, np.float64)
    qa, qb = np.asarray(q_a, np.float64), np.asarray(q_b, np.float64)
    na, nb = np.linalg.norm(qa), np.linalg.norm(qb)
    if na == 0 or nb == 0:
        return float(np.linalg.norm(ta - tb)), float("nan")
    rel = _quat_mul(qa / na * np.array([-1.0, -1.0, -1.0, 1.0]), qb / nb)
    angle = 2.0 * math.atan2(float(np.linalg.norm(rel[:3])), abs(float(rel[3])))
    return float(np.linalg.norm(ta - tb)), angle


def _pose_fields(message: Any) -> tuple[str, str] | None:
    names = {fd.name for fd in message.DESCRIPTOR.fields}
    for t, r in _POSE_FIELDS:
        if t in names and r in names:
            return t, r
    return None


# -- field comparison -------------------------------------------------------------------------


@dataclass
class FieldDifference:
    """How one field of one message differs (``measures``: ARI, changed fraction, pose
    errors of a label-aware comparison)."""

    field: str
    reason: str
    max_abs: float = 0.0
    max_rel: float = 0.0
    count: int = 1
    total: int = 1
    measures: dict[str, float] = field(default_factory=dict)


#: measure -> True when larger is worse.
_WORSE_HIGH = {"changed_fraction": True, "ari": False, "translation_m": True, "rotation_deg": True}


def _worst(into: dict[str, float], measures: Mapping[str, float]) -> None:
    for key, value in measures.items():
        old = into.get(key)
        high = _WORSE_HIGH.get(key, True)
        if old is None or (value > old if high else value < old) or math.isnan(value):
            into[key] = value


class _Comparer:
    """Compares two decoded messages of one topic; collects FieldDifference records and the
    measures of label-aware comparisons (worst values)."""

    def __init__(self, topic: str, options: DiffOptions) -> None:
        self.topic = topic
        self.options = options
        self.ignores = options.ignore_patterns
        self.out: list[FieldDifference] = []
        self.measures: dict[str, float] = {}

    def _qualified(self, path: str) -> str:
        return f"{self.topic}.{_INDEX.sub('', path)}" if path else self.topic

    def ignored(self, path: str) -> bool:
        name = self._qualified(path)
        return any(_covers(p, name) for p in self.ignores)

    def tolerance(self, path: str) -> Tolerance:
        name = self._qualified(path)
        chosen = Tolerance(self.options.rtol, self.options.atol)
        for pattern, tol in self.options.tolerances.items():
            if isinstance(tol, Tolerance) and _covers(pattern, name):
                chosen = tol
        return chosen

    def mode(self, path: str) -> PartitionTolerance | PoseTolerance | None:
        """The label-aware comparison selected for ``path`` (the last matching pattern)."""
        name = self._qualified(path)
        chosen = None
        for pattern, tol in self.options.tolerances.items():
            if not isinstance(tol, Tolerance) and _covers(pattern, name):
                chosen = tol
        return chosen

    def add(self, path: str, reason: str, **kw: Any) -> None:
        self.out.append(FieldDifference(field=path or "(message)", reason=reason, **kw))

    # -- messages ---------------------------------------------------------------------------
    def message(self, a: Any, b: Any, path: str = "") -> None:
        if self.ignored(path):
            return
        if isinstance(a, bytes | bytearray) or isinstance(b, bytes | bytearray):
            if a != b:
                self.add(path, "undecodable payloads differ")
            return
        name_a, name_b = a.DESCRIPTOR.full_name, b.DESCRIPTOR.full_name
        if name_a != name_b:
            self.add(path, f"message type {name_a} vs {name_b}")
            return
        if name_a == _NDARRAY:
            self.ndarray(a, b, path)
            return
        skip: tuple[str, ...] = ()
        mode = self.mode(path)
        if isinstance(mode, PoseTolerance) and (pose := _pose_fields(a)) is not None:
            self.pose(a, b, path, pose, mode)
            skip = pose
        for fd in a.DESCRIPTOR.fields:
            if fd.name in skip:
                continue
            sub = f"{path}.{fd.name}" if path else fd.name
            if self.ignored(sub):
                continue
            if name_a == _RAW_IMAGE and fd.name == "data":
                self.image_data(a, b, sub)
                continue
            self.value(fd, getattr(a, fd.name), getattr(b, fd.name), sub, a, b)

    def value(self, fd: Any, va: Any, vb: Any, path: str, a: Any, b: Any) -> None:
        is_message = fd.type == fd.TYPE_MESSAGE
        repeated = fd.is_repeated
        if repeated and is_message:
            if len(va) != len(vb):
                self.add(path, f"{len(va)} vs {len(vb)} entries")
            for i, (ea, eb) in enumerate(zip(va, vb, strict=False)):
                self.message(ea, eb, f"{path}[{i}]")
        elif repeated:
            if len(va) != len(vb):
                self.add(path, f"{len(va)} vs {len(vb)} entries")
            elif len(va):
                self.arrays(np.asarray(list(va)), np.asarray(list(vb)), path)
        elif is_message:
            has_a, has_b = a.HasField(fd.name), b.HasField(fd.name)
            if has_a != has_b:
                self.add(path, "set in A only" if has_a else "set in B only")
            elif has_a:
                self.message(va, vb, path)
        elif fd.type in (fd.TYPE_FLOAT, fd.TYPE_DOUBLE):
            self.arrays(np.asarray([va], np.float64), np.asarray([vb], np.float64), path)
        elif va != vb:
            shown = (repr(va)[:40], repr(vb)[:40])
            diff = abs(va - vb) if isinstance(va, int) and not isinstance(va, bool) else 1.0
            self.add(path, f"{shown[0]} vs {shown[1]}", max_abs=float(diff))

    def ndarray(self, a: Any, b: Any, path: str) -> None:
        if a.dtype != b.dtype and not isinstance(self.mode(path), PartitionTolerance):
            self.add(path, f"dtype {a.dtype} vs {b.dtype}")
            return
        if list(a.shape) != list(b.shape):
            self.add(path, f"shape {tuple(a.shape)} vs {tuple(b.shape)}")
            return
        try:
            from inseg_log.arrays import unpack_array

            xa, xb = unpack_array(a), unpack_array(b)
        except (TypeError, ValueError) as exc:
            if a.data != b.data:
                self.add(path, f"undecodable arrays differ ({exc})")
            return
        if xa.dtype != xb.dtype and not (xa.dtype.kind in "biu" and xb.dtype.kind in "biu"):
            self.add(path, f"dtype {a.dtype} vs {b.dtype}")
            return
        self.arrays(xa, xb, path)

    def image_data(self, a: Any, b: Any, path: str) -> None:
        if a.data == b.data:
            return
        same_layout = (a.encoding, a.width, a.height, a.step) == (
            b.encoding,
            b.width,
            b.height,
            b.step,
        )
        if a.encoding in IMAGE_ENCODINGS and same_layout:
            try:
                self.arrays(unpack_image(a), unpack_image(b), path)
                return
            except ValueError:
                pass
        self.add(path, f"image data differs ({len(a.data)} vs {len(b.data)} bytes)")

    def arrays(self, xa: np.ndarray, xb: np.ndarray, path: str) -> None:
        if xa.shape != xb.shape:
            self.add(path, f"shape {xa.shape} vs {xb.shape}")
            return
        mode = self.mode(path)
        if (
            isinstance(mode, PartitionTolerance)
            and xa.dtype.kind in "biu"
            and xb.dtype.kind in "biu"
        ):
            self.partition(xa, xb, path, mode)
            return
        if xa.size == 0:
            return
        stats = array_difference(xa, xb, self.tolerance(path))
        if stats is not None:
            count, max_abs, max_rel = stats
            self.add(
                path,
                f"{count} of {xa.size} values differ",
                max_abs=max_abs,
                max_rel=max_rel,
                count=count,
                total=int(xa.size),
            )

    def partition(self, xa: np.ndarray, xb: np.ndarray, path: str, tol: PartitionTolerance) -> None:
        cmp = compare_partitions(xa, xb)
        measures = {"ari": cmp.ari, "changed_fraction": cmp.changed_fraction}
        _worst(self.measures, measures)
        if cmp.ari >= tol.min_ari and cmp.changed_fraction <= tol.max_changed:
            return
        self.add(
            path,
            f"partition differs: {cmp.changed} of {cmp.total} elements changed "
            f"({100 * cmp.changed_fraction:.3g} %), ARI {cmp.ari:.6g} "
            f"({cmp.ids_a} vs {cmp.ids_b} ids; allowed ARI >= {tol.min_ari:g}, "
            f"changed <= {100 * tol.max_changed:g} %)",
            max_abs=cmp.changed_fraction,
            count=cmp.changed,
            total=cmp.total,
            measures=measures,
        )

    def pose(self, a: Any, b: Any, path: str, names: tuple[str, str], tol: PoseTolerance) -> None:
        def parts(m: Any) -> tuple[list[float], list[float]]:
            t, q = getattr(m, names[0]), getattr(m, names[1])
            return [t.x, t.y, t.z], [q.x, q.y, q.z, q.w]

        (ta, qa), (tb, qb) = parts(a), parts(b)
        dt, dr = pose_error(ta, qa, tb, qb)
        measures = {"translation_m": dt, "rotation_deg": math.degrees(dr)}
        _worst(self.measures, measures)
        if dt <= tol.translation_m and dr <= tol.rotation_rad:  # NaN fails
            return
        self.add(
            f"{path}.{names[0]}" if path else names[0],
            f"pose differs: translation {dt:.6g} m, rotation {math.degrees(dr):.6g} deg "
            f"(allowed {tol.translation_m:g} m, {math.degrees(tol.rotation_rad):g} deg)",
            max_abs=dt,
            measures=measures,
        )


def array_difference(
    a: np.ndarray, b: np.ndarray, tol: Tolerance
) -> tuple[int, float, float] | None:
    """(count of elements outside ``tol``, max |a - b|, max |a - b| / |b|) or None if within.

    Integers and booleans compare exactly when both tolerances are 0; NaN equals NaN; a NaN
    against a number counts as an infinite difference. ``|b| = 0`` with ``a != b`` gives an
    infinite relative difference.
    """
    exact = tol.rtol == 0 and tol.atol == 0
    if a.dtype.kind in "biu" and b.dtype.kind in "biu" and exact:
        bad = a != b
        if not bad.any():
            return None
        da = np.abs(a.astype(np.float64) - b.astype(np.float64))
    else:
        fa, fb = a.astype(np.float64), b.astype(np.float64)
        both_nan = np.isnan(fa) & np.isnan(fb)
        with np.errstate(invalid="ignore", over="ignore"):
            da = np.abs(fa - fb)
            da = np.where(both_nan | (fa == fb), 0.0, da)
            da = np.where(np.isnan(da), np.inf, da)
            bad = da > tol.atol + tol.rtol * np.abs(fb)
        if not bad.any():
            return None
    with np.errstate(divide="ignore", invalid="ignore"):
        ref = np.abs(b.astype(np.float64))
        rel = np.where(ref > 0, da / ref, np.where(da > 0, np.inf, 0.0))
    return int(bad.sum()), float(da[bad].max()), float(rel[bad].max())


def compare_messages(
    topic: str, a: Any, b: Any, options: DiffOptions | None = None
) -> list[FieldDifference]:
    """Every field difference between two decoded messages of ``topic``."""
    comparer = _Comparer(topic, options or DiffOptions())
    comparer.message(a, b)
    return comparer.out


# -- recordings -------------------------------------------------------------------------------


@dataclass
class Divergence:
    """The first difference found (in frame order, then stage order, then topic; without a
    frame index: in log-time order, ``frame`` then being the message's position in its
    channel)."""

    frame: int
    stage: str
    channel: str
    field: str
    reason: str
    max_abs: float
    max_rel: float
    count: int
    total: int
    log_time_ns: int | None = None
    measures: dict[str, float] = field(default_factory=dict)


@dataclass
class ChannelSummary:
    """Per channel: frames (messages, without a frame index) compared and differing; for a
    label-aware comparison, ``mode`` and the worst ``measures`` (``ari`` lowest,
    ``changed_fraction``, ``translation_m``, ``rotation_deg`` highest) over all of them."""

    topic: str
    stage: str
    frames: int = 0
    frames_differing: int = 0
    first_differing_frame: int | None = None
    first_field: str | None = None
    mode: str | None = None
    measures: dict[str, float] = field(default_factory=dict)


@dataclass
class StageSummary:
    stage: str
    channels: int = 0
    frames: int = 0
    frames_differing: int = 0
    first_differing_frame: int | None = None


@dataclass
class DiffReport:
    """Outcome of ``diff_recordings``. ``matched_by``: "frame" (inseg-log recordings) or
    "message" (files without a frame index, compared in log-time order)."""

    a: str
    b: str
    first: Divergence | None
    stages: list[StageSummary]
    channels: list[ChannelSummary]
    matched_by: str = "frame"

    @property
    def equal(self) -> bool:
        return self.first is None

    def to_json(self) -> dict[str, Any]:
        return {
            "a": self.a,
            "b": self.b,
            "equal": self.equal,
            "matched_by": self.matched_by,
            "first_divergence": _jsonable(asdict(self.first)) if self.first else None,
            "stages": [asdict(s) for s in self.stages],
            "channels": [_jsonable(asdict(c)) for c in self.channels],
        }

    def format_text(self) -> str:
        unit = "frame" if self.matched_by == "frame" else "message"
        lines = [f"A: {self.a}", f"B: {self.b}"]
        if self.matched_by == "message":
            lines.append(
                "no frame index (not inseg-log recordings): every message compared, "
                "channel by channel in log-time order"
            )
        first = self.first
        if first is None:
            lines.append("equal within tolerance")
        else:
            when = (
                f" (log time {first.log_time_ns} ns)"
                if first.log_time_ns is not None and self.matched_by == "message"
                else ""
            )
            lines.append(
                f"first divergence: {unit} {first.frame}{when}, stage {first.stage}, "
                f"channel {first.channel}, field {first.field}: {first.reason}"
                + (
                    ""
                    if first.measures
                    else f" (max abs {_num(first.max_abs)}, max rel {_num(first.max_rel)}, "
                    f"{first.count} of {first.total} elements)"
                )
            )
        lines.append("")
        header = ("stage", "channels", f"{unit}s", "differing", f"first differing {unit}")
        rows = [
            (
                s.stage,
                str(s.channels),
                str(s.frames),
                str(s.frames_differing),
                "-" if s.first_differing_frame is None else str(s.first_differing_frame),
            )
            for s in self.stages
        ]
        widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
        for row in [header, *rows]:
            lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
        aware = [c for c in self.channels if c.mode]
        if aware:
            lines.append("")
            lines.append("label-aware channels (worst over the compared messages):")
            for c in aware:
                lines.append(f"  {c.topic} ({c.mode}): {_measures_text(c.measures)}")
        differing = [c for c in self.channels if c.frames_differing]
        if differing:
            lines.append("")
            lines.append("differing channels:")
            for c in differing:
                lines.append(
                    f"  {c.topic} ({c.stage}): {c.frames_differing} of {c.frames} {unit}s, "
                    f"first at {unit} {c.first_differing_frame}, field {c.first_field}"
                )
        return "\n".join(lines)


def _measures_text(measures: Mapping[str, float]) -> str:
    parts = []
    if "ari" in measures:
        parts.append(f"ARI {measures['ari']:.6g}")
    if "changed_fraction" in measures:
        parts.append(f"changed {100 * measures['changed_fraction']:.4g} %")
    if "translation_m" in measures:
        parts.append(f"translation {measures['translation_m']:.4g} m")
    if "rotation_deg" in measures:
        parts.append(f"rotation {measures['rotation_deg']:.4g} deg")
    return ", ".join(parts) or "nothing compared"


def _num(x: float) -> str:
    return "inf" if math.isinf(x) else f"{x:.6g}"


def _jsonable(data: dict[str, Any]) -> dict[str, Any]:
    def fix(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return str(v)
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        return v

    return {k: fix(v) for k, v in data.items()}


def _frames(
    rec: Recording, topics: Sequence[str], frames: FrameRange | None
) -> Iterator[tuple[int, dict[str, RecordedMessage]]]:
    wanted = None
    if frames is not None:
        wanted = [f for f in rec.frames if f in frames]
    for frame, _, group in rec.iter_frames(topics, frames=wanted):
        yield frame, group


def _merged(
    a: Iterator[tuple[int, dict[str, RecordedMessage]]],
    b: Iterator[tuple[int, dict[str, RecordedMessage]]],
) -> Iterator[tuple[int, dict[str, RecordedMessage], dict[str, RecordedMessage]]]:
    """Join two ascending per-frame streams on the frame number."""
    end = (math.inf, {})
    fa, ga = next(a, end)
    fb, gb = next(b, end)
    while fa != math.inf or fb != math.inf:
        frame = min(fa, fb)
        yield int(frame), (ga if fa == frame else {}), (gb if fb == frame else {})
        if fa == frame:
            fa, ga = next(a, end)
        if fb == frame:
            fb, gb = next(b, end)


def has_frame_index(rec: Recording) -> bool:
    """True for inseg-log recordings (their messages' sequence numbers are frame indices)."""
    return MANIFEST_METADATA in rec.metadata or FRAME_INDEX_METADATA in rec.metadata


def _paired_messages(
    rec_a: Recording, topics_a: Sequence[str], rec_b: Recording, topics_b: Sequence[str]
) -> Iterator[tuple[int, dict[str, RecordedMessage], dict[str, RecordedMessage]]]:
    """Every message of both files, the n-th of a channel in A paired with the n-th of that
    channel in B, in log-time order; yields (n, {topic: A's}, {topic: B's}), one-sided where
    a file has no n-th message. Only messages waiting for their partner are held."""
    shared = set(topics_a) & set(topics_b)
    waiting: tuple[dict[str, deque[RecordedMessage]], dict[str, deque[RecordedMessage]]] = (
        {t: deque() for t in shared},
        {t: deque() for t in shared},
    )
    position: Counter[str] = Counter()

    def emit(topic: str, ma: RecordedMessage | None, mb: RecordedMessage | None):
        n = position[topic]
        position[topic] += 1
        return n, ({topic: ma} if ma else {}), ({topic: mb} if mb else {})

    streams = (rec_a.messages(topics_a), rec_b.messages(topics_b))
    heads = [next(streams[0], None), next(streams[1], None)]
    while heads[0] is not None or heads[1] is not None:
        side = (
            0
            if heads[1] is None
            or (heads[0] is not None and heads[0].log_time_ns <= heads[1].log_time_ns)
            else 1
        )
        msg = heads[side]
        assert msg is not None
        heads[side] = next(streams[side], None)
        topic = msg.topic
        if topic not in shared:
            yield emit(topic, msg, None) if side == 0 else emit(topic, None, msg)
            continue
        other = waiting[1 - side][topic]
        if other:
            partner = other.popleft()
            yield emit(topic, msg, partner) if side == 0 else emit(topic, partner, msg)
        else:
            waiting[side][topic].append(msg)
    for side in (0, 1):  # the longer file's extra messages of a channel
        for topic in sorted(shared):
            for msg in waiting[side][topic]:
                yield emit(topic, msg, None) if side == 0 else emit(topic, None, msg)


def known_stages(stage_classes: Sequence[type[Stage]], *recs: Recording) -> list[str]:
    """Stage names in comparison order: source, pipeline, the table, then any others."""
    names = ["source", "pipeline", *(cls.name for cls in stage_classes)]
    for rec in recs:
        for topic in rec.channels:
            stage = stage_of_topic(stage_classes, topic)
            if stage not in names:
                names.append(stage)
    return names


def _topic_mode(topic: str, options: DiffOptions) -> str | None:
    """The label-aware mode ("partition", "pose") a pattern selects for ``topic`` or a field."""
    chosen = None
    for pattern, tol in options.tolerances.items():
        if isinstance(tol, Tolerance):
            continue
        head = pattern.split(".", 1)[0]
        if _covers(pattern, topic) or fnmatch.fnmatchcase(topic, head):
            chosen = "partition" if isinstance(tol, PartitionTolerance) else "pose"
    return chosen


def diff_recordings(
    path_a: str | Path,
    path_b: str | Path,
    options: DiffOptions | None = None,
    stage_classes: Sequence[type[Stage]] | None = None,
) -> DiffReport:
    """Compare recording A with recording B (the reference) message by message.

    Raises RecordingError for unreadable files and ConfigError for an unknown ``options.stage``
    (or a frame range for files without a frame index).
    """
    options = options or DiffOptions()
    if stage_classes is None:
        from inseg_log.stages.table import STAGE_TABLE

        stage_classes = STAGE_TABLE
    with Recording.open(path_a) as rec_a, Recording.open(path_b) as rec_b:
        order = known_stages(stage_classes, rec_a, rec_b)
        if options.stage is not None and options.stage not in order:
            raise ConfigError(f"unknown stage {options.stage!r}; known stages: {', '.join(order)}")
        by_frame = has_frame_index(rec_a) and has_frame_index(rec_b)
        if not by_frame and options.frames is not None:
            without = rec_a.path if not has_frame_index(rec_a) else rec_b.path
            raise ConfigError(
                f"--frames needs recordings with a frame index; {without} has none "
                "(not an inseg-log recording): compare all its messages instead"
            )
        if options.frames is not None and not any(
            f in options.frames for f in [*rec_a.frames, *rec_b.frames]
        ):
            span = sorted({*rec_a.frames, *rec_b.frames})
            held = f"{span[0]}..{span[-1]}" if span else "none"
            raise RecordingError(
                f"frames {options.frames} out of range: the recordings hold {held}"
            )
        topics = list(dict.fromkeys([*rec_a.channels, *rec_b.channels]))
        stage_of = {t: stage_of_topic(stage_classes, t) for t in topics}
        ignores = options.ignore_patterns
        topics = [
            t
            for t in topics
            if (options.stage is None or stage_of[t] == options.stage)
            and not any(fnmatch.fnmatchcase(t, p) for p in ignores)
        ]
        topics.sort(key=lambda t: (order.index(stage_of[t]), t))
        channels = {t: ChannelSummary(t, stage_of[t], mode=_topic_mode(t, options)) for t in topics}
        stages = {s: StageSummary(s) for s in order if any(stage_of[t] == s for t in topics)}
        for t in topics:
            stages[stage_of[t]].channels += 1
        first: Divergence | None = None
        in_a = [t for t in topics if t in rec_a.channels]
        in_b = [t for t in topics if t in rec_b.channels]
        if by_frame:
            stream = _merged(
                _frames(rec_a, in_a, options.frames), _frames(rec_b, in_b, options.frames)
            )
        else:
            stream = _paired_messages(rec_a, in_a, rec_b, in_b)
        for frame, group_a, group_b in stream:
            stage_seen: set[str] = set()
            stage_bad: set[str] = set()
            for topic in topics:
                ma, mb = group_a.get(topic), group_b.get(topic)
                if ma is None and mb is None:
                    continue
                summary = channels[topic]
                summary.frames += 1
                stage_seen.add(summary.stage)
                diffs, measures = _message_differences(topic, ma, mb, options, by_frame)
                if summary.mode:
                    _worst(summary.measures, measures or _PERFECT[summary.mode])
                if not diffs:
                    continue
                summary.frames_differing += 1
                stage_bad.add(summary.stage)
                if summary.first_differing_frame is None:
                    summary.first_differing_frame = frame
                    summary.first_field = diffs[0].field
                if first is None:
                    d = diffs[0]
                    stamp = (ma or mb).log_time_ns if (ma or mb) is not None else None
                    first = Divergence(
                        frame, summary.stage, topic, d.field, d.reason, d.max_abs, d.max_rel,
                        d.count, d.total, stamp, dict(d.measures),
                    )  # fmt: skip
            for stage in stage_seen:
                stages[stage].frames += 1
            for stage in stage_bad:
                stages[stage].frames_differing += 1
                if stages[stage].first_differing_frame is None:
                    stages[stage].first_differing_frame = frame
        return DiffReport(
            a=str(path_a),
            b=str(path_b),
            first=first,
            stages=list(stages.values()),
            channels=list(channels.values()),
            matched_by="frame" if by_frame else "message",
        )


#: The measures of identical messages, per label-aware mode.
_PERFECT = {
    "partition": {"ari": 1.0, "changed_fraction": 0.0},
    "pose": {"translation_m": 0.0, "rotation_deg": 0.0},
}


def _message_differences(
    topic: str,
    ma: RecordedMessage | None,
    mb: RecordedMessage | None,
    options: DiffOptions,
    by_frame: bool = True,
) -> tuple[list[FieldDifference], dict[str, float]]:
    """The differences of two messages of ``topic`` and their label-aware measures (empty
    when the payloads are byte-identical). Without a frame index log times count too."""
    if ma is None:
        return [FieldDifference("(message)", "message in B only")], {}
    if mb is None:
        return [FieldDifference("(message)", "message in A only")], {}
    out: list[FieldDifference] = []
    if not by_frame and ma.log_time_ns != mb.log_time_ns:
        name = f"{topic}.log_time"
        if not any(_covers(p, name) for p in options.ignore_patterns):
            out.append(
                FieldDifference(
                    "log_time",
                    f"log time {ma.log_time_ns} vs {mb.log_time_ns} ns",
                    max_abs=float(abs(ma.log_time_ns - mb.log_time_ns)),
                )
            )
    if ma.data == mb.data:
        return out, {}
    comparer = _Comparer(topic, options)
    comparer.message(ma.message, mb.message)
    return out + comparer.out, comparer.measures


def report_json(report: DiffReport) -> str:
    return json.dumps(report.to_json(), indent=2)
