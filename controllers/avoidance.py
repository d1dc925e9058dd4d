"""Relays keep clear of every robot: a sampled velocity-obstacle choice per relay.

Task robots keep to their routes and only slow down (`controllers.traffic`), so passing is
the relays' job. Each control step, every working relay picks, among velocities around the
one it wants (that one, half speed, turned by up to 180°, at rest), the one nearest to it
once a predicted close pass costs `weight` per squared metre it falls short of `radius_m`
(straight-line motion over `horizon_s`: the candidate against the other robot's measured
velocity). A radial push alone cancels in a head-on meeting and leaves two robots pressed
together; a velocity choice goes round. The connectivity filter (`controllers.motion`) then
corrects the chosen velocities like any nominal command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim import jit


@dataclass(frozen=True)
class AvoidConfig:
    """Relay collision avoidance settings (m, s, m/s)."""

    enabled: bool = True
    radius_m: float = 3.0  # centre distance a predicted pass should keep (robots are ~1 m across)
    horizon_s: float = 3.0  # how far ahead passes are predicted: a relay at 5 m/s needs ~2.5 s to turn round
    weight: float = 25.0  # cost per m² of shortfall, against (m/s)² of deviation from the wanted velocity
    # per m² a closing pass falls short of twice the radius: of two passes that clear it, the wider
    # (a relay ahead of a faster robot steps off its path rather than running before it)
    wide_weight: float = 1.0
    min_speed: float = 2.0  # m/s; a relay that wants less (or is parked) may still step aside this fast
    turns_deg: tuple[float, ...] = (30.0, 60.0, 90.0, 120.0, 150.0, 180.0)  # candidate turns, both ways
    # m/s²: a relay driving at a robot closer than 2 m + c² / (2 stop_decel), c their closing speed,
    # brakes and only turns (`heading_into`); the guard's braking rate. 0: 2 m alone
    stop_decel: float = 1.6


def heading_into(relay_xy: np.ndarray, yaw: np.ndarray, v: np.ndarray, gap_m: float = 2.0,
                 cos_min: float = 0.1, speed: np.ndarray | None = None, others_xy: np.ndarray | None = None,
                 others_vel: np.ndarray | None = None, decel: float = 0.0) -> np.ndarray:
    """(M,) bool: relays at `relay_xy` `(M, 2)` with headings `yaw` `(M,)` driving (`v` `(M,)` m/s,
    forward where > 0, in reverse where < 0) towards another robot within its stopping gap: one
    within acos(`cos_min`) of straight ahead in the direction of travel, i.e. anywhere but abeam
    or behind (two relays side by side close in at a shallow angle),
    closer than `gap_m` + c² / (2 `decel`), c the speed at which the two close along the line
    between them (relays at their measured `speed` `(M,)` along their headings, default `v`; the
    `others_xy` `(K, 2)` robots, task robots and failed relays, at `others_vel` `(K, 2)`). With
    `decel` 0 the gap is `gap_m` alone.

    Why: the connectivity filter and the guard's slide correct velocities after the clearance push
    and the avoidance, and where two relays bridge the same links they pull them onto one spot (two
    relays there raise λ2); a unicycle steering for a velocity that no longer closes the pair
    still drives into its neighbour while it turns, and one at speed carries on for its braking
    distance. Such a relay brakes and only turns, before the braking guard checks the commands.
    """
    m = len(relay_xy)
    speed = np.asarray(v if speed is None else speed, dtype=float)
    others_xy = np.zeros((0, 2)) if others_xy is None else np.asarray(others_xy, dtype=float).reshape(-1, 2)
    others_vel = np.zeros_like(others_xy) if others_vel is None else np.asarray(others_vel, dtype=float).reshape(-1, 2)
    if m == 0 or m + len(others_xy) < 2:
        return np.zeros(m, dtype=bool)
    if jit.ENABLED:
        f = np.ascontiguousarray
        return _heading_into_loops(f(relay_xy, float), f(yaw, float), f(v, float), float(gap_m), float(cos_min),
                                   f(speed), f(others_xy), f(others_vel), float(decel))
    heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)  # (M, 2)
    xy = np.vstack([relay_xy, others_xy])  # (M + K, 2)
    vel = np.vstack([speed[:, None] * heading, others_vel])  # (M + K, 2)
    d = xy[None, :, :] - relay_xy[:, None, :]  # (M, M + K, 2) from i to j
    dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d))  # (M, M + K)
    gap = np.full(dist.shape, gap_m)
    if decel > 0:
        rel = vel[:m, None, :] - vel[None, :, :]  # (M, M + K, 2) i's velocity relative to j's
        closing = np.maximum(np.einsum("ijk,ijk->ij", rel, d) / np.maximum(dist, 1e-9), 0.0)
        gap = gap + closing * closing / (2.0 * decel)
    close = dist < gap
    close[np.arange(m), np.arange(m)] = False
    if not close.any():
        return np.zeros(m, dtype=bool)
    travel = np.sign(np.asarray(v, dtype=float))[:, None] * heading  # (M, 2) the way the wheels drive
    ahead = np.einsum("ijk,ik->ij", d, travel) > cos_min * dist  # (M, M + K) j in i's way
    return (close & ahead).any(axis=1) & (np.asarray(v) != 0.0)


@jit.compiled
def _heading_into_loops(relay_xy: np.ndarray, yaw: np.ndarray, v: np.ndarray, gap_m: float, cos_min: float,
                        speed: np.ndarray, others_xy: np.ndarray, others_vel: np.ndarray, decel: float
                        ) -> np.ndarray:
    """`heading_into`, pair by pair."""
    m, k = relay_xy.shape[0], others_xy.shape[0]
    out = np.zeros(m, dtype=np.bool_)
    for i in range(m):
        if v[i] == 0.0 or math.isnan(v[i]):
            continue
        sgn = 1.0 if v[i] > 0.0 else -1.0
        hx, hy = math.cos(yaw[i]), math.sin(yaw[i])
        for j in range(m + k):
            if j == i:
                continue
            if j < m:
                ox, oy = relay_xy[j, 0], relay_xy[j, 1]
                vx, vy = speed[j] * math.cos(yaw[j]), speed[j] * math.sin(yaw[j])
            else:
                ox, oy = others_xy[j - m, 0], others_xy[j - m, 1]
                vx, vy = others_vel[j - m, 0], others_vel[j - m, 1]
            dx, dy = ox - relay_xy[i, 0], oy - relay_xy[i, 1]
            dist = math.sqrt(dx * dx + dy * dy)
            gap = gap_m
            if decel > 0.0:
                rx, ry = speed[i] * hx - vx, speed[i] * hy - vy
                closing = max((rx * dx + ry * dy) / max(dist, 1e-9), 0.0)
                gap = gap + closing * closing / (2.0 * decel)
            if dist < gap and sgn * (dx * hx + dy * hy) > cos_min * dist:
                out[i] = True
    return out


def _turns(cfg: AvoidConfig) -> list[float]:
    """The candidate turns in degrees, each both ways (180° once)."""
    return [x for a in cfg.turns_deg for x in ((a,) if a % 360.0 == 180.0 else (a, -a))]


def candidate_velocities(u: np.ndarray, cfg: AvoidConfig, max_speed: float) -> np.ndarray:
    """Candidates `(M, C, 2)` per relay around its wanted velocity `u` `(M, 2)`: u itself, then u's
    direction (east for a relay at rest) turned by 0 and ±`turns_deg` at full and half speed
    (full: max(|u|, min_speed)), then rest; each capped at `max_speed`."""
    m = len(u)
    speed = np.hypot(u[:, 0], u[:, 1])  # (M,)
    ref = np.where(speed[:, None] > 1e-6, u / np.maximum(speed, 1e-9)[:, None], np.array([1.0, 0.0]))
    ang = np.radians(np.array([0.0, *_turns(cfg)]))
    c, s = np.cos(ang), np.sin(ang)  # (A,)
    dirs = np.stack([ref[:, None, 0] * c - ref[:, None, 1] * s, ref[:, None, 0] * s + ref[:, None, 1] * c], axis=-1)
    mags = np.array([1.0, 0.5])[None, :] * np.maximum(speed, cfg.min_speed)[:, None]  # (M, 2)
    turned = (dirs[:, :, None, :] * mags[:, None, :, None]).reshape(m, -1, 2)  # (M, 2A, 2)
    cand = np.concatenate([u[:, None, :], turned, np.zeros((m, 1, 2))], axis=1)  # (M, C, 2)
    norm = np.hypot(cand[..., 0], cand[..., 1])
    return cand * np.minimum(1.0, max_speed / np.maximum(norm, 1e-9))[..., None]


def avoid(relay_xy: np.ndarray, u: np.ndarray, relay_vel: np.ndarray, other_xy: np.ndarray,
          other_vel: np.ndarray, max_speed: float, cfg: AvoidConfig = AvoidConfig()) -> np.ndarray:
    """Relay velocities `(M, 2)`: for each working relay at `relay_xy` `(M, 2)` wanting `u`
    `(M, 2)`, the candidate (`candidate_velocities`) of least |v - u|² + Σ_o weight (share_o s_o)²
    + wide_weight (share_o w_o)², s_o the pass's shortfall below `radius_m`, w_o a closing pass's
    below twice that, over the other robots: those that keep their own motion, `other_xy` /
    `other_vel` `(O, 2)` (task robots, failed relays; share 1), and the other relays at their
    measured `relay_vel` `(M, 2)` (share 1/2: each of two relays that meet does half). `u` itself
    where it passes everyone wide enough.
    """
    m = len(relay_xy)
    if m == 0 or not cfg.enabled:
        return u
    if jit.ENABLED:  # the same choice in one compiled call (`avoid_numpy` is the reference)
        ang = np.radians(np.array([0.0, *_turns(cfg)]))
        f = np.ascontiguousarray
        return _avoid_loops(f(relay_xy, float), f(u, float), f(relay_vel, float), f(other_xy, float).reshape(-1, 2),
                            f(other_vel, float).reshape(-1, 2), float(max_speed), np.cos(ang), np.sin(ang),
                            float(cfg.radius_m), float(cfg.horizon_s), float(cfg.weight), float(cfg.wide_weight),
                            float(cfg.min_speed))
    return avoid_numpy(relay_xy, u, relay_vel, other_xy, other_vel, max_speed, cfg)


def avoid_numpy(relay_xy: np.ndarray, u: np.ndarray, relay_vel: np.ndarray, other_xy: np.ndarray,
                other_vel: np.ndarray, max_speed: float, cfg: AvoidConfig = AvoidConfig()) -> np.ndarray:
    """`avoid` in NumPy (M >= 1, `cfg.enabled`)."""
    m = len(relay_xy)
    xy = np.vstack([other_xy, relay_xy])  # (O + M, 2)
    vel = np.vstack([other_vel, relay_vel])
    d = xy[None, :, :] - relay_xy[:, None, :]  # (M, O + M, 2)
    dist = np.sqrt(np.einsum("mok,mok->mo", d, d))
    speed = np.hypot(vel[:, 0], vel[:, 1])  # (O + M,)
    reach = 2.0 * cfg.radius_m + cfg.horizon_s * (max_speed + speed)[None, :]  # beyond: no candidate comes close
    near = dist < reach
    near[:, len(other_xy):] &= ~np.eye(m, dtype=bool)  # a relay is not its own obstacle
    pr, po = np.nonzero(near)  # (P,) pairs relay -> other
    if not len(pr):
        return u
    share = np.where(po >= len(other_xy), 0.5, 1.0)  # (P,)
    p = d[pr, po]  # (P, 2)

    # the wanted velocity first: a relay whose own passes are all wide keeps it
    gap0, tau0 = closest_pass(p, u[pr][:, None, :], vel[po], cfg.horizon_s)  # (P, 1)
    bad = _penalty(gap0, tau0, share, cfg)[:, 0] > 0  # (P,)
    rows = np.unique(pr[bad])
    if not len(rows):
        return u
    sel = np.isin(pr, rows)
    pr, po, share, p = pr[sel], po[sel], share[sel], p[sel]
    cand = candidate_velocities(u[rows], cfg, max_speed)  # (R, C, 2)
    slot = np.searchsorted(rows, pr)  # (P,) row of each pair
    gap, tau = closest_pass(p, cand[slot], vel[po], cfg.horizon_s)  # (P, C)
    cost = np.zeros(cand.shape[:2])
    np.add.at(cost, slot, _penalty(gap, tau, share, cfg))
    dev = cand - u[rows][:, None, :]
    cost += np.einsum("rck,rck->rc", dev, dev)
    out = u.copy()
    out[rows] = cand[np.arange(len(rows)), np.argmin(cost, axis=1)]
    return out


def closest_pass(p: np.ndarray, cand: np.ndarray, other_vel: np.ndarray, horizon_s: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(distance, time) `(P, C)` of the closest pass within `horizon_s` s of a relay and another
    robot, pair by pair: `p` `(P, 2)` from the relay to the other, the relay's candidate velocities
    `(P, C, 2)`, the other's velocity `(P, 2)`, both in straight lines; time 0 where they are not
    closing in."""
    w = cand - other_vel[:, None, :]  # (P, C, 2)
    ww = np.einsum("pck,pck->pc", w, w)
    tau = np.clip(np.einsum("pk,pck->pc", p, w) / np.maximum(ww, 1e-12), 0.0, horizon_s)
    miss = p[:, None, :] - w * tau[..., None]  # (P, C, 2) the other seen from the relay at the closest approach
    return np.sqrt(np.einsum("pck,pck->pc", miss, miss)), tau


