"""Traffic rules among task robots (`controllers.traffic`): headway on a lane, giving way at crossings."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.drive import DriveConfig, brake, cap_speed, track
from controllers.traffic import crossing_scale, headway_scale, passing_offset
from sim.world.scene import SceneConfig, build_world

NORTH, WEST, SOUTH = np.array([0.0, 1.0]), np.array([-1.0, 0.0]), np.array([0.0, -1.0])


def test_the_robot_that_reaches_a_crossing_later_gives_way_whatever_its_index() -> None:
    for order in ((0, 1), (1, 0)):
        xy = np.array([[0.0, -4.0], [7.0, 0.0]])[list(order)]  # robot N reaches (0, 0) in 1 s, W in 1.75 s
        heading = np.array([NORTH, WEST])[list(order)]
        cap = crossing_scale(xy, heading, np.full(2, 4.0))
        late = order.index(1)
        assert cap[1 - late] == 1.0 and cap[late] < 1.0
    # the one giving way stops short of the crossing, and may drive up to it from far enough
    near = crossing_scale(np.array([[0.0, -1.0], [3.0, 0.0]]), np.array([NORTH, WEST]), np.full(2, 4.0))
    assert near[1] == 0.0
    far = crossing_scale(np.array([[0.0, -1.0], [14.0, 0.0]]), np.array([NORTH, WEST]), np.full(2, 4.0))
    assert far[1] == 1.0


def test_a_robot_in_the_crossing_keeps_the_right_of_way_even_standing() -> None:
    xy, heading = np.array([[0.0, 0.5], [5.0, 0.0]]), np.array([NORTH, WEST])
    cap = crossing_scale(xy, heading, np.array([0.0, 4.0]))  # robot 0 stands in the crossing (waiting)
    assert cap[0] == 1.0 and cap[1] < 0.5
    # standing short of it, it lets the other pass first
    cap = crossing_scale(np.array([[0.0, -4.0], [8.0, 0.0]]), heading, np.array([0.0, 4.0]))
    assert cap[1] == 1.0 and cap[0] < 1.0


def test_opposite_lanes_parallel_paths_and_a_passed_crossing_are_no_conflict() -> None:
    lanes = crossing_scale(np.array([[0.0, 0.0], [6.0, 20.0]]), np.array([NORTH, SOUTH]), np.full(2, 4.0))
    passed = crossing_scale(np.array([[0.0, 4.0], [3.0, 0.0]]), np.array([NORTH, WEST]), np.full(2, 4.0))
    np.testing.assert_array_equal(lanes, [1.0, 1.0])
    np.testing.assert_array_equal(passed, [1.0, 1.0])
    assert crossing_scale(np.zeros((1, 2)), NORTH[None], np.ones(1)).tolist() == [1.0]


def test_the_robot_behind_on_a_lane_keeps_its_headway() -> None:
    task, heading = np.array([[0.0, 0.0], [0.0, 6.0], [0.0, 30.0]]), np.array([NORTH, NORTH, NORTH])
    np.testing.assert_allclose(headway_scale(task, heading), [0.5, 1.0, 1.0])  # 6 m behind: half speed
    np.testing.assert_allclose(headway_scale(task[[2, 0, 1]], heading), [1.0, 0.5, 1.0])  # any order


def test_two_robots_facing_each_other_do_not_both_wait_and_the_lower_index_goes_first() -> None:
    # 3 m apart, each within 30° of the other's heading: each would keep its headway to the other
    task, heading = np.array([[0.0, 0.0], [0.5, 3.0]]), np.array([NORTH, SOUTH])
    np.testing.assert_allclose(headway_scale(task, heading), [1.0, 0.0])
    np.testing.assert_allclose(headway_scale(task[::-1], heading[::-1]), [1.0, 0.0])  # by index, not by place
    # a queue on a lane is unchanged: the robot behind waits whatever its index
    np.testing.assert_allclose(headway_scale(np.array([[0.0, 5.0], [0.0, 0.0]]), np.array([NORTH, NORTH])), [1.0, 0.25])


def _corner_face_off(steps: int = 100) -> tuple[int, np.ndarray]:
    """Robot 0 heading west and robot 1 heading north-east 3.7 m from it at a corner, each ahead of
    the other (as traced on a 10-robot street patrol, where both then stood still for 120 s), driven
    with the patrol's carrot law and both traffic caps for 10 s; (contact samples, metres each drove)."""
    world = build_world(2, 0, SceneConfig())
    corner = np.array([-94.5, -94.5])
    path = np.array([[-1.0, 0.0], [np.cos(np.radians(43.0)), np.sin(np.radians(43.0))]])
    start = corner + np.array([[1.6, 1.9], [-1.7, 0.0]])
    world.set_poses(start, np.arctan2(path[:, 1], path[:, 0]))
    drive, dt, speed, look = DriveConfig(), 0.1, 4.0, 5.0
    due, contacts = np.zeros(2), 0
    for _ in range(steps):
        xy, yaw, v = world.state()
        unit = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
        scale = np.minimum(headway_scale(xy, unit), crossing_scale(xy, unit, v))
        due += scale * speed * dt
        cmd = track(xy, yaw, v, start + (due + look)[:, None] * path, drive, dt, speed_ref=scale * speed,
                    standoff=np.full(2, look))
        world.set_wheel_speeds(cmd.wheel)
        world.step(int(round(dt / world.model.opt.timestep)))
        contacts += world.collisions()[0] > 0
    return contacts, due


