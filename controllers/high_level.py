"""High-level relay controller: planner → targets → assignment → relay waypoints.

The online wrapper of the paper's §V-D (Mox, Kumar & Ribeiro, RA-L 2022): every planning
tick (0.5 s of simulated time, 2 Hz) the measured task positions go to the planner (ConvAE
or expert), the planned relay positions are assigned to the relays that still work
(Hungarian, `controllers.assignment`), and each assigned relay gets its target as the
waypoint for the low-level drive controller. Relays left over wait: those never used at
their spots from `start` (`park_xy`), released ones where they stand. `keep_clear` moves
every point where a relay will stop, targets and waiting spots, to where it blocks nobody
(the patrol's: off the streets, `sim.world.routes.off_street`).

Failures: a failed relay is never planned for again; the next tick plans with the relays
that remain. The plan is capped at the available relay count (`max_relays`); when the
planner wanted more (`Plan.relays_needed`) the tick records it.

Make-before-break: plans jump (the minimum spanning tree of a patrolling team changes
edges as the robots move; the CNN flips between nearby configurations), and a relay that
drives off to a far post takes its links with it. A serving relay the new plan leaves out
therefore *holds* its post, still active, until the new network is up: until the task
robots and the assigned relays, where they measurably are, reach `release_ratio` of the
plan's own λ2 (or `hold_timeout` passes). Measured on the Fig. 8 patrol with the shipped,
refined ConvAE (180 s): 87.3% of planning ticks connected without holding, 98.6% with it.
(Sending spare relays rather than serving ones to far posts, by an assignment penalty, made
it worse.) Then the relay waits near where it stands, off the street it may stand on
(`keep_clear`): task robots on seeded loops ran into relays parked on avenues (a 3-robot
patrol, seed 13: robots in contact at 729 of 1,801 pose samples), and into relays serving
posts the planner put on a street (over 600 s, 4 of 17 benchmark patrols had contacts at
64-359 pose samples). Sending released relays back to the waiting spots by the district's
centre instead kept them off the streets too, but left 12 of 17 benchmark patrols
connected at every tick instead of 14 (`benchmarks/bench_patrol_margin.py`): a spare near
the last action is more often near the next.

Tried and dropped (measured on the same patrol, refined ConvAE): deferring plan jumps until
a second plan confirmed them (98.3% vs 98.6% without, i.e. no gain: the CNN's flips between
mirror-image configurations last several ticks), and tracking the previous targets by λ2
ascent over jumps (100%, but the relays then followed our own optimizer rather than the
planner at ~80% of ticks).

Hysteresis (`keep_ratio`): the previous tick's targets are kept while, at the task robots'
current positions, they still carry 95% of the new plan's λ2; a new plan is taken only when
it is clearly better or the old one degrades. With the 3-stage ConvAE shipped 2026-12-13
the plans flip between near-mirror configurations often enough that the Hungarian
assignment kept sending relays across the map: 91.7% of 1,201 ticks connected over 600 s
without hysteresis, 98.75% at 0.9, 100% (min λ2 0.026) at 0.95 (`benchmarks/bench_patrol.py`).

Pipelined planning (`pipelined`, the patrol's default): the planner runs in a background
thread, and each tick acts on the plan started at the tick before (from the task positions
0.5 s ago) while it starts the next one, so the CNN's inference overlaps the physics on the
second core, as a robot runs its planner beside its motion. A tick waits for its plan, so a
run is as deterministic as one planning in line; a relay that fails while a plan is in
flight is capped out of it.

Planning margin (`plan_margin_db`): the planner is asked for a radio this many dB weaker
than the robots have (power only rescales distance, so this is a range margin, ~17 % at
2 dB): relays are requested, and kept, while links still have slack, so that a relay in
transit or a task robot pulling away does not break the network before the next plan is in
place. The real network is then connected a fortiori (every link rate grows with the power,
and λ2 with the rates). Measured on 17 patrols of 180 s (16 seeded street loops with 3-8 task robots,
and Fig. 8; refined ConvAE; `benchmarks/bench_patrol_margin.py`): at 0 dB 6 of them stayed
connected at every planning tick (the worst 81.2 %, Fig. 8 95.0 %), at 1.5 dB 11, at 2 dB 13
(the others 99.4 %, 98.6 %, 99.7 %, 97.2 %; Fig. 8 100 %), at 2.5 dB 14, but the Fig. 8 ring
drops to 86.1 %. The 2 dB margin costs 0.3-0.9 relays per tick on the seeded loops, none on
Fig. 8 (4.0 either way). It is spent only while it leaves a spare relay: at the start and
after each failure, if the first plan then made with it needs every working relay, plans
are made at the robots' own power from then on. Fig. 8 with one relay failing (at 15, 30,
... 165 s; relay 0 or 2; 22 runs of 180 s): 94.4 % of ticks connected on average, against
92.1 % planned without the margin throughout and 55.7-79.5 % (4 runs) with it kept on.

Targets are clipped into the drivable box (the district inside the buildings, from the
world), so that a relay driving straight to a target never meets a building.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from controllers.assignment import assign_relays
from sim.radio import CONNECTED_TOL, POWER_RANGE_DBM, ChannelModel, algebraic_connectivity, check_positions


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
    release_ratio: float = 0.5  # holding relays are released once the measured new network has this x the plan's λ2
    hold_timeout: float = 60.0  # s; a released relay holds its post at most this long
    # Hysteresis: keep the previous tick's targets while, at the task robots' current positions,
    # they still give this fraction of the new plan's λ2 (0 disables it; see the module docstring).
    keep_ratio: float = 0.95
    # Plan in a background thread, one tick behind: a tick acts on the plan started at the tick
    # before (from the task positions 0.5 s ago) and starts the next one, so the planner's work
    # overlaps the physics instead of stalling it. Deterministic: a tick waits for its plan.
    # (A worker process instead of a thread: 16.1-17.9x vs 20.1x over 300 s in an early try;
    # rebuilt 2026-12-15 with the planner loaded once in the worker, 62.1x / 58.0x vs 57.4x /
    # 55.2x alternated: within the runs' spread, for a second interpreter and a torch import
    # at every start. Not adopted.)
    pipelined: bool = False
    # Points where relays will stop `(K, 2)` -> where they block nobody `(K, 2)`, applied to the
    # targets (after the box) and to where a released relay waits (the world's
    # `sim.world.routes.off_street` in the patrol); None: as planned / where it stands.
    keep_clear: Callable[[np.ndarray], np.ndarray] | None = None
    # Plan for a radio this many dB weaker than the robots' (see the module docstring); the
    # planning power never goes below sim.radio.POWER_RANGE_DBM[0], and a plan that needs more
    # relays than there are is made again without the margin.
    plan_margin_db: float = 2.0

    @property
    def margin_power_dbm(self) -> float:
        """The power plans are made for while the margin is on."""
        return max(self.power_dbm - self.plan_margin_db, POWER_RANGE_DBM[0])


@dataclass(frozen=True)
class TickResult:
    """One planning tick's decision (the patrol loop turns it into a PlanFrame)."""

    target_xy: np.ndarray  # (K, 2) m, after capping and clipping
    target_relay: np.ndarray  # (K,) relay index assigned to each target
    relay_active: np.ndarray  # (M,) bool, assigned this tick or holding its post
    relay_holding: np.ndarray  # (M,) bool, released by the plan but holding until it is in place
    relays_needed: int  # planner's count before capping
    planner_ms: float
    input_image: np.ndarray | None = None
    output_image: np.ndarray | None = None
    events: list[str] = field(default_factory=list)


