"""The motion layer: the connectivity filter's math, and teams that stay connected while they move."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from controllers.motion import (MotionConfig, clearance_velocity, filter_velocities, nominal_velocity,
                                project_halfspace_balls, smooth_lambda2)
from sim.radio import CONNECTED_TOL, ChannelModel, algebraic_connectivity

CH0 = ChannelModel(0.0)  # d_c = 29.8 m


def _team(rng: np.random.Generator, n: int = 8, half: float = 25.0) -> np.ndarray:
    """A connected random team `(n, 2)`."""
    while True:
        xy = rng.uniform(-half, half, (n, 2))
        if algebraic_connectivity(xy, CH0) > 1e-3:
            return xy


def test_smooth_lambda2_is_a_lower_bound_with_the_right_gradient() -> None:
    rng = np.random.default_rng(3)
    xy = _team(rng)
    h, lam2, grad = smooth_lambda2(xy, CH0, beta=3000.0)
    assert h <= lam2 + 1e-15 and lam2 == pytest.approx(algebraic_connectivity(xy, CH0))
    assert lam2 - h <= np.log(len(xy) - 1) / 3000.0
    eps = 1e-5
    num = np.zeros_like(xy)
    for i in range(len(xy)):
        for d in range(2):
            p, m = xy.copy(), xy.copy()
            p[i, d] += eps
            m[i, d] -= eps
            num[i, d] = (smooth_lambda2(p, CH0, 3000.0)[0] - smooth_lambda2(m, CH0, 3000.0)[0]) / (2 * eps)
    np.testing.assert_allclose(grad, num, atol=1e-8 * max(1.0, np.abs(num).max()))
    # translation moves nothing; a permutation permutes the gradient
    h2, _, g2 = smooth_lambda2(xy + [100.0, -40.0], CH0, 3000.0)
    assert h2 == pytest.approx(h) and np.allclose(g2, grad, atol=1e-12)
    perm = rng.permutation(len(xy))
    h3, _, g3 = smooth_lambda2(xy[perm], CH0, 3000.0)
    assert h3 == pytest.approx(h) and np.allclose(g3, grad[perm], atol=1e-12)


def test_smooth_lambda2_gradient_exists_where_lambda2_is_repeated() -> None:
    square = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0]])  # λ2 = λ3 by symmetry
    h, lam2, grad = smooth_lambda2(square, CH0, 3000.0)
    # symmetric team, symmetric gradient: pulling every corner outward lowers λ2 by the same amount
    out = square - square.mean(axis=0)
    dirs = out / np.linalg.norm(out, axis=1, keepdims=True)
    along = np.einsum("nk,nk->n", grad, dirs)
    assert np.all(along < 0) and np.allclose(along, along[0])
    assert h < lam2


def test_projection_matches_a_generic_qp_solver() -> None:
    rng = np.random.default_rng(11)
    for _ in range(20):
        m = int(rng.integers(1, 7))
        u_nom = rng.normal(0, 4, (m, 2))
        a = rng.normal(0, 1, (m, 2))
        r = 5.0
        b = float(rng.uniform(-1, 1) * r * np.abs(a).sum())
        u, feasible = project_halfspace_balls(u_nom, a, b, r)
        x = cp.Variable((m, 2))
        cons = [cp.sum(cp.multiply(a, x)) >= b] + [cp.norm(x[i]) <= r for i in range(m)]
        prob = cp.Problem(cp.Minimize(cp.sum_squares(x - u_nom)), cons)
        prob.solve(solver=cp.CLARABEL)
        if prob.status == "optimal":
            assert feasible
            assert np.sum((u - u_nom) ** 2) <= prob.value * (1 + 1e-6) + 1e-6
            assert np.sum(a * u) >= b - 1e-6
        assert np.all(np.hypot(u[:, 0], u[:, 1]) <= r + 1e-9)


def test_filter_never_commands_a_relay_past_its_speed_limit() -> None:
    rng = np.random.default_rng(5)
    cfg = MotionConfig(max_speed=4.0)
    for _ in range(50):
        xy = _team(rng, n=7)
        u_nom = rng.normal(0, 10, (4, 2))
        res = filter_velocities(xy[:3], rng.normal(0, 4, (3, 2)), xy[3:], u_nom, CH0, cfg)
        assert np.all(np.hypot(res.u[:, 0], res.u[:, 1]) <= cfg.max_speed + 1e-9)


def test_filter_leaves_a_safe_command_alone() -> None:
    xy = np.array([[-10.0, 0.0], [10.0, 0.0]])
    u_nom = np.array([[0.3, 0.0]])  # a nudge along the line, far from the floor
    res = filter_velocities(xy, np.zeros((2, 2)), np.array([[0.0, 0.0]]), u_nom, CH0)
    assert not res.active and np.allclose(res.u, u_nom)


def _pull_apart(filtered: bool, speed: float = 4.0, until_m: float = 55.0, dt: float = 0.1
                ) -> tuple[np.ndarray, float]:
    """Two task robots driving apart at `speed` m/s (each half of it) with one relay between them
    whose waypoint is somewhere else; single-integrator relay at the filter's commands.
    Returns λ2 at every step and the relay's top speed."""
    cfg = MotionConfig(enabled=filtered)
    task = np.array([[-10.0, 0.0], [10.0, 0.0]])
    vel = np.array([[-speed / 2, 0.0], [speed / 2, 0.0]])
    relay = np.array([[0.0, 2.0]])
    goal = np.array([[0.0, 60.0]])  # e.g. a post of the next plan
    lam, top = [], 0.0
    while task[1, 0] - task[0, 0] < until_m:
        u_nom = nominal_velocity(relay, goal, cfg)
        u = filter_velocities(task, vel, relay, u_nom, CH0, cfg).u
        top = max(top, float(np.hypot(*u[0])))
        relay = relay + dt * u
        task = task + dt * vel
        lam.append(algebraic_connectivity(np.vstack([task, relay]), CH0))
    return np.array(lam), top


def test_two_robots_pulling_apart_stay_connected_with_the_filter_and_break_without() -> None:
    lam_on, top = _pull_apart(True)
    lam_off, _ = _pull_apart(False)
    assert np.all(lam_on > CONNECTED_TOL), lam_on.min()
    assert np.any(lam_off <= CONNECTED_TOL)
    assert top <= MotionConfig().max_speed + 1e-9


def test_clearance_pushes_relays_off_task_robots_and_apart() -> None:
    cfg = MotionConfig()
    relays = np.array([[1.0, 0.0], [-1.5, 0.0], [40.0, 0.0]])
    push = clearance_velocity(relays, np.array([[0.0, 0.0]]), cfg)
    assert push[0, 0] > 0 > push[1, 0]  # away from the task robot at the origin
    assert np.allclose(push[2], 0.0)  # nobody near
    apart = clearance_velocity(np.array([[0.0, 0.0], [1.0, 0.0]]), np.zeros((0, 2)), cfg)
    assert apart[0, 0] < 0 < apart[1, 0]
