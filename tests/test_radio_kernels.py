"""The compiled kernels (numba) agree with the NumPy code they replace, and with the physics it implements."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controllers import avoidance, drive, expert, motion
from controllers.avoidance import AvoidConfig, avoid, avoid_numpy
from controllers.convae import extract
from controllers.drive import DriveConfig, track, track_velocity
from controllers.motion import (MotionConfig, _project_numpy, project_halfspace_balls, smooth_lambda2,
                                smooth_lambda2_numpy, stopping_lambda2)
from sim import jit, radio_kernels
from sim.radio import (ChannelModel, adjacency, algebraic_connectivity, batch_algebraic_connectivity, laplacian,
                       lambda2_gradient_numpy, lambda2_gradient_unchecked)

pytestmark = pytest.mark.skipif(not jit.ENABLED, reason="numba is off (RELAYNET_NO_NUMBA) or missing")


def _teams(seed: int, count: int = 40) -> list[tuple[np.ndarray, ChannelModel]]:
    """Random teams of 2-20 robots at powers from -5 to 24 dBm, spread from tight to broken."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        ch = ChannelModel(float(rng.uniform(-5.0, 24.0)))
        n = int(rng.integers(2, 21))
        out.append((rng.uniform(0.0, rng.uniform(0.3, 1.5) * ch.cutoff_distance * np.sqrt(n), (n, 2)), ch))
    return out


def _seeded_teams(seed: int, count: int, min_task: int, spread: float
                  ) -> list[tuple[np.ndarray, np.ndarray, ChannelModel]]:
    """(task team `(N, 2)`, its MST seed `(K, 2)`, channel): N from `min_task` to 8 at 0-20 dBm,
    spread over `spread` times the range per sqrt(N)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        ch = ChannelModel(float(rng.uniform(0.0, 20.0)))
        n = int(rng.integers(min_task, 9))
        task = rng.uniform(0.0, spread * ch.comm_range * np.sqrt(n), (n, 2))
        out.append((task, expert.mst_seed(task, ch), ch))
    return out


def test_lambda2_and_its_gradient_match_numpy() -> None:
    for xy, ch in _teams(1):
        lam, grad = lambda2_gradient_unchecked(xy, ch)
        lam_ref, grad_ref = lambda2_gradient_numpy(xy, ch)
        assert lam == pytest.approx(lam_ref, abs=1e-12)
        assert algebraic_connectivity(xy, ch) == pytest.approx(np.linalg.eigvalsh(laplacian(adjacency(xy, ch)))[1],
                                                               abs=1e-12)
        if len(xy) == 2 or lam > 1e-6 and np.diff(np.linalg.eigvalsh(laplacian(adjacency(xy, ch))))[1] > 1e-6:  # simple λ2
            np.testing.assert_allclose(grad, grad_ref, atol=1e-12 + 1e-9 * np.abs(grad_ref).max())


def test_smooth_bound_matches_numpy_and_is_invariant_to_order_and_translation() -> None:
    rng = np.random.default_rng(2)
    for xy, ch in _teams(3):
        for beta, margin in ((3000.0, 0.0), (1e5, 1.5), (50.0, 4.0)):
            h, lam, g = smooth_lambda2(xy, ch, beta, margin)
            h_ref, lam_ref, g_ref = smooth_lambda2_numpy(xy, ch, beta, margin)
            assert (h, lam) == pytest.approx((h_ref, lam_ref), abs=1e-12)
            np.testing.assert_allclose(g, g_ref, atol=1e-12 + 1e-8 * np.abs(g_ref).max())
        perm = rng.permutation(len(xy))
        h2, lam2, g2 = smooth_lambda2(xy[perm] + rng.normal(0, 500, 2), ch, 3000.0)
        h, lam, g = smooth_lambda2(xy, ch, 3000.0)
        assert (h2, lam2) == pytest.approx((h, lam), abs=1e-10)
        np.testing.assert_allclose(g2, g[perm], atol=1e-10 + 1e-6 * np.abs(g).max())


def test_smooth_bound_gradient_matches_finite_differences_on_a_symmetric_team() -> None:
    """A square of four robots has a repeated λ2: the bound's gradient is still the derivative of h."""
    ch = ChannelModel(0.0)
    xy = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0]]) + [[0.3, -0.2], [0, 0], [0, 0], [0, 0]]
    h, _, g = smooth_lambda2(xy, ch, 3000.0)
    eps = 1e-6
    for i in range(4):
        for k in range(2):
            d = np.zeros_like(xy)
            d[i, k] = eps
            fd = (smooth_lambda2(xy + d, ch, 3000.0)[0] - smooth_lambda2(xy - d, ch, 3000.0)[0]) / (2 * eps)
            assert g[i, k] == pytest.approx(fd, rel=1e-4, abs=1e-9)