def _timed_plan(planner: Planner, task_xy: np.ndarray, power_dbm: float, own_dbm: float, n_avail: int
                ) -> tuple[PlanLike, float, bool]:
    """(plan capped at `n_avail` relays, the planner's wall time in ms, whether it leaves a spare).

    Planned at `power_dbm` (with the margin); if that plan needs more relays than there are,
    planned again at the robots' own power `own_dbm`, where fewer may do.
    """
    t0 = time.perf_counter()
    plan = planner.plan_detailed(task_xy, power_dbm=power_dbm, max_relays=n_avail)
    need = getattr(plan, "relays_needed", 0)
    if need > n_avail and power_dbm != own_dbm:
        plan = planner.plan_detailed(task_xy, power_dbm=own_dbm, max_relays=n_avail)
    return plan, 1e3 * (time.perf_counter() - t0), need < n_avail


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
        self.goal_xy = np.zeros((n_relay, 2))  # (M, 2) waypoint per relay (meaningful where not failed)
        self._short = 0  # shortfall last reported, to log changes only
        self._prev: tuple[np.ndarray, np.ndarray] | None = None  # last (targets (K, 2), target_relay (K,))
        self._channel = ChannelModel(cfg.power_dbm)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="planner") if cfg.pipelined else None
        self._next: Future | None = None  # the plan in flight (pipelined)
        self.margin_on = cfg.plan_margin_db > 0  # planning with the margin (see _check_margin)
        self._check_pending = True  # decide on the margin from the next plan started (start, failures)
        self._check_next = False  # the plan in flight decides it
        self._events: list[str] = []  # for the next TickResult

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
        failure, from the first plan made then): a margin that takes the last spare leaves
        nothing to cover transitions (see the module docstring)."""
        if self.margin_on and not spare:
            self.margin_on = False
            self._events.append(f"planning margin off: with it the plan needs all {int(self.available.sum())} "
                                f"working relays")

    def _plan_ahead(self, task_xy: np.ndarray) -> None:
        """Start planning for `task_xy` `(N, 2)` in the background; the next tick uses it."""
        self._check_next, self._check_pending = self._check_pending, False
        self._next = self._pool.submit(_timed_plan, self.planner, np.array(task_xy, dtype=float),
                                       self.planning_power_dbm, self.cfg.power_dbm, int(self.available.sum()))

    def _planned(self, task_xy: np.ndarray) -> tuple[PlanLike, np.ndarray, float]:
        """This tick's (plan, targets, ms): computed now, or (pipelined) the one started last tick,
        capped at the relays available now (one may have failed since)."""
        if self._pool is None:
            return self._plan(task_xy)
        plan, ms, spare = self._next.result()
        if self._check_next:
            self._check_margin(spare)
        self._plan_ahead(task_xy)
        return plan, self._targets(plan, int(self.available.sum())), ms

    def _plan(self, task_xy: np.ndarray) -> tuple[PlanLike, np.ndarray, float]:
        """Call the planner capped at the available count; return plan, targets (K, 2), ms."""
        n_avail = int(self.available.sum())
        check, self._check_pending = self._check_pending, False
        plan, ms, spare = _timed_plan(self.planner, task_xy, self.planning_power_dbm, self.cfg.power_dbm, n_avail)
        if check:
            self._check_margin(spare)
        return plan, self._targets(plan, n_avail), ms

    def _targets(self, plan: PlanLike, n_avail: int) -> np.ndarray:
        """The plan's relay positions `(K, 2)`, at most `n_avail`, clipped into the target box and
        moved clear (`keep_clear`)."""
        targets = check_positions(plan.relay_xy, "planner relay_xy")[:n_avail]  # cap, in case
        if self.cfg.target_box is not None:
            x0, x1, y0, y1 = self.cfg.target_box
            targets = np.stack([np.clip(targets[:, 0], x0, x1), np.clip(targets[:, 1], y0, y1)], axis=1)
        if self.cfg.keep_clear is not None and len(targets):
            targets = self.cfg.keep_clear(targets)
        return targets

    def _new_network_up(self, task_xy: np.ndarray, relay_xy: np.ndarray, targets: np.ndarray,
                        target_relay: np.ndarray) -> bool:
        """True when task robots + assigned relays, as measured, carry release_ratio of the plan's λ2."""
        if len(task_xy) + len(targets) < 2:
            return True
        lam_plan = algebraic_connectivity(np.vstack([task_xy, targets]), self._channel)
        lam_now = algebraic_connectivity(np.vstack([task_xy, relay_xy[target_relay]]), self._channel)
        return lam_now > CONNECTED_TOL and lam_now >= self.cfg.release_ratio * lam_plan

    def _hold(self, t: float, task_xy: np.ndarray | None, relay_xy: np.ndarray | None, targets: np.ndarray,
              target_relay: np.ndarray, events: list[str]) -> np.ndarray:
        """Relays `(M,)` bool that keep their old post this tick (make-before-break)."""
        assigned = np.zeros(self.n_relay, dtype=bool)
        assigned[target_relay] = True
        released = self.active & ~assigned & ~self.failed
        fresh = released & ~self.holding
        self._hold_since[fresh] = t
        if relay_xy is None or task_xy is None or not released.any():
            return np.zeros(self.n_relay, dtype=bool)
        settled = self._new_network_up(task_xy, relay_xy, targets, target_relay)
        hold = released & (not settled) & (t - self._hold_since < self.cfg.hold_timeout)  # (M,) bool
        if fresh.any() and hold[fresh].any():
            events.append(f"relays {np.flatnonzero(fresh & hold).tolist()} hold their posts until the new plan is in place")
        done = released & ~hold
        if done.any() and self.holding[done].any():
            why = "new plan in place" if settled else f"held {self.cfg.hold_timeout:g} s"
            events.append(f"relays {np.flatnonzero(done & self.holding).tolist()} released ({why})")
        return hold

    def _finish(self, plan: PlanLike, targets: np.ndarray, target_relay: np.ndarray, ms: float,
                events: list[str], t: float = 0.0, task_xy: np.ndarray | None = None,
                relay_xy: np.ndarray | None = None) -> TickResult:
        """Update active set and waypoints (holding relays keep their last goal); log changes."""
        hold = self._hold(t, task_xy, relay_xy, targets, target_relay, events)
        was_active = self.active.copy()
        self.active[:] = hold
        self.active[target_relay] = True
        self.holding = hold
        self.goal_xy[target_relay] = targets
        if relay_xy is not None:
            released = was_active & ~self.active & ~self.failed  # (M,) done serving this tick: wait
            if released.any():
                here = relay_xy[released]
                self.goal_xy[released] = here if self.cfg.keep_clear is None else self.cfg.keep_clear(here)
        self._prev = (np.array(targets, dtype=float).reshape(-1, 2), np.array(target_relay))
        events += self._events
        self._events = []
        needed = int(getattr(plan, "relays_needed", len(targets)))
        short = max(0, needed - int(self.available.sum()))
        if short != self._short:
            events.append(f"planner needs {needed} relays, {int(self.available.sum())} available"
                          if short else f"plan fits the {int(self.available.sum())} available relays again")
            self._short = short
        return TickResult(target_xy=targets, target_relay=target_relay, relay_active=self.active.copy(),
                          relay_holding=self.holding.copy(),
                          relays_needed=needed, planner_ms=ms,
                          input_image=getattr(plan, "input_image", None),
                          output_image=getattr(plan, "output_image", None), events=events)

    def start(self, task_xy: np.ndarray, park_xy: np.ndarray) -> tuple[TickResult, np.ndarray]:
        """Tick 0: plan for the initial task team and say where to teleport every relay.

        Relays 0..K-1 start on the K planned positions; the others start parked at
        `park_xy` `(M, 2)` and wait there. Returns the tick and the start positions `(M, 2)`.
        """
        plan, targets, ms = self._plan(check_positions(task_xy, "task_xy"))
        avail = np.flatnonzero(self.available)
        target_relay = avail[: len(targets)]
        start = check_positions(np.asarray(park_xy, dtype=float).reshape(self.n_relay, 2), "park_xy").copy()
        self.goal_xy[:] = start
        start[target_relay] = targets
        if self._pool is not None:
            self._plan_ahead(task_xy)
        return self._finish(plan, targets, target_relay, ms, []), start

    def tick(self, t: float, task_xy: np.ndarray, relay_xy: np.ndarray) -> TickResult:
        """A planning tick at time t (s) from measured task `(N, 2)` and relay `(M, 2)` positions."""
        task_xy = check_positions(task_xy, "task_xy")
        plan, targets, ms = self._planned(task_xy)
        relay_xy = check_positions(relay_xy, "relay_xy")
        kept = self._keep_previous(task_xy, targets)
        if kept is not None:
            targets, target_relay = kept
        else:
            target_relay = assign_relays(relay_xy, self.available, targets)
        return self._finish(plan, targets, target_relay, ms, [], t, task_xy, relay_xy)

    def _keep_previous(self, task_xy: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The previous (targets, target_relay) if they are still nearly as good as the new plan, else None."""
        if self._prev is None or self.cfg.keep_ratio <= 0:
            return None
        prev_xy, prev_relay = self._prev
        if self.failed[prev_relay].any() or len(task_xy) + len(prev_xy) < 2 or len(task_xy) + len(targets) < 2:
            return None
        lam_old = algebraic_connectivity(np.vstack([task_xy, prev_xy]), self._channel)
        lam_new = algebraic_connectivity(np.vstack([task_xy, targets]), self._channel)
        if lam_old > CONNECTED_TOL and lam_old >= self.cfg.keep_ratio * lam_new:
            return prev_xy, prev_relay
        return None
