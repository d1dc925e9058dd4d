"""Optimization expert: move relay robots to maximize the team's algebraic connectivity.

Implements the iterative SDP of the paper's Eq. 4 (Mox, Kumar & Ribeiro, RA-L 2022),
after Kim & Mesbahi, "On maximizing the second smallest eigenvalue of a state-dependent
graph Laplacian", IEEE TAC 2006: at configuration x^k, maximize γ subject to
Pᵀ L(x) P ⪰ γ I with the rates linearized around x^k in the relay coordinates and a trust
region |x_C - x_C^k| ≤ Δ (elementwise box). The exact λ2, not γ, decides whether a step
is kept. The problem is built once per team shape with cvxpy Parameters (DPP) and
re-solved with Clarabel, which makes a step cost milliseconds instead of a rebuild.

A second method, quasi-Newton ascent (L-BFGS-B) on the exact λ2 with its analytic
gradient (~0.1 ms an evaluation), reaches an equally good local optimum when λ2 is a
simple eigenvalue; `method="hybrid"` runs it first and lets the SDP
finish only where λ2 is (nearly) repeated, as in symmetric teams, where the gradient of
one eigenvector stops being an ascent direction. Seeds come from the task team's minimum spanning tree.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass, field, replace
from typing import Literal

import cvxpy as cp
import numpy as np
from scipy.linalg import null_space

from controllers.limits import MAX_AGENTS, check_team_size
from sim import jit
from sim.radio_kernels import lambda2_gradient as lambda2_gradient_kernel
from sim.radio import (
    ChannelModel,
    algebraic_connectivity,
    check_channel,
    check_positions,
    lambda2_gradient_unchecked,
    mst_edges,
    relays_per_edge,
    split_edges,
    rate_gradient,
    adjacency,
    laplacian,
)

Method = Literal["sdp", "gradient", "hybrid"]
FAST_METHOD: Method = "hybrid"
"""The method wherever the expert runs many times (data sets, the online planner, the test sets'
labels): quasi-Newton, then SDP polish; `ExpertConfig.method` ("sdp") is the paper's own."""


class DisconnectedPlanWarning(RuntimeWarning):
    """A plan with as many relays as it asked for still leaves the team disconnected."""

DISCONNECTED_LAMBDA2 = 1e-9
"""A seed whose λ2 is below this has a link past d_c: no gradient can repair it."""


@dataclass(frozen=True)
class ExpertConfig:
    """Stopping rule and step control of the expert (defaults reproduce the paper's figures)."""

    method: Method = "sdp"
    trust_region: float = 0.5  # Δ (m) of the first step
    max_trust_region: float = 4.0  # m
    grow: float = 1.25  # Δ multiplier after a kept step
    shrink: float = 0.75  # Δ multiplier after a rejected step
    min_trust_region: float = 1e-4  # m: stop below this
    stall_iters: int = 10  # stop when λ2 rose by < stall_rtol over this many steps
    stall_rtol: float = 1e-5
    max_iters: int = 400
    polish_iters: int = 40  # SDP steps after the quasi-Newton phase in method="hybrid"


@dataclass
class ExpertResult:
    """Outcome of `optimize`."""

    relay_xy: np.ndarray  # (M, 2) optimized relay positions
    lambda2: float  # exact λ2 of [task; relay]
    iterations: int  # steps tried (kept or not)
    seed_xy: np.ndarray  # (M, 2) where the relays started
    history: list[float] = field(default_factory=list)  # λ2 after each step


def mst_seed(task_xy: np.ndarray, channel: ChannelModel, hop_m: float | None = None) -> np.ndarray:
    """Relays that make the task team's MST feasible: `(M, 2)`.

    Every MST edge longer than `hop_m` (default `channel.comm_range`) is split into equal hops
    by evenly spaced relays (paper §II-B), so each hop is shorter than d_c and carries a gradient.
    """
    hop = channel.comm_range if hop_m is None else float(hop_m)
    task_xy = check_positions(task_xy, "task_xy", min_agents=1)
    if len(task_xy) < 2:
        return np.zeros((0, 2))
    i, j, length = mst_edges(task_xy)  # (E,); coincident robots stay edges (SciPy's sparse MST drops them)
    count = relays_per_edge(length, hop)  # (E,)
    if count.sum() == 0:
        return np.zeros((0, 2))
    return split_edges(task_xy, i, j, count)