def test_guard_bound_and_braking_paths_match_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(4)
    cfg = MotionConfig()
    cases = []
    for xy, ch in _teams(5, 30):
        yaw = rng.uniform(-np.pi, np.pi, len(xy))
        v = rng.uniform(-2.0, 6.0, len(xy))
        cases.append((xy, yaw, v, ch, stopping_lambda2(xy, yaw, v, ch, cfg)))
        paths = xy[None] + rng.normal(0, 3, (9, *xy.shape))
        assert radio_kernels.min_lambda2(paths, ch.kernel_constants(), 1.5) == pytest.approx(
            batch_algebraic_connectivity(paths, ch, 1.5).min(), abs=1e-12)
    monkeypatch.setattr(jit, "ENABLED", False)
    for xy, yaw, v, ch, fast in cases:
        assert fast == pytest.approx(stopping_lambda2(xy, yaw, v, ch, cfg), abs=1e-12)


def test_avoidance_choice_matches_numpy() -> None:
    rng = np.random.default_rng(6)
    cfg = AvoidConfig()
    for _ in range(500):
        m, o = int(rng.integers(1, 12)), int(rng.integers(0, 12))
        relay_xy, other_xy = rng.uniform(0, 30, (m, 2)), rng.uniform(0, 30, (o, 2))
        u = rng.normal(0, 3, (m, 2)) * (rng.random((m, 1)) > 0.2)  # some relays parked
        relay_vel, other_vel = rng.normal(0, 2, (m, 2)), rng.normal(0, 3, (o, 2))
        np.testing.assert_allclose(avoid(relay_xy, u, relay_vel, other_xy, other_vel, 5.0, cfg),
                                   avoid_numpy(relay_xy, u, relay_vel, other_xy, other_vel, 5.0, cfg), atol=1e-12)


def test_quasi_newton_takes_the_same_steps_compiled_and_in_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """The same steps up to the order of a few sums: the paths agree to rounding over ten steps; over
    a hundred, rounding can tip a line search the other way, so only the optimum reached must agree."""
    problems = [(task, seed, ch) for task, seed, ch in _seeded_teams(7, 20, 3, 2.5) if len(seed)]
    assert len(problems) >= 10
    short, long = expert.ExpertConfig(max_iters=10), expert.ExpertConfig(max_iters=120)
    fast = [(expert._quasi_newton(t, s, c, short, []), expert._quasi_newton(t, s, c, long, [])) for t, s, c in problems]
    monkeypatch.setattr(jit, "ENABLED", False)
    for (task, seed, ch), ((z10, its10), (z, _)) in zip(problems, fast):
        z10_ref, its10_ref = expert._quasi_newton(task, seed, ch, short, [])
        assert its10 == its10_ref
        np.testing.assert_allclose(z10, z10_ref, atol=1e-6)
        z_ref, _ = expert._quasi_newton(task, seed, ch, long, [])
        lam, lam_ref = (algebraic_connectivity(np.vstack([task, r]), ch) for r in (z, z_ref))
        assert lam == pytest.approx(lam_ref, rel=1e-3)
        assert lam >= algebraic_connectivity(np.vstack([task, seed]), ch)


