"""High-level relay controller: planner → targets → assignment → relay waypoints.

The online wrapper of the paper's §V-D (Mox, Kumar & Ribeiro, RA-L 2022): every planning
tick (0.5 s of simulated time, 2 Hz) the measured task positions go to the planner (ConvAE
or expert), the planned relay positions are assigned to the relays that still work
(Hungarian, `controllers.assignment`), and each assigned relay gets its target as the
waypoint for the low-level drive controller. Relays left over park where they are.

Failures: a failed relay is never planned for again; the next tick plans with the relays
that remain. The plan is capped at the available relay count (`max_relays`); when the
planner wanted more (`Plan.relays_needed`) the tick records it.

Make-before-break: plans jump (the minimum spanning tree of a patrolling team changes
edges as the robots move; the CNN flips between nearby configurations), and a relay that
drives off to a far post takes its links with it. So (1) a relay that is serving the
network is charged `jump_penalty` extra for any target farther than `settle_tol`, which
makes the assignment send a spare relay there when one is available; and (2) a serving
relay the new plan leaves out *holds* its post, still active, until every assigned relay
is within `settle_tol` of its target (or `hold_timeout` passes); then it parks where it
stands. The old links stay up while the new configuration forms.

Plan hysteresis: symmetric teams have several equally good relay configurations, and a
planner (the CNN especially) can flip between them from one tick to the next (measured
with an early checkpoint on the Fig. 8 patrol: jumps of 30-110 m between configurations
whose λ2 differed by < 5%), and relays driving between two good configurations pass
through bad ones. So the previous targets are *tracked*: a few steps of λ2 ascent
(`controllers.expert.optimize`, gradient method, `track_iters`) from the last targets with
the task robots where they are now. A smooth new plan (every target within `settle_tol` of
a tracked one) is taken as is; a jump is taken only when the tracked configuration's λ2
falls below `keep_ratio` of the new plan's (for instance when the task team's spanning
tree changes and the old posts cannot follow); otherwise the tracked targets are used.
`keep_ratio = inf` turns hysteresis off (every plan is taken).

Targets are clipped into the drivable box (the district inside the buildings, from the
world), so that a relay driving straight to a target never meets a building.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from controllers.assignment import assign_relays, travel_cost
from controllers.expert import ExpertConfig, optimize
from sim.radio import CONNECTED_TOL, ChannelModel, algebraic_connectivity, check_positions


class PlanLike(Protocol):
    """What the patrol needs from `controllers.planner.Plan`."""

    relay_xy: np.ndarray  # (K, 2)
    relays_needed: int
    input_image: np.ndarray | None
    output_image: np.ndarray | None


class Planner(Protocol):
    """`controllers.planner.ExpertPlanner` / `ConvAEPlanner` interface."""

    def plan_detailed(self, task_xy: np.ndarray, power_dbm: float = ..., max_relays: int | None = ...) -> PlanLike:
        ...


@dataclass(frozen=True)
class HighLevelConfig:
    """Planner settings of the high-level controller."""

    power_dbm: float = 21.0
    plan_dt: float = 0.5  # s of simulated time between planning ticks (2 Hz, paper §V-D)
    target_box: tuple[float, float, float, float] | None = None  # (xmin, xmax, ymin, ymax) m
    settle_tol: float = 15.0  # m; a new configuration is in place when every relay is this close
    hold_timeout: float = 60.0  # s; a released relay holds its post at most this long
    jump_penalty: float = 1000.0  # m of extra cost for sending a serving relay farther than settle_tol
    keep_ratio: float = 0.8  # keep tracking the previous targets over a jump while their λ2 >= this x the new plan's
    track_iters: int = 10  # λ2-ascent steps that carry the previous targets along with the task robots


@dataclass(frozen=True)
class TickResult:
    """One planning tick's decision (the patrol loop turns it into a PlanFrame)."""

    target_xy: np.ndarray  # (K, 2) m, after capping and clipping
    target_relay: np.ndarray  # (K,) relay index assigned to each target
    relay_active: np.ndarray  # (M,) bool, assigned this tick or holding its post
    relay_holding: np.ndarray  # (M,) bool, released by the plan but holding until it is in place
    relays_needed: int  # planner's count before capping
    planner_ms: float
    kept_previous: bool = False  # the plan was a jump; the tracked previous targets were used (hysteresis)
    input_image: np.ndarray | None = None
    output_image: np.ndarray | None = None
    events: list[str] = field(default_factory=list)