def relay_laplacian_jacobian(xy: np.ndarray, n_task: int, channel: ChannelModel) -> np.ndarray:
    """∂L/∂x_C as `(2M, N, N)`: the Laplacian's derivative in each relay coordinate.

    L = Σ_{i<j} A_ij (e_i - e_j)(e_i - e_j)ᵀ, and A_aj depends on x_a through
    ∂A_aj/∂x_a = R'(d_aj)(x_a - x_j)/d_aj: this is the first-order term of Eq. 4's
    linearized channel model for every link with a relay endpoint.
    """
    n = len(xy)
    relays = np.arange(n_task, n)
    g = rate_gradient(xy, channel)[relays]  # (M, N, 2) ∂A_aj/∂x_a
    w = np.moveaxis(g, 2, 1).reshape(-1, n)  # (2M, N): row (a, c) holds ∂A_aj/∂x_ac over j
    k = np.arange(len(w))
    a_of_k = np.repeat(relays, 2)  # (2M,)
    da = np.zeros((len(w), n, n))
    da[k, a_of_k, :] = w
    da[k, :, a_of_k] = w
    deg = da.sum(axis=2)  # (2M, N)
    return np.einsum("kn,nm->knm", deg, np.eye(n)) - da


@functools.lru_cache(maxsize=64)
def _basis(n: int) -> np.ndarray:
    """P: an orthonormal basis of 1⊥, `(N, N-1)`."""
    return null_space(np.ones((1, n)))


class SdpStep:
    """One step of Eq. 4, built once per (N, M) with cvxpy Parameters and re-solved.

    Variables: relay displacement δ `(2M,)` and γ. Parameters: the projected Laplacian
    S0 = PᵀL(x^k)P, its Jacobian G with columns vec(Pᵀ ∂L/∂x_c P), and Δ.
    """

    def __init__(self, n_total: int, n_relay: int) -> None:
        m = n_total - 1
        self.n_total, self.n_relay = n_total, n_relay
        self.s0 = cp.Parameter((m, m), symmetric=True)
        self.jac = cp.Parameter((m * m, 2 * n_relay))
        self.delta_max = cp.Parameter(nonneg=True)
        self.delta = cp.Variable(2 * n_relay)
        self.gamma = cp.Variable()
        lin = self.s0 + cp.reshape(self.jac @ self.delta, (m, m), order="F")
        lmi = 0.5 * (lin + lin.T) - self.gamma * np.eye(m)
        self.problem = cp.Problem(
            cp.Maximize(self.gamma),
            [lmi >> 0, cp.abs(self.delta) <= self.delta_max],
        )
        assert self.problem.is_dcp(dpp=True)

    def solve(self, xy: np.ndarray, n_task: int, channel: ChannelModel, delta_max: float) -> np.ndarray | None:
        """Relay displacement `(M, 2)` proposed by the SDP at `xy`, or None if the solver failed."""
        p = _basis(self.n_total)
        lap = laplacian(adjacency(xy, channel))
        dl = relay_laplacian_jacobian(xy, n_task, channel)  # (2M, N, N)
        proj = np.einsum("ni,knm,mj->kij", p, dl, p)  # (2M, N-1, N-1)
        s0 = p.T @ lap @ p
        self.s0.value = 0.5 * (s0 + s0.T)
        self.jac.value = proj.reshape(len(proj), -1, order="F").T
        self.delta_max.value = delta_max
        try:
            with warnings.catch_warnings():
                # "inaccurate" near the optimum is harmless: the exact λ2 judges every step
                warnings.simplefilter("ignore", UserWarning)
                # no warm start: the cached problem would carry the previous solve's iterate, so a
                # result would depend on what this process solved before (data sets differed by workers)
                self.problem.solve(solver=cp.CLARABEL, warm_start=False)
        except cp.error.SolverError:
            return None
        if self.delta.value is None:
            return None
        # rows of δ are ordered (relay, coordinate) like relay_laplacian_jacobian
        return np.asarray(self.delta.value).reshape(self.n_relay, 2)


@functools.lru_cache(maxsize=64)
def _sdp_step(n_total: int, n_relay: int) -> SdpStep:
    return SdpStep(n_total, n_relay)


