"""Radio model and algebraic connectivity of a robot team.

Implements the piecewise channel model of Mox, Kumar & Ribeiro, "Learning
Connectivity-Maximizing Network Configurations", RA-L 7(2), 2022 (Eqs. 1-3), after
Fink et al. 2011, and the algebraic connectivity λ2 of the weighted communication graph
(Fiedler 1973). Everything here is the *world*: it imports nothing from `controllers`.

Conventions: positions `xy` are `(N, 2)` arrays in metres; distances and rates are
elementwise; transmit power is in dBm.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field

import numpy as np
from scipy.special import erf, erfinv

from sim import jit, radio_kernels

CONNECTED_TOL = 5e-4
"""λ2 above this counts as connected (the paper's evaluation threshold)."""

POWER_RANGE_DBM = (-30.0, 40.0)
"""Transmit powers accepted by the model; outside it the constants stop being physical."""

CUTOFF_RATE = 0.2320007930054694
"""Fixed rate r_t at the transition distance d_t (reproduces the paper's figures)."""


def check_positions(xy: np.ndarray, name: str = "xy", min_agents: int = 0) -> np.ndarray:
    """Validate and return `xy` as a float `(N, 2)` array, else raise a one-line ValueError."""
    arr = np.asarray(xy, dtype=float)
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2) in metres, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf; pass finite positions in metres")
    if arr.shape[0] < min_agents:
        raise ValueError(f"{name} needs at least {min_agents} agents, got {arr.shape[0]}")
    return arr


def check_power(power_dbm: float) -> float:
    """Validate a transmit power in dBm: a real number in `POWER_RANGE_DBM`."""
    if isinstance(power_dbm, (str, bytes, bool)) or not isinstance(power_dbm, numbers.Real):
        raise ValueError(f"transmit power must be a number in dBm, got {power_dbm!r} ({type(power_dbm).__name__})")
    p = float(power_dbm)
    lo, hi = POWER_RANGE_DBM
    if not np.isfinite(p) or not lo <= p <= hi:
        raise ValueError(f"transmit power {power_dbm!r} dBm is outside the supported range [{lo}, {hi}] dBm")
    return p


