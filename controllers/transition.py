"""Transitions between relay configurations that are certified to keep the team connected.

When every robot moves in step along the straight line from its start to its end position
(all arriving together), the distance between any two robots is at every moment at most the
larger of its two ends' (the norm is convex), the rate R(d) falls with distance, and λ2 only
grows with link weights. So λ2 along the way is at least

    λ2(min(A(start), A(end)))          (element-wise minimum of the two adjacencies, Eqs. 1-3),

a *certificate* of the whole motion computed from its two ends. The high-level controller
uses it to refuse waypoints that no straight motion reaches connected (a new plan whose
chains run elsewhere) and to stage through a configuration that is certified instead.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from controllers.assignment import assign_relays
from controllers.expert import mst_seed
from sim.radio import ChannelModel, adjacency, lambda2_of_adjacencies

STAGE_HOPS = (1.0, 0.9, 0.8, 0.7, 0.6)  # MST-seed hop lengths tried, as shares of the comm range


def transition_certificate(start_xy: np.ndarray, end_xy: np.ndarray, channel: ChannelModel) -> float:
    """A lower bound of λ2 along the in-step straight motion from `start_xy` to `end_xy` `(P, 2)`
    (row k is the same robot at both ends)."""
    if len(start_xy) < 2:
        return 1.0
    a = np.minimum(adjacency(start_xy, channel), adjacency(end_xy, channel))  # (P, P)
    return float(lambda2_of_adjacencies(a[None])[0])


def staging_goals(task_xy: np.ndarray, relay_xy: np.ndarray, working: np.ndarray, channel: ChannelModel,
                  clear: Callable[[np.ndarray], np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The best-certified staging configuration for the team as it stands, or None.

    Candidates: the task team's MST seed (`controllers.expert.mst_seed`) at each hop length of
    `STAGE_HOPS` that fits the working relays, moved clear by `clear`, its posts assigned to the
    nearest working relays (Hungarian); the relays it leaves over stay where they are.
    task_xy (N, 2), relay_xy (M, 2), working (M,) bool. Returns (goal_xy `(M, 2)` for every
    relay, target_relay `(K,)` the relays given a post, certificate).
    """
    best: tuple[np.ndarray, np.ndarray, float] | None = None
    start = np.vstack([task_xy, relay_xy[working]])
    for share in STAGE_HOPS:
        seed = mst_seed(task_xy, channel, share * channel.comm_range)
        if len(seed) > int(working.sum()):
            break  # shorter hops need still more relays
        if clear is not None and len(seed):
            seed = clear(seed)
        goal = relay_xy.copy()
        target_relay = assign_relays(relay_xy, working, seed) if len(seed) else np.zeros(0, dtype=int)
        goal[target_relay] = seed
        cert = transition_certificate(start, np.vstack([task_xy, goal[working]]), channel)
        if best is None or cert > best[2]:
            best = (goal, target_relay, cert)
    return best


def in_step_velocity(relay_xy: np.ndarray, goal_xy: np.ndarray, max_speed: float, k_goal: float,
                     arrive_tol: float) -> np.ndarray:
    """Velocities `(M, 2)` that bring every relay to its goal at the same moment: the farthest at
    min(max_speed, k_goal · its distance), the others at the same share of their distances."""
    d = goal_xy - relay_xy  # (M, 2)
    dist = np.hypot(d[:, 0], d[:, 1])  # (M,)
    far = float(dist.max(initial=0.0))
    if far <= arrive_tol:
        return np.zeros_like(d)
    return d * (min(max_speed, k_goal * far) / far)
