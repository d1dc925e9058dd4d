"""Certified transitions between relay configurations (`controllers.transition`) and their use by the
high-level controller when the task robots are held up."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from controllers.high_level import HighLevelConfig, HighLevelController
from controllers.transition import in_step_velocity, staging_goals, transition_certificate
from sim.radio import CONNECTED_TOL, ChannelModel, algebraic_connectivity

CH0 = ChannelModel(0.0)  # d_c = 29.8 m


def _connected_team(rng: np.random.Generator, n: int, half: float) -> np.ndarray:
    while True:
        xy = rng.uniform(-half, half, (n, 2))
        if algebraic_connectivity(xy, CH0) > 1e-3:
            return xy


def test_the_certificate_bounds_lambda2_all_along_the_in_step_motion() -> None:
    """λ2 at every point of the straight in-step motion is at least the certificate, which is at
    most λ2 at either end; it does not depend on the robots' order or where the team stands."""
    rng = np.random.default_rng(11)
    for _ in range(40):
        a, b = _connected_team(rng, 7, 25.0), _connected_team(rng, 7, 25.0) + rng.uniform(-10, 10, 2)
        cert = transition_certificate(a, b, CH0)
        path = [algebraic_connectivity((1 - s) * a + s * b, CH0) for s in np.linspace(0.0, 1.0, 41)]
        assert min(path) >= cert - 1e-12
        assert cert <= min(path[0], path[-1]) + 1e-12
        perm, shift = rng.permutation(7), rng.uniform(-500, 500, 2)
        assert abs(transition_certificate(a[perm] + shift, b[perm] + shift, CH0) - cert) < 1e-12


def test_in_step_velocities_bring_every_relay_at_once_within_the_speed_limit() -> None:
    p = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 5.0]])
    q = np.array([[40.0, 0.0], [10.0, 20.0], [5.0, 5.0]])
    u = in_step_velocity(p, q, max_speed=5.0, k_goal=0.6, arrive_tol=0.5)
    speed = np.hypot(u[:, 0], u[:, 1])
    assert abs(speed.max() - 5.0) < 1e-12
    dist = np.hypot(*(q - p).T)
    np.testing.assert_allclose(speed[dist > 0] / dist[dist > 0], 5.0 / 40.0)  # the same share of the way each
    assert np.all(u[2] == 0.0)


class _Scripted:
    def __init__(self, plans: list[np.ndarray]) -> None:
        self.plans, self.calls = plans, 0

    def plan_detailed(self, task_xy, power_dbm=0.0, max_relays=None):  # noqa: ANN001, ANN201
        xy = self.plans[min(self.calls, len(self.plans) - 1)]
        self.calls += 1
        return SimpleNamespace(relay_xy=xy[:max_relays], relays_needed=len(xy), input_image=None, output_image=None,
                               image_extent=None)


def test_held_up_task_robots_make_the_relays_stage_instead_of_chasing_an_unreachable_plan() -> None:
    """Three task robots joined by a star of relays; the next plan joins them by a V instead, which
    no in-step motion from the star reaches connected. Moving freely the plan is taken as it is;
    once the task robots have been waiting, the waypoints are a staging configuration whose
    motion from here is certified connected."""
    tasks = np.array([[-40.0, 0.0], [40.0, 0.0], [0.0, -40.0]])
    star = np.array([[-20.0, 0.0], [20.0, 0.0], [0.0, 0.0], [0.0, -20.0]])
    vee = np.array([[-20.0, -20.0], [20.0, -20.0], [-30.0, -30.0], [30.0, -30.0]])
    assert algebraic_connectivity(np.vstack([tasks, vee]), CH0) > CONNECTED_TOL  # the plan connects...
    floor = HighLevelConfig().certify_floor
    for stalled in (False, True):
        hl = HighLevelController(_Scripted([star, vee]), 4,
                                 HighLevelConfig(power_dbm=0.0, keep_ratio=0.0, plan_margin_db=0.0, robust=False))
        _, start = hl.start(tasks)
        np.testing.assert_allclose(start, star)
        res = hl.tick(0.5, tasks, start, stalled=stalled)
        cert = transition_certificate(np.vstack([tasks, start]), np.vstack([tasks, hl.goal_xy]), CH0)
        assert hl.staging == stalled
        if stalled:
            assert cert >= floor and algebraic_connectivity(np.vstack([tasks, hl.goal_xy]), CH0) > floor
            assert len(res.target_xy) + len(res.spare_xy) == 4 and hl.staged_ticks == 1
        else:
            assert cert < floor  # ...but not from here: taken as planned while nobody waits
            np.testing.assert_allclose(np.sort(res.target_xy, axis=0), np.sort(vee, axis=0))


def test_staging_goals_need_the_team_to_fit_the_relays() -> None:
    tasks = np.array([[-200.0, 0.0], [200.0, 0.0]])  # 400 m at d_c 29.8 m: far more than 2 relays
    assert staging_goals(tasks, np.zeros((2, 2)), np.ones(2, bool), CH0) is None
