"""``RosbagDataset``: tiny ROS 2 (sqlite3, MCAP) and ROS 1 bags written here with rosbags' own writers (the
image, camera info and pose messages built by ``RosMessages``, the bag writer's).

Bag ``drive`` (ROS 2, sqlite3): rgb8 colour + 16UC1 depth (depth logged 150 ms late, after the next colour
image, and one colour image without a depth partner), CameraInfo, a tf chain (world -> base_link dynamic,
base_link -> camera_color_optical_frame static) and a PoseStamped topic. Bag ``old.bag`` (ROS 1): bgr8 +
32FC1 + Odometry. Bag ``packed`` (ROS 2, MCAP): compressed colour (PNG and JPEG) and compressedDepth (16UC1
and 32FC1), no CameraInfo. Expected poses are computed by hand, not with the reader's helpers.
"""

from __future__ import annotations

import math
import pickle
import re
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from vpr.runtime.frame import Intrinsics
from vpr.runtime.readers import detect_format, open_dataset
from vpr.runtime.readers.rosbag import RosbagDataset
from vpr.runtime.readers.rosbag_write import RosMessages

W, H = 32, 24
T0 = 1_700_000_000 * 10**9
MS = 10**6
K = (30.0, 31.0, 16.0, 12.0)  # fx, fy, cx, cy
OPTICAL = "camera_color_optical_frame"
#: base_link (x forward, y left, z up) -> optical frame (x right, y down, z forward): columns are the
#: optical axes in base_link coordinates.
R_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
Q_BASE_OPTICAL = (-0.5, 0.5, -0.5, 0.5)  # x, y, z, w of the same rotation
T_BASE_OPTICAL = (0.1, 0.0, 1.2)


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def q_z(deg: float) -> tuple[float, float, float, float]:
    a = math.radians(deg) / 2
    return (0.0, 0.0, math.sin(a), math.cos(a))


