import math

import numpy as np
import pytest

from vpr.sim.config import preset
from vpr.sim.route import build_route, camera_pose, frame_arclengths, vehicle_poses


@pytest.fixture(scope="module")
def cfg():
    return preset("small", conditions=("day", "night", "fog"))


def test_route_is_long_enough_and_smooth(cfg):
    route = build_route(cfg.route_length, cfg.world)
    assert route.length >= cfg.route_length
    np.testing.assert_allclose(np.linalg.norm(route.heading, axis=1), 1.0, atol=1e-6)
    # No sharp turns: the corners are rounded (heading change per 0.1 m stays small).
    turn = np.arccos(np.clip((route.heading[1:] * route.heading[:-1]).sum(axis=1), -1, 1))
    assert turn.max() < math.radians(3.0)


def test_traversals_revisit_the_same_places(cfg):
    route = build_route(cfg.route_length, cfg.world)
    poses = [vehicle_poses(route, cfg, tr) for tr in cfg.traversals()]
    ref = np.array([p.xy for p in poses[0]])
    nominal, _ = route.at(frame_arclengths(cfg))
    np.testing.assert_allclose(ref, nominal, atol=1e-9)  # the first drive is the reference drive
    for other in poses[1:]:
        xy = np.array([p.xy for p in other])
        dev = np.linalg.norm(xy - ref, axis=1)
        assert 0.0 < dev.max() < 1.0  # a repeated drive: close, never identical


@pytest.mark.parametrize("camera", ["forward", "left", "down"])
def test_camera_poses_are_rigid_with_opencv_axes(cfg, camera):
    route = build_route(cfg.route_length, cfg.world)
    vp = vehicle_poses(route, cfg, cfg.traversals()[0])[3]
    pose = camera_pose(vp, camera, cfg)
    rot = pose[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    heading = np.array([math.cos(vp.yaw), math.sin(vp.yaw), 0.0])
    left = np.array([-math.sin(vp.yaw), math.cos(vp.yaw), 0.0])
    optical = rot[:, 2]
    expected = {"forward": heading, "left": left, "down": np.array([0.0, 0.0, -1.0])}[camera]
    np.testing.assert_allclose(optical, expected, atol=1e-12)
    if camera != "down":
        np.testing.assert_allclose(rot[:, 1], [0, 0, -1], atol=1e-12)  # image y points down
    assert pose[2, 3] == (cfg.camera.down_altitude if camera == "down" else cfg.camera.mount_height)


@pytest.mark.parametrize("turn", [30, -30, 90, 15])
def test_turned_cameras_look_left_of_the_heading_by_their_angle(cfg, turn):
    route = build_route(cfg.route_length, cfg.world)
    vp = vehicle_poses(route, cfg, cfg.traversals()[1])[7]
    fwd = camera_pose(vp, "forward", cfg)
    pose = camera_pose(vp, f"yaw{turn}", cfg)
    rot = pose[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(pose[:3, 3], fwd[:3, 3])  # same lens position, only turned
    a = vp.yaw + math.radians(turn)
    np.testing.assert_allclose(rot[:, 2], [math.cos(a), math.sin(a), 0.0], atol=1e-12)
    np.testing.assert_allclose(rot[:, 1], [0, 0, -1], atol=1e-12)
    if turn == 90:
        np.testing.assert_allclose(pose, camera_pose(vp, "left", cfg), atol=1e-12)


def test_a_traversal_in_another_lane_drives_beside_the_reference(cfg):
    lanes = preset("small", conditions=("dawn", "dawn"), lanes=(0.0, 3.0))
    route = build_route(lanes.route_length, lanes.world)
    ref, other = (vehicle_poses(route, lanes, tr) for tr in lanes.traversals())
    xy0, xy1 = np.array([p.xy for p in ref]), np.array([p.xy for p in other])
    h = np.array([[math.cos(p.yaw), math.sin(p.yaw)] for p in ref])
    left = np.stack([-h[:, 1], h[:, 0]], axis=1)
    offset = ((xy1 - xy0) * left).sum(axis=1)  # to the left of the reference drive
    assert 2.4 < offset.mean() < 3.6 and offset.min() > 2.0
    along = np.abs(((xy1 - xy0) * h).sum(axis=1))
    assert np.median(along) < 0.5  # the same places, beside each other


def test_unknown_camera_is_refused(cfg):
    route = build_route(cfg.route_length, cfg.world)
    vp = vehicle_poses(route, cfg, cfg.traversals()[0])[0]
    with pytest.raises(ValueError, match="valid: forward, left, down"):
        camera_pose(vp, "rear", cfg)