def test_robots_facing_each_other_at_a_corner_both_drive_on_without_touching() -> None:
    contacts, driven = _corner_face_off()
    assert contacts == 0
    assert driven.min() > 15.0  # both went on (each waiting for the other, neither moved)


def _drive_to_crossing(give_way: bool) -> tuple[int, np.ndarray]:
    """Two task robots on straight perpendicular lanes, due at the same crossing at the same time,
    driven by the patrol's carrot law for 16 s; (contact samples, final positions `(2, 2)`)."""
    world = build_world(2, 0, SceneConfig())
    cross = np.array([-94.5, -94.5])  # an intersection of two streets' lanes
    path = np.array([NORTH, WEST])
    start = cross - 30.0 * path
    world.set_poses(start, np.arctan2(path[:, 1], path[:, 0]))
    drive, dt, speed, look = DriveConfig(), 0.1, 4.0, 5.0
    due = np.zeros(2)  # m along each lane
    contacts = 0
    for _ in range(160):
        xy, yaw, v = world.state()
        scale = crossing_scale(xy, np.stack([np.cos(yaw), np.sin(yaw)], axis=1), v) if give_way else np.ones(2)
        due += scale * speed * dt
        carrot = start + (due + look)[:, None] * path
        cmd = track(xy, yaw, v, carrot, drive, dt, speed_ref=scale * speed, standoff=np.full(2, look))
        world.set_wheel_speeds(cmd.wheel)
        world.step(int(round(dt / world.model.opt.timestep)))
        contacts += world.collisions()[0] > 0
    return contacts, world.xy()


@pytest.mark.parametrize("give_way", [True, False])
def test_task_robots_due_at_one_crossing_pass_one_after_the_other(give_way: bool) -> None:
    contacts, end = _drive_to_crossing(give_way)
    if give_way:
        cross = np.array([-94.5, -94.5])
        assert contacts == 0
        assert end[0, 1] > cross[1] + 5.0 and end[1, 0] < cross[0] - 5.0  # both went through
    else:
        assert contacts > 0  # without the rule they meet in the crossing


def _behind_its_carrot_at_a_crossing(capped: bool) -> tuple[int, float]:
    """Robot 0 stands 6 m short of a crossing, behind its timetable (its carrot 14 m ahead, where
    the drive law closes the gap to 5 m at any reference speed); robot 1 starts 4 m short of it on
    the crossing lane, so it arrives first and robot 0 gives way (`crossing_scale`). The patrol's carrot law for 8 s,
    with or without the traffic cap on the commanded speed (`cap_speed`); (contact samples, robot
    0's least distance short of the crossing while robot 1 had not passed it)."""
    world = build_world(2, 0, SceneConfig())
    cross = np.array([-94.5, -94.5])
    path = np.array([NORTH, WEST])
    start = cross - np.array([[6.0], [4.0]]) * path
    world.set_poses(start, np.arctan2(path[:, 1], path[:, 0]))
    drive, dt, speed, look = DriveConfig(), 0.1, 4.0, 5.0
    due = np.array([14.0 - look, 0.0])  # m along each lane to the reference point
    contacts, closest = 0, np.inf
    for _ in range(80):
        xy, yaw, v = world.state()
        scale = crossing_scale(xy, np.stack([np.cos(yaw), np.sin(yaw)], axis=1), v)
        due += scale * speed * dt
        carrot = start + (due + look)[:, None] * path
        cmd = track(xy, yaw, v, carrot, drive, dt, speed_ref=scale * speed, standoff=np.full(2, look))
        if capped:
            cmd = cap_speed(cmd, v, np.where(scale < 1.0, scale * drive.max_speed, np.inf), drive, dt)
        world.set_wheel_speeds(cmd.wheel)
        world.step(int(round(dt / world.model.opt.timestep)))
        contacts += world.collisions()[0] > 0
        xy = world.xy()
        if (xy[1] - cross) @ path[1] < 1.0:  # robot 1 still short of the crossing or in it
            closest = min(closest, float((cross - xy[0]) @ path[0]))
    return contacts, closest


