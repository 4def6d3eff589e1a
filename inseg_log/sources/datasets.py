"""Readers for RGB-D dataset folders: TUM RGB-D, ICL-NUIM (TUM layout) and Microsoft 7-Scenes.

Every reader yields ``inseg_log.frame.Frame`` at the processing resolution (default 320x240):
color resized with ``cv2.INTER_AREA``, depth and labels by nearest neighbour (see
``inseg_log.sources.resize``), depth in float32 metres with 0 for invalid readings, intrinsics
scaled with ``Intrinsics.scaled``. Bad input raises ``SourceError`` with a one-line message.

References:
    TUM RGB-D: Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems", IROS 2012;
        file formats and ``associate.py`` from https://cvg.cit.tum.de/data/datasets/rgbd-dataset.
    ICL-NUIM: Handa et al., "A Benchmark for RGB-D Visual Odometry, 3D Reconstruction and SLAM",
        ICRA 2014 (TUM-compatible ``*_frei_png`` release).
    7-Scenes: Shotton et al., "Scene Coordinate Regression Forests for Camera Relocalization in
        RGB-D Images", CVPR 2013.
"""

from __future__ import annotations

import itertools
import re
import sys
from collections.abc import Iterator
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from inseg_log.frame import Frame, Intrinsics
from inseg_log.sources.errors import SourceError
from inseg_log.sources.resize import (
    DEFAULT_HEIGHT,
    DEFAULT_WIDTH,
    FrameResizer,
    clean_depth,
)

# Calibrated color intrinsics published with TUM RGB-D (640x480); "ros" is the ROS default used
# for the TUM "validation" sequences and when nothing better is known.
TUM_INTRINSICS: dict[str, Intrinsics] = {
    "fr1": Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480),
    "fr2": Intrinsics(520.9, 521.0, 325.1, 249.7, 640, 480),
    "fr3": Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480),
    "ros": Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480),
}
# ICL-NUIM in TUM format. The original release states fy = -480.0 (a y-up image convention);
# the TUM-format png images are stored y-down, so the commonly used positive value applies.
ICL_INTRINSICS = Intrinsics(481.20, 480.0, 319.5, 239.5, 640, 480)
SEVEN_SCENES_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)

TUM_DEPTH_SCALE = 5000.0  # png units per metre (TUM and ICL-NUIM)
SEVEN_SCENES_DEPTH_SCALE = 1000.0  # millimetres
TUM_MAX_DIFFERENCE_S = 0.02  # associate.py default
# 7-Scenes has no timestamps; the Kinect v1 ran at 30 Hz, so frame k is stamped k * 1/30 s.
SEVEN_SCENES_FRAME_PERIOD_NS = 33_333_333

TumCamera = Literal["auto", "fr1", "fr2", "fr3", "ros"]
TumOrder = Literal["time", "listed"]
# With order=listed and timestamps that do not increase, frame k is stamped k / 30 s.
LISTED_FRAME_PERIOD_NS = 33_333_333


# --------------------------------------------------------------------------- shared helpers


def associate(
    first_times: np.ndarray, second_times: np.ndarray, max_difference: float
) -> list[tuple[int, int]]:
    """Match two timestamp lists one-to-one by nearest time, as TUM's ``associate.py``.

    Candidate pairs with ``|t1 - t2| < max_difference`` are taken greedily in order of
    increasing difference (ties broken by index), each element used at most once.

    Args:
        first_times: (N,) float64 timestamps (any unit).
        second_times: (M,) float64 timestamps (same unit).
        max_difference: strict tolerance in that unit.

    Returns:
        Index pairs ``(i, j)`` sorted by ``i``.
    """
    a = np.asarray(first_times, dtype=np.float64)
    b = np.asarray(second_times, dtype=np.float64)
    if a.size == 0 or b.size == 0:
        return []
    order = np.argsort(b, kind="stable")
    b_sorted = b[order]
    lo = np.searchsorted(b_sorted, a - max_difference, side="left")
    hi = np.searchsorted(b_sorted, a + max_difference, side="right")
    counts = hi - lo
    ai = np.repeat(np.arange(a.size), counts)
    offsets = np.arange(ai.size) - np.repeat(np.cumsum(counts) - counts, counts)
    bj = order[np.repeat(lo, counts) + offsets]
    diff = np.abs(a[ai] - b[bj])
    keep = diff < max_difference
    ai, bj, diff = ai[keep], bj[keep], diff[keep]
    used_a = np.zeros(a.size, dtype=bool)
    used_b = np.zeros(b.size, dtype=bool)
    pairs: list[tuple[int, int]] = []
    for k in np.lexsort((bj, ai, diff)):  # candidate count ~ N, not per pixel
        i, j = int(ai[k]), int(bj[k])
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            pairs.append((i, j))
    pairs.sort()
    return pairs