def test_numba_can_be_switched_off() -> None:
    code = "import sim.jit, sim.radio as r, numpy as np; assert not sim.jit.ENABLED; " \
           "print(r.algebraic_connectivity(np.array([[0.0, 0.0], [10.0, 0.0]]), r.ChannelModel()))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "RELAYNET_NO_NUMBA": "1"}, cwd=Path(__file__).parents[1])
    assert float(out.stdout) > 0.0


def test_projection_matches_numpy() -> None:
    """Closed form, bisection and infeasible cases alike (`controllers.motion.project_halfspace_balls`)."""
    rng = np.random.default_rng(8)
    kinds = set()
    for _ in range(400):
        m, n = int(rng.integers(0, 8)), int(rng.integers(0, 8))
        u_nom, a = rng.normal(0, 3, (m, 2)), rng.normal(0, 1, (m, 2)) * (rng.random((m, 1)) > 0.1)
        c, w = rng.normal(0, 1, n), rng.uniform(0.1, 10, n)
        s_nom = rng.uniform(0, 1.5, n)
        s_lo, s_hi = np.minimum(s_nom, rng.uniform(0, 1, n)), np.maximum(s_nom, rng.uniform(1, 2, n))
        b, r = float(rng.normal(0, 10)), float(rng.uniform(0.5, 6))
        fast = project_halfspace_balls(u_nom, a, b, r, c, w, s_nom, s_lo, s_hi)
        ref = _project_numpy(u_nom, a, b, r, c, w, s_nom, s_lo, s_hi, 60)
        assert fast.feasible == ref.feasible
        np.testing.assert_allclose(fast.u, ref.u, atol=1e-7)
        np.testing.assert_allclose(fast.s, ref.s, atol=1e-7)
        kinds.add(ref.feasible)
    assert kinds == {True, False}


def test_pruning_keeps_the_same_relays_compiled_and_in_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(9)
    cases = []
    for task, seed, ch in _seeded_teams(9, 60, 2, 2.0):
        relays = np.vstack([seed, rng.uniform(task.min(0), task.max(0), (int(rng.integers(0, 6)), 2))])  # some spare
        order = rng.permutation(len(relays)) if rng.random() < 0.5 else None
        cases.append((task, relays, ch, order, extract.prune_mask(task, relays, ch, order)))
    monkeypatch.setattr(jit, "ENABLED", False)
    pruned = 0
    for task, relays, ch, order, keep in cases:
        np.testing.assert_array_equal(keep, extract.prune_mask(task, relays, ch, order))
        pruned += int((~keep).sum())
    assert pruned > 0


def test_drive_laws_match_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(10)
    cfg = DriveConfig()
    cases = []
    for _ in range(300):
        r = int(rng.integers(1, 12))
        xy, goal = rng.uniform(-20, 20, (r, 2)), rng.uniform(-20, 20, (r, 2))
        near = rng.random(r) < 0.2
        goal[near] = xy[near] + rng.normal(0, 0.3, (int(near.sum()), 2))  # some within arrive_tol
        yaw, v = rng.uniform(-4, 4, r), rng.uniform(-3, 7, r)
        ref = None if rng.random() < 0.4 else rng.uniform(0, 5, r) * (rng.random(r) < 0.7)
        off = None if ref is None else rng.uniform(0, 6, r) * (rng.random(r) < 0.7)
        vel = rng.normal(0, 3, (r, 2)) * (rng.random((r, 1)) < 0.8)
        cases.append((xy, yaw, v, goal, ref, off, vel, track(xy, yaw, v, goal, cfg, 0.1, ref, off),
                      track_velocity(yaw, v, vel, cfg, 0.1)))
    monkeypatch.setattr(jit, "ENABLED", False)
    for xy, yaw, v, goal, ref, off, vel, fast, fast_vel in cases:
        for a, b in ((fast, track(xy, yaw, v, goal, cfg, 0.1, ref, off)), (fast_vel, track_velocity(yaw, v, vel, cfg, 0.1))):
            for x, y in ((a.v, b.v), (a.omega, b.omega), (a.wheel, b.wheel)):
                np.testing.assert_allclose(x, y, atol=1e-12)


