"""Every MJCF under assets/ loads and steps one second under bounded random controls, warning-free.

After mujoco_menagerie's `test/model_test.py`: a small total check that catches unstable or
broken models before a patrol does. The assembled patrol world (city + robots) is checked
the same way, and the drive controller's geometry is checked against the robot model.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from controllers.drive import DriveConfig
from sim.world.scene import ASSETS, ROBOT_XML, build_world

MODELS = sorted(p for p in ASSETS.rglob("*.xml"))


def _step_one_second(model: mujoco.MjModel, data: mujoco.MjData, seed: int = 0) -> None:
    """Step 1 s of simulated time with controls drawn uniformly inside each ctrlrange."""
    rng = np.random.default_rng(seed)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    limited = model.actuator_ctrllimited.astype(bool)
    lo, hi = np.where(limited, lo, -1.0), np.where(limited, hi, 1.0)
    n = int(np.ceil(1.0 / model.opt.timestep))
    for _ in range(n):
        if model.nu:
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)


def _assert_no_warnings(data: mujoco.MjData) -> None:
    counts = {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning) if w.number}
    assert not counts, f"MuJoCo warnings: {counts}"


def test_assets_found() -> None:
    names = {p.name for p in MODELS}
    assert {"diffbot.xml", "scene.xml", "city.xml"} <= names


@pytest.mark.parametrize("path", MODELS, ids=[str(p.relative_to(ASSETS)) for p in MODELS])
def test_model_steps_without_warnings(path: Path) -> None:
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    _step_one_second(model, data)
    _assert_no_warnings(data)
    assert np.all(np.isfinite(data.qpos))


def test_patrol_world_steps_without_warnings() -> None:
    world = build_world(5, 5)
    xy = np.stack([np.linspace(-150, 150, 10), np.full(10, -100.0)], axis=1)
    world.set_poses(xy, np.zeros(10))
    _step_one_second(world.model, world.data, seed=1)
    _assert_no_warnings(world.data)
    assert np.all(world.uprightness() > 0.9), "a robot tipped under random wheel commands"


def test_robots_rest_on_their_wheels() -> None:
    """Dropped on the plane, a robot settles upright at axle height and does not creep."""
    model = mujoco.MjModel.from_xml_path(str(ROBOT_XML.with_name("scene.xml")))
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, int(2.0 / model.opt.timestep))
    assert abs(data.qpos[2] - 0.15) < 2e-3  # body origin at axle height (wheel radius)
    assert np.hypot(*data.qpos[:2]) < 1e-3
    assert data.xmat[1, 8] > 0.999


def test_menagerie_geom_groups() -> None:
    """Visual geoms never collide (group 2); collision geoms are hidden in group 3."""
    model = mujoco.MjModel.from_xml_path(str(ROBOT_XML))
    visual = (model.geom_contype == 0) & (model.geom_conaffinity == 0)
    assert np.all(model.geom_group[visual] == 2)
    assert np.all(model.geom_group[~visual] == 3)


def test_drive_defaults_match_robot() -> None:
    """DriveConfig's wheel radius and track width are the robot model's."""
    world = build_world(1, 1)
    cfg = DriveConfig()
    assert world.wheel_radius == pytest.approx(cfg.wheel_radius)
    assert world.track_width == pytest.approx(cfg.track_width)
    limit = world.model.actuator_ctrlrange[:, 1].min()
    assert cfg.wheel_speed_limit() <= limit, "drive limits ask for more wheel speed than the actuators allow"


def test_task_and_relay_robots_look_different() -> None:
    world = build_world(1, 1)
    m = world.model
    names = [m.geom(i).name for i in range(m.ngeom)]
    assert "relay0/mast" in names and "task0/mast" not in names
    task_rgba = m.mat_rgba[int(m.geom("task0/chassis").matid[0])]
    relay_rgba = m.mat_rgba[int(m.geom("relay0/chassis").matid[0])]
    assert task_rgba[0] > 0.6 > task_rgba[2]  # red
    assert relay_rgba[2] > 0.6 > relay_rgba[0]  # blue


def test_buildings_are_outside_the_district() -> None:
    """Buildings sit outside the drivable box the relays are confined to, and never overlap it."""
    from sim.world.scene import DRIVABLE_BOX

    b = build_world(0, 0).buildings()
    assert len(b.center_xy) >= 20
    x0, x1, y0, y1 = DRIVABLE_BOX
    lo = b.center_xy - b.half_size_xy
    hi = b.center_xy + b.half_size_xy
    overlap = (lo[:, 0] < x1) & (hi[:, 0] > x0) & (lo[:, 1] < y1) & (hi[:, 1] > y0)
    assert not overlap.any()
    assert np.all(b.height >= 10.0)


def test_collisions_are_detected() -> None:
    """World.collisions() sees robot-robot and robot-building contacts (the patrol reports them)."""
    world = build_world(0, 2)
    world.set_poses(np.array([[0.0, 0.0], [0.7, 0.0]]), np.zeros(2))  # chassis 0.8 m long
    world.step(1)
    assert world.collisions()[0] > 0
    world.set_poses(np.array([[0.0, 0.0], [50.0, 209.2]]), np.zeros(2))  # facade at y = 209
    world.step(1)
    assert world.collisions() == (0, world.collisions()[1]) and world.collisions()[1] > 0
