"""Assign relay robots to planned relay positions (linear assignment, Hungarian method).

The planner returns K relay positions but not which robot goes where. We choose the
assignment that minimizes the *sum of Euclidean travel distances* (Kuhn 1955; solved by
`scipy.optimize.linear_sum_assignment`). With plain (not squared) distances an optimal
assignment never has two straight-line paths that cross: uncrossing two crossing paths
shortens their sum by the triangle inequality. Relays driving straight to their targets
therefore do not cut across each other's paths, which keeps them from colliding.

The other rule, least *squared* distances (the assignment of Turpin, Michael & Kumar's CAPT),
shares a move among many relays: where a plan drops a post at one end of a chain and adds one
at the other, each relay of the chain shifts one post instead of one relay crossing the map.
The patrol uses it while the team waits for its relays, when the one long move is the one that
no connected motion makes (the relay is load-bearing where it stands).

Relays that are failed are never assigned. Relays left over (more available than targets)
are *parked*: they stay where they are, stopped, until a later plan needs them. Parking in
place costs no travel and keeps them out of the way of relays that are moving.
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import maximum_bipartite_matching

from sim.radio import check_positions


def travel_cost(relay_xy: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """Distances `(M, K)` from every relay `(M, 2)` to every target `(K, 2)`."""
    diff = relay_xy[:, None, :] - target_xy[None, :, :]
    return np.sqrt(np.einsum("mkd,mkd->mk", diff, diff))


AssignRule = Literal["distance", "squared"]
"""What an assignment minimizes: total travel, or the sum of squared travel distances."""


def check_assign_rule(rule: str, what: str = "assignment rule") -> AssignRule:
    """`rule` if it is an `AssignRule`, else a one-line ValueError naming `what` and the choices."""
    choices = get_args(AssignRule)
    if rule not in choices:
        raise ValueError(f"{what} {rule!r}: use " + " or ".join(repr(c) for c in choices))
    return rule  # type: ignore[return-value]


def assign_relays(relay_xy: np.ndarray, available: np.ndarray, target_xy: np.ndarray,
                  rule: AssignRule = "distance") -> np.ndarray:
    """Relay index for each target, `(K,)` int, minimizing total travel (`rule="distance"`) or
    the sum of squared travel distances (`"squared"`).

    relay_xy (M, 2) measured positions; available (M,) bool (not failed); target_xy (K, 2)
    with K <= available.sum() (cap the plan first). Raises ValueError otherwise.
    """
    relay_xy = check_positions(relay_xy, "relay_xy")
    target_xy = check_positions(target_xy, "target_xy")
    avail = np.flatnonzero(np.asarray(available, dtype=bool))
    if len(target_xy) > len(avail):
        raise ValueError(f"{len(target_xy)} targets but only {len(avail)} relays available; cap the plan first")
    if len(target_xy) == 0:
        return np.zeros(0, dtype=int)
    check_assign_rule(rule)
    cost = travel_cost(relay_xy[avail], target_xy)  # (A, K)
    rows, cols = linear_sum_assignment(cost if rule == "distance" else cost * cost)
    out = np.empty(len(target_xy), dtype=int)
    out[cols] = avail[rows]
    return out


def bottleneck_assignment(cost: np.ndarray) -> np.ndarray:
    """Column for each row of `cost` `(R, C)`, R <= C, `(R,)` int: the assignment whose largest cost is
    least, and of those the least total cost (a binary search over the cost levels, each a bipartite
    matching of the entries within it)."""
    levels = np.unique(cost)
    lo, hi = 0, len(levels) - 1
    while lo < hi:  # the least level at which every row can be matched within it
        mid = (lo + hi) // 2
        match = maximum_bipartite_matching(csr_matrix(cost <= levels[mid]), perm_type="column")
        lo, hi = (mid + 1, hi) if np.any(match < 0) else (lo, mid)
    capped = np.where(cost <= levels[lo], cost, cost.max() * len(cost) + 1.0)
    return linear_sum_assignment(capped)[1]


def total_travel(relay_xy: np.ndarray, target_xy: np.ndarray, target_relay: np.ndarray) -> float:
    """Sum of straight-line distances (m) of an assignment (for tests and logs)."""
    if len(target_relay) == 0:
        return 0.0
    d = relay_xy[target_relay] - target_xy
    return float(np.sum(np.hypot(d[:, 0], d[:, 1])))


def crossing_pairs(relay_xy: np.ndarray, target_xy: np.ndarray, target_relay: np.ndarray) -> int:
    """Number of pairs of straight relay paths that properly intersect (0 for an optimal assignment).

    Vectorized orientation test over all path pairs; used by tests, not on the hot path.
    """
    a = relay_xy[target_relay]  # (K, 2) path starts
    b = np.asarray(target_xy, dtype=float)  # (K, 2) path ends

    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
                       - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    A, B = a[:, None, :], b[:, None, :]  # path i
    C, D = a[None, :, :], b[None, :, :]  # path j
    o1, o2 = orient(A, B, C), orient(A, B, D)
    o3, o4 = orient(C, D, A), orient(C, D, B)
    cross = (o1 * o2 < 0) & (o3 * o4 < 0)
    return int(np.triu(cross, k=1).sum())