def test_precompile_compiles_every_kernel_the_loop_calls() -> None:
    from controllers.precompile import precompile

    assert precompile()
    kernels = [radio_kernels.lambda2_gradient, radio_kernels.smooth_lambda2, radio_kernels.stretched_lambda2,
               radio_kernels.min_lambda2, motion._project_loops, avoidance._avoid_loops, drive._track_loops,
               drive._track_velocity_loops, expert._quasi_newton_loops, extract._prune_loops]
    assert all(k.signatures for k in kernels)


def test_a_long_first_compile_says_what_the_wait_is_for(monkeypatch: pytest.MonkeyPatch) -> None:
    import io
    import time

    from controllers import precompile as pc

    out = io.StringIO()
    monkeypatch.setattr(pc, "precompile", lambda: time.sleep(0.3) or True)
    assert pc.precompile_with_notice("sim.patrol", after_s=0.05, stream=out)
    assert out.getvalue().startswith("sim.patrol: compiling the numba kernels")
    quiet = io.StringIO()
    monkeypatch.setattr(pc, "precompile", lambda: True)
    assert pc.precompile_with_notice("sim.patrol", after_s=0.2, stream=quiet)
    time.sleep(0.3)
    assert quiet.getvalue() == ""  # cached: nothing to say


def test_a_numba_that_cannot_compile_switches_every_kernel_off(monkeypatch: pytest.MonkeyPatch) -> None:
    from controllers import precompile as pc

    def broken() -> bool:
        raise RuntimeError("no LLVM here")

    monkeypatch.setattr(jit, "ENABLED", True)  # restored after the test
    monkeypatch.setattr(pc.motion, "precompile", broken)
    assert not pc.precompile()
    assert not jit.ENABLED
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 4.0]])
    lam, grad = lambda2_gradient_unchecked(xy, ChannelModel())  # the NumPy path now
    assert lam == pytest.approx(lambda2_gradient_numpy(xy, ChannelModel())[0])


def _both(monkeypatch: pytest.MonkeyPatch, fn, *args, **kwargs):  # noqa: ANN001, ANN202
    """fn(*args, **kwargs) compiled, then with the NumPy paths."""
    fast = fn(*args, **kwargs)
    with monkeypatch.context() as m:
        m.setattr(jit, "ENABLED", False)
        return fast, fn(*args, **kwargs)


def test_control_step_geometry_is_the_numpy_arithmetic_to_the_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """The per-step kernels without transcendental functions give the NumPy paths' exact numbers
    (so compiling them leaves a patrol the same run), on crowded teams where every rule acts."""
    from controllers.traffic import headway_scale
    from sim.world.routes import off_street, seeded_routes
    rng = np.random.default_rng(11)
    cfg = MotionConfig()
    for _ in range(300):
        n, m = int(rng.integers(1, 9)), int(rng.integers(1, 9))
        task, relay = rng.uniform(0, 25, (n, 2)), rng.uniform(0, 25, (m, 2))
        relay[rng.random(m) < 0.2] = task[0]  # a relay on a task robot: the clearance's zero-distance case
        yaw = rng.uniform(-np.pi, np.pi, m)
        heading = rng.normal(size=(n, 2))
        heading /= np.linalg.norm(heading, axis=1, keepdims=True)
        goal = relay + rng.normal(0, 4, (m, 2)) * (rng.random((m, 1)) > 0.3)
        for fn, args in ((motion.nominal_velocity, (relay, goal, cfg)), (motion.clearance_velocity, (relay, task, cfg)),
                         (headway_scale, (task, heading)), (avoidance.heading_into, (relay, yaw, rng.normal(1, 2, m)))):
            fast, ref = _both(monkeypatch, fn, *args)
            assert fast.dtype == ref.dtype and np.array_equal(fast, ref), fn.__name__
    xy = rng.uniform(-260, 260, (3000, 2))
    xy[:1000] = np.round(xy[:1000] / 97.5) * 97.5 + rng.normal(0, 8, (1000, 2))  # near streets and crossings
    fast, ref = _both(monkeypatch, off_street, xy)
    assert np.array_equal(fast, ref)
    routes = seeded_routes(6, 3)
    for s in rng.uniform(-3000, 3000, (200, 6)):
        fast, ref = _both(monkeypatch, routes.point_at, s)
        assert np.array_equal(fast, ref)


