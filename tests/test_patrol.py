"""Patrol: routes, relay assignment, the high-level controller, and `python -m sim.patrol` end to end.

Properties, not snapshots: the default Fig. 8 route needs relays but never more than five
(MST seed count); routes stay on streets; the Hungarian assignment is optimal
and its paths do not cross; a failed relay is never planned for; a headless expert patrol
stays connected (λ2 > 5e-4 at every planning tick); same seed, same trajectory; bad input
exits 2 with one line on stderr.
"""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from controllers.assignment import assign_relays, bottleneck_assignment, crossing_pairs, total_travel, travel_cost
from controllers.motion import MotionConfig
from controllers.high_level import HighLevelConfig, HighLevelController, separate, spare_posts, weak_link_posts
from controllers.robust import removal_lambda2
from sim import patrol
from sim.radio import CONNECTED_TOL, ChannelModel, algebraic_connectivity
from sim.world.routes import (CORNER_RADIUS, CROSSING_CLEAR_M, GRID, KEEP_CLEAR_M, LANE, RING, default_routes,
                              due_positions, mst_relay_counts_along, off_street, seeded_routes)
from sim.world.scene import DRIVABLE_BOX

REPO = Path(__file__).resolve().parents[1]


# ---- routes -------------------------------------------------------------------------------

def test_default_route_needs_relays_but_at_most_five() -> None:
    """Along one full period of the patrol, the MST seed needs 1..5 relays at 21 dBm."""
    routes = default_routes(5)
    period = routes.length[0] / 5 / routes.speed[0]  # the team's geometry repeats after this
    counts = mst_relay_counts_along(routes, ChannelModel(21.0), duration=period, dt=0.25)
    assert counts.min() >= 1, "neighbours in direct range: the scenario would need no relays"
    assert counts.max() <= 5


def test_default_route_is_on_the_ring_road() -> None:
    routes = default_routes(5)
    for t in np.linspace(0.0, routes.length[0] / routes.speed[0], 97):
        xy, _ = due_positions(routes, t)
        off_ring = np.min(np.abs(np.abs(xy) - RING), axis=1)  # distance to the nearer ring side
        assert np.all(off_ring <= 4.0)
        assert np.all(np.abs(xy) <= DRIVABLE_BOX[1])


def test_seeded_routes_are_deterministic_and_on_streets() -> None:
    a, b, c = seeded_routes(6, 3), seeded_routes(6, 3), seeded_routes(6, 4)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.phase, b.phase)
    assert not np.array_equal(a.phase, c.phase)
    grid = np.asarray(GRID)
    for t in np.linspace(0.0, 600.0, 61):
        xy, _ = due_positions(a, t)
        to_line = np.min(np.abs(xy[:, :, None] - grid[None, None, :]), axis=2)  # (N, 2) per axis
        assert np.all(to_line.min(axis=1) <= 10.0)  # on some street (half-width 10 m)


def test_no_task_robot_starts_on_top_of_another() -> None:
    """Route seed 4027 drew two of 12 robots onto one spot of one lane (0.08 m apart: they locked
    together and the team never moved); such a robot's phase is drawn again, from its own stream,
    so that every other robot's route stays as drawn."""
    from sim.world.routes import MIN_START_M

    for seed in range(4000, 4100):
        xy, _ = due_positions(seeded_routes(12, seed), 0.0)
        gap = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1)) + np.eye(12) * 1e9
        assert gap.min() >= MIN_START_M, seed
    fixed = seeded_routes(12, 4027)
    rng = np.random.default_rng(4027)  # the draw as made before the check: robot 9's phase alone moved
    drawn = []
    for _ in range(12):
        rng.choice(GRID, size=2, replace=False), rng.choice(GRID, size=2, replace=False), rng.integers(0, 2)
        drawn.append(rng.uniform(0.0, 1.0))
    moved = np.flatnonzero(~np.isclose(fixed.phase / fixed.length, drawn))
    np.testing.assert_array_equal(moved, [9])


def test_off_street_keeps_points_out_of_the_lanes_and_the_turns() -> None:
    rng = np.random.default_rng(7)
    xy = rng.uniform(-205.0, 205.0, (4000, 2))
    out = off_street(xy)
    gap = np.abs(out[:, :, None] - np.array(GRID)).min(axis=2)  # (K, 2) to the nearest centreline per axis
    assert np.all(gap >= KEEP_CLEAR_M - 1e-9)
    turning = np.all(gap < LANE + CORNER_RADIUS, axis=1)
    assert np.all(gap[turning] >= CROSSING_CLEAR_M - 1e-9)  # near a crossing: clear of both streets
    on_ring = np.abs(np.abs(xy) - RING) < KEEP_CLEAR_M  # (K, 2) in the ring road's lanes
    assert np.all(np.abs(out[on_ring]) <= RING - KEEP_CLEAR_M + 1e-9)  # off them onto the district's side
    far = np.all(np.abs(xy[:, :, None] - np.array(GRID)).min(axis=2) >= CROSSING_CLEAR_M, axis=1)
    np.testing.assert_array_equal(out[far], xy[far])  # already clear: not moved
    assert np.abs(out - xy).max() <= (205.0 - RING) + CROSSING_CLEAR_M + 1e-9
    np.testing.assert_allclose(off_street(np.array([[1.0, -3.0], [190.0, 50.0], [40.0, 2.0]])),
                               [[10.0, -10.0], [189.0, 50.0], [40.0, 6.0]])


def test_routes_are_reordering_invariant() -> None:
    """The MST relay count is a property of the team, not of the robot order."""
    routes = seeded_routes(6, 11)
    ch = ChannelModel(21.0)
    from sim.world.routes import mst_relay_count

    for t in (0.0, 50.0, 123.0):
        xy, _ = due_positions(routes, t)
        assert mst_relay_count(xy, ch) == mst_relay_count(xy[::-1], ch)


# ---- assignment ---------------------------------------------------------------------------

def test_assignment_is_optimal_and_uncrossed() -> None:
    rng = np.random.default_rng(0)
    for _ in range(30):
        relay = rng.uniform(-100, 100, (5, 2))
        target = rng.uniform(-100, 100, (4, 2))
        got = assign_relays(relay, np.ones(5, bool), target)
        best = min(total_travel(relay, target, np.array(p)) for p in itertools.permutations(range(5), 4))
        assert total_travel(relay, target, got) == pytest.approx(best)
        assert crossing_pairs(relay, target, got) == 0


def test_squared_assignment_is_optimal_and_shares_the_move() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        relay = rng.uniform(-100, 100, (5, 2))
        target = rng.uniform(-100, 100, (4, 2))
        got = assign_relays(relay, np.ones(5, bool), target, "squared")

        def sq(p: np.ndarray) -> float:
            return float(np.sum((relay[p] - target) ** 2))

        assert sq(got) == pytest.approx(min(sq(np.array(p)) for p in itertools.permutations(range(5), 4)))
    # A chain (0, 0) - (50, 0) - (100, 0) that the plan extends to (150, 0) while the relay at
    # (-30, 40) is no longer needed: least total travel sends that relay the whole way (184 m),
    # least squared travel shifts every relay one post (50 m each).
    relay = np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0], [-30.0, 40.0]])
    target = np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0], [150.0, 0.0]])

    def longest(p: np.ndarray) -> float:
        return float(np.max(np.hypot(*(relay[p] - target).T)))

    assert longest(assign_relays(relay, np.ones(4, bool), target)) == pytest.approx(np.hypot(180, 40))
    assert longest(assign_relays(relay, np.ones(4, bool), target, "squared")) == pytest.approx(50.0)
    with pytest.raises(ValueError, match="assignment rule"):
        assign_relays(relay, np.ones(4, bool), target, "nearest")  # type: ignore[arg-type]


