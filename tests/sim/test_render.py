from dataclasses import replace

import numpy as np
import pytest

from vpr.runtime.classes import CLASS_IDS
from vpr.sim.config import DepthSensor, Traversal, preset
from vpr.sim.geometry import Material, SceneBuilder
from vpr.sim.render import Renderer
from vpr.sim.route import VehiclePose, camera_pose
from vpr.sim.world import Scene

pytest.importorskip("embreex")

WALL_X = 10.0


def _wall_scene(material: Material = Material.PLAIN) -> Scene:
    """A wall across the view 10 m ahead of a forward camera at the origin, its top 2 m above the lens."""
    b = SceneBuilder()
    b.box_on(WALL_X + 0.5, 0.0, -30.0, 1.0, 100.0, 33.6, CLASS_IDS["building"], (0.6, 0.5, 0.4), material)
    return Scene(mesh=b.build(), lamps=np.zeros((0, 3)), route=None)


def _render(condition="day", material=Material.PLAIN, depth=None, seed=0):
    cfg = preset("tiny")
    if depth is not None:
        cfg = replace(cfg, depth=depth)
    tr = Traversal(index=0, condition=condition, season="summer")
    renderer = Renderer(_wall_scene(material), cfg, tr)
    pose = camera_pose(VehiclePose(xy=np.zeros(2), yaw=0.0), "forward", cfg)
    return renderer.render(pose, np.random.default_rng(seed)), cfg


def test_depth_and_labels_of_a_wall_are_exact_up_to_sensor_noise():
    frame, cfg = _render()
    h = cfg.camera.height
    fx = cfg.camera.intrinsics()[1]
    # Rows above the wall's top edge (2 m up at 10 m: 0.2 * fy pixels above the centre) see sky.
    top = int(h / 2 - 0.2 * fx)
    assert (frame.labels[: top - 2] == CLASS_IDS["sky"]).all()
    assert (frame.labels[top + 2 :] == CLASS_IDS["building"]).all()
    wall = frame.depth_mm[top + 2 :]
    valid = wall > 0
    assert valid.mean() > 0.8  # holes are the exception
    # z-depth of a plane facing the camera is constant: 10 m, noise sigma ~5 cm at 10 m.
    assert np.median(wall[valid]) == pytest.approx(WALL_X * 1000, abs=10)
    assert np.abs(wall[valid].astype(float) - WALL_X * 1000).max() < 400
    assert (frame.depth_mm[: top - 2] == 0).all()  # the sky gives no reading


def test_nothing_beyond_the_sensor_range_and_no_reading_on_glass():
    far, _ = _render(depth=DepthSensor(max_range=8.0))
    assert (far.depth_mm == 0).all()
    glass, _ = _render(material=Material.GLASS)
    assert (glass.depth_mm == 0).all()
    assert (glass.labels == CLASS_IDS["building"]).any()  # still labelled: labels are ground truth


def test_conditions_change_appearance_not_labels():
    day, _ = _render("day")
    night, _ = _render("night")
    fog, _ = _render("fog")
    dawn, _ = _render("dawn")
    for other in (night, fog, dawn):
        np.testing.assert_array_equal(other.labels, day.labels)
    assert night.rgb.mean() < 0.5 * day.rgb.mean()
    wall = day.labels == CLASS_IDS["building"]
    fog_col = np.array([0.72, 0.73, 0.75]) ** (1 / 2.2) * 255
    assert np.abs(fog.rgb[wall].mean(axis=0) - fog_col).max() < np.abs(day.rgb[wall].mean(axis=0) - fog_col).max()
    assert not np.array_equal(dawn.rgb, day.rgb)


def test_same_inputs_same_pixels():
    a, _ = _render("night", seed=3)
    b, _ = _render("night", seed=3)
    c, _ = _render("night", seed=4)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth_mm, b.depth_mm)
    assert not np.array_equal(a.rgb, c.rgb)  # sensor noise is drawn per frame
