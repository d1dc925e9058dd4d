"""Reconnect a broken team by the least relay motion: waypoints next to where the relays stand.

When a relay the team could not lose fails, the next plan is made for the team without it, and
the assignment sends the working relays to its posts, which can lie 100 m and more from where
they stand: the team stays broken until they are most of the way. A team that was connected a
moment before usually needs far less: the chain around the gap closes up, each relay sliding a
fraction of a hop. `reconnect` finds such a configuration from the relays' measured positions,
so that the break lasts about as long as the longest of those short moves takes to drive.

Method: a penalty on every link of a spanning tree that is longer than `reach` · d_c, the tree
being the minimum spanning tree of the team weighted by those overshoots (so that it runs
through the relays that can close a gap), and gradient steps on the relays alone, the tree
recomputed at every step. Links between two task robots cannot be shortened by moving relays:
within d_c they ask nothing, past it they weigh more than any relay route, so the tree bridges
them with relays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.assignment import bottleneck_assignment, travel_cost
from controllers.robust import removal_lambda2
from sim.radio import (CONNECTED_TOL, ChannelModel, algebraic_connectivity, check_positions, dense_mst,
                       mst_relays, pairwise_distances)

FIXED_GAP_WEIGHT = 1e9  # tree weight of an overlong task-task link: bridged by relays wherever they can


@dataclass(frozen=True)
class RepairConfig:
    """How far `reconnect` closes the team's links, and how hard it tries."""

    reach: float = 0.9  # share of d_c every link of the tree is pulled under: slack for the barrier to hold
    step: float = 0.5  # share of each link's overshoot one gradient step removes
    iters: int = 300  # gradient steps at most
    stall_iters: int = 20  # ...and stop once this many in a row have not cut the largest overshoot by 1 %
    floor: float = 2 * CONNECTED_TOL  # λ2 the configuration must reach to be returned
    partway: tuple[float, ...] = (0.25, 0.5)  # shares of the way to `toward_xy` the steps also start from


