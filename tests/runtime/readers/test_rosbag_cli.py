"""The ROS bag reader options of the command lines (issue 15, items 1 and 3): ``--rgb-topic``,
``--depth-topic``, ``--info-topic``, ``--pose-topic``, ``--world-frame``, ``--camera-frame``, ``--sync-ms``,
``--intrinsics`` and ``--every`` reach ``RosbagDataset`` (``reader_kwargs``), and a ROS bag flag on a TUM
folder is an error naming the format. The bag is written here with rosbags' own writer (messages built by
``RosMessages``): two colour cameras (so the colour topic must be named), one depth topic, CameraInfo, a
PoseStamped topic and a tf chain ``world -> base_link -> camera_a_optical_frame``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag2 import Writer

from vpr.runtime.frame import Frame, FrameMeta, Intrinsics
from vpr.runtime.readers import open_frames, reader_kwargs
from vpr.runtime.readers.cli import main
from vpr.runtime.readers.rosbag import RosbagDataset
from vpr.runtime.readers.rosbag_write import RosMessages
from vpr.runtime.readers.tum import write_tum

W, H = 8, 6
T0 = 1_700_000_000 * 10**9
STEP = 100 * 10**6  # 10 Hz
N = 6
OPTICAL = "camera_a_optical_frame"


def write_bag(path: Path) -> Path:
    msgs = RosMessages(2)
    T = msgs.types

    def image(ns: int, encoding: str, pixels: np.ndarray) -> Any:
        return msgs.image(ns, encoding, pixels, OPTICAL)

    def tf(ns: int, parent: str, child: str, t: tuple[float, float, float]) -> Any:
        stamped = T["geometry_msgs/msg/TransformStamped"](
            header=msgs.header(ns, parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            ),
        )
        return T["tf2_msgs/msg/TFMessage"](transforms=[stamped])

    info = msgs.camera_info(T0, Intrinsics(10.0, 11.0, 4.0, 3.0), (W, H), OPTICAL)
    rng = np.random.default_rng(0)
    items: list[tuple[int, str, str, Any]] = [(T0, "/camera_a/color/camera_info", "sensor_msgs/msg/CameraInfo", info)]
    items.append((T0, "/tf_static", "tf2_msgs/msg/TFMessage", tf(T0, "base_link", OPTICAL, (0.0, 0.0, 1.0))))
    for i in range(N):
        ns = T0 + i * STEP
        for cam in ("a", "b"):
            rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            items.append((ns, f"/camera_{cam}/color/image_raw", "sensor_msgs/msg/Image", image(ns, "rgb8", rgb)))
        depth = np.full((H, W), 1000 + i, dtype=np.uint16)
        items.append((ns + 5 * 10**6, "/depth", "sensor_msgs/msg/Image", image(ns + 5 * 10**6, "16UC1", depth)))
        msg = msgs.pose_stamped(ns, (float(i), 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), "map")
        items.append((ns, "/pose", "geometry_msgs/msg/PoseStamped", msg))
        items.append((ns, "/tf", "tf2_msgs/msg/TFMessage", tf(ns, "world", "base_link", (0.0, float(2 * i), 0.0))))
    conns: dict[str, Any] = {}
    with Writer(path, version=9) as writer:
        for ns, topic, msgtype, msg in sorted(items, key=lambda x: x[0]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=msgs.typestore)
            writer.write(conns[topic], ns, msgs.serialize(msg, msgtype))
    return path


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp("bags") / "two_cams")


def _info(capsys, *argv: str) -> str:
    assert main(["info", *argv]) == 0
    return capsys.readouterr().out


def test_a_topic_flag_chooses_among_candidates(bag: Path, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["info", str(bag), "--pose-topic", "/pose"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "/camera_a/color/image_raw" in err and "/camera_b/color/image_raw" in err
    out = _info(capsys, str(bag), "--rgb-topic", "/camera_b/color/image_raw", "--pose-topic", "/pose")
    assert "format:      rosbag (RosbagDataset)" in out and f"frames:      {N}\n" in out
    assert f"image size:  {W}x{H} (first frame)" in out


def test_the_options_reach_the_reader(bag: Path) -> None:
    options = {
        "rgb_topic": "/camera_a/color/image_raw",
        "depth_topic": "/depth",
        "info_topic": "/camera_a/color/camera_info",
        "pose_topic": "/pose",
        "sync_ms": "10",
        "every": "2",
    }
    ds = open_frames(bag, options=options)
    assert isinstance(ds, RosbagDataset) and ds.topics.rgb == "/camera_a/color/image_raw"
    assert len(ds) == N // 2 and ds.options.sync_ms == 10.0 and ds.options.every == 2
    assert [float(f.pose[0, 3]) for f in ds] == [0.0, 2.0, 4.0]
    assert ds[1].intrinsics == Intrinsics(10.0, 11.0, 4.0, 3.0)
    with pytest.raises(ValueError, match="no frames"):  # depth is 5 ms late
        open_frames(bag, options={**options, "sync_ms": "2"})
    given = open_frames(bag, options={**options, "intrinsics": "20,20,4,3"})
    assert given[0].intrinsics == Intrinsics(20.0, 20.0, 4.0, 3.0)
    tf = open_frames(
        bag,
        options={
            **options,
            "pose_topic": "/tf",
            "world_frame": "world",
            "camera_frame": OPTICAL,
            "every": None,
        },
    )
    assert tf.world_frame == "world" and tf.camera_frame == OPTICAL
    assert np.allclose([f.pose[:3, 3] for f in tf], [(0.0, 2.0 * i, 1.0) for i in range(N)])
    assert reader_kwargs(bag, {"pose_topic": "none", "every": "3"}) == {"pose_topic": "none", "every": 3}


@pytest.mark.parametrize(("flag", "value"), [("--every", "0"), ("--every", "two"), ("--sync-ms", "-1")])
def test_bad_values_name_the_flag(flag: str, value: str, bag: Path, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["info", str(bag), "--rgb-topic", "/camera_a/color/image_raw", "--pose-topic", "/pose", flag, value])
    assert e.value.code == 2 and flag in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--rgb-topic", "/camera/color/image_raw"),
        ("--depth-topic", "/d"),
        ("--info-topic", "/i"),
        ("--pose-topic", "/p"),
        ("--world-frame", "map"),
        ("--camera-frame", "cam"),
        ("--every", "2"),
    ],
)
def test_a_bag_flag_on_a_tum_folder_names_the_format(flag: str, value: str, tmp_path: Path, capsys) -> None:
    frame = Frame(
        np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32), None, Intrinsics(10, 10, 4, 3), meta=FrameMeta()
    )
    tum = write_tum([frame], tmp_path / "rec")
    with pytest.raises(SystemExit) as e:
        main(["info", str(tum), "--intrinsics", "10,10,4,3", flag, value])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert f"{flag} does not apply to {tum}, a tum-rgbd (TumDataset) folder" in err
    assert "it applies to rosbag folders" in err
