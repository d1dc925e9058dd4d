"""Robots kept apart inside the connectivity filter's projection: one small QP where robots meet.

The barrier's projection (`controllers.motion.project_halfspace_balls`) turns the relays'
nominal velocities, which already go round other robots (`controllers.avoidance`), toward
whatever holds λ2; two relays it turns toward each other at speed collide, since the
avoidance acted before it. Where robots stand closer than `MotionConfig.sep_range_m` and the
filter's result closes on one of them faster than the distance barrier allows,
`hold_apart` solves the projection again with those pairs as constraints:

    min Σ|u_i - u_nom,i|² + Σ w_j (s_j - s_nom,j)² + ρ σ²
    s.t. Σ a_i·u_i + Σ c_j s_j + σ >= b                       (λ2 barrier, softened by σ >= 0)
         n_ik · (u_i - u_k) >= -v_max(d_ik)                   (relay pairs i, k; n from k to i)
         n_ij · (u_i - s_j v_j) >= -v_max(d_ij)               (relay i, task robot j on its route)
         |u_i| <= r,  s_lo <= s <= s_hi

with v_max(d) = γ (d - d_min) (`sep_gamma`, `sep_min_m`; inside d_min a push apart): a distance
barrier per pair beside the λ2 one, as one conic QP for Clarabel (second-order cones for the
speed discs). It bounds the *commanded* closing speed; the momentum a unicycle carries while it
turns to a new command is the drive-level rule's (`controllers.avoidance.heading_into`). Why the
linear barrier and not the braking curve sqrt(2 a (d - d_min)): the curve allows faster closing
near d_min, and on the scenario sets it gave more contact samples, not fewer (docs/DESIGN.md).
Why a QP only there: the closed-form projection stays exact and cheap at every other step, and the
pairs are a handful when present.
"""

from __future__ import annotations

import math

import clarabel
import numpy as np
import scipy.sparse as sp

from sim import jit

SLACK_WEIGHT = 1e6  # ρ: the λ2 barrier gives way only where the pairs and the speed bounds leave no room


