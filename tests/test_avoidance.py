"""Relays pass other robots wide (`controllers.avoidance`): the velocity choice and the MuJoCo world."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.avoidance import AvoidConfig, avoid, candidate_velocities, closest_pass, heading_into
from controllers.drive import DriveCommand, DriveConfig, track, track_velocity, unicycle_to_wheels
from sim.world.scene import SceneConfig, build_world

CFG = AvoidConfig()
NONE = np.zeros((0, 2))


def _shortfall(relay_xy: np.ndarray, v: np.ndarray, other_xy: np.ndarray, other_vel: np.ndarray) -> np.ndarray:
    """Shortfall `(M, O)` of each relay's pass at velocity v `(M, 2)`."""
    m, o = len(relay_xy), len(other_xy)
    p = (other_xy[None, :, :] - relay_xy[:, None, :]).reshape(-1, 2)  # (M * O, 2) pairs
    cand = np.repeat(v, o, axis=0)[:, None, :]
    gap, _ = closest_pass(p, cand, np.tile(other_vel, (m, 1)), CFG.horizon_s)
    return np.maximum(CFG.radius_m - gap[:, 0], 0.0).reshape(m, o)


def test_a_relay_meeting_a_task_robot_head_on_goes_round_it() -> None:
    relay, want = np.array([[0.0, 0.0]]), np.array([[5.0, 0.0]])
    task, task_v = np.array([[12.0, 0.0]]), np.array([[-4.0, 0.0]])
    assert _shortfall(relay, want, task, task_v)[0, 0] == pytest.approx(CFG.radius_m)  # straight on: they meet
    v = avoid(relay, want, np.zeros((1, 2)), task, task_v, 5.0)
    assert _shortfall(relay, v, task, task_v)[0, 0] == 0.0
    assert v[0, 0] > 0.0  # still on its way


def test_a_parked_relay_leaves_the_path_of_an_oncoming_robot() -> None:
    relay = np.array([[0.0, 0.0]])
    task, task_v = np.array([[-9.0, 0.0]]), np.array([[4.0, 0.0]])
    v = avoid(relay, np.zeros((1, 2)), np.zeros((1, 2)), task, task_v, 5.0)
    assert abs(v[0, 1]) > 1.0  # steps to a side
    assert _shortfall(relay, v, task, task_v)[0, 0] < _shortfall(relay, np.zeros((1, 2)), task, task_v)[0, 0]


def test_a_failed_relay_standing_in_the_way_is_an_obstacle() -> None:
    relay, want = np.array([[0.0, 0.0]]), np.array([[5.0, 0.0]])
    wreck = np.array([[6.0, 0.3]])
    v = avoid(relay, want, np.zeros((1, 2)), wreck, np.zeros((1, 2)), 5.0)
    assert _shortfall(relay, v, wreck, np.zeros((1, 2)))[0, 0] == 0.0


def test_nobody_within_reach_leaves_the_wanted_velocities_as_they_are() -> None:
    relay = np.array([[0.0, 0.0], [0.0, 200.0]])
    want = np.array([[5.0, 0.0], [-3.0, 1.0]])
    out = avoid(relay, want, want, np.array([[100.0, 100.0]]), np.array([[4.0, 0.0]]), 5.0)
    np.testing.assert_array_equal(out, want)
    np.testing.assert_array_equal(avoid(relay, want, want, NONE, NONE, 5.0, AvoidConfig(enabled=False)), want)


def test_the_choice_is_invariant_to_relay_order_and_translation_and_within_the_speed_limit() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        relay = rng.uniform(-15, 15, (6, 2))
        want = rng.uniform(-3.5, 3.5, (6, 2))  # within the limit (a wanted velocity past it passes unchanged)
        rel_v = rng.uniform(-3, 3, (6, 2))
        task = rng.uniform(-15, 15, (4, 2))
        task_v = rng.uniform(-4, 4, (4, 2))
        out = avoid(relay, want, rel_v, task, task_v, 5.0)
        assert np.all(np.hypot(out[:, 0], out[:, 1]) <= 5.0 + 1e-9)
        perm = rng.permutation(6)
        np.testing.assert_allclose(avoid(relay[perm], want[perm], rel_v[perm], task, task_v, 5.0), out[perm], atol=1e-12)
        shift = np.array([123.4, -56.7])
        np.testing.assert_allclose(avoid(relay + shift, want, rel_v, task + shift, task_v, 5.0), out, atol=1e-9)