class HighLevelController:
    """Keeps the relay team's state (failed, active, waypoints) between planning ticks."""

    def __init__(self, planner: Planner, n_relay: int, cfg: HighLevelConfig = HighLevelConfig()) -> None:
        self.planner = planner
        self.cfg = cfg
        self.n_relay = n_relay
        self.failed = np.zeros(n_relay, dtype=bool)  # (M,)
        self.active = np.zeros(n_relay, dtype=bool)  # (M,) assigned to a target or holding
        self.holding = np.zeros(n_relay, dtype=bool)  # (M,) subset of active: holding an old post
        self._hold_since = np.zeros(n_relay)  # (M,) s
        self.goal_xy = np.zeros((n_relay, 2))  # (M, 2) waypoint per relay (meaningful where active)
        self._short = 0  # shortfall last reported, to log changes only
        self._targets = np.zeros((0, 2))  # (K, 2) targets of the last tick
        self._channel = ChannelModel(cfg.power_dbm)

    @property
    def available(self) -> np.ndarray:
        """(M,) bool: relays that have not failed."""
        return ~self.failed

    def fail(self, relay: int) -> str:
        """Mark relay `relay` failed: it stops for good and is planned around from the next tick."""
        if not 0 <= relay < self.n_relay:
            raise ValueError(f"relay {relay} does not exist (have {self.n_relay})")
        self.failed[relay] = True
        self.active[relay] = False
        self.holding[relay] = False
        return f"relay {relay} failed"

    def _plan(self, task_xy: np.ndarray) -> tuple[PlanLike, np.ndarray, float]:
        """Call the planner capped at the available count; return plan, targets (K, 2), ms."""
        n_avail = int(self.available.sum())
        t0 = time.perf_counter()
        plan = self.planner.plan_detailed(task_xy, power_dbm=self.cfg.power_dbm, max_relays=n_avail)
        ms = 1e3 * (time.perf_counter() - t0)
        targets = check_positions(plan.relay_xy, "planner relay_xy")[:n_avail]  # cap, in case
        if self.cfg.target_box is not None:
            x0, x1, y0, y1 = self.cfg.target_box
            targets = np.stack([np.clip(targets[:, 0], x0, x1), np.clip(targets[:, 1], y0, y1)], axis=1)
        return plan, targets, ms

    def _hold(self, t: float, relay_xy: np.ndarray | None, targets: np.ndarray, target_relay: np.ndarray,
              events: list[str]) -> np.ndarray:
        """Relays `(M,)` bool that keep their old post this tick (make-before-break)."""
        assigned = np.zeros(self.n_relay, dtype=bool)
        assigned[target_relay] = True
        released = self.active & ~assigned & ~self.failed
        fresh = released & ~self.holding
        self._hold_since[fresh] = t
        if relay_xy is None or not released.any():
            return np.zeros(self.n_relay, dtype=bool)
        lag = np.hypot(*(relay_xy[target_relay] - targets).T) if len(targets) else np.zeros(0)
        settled = bool(np.all(lag <= self.cfg.settle_tol))
        hold = released & (not settled) & (t - self._hold_since < self.cfg.hold_timeout)  # (M,) bool
        if fresh.any() and hold[fresh].any():
            events.append(f"relays {np.flatnonzero(fresh & hold).tolist()} hold their posts until the new plan is in place")
        done = released & ~hold
        if done.any() and self.holding[done].any():
            why = "new plan in place" if settled else f"held {self.cfg.hold_timeout:g} s"
            events.append(f"relays {np.flatnonzero(done & self.holding).tolist()} released ({why})")
        return hold

    def _tracked_previous(self, task_xy: np.ndarray, targets: np.ndarray) -> np.ndarray | None:
        """Hysteresis: the last targets carried along `(K, 2)` when `targets` jump and they stay
        nearly as good; None to take the new plan."""
        old = self._targets
        if (not np.isfinite(self.cfg.keep_ratio) or len(old) != len(targets) or len(targets) == 0
                or len(old) > int(self.available.sum())):
            return None
        if algebraic_connectivity(np.vstack([task_xy, old]), self._channel) <= CONNECTED_TOL:
            return None  # the old configuration broke: no gradient can mend it
        tracked = optimize(task_xy, old, self._channel, ExpertConfig(max_iters=self.cfg.track_iters),
                           "gradient").relay_xy
        d = travel_cost(tracked, targets)  # (K, K)
        match = assign_relays(tracked, np.ones(len(tracked), bool), targets)  # tracked index per new target
        if d[match, np.arange(len(targets))].max() <= self.cfg.settle_tol:
            return None  # smooth: follow the planner
        lam_new = algebraic_connectivity(np.vstack([task_xy, targets]), self._channel)
        lam_old = algebraic_connectivity(np.vstack([task_xy, tracked]), self._channel)
        return tracked if lam_old > CONNECTED_TOL and lam_old >= self.cfg.keep_ratio * lam_new else None

    def _finish(self, plan: PlanLike, targets: np.ndarray, target_relay: np.ndarray, ms: float,
                events: list[str], t: float = 0.0, relay_xy: np.ndarray | None = None,
                kept: bool = False) -> TickResult:
        """Update active set and waypoints (holding relays keep their last goal); log changes."""
        hold = self._hold(t, relay_xy, targets, target_relay, events)
        self.active[:] = hold
        self.active[target_relay] = True
        self.holding = hold
        self.goal_xy[target_relay] = targets
        self._targets = targets.copy()
        needed = int(getattr(plan, "relays_needed", len(targets)))
        short = max(0, needed - int(self.available.sum()))
        if short != self._short:
            events.append(f"planner needs {needed} relays, {int(self.available.sum())} available"
                          if short else f"plan fits the {int(self.available.sum())} available relays again")
            self._short = short
        return TickResult(target_xy=targets, target_relay=target_relay, relay_active=self.active.copy(),
                          relay_holding=self.holding.copy(),
                          relays_needed=needed, planner_ms=ms, kept_previous=kept,
                          input_image=getattr(plan, "input_image", None),
                          output_image=getattr(plan, "output_image", None), events=events)

    def start(self, task_xy: np.ndarray, park_xy: np.ndarray) -> tuple[TickResult, np.ndarray]:
        """Tick 0: plan for the initial task team and say where to teleport every relay.

        Relays 0..K-1 start on the K planned positions; the others start parked at
        `park_xy` `(M, 2)`. Returns the tick and the start positions `(M, 2)`.
        """
        plan, targets, ms = self._plan(check_positions(task_xy, "task_xy"))
        avail = np.flatnonzero(self.available)
        target_relay = avail[: len(targets)]
        start = np.asarray(park_xy, dtype=float).reshape(self.n_relay, 2).copy()
        start[target_relay] = targets
        return self._finish(plan, targets, target_relay, ms, []), start

    def tick(self, t: float, task_xy: np.ndarray, relay_xy: np.ndarray) -> TickResult:
        """A planning tick at time t (s) from measured task `(N, 2)` and relay `(M, 2)` positions."""
        task_xy = check_positions(task_xy, "task_xy")
        plan, targets, ms = self._plan(task_xy)
        relay_xy = check_positions(relay_xy, "relay_xy")
        tracked = self._tracked_previous(task_xy, targets)
        kept = tracked is not None
        if kept:
            targets = tracked
        target_relay = assign_relays(relay_xy, self.available, targets, self._jump_cost(relay_xy, targets))
        return self._finish(plan, targets, target_relay, ms, [], t, relay_xy, kept)

    def _jump_cost(self, relay_xy: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Extra assignment cost `(M, K)`: serving relays pay `jump_penalty` for far targets."""
        far = travel_cost(relay_xy, targets) > self.cfg.settle_tol  # (M, K)
        return np.where(self.active[:, None] & far, self.cfg.jump_penalty, 0.0)