@pytest.mark.parametrize("capped", [True, False])
def test_a_robot_behind_its_carrot_stops_short_of_a_crossing_it_gives_way_at(capped: bool) -> None:
    contacts, closest = _behind_its_carrot_at_a_crossing(capped)
    if capped:
        assert contacts == 0 and closest > 2.5  # held where the rule stops it (3 m short)
    else:
        assert closest < 1.5  # crept on to its carrot's standoff, into the other's path


def test_a_speed_cap_brakes_no_harder_than_the_drive_allows() -> None:
    drive, dt = DriveConfig(), 0.1
    v_meas = np.array([4.0, 4.0, 1.0, 0.1])
    cmd = track(np.zeros((4, 2)), np.zeros(4), v_meas, np.array([[30.0, 0.0]] * 4), drive, dt)
    out = cap_speed(cmd, v_meas, np.array([np.inf, 0.0, 0.5, 0.0]), drive, dt)
    step = drive.max_accel * dt
    np.testing.assert_allclose(out.v, [cmd.v[0], 4.0 - step, 1.0 - step, 0.0])
    np.testing.assert_array_equal(out.omega, cmd.omega)
    assert cap_speed(cmd, v_meas, np.full(4, np.inf), drive, dt) is cmd


def test_a_stopped_robot_in_the_lane_is_passed_on_the_side_away_from_it_and_any_order() -> None:
    heading = np.array([NORTH, NORTH, NORTH])
    task = np.array([[0.0, 0.0], [20.0, 0.0], [40.0, 0.0]])
    lane_xy = task.copy()
    obstacles = np.array([[0.8, 8.0], [19.0, 6.0], [40.0, 30.0]])  # right of lane 0, left of lane 1, far for 2
    off, cap = passing_offset(task, lane_xy, heading, obstacles)
    np.testing.assert_allclose(off, [-0.8 + 2.5, 1.0 - 2.5, 0.0])  # left (west) positive
    np.testing.assert_array_equal(cap, [1.0, 1.0, 1.0])
    perm = [2, 0, 1]
    off_p, _ = passing_offset(task[perm], lane_xy[perm], heading[perm], obstacles[::-1])
    np.testing.assert_allclose(off_p, off[perm])
    # translation changes nothing; an obstacle passed by more than behind_m, or off the lane, is ignored
    np.testing.assert_allclose(passing_offset(task + 500.0, lane_xy + 500.0, heading, obstacles + 500.0)[0], off)
    assert passing_offset(task[:1], lane_xy[:1], heading[:1], np.array([[0.0, -3.0], [2.6, 5.0]]))[0][0] == 0.0
    # where the lane leaves no room to pass, the robot stops short instead
    off, cap = passing_offset(task[:1], lane_xy[:1], heading[:1], np.array([[0.0, 5.0]]), max_offset_m=1.0)
    assert off[0] == 1.0 and cap[0] == pytest.approx(0.4)