def test_the_connectivity_filter_matches_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    from dataclasses import replace
    rng = np.random.default_rng(12)
    configs = (MotionConfig(), replace(MotionConfig(), task_yield=False), replace(MotionConfig(), max_lag_s=5.0),
               replace(MotionConfig(), enabled=False))
    for k, (xy, ch) in enumerate(_teams(13, 60)):
        n = int(rng.integers(1, len(xy)))
        task, relay = xy[:n], xy[n:]
        kwargs = {} if k % 4 == 0 else dict(
            relay_vel=rng.normal(0, 2, relay.shape), task_vel_meas=rng.normal(0, 2, task.shape),
            task_lag=rng.uniform(-1, 30, n), task_scale_max=rng.uniform(0, 1.2, n))
        args = (task, rng.normal(0, 4, task.shape), relay, rng.normal(0, 4, relay.shape), ch, configs[k % 4])
        fast, ref = _both(monkeypatch, motion.filter_velocities, *args, **kwargs)
        np.testing.assert_allclose(fast.u, ref.u, atol=1e-9)
        np.testing.assert_allclose(fast.task_scale, ref.task_scale, atol=1e-9)
        np.testing.assert_allclose(fast.task_effect, ref.task_effect, rtol=1e-9, atol=1e-15)
        assert (fast.h, fast.lambda2) == pytest.approx((ref.h, ref.lambda2), rel=1e-9, abs=1e-15)
        assert (fast.active, fast.feasible) == (ref.active, ref.feasible)


def test_the_guards_first_check_matches_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled check of the filtered commands picks what the NumPy guard picks."""
    cfg, dc = MotionConfig(), DriveConfig()
    rng = np.random.default_rng(14)
    chosen = set()
    for xy, ch in _teams(15, 60):
        n = max(1, len(xy) // 2)
        m = len(xy) - n
        yaw, v = rng.uniform(-np.pi, np.pi, len(xy)), rng.uniform(-1, 6, len(xy))
        go = track(xy[:n], yaw[:n], v[:n], xy[:n] + rng.normal(0, 9, (n, 2)), dc, 0.1)
        rel = track(xy[n:], yaw[n:], v[n:], xy[n:] + rng.normal(0, 9, (m, 2)), dc, 0.1)
        args = (xy, yaw, v[:n], v[n:], go, rel, np.ones(n), rng.normal(0, 1, n), np.zeros(n), ch, cfg, dc, 0.1)
        fast, ref = _both(monkeypatch, motion.guard_commands, *args)
        for a, b in zip(fast[:2], ref[:2]):
            assert np.array_equal(a.v, b.v) and np.array_equal(a.omega, b.omega)
        assert np.array_equal(fast[2], ref[2])
        chosen.add(fast[0] is go)
    assert chosen == {True, False}  # both the pass and the fall-back to braking were checked


def test_contacts_are_counted_as_numpy_counts_them(monkeypatch: pytest.MonkeyPatch) -> None:
    from sim.world.scene import count_contacts
    rng = np.random.default_rng(16)
    geom_robot = np.array([-1, -1, 0, 0, 3, 3, 7, -1], dtype=np.int64)  # ground, a building, robots 0, 3, 7
    building = np.array([False, True, False, False, False, False, False, True])
    for _ in range(200):
        pairs = rng.integers(0, 8, (int(rng.integers(1, 30)), 2)).astype(np.int32)
        fast, ref = _both(monkeypatch, count_contacts, pairs, geom_robot, building)
        assert fast == ref
    assert count_contacts(np.array([[2, 4], [3, 2], [4, 1], [0, 6]], dtype=np.int32), geom_robot, building) == (1, 1)
