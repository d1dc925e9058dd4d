"""The motion layer: the connectivity filter's math, and teams that stay connected while they move."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from controllers.motion import (MotionConfig, after_step, clearance_velocity, filter_velocities, guarded_choice,
                                nominal_velocity, project_halfspace_balls, smooth_lambda2, stopping_lambda2)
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
        p = project_halfspace_balls(u_nom, a, b, r)
        u, feasible = p.u, p.feasible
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
    cfg = MotionConfig(enabled=filtered, task_yield=False)  # the relay alone holds the team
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


def test_projection_with_task_scales_matches_a_generic_qp_solver() -> None:
    rng = np.random.default_rng(12)
    for _ in range(20):
        m, n = int(rng.integers(0, 5)), int(rng.integers(1, 5))
        u_nom, a = rng.normal(0, 4, (m, 2)), rng.normal(0, 1, (m, 2))
        c, w = rng.normal(0, 2, n), rng.uniform(0.5, 20, n)
        s_nom = rng.uniform(1.0, 1.25, n)
        r = 5.0
        b = float(rng.uniform(-1, 1) * (r * np.abs(a).sum() + np.abs(c).sum()))
        p = project_halfspace_balls(u_nom, a, b, r, c=c, w=w, s_nom=s_nom, s_lo=np.zeros(n), s_hi=np.full(n, 1.25))
        x, sv = cp.Variable((max(m, 1), 2)), cp.Variable(n)
        lhs = (cp.sum(cp.multiply(a, x[:m])) if m else 0) + c @ sv
        cons = [lhs >= b, sv >= 0, sv <= 1.25] + [cp.norm(x[i]) <= r for i in range(m)]
        obj = (cp.sum_squares(x[:m] - u_nom) if m else 0) + cp.sum(cp.multiply(w, cp.square(sv - s_nom)))
        prob = cp.Problem(cp.Minimize(obj), cons)
        prob.solve(solver=cp.CLARABEL)
        assert np.all((p.s >= -1e-12) & (p.s <= 1.25 + 1e-12))
        if prob.status == "optimal":
            assert p.feasible
            ours = np.sum((p.u - u_nom) ** 2) + np.sum(w * (p.s - s_nom) ** 2)
            assert ours <= prob.value * (1 + 1e-6) + 1e-6
            assert np.sum(a * p.u) + c @ p.s >= b - 1e-6


def _diverge(yield_: bool, seconds: float = 20.0, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray, float]:
    """Two task robots on routes that drive them apart at 4 m/s each, no relays; single
    integrators at the filter's scales. Returns λ2 and the scales at every step, and the final gap."""
    cfg = MotionConfig(task_yield=yield_, guard=False)
    task = np.array([[-2.0, 0.0], [2.0, 0.0]])
    route_vel = np.array([[-4.0, 0.0], [4.0, 0.0]])
    lam, scales, moving = [], [], route_vel
    for _ in range(int(seconds / dt)):
        f = filter_velocities(task, route_vel, np.zeros((0, 2)), np.zeros((0, 2)), CH0, cfg, task_vel_meas=moving)
        moving = f.task_scale[:, None] * route_vel
        task = task + dt * f.task_scale[:, None] * route_vel
        lam.append(algebraic_connectivity(task, CH0))
        scales.append(f.task_scale)
    return np.array(lam), np.array(scales), float(task[1, 0] - task[0, 0])


def test_task_robots_yield_only_when_their_motion_would_break_the_team() -> None:
    lam_on, s_on, gap = _diverge(True)
    lam_off, _, _ = _diverge(False)
    assert np.all(lam_on > CONNECTED_TOL), lam_on.min()
    assert np.any(lam_off <= CONNECTED_TOL)
    assert gap > CH0.cutoff_distance - 2.0  # they use the range they have...
    assert s_on[-1].max() < 0.05  # ...and wait at its edge


def test_stopping_lambda2_follows_the_braking_distance() -> None:
    cfg = MotionConfig(guard_margin_m=0.0, guard_samples=64)
    dc = CH0.cutoff_distance
    xy = np.array([[0.0, 0.0], [dc - 10.0, 0.0]])
    # robot 1 drives away at 6 m/s: it stops 6² / (2 a) = 11.25 m on, past d_c
    away = stopping_lambda2(xy, np.array([0.0, 0.0]), np.array([0.0, 6.0]), CH0, cfg)
    slow = stopping_lambda2(xy, np.array([0.0, 0.0]), np.array([0.0, 5.0]), CH0, cfg)  # 7.8 m: inside
    toward = stopping_lambda2(xy, np.array([0.0, np.pi]), np.array([0.0, 6.0]), CH0, cfg)
    assert away <= CONNECTED_TOL < slow
    assert toward > algebraic_connectivity(xy, CH0) * 0.999  # closing in only helps
    assert stopping_lambda2(xy, np.zeros(2), np.zeros(2), CH0, cfg) == pytest.approx(
        algebraic_connectivity(xy, CH0), rel=1e-9)


