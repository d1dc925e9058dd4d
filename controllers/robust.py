"""1-robust relay plans: configurations whose team survives the loss of any one relay.

A relay failure breaks the team exactly when the failed relay is a cut vertex of the team as it
stands. While the working relays outnumber what a plan needs, the patrol can spend the extra
ones so that no relay is a cut vertex of the *plan* (`robust_targets`), and a failure is then
not a break once the relays are at their targets. Two constructions, whichever survives best
with the relays there are:

- *twins*: every target of the learned plan whose loss breaks the planned team gets a second
  relay beside it (the pair straddles the target, `twin_m` apart);
- *a robust chain*: the MST seed with every task-task edge split either into twin pairs at the
  usual hops or into hops of at most half the range (then each relay's two neighbours reach
  each other without it), whichever takes fewer relays on that edge;
- *a ring*, where it takes fewer relays than the chain: a closed tour through the task robots
  with every edge split into single hops. A cycle survives the loss of any one of its relays
  (the rest is a path), and a tour costs the MST plus about one edge where the chain costs
  about twice the MST.

Task robots do not fail, so only relays are removed. Why constructions and not the ConvAE
planning for half the range: that plan asks for far more relays than the paired chain needs
(docs/DESIGN.md, "1-robust targets").
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from controllers.limits import MAX_AGENTS
from sim.radio import (CONNECTED_TOL, ChannelModel, adjacency, algebraic_connectivity, check_positions,
                       lambda2_of_adjacencies, mst_edges, pairwise_distances, relays_per_edge,
                       split_edges)

ROBUST_FLOOR = 4 * CONNECTED_TOL  # λ2 the team keeps without any one relay for a plan to count as 1-robust
TWIN_M = 5.4  # m between the two relays of a pair: just over the relays' 5 m clearance, which would push them apart
HALF_RANGE = 0.48  # hop of the robust chain, as a share of d_c: the two hops around a relay sum to under d_c


def removal_lambda2(xy: np.ndarray, candidates: np.ndarray, channel: ChannelModel) -> np.ndarray:
    """λ2 of the team `xy` `(P, 2)` with each of `candidates` `(C,)` removed in turn, `(C,)`.

    One adjacency, C principal submatrices, one batched eigvalsh.
    """
    c = np.asarray(candidates, dtype=int)
    if len(xy) < 3 or len(c) == 0:
        return np.zeros(len(c))
    a = adjacency(xy, channel)  # (P, P)
    keep = np.ones((len(c), len(xy)), dtype=bool)
    keep[np.arange(len(c)), c] = False
    idx = np.nonzero(keep)[1].reshape(len(c), len(xy) - 1)  # (C, P-1)
    return lambda2_of_adjacencies(a[idx[:, :, None], idx[:, None, :]])  # (C, P-1, P-1) submatrices


def worst_loss_lambda2(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel) -> float:
    """The smallest λ2 of the team task `(N, 2)` + relays `(K, 2)` with one relay removed (λ2 of
    the whole team where there are no relays, 0 where it is disconnected as it is)."""
    task_xy, relay_xy = check_positions(task_xy, "task_xy"), check_positions(relay_xy, "relay_xy")
    team = np.vstack([task_xy, relay_xy])
    if len(team) < 2:
        return 0.0
    whole = algebraic_connectivity(team, channel)
    if whole <= CONNECTED_TOL or len(relay_xy) == 0:
        return float(whole)
    return float(min(whole, removal_lambda2(team, len(task_xy) + np.arange(len(relay_xy)), channel).min()))


def survives_any_loss(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel,
                      floor: float = ROBUST_FLOOR) -> bool:
    """Whether the team task `(N, 2)` + relays `(K, 2)` keeps λ2 of at least `floor` with all of its
    relays and without any one of them: a relay failure there is not a break."""
    return worst_loss_lambda2(task_xy, relay_xy, channel) >= floor


def _pairs(xy: np.ndarray, away_xy: np.ndarray, twin_m: float) -> np.ndarray:
    """Each point of `xy` `(C, 2)` as two points `(2C, 2)` `twin_m` apart, straddling it across the
    direction to `away_xy` `(C, 2)` (its nearest neighbour), so that neither link grows by much."""
    d = away_xy - xy
    n = np.hypot(d[:, 0], d[:, 1])[:, None]
    u = np.where(n > 1e-9, d / np.maximum(n, 1e-9), np.array([[1.0, 0.0]]))
    perp = 0.5 * twin_m * np.stack([-u[:, 1], u[:, 0]], axis=1)  # (C, 2)
    return np.concatenate([xy + perp, xy - perp])


def twin_critical(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel, floor: float = ROBUST_FLOOR,
                  twin_m: float = TWIN_M, removal: np.ndarray | None = None) -> np.ndarray:
    """The targets `relay_xy` `(K, 2)` with every one whose loss leaves the planned team (task
    `(N, 2)` + targets) below `floor` replaced by a twin pair: `(K + C, 2)`, the untouched targets
    first, in their order. `removal` `(K,)`: that team's `removal_lambda2` where known."""
    task_xy, relay_xy = check_positions(task_xy, "task_xy"), check_positions(relay_xy, "relay_xy")
    if len(relay_xy) == 0:
        return relay_xy
    team = np.vstack([task_xy, relay_xy])
    lam = removal_lambda2(team, len(task_xy) + np.arange(len(relay_xy)), channel) if removal is None else removal
    crit = lam < floor
    if not crit.any():
        return relay_xy
    gap = relay_xy[crit][:, None, :] - team[None, :, :]  # (C, P, 2)
    dist = np.einsum("cpk,cpk->cp", gap, gap)
    dist[np.arange(crit.sum()), len(task_xy) + np.flatnonzero(crit)] = np.inf
    near = team[np.argmin(dist, axis=1)]  # (C, 2) each critical target's nearest team member
    return np.concatenate([relay_xy[~crit], _pairs(relay_xy[crit], near, twin_m)])