def _lbfgs_direction(grad: np.ndarray, mem_s: list[np.ndarray], mem_y: list[np.ndarray]) -> np.ndarray:
    """L-BFGS two-loop recursion for *ascent*: approximately -H⁻¹ g of -λ2, `(2M,)` (NumPy;
    `_two_loop` is the compiled ascent's)."""
    q = grad.copy()
    alphas = []
    for s, y in zip(reversed(mem_s), reversed(mem_y)):
        a = (s @ q) / (y @ s)
        alphas.append(a)
        q -= a * y
    if mem_s:
        q *= (mem_s[-1] @ mem_y[-1]) / (mem_y[-1] @ mem_y[-1])
    for (s, y), a in zip(zip(mem_s, mem_y), reversed(alphas)):
        q += (a - (y @ q) / (y @ s)) * s
    return q


@jit.compiled
def _two_loop(grad: np.ndarray, mem_s: np.ndarray, mem_y: np.ndarray) -> np.ndarray:
    """`_lbfgs_direction` on the memory as rows `(K, 2M)`, K >= 1, oldest first."""
    k = mem_s.shape[0]
    q = grad.copy()
    alphas = np.zeros(k)
    for i in range(k - 1, -1, -1):
        alphas[i] = (mem_s[i] @ q) / (mem_y[i] @ mem_s[i])
        q -= alphas[i] * mem_y[i]
    q *= (mem_s[k - 1] @ mem_y[k - 1]) / (mem_y[k - 1] @ mem_y[k - 1])
    for i in range(k):
        q += (alphas[i] - (mem_y[i] @ q) / (mem_y[i] @ mem_s[i])) * mem_s[i]
    return q


def _quasi_newton(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel, cfg: ExpertConfig,
                  history: list[float], memory: int = 8) -> tuple[np.ndarray, int]:
    """Maximize the exact λ2 over relay positions with L-BFGS and a backtracking line search.

    Plain steepest ascent zig-zags along relay chains (their coordinates are strongly
    coupled); a quasi-Newton model converges in tens of evaluations at ~0.2 ms each.
    Steps are capped at `max_trust_region` metres per coordinate so that the linear
    model never leaps across a link's cutoff. (Written out rather than calling SciPy's
    L-BFGS-B, whose per-iteration overhead of milliseconds would dominate these tiny problems.)
    Compiled where numba runs (`_quasi_newton_loops`, the same steps).
    """
    if jit.ENABLED:
        z, its, lams = _quasi_newton_loops(np.ascontiguousarray(task_xy, dtype=float),
                                           np.ascontiguousarray(relay_xy, dtype=float).ravel().copy(),
                                           channel.kernel_constants(), float(cfg.trust_region),
                                           float(cfg.max_trust_region), int(cfg.max_iters), int(cfg.stall_iters),
                                           float(cfg.stall_rtol), int(memory))
        history.extend(lams.tolist())
        return z.reshape(-1, 2), int(its)
    return _quasi_newton_numpy(task_xy, relay_xy, channel, cfg, history, memory)