def test_after_step_drives_exact_unicycle_arcs() -> None:
    xy, yaw = np.zeros((2, 2)), np.zeros(2)
    nxt, nyaw = after_step(xy, yaw, np.array([2.0, np.pi]), np.array([0.0, np.pi]), 1.0)
    assert np.allclose(nxt[0], [2.0, 0.0])
    assert np.allclose(nxt[1], [0.0, 2.0])  # half a circle of radius 1
    assert nyaw[1] == pytest.approx(np.pi)


def test_guard_picks_the_first_command_after_which_braking_stays_connected() -> None:
    cfg = MotionConfig()
    dc = CH0.cutoff_distance
    xy, yaw = np.array([[0.0, 0.0], [dc - 6.0, 0.0]]), np.zeros(2)
    run = (np.array([0.0, 6.0]), np.zeros(2))  # robot 1 races away
    stop = (np.array([0.0, 0.0]), np.zeros(2))
    assert guarded_choice(xy, yaw, [run, stop], CH0, cfg, 0.1, broken=1) == 1
    assert guarded_choice(xy, yaw, [stop, run], CH0, cfg, 0.1, broken=1) == 0
    far = np.array([[0.0, 0.0], [2 * dc, 0.0]])  # already broken: wait for the relays
    assert guarded_choice(far, yaw, [run, stop], CH0, cfg, 0.1, broken=1) == 1


def test_stopping_lambda2_never_passes_a_path_that_the_dense_samples_fail() -> None:
    """The one-eigvalsh lower bound it tries first must never pass a braking path that breaks."""
    rng = np.random.default_rng(21)
    cfg = MotionConfig(guard_margin_m=0.0)
    for _ in range(200):
        xy = _team(rng, n=6, half=15.0)
        yaw, v = rng.uniform(-np.pi, np.pi, 6), rng.uniform(0, 6, 6)
        fast = stopping_lambda2(xy, yaw, v, CH0, cfg)
        if fast >= 2 * CONNECTED_TOL:
            # the exact paths, sampled 200 times
            t = np.linspace(0, v.max() / cfg.guard_decel, 200)[:, None]
            tt = np.minimum(t, v / cfg.guard_decel)
            along = v * tt - 0.5 * cfg.guard_decel * tt * tt
            path = xy[None] + along[:, :, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)[None]
            lows = [algebraic_connectivity(p, CH0) for p in path]
            assert min(lows) >= 2 * CONNECTED_TOL * 0.999, (fast, min(lows))


def _at_the_guards_floor() -> tuple[np.ndarray, float]:
    """Two task robots with relay 0 halfway between them, stretched until the guard's λ2 (every
    distance `guard_margin_m` longer) of the team at rest is just above its floor; relay 1 sits
    near task robot 0, where it is not needed. Returns (team `(4, 2)`, separation m)."""
    cfg, floor = MotionConfig(), 2 * CONNECTED_TOL
    lo, hi = 10.0, 2 * CH0.cutoff_distance

    def team(d: float) -> np.ndarray:
        return np.array([[0.0, 0.0], [d, 0.0], [d / 2, 0.0], [-3.0, 0.0]])

    for _ in range(60):  # bisection on the separation: guard λ2 at rest == 1.01 floor
        mid = 0.5 * (lo + hi)
        g = stopping_lambda2(team(mid), np.zeros(4), np.zeros(4), CH0, cfg)
        lo, hi = (mid, hi) if g > 1.01 * floor else (lo, mid)
    return team(lo), lo


def test_at_the_guards_floor_a_free_relay_slides_on_where_the_guard_alone_would_freeze_everyone() -> None:
    """The stuck relay (0, bridging the task robots) wants to leave north; the free one (1) wants
    to go west. The guard alone rejects the pair's command and keeps everyone braking, step after
    step; with the slide, relay 1 goes on while relay 0 holds, and the team's braking path stays
    above the floor all along."""
    from controllers.drive import DriveConfig, track_velocity
    from controllers.motion import guard_commands, slide_velocity

    cfg, drive, dt, floor = MotionConfig(), DriveConfig(), 0.1, 2 * CONNECTED_TOL
    xy, _ = _at_the_guards_floor()
    yaw = np.array([0.0, 0.0, np.pi / 2, np.pi])  # relay 0 faces north, relay 1 west
    u = np.array([[0.0, 5.0], [-5.0, 0.0]])  # what the filter asks of the relays
    zeros = np.zeros(2)
    stay = track_velocity(zeros, zeros, np.zeros((2, 2)), drive, dt)
    for use_slide in (False, True):
        p, h, v = xy.copy(), yaw.copy(), np.zeros(4)
        for _ in range(50):
            rel = track_velocity(h[2:], v[2:], u, drive, dt)

            def slide() -> object:
                s = slide_velocity(p, 2, h[2:], v[2:], u, CH0, cfg, drive, dt)
                return track_velocity(h[2:], v[2:], s, drive, dt)

            go, r, _ = guard_commands(p, h, v[:2], v[2:], stay, rel, np.ones(2), -np.ones(2), zeros, CH0, cfg,
                                      drive, dt, [slide] if use_slide else ())
            v_cmd, om = np.concatenate([go.v, r.v]), np.concatenate([go.omega, r.omega])
            p, h = after_step(p, h, v_cmd, om, dt)
            v = v_cmd
            assert stopping_lambda2(p, h, v, CH0, cfg) >= floor * 0.999
        moved = np.linalg.norm(p - xy, axis=1)
        if use_slide:
            assert moved[3] > 3.0 and moved[2] < 0.5  # the free relay went on, the stuck one held
        else:
            assert moved.max() < 0.5 and np.all(v == 0.0)  # a few creeping steps, then frozen for good