def _overshoot_tree(xy: np.ndarray, n_task: int, limit: float, d_c: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The spanning tree of the team `xy` `(P, 2)` (task robots first) with the least squared
    overshoot past `limit` m: its links as (i `(E,)`, j `(E,)`, overshoot m `(E,)`, 0 where short
    or where both ends are task robots, which no step moves)."""
    _, dist = pairwise_distances(xy)  # (P, P)
    over = np.maximum(dist - limit, 0.0)  # (P, P)
    # task-task links: nothing to pull within range, and only relays can bridge one beyond it
    over[:n_task, :n_task] = 0.0
    weight = over**2 + 1e-6 * dist  # the length breaks ties
    weight[:n_task, :n_task] = np.where(dist[:n_task, :n_task] > d_c, FIXED_GAP_WEIGHT, weight[:n_task, :n_task])
    i, j = dense_mst(weight)
    return i, j, over[i, j]


def reconnect(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel,
              cfg: RepairConfig = RepairConfig(), toward_xy: np.ndarray | None = None) -> np.ndarray | None:
    """Relay positions `(M, 2)` near `relay_xy` `(M, 2)` that connect the task robots `task_xy`
    `(N, 2)` (which stay where they are) with λ2 ≥ `cfg.floor`; None where the steps find none.

    With `toward_xy` `(M, 2)` (where the relays are headed), the steps also start from points
    part of the way there (`cfg.partway`), and of the configurations found the one whose longest
    move from `relay_xy` is shortest is returned. Why: the steps settle in the nearest
    equilibrium, which can leave a gap that one more relay would close; relays already headed
    for the plan's posts bring such a relay along.
    """
    task_xy, relay_xy = check_positions(task_xy, "task_xy"), check_positions(relay_xy, "relay_xy")
    n, m = len(task_xy), len(relay_xy)
    if m == 0 or n < 2 or mst_relays(task_xy, channel.cutoff_distance) > m:
        return None  # nothing to move, or more relays needed than there are: no step would find one
    starts = [relay_xy]
    if toward_xy is not None:
        way = check_positions(toward_xy, "toward_xy") - relay_xy  # (M, 2)
        starts += [relay_xy + f * way for f in cfg.partway]
    best, best_move = None, np.inf
    for start in starts:
        out = _descend(task_xy, start, channel, cfg)
        move = float(np.hypot(*(out - relay_xy).T).max())
        if move < best_move and algebraic_connectivity(np.vstack([task_xy, out]), channel) >= cfg.floor:
            best, best_move = out, move
    return best


def _descend(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel, cfg: RepairConfig) -> np.ndarray:
    """The relays `(M, 2)` after the overshoot steps from `relay_xy` `(M, 2)` (see `reconnect`).

    Each step moves both ends of every overlong tree link toward each other (task robots stay),
    by `cfg.step` of the overshoot, so that the relays that move are those on the gap's path and
    each moves only what its links ask; it stops as soon as no link of the tree is overlong, or
    once the steps stall in an equilibrium short of the reach.
    """
    n, d_c = len(task_xy), channel.cutoff_distance
    xy = np.vstack([task_xy, relay_xy])  # (P, 2)
    movable = np.r_[np.zeros(n), np.ones(len(relay_xy))][:, None]  # (P, 1)
    best, since = np.inf, 0
    for _ in range(cfg.iters):
        i, j, over = _overshoot_tree(xy, n, cfg.reach * d_c, d_c)
        worst = float(over.max(initial=0.0))
        if worst <= 1e-6:
            break
        best, since = (worst, 0) if worst < 0.99 * best else (best, since + 1)
        if since >= cfg.stall_iters:
            break
        u = xy[i] - xy[j]
        u /= np.maximum(np.hypot(u[:, 0], u[:, 1]), 1e-9)[:, None]  # (E, 2) from j to i
        pull = (cfg.step * over)[:, None] * u  # (E, 2)
        grad = np.zeros_like(xy)
        np.add.at(grad, i, -pull)
        np.add.at(grad, j, pull)
        xy = xy + movable * grad
    return xy[n:]


def fill_posts(task_xy: np.ndarray, relay_xy: np.ndarray, post_xy: np.ndarray, channel: ChannelModel,
               floor: float = 2 * CONNECTED_TOL, clear_m: float = 3.0,
               occupied: np.ndarray | None = None) -> np.ndarray | None:
    """The working relays `relay_xy` `(M, 2)` sent to M of the posts `post_xy` `(P, 2)`, P >= M (the
    spots the team's relays stand on, failed relays' among them), by the assignment whose longest
    move is shortest; the posts left out are, one at a time, those whose absence keeps λ2 of the
    task robots `(N, 2)` and the other posts highest. A post where a failed relay stands
    (`occupied` `(P,)` bool) is taken `clear_m` beside it, on the side where the team loses least
    (across a chain: a hop of d grows by about clear_m² / 2d; 3 m is the width the relays pass
    other robots by, `controllers.avoidance`).
    Returns the relays' waypoints `(M, 2)`, or None where they do not connect the team (λ2 below
    `floor`).

    Why: a team broken by a failure stood connected a moment before, with the failed relay. The
    relays on the way from the gap to a relay the team can spare each move one place along, so
    the longest move is about one hop, where the nearest equilibrium of `reconnect` can ask one
    relay to cross the map.
    """
    task_xy, relay_xy = check_positions(task_xy, "task_xy"), check_positions(relay_xy, "relay_xy")
    posts, n, m = check_positions(post_xy, "post_xy"), len(task_xy), len(relay_xy)
    occupied = np.zeros(len(posts), dtype=bool) if occupied is None else np.asarray(occupied, dtype=bool)
    if m == 0 or len(posts) < m or n + m < 2:
        return None
    keep = np.arange(len(posts))
    while len(keep) > m:  # drop the post the team misses least
        lam = removal_lambda2(np.vstack([task_xy, posts[keep]]), n + np.arange(len(keep)), channel)
        keep = np.delete(keep, int(np.argmax(lam)))
    col = bottleneck_assignment(travel_cost(relay_xy, posts[keep]))  # (M,) post of each relay
    goal = posts[keep][col]  # (M, 2)
    held = occupied[keep][col]
    turn = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
    ring = clear_m * np.stack([np.cos(turn), np.sin(turn)], axis=1)  # (8, 2)
    for k in np.flatnonzero(held):  # beside the failed relay, where the team loses least (across the chain)
        tries = goal[k] + ring
        lam = [algebraic_connectivity(np.vstack([task_xy, np.vstack([goal[:k], p[None], goal[k + 1:]])]), channel)
               for p in tries]
        goal[k] = tries[int(np.argmax(lam))]
    if algebraic_connectivity(np.vstack([task_xy, goal]), channel) < floor:
        return None
    return goal