@jit.compiled
def _quasi_newton_loops(task_xy: np.ndarray, z: np.ndarray, k: tuple, trust_region: float, max_trust_region: float,
                        max_iters: int, stall_iters: int, stall_rtol: float, memory: int
                        ) -> tuple[np.ndarray, int, np.ndarray]:
    """`_quasi_newton_numpy` compiled: (relays `(2M,)`, iterations, λ2 after each kept step)."""
    n_task = task_xy.shape[0]
    dim = z.shape[0]
    xy = np.empty((n_task + dim // 2, 2))
    xy[:n_task] = task_xy

    def evaluate(zz):  # noqa: ANN001, ANN202
        xy[n_task:] = zz.reshape(-1, 2)
        lam_, grad_ = lambda2_gradient_kernel(xy, k)
        return lam_, grad_[n_task:].copy().ravel()

    lam, g = evaluate(z)
    mem_s = np.zeros((memory, dim))
    mem_y = np.zeros((memory, dim))
    n_mem = 0
    hist = np.zeros(max_iters)
    n_hist = 0
    window = np.zeros(stall_iters + 2)
    window[0] = lam
    n_win = 1
    it = 0
    for it in range(1, max_iters + 1):
        if n_mem:
            d = _two_loop(g, mem_s[:n_mem], mem_y[:n_mem])
        else:
            d = g * (trust_region / max(np.abs(g).max(), 1e-300))
        if g @ d <= 0:  # not an ascent direction: forget the curvature model
            n_mem = 0
            d = g * (trust_region / max(np.abs(g).max(), 1e-300))
        d *= min(1.0, max_trust_region / max(np.abs(d).max(), 1e-300))
        t, slope = 1.0, g @ d
        accepted = False
        lam_new, g_new = lam, g
        while t > 1e-6:
            lam_new, g_new = evaluate(z + t * d)
            if lam_new >= lam + 1e-4 * t * slope:
                accepted = True
                break
            t *= 0.5
        if not accepted:
            if not n_mem:
                break
            n_mem = 0
            continue
        s, y = t * d, g - g_new  # y is the gradient change of the minimized function -λ2
        if s @ y > 1e-12 * (s @ s):
            if n_mem == memory:
                mem_s[:-1] = mem_s[1:].copy()
                mem_y[:-1] = mem_y[1:].copy()
                n_mem -= 1
            mem_s[n_mem] = s
            mem_y[n_mem] = y
            n_mem += 1
        z, lam, g = z + s, lam_new, g_new
        hist[n_hist] = lam
        n_hist += 1
        window[n_win] = lam
        n_win += 1
        if n_win > stall_iters:
            old = window[0]
            window[: n_win - 1] = window[1:n_win].copy()
            n_win -= 1
            if lam - old <= stall_rtol * max(lam, 1e-12):
                break
    return z, it, hist[:n_hist].copy()


def precompile() -> bool:
    """Compile the quasi-Newton loops now (or load them from numba's cache): True, or False where NumPy runs."""
    if jit.ENABLED:
        _quasi_newton(np.array([[0.0, 0.0], [40.0, 0.0]]), np.array([[19.0, 1.0]]), ChannelModel(), ExpertConfig(max_iters=3),
                      [])
    return jit.ENABLED


def _quasi_newton_numpy(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel, cfg: ExpertConfig,
                        history: list[float], memory: int = 8) -> tuple[np.ndarray, int]:
    """`_quasi_newton` in NumPy."""
    n_task = len(task_xy)

    def evaluate(z: np.ndarray) -> tuple[float, np.ndarray]:
        lam, grad = lambda2_gradient_unchecked(np.vstack([task_xy, z.reshape(-1, 2)]), channel)
        return lam, grad[n_task:].ravel()

    z = relay_xy.ravel().copy()
    lam, g = evaluate(z)
    mem_s: list[np.ndarray] = []
    mem_y: list[np.ndarray] = []
    window = [lam]
    it = 0
    for it in range(1, cfg.max_iters + 1):
        d = _lbfgs_direction(g, mem_s, mem_y) if mem_s else g * (cfg.trust_region / max(np.abs(g).max(), 1e-300))
        if g @ d <= 0:  # not an ascent direction: forget the curvature model
            mem_s.clear(), mem_y.clear()
            d = g * (cfg.trust_region / max(np.abs(g).max(), 1e-300))
        d *= min(1.0, cfg.max_trust_region / max(np.abs(d).max(), 1e-300))
        t, slope = 1.0, g @ d
        while t > 1e-6:
            lam_new, g_new = evaluate(z + t * d)
            if lam_new >= lam + 1e-4 * t * slope:
                break
            t *= 0.5
        else:
            if not mem_s:
                break
            mem_s.clear(), mem_y.clear()
            continue
        s, y = t * d, g - g_new  # y is the gradient change of the minimized function -λ2
        if s @ y > 1e-12 * (s @ s):
            mem_s.append(s), mem_y.append(y)
            if len(mem_s) > memory:
                mem_s.pop(0), mem_y.pop(0)
        z, lam, g = z + s, lam_new, g_new
        history.append(lam)
        window.append(lam)
        if len(window) > cfg.stall_iters:
            if lam - window.pop(0) <= cfg.stall_rtol * max(lam, 1e-12):
                break
    return z.reshape(-1, 2), it


def _sdp_ascent(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel, cfg: ExpertConfig,
                history: list[float]) -> tuple[np.ndarray, int]:
    """Iterate Eq. 4 from `relay_xy`, keeping a step only if the exact λ2 rises.

    Δ grows after a kept step and shrinks after a rejected one; the loop stops when λ2
    stalls over `stall_iters` steps or Δ collapses. Returns (relays (M, 2), steps).
    """
    n_task = len(task_xy)
    xy = np.vstack([task_xy, relay_xy])
    lam = algebraic_connectivity(xy, channel)
    delta = cfg.trust_region
    best_window = [lam]
    steps = 0
    for steps in range(1, cfg.max_iters + 1):
        step = _sdp_step(len(xy), len(relay_xy)).solve(xy, n_task, channel, delta)
        if step is None or not np.any(step):
            break
        trial = xy.copy()
        trial[n_task:] += step
        lam_trial = algebraic_connectivity(trial, channel)
        if lam_trial > lam:
            xy, lam = trial, lam_trial
            delta = min(delta * cfg.grow, cfg.max_trust_region)
        else:
            delta *= cfg.shrink
        history.append(lam)
        best_window.append(lam)
        if delta < cfg.min_trust_region:
            break
        if len(best_window) > cfg.stall_iters:
            old = best_window.pop(0)
            if lam - old <= cfg.stall_rtol * max(lam, 1e-12):
                break
    return xy[n_task:], steps


def _near_repeated(xy: np.ndarray, channel: ChannelModel, rtol: float = 0.1) -> bool:
    """True when λ3 is within `rtol` of λ2: the gradient of one eigenvector is then not an
    ascent direction for λ2 and only the SDP (which sees the whole eigenspace) can go on."""
    w = np.linalg.eigvalsh(laplacian(adjacency(xy, channel)))
    return len(w) > 2 and (w[2] - w[1]) <= rtol * max(w[1], 1e-12)


def optimize(task_xy: np.ndarray, relay_xy: np.ndarray | None = None, channel: ChannelModel | None = None,
             config: ExpertConfig | None = None, method: Method | None = None) -> ExpertResult:
    """Maximize λ2 of [task; relay] over relay positions (paper Eq. 4, iterated).

    `relay_xy=None` seeds from the task team's MST (`mst_seed`). An explicit seed must be
    connected: a link past d_c has zero rate and zero gradient, so no step can restore it.
    """
    channel = channel or ChannelModel()
    cfg = config or ExpertConfig()
    method = method or cfg.method
    if method not in ("sdp", "gradient", "hybrid"):
        raise ValueError(f"unknown expert method {method!r}; use 'sdp', 'gradient' or 'hybrid'")
    task_xy = check_positions(task_xy, "task_xy", min_agents=1)
    check_channel(channel)
    check_team_size(task_xy, channel)
    seed = mst_seed(task_xy, channel) if relay_xy is None else check_positions(relay_xy, "relay_xy")
    if len(task_xy) + len(seed) > MAX_AGENTS:
        raise ValueError(f"{len(task_xy)} task + {len(seed)} relays is over the limit of {MAX_AGENTS} agents in all")
    if len(task_xy) + len(seed) < 2:
        raise ValueError("a team needs at least 2 agents (task + relay) to have a connectivity")
    lam0 = algebraic_connectivity(np.vstack([task_xy, seed]), channel)
    if lam0 < DISCONNECTED_LAMBDA2:
        if relay_xy is None:
            raise ValueError("the MST seed is disconnected; this should not happen, please report the team")
        raise ValueError(
            f"the relay seed leaves the team disconnected (λ2 = {lam0:.2e}); links longer than "
            f"d_c = {channel.cutoff_distance:.1f} m carry no gradient: pass relay_xy=None for the MST seed")
    history = [lam0]
    if len(seed) == 0:
        return ExpertResult(seed.copy(), lam0, 0, seed, history)
    relays, its = seed, 0
    if method in ("gradient", "hybrid"):
        relays, n = _quasi_newton(task_xy, relays, channel, cfg, history)
        its += n
    if method == "sdp":
        relays, n = _sdp_ascent(task_xy, relays, channel, cfg, history)
        its += n
    elif method == "hybrid" and _near_repeated(np.vstack([task_xy, relays]), channel):
        polish = replace(cfg, max_iters=min(cfg.max_iters, cfg.polish_iters))
        relays, n = _sdp_ascent(task_xy, relays, channel, polish, history)
        its += n
    lam = algebraic_connectivity(np.vstack([task_xy, relays]), channel)
    return ExpertResult(relays, lam, its, seed, history)
