"""Bags as sources (``bag:PATH``): ROS 1 (RealSense SDK layout), ROS 2 .db3 and .mcap, written
here with rosbags' writers; depth registration against independent computations; the real
RealSense recording in ../shared end to end."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation
from test_mcap_input import ros2_bag  # noqa: F401  (the fixture, shared)

from inseg_log.frame import Intrinsics
from inseg_log.sources.bag_input import BagSource, decode_compressed, sniff_format
from inseg_log.sources.depth_registration import register_depth
from inseg_log.sources.errors import SourceError
from inseg_log.sources.spec import open_source

from conftest import run_cli

REALSENSE_BAG = (
    Path(__file__).resolve().parents[1].parent
    / "shared/data/realsense-bag/single_depth_color_640x480.bag"
)
TS1 = get_typestore(Stores.ROS1_NOETIC)
TS2 = get_typestore(Stores.ROS2_HUMBLE)

CW, CH = 32, 24  # colour size (= processing size in these tests)
DW, DH = 40, 30  # depth size (RealSense-like: another camera)
K_COLOR = Intrinsics(30.0, 31.0, 15.5, 11.5, CW, CH)
K_DEPTH = Intrinsics(28.0, 28.0, 20.2, 14.7, DW, DH)
# colour <- depth: 2 cm along x and a small rotation, as a D435 records.
R_CD = Rotation.from_euler("xyz", [0.01, -0.02, 0.015]).as_matrix()
T_CD = np.array([0.02, 0.001, -0.002])


def _t(stamp_ns: int, ts):
    return ts.types["builtin_interfaces/msg/Time"](
        sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
    )


def _header(ts, stamp_ns: int, frame_id: str = ""):
    h = ts.types["std_msgs/msg/Header"]
    if "seq" in h.__dataclass_fields__:
        return h(seq=0, stamp=_t(stamp_ns, ts), frame_id=frame_id)
    return h(stamp=_t(stamp_ns, ts), frame_id=frame_id)


def _image(ts, stamp_ns: int, array: np.ndarray, encoding: str, frame_id: str = ""):
    h, w = array.shape[:2]
    data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
    return ts.types["sensor_msgs/msg/Image"](
        header=_header(ts, stamp_ns, frame_id), height=h, width=w, encoding=encoding,
        is_bigendian=0, step=data.size // h, data=data,
    )  # fmt: skip


def _info(ts, k: Intrinsics, frame_id: str = ""):
    matrix = np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1], dtype=np.float64)
    fields = ts.types["sensor_msgs/msg/CameraInfo"].__dataclass_fields__
    upper = "K" in fields
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    values = {
        "D" if upper else "d": np.zeros(5),
        "K" if upper else "k": matrix,
        "R" if upper else "r": np.zeros(9),
        "P" if upper else "p": np.zeros(12),
    }
    return ts.types["sensor_msgs/msg/CameraInfo"](
        header=_header(ts, 0, frame_id), height=k.height, width=k.width,
        distortion_model="Brown Conrady", binning_x=0, binning_y=0, roi=roi, **values,
    )  # fmt: skip


def _transform(ts, rot: np.ndarray, trans: np.ndarray):
    q = Rotation.from_matrix(rot).as_quat()
    vector = ts.types["geometry_msgs/msg/Vector3"](x=trans[0], y=trans[1], z=trans[2])
    quat = ts.types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
    return ts.types["geometry_msgs/msg/Transform"](translation=vector, rotation=quat)


def _color(k: int, w: int = CW, h: int = CH) -> np.ndarray:
    image = np.zeros((h, w, 3), np.uint8)
    image[..., 0] = np.arange(w, dtype=np.uint8)[None, :] * 7
    image[..., 1] = np.arange(h, dtype=np.uint8)[:, None] * 9
    image[..., 2] = 20 * k
    return image


def _depth_units(k: int) -> np.ndarray:
    """(DH, DW) uint16 in 0.1 mm units: a tilted plane ~1.5 m with a box at ~1 m; one hole."""
    v, u = np.mgrid[0:DH, 0:DW]
    metres = 1.5 + 0.004 * u + 0.002 * v + 0.01 * k
    metres[8:16, 10:18] = 1.0
    units = np.round(metres * 10000).astype(np.uint16)
    units[0, 0] = 0
    return units


def _reference_registration(
    depth: np.ndarray, kd: Intrinsics, kc: Intrinsics, rot: np.ndarray, trans: np.ndarray
) -> np.ndarray:
    """The documented rule, pixel by pixel: the depth pixel's square, its two corners moved to
    the colour camera, the colour pixel centres inside the half-open box get the centre's Z;
    the nearest wins."""
    out = np.full((kc.height, kc.width), np.inf)
    for v in range(kd.height):
        for u in range(kd.width):
            z = float(depth[v, u])
            if z <= 0:
                continue
            ends = []
            for du in (-0.5, 0.5):
                p = np.array([(u + du - kd.cx) / kd.fx * z, (v + du - kd.cy) / kd.fy * z, z])
                q = rot @ p + trans
                ends.append((kc.fx * q[0] / q[2] + kc.cx, kc.fy * q[1] / q[2] + kc.cy))
            centre = rot @ np.array([(u - kd.cx) / kd.fx * z, (v - kd.cy) / kd.fy * z, z]) + trans
            xs = sorted(e[0] for e in ends)
            ys = sorted(e[1] for e in ends)
            for y in range(int(np.ceil(ys[0])), int(np.ceil(ys[1]))):
                for x in range(int(np.ceil(xs[0])), int(np.ceil(xs[1]))):
                    if 0 <= x < kc.width and 0 <= y < kc.height:
                        out[y, x] = min(out[y, x], centre[2])
    out[np.isinf(out)] = 0
    return out.astype(np.float32)


# --------------------------------------------------------------------------- bag writers

STAMP0 = 360_000_000_000  # device time, as RealSense records
PERIOD = 33_333_333


def write_realsense_like_bag(path: Path, frames: int = 3, extra_color: bool = True) -> Path:
    """ROS 1 bag in the RealSense SDK layout: empty frame ids, Depth Units 0.0001 m, tf/0."""
    color_t = "/device_0/sensor_1/Color_0/image/data"
    depth_t = "/device_0/sensor_0/Depth_0/image/data"
    with Writer1(path) as bag:

        def add(topic, msgtype):
            return bag.add_connection(topic, msgtype, typestore=TS1)

        conns = {
            "ci": add("/device_0/sensor_1/Color_0/info/camera_info", "sensor_msgs/msg/CameraInfo"),
            "di": add("/device_0/sensor_0/Depth_0/info/camera_info", "sensor_msgs/msg/CameraInfo"),
            "units": add("/device_0/sensor_0/option/Depth Units/value", "std_msgs/msg/Float32"),
            "ctf": add("/device_0/sensor_1/Color_0/tf/0", "geometry_msgs/msg/Transform"),
            "dtf": add("/device_0/sensor_0/Depth_0/tf/0", "geometry_msgs/msg/Transform"),
            "c": add(color_t, "sensor_msgs/msg/Image"),
            "d": add(depth_t, "sensor_msgs/msg/Image"),
        }

        def write(key, t, msg):
            bag.write(conns[key], t, TS1.serialize_ros1(msg, conns[key].msgtype))

        write("ci", 1, _info(TS1, K_COLOR))
        write("di", 1, _info(TS1, K_DEPTH))
        write("units", 1, TS1.types["std_msgs/msg/Float32"](data=np.float32(0.0001)))
        write("ctf", 1, _transform(TS1, R_CD, T_CD))
        write("dtf", 1, _transform(TS1, np.eye(3), np.zeros(3)))
        for k in range(frames):
            stamp = STAMP0 + k * PERIOD
            write("c", 10 + 2 * k, _image(TS1, stamp, _color(k), "rgb8"))
            write("d", 11 + 2 * k, _image(TS1, stamp + 3_000_000, _depth_units(k), "mono16"))
        if extra_color:  # far from any depth frame: unpaired
            write("c", 100, _image(TS1, STAMP0 + 10 * PERIOD, _color(9), "rgb8"))
    return path


def _tf_message(ts, parent: str, child: str, stamp_ns: int, rot, trans):
    stamped = ts.types["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, stamp_ns, parent), child_frame_id=child,
        transform=_transform(ts, rot, trans),
    )  # fmt: skip
    return ts.types["tf2_msgs/msg/TFMessage"](transforms=[stamped])


def write_ros2_bag(path: Path, storage: StoragePlugin, compressed: bool = False) -> Path:
    """ROS 2 bag with aligned depth (same camera): bgr8 colour and 32FC1 depth in metres, or
    png CompressedImage and 16UC1 mm compressedDepth png; CameraInfo; TF world <- base
    (dynamic) <- camera (static)."""
    with Writer2(path, version=9, storage_plugin=storage) as bag:
        color_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        conns = {
            "c": bag.add_connection("/camera/color/image_raw", color_type, typestore=TS2),
            "d": bag.add_connection(
                "/camera/aligned_depth_to_color/image_raw", color_type, typestore=TS2
            ),
            "ci": bag.add_connection(
                "/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", typestore=TS2
            ),
            "tf": bag.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=TS2),
            "tfs": bag.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=TS2),
        }

        def write(key, t, msg):
            bag.write(conns[key], t, TS2.serialize_cdr(msg, conns[key].msgtype))

        write("ci", 1, _info(TS2, K_COLOR, "camera_optical"))
        write("tfs", 1, _tf_message(TS2, "base", "camera_optical", 0, np.eye(3), [0, 0, 0.5]))
        stamp0 = 1_700_000_000_000_000_000
        for k in range(3):
            stamp = stamp0 + k * PERIOD
            write("tf", 5 + 3 * k, _tf_message(TS2, "world", "base", stamp, np.eye(3), [k, 0, 0]))
            depth_mm = (_depth_units(k)[:CH, :CW] // 10).astype(np.uint16)
            if compressed:
                _, png = cv2.imencode(".png", cv2.cvtColor(_color(k), cv2.COLOR_RGB2BGR))
                cmsg = TS2.types["sensor_msgs/msg/CompressedImage"](
                    header=_header(TS2, stamp, "camera_optical"), format="png",
                    data=np.frombuffer(png.tobytes(), np.uint8),
                )  # fmt: skip
                _, dpng = cv2.imencode(".png", depth_mm)
                payload = struct.pack("<iff", 0, 0.0, 0.0) + dpng.tobytes()
                dmsg = TS2.types["sensor_msgs/msg/CompressedImage"](
                    header=_header(TS2, stamp + 1_000_000, "camera_optical"),
                    format="16UC1; compressedDepth png", data=np.frombuffer(payload, np.uint8),
                )  # fmt: skip
            else:
                bgr = np.ascontiguousarray(_color(k)[..., ::-1])
                cmsg = _image(TS2, stamp, bgr, "bgr8", "camera_optical")
                metres = depth_mm.astype(np.float32) / np.float32(1000)  # 32FC1 metres
                dmsg = _image(TS2, stamp + 1_000_000, metres, "32FC1", "camera_optical")
            write("c", 6 + 3 * k, cmsg)
            write("d", 7 + 3 * k, dmsg)
    return path


# --------------------------------------------------------------------------- registration


def test_register_depth_matches_a_pixel_by_pixel_computation() -> None:
    depth = _depth_units(0).astype(np.float32) / 10000
    got = register_depth(depth, K_DEPTH, K_COLOR, _rigid(R_CD, T_CD))
    want = _reference_registration(depth, K_DEPTH, K_COLOR, R_CD, T_CD)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=0)
    assert (got > 0).mean() > 0.9


def test_register_depth_against_the_scene_seen_from_the_colour_camera() -> None:
    """A fronto-parallel wall at 2 m and a square at 1 m: ray-cast the scene directly in the
    colour camera and compare away from the square's edges (ground truth, not the code)."""
    kd = Intrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)
    kc = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
    shift = 0.2  # the colour camera 20 cm to the right of the depth camera: p_c = p_d + t
    trans = np.array([shift, 0.0, 0.0])
    v, u = np.mgrid[0:48, 0:64]
    x_d = (u - kd.cx) / kd.fx
    y_d = (v - kd.cy) / kd.fy
    depth = np.full((48, 64), 2.0, np.float32)
    square = (np.abs(x_d * 1.0) < 0.15) & (np.abs(y_d * 1.0) < 0.15)  # |X|, |Y| < 15 cm at 1 m
    depth[square] = 1.0
    got = register_depth(depth, kd, kc, _rigid(np.eye(3), trans))

    def seen_from_colour(x_c: np.ndarray, y_c: np.ndarray) -> np.ndarray:
        """Depth the colour camera sees along the normalised ray (x_c, y_c); 0 where the wall
        is hidden from the depth camera by the square (its shadow) or outside its view."""
        on_square = (np.abs(x_c - shift) < 0.15) & (np.abs(y_c) < 0.15)  # X_c = X_d + shift
        x_d, y_d = (2 * x_c - shift) / 2, y_c  # the wall point (Z = 2) seen by the depth camera
        shadow = (np.abs(x_d) < 0.15) & (np.abs(y_d) < 0.15)
        in_view = np.abs(x_d) < 0.75
        return np.where(on_square, 1.0, np.where(shadow | ~in_view, 0.0, 2.0))

    x_c = (u - kc.cx) / kc.fx
    y_c = (v - kc.cy) / kc.fy
    want = seen_from_colour(x_c, y_c)
    margin = 0.03  # 1.5 colour pixels: compare only where the answer is the same nearby
    clear = np.ones_like(want, dtype=bool)
    for dx in (-margin, margin):
        for dy in (-margin, margin):
            clear &= seen_from_colour(x_c + dx, y_c + dy) == want
    assert clear.mean() > 0.7 and (want[clear] == 0).any() and (want[clear] == 1).any()
    np.testing.assert_allclose(got[clear], want[clear], atol=1e-6)
    # Same camera, no motion: the input comes back unchanged.
    np.testing.assert_array_equal(register_depth(depth, kd, kd, np.eye(4)), depth)


