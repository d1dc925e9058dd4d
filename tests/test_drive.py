"""Drive controller: properties of the law, and its behaviour in MuJoCo physics.

Pure-function checks (rigid-motion invariance, robot reordering, limits) and physics
checks on the diffbot: a waypoint is reached and held, the measured lateral acceleration
stays under the cap in hard manoeuvres, nothing tips over, a task robot follows its route.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from controllers.drive import DriveConfig, brake, track, unicycle_to_wheels, wrap_angle
from sim.patrol import PatrolConfig
from sim.world.routes import carrots, default_routes, due_positions
from sim.world.scene import build_world

CFG = DriveConfig()
CTRL_DT = PatrolConfig().ctrl_dt  # the rate the patrol runs the law at


def _random_state(rng: np.random.Generator, r: int) -> tuple[np.ndarray, ...]:
    xy = rng.uniform(-50, 50, (r, 2))
    yaw = rng.uniform(-np.pi, np.pi, r)
    v = rng.uniform(0, 6, r)
    goal = rng.uniform(-50, 50, (r, 2))
    return xy, yaw, v, goal


def test_commands_respect_limits() -> None:
    rng = np.random.default_rng(0)
    xy, yaw, v, goal = _random_state(rng, 500)
    cmd = track(xy, yaw, v, goal, CFG, CTRL_DT)
    assert np.all(np.abs(cmd.v * cmd.omega) <= CFG.max_lat_accel + 1e-9)
    assert np.all(np.abs(cmd.omega) <= CFG.max_yaw_rate + 1e-12)
    assert np.all(cmd.v <= CFG.max_speed + 1e-12)
    assert np.all(np.abs(cmd.v - v) <= CFG.max_accel * CTRL_DT + 1e-9)
    # lateral cap holds for the *measured* speed too (the robot cannot shed speed at once)
    assert np.all(np.abs(v * cmd.omega) <= CFG.max_lat_accel + 1e-9)


def test_invariant_under_rigid_motion_and_reordering() -> None:
    """Moving the whole scene, or listing robots in another order, changes nothing."""
    rng = np.random.default_rng(1)
    xy, yaw, v, goal = _random_state(rng, 40)
    base = track(xy, yaw, v, goal, CFG, CTRL_DT)
    th, shift = 0.7, np.array([123.0, -45.0])
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    moved = track(xy @ rot.T + shift, wrap_angle(yaw + th), v, goal @ rot.T + shift, CFG, CTRL_DT)
    np.testing.assert_allclose(moved.v, base.v, atol=1e-9)
    np.testing.assert_allclose(moved.omega, base.omega, atol=1e-9)
    perm = rng.permutation(40)
    shuffled = track(xy[perm], yaw[perm], v[perm], goal[perm], CFG, CTRL_DT)
    np.testing.assert_allclose(shuffled.wheel, base.wheel[perm])


def test_wheels_invert_to_unicycle() -> None:
    v, w = np.array([1.0, -2.0, 0.0]), np.array([0.5, 0.0, -1.5])
    wheel = unicycle_to_wheels(v, w, CFG)
    r, b = CFG.wheel_radius, CFG.track_width
    np.testing.assert_allclose(r * wheel.mean(axis=1), v)
    np.testing.assert_allclose(r * (wheel[:, 1] - wheel[:, 0]) / b, w)


def test_brake_ramps_down() -> None:
    cmd = brake(np.array([5.0, 0.05, -3.0]), CFG, CTRL_DT)
    np.testing.assert_allclose(cmd.v, [5.0 - CFG.max_accel * CTRL_DT, 0.0, -3.0 + CFG.max_accel * CTRL_DT])
    assert np.all(cmd.omega == 0)


def _run(world, goals_at, seconds: float, speed_ref=None, standoff=None):
    """Drive the world for `seconds`; return max |v ω| measured, min uprightness, final state."""
    per = int(round(CTRL_DT / world.model.opt.timestep))
    max_lat, min_up = 0.0, 1.0
    for k in range(int(round(seconds / CTRL_DT))):
        xy, yaw, v = world.state()
        cmd = track(xy, yaw, v, goals_at(k * CTRL_DT), CFG, CTRL_DT, speed_ref=speed_ref, standoff=standoff)
        world.set_wheel_speeds(cmd.wheel)
        world.step(per)
        max_lat = max(max_lat, float(np.max(np.abs(world.forward_speed() * world.yaw_rate()))))
        min_up = min(min_up, float(world.uprightness().min()))
    return max_lat, min_up


def test_waypoint_reached_and_held() -> None:
    """From rest, facing away, a relay turns, drives 50 m and stops within arrive_tol."""
    world = build_world(0, 1)
    world.set_poses(np.array([[0.0, 0.0]]), np.array([0.0]))
    goal = np.array([[-30.0, 40.0]])
    _, min_up = _run(world, lambda t: goal, 30.0)
    assert np.linalg.norm(world.relay_xy() - goal) < CFG.arrive_tol + 0.1
    assert abs(world.forward_speed()[0]) < 0.05
    assert min_up > 0.98
    assert not world.warnings().any()


def test_lateral_acceleration_cap_holds_in_physics() -> None:
    """Goals jump every 4 s (reversals at full speed): measured |v ω| stays near the cap, no flips.

    Three robots, one per quadrant, so that they never meet (collisions are not the drive's job).
    """
    world = build_world(0, 3)
    centres = np.array([[-100.0, -100.0], [100.0, -100.0], [0.0, 100.0]])
    world.set_poses(centres, np.zeros(3))
    rng = np.random.default_rng(2)
    jumps = centres[None] + rng.uniform(-60, 60, (20, 3, 2))
    max_lat, min_up = _run(world, lambda t: jumps[int(t // 4.0)], 60.0)
    assert max_lat <= 1.15 * CFG.max_lat_accel, f"measured lateral acceleration {max_lat:.2f} m/s^2"
    assert min_up > 0.95, "a robot tipped"
    assert not world.warnings().any()


@pytest.mark.parametrize("cap", [1.0, 2.0])
def test_cap_is_what_limits_a_fast_turn(cap: float) -> None:
    """At 6 m/s a goal 90° off forces a turn; the physics turn rate obeys the configured cap."""
    cfg = DriveConfig(max_lat_accel=cap)
    world = build_world(0, 1)
    world.set_poses(np.array([[0.0, 0.0]]), np.array([0.0]))
    per = int(round(CTRL_DT / world.model.opt.timestep))
    lat = []
    for k in range(int(16.0 / CTRL_DT)):
        goal = np.array([[200.0, 0.0]]) if k * CTRL_DT < 8.0 else world.relay_xy() + [[0.0, 100.0]]
        xy, yaw, v = world.state()
        cmd = track(xy, yaw, v, goal, cfg, CTRL_DT)
        world.set_wheel_speeds(cmd.wheel)
        world.step(per)
        lat.append(abs(world.forward_speed()[0] * world.yaw_rate()[0]))
    lat = np.array(lat)
    assert lat[int(8.0 / CTRL_DT):].max() > 0.7 * cap  # it did turn hard
    assert lat.max() <= 1.15 * cap


def test_task_robot_tracks_its_timed_route() -> None:
    """On the Fig. 8 loop, through a corner, a task robot stays within 0.5 m of where it is due."""
    routes = default_routes(1)
    routes = replace(routes, phase=routes.length - 80.0)  # the first corner comes at t = 20 s
    world = build_world(1, 0)
    xy0, yaw0 = due_positions(routes, 0.0)
    world.set_poses(xy0, yaw0)
    per = int(round(CTRL_DT / world.model.opt.timestep))
    err = []
    for k in range(int(60.0 / CTRL_DT)):
        t = k * CTRL_DT
        xy, yaw, v = world.state()
        cmd = track(xy, yaw, v, carrots(routes, t, 5.0), CFG, CTRL_DT, speed_ref=np.array([routes.speed[0]]),
                    standoff=np.array([5.0]))
        world.set_wheel_speeds(cmd.wheel)
        world.step(per)
        if t > 10.0:  # after the start-up transient
            err.append(np.linalg.norm(world.task_xy() - due_positions(routes, world.time)[0]))
    assert max(err) < 0.5
    assert world.uprightness().min() > 0.98