def rigid(r: np.ndarray, t: tuple[float, ...]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


# ----------------------------------------------------------------------------------------- bag writing
@dataclass
class Bag:
    """Collects messages and writes them in log-time order, ROS 1 or ROS 2."""

    path: Path
    ros: int
    storage: str = "sqlite3"
    items: list[tuple[int, str, str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.msgs = RosMessages(self.ros)
        self.ts, self.T = self.msgs.typestore, self.msgs.types

    def header(self, ns: int, frame: str) -> Any:
        return self.msgs.header(ns, frame)

    def add(self, topic: str, msgtype: str, msg: Any, log_ns: int) -> None:
        self.items.append((log_ns, topic, msgtype, msg))

    def image(self, topic: str, ns: int, encoding: str, pixels: np.ndarray, log_ns: int | None = None) -> None:
        msg = self.msgs.image(ns, encoding, pixels, OPTICAL)
        self.add(topic, "sensor_msgs/msg/Image", msg, ns if log_ns is None else log_ns)

    def compressed(self, topic: str, ns: int, fmt: str, data: bytes) -> None:
        msg = self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(ns, OPTICAL), format=fmt, data=np.frombuffer(data, dtype=np.uint8)
        )
        self.add(topic, "sensor_msgs/msg/CompressedImage", msg, ns)

    def info(self, topic: str, ns: int) -> None:
        msg = self.msgs.camera_info(ns, Intrinsics(*K), (W, H), OPTICAL)
        self.add(topic, "sensor_msgs/msg/CameraInfo", msg, ns)

    def pose_stamped(self, topic: str, ns: int, t: tuple[float, ...], q: tuple[float, ...]) -> None:
        self.add(topic, "geometry_msgs/msg/PoseStamped", self.msgs.pose_stamped(ns, t, q, "map"), ns)

    def odometry(self, topic: str, ns: int, t: tuple[float, ...], q: tuple[float, ...]) -> None:
        cov = np.zeros(36)
        vec = self.T["geometry_msgs/msg/Vector3"]
        msg = self.T["nav_msgs/msg/Odometry"](
            header=self.header(ns, "odom"),
            child_frame_id=OPTICAL,
            pose=self.T["geometry_msgs/msg/PoseWithCovariance"](pose=self.msgs.pose(t, q), covariance=cov),
            twist=self.T["geometry_msgs/msg/TwistWithCovariance"](
                twist=self.T["geometry_msgs/msg/Twist"](linear=vec(x=0, y=0, z=0), angular=vec(x=0, y=0, z=0)),
                covariance=cov,
            ),
        )
        self.add(topic, "nav_msgs/msg/Odometry", msg, ns)

    def tf(self, topic: str, ns: int, links: list[tuple[str, str, tuple[float, ...], tuple[float, ...]]]) -> None:
        transforms = []
        for parent, child, t, q in links:
            transforms.append(
                self.T["geometry_msgs/msg/TransformStamped"](
                    header=self.header(ns, parent),
                    child_frame_id=child,
                    transform=self.T["geometry_msgs/msg/Transform"](
                        translation=self.T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                        rotation=self.T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                    ),
                )
            )
        self.add(topic, "tf2_msgs/msg/TFMessage", self.T["tf2_msgs/msg/TFMessage"](transforms=transforms), ns)

    def write(self) -> Path:
        if self.ros == 1:
            writer: Any = Writer1(self.path)
        else:
            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            writer = Writer2(self.path, version=9, storage_plugin=plugin)
        conns: dict[str, Any] = {}
        with writer:
            for log_ns, topic, msgtype, msg in sorted(self.items, key=lambda x: x[0]):
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=self.ts)
                writer.write(conns[topic], log_ns, self.msgs.serialize(msg, msgtype))
        return self.path


# ----------------------------------------------------------------------------------------- fixtures
RGB_TOPIC = "/camera/color/image_raw"
DEPTH_TOPIC = "/camera/depth/image_rect_raw"


@dataclass
class DriveBag:
    path: Path
    rgb: list[np.ndarray]  # by colour message, RGB order
    depth_mm: list[np.ndarray]  # by colour message's partner
    colour_ns: list[int]


def write_drive(root: Path) -> DriveBag:
    """ROS 2 sqlite3: 6 colour images at 100 ms; depth for the first 5 (frame 1 has two depth images, at
    +12 ms and -4 ms); frame 5's only depth is 30 ms away (unpaired at sync_ms=20)."""
    rng = np.random.default_rng(1)
    bag = Bag(root / "drive", 2)
    rgbs, depths, stamps = [], [], []
    for k in range(6):
        ns = T0 + k * 100 * MS
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        bag.image(RGB_TOPIC, ns, "rgb8", rgb)
        rgbs.append(rgb)
        stamps.append(ns)
        depth = rng.integers(1, 8000, (H, W), dtype=np.uint16)
        depth[0, 0] = 0
        depth[0, 1] = 1500
        offsets = {1: (12, -4), 5: (30,)}.get(k, (5,))
        for off in offsets:
            d = depth if off != 12 else np.full((H, W), 7, dtype=np.uint16)
            bag.image(DEPTH_TOPIC, ns + off * MS, "16UC1", d, log_ns=ns + off * MS + 150 * MS)
        depths.append(depth)
    bag.info("/camera/color/camera_info", T0)
    bag.info("/camera/depth/camera_info", T0)
    bag.tf("/tf_static", T0, [("base_link", OPTICAL, T_BASE_OPTICAL, Q_BASE_OPTICAL)])
    for k in range(4):  # world -> base_link: x = 2 t, yaw = 50 deg/s * t, at t = 0, 0.2, 0.4, 0.6
        t = 0.2 * k
        bag.tf("/tf", T0 + k * 200 * MS, [("world", "base_link", (2 * t, 0.0, 0.0), q_z(50 * t))])
        bag.pose_stamped("/camera/pose", T0 + k * 200 * MS, (5 * t, 10 * t, 0.0), q_z(100 * t))
    return DriveBag(bag.write(), rgbs, depths, stamps)


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> DriveBag:
    return write_drive(tmp_path_factory.mktemp("bags"))


def tf_pose(t: float) -> np.ndarray:
    return rigid(rot_z(50 * t), (2 * t, 0.0, 0.0)) @ rigid(R_BASE_OPTICAL, T_BASE_OPTICAL)


# ----------------------------------------------------------------------------------------- ROS 2 sqlite3
def test_pairing_images_and_intrinsics(drive) -> None:
    ds = RosbagDataset(drive.path, pose_topic="/tf", progress=False)
    assert ds.topics.rgb == RGB_TOPIC and ds.topics.depth == DEPTH_TOPIC
    assert ds.topics.info == "/camera/color/camera_info"  # the colour topic's sibling of two
    assert len(ds) == 5 and ds.unpaired == 1
    assert [r.meta.index for r in ds.records] == [0, 1, 2, 3, 4]
    for k, frame in enumerate(ds):
        np.testing.assert_array_equal(frame.rgb, drive.rgb[k])
        expected = drive.depth_mm[k].astype(np.float32) / 1000
        expected[drive.depth_mm[k] == 0] = np.nan
        np.testing.assert_allclose(frame.depth, expected, rtol=1e-6)
        assert np.isnan(frame.depth[0, 0]) and frame.depth[0, 1] == pytest.approx(1.5)
        assert frame.intrinsics.as_tuple() == K
        m = frame.meta
        assert (m.sequence, m.camera, m.condition, m.place) == ("drive", "forward", "", -1)
        assert m.frame_id == OPTICAL
        assert m.stamp == pytest.approx(drive.colour_ns[k] / 1e9)
        assert m.extra["stamp"] == f"{drive.colour_ns[k] // 10**9}.{drive.colour_ns[k] % 10**9:09d}"
    # frame 1: the depth image at -4 ms, not the one at +12 ms
    assert ds.records[1].meta.extra["depth_stamp"].endswith(".096000000")
    assert ds.stamps == tuple(ns / 1e9 for ns in drive.colour_ns[:5])
    given = RosbagDataset(drive.path, pose_topic="none", intrinsics=(1, 2, 3, 4), progress=False)
    assert given.topics.info is None and given[0].intrinsics.as_tuple() == (1, 2, 3, 4)
    swapped = RosbagDataset(drive.path, rgb_topic=DEPTH_TOPIC, depth_topic=RGB_TOPIC, pose_topic="none", progress=False)
    assert swapped.topics.info == "/camera/depth/camera_info"  # the sibling of the colour topic given
    with pytest.raises(ValueError, match=r"colour encoding '16UC1' not supported; valid: rgb8, bgr8"):
        swapped[0]
    wide = RosbagDataset(drive.path, pose_topic="none", sync_ms=40, progress=False)
    assert len(wide) == 6 and wide.unpaired == 0


def test_tf_chain_poses(drive) -> None:
    ds = RosbagDataset(drive.path, pose_topic="/tf", progress=False)
    assert (ds.camera_frame, ds.world_frame) == (OPTICAL, "world")
    for k, r in enumerate(ds.records):
        t = 0.1 * k
        np.testing.assert_allclose(r.pose_matrix(), tf_pose(t), atol=1e-9)
        assert r.meta.position == pytest.approx(tuple(tf_pose(t)[:3, 3]))
    # the optical frame: camera z (forward) is the base's x, camera y (down) the world's -z
    np.testing.assert_allclose(ds.records[0].pose_matrix()[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ds.records[0].pose_matrix()[:3, 1], [0.0, 0.0, -1.0], atol=1e-12)
    # frames named explicitly; a non-optical camera frame is used as it is
    base = RosbagDataset(drive.path, pose_topic="/tf", camera_frame="base_link", world_frame="world", progress=False)
    np.testing.assert_allclose(base.records[2].pose_matrix(), rigid(rot_z(10.0), (0.4, 0.0, 0.0)), atol=1e-9)
    with pytest.raises(ValueError, match=r"not linked to the world frame 'map'.*base_link.*world"):
        RosbagDataset(drive.path, pose_topic="/tf", world_frame="map", progress=False)
    with pytest.raises(ValueError, match=r"'lidar' has no parent"):
        RosbagDataset(drive.path, pose_topic="/tf", camera_frame="lidar", progress=False)


def test_pose_stamped_interpolated(drive) -> None:
    ds = RosbagDataset(drive.path, pose_topic="/camera/pose", progress=False)
    for k, r in enumerate(ds.records):
        t = 0.1 * k
        np.testing.assert_allclose(r.pose_matrix(), rigid(rot_z(100 * t), (5 * t, 10 * t, 0.0)), atol=1e-9)
    # a gap of 200 ms between samples is too long for max_pose_gap=0.1: only the frames on a sample
    sparse = RosbagDataset(drive.path, pose_topic="/camera/pose", max_pose_gap=0.1, progress=False)
    assert [r.pose is not None for r in sparse.records] == [True, False, True, False, True]


def test_pose_topic_auto_selection_errors(drive) -> None:
    with pytest.raises(ValueError, match=r"several pose topics.*pose_topic=.*/camera/pose \(geometry_msgs/msg/Pose"):
        RosbagDataset(drive.path, progress=False)
    with pytest.raises(ValueError, match=r"/tf \(tf2_msgs/msg/TFMessage\).*'none'"):
        RosbagDataset(drive.path, progress=False)
    ds = RosbagDataset(drive.path, pose_topic="none", progress=False)
    assert all(r.pose is None for r in ds.records)
    with pytest.raises(ValueError, match=r"pose_topic='/nope' is not a pose topic.*/camera/pose"):
        RosbagDataset(drive.path, pose_topic="/nope", progress=False)
    with pytest.raises(ValueError, match=r"rgb_topic='/nope' is not an image topic.*/camera/color/image_raw"):
        RosbagDataset(drive.path, rgb_topic="/nope", pose_topic="none", progress=False)


def test_every_random_access_and_pickling(drive) -> None:
    ds = RosbagDataset(drive.path, pose_topic="/tf", every=2, progress=False)
    assert [r.meta.index for r in ds.records] == [0, 2, 4]
    full = RosbagDataset(drive.path, pose_topic="none", progress=False)
    order = [3, 0, 4, 1, 1, 2]
    for k in order:  # backwards, forwards, repeated: the cursor restarts where it must
        np.testing.assert_array_equal(full[k].rgb, drive.rgb[k])
    full.close()
    np.testing.assert_array_equal(full[2].rgb, drive.rgb[2])  # reopens
    again = pickle.loads(pickle.dumps(full))
    np.testing.assert_array_equal(again[4].rgb, drive.rgb[4])
    assert len(full.every(2)) == 3
    with pytest.raises(ValueError, match="every must be"):
        RosbagDataset(drive.path, every=0, progress=False)


def test_open_dataset_detects_bags(drive) -> None:
    assert detect_format(drive.path) is RosbagDataset
    (db3,) = drive.path.glob("*.db3")
    assert detect_format(db3) is RosbagDataset
    ds = open_dataset(db3, pose_topic="none", progress=False)
    assert len(ds) == 5 and ds.records[0].meta.sequence == db3.stem
    with pytest.raises(ValueError, match=r"not a folder.*ROS bag"):
        detect_format(drive.path / "metadata.yaml")


# ----------------------------------------------------------------------------------------- ROS 1
def test_ros1_bag_bgr8_32fc1_odometry(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    bag = Bag(tmp_path / "old.bag", 1)
    rgbs, depths = [], []
    for k in range(3):
        ns = T0 + k * 100 * MS
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        bag.image("/cam/rgb", ns, "bgr8", rgb[:, :, ::-1])
        depth = rng.uniform(0.5, 9.0, (H, W)).astype(np.float32)
        depth[0, 0], depth[0, 1], depth[0, 2] = 0.0, np.nan, 2.25
        bag.image("/cam/depth", ns + 3 * MS, "32FC1", depth)
        bag.odometry("/odom", ns, (float(k), 0.0, 0.0), q_z(0.0))
        rgbs.append(rgb)
        depths.append(depth)
    bag.info("/cam/camera_info", T0)
    path = bag.write()
    assert detect_format(path) is RosbagDataset
    ds = open_dataset(path, progress=False)
    assert (ds.topics.rgb, ds.topics.depth, ds.topics.pose) == ("/cam/rgb", "/cam/depth", "/odom")
    assert len(ds) == 3 and ds.records[0].meta.sequence == "old"
    for k, frame in enumerate(ds):
        np.testing.assert_array_equal(frame.rgb, rgbs[k])
        assert np.isnan(frame.depth[0, 0]) and np.isnan(frame.depth[0, 1]) and frame.depth[0, 2] == 2.25
        np.testing.assert_array_equal(frame.depth[1:], depths[k][1:])
        assert frame.intrinsics.as_tuple() == K
        np.testing.assert_allclose(frame.pose, rigid(np.eye(3), (float(k), 0.0, 0.0)), atol=1e-12)


# ----------------------------------------------------------------------------------------- compressed
QUANT_A, QUANT_B = 100.0, 10.0  # image_transport's defaults: depth_quantization 100, max depth 10 m


def compressed_depth(depth_m: np.ndarray, encoding: str) -> bytes:
    """image_transport's compressedDepth: 12-byte header, then a 16-bit PNG."""
    if encoding == "16UC1":
        values = np.round(np.nan_to_num(depth_m) * 1000).astype(np.uint16)
    else:  # quantised inverse depth, 0 = no reading
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(np.isfinite(depth_m) & (depth_m > 0), QUANT_A / depth_m + QUANT_B, 0)
        values = np.round(inv).astype(np.uint16)
    ok, png = cv2.imencode(".png", values)
    assert ok
    return struct.pack("<iff", 0, QUANT_A, QUANT_B) + png.tobytes()


def test_compressed_colour_and_depth_mcap(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    bag = Bag(tmp_path / "packed", 2, storage="mcap")
    # depths whose quantised inverse is exact: 100 / (v - 10) for v = 110, 60, 35, 30, 210
    choices = np.array([1.0, 2.0, 4.0, 5.0, 0.5, np.nan], dtype=np.float32)
    gx, gy = np.meshgrid(np.linspace(0, 255, W), np.linspace(0, 255, H))
    smooth = np.dstack([gx, gy, np.full((H, W), 128.0)])
    smooth = smooth.astype(np.uint8)
    expected = []
    for k in range(2):
        ns = T0 + k * 100 * MS
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        depth = rng.choice(choices, (H, W)).astype(np.float32)
        bag.compressed(
            "/a/color/image_raw/compressed",
            ns,
            "rgb8; png compressed bgr8",
            cv2.imencode(".png", rgb[:, :, ::-1])[1].tobytes(),
        )
        bag.compressed(
            "/a/depth/image_raw/compressedDepth", ns, "16UC1; compressedDepth png", compressed_depth(depth, "16UC1")
        )
        bag.compressed(
            "/b/color/image_raw/compressed",
            ns,
            "jpeg",
            cv2.imencode(".jpg", smooth[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes(),
        )
        bag.compressed(
            "/b/depth/image_raw/compressedDepth", ns, "32FC1; compressedDepth", compressed_depth(depth, "32FC1")
        )
        expected.append((rgb, depth))
    path = bag.write()
    (mcap,) = path.glob("*.mcap")
    assert detect_format(path) is RosbagDataset and detect_format(mcap) is RosbagDataset

    with pytest.raises(
        ValueError,
        match=r"several colour topics.*rgb_topic=.*/a/color/image_raw/compressed "
        r"\(sensor_msgs/msg/CompressedImage, format 'rgb8; png.*/b/color/image_raw/compressed",
    ):
        RosbagDataset(path, progress=False)
    with pytest.raises(ValueError, match=r"no camera intrinsics.*intrinsics="):
        RosbagDataset(
            path,
            rgb_topic="/a/color/image_raw/compressed",
            depth_topic="/a/depth/image_raw/compressedDepth",
            progress=False,
        )

    a = RosbagDataset(
        mcap,
        rgb_topic="/a/color/image_raw/compressed",
        depth_topic="/a/depth/image_raw/compressedDepth",
        intrinsics="30,31,16,12",
        progress=False,
    )
    with pytest.raises(ValueError, match=r"several depth topics.*depth_topic=.*/a/depth.*/b/depth"):
        RosbagDataset(path, rgb_topic="/b/color/image_raw/compressed", intrinsics=K, progress=False)
    assert len(a) == 2 and a.intrinsics_origin == "given"
    for k, frame in enumerate(a):
        rgb, depth = expected[k]
        np.testing.assert_array_equal(frame.rgb, rgb)  # PNG: lossless
        np.testing.assert_allclose(frame.depth, depth, rtol=1e-6)  # NaN where NaN
        assert frame.intrinsics.as_tuple() == K
    b = RosbagDataset(
        path,
        rgb_topic="/b/color/image_raw/compressed",
        depth_topic="/b/depth/image_raw/compressedDepth",
        intrinsics=K,
        progress=False,
    )
    for k, frame in enumerate(b):
        _, depth = expected[k]
        assert np.abs(frame.rgb.astype(int) - smooth.astype(int)).mean() < 3  # JPEG: close
        np.testing.assert_allclose(frame.depth, depth, rtol=1e-5)  # inverse depth, exact at these values


def test_missing_topics_bad_input_and_rosbags_missing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bag = Bag(tmp_path / "colour_only", 2)
    bag.image("/cam/rgb", T0, "rgb8", np.zeros((H, W, 3), dtype=np.uint8))
    bag.image("/cam/yuv", T0, "yuv422", np.zeros((H, W, 2), dtype=np.uint8))
    path = bag.write()
    with pytest.raises(
        ValueError, match=r"no depth topic.*/cam/rgb \(sensor_msgs/msg/Image, encoding rgb8\), /cam/yuv"
    ):
        RosbagDataset(path, intrinsics=K, progress=False)
    ds = RosbagDataset(path, depth_topic="/cam/yuv", intrinsics=K, progress=False)
    with pytest.raises(ValueError, match=r"/cam/yuv at .*depth encoding 'yuv422' not supported; valid: 16UC1"):
        ds[0]

    bag = Bag(tmp_path / "sizes", 2)
    bag.image("/cam/rgb", T0, "mono8", np.zeros((H, W), dtype=np.uint8))
    bag.image("/cam/depth", T0, "mono16", np.zeros((H // 2, W // 2), dtype=np.uint16))
    sizes = RosbagDataset(bag.write(), intrinsics=K, progress=False)
    with pytest.raises(ValueError, match=r"different sizes.*/cam/rgb .* is 32x24.*/cam/depth .* is 16x12"):
        sizes[0]

    for name in ("rosbags", "rosbags.highlevel", "rosbags.typesys"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"pip install 'graphvpr\[recordings\]'"):
        RosbagDataset(path, progress=False)


def _frames_bag(path: Path, ros: int, colour_ms: tuple[int, ...], storage: str = "sqlite3") -> Bag:
    """Colour + 16UC1 depth at the given header stamps (ms after T0), logged 100 ms apart in that order."""
    bag = Bag(path, ros, storage)
    rng = np.random.default_rng(2)
    for n, ms in enumerate(colour_ms):
        log = T0 + 100 * MS * n
        bag.image("/cam/rgb", T0 + ms * MS, "rgb8", rng.integers(0, 256, (H, W, 3), dtype=np.uint8), log_ns=log)
        depth = rng.integers(1, 8000, (H, W), dtype=np.uint16)
        bag.image("/cam/depth", T0 + ms * MS, "16UC1", depth, log_ns=log + MS)
    return bag


@pytest.mark.parametrize(("stamps", "word"), [((0, 100, 50), "is earlier than"), ((0, 100, 100), "repeats")])
def test_colour_stamps_out_of_order_or_repeated_are_refused(tmp_path: Path, stamps, word) -> None:
    path = _frames_bag(tmp_path / "bag", 2, stamps).write()
    pattern = rf"ROS bag {path}: on /cam/rgb, the header stamp \S+ of message 3 \(logged at \S+\) {word} the one"
    with pytest.raises(ValueError, match=pattern):
        RosbagDataset(path, intrinsics=K, progress=False)


def test_pose_stamps_going_back_are_refused(tmp_path: Path) -> None:
    bag = _frames_bag(tmp_path / "bag", 2, (0, 100, 200))
    for n, ms in enumerate((0, 200, 150)):  # logged in order, stamped out of order
        msg = bag.msgs.pose_stamped(T0 + ms * MS, (float(n), 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        bag.add("/pose", "geometry_msgs/msg/PoseStamped", msg, T0 + 100 * MS * n + 2 * MS)
    path = bag.write()
    with pytest.raises(ValueError, match=r"on /pose, the header stamp \S+ of message 3 is earlier than the one"):
        RosbagDataset(path, intrinsics=K, pose_topic="/pose", progress=False)


@pytest.mark.parametrize(("ros", "storage"), [(2, "sqlite3"), (2, "mcap"), (1, "")])
def test_a_truncated_bag_is_refused_naming_it(tmp_path: Path, ros: int, storage: str) -> None:
    name = "drive.bag" if ros == 1 else "drive"
    path = _frames_bag(tmp_path / name, ros, tuple(range(0, 2000, 100)), storage or "sqlite3").write()
    assert len(RosbagDataset(path, intrinsics=K, progress=False)) == 20  # whole, it reads
    data = path if ros == 1 else next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    size = data.stat().st_size
    with open(data, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(ValueError, match=re.escape(str(path)) + r".*(truncated|damaged)"):
        RosbagDataset(path, intrinsics=K, progress=False)
