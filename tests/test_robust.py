"""1-robust relay plans (`controllers.robust`): the team survives the loss of any one relay.

Properties: a chain whose relays are cut vertices is not 1-robust and its twinned version is;
the robust chain survives every single loss on random teams at several powers, moves with the
team and does not depend on the robots' order; too few relays give no robust plan rather than
a broken one; a ring through the task robots survives every single loss too and takes the MST's
relays plus about one edge where the chain takes twice the MST; the high-level controller takes robust targets only while the working relays
allow them, and keeps them apart by the relays' clearance.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from controllers.high_level import HighLevelConfig, HighLevelController
from controllers.robust import (TWIN_M, _short_tour, removal_lambda2, robust_chain, robust_ring, robust_targets,
                                survives_any_loss, twin_critical, worst_loss_lambda2)
from sim.radio import CONNECTED_TOL, ChannelModel, algebraic_connectivity, mst_relays


def _chain(channel: ChannelModel) -> tuple[np.ndarray, np.ndarray]:
    """Two task robots 1.8 d_c apart and one relay between them (a cut vertex)."""
    d = 1.8 * channel.cutoff_distance
    return np.array([[0.0, 0.0], [d, 0.0]]), np.array([[0.5 * d, 0.0]])


def test_a_chain_relay_is_a_cut_vertex_and_its_twin_pair_is_not() -> None:
    ch = ChannelModel(15.0)
    task, relay = _chain(ch)
    assert algebraic_connectivity(np.vstack([task, relay]), ch) > CONNECTED_TOL
    assert not survives_any_loss(task, relay, ch)
    twins = twin_critical(task, relay, ch)
    assert twins.shape == (2, 2)
    assert np.linalg.norm(twins[0] - twins[1]) == pytest.approx(TWIN_M)
    np.testing.assert_allclose(twins.mean(axis=0), relay[0])  # the pair straddles the target
    assert survives_any_loss(task, twins, ch)


def test_targets_that_are_not_critical_are_not_twinned() -> None:
    ch = ChannelModel(15.0)
    task = np.array([[0.0, 0.0], [60.0, 0.0]])  # in range of each other: the relay is extra
    relay = np.array([[30.0, 10.0]])
    np.testing.assert_array_equal(twin_critical(task, relay, ch), relay)


@pytest.mark.parametrize("power", [9.0, 15.0, 21.0])
def test_the_robust_chain_survives_any_single_loss_on_random_teams(power: float) -> None:
    ch = ChannelModel(power)
    rng = np.random.default_rng(7)
    for _ in range(12):
        n = int(rng.integers(2, 8))
        task = rng.uniform(0.0, 4.0 * ch.cutoff_distance, size=(n, 2))
        relays = robust_chain(task, ch)
        if mst_relays(task, ch.comm_range) == 0:
            assert len(relays) == 0  # a team in range of itself needs nothing
            continue
        assert survives_any_loss(task, relays, ch), (n, len(relays))
        # never more than twice what the plain MST chain needs
        assert len(relays) <= 2 * mst_relays(task, ch.comm_range)


def test_the_robust_chain_moves_with_the_team_and_ignores_the_robots_order() -> None:
    ch = ChannelModel(12.0)
    task = np.array([[0.0, 0.0], [150.0, 20.0], [60.0, 170.0], [-90.0, 60.0]])
    base = robust_chain(task, ch)
    np.testing.assert_allclose(robust_chain(task + [37.0, -12.0], ch), base + [37.0, -12.0], atol=1e-9)
    shuffled = robust_chain(task[[2, 0, 3, 1]], ch)
    key = lambda xy: xy[np.lexsort(np.round(xy, 6).T[::-1])]  # noqa: E731 (sort rows for a set comparison)
    assert len(shuffled) == len(base)
    assert worst_loss_lambda2(task, shuffled, ch) == pytest.approx(worst_loss_lambda2(task, base, ch), rel=1e-6)
    np.testing.assert_allclose(np.sort(np.hypot(*key(shuffled).T)), np.sort(np.hypot(*key(base).T)), atol=1e-6)


def test_too_few_relays_give_no_robust_targets() -> None:
    ch = ChannelModel(15.0)
    task, relay = _chain(ch)
    assert robust_targets(task, relay, 1, ch) is None  # only the plan itself fits, and it is not robust
    got = robust_targets(task, relay, 3, ch)
    assert got is not None and len(got) <= 3 and survives_any_loss(task, got, ch)


def test_a_team_that_needs_no_relay_is_robust_as_it_is() -> None:
    ch = ChannelModel(21.0)
    task = np.array([[0.0, 0.0], [80.0, 0.0], [160.0, 30.0]])  # every link in range
    got = robust_targets(task, np.zeros((0, 2)), 3, ch)
    assert got is not None and len(got) == 0
    assert robust_targets(np.array([[0.0, 0.0], [600.0, 0.0]]), np.zeros((0, 2)), 0, ch) is None  # too far


def _ring_team(n: int, radius: float) -> np.ndarray:
    """`n` task robots evenly on a circle of `radius` m (the Fig. 8 ring road's kind of team)."""
    th = 2.0 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(th), np.sin(th)], axis=1)