def test_bottleneck_assignment_has_the_least_longest_move_then_the_least_total() -> None:
    """Against every assignment of 4 relays to 5 posts: the longest move is the least there is, and
    of the assignments with that longest move the total is the least."""
    rng = np.random.default_rng(2)
    for _ in range(30):
        relay = rng.uniform(-100, 100, (4, 2))
        post = rng.uniform(-100, 100, (5, 2))
        cost = travel_cost(relay, post)
        got = bottleneck_assignment(cost)
        every = [np.array(p) for p in itertools.permutations(range(5), 4)]
        worst = min(cost[np.arange(4), p].max() for p in every)
        assert cost[np.arange(4), got].max() == pytest.approx(worst) and len(set(got.tolist())) == 4
        least = min(cost[np.arange(4), p].sum() for p in every if cost[np.arange(4), p].max() <= worst + 1e-9)
        assert cost[np.arange(4), got].sum() == pytest.approx(least)


def test_failed_relays_are_never_assigned() -> None:
    relay = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    target = np.array([[0.5, 0.0], [19.0, 0.0]])
    got = assign_relays(relay, np.array([False, True, True]), target)
    assert 0 not in got and sorted(got.tolist()) == [1, 2]
    with pytest.raises(ValueError):
        assign_relays(relay, np.array([False, False, True]), target)


# ---- high-level controller ----------------------------------------------------------------

class _Scripted:
    """Planner stand-in for unit tests: returns scripted relay positions, honours max_relays."""

    def __init__(self, plans: list[np.ndarray], needed: int | None = None) -> None:
        self.plans, self.needed, self.calls = plans, needed, []

    def plan_detailed(self, task_xy, power_dbm=21.0, max_relays=None):
        self.calls.append(max_relays)
        xy = self.plans[min(len(self.calls) - 1, len(self.plans) - 1)]
        need = len(xy) if self.needed is None else self.needed
        return SimpleNamespace(relay_xy=xy[:max_relays], relays_needed=need, input_image=None, output_image=None, image_extent=None)


def test_failure_caps_the_plan_and_records_the_shortfall() -> None:
    plan = np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]])
    planner = _Scripted([plan])
    hl = HighLevelController(planner, 3, HighLevelConfig())
    tasks = np.array([[-50.0, 0.0], [150.0, 0.0]])
    first, start = hl.start(tasks)
    np.testing.assert_allclose(start, plan)
    assert first.relay_active.all() and planner.calls == [3]
    hl.fail(1)
    res = hl.tick(0.5, tasks, start)
    assert planner.calls[-1] == 2  # planned with the relays that remain
    assert 1 not in res.target_relay and len(res.target_xy) == 2
    assert res.relays_needed == 3
    assert any("needs 3 relays, 2 available" in e for e in res.events)


def test_a_stalled_tick_shifts_the_chain_instead_of_sending_one_relay_across() -> None:
    before = np.array([[-30.0, 40.0], [0.0, 0.0], [50.0, 0.0], [100.0, 0.0]])
    after = np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0], [150.0, 0.0]])
    tasks = np.array([[-40.0, 0.0], [190.0, 0.0]])
    moved = {}
    for stalled in (False, True):
        cfg = HighLevelConfig(power_dbm=21.0, keep_ratio=0.0, certify_floor=0.0)
        hl = HighLevelController(_Scripted([before, after]), 4, cfg)
        _, start = hl.start(tasks)
        res = hl.tick(0.5, tasks, start, stalled=stalled)
        moved[stalled] = np.hypot(*(start[res.target_relay] - res.target_xy).T).max()
    assert moved[False] == pytest.approx(np.hypot(180, 40))  # least total travel: one relay goes the whole way
    assert moved[True] == pytest.approx(50.0)  # while the team waits: every relay shifts one post
    with pytest.raises(ValueError, match="stalled_assignment 'nearest'"):
        HighLevelController(_Scripted([before]), 4, HighLevelConfig(stalled_assignment="nearest"))  # type: ignore[arg-type]


def test_weak_link_posts_go_to_the_longest_link_first() -> None:
    ch = ChannelModel(21.0)  # d_c 203 m
    team = np.array([[0.0, 0.0], [100.0, 0.0], [290.0, 0.0]])
    posts = weak_link_posts(team, 2, ch)
    np.testing.assert_allclose(posts[0], [195.0, 0.0])  # the 190 m link, near the cutoff
    lam = [algebraic_connectivity(np.vstack([team, posts[:k]]), ch) for k in range(3)]
    assert lam[0] < lam[1] < lam[2]


def _one_relay_bridge(reinforce: bool, after_s: float) -> tuple:
    """Two task robots 390 m apart at 21 dBm held by one relay between them, whose next post is 40 m
    off, and a spare away from its post by the first task robot: (tasks, controller, start, cfg)."""
    tasks = np.array([[0.0, 0.0], [390.0, 0.0]])
    plans = [np.array([[195.0, 0.0]]), np.array([[195.0, 40.0]])]
    cfg = HighLevelConfig(power_dbm=21.0, keep_ratio=0.0, certify_floor=0.0, plan_margin_db=0.0, reinforce=reinforce,
                          reinforce_after_s=after_s, robust=False)
    hl = HighLevelController(_Scripted(plans), 2, cfg)
    first, start = hl.start(tasks)
    start[int(first.spare_relay[0])] = [-20.0, 60.0]
    return tasks, hl, start, cfg


@pytest.mark.parametrize("reinforce", [True, False])
def test_spares_reinforce_the_team_while_a_relay_it_cannot_lose_is_on_its_way(reinforce: bool) -> None:
    """The bridge of `_one_relay_bridge`: once its relay is found stuck on its way, the spare goes to
    the weakest link of the team as it stands (where it lets the relay leave), not to its post
    beside the planned relay."""
    tasks, hl, start, cfg = _one_relay_bridge(reinforce, 0.0)
    ch = ChannelModel(21.0)
    assert removal_lambda2(np.vstack([tasks, start]), np.array([2]), ch)[0] < CONNECTED_TOL  # relay 0 holds the team
    res = hl.tick(0.5, tasks, start)
    assert hl.reinforced_ticks == 0  # the first tick has nothing to compare with
    res = hl.tick(1.0, tasks, start)  # the relay did not move toward its post: stuck
    spare = int(res.spare_relay[0])
    if reinforce:
        assert hl.reinforced_ticks == 1 and any("reinforce" in e for e in res.events)
        assert min(np.linalg.norm(hl.goal_xy[spare] - m) for m in ([97.5, 0.0], [292.5, 0.0])) < 1e-9
        np.testing.assert_allclose(res.spare_xy[0], hl.goal_xy[spare])
    else:
        assert hl.reinforced_ticks == 0
        assert np.linalg.norm(hl.goal_xy[spare] - [195.0, 40.0]) == pytest.approx(cfg.shadow_m, abs=0.5)
    # once the relay is at its post nobody is on the way: the spare waits at its post again
    moved = start.copy()
    moved[int(res.target_relay[0])] = [195.0, 40.0]
    hl.tick(1.5, tasks, moved)
    assert hl.reinforced_ticks == int(reinforce)
    assert np.linalg.norm(hl.goal_xy[spare] - [195.0, 40.0]) == pytest.approx(cfg.shadow_m, abs=0.5)


def test_spares_keep_their_posts_while_the_relay_on_its_way_makes_progress() -> None:
    tasks, hl, start, _ = _one_relay_bridge(True, 0.0)
    res = hl.tick(0.5, tasks, start)
    on_way = start.copy()
    on_way[int(res.target_relay[0])] += [0.0, 2.5]  # 5 m/s toward its post
    hl.tick(1.0, tasks, on_way)
    assert hl.reinforced_ticks == 0


