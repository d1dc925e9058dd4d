"""High-level relay controller: planner → targets → assignment → relay waypoints.

The online wrapper of the paper's §V-D (Mox, Kumar & Ribeiro, RA-L 2022): every planning
tick (0.5 s of simulated time, 2 Hz) the measured task positions go to the planner (ConvAE
or expert), the planned relay positions are assigned to working relays (Hungarian,
`controllers.assignment`) and become their waypoints. Every working relay is part of the
network. Where the working relays allow, the plan's targets give way to 1-robust ones, which
survive the loss of any one relay (`controllers.robust`: the plan's critical targets twinned,
or a robust chain), so that a failure is not a break; the relays left over are *spares* that
shadow the plan's most critical relays and back its weakest links (`spare_posts`).

What keeps the moving team connected between plans is the motion layer
(`controllers.motion`), not this module: waypoints here are where relays should go, the
connectivity filter decides how fast they may leave what they serve now. While the task
robots wait for the relays, waypoints that no in-step motion reaches connected give way to a
certified staging configuration (`controllers.transition`).

Failures: a failed relay is never planned for again; the next tick plans with the relays
that remain. Hysteresis (`keep_ratio`) keeps the previous targets while they are nearly as
good as the new plan; the planning margin (`plan_margin_db`) plans for a weaker radio while
that leaves a spare. Why each rule exists, with its measurement: docs/DESIGN.md.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Callable, Protocol

import numpy as np

from controllers.assignment import AssignRule, assign_relays, check_assign_rule
from controllers.expert import ExpertConfig, mst_seed, optimize
from controllers.planner import allocate_relays
from controllers.repair import fill_posts, reconnect
from controllers.robust import ROBUST_FLOOR, TWIN_M, removal_lambda2, robust_targets, worst_loss_lambda2
from controllers.transition import staging_goals, transition_certificate
from sim.radio import (CONNECTED_TOL, POWER_RANGE_DBM, ChannelModel, algebraic_connectivity,
                       batch_algebraic_connectivity, check_positions, mst_edges)


class PlanLike(Protocol):
    """What the patrol needs from `controllers.planner.Plan`."""

    relay_xy: np.ndarray  # (K, 2)
    relays_needed: int
    input_image: np.ndarray | None
    output_image: np.ndarray | None
    image_extent: tuple[float, float, float, float] | None  # (xmin, xmax, ymin, ymax) m


class Planner(Protocol):
    """`controllers.planner.ExpertPlanner` / `ConvAEPlanner` interface."""

    def plan_detailed(self, task_xy: np.ndarray, power_dbm: float = ..., max_relays: int | None = ...) -> PlanLike:
        ...


@dataclass(frozen=True)
class HighLevelConfig:
    """Planner settings of the high-level controller."""

    power_dbm: float = 21.0  # the robots' transmit power
    plan_dt: float = 0.5  # s of simulated time between planning ticks (2 Hz, paper §V-D)
    target_box: tuple[float, float, float, float] | None = None  # (xmin, xmax, ymin, ymax) m waypoints stay in
    keep_ratio: float = 0.95  # keep the previous targets while they give this share of the new plan's λ2 (0: off)
    carry_iters: int = 20  # quasi-Newton steps that carry the previous targets to the new positions (0: as they were)
    pipelined: bool = False  # act on the plan started one tick before (the tick waits for it: deterministic)
    # run that plan in a background thread (True) or at once, in the tick that starts it (False: the
    # thread shares Python's lock with the control loop; docs/DESIGN.md "Performance notes")
    plan_thread: bool = False
    # Points where relays will stop `(K, 2)` -> where they block nobody `(K, 2)` (the patrol's:
    # `sim.world.routes.off_street`); None: as planned.
    keep_clear: Callable[[np.ndarray], np.ndarray] | None = None
    plan_margin_db: float = 2.0  # dB; plan for a weaker radio while that leaves a spare relay
    # While the working relays allow, targets that survive the loss of any one relay
    # (`controllers.robust.robust_targets`: the plan, its critical targets twinned, or a robust chain)
    robust: bool = True
    shadow_m: float = 4.0  # m from its buddy where a spare relay waits
    min_sep_m: float = 3.0  # m; spare posts at least this far from each other, the targets and the task robots
    # Where the task robots will be at time t, `(N, 2)` (the patrol: from their routes); with
    # `plan_lead_s` > 0 plans are made for t + plan_lead_s instead of for the measured positions.
    task_forecast: Callable[[float], np.ndarray] | None = None
    plan_lead_s: float = 0.0  # s
    # Waypoints whose in-step straight motion is not certified connected (λ2 of the element-wise
    # minimum of the two ends' adjacencies below this) are replaced by the best-certified staging
    # configuration, where one is (`controllers.transition`); 0: off.
    certify_floor: float = 4 * CONNECTED_TOL
    # How posts are assigned at a tick after the task robots waited for their relays: "squared"
    # shares the moves among many relays (`controllers.assignment`), "distance" as at other ticks.
    stalled_assignment: AssignRule = "squared"
    # Once the task robots have waited `reinforce_after_s` in a row while a relay the team as it
    # stands cannot lose is stuck on its way (more than `transit_m` from its waypoint, closing in
    # by less than `transit_progress_m` since the last tick), and until no such relay is far from
    # its waypoint, the spares reinforce the team's weakest links (`weak_link_posts` on the measured
    # positions) instead of waiting at their posts (docs/DESIGN.md "Spares reinforce the team ...").
    reinforce: bool = True
    reinforce_after_s: float = 10.0  # s
    transit_m: float = 10.0  # m
    transit_progress_m: float = 1.0  # m per planning tick (2 m/s at 2 Hz)
    # While the team as it stands is broken, the working relays close the gap by the shortest moves
    # (`controllers.repair.reconnect` from where they stand) instead of driving to the plan, where
    # the longest of those moves is shorter than the longest drive to the plan's waypoints.
    repair: bool = True

    @cached_property
    def channel(self) -> ChannelModel:
        """The robots' radio at `power_dbm` (validated here)."""
        return ChannelModel(self.power_dbm)

    @property
    def margin_power_dbm(self) -> float:
        """The power plans are made for while the margin is on."""
        return max(self.power_dbm - self.plan_margin_db, POWER_RANGE_DBM[0])