@dataclass(frozen=True)
class ChannelModel:
    """Piecewise channel model R(d) of the paper's Eq. 3.

    Below the transition distance d_t the rate is R̄(d) = erf(sqrt(P_R / N0)) with
    P_R = P_T K d^-n (Eqs. 1-2); between d_t and d_c it continues linearly with R̄'s
    slope at d_t; past the zero crossing d_c it is 0.
    """

    power_dbm: float = 0.0
    path_loss_db: float = -53.0  # L0 = 10 log10(K), K = 5.01e-6
    noise_dbm: float = -70.0  # N0
    decay: float = 2.52  # n
    cutoff_rate: float = CUTOFF_RATE
    _c: float = field(init=False, repr=False)
    _dt: float = field(init=False, repr=False)
    _slope: float = field(init=False, repr=False)
    _dc: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "power_dbm", check_power(self.power_dbm))
        snr_1m = 10.0 ** ((self.power_dbm + self.path_loss_db - self.noise_dbm) / 10.0)
        c = np.sqrt(snr_1m)
        dt = (snr_1m / erfinv(self.cutoff_rate) ** 2) ** (1.0 / self.decay)
        slope = float(self._rbar_slope(np.asarray(dt), c))
        object.__setattr__(self, "_c", float(c))
        object.__setattr__(self, "_dt", float(dt))
        object.__setattr__(self, "_slope", slope)
        object.__setattr__(self, "_dc", float(dt - self.cutoff_rate / slope))

    def _rbar(self, d: np.ndarray, c: float) -> np.ndarray:
        """Eq. 1: R̄(d) = erf(C d^(-n/2))."""
        return erf(c * d ** (-self.decay / 2.0))

    def _rbar_slope(self, d: np.ndarray, c: float) -> np.ndarray:
        """dR̄/dd, negative for d > 0."""
        u = c * d ** (-self.decay / 2.0)
        return -(2.0 / np.sqrt(np.pi)) * np.exp(-(u**2)) * (self.decay / 2.0) * u / d

    @property
    def transition_distance(self) -> float:
        """d_t (m): where R̄ equals the cutoff rate and the linear tail begins."""
        return self._dt

    @property
    def cutoff_distance(self) -> float:
        """d_c (m): the rate is zero at and beyond this distance."""
        return self._dc

    @property
    def comm_range(self) -> float:
        """Longest hop the MST seed accepts (m): 29 m at 0 dBm, just under d_c, scaled with power."""
        return 29.0 * 10.0 ** (self.power_dbm / (10.0 * self.decay))

    def rate(self, d: np.ndarray) -> np.ndarray:
        """Eq. 3: normalized rate R(d) in [0, 1], elementwise over distances `d` (m)."""
        d = np.asarray(d, dtype=float)
        safe = np.maximum(d, 1e-9)  # R̄ -> 1 as d -> 0; avoid 0 ** negative
        near = self._rbar(np.minimum(safe, self._dt), self._c)
        tail = np.maximum(self.cutoff_rate + self._slope * (d - self._dt), 0.0)
        return np.where(d <= self._dt, near, tail)

    def rate_slope(self, d: np.ndarray) -> np.ndarray:
        """dR/dd elementwise (≤ 0); zero past d_c, where a link carries no gradient."""
        return self.rate_and_slope(d)[1]

    def rate_and_slope(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`(rate(d), rate_slope(d))` in one pass: the optimizer's inner loop needs both."""
        d = np.asarray(d, dtype=float)
        near_d = np.minimum(np.maximum(d, 1e-9), self._dt)
        u = self._c * near_d ** (-self.decay / 2.0)
        inside = d <= self._dt
        rate = np.where(inside, erf(u), np.maximum(self.cutoff_rate + self._slope * (d - self._dt), 0.0))
        near_slope = -(self.decay / np.sqrt(np.pi)) * np.exp(-(u * u)) * u / near_d  # dR̄/dd
        slope = np.where(inside, near_slope, np.where(d < self._dc, self._slope, 0.0))
        return rate, slope

    def kernel_constants(self) -> tuple[float, float, float, float, float, float]:
        """(C, n / 2, d_t, slope at d_t, d_c, cutoff rate): the channel as `sim.radio_kernels` takes it."""
        return (self._c, self.decay / 2.0, self._dt, self._slope, self._dc, float(self.cutoff_rate))

    def distance_scale(self, reference: "ChannelModel") -> float:
        """Factor s = d_c(reference) / d_c(self) with rate_self(d) == rate_reference(s d).

        Transmit power only rescales distance (d_c ∝ 10^(P / 10n)): a planner built for
        `reference` serves this channel on positions multiplied by s, outputs divided by s.
        """
        return reference.cutoff_distance / self.cutoff_distance

    def with_power(self, power_dbm: float) -> "ChannelModel":
        """The same radio at another transmit power."""
        return ChannelModel(power_dbm, self.path_loss_db, self.noise_dbm, self.decay, self.cutoff_rate)


def check_channel(channel: object) -> "ChannelModel":
    """`channel` if it is a ChannelModel, else a one-line TypeError saying how to make one."""
    if not isinstance(channel, ChannelModel):
        raise TypeError(f"channel must be a ChannelModel (e.g. ChannelModel(power_dbm=0.0)), "
                        f"got {type(channel).__name__}")
    return channel


def pairwise_distances(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (diff: (N, N, 2) with diff[i, j] = x_i - x_j, dist: (N, N))."""
    diff = xy[:, None, :] - xy[None, :, :]
    return diff, np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))


def adjacency(xy: np.ndarray, channel: ChannelModel) -> np.ndarray:
    """Weighted adjacency A_ij = R(|x_i - x_j|), A_ii = 0; `(N, N)`."""
    xy = check_positions(xy)
    check_channel(channel)
    return _rates(pairwise_distances(xy)[1], channel)


def _rates(dist: np.ndarray, channel: ChannelModel) -> np.ndarray:
    """The adjacency `(N, N)` of pair distances `dist` `(N, N)`."""
    a = channel.rate(dist)
    np.fill_diagonal(a, 0.0)
    return a


def laplacian(a: np.ndarray) -> np.ndarray:
    """Graph Laplacian L = diag(A 1) - A of a weighted adjacency `(N, N)`."""
    return np.diag(a.sum(axis=1)) - a


def fiedler(xy: np.ndarray, channel: ChannelModel) -> tuple[float, np.ndarray]:
    """λ2 of L(x) and a unit Fiedler vector `(N,)`."""
    xy = check_positions(xy, min_agents=2)
    w, v = np.linalg.eigh(laplacian(adjacency(xy, channel)))
    return float(w[1]), v[:, 1]


def algebraic_connectivity(xy: np.ndarray, channel: ChannelModel) -> float:
    """λ2, the second smallest eigenvalue of the team's Laplacian (0 if disconnected)."""
    xy = check_positions(xy, min_agents=2)
    if jit.ENABLED:  # one compiled call: the motion layer and the planner ask this many times a step
        check_channel(channel)
        return float(radio_kernels.stretched_lambda2(xy, channel.kernel_constants(), np.zeros(len(xy)), 0.0))
    return float(np.linalg.eigvalsh(laplacian(adjacency(xy, channel)))[1])


def connected(xy: np.ndarray, channel: ChannelModel, tol: float = CONNECTED_TOL) -> bool:
    """True when λ2 exceeds the paper's connectivity tolerance (5e-4).

    Relay extraction asks this of many candidate sets, most of them split: compiled, it is one
    λ2 call; on the NumPy path a team whose links shorter than d_c do not join it is answered
    by a few boolean matrix products instead of the rates and an eigensolve (λ2 = 0).
    """
    xy = check_positions(xy, min_agents=2)
    check_channel(channel)
    if jit.ENABLED:
        return float(radio_kernels.stretched_lambda2(xy, channel.kernel_constants(), np.zeros(len(xy)), 0.0)) > tol
    _, dist = pairwise_distances(xy)
    if tol > 0.0 and not _joined(dist < channel.cutoff_distance):
        return False
    return float(np.linalg.eigvalsh(laplacian(_rates(dist, channel)))[1]) > tol  # = algebraic_connectivity


def links_join(xy: np.ndarray, reach: float) -> bool:
    """Whether the graph with an edge between agents closer than `reach` m is connected; `xy` `(N, 2)`."""
    return _joined(pairwise_distances(check_positions(xy))[1] < reach)


def _joined(hop: np.ndarray) -> bool:
    """Whether the graph of a boolean adjacency `(N, N)` with a true diagonal is connected."""
    reach = hop.astype(np.float32)
    for _ in range(max(1, int(np.ceil(np.log2(max(len(hop), 2)))))):  # paths of 2^k hops after k squarings
        if reach[0].all():
            break
        reach = (reach @ reach > 0.0).astype(np.float32)
    return bool(reach[0].all())


def rate_gradient(xy: np.ndarray, channel: ChannelModel) -> np.ndarray:
    """∂A_ij/∂x_i as `(N, N, 2)`: R'(d_ij) (x_i - x_j) / d_ij (∂A_ij/∂x_j is its negative)."""
    xy = check_positions(xy)
    diff, dist = pairwise_distances(xy)
    safe = np.where(dist > 0, dist, 1.0)
    g = (channel.rate_slope(dist) / safe)[:, :, None] * diff
    g[dist == 0] = 0.0
    return g


def lambda2_gradient(xy: np.ndarray, channel: ChannelModel) -> tuple[float, np.ndarray]:
    """λ2 and its gradient with respect to every position, `(N, 2)`.

    For a simple eigenvalue, dλ2 = vᵀ dL v = Σ_{i<j} dA_ij (v_i - v_j)², so
    ∂λ2/∂x_i = Σ_j (v_i - v_j)² ∂A_ij/∂x_i.
    """
    return lambda2_gradient_unchecked(check_positions(xy, min_agents=2), channel)


def lambda2_gradient_unchecked(xy: np.ndarray, channel: ChannelModel) -> tuple[float, np.ndarray]:
    """`lambda2_gradient` for a float `(N, 2)` array already known finite, N >= 2.

    One pass over the pair distances for λ2 and its gradient: this is the inner loop of the
    expert and of the planner's refinement, called tens of times per solve (compiled:
    `sim.radio_kernels.lambda2_gradient`; `lambda2_gradient_numpy` is the reference).
    """
    if jit.ENABLED:
        lam, grad = radio_kernels.lambda2_gradient(np.ascontiguousarray(xy, dtype=float), channel.kernel_constants())
        return float(lam), grad
    return lambda2_gradient_numpy(xy, channel)


def lambda2_gradient_numpy(xy: np.ndarray, channel: ChannelModel) -> tuple[float, np.ndarray]:
    """`lambda2_gradient_unchecked` in NumPy."""
    _, dist = pairwise_distances(xy)  # (N, N)
    a, slope = channel.rate_and_slope(dist)
    np.fill_diagonal(a, 0.0)
    w, vecs = np.linalg.eigh(laplacian(a))
    v = vecs[:, 1]
    # (N, N): (v_i - v_j)² R'(d_ij) / d_ij, zero on the diagonal and for coincident agents
    coef = (v[:, None] - v[None, :]) ** 2 * slope / np.where(dist > 0, dist, np.inf)
    # Σ_j coef_ij (x_i - x_j) = x_i Σ_j coef_ij - Σ_j coef_ij x_j
    return float(w[1]), coef.sum(axis=1)[:, None] * xy - coef @ xy


def power_to_connect(xy: np.ndarray, channel: ChannelModel | None = None, step_db: float = 0.2,
                     start_dbm: float = 0.0, max_dbm: float = POWER_RANGE_DBM[1]) -> float:
    """Lowest power start + k·step (dBm) at which the team is connected (paper §III).

    Returns `inf` if even `max_dbm` does not connect it. Powers below the one whose d_c
    spans the longest minimum-spanning-tree edge cannot connect, so the search starts there.
    """
    base = ChannelModel() if channel is None else check_channel(channel)
    xy = check_positions(xy, min_agents=2)
    if not (np.isfinite(step_db) and step_db > 0):
        raise ValueError(f"step_db must be a positive number of dB, got {step_db!r}")
    start_dbm, max_dbm = check_power(start_dbm), check_power(max_dbm)
    if start_dbm > max_dbm:
        raise ValueError(f"start_dbm ({start_dbm:g}) is above max_dbm ({max_dbm:g})")
    bottleneck = float(mst_edges(xy)[2].max(initial=0.0))  # coincident agents are edges of length 0
    dc0 = base.with_power(start_dbm).cutoff_distance
    # d_c(P) = d_c(start) 10^((P - start) / (10 n)); first step whose d_c exceeds the bottleneck
    need_db = 10.0 * base.decay * np.log10(max(bottleneck, 1e-9) / dc0)
    k = max(0, int(np.floor(need_db / step_db)))
    while start_dbm + k * step_db <= max_dbm + 1e-9:
        p = round(start_dbm + k * step_db, 10)
        if connected(xy, base.with_power(p)):
            return p
        k += 1
    return float("inf")


def mst_edges(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Euclidean minimum spanning tree of `xy` `(N, 2)`: (i `(N-1,)`, j `(N-1,)`, length `(N-1,)`)."""
    xy = check_positions(xy)
    if len(xy) < 2:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int), np.zeros(0)
    _, dist = pairwise_distances(xy)
    i, j = dense_mst(dist)
    return i, j, dist[i, j]


def dense_mst(weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum spanning tree of the complete graph with symmetric link weights `weight` `(N, N)`:
    its links (i `(N-1,)`, j `(N-1,)`).

    Prim's algorithm on the dense matrix, one vectorized pass per added node: for the team sizes
    here (N <= ~100) it is ~20x faster than SciPy's sparse csgraph, which the patrol would call at
    every control step, and zero weights (coincident points) stay links.
    """
    n = len(weight)
    if n < 2:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    best = np.array(weight[0], dtype=float)  # (N,) weight of each node's cheapest link to the tree
    parent = np.zeros(n, dtype=int)
    best[0] = np.inf
    inside = np.zeros(n, dtype=bool)
    inside[0] = True
    child = np.empty(n - 1, dtype=int)
    for k in range(n - 1):
        j = int(np.argmin(best))
        child[k] = j
        inside[j] = True
        best[j] = np.inf
        closer = ~inside & (weight[j] < best)
        best[closer] = weight[j][closer]
        parent[closer] = j
    return parent[child], child


def relays_per_edge(length: np.ndarray, hop_m: float) -> np.ndarray:
    """Relays `(E,)` int that split edges of `length` `(E,)` m into hops of at most `hop_m`: ceil(d / hop) - 1."""
    return np.maximum(np.ceil(np.asarray(length, float) / hop_m).astype(int) - 1, 0)


def split_edges(xy: np.ndarray, i: np.ndarray, j: np.ndarray, count: np.ndarray) -> np.ndarray:
    """`count[e]` relays evenly spaced on each edge (xy[i[e]], xy[j[e]]), so that edge has
    count + 1 equal hops: `(Σ count, 2)`, edge by edge."""
    count = np.asarray(count, dtype=int)
    edge = np.repeat(np.arange(len(count)), count)  # (M,) edge of each relay
    rank = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)  # (M,) its place on the edge
    frac = (rank + 1) / (count[edge] + 1)  # (M,) position along the edge
    a, b = xy[i[edge]], xy[j[edge]]
    return a + frac[:, None] * (b - a)


def spread_on_mst(xy: np.ndarray, budget: int) -> np.ndarray:
    """`budget` relays `(budget, 2)` on the MST edges of `xy` `(N, 2)`, each to the edge whose hops
    are longest at the time (so the longest hop ends as short as `budget` relays make it); an edge
    with k relays has k + 1 equal hops."""
    i, j, length = mst_edges(xy)  # (E,)
    count = np.zeros(len(length), int)
    for _ in range(budget if len(length) else 0):
        count[np.argmax(length / (count + 1))] += 1
    return split_edges(xy, i, j, count)


def mst_relays(xy: np.ndarray, hop_m: float) -> int:
    """Relays that split every MST edge of `xy` `(N, 2)` into hops of at most `hop_m`."""
    return int(relays_per_edge(mst_edges(xy)[2], hop_m).sum())


def lambda2_of_adjacencies(a: np.ndarray) -> np.ndarray:
    """λ2 of each weighted adjacency in a batch `(C, P, P)` -> `(C,)`: one batched eigvalsh."""
    lap = np.einsum("cij->ci", a)[:, :, None] * np.eye(a.shape[1]) - a
    return np.linalg.eigvalsh(lap)[:, 1]


def batch_algebraic_connectivity(xy: np.ndarray, channel: ChannelModel, margin_m: float = 0.0) -> np.ndarray:
    """λ2 of each team in a batch of same-size teams `(C, P, 2)` -> `(C,)`, P >= 2, with every
    distance taken `margin_m` longer (a range margin; 0: the teams as they are)."""
    d = xy[:, :, None, :] - xy[:, None, :, :]
    a = channel.rate(np.sqrt(np.einsum("cijk,cijk->cij", d, d)) + margin_m)  # (C, P, P)
    idx = np.arange(xy.shape[1])
    a[:, idx, idx] = 0.0
    return lambda2_of_adjacencies(a)