def _penalty(gap: np.ndarray, tau: np.ndarray, share: np.ndarray, cfg: AvoidConfig) -> np.ndarray:
    """Cost `(P, C)` of passes at `gap` `(P, C)` m, `tau` s ahead, for pairs of `share` `(P,)`."""
    short = share[:, None] * np.maximum(cfg.radius_m - gap, 0.0)  # a relay pair's: half each
    wide = share[:, None] * np.where(tau > 0, np.maximum(2.0 * cfg.radius_m - gap, 0.0), 0.0)
    return cfg.weight * short * short + cfg.wide_weight * wide * wide


@jit.compiled
def _avoid_loops(relay_xy: np.ndarray, u: np.ndarray, relay_vel: np.ndarray, other_xy: np.ndarray,
                 other_vel: np.ndarray, max_speed: float, cos_a: np.ndarray, sin_a: np.ndarray, radius: float,
                 horizon: float, weight: float, wide_weight: float, min_speed: float) -> np.ndarray:
    """`avoid_numpy` as loops over relays, other robots and candidates (`cos_a`, `sin_a` `(A,)`: the
    turns, 0 first); candidates in `candidate_velocities`' order, the first least cost wins."""
    m, o = relay_xy.shape[0], other_xy.shape[0]
    xy = np.vstack((other_xy, relay_xy))
    vel = np.vstack((other_vel, relay_vel))
    n_ang = cos_a.shape[0]
    n_cand = 2 + 2 * n_ang
    out = u.copy()
    near = np.zeros(o + m, dtype=np.bool_)
    cand = np.zeros((n_cand, 2))
    for r in range(m):
        for k in range(o + m):
            dx, dy = xy[k, 0] - relay_xy[r, 0], xy[k, 1] - relay_xy[r, 1]
            speed = math.sqrt(vel[k, 0] * vel[k, 0] + vel[k, 1] * vel[k, 1])
            near[k] = k != o + r and math.sqrt(dx * dx + dy * dy) < 2.0 * radius + horizon * (max_speed + speed)
        if _pass_cost(relay_xy[r], u[r, 0], u[r, 1], xy, vel, near, o, radius, horizon, weight, wide_weight) <= 0.0:
            continue
        sp = math.sqrt(u[r, 0] * u[r, 0] + u[r, 1] * u[r, 1])
        rx, ry = (u[r, 0] / max(sp, 1e-9), u[r, 1] / max(sp, 1e-9)) if sp > 1e-6 else (1.0, 0.0)
        full = max(sp, min_speed)
        cand[0, 0], cand[0, 1] = u[r, 0], u[r, 1]
        for a in range(n_ang):
            dx, dy = rx * cos_a[a] - ry * sin_a[a], rx * sin_a[a] + ry * cos_a[a]
            cand[1 + 2 * a, 0], cand[1 + 2 * a, 1] = dx * full, dy * full
            cand[2 + 2 * a, 0], cand[2 + 2 * a, 1] = dx * 0.5 * full, dy * 0.5 * full
        cand[n_cand - 1, 0], cand[n_cand - 1, 1] = 0.0, 0.0
        best_cost = np.inf
        for c in range(n_cand):
            norm = math.sqrt(cand[c, 0] * cand[c, 0] + cand[c, 1] * cand[c, 1])
            cap = min(1.0, max_speed / max(norm, 1e-9))
            vx, vy = cand[c, 0] * cap, cand[c, 1] * cap
            cost = _pass_cost(relay_xy[r], vx, vy, xy, vel, near, o, radius, horizon, weight, wide_weight)
            cost += (vx - u[r, 0]) ** 2 + (vy - u[r, 1]) ** 2
            if cost < best_cost:
                best_cost = cost
                out[r, 0], out[r, 1] = vx, vy
    return out