def close_pairs(relay_xy: np.ndarray, task_xy: np.ndarray, range_m: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Robots closer than `range_m`: relay pairs (i `(P,)`, k `(P,)`, i < k) and relay-task pairs
    (i `(Q,)` relay, j `(Q,)` task robot)."""
    d_rr = np.hypot(*(relay_xy[:, None, :] - relay_xy[None, :, :]).transpose(2, 0, 1))  # (M, M)
    i, k = np.nonzero(np.triu(d_rr < range_m, 1))
    d_rt = np.hypot(*(relay_xy[:, None, :] - task_xy[None, :, :]).transpose(2, 0, 1))  # (M, N)
    ri, tj = np.nonzero(d_rt < range_m)
    return i, k, ri, tj


def closing_limit(dist: np.ndarray, d_min: float, gamma: float) -> np.ndarray:
    """v_max(d) `(K,)`: the closing speed (m/s) allowed at distances `dist` `(K,)`; < 0 inside d_min."""
    return gamma * (dist - d_min)


def _pair_rows(relay_xy: np.ndarray, task_xy: np.ndarray, task_vel: np.ndarray, pairs: tuple, d_min: float,
               gamma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pairs' constraints as G_u `(K, M, 2)`, G_s `(K, N)`, rhs `(K,)` with
    Σ G_u·u + G_s·s >= rhs, and each pair's distance `(K,)`."""
    i, k, ri, tj = pairs
    m, n = len(relay_xy), len(task_xy)
    diff = np.vstack([relay_xy[i] - relay_xy[k], relay_xy[ri] - task_xy[tj]])  # (K, 2)
    dist = np.maximum(np.hypot(diff[:, 0], diff[:, 1]), 1e-9)
    unit = diff / dist[:, None]
    rows = np.arange(len(dist))
    g_u = np.zeros((len(dist), m, 2))
    g_s = np.zeros((len(dist), n))
    p = len(i)
    g_u[rows[:p], i] += unit[:p]
    g_u[rows[:p], k] -= unit[:p]
    g_u[rows[p:], ri] += unit[p:]
    g_s[rows[p:], tj] = -np.einsum("qk,qk->q", unit[p:], task_vel[tj])
    return g_u, g_s, -closing_limit(dist, d_min, gamma), dist


def violated(u: np.ndarray, s: np.ndarray, relay_xy: np.ndarray, task_xy: np.ndarray, task_vel: np.ndarray,
             range_m: float, d_min: float, gamma: float) -> bool:
    """Whether relay velocities `u` `(M, 2)` and task scales `s` `(N,)` close on some pair closer
    than `range_m` faster than `closing_limit` allows (checked at every control step)."""
    if jit.ENABLED:
        f = np.ascontiguousarray
        return bool(_violated_loops(f(u, float), f(s, float), f(relay_xy, float), f(task_xy, float),
                                    f(task_vel, float), float(range_m), float(d_min), float(gamma)))
    pairs = close_pairs(relay_xy, task_xy, range_m)
    if not (len(pairs[0]) or len(pairs[2])):
        return False
    g_u, g_s, rhs, _ = _pair_rows(relay_xy, task_xy, task_vel, pairs, d_min, gamma)
    return bool(np.any(np.einsum("kmd,md->k", g_u, u) + g_s @ s < rhs - 1e-9))


@jit.compiled
def _violated_loops(u: np.ndarray, s: np.ndarray, relay_xy: np.ndarray, task_xy: np.ndarray, task_vel: np.ndarray,
                    range_m: float, d_min: float, gamma: float) -> bool:
    """`violated`, pair by pair."""
    m, n = relay_xy.shape[0], task_xy.shape[0]
    for i in range(m):
        for k in range(i + 1, m + n):
            if k < m:
                dx, dy = relay_xy[i, 0] - relay_xy[k, 0], relay_xy[i, 1] - relay_xy[k, 1]
                vx, vy = u[i, 0] - u[k, 0], u[i, 1] - u[k, 1]
            else:
                j = k - m
                dx, dy = relay_xy[i, 0] - task_xy[j, 0], relay_xy[i, 1] - task_xy[j, 1]
                vx, vy = u[i, 0] - s[j] * task_vel[j, 0], u[i, 1] - s[j] * task_vel[j, 1]
            dist = math.sqrt(dx * dx + dy * dy)
            if dist >= range_m:
                continue
            dist = max(dist, 1e-9)
            if (dx * vx + dy * vy) / dist < -gamma * (dist - d_min) - 1e-9:
                return True
    return False


def precompile() -> bool:
    """Compile the pair check now (or load it from numba's cache): True, or False where NumPy runs."""
    if jit.ENABLED:
        violated(np.zeros((1, 2)), np.ones(1), np.zeros((1, 2)), np.ones((1, 2)), np.zeros((1, 2)), 6.0, 1.5, 1.0)
    return jit.ENABLED


def project_apart(u_nom: np.ndarray, relay_xy: np.ndarray, task_xy: np.ndarray, task_vel: np.ndarray,
                  barrier: tuple[np.ndarray, np.ndarray, float] | None, r: float, w: np.ndarray,
                  s_nom: np.ndarray, s_lo: np.ndarray, s_hi: np.ndarray, range_m: float, d_min: float,
                  gamma: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The QP of the module docstring: (u `(M, 2)`, s `(N,)`; u within the solver's tolerance of
    the speed discs) or None where Clarabel finds no solution (the caller keeps its own).

    `barrier` is the λ2 constraint's (a `(M, 2)`, c `(N,)`, b) or None where the team is
    disconnected (only the pairs and the bounds then); `task_vel` `(N, 2)` the routes' velocities
    at full speed, so task robot j moves at s_j v_j.
    """
    m, n = len(u_nom), len(task_xy)
    pairs = close_pairs(relay_xy, task_xy, range_m)
    g_u, g_s, rhs, _ = _pair_rows(relay_xy, task_xy, task_vel, pairs, d_min, gamma)
    nv = 2 * m + n + 1  # u, s, σ
    p_diag = 2.0 * np.concatenate([np.ones(2 * m), w, [SLACK_WEIGHT]])
    q = -2.0 * np.concatenate([u_nom.ravel(), w * s_nom, [0.0]])
    lin_rows, lin_rhs = [], []  # rows r with r·x <= rhs (Clarabel: A x + slack = b, slack >= 0)
    if barrier is not None:
        a, c, b = barrier
        lin_rows.append(np.concatenate([-a.ravel(), -c, [-1.0]]))
        lin_rhs.append(-b)
    sigma = np.zeros(nv)
    sigma[-1] = -1.0
    lin_rows.append(sigma)
    lin_rhs.append(0.0)
    pair_rows = np.hstack([-g_u.reshape(len(rhs), 2 * m), -g_s, np.zeros((len(rhs), 1))])  # (K, nv)
    eye_s = np.zeros((n, nv))
    eye_s[np.arange(n), 2 * m + np.arange(n)] = 1.0
    lin = np.vstack([np.array(lin_rows), pair_rows, eye_s, -eye_s])
    lin_b = np.concatenate([lin_rhs, -rhs, s_hi, -s_lo])
    soc = np.zeros((3 * m, nv))  # |u_i| <= r: (r, u_i) in the second-order cone
    soc[3 * np.arange(m) + 1, 2 * np.arange(m)] = -1.0
    soc[3 * np.arange(m) + 2, 2 * np.arange(m) + 1] = -1.0
    soc_b = np.tile([r, 0.0, 0.0], m)
    cones = [clarabel.NonnegativeConeT(len(lin))] + [clarabel.SecondOrderConeT(3) for _ in range(m)]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    solver = clarabel.DefaultSolver(sp.csc_matrix(np.diag(p_diag)), q, sp.csc_matrix(np.vstack([lin, soc])),
                                    np.concatenate([lin_b, soc_b]), cones, settings)
    sol = solver.solve()
    if str(sol.status) not in ("Solved", "AlmostSolved"):
        return None
    x = np.asarray(sol.x)
    return x[: 2 * m].reshape(m, 2), np.clip(x[2 * m: 2 * m + n], s_lo, s_hi)