@dataclass(frozen=True)
class TickResult:
    """One planning tick's decision (the patrol loop turns it into a PlanFrame)."""

    target_xy: np.ndarray  # (K, 2) m, after capping and clipping
    target_relay: np.ndarray  # (K,) relay index assigned to each target
    relay_active: np.ndarray  # (M,) bool, working relays (every one is part of the network)
    spare_xy: np.ndarray  # (S, 2) m, where the spares wait (shadow posts)
    spare_relay: np.ndarray  # (S,) relay index of each spare
    relays_needed: int  # planner's count before capping
    planner_ms: float
    relays_planned: int = 0  # relays the plan itself uses: the targets, less those 1-robust targets add
    robust: bool = False  # the plan's targets survive the loss of any one relay (counted in robust_ticks)
    input_image: np.ndarray | None = None
    output_image: np.ndarray | None = None
    image_extent: tuple[float, float, float, float] | None = None  # (xmin, xmax, ymin, ymax) m the images cover
    events: list[str] = field(default_factory=list)


def spare_posts(task_xy: np.ndarray, target_xy: np.ndarray, n_spare: int, channel: ChannelModel,
                radius: float, floor: float = 4 * CONNECTED_TOL, near_xy: np.ndarray | None = None) -> np.ndarray:
    """Waiting posts `(S, 2)` for `n_spare` spare relays, so that spares make the planned team
    (task `(N, 2)` + targets `(K, 2)`) harder to break.

    Up to half of the spares (rounded up) *shadow* critical targets, those without which the
    planned team's λ2 falls below `floor`, most critical first, `radius` m away: a failure of a
    shadowed relay leaves a stand-in in range. Targets whose loss disconnects the team are equally
    critical; among them those nearest a spare (`near_xy` `(S, 2)`, where the spares stand) come
    first. The others go one by one to the midpoint of the
    edge of the current team's minimum spanning tree where they raise λ2 most (the longest,
    weakest links, which a task robot pulling away stretches first).
    """
    if n_spare <= 0:
        return np.zeros((0, 2))
    task_xy = np.asarray(task_xy, dtype=float).reshape(-1, 2)
    target_xy = np.asarray(target_xy, dtype=float).reshape(-1, 2)
    posts: list[np.ndarray] = []
    if len(target_xy):
        lam = removal_lambda2(np.vstack([task_xy, target_xy]), len(task_xy) + np.arange(len(target_xy)), channel)
        if near_xy is not None and len(near_xy):
            # a chain's relays all disconnect the team (λ2 0 without each, ± rounding): among those
            # ties the one nearest a spare, so that the shadowed relay does not change with noise
            gap = target_xy[:, None, :] - np.asarray(near_xy, dtype=float)[None, :, :]
            d = np.sqrt(np.einsum("tsk,tsk->ts", gap, gap)).min(axis=1)  # (K,)
            critical = np.lexsort((d, np.where(lam <= CONNECTED_TOL, 0.0, lam)))[: int(np.sum(lam < floor))]
        else:
            critical = np.argsort(lam, kind="stable")[: int(np.sum(lam < floor))]
        n_shadow = min(len(critical), (n_spare + 1) // 2)
        # the side is the shadowed target's own (by its index), not its rank: ranks reorder from
        # tick to tick and would swing a shadow post across its target
        angle = np.pi / 4 + 2.0 * np.pi * critical[:n_shadow] / len(target_xy)
        posts += list(target_xy[critical[:n_shadow]] + radius * np.stack([np.cos(angle), np.sin(angle)], axis=1))
    team = np.vstack([task_xy, target_xy, *(p[None] for p in posts)]) if posts else np.vstack([task_xy, target_xy])
    posts += list(weak_link_posts(team, n_spare - len(posts), channel, radius=radius))
    return np.array(posts).reshape(-1, 2)


def weak_link_posts(team_xy: np.ndarray, count: int, channel: ChannelModel, radius: float = 0.0,
                    project: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """`count` posts `(count, 2)` for relays that join the team `team_xy` `(P, 2)` one by one, each
    at the midpoint of the team's minimum-spanning-tree edge (the team grown by the posts before
    it) where it raises λ2 most: the longest, weakest links, which give way first.

    `project` maps candidate midpoints to where a relay may stop (e.g. off the lanes) before they
    are scored; a team of one gets posts `radius` m off it.
    """
    team = np.asarray(team_xy, dtype=float).reshape(-1, 2)
    posts: list[np.ndarray] = []
    while len(posts) < count:
        if len(team) < 2:
            cand = team + radius
        else:
            i, j, _ = mst_edges(team)
            cand = 0.5 * (team[i] + team[j])  # (C, 2) midpoints of the tree's edges
            if project is not None:
                cand = project(cand)
        stacks = np.concatenate([np.broadcast_to(team, (len(cand),) + team.shape), cand[:, None, :]], axis=1)
        best = int(np.argmax(batch_algebraic_connectivity(stacks, channel))) if len(cand) > 1 else 0
        posts.append(cand[best])
        team = np.vstack([team, cand[best][None]])
    return np.array(posts).reshape(-1, 2)


SEPARATE_TOL_M = 1e-6  # m; `separate` stops once no two points are closer than min_sep less this


def separate(xy: np.ndarray, fixed: np.ndarray, min_sep: float, iters: int = 20,
             project: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """Points `xy` `(S, 2)` nudged apart until no two, and none and a `fixed` `(F, 2)` point, are
    closer than `min_sep` m (robots are never sent, or teleported, onto one another); `project`
    maps the points back where they may be after every nudge (e.g. off the lanes)."""
    xy = np.array(xy, dtype=float).reshape(-1, 2)
    if len(xy) == 0:
        return xy
    n_fix = len(fixed)
    # a fixed point does not move, so the point it is too close to covers the whole gap; two
    # movable points cover half each (halves against a fixed point would only close the gap
    # geometrically, never within `iters`)
    share = np.concatenate([np.ones(n_fix), np.full(len(xy), 0.5)])  # (F + S,)
    for it in range(iters):
        # coincident points part along a fixed direction each, turned every round (a projection may undo one)
        ang = np.arange(len(xy)) * 2.4 + (0.9 * it if project is not None else 0.0)
        jitter = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        allp = np.vstack([np.asarray(fixed, dtype=float).reshape(-1, 2), xy])  # (F + S, 2)
        d = xy[:, None, :] - allp[None, :, :]  # (S, F + S, 2)
        dist = np.sqrt(np.einsum("sok,sok->so", d, d))
        dist[np.arange(len(xy)), n_fix + np.arange(len(xy))] = np.inf
        close = dist < min_sep - SEPARATE_TOL_M
        if not close.any():
            break
        d = np.where((dist < 1e-9)[:, :, None], jitter[:, None, :], d)  # coincident: a fixed direction each
        safe = np.minimum(dist, 1e9)
        step = np.where(close, share * (min_sep - safe) / np.maximum(safe, 1e-9), 0.0)  # (S, F + S)
        step = np.where(dist < 1e-9, share * min_sep, step)
        xy = xy + np.einsum("so,sok->sk", np.where(close, step, 0.0), d)
        if project is not None:
            xy = project(xy)
    return xy


class InlineExecutor:
    """`concurrent.futures` executor that runs each job at once in the caller's thread.

    Why: a pipelined tick waits for the plan started one tick before anyway, so a thread buys
    only the overlap of the plan with the physics, which Python's lock mostly takes back; the
    same schedule computed in line gives the same runs without that contention.
    """

    def submit(self, fn: Callable[..., object], /, *args: object, **kwargs: object) -> Future:
        """A future already holding fn(*args, **kwargs) or the exception it raised."""
        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as exc:  # noqa: BLE001 (handed to whoever calls result(), as a pool would; Ctrl-C is not)
            fut.set_exception(exc)
        return fut

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        """Nothing runs in the background."""


@dataclass(frozen=True)
class RobustPlan:
    """A plan whose relays gave way to 1-robust targets; the planner's count and images as they were."""

    relay_xy: np.ndarray  # (R, 2)
    relays_needed: int
    input_image: np.ndarray | None
    output_image: np.ndarray | None
    image_extent: tuple[float, float, float, float] | None


def _timed_plan(planner: Planner, task_xy: np.ndarray, power_dbm: float, own_dbm: float, n_avail: int,
                robust: ChannelModel | None = None, settle: Callable[[np.ndarray], np.ndarray] | None = None
                ) -> tuple[PlanLike, float, bool, bool]:
    """(plan capped at `n_avail` relays, the planner's wall time in ms, whether it leaves a spare,
    whether its relays are 1-robust targets).

    Planned at `power_dbm` (with the margin); if that plan needs more relays than there are,
    planned again at the robots' own power `own_dbm`, where fewer may do. With `robust` (the
    robots' radio), the plan's relays give way to 1-robust targets wherever the working relays
    make some once moved by `settle` (`controllers.robust.robust_targets`).
    """
    t0 = time.perf_counter()
    plan = planner.plan_detailed(task_xy, power_dbm=power_dbm, max_relays=n_avail)
    need = plan.relays_needed
    if need > n_avail and power_dbm != own_dbm:
        plan = planner.plan_detailed(task_xy, power_dbm=own_dbm, max_relays=n_avail)
    robust_xy = (None if robust is None else
                 robust_targets(task_xy, plan.relay_xy[:n_avail], n_avail, robust, settle=settle))
    if robust_xy is not None:
        plan = RobustPlan(robust_xy, plan.relays_needed, plan.input_image, plan.output_image, plan.image_extent)
    return plan, 1e3 * (time.perf_counter() - t0), need < n_avail, robust_xy is not None


class PlanJobs(Protocol):
    """The pipelined jobs run elsewhere (`sim.plan_worker`: a child process with its own planner,
    built like this controller's); each returns something whose `result()` waits for the answer."""

    def plan(self, task_xy: np.ndarray, power_dbm: float, own_dbm: float, n_avail: int) -> Future:
        """`_timed_plan(planner, task_xy, power_dbm, own_dbm, n_avail, *robust_args)` there."""
        ...

    def carry(self, prev_xy: np.ndarray, task_xy: np.ndarray, power_dbm: float) -> Future:
        """`HighLevelController._carry(prev_xy, task_xy, power_dbm)` there."""
        ...


class HighLevelController:
    """Keeps the relay team's state (failed, waypoints, previous plan) between planning ticks.

    `planner` computes the plans here; with `jobs` the pipelined ones are computed by `jobs`
    instead, while this process goes on, and the same plans result.
    """

    def __init__(self, planner: Planner, n_relay: int, cfg: HighLevelConfig = HighLevelConfig(),
                 jobs: PlanJobs | None = None) -> None:
        check_assign_rule(cfg.stalled_assignment, "stalled_assignment")
        self.planner = planner
        self._jobs = jobs
        self.cfg = cfg
        self.n_relay = n_relay
        self.failed = np.zeros(n_relay, dtype=bool)  # (M,)
        self.goal_xy = np.zeros((n_relay, 2))  # (M, 2) waypoint per relay (meaningful where not failed)
        self._short = 0  # shortfall last reported, to log changes only
        self._prev: tuple[np.ndarray, np.ndarray] | None = None  # last (targets (K, 2), target_relay (K,))
        self._channel = cfg.channel
        self._pool: ThreadPoolExecutor | InlineExecutor | None = (
            (ThreadPoolExecutor(1, thread_name_prefix="planner") if cfg.plan_thread else InlineExecutor())
            if cfg.pipelined else None)
        self._next: Future | None = None  # the plan in flight (pipelined)
        self.margin_on = cfg.plan_margin_db > 0  # planning with the margin (see _check_margin)
        self._check_pending = True  # decide on the margin from the next plan started (start, failures)
        self._check_next = False  # the plan in flight decides it
        self._events: list[str] = []  # for the next TickResult
        self._next_for = np.zeros((0, 2))  # (N, 2) task positions the plan in flight is for
        # pipelined: (for (N, 2), previous targets (K, 2), future of them carried there)
        self._carry_next: tuple[np.ndarray, np.ndarray, Future] | None = None
        self.seed_fallbacks = 0  # plans replaced by the MST seed because they did not connect
        self.staging = False  # this tick's waypoints are a staging configuration (relays move in step)
        self.staged_ticks = 0  # ticks whose waypoints were replaced by a staging configuration
        self.reinforced_ticks = 0  # ticks whose spares went to the weakest links of the team as it stood
        self.repaired_ticks = 0  # ticks whose waypoints closed a broken team's gap by the shortest moves
        self._repair_goals: np.ndarray | None = None  # (W, 2) the gap-closing waypoints last chosen
        self._transit_stuck = False  # a relay the team cannot lose was found stuck on its way (latched)
        self._stalled_s = 0.0  # s the task robots have waited in a row, at planning ticks
        self._reinforcing = False  # the spares reinforce the measured team (latched with _transit_stuck)
        self._last_relay_xy: np.ndarray | None = None  # (M, 2) measured at the last tick
        self.robust = False  # this tick's targets survive the loss of any one relay (HighLevelConfig.robust)
        self.robust_ticks = 0  # planning ticks whose targets were 1-robust
        self._prev_robust = False  # the previous targets were

    @property
    def available(self) -> np.ndarray:
        """(M,) bool: relays that have not failed; every one of them is part of the network."""
        return ~self.failed

    def fail(self, relay: int) -> str:
        """Mark relay `relay` failed: it stops for good and is planned around from the next tick."""
        if not 0 <= relay < self.n_relay:
            raise ValueError(f"relay {relay} does not exist (have {self.n_relay})")
        self.failed[relay] = True
        self._check_pending = self.margin_on
        return f"relay {relay} failed"

    def close(self) -> None:
        """Stop the planning thread (pipelined); the controller cannot tick afterwards."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

    @property
    def planning_power_dbm(self) -> float:
        """The power plans are made for now: with the margin while it is on."""
        return self.cfg.margin_power_dbm if self.margin_on else self.cfg.power_dbm

    def _check_margin(self, spare: bool) -> None:
        """Keep the margin only while it leaves a spare relay (decided at the start and after each
        failure, from the first plan made then)."""
        if self.margin_on and not spare:
            self.margin_on = False
            self._events.append(f"planning margin off: with it the plan needs all {int(self.available.sum())} "
                                f"working relays")

    def _plan_input(self, t: float, task_xy: np.ndarray) -> np.ndarray:
        """The task positions `(N, 2)` to plan for: measured, or forecast `plan_lead_s` ahead."""
        if self.cfg.task_forecast is None or self.cfg.plan_lead_s <= 0:
            return np.array(task_xy, dtype=float)
        return check_positions(self.cfg.task_forecast(t + self.cfg.plan_lead_s), "task forecast")

    def _plan_ahead(self, t: float, task_xy: np.ndarray) -> None:
        """Start planning for the team at `t` in the background; the next tick uses it."""
        self._check_next, self._check_pending = self._check_pending, False
        self._next_for = self._plan_input(t, task_xy)
        self._next = self._submit_plan(self._next_for, self.planning_power_dbm, int(self.available.sum()))

    def _submit_plan(self, task_xy: np.ndarray, power_dbm: float, n_avail: int) -> Future:
        """`_timed_plan` for `task_xy` `(N, 2)`, on the jobs' side where there are jobs, else in the pool."""
        if self._jobs is not None:
            return self._jobs.plan(task_xy, power_dbm, self.cfg.power_dbm, n_avail)
        return self._pool.submit(_timed_plan, self.planner, task_xy, power_dbm, self.cfg.power_dbm, n_avail,
                                 *self._robust_args())

    def _planned(self, t: float, task_xy: np.ndarray) -> tuple[PlanLike, np.ndarray, float, np.ndarray]:
        """This tick's (plan, targets, ms, task positions `(N, 2)` it was made for): computed now, or
        (pipelined) the one started last tick, capped at the relays available now (one may have
        failed since)."""
        if self._pool is None:
            return self._plan(t, task_xy)
        plan, ms, spare, self.robust = self._next.result()
        self.robust &= len(plan.relay_xy) <= int(self.available.sum())  # a relay failed since: capped, not robust
        if self._check_next:
            self._check_margin(spare)
        planned_for = self._next_for
        self._plan_ahead(t, task_xy)
        return plan, self._targets(plan, int(self.available.sum()), planned_for), ms, planned_for

    def _plan(self, t: float, task_xy: np.ndarray, forecast: bool = True
              ) -> tuple[PlanLike, np.ndarray, float, np.ndarray]:
        """Call the planner capped at the available count (for the forecast positions, or with
        `forecast` False for `task_xy` itself); return plan, targets (K, 2), ms, and the task
        positions `(N, 2)` it was made for."""
        n_avail = int(self.available.sum())
        check, self._check_pending = self._check_pending, False
        planned_for = self._plan_input(t, task_xy) if forecast else np.array(task_xy, dtype=float)
        plan, ms, spare, self.robust = _timed_plan(self.planner, planned_for, self.planning_power_dbm,
                                                   self.cfg.power_dbm, n_avail, *self._robust_args())
        if check:
            self._check_margin(spare)
        return plan, self._targets(plan, n_avail, planned_for), ms, planned_for

    def _robust_args(self) -> tuple[ChannelModel | None, Callable[[np.ndarray], np.ndarray]]:
        """`_timed_plan`'s (radio for robust targets, None while they are off; how they settle)."""
        return (self._channel if self.cfg.robust else None), self._settle

    def _settle(self, xy: np.ndarray) -> np.ndarray:
        """Robust targets `(R, 2)` moved clear and kept a twin pair's width apart (a pair pressed
        together by the lanes would stand in one spot, and the relays' clearance would push them)."""
        return separate(self._clear(xy), np.zeros((0, 2)), TWIN_M, project=self._clear)

    def _clear(self, xy: np.ndarray) -> np.ndarray:
        """Points `(K, 2)` clipped into the target box and moved clear (`keep_clear`)."""
        if self.cfg.target_box is not None:
            x0, x1, y0, y1 = self.cfg.target_box
            xy = np.stack([np.clip(xy[:, 0], x0, x1), np.clip(xy[:, 1], y0, y1)], axis=1)
        if self.cfg.keep_clear is not None and len(xy):
            xy = self.cfg.keep_clear(xy)
        return xy

    def _targets(self, plan: PlanLike, n_avail: int, task_xy: np.ndarray) -> np.ndarray:
        """The plan's relay positions `(K, 2)`, at most `n_avail`, clipped and moved clear.

        A plan that leaves the team it was made for (`task_xy` `(N, 2)`) disconnected is replaced
        by the MST seed (`controllers.expert.mst_seed`, connected by construction) where that fits
        the working relays and connects: the motion layer can only hold a team its plan connects.
        Where the MST needs more relays than work, by the working relays spread over the MST's edges
        (`controllers.planner.allocate_relays`, the longest hops shortened first): no placement the
        MST count knows connects the team then, and the even split is what connects it first as
        the task robots draw together (a capped plan's brightest peaks can stand anywhere).
        """
        targets = self._clear(check_positions(plan.relay_xy, "planner relay_xy")[:n_avail])
        if len(task_xy) + len(targets) < 2 or algebraic_connectivity(np.vstack([task_xy, targets]),
                                                                     self._channel) > CONNECTED_TOL:
            return targets
        seed = self._seed(task_xy, n_avail)
        if seed is None:
            if len(mst_seed(task_xy, self._channel)) <= n_avail:
                return targets
            return self._clear(allocate_relays(task_xy, self._channel, n_avail))
        self.seed_fallbacks += 1
        if self.seed_fallbacks == 1:
            self._events.append("plan left the team disconnected: the MST seed's relays instead "
                                "(counted in seed_fallbacks)")
        return seed

    def _seed(self, task_xy: np.ndarray, n_avail: int) -> np.ndarray | None:
        """The MST seed `(K, 2)` with the shortest hops (most slack) that fit `n_avail` relays and
        still connect the team once moved clear; None if none does."""
        for frac in (0.7, 0.8, 0.9, 1.0):
            seed = mst_seed(task_xy, self._channel, frac * self._channel.comm_range)
            if len(seed) > n_avail:
                continue
            seed = self._clear(seed)
            if algebraic_connectivity(np.vstack([task_xy, seed]), self._channel) > CONNECTED_TOL:
                return seed
        return None

    def _spares(self, task_xy: np.ndarray, targets: np.ndarray, target_relay: np.ndarray,
                relay_xy: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(posts `(S, 2)`, relay index `(S,)`) for the working relays no target took."""
        free = self.available.copy()
        free[target_relay] = False
        spare = np.flatnonzero(free)
        posts = self._clear(spare_posts(task_xy, targets, len(spare), self._channel, self.cfg.shadow_m,
                                        near_xy=None if relay_xy is None else relay_xy[spare]))
        # kept clear while separating: a post nudged off a task robot must not land back in its lane
        fixed = np.vstack([targets, task_xy])
        posts = separate(posts, fixed, self.cfg.min_sep_m, project=self._clear)
        posts = separate(posts, fixed, self.cfg.min_sep_m)  # where lanes and spacing conflict, spacing wins
        if relay_xy is None or len(spare) == 0:
            return posts, spare
        order = assign_relays(relay_xy, free, posts)  # (S,) relay per post, least total travel
        return posts, order

    def _finish(self, plan: PlanLike, task_xy: np.ndarray, targets: np.ndarray, target_relay: np.ndarray,
                ms: float, relay_xy: np.ndarray | None = None) -> TickResult:
        """Set every working relay's waypoint (targets, then shadow posts); log changes."""
        posts, spare_relay = self._spares(task_xy, targets, target_relay, relay_xy)
        self.goal_xy[target_relay] = targets
        self.goal_xy[spare_relay] = posts
        self._prev = (np.array(targets, dtype=float).reshape(-1, 2), np.array(target_relay))
        self._prev_robust = self.robust
        self.robust_ticks += int(self.robust)
        events, self._events = self._events, []
        needed = int(plan.relays_needed)
        short = max(0, needed - int(self.available.sum()))
        if short != self._short:
            events.append(f"planner needs {needed} relays, {int(self.available.sum())} available"
                          if short else f"plan fits the {int(self.available.sum())} available relays again")
            self._short = short
        planned = min(needed, int(self.available.sum())) if self.robust else len(targets)
        return TickResult(target_xy=targets, target_relay=target_relay, relay_active=self.available.copy(),
                          spare_xy=posts, spare_relay=spare_relay, relays_needed=needed, planner_ms=ms,
                          relays_planned=planned, robust=self.robust,
                          input_image=plan.input_image, output_image=plan.output_image,
                          image_extent=plan.image_extent, events=events)

    def start(self, task_xy: np.ndarray) -> tuple[TickResult, np.ndarray]:
        """Tick 0: plan for the initial task team and say where to teleport every relay.

        Relays 0..K-1 start on the K planned positions, the others on their shadow posts; the plan
        is for the team where it stands (relays start on it, so there is nothing to lead).
        Returns the tick and the start positions `(M, 2)`.
        """
        task_xy = check_positions(task_xy, "task_xy")
        plan, targets, ms, _ = self._plan(0.0, task_xy, forecast=False)
        target_relay = np.flatnonzero(self.available)[: len(targets)]
        res = self._finish(plan, task_xy, targets, target_relay, ms)
        if self._pool is not None:
            self._plan_ahead(0.0, task_xy)
            self._carry_ahead()
        return res, self.goal_xy.copy()

    def tick(self, t: float, task_xy: np.ndarray, relay_xy: np.ndarray, stalled: bool = False,
             team_lambda2: float | None = None) -> TickResult:
        """A planning tick at time t (s) from measured task `(N, 2)` and relay `(M, 2)` positions;
        `stalled`: the task robots have been waiting for the relays since the last tick;
        `team_lambda2`: λ2 of the task robots and working relays as they stand, where the caller
        has it already (else computed here when needed)."""
        task_xy = check_positions(task_xy, "task_xy")
        plan, targets, ms, planned_for = self._planned(t, task_xy)
        relay_xy = check_positions(relay_xy, "relay_xy")
        kept = self._keep_previous(planned_for, targets, self.robust)
        if kept is not None:
            targets, target_relay = kept
            self.robust = self._prev_robust
        else:
            rule = self.cfg.stalled_assignment if stalled else "distance"
            target_relay = assign_relays(relay_xy, self.available, targets, rule)
        res = self._finish(plan, task_xy, targets, target_relay, ms, relay_xy)
        self.staging = False
        if stalled:
            res = self._certify(res, task_xy, relay_xy, planned_for)
        self._stalled_s = self._stalled_s + self.cfg.plan_dt if stalled else 0.0
        if self.cfg.reinforce and self._deadlocked(task_xy, relay_xy) and not self.staging:
            res = self._reinforce(res, task_xy, relay_xy)
        if self.cfg.repair:
            res = self._repair(res, task_xy, relay_xy, team_lambda2)
        self._last_relay_xy = relay_xy.copy()
        self._carry_ahead()
        return res

    def _stuck_in_transit(self, task_xy: np.ndarray, relay_xy: np.ndarray) -> bool:
        """True from the tick a working relay that the team as it stands (task `(N, 2)`, relays
        `(M, 2)`) cannot lose (λ2 without it below 4x the tolerance) is found more than `transit_m`
        from its waypoint and closing in by less than `transit_progress_m` since the last tick,
        until no relay the team cannot lose is that far from its waypoint.

        Why latched: once a spare has reinforced the link such a relay holds, the relay moves
        again; recalling the spare then would stop it where it was stuck."""
        w = np.flatnonzero(self.available)
        away = np.hypot(*(self.goal_xy[w] - relay_xy[w]).T)  # (W,)
        far = away > self.cfg.transit_m
        if len(w) >= 2 and far.any():
            team = np.vstack([task_xy, relay_xy[w]])
            far &= removal_lambda2(team, len(task_xy) + np.arange(len(w)), self._channel) < 4 * CONNECTED_TOL
        if len(w) < 2 or not far.any():
            self._transit_stuck = False
            return False
        if not self._transit_stuck and self._last_relay_xy is not None:
            heading = (self.goal_xy[w] - relay_xy[w]) / np.maximum(away, 1e-9)[:, None]  # (W, 2) toward the waypoint
            progress = np.einsum("wk,wk->w", relay_xy[w] - self._last_relay_xy[w], heading)  # (W,) m
            self._transit_stuck = bool(np.any(far & (progress < self.cfg.transit_progress_m)))
        return self._transit_stuck

    def _deadlocked(self, task_xy: np.ndarray, relay_xy: np.ndarray) -> bool:
        """True from the tick the task robots have waited `reinforce_after_s` in a row while a relay the
        team cannot lose is stuck on its way (`_stuck_in_transit`) until no such relay is far from its
        waypoint. Why the wait first: spares off their shadow posts cost fault tolerance, which a
        stall that resolves itself does not need to pay."""
        if not self._stuck_in_transit(task_xy, relay_xy):
            self._reinforcing = False
        elif self._stalled_s >= self.cfg.reinforce_after_s:
            self._reinforcing = True
        return self._reinforcing

    def _reinforce(self, res: TickResult, task_xy: np.ndarray, relay_xy: np.ndarray) -> TickResult:
        """Send this tick's spares to the weakest links of the team as it stands (task `(N, 2)`, the
        other working relays where they are `(M, 2)`) instead of their posts.

        Why: a relay the team cannot lose cannot leave for a waypoint across open ground, and a
        link at the edge of the range cannot stretch for the task robots; a spare on that link
        makes both possible, where the posts of the *planned* team leave it idle (docs/DESIGN.md).
        """
        spare = np.asarray(res.spare_relay, dtype=int)
        if not len(spare):
            return res
        w = self.available.copy()
        w[spare] = False
        team = np.vstack([task_xy, relay_xy[w]])
        if len(team) < 2:
            return res
        posts = weak_link_posts(team, len(spare), self._channel, project=self._clear)
        self.goal_xy[spare] = posts
        first = [] if self.reinforced_ticks else ["spares reinforce the team's weakest links while a relay it "
                                                  "cannot lose is stuck on its way (counted in reinforced_ticks)"]
        self.reinforced_ticks += 1
        return replace(res, spare_xy=posts, events=res.events + first)

    def _repair(self, res: TickResult, task_xy: np.ndarray, relay_xy: np.ndarray,
                team_lambda2: float | None = None) -> TickResult:
        """Where the team as it stands (task `(N, 2)`, working relays of `relay_xy` `(M, 2)`) is
        broken, send the working relays to the configuration near them that reconnects it
        (`controllers.repair.reconnect`), if its longest move is shorter than the longest drive to
        this tick's waypoints.

        Why: after a relay the team could not lose fails, the plan for the team without it can
        post the others 100 m and more away, while closing the gap it left takes a fraction of a
        hop for the relays beside it (docs/DESIGN.md, "Closing the gap after a failure").
        """
        if not self.repair_now(task_xy, relay_xy, team_lambda2):
            return res
        w = np.flatnonzero(self.available)
        fixed = self.goal_xy[w].copy()
        first = [] if self.repaired_ticks else ["team broken: the relays close the gap by the shortest moves "
                                                "(counted in repaired_ticks)"]
        self.repaired_ticks += 1
        return replace(res, target_xy=fixed, target_relay=w, spare_xy=np.zeros((0, 2)),
                       spare_relay=np.zeros(0, dtype=int), events=res.events + first)

    def repair_now(self, task_xy: np.ndarray, relay_xy: np.ndarray, team_lambda2: float | None = None) -> bool:
        """Between planning ticks, right after a relay failure: where the team as it stands (task
        `(N, 2)`, relays `(M, 2)`) is broken, send the working relays to the gap-closing configuration
        at once (as the next tick's `_repair` would); whether their waypoints changed.

        Why not wait for the tick: a break after a failure lasts about as long as the relays take to
        close the gap, and the tick may be up to `plan_dt` away."""
        if not self.cfg.repair:
            return False
        task_xy, relay_xy = check_positions(task_xy, "task_xy"), check_positions(relay_xy, "relay_xy")
        fixed = self._repaired_goals(task_xy, relay_xy, team_lambda2)
        if fixed is not None:
            self.goal_xy[np.flatnonzero(self.available)] = fixed
        return fixed is not None

    def _repaired_goals(self, task_xy: np.ndarray, relay_xy: np.ndarray, team_lambda2: float | None
                        ) -> np.ndarray | None:
        """Waypoints `(W, 2)` for the working relays that reconnect the broken team near where they
        stand, where the longest move there is shorter than the longest drive to their waypoints now
        or where those waypoints would not connect the team as it stands (its task robots wait
        there); None where the team is connected or no such configuration is found."""
        w = np.flatnonzero(self.available)
        if not len(w):
            return None
        if team_lambda2 is None:
            team_lambda2 = algebraic_connectivity(np.vstack([task_xy, relay_xy[w]]), self._channel)
        if team_lambda2 > CONNECTED_TOL:
            self._repair_goals = None
            return None
        fixed = reconnect(task_xy, relay_xy[w], self._channel, toward_xy=self.goal_xy[w])
        # the relays each moving one place along the chain, and the gap-closing waypoints chosen last
        # (while the relays drive there, their longest move shrinks), against the nearest equilibrium
        cands = [c for c in (fixed, fill_posts(task_xy, relay_xy[w], relay_xy, self._channel, occupied=self.failed))
                 if c is not None]
        prev = self._repair_goals
        if (prev is not None and len(prev) == len(w)
                and algebraic_connectivity(np.vstack([task_xy, prev]), self._channel) >= 2 * CONNECTED_TOL):
            cands.append(prev)
        if not cands:
            return None
        fixed = self._repair_goals = min(cands, key=lambda c: float(np.hypot(*(c - relay_xy[w]).T).max()))
        cleared = self._clear(fixed)  # off the lanes where that still connects: the task robots drive on
        if algebraic_connectivity(np.vstack([task_xy, cleared]), self._channel) > 2 * CONNECTED_TOL:
            fixed = cleared
        move = np.hypot(*(fixed - relay_xy[w]).T)  # (W,)
        drive = np.hypot(*(self.goal_xy[w] - relay_xy[w]).T)  # (W,)
        if move.max() < drive.max():
            return fixed
        return None if self.waypoints_connect(task_xy) else fixed  # the team waits where it stands

    def waypoints_connect(self, task_xy: np.ndarray) -> bool:
        """Whether the task robots `(N, 2)` where they stand and the working relays at their waypoints
        form a connected team (λ2 > `CONNECTED_TOL`): what a team that waits there can hope for."""
        return algebraic_connectivity(np.vstack([task_xy, self.goal_xy[self.available]]), self._channel) > CONNECTED_TOL

    def _certify(self, res: TickResult, task_xy: np.ndarray, relay_xy: np.ndarray, planned_for: np.ndarray
                 ) -> TickResult:
        """Keep this tick's waypoints if the in-step motion to them is certified connected; else,
        where the team is connected now and a staging configuration is certified, go there first.

        Why: a new plan whose chains run elsewhere cannot be reached by relays that must keep the
        team connected on the way; they pull the network taut toward it and freeze (docs/DESIGN.md).
        """
        floor, w = self.cfg.certify_floor, self.available
        if floor <= 0 or not w.any():
            return res
        start = np.vstack([task_xy, relay_xy[w]])
        if transition_certificate(start, np.vstack([planned_for, self.goal_xy[w]]), self._channel) >= floor:
            return res
        if algebraic_connectivity(start, self._channel) <= floor:
            return res  # broken or nearly: the plan's waypoints reconnect, nothing is certified from here
        staged = staging_goals(task_xy, relay_xy, w, self._channel, clear=self._clear)
        if staged is None or staged[2] < floor:
            return res
        goal, target_relay, _ = staged
        self.goal_xy[w] = goal[w]
        self._prev = (goal[target_relay].copy(), target_relay.copy())
        self.robust = self._prev_robust = False
        self.staging = True
        rest = np.flatnonzero(w & ~np.isin(np.arange(self.n_relay), target_relay))
        first = [] if self.staged_ticks else ["waypoints not certified connected: staging (counted in staged_ticks)"]
        self.staged_ticks += 1
        return replace(res, target_xy=goal[target_relay], target_relay=target_relay, spare_xy=goal[rest],
                       spare_relay=rest, events=res.events + first)

    def _carry(self, prev_xy: np.ndarray, task_xy: np.ndarray, power_dbm: float) -> np.ndarray:
        """Targets `prev_xy` `(K, 2)` after `carry_iters` quasi-Newton steps of λ2 for the task robots
        at `task_xy` `(N, 2)` (at `power_dbm`), kept apart and clear; as they were where they do not
        connect that team (a link past d_c carries no gradient)."""
        planning = self._channel.with_power(power_dbm)
        if (not len(prev_xy) or self.cfg.carry_iters <= 0 or len(task_xy) + len(prev_xy) < 2
                or algebraic_connectivity(np.vstack([task_xy, prev_xy]), planning) <= CONNECTED_TOL):
            return prev_xy
        cfg = ExpertConfig(max_iters=self.cfg.carry_iters, polish_iters=0)
        carried = optimize(task_xy, prev_xy, planning, cfg, "gradient").relay_xy
        # λ2 rewards stacking relays (two at one spot double a link's rate): keep them apart
        return self._clear(separate(carried, np.zeros((0, 2)), 2.0 * self.cfg.min_sep_m))

    def _carry_ahead(self) -> None:
        """Pipelined: carry this tick's targets to the positions the plan in flight is for, in the
        planning thread, so that the next tick finds both ready."""
        if self._pool is None or self._prev is None or self.cfg.carry_iters <= 0:
            return
        prev_xy, for_xy = self._prev[0].copy(), self._next_for.copy()
        power = self.planning_power_dbm
        self._carry_next = (for_xy, prev_xy, self._jobs.carry(prev_xy, for_xy, power) if self._jobs is not None
                            else self._pool.submit(self._carry, prev_xy, for_xy, power))

    def _keep_previous(self, task_xy: np.ndarray, targets: np.ndarray, robust: bool = False
                       ) -> tuple[np.ndarray, np.ndarray] | None:
        """The previous (targets, target_relay), carried along to the team `task_xy` `(N, 2)` by a short
        λ2 ascent, if they are still nearly as good as the new plan, else None. Against 1-robust new
        targets (`robust`) both are judged by the λ2 they keep without their worst relay, so that
        only previous targets that are as robust are kept.

        Why carried: consecutive plans of a moving team can differ by hundreds of metres (the
        ConvAE's posts jump between equally good configurations), and relays that chase them
        never arrive. Previous targets ascended for the new positions move continuously and
        keep each relay's assignment, so the relays track one configuration until a new plan is
        clearly better or the old one no longer connects.
        """
        if self._prev is None or self.cfg.keep_ratio <= 0:
            return None
        prev_xy, prev_relay = self._prev
        if self.failed[prev_relay].any() or len(task_xy) + len(prev_xy) < 2 or len(task_xy) + len(targets) < 2:
            return None
        pending, self._carry_next = self._carry_next, None
        if (pending is not None and np.array_equal(pending[0], task_xy) and np.array_equal(pending[1], prev_xy)):
            prev_xy = pending[2].result()  # carried in the planning thread while the physics ran
        else:
            prev_xy = self._carry(prev_xy, task_xy, self.planning_power_dbm)
        if robust:
            lam_old = worst_loss_lambda2(task_xy, prev_xy, self._channel)
            lam_new = worst_loss_lambda2(task_xy, targets, self._channel)
        else:
            lam_old = algebraic_connectivity(np.vstack([task_xy, prev_xy]), self._channel)
            lam_new = algebraic_connectivity(np.vstack([task_xy, targets]), self._channel)
        floor = ROBUST_FLOOR if robust else CONNECTED_TOL
        if lam_old > floor and lam_old >= self.cfg.keep_ratio * lam_new:
            return prev_xy, prev_relay
        return None
