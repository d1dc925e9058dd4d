"""Closing a broken team's gap by the shortest relay moves (`controllers.repair`).

Properties: a chain that lost a relay closes up with moves near the least the geometry allows
(half the gap's overshoot, from both sides), where a plan spread over the whole chain moves
relays a whole hop; the result does not depend on the relays' order or where the team stands;
a gap between two task robots pulls a relay in; too few relays give no configuration rather
than a broken one; the high-level controller takes the short moves on a broken team only, and
only where they are shorter than the plan's; and in a patrol a failure's break ends sooner.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from controllers.high_level import HighLevelConfig, HighLevelController
from controllers.repair import RepairConfig, fill_posts, reconnect
from sim.radio import CONNECTED_TOL, ChannelModel, algebraic_connectivity


def _chain_without_middle(channel: ChannelModel, length_dc: float = 3.2, k: int = 4
                          ) -> tuple[np.ndarray, np.ndarray, float]:
    """Two task robots `length_dc` d_c apart, `k` relays evenly between them, the middle one gone:
    (task `(2, 2)`, relays `(k - 1, 2)`, the gap's length m)."""
    d_c = channel.cutoff_distance
    length = length_dc * d_c
    task = np.array([[0.0, 0.0], [length, 0.0]])
    xs = length * np.arange(1, k + 1) / (k + 1)
    relay = np.stack([np.delete(xs, k // 2), np.zeros(k - 1)], axis=1)
    return task, relay, 2 * length / (k + 1)


@pytest.mark.parametrize("power", [9.0, 15.0, 21.0])
def test_a_chain_that_lost_a_relay_closes_up_by_short_moves(power: float) -> None:
    ch = ChannelModel(power)
    task, relay, gap = _chain_without_middle(ch)
    assert gap > ch.cutoff_distance
    assert algebraic_connectivity(np.vstack([task, relay]), ch) <= CONNECTED_TOL
    fixed = reconnect(task, relay, ch)
    assert fixed is not None
    assert algebraic_connectivity(np.vstack([task, fixed]), ch) >= RepairConfig().floor
    move = np.hypot(*(fixed - relay).T)
    least = (gap - RepairConfig().reach * ch.cutoff_distance) / 2  # the two relays beside the gap close it
    assert 0.99 * least <= move.max() <= 1.25 * least
    # the plan for three relays (even spacing) would move the relay beside the gap half a hop or more
    even = np.stack([task[1, 0] * np.arange(1, 4) / 4, np.zeros(3)], axis=1)
    assert move.max() < np.hypot(*(even - relay).T).max()


def test_the_result_does_not_depend_on_order_or_position() -> None:
    ch = ChannelModel(15.0)
    rng = np.random.default_rng(3)
    task, relay, _ = _chain_without_middle(ch)
    relay = relay + rng.normal(0.0, 3.0, relay.shape)  # no ties for the tree to break
    base = reconnect(task, relay, ch)
    assert base is not None
    perm = rng.permutation(len(relay))
    np.testing.assert_allclose(reconnect(task[::-1], relay[perm], ch), base[perm], atol=1e-6)
    shift = np.array([1234.5, -678.9])
    np.testing.assert_allclose(reconnect(task + shift, relay + shift, ch), base + shift, atol=1e-6)


def test_a_gap_between_task_robots_pulls_a_relay_in() -> None:
    ch = ChannelModel(15.0)
    d_c = ch.cutoff_distance
    task = np.array([[0.0, 0.0], [1.6 * d_c, 0.0]])  # out of range of each other
    relay = np.array([[0.8 * d_c, 0.6 * d_c]])  # off to the side, in range of neither
    fixed = reconnect(task, relay, ch)
    assert fixed is not None
    assert algebraic_connectivity(np.vstack([task, fixed]), ch) > 2 * CONNECTED_TOL
    assert np.hypot(*(fixed[0] - relay[0])) < 0.6 * d_c  # it came toward the gap, no further than needed


def test_too_few_relays_give_no_configuration() -> None:
    ch = ChannelModel(15.0)
    d_c = ch.cutoff_distance
    task = np.array([[0.0, 0.0], [2.5 * d_c, 0.0]])  # needs two relays
    assert reconnect(task, np.array([[1.25 * d_c, 0.0]]), ch) is None
    assert reconnect(task, np.zeros((0, 2)), ch) is None


class _Fixed:
    """A planner stand-in that always answers the same relay positions."""

    def __init__(self, relay_xy: np.ndarray) -> None:
        self.relay_xy = relay_xy

    def plan_detailed(self, task_xy, power_dbm=15.0, max_relays=None):  # noqa: ANN001, ANN201
        return SimpleNamespace(relay_xy=self.relay_xy[:max_relays], relays_needed=len(self.relay_xy),
                               input_image=None, output_image=None, image_extent=None)


@pytest.mark.parametrize("repair", [True, False])
def test_the_controller_closes_a_broken_team_by_short_moves_only(repair: bool) -> None:
    """After the middle relay of a chain fails, the plan (even spacing for the relays left) moves
    the relays beside the gap by ~0.2 d_c and the far ones too; the repair moves only what the
    gap asks. While the team is connected the plan's posts stand."""
    ch = ChannelModel(15.0)
    task, relay, _ = _chain_without_middle(ch)
    full = np.vstack([relay[:2], [[task[1, 0] / 2, 0.0]], relay[2:]])  # (4, 2) the chain before the failure
    plan = np.stack([task[1, 0] * np.arange(1, 4) / 4, np.zeros(3)], axis=1)  # for three relays
    hl = HighLevelController(_Fixed(plan), 4, HighLevelConfig(power_dbm=15.0, plan_margin_db=0.0, robust=False,
                                                             keep_ratio=0.0, repair=repair))
    hl.start(task)
    hl.fail(2)
    res = hl.tick(0.5, task, full)
    working = np.flatnonzero(hl.available)
    move = np.hypot(*(hl.goal_xy[working] - full[working]).T)
    assert hl.repaired_ticks == int(repair)
    if repair:
        assert any("shortest moves" in e for e in res.events)
        np.testing.assert_array_equal(np.sort(res.target_relay), working)
        assert algebraic_connectivity(np.vstack([task, hl.goal_xy[working]]), ch) > 2 * CONNECTED_TOL
        assert move.max() < 0.2 * ch.cutoff_distance
    else:
        assert move.max() > 0.2 * ch.cutoff_distance
    at_posts = np.insert(plan, 2, full[2], axis=0)  # (4, 2) the working relays at the plan's posts: connected
    hl.tick(1.0, task, at_posts)
    assert hl.repaired_ticks == int(repair)


@pytest.mark.parametrize("repair", [True, False])
def test_a_failure_between_ticks_is_repaired_at_once(repair: bool) -> None:
    """The chain of the test above, its middle relay failing between planning ticks: `repair_now`
    sends the relays beside the gap to close it right away (the same short moves the next tick
    would choose), and does nothing while the team is connected or with the repair off."""
    ch = ChannelModel(15.0)
    task, relay, _ = _chain_without_middle(ch)
    full = np.vstack([relay[:2], [[task[1, 0] / 2, 0.0]], relay[2:]])  # (4, 2) the chain before the failure
    plan = np.stack([task[1, 0] * np.arange(1, 4) / 4, np.zeros(3)], axis=1)
    hl = HighLevelController(_Fixed(plan), 4, HighLevelConfig(power_dbm=15.0, plan_margin_db=0.0, robust=False,
                                                             keep_ratio=0.0, repair=repair))
    hl.start(task)
    hl.tick(0.5, task, full)
    before = hl.goal_xy.copy()
    assert not hl.repair_now(task, full)  # connected: nothing to repair
    hl.fail(2)
    assert hl.repair_now(task, full) is repair
    working = np.flatnonzero(hl.available)
    if repair:
        assert algebraic_connectivity(np.vstack([task, hl.goal_xy[working]]), ch) > 2 * CONNECTED_TOL
        assert np.hypot(*(hl.goal_xy[working] - full[working]).T).max() < 0.2 * ch.cutoff_distance
    else:
        np.testing.assert_array_equal(hl.goal_xy, before)


def test_relays_standing_at_waypoints_that_leave_a_gap_close_it() -> None:
    """The chain of four at its posts loses its middle relay: the relays left stand at their
    waypoints already (no drive at all), but those waypoints leave the standing team broken, so
    the repair's short moves win over staying put (before, a repair had to beat the drive to the
    waypoints, and none beats a drive of zero)."""
    ch = ChannelModel(15.0)
    task, _, _ = _chain_without_middle(ch)
    full = np.stack([task[1, 0] * np.arange(1, 5) / 5, np.zeros(4)], axis=1)  # (4, 2) even chain
    hl = HighLevelController(_Fixed(full), 4, HighLevelConfig(power_dbm=15.0, plan_margin_db=0.0, robust=False,
                                                             keep_ratio=0.0))
    _, start = hl.start(task)
    np.testing.assert_allclose(start, full)
    hl.fail(1)
    working = np.flatnonzero(hl.available)
    assert algebraic_connectivity(np.vstack([task, start[working]]), ch) <= CONNECTED_TOL
    assert hl.repair_now(task, start)
    assert algebraic_connectivity(np.vstack([task, hl.goal_xy[working]]), ch) > 2 * CONNECTED_TOL
    assert np.hypot(*(hl.goal_xy[working] - start[working]).T).max() < 0.3 * ch.cutoff_distance


def test_a_failure_break_ends_sooner_with_the_repair(tmp_path) -> None:  # noqa: ANN001
    """The Fig. 8 patrol, 4 task robots at 15 dBm with 11 relays, relay 4 failing at 26 s, without
    1-robust targets (with them the failure tests the placement, not the repair): its break with a
    spare left lasted 14.5 s with the relays driving to the new plan and 3.2 s closing the gap by
    the shortest moves (docs/DESIGN.md, "Closing the gap after a failure")."""
    from sim.patrol import PatrolConfig, run_patrol

    breaks = {}
    for repair in (True, False):
        cfg = PatrolConfig(n_task=4, n_relay=11, power_dbm=15.0, duration=45.0, failures=((4, 26.0),),
                           repair=repair, robust=False, precision="fp32", progress=False, out_dir=tmp_path,
                           overwrite=True, name="r")
        res = run_patrol(cfg)
        fb = res.failure_breaks[0]
        assert fb.spare_left
        breaks[repair] = fb.break_s
        assert (res.repaired_ticks > 0) is repair
    assert breaks[True] <= 0.5 * breaks[False], breaks


@pytest.mark.parametrize("power", [9.0, 15.0])
def test_a_taut_chain_that_lost_a_relay_moves_each_relay_one_place_along(power: float) -> None:
    """Two task robots 4 taut hops apart (hops at 0.97 d_c), relays on the three inner spots and a
    spare beside the far robot; the relay next to the robot fails. No relay can close the gap by a
    fraction of a hop, and the spare alone would cross three hops; moving each relay one place
    along (the spare into the last) takes about one hop each, connects the team, and leaves the
    failed relay's spot to a relay beside it, not on it."""
    ch = ChannelModel(power)
    hop = 0.97 * ch.cutoff_distance
    task = np.array([[0.0, 0.0], [4 * hop, 0.0]])
    spots = np.array([[hop, 0.0], [2 * hop, 0.0], [3 * hop, 0.0]])
    spare = np.array([[4 * hop - 6.0, 4.0]])
    relays = np.vstack([spots, spare])  # relay 0 fails
    failed = np.array([True, False, False, False])
    goal = fill_posts(task, relays[~failed], relays, ch, occupied=failed)
    assert goal is not None and algebraic_connectivity(np.vstack([task, goal]), ch) >= 2 * CONNECTED_TOL
    move = np.hypot(*(goal - relays[~failed]).T)
    assert move.max() < 1.1 * hop < np.hypot(*(spots[0] - spare[0]))
    assert 2.5 < np.hypot(*(goal - spots[0]).T).min() < 3.5  # beside the failed relay
    mirrored = fill_posts(task[::-1] * [-1, 1], relays[~failed][::-1] * [-1, 1], relays[::-1] * [-1, 1], ch,
                          occupied=failed[::-1])
    assert mirrored is not None and np.allclose(np.sort(np.hypot(*(mirrored - relays[~failed][::-1] * [-1, 1]).T)),
                                                np.sort(move))
