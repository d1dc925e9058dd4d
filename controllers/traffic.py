"""Traffic rules for the task robots: headway on a shared lane, giving way at crossings, going
round a stopped robot.

Task robots follow their routes and steer round nothing that moves; they only slow down. These
caps on their speed scales (1: the route's speed) keep them from driving into each other: the
robot behind keeps its distance on a lane, and where two routes cross the robot that would
reach the crossing later stops short of it until the other has passed. The motion layer
(`controllers.motion`) takes the caps as upper bounds on the scales it chooses. A robot that
will not move again (a failed relay) is the one thing a task robot steers round
(`passing_offset`): waiting behind it would be for good.
"""

from __future__ import annotations

import math

import numpy as np

from sim import jit


def headway_scale(task_xy: np.ndarray, heading: np.ndarray, gap_m: float = 8.0, stop_m: float = 4.0) -> np.ndarray:
    """Highest speed scale `(N,)` per task robot `(N, 2)` with unit headings `(N, 2)`, given the
    robots ahead of it: 1 beyond `gap_m`, 0 at `stop_m` or closer, linear between.

    Robots sharing a lane keep their spacing on the timetable; once one yields to its relays,
    the one behind must not drive into it. "Ahead" is within 30° of the robot's heading. Two
    robots each ahead of the other (facing each other, e.g. turning at one corner) are no lane
    queue: there only the higher index keeps its distance, since each waiting for the other
    stands both still for good.
    """
    if jit.ENABLED:
        f = np.ascontiguousarray
        return _headway_loops(f(task_xy, float).reshape(-1, 2), f(heading, float).reshape(-1, 2), float(gap_m),
                              float(stop_m))
    d = task_xy[None, :, :] - task_xy[:, None, :]  # (N, N, 2) from robot i to robot j
    dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d))  # (N, N)
    np.fill_diagonal(dist, np.inf)
    ahead = np.einsum("ijk,ik->ij", d, heading) > np.cos(np.pi / 6) * dist  # (N, N)
    idx = np.arange(len(task_xy))
    ahead &= ~(ahead.T & (idx[:, None] < idx[None, :]))  # a face-off: the lower index has the right of way
    near = np.where(ahead, dist, np.inf).min(axis=1, initial=np.inf)  # (N,)
    return np.clip((near - stop_m) / (gap_m - stop_m), 0.0, 1.0)


@jit.compiled
def _headway_loops(task_xy: np.ndarray, heading: np.ndarray, gap_m: float, stop_m: float) -> np.ndarray:
    """`headway_scale`, pair by pair."""
    n = task_xy.shape[0]
    cos30 = math.cos(math.pi / 6)
    ahead = np.zeros((n, n), dtype=np.bool_)
    dist = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(n):
            if i != j:
                dx, dy = task_xy[j, 0] - task_xy[i, 0], task_xy[j, 1] - task_xy[i, 1]
                dist[i, j] = math.sqrt(dx * dx + dy * dy)
                ahead[i, j] = dx * heading[i, 0] + dy * heading[i, 1] > cos30 * dist[i, j]
    out = np.empty(n)
    for i in range(n):
        near = np.inf
        for j in range(n):
            if ahead[i, j] and not (ahead[j, i] and i < j):  # a face-off: the lower index has the right of way
                near = min(near, dist[i, j])
        out[i] = min(max((near - stop_m) / (gap_m - stop_m), 0.0), 1.0)
    return out