def test_a_tour_through_points_in_convex_position_is_their_hull() -> None:
    rng = np.random.default_rng(5)
    th = np.sort(rng.uniform(0.0, 2.0 * np.pi, 9))
    xy = np.stack([np.cos(th), np.sin(th)], axis=1) * rng.uniform(50.0, 60.0, (9, 1))
    perm = rng.permutation(9)
    dist = np.hypot(*(xy[perm][:, None] - xy[perm][None]).transpose(2, 0, 1))
    tour = perm[_short_tour(dist)]
    length = np.hypot(*(xy[tour] - xy[np.roll(tour, -1)]).T).sum()
    hull = np.hypot(*(xy - np.roll(xy, -1, axis=0)).T).sum()  # the angular order is the hull here
    assert length == pytest.approx(hull, rel=1e-9)


@pytest.mark.parametrize("power", [9.0, 15.0, 21.0])
def test_the_ring_survives_any_single_loss_and_costs_about_one_edge_more_than_the_mst(power: float) -> None:
    ch = ChannelModel(power)
    rng = np.random.default_rng(11)
    for n in (3, 4, 6, 9):
        task = _ring_team(n, 1.5 * ch.comm_range / (2.0 * np.sin(np.pi / n)))  # edges of 1.5 comm ranges
        task += rng.normal(0.0, 0.02 * ch.comm_range, task.shape)
        ring, chain, mst = robust_ring(task, ch), robust_chain(task, ch), mst_relays(task, ch.comm_range)
        assert ring is not None and survives_any_loss(task, ring, ch), (n, power)
        # the MST leaves out one of the n near-equal edges; the ring closes it with as many relays again
        assert len(ring) <= mst + int(np.ceil(mst / (n - 1))) < len(chain)


def test_the_ring_moves_with_the_team_and_ignores_the_robots_order() -> None:
    ch = ChannelModel(12.0)
    task = _ring_team(5, 160.0)
    base = robust_ring(task, ch)
    np.testing.assert_allclose(robust_ring(task + [37.0, -12.0], ch), base + [37.0, -12.0], atol=1e-9)
    shuffled = robust_ring(task[[3, 0, 4, 1, 2]], ch)
    assert len(shuffled) == len(base)
    assert worst_loss_lambda2(task, shuffled, ch) == pytest.approx(worst_loss_lambda2(task, base, ch), rel=1e-6)


def test_the_ring_is_the_robust_targets_where_the_chain_does_not_fit() -> None:
    ch = ChannelModel(15.0)
    task = _ring_team(4, 1.6 * ch.comm_range)  # edges of 2.26 comm ranges: 2 relays each
    ring, chain = robust_ring(task, ch), robust_chain(task, ch)
    assert len(ring) == 8 and len(chain) == 12
    assert robust_ring(task, ch, max_relays=7) is None
    plan = np.zeros((0, 2))  # a plan that is not robust (none at all): the constructions decide
    got = robust_targets(task, plan, 8, ch)
    assert got is not None and len(got) == 8 and survives_any_loss(task, got, ch)
    assert robust_targets(task, plan, 7, ch) is None
    assert robust_ring(task[:2], ch) is None  # a tour of two is the twin chain


@pytest.mark.parametrize("bad, message", [
    (np.array([[0.0, np.nan], [50.0, 0.0]]), "NaN or inf"),
    (np.zeros((3, 3)), "shape (N, 2)"),
    (np.array([[0.0, 0.0], [1e9, 0.0]]), "over the limit of"),
])
def test_bad_teams_get_one_line_errors(bad: np.ndarray, message: str) -> None:
    ch = ChannelModel(15.0)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        robust_chain(bad, ch)
    if "limit" not in message:
        for f in (lambda: survives_any_loss(bad, np.zeros((0, 2)), ch), lambda: robust_targets(bad, np.zeros((0, 2)), 3, ch),
                  lambda: twin_critical(np.zeros((2, 2)), bad, ch)):
            with pytest.raises(ValueError, match="task_xy|relay_xy"):
                f()


def test_removal_lambda2_is_lambda2_of_the_team_without_each() -> None:
    ch = ChannelModel(15.0)
    rng = np.random.default_rng(3)
    xy = rng.uniform(0.0, 150.0, size=(7, 2))
    got = removal_lambda2(xy, np.array([1, 4, 6]), ch)
    for k, c in enumerate([1, 4, 6]):
        assert got[k] == pytest.approx(algebraic_connectivity(np.delete(xy, c, axis=0), ch), abs=1e-12)


class _Fixed:
    """A planner stand-in that always answers the same relay positions."""

    def __init__(self, relay_xy: np.ndarray) -> None:
        self.relay_xy = relay_xy

    def plan_detailed(self, task_xy, power_dbm=15.0, max_relays=None):
        return SimpleNamespace(relay_xy=self.relay_xy[:max_relays], relays_needed=len(self.relay_xy),
                               input_image=None, output_image=None, image_extent=None)