def seconds_text_to_ns(text: str, where: str) -> int:
    """Exact conversion of a decimal seconds string (e.g. ``1305031102.175304``) to integer ns."""
    try:
        return int(Decimal(text) * 1_000_000_000)
    except InvalidOperation:
        raise SourceError(f"{where}: bad timestamp {text!r}") from None


def pose_from_translation_quaternion(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray | None:
    """(3,) translation + (4,) quaternion (x, y, z, w) -> (4, 4) float64 transform.

    Returns None for a non-finite or zero quaternion / translation (an unknown pose).
    """
    t = np.asarray(t, dtype=np.float64)
    q = np.asarray(q_xyzw, dtype=np.float64)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))) or np.linalg.norm(q) < 1e-12:
        return None
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    pose[:3, 3] = t
    return pose


def load_color(path: Path) -> np.ndarray:
    """Read an 8-bit color image file as (H, W, 3) uint8 RGB (gray images are replicated)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SourceError(f"cannot read color image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_uint16_png(path: Path, what: str) -> np.ndarray:
    """Read a single-channel 8/16-bit png as (H, W) uint16 (depth units or label ids)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise SourceError(f"cannot read {what} image {path}")
    if image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
        raise SourceError(
            f"{what} image {path} must be single-channel 8/16-bit, got {image.dtype} "
            f"shape {image.shape}"
        )
    return image.astype(np.uint16, copy=False)


def read_intrinsics_file(path: Path, native_width: int, native_height: int) -> Intrinsics:
    """Parse a camera file: a 3x3 K matrix (7-Scenes ``camera-intrinsics.txt``) or a line
    ``fx fy cx cy [...]`` optionally followed by a line ``width height``.

    When no size is given the intrinsics are taken to be for the native image size.
    """
    rows = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            try:
                rows.append([float(v) for v in line.replace(",", " ").split()])
            except ValueError:
                raise SourceError(f"{path}: not a camera file (line {line!r})") from None
    try:
        if len(rows) == 3 and all(len(r) == 3 for r in rows):
            k = np.array(rows)
            return Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], native_width, native_height)
        if rows and len(rows[0]) >= 4:
            fx, fy, cx, cy = rows[0][:4]
            width, height = native_width, native_height
            if len(rows) > 1 and len(rows[1]) == 2:
                if not all(np.isfinite(rows[1])):
                    raise SourceError(f"image size must be finite, got {rows[1]}")
                width, height = int(rows[1][0]), int(rows[1][1])
            return Intrinsics(fx, fy, cx, cy, width, height)
    except SourceError as exc:
        raise SourceError(f"{path}: {exc}") from None
    raise SourceError(f"{path}: expected a 3x3 matrix or 'fx fy cx cy' on the first line")


def fit_intrinsics(intrinsics: Intrinsics, width: int, height: int, where: str) -> Intrinsics:
    """Intrinsics valid for the native image size: scaled when only the resolution differs."""
    if (intrinsics.width, intrinsics.height) == (width, height):
        return intrinsics
    if abs(intrinsics.width * height - intrinsics.height * width) > 0:
        raise SourceError(
            f"{where}: intrinsics are for {intrinsics.width}x{intrinsics.height} but images are "
            f"{width}x{height} (different aspect ratio)"
        )
    return intrinsics.scaled(width, height)


def intrinsics_dict(k: Intrinsics) -> dict[str, float]:
    """JSON-able form of an ``Intrinsics``."""
    return {
        "fx": k.fx,
        "fy": k.fy,
        "cx": k.cx,
        "cy": k.cy,
        "width": k.width,
        "height": k.height,
    }


_PNG_END = b"IEND\xaeB`\x82"  # the last chunk of every complete PNG
_JPEG_END = b"\xff\xd9"  # end-of-image marker


def image_file_problem(path: Path, check_content: bool = True) -> str:
    """Why an image file cannot be a frame, without decoding it ("" when it looks fine).

    "missing file", "empty file"; with ``check_content`` also "unreadable file (not an
    image)" (OpenCV knows no decoder for its first bytes) and "unreadable file (truncated)"
    (a PNG without its IEND chunk, a JPEG without its end-of-image marker). Reads at most
    the file's first and last bytes.
    """
    if not path.is_file():
        return "missing file"
    size = path.stat().st_size
    if size == 0:
        return "empty file"
    if not check_content:
        return ""
    if not cv2.haveImageReader(str(path)):
        return "unreadable file (not an image)"
    with open(path, "rb") as stream:
        head = stream.read(8)
        stream.seek(max(size - 64, 0))
        tail = stream.read().rstrip(b"\x00\r\n ")
    if head.startswith(b"\x89PNG") and not tail.endswith(_PNG_END):
        return "unreadable file (truncated)"
    if head.startswith(b"\xff\xd8") and not tail.endswith(_JPEG_END):
        return "unreadable file (truncated)"
    return ""