def test_spares_reinforce_only_once_the_team_has_waited_long_enough() -> None:
    """The stuck relay of `_one_relay_bridge`, with `reinforce_after_s` 1 s: no reinforcing while the
    task robots drive on or have waited less than 1 s in a row; from then on the spare reinforces,
    also at ticks where the robots move again, until the relay is through."""
    tasks, hl, start, cfg = _one_relay_bridge(True, 1.0)
    spare = int(np.flatnonzero(~np.isin(np.arange(2), hl.tick(0.0, tasks, start).target_relay))[0])
    counts = []
    for k, stalled in enumerate([False, False, True, False, True, True, False, False], start=1):
        hl.tick(0.5 * k, tasks, start, stalled=stalled)  # the relay never moves: stuck from the second tick
        counts.append(hl.reinforced_ticks)
    # waits of 0.5 s, then 0.5 + 0.5 s in a row: reinforcing from the sixth tick on, latched after it
    assert counts == [0, 0, 0, 0, 0, 1, 2, 3]
    moved = start.copy()
    moved[int(hl.tick(4.5, tasks, start).target_relay[0])] = [195.0, 40.0]
    hl.tick(5.0, tasks, moved)  # through: the spare goes back to its post
    assert hl.reinforced_ticks == 4
    assert np.linalg.norm(hl.goal_xy[spare] - [195.0, 40.0]) == pytest.approx(cfg.shadow_m, abs=0.5)


class _Rotating:
    """The expert's plan for a triangle team, turned a third of a turn more at every call: each
    plan is as good as the last (the team is symmetric), but the posts jump by tens of metres."""

    def __init__(self) -> None:
        self.calls = 0

    def plan_detailed(self, task_xy, power_dbm=0.0, max_relays=None):
        from controllers.expert import optimize

        relays = optimize(task_xy, channel=ChannelModel(power_dbm), method="gradient").relay_xy
        c = task_xy.mean(axis=0)
        a = 2 * np.pi / 3 * self.calls
        self.calls += 1
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        return SimpleNamespace(relay_xy=((relays - c) @ rot.T + c)[:max_relays], relays_needed=len(relays),
                               input_image=None, output_image=None, image_extent=None)


@pytest.mark.parametrize("carry", [20, 0])
def test_previous_targets_are_carried_along_instead_of_chasing_jumping_plans(carry: int) -> None:
    """A drifting team whose planner's equally good plans jump: carried targets move a few metres
    per tick; without the carry the raw previous targets fall behind and the posts jump."""
    angles = np.pi / 2 + 2 * np.pi / 3 * np.arange(3)
    tri = 45.0 * np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (3, 2), relays needed at 0 dBm
    hl = HighLevelController(_Rotating(), 4, HighLevelConfig(power_dbm=0.0, plan_margin_db=0.0,
                                                              carry_iters=carry))
    _, relay_xy = hl.start(tri)
    moves = []
    for k in range(1, 9):
        task = tri + np.array([2.0 * k, 0.0])  # 4 m/s for 0.5 s
        before = hl.goal_xy.copy()
        res = hl.tick(0.5 * k, task, relay_xy)
        relay_xy = hl.goal_xy.copy()  # the relays arrive
        moves.append(np.linalg.norm(hl.goal_xy[res.target_relay] - before[res.target_relay], axis=1).max())
        assert algebraic_connectivity(np.vstack([task, res.target_xy]), ChannelModel(0.0)) > CONNECTED_TOL
    if carry:
        assert max(moves) < 6.0, moves
    else:
        assert max(moves) > 20.0, moves  # the behaviour the carry removes


def test_a_relay_the_plan_drops_stays_in_the_network_as_a_spare() -> None:
    """No relay is released out of the team: one the new plan leaves out becomes a spare, still
    active, waiting at a post that backs the new plan (the motion layer lets it leave only while
    the team stays connected)."""
    tasks = np.array([[-150.0, 0.0], [150.0, 0.0], [0.0, 190.0]])  # both plans connect it
    a = np.array([[0.0, 0.0], [100.0, 0.0]])
    b = np.array([[0.0, 0.0], [0.0, 165.0]])  # the second post moves to reach the third task robot
    hl = HighLevelController(_Scripted([a, b, b]), 3, HighLevelConfig(power_dbm=21.0, robust=False))
    _, start = hl.start(tasks)
    res = hl.tick(0.5, tasks, start)
    assert res.relay_active.all() and len(res.spare_relay) == 1
    assert sorted(res.target_relay.tolist() + res.spare_relay.tolist()) == [0, 1, 2]
    np.testing.assert_allclose(hl.goal_xy[res.spare_relay], res.spare_xy)


def test_spares_shadow_the_critical_relay_and_back_the_weakest_link() -> None:
    """A chain task - relay - task with a long second task-task link: the first spare shadows the
    relay (its loss disconnects the team), the second splits the weakest link."""
    ch = ChannelModel(0.0)  # d_c 29.8 m
    tasks = np.array([[-25.0, 0.0], [25.0, 0.0], [25.0, 28.0]])
    relay = np.array([[0.0, 0.0]])
    posts = spare_posts(tasks, relay, 2, ch, radius=4.0)
    assert np.linalg.norm(posts[0] - relay[0]) == pytest.approx(4.0)
    np.testing.assert_allclose(posts[1], [25.0, 14.0], atol=1e-9)  # midpoint of the 28 m link
    team = np.vstack([tasks, relay, posts])
    assert removal_lambda2(team, np.array([3]), ch)[0] > CONNECTED_TOL  # losing the relay is no break now
    assert len(spare_posts(tasks, relay, 0, ch, 4.0)) == 0


def test_a_spare_shadows_the_chain_relay_nearest_it_whatever_the_rounding() -> None:
    """Two task robots 100 m apart joined by a chain of four relays: each relay's loss disconnects
    the team (λ2 0 without any of them), so the one shadowed is the one nearest the spare."""
    ch = ChannelModel(0.0)  # d_c 29.8 m
    tasks = np.array([[0.0, 0.0], [100.0, 0.0]])
    chain = np.array([[20.0, 0.0], [40.0, 0.0], [60.0, 0.0], [80.0, 0.0]])
    for k in range(4):
        spare = chain[k] + np.array([1.0, 9.0])
        post = spare_posts(tasks, chain[::-1], 1, ch, radius=4.0, near_xy=spare[None])[0]
        assert np.linalg.norm(post - chain[k]) == pytest.approx(4.0)


def test_spare_posts_are_never_on_top_of_each_other() -> None:
    pts = separate(np.zeros((5, 2)), np.array([[0.5, 0.0]]), 3.0, iters=200)
    allp = np.vstack([pts, [[0.5, 0.0]]])
    d = np.linalg.norm(allp[:, None] - allp[None], axis=2) + np.eye(6) * 1e9
    assert d.min() >= 3.0 - 1e-6


def test_a_post_too_close_to_a_fixed_point_is_pushed_the_whole_gap_at_once() -> None:
    # the fixed point cannot move, so one nudge must cover the gap (halves would only approach it)
    one = separate(np.array([[1.0, 0.0]]), np.array([[0.0, 0.0]]), 3.0, iters=1)
    np.testing.assert_allclose(one, [[3.0, 0.0]])
    # on top of a fixed point: moved the full spacing along its own direction
    on = separate(np.array([[5.0, 5.0]]), np.array([[5.0, 5.0], [40.0, 0.0]]), 3.0, iters=1)
    assert np.linalg.norm(on[0] - [5.0, 5.0]) == pytest.approx(3.0)