@jit.compiled
def _pass_cost(p0: np.ndarray, vx: float, vy: float, xy: np.ndarray, vel: np.ndarray, near: np.ndarray, o: int,
               radius: float, horizon: float, weight: float, wide_weight: float) -> float:
    """Σ over the `near` robots of `_penalty` for a relay at `p0` `(2,)` moving at (vx, vy)."""
    total = 0.0
    for k in range(xy.shape[0]):
        if not near[k]:
            continue
        px, py = xy[k, 0] - p0[0], xy[k, 1] - p0[1]
        wx, wy = vx - vel[k, 0], vy - vel[k, 1]
        tau = min(max((px * wx + py * wy) / max(wx * wx + wy * wy, 1e-12), 0.0), horizon)
        mx, my = px - wx * tau, py - wy * tau
        gap = math.sqrt(mx * mx + my * my)
        share = 0.5 if k >= o else 1.0
        short = share * max(radius - gap, 0.0)
        wide = share * max(2.0 * radius - gap, 0.0) if tau > 0 else 0.0
        total += weight * short * short + wide_weight * wide * wide
    return total


def precompile() -> bool:
    """Compile the avoidance loops now (or load them from numba's cache): True, or False where NumPy runs."""
    if jit.ENABLED:
        avoid(np.zeros((1, 2)), np.ones((1, 2)), np.zeros((1, 2)), np.array([[1.0, 0.0]]), np.zeros((1, 2)), 5.0)
        heading_into(np.array([[0.0, 0.0], [1.0, 0.0]]), np.zeros(2), np.ones(2))
    return jit.ENABLED