class _IndexedSequence:
    """Common sequence protocol: ``len``, iteration and random access ``frame(i)``."""

    intrinsics: Intrinsics

    def __len__(self) -> int:
        raise NotImplementedError

    def _load(self, i: int) -> Frame:
        raise NotImplementedError

    def frame(self, i: int) -> Frame:
        """The ``i``-th frame (0-based; negative indices count from the end)."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for a sequence of {n} frames")
        return self._load(i % n)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self._load(i)


def _require_folder(path: str | Path, kind: str) -> Path:
    folder = Path(path).expanduser()
    if not folder.exists():
        raise SourceError(f"{kind} folder {folder} does not exist")
    if not folder.is_dir():
        raise SourceError(f"{kind} path {folder} is not a folder")
    return folder


# --------------------------------------------------------------------------- TUM / ICL


def _is_number(text: str) -> bool:
    try:
        Decimal(text)
    except InvalidOperation:
        return False
    return True


def _list_lines(path: Path, fields: int) -> Iterator[tuple[int, list[str]]]:
    """(line number, fields) of a TUM-style list: blank lines and ``#`` comments skipped;
    whitespace or commas separate fields; a first line whose first field is not a number is a
    column header (``timestamp filename``, as some dump scripts write) and skipped too."""
    first = True
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if first and parts and not _is_number(parts[0]):
            first = False
            continue
        first = False
        if len(parts) < fields:
            raise SourceError(
                f"{path}:{number}: expected {fields} fields "
                f"({'timestamp filename' if fields == 2 else 't1 file1 t2 file2'}), got {line!r}"
            )
        yield number, parts


def list_file_name(name: str) -> str:
    """A file name as listed (``./rgb/1.png``, ``rgb\\1.png``) -> ``rgb/1.png``."""
    name = name.replace("\\", "/")
    while name.startswith("./"):
        name = name[2:]
    return name


def read_tum_list(path: Path) -> tuple[list[int], list[str]]:
    """Parse ``rgb.txt`` / ``depth.txt``: lines ``timestamp filename``, ``#`` comments, an
    optional header line (see ``_list_lines``); ``./`` prefixes are dropped from file names.

    Returns (timestamps in ns, relative file names) in file order.
    """
    times: list[int] = []
    names: list[str] = []
    for number, parts in _list_lines(path, 2):
        times.append(seconds_text_to_ns(parts[0], f"{path}:{number}"))
        names.append(list_file_name(parts[1]))
    return times, names


def read_tum_associations(path: Path) -> tuple[list[int], list[str], list[int], list[str]]:
    """Parse an ``associations.txt`` (``t1 file1 t2 file2`` per line, as written by
    ``associate.py`` or shipped with ICL-NUIM); the depth file is the one whose path names
    ``depth``, whichever column it is in.

    Returns (rgb ns, rgb names, depth ns, depth names).
    """
    rgb_t, rgb_n, dep_t, dep_n = [], [], [], []
    for number, parts in _list_lines(path, 4):
        first = (seconds_text_to_ns(parts[0], f"{path}:{number}"), list_file_name(parts[1]))
        second = (seconds_text_to_ns(parts[2], f"{path}:{number}"), list_file_name(parts[3]))
        rgb, dep = (second, first) if "depth" in parts[1].lower() else (first, second)
        rgb_t.append(rgb[0])
        rgb_n.append(rgb[1])
        dep_t.append(dep[0])
        dep_n.append(dep[1])
    return rgb_t, rgb_n, dep_t, dep_n


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Parse ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw`` (camera-to-world).

    Returns:
        (N,) float64 seconds (sorted) and (N, 4, 4) float64 poses; rows with an invalid
        quaternion are dropped.
    """
    times, poses = [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            values = [float(v) for v in line.replace(",", " ").split()]
        except ValueError:
            raise SourceError(f"{path}:{number}: not a pose line {line!r}") from None
        if len(values) != 8:
            raise SourceError(
                f"{path}:{number}: expected 'timestamp tx ty tz qx qy qz qw', got {line!r}"
            )
        pose = pose_from_translation_quaternion(np.array(values[1:4]), np.array(values[4:8]))
        if pose is not None:
            times.append(values[0])
            poses.append(pose)
    if not times:
        return np.zeros(0), np.zeros((0, 4, 4))
    t = np.array(times)
    order = np.argsort(t, kind="stable")
    return t[order], np.stack(poses)[order]


def lookup_poses(
    query: np.ndarray,
    times: np.ndarray,
    poses: np.ndarray,
    max_difference: float,
    interpolate: bool = False,
) -> list[np.ndarray | None]:
    """Ground-truth pose for each query time.

    Without interpolation: the pose with the nearest timestamp, if within ``max_difference``.
    With interpolation: translation linearly and rotation by slerp between the bracketing
    samples when both are within ``max_difference`` (falls back to nearest otherwise).

    Args:
        query: (Q,) float64 seconds.
        times: (N,) float64 seconds, sorted ascending.
        poses: (N, 4, 4) float64 camera-to-world.
        max_difference: tolerance in seconds.
        interpolate: see above.

    Returns:
        Q entries, each a (4, 4) float64 pose or None.
    """
    out: list[np.ndarray | None] = [None] * len(query)
    if len(times) == 0:
        return out
    q = np.asarray(query, dtype=np.float64)
    right = np.clip(np.searchsorted(times, q, side="left"), 0, len(times) - 1)
    left = np.clip(right - 1, 0, len(times) - 1)
    d_left, d_right = np.abs(q - times[left]), np.abs(times[right] - q)
    nearest = np.where(d_left <= d_right, left, right)
    ok = np.abs(times[nearest] - q) <= max_difference
    for k in np.flatnonzero(ok):
        out[k] = poses[nearest[k]].copy()
    if not interpolate:
        return out
    bracket = (
        (times[left] <= q)
        & (times[right] >= q)
        & (right > left)
        & (d_left <= max_difference)
        & (d_right <= max_difference)
    )
    idx = np.flatnonzero(bracket)
    if idx.size == 0:
        return out
    t0, t1 = times[left[idx]], times[right[idx]]
    alpha = (q[idx] - t0) / (t1 - t0)
    p0, p1 = poses[left[idx]], poses[right[idx]]
    r0 = Rotation.from_matrix(p0[:, :3, :3])
    r1 = Rotation.from_matrix(p1[:, :3, :3])
    rot = r0 * Rotation.from_rotvec((r0.inv() * r1).as_rotvec() * alpha[:, None])
    trans = p0[:, :3, 3] * (1 - alpha[:, None]) + p1[:, :3, 3] * alpha[:, None]
    mats = rot.as_matrix()
    for n, k in enumerate(idx):
        pose = np.eye(4)
        pose[:3, :3] = mats[n]
        pose[:3, 3] = trans[n]
        out[k] = pose
    return out


class TumRgbdSequence(_IndexedSequence):
    """A TUM RGB-D sequence folder (``rgb.txt``, ``depth.txt``, optional ``groundtruth.txt``).

    An ``associations.txt`` is used instead of ``rgb.txt`` + ``depth.txt`` when those are
    absent. Color and depth are associated by nearest timestamp (``max_difference`` s, as
    ``associate.py``); ground truth by nearest timestamp within ``gt_max_difference`` s
    (optionally interpolated); frames without one get ``gt_pose=None``. Frame timestamps are
    the rgb.txt timestamps (exact decimal conversion to ns).

    ``order="listed"`` (``tum:PATH,order=listed``) takes the frames in the order the lists give
    them, for lists whose timestamps are relative, reset or not monotonic (the default sorts
    frames by timestamp, says so when that changes their order, and refuses equal
    timestamps, naming this option): rgb and depth lines
    are paired line by line when both lists have the same length (else by nearest timestamp as
    above), and when the listed rgb stamps do not strictly increase the frames are re-stamped
    ``k * 33_333_333`` ns (30 Hz; the listed stamp stays in ``extras["listed_stamp_ns"]`` and
    is the one matched against ground truth).

    ``skip_missing=True`` leaves out frames whose color or depth file is missing, empty or
    unreadable, each recorded in ``skipped`` with its reason (and announced on stderr when
    opened through ``open_source``); by default the first such file is a one-line error.

    Intrinsics, first match wins: the ``intrinsics`` argument; a ``camera.txt`` in the folder
    (see ``read_intrinsics_file``); the ``camera`` preset (``"auto"`` picks fr1/fr2/fr3 from a
    ``freiburg1/2/3`` in the folder name, else the ROS default). Presets are for 640x480 and
    are scaled if the images have another size of the same aspect ratio.
    """

    kind = "tum"

    def __init__(
        self,
        path: str | Path,
        width: int = DEFAULT_WIDTH,
        height: int = DEFAULT_HEIGHT,
        *,
        camera: TumCamera = "auto",
        intrinsics: Intrinsics | None = None,
        depth_scale: float = TUM_DEPTH_SCALE,
        max_difference: float = TUM_MAX_DIFFERENCE_S,
        gt_max_difference: float = TUM_MAX_DIFFERENCE_S,
        interpolate_gt: bool = False,
        order: TumOrder = "time",
        skip_missing: bool = False,
    ) -> None:
        self.path = _require_folder(path, self.kind)
        if depth_scale <= 0 or max_difference <= 0 or gt_max_difference < 0:
            raise SourceError("depth_scale and max_difference must be > 0")
        if order not in ("time", "listed"):
            raise SourceError(f"order must be 'time' or 'listed', got {order!r}")
        self.depth_scale = float(depth_scale)
        self.max_difference = float(max_difference)
        self.order, self.skip_missing = order, bool(skip_missing)
        self.skipped: list[dict[str, object]] = []
        rgb_t, rgb_n, dep_t, dep_n, self._lists = self._read_lists()
        self.pairing = "nearest stamp"
        if order == "listed" and len(rgb_t) == len(dep_t):
            pairs = [(i, i) for i in range(len(rgb_t))]
            self.pairing = "line by line"
        else:
            pairs = associate(
                np.array(rgb_t, dtype=np.float64) * 1e-9,
                np.array(dep_t, dtype=np.float64) * 1e-9,
                max_difference,
            )
        if order == "listed":
            pairs.sort()
        else:
            pairs.sort(key=lambda p: (rgb_t[p[0]], p[0]))
        if not pairs:
            raise SourceError(
                f"{self.path}: empty sequence ({len(rgb_t)} rgb and {len(dep_t)} depth entries, "
                f"none within {max_difference} s of each other)"
            )
        stamps = [rgb_t[i] for i, _ in pairs]
        increasing = all(b > a for a, b in itertools.pairwise(stamps))
        if not increasing and order == "time":  # equal stamps (e.g. a relative clock reset)
            k = next(k for k in range(1, len(stamps)) if stamps[k] <= stamps[k - 1])
            raise SourceError(
                f"{self.path}: rgb timestamps are not strictly increasing ({rgb_n[pairs[k][0]]} "
                f"is not later than {rgb_n[pairs[k - 1][0]]}); pass tum:PATH,order=listed to "
                "take the frames in the lists' order"
            )
        self.notes: list[str] = []
        if order == "time" and any(b < a for a, b in itertools.pairwise([i for i, _ in pairs])):
            self.notes.append(
                "frames taken in timestamp order, which is not the order the lists give "
                "(pass order=listed to keep the lists' order)"
            )
        self.restamped = not increasing
        self._listed_stamps = stamps
        self._timestamps = (
            [k * LISTED_FRAME_PERIOD_NS for k in range(len(stamps))] if self.restamped else stamps
        )
        self._color_files = [self.path / rgb_n[i] for i, _ in pairs]
        self._depth_files = [self.path / dep_n[j] for _, j in pairs]
        self._keep = list(range(len(pairs)))  # frames not skipped, in order
        for k, (color_file, depth_file) in enumerate(
            zip(self._color_files, self._depth_files, strict=True)
        ):
            for file in (color_file, depth_file):
                problem = image_file_problem(file, check_content=self.skip_missing)
                if not problem:
                    continue
                if not self.skip_missing:
                    raise SourceError(
                        f"{self.path}: {problem} {self._rel(file)} (pass "
                        f"tum:PATH,skip_missing=true to record the other frames)"
                    )
                self._skip(k, f"{problem} {self._rel(file)}")
                break
        first = self._first_color()
        native_h, native_w = first.shape[:2]
        self.native_intrinsics, self.intrinsics_source = self._choose_intrinsics(
            camera, intrinsics, native_w, native_h
        )
        self._resizer = FrameResizer(self.native_intrinsics, width, height)
        self.intrinsics = self._resizer.intrinsics
        self._gt_file = self._find_groundtruth()
        self._poses: list[np.ndarray | None] = [None] * len(pairs)
        if self._gt_file is not None:
            gt_t, gt_p = read_tum_trajectory(self._gt_file)
            query = np.array(self._listed_stamps, dtype=np.float64) * 1e-9
            self._poses = lookup_poses(query, gt_t, gt_p, gt_max_difference, interpolate_gt)

    def _rel(self, file: Path) -> str:
        try:
            return str(file.relative_to(self.path))
        except ValueError:
            return str(file)

    def _skip(self, k: int, reason: str) -> None:
        """Leave frame ``k`` (position in the lists) out, recording why."""
        if k in self._keep:
            self._keep.remove(k)
        self.skipped.append(
            {"what": "frame", "file": self._rel(self._color_files[k]), "reason": reason}
        )

    def _first_color(self) -> np.ndarray:
        """The first readable color image (skipping unreadable ones with ``skip_missing``)."""
        while self._keep:
            k = self._keep[0]
            try:
                return load_color(self._color_files[k])
            except SourceError as error:
                if not self.skip_missing:
                    raise
                self._skip(k, f"unreadable: {error}")
        raise SourceError(f"{self.path}: empty sequence (every frame skipped)")

    def _read_lists(self) -> tuple[list[int], list[str], list[int], list[str], str]:
        rgb_txt, depth_txt = self.path / "rgb.txt", self.path / "depth.txt"
        assoc = self.path / "associations.txt"
        if rgb_txt.is_file() and depth_txt.is_file():
            rgb_t, rgb_n = read_tum_list(rgb_txt)
            dep_t, dep_n = read_tum_list(depth_txt)
            return rgb_t, rgb_n, dep_t, dep_n, "rgb.txt+depth.txt"
        if assoc.is_file():
            return (*read_tum_associations(assoc), "associations.txt")
        missing = "rgb.txt" if not rgb_txt.is_file() else "depth.txt"
        raise SourceError(f"{self.path}: missing file {missing} (and no associations.txt)")

    def _find_groundtruth(self) -> Path | None:
        gt = self.path / "groundtruth.txt"
        if gt.is_file():
            return gt
        candidates = sorted(self.path.glob("*.gt.freiburg"))  # ICL-NUIM naming
        return candidates[0] if candidates else None

    def _default_intrinsics(self, camera: TumCamera) -> tuple[Intrinsics, str]:
        if camera == "auto":
            match = re.search(r"(?:freiburg|fr)([123])", self.path.name.lower())
            camera = f"fr{match.group(1)}" if match else "ros"  # type: ignore[assignment]
        if camera not in TUM_INTRINSICS:
            raise SourceError(f"unknown TUM camera {camera!r}; use one of {list(TUM_INTRINSICS)}")
        return TUM_INTRINSICS[camera], f"preset {camera}"

    def _choose_intrinsics(
        self, camera: TumCamera, intrinsics: Intrinsics | None, width: int, height: int
    ) -> tuple[Intrinsics, str]:
        if intrinsics is not None:
            base, source = intrinsics, "argument"
        elif (self.path / "camera.txt").is_file():
            base = read_intrinsics_file(self.path / "camera.txt", width, height)
            source = "camera.txt"
        else:
            base, source = self._default_intrinsics(camera)
        return fit_intrinsics(base, width, height, str(self.path)), source

    def __len__(self) -> int:
        return len(self._keep)

    def _load(self, i: int) -> Frame:
        """The ``i``-th frame not skipped; ``Frame.index`` is its position in the lists."""
        return self._load_listed(self._keep[i])

    def _load_listed(self, k: int) -> Frame:
        color = load_color(self._color_files[k])
        raw = load_uint16_png(self._depth_files[k], "depth")
        where = f"{self.path} frame {k}"
        self._resizer.check_size(color, f"color {self._color_files[k].name}", where)
        self._resizer.check_size(raw, f"depth {self._depth_files[k].name}", where)
        pose = self._poses[k]
        extras: dict[str, object] = {"color_file": self._color_files[k].name}
        if self.restamped:
            extras["listed_stamp_ns"] = self._listed_stamps[k]
        return Frame(
            index=k,
            timestamp_ns=self._timestamps[k],
            color=self._resizer.color(color),
            depth=self._resizer.depth(clean_depth(raw, self.depth_scale)),
            intrinsics=self.intrinsics,
            gt_pose=None if pose is None else pose.copy(),
            extras=extras,
        )

    def __iter__(self) -> Iterator[Frame]:
        """Frames in order; with ``skip_missing`` an unreadable frame is skipped and recorded."""
        for k in list(self._keep):
            try:
                frame = self._load_listed(k)
            except SourceError as error:
                if not self.skip_missing:
                    raise
                self._skip(k, f"unreadable: {error}")
                print(f"note: {self.path}: skipped frame {k} ({error})", file=sys.stderr)
                continue
            yield frame

    def describe(self) -> dict[str, object]:
        """JSON-able summary of the sequence."""
        return {
            "kind": self.kind,
            "path": str(self.path),
            "frames": len(self),
            "lists": self._lists,
            "native_width": self.native_intrinsics.width,
            "native_height": self.native_intrinsics.height,
            "width": self.intrinsics.width,
            "height": self.intrinsics.height,
            "depth_scale": self.depth_scale,
            "max_difference_s": self.max_difference,
            "order": self.order,
            "pairing": self.pairing,
            "restamped": self.restamped,
            "notes": self.notes,
            "intrinsics_source": self.intrinsics_source,
            "native_intrinsics": intrinsics_dict(self.native_intrinsics),
            "intrinsics": intrinsics_dict(self.intrinsics),
            "groundtruth": None if self._gt_file is None else self._gt_file.name,
            "frames_with_gt_pose": sum(self._poses[k] is not None for k in self._keep),
            "skipped": len(self.skipped),
            "skipped_frames": self.skipped[:100],
        }


class IclNuimSequence(TumRgbdSequence):
    """An ICL-NUIM sequence in TUM layout (``*_frei_png``): ``TumRgbdSequence`` with the ICL
    intrinsics (fx=481.20 fy=480.0 cx=319.5 cy=239.5 at 640x480) and depth scale 5000.

    ICL-NUIM TUM-format timestamps are frame numbers, so frame k is stamped k seconds.
    """

    kind = "icl"

    def __init__(
        self,
        path: str | Path,
        width: int = DEFAULT_WIDTH,
        height: int = DEFAULT_HEIGHT,
        *,
        intrinsics: Intrinsics | None = None,
        depth_scale: float = TUM_DEPTH_SCALE,
        max_difference: float = TUM_MAX_DIFFERENCE_S,
        gt_max_difference: float = TUM_MAX_DIFFERENCE_S,
        interpolate_gt: bool = False,
        order: TumOrder = "time",
        skip_missing: bool = False,
    ) -> None:
        super().__init__(
            path,
            width,
            height,
            intrinsics=intrinsics,
            depth_scale=depth_scale,
            max_difference=max_difference,
            gt_max_difference=gt_max_difference,
            interpolate_gt=interpolate_gt,
            order=order,
            skip_missing=skip_missing,
        )

    def _default_intrinsics(self, camera: TumCamera) -> tuple[Intrinsics, str]:
        return ICL_INTRINSICS, "preset icl"


# --------------------------------------------------------------------------- 7-Scenes

_SEVEN_SCENES_FILE = re.compile(r"^frame-(\d{6})\.(color\.jpg|color\.png|depth\.png)$")


def read_pose_matrix(path: Path) -> np.ndarray | None:
    """Read a 4x4 text matrix (7-Scenes ``frame-XXXXXX.pose.txt``, camera-to-world).

    Returns (4, 4) float64, or None when any entry is inf/nan (7-Scenes marks lost tracking so).
    The 3x3 block is replaced by the nearest rotation (SVD polar factor): the published
    KinectFusion poses deviate from orthonormal by up to ~1e-4, and downstream stages assume
    rigid transforms. A block too far from a rotation is rejected.
    """
    try:
        matrix = np.loadtxt(path, dtype=np.float64)
    except ValueError:
        raise SourceError(f"cannot parse pose file {path}") from None
    if matrix.shape != (4, 4):
        raise SourceError(f"pose file {path} must hold a 4x4 matrix, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        return None
    u, singular, vt = np.linalg.svd(matrix[:3, :3])
    if np.any(np.abs(singular - 1.0) > 1e-2) or np.linalg.det(u @ vt) < 0:
        raise SourceError(f"pose file {path} does not hold a rigid transform")
    pose = np.eye(4)
    pose[:3, :3] = u @ vt
    pose[:3, 3] = matrix[:3, 3]
    return pose


class SevenScenesSequence(_IndexedSequence):
    """A Microsoft 7-Scenes sequence folder (``seq-XX``) or one written in the same layout.

    Files per frame k: ``frame-XXXXXX.color.jpg|png`` (RGB), ``frame-XXXXXX.depth.png`` (uint16
    mm; 0 and 65535 invalid), ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world, inf/nan -> None),
    optional ``frame-XXXXXX.class.png`` / ``frame-XXXXXX.instance.png`` (uint16 ground-truth
    labels from our synthetic sequence writer). ``camera-intrinsics.txt`` (3x3 K) overrides the
    7-Scenes default fx=fy=585, cx=320, cy=240 (640x480). Timestamps are k * 33_333_333 ns
    (30 Hz), k the file number. Poses and labels are optional per sequence, but if any frame has
    one every frame must.
    """

    kind = "7scenes"

    def __init__(
        self,
        path: str | Path,
        width: int = DEFAULT_WIDTH,
        height: int = DEFAULT_HEIGHT,
        *,
        intrinsics: Intrinsics | None = None,
        depth_scale: float = SEVEN_SCENES_DEPTH_SCALE,
        skip_missing: bool = False,
    ) -> None:
        self.path = _require_folder(path, self.kind)
        if depth_scale <= 0:
            raise SourceError("depth_scale must be > 0")
        self.depth_scale = float(depth_scale)
        self.skipped: list[dict[str, object]] = []
        color: dict[int, Path] = {}
        depth: dict[int, Path] = {}
        for entry in self.path.iterdir():
            match = _SEVEN_SCENES_FILE.match(entry.name)
            if match:
                number = int(match.group(1))
                target = depth if match.group(2) == "depth.png" else color
                if target is color and number in color:
                    raise SourceError(f"{self.path}: frame {number} has both .jpg and .png color")
                target[number] = entry
        self._numbers = sorted(set(color) | set(depth))
        if not self._numbers:
            raise SourceError(f"{self.path}: empty sequence (no frame-XXXXXX.color/depth files)")
        for number in list(self._numbers):
            problem = ""
            if number not in color:
                problem = f"missing file frame-{number:06d}.color.jpg (or .png)"
            elif number not in depth:
                problem = f"missing file frame-{number:06d}.depth.png"
            elif skip_missing:
                for file in (color[number], depth[number]):
                    if found := image_file_problem(file):
                        problem = f"{found} {file.name}"
                        break
            if not problem:
                continue
            if not skip_missing:
                raise SourceError(
                    f"{self.path}: {problem} (pass 7scenes:PATH,skip_missing=true to record the "
                    "other frames)"
                )
            self._numbers.remove(number)
            self.skipped.append({"what": "frame", "file": f"frame-{number:06d}", "reason": problem})
        if not self._numbers:
            raise SourceError(f"{self.path}: empty sequence (every frame skipped)")
        self._color = [color[n] for n in self._numbers]
        self._depth = [depth[n] for n in self._numbers]
        self._pose = self._optional_files("pose.txt")
        self._class = self._optional_files("class.png")
        self._instance = self._optional_files("instance.png")
        first = load_color(self._color[0])
        native_h, native_w = first.shape[:2]
        k_file = self.path / "camera-intrinsics.txt"
        if intrinsics is not None:
            base, self.intrinsics_source = intrinsics, "argument"
        elif k_file.is_file():
            base = read_intrinsics_file(k_file, native_w, native_h)
            self.intrinsics_source = "camera-intrinsics.txt"
        else:
            base, self.intrinsics_source = SEVEN_SCENES_INTRINSICS, "preset 7scenes"
        self.native_intrinsics = fit_intrinsics(base, native_w, native_h, str(self.path))
        self._resizer = FrameResizer(self.native_intrinsics, width, height)
        self.intrinsics = self._resizer.intrinsics

    def _optional_files(self, suffix: str) -> list[Path] | None:
        files = [self.path / f"frame-{n:06d}.{suffix}" for n in self._numbers]
        present = [f.is_file() for f in files]
        if not any(present):
            return None
        if not all(present):
            raise SourceError(f"{self.path}: missing file {files[present.index(False)].name}")
        return files

    def __len__(self) -> int:
        return len(self._numbers)

    def _load(self, i: int) -> Frame:
        where = f"{self.path} frame {i}"
        color = load_color(self._color[i])
        raw = load_uint16_png(self._depth[i], "depth")
        self._resizer.check_size(color, f"color {self._color[i].name}", where)
        self._resizer.check_size(raw, f"depth {self._depth[i].name}", where)
        labels: dict[str, np.ndarray | None] = {"class": None, "instance": None}
        for name, files in (("class", self._class), ("instance", self._instance)):
            if files is not None:
                image = load_uint16_png(files[i], name)
                self._resizer.check_size(image, f"{name} {files[i].name}", where)
                labels[name] = self._resizer.labels(image)
        return Frame(
            index=i,
            timestamp_ns=self._numbers[i] * SEVEN_SCENES_FRAME_PERIOD_NS,
            color=self._resizer.color(color),
            depth=self._resizer.depth(clean_depth(raw, self.depth_scale)),
            intrinsics=self.intrinsics,
            gt_pose=None if self._pose is None else read_pose_matrix(self._pose[i]),
            gt_class=labels["class"],
            gt_instance=labels["instance"],
            extras={"color_file": self._color[i].name},
        )

    def describe(self) -> dict[str, object]:
        """JSON-able summary of the sequence."""
        return {
            "kind": self.kind,
            "path": str(self.path),
            "frames": len(self),
            "first_frame_number": self._numbers[0],
            "native_width": self.native_intrinsics.width,
            "native_height": self.native_intrinsics.height,
            "width": self.intrinsics.width,
            "height": self.intrinsics.height,
            "depth_scale": self.depth_scale,
            "frame_period_ns": SEVEN_SCENES_FRAME_PERIOD_NS,
            "intrinsics_source": self.intrinsics_source,
            "native_intrinsics": intrinsics_dict(self.native_intrinsics),
            "intrinsics": intrinsics_dict(self.intrinsics),
            "has_poses": self._pose is not None,
            "has_class_labels": self._class is not None,
            "has_instance_labels": self._instance is not None,
            "skipped": len(self.skipped),
            "skipped_frames": self.skipped[:100],
        }