def test_candidates_include_the_wanted_velocity_and_rest_and_respect_the_limit() -> None:
    u = np.array([[8.0, 0.0], [0.0, 0.0]])
    cand = candidate_velocities(u, CFG, 5.0)
    np.testing.assert_allclose(cand[:, 0], [[5.0, 0.0], [0.0, 0.0]])  # the wanted one first (capped)
    np.testing.assert_array_equal(cand[:, -1], 0.0)
    assert np.all(np.hypot(cand[..., 0], cand[..., 1]) <= 5.0 + 1e-9)
    assert np.hypot(*cand[1, 1]) == pytest.approx(CFG.min_speed)  # a parked relay may step aside


def _meet_head_on(with_avoidance: bool) -> tuple[int, np.ndarray]:
    """A task robot driving north on a lane and a relay driving south down the same lane to a
    point behind it, in the MuJoCo world for 14 s; (contact samples, final positions `(2, 2)`)."""
    world = build_world(1, 1, SceneConfig())
    lane_x = -94.5  # a north-south lane
    start = np.array([[lane_x, -150.0], [lane_x, -110.0]])
    world.set_poses(start, np.array([np.pi / 2, -np.pi / 2]))
    drive, dt, speed, look = DriveConfig(), 0.1, 4.0, 5.0
    goal = np.array([[lane_x, -170.0]])
    cfg = AvoidConfig(enabled=with_avoidance)
    due, contacts = 0.0, 0
    for _ in range(140):
        xy, yaw, v = world.state()
        heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
        due += speed * dt
        carrot = np.array([[lane_x, start[0, 1] + due + look]])
        go = track(xy[:1], yaw[:1], v[:1], carrot, drive, dt, speed_ref=np.full(1, speed), standoff=np.full(1, look))
        d = goal - xy[1:]
        want = d * min(0.6, 5.0 / max(float(np.hypot(*d[0])), 1e-9))
        u = avoid(xy[1:], want, v[1:, None] * heading[1:], xy[:1], v[:1, None] * heading[:1], 5.0, cfg)
        rel = track_velocity(yaw[1:], v[1:], u, drive, dt)
        world.set_wheel_speeds(np.vstack([go.wheel, rel.wheel]))
        world.step(int(round(dt / world.model.opt.timestep)))
        contacts += world.collisions()[0] > 0
    return contacts, world.xy()


@pytest.mark.parametrize("with_avoidance", [True, False])
def test_a_relay_and_a_task_robot_meeting_on_a_lane_pass_each_other(with_avoidance: bool) -> None:
    contacts, end = _meet_head_on(with_avoidance)
    if with_avoidance:
        assert contacts == 0
        assert end[0, 1] > -110.0 and end[1, 1] < -160.0  # both got past
    else:
        assert contacts > 0  # straight at each other, they collide


def test_a_relay_heading_into_a_touching_one_is_found_in_any_order() -> None:
    xy = np.array([[0.0, 0.0], [1.5, 0.0], [30.0, 0.0], [31.0, 1.8]])
    yaw = np.array([0.0, np.pi / 2, 0.0, np.pi])  # 0 faces 1; 1 drives past 0 sideways; 2 far; 3 faces 2 but not within 2 m
    into = heading_into(xy, yaw, np.full(4, 3.0))
    np.testing.assert_array_equal(into, [True, False, False, False])
    np.testing.assert_array_equal(heading_into(xy, yaw, np.array([-1.0, 3.0, 3.0, 3.0])), [False] * 4)  # reversing
    back = yaw + np.array([np.pi, 0.0, 0.0, 0.0])  # 0 faces away from 1 and reverses into it
    np.testing.assert_array_equal(heading_into(xy, back, np.array([-1.0, 3.0, 3.0, 3.0])), [True, False, False, False])
    np.testing.assert_array_equal(heading_into(xy, back, np.array([0.0, 3.0, 3.0, 3.0])), [False] * 4)  # standing
    perm = [3, 1, 0, 2]
    np.testing.assert_array_equal(heading_into(xy[perm] + 100.0, yaw[perm], np.full(4, 3.0)), into[perm])
    assert not heading_into(xy[:1], yaw[:1], np.ones(1)).any()