def _chain_counts(task_xy: np.ndarray, channel: ChannelModel, half_range: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The task team's MST (i, j `(E,)`) with relays per edge in a single chain (`(E,)`), in a
    half-range chain (`(E,)`, 0 where the task robots bridge the edge themselves) and whether the
    edge is paired (`(E,)` bool: twin pairs take no more relays than the half-range chain)."""
    i, j, length = mst_edges(task_xy)
    single = relays_per_edge(length, channel.comm_range)  # (E,)
    # an edge the task robots bridge themselves needs no relay (task robots do not fail)
    half = np.where(single > 0, relays_per_edge(length, half_range * channel.cutoff_distance), 0)  # (E,)
    return i, j, single, half, (2 * single <= half) & (single > 0)


def robust_chain(task_xy: np.ndarray, channel: ChannelModel, twin_m: float = TWIN_M,
                 half_range: float = HALF_RANGE, max_relays: int | None = None) -> np.ndarray | None:
    """Relays `(R, 2)` that connect the task team `(N, 2)` along its MST so that it survives the loss
    of any one: each edge split into twin pairs at hops of at most the comm range, or into hops
    of at most `half_range` d_c, whichever takes fewer relays. None where that takes more than
    `max_relays`; ValueError where the team would be over `controllers.limits.MAX_AGENTS` robots."""
    task_xy = check_positions(task_xy, "task_xy")
    if len(task_xy) < 2:
        return np.zeros((0, 2))
    i, j, single, half, paired = _chain_counts(task_xy, channel, half_range)
    size = int(np.where(paired, 2 * single, half).sum())
    if max_relays is not None and size > max_relays:
        return None
    if len(task_xy) + size > MAX_AGENTS:
        raise ValueError(f"a robust chain for {len(task_xy)} task agents needs {size} relays at "
                         f"{channel.power_dbm:g} dBm, over the limit of {MAX_AGENTS} agents in all")
    chain = split_edges(task_xy, i[~paired], j[~paired], half[~paired])
    if not paired.any():
        return chain
    spots = split_edges(task_xy, i[paired], j[paired], single[paired])  # (P, 2)
    ends = task_xy[np.repeat(j[paired], single[paired])]  # each spot's edge direction
    return np.concatenate([chain, _pairs(spots, ends, twin_m)])


def _short_tour(weight: np.ndarray) -> np.ndarray:
    """A closed tour `(N,)` through all nodes of the complete graph with symmetric weights `weight`
    `(N, N)`, short by nearest-neighbour construction and 2-opt (exact is NP-hard; N <= ~12 here)."""
    n = len(weight)
    tour = np.zeros(n, dtype=int)
    free = np.ones(n, dtype=bool)
    free[0] = False
    for k in range(1, n):
        row = np.where(free, weight[tour[k - 1]], np.inf)
        tour[k] = int(np.argmin(row))
        free[tour[k]] = False
    a, b = np.triu_indices(n, 2)  # (P,) candidate 2-opt moves: reverse tour[a+1 .. b]
    keep = ~((a == 0) & (b == n - 1))  # those two edges touch: reversing changes nothing
    a, b = a[keep], b[keep]
    for _ in range(4 * n * n if len(a) else 0):
        ta, ta1, tb, tb1 = tour[a], tour[a + 1], tour[b], tour[(b + 1) % n]
        gain = weight[ta, ta1] + weight[tb, tb1] - weight[ta, tb] - weight[ta1, tb1]  # (P,)
        k = int(np.argmax(gain))
        if gain[k] <= 1e-9:
            break
        tour[a[k] + 1:b[k] + 1] = tour[a[k] + 1:b[k] + 1][::-1].copy()
    return tour


def robust_ring(task_xy: np.ndarray, channel: ChannelModel, max_relays: int | None = None) -> np.ndarray | None:
    """Relays `(R, 2)` on a closed tour through the task team `(N, 2)`, each tour edge split into hops
    of at most the comm range: the tour with the fewest such relays that this search finds (the
    shorter on ties). Losing any one relay cuts one edge of the cycle and leaves a path. None for
    fewer than three task robots (a tour of two is the twin chain), where the task robots need no
    relay, or where it takes more than `max_relays` or the team would pass `MAX_AGENTS` robots."""
    task_xy = check_positions(task_xy, "task_xy")
    if len(task_xy) < 3:
        return None
    _, dist = pairwise_distances(task_xy)
    count = relays_per_edge(dist, channel.comm_range)  # (N, N) relays each edge would take
    tour = _short_tour(count + dist / (len(task_xy) * (dist.max() + 1e-9)))  # lengths only break ties
    i, j = tour, np.roll(tour, -1)
    size = int(count[i, j].sum())
    if size == 0 or (max_relays is not None and size > max_relays) or len(task_xy) + size > MAX_AGENTS:
        return None  # no relay: the task robots need none; the plan stands
    return split_edges(task_xy, i, j, count[i, j])


def robust_targets(task_xy: np.ndarray, relay_xy: np.ndarray, n_avail: int, channel: ChannelModel,
                   floor: float = ROBUST_FLOOR, settle: Callable[[np.ndarray], np.ndarray] | None = None
                   ) -> np.ndarray | None:
    """A 1-robust set of targets `(R, 2)`, R <= `n_avail`, for the task team `(N, 2)` given the
    plan's `relay_xy` `(K, 2)`: the plan itself, the plan with its critical targets twinned, the
    robust chain or the ring, whichever survives the loss of any relay best (at least `floor`) once moved
    where relays may stop (`settle`, e.g. off the lanes and apart); None where none does with the
    relays there are."""
    task_xy, relay_xy = check_positions(task_xy, "task_xy"), check_positions(relay_xy, "relay_xy")
    team = np.vstack([task_xy, relay_xy])
    removal = (removal_lambda2(team, len(task_xy) + np.arange(len(relay_xy)), channel)
               if len(team) >= 3 and len(relay_xy) else None)
    cands = [relay_xy] if removal is None or removal.min() >= floor else []  # settling rarely makes it robust
    if removal is not None and len(relay_xy) + int(np.sum(removal < floor)) <= n_avail:
        cands.append(twin_critical(task_xy, relay_xy, channel, floor, removal=removal))
    chain = robust_chain(task_xy, channel, max_relays=n_avail)
    # the ring only where it saves relays: where the chain fits, its pairs and short hops are stiffer
    ring = robust_ring(task_xy, channel, max_relays=n_avail if chain is None else len(chain) - 1)
    cands += [c for c in (chain, ring) if c is not None]
    best, best_lam = None, 0.0
    for cand in cands:
        if settle is not None and len(cand):
            cand = settle(cand)
        lam = worst_loss_lambda2(task_xy, cand, channel)
        if lam >= floor and lam > best_lam + 1e-9:  # ties (to rounding) go to the earlier: the plan first
            best, best_lam = cand, lam
    return best