def test_spare_posts_kept_off_the_lanes_while_separated_from_a_target_at_a_corner() -> None:
    corner = off_street(np.array([[92.0, 103.0]]))  # a target cleared to a crossing's corner
    posts = np.repeat(corner, 3, axis=0) + np.array([[0.0, 0.0], [1.0, -2.0], [-0.5, 0.5]])  # on it / in a lane
    out = separate(off_street(posts), corner, 3.0, project=off_street)
    np.testing.assert_allclose(off_street(out), out)  # all off the lanes
    allp = np.vstack([out, corner])
    d = np.linalg.norm(allp[:, None] - allp[None], axis=2) + np.eye(4) * 1e9
    assert d.min() >= 3.0 - 1e-2  # the nudges close the last millimetres geometrically


class _PowerLog:
    """Planner stand-in that records the power it is asked for and needs 3 relays below 20 dBm, 2 above."""

    def __init__(self) -> None:
        self.powers: list[float] = []

    def plan_detailed(self, task_xy, power_dbm=21.0, max_relays=None):
        self.powers.append(power_dbm)
        need = 3 if power_dbm < 20.0 else 2
        xy = np.linspace([0.0, 0.0], [100.0, 0.0], need)
        return SimpleNamespace(relay_xy=xy[:max_relays], relays_needed=need, input_image=None, output_image=None, image_extent=None)


def test_planning_margin_plans_for_a_weaker_radio_and_drops_it_when_short_of_relays() -> None:
    tasks = np.array([[-50.0, 0.0], [150.0, 0.0]])
    planner = _PowerLog()
    res, _ = HighLevelController(planner, 3, HighLevelConfig(power_dbm=21.0, plan_margin_db=2.0)).start(tasks)
    assert planner.powers == [19.0] and len(res.target_xy) == 3
    planner = _PowerLog()  # two relays: the 19 dBm plan needs three, so plan again at 21 dBm
    res, _ = HighLevelController(planner, 2, HighLevelConfig(power_dbm=21.0, plan_margin_db=2.0)).start(tasks)
    assert planner.powers == [19.0, 21.0] and res.relays_needed == 2
    assert HighLevelConfig(power_dbm=-29.0, plan_margin_db=2.0).margin_power_dbm == -30.0  # the radio's floor
    assert HighLevelConfig(power_dbm=21.0, plan_margin_db=0.0).margin_power_dbm == 21.0


@pytest.mark.parametrize("pipelined", [False, True])
def test_planning_margin_is_dropped_when_a_failure_leaves_no_spare(pipelined: bool) -> None:
    """4 relays, the 19 dBm plan needs 3: margin on. Relay 1 fails: the 19 dBm plan would need all
    3 that are left, so from the first plan made after the failure on, plans are made at 21 dBm."""
    tasks = np.array([[-50.0, 0.0], [150.0, 0.0]])
    planner = _PowerLog()
    hl = HighLevelController(planner, 4, HighLevelConfig(power_dbm=21.0, plan_margin_db=2.0, pipelined=pipelined))
    try:
        _, start = hl.start(tasks)
        hl.tick(0.5, tasks, start)
        assert hl.margin_on and set(planner.powers) == {19.0}
        hl.fail(1)
        events = [e for k in range(1, 5) for e in hl.tick(0.5 + 0.5 * k, tasks, start).events]
        assert not hl.margin_on and any("planning margin off" in e for e in events)
        assert planner.powers[-1] == 21.0
    finally:
        hl.close()


class _Centroid:
    """Planner stand-in whose one relay sits at the task team's centroid: shows which positions it saw."""

    def __init__(self) -> None:
        self.threads: set[str] = set()

    def plan_detailed(self, task_xy, power_dbm=21.0, max_relays=None):
        import threading

        self.threads.add(threading.current_thread().name)
        xy = np.asarray(task_xy, float).mean(0, keepdims=True)[:max_relays]
        return SimpleNamespace(relay_xy=xy, relays_needed=1, input_image=None, output_image=None, image_extent=None)


def test_targets_and_released_relays_are_kept_clear() -> None:
    tasks = np.array([[-50.0, 0.0], [150.0, 0.0]])
    plans = [np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[0.0, 0.0]])]
    park = np.array([[0.0, 40.0], [5.0, 40.0]])
    cfg = HighLevelConfig(power_dbm=35.0, keep_ratio=0.0, keep_clear=lambda xy: xy + [0.0, 30.0], robust=False)
    hl = HighLevelController(_Scripted(plans), 2, cfg)
    first, start = hl.start(tasks)
    np.testing.assert_allclose(first.target_xy, plans[0] + [0.0, 30.0])  # targets are moved clear too
    res = hl.tick(0.5, tasks, start)  # relay 1 is not needed any more (35 dBm: the pair links directly)
    assert res.relay_active[1] and res.spare_relay.tolist() == [1]
    raw = spare_posts(tasks, res.target_xy, 1, ChannelModel(35.0), cfg.shadow_m)
    np.testing.assert_allclose(hl.goal_xy[1], raw[0] + [0.0, 30.0])  # the spare's post is moved clear


@pytest.mark.parametrize("thread", [False, True])
def test_pipelined_ticks_act_on_the_plan_from_the_tick_before(thread: bool) -> None:
    """Pipelined: tick k uses the plan started at tick k-1 (from its task positions), planned in
    another thread or at once; a relay failing while a plan is in flight is capped out of it."""
    planner = _Centroid()
    hl = HighLevelController(planner, 1, HighLevelConfig(keep_ratio=0.0, pipelined=True, plan_thread=thread))
    try:
        walk = [np.array([[0.0, 0.0], [100.0, 0.0]]) + [10.0 * k, 0.0] for k in range(4)]
        first, _ = hl.start(walk[0])
        np.testing.assert_allclose(first.target_xy, [[50.0, 0.0]])  # the first plan is made at once
        for k in range(1, 4):
            res = hl.tick(0.5 * k, walk[k], first.target_xy)
            np.testing.assert_allclose(res.target_xy, walk[k - 1].mean(0, keepdims=True))
        assert any(name.startswith("planner") for name in planner.threads) == thread
        hl.fail(0)
        res = hl.tick(2.0, walk[3], first.target_xy)
        assert len(res.target_xy) == 0 and not res.relay_active.any() and len(res.spare_relay) == 0
    finally:
        hl.close()


def test_targets_are_clipped_into_the_drivable_box() -> None:
    """A planned post inside a building block is moved to the nearest point of the free district."""
    plan = np.array([[0.0, 0.0], [100.0, -100.0], [260.0, -300.0]])
    hl = HighLevelController(_Scripted([plan]), 3, HighLevelConfig(power_dbm=21.0, target_box=DRIVABLE_BOX,
                                                                   robust=False))
    res, start = hl.start(np.array([[0.0, 0.0], [200.0, -200.0]]))  # connected once clipped
    np.testing.assert_allclose(res.target_xy, [[0.0, 0.0], [100.0, -100.0], [DRIVABLE_BOX[1], DRIVABLE_BOX[2]]])
    np.testing.assert_allclose(start, res.target_xy)


def test_team_links_match_the_radio_model() -> None:
    """λ2 and links from one adjacency agree with sim.radio; indices survive masking out relays."""
    from sim.radio import adjacency, algebraic_connectivity

    rng = np.random.default_rng(4)
    task, relay = rng.uniform(-150, 150, (4, 2)), rng.uniform(-150, 150, (3, 2))
    active = np.array([True, False, True])
    mask = np.concatenate([np.ones(4, bool), active])
    team = np.vstack([task, relay])[mask]
    ch = ChannelModel(21.0)
    lam, links, rates = patrol.team_links(team, ch)
    assert lam == pytest.approx(algebraic_connectivity(team, ch), abs=1e-12)
    a = adjacency(team, ch)
    assert len(links) == int(np.sum(np.triu(a, 1) > 0))
    np.testing.assert_allclose(rates, a[links[:, 0], links[:, 1]])
    full = np.flatnonzero(mask)[links]
    assert 5 not in full  # relay 1 (index 4 + 1) is inactive