def relay_gap_scale(task_xy: np.ndarray, route_vel: np.ndarray, relay_xy: np.ndarray, relay_vel: np.ndarray,
                    range_m: float = 8.0, min_m: float = 1.5, gamma: float = 1.0,
                    heading: np.ndarray | None = None) -> np.ndarray:
    """Highest speed scale `(N,)` per task robot `(N, 2)` on its route (velocity at scale 1
    `route_vel` `(N, 2)`) that closes on no relay `(M, 2)` within `range_m`, moving at its measured
    `relay_vel` `(M, 2)`, faster than `gamma` (d - `min_m`): s (n·v) <= gamma (d - min_m) + n·u_relay,
    n the unit vector from the task robot to the relay; 1 where nothing closes, 0 at the least.
    With `heading` `(N, 2)` (unit vectors), v is also taken along the heading at the route's speed,
    and the lower scale holds.

    Why the relay's *measured* velocity: a relay that turns in place toward a command that would
    take it out of the lane does not move for a second or two, and a task robot that counted on
    the command drove into it (docs/DESIGN.md, "Robots kept apart"). Why the heading: a task robot
    turning for a carrot off its route's direction drives where it faces, and one whose route
    bent away from a relay straight ahead drove into it.
    """
    ways = np.asarray(route_vel, dtype=float).reshape(1, -1, 2)  # (W, N, 2) velocities at scale 1
    if heading is not None:
        ahead = np.asarray(heading, dtype=float) * np.hypot(ways[0, :, 0], ways[0, :, 1])[:, None]  # (N, 2)
        ways = np.stack([ways[0], ahead])
    if jit.ENABLED:
        f = np.ascontiguousarray
        return _relay_gap_loops(f(task_xy, float).reshape(-1, 2), f(ways), f(relay_xy, float).reshape(-1, 2),
                                f(relay_vel, float).reshape(-1, 2), float(range_m), float(min_m), float(gamma))
    out = np.ones(len(task_xy))
    if len(relay_xy) == 0 or len(task_xy) == 0:
        return out
    d = relay_xy[None, :, :] - task_xy[:, None, :]  # (N, M, 2) from task robot j to relay r
    dist = np.maximum(np.sqrt(np.einsum("jrk,jrk->jr", d, d)), 1e-9)  # (N, M)
    unit = d / dist[:, :, None]
    toward = np.einsum("jrk,wjk->wjr", unit, ways)  # (W, N, M) m/s each way closes at scale 1
    room = gamma * (dist - min_m) + np.einsum("jrk,rk->jr", unit, relay_vel)  # (N, M) m/s of closing allowed
    cap = np.where((dist < range_m) & (toward > 1e-9), np.clip(room / np.maximum(toward, 1e-9), 0.0, 1.0), 1.0)
    return cap.min(axis=(0, 2))


@jit.compiled
def _relay_gap_loops(task_xy: np.ndarray, ways: np.ndarray, relay_xy: np.ndarray, relay_vel: np.ndarray,
                     range_m: float, min_m: float, gamma: float) -> np.ndarray:
    """`relay_gap_scale`, pair by pair, each pair's distance once for all `ways` `(W, N, 2)`."""
    n, m = task_xy.shape[0], relay_xy.shape[0]
    out = np.ones(n)
    for j in range(n):
        for r in range(m):
            dx, dy = relay_xy[r, 0] - task_xy[j, 0], relay_xy[r, 1] - task_xy[j, 1]
            dist = max(math.sqrt(dx * dx + dy * dy), 1e-9)
            if not dist < range_m:
                continue
            ux, uy = dx / dist, dy / dist
            room = gamma * (dist - min_m) + (ux * relay_vel[r, 0] + uy * relay_vel[r, 1])
            for w in range(ways.shape[0]):
                toward = ux * ways[w, j, 0] + uy * ways[w, j, 1]
                if toward > 1e-9:
                    out[j] = min(out[j], min(max(room / max(toward, 1e-9), 0.0), 1.0))
    return out


def precompile() -> bool:
    """Compile the headway rules now (or load them from numba's cache): True, or False where NumPy runs it."""
    if jit.ENABLED:
        headway_scale(np.array([[0.0, 0.0], [5.0, 0.0]]), np.array([[1.0, 0.0], [1.0, 0.0]]))
        relay_gap_scale(np.zeros((1, 2)), np.array([[1.0, 0.0]]), np.array([[3.0, 0.0]]), np.zeros((1, 2)))
    return jit.ENABLED


