"""Compiled kernels of the radio model's hot paths: rates, λ2, its gradient and its smooth bound.

The motion layer evaluates λ2 several times per robot team at every control step and the
expert's ascent tens of times per plan; for teams of 5-20 robots NumPy spends most of such a
call on dispatching a dozen small-array operations, not on the eigensolve. These loops do the
same arithmetic (Eqs. 1-3, then one LAPACK `eigh` / `eigvalsh`) in one compiled call; the
callers in `sim.radio` and `controllers.motion` keep their NumPy code as the reference that
tests hold these to (tests/test_radio_kernels.py), and as the path that runs without numba or
with RELAYNET_NO_NUMBA=1 (`sim.jit.ENABLED`).

Every kernel takes the channel as `ChannelModel.kernel_constants()`:
(C, n / 2, d_t, slope at d_t, d_c, cutoff rate).
"""

from __future__ import annotations

import math

import numpy as np

from sim import jit

_TWO_OVER_SQRT_PI = 2.0 / math.sqrt(math.pi)


@jit.compiled
def _rate(e: float, c: float, half_n: float, dt: float, slope: float, cutoff: float) -> float:
    """Eq. 3 at one distance `e` m (`ChannelModel.rate`)."""
    if e <= dt:
        return math.erf(c * max(e, 1e-9) ** (-half_n))
    return max(cutoff + slope * (e - dt), 0.0)


@jit.compiled
def _rate_slope(e: float, c: float, half_n: float, dt: float, slope: float, dc: float, cutoff: float
                ) -> tuple[float, float]:
    """(rate, d rate / d distance) at one distance `e` m (`ChannelModel.rate_and_slope`)."""
    if e <= dt:
        nd = max(e, 1e-9)
        u = c * nd ** (-half_n)
        return math.erf(u), -_TWO_OVER_SQRT_PI * half_n * math.exp(-u * u) * u / nd
    return max(cutoff + slope * (e - dt), 0.0), (slope if e < dc else 0.0)


@jit.compiled
def _laplacian(a: np.ndarray) -> np.ndarray:
    """L = diag(A 1) - A of a symmetric adjacency `(N, N)`."""
    lap = -a
    for i in range(a.shape[0]):
        lap[i, i] = a[i].sum()
    return lap


@jit.compiled
def _rates_slopes_dists(xy: np.ndarray, k: tuple, margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, R'(d + margin), d) `(N, N)` each for a team `(N, 2)`; zero diagonals."""
    c, half_n, dt, slope, dc, cutoff = k
    n = xy.shape[0]
    a = np.zeros((n, n))
    s = np.zeros((n, n))
    d = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
            dist = math.sqrt(dx * dx + dy * dy)
            r, sl = _rate_slope(dist + margin, c, half_n, dt, slope, dc, cutoff)
            a[i, j] = a[j, i] = r
            s[i, j] = s[j, i] = sl
            d[i, j] = d[j, i] = dist
    return a, s, d


@jit.compiled
def _gradient(xy: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """Σ_j coef_ij (x_i - x_j) `(N, 2)` for a symmetric `coef` `(N, N)`."""
    n = xy.shape[0]
    g = np.zeros((n, 2))
    for i in range(n):
        for j in range(n):
            g[i, 0] += coef[i, j] * (xy[i, 0] - xy[j, 0])
            g[i, 1] += coef[i, j] * (xy[i, 1] - xy[j, 1])
    return g


@jit.compiled
def lambda2_gradient(xy: np.ndarray, k: tuple) -> tuple[float, np.ndarray]:
    """λ2 and ∂λ2/∂x `(N, 2)` of a team `(N, 2)`, N >= 2 (`sim.radio.lambda2_gradient_unchecked`)."""
    n = xy.shape[0]
    a, s, d = _rates_slopes_dists(xy, k, 0.0)
    w, v = np.linalg.eigh(_laplacian(a))
    coef = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if d[i, j] > 0.0:
                dv = v[i, 1] - v[j, 1]
                coef[i, j] = dv * dv * s[i, j] / d[i, j]
    return w[1], _gradient(xy, coef)


@jit.compiled
def smooth_lambda2(xy: np.ndarray, k: tuple, beta: float, margin: float) -> tuple[float, float, np.ndarray]:
    """(h, λ2, ∇h `(N, 2)`) of a team `(N, 2)`, N >= 2, every distance `margin` m longer
    (`controllers.motion.smooth_lambda2`: h = λ2 - log Σ_{j>=2} exp(-β (λ_j - λ2)) / β)."""
    n = xy.shape[0]
    a, s, d = _rates_slopes_dists(xy, k, margin)
    lam, vec = np.linalg.eigh(_laplacian(a))
    lam2 = lam[1]
    e = np.exp(-beta * (lam[1:] - lam2))  # (N-1,)
    total = e.sum()
    kept = 0.0
    for j in range(n - 1):
        if e[j] > 1e-9:  # eigenvalues far above λ2 carry no weight
            kept += e[j]
    coef = np.zeros((n, n))
    for j in range(n - 1):
        if e[j] <= 1e-9:
            continue
        wj = e[j] / kept
        for p in range(n):
            for q in range(p + 1, n):
                dv = vec[p, j + 1] - vec[q, j + 1]
                coef[p, q] += wj * dv * dv
    for p in range(n):
        for q in range(p + 1, n):
            c = coef[p, q] * s[p, q] / d[p, q] if d[p, q] > 0.0 else 0.0
            coef[p, q] = c
            coef[q, p] = c
    return lam2 - math.log(total) / beta, lam2, _gradient(xy, coef)


@jit.compiled
def stretched_lambda2(xy: np.ndarray, k: tuple, stretch: np.ndarray, margin: float) -> float:
    """λ2 of a team `(N, 2)`, N >= 2, with each pair's distance d_ij + stretch_i + stretch_j +
    margin (`stretch` `(N,)` m; zeros: the team as it is, `margin` longer)."""
    c, half_n, dt, slope, dc, cutoff = k
    n = xy.shape[0]
    a = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
            r = _rate(math.sqrt(dx * dx + dy * dy) + stretch[i] + stretch[j] + margin, c, half_n, dt, slope, cutoff)
            a[i, j] = a[j, i] = r
    return np.linalg.eigvalsh(_laplacian(a))[1]


@jit.compiled
def min_lambda2(teams: np.ndarray, k: tuple, margin: float) -> float:
    """Least λ2 over a batch of teams `(S, N, 2)`, N >= 2, every distance `margin` m longer."""
    zero = np.zeros(teams.shape[1])
    least = np.inf
    for t in range(teams.shape[0]):
        least = min(least, stretched_lambda2(np.ascontiguousarray(teams[t]), k, zero, margin))
    return least


def precompile() -> bool:
    """Compile the kernels now (or load them from numba's cache): True, or False where NumPy runs.
    `make setup` calls it, so that a patrol's first control step does not wait for the compiler."""
    if not jit.ENABLED:
        return False
    k = (1.0, 1.26, 10.0, -0.01, 30.0, 0.23)
    xy = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    lambda2_gradient(xy, k)
    smooth_lambda2(xy, k, 100.0, 0.0)
    min_lambda2(xy[None], k, 0.0)
    stretched_lambda2(xy, k, np.zeros(3), 0.0)
    return True


__all__ = ["lambda2_gradient", "smooth_lambda2", "stretched_lambda2", "min_lambda2",
           "precompile"]
