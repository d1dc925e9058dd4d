"""Robots kept apart inside the connectivity filter (`controllers.separation`).

Properties: two relays driven head-on close no faster than the distance barrier allows with it
and at full speed without it; the QP is the filter's own closed-form projection where no pair is
close; its output meets every pair constraint and the speed bounds on random crowded teams, and
the λ2 barrier wherever the pairs leave room for it; the compiled check is the NumPy one.
"""

from __future__ import annotations

import numpy as np
import pytest

from controllers import separation
from controllers.motion import MotionConfig, filter_velocities, project_halfspace_balls
from sim.radio import ChannelModel

CH = ChannelModel(15.0)


def _closing(res_u: np.ndarray, xy: np.ndarray) -> float:
    """How fast relays 0 and 1 at `xy` `(2, 2)` approach each other under `res_u` `(2, 2)` (m/s)."""
    d = xy[0] - xy[1]
    return -float(d @ (res_u[0] - res_u[1])) / float(np.hypot(*d))


@pytest.mark.parametrize("on", [True, False])
def test_two_relays_driven_head_on_close_no_faster_than_the_distance_barrier(on: bool) -> None:
    cfg = MotionConfig(separation=on)
    task = np.array([[-40.0, 0.0], [40.0, 0.0]])  # in range of both relays: the barrier is slack
    relay = np.array([[-2.0, 0.0], [2.0, 0.0]])
    u_nom = np.array([[5.0, 0.0], [-5.0, 0.0]])  # straight at each other
    res = filter_velocities(task, np.zeros((2, 2)), relay, u_nom, CH, cfg)
    allowed = cfg.sep_gamma * (4.0 - cfg.sep_min_m)
    if on:
        assert _closing(res.u, relay) <= allowed + 1e-6
        assert res.active
    else:
        assert _closing(res.u, relay) == pytest.approx(10.0)


def test_the_qp_is_the_closed_form_projection_where_no_pair_is_close() -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        m, n = int(rng.integers(1, 6)), int(rng.integers(1, 4))
        u_nom = rng.normal(0, 4, (m, 2))
        a, c = rng.normal(0, 1, (m, 2)), rng.normal(0, 1, n)
        norm = np.sqrt(np.sum(a * a) + c @ c)
        a, c = a / norm, c / norm
        b = float(rng.uniform(-3, 3))
        w, s_nom = rng.uniform(1, 50, n), np.ones(n)
        s_lo, s_hi = np.zeros(n), np.ones(n)
        relay = 100.0 * np.arange(m)[:, None] * np.array([[1.0, 0.0]])  # 100 m apart: no pair
        task = 100.0 * np.arange(n)[:, None] * np.array([[0.0, 1.0]]) + [0.0, 50.0]
        ref = project_halfspace_balls(u_nom, a, b, 5.0, c=c, w=w, s_nom=s_nom, s_lo=s_lo, s_hi=s_hi)
        out = separation.project_apart(u_nom, relay, task, rng.normal(0, 4, (n, 2)), (a, c, b), 5.0, w, s_nom,
                                       s_lo, s_hi, 6.0, 1.5, 1.0)
        assert out is not None
        u, s = out
        if ref.feasible:
            assert float(np.sum(a * u) + c @ s) >= b - 1e-4  # the λ2 row met
            np.testing.assert_allclose(u, ref.u, atol=2e-4)
            np.testing.assert_allclose(s, ref.s, atol=2e-4)


def test_the_filter_keeps_every_pair_apart_on_crowded_teams() -> None:
    rng = np.random.default_rng(8)
    cfg = MotionConfig()
    for _ in range(40):
        n, m = int(rng.integers(2, 6)), int(rng.integers(2, 7))
        task = rng.uniform(0, 60, (n, 2))
        relay = rng.uniform(0, 30, (m, 2))  # crowded: several pairs within 6 m
        task_vel = rng.normal(0, 3, (n, 2))
        res = filter_velocities(task, task_vel, relay, rng.normal(0, 5, (m, 2)), CH, cfg)
        assert np.all(np.hypot(res.u[:, 0], res.u[:, 1]) <= cfg.max_speed + 1e-9)
        assert np.all((res.task_scale >= -1e-9) & (res.task_scale <= 1.0 + 1e-9))
        pairs = separation.close_pairs(relay, task, cfg.sep_range_m)
        if not (len(pairs[0]) or len(pairs[2])):
            continue
        g_u, g_s, rhs, dist = separation._pair_rows(relay, task, task_vel, pairs, cfg.sep_min_m, cfg.sep_gamma)
        if np.any(dist < cfg.sep_min_m):
            continue  # already overlapping: the QP may have no room (the filter's own result stands)
        lhs = np.einsum("kmd,md->k", g_u, res.u) + g_s @ res.task_scale
        assert np.all(lhs >= rhs - 1e-4), (lhs - rhs).min()


def test_the_compiled_pair_check_is_the_numpy_one(monkeypatch: pytest.MonkeyPatch) -> None:
    from conftest import twins_agree

    def draw(rng: np.random.Generator) -> tuple[tuple, dict]:
        n, m = int(rng.integers(0, 5)), int(rng.integers(1, 6))
        return (rng.normal(0, 4, (m, 2)), rng.uniform(0, 1, n), rng.uniform(0, 12, (m, 2)), rng.uniform(0, 12, (n, 2)),
                rng.normal(0, 4, (n, 2)), 6.0, 1.5, 1.0), {}

    assert set(twins_agree(monkeypatch, separation.violated, draw, seed=4)) == {True, False}