def _rigid(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rot, trans
    return matrix


# --------------------------------------------------------------------------- ROS 1


def test_ros1_realsense_layout(tmp_path: Path) -> None:
    bag = write_realsense_like_bag(tmp_path / "rs.bag")
    source = open_source(f"bag:{bag},max_difference=0.01", CW, CH)
    d = source.describe()
    assert d["format"] == "ros1" and len(source) == 3
    assert d["depth_scale"] == 10000.0 and "Depth Units" in d["depth_scale_source"]
    assert d["registered"] is True and "tf/0" in d["extrinsics_source"]
    np.testing.assert_allclose(np.array(d["color_from_depth"])[:3, :3], R_CD, atol=1e-9)
    assert d["skipped"] == 1 and d["skipped_frames"][0]["what"] == "color"
    for k, frame in enumerate(source):
        assert frame.timestamp_ns == STAMP0 + k * PERIOD
        np.testing.assert_array_equal(frame.color, _color(k))
        depth_m = _depth_units(k).astype(np.float32) / np.float32(10000)
        want = _reference_registration(depth_m, K_DEPTH, K_COLOR, R_CD, T_CD)
        np.testing.assert_allclose(frame.depth, want, rtol=1e-6)
        assert frame.gt_pose is None
        assert frame.intrinsics == K_COLOR


def test_pairing_tolerance_is_stated_and_unpaired_frames_are_skipped(tmp_path: Path) -> None:
    bag = write_realsense_like_bag(tmp_path / "rs.bag")
    src = BagSource(bag, CW, CH)  # default: median stamp spacing (one frame period)
    assert src.describe()["max_difference_rule"] == "median stamp spacing"
    assert src.max_difference == pytest.approx(PERIOD * 1e-9)
    assert len(src) == 3 and len(src.skipped) == 1
    assert "unpaired" in src.skipped[0]["reason"]
    with pytest.raises(SourceError, match=r"none paired by header stamp within 0\.001 s"):
        BagSource(bag, CW, CH, max_difference=0.001)  # depth is 3 ms after colour


def test_format_is_chosen_by_content(tmp_path: Path) -> None:
    bag = write_realsense_like_bag(tmp_path / "rs.bag", frames=2, extra_color=False)
    renamed = tmp_path / "recording.dat"
    shutil.copy(bag, renamed)
    assert sniff_format(renamed) == "ros1"
    assert len(open_source(f"bag:{renamed}", CW, CH)) == 2
    assert len(open_source(f"mcap:{bag}", CW, CH)) == 2  # not "not a readable MCAP file"
    db3 = write_ros2_bag(tmp_path / "bag2", StoragePlugin.SQLITE3)
    assert open_source(f"mcap:{db3}", CW, CH).describe()["kind"] == "bag"


def test_bad_bags_give_one_line_errors(tmp_path: Path) -> None:
    bag = write_realsense_like_bag(tmp_path / "rs.bag", frames=2)
    truncated = tmp_path / "cut.bag"
    truncated.write_bytes(bag.read_bytes()[:3000])
    text = tmp_path / "notes.bag"
    text.write_text("hello\n")
    for path, match in (
        (truncated, "not a readable bag"),
        (text, "not a ROS 1 bag"),
        (tmp_path / "none.bag", "does not exist"),
    ):
        with pytest.raises(SourceError) as err:
            BagSource(path, CW, CH)
        assert "\n" not in str(err.value) and match in str(err.value)
    with pytest.raises(SourceError, match="color topic /nope not found"):
        BagSource(bag, CW, CH, color_topic="/nope")
    with pytest.raises(SourceError, match="register=false needs equal sizes"):
        BagSource(bag, CW, CH, register=False)


# --------------------------------------------------------------------------- ROS 2


@pytest.mark.parametrize(
    ("storage", "compressed"),
    [(StoragePlugin.SQLITE3, False), (StoragePlugin.MCAP, True)],
    ids=["db3-raw", "mcap-compressed"],
)
def test_ros2_bags_aligned_depth_and_tf(tmp_path: Path, storage, compressed) -> None:
    folder = write_ros2_bag(tmp_path / "bag2", storage, compressed)
    for target in (folder, next(folder.glob("*.db3" if not compressed else "*.mcap"))):
        source = open_source(f"bag:{target}", CW, CH)
        d = source.describe()
        assert d["format"] in ("ros2", "mcap") and len(source) == 3
        assert d["registered"] is False and d["depth_scale"] == 1000.0
        for k, frame in enumerate(source):
            np.testing.assert_array_equal(frame.color, _color(k))
            want = (_depth_units(k)[:CH, :CW] // 10).astype(np.float32) / 1000
            np.testing.assert_allclose(frame.depth, want, rtol=1e-6)
            expected = np.eye(4)
            expected[:3, 3] = (k, 0, 0.5)  # world <- base (dynamic) <- camera (static)
            np.testing.assert_allclose(frame.gt_pose, expected, atol=1e-9)


def test_compressed_depth_32fc1_inverse_quantisation() -> None:
    depth = np.array([[0.5, 1.0], [2.0, 4.0]], np.float32)
    quant_a, quant_b = 100.0, 10.0  # q = A / z + B
    q = np.round(quant_a / depth + quant_b).astype(np.uint16)
    q[0, 0] = 0  # no reading
    _, png = cv2.imencode(".png", q)
    payload = struct.pack("<iff", 0, quant_a, quant_b) + png.tobytes()
    kind, got = decode_compressed("32FC1; compressedDepth png", payload, "test")
    assert kind == "depth32"
    want = np.where(q > 0, quant_a / (q.astype(np.float32) - quant_b), 0)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[0, 0] == 0 and got[1, 1] == pytest.approx(4.0, rel=1e-3)


# --------------------------------------------------------------------------- the real bag


@pytest.mark.skipif(not REALSENSE_BAG.is_file(), reason="../shared/data/realsense-bag not present")
def test_real_realsense_bag_records_end_to_end(tmp_path: Path) -> None:
    from inseg_log.replayer.reader import Recording

    out = tmp_path / "rs.mcap"
    result = run_cli("record", f"bag:{REALSENSE_BAG}", "-o", str(out), "--no-progress")
    assert result.returncode == 0, result.stderr
    assert "skipped 1 depth (unpaired" in result.stderr
    with Recording.open(out) as rec:
        assert len(rec.frames) == 1 and rec.processed_frames() == rec.frames
        assert rec.manifest is not None
        source = json.loads(rec.manifest.model_dump_json())["source"]
    assert source["kind"] == "bag" and source["registered"] is True
    assert source["depth_scale"] == 1000.0 and source["skipped"] == 1
    assert source["native_intrinsics"]["fx"] == pytest.approx(613.2036743164062)


def test_ros2_mcap_reads_the_same_through_both_readers(ros2_bag: Path) -> None:  # noqa: F811
    """The MCAP reader (``mcap:``, mcap-ros2-support) and the bag reader (``bag:``, rosbags)
    are independent decoders of the same ROS 2 MCAP: the frames must agree."""
    via_mcap = open_source(f"mcap:{ros2_bag},max_difference=0.02", 8, 6)
    via_bag = open_source(f"bag:{ros2_bag},max_difference=0.02", 8, 6)
    assert via_bag.describe()["kind"] == "bag" and via_mcap.describe()["kind"] == "ros2"
    assert len(via_bag) == len(via_mcap) == 3
    for a, b in zip(via_mcap, via_bag, strict=True):
        assert a.timestamp_ns == b.timestamp_ns and a.intrinsics == b.intrinsics
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_allclose(a.gt_pose, b.gt_pose, atol=1e-12)