# ---- the command --------------------------------------------------------------------------

@pytest.mark.parametrize("mode", [[], ["--no-pipelined"]])
def test_default_planner_patrol_stays_connected(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                mode: list[str]) -> None:
    """The user's command as shipped (ConvAE + refinement, shipped weights, pipelined planning; and
    planning in line), 120 s, --assert-connected."""
    code = patrol.main(["--agents", "5", "--power", "21", "--duration", "120", "--assert-connected",
                        "--out", str(tmp_path), "--no-progress", *mode])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "connected at 100.00% of" in out and "MuJoCo warnings 0" in out
    if not mode:
        _check_patrol_recordings(tmp_path / "patrol-5task-5relay-21dBm-convae-120s", duration=120.0)


def _check_patrol_recordings(base: Path, duration: float) -> None:
    """A real patrol's .rrd and .mcap reopen with their own readers, hold every stream, and agree."""
    from sim.recorders import readback
    from sim.recorders.rerun_recorder import ENTITY_PATHS

    rrd, mcap = base.with_suffix(".rrd"), base.with_suffix(".mcap")
    assert readback.verify_rrd(rrd), "rerun rrd verify rejected the patrol's recording"
    missing = {"/" + e for e in ENTITY_PATHS} - readback.rrd_entity_paths(rrd)
    assert not missing, f"entities missing from the patrol's rrd: {sorted(missing)}"
    assert readback.rrd_end_time(rrd) == pytest.approx(duration)
    summary = readback.mcap_summary(mcap)
    assert summary["complete"] and summary["end_time_s"] == pytest.approx(duration)
    assert {"/scene/robots", "/scene/links", "/scene/buildings", "/team/state", "/team/metrics",
            "/planner/input_image", "/planner/output_image"} <= set(summary["channels"])
    states = readback.read_team_state(mcap)
    assert len(states) == round(duration / 0.5) + 1  # every planning tick, t = 0 included
    assert all(s["connected"] and s["lambda2"] > 5e-4 and s["power_dbm"] == 21.0 for s in states)
    assert all(np.shape(s["task_xy"]) == (5, 2) and np.shape(s["relay_xy"]) == (5, 2) for s in states)
    t, lam = readback.rrd_scalars(rrd, "metrics/lambda2")
    np.testing.assert_allclose(t, [s["t"] for s in states], atol=1e-9)
    np.testing.assert_allclose(lam, [s["lambda2"] for s in states], rtol=1e-12)  # the two files agree
    grids = readback.read_planner_grids(mcap)  # the ConvAE's images on the map, one per tick
    assert [g.t for g in grids] == [s["t"] for s in states]
    for g, s in zip(grids[::20], states[::20]):  # planned for the team 3 s ahead: lit, not at the peak
        assert (g.value_at("input", np.asarray(s["task_xy"])) > 0).all()
    poses = readback.read_team_poses(mcap)
    assert len(poses) == round(duration / 0.1) + 1  # every control step
    ch = ChannelModel(21.0)
    from sim.radio import algebraic_connectivity

    for p in poses[::37]:  # λ2 recomputed from the recorded positions of task robots and active relays
        team = np.vstack([p["task_xy"], np.asarray(p["relay_xy"])[np.asarray(p["relay_active"])]])
        assert algebraic_connectivity(team, ch) == pytest.approx(p["lambda2"], rel=1e-9, abs=1e-12)
    assert all(p["connected"] and p["feasible"] for p in poses)
    t10, lam10 = readback.rrd_scalars(rrd, "metrics/lambda2_control")
    np.testing.assert_allclose(lam10, [p["lambda2"] for p in poses], rtol=1e-12)


