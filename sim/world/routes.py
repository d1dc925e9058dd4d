"""Patrol routes for the task robots, along the streets of `assets/city/city.xml`.

The default scenario is the dynamic patrol of Mox, Kumar & Ribeiro (RA-L 2022, §V-D and
Fig. 8): task robots patrol the perimeter of a city block about 500 m across at 21 dBm
(d_c ≈ 203 m), so neighbours are out of direct range and relays are needed. Here the
block is the district inside the ring road (street centreline |x|, |y| = 195 m); robots
drive 3 m right of the centreline, so the patrolled loop is a 396 m square with rounded
corners, 1,560 m around, and five robots run 312 m apart along it (the paper's robots sit
210-260 m from the centre, ours 198-280 m). With that spacing the minimum-spanning-tree
seed (every task-team MST edge longer than the comm range split by evenly spaced relays,
`controllers.expert.mst_seed`) needs exactly 4 relays at every phase of the patrol (`mst_relay_count`;
tests/test_patrol.py checks it), one under the 5 relays deployed.

Why not a bigger block: measured with the λ2-ascent expert along the patrol, a 486 m loop
(384 m spacing) also needs 4 relays but leaves the longest link within 10 m of d_c
(λ2 ≈ 0.011): a relay lagging its moving target by a few metres disconnects the team. The
396 m loop keeps every link at least ~27 m short of d_c (λ2 ≈ 0.10-0.11).

Routes are *timed*: robot k is due at arc length `phase_k + speed_k · t` of its loop, so the
team's geometry is a function of time alone and the same seed gives the same patrol.

Other team sizes: `default_routes(n)` spaces n robots evenly on the same loop;
`seeded_routes(n, seed)` draws one rectangular loop per robot on the street grid.
World module: imports nothing from `controllers/`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import jit
from sim.radio import ChannelModel, check_positions, mst_relays

RING = 195.0  # m, ring road centreline half-size (assets/city/make_city.py)
GRID = (-195.0, -97.5, 0.0, 97.5, 195.0)  # m, district street and avenue centrelines, both axes
LANE = 3.0  # m, drive right of the centreline so opposite directions pass
MIN_START_M = 1.0  # m; no task robot starts closer than a robot's length (~0.9 m) to another
KEEP_CLEAR_M = LANE + 3.0  # m from a street's centreline where a stopped robot leaves the lanes free
CROSSING_CLEAR_M = 10.0  # m from both centrelines near a crossing: clear of the turning arcs
CORNER_RADIUS = 12.0  # m; at 4 m/s the lateral acceleration is 1.3 m/s^2
_GRID = np.array(GRID)  # GRID as the compiled `off_street` takes it
PATROL_SPEED = 4.0  # m/s
SAMPLE_STEP = 0.5  # m between polyline vertices along arcs


@dataclass(frozen=True)
class Route:
    """A closed loop sampled as a polyline with a timing along it."""

    points: np.ndarray  # (P, 2) m; points[-1] == points[0]
    arc: np.ndarray  # (P,) m cumulative arc length; arc[0] = 0, arc[-1] = length
    speed: float  # m/s along the loop
    phase: float  # m of arc length at t = 0

    @property
    def length(self) -> float:
        """Loop length (m)."""
        return float(self.arc[-1])

    def point_at(self, s: np.ndarray) -> np.ndarray:
        """Points `(K, 2)` at arc lengths `s` `(K,)` (wrapped around the loop)."""
        s = np.mod(np.atleast_1d(np.asarray(s, dtype=float)), self.length)
        return np.stack([np.interp(s, self.arc, self.points[:, 0]),
                         np.interp(s, self.arc, self.points[:, 1])], axis=1)

    def heading_at(self, s: np.ndarray, ds: float = 1.0) -> np.ndarray:
        """Direction of travel (rad) `(K,)` at arc lengths `s`, by a central difference."""
        d = self.point_at(np.asarray(s) + ds) - self.point_at(np.asarray(s) - ds)
        return np.arctan2(d[:, 1], d[:, 0])

    def due_arc(self, t: float) -> float:
        """Arc length (m) the robot is due at at time t (s), unwrapped."""
        return self.phase + self.speed * t


def rounded_rectangle(x0: float, x1: float, y0: float, y1: float, radius: float,
                      step: float = SAMPLE_STEP) -> np.ndarray:
    """Closed counter-clockwise loop `(P, 2)` around a rectangle with circular corners."""
    radius = min(radius, 0.5 * (x1 - x0), 0.5 * (y1 - y0))
    centres = np.array([[x1 - radius, y0 + radius], [x1 - radius, y1 - radius],
                        [x0 + radius, y1 - radius], [x0 + radius, y0 + radius]])  # (4, 2)
    starts = np.array([-0.5, 0.0, 0.5, 1.0]) * np.pi  # each corner sweeps a quarter turn
    n_arc = max(2, int(np.ceil(0.5 * np.pi * radius / step)))
    sweep = np.linspace(0.0, 0.5 * np.pi, n_arc)  # (A,)
    ang = starts[:, None] + sweep[None, :]  # (4, A)
    pts = centres[:, None, :] + radius * np.stack([np.cos(ang), np.sin(ang)], axis=-1)  # (4, A, 2)
    pts = pts.reshape(-1, 2)
    return np.vstack([pts, pts[:1]])  # straight sides are the chords between corners


def _densify(points: np.ndarray, step: float = SAMPLE_STEP) -> np.ndarray:
    """Insert vertices along long straight segments so interpolation stays cheap and uniform."""
    seg = np.diff(points, axis=0)  # (P-1, 2)
    n = np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / step).astype(int))
    out = [points[i] + seg[i] * np.linspace(0.0, 1.0, n[i], endpoint=False)[:, None] for i in range(len(seg))]
    return np.vstack(out + [points[-1:]])


def make_route(points: np.ndarray, speed: float, phase: float) -> Route:
    """A Route through a closed polyline `(P, 2)` (last vertex equal to the first)."""
    pts = _densify(np.asarray(points, dtype=float))
    seg = np.hypot(*np.diff(pts, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    return Route(points=pts, arc=arc, speed=float(speed), phase=float(phase) % float(arc[-1]))


def street_loop(x0: float, x1: float, y0: float, y1: float, clockwise: bool,
                lane: float = LANE, radius: float = CORNER_RADIUS) -> np.ndarray:
    """Closed loop `(P, 2)` around the street rectangle (centrelines x0..x1, y0..y1), in its right lane.

    Driving on the right puts the lane outside a counter-clockwise loop and inside a
    clockwise one, so two robots on the same street in opposite directions are 2·lane apart.
    """
    off = lane if not clockwise else -lane
    loop = rounded_rectangle(x0 - off, x1 + off, y0 - off, y1 + off, radius + off)
    return loop[::-1].copy() if clockwise else loop


@dataclass(frozen=True)
class RouteSet:
    """The N task robots' routes, resampled at uniform arc spacing for vectorized lookup.

    Evaluating every robot's due point is then one gather, `(N,)` in and `(N, 2)` out,
    instead of a per-robot interpolation (the patrol does it 20 times per simulated second).
    """

    points: np.ndarray  # (N, P + 1, 2) m; row n holds n_seg[n] + 1 samples, then padding
    n_seg: np.ndarray  # (N,) samples per loop
    length: np.ndarray  # (N,) m
    speed: np.ndarray  # (N,) m/s
    phase: np.ndarray  # (N,) m at t = 0

    @staticmethod
    def of(routes: list[Route], step: float = SAMPLE_STEP) -> "RouteSet":
        """Resample `routes` every ~`step` metres of arc."""
        n = len(routes)
        n_seg = np.array([max(4, int(np.ceil(r.length / step))) for r in routes], dtype=int)
        p = int(n_seg.max()) if n else 4
        pts = np.zeros((n, p + 1, 2))
        for k, r in enumerate(routes):  # once, at set-up
            s = np.linspace(0.0, r.length, n_seg[k] + 1)
            pts[k, : n_seg[k] + 1] = r.point_at(s[:-1]).tolist() + [r.points[0].tolist()]
            pts[k, n_seg[k] + 1:] = r.points[0]
        return RouteSet(points=pts, n_seg=n_seg, length=np.array([r.length for r in routes]),
                        speed=np.array([r.speed for r in routes]), phase=np.array([r.phase for r in routes]))

    def __len__(self) -> int:
        return len(self.length)

    def due_arc(self, t: float) -> np.ndarray:
        """Arc length each robot is due at at time t, `(N,)` m (unwrapped)."""
        return self.phase + self.speed * t

    def point_at(self, s: np.ndarray) -> np.ndarray:
        """Point of route n at arc length s[n], `(N,)` -> `(N, 2)`."""
        if jit.ENABLED:
            return _point_at_loops(self.points, self.n_seg, self.length, np.ascontiguousarray(s, dtype=float))
        u = np.mod(s, self.length) / self.length * self.n_seg  # (N,) in samples
        i = np.minimum(u.astype(int), self.n_seg - 1)
        f = (u - i)[:, None]
        rows = np.arange(len(self.length))
        return (1.0 - f) * self.points[rows, i] + f * self.points[rows, i + 1]

    def heading_at(self, s: np.ndarray, ds: float = 1.0) -> np.ndarray:
        """Direction of travel (rad) `(N,)` at arc lengths s `(N,)`."""
        d = self.point_at(s + ds) - self.point_at(s - ds)
        return np.arctan2(d[:, 1], d[:, 0])


@jit.compiled
def _point_at_loops(points: np.ndarray, n_seg: np.ndarray, length: np.ndarray, s: np.ndarray) -> np.ndarray:
    """`RouteSet.point_at`, robot by robot."""
    out = np.empty((s.shape[0], 2))
    for k in range(s.shape[0]):
        u = np.mod(s[k], length[k]) / length[k] * n_seg[k]
        i = min(int(u), n_seg[k] - 1)
        f = u - i
        out[k, 0] = (1.0 - f) * points[k, i, 0] + f * points[k, i + 1, 0]
        out[k, 1] = (1.0 - f) * points[k, i, 1] + f * points[k, i + 1, 1]
    return out


@dataclass
class RouteProgress:
    """Where each task robot is along its route: on its timetable (`RouteSet.due_arc`) unless it
    yielded to its relays (`controllers.motion` slows a task robot whose motion would break the
    team), in which case it runs `lag` seconds behind it and may catch up.
    """

    routes: RouteSet
    arc: np.ndarray  # (N,) m, unwrapped arc length of each robot's reference point
    t: float = 0.0  # s, simulated time of `arc`
    waiting: bool = False  # the team is broken and the robots wait for their relays (see forecast)
    forgive_rate: float = 0.0  # s of lag forgiven per s a robot drives at its route speed or faster
    forgiven: np.ndarray | None = None  # (N,) s of lag no longer owed (see `owed`); None: none yet

    @staticmethod
    def start(routes: RouteSet, t: float = 0.0) -> "RouteProgress":
        """Every robot on its timetable at time t."""
        return RouteProgress(routes, routes.due_arc(t).astype(float).copy(), t)

    def lag(self) -> np.ndarray:
        """Seconds `(N,)` each robot runs behind its timetable (>= 0 up to rounding)."""
        return (self.routes.due_arc(self.t) - self.arc) / np.maximum(self.routes.speed, 1e-9)

    def advance(self, dt: float, scale: np.ndarray) -> None:
        """Move every reference point `dt` seconds on at `scale` `(N,)` times its route speed."""
        self.arc = self.arc + dt * self.routes.speed * scale
        self.t += dt
        if self.forgive_rate > 0:
            f = np.zeros(len(self.arc)) if self.forgiven is None else self.forgiven
            on_time = np.asarray(scale) >= 1.0 - 1e-9  # (N,) drove at its route speed or faster
            self.forgiven = np.minimum(f + self.forgive_rate * dt * on_time, np.maximum(self.lag(), 0.0))

    def owed(self) -> np.ndarray:
        """Lag still owed `(N,)` s: `lag` less what `forgive_rate` forgave while the robot drove on
        schedule. What the motion layer waits and catches up by; `lag` stays the delay reported."""
        lag = self.lag()
        return lag if self.forgiven is None else np.maximum(lag - self.forgiven, 0.0)

    def points(self, ahead_m: float = 0.0) -> np.ndarray:
        """Reference points `(N, 2)`, or the carrots `ahead_m` metres of arc further on."""
        return self.routes.point_at(self.arc + ahead_m)

    def velocity(self) -> np.ndarray:
        """Route velocities `(N, 2)` m/s at the reference points, at full route speed."""
        h = self.routes.heading_at(self.arc)
        return self.routes.speed[:, None] * np.stack([np.cos(h), np.sin(h)], axis=1)

    def forecast(self, t: float) -> np.ndarray:
        """Where the robots `(N, 2)` will be at time t >= self.t on their routes at full speed, or
        where they stand while `waiting` (relays then reconnect the team where it is)."""
        if self.waiting:
            return self.points()
        return self.routes.point_at(self.arc + self.routes.speed * (t - self.t))


def default_routes(n_task: int, speed: float = PATROL_SPEED) -> RouteSet:
    """Fig. 8 patrol: `n_task` robots evenly spaced, counter-clockwise, around the ring road."""
    loop = street_loop(-RING, RING, -RING, RING, clockwise=False)
    base = make_route(loop, speed, 0.0)
    return RouteSet.of([Route(base.points, base.arc, speed, k * base.length / max(n_task, 1))
                        for k in range(n_task)])


def seeded_routes(n_task: int, seed: int, speed: float = PATROL_SPEED) -> RouteSet:
    """One random rectangular street loop per robot, deterministic from `seed`.

    Each robot draws two distinct x and two distinct y street lines from GRID, a direction
    and a starting phase; all drive at the same speed so that robots sharing a lane never
    close in on each other.
    """
    rng = np.random.default_rng(seed)
    grid = np.asarray(GRID)
    routes = []
    for _ in range(n_task):
        xs = np.sort(rng.choice(grid, size=2, replace=False))
        ys = np.sort(rng.choice(grid, size=2, replace=False))
        clockwise = bool(rng.integers(0, 2))
        loop = street_loop(xs[0], xs[1], ys[0], ys[1], clockwise)
        route = make_route(loop, speed, 0.0)
        routes.append(Route(route.points, route.arc, speed, float(rng.uniform(0.0, route.length))))
    return RouteSet.of(_apart_at_start(routes, seed))


def _apart_at_start(routes: list[Route], seed: int, min_m: float = MIN_START_M) -> list[Route]:
    """`routes` with the phase of each robot that would start within `min_m` of an earlier one
    drawn again (from its own stream, so that the other robots' routes stay as they were).

    Why: two robots spawned into each other lock together, and two on one lane at one phase
    stay on top of each other at the same speed (route seed 4027 at 12 robots: never moved).
    """
    out: list[Route] = []
    starts = np.zeros((0, 2))  # (k, 2) where the robots kept so far start
    for k, r in enumerate(routes):
        redraw = np.random.default_rng((seed, k))
        for _ in range(100):
            start = r.point_at(r.phase)  # (1, 2)
            if not len(starts) or np.hypot(*(starts - start).T).min() >= min_m:
                break
            r = Route(r.points, r.arc, r.speed, float(redraw.uniform(0.0, r.length)))
        out.append(r)
        starts = np.vstack([starts, r.point_at(r.phase)])
    return out


def routes_for(n_task: int, seed: int | None = None, speed: float = PATROL_SPEED) -> RouteSet:
    """The default Fig. 8 routes when `seed` is None, else seeded street loops."""
    return default_routes(n_task, speed) if seed is None else seeded_routes(n_task, seed, speed)


def due_positions(routes: RouteSet, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Where each robot is due at time t: positions `(N, 2)` m and headings `(N,)` rad."""
    s = routes.due_arc(t)
    return routes.point_at(s), routes.heading_at(s)


def carrots(routes: RouteSet, t: float, lookahead: float) -> np.ndarray:
    """Goal points `(N, 2)`: `lookahead` metres of arc ahead of each robot's due point."""
    return routes.point_at(routes.due_arc(t) + lookahead)


@jit.compiled
def _off_street_into(out: np.ndarray, grid: np.ndarray, keep_m: float, crossing_m: float, turn_m: float,
                     ring: float) -> None:
    """`off_street` in place on `out` `(K, 2)`, point by point (the same order of moves)."""
    for k in range(out.shape[0]):
        at_crossing = True
        for axis in range(2):
            near = np.inf
            for g in grid:
                near = min(near, abs(out[k, axis] - g))
            at_crossing = at_crossing and near < turn_m
        lim = crossing_m if at_crossing else keep_m
        for axis in range(2):
            for g in grid:
                c = out[k, axis]
                if abs(c - g) < lim:
                    side = -np.sign(g) if abs(g) >= ring else (1.0 if c >= g else -1.0)
                    out[k, axis] = g + side * lim


def precompile() -> bool:
    """Compile the route lookups now (or load them from numba's cache): True, or False where NumPy runs them."""
    if jit.ENABLED:
        off_street(np.zeros((1, 2)))
        default_routes(2).point_at(np.zeros(2))
    return jit.ENABLED


def mst_relay_count(task_xy: np.ndarray, channel: ChannelModel) -> int:
    """Relays the MST seed deploys: Σ over task-team MST edges of ceil(d / comm_range) - 1.

    Every MST edge longer than the comm range is split into equal hops no longer than it;
    this is the relay count the expert starts from.
    """
    return mst_relays(check_positions(task_xy, "task_xy"), channel.comm_range)


def mst_relay_counts_along(routes: RouteSet, channel: ChannelModel, duration: float,
                           dt: float = 0.5) -> np.ndarray:
    """`mst_relay_count` of the due positions every `dt` seconds over `duration`, `(T,)`."""
    times = np.arange(0.0, duration + 1e-9, dt)
    return np.array([mst_relay_count(due_positions(routes, t)[0], channel) for t in times], dtype=int)


def off_street(xy: np.ndarray, keep_m: float = KEEP_CLEAR_M, crossing_m: float = CROSSING_CLEAR_M) -> np.ndarray:
    """The nearest points `(K, 2)` to `xy` `(K, 2)` out of the task robots' way: at least `keep_m`
    from every district street's centreline (the lanes are `LANE` m either side), and at least
    `crossing_m` from both centrelines near a crossing, where turning robots cut the corner
    (`CORNER_RADIUS` arcs).

    A point near an avenue's centreline moves to its nearer side, one near the ring road's to
    the district's side (outside are buildings), one near a crossing to its nearest corner.
    Points farther out stay where they are.
    """
    out = np.array(check_positions(xy, "xy"), dtype=float).reshape(-1, 2)
    if jit.ENABLED:
        _off_street_into(out, _GRID, float(keep_m), float(crossing_m), LANE + CORNER_RADIUS, RING)
        return out
    grid = np.array(GRID)
    near = np.abs(out[:, :, None] - grid).min(axis=2) < LANE + CORNER_RADIUS  # (K, 2) within a turn's reach
    at_crossing = near.all(axis=1)  # (K,)
    for axis in (0, 1):
        c = out[:, axis]  # (K,) a view: edited in place
        lim = np.where(at_crossing, crossing_m, keep_m)  # (K,)
        for g in GRID:
            inside = np.abs(c - g) < lim
            side = np.full(len(c), -np.sign(g)) if abs(g) >= RING else np.where(c >= g, 1.0, -1.0)
            c[inside] = g + side[inside] * lim[inside]
    return out