@pytest.mark.parametrize("n_relay,robust", [(1, False), (3, True)])
def test_the_controller_takes_robust_targets_while_the_relays_allow(n_relay: int, robust: bool) -> None:
    ch = ChannelModel(15.0)
    task, relay = _chain(ch)
    hl = HighLevelController(_Fixed(relay), n_relay, HighLevelConfig(power_dbm=15.0, plan_margin_db=0.0))
    first, start = hl.start(task)
    assert hl.robust is robust
    res = hl.tick(0.5, task, start)
    assert hl.robust is robust and hl.robust_ticks == 2 * int(robust)
    working = np.vstack([res.target_xy, res.spare_xy])
    assert survives_any_loss(task, working, ch) is robust
    off = HighLevelController(_Fixed(relay), n_relay, HighLevelConfig(power_dbm=15.0, plan_margin_db=0.0,
                                                                      robust=False))
    off.start(task)
    assert not off.robust and len(off.tick(0.5, task, start).target_xy) == 1


@pytest.mark.parametrize("relay", [1, 3])
def test_the_default_patrol_is_a_ring_that_survives_a_failure(tmp_path, relay: int) -> None:  # noqa: ANN001
    """The Fig. 8 patrol (5 task robots, 5 relays, 21 dBm): its targets are the ring through the task
    robots at every tick, and a relay failing at 20 s breaks nothing (before the ring, 9 of 15 such
    runs broke for 14-30 s: docs/DESIGN.md, "A ring through the task robots")."""
    from sim.patrol import PatrolConfig, run_patrol

    cfg = PatrolConfig(duration=40.0, failures=((relay, 20.0),), precision="fp32", progress=False,
                       out_dir=tmp_path, overwrite=True, name="ring")
    res = run_patrol(cfg)
    assert res.robust_ticks >= 40  # every tick up to the failure (4 relays left cannot make a ring)
    assert res.tick_robust[: int(20.0 / cfg.plan_dt)].all()
    fb = res.failure_breaks[0]
    assert fb.spare_left and fb.break_s == 0.0
    assert res.feasible_connected_share == 1.0


@pytest.mark.slow
def test_failures_with_a_spare_left_break_the_team_less_often_with_robust_targets(tmp_path) -> None:  # noqa: ANN001
    """On routes nothing was tuned on (seeds 901-912, 3 and 4 task robots at 15 dBm, the MST's need
    plus 3 relays, relay 0 failing at 25 s of 40 s), 1-robust targets turn most failures into
    non-events (docs/DESIGN.md, "1-robust targets": 2 of 24 runs broke with them, 8 without)."""
    from sim.patrol import PatrolConfig, run_patrol
    from sim.world.routes import mst_relay_counts_along, routes_for

    broke = {True: 0, False: 0}
    for seed in range(901, 913):
        for n in (3, 4):
            need = int(max(mst_relay_counts_along(routes_for(n, seed), ChannelModel(15.0), 40.0)))
            for robust in (True, False):
                cfg = PatrolConfig(n_task=n, n_relay=need + 3, power_dbm=15.0, seed=seed, duration=40.0,
                                   failures=((0, 25.0),), robust=robust, precision="fp32", progress=False,
                                   out_dir=tmp_path, overwrite=True, name="r")
                fb = run_patrol(cfg).failure_breaks[0]
                broke[robust] += fb.break_s > 0 and fb.spare_left
    assert broke[True] <= 4 and broke[False] >= broke[True] + 3, broke


def test_loss_safe_counts_the_relays_a_team_can_lose() -> None:
    """A relay alone between two task robots is a cut vertex (0 of 1 safe); a twin pair in its place
    gives 2 of 2; a broken team is not counted; order and translation change nothing."""
    from sim.patrol import loss_safe

    ch = ChannelModel(0.0)
    task, relay = _chain(ch)
    twins = relay + np.array([[0.0, 0.5 * TWIN_M], [0.0, -0.5 * TWIN_M]])
    moved = (task[::-1] + 17.0, twins[::-1] + 17.0)
    safe, working = loss_safe([(task, relay), (task, twins), None, moved], ch)
    assert safe.tolist() == [0, 2, 0, 2] and working.tolist() == [1, 2, 0, 2]


def test_the_patrols_loss_safe_share_is_what_its_recording_gives(tmp_path) -> None:  # noqa: ANN001
    """The summary's loss-safe share (ticks with a spare) equals the count `benchmarks/fault_tolerance.py`
    reads back from the same run's MCAP, and lies in (0, 1] for the hard case's spare relays."""
    import sys
    from pathlib import Path

    from sim.patrol import PatrolConfig, run_patrol

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from fault_tolerance import tally

    res = run_patrol(PatrolConfig(n_relay=8, power_dbm=18.0, duration=20.0, precision="fp32", progress=False,
                                  out_dir=tmp_path, overwrite=True, name="hard"))
    counts = tally(res.paths["mcap"], 8.0)
    assert res.tick_spare.any() and 0.0 < res.loss_safe_share <= 1.0
    assert counts.relays > 0 and res.loss_safe_share == pytest.approx(counts.safe / counts.relays)