def test_expert_patrol_stays_connected(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """120 s of the Fig. 8 patrol with the expert planner, --assert-connected: exit 0."""
    code = patrol.main(["--agents", "5", "--power", "21", "--duration", "120", "--planner", "expert",
                        "--assert-connected", "--out", str(tmp_path), "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "connected at 100.00% of" in out
    assert "collisions:" not in out and "tipped" not in out and "MuJoCo warnings 0" in out
    for line in out.splitlines():
        if line.startswith("recording ("):
            assert Path(line.split(": ", 1)[1]).is_file()


def test_the_hard_case_needs_the_connectivity_filter(tmp_path: Path) -> None:
    """Fig. 8 at 18 dBm with 8 relays (long chains around the ring), 60 s: relays driving
    straight to each new plan break the team; with the motion layer's filter it holds at every
    control step. (Tuned on other scenarios: the battery's.)"""
    cfg = patrol.PatrolConfig(duration=60.0, power_dbm=18.0, n_relay=8, progress=False, out_dir=tmp_path)
    planner = patrol.make_planner(cfg)
    assert patrol.run_patrol(cfg, planner=planner).always_connected
    off = patrol.run_patrol(replace(cfg, motion=MotionConfig(enabled=False), name="off"), planner=planner)
    assert not off.always_connected


def test_too_few_relays_are_reported_as_infeasible_not_failed(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """Fig. 8 needs 4 relays; with 1 the team cannot be connected by any placement, so
    --assert-connected reports those moments and exits 0."""
    code = patrol.main(["--relays", "1", "--duration", "5", "--assert-connected", "--out", str(tmp_path),
                        "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert ("infeasible (the working relays spread over the task team's MST would not connect it) at 100.0% of 51 "
            "steps") in out
    assert patrol.can_connect(np.array([[0.0, 0.0], [350.0, 0.0]]), 1, ChannelModel(21.0))
    assert not patrol.can_connect(np.array([[0.0, 0.0], [450.0, 0.0]]), 1, ChannelModel(21.0))


@pytest.mark.parametrize("power", [9.0, 21.0])
def test_hops_just_inside_the_cutoff_are_no_feasible_placement(power: float) -> None:
    """Two robots 3 d_c apart less a centimetre: two relays split the gap into hops shorter than
    d_c, so the MST count calls it feasible, but every hop's rate is ~0 and no placement connects
    the pair at the tolerance; `can_connect` agrees with λ2 of the even split on both sides."""
    ch = ChannelModel(power)
    for gap, expect in ((3 * ch.cutoff_distance - 0.01, False), (3 * ch.comm_range, True)):
        pair = np.array([[0.0, 0.0], [gap, 0.0]])
        assert patrol.mst_relays(pair, ch.cutoff_distance) == 2
        even = np.array([[gap / 3, 0.0], [2 * gap / 3, 0.0]])
        assert (algebraic_connectivity(np.vstack([pair, even]), ch) > 5e-4) is expect
        assert patrol.can_connect(pair, 2, ch) is expect
        assert patrol.can_connect(pair[::-1] + 40.0, 2, ch) is expect  # order and translation
    assert patrol.can_connect(np.array([[0.0, 0.0]]), 0, ch)  # one robot has no link to keep


def test_task_robots_wait_only_so_long_for_a_team_no_placement_connects(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """With no limit on waiting (the default), a broken team the working relays cannot connect by any
    placement the MST count knows must not stall the patrol for good: where the relays' waypoints
    would connect it all the same (a Steiner placement can need fewer relays; forced here) the task
    robots wait `infeasible_max_lag_s` at most."""
    assert math.isinf(MotionConfig().max_lag_s)
    monkeypatch.setattr(HighLevelController, "waypoints_connect", lambda *_: True)
    cfg = patrol.PatrolConfig(n_relay=1, duration=8.0, progress=False, out_dir=tmp_path,
                              motion=MotionConfig(infeasible_max_lag_s=2.0))
    res = patrol.run_patrol(cfg)
    assert res.infeasible_share == 1.0
    # waiting for good would be 8 s; past the budget they drive on, and wait again by what driving forgave
    assert 2.0 <= res.max_task_lag <= 0.6 * cfg.duration, res.max_task_lag


def test_task_robots_do_not_wait_for_waypoints_that_cannot_connect_them(tmp_path: Path) -> None:
    """The Fig. 8 ring's five task robots at 21 dBm with one relay (the MST needs more), and four task
    robots at 0 dBm with twelve relays (d_c 29 m, the MST needs ~27): the relays' waypoints cannot
    connect the team where it stands, so nothing a wait brings connects it and the task robots drive
    on schedule, while the relays still go where the team will need them."""
    for kw in ({"n_relay": 1}, {"n_task": 4, "n_relay": 12, "power_dbm": 0.0, "seed": 9202}):
        cfg = patrol.PatrolConfig(duration=8.0, progress=False, out_dir=tmp_path, name=f"short-{kw['n_relay']}",
                                  motion=MotionConfig(infeasible_max_lag_s=30.0), **kw)
        res = patrol.run_patrol(cfg)
        assert res.infeasible_share == 1.0
        assert res.max_task_lag < 0.5, (kw, res.max_task_lag)
        assert np.hypot(*np.diff(res.relay_xy, axis=0).T).sum() > 10.0  # m driven, summed over the relays


def test_relays_lead_a_team_that_drives_back_into_reach(tmp_path: Path) -> None:
    """Two task robots at 9 dBm with two relays start 245 m apart (the MST needs three) and drive
    back within reach of two at 30 s. Nothing coming connects them before that, so they drive on,
    and the plan is for where their routes take them, not where they stand: the relays are at the
    split points when the pair comes within reach. Planned for where the robots stood, the relays
    trailed the moving split by ~5 m and the team stayed broken for 2.6 s of its first feasible
    10 s (75 % of feasible steps connected)."""
    cfg = patrol.PatrolConfig(n_task=2, n_relay=2, power_dbm=9.0, seed=9102, duration=40.0, progress=False,
                              out_dir=tmp_path, name="lead")
    res = patrol.run_patrol(cfg)
    assert 0.6 < res.infeasible_share < 0.8
    assert res.max_task_lag < 1.5
    assert res.feasible_connected_share > 0.85, res.feasible_connected_share


def test_relays_close_a_broken_teams_gap_at_the_drives_top_speed() -> None:
    """A relay driving at the filter's 5 m/s toward its waypoint 100 m ahead, midway between two task
    robots at rest 360 m apart: while the team is broken (nothing left to hold, and the break lasts
    as long as the relay takes to close the gap) it speeds up toward the drive's 6 m/s, one step's
    acceleration at a time; told the team is not broken, it stays within the filter's bound."""
    from sim.world.routes import RouteProgress
    from sim.world.scene import build_world

    cfg = patrol.PatrolConfig(n_task=2, n_relay=1, power_dbm=21.0, progress=False)
    world = build_world(2, 1)
    tasks = np.array([[-180.0, 0.0], [180.0, 0.0]])
    hl = HighLevelController(_Scripted([np.array([[0.0, 0.0]])]), 1, HighLevelConfig(robust=False, repair=False))
    hl.start(tasks)
    np.testing.assert_allclose(hl.goal_xy, [[0.0, 0.0]])
    progress = RouteProgress.start(default_routes(2))
    xy = np.vstack([tasks, [[-100.0, 0.0]]])  # 280 m from the second task robot: past d_c (203 m), broken
    state = (xy, np.zeros(3), np.array([0.0, 0.0, cfg.motion.max_speed]))
    speeds = {}
    for broken in (True, False):
        wheel, _ = patrol._drive(world, state, hl, progress, cfg, ChannelModel(21.0), feasible=True, broken=broken)
        speeds[broken] = float(wheel[2].mean() * cfg.drive.wheel_radius)  # m/s, the two wheels' mean
    step = cfg.drive.max_accel * cfg.ctrl_dt
    assert speeds[True] == pytest.approx(cfg.motion.max_speed + step, abs=1e-6), speeds
    assert speeds[False] <= cfg.motion.max_speed + 1e-6, speeds
    assert cfg.drive.max_speed > cfg.motion.max_speed


def test_too_few_relays_spread_over_the_msts_edges() -> None:
    """Two task robots 4 d_c apart need three relays; with two working, whatever the planner's
    capped answer, the relays' targets split the gap into three equal hops: no placement connects
    the pair now, and that one connects it first as the robots draw together."""
    ch = ChannelModel(21.0)
    d = 4 * ch.cutoff_distance
    tasks = np.array([[0.0, 0.0], [d, 0.0]])
    peaks = np.array([[0.2 * d, 30.0], [0.25 * d, -30.0], [0.9 * d, 0.0]])  # the capped plan keeps the first two
    hl = HighLevelController(_Scripted([peaks]), 2, HighLevelConfig(power_dbm=21.0, plan_margin_db=0.0, robust=False,
                                                                   keep_ratio=0.0))
    first, start = hl.start(tasks)
    assert first.relays_needed == 3
    np.testing.assert_allclose(np.sort(first.target_xy[:, 0]), [d / 3, 2 * d / 3], atol=1e-6)
    np.testing.assert_allclose(first.target_xy[:, 1], 0.0, atol=1e-6)


def test_task_robots_do_not_wait_for_relays_where_none_works(tmp_path: Path) -> None:
    """Five task robots on the Fig. 8 ring at 15 dBm cannot reach each other, and with no relay
    (none at all, or the only one failed at 1 s) nothing can come to connect them: they drive their
    routes on schedule instead of waiting `infeasible_max_lag_s`."""
    for n_relay, failures in ((0, ()), (1, ((0, 1.0),))):
        cfg = patrol.PatrolConfig(n_relay=n_relay, power_dbm=15.0, duration=8.0, failures=failures, progress=False,
                                  out_dir=tmp_path, name=f"none-{n_relay}", motion=MotionConfig(infeasible_max_lag_s=30.0))
        res = patrol.run_patrol(cfg)
        assert res.infeasible_share > 0.8
        assert res.max_task_lag < 1.5, (n_relay, res.max_task_lag)  # at most the second before the failure


def test_parked_relays_keep_out_of_the_task_robots_way(tmp_path: Path) -> None:
    """Three task robots on seeded loops (seed 13) drive the avenues through the district's centre:
    relays wait and serve off the lanes and keep clear of passing task robots."""
    cfg = patrol.PatrolConfig(n_task=3, duration=90.0, seed=13, progress=False, out_dir=tmp_path)
    res = patrol.run_patrol(cfg)
    assert res.robot_contacts == 0 and res.always_connected


@pytest.mark.parametrize("pipelined", [False, True])
def test_same_seed_same_trajectory(tmp_path: Path, pipelined: bool) -> None:
    cfg = patrol.PatrolConfig(n_task=4, n_relay=4, duration=8.0, seed=5, planner="expert", progress=False,
                              out_dir=tmp_path, pipelined=pipelined)
    a = patrol.run_patrol(cfg)
    b = patrol.run_patrol(replace(cfg, name="again"))
    np.testing.assert_array_equal(a.task_xy, b.task_xy)
    np.testing.assert_array_equal(a.relay_xy, b.relay_xy)
    np.testing.assert_array_equal(a.lambda2, b.lambda2)
    assert not np.any(a.warnings) and a.min_upright > 0.9


def test_the_plan_thread_and_the_plan_process_change_the_speed_not_the_run(tmp_path: Path) -> None:
    """Pipelined plans computed in a child process, in a background thread or at once in the tick
    that starts them: the same schedule, so the same trajectories bit for bit (a failure included)."""
    cfg = patrol.PatrolConfig(n_task=4, n_relay=5, duration=12.0, seed=3, power_dbm=15.0, progress=False,
                              out_dir=tmp_path, pipelined=True, plan_thread=False, plan_process=False,
                              failures=((1, 6.0),))
    a = patrol.run_patrol(cfg)
    for other in (replace(cfg, plan_thread=True, name="threaded"), replace(cfg, plan_process=True, name="child")):
        b = patrol.run_patrol(other)
        np.testing.assert_array_equal(a.task_xy, b.task_xy)
        np.testing.assert_array_equal(a.relay_xy, b.relay_xy)
        np.testing.assert_array_equal(a.ctrl_lambda2, b.ctrl_lambda2)
        assert a.robust_ticks == b.robust_ticks and a.staged_ticks == b.staged_ticks


def test_a_planner_process_that_dies_is_one_line_and_the_recordings_are_finished(tmp_path: Path,
                                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    import os
    import signal

    from sim.child_process import ChildGone
    from sim.plan_worker import PlanWorker
    from sim.recorders import readback

    real, seen = PlanWorker.plan, []

    def plan(self: PlanWorker, *args: object) -> object:
        seen.append(1)
        if len(seen) == 5:
            os.kill(self._child.proc.pid, signal.SIGKILL)
            self._child.proc.wait()
        return real(self, *args)

    monkeypatch.setattr(PlanWorker, "plan", plan)
    cfg = patrol.PatrolConfig(n_task=3, n_relay=3, duration=10.0, progress=False, out_dir=tmp_path, name="dies",
                              plan_process=True)
    with pytest.raises(ChildGone, match=r"the planner process ended \(exit code -9\)"):
        patrol.run_patrol(cfg)
    assert readback.verify_rrd(tmp_path / "dies.rrd")
    assert readback.mcap_summary(tmp_path / "dies.mcap")["complete"]


def test_the_inline_executor_hands_back_results_and_errors() -> None:
    from controllers.high_level import InlineExecutor

    ex = InlineExecutor()
    assert ex.submit(pow, 2, 5).result() == 32
    with pytest.raises(ZeroDivisionError):
        ex.submit(lambda: 1 / 0).result()
    ex.shutdown(wait=True, cancel_futures=True)


@pytest.mark.parametrize("args", [
    ["--agents", "0"],
    ["--duration", "-5"],
    ["--power", "45"],
    ["--power", "-31"],
    ["--fail-relay", "9@3"],
    ["--fail-relay", "x@y"],
    ["--agents", "five"],
    ["--plan-margin", "-1"],
    ["--max-wait", "-1"],
    ["--max-wait", "nan"],
])
def test_bad_input_exits_2_with_one_line(args: list[str], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(patrol.main(args + ["--out", str(tmp_path), "--no-progress"]))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]


def test_a_failure_after_the_end_is_noted_and_the_run_goes_on(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert patrol.main(["--duration", "1", "--fail-relay", "1@30", "--planner", "expert", "--out", str(tmp_path),
                        "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "--fail-relay 1@30 falls after the run's end (1 s)" in captured.err
    assert "relay 1 failed" not in captured.out


def test_unwritable_out_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert patrol.main(["--out", str(blocker / "sub"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not writable" in err[0]
    assert patrol.main(["--out", str(blocker), "--no-progress"]) == 2  # the file itself: say what it is
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not writable (a file, not a folder" in err[0]


def test_missing_model_file_is_input_error(tmp_path: Path) -> None:
    cfg = patrol.PatrolConfig(duration=1.0, planner="expert", progress=False, out_dir=tmp_path,
                              city_xml=tmp_path / "nope.xml")
    with pytest.raises(patrol.InputError, match="not found"):
        patrol.run_patrol(cfg)


def test_missing_weights_exit_2_from_the_shell(tmp_path: Path) -> None:
    """The real command line: missing ConvAE weights give exit 2 and one line, no traceback."""
    proc = subprocess.run([sys.executable, "-m", "sim.patrol", "--weights", str(tmp_path / "none.pt"),
                           "--duration", "1", "--out", str(tmp_path), "--no-progress"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr


def test_a_plan_that_does_not_connect_its_team_is_replaced_by_the_mst_seed() -> None:
    """The motion layer can only hold a team its plan connects: a planner's disconnected plan
    gives way to the MST seed when that fits the working relays."""
    tasks = np.array([[0.0, 0.0], [400.0, 0.0]])  # 21 dBm: d_c ≈ 203 m, one relay needed
    bad = np.array([[0.0, 300.0]])  # nowhere near the gap
    hl = HighLevelController(_Scripted([bad, bad]), 2, HighLevelConfig(power_dbm=21.0))
    try:
        res, start = hl.start(tasks)
        ch = ChannelModel(21.0)
        assert algebraic_connectivity(np.vstack([tasks, res.target_xy]), ch) > CONNECTED_TOL
        assert hl.seed_fallbacks == 1 and any("MST seed" in e for e in res.events)
        assert algebraic_connectivity(np.vstack([tasks, bad]), ch) <= CONNECTED_TOL  # the plan really was bad
    finally:
        hl.close()


def test_route_progress_runs_behind_the_timetable_while_robots_wait() -> None:
    from sim.world.routes import RouteProgress, due_positions

    routes = default_routes(3)
    prog = RouteProgress.start(routes)
    for _ in range(100):  # 10 s at half speed
        prog.advance(0.1, np.full(3, 0.5))
    np.testing.assert_allclose(prog.lag(), 5.0, atol=1e-9)
    np.testing.assert_allclose(prog.points(), due_positions(routes, 5.0)[0], atol=1e-9)
    np.testing.assert_allclose(prog.forecast(13.0), due_positions(routes, 8.0)[0], atol=1e-9)
    prog.waiting = True  # a broken team is planned for where it stands
    np.testing.assert_allclose(prog.forecast(13.0), prog.points())


def test_delay_driven_on_schedule_is_forgiven_but_still_reported() -> None:
    """A robot that waited out its budget may wait again once it has driven on for a while: the
    motion layer waits and catches up by the delay still owed; the timetable's lag stays the delay."""
    from sim.world.routes import RouteProgress

    prog = RouteProgress.start(default_routes(2))
    prog.forgive_rate = 0.5
    for _ in range(300):  # 30 s waiting
        prog.advance(0.1, np.zeros(2))
    np.testing.assert_allclose(prog.owed(), 30.0, atol=1e-9)
    for _ in range(200):  # then 20 s on schedule, robot 1 catching up at 1.25x
        prog.advance(0.1, np.array([1.0, 1.25]))
    np.testing.assert_allclose(prog.lag(), [30.0, 25.0], atol=1e-9)
    np.testing.assert_allclose(prog.owed(), [20.0, 15.0], atol=1e-9)  # 10 s forgiven each
    for _ in range(300):  # 30 s in which robot 1 slows: only time on schedule is forgiven
        prog.advance(0.1, np.array([1.0, 0.5]))
    np.testing.assert_allclose(prog.lag(), [30.0, 40.0], atol=1e-9)
    np.testing.assert_allclose(prog.owed(), [5.0, 30.0], atol=1e-9)
    never = RouteProgress.start(default_routes(2))  # forgive_rate 0: every second of delay stays owed
    for scale in (np.zeros(2), np.ones(2)):
        for _ in range(100):
            never.advance(0.1, scale)
    np.testing.assert_allclose(never.owed(), never.lag(), atol=1e-12)
    np.testing.assert_allclose(never.lag(), 10.0, atol=1e-9)


def test_forgive_rate_reaches_the_motion_layer(tmp_path: Path) -> None:
    cfg = patrol.config_from_args(["--forgive-rate", "0.25", "--out", str(tmp_path)])
    assert cfg.motion.forgive_rate == 0.25
    with pytest.raises(patrol.InputError, match="--forgive-rate"):
        patrol.config_from_args(["--forgive-rate", "nan", "--out", str(tmp_path)])


def test_max_wait_sets_the_yield_budget(tmp_path: Path) -> None:
    cfg = patrol.config_from_args(["--max-wait", "12", "--out", str(tmp_path)])
    assert cfg.motion.max_lag_s == 12.0 and cfg.motion.task_yield
    never = patrol.config_from_args(["--max-wait", "0", "--out", str(tmp_path)])
    assert not never.motion.task_yield  # task robots keep their timetable; relays still filtered
    unlimited = patrol.config_from_args(["--max-wait", "inf", "--out", str(tmp_path)])
    assert math.isinf(unlimited.motion.max_lag_s) and unlimited.motion.task_yield


def test_command_line_defaults_are_the_configs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`python -m sim.patrol` with no flags runs exactly `PatrolConfig()`: the CLI states no default of its own."""
    from dataclasses import fields

    monkeypatch.chdir(tmp_path)
    parsed, default = patrol.config_from_args([]), patrol.PatrolConfig()
    differ = {f.name for f in fields(default) if getattr(parsed, f.name) != getattr(default, f.name)}
    assert not differ, f"CLI defaults differ from PatrolConfig in {sorted(differ)}"
    assert parsed.channel.power_dbm == default.power_dbm


def _result(ctrl_lambda2: np.ndarray, failures: tuple[tuple[int, float], ...], in_use: int,
            n_relay: int) -> patrol.PatrolResult:
    """A PatrolResult of 10 Hz control steps, every one feasible, with the plan using `in_use` relays."""
    ctrl_t = np.arange(len(ctrl_lambda2)) * 0.1
    ticks = np.arange(0.0, ctrl_t[-1] + 1e-9, 0.5)
    return patrol.PatrolResult(
        config=patrol.PatrolConfig(n_relay=n_relay, failures=failures), times=ticks,
        lambda2=np.full(len(ticks), 0.05), ctrl_times=ctrl_t, ctrl_lambda2=np.asarray(ctrl_lambda2, dtype=float),
        ctrl_feasible=np.ones(len(ctrl_t), dtype=bool), relay_distance=0.0, relays_in_use=np.full(len(ticks), in_use),
        relays_needed=np.full(len(ticks), in_use), relays_available=np.full(len(ticks), n_relay),
        task_xy=np.zeros((0, 1, 2)), relay_xy=np.zeros((0, n_relay, 2)), timing=patrol.Timing(), wall=1.0)


def test_failure_break_measures_how_long_the_team_stayed_broken() -> None:
    from sim.patrol import failure_break

    lam = np.full(200, 0.05)
    lam[101:136] = 0.0  # broken from 10.1 s to 13.5 s, connected again at 13.6 s
    fb = failure_break(_result(lam, ((3, 10.0),), in_use=4, n_relay=6), 3, 10.0)
    assert fb.recovered and fb.spare_left  # 5 work after it, the plan used 4
    assert fb.break_s == pytest.approx(3.6)
    fb = failure_break(_result(lam, ((3, 10.0),), in_use=5, n_relay=5), 3, 10.0)
    assert not fb.spare_left
    # a break that starts long after the failure is not the failure's
    assert failure_break(_result(lam, ((3, 5.0),), in_use=4, n_relay=6), 3, 5.0).break_s == 0.0
    lam[150:] = 0.0  # broken at 15.0 s to the end
    fb = failure_break(_result(lam, ((1, 14.5),), in_use=4, n_relay=6), 1, 14.5)
    assert not fb.recovered and fb.break_s == pytest.approx(19.9 - 14.5)


def test_failure_break_names_how_far_the_nearest_working_relay_stood() -> None:
    """The least time any replacement takes: the distance from the failed relay to the nearest one
    still working, at the pose sample before the failure (relays failed earlier do not count)."""
    from dataclasses import replace

    from sim.patrol import failure_break

    lam = np.full(200, 0.05)
    lam[101:136] = 0.0
    res = _result(lam, ((1, 4.0), (3, 10.0)), in_use=3, n_relay=4)
    xy = np.zeros((200, 4, 2))
    xy[:, 0] = [60.0, 0.0]  # working, 60 m from relay 3
    xy[:, 1] = [10.0, 0.0]  # nearest, but failed at 4 s
    xy[:, 2] = [0.0, -80.0]
    xy[95:, 2] = [0.0, -40.0]  # nearer from 9.5 s on
    res = replace(res, relay_xy=xy)
    assert failure_break(res, 3, 10.0).nearest_m == pytest.approx(40.0)
    assert failure_break(res, 3, 9.0).nearest_m == pytest.approx(60.0)
    assert np.isnan(failure_break(_result(lam, ((3, 10.0),), in_use=1, n_relay=4), 3, 10.0).nearest_m)  # no poses


def test_the_break_after_a_failure_that_left_no_spare_is_reported_not_counted() -> None:
    """The issue's measure: failure moments count wherever a spare was left; where the plan used every
    working relay, the break is reported (its length) but does not fail the run."""
    lam = np.full(200, 0.05)
    lam[101:136] = 0.0  # broken from 10.1 s to 13.5 s after relay 3 failed at 10 s
    no_spare = _result(lam, ((3, 10.0),), in_use=5, n_relay=5)
    assert no_spare.excused[101:136].all() and no_spare.excused.sum() == 36  # from the failure at 10.0 s on
    assert no_spare.always_connected and no_spare.feasible_connected_share == 1.0
    assert no_spare.excused_share == pytest.approx(36 / 200)
    spare = _result(lam, ((3, 10.0),), in_use=4, n_relay=6)
    assert not spare.excused.any() and not spare.always_connected
    assert spare.feasible_connected_share == pytest.approx(165 / 200)
    lam[180:] = 0.0  # a later break, not the failure's, counts either way
    assert not _result(lam, ((3, 10.0),), in_use=5, n_relay=5).always_connected


def test_relays_that_robust_targets_add_are_spares_when_a_failure_is_judged() -> None:
    """Twins of 1-robust targets stand in for a failed relay: a failure while the targets use every
    working relay but the plan itself fewer left a spare, and its break counts."""
    from sim.patrol import failure_break

    lam = np.full(200, 0.05)
    lam[101:136] = 0.0
    res = _result(lam, ((3, 10.0),), in_use=5, n_relay=5)
    assert not failure_break(res, 3, 10.0).spare_left  # the targets used every working relay
    res = replace(res, relays_planned=np.full(len(res.times), 3))  # the plan itself 3 of them
    fb = failure_break(res, 3, 10.0)
    assert fb.spare_left and fb.break_s == pytest.approx(3.6)
    assert not res.excused.any() and not res.always_connected


def test_a_connected_team_is_never_called_infeasible(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A connected team proves its relays can connect it, whatever the MST count says (a Steiner
    placement may need fewer relays than the MST's): only broken steps may be infeasible."""
    monkeypatch.setattr(patrol, "can_connect", lambda *a: False)
    res = patrol.run_patrol(patrol.PatrolConfig(duration=2.0, planner="expert", progress=False, out_dir=tmp_path))
    assert (res.ctrl_lambda2 > 5e-4).all() and res.ctrl_feasible.all() and res.infeasible_share == 0.0
