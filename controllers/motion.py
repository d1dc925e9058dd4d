"""Motion layer: a connectivity barrier and a braking guard between the plan and the wheels.

Each control step (1) the relays' nominal velocities (toward the waypoints the high-level
controller set) and the task robots' speeds along their routes are corrected as little as
possible so that the *actual* team stays connected while it moves (a control barrier
function: Wang, Ames & Egerstedt, arXiv 1608.06887; smooth at repeated eigenvalues as in
Ong, Capelli, Sabattini & Cortés, arXiv 2112.05935):

    min Σ_i |u_i - u_nom,i|² + Σ_j w_j (s_j - s_nom,j)²
    s.t. ∇_relay h · u + Σ_j s_j ∇_task_j h · v_route,j >= -α (h_ahead - h_min),
         |u_i| <= v_max,  0 <= s_j <= s_max,

where h is a smooth lower bound of λ2 (a soft minimum over the Laplacian's nontrivial
eigenvalues) and s_j the speed scale of task robot j on its route: relays correct first,
a task robot waits only where the relays cannot hold the team. One linear constraint and
box / ball bounds: the KKT conditions reduce to one scalar multiplier (closed form, else
bisection; no solver call on the hot path).

(2) The barrier is first order and the robots are unicycles with inertia, so a guard checks
the resulting wheel commands: one control step of them, then every robot braking to rest,
must keep the team connected (`stopping_lambda2`). Braking is always available and, from a
state the previous step proved safe, safe, so the first command that passes of (filtered;
stretching task robots wait; all task robots wait; everyone brakes) is applied
(`guarded_choice`, `guard_commands`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

from dataclasses import dataclass, replace

import numpy as np

from controllers import separation
from controllers.avoidance import AvoidConfig
from controllers.drive import DriveCommand, DriveConfig, brake
from sim import jit, radio_kernels
from sim.radio import (CONNECTED_TOL, ChannelModel, batch_algebraic_connectivity, lambda2_of_adjacencies,
                       pairwise_distances)


@dataclass(frozen=True)
class MotionConfig:
    """Connectivity filter settings (units: λ2 is dimensionless, speeds m/s, gains 1/s)."""

    h_min: float = 4 * CONNECTED_TOL  # floor kept on the smooth λ2 bound; 4x the "connected" tolerance
    alpha: float = 0.5  # 1/s, how fast h may approach h_min (class-K gain of the barrier)
    beta: float = 3000.0  # soft-min sharpness over eigenvalues; the bound is within log(N)/beta of λ2
    # m/s, relay speed bound in the filter; the drive's limit is 6, at which a broken team's relays drive
    # (`sim.patrol._drive`: no link left to hold)
    max_speed: float = 5.0
    k_goal: float = 0.6  # 1/s, nominal approach speed per metre to the waypoint
    arrive_tol: float = 0.5  # m; closer than this the nominal velocity is zero
    clear_task_m: float = 6.0  # m; a relay closer than this to a task robot is pushed away from it
    clear_relay_m: float = 5.0  # m; two relays closer than this push apart
    k_clear: float = 3.0  # m/s of push at contact, falling linearly to 0 at the clearance
    # s; the barrier acts on h predicted this far ahead at the relays' *measured* velocities too:
    # a wheeled relay at 5 m/s needs ~2.5 s (max_speed / max_accel of the drive) to turn its motion around.
    momentum_s: float = 2.5
    # Task robots yield: their speed scales on their routes are variables of the same projection,
    # at `task_weight` times a relay's cost per (m/s)² of deviation, so relays correct first and a
    # task robot slows only where relays at their speed limit cannot hold λ2. A robot behind its
    # timetable is nominally `1 + lag / catchup_s` times its route speed, at most `max_task_scale`
    # (1: no catching up, the default; why: docs/DESIGN.md "Catching up");
    # past `max_lag_s` it no longer yields (inf, the default: it waits as long as its relays need,
    # since staying connected is the patrol's promise; a finite budget trades breaks for progress).
    # "Lag" here is the lag still *owed*: every second a robot drives at its route speed or faster
    # forgives `forgive_rate` s of it (`sim.world.routes.RouteProgress.owed`), so that one stretch
    # the relays could not follow does not use up the robot's waiting for the rest of its patrol.
    task_yield: bool = True
    task_weight: float = 4.0
    catchup_s: float = 20.0
    max_task_scale: float = 1.0
    # no limit: every scenario set held more of its rows, paid for in delay (docs/DESIGN.md "The yield budget")
    max_lag_s: float = math.inf
    # ...but where the team is broken and no placement of the working relays connects it (spread over
    # the MST, `sim.patrol.can_connect`) at most this long: a wait that cannot pay off must not stand
    # the patrol still for good (docs/DESIGN.md "The yield budget")
    infeasible_max_lag_s: float = 60.0
    forgive_rate: float = 0.5  # s of lag forgiven per s driven on schedule (0: lag is owed for good)
    # Guard (a backup-set check, see the module docstring): braking paths are checked with every
    # distance `guard_margin_m` longer than it is (slack for wheel slip and turns a step cannot model;
    # more slack than that holds long chains still at the guard's floor: docs/DESIGN.md "Guard margin").
    guard: bool = True
    guard_margin_m: float = 0.75
    guard_decel: float = 1.6  # m/s^2 assumed when braking: below the drive's 2.0, for wheel slip
    guard_samples: int = 8
    # Robots kept apart inside the projection (`controllers.separation`): where the filtered command
    # closes on a robot within `sep_range_m` faster than sep_gamma (d - sep_min_m), the projection is
    # solved again with those pairs as constraints (the avoidance acts before it).
    separation: bool = True
    sep_range_m: float = 6.0  # m
    sep_min_m: float = 1.5  # m between robot centres (a robot is ~0.9 m long)
    sep_gamma: float = 1.0  # 1/s
    enabled: bool = True  # False: relays drive their nominal velocities (no connectivity guarantee)
    # relays pass every robot at a distance (`controllers.avoidance`; with `enabled` only)
    avoid: AvoidConfig = AvoidConfig()


@dataclass(frozen=True)
class Projection:
    """Solution of `project_halfspace_balls`."""

    u: np.ndarray  # (M, 2) relay velocities
    s: np.ndarray  # (N,) task speed scales (empty without task variables)
    feasible: bool  # the constraint is met within the bounds


@dataclass(frozen=True)
class FilterResult:
    """One control step of the filter."""

    u: np.ndarray  # (M, 2) m/s commanded relay velocities
    task_scale: np.ndarray  # (N,) speed scale of each task robot on its route (1: on schedule)
    task_effect: np.ndarray  # (N,) dh/dt of each task robot's route motion at full speed (< 0: it stretches the team)
    h: float  # smooth lower bound of λ2 of the filtered team
    lambda2: float  # λ2 of the filtered team
    active: bool  # the barrier constraint changed the nominal command
    feasible: bool  # the constraint could be met within the speed bounds


def smooth_lambda2(xy: np.ndarray, channel: ChannelModel, beta: float, margin_m: float = 0.0
                   ) -> tuple[float, float, np.ndarray]:
    """(h, λ2, ∇h `(N, 2)`) for a team `(N, 2)`, N >= 2 (with every distance `margin_m` longer).

    h = λ2 - (1/β) log Σ_{j>=2} exp(-β (λ_j - λ2)) <= λ2, smooth in the positions. Its gradient
    is Σ_j w_j ∇λ_j with softmax weights w, and ∂λ_j/∂x_i = Σ_k (v_ji - v_jk)² ∂A_ik/∂x_i
    (first-order perturbation of L = diag(A1) - A, Eq. 3's rates). Compiled where numba runs
    (`sim.radio_kernels.smooth_lambda2`; `smooth_lambda2_numpy` is the reference).
    """
    if jit.ENABLED:
        h, lam2, grad = radio_kernels.smooth_lambda2(np.ascontiguousarray(xy, dtype=float), channel.kernel_constants(),
                                                     float(beta), float(margin_m))
        return float(h), float(lam2), grad
    return smooth_lambda2_numpy(xy, channel, beta, margin_m)


def smooth_lambda2_numpy(xy: np.ndarray, channel: ChannelModel, beta: float, margin_m: float = 0.0
                         ) -> tuple[float, float, np.ndarray]:
    """`smooth_lambda2` in NumPy."""
    _, dist = pairwise_distances(xy)  # (N, N)
    a, slope = channel.rate_and_slope(dist + margin_m)
    np.fill_diagonal(a, 0.0)
    lap = np.diag(a.sum(axis=1)) - a
    lam, vec = np.linalg.eigh(lap)
    lam2 = float(lam[1])
    gap = lam[1:] - lam2  # (N-1,) >= 0
    e = np.exp(-beta * gap)
    keep = e > 1e-9  # eigenvalues far above λ2 carry no weight
    w = e[keep] / e[keep].sum()  # (J,)
    h = lam2 - float(np.log(e.sum())) / beta
    v = vec[:, 1:][:, keep]  # (N, J)
    q = (v * v) @ w  # (N,) Σ_j w_j v_ji²
    cross = (v * w) @ v.T  # (N, N) Σ_j w_j v_ji v_jk
    sq = q[:, None] + q[None, :] - 2.0 * cross  # (N, N) Σ_j w_j (v_ji - v_jk)²
    coef = sq * slope / np.where(dist > 0, dist, np.inf)  # (N, N)
    grad = coef.sum(axis=1)[:, None] * xy - coef @ xy
    return h, lam2, grad


def nominal_velocity(relay_xy: np.ndarray, goal_xy: np.ndarray, cfg: MotionConfig) -> np.ndarray:
    """Velocities `(M, 2)` toward the waypoints, k_goal per metre, capped at max_speed."""
    if jit.ENABLED:
        f = np.ascontiguousarray
        return _nominal_loops(f(relay_xy, float).reshape(-1, 2), f(goal_xy, float).reshape(-1, 2), float(cfg.k_goal),
                              float(cfg.max_speed), float(cfg.arrive_tol))
    d = goal_xy - relay_xy  # (M, 2)
    dist = np.hypot(d[:, 0], d[:, 1])  # (M,)
    speed = np.minimum(cfg.k_goal * dist, cfg.max_speed)
    scale = np.where(dist > cfg.arrive_tol, speed / np.maximum(dist, 1e-9), 0.0)
    return d * scale[:, None]


def clearance_velocity(relay_xy: np.ndarray, task_xy: np.ndarray, cfg: MotionConfig) -> np.ndarray:
    """Push `(M, 2)` m/s that moves relays `(M, 2)` out of the task robots' `(N, 2)` way and apart
    from each other: k_clear (1 - d / clearance) along the line between them, summed.

    Task robots do not steer around relays (they only slow down on their routes), so relays keep clear of them.
    """
    if jit.ENABLED:
        f = np.ascontiguousarray
        return _clearance_loops(f(relay_xy, float).reshape(-1, 2), f(task_xy, float).reshape(-1, 2),
                                float(cfg.clear_task_m), float(cfg.clear_relay_m), float(cfg.k_clear))
    push = np.zeros_like(relay_xy)
    for others, clear, own in ((task_xy, cfg.clear_task_m, False), (relay_xy, cfg.clear_relay_m, True)):
        if len(others) == 0:
            continue
        d = relay_xy[:, None, :] - others[None, :, :]  # (M, O, 2)
        dist = np.sqrt(np.einsum("mok,mok->mo", d, d))  # (M, O)
        if own:
            np.fill_diagonal(dist, np.inf)
        w = cfg.k_clear * np.maximum(1.0 - dist / clear, 0.0) / np.maximum(dist, 1e-6)  # (M, O)
        push += np.einsum("mo,mok->mk", w, d)
    return push


@jit.compiled
def _nominal_loops(relay_xy: np.ndarray, goal_xy: np.ndarray, k_goal: float, max_speed: float, arrive_tol: float
                   ) -> np.ndarray:
    """`nominal_velocity`, robot by robot."""
    out = np.empty_like(relay_xy)
    for i in range(relay_xy.shape[0]):
        dx, dy = goal_xy[i, 0] - relay_xy[i, 0], goal_xy[i, 1] - relay_xy[i, 1]
        dist = math.hypot(dx, dy)
        scale = min(k_goal * dist, max_speed) / max(dist, 1e-9) if dist > arrive_tol else 0.0
        out[i, 0], out[i, 1] = dx * scale, dy * scale
    return out


@jit.compiled
def _clearance_loops(relay_xy: np.ndarray, task_xy: np.ndarray, clear_task: float, clear_relay: float,
                     k_clear: float) -> np.ndarray:
    """`clearance_velocity`, pair by pair (the task robots' pushes summed first, then the relays')."""
    m = relay_xy.shape[0]
    push = np.zeros((m, 2))
    for i in range(m):
        for own in (False, True):
            others, clear = (relay_xy, clear_relay) if own else (task_xy, clear_task)
            px, py = 0.0, 0.0
            for o in range(others.shape[0]):
                dx, dy = relay_xy[i, 0] - others[o, 0], relay_xy[i, 1] - others[o, 1]
                dist = np.inf if own and o == i else math.sqrt(dx * dx + dy * dy)
                w = k_clear * max(1.0 - dist / clear, 0.0) / max(dist, 1e-6)
                px += w * dx
                py += w * dy
            push[i, 0] += px
            push[i, 1] += py
    return push


def _ball(u: np.ndarray, r: float) -> np.ndarray:
    """Rows of `u` `(M, 2)` projected onto the disc of radius r."""
    n = np.hypot(u[:, 0], u[:, 1])
    return u * np.minimum(1.0, r / np.maximum(n, 1e-12))[:, None]


def project_halfspace_balls(u_nom: np.ndarray, a: np.ndarray, b: float, r: float,
                            c: np.ndarray | None = None, w: np.ndarray | None = None,
                            s_nom: np.ndarray | None = None, s_lo: np.ndarray | None = None,
                            s_hi: np.ndarray | None = None, iters: int = 60) -> Projection:
    """argmin Σ|u_i - u_nom,i|² + Σ w_j (s_j - s_nom,j)²  s.t.  Σ a_i·u_i + Σ c_j s_j >= b,
    |u_i| <= r, s_lo,j <= s_j <= s_hi,j.

    u `(M, 2)` are relay velocities, s `(N,)` the task robots' speed scales on their routes
    (c_j = ∇_task_j h · v_route,j, so c_j s_j is robot j's share of dh/dt). KKT: one scalar
    multiplier μ >= 0 with u_i(μ) = Π_ball(u_nom,i + μ a_i), s_j(μ) = clip(s_nom,j + μ c_j / w_j),
    and the constraint's left side rises with μ: closed form when no bound binds, else
    bisection. If no μ meets b, the fastest ascent the bounds allow is returned with feasible False.
    """
    c = np.zeros(0) if c is None else np.asarray(c, dtype=float)
    w = np.ones_like(c) if w is None else np.asarray(w, dtype=float)
    s_nom = np.ones_like(c) if s_nom is None else np.asarray(s_nom, dtype=float)
    s_lo = np.zeros_like(c) if s_lo is None else np.asarray(s_lo, dtype=float)
    s_hi = np.maximum(s_nom, 1.0) if s_hi is None else np.asarray(s_hi, dtype=float)
    if jit.ENABLED:  # the same steps compiled: the bisection is 60 small-array rounds in NumPy
        f = np.ascontiguousarray
        u, sc, ok = _project_loops(f(u_nom, float).reshape(-1, 2), f(a, float).reshape(-1, 2), float(b), float(r),
                                   f(c), f(w), f(s_nom), f(s_lo), f(s_hi), int(iters))
        return Projection(u, sc, bool(ok))
    return _project_numpy(u_nom, a, b, r, c, w, s_nom, s_lo, s_hi, iters)


@jit.compiled
def _project_loops(u_nom: np.ndarray, a: np.ndarray, b: float, r: float, c: np.ndarray, w: np.ndarray,
                   s_nom: np.ndarray, s_lo: np.ndarray, s_hi: np.ndarray, iters: int
                   ) -> tuple[np.ndarray, np.ndarray, bool]:
    """`_project_numpy` compiled: (u `(M, 2)`, s `(N,)`, feasible)."""
    m, n = u_nom.shape[0], c.shape[0]
    u = np.empty((m, 2))
    sc = np.empty(n)

    def at(mu: float) -> float:  # fills u, sc; returns the constraint's left side
        g = 0.0
        for i in range(m):
            x, y = u_nom[i, 0] + mu * a[i, 0], u_nom[i, 1] + mu * a[i, 1]
            k = min(1.0, r / max(math.hypot(x, y), 1e-12))
            u[i, 0], u[i, 1] = x * k, y * k
            g += a[i, 0] * u[i, 0] + a[i, 1] * u[i, 1]
        for j in range(n):
            sc[j] = min(max(s_nom[j] + mu * c[j] / w[j], s_lo[j]), s_hi[j])
            g += c[j] * sc[j]
        return g

    if at(0.0) >= b:
        return u, sc, True
    an2, a_nom, an_sum, cc, c_nom = 0.0, 0.0, 0.0, 0.0, 0.0
    for i in range(m):
        an2 += a[i, 0] * a[i, 0] + a[i, 1] * a[i, 1]
        a_nom += a[i, 0] * u_nom[i, 0] + a[i, 1] * u_nom[i, 1]
        an_sum += math.hypot(a[i, 0], a[i, 1])
    for j in range(n):
        cc += c[j] * c[j] / w[j]
        c_nom += c[j] * s_nom[j]
    mu = (b - a_nom - c_nom) / max(an2 + cc, 1e-300)
    inside = mu >= 0
    for i in range(m):  # no bound active?
        x, y = u_nom[i, 0] + mu * a[i, 0], u_nom[i, 1] + mu * a[i, 1]
        inside = inside and x * x + y * y <= r * r
    for j in range(n):
        sj = s_nom[j] + mu * c[j] / w[j]
        inside = inside and s_lo[j] <= sj <= s_hi[j]
    if inside:
        for i in range(m):
            u[i, 0], u[i, 1] = u_nom[i, 0] + mu * a[i, 0], u_nom[i, 1] + mu * a[i, 1]
        for j in range(n):
            sc[j] = s_nom[j] + mu * c[j] / w[j]
        return u, sc, True
    top = r * an_sum
    for j in range(n):
        top += c[j] * (s_hi[j] if c[j] > 0 else (s_lo[j] if c[j] < 0 else s_nom[j]))
    if top <= b:  # nothing meets b: the fastest ascent the bounds allow
        _steepest_into(a, r, c, s_nom, s_lo, s_hi, u, sc)
        return u, sc, False
    lo, hi = 0.0, 1.0
    while at(hi) < b:
        hi *= 4.0
        if hi > 1e30:
            _steepest_into(a, r, c, s_nom, s_lo, s_hi, u, sc)
            return u, sc, False
    for _ in range(iters):
        if hi - lo <= 1e-9 * hi:
            break
        mid = 0.5 * (lo + hi)
        if at(mid) >= b:
            hi = mid
        else:
            lo = mid
    at(hi)
    return u, sc, True


@jit.compiled
def _steepest_into(a: np.ndarray, r: float, c: np.ndarray, s_nom: np.ndarray, s_lo: np.ndarray, s_hi: np.ndarray,
                   u: np.ndarray, sc: np.ndarray) -> None:
    """The fastest ascent the bounds allow (the limit μ -> ∞ of `_project_loops`), into u and sc."""
    for i in range(a.shape[0]):
        an = math.hypot(a[i, 0], a[i, 1])
        k = r / max(an, 1e-12) if an > 0 else 0.0
        u[i, 0], u[i, 1] = a[i, 0] * k, a[i, 1] * k
    for j in range(c.shape[0]):
        sc[j] = s_hi[j] if c[j] > 0 else (s_lo[j] if c[j] < 0 else s_nom[j])


def _project_numpy(u_nom: np.ndarray, a: np.ndarray, b: float, r: float, c: np.ndarray, w: np.ndarray,
                   s_nom: np.ndarray, s_lo: np.ndarray, s_hi: np.ndarray, iters: int) -> Projection:
    """`project_halfspace_balls` in NumPy, on its filled-in arguments."""
    an = np.hypot(a[:, 0], a[:, 1])  # (M,)

    def at(mu: float) -> tuple[np.ndarray, np.ndarray, float]:
        u = _ball(u_nom + mu * a, r)
        sc = np.clip(s_nom + mu * c / w, s_lo, s_hi)
        return u, sc, float(np.sum(a * u) + c @ sc)

    u0, s0, g0 = at(0.0)
    if g0 >= b:
        return Projection(u0, s0, True)
    mu = (b - float(np.sum(a * u_nom)) - float(c @ s_nom)) / max(float(an @ an + c @ (c / w)), 1e-300)
    u, sc = u_nom + mu * a, s_nom + mu * c / w  # no bound active
    if mu >= 0 and np.all(np.einsum("mk,mk->m", u, u) <= r * r) and np.all((sc >= s_lo) & (sc <= s_hi)):
        return Projection(u, sc, True)
    # the fastest ascent the bounds allow (the limit μ -> ∞), returned where nothing meets b
    steepest = Projection(a * (r / np.maximum(an, 1e-12))[:, None] * (an > 0)[:, None],
                          np.where(c > 0, s_hi, np.where(c < 0, s_lo, s_nom)), False)
    if r * float(an.sum()) + float(c @ steepest.s) <= b:
        return steepest
    lo, hi = 0.0, 1.0
    while at(hi)[2] < b:
        hi *= 4.0
        if hi > 1e30:
            return steepest
    for _ in range(iters):
        if hi - lo <= 1e-9 * hi:
            break
        mid = 0.5 * (lo + hi)
        if at(mid)[2] >= b:
            hi = mid
        else:
            lo = mid
    u, sc, _ = at(hi)
    return Projection(u, sc, True)


def stopping_lambda2(xy: np.ndarray, yaw: np.ndarray, v: np.ndarray, channel: ChannelModel,
                     cfg: MotionConfig) -> float:
    """Least λ2 `float` of the team `(R, 2)` while every robot brakes to rest along its heading
    `(R,)` rad from forward speed `(R,)` m/s at `guard_decel`, with distances `guard_margin_m` longer.

    Braking is the backup every state must keep available: a team that stays connected while it
    stops is connected at rest, and from rest braking is to stand still.
    """
    if len(xy) < 2:
        return 1.0
    # A lower bound first: no pair ends farther apart than d_ij + D_i + D_j (D: braking distance),
    # rates fall with distance and λ2 rises with every edge weight, so one eigvalsh at those
    # distances bounds λ2 along the whole braking path; the common case needs no more.
    reach = v * v / (2.0 * cfg.guard_decel)  # (R,) m
    fast = jit.ENABLED
    if fast:
        xy = np.ascontiguousarray(xy, dtype=float)
        bound = float(radio_kernels.stretched_lambda2(xy, channel.kernel_constants(), reach, cfg.guard_margin_m))
    else:
        _, dist = pairwise_distances(xy)
        a0 = channel.rate(dist + reach[:, None] + reach[None, :] + cfg.guard_margin_m)
        np.fill_diagonal(a0, 0.0)  # (R, R)
        bound = float(lambda2_of_adjacencies(a0[None])[0])
    if bound >= 2 * CONNECTED_TOL or not np.any(reach > 0):
        return bound
    t_stop = np.abs(v) / cfg.guard_decel  # (R,)
    tau = np.linspace(0.0, float(t_stop.max(initial=0.0)), cfg.guard_samples + 1)[:, None]  # (S, 1)
    tt = np.minimum(tau, t_stop[None, :])  # (S, R)
    along = v[None, :] * tt - np.sign(v)[None, :] * 0.5 * cfg.guard_decel * tt * tt  # (S, R) m
    path = xy[None] + along[:, :, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)[None]  # (S, R, 2)
    if fast:
        return float(radio_kernels.min_lambda2(path, channel.kernel_constants(), cfg.guard_margin_m))
    return float(batch_algebraic_connectivity(path, channel, cfg.guard_margin_m).min())


@jit.compiled
def _step_stopping_lambda2(xy: np.ndarray, yaw: np.ndarray, v_cmd: np.ndarray, omega: np.ndarray, dt: float,
                           k: tuple, decel: float, margin: float, samples: int) -> float:
    """`stopping_lambda2` of the team one `after_step` on: one compiled call for the command the
    guard checks first at every control step (`guarded_choice`'s first candidate)."""
    r = xy.shape[0]
    nxt, head, reach = np.empty((r, 2)), np.empty((r, 2)), np.empty(r)
    for i in range(r):
        turn = omega[i] * dt
        x = turn / (2.0 * np.pi)
        y = np.pi * (x if x != 0.0 else 1e-20)
        chord = v_cmd[i] * dt * (math.sin(y) / y)
        mid = yaw[i] + 0.5 * turn
        nxt[i, 0], nxt[i, 1] = xy[i, 0] + chord * math.cos(mid), xy[i, 1] + chord * math.sin(mid)
        head[i, 0], head[i, 1] = math.cos(yaw[i] + turn), math.sin(yaw[i] + turn)
        reach[i] = v_cmd[i] * v_cmd[i] / (2.0 * decel)
    bound = radio_kernels.stretched_lambda2(nxt, k, reach, margin)
    if bound >= 2 * CONNECTED_TOL or not np.any(reach > 0):
        return bound
    t_stop = np.abs(v_cmd) / decel
    tau = np.linspace(0.0, t_stop.max(), samples + 1)
    path = np.empty((samples + 1, r, 2))
    for s in range(samples + 1):
        for i in range(r):
            tt = min(tau[s], t_stop[i])
            along = v_cmd[i] * tt - np.sign(v_cmd[i]) * 0.5 * decel * tt * tt
            path[s, i, 0], path[s, i, 1] = nxt[i, 0] + along * head[i, 0], nxt[i, 1] + along * head[i, 1]
    return radio_kernels.min_lambda2(path, k, margin)


def after_step(xy: np.ndarray, yaw: np.ndarray, v_cmd: np.ndarray, omega: np.ndarray, dt: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """Positions `(R, 2)` and headings `(R,)` one control step `dt` on, driving (v_cmd, ω) `(R,)`
    (unicycle, exact arcs)."""
    turn = omega * dt
    # chord of the arc: length v dt · sinc(turn / 2), along the mean heading
    chord = v_cmd * dt * np.sinc(turn / (2.0 * np.pi))
    mid = yaw + 0.5 * turn
    return xy + chord[:, None] * np.stack([np.cos(mid), np.sin(mid)], axis=1), yaw + turn


SLIDE_BETA = 1e5  # soft-min sharpness of the slide's λ2: within log(N)/β of the exact λ2 the guard checks
# the level the climbing slide keeps the guard's λ2 at, relative to the guard's floor: a little above it
# (docs/DESIGN.md, "The slide climbs where it cannot go on")
SLIDE_AIM = 1.05


def slide_velocity(team_xy: np.ndarray, n_task: int, relay_yaw: np.ndarray, relay_v: np.ndarray, u: np.ndarray,
                   channel: ChannelModel, cfg: MotionConfig, drive: DriveConfig, dt: float,
                   climb: bool = False) -> np.ndarray:
    """Relay velocities `(M, 2)` near to `u` `(M, 2)` that keep the guard's λ2 (every distance
    `guard_margin_m` longer) from falling below the guard's floor (with `climb`: below
    `SLIDE_AIM` times the floor, climbing toward it), for the team `(N + M, 2)` with the N task
    robots at rest.

    A unicycle moves only along its heading (`relay_yaw` `(M,)`), its forward speed within one
    step's acceleration of `relay_v` `(M,)`: the barrier is met by those speeds (one linear
    constraint with box bounds, `project_halfspace_balls`), and each velocity keeps `u`'s part
    across the heading, which only turns the robot. Why: at the guard's floor every step toward
    far waypoints lowers that λ2 a little, so the guard would keep everyone braking and the team
    would stand still for good; sliding along the level set lets the relays go on. With `climb`
    the relays turn toward the planar velocities nearest to `u` that climb (not toward `u`): a
    relay whose λ2 gradient lies across its heading must turn before any forward speed helps, and
    where no relay can go on without lowering λ2, climbing first makes the slack to go on with
    (`slides_on` tells the two cases apart).
    """
    floor = 2 * CONNECTED_TOL
    g, _, grad = smooth_lambda2(team_xy, channel, SLIDE_BETA, cfg.guard_margin_m)
    e = np.stack([np.cos(relay_yaw), np.sin(relay_yaw)], axis=1)  # (M, 2) headings
    c = np.einsum("mk,mk->m", grad[n_task:], e)  # (M,) dg/dt per m/s of forward speed
    # a heading square to the gradient: rounding's sign must not choose a direction to drive
    c = np.where(np.abs(c) > 1e-9 * np.abs(grad[n_task:]).max(initial=0.0), c, 0.0)
    # a barrier on g: it may fall toward its aim, and climbs back below it
    want = cfg.alpha * ((SLIDE_AIM if climb else 1.0) * floor - g)
    if climb and np.any(grad[n_task:]):
        u = project_halfspace_balls(u, grad[n_task:], want, cfg.max_speed).u  # where to turn
    along = np.einsum("mk,mk->m", u, e)  # (M,) forward speeds u asks for
    dv = drive.max_accel * dt
    lo = np.maximum(relay_v - dv, -drive.max_speed)
    hi = np.minimum(relay_v + dv, cfg.max_speed)
    p = project_halfspace_balls(np.zeros((0, 2)), np.zeros((0, 2)), want, cfg.max_speed, c=c,
                                s_nom=np.clip(along, lo, hi), s_lo=lo, s_hi=hi)
    return u + (p.s - along)[:, None] * e


def slides_on(u: np.ndarray, relay_yaw: np.ndarray) -> bool:
    """Whether relay velocities `u` `(M, 2)` move any relay along its heading `(M,)` (over 1 mm/s):
    a level slide that only turns the relays leaves the team where it is, and the guard then
    tries the climbing one in its place."""
    return bool(np.any(np.abs(u[:, 0] * np.cos(relay_yaw) + u[:, 1] * np.sin(relay_yaw)) > 1e-3))


def guarded_choice(xy: np.ndarray, yaw: np.ndarray,
                   candidates: Sequence[tuple[np.ndarray, np.ndarray] | Callable[[], tuple[np.ndarray, np.ndarray]]],
                   channel: ChannelModel, cfg: MotionConfig, dt: float, broken: int) -> int:
    """Index of the first candidate command (v_cmd, ω) `(R,)` each, for the team `(R, 2)`, after
    which braking keeps the team connected (`stopping_lambda2` >= 2x the connected tolerance).
    A candidate may be a function that makes it: it is called only if the ones before it fail.

    If none passes with the distance margin, the one whose braking path keeps the most λ2; where
    the margin leaves nothing (a team stretched to within `guard_margin_m` of range), the first
    that passes without the margin; on a team that is broken anyway, `broken`, the candidate
    that waits for the relays.
    """
    floor = 2 * CONNECTED_TOL
    steps, lam = [], []
    tried: list[tuple[np.ndarray, np.ndarray]] = []
    for k, cand in enumerate(candidates):
        v_cmd, omega = cand() if callable(cand) else cand
        same = next((j for j, (v, w) in enumerate(tried) if np.array_equal(v, v_cmd) and np.array_equal(w, omega)), None)
        tried.append((v_cmd, omega))
        nxt, nyaw = after_step(xy, yaw, v_cmd, omega, dt)
        steps.append((nxt, nyaw, v_cmd))
        # a command already rejected (e.g. the climbing slide standing in for the level one) is not checked again
        lam.append(lam[same] if same is not None else stopping_lambda2(nxt, nyaw, v_cmd, channel, cfg))
        if lam[-1] >= floor:
            return k
    bare = replace(cfg, guard_margin_m=0.0)
    lam = np.array(lam)
    if lam.max() > 0.1 * CONNECTED_TOL:
        return int(np.argmax(lam))
    for k, (nxt, nyaw, v) in enumerate(steps):
        if stopping_lambda2(nxt, nyaw, v, channel, bare) >= floor:
            return k
    return broken


def guard_commands(team_xy: np.ndarray, team_yaw: np.ndarray, v_task: np.ndarray, v_relay: np.ndarray,
                   go: DriveCommand, rel: DriveCommand, scale: np.ndarray, effect: np.ndarray, lag: np.ndarray,
                   channel: ChannelModel, cfg: MotionConfig, drive: DriveConfig, dt: float,
                   slides: Sequence[Callable[[], DriveCommand]] = ()) -> tuple[DriveCommand, DriveCommand, np.ndarray]:
    """The first of: the filtered commands (`go` for the N task robots, `rel` for the M working
    relays); the task robots that stretch the team (`effect` `(N,)` < 0) braking; every task
    robot braking; that with the relays' command from each of `slides` in turn instead (each made
    only when needed: e.g. along `slide_velocity`); everyone braking, after which braking keeps the team connected
    (`guarded_choice`). team_xy / team_yaw `(N + M, ...)` are the task robots then the relays,
    v_task / v_relay their measured forward speeds. Returns (task command, relay command, task
    speed scales `(N,)`, 0 where a robot waits). Task robots more than `max_lag_s` behind their
    timetable (`lag` `(N,)` s) never brake for it.
    """
    if jit.ENABLED and len(team_xy) >= 2:  # the common case, the filtered commands pass, in one compiled call
        f = np.ascontiguousarray
        lam = _step_stopping_lambda2(f(team_xy, float), f(team_yaw, float), np.concatenate([go.v, rel.v]),
                                     np.concatenate([go.omega, rel.omega]), float(dt), channel.kernel_constants(),
                                     float(cfg.guard_decel), float(cfg.guard_margin_m), int(cfg.guard_samples))
        if lam >= 2 * CONNECTED_TOL:
            return go, rel, scale
    may_wait = cfg.task_yield & (lag <= cfg.max_lag_s)  # (N,)
    waits = [may_wait & (effect < 0), may_wait]
    # every fallback is made only if the guard gets that far: most steps keep the filtered commands

    @functools.cache
    def task_cmd(i: int) -> DriveCommand:  # the task robots of waits[i] braking
        stop_t, wait = brake(v_task, drive, dt), waits[i]
        return DriveCommand(np.where(wait, stop_t.v, go.v), np.where(wait, stop_t.omega, go.omega),
                            np.where(wait[:, None], stop_t.wheel, go.wheel))

    Maker = Callable[[], DriveCommand]
    options: list[tuple[Maker, Maker]] = [(lambda: go, lambda: rel), (lambda: task_cmd(0), lambda: rel),
                                          (lambda: task_cmd(1), lambda: rel)]
    for slide in slides:  # at the guard's floor: relays slide along it while every task robot waits
        options.append((lambda: task_cmd(1), functools.cache(slide)))
    options.append((lambda: task_cmd(1), lambda: brake(v_relay, drive, dt)))

    def joined(t: Maker, r: Maker) -> tuple[np.ndarray, np.ndarray]:
        tc, rc = t(), r()
        return np.concatenate([tc.v, rc.v]), np.concatenate([tc.omega, rc.omega])

    k = guarded_choice(team_xy, team_yaw, [functools.partial(joined, t, r) for t, r in options],
                       channel, cfg, dt, broken=2)
    if k == 0:
        return go, rel, scale
    t_cmd, r_cmd = options[k]
    return t_cmd(), r_cmd(), np.where(waits[min(k, 2) - 1], 0.0, scale)


def task_scale_bounds(task_lag: np.ndarray | None, n: int, cfg: MotionConfig
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(nominal, lowest, highest) speed scales `(N,)` of the task robots, given their lag `(N,)` s."""
    lag = np.zeros(n) if task_lag is None else np.maximum(np.asarray(task_lag, dtype=float), 0.0)
    s_nom = np.minimum(1.0 + lag / cfg.catchup_s, cfg.max_task_scale)
    if not (cfg.enabled and cfg.task_yield):
        return np.ones(n), np.ones(n), np.ones(n)
    s_lo = np.where(lag > cfg.max_lag_s, s_nom, 0.0)
    return s_nom, s_lo, np.full(n, cfg.max_task_scale)


def filter_velocities(task_xy: np.ndarray, task_vel: np.ndarray, relay_xy: np.ndarray, u_nom: np.ndarray,
                      channel: ChannelModel, cfg: MotionConfig = MotionConfig(),
                      relay_vel: np.ndarray | None = None, task_vel_meas: np.ndarray | None = None,
                      task_lag: np.ndarray | None = None, task_scale_max: np.ndarray | None = None
                      ) -> FilterResult:
    """`barrier_velocities`, then, where its result drives a relay at another robot closer than
    `cfg.sep_range_m` faster than `sep_gamma` (d - `sep_min_m`), the same projection with those pairs
    as constraints (`controllers.separation`, with `cfg.separation`)."""
    res = barrier_velocities(task_xy, task_vel, relay_xy, u_nom, channel, cfg, relay_vel, task_vel_meas,
                             task_lag, task_scale_max)
    if not (cfg.enabled and cfg.separation and len(relay_xy)):
        return res
    task_xy, relay_xy = np.asarray(task_xy, float).reshape(-1, 2), np.asarray(relay_xy, float).reshape(-1, 2)
    task_vel = np.asarray(task_vel, float).reshape(-1, 2)
    if not separation.violated(res.u, res.task_scale, relay_xy, task_xy, task_vel, cfg.sep_range_m, cfg.sep_min_m,
                               cfg.sep_gamma):
        return res
    s_nom, s_lo, s_hi = _capped_scale_bounds(task_lag, len(task_xy), cfg, task_scale_max)
    if not cfg.task_yield:  # the task robots keep their scales: pinned in the QP
        s_lo = s_hi = s_nom
    u_nom = np.asarray(u_nom, dtype=float).reshape(-1, 2)
    bar = _barrier(task_xy, task_vel, relay_xy, channel, cfg, relay_vel, task_vel_meas, s_nom)
    norm = math.sqrt(float(np.sum(bar.a * bar.a) + bar.c @ bar.c))  # the row in m/s, so that its slack is too
    constraint = (bar.a / norm, bar.c / norm, bar.b / norm) if bar.connected and norm > 0 else None
    apart = separation.project_apart(u_nom, relay_xy, task_xy, task_vel, constraint, cfg.max_speed, bar.w, s_nom,
                                     s_lo, s_hi, cfg.sep_range_m, cfg.sep_min_m, cfg.sep_gamma)
    if apart is None:
        return res
    u, sc = _ball(apart[0], cfg.max_speed), apart[1]
    met = constraint is None or float(np.sum(constraint[0] * u) + constraint[1] @ sc) >= constraint[2] - 1e-4  # m/s
    return FilterResult(u, sc, res.task_effect, res.h, res.lambda2, True, res.feasible and met)


def _capped_scale_bounds(task_lag: np.ndarray | None, n: int, cfg: MotionConfig,
                         task_scale_max: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`task_scale_bounds` with the upper bounds `task_scale_max` `(N,)` from elsewhere applied."""
    s_nom, s_lo, s_hi = task_scale_bounds(task_lag, n, cfg)
    if task_scale_max is not None:
        s_hi = np.minimum(s_hi, task_scale_max)
        s_lo, s_nom = np.minimum(s_lo, s_hi), np.minimum(s_nom, s_hi)
    return s_nom, s_lo, s_hi


def barrier_velocities(task_xy: np.ndarray, task_vel: np.ndarray, relay_xy: np.ndarray, u_nom: np.ndarray,
                       channel: ChannelModel, cfg: MotionConfig = MotionConfig(),
                       relay_vel: np.ndarray | None = None, task_vel_meas: np.ndarray | None = None,
                       task_lag: np.ndarray | None = None, task_scale_max: np.ndarray | None = None
                       ) -> FilterResult:
    """Minimally corrected relay velocities `(M, 2)` and task speed scales `(N,)` that keep
    h(task ∪ relays) >= h_min.

    task_xy (N, 2); task_vel (N, 2) m/s the route velocities at full speed (feed-forward, scaled
    by the result's task_scale); relay_xy (M, 2) the working relays; u_nom (M, 2); relay_vel and
    task_vel_meas (M, 2) / (N, 2) measured velocities (None: relays at rest, tasks on their
    routes); task_lag (N,) s behind the timetable; task_scale_max (N,) an upper bound from
    elsewhere (e.g. headway to the robot ahead). The barrier uses min(h, h predicted
    `momentum_s` ahead at the measured velocities), so that a robot already moving the wrong
    way is turned before the slack is gone, not when it is. Where the team is below the floor
    the constraint asks h to climb back at rate α (h_min - h); where λ2 has no gradient
    (components out of range) the nominal command passes.
    """
    n = len(task_xy)
    u_nom = np.asarray(u_nom, dtype=float).reshape(-1, 2)
    if jit.ENABLED:  # the same steps in one compiled call (the code below is the reference)
        f = np.ascontiguousarray
        m = len(u_nom)
        u, sc, effect, h, lam2, changed, ok = _filter_loops(
            f(task_xy, float).reshape(-1, 2), f(task_vel, float).reshape(-1, 2), f(relay_xy, float).reshape(-1, 2),
            f(u_nom), channel.kernel_constants(),
            np.zeros((m, 2)) if relay_vel is None else f(relay_vel, float).reshape(-1, 2),
            np.zeros((0, 2)) if task_vel_meas is None else f(task_vel_meas, float).reshape(-1, 2),
            np.zeros(n) if task_lag is None else f(task_lag, float),
            np.full(n, np.inf) if task_scale_max is None else f(task_scale_max, float), _filter_constants(cfg))
        return FilterResult(u, sc, effect, float(h), float(lam2), bool(changed), bool(ok))
    s_nom, s_lo, s_hi = _capped_scale_bounds(task_lag, n, cfg, task_scale_max)
    passthrough = FilterResult(_ball(u_nom, cfg.max_speed), s_nom, np.zeros(n), 1.0, 1.0, False, True)
    if not cfg.enabled or n + len(relay_xy) < 2 or (len(relay_xy) == 0 and not cfg.task_yield):
        return passthrough
    bar = _barrier(task_xy, task_vel, relay_xy, channel, cfg, relay_vel, task_vel_meas, s_nom)
    if not bar.connected:
        # disconnected: λ2 carries no direction that reconnects; the plan's waypoints do
        return FilterResult(passthrough.u, s_nom, bar.effect, bar.h, bar.lam2, False, False)
    p = project_halfspace_balls(u_nom, bar.a, bar.b, cfg.max_speed, c=bar.c, w=bar.w, s_nom=s_nom, s_lo=s_lo,
                                s_hi=s_hi)
    changed = bool(np.max(np.abs(p.u - _ball(u_nom, cfg.max_speed)), initial=0.0) > 1e-9
                   or np.max(np.abs(p.s - s_nom), initial=0.0) > 1e-9)
    return FilterResult(p.u, p.s, bar.effect, bar.h, bar.lam2, changed, p.feasible)


@dataclass(frozen=True)
class _Barrier:
    """The λ2 barrier's constraint Σ a_i·u_i + Σ c_j s_j >= b at one step, and what it came from."""

    h: float  # smooth lower bound of λ2
    lam2: float
    a: np.ndarray  # (M, 2)
    c: np.ndarray  # (N,)
    b: float
    effect: np.ndarray  # (N,) dh/dt of each task robot's route motion at full speed
    w: np.ndarray  # (N,) cost of a task robot's scale deviation
    connected: bool  # λ2 carries a direction (else the nominal command passes)


def _barrier(task_xy: np.ndarray, task_vel: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel,
             cfg: MotionConfig, relay_vel: np.ndarray | None, task_vel_meas: np.ndarray | None,
             s_nom: np.ndarray) -> _Barrier:
    """The barrier constraint of `filter_velocities` (its arguments; `s_nom` `(N,)` the nominal scales)."""
    n = len(task_xy)
    xy = np.vstack([task_xy, relay_xy])
    h, lam2, grad = smooth_lambda2(xy, channel, cfg.beta)
    a = grad[n:]  # (M, 2)
    effect = np.einsum("nk,nk->n", grad[:n], task_vel)  # (N,) dh/dt per unit scale
    c = effect if cfg.task_yield else np.zeros(n)
    v_meas = s_nom[:, None] * task_vel if task_vel_meas is None else task_vel_meas
    coast = float(np.sum(grad[:n] * v_meas)) + (float(np.sum(a * relay_vel)) if relay_vel is not None else 0.0)
    h_ahead = min(h, h + cfg.momentum_s * coast)
    b = -cfg.alpha * (h_ahead - cfg.h_min)
    connected = not (lam2 <= 0.1 * CONNECTED_TOL or not (np.any(a) or np.any(c)))
    if connected and not cfg.task_yield:  # the task robots' motion is a fixed drift
        b -= float(np.sum(grad[:n] * (s_nom[:, None] * task_vel)))
    w = cfg.task_weight * np.einsum("nk,nk->n", task_vel, task_vel) + 1e-12
    return _Barrier(h, lam2, a, c, b, effect, w, connected)


@functools.lru_cache(maxsize=16)
def _filter_constants(cfg: MotionConfig) -> tuple[float, ...]:
    """`_filter_loops`' settings: (h_min, alpha, beta, max_speed, momentum_s, task_weight, catchup_s,
    max_task_scale, max_lag_s, task_yield, enabled)."""
    return (float(cfg.h_min), float(cfg.alpha), float(cfg.beta), float(cfg.max_speed), float(cfg.momentum_s),
            float(cfg.task_weight), float(cfg.catchup_s), float(cfg.max_task_scale), float(cfg.max_lag_s),
            float(cfg.task_yield), float(cfg.enabled))


@jit.compiled
def _ball_into(u_nom: np.ndarray, r: float, out: np.ndarray) -> None:
    """`_ball(u_nom, r)` written into `out` `(M, 2)`."""
    for i in range(u_nom.shape[0]):
        k = min(1.0, r / max(math.hypot(u_nom[i, 0], u_nom[i, 1]), 1e-12))
        out[i, 0], out[i, 1] = u_nom[i, 0] * k, u_nom[i, 1] * k


@jit.compiled
def _np_sum(x: np.ndarray) -> float:
    """Σ x `(K,)` in NumPy's own order (pairwise, 8 partial sums per block), so that the compiled
    filter gives the NumPy code's numbers to the bit and a patrol stays the same run."""
    k = x.shape[0]
    if k < 8:
        res = -0.0
        for i in range(k):
            res += x[i]
        return res
    if k <= 128:
        r = x[:8].copy()
        i = 8
        while i < k - k % 8:
            for j in range(8):
                r[j] += x[i + j]
            i += 8
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        while i < k:
            res += x[i]
            i += 1
        return res
    half = k // 2
    half -= half % 8
    return _np_sum(x[:half]) + _np_sum(x[half:])


@jit.compiled
def _filter_loops(task_xy: np.ndarray, task_vel: np.ndarray, relay_xy: np.ndarray, u_nom: np.ndarray, k: tuple,
                  relay_vel: np.ndarray, v_meas: np.ndarray, lag: np.ndarray, s_max: np.ndarray, cfg: tuple
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float, bool, bool]:
    """`filter_velocities` (v_meas `(0, 2)`: the task robots on their routes at their nominal scales;
    s_max inf: no bound from elsewhere): (u, task_scale, task_effect, h, λ2, changed, feasible)."""
    h_min, alpha, beta, max_speed, momentum_s, task_weight, catchup_s, max_scale, max_lag, yield_, enabled = cfg
    task_yield, on = yield_ > 0.0, enabled > 0.0
    n, m = task_xy.shape[0], relay_xy.shape[0]
    s_nom, s_lo, s_hi = np.ones(n), np.ones(n), np.ones(n)
    for j in range(n):  # task_scale_bounds, then the bound from elsewhere
        lj = max(lag[j], 0.0)
        nom = min(1.0 + lj / catchup_s, max_scale)
        if on and task_yield:
            s_nom[j], s_lo[j], s_hi[j] = nom, (nom if lj > max_lag else 0.0), max_scale
        s_hi[j] = min(s_hi[j], s_max[j])
        s_lo[j], s_nom[j] = min(s_lo[j], s_hi[j]), min(s_nom[j], s_hi[j])
    u_ball = np.empty((m, 2))
    _ball_into(u_nom, max_speed, u_ball)
    effect = np.zeros(n)
    if not on or n + m < 2 or (m == 0 and not task_yield):
        return u_ball, s_nom, effect, 1.0, 1.0, False, True
    h, lam2, grad = radio_kernels.smooth_lambda2(np.vstack((task_xy, relay_xy)), k, beta, 0.0)
    a = np.ascontiguousarray(grad[n:])
    moves = False
    along = np.empty((n, 2))  # the task robots' motion along their routes at their nominal scales
    for j in range(n):
        effect[j] = grad[j, 0] * task_vel[j, 0] + grad[j, 1] * task_vel[j, 1]
        along[j, 0], along[j, 1] = s_nom[j] * task_vel[j, 0], s_nom[j] * task_vel[j, 1]
        moves = moves or (task_yield and effect[j] != 0.0)
    for i in range(m):
        moves = moves or a[i, 0] != 0.0 or a[i, 1] != 0.0
    g_task = grad[:n]
    coast = _np_sum((g_task * (along if v_meas.shape[0] == 0 else v_meas)).ravel()) + _np_sum((a * relay_vel).ravel())
    h_ahead = min(h, h + momentum_s * coast)
    b = -alpha * (h_ahead - h_min)
    if lam2 <= 0.1 * CONNECTED_TOL or not moves:
        # disconnected: λ2 carries no direction that reconnects; the plan's waypoints do
        return u_ball, s_nom, effect, h, lam2, False, False
    c = effect.copy() if task_yield else np.zeros(n)
    if not task_yield:  # the task robots' motion is a fixed drift
        b -= _np_sum((g_task * along).ravel())
    w = np.empty(n)
    for j in range(n):
        w[j] = task_weight * (task_vel[j, 0] * task_vel[j, 0] + task_vel[j, 1] * task_vel[j, 1]) + 1e-12
    u, sc, ok = _project_loops(u_nom, a, b, max_speed, c, w, s_nom, s_lo, s_hi, 60)
    changed = False
    for i in range(m):
        changed = changed or abs(u[i, 0] - u_ball[i, 0]) > 1e-9 or abs(u[i, 1] - u_ball[i, 1]) > 1e-9
    for j in range(n):
        changed = changed or abs(sc[j] - s_nom[j]) > 1e-9
    return u, sc, effect, h, lam2, changed, ok


def precompile() -> bool:
    """Compile the projection, the filter and the guard's check now (or load them from numba's
    cache): True, or False where NumPy runs them."""
    if jit.ENABLED:
        project_halfspace_balls(np.ones((1, 2)), np.ones((1, 2)), 1.0, 5.0, np.ones(1))
        nominal_velocity(np.zeros((1, 2)), np.ones((1, 2)), MotionConfig())
        clearance_velocity(np.zeros((2, 2)), np.ones((1, 2)), MotionConfig())
        ch = ChannelModel(21.0)
        xy = np.array([[0.0, 0.0], [30.0, 0.0], [0.0, 40.0]])
        filter_velocities(xy[:1], np.ones((1, 2)), xy[1:], np.ones((2, 2)), ch, relay_vel=np.zeros((2, 2)),
                          task_vel_meas=np.ones((1, 2)), task_lag=np.zeros(1), task_scale_max=np.ones(1))
        filter_velocities(xy[:1], np.ones((1, 2)), xy[1:], np.ones((2, 2)), ch)
        stopping_lambda2(xy, np.zeros(3), np.ones(3), ch, MotionConfig())
        _step_stopping_lambda2(xy, np.zeros(3), np.ones(3), np.zeros(3), 0.1, ch.kernel_constants(), 1.6, 0.75, 8)
    return jit.ENABLED