def crossing_scale(task_xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, look_m: float = 16.0,
                   stop_m: float = 3.0, ramp_m: float = 6.0, clear_m: float = 2.5, tie_s: float = 0.3,
                   min_angle: float = np.radians(25.0)) -> np.ndarray:
    """Highest speed scale `(N,)` per task robot `(N, 2)` (unit headings `(N, 2)`, forward speeds
    `(N,)` m/s) that gives way where its path crosses another's.

    Paths are the robots' heading lines; two that cross at more than `min_angle`, where both
    robots are within `look_m` of the crossing and neither has passed it by `clear_m`, are in
    conflict. The robot there first has the right of way: one within `clear_m` of the crossing
    (occupying it), else the one that reaches it sooner at its speed (ties within `tie_s`: the
    lower index). The other may drive up to `stop_m` short of the crossing (scale 0 there, 1 from
    `ramp_m` farther). Arrival order is a total order, so giving way never forms a cycle.
    """
    n = len(task_xy)
    d = task_xy[None, :, :] - task_xy[:, None, :]  # (N, N, 2) from robot i to robot j
    near = np.einsum("ijk,ijk->ij", d, d) <= (2.0 * look_m) ** 2  # (N, N) only these can conflict
    if np.count_nonzero(near) <= n:  # the diagonal alone (also: fewer than two robots)
        return np.ones(n)
    hi, hj = heading[:, None, :], heading[None, :, :]
    cross = hi[..., 0] * hj[..., 1] - hi[..., 1] * hj[..., 0]  # (N, N) sin of the angle between paths
    ok = np.abs(cross) > np.sin(min_angle)
    den = np.where(ok, cross, 1.0)
    s_i = (d[..., 0] * hj[..., 1] - d[..., 1] * hj[..., 0]) / den  # (N, N) m along i's path to the crossing
    s_j = (d[..., 0] * hi[..., 1] - d[..., 1] * hi[..., 0]) / den  # (N, N) m along j's path
    conflict = ok & (s_i > -clear_m) & (s_i < look_m) & (s_j > -clear_m) & (s_j < look_m)
    np.fill_diagonal(conflict, False)
    v = np.maximum(np.asarray(speed, dtype=float), 0.5)  # (N,) a standing robot arrives late, not never
    t_i, t_j = s_i / v[:, None], s_j / v[None, :]  # (N, N) s to the crossing
    idx = np.arange(n)
    first_j = (t_j < t_i - tie_s) | ((np.abs(t_j - t_i) <= tie_s) & (idx[None, :] < idx[:, None]))
    occupied_j, occupied_i = np.abs(s_j) < clear_m, np.abs(s_i) < clear_m
    give_way = conflict & ((occupied_j & ~occupied_i) | (first_j & (occupied_j | ~occupied_i)))
    cap = np.clip((s_i - stop_m) / ramp_m, 0.0, 1.0)  # (N, N)
    return np.where(give_way, cap, 1.0).min(axis=1, initial=1.0)


def passing_offset(task_xy: np.ndarray, lane_xy: np.ndarray, lane_dir: np.ndarray, obstacle_xy: np.ndarray,
                   pass_m: float = 2.5, look_m: float = 14.0, behind_m: float = 2.0, max_offset_m: float = 3.0,
                   stop_m: float = 3.0, ramp_m: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """(lateral offsets `(N,)` m, left of the lane positive; speed-scale caps `(N,)`) for task robots
    at `task_xy` `(N, 2)` whose lanes run through `lane_xy` `(N, 2)` (each robot's reference point on
    its route) in the unit directions `lane_dir` `(N, 2)`, given robots that stand for good at
    `obstacle_xy` `(K, 2)`.

    The nearest obstacle within `look_m` ahead of a robot (or `behind_m` behind it, until it has
    passed) and within `pass_m` of its lane is passed on the side away from it by `pass_m` (on the
    left where it stands on the lane line), at most `max_offset_m` off the lane, i.e. up to the
    centreline or as far towards the kerb. Where that offset cannot clear it by `pass_m`, the robot
    stops `stop_m` short of it instead (cap 0 there, 1 from `ramp_m` farther). Why: a task robot
    that only slows down stands behind a failed relay in its lane and presses into it.
    """
    n = len(task_xy)
    offset, cap = np.zeros(n), np.ones(n)
    if not len(obstacle_xy) or not n:
        return offset, cap
    normal = np.stack([-lane_dir[:, 1], lane_dir[:, 0]], axis=1)  # (N, 2) left of the lane
    rel = obstacle_xy[None, :, :] - task_xy[:, None, :]  # (N, K, 2) robot to obstacle
    along = np.einsum("nkd,nd->nk", rel, lane_dir)  # (N, K) m ahead of the robot
    side = np.einsum("nkd,nd->nk", obstacle_xy[None, :, :] - lane_xy[:, None, :], normal)  # (N, K) left of the lane
    in_way = (along > -behind_m) & (along < look_m) & (np.abs(side) < pass_m)
    if not in_way.any():
        return offset, cap
    first = np.argmin(np.where(in_way, along, np.inf), axis=1)  # (N,) the nearest in the way
    rows = np.flatnonzero(in_way.any(axis=1))
    c, a = side[rows, first[rows]], along[rows, first[rows]]  # (R,)
    want = np.where(c > 0.25, c - pass_m, c + pass_m)  # the lane offset that clears it by pass_m
    offset[rows] = np.clip(want, -max_offset_m, max_offset_m)
    blocked = np.abs(c - offset[rows]) < pass_m - 1e-9  # (R,) the clamp left it in the way
    cap[rows] = np.where(blocked, np.clip((a - stop_m) / ramp_m, 0.0, 1.0), 1.0)
    return offset, cap