def _pass_stopped_robot(steer: bool) -> tuple[int, np.ndarray]:
    """A task robot driving north on a lane at 4 m/s towards a robot braked in it, 40 m ahead, for
    20 s with the patrol's carrot law; (contact samples, the task robot's final position)."""
    world = build_world(1, 1, SceneConfig())
    lane_x, y0 = -100.5, -60.0  # a north-bound lane of the avenue x = -97.5
    world.set_poses(np.array([[lane_x, y0], [lane_x + 0.3, y0 + 40.0]]), np.array([np.pi / 2, np.pi / 2]))
    drive, dt, speed, look = DriveConfig(), 0.1, 4.0, 5.0
    due, contacts = 0.0, 0
    for _ in range(200):
        xy, yaw, v = world.state()
        ref = np.array([[lane_x, y0 + due]])
        off, cap = passing_offset(xy[:1], ref, NORTH[None], xy[1:]) if steer else (np.zeros(1), np.ones(1))
        due += cap[0] * speed * dt
        carrot = ref + np.array([[off[0] * -1.0, look]])  # left of north is west
        cmd = track(xy[:1], yaw[:1], v[:1], carrot, drive, dt, speed_ref=cap * speed, standoff=np.full(1, look))
        world.set_wheel_speeds(np.vstack([cmd.wheel, brake(v[1:], drive, dt).wheel]))
        world.step(int(round(dt / world.model.opt.timestep)))
        contacts += world.collisions()[0] > 0
    return contacts, world.xy()[0]


@pytest.mark.parametrize("steer", [True, False])
def test_a_task_robot_goes_round_a_failed_relay_in_its_lane_instead_of_pressing_into_it(steer: bool) -> None:
    contacts, end = _pass_stopped_robot(steer)
    if steer:
        assert contacts == 0
        assert end[1] > -60.0 + 60.0 and abs(end[0] - -100.5) < 1.0  # past it, and back on its lane
    else:
        assert contacts > 0


def test_a_task_robot_slows_for_a_relay_standing_in_its_lane_and_not_for_one_leaving_it() -> None:
    """A task robot at 4 m/s with a relay 4 m ahead: standing (turning in place), the robot may
    close at 1 m/s per metre beyond 1.5 m; the same relay driving on ahead at 4 m/s or off to the
    side, or behind the robot, asks nothing."""
    from controllers.traffic import relay_gap_scale

    task, route = np.array([[0.0, 0.0]]), np.array([[4.0, 0.0]])
    ahead = np.array([[4.0, 0.0]])
    assert relay_gap_scale(task, route, ahead, np.zeros((1, 2)))[0] == pytest.approx((4.0 - 1.5) / 4.0)
    assert relay_gap_scale(task, route, ahead, np.array([[4.0, 0.0]]))[0] == 1.0
    assert relay_gap_scale(task, route, np.array([[-4.0, 0.0]]), np.zeros((1, 2)))[0] == 1.0
    assert relay_gap_scale(task, route, np.array([[0.0, 4.0]]), np.zeros((1, 2)))[0] == 1.0
    assert relay_gap_scale(task, route, np.array([[1.0, 0.0]]), np.zeros((1, 2)))[0] == 0.0
    assert relay_gap_scale(task, route, np.zeros((0, 2)), np.zeros((0, 2)))[0] == 1.0


def test_a_task_robot_facing_a_relay_slows_for_it_where_its_route_bends_away() -> None:
    """The route leads north at 4 m/s while the robot still faces east, at a relay standing 4 m
    ahead (it turns for its carrot as it drives): the cap along the heading holds; facing north
    too, nothing closes."""
    from controllers.traffic import relay_gap_scale

    task, route, relay, still = np.array([[0.0, 0.0]]), np.array([[0.0, 4.0]]), np.array([[4.0, 0.0]]), np.zeros((1, 2))
    assert relay_gap_scale(task, route, relay, still)[0] == 1.0  # the route alone sees nothing
    east, north = np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]])
    assert relay_gap_scale(task, route, relay, still, heading=east)[0] == pytest.approx((4.0 - 1.5) / 4.0)
    assert relay_gap_scale(task, route, relay, still, heading=north)[0] == 1.0


def test_the_compiled_relay_gap_is_the_numpy_arithmetic_to_the_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    from conftest import twins_agree

    from controllers.traffic import relay_gap_scale

    def draw(rng: np.random.Generator) -> tuple[tuple, dict]:
        n, m = int(rng.integers(1, 6)), int(rng.integers(0, 6))
        args = (rng.uniform(0, 12, (n, 2)), rng.normal(0, 4, (n, 2)), rng.uniform(0, 12, (m, 2)), rng.normal(0, 2, (m, 2)))
        yaw = rng.uniform(-np.pi, np.pi, n)
        return args, {"heading": np.stack([np.cos(yaw), np.sin(yaw)], axis=1)} if rng.random() < 0.5 else {}

    caps = np.concatenate(twins_agree(monkeypatch, relay_gap_scale, draw, seed=9, trials=200))
    assert (caps < 1.0).any() and (caps == 1.0).any()
