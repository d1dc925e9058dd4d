"""Motion layer: a connectivity control barrier function between the plan and the wheels.

Each control step the relays' nominal velocities (toward the waypoints the high-level
controller set) are corrected as little as possible so that the *actual* team stays
connected while it moves (Wang, Ames & Egerstedt, arXiv 1608.06887; for repeated
eigenvalues, Ong, Capelli, Sabattini & Cortés, arXiv 2112.05935):

    min_u Σ_i |u_i - u_nom,i|²   s.t.   ∇_relay h · u >= -α (h - h_min) - ∇_task h · v_task,
                                        |u_i| <= v_max  for every relay i,

where h is a smooth lower bound of λ2 (a soft minimum over the Laplacian's nontrivial
eigenvalues, so its gradient exists where λ2 is repeated) and v_task the task robots'
velocities from their routes (feed-forward). One linear constraint and per-relay speed
balls: the KKT conditions reduce to one scalar multiplier μ, u_i = Π_ball(u_nom,i + μ a_i),
found by bisection (exact, vectorized, no solver call on the hot path).

The filter runs on single-integrator velocities; `controllers.drive.track_velocity` turns
them into unicycle wheel commands.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.radio import CONNECTED_TOL, ChannelModel, batch_algebraic_connectivity, pairwise_distances


@dataclass(frozen=True)
class MotionConfig:
    """Connectivity filter settings (units: λ2 is dimensionless, speeds m/s, gains 1/s)."""

    h_min: float = 4 * CONNECTED_TOL  # floor kept on the smooth λ2 bound; 4x the "connected" tolerance
    alpha: float = 0.5  # 1/s, how fast h may approach h_min (class-K gain of the barrier)
    beta: float = 3000.0  # soft-min sharpness over eigenvalues; the bound is within log(N)/beta of λ2
    max_speed: float = 5.0  # m/s, relay speed bound in the filter (the drive's limit is 6)
    k_goal: float = 0.6  # 1/s, nominal approach speed per metre to the waypoint
    arrive_tol: float = 0.5  # m; closer than this the nominal velocity is zero
    clear_task_m: float = 6.0  # m; a relay closer than this to a task robot is pushed away from it
    clear_relay_m: float = 3.0  # m; two relays closer than this push apart
    k_clear: float = 3.0  # m/s of push at contact, falling linearly to 0 at the clearance
    # s; the barrier acts on h predicted this far ahead at the relays' *measured* velocities too:
    # a wheeled relay at 5 m/s needs ~2.5 s (max_speed / max_accel of the drive) to turn its motion around.
    momentum_s: float = 2.5
    # Governor: the nominal velocities are scaled by the largest of `governor_scales` whose motion,
    # extrapolated `governor_s` ahead (task robots on their routes), keeps λ2 at least
    # min(λ2 now, governor_floor); relays that all drive off to a new plan at once otherwise
    # outrun the barrier, which acts on velocities the wheels reach only seconds later.
    governor_s: float = 3.0
    governor_floor: float = 20 * CONNECTED_TOL
    governor_scales: tuple[float, ...] = (1.0, 0.5, 0.25, 0.0)
    enabled: bool = True  # False: relays drive their nominal velocities (no connectivity guarantee)


@dataclass(frozen=True)
class FilterResult:
    """One control step of the filter."""

    u: np.ndarray  # (M, 2) m/s commanded relay velocities
    h: float  # smooth lower bound of λ2 of the filtered team
    lambda2: float  # λ2 of the filtered team
    active: bool  # the barrier constraint changed the nominal command
    feasible: bool  # the constraint could be met within the speed bounds


def smooth_lambda2(xy: np.ndarray, channel: ChannelModel, beta: float) -> tuple[float, float, np.ndarray]:
    """(h, λ2, ∇h `(N, 2)`) for a team `(N, 2)`, N >= 2.

    h = λ2 - (1/β) log Σ_{j>=2} exp(-β (λ_j - λ2)) <= λ2, smooth in the positions. Its gradient
    is Σ_j w_j ∇λ_j with softmax weights w, and ∂λ_j/∂x_i = Σ_k (v_ji - v_jk)² ∂A_ik/∂x_i
    (first-order perturbation of L = diag(A1) - A, Eq. 3's rates).
    """
    _, dist = pairwise_distances(xy)  # (N, N)
    a, slope = channel.rate_and_slope(dist)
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
    d = goal_xy - relay_xy  # (M, 2)
    dist = np.hypot(d[:, 0], d[:, 1])  # (M,)
    speed = np.minimum(cfg.k_goal * dist, cfg.max_speed)
    scale = np.where(dist > cfg.arrive_tol, speed / np.maximum(dist, 1e-9), 0.0)
    return d * scale[:, None]


def clearance_velocity(relay_xy: np.ndarray, task_xy: np.ndarray, cfg: MotionConfig) -> np.ndarray:
    """Push `(M, 2)` m/s that moves relays `(M, 2)` out of the task robots' `(N, 2)` way and apart
    from each other: k_clear (1 - d / clearance) along the line between them, summed.

    Task robots follow their routes and never yield, so relays keep clear of them.
    """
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


def _ball(u: np.ndarray, r: float) -> np.ndarray:
    """Rows of `u` `(M, 2)` projected onto the disc of radius r."""
    n = np.hypot(u[:, 0], u[:, 1])
    return u * np.minimum(1.0, r / np.maximum(n, 1e-12))[:, None]


def project_halfspace_balls(u_nom: np.ndarray, a: np.ndarray, b: float, r: float, iters: int = 50
                            ) -> tuple[np.ndarray, bool]:
    """argmin Σ|u_i - u_nom,i|² s.t. Σ a_i·u_i >= b, |u_i| <= r; returns (u `(M, 2)`, feasible).

    KKT: u_i(μ) = Π_ball(u_nom,i + μ a_i), and Σ a_i·u_i(μ) rises with μ; bisection finds the
    smallest μ >= 0 that meets b. If no μ does (b > r Σ|a_i|), the best effort u_i = r a_i/|a_i|
    (the fastest ascent of h the speed bounds allow) is returned with feasible False.
    """
    u0 = _ball(u_nom, r)
    if float(np.sum(a * u0)) >= b:
        return u0, True
    an = np.hypot(a[:, 0], a[:, 1])  # (M,)
    mu = (b - float(np.sum(a * u_nom))) / max(float(np.sum(an * an)), 1e-300)  # no speed bound active
    u = u_nom + mu * a
    if mu >= 0 and np.all(np.einsum("mk,mk->m", u, u) <= r * r):
        return u, True
    if r * float(an.sum()) <= b:
        return a * (r / np.maximum(an, 1e-12))[:, None] * (an > 0)[:, None], False
    lo, hi = 0.0, 1.0
    while float(np.sum(a * _ball(u_nom + hi * a, r))) < b:
        hi *= 4.0
        if hi > 1e30:
            return a * (r / np.maximum(an, 1e-12))[:, None], False
    for _ in range(iters):
        if hi - lo <= 1e-9 * hi:
            break
        mid = 0.5 * (lo + hi)
        if float(np.sum(a * _ball(u_nom + mid * a, r))) >= b:
            hi = mid
        else:
            lo = mid
    return _ball(u_nom + hi * a, r), True


def govern(xy: np.ndarray, n: int, task_vel: np.ndarray, u_nom: np.ndarray, relay_vel: np.ndarray | None,
           lam2: float, channel: ChannelModel, cfg: MotionConfig) -> float:
    """Scale in `governor_scales` for the nominal relay velocities (see `MotionConfig.governor_s`).

    xy (N + M, 2) task robots then relays; each candidate's motion is extrapolated with the
    relays moving at the mean of their measured and nominal velocities. The first scale is
    tried alone (it usually passes), the others in one batched eigvalsh.
    """
    scales = np.asarray(cfg.governor_scales, dtype=float)
    v0 = np.zeros_like(u_nom) if relay_vel is None else relay_vel
    floor = min(lam2, cfg.governor_floor)

    def predicted(sc: np.ndarray) -> np.ndarray:
        pred = np.broadcast_to(xy, (len(sc),) + xy.shape).copy()  # (S, N + M, 2)
        pred[:, :n] += cfg.governor_s * task_vel
        pred[:, n:] += cfg.governor_s * 0.5 * (v0[None] + sc[:, None, None] * _ball(u_nom, cfg.max_speed)[None])
        return batch_algebraic_connectivity(pred, channel)  # (S,)

    if predicted(scales[:1])[0] >= floor:
        return float(scales[0])
    lam = predicted(scales[1:])
    ok = lam >= floor
    return float(scales[1:][np.argmax(ok)] if ok.any() else scales[1:][int(np.argmax(lam))])


def filter_velocities(task_xy: np.ndarray, task_vel: np.ndarray, relay_xy: np.ndarray, u_nom: np.ndarray,
                      channel: ChannelModel, cfg: MotionConfig = MotionConfig(),
                      relay_vel: np.ndarray | None = None) -> FilterResult:
    """Minimally corrected relay velocities `(M, 2)` that keep h(task ∪ relays) >= h_min.

    task_xy (N, 2), task_vel (N, 2) m/s (feed-forward), relay_xy (M, 2) the working relays,
    u_nom (M, 2), relay_vel (M, 2) their measured velocities (None: at rest). The barrier uses
    min(h, h predicted `momentum_s` ahead at the measured velocities), so that a relay already
    driving the wrong way is turned before the slack is gone, not when it is. Where the team
    is already below the floor the constraint asks h to climb back at rate α (h_min - h);
    where λ2 has no gradient (components out of range) or the team has fewer than 2 members
    the nominal command passes.
    """
    u_nom = np.asarray(u_nom, dtype=float).reshape(-1, 2)
    if not cfg.enabled or len(relay_xy) == 0 or len(task_xy) + len(relay_xy) < 2:
        return FilterResult(_ball(u_nom, cfg.max_speed), 1.0, 1.0, False, True)
    xy = np.vstack([task_xy, relay_xy])
    h, lam2, grad = smooth_lambda2(xy, channel, cfg.beta)
    n = len(task_xy)
    a = grad[n:]  # (M, 2)
    drift = float(np.sum(grad[:n] * task_vel))  # dh/dt from the task robots' motion
    coast = drift + (float(np.sum(a * relay_vel)) if relay_vel is not None else 0.0)
    h_ahead = min(h, h + cfg.momentum_s * coast)
    b = -cfg.alpha * (h_ahead - cfg.h_min) - drift
    if lam2 <= 0.1 * CONNECTED_TOL or not np.any(a):
        # disconnected: λ2 carries no direction that reconnects; the plan's waypoints do
        return FilterResult(_ball(u_nom, cfg.max_speed), h, lam2, False, False)
    if np.any(u_nom):  # relays at rest: nothing to govern
        u_nom = u_nom * govern(xy, n, task_vel, u_nom, relay_vel, lam2, channel, cfg)
    u, feasible = project_halfspace_balls(u_nom, a, b, cfg.max_speed)
    changed = bool(np.max(np.abs(u - _ball(u_nom, cfg.max_speed))) > 1e-9)
    return FilterResult(u, h, lam2, changed, feasible)