def _converge(brake_into: bool) -> int:
    """Two relays 6 m apart side by side, both steered at one point 30 m ahead (as the filter pulls two
    relays that bridge the same links) in the MuJoCo world for 12 s; contact samples."""
    from controllers.drive import brake

    world = build_world(0, 2, SceneConfig())
    world.set_poses(np.array([[-150.0, -103.0], [-150.0, -97.0]]), np.zeros(2))
    drive, dt, goal, contacts = DriveConfig(), 0.1, np.array([-120.0, -100.0]), 0
    for _ in range(120):
        xy, yaw, v = world.state()
        cmd = track_velocity(yaw, v, (goal - xy) * 0.3, drive, dt)
        if brake_into:
            into = heading_into(xy, yaw, cmd.v)
            speed = np.where(into, brake(v, drive, dt).v, cmd.v)
            cmd = DriveCommand(speed, cmd.omega, unicycle_to_wheels(speed, cmd.omega, drive))
        world.set_wheel_speeds(cmd.wheel)
        world.step(int(round(dt / world.model.opt.timestep)))
        contacts += world.collisions()[0] > 0
    return contacts


def test_relays_pulled_onto_one_spot_stop_short_of_each_other_instead_of_pressing_together() -> None:
    assert _converge(brake_into=False) > 0
    assert _converge(brake_into=True) == 0


def test_a_relay_at_speed_brakes_for_a_robot_within_its_stopping_gap() -> None:
    """A relay at 3.5 m/s with a waiting task robot 4 m ahead: beyond the 2 m touching gap, inside
    2 m + 3.5² / (2 · 1.6); a relay following another at its speed closes on nothing."""
    relay, yaw = np.array([[0.0, 0.0], [30.0, 0.0], [33.0, 0.0]]), np.zeros(3)
    task = np.array([[4.0, 0.3]])
    speed = np.array([3.5, 4.0, 4.0])  # relay 1 follows relay 2 at its speed, 3 m behind
    kw = dict(speed=speed, others_xy=task, others_vel=np.zeros((1, 2)))
    np.testing.assert_array_equal(heading_into(relay, yaw, speed, decel=1.6, **kw), [True, False, False])
    np.testing.assert_array_equal(heading_into(relay, yaw, speed, decel=0.0, **kw), [False, False, False])
    slow = dict(kw, speed=np.array([1.0, 4.0, 4.0]))  # 1 m/s: a 2.3 m gap, the robot 4 m off
    np.testing.assert_array_equal(heading_into(relay, yaw, speed, decel=1.6, **slow), [False, False, False])
    coming = dict(kw, others_vel=np.array([[-4.0, 0.0]]))  # the task robot drives at it: 7.5 m/s closing
    far = dict(coming, others_xy=np.array([[15.0, 0.3]]))
    np.testing.assert_array_equal(heading_into(relay, yaw, speed, decel=1.6, **far), [True, False, False])


def test_the_compiled_stopping_gap_check_is_the_numpy_one(monkeypatch: pytest.MonkeyPatch) -> None:
    from conftest import twins_agree

    def draw(rng: np.random.Generator) -> tuple[tuple, dict]:
        m, k = int(rng.integers(1, 6)), int(rng.integers(0, 4))
        args = (rng.uniform(0, 15, (m, 2)), rng.uniform(-np.pi, np.pi, m), rng.normal(1, 2, m))  # reversing too
        return args, dict(speed=rng.uniform(0, 5, m), others_xy=rng.uniform(0, 15, (k, 2)),
                          others_vel=rng.normal(0, 3, (k, 2)), decel=float(rng.choice([0.0, 1.6])))

    assert set(np.concatenate(twins_agree(monkeypatch, heading_into, draw, seed=6)).tolist()) == {True, False}