def test_at_the_guards_floor_a_cut_relay_facing_across_its_gradient_turns_to_climb() -> None:
    """One relay bridges two task robots from 6 m off their line, facing along it, and wants to
    leave north, away from it; the team sits at the guard's floor. The level slide can only turn
    it north (forward, it would lower λ2, and its gradient lies across its heading): it moves no
    relay forward, so the guard tries the climbing one in its place, which turns the relay toward
    the line, and the climbing velocity's first-order rise of the guard's λ2 meets the barrier."""
    from controllers.drive import DriveConfig, track_velocity
    from controllers.motion import SLIDE_AIM, SLIDE_BETA, slide_velocity, slides_on

    cfg, drive, dt, floor = MotionConfig(), DriveConfig(), 0.1, 2 * CONNECTED_TOL
    lo, hi = 10.0, 2 * CH0.cutoff_distance

    def team(d: float) -> np.ndarray:
        return np.array([[0.0, 0.0], [d, 0.0], [d / 2, 6.0]])

    for _ in range(60):  # the separation at which the guard's λ2 at rest is 1.005 floor
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stopping_lambda2(team(mid), np.zeros(3), np.zeros(3), CH0, cfg) > 1.005 * floor else (lo, mid)
    xy, u = team(lo), np.array([[0.0, 5.0]])
    yaw, v = np.array([0.0]), np.array([0.0])  # facing east, at rest
    level = slide_velocity(xy, 2, yaw, v, u, CH0, cfg, drive, dt, climb=False)
    assert abs(level[0, 0]) < 1e-9 and track_velocity(yaw, v, level, drive, dt).omega[0] > 0  # turns north, no more
    assert not slides_on(level, yaw)  # so the guard tries the climbing slide in its place
    auto = slide_velocity(xy, 2, yaw, v, u, CH0, cfg, drive, dt, climb=True)
    assert auto[0, 1] < 0.0  # toward the line
    g, _, grad = smooth_lambda2(xy, CH0, SLIDE_BETA, cfg.guard_margin_m)
    assert grad[2] @ auto[0] >= cfg.alpha * (SLIDE_AIM * floor - g) - 1e-12  # the planar velocity climbs


def test_slide_stays_within_the_drive_limits_and_never_lowers_the_guards_lambda2_past_its_barrier() -> None:
    """Random teams: the slide's forward speeds lie within one step's acceleration of the measured
    ones and under the speed limit, and where the bounds allow it, dg/dt >= α (floor - g)."""
    from controllers.drive import DriveConfig
    from controllers.motion import SLIDE_BETA, slide_velocity

    cfg, drive, dt, floor = MotionConfig(), DriveConfig(), 0.1, 2 * CONNECTED_TOL
    rng = np.random.default_rng(5)
    for _ in range(100):
        xy = _team(rng, n=7)
        yaw, v = rng.uniform(-np.pi, np.pi, 4), rng.uniform(-1.0, cfg.max_speed, 4)
        u = rng.normal(0.0, 3.0, (4, 2))
        s = slide_velocity(xy, 3, yaw, v, u, CH0, cfg, drive, dt)
        e = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
        fwd = np.einsum("mk,mk->m", s, e)
        lo, hi = np.maximum(v - drive.max_accel * dt, -drive.max_speed), np.minimum(v + drive.max_accel * dt, cfg.max_speed)
        assert np.all(fwd >= lo - 1e-9) and np.all(fwd <= hi + 1e-9)
        np.testing.assert_allclose(s - fwd[:, None] * e, u - np.einsum("mk,mk->m", u, e)[:, None] * e, atol=1e-12)
        g, _, grad = smooth_lambda2(xy, CH0, SLIDE_BETA, cfg.guard_margin_m)
        c = np.einsum("mk,mk->m", grad[3:], e)
        best = float(np.sum(np.where(c > 0, c * hi, c * lo)))  # the most dg/dt the bounds allow
        want = cfg.alpha * (floor - g)
        assert float(c @ fwd) >= min(want, best) - 1e-12
