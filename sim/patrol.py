"""`python -m sim.patrol`: the dynamic patrol of Mox, Kumar & Ribeiro (RA-L 2022, §V-D, Fig. 8).

N task robots patrol city streets in MuJoCo; every 0.5 s of simulated time a planner
(ConvAE or expert) places relays to keep the team connected, the high-level controller
assigns relay robots to the planned positions, and differential-drive controllers steer
every robot. λ2, links and poses go to a rerun recording (.rrd) and an MCAP file.

Three rates, as in mujoco_playground: physics every `sim_dt`, drive control every
`ctrl_dt`, planning every `plan_dt`; poses are recorded every `record_dt`.
Data flows one way: world (measured state) → planner → controllers → world (wheel
commands); recorders only watch.

Between plans the motion layer (`controllers.motion`) corrects the relays' velocities and
the task robots' speeds on their routes at every control step, and a braking guard checks
the wheel commands, so that the actual team stays connected while it moves (task robots
that wait run behind their timetable, `sim.world.routes.RouteProgress`); λ2 of the team is
measured at every control step and recorded (`/team/poses`).

Exit status: 0 success; 1 `--assert-connected` saw λ2 <= 5e-4 at a control step where the
working relays could connect the team; 2 bad input (one line on stderr).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import json
import os
import math
import signal
import sys
import threading
import time
import warnings
from dataclasses import asdict, dataclass, field, fields, replace
from functools import cached_property
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from controllers.avoidance import AvoidConfig, avoid, heading_into
from controllers.drive import DriveCommand, DriveConfig, brake, cap_speed, track, track_velocity, unicycle_to_wheels
from controllers.expert import DisconnectedPlanWarning
from controllers.high_level import HighLevelConfig, HighLevelController, Planner, TickResult
from controllers.motion import (MotionConfig, clearance_velocity, filter_velocities, guard_commands,
                                nominal_velocity, slide_velocity, slides_on)
from controllers.precompile import precompile_with_notice
from controllers.robust import removal_lambda2
from controllers.traffic import crossing_scale, headway_scale, passing_offset, relay_gap_scale
from controllers.transition import in_step_velocity
from controllers.planner import PRECISIONS, RUNTIMES  # torch loads only with the ConvAE (make_planner)
from sim.frames import PlanFrame, PoseFrame
from sim.provenance import describe, environment
from sim.recorders import Recorders, open_recorders
from sim.plan_worker import PlanWorker
from sim.recorders.background import BackgroundRecorders
from sim.radio import CONNECTED_TOL, ChannelModel, adjacency, algebraic_connectivity, check_power, laplacian, mst_relays, spread_on_mst
from sim.world.routes import PATROL_SPEED, RouteProgress, RouteSet, due_positions, off_street, routes_for
from sim.world.scene import CITY_XML, DRIVABLE_BOX, ROBOT_XML, SceneConfig, World, build_world
from sim.version import VERSION, add_version_flag
from sim.workers import interrupt_in, sigterm_as_interrupt


MAX_EVENT_LINES = 12
"""Events printed in the summary (all of them are in the recordings)."""


class InputError(Exception):
    """Bad command-line input: reported as one line on stderr, exit status 2."""


@dataclass(frozen=True)
class PatrolConfig:
    """Everything a patrol run depends on (defaults: the paper's Fig. 8 scenario)."""

    n_task: int = 5
    n_relay: int = 5
    power_dbm: float = 21.0  # d_c ≈ 203 m
    duration: float = 180.0  # s of simulated time
    seed: int | None = None  # None: the Fig. 8 ring-road patrol; K: seeded street loops
    planner: str = "convae"  # "convae" | "expert"
    raw: bool = False  # ConvAE without the refinement step
    refine_iters: int = 30  # L-BFGS iterations of the ConvAE's refinement per tick (ConvAEPlanner.refine_iters)
    refine_ascent: str = "repair"  # ConvAEPlanner.ascent: "repair" (climb λ2 only after adding relays) | "always"
    pipelined: bool = True  # act on the plan started one tick before (HighLevelConfig.pipelined)
    plan_thread: bool = False  # ...computed in a background thread (HighLevelConfig.plan_thread)
    plan_margin_db: float = 2.0  # dB; plan for a weaker radio while that leaves a spare (HighLevelConfig)
    plan_lead_s: float = 3.0  # s; plan for where the task robots will be this much later (their routes)
    # spares reinforce the measured team's weakest links once the task robots have waited this long
    # in a row while a relay the team cannot lose is stuck on its way (HighLevelConfig.reinforce)
    reinforce: bool = HighLevelConfig.reinforce
    # while the working relays allow, targets that survive the loss of any one relay (HighLevelConfig.robust)
    robust: bool = HighLevelConfig.robust
    # while the team is broken, relays close the gap by the shortest moves (HighLevelConfig.repair)
    repair: bool = HighLevelConfig.repair
    reinforce_after_s: float = HighLevelConfig.reinforce_after_s
    motion: MotionConfig = MotionConfig()  # the connectivity filter between plan and wheels
    weights: Path | None = None  # ConvAE weights; None: by precision (patrol_weights)
    out_dir: Path = Path("recordings")
    name: str | None = None  # recording base name; default from the settings
    overwrite: bool = False  # replace existing recordings of the same name
    live_url: str | None = None  # also stream the rerun recording to this viewer / proxy URL
    # write the recordings in a child process (sim.recorders.background): the loop only hands frames over
    record_process: bool = True
    # compute the pipelined plans in a child process with its own planner (sim.plan_worker; the same
    # runs) where this process may use two CPUs or more; plan_thread is then unused
    plan_process: bool = True
    summary_json: Path | None = None  # `main` also writes the summary here (summary_record)
    assert_connected: bool = False
    failures: tuple[tuple[int, float], ...] = ()  # (relay id, time s)
    sim_dt: float = 0.01  # s, physics timestep
    ctrl_dt: float = 0.1  # s, drive control period (10 Hz; tests/test_drive.py checks the law at this rate)
    plan_dt: float = 0.5  # s, planning period (2 Hz, paper §V-D)
    record_dt: float = 0.1  # s, pose recording period
    task_speed: float = PATROL_SPEED  # m/s along the route
    lookahead: float = 5.0  # m, carrot distance ahead of a task robot's due point
    drive: DriveConfig = DriveConfig()  # one robot model, so one set of limits for both teams
    progress: bool = True  # tqdm bar on stderr
    torch_threads: int = 1  # CNN inference threads; see make_planner
    precision: str = "auto"  # ConvAE inference: "auto" (bf16 where the CPU has bf16 units), "fp32" or "bf16"
    # what runs the fp32 net: "auto" (ONNX Runtime where the weights have an ONNX twin), "torch" or "onnx"
    runtime: str = "auto"
    city_xml: Path = CITY_XML
    robot_xml: Path = ROBOT_XML

    @cached_property
    def channel(self) -> ChannelModel:
        """The robots' radio at `power_dbm` (validated here): the one channel the whole run uses."""
        return ChannelModel(self.power_dbm)

    def run_name(self) -> str:
        """Recording base name carrying every setting that changes the run, e.g.
        `patrol-5task-5relay-21dBm-convae-180s`; settings off their defaults that the name does not
        spell out add a short digest of them (`-x1a2b3c`)."""
        if self.name:
            return self.name
        planner = self.planner + ("-raw" if self.raw and self.planner == "convae" else "")
        seed = "" if self.seed is None else f"-seed{self.seed}"
        fails = "".join(f"-fail{r}at{t:g}s" for r, t in self.failures)
        other = self.other_settings()
        digest = f"-x{hashlib.sha1(repr(sorted(other.items())).encode()).hexdigest()[:6]}" if other else ""
        return (f"patrol-{self.n_task}task-{self.n_relay}relay-{self.power_dbm:g}dBm-{planner}-{self.duration:g}s"
                f"{seed}{fails}{digest}")

    def other_settings(self) -> dict[str, str]:
        """Settings off their defaults that `run_name` does not spell out (field -> repr)."""
        default = PatrolConfig()
        return {f.name: repr(getattr(self, f.name)) for f in fields(self)
                if f.name not in _NAMED_OR_INERT and getattr(self, f.name) != getattr(default, f.name)}


# in the name already, or not changing what the run does
_NAMED_OR_INERT = frozenset({"n_task", "n_relay", "power_dbm", "duration", "seed", "planner", "raw", "failures",
                             "out_dir", "name", "overwrite", "assert_connected", "progress", "torch_threads",
                             "live_url", "summary_json", "record_process",
                             "plan_process", "plan_thread"})
LIVE_URL = "rerun+http://127.0.0.1:9876/proxy"  # where a rerun viewer listens by default


@dataclass
class Timing:
    """Wall-clock seconds spent per stage of the loop."""

    physics: float = 0.0  # mj_step
    control: float = 0.0  # routes + drive controllers + reading state
    planning: float = 0.0  # planner + assignment + λ2 and links (with --plan-thread: only the wait for the plan)
    planner_compute: float = 0.0  # the planner's own time, wherever it ran (with --plan-thread: a background thread)
    recording: float = 0.0  # recorder calls (with the recorder process: handing the frames over)
    setup: float = 0.0  # building the world, loading the planner, opening recorders
    # CPU seconds during the loop: this process's (every thread), and each helper process's
    # ("planner", "recorder"; Linux only). Why: where cores are fewer than processes, the loop's
    # wall time is bounded by their sum over the cores, not by this process's stages alone.
    loop_cpu: float = 0.0
    helper_cpu: dict[str, float] = field(default_factory=dict)

    @property
    def loop(self) -> float:
        """Seconds in the simulation loop (excludes setup)."""
        return self.physics + self.control + self.planning + self.recording


@dataclass
class PatrolResult:
    """Summary of a run (what `main` prints and tests check)."""

    config: PatrolConfig
    times: np.ndarray  # (T,) planning tick times, s
    lambda2: np.ndarray  # (T,) measured λ2 at each tick
    ctrl_times: np.ndarray  # (C,) control step times, s
    ctrl_lambda2: np.ndarray  # (C,) λ2 of task + working relays at every control step
    ctrl_feasible: np.ndarray  # (C,) bool: the working relays could connect the task team (`can_connect`)
    relay_distance: float  # m driven by all relays together
    relays_in_use: np.ndarray  # (T,) K
    relays_needed: np.ndarray  # (T,) the planner's count before capping
    relays_available: np.ndarray  # (T,) working relays at each tick
    task_xy: np.ndarray  # (S, N, 2) at every record tick
    relay_xy: np.ndarray  # (S, M, 2)
    timing: Timing
    wall: float  # s of wall clock in the loop
    paths: dict[str, Path] = field(default_factory=dict)
    events: list[tuple[float, str]] = field(default_factory=list)
    warnings: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    min_upright: float = 1.0
    robot_contacts: int = 0  # record ticks with a robot-robot contact
    max_lateral: float = 0.0  # m/s^2, largest measured |v ω| of any robot at the record ticks
    building_contacts: int = 0  # record ticks with a robot-building contact
    max_task_lag: float = 0.0  # s, the most any task robot ran behind its timetable (it yields to its relays)
    staged_ticks: int = 0  # planning ticks whose waypoints were a certified staging configuration
    reinforced_ticks: int = 0  # planning ticks whose spares reinforced the weakest links of the team as it stood
    repaired_ticks: int = 0  # planning ticks whose relays closed a broken team's gap by the shortest moves
    robust_ticks: int = 0  # planning ticks whose targets survive the loss of any one relay (1-robust plans)
    # (T,) relays the plan itself used at each tick, without the relays 1-robust targets add (empty: relays_in_use)
    relays_planned: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    tick_robust: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (T,) targets 1-robust
    # (T,) at each planning tick with the team connected, the working relays whose loss would have left the
    # team as it stood connected (`loss_safe`), of how many worked; and whether the plan left a spare
    tick_safe: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    tick_working: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    tick_spare: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    final_task_lag: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) s behind at the end
    interrupted: str = ""  # "SIGINT" / "SIGTERM" when a signal ended the run early (the files are complete)

    @property
    def loss_safe_share(self) -> float:
        """Of the working relays at planning ticks with a spare and the team connected, the share
        whose loss would have left the team as it stood connected: the chance that one relay
        failing at a random such moment is no break (nan without such ticks). Steadier than
        scripted failures, whose outcome hangs on which relay fails when."""
        w = int(self.tick_working[self.tick_spare].sum()) if len(self.tick_spare) else 0
        return float(self.tick_safe[self.tick_spare].sum()) / w if w else float("nan")

    @property
    def sim_time(self) -> float:
        """Simulated seconds the run covered (less than the duration when interrupted)."""
        return float(self.ctrl_times[-1]) if len(self.ctrl_times) else 0.0

    @property
    def connected_share(self) -> float:
        """Fraction of planning ticks with λ2 > 5e-4."""
        return float(np.mean(self.lambda2 > CONNECTED_TOL)) if len(self.lambda2) else 1.0

    @property
    def always_connected(self) -> bool:
        """True when every feasible control step was connected."""
        return not len(self.breaks)

    @property
    def counted(self) -> np.ndarray:
        """(C,) bool: the control steps connectivity is judged on: feasible, and not `excused`."""
        return self.ctrl_feasible & ~self.excused

    @property
    def excused(self) -> np.ndarray:
        """(C,) bool: control steps inside the break a relay failure caused where it left no spare
        (`failure_breaks`: the plan used every working relay, so none stood by to take the failed
        one's place). Why: no motion holds such a moment, it can only end it sooner; the break's
        length is reported per failure instead."""
        mask = np.zeros(len(self.ctrl_times), dtype=bool)
        for fb in self.failure_breaks:
            if not fb.spare_left and fb.break_s > 0:
                mask |= (self.ctrl_times >= fb.t - 1e-9) & (self.ctrl_times < fb.t + fb.break_s - 1e-9)
        return mask

    @property
    def breaks(self) -> np.ndarray:
        """Times (s) of counted control steps (feasible, not `excused`) with λ2 <= 5e-4, `(B,)`."""
        return self.ctrl_times[self.counted & (self.ctrl_lambda2 <= CONNECTED_TOL)]

    @property
    def feasible_connected_share(self) -> float:
        """Fraction of counted control steps (feasible, not `excused`) with λ2 > 5e-4 (1.0 if none)."""
        ok = self.counted
        return float(np.mean(self.ctrl_lambda2[ok] > CONNECTED_TOL)) if ok.any() else 1.0

    @property
    def excused_share(self) -> float:
        """Fraction of control steps that are `excused` (a break after a failure that left no spare)."""
        return float(np.mean(self.excused)) if len(self.ctrl_times) else 0.0

    @property
    def failure_breaks(self) -> list[FailureBreak]:
        """What each relay failure did to the team, in the order of `config.failures`."""
        return [failure_break(self, relay, t) for relay, t in self.config.failures if t <= self.sim_time]

    @property
    def infeasible_share(self) -> float:
        """Fraction of control steps at which the working relays could not connect the team by any placement."""
        return float(np.mean(~self.ctrl_feasible)) if len(self.ctrl_feasible) else 0.0

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second of the loop."""
        return (self.sim_time if self.interrupted else self.config.duration) / max(self.wall, 1e-9)


@dataclass(frozen=True)
class FailureBreak:
    """The break a relay failure caused: how long the team stayed disconnected after it."""

    relay: int
    t: float  # s, when it failed
    break_s: float  # s from the failure until the team was connected again (0: it never broke)
    spare_left: bool  # as many relays worked after the failure as the plan before it used (`relays_planned`)
    recovered: bool  # connected again before the run ended
    # m from the failed relay to the nearest relay still working, at the failure (nan: none works or
    # no poses); over the relays' top speed, the least time any replacement takes to arrive
    nearest_m: float = math.nan


FAILURE_WINDOW_S = 1.0  # a break that starts this soon after a failure is the failure's


def failure_break(res: PatrolResult, relay: int, t: float) -> FailureBreak:
    """The break that relay `relay`'s failure at `t` s caused in run `res` (control-rate λ2)."""
    after = res.ctrl_times >= t - 1e-9
    times, lam = res.ctrl_times[after], res.ctrl_lambda2[after]  # (C',)
    broken = lam <= CONNECTED_TOL
    before = np.flatnonzero(res.times < t)
    # the plan's own relays before the failure: the relays robust targets add are spares put to use
    planned = res.relays_planned if len(res.relays_planned) == len(res.times) else res.relays_in_use
    in_use = int(planned[before[-1]]) if len(before) else 0
    working = res.config.n_relay - sum(1 for _, tf in res.config.failures if tf <= t)  # after it
    spare = working >= in_use
    near = _nearest_working(res, relay, t)
    start = np.flatnonzero(broken & (times <= t + FAILURE_WINDOW_S))
    if not len(start):
        return FailureBreak(relay, t, 0.0, spare, True, near)
    ok = np.flatnonzero(~broken[start[0]:])
    if not len(ok):
        return FailureBreak(relay, t, float(times[-1] - t), spare, False, near)
    return FailureBreak(relay, t, float(times[start[0] + ok[0]] - t), spare, True, near)


def _nearest_working(res: PatrolResult, relay: int, t: float) -> float:
    """m from relay `relay` to the nearest relay working after its failure at `t` s, at the last
    pose sample before it (nan where no other relay works or no pose was recorded)."""
    if not len(res.relay_xy):
        return math.nan
    k = min(int(math.floor(t / res.config.record_dt + 1e-9)), len(res.relay_xy) - 1)
    xy = res.relay_xy[k]  # (M, 2)
    working = np.ones(len(xy), dtype=bool)  # (M,)
    working[[r for r, tf in res.config.failures if tf <= t + 1e-9] + [relay]] = False
    if not working.any():
        return math.nan
    return float(np.min(np.hypot(*(xy[working] - xy[relay]).T)))


# ---- planner and recorders ------------------------------------------------------------------

def patrol_weights(cfg: PatrolConfig) -> Path:
    """The ConvAE weights a patrol runs: `cfg.weights`; else the full model where the net runs in
    bf16 (a CPU with bf16 units, or `precision="bf16"`), and the distilled one
    (`controllers.planner.FAST_WEIGHTS`) where it runs in fp32: there the full model cannot plan
    at 2 Hz beside the physics (docs/DESIGN.md, "The distilled model")."""
    if cfg.weights is not None:
        return Path(cfg.weights)
    from controllers.planner import DEFAULT_WEIGHTS, FAST_WEIGHTS, runs_bf16

    return DEFAULT_WEIGHTS if runs_bf16(cfg.precision, cfg.runtime) else FAST_WEIGHTS


def make_planner(cfg: PatrolConfig) -> Planner:
    """The planner the config names; missing or corrupt ConvAE weights are InputError."""
    from controllers.planner import ConvAEPlanner, ExpertPlanner  # torch: import only when needed

    if cfg.planner == "expert":
        return ExpertPlanner()
    if cfg.planner == "convae":
        # One thread: the loop is sequential and one image is small work, and torch's default
        # thread pool collapses when another process holds a core (docs/DESIGN.md, "Performance notes").
        import torch

        torch.set_num_threads(max(1, cfg.torch_threads))
        try:
            return ConvAEPlanner.load(patrol_weights(cfg), refine=not cfg.raw, refine_iters=cfg.refine_iters,
                                     ascent=cfg.refine_ascent, precision=cfg.precision, runtime=cfg.runtime)
        except (FileNotFoundError, ValueError) as exc:
            raise InputError(str(exc).strip().splitlines()[0] if str(exc).strip() else "cannot load ConvAE weights") from None
    raise InputError(f"unknown planner {cfg.planner!r}; use convae or expert")


# ---- one patrol -----------------------------------------------------------------------------

def _ratio(a: float, b: float, what: str) -> int:
    """a / b as a positive integer, or InputError (the rates must nest exactly)."""
    k = round(a / b)
    if k < 1 or abs(k * b - a) > 1e-9 * max(a, 1.0):
        raise InputError(f"{what}: {a:g} s is not a whole multiple of {b:g} s")
    return int(k)


def team_links(xy: np.ndarray, channel: ChannelModel) -> tuple[float, np.ndarray, np.ndarray]:
    """λ2 of the team `(T, 2)`, its links `(E, 2)` (index pairs with rate > 0) and their rates `(E,)`.

    One adjacency A (Eq. 3) serves both: λ2 is the second smallest eigenvalue of
    L = diag(A 1) - A, the links are the nonzero upper triangle of A.
    """
    if len(xy) < 2:
        return 1.0, np.zeros((0, 2), dtype=int), np.zeros(0)
    a = adjacency(xy, channel)
    lam = float(np.linalg.eigvalsh(laplacian(a))[1])
    i, j = np.nonzero(np.triu(a, k=1) > 0.0)
    return lam, np.stack([i, j], axis=1).astype(int), a[i, j]


def can_connect(task_xy: np.ndarray, n_relay: int, channel: ChannelModel) -> bool:
    """Whether `n_relay` relays can connect the task team `(N, 2)`: spread over the edges of its
    minimum spanning tree (`sim.radio.spread_on_mst`, the longest hops shortened first), they make
    a team with λ2 above `CONNECTED_TOL`.

    Why λ2 and not only the count of hops shorter than d_c: hops just under d_c have rates near 0,
    and a chain of them stays at the tolerance (two robots closing to 3 d_c with two relays
    between them have no connected placement until every hop is well inside d_c). This MST
    placement is what the patrol calls feasible; a Steiner placement may need fewer relays.
    """
    task_xy = np.asarray(task_xy, dtype=float)
    if len(task_xy) < 2:
        return True
    if mst_relays(task_xy, channel.cutoff_distance) > n_relay:
        return False  # some MST edge keeps a hop of d_c or more: no link there
    return algebraic_connectivity(np.vstack([task_xy, spread_on_mst(task_xy, n_relay)]), channel) > CONNECTED_TOL


class _PatrolLoop:
    """State of one run between ticks: world, controllers, logs, timers.

    One method per rate: `plan_tick` (plan_dt), `record_tick` (record_dt), `control_step`
    (ctrl_dt, then ctrl_dt / sim_dt physics steps).
    """

    def __init__(self, cfg: PatrolConfig, world: World, hl: HighLevelController, progress: RouteProgress) -> None:
        self.cfg, self.world, self.hl, self.progress = cfg, world, hl, progress
        self.channel = cfg.channel
        self.per_ctrl = _ratio(cfg.ctrl_dt, cfg.sim_dt, "ctrl_dt")
        self.timing = Timing()
        self.ticks: list[float] = []
        self.lam: list[float] = []
        self.in_use: list[int] = []
        self.needed: list[int] = []
        self.planned: list[int] = []
        self.available: list[int] = []
        self.robust_at: list[bool] = []  # the targets were 1-robust, per planning tick
        # per planning tick: (task (N, 2), working relays (W, 2)) as measured if the team was connected,
        # else None, and whether the plan left a spare; counted after the loop (`loss_safe`)
        self.tick_team: list[tuple[np.ndarray, np.ndarray] | None] = []
        self.spare_at: list[bool] = []
        self.task_rec: list[np.ndarray] = []  # (N, 2) per record tick
        self.relay_rec: list[np.ndarray] = []  # (M, 2) per record tick
        self.events: list[tuple[float, str]] = []
        self.pending: list[str] = []  # events to attach to the next PlanFrame
        self.min_up = 1.0
        self.hits = [0, 0]  # record ticks with robot-robot / robot-building contact
        self.max_lat = 0.0  # m/s^2
        self.first: TickResult | None = None
        self.ctrl_t: list[float] = []
        self.ctrl_lam: list[float] = []
        self.ctrl_ok: list[bool] = []
        self.driven = 0.0  # m, all relays
        self._last_relay_xy: np.ndarray | None = None
        self.max_lag = 0.0  # s, the most any task robot fell behind its timetable
        self._tick_lag = 0.0  # s, the largest task lag at the last planning tick
        # this control step's (positions (R, 2), headings (R,), forward speeds (R,)), read once by
        # `measure` for every stage of the step (nothing moves between it and the physics); the
        # stages and the records share these arrays and never write into them. (Not flagged
        # read-only: numba compiles each kernel again for read-only arrays, a few seconds per run.)
        self.state: tuple[np.ndarray, np.ndarray, np.ndarray] = world.state()

    def start(self) -> None:
        """t = 0: task robots on their routes, first plan, relays teleported onto it."""
        n, m = self.cfg.n_task, self.cfg.n_relay
        xy0, yaw0 = due_positions(self.progress.routes, 0.0)
        self.world.set_poses(xy0, yaw0, robots=np.arange(n))
        # setup's time, not the loop's: the loop's clock (and its stages) start after it
        self.first, relay_start = self.hl.start(self.world.task_xy())
        self.world.set_poses(relay_start, np.zeros(m), robots=n + np.arange(m))

    def fail(self, t: float, relay: int, rec: Recorders | BackgroundRecorders) -> None:
        """A relay stops working now."""
        text = self.hl.fail(relay)
        self.events.append((t, text))
        self.pending.append(text)
        tr = time.perf_counter()
        rec.log_event(t, text)
        self.timing.recording += time.perf_counter() - tr

    def repair_now(self) -> None:
        """Right after a relay failure between planning ticks: close the gap it left at once, where it
        broke the team (`HighLevelController.repair_now`), from this step's measured state."""
        n = self.cfg.n_task
        tc = time.perf_counter()
        self.hl.repair_now(self.state[0][:n], self.state[0][n:], self.ctrl_lam[-1])
        self.timing.control += time.perf_counter() - tc

    def plan_tick(self, t: float, rec: Recorders | BackgroundRecorders) -> None:
        """Measure the team (λ2 and links over task + active relays), replan, log a PlanFrame."""
        n = self.cfg.n_task
        tp = time.perf_counter()
        task_xy, relay_xy = self.state[0][:n], self.state[0][n:]
        active = self.hl.available.copy()  # relays serving the network now (before replanning)
        mask = np.concatenate([np.ones(n, bool), active])  # (N + M,) task + active relays
        lam, links, rates = team_links(np.vstack([task_xy, relay_xy])[mask], self.channel)
        links = np.flatnonzero(mask)[links]  # (E, 2) indices into [task; all relays]
        lag = float(np.max(self.progress.lag(), initial=0.0))
        stalled = lag - self._tick_lag > 0.5 * self.cfg.plan_dt  # the task robots waited most of the last tick
        self._tick_lag = lag
        result = (self.first if self.first is not None
                  else self.hl.tick(t, task_xy, relay_xy, stalled=stalled, team_lambda2=lam))
        self.first = None
        self.timing.planner_compute += result.planner_ms / 1e3
        self.timing.planning += time.perf_counter() - tp
        self.events += [(t, e) for e in result.events]
        self.ticks.append(t)
        self.lam.append(lam)
        self.in_use.append(len(result.target_xy))
        self.needed.append(result.relays_needed)
        self.planned.append(result.relays_planned)
        self.robust_at.append(result.robust)
        self.tick_team.append((task_xy.copy(), relay_xy[active].copy()) if lam > CONNECTED_TOL else None)
        self.spare_at.append(int(active.sum()) > len(result.target_xy))
        self.available.append(int(self.hl.available.sum()))
        frame = PlanFrame(
            t=t, tick=len(self.ticks) - 1, power_dbm=self.cfg.power_dbm, task_xy=task_xy, relay_xy=relay_xy,
            relay_active=active, target_xy=result.target_xy, links=links, link_rate=rates, lambda2=lam,
            connected=bool(lam > CONNECTED_TOL), relays_in_use=len(result.target_xy),
            relays_needed=result.relays_needed, planner_ms=result.planner_ms, input_image=result.input_image,
            output_image=result.output_image, image_extent=result.image_extent, events=self.pending + result.events,
            target_relay=result.target_relay)
        self.pending = []
        tr = time.perf_counter()
        for e in result.events:
            rec.log_event(t, e)
        rec.log_plan(frame)
        self.timing.recording += time.perf_counter() - tr

    def measure(self, t: float) -> None:
        """Read every robot's state for this control step (`state`), then λ2 of task + working
        relays and whether they can connect at all."""
        tc = time.perf_counter()
        self.state = self.world.state()
        n, xy = self.cfg.n_task, self.state[0]
        working = self.hl.available
        team = np.vstack([xy[:n], xy[n:][working]])
        lam = algebraic_connectivity(team, self.channel) if len(team) > 1 else 1.0
        # a connected team is its own proof that the relays can connect it (the MST count, a Steiner
        # bound's stand-in, can call such a moment infeasible), and needs no spanning tree
        ok = bool(lam > CONNECTED_TOL) or can_connect(xy[:n], int(working.sum()), self.channel)
        # the task robots wait for their relays where they stand, and the plan is for them there, unless no
        # placement connects them and the relays' waypoints would not either: then they drive on (`_drive`)
        # and the plan leads them on their routes, so that the relays are in place when they come within reach
        self.progress.waiting = (lam <= CONNECTED_TOL and self.cfg.motion.enabled and self.cfg.motion.task_yield
                                 and (ok or self.hl.waypoints_connect(xy[:n])))
        self.ctrl_t.append(t)
        self.ctrl_lam.append(lam)
        self.ctrl_ok.append(ok)
        if self._last_relay_xy is not None:
            d = xy[n:] - self._last_relay_xy
            self.driven += float(np.sum(np.hypot(d[:, 0], d[:, 1])))
        self._last_relay_xy = xy[n:].copy()
        self.timing.control += time.perf_counter() - tc

    def record_tick(self, t: float, rec: Recorders | BackgroundRecorders) -> None:
        """Log every robot's pose; keep trajectories and safety counters for the summary."""
        n, w = self.cfg.n_task, self.world
        tc = time.perf_counter()
        xy, yaw, v = self.state
        self.min_up = min(self.min_up, float(w.uprightness().min()) if w.n_robots else 1.0)
        rr, rb = w.collisions()
        if w.n_robots:
            self.max_lat = max(self.max_lat, float(np.max(np.abs(v * w.yaw_rate()))))
        self.hits[0] += rr > 0
        self.hits[1] += rb > 0
        self.task_rec.append(xy[:n])
        self.relay_rec.append(xy[n:])
        self.timing.control += time.perf_counter() - tc
        tr = time.perf_counter()
        rec.log_poses(PoseFrame(t=t, task_xy=xy[:n], task_yaw=yaw[:n], relay_xy=xy[n:], relay_yaw=yaw[n:],
                                relay_active=self.hl.available.copy(), lambda2=self.ctrl_lam[-1],
                                feasible=self.ctrl_ok[-1], power_dbm=self.cfg.power_dbm))
        self.timing.recording += time.perf_counter() - tr

    def control_step(self, t: float) -> None:
        """Drive commands for every robot, then physics until the next control tick."""
        tc = time.perf_counter()
        wheel, scale = _drive(self.world, self.state, self.hl, self.progress, self.cfg, self.channel, self.ctrl_ok[-1],
                              self.ctrl_lam[-1] <= CONNECTED_TOL)
        self.world.set_wheel_speeds(wheel)
        self.progress.advance(self.cfg.ctrl_dt, scale)
        self.max_lag = max(self.max_lag, float(np.max(self.progress.lag(), initial=0.0)))
        tp = time.perf_counter()
        self.timing.control += tp - tc
        self.world.step(self.per_ctrl)
        self.timing.physics += time.perf_counter() - tp

    def result(self, wall: float, paths: dict[str, Path]) -> PatrolResult:
        """The run's summary record."""
        n, m = self.cfg.n_task, self.cfg.n_relay
        # A signal can land between two appends of one step: keep only the steps every series has.
        c = min(len(self.ctrl_t), len(self.ctrl_lam), len(self.ctrl_ok))
        p = min(len(self.ticks), len(self.lam), len(self.in_use), len(self.needed), len(self.planned),
                len(self.available), len(self.robust_at), len(self.tick_team), len(self.spare_at))
        safe, working = loss_safe(self.tick_team[:p], self.channel)
        r = min(len(self.task_rec), len(self.relay_rec))
        return PatrolResult(
            config=self.cfg, times=np.array(self.ticks[:p]), lambda2=np.array(self.lam[:p]),
            ctrl_times=np.array(self.ctrl_t[:c]), ctrl_lambda2=np.array(self.ctrl_lam[:c]),
            ctrl_feasible=np.array(self.ctrl_ok[:c], dtype=bool), relay_distance=self.driven,
            relays_in_use=np.array(self.in_use[:p]), relays_needed=np.array(self.needed[:p]),
            relays_available=np.array(self.available[:p]),
            task_xy=np.array(self.task_rec[:r]).reshape(r, n, 2),
            relay_xy=np.array(self.relay_rec[:r]).reshape(r, m, 2),
            timing=self.timing, wall=wall, paths=paths, events=self.events, warnings=self.world.warnings(),
            min_upright=self.min_up, robot_contacts=self.hits[0], building_contacts=self.hits[1],
            max_lateral=self.max_lat, max_task_lag=self.max_lag, final_task_lag=self.progress.lag(),
            staged_ticks=self.hl.staged_ticks, reinforced_ticks=self.hl.reinforced_ticks,
            repaired_ticks=self.hl.repaired_ticks,
            robust_ticks=int(sum(self.robust_at[:p])), relays_planned=np.array(self.planned[:p], dtype=int),
            tick_robust=np.array(self.robust_at[:p], dtype=bool), tick_safe=safe, tick_working=working,
            tick_spare=np.array(self.spare_at[:p], dtype=bool))


def loss_safe(teams: Sequence[tuple[np.ndarray, np.ndarray] | None], channel: ChannelModel
              ) -> tuple[np.ndarray, np.ndarray]:
    """Per team (task `(N, 2)`, working relays `(W, 2)`; None: not counted), the relays whose
    removal keeps λ2 above `CONNECTED_TOL` and W, both `(T,)` int (0 for None).

    A failure breaks the team exactly when the relay that fails is a cut vertex of the team as it
    stands; counted after the loop, so the loop's clock does not pay for it."""
    safe, working = np.zeros(len(teams), dtype=int), np.zeros(len(teams), dtype=int)
    for k, team in enumerate(teams):
        if team is None or not len(team[1]):
            continue
        task_xy, relay_xy = team
        lam = removal_lambda2(np.vstack([task_xy, relay_xy]), len(task_xy) + np.arange(len(relay_xy)), channel)
        safe[k], working[k] = int(np.sum(lam > CONNECTED_TOL)), len(relay_xy)
    return safe, working


def run_metadata(cfg: PatrolConfig) -> dict[str, str]:
    """What a recording records about its run: every setting, the code version, the libraries and CPU it
    ran with (`sim.provenance`) and the model's checksum."""
    meta = {f.name: repr(getattr(cfg, f.name)) for f in fields(cfg) if f.name not in ("progress",)}
    env = environment()
    meta.update(name=cfg.run_name(), relaynet_version=VERSION, git_commit=env["commit"], environment=describe(env))
    if cfg.planner == "convae":
        weights = patrol_weights(cfg)
        try:
            meta["model_sha256"] = hashlib.sha256(weights.read_bytes()).hexdigest()
            meta["model_file"] = weights.name
        except OSError:
            meta["model_sha256"] = "unreadable"
    return meta


def _check_robot_count(n_task: int, n_relay: int) -> None:
    """InputError past the planners' limit of robots in all, before a world that size is built."""
    from controllers.limits import check_robot_count

    try:
        check_robot_count(n_task, n_relay)
    except ValueError as exc:
        raise InputError(str(exc)) from None


def check_plan_limits(routes: RouteSet, cfg: PatrolConfig) -> None:
    """InputError, before anything runs, when the routes at this power could ask a plan past the
    planners' size limits (`controllers.limits`): the ConvAE's image for a team as wide as the
    routes' bounding box, and the relays the team's MST needs where it starts."""
    from controllers.convae.images import size_for_extent
    from controllers.limits import check_image_size, check_team_size

    channel = cfg.channel
    pts = routes.points.reshape(-1, 2)
    try:
        check_team_size(routes.point_at(routes.due_arc(0.0)), channel)
        if cfg.planner == "convae":
            half = 0.5 * float(np.ptp(pts, axis=0).max()) * channel.distance_scale(channel.with_power(0.0))
            check_image_size(size_for_extent(half), cfg.power_dbm)
    except ValueError as exc:
        raise InputError(f"--power {cfg.power_dbm:g}: {exc}") from None


def run_patrol(cfg: PatrolConfig, planner: Planner | None = None) -> PatrolResult:
    """Simulate one patrol and record it; raises InputError on bad settings."""
    t_setup = time.perf_counter()
    _check_robot_count(cfg.n_task, cfg.n_relay)
    _ratio(cfg.ctrl_dt, cfg.sim_dt, "ctrl_dt")
    _ratio(cfg.plan_dt, cfg.ctrl_dt, "plan_dt")
    _ratio(cfg.record_dt, cfg.ctrl_dt, "record_dt")
    hl_cfg = high_level_config(cfg)
    # both children start first, so that their imports (torch and the weights; rerun) overlap
    worker = (_spawn_planner(cfg, hl_cfg) if planner is None and cfg.plan_process and cfg.pipelined
              and usable_cpus() >= 2 else None)
    background = _spawn_recorders() if cfg.record_process else None
    try:
        try:
            world = build_world(cfg.n_task, cfg.n_relay,
                                SceneConfig(city_xml=cfg.city_xml, robot_xml=cfg.robot_xml, sim_dt=cfg.sim_dt))
        except (FileNotFoundError, ValueError) as exc:
            raise InputError(str(exc)) from None
        return _run_with(cfg, world, planner, worker, background, hl_cfg, t_setup)
    finally:
        for child in (worker, background):
            if child is not None:
                child.close()


def high_level_config(cfg: PatrolConfig) -> HighLevelConfig:
    """The high-level controller's settings for `cfg`, without the task robots' forecast (their routes')."""
    return HighLevelConfig(power_dbm=cfg.power_dbm, plan_dt=cfg.plan_dt, target_box=DRIVABLE_BOX,
                           pipelined=cfg.pipelined, plan_thread=cfg.plan_thread,
                           plan_margin_db=cfg.plan_margin_db, keep_clear=off_street, plan_lead_s=cfg.plan_lead_s,
                           reinforce=cfg.reinforce, reinforce_after_s=cfg.reinforce_after_s, robust=cfg.robust,
                           repair=cfg.repair)


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity where the OS reports one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def _spawn_planner(cfg: PatrolConfig, hl_cfg: HighLevelConfig) -> PlanWorker | None:
    """The planner's child process, or None (plans in this process) where no process can start."""
    try:
        return PlanWorker.spawn(cfg, hl_cfg)
    except (OSError, ValueError) as exc:  # ValueError: no pass_fds (Windows)
        warnings.warn(f"planning in the loop's own process: cannot start the planner process ({exc})", stacklevel=2)
        return None


def _spawn_recorders() -> BackgroundRecorders | None:
    """The recorders' child process, or None (in-process recording) where no process can start."""
    try:
        return BackgroundRecorders.spawn()
    except (OSError, ValueError) as exc:  # ValueError: no pass_fds (Windows)
        warnings.warn(f"recording in the loop's own process: cannot start the recorder process ({exc})",
                      stacklevel=2)
        return None


def _run_with(cfg: PatrolConfig, world: World, planner: Planner | None, worker: PlanWorker | None,
              background: BackgroundRecorders | None, hl_cfg: HighLevelConfig, t_setup: float) -> PatrolResult:
    """`run_patrol` past the world: the planner (here, or `worker`'s), the routes and the
    high-level controller, then the loop."""
    # this process plans tick 0 itself (while the child loads its copy), the child the pipelined plans
    planner = planner if planner is not None else make_planner(cfg)
    # the high-level controller replaces a plan that does not connect (and counts it): no warning each tick
    warnings.filterwarnings("ignore", category=DisconnectedPlanWarning)
    routes = routes_for(cfg.n_task, cfg.seed, cfg.task_speed)
    check_plan_limits(routes, cfg)
    progress = RouteProgress.start(routes)
    progress.forgive_rate = cfg.motion.forgive_rate
    hl = HighLevelController(planner, cfg.n_relay, replace(hl_cfg, task_forecast=progress.forecast), jobs=worker)
    try:
        return _run(cfg, world, hl, progress, t_setup, background, worker)
    finally:
        hl.close()


class _OneInterrupt:
    """While a patrol records, the first SIGINT / SIGTERM is noted and `check` raises
    KeyboardInterrupt("SIGINT" / "SIGTERM") at the loop's next control step; later ones are
    ignored, as is any once the loop is over (`finishing`): a second Ctrl-C must not cut the
    recordings short. The handlers before it come back on exit.

    Why noted, not raised in the handler: a handler's exception lands wherever Python runs next,
    and inside a compiled kernel's call back into Python numba turns it into a SystemError,
    which no `except KeyboardInterrupt` catches (the recordings were then cut short).
    Main thread only (nowhere else can set handlers); a signal that was ignored stays ignored.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.old: dict[int, object] = {}
        self.fired = ""  # "SIGINT" / "SIGTERM" once one arrived

    def __enter__(self) -> "_OneInterrupt":
        if threading.current_thread() is threading.main_thread():
            self.old = {s: signal.getsignal(s) for s in self.SIGNALS if signal.getsignal(s) is not signal.SIG_IGN}
            for s in self.old:
                signal.signal(s, self._first)
        return self

    def _first(self, signum: int, frame: object) -> None:
        self.finishing()
        self.fired = "SIGTERM" if signum == signal.SIGTERM else "SIGINT"

    def check(self) -> None:
        """KeyboardInterrupt("SIGINT" / "SIGTERM") if one of them arrived."""
        if self.fired:
            raise KeyboardInterrupt(self.fired)

    def finishing(self) -> None:
        """From now on, until `__exit__` restores the handlers before, the signals are ignored.

        By a Python handler that does nothing, not SIG_IGN: a signal that arrives while `_first`
        runs is still pending when it returns, and CPython raises "OSError: Signal N ignored due
        to race condition" for a pending signal whose handler became SIG_IGN, at whatever line
        runs then (a traceback in the middle of finishing the files).
        """
        for s in self.old:
            signal.signal(s, _ignore_signal)

    def __exit__(self, *exc: object) -> None:
        for s, handler in self.old.items():
            signal.signal(s, handler)


def _ignore_signal(signum: int, frame: object) -> None:
    """A signal handler that does nothing (`_OneInterrupt.finishing`)."""


def _run(cfg: PatrolConfig, world: World, hl: HighLevelController, progress: RouteProgress, t_setup: float,
         background: BackgroundRecorders | None = None, worker: PlanWorker | None = None) -> PatrolResult:
    """The simulation loop of `run_patrol`: one control tick at a time, planning and recording at their rates
    (the recordings written by `background` where given, else in this process; `worker` is the
    planner process, whose CPU time is counted with the recorder process's)."""
    helpers = {name: h for name, h in (("planner", worker), ("recorder", background)) if h is not None}
    per_plan = _ratio(cfg.plan_dt, cfg.ctrl_dt, "plan_dt")
    per_record = _ratio(cfg.record_dt, cfg.ctrl_dt, "record_dt")
    n_ctrl = int(math.ceil(cfg.duration / cfg.ctrl_dt - 1e-9))
    loop = _PatrolLoop(cfg, world, hl, progress)
    loop.start()
    failures = sorted((round(t / cfg.ctrl_dt), r) for r, t in cfg.failures)  # (control tick, relay)
    progress = _progress(cfg)
    # the signal handlers go on before the recorders open (which then leave SIGTERM alone) and come
    # off after they closed
    with contextlib.ExitStack() as stack:
        signals = stack.enter_context(_OneInterrupt())
        try:
            opener = background.open if background is not None else open_recorders
            rec = opener(cfg.out_dir, cfg.run_name(), buildings=world.buildings(), n_task=cfg.n_task,
                         n_relay=cfg.n_relay, overwrite=cfg.overwrite, metadata=run_metadata(cfg),
                         live_url=cfg.live_url)
        except (OSError, ValueError) as exc:
            raise InputError(str(exc)) from None
        stack.enter_context(rec)
        rec.log_event(0.0, f"patrol start: {cfg.n_task} task + {cfg.n_relay} relay robots, {cfg.power_dbm:g} dBm, "
                           f"planner {cfg.planner}, filter {'on' if cfg.motion.enabled else 'off'}")
        loop.timing.setup = time.perf_counter() - t_setup
        cpu0 = time.process_time(), {name: h.cpu_seconds() for name, h in helpers.items()}
        wall0 = time.perf_counter()
        interrupted = ""
        try:
            for k in range(n_ctrl + 1):
                signals.check()
                t = k * cfg.ctrl_dt
                failed_now = bool(failures) and failures[0][0] <= k
                while failures and failures[0][0] <= k:
                    loop.fail(t, failures.pop(0)[1], rec)
                loop.measure(t)
                if failed_now and k % per_plan:  # a planning tick repairs anyway
                    loop.repair_now()
                if k % per_plan == 0:
                    loop.plan_tick(t, rec)
                    progress.update(cfg.plan_dt if k > 0 else 0.0)
                if k % per_record == 0:
                    loop.record_tick(t, rec)
                if k < n_ctrl:
                    loop.control_step(t)
        except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM through main's handler: finish the files
            interrupted = str(exc) or "SIGINT"
            t_end = loop.ctrl_t[-1] if loop.ctrl_t else 0.0
            loop.events.append((t_end, f"interrupted by {interrupted}"))
            rec.log_event(t_end, f"interrupted by {interrupted}")
        signals.finishing()
        wall = time.perf_counter() - wall0
        loop.timing.loop_cpu = time.process_time() - cpu0[0]
        for name, h in helpers.items():
            now, then = h.cpu_seconds(), cpu0[1][name]
            if now is not None and then is not None:
                loop.timing.helper_cpu[name] = now - then
        paths = dict(rec.paths)
    progress.close()
    res = loop.result(wall, paths)
    res.interrupted = interrupted
    return res


def _carrots(xy: np.ndarray, n: int, failed: np.ndarray, progress: RouteProgress, lookahead: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """The task robots' carrots `(N, 2)` `lookahead` m ahead on their routes, moved sideways round
    failed relays (rows `failed` of `xy` `(R, 2)`) that stand in their lanes, and the speed caps
    `(N,)` for robots that cannot get round (`controllers.traffic.passing_offset`)."""
    carrots = progress.points(lookahead)
    if not len(failed):
        return carrots, np.ones(n)
    h = progress.routes.heading_at(progress.arc)
    offset, cap = passing_offset(xy[:n], progress.points(0.0), np.stack([np.cos(h), np.sin(h)], axis=1), xy[failed])
    hc = progress.routes.heading_at(progress.arc + lookahead)  # the lane's direction at the carrot
    return carrots + offset[:, None] * np.stack([-np.sin(hc), np.cos(hc)], axis=1), cap


def _drive(world: World, state: tuple[np.ndarray, np.ndarray, np.ndarray], hl: HighLevelController,
           progress: RouteProgress, cfg: PatrolConfig, channel: ChannelModel, feasible: bool = True,
           broken: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Wheel commands `(N + M, 2)` and the task robots' speed scales `(N,)` for one control step,
    from every robot's `state` (positions, headings, forward speeds: `World.state`).

    The working relays' velocities toward their waypoints go round other robots
    (`controllers.avoidance`), then the connectivity filter corrects them and
    slows task robots whose motion the relays cannot follow (their scales capped by the traffic
    rules, `controllers.traffic`); task robots then chase carrots on their routes at the scaled
    speed, failed relays brake. The braking guard then picks the first
    safe command set (`controllers.motion.guard_commands`), the relays' slide among them.
    On a broken team that no placement of the working relays connects (`feasible` False: the
    relays spread over the task team's MST would not, `can_connect`; `broken`: λ2 at or below the
    tolerance) the task robots wait at most
    `infeasible_max_lag_s`: with no budget on waiting they would stand for good for a reconnection
    that may never come. Where the working relays' waypoints would not connect the task robots
    where they stand either (no relay works, or the plan has fewer relays than it needs;
    `progress.waiting` False, `_PatrolLoop.measure`) they do not wait there: what is coming cannot
    connect them, and standing task robots would leave the plan where it is. On a broken team the
    relays drive at the drive's top speed rather than the filter's `max_speed`: there is no link
    left to hold, and a break lasts as long as the relays take to close the gap.
    """
    n = world.n_task
    motion = cfg.motion
    working = hl.available  # (M,)
    xy, yaw, v = state
    relays = n + np.flatnonzero(working)
    if not feasible and broken:
        limit = motion.infeasible_max_lag_s if progress.waiting else -1.0  # -1: below any lag, no robot waits
        if limit < motion.max_lag_s:
            motion = replace(motion, max_lag_s=limit)
    if broken and motion.enabled and cfg.drive.max_speed > motion.max_speed:
        motion = replace(motion, max_speed=cfg.drive.max_speed)
    heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)  # (N + M, 2)
    wheel = np.empty((world.n_robots, 2))
    if hl.staging:  # the certificate holds for relays that arrive together
        u_nom = in_step_velocity(xy[relays], hl.goal_xy[working], cfg.motion.max_speed, cfg.motion.k_goal,
                                 cfg.motion.arrive_tol)
    else:
        u_nom = nominal_velocity(xy[relays], hl.goal_xy[working], motion)
    u_nom += clearance_velocity(xy[relays], xy[:n], cfg.motion)
    vel = v[:, None] * heading  # (N + M, 2) measured velocities
    if cfg.motion.enabled:  # pass task robots and failed relays wide; each of two relays that meet does half
        keep = np.concatenate([np.arange(n), n + np.flatnonzero(~working)])  # robots that keep their own motion
        # within reach of another robot a relay keeps the filter's bound, broken team or not
        u_nom = avoid(xy[relays], u_nom, vel[relays], xy[keep], vel[keep], cfg.motion.max_speed, cfg.motion.avoid)
    lag = progress.owed()
    carrots, pass_cap = _carrots(xy, n, n + np.flatnonzero(~working), progress, cfg.lookahead)
    route_vel = progress.velocity()  # (N, 2)
    cap = cfg.motion.max_task_scale * headway_scale(xy[:n], heading[:n]) * crossing_scale(xy[:n], heading[:n], v[:n])
    if cfg.motion.enabled and cfg.motion.separation:  # a task robot does not drive into a relay where it stands
        cap = cap * relay_gap_scale(xy[:n], route_vel, xy[relays], vel[relays], min_m=cfg.motion.sep_min_m,
                                    gamma=cfg.motion.sep_gamma, heading=heading[:n])
    f = filter_velocities(xy[:n], route_vel, xy[relays], u_nom, channel, motion,
                          relay_vel=vel[relays], task_vel_meas=vel[:n],
                          task_lag=lag, task_scale_max=cap * pass_cap)
    scale = f.task_scale
    go = track(xy[:n], yaw[:n], v[:n], carrots, cfg.drive, cfg.ctrl_dt,
               speed_ref=scale * progress.routes.speed, standoff=np.full(n, cfg.lookahead))
    # a traffic rule's cap binds the speed too (0 at its stop line), not only the timetable's rate
    traffic = cap * pass_cap  # (N,)
    go = cap_speed(go, v[:n], np.where(traffic < 1.0, traffic * cfg.drive.max_speed, np.inf), cfg.drive, cfg.ctrl_dt)
    def apart(cmd: DriveCommand) -> DriveCommand:  # a relay driving at a robot within its stopping gap brakes
        if not (cfg.motion.enabled and cfg.motion.avoid.enabled):
            return cmd
        into = heading_into(xy[relays], yaw[relays], cmd.v, speed=v[relays], others_xy=xy[keep],
                            others_vel=vel[keep], decel=cfg.motion.avoid.stop_decel)  # (M,)
        if not into.any():
            return cmd
        speed = np.where(into, brake(v[relays], cfg.drive, cfg.ctrl_dt).v, cmd.v)  # (M,) it still turns
        return DriveCommand(speed, cmd.omega, unicycle_to_wheels(speed, cmd.omega, cfg.drive))

    rel = apart(track_velocity(yaw[relays], v[relays], f.u, cfg.drive, cfg.ctrl_dt))
    if cfg.motion.enabled and cfg.motion.guard:
        team = np.concatenate([np.arange(n), relays])

        @functools.cache
        def slide_u(climb: bool) -> np.ndarray:  # made only when the guard's first candidates fail
            return slide_velocity(xy[team], n, yaw[relays], v[relays], f.u, channel, cfg.motion, cfg.drive,
                                  cfg.ctrl_dt, climb)

        def slide(climb: bool) -> DriveCommand:  # the level slide, or the climbing one where it only turns
            u = slide_u(climb)
            if not climb and not slides_on(u, yaw[relays]):
                u = slide_u(True)
            return apart(track_velocity(yaw[relays], v[relays], u, cfg.drive, cfg.ctrl_dt))

        go, rel, scale = guard_commands(xy[team], yaw[team], v[:n], v[relays], go, rel, scale, f.task_effect, lag,
                                        channel, motion, cfg.drive, cfg.ctrl_dt,
                                        (functools.partial(slide, False), functools.partial(slide, True)))
    wheel[:n] = go.wheel
    if len(relays):
        wheel[relays] = rel.wheel
    failed = n + np.flatnonzero(~working)
    if len(failed):
        wheel[failed] = brake(v[failed], cfg.drive, cfg.ctrl_dt).wheel
    return wheel, scale


class _Bar(Protocol):
    """What the loop needs of a progress bar (tqdm's)."""

    def update(self, n: float) -> None:
        """Advance by n simulated seconds."""

    def close(self) -> None:
        """Finish the bar."""


class _NoBar:
    """tqdm stand-in when the bar is off."""

    def update(self, n: float) -> None:
        """Nothing to draw."""

    def close(self) -> None:
        """Nothing to close."""


def _progress(cfg: PatrolConfig) -> _Bar:
    """A tqdm bar over simulated seconds (stderr), or a silent stand-in."""
    if not cfg.progress:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=cfg.duration, unit="sim s", desc="patrol", dynamic_ncols=True,
                bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} sim s [{elapsed}<{remaining}, {rate_fmt}]")


# ---- command line ---------------------------------------------------------------------------

class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump) and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        """Print one line and exit 2."""
        print(f"sim.patrol: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _failure(text: str) -> tuple[int, float]:
    """Parse `ID@T` (relay id, time in s)."""
    rid, sep, when = text.partition("@")
    try:
        out = int(rid), float(when)
    except ValueError:
        out = None
    if not sep or out is None or out[0] < 0 or not math.isfinite(out[1]) or out[1] < 0:
        raise argparse.ArgumentTypeError(f"--fail-relay wants ID@T with ID >= 0 and T >= 0 seconds, got {text!r}")
    return out


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = _Parser(prog="python -m sim.patrol",
                description="Dynamic patrol (Mox et al. 2022, §V-D, Fig. 8): task robots patrol a MuJoCo city, a "
                            "planner places relays every 0.5 s, drive controllers steer; recorded to .rrd and .mcap.",
                epilog="exit status: 0 ok, 1 --assert-connected saw λ2 <= 5e-4 at a control step where the working relays "
                       "could connect the team (the task team's MST needs no more relays than work), 2 bad input. "
                       "example: python -m sim.patrol --agents 5 --power 21 --planner expert --assert-connected")
    add_version_flag(p)
    d = PatrolConfig  # every default below is PatrolConfig's (tests/test_patrol.py checks the whole config)
    p.add_argument("--agents", type=int, default=d.n_task, help=f"task robots (default {d.n_task})")
    p.add_argument("--power", type=float, default=d.power_dbm, help=f"transmit power in dBm (default {d.power_dbm:g})")
    p.add_argument("--relays", type=int, default=d.n_relay, help=f"relay robots available (default {d.n_relay})")
    p.add_argument("--duration", type=float, default=d.duration, help=f"simulated seconds (default {d.duration:g})")
    p.add_argument("--seed", type=int, default=d.seed, help="seeded street routes instead of the Fig. 8 ring patrol")
    p.add_argument("--planner", choices=("convae", "expert"), default=d.planner,
                   help="convae: shipped CNN with refinement (paper's online planner, default); expert: the optimization")
    p.add_argument("--raw", action="store_true", help="ConvAE without refinement")
    p.add_argument("--refine-iters", type=int, default=PatrolConfig.refine_iters,
                   help=f"L-BFGS iterations of the ConvAE's refinement per tick (default {PatrolConfig.refine_iters})")
    p.add_argument("--refine-ascent", choices=("repair", "always"), default=PatrolConfig.refine_ascent,
                   help="climb λ2 after the CNN only where its proposal needed relays added (repair, default: "
                        "faster) or from every proposal (always: higher λ2)")
    p.add_argument("--pipelined", action=argparse.BooleanOptionalAction, default=PatrolConfig.pipelined,
                   help="each tick acts on the plan started at the tick before (0.5 s old), as a robot whose "
                        "planner runs beside its motion; deterministic (default on; --no-pipelined: each tick "
                        "plans for itself)")
    p.add_argument("--plan-process", action=argparse.BooleanOptionalAction, default=PatrolConfig.plan_process,
                   help="compute the pipelined plans in a child process with its own planner, beside the "
                        "simulation (default on where two CPUs or more are free to this process; the runs are "
                        "the same either way)")
    p.add_argument("--plan-thread", action=argparse.BooleanOptionalAction, default=PatrolConfig.plan_thread,
                   help="with --no-plan-process: compute the pipelined plan in a background thread instead "
                        "of in line (the thread shares Python's lock with the loop; the runs are the same)")
    p.add_argument("--plan-margin", type=float, default=PatrolConfig.plan_margin_db, metavar="DB",
                   help="plan for a radio this many dB weaker than the robots', so that links keep slack while "
                        f"relays move (default {PatrolConfig.plan_margin_db:g}; 0 plans at --power)")
    p.add_argument("--plan-lead", type=float, default=PatrolConfig.plan_lead_s, metavar="S",
                   help="plan for where the task robots will be S seconds later, from their routes, so that relays "
                        f"are on their way before a link runs out (default {PatrolConfig.plan_lead_s:g}; 0: plan "
                        "for where they are)")
    p.add_argument("--max-wait", type=float, default=MotionConfig.max_lag_s, metavar="S",
                   help="the most a task robot waits for its relays, in seconds of delay it still owes (behind its "
                        "timetable, less what --forgive-rate forgave), before it drives on regardless, so that the "
                        "patrol goes on where the relays cannot follow (default: no limit, connectivity first; "
                        "0: never waits)")
    p.add_argument("--forgive-rate", type=float, default=MotionConfig.forgive_rate, metavar="R",
                   help="seconds of a task robot's delay forgiven per second it drives on schedule, so that it may "
                        f"wait again after one long wait (default {MotionConfig.forgive_rate:g}; 0: --max-wait is "
                        "spent for good once reached)")
    p.add_argument("--reinforce-after", type=float, default=PatrolConfig.reinforce_after_s, metavar="S",
                   help="once the task robots have waited S seconds in a row while a relay the team cannot lose is "
                        "stuck on its way, spares leave their posts for the team's weakest links until it is "
                        f"through (default {PatrolConfig.reinforce_after_s:g})")
    p.add_argument("--no-robust", action="store_true",
                   help="plan only what the planner asks for, spares at shadow posts and weak links, even where "
                        "the working relays could make every relay's loss harmless (for comparison)")
    p.add_argument("--no-repair", action="store_true",
                   help="on a broken team, relays drive to the plan's posts instead of closing the gap by the "
                        "shortest moves from where they stand (for comparison)")
    p.add_argument("--no-reinforce", action="store_true",
                   help="spares always wait at their posts beside the plan's critical relays (for comparison)")
    p.add_argument("--no-filter", action="store_true",
                   help="without the motion layer: relays drive straight to their waypoints and task robots keep "
                        "their timetable (no connectivity filter, no braking guard; for comparison)")
    p.add_argument("--no-avoid", action="store_true",
                   help="relays do not steer round other robots (they are only pushed off within a few metres; "
                        "for comparison)")
    p.add_argument("--precision", choices=PRECISIONS, default=d.precision,
                   help="ConvAE inference precision (default auto: bf16 where the CPU has bf16 units; fp32 "
                        "is what other CPUs run)")
    p.add_argument("--runtime", choices=RUNTIMES, default=d.runtime,
                   help="what runs the fp32 net (default auto: ONNX Runtime where the weights have an ONNX twin, "
                        "else PyTorch)")
    p.add_argument("--weights", type=Path, default=None,
                   help="ConvAE weights file (default: the full assets/models/convae.pt where the CPU runs "
                        "it in bf16, the distilled assets/models/convae_fast.pt where it runs fp32)")
    p.add_argument("--out", type=Path, default=d.out_dir, help=f"output folder (default {d.out_dir}/)")
    p.add_argument("--name", default=None, help="recording base name (default from the settings, e.g. "
                                                 "patrol-5task-5relay-21dBm-convae-180s)")
    p.add_argument("--overwrite", action="store_true", help="replace recordings of the same name (default: refuse)")
    p.add_argument("--record-process", action=argparse.BooleanOptionalAction, default=PatrolConfig.record_process,
                   help="write the recordings in a child process, beside the simulation (default on; "
                        "--no-record-process: in the loop's own process, e.g. where the cores are all busy)")
    p.add_argument("--live", nargs="?", const=LIVE_URL, default=None, metavar="URL",
                   help=f"watch the run as it happens: stream the rerun recording to a viewer as well (start "
                        f"`rerun` first; default URL {LIVE_URL}, the viewer's own)")
    p.add_argument("--assert-connected", action="store_true",
                   help="exit 1 if λ2 <= 5e-4 at any control step where the working relays can connect the team "
                        "(moments where the working relays spread over the task team's MST would not connect it, "
                        "and the break after a --fail-relay that left no spare relay, are reported, not failed)")
    p.add_argument("--fail-relay", type=_failure, action="append", default=[], metavar="ID@T",
                   help="relay ID stops working at T seconds (repeatable)")
    p.add_argument("--summary-json", type=Path, default=None, metavar="PATH",
                   help="also write the summary (connectivity, min λ2, relays, task delay, events, real-time "
                        "factor, recordings) as JSON to PATH, for CI and scripts")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def config_from_args(argv: Sequence[str] | None = None) -> PatrolConfig:
    """Parse and validate the command line into a PatrolConfig (InputError on bad values)."""
    a = build_parser().parse_args(argv)
    if a.agents < 2:
        raise InputError(f"--agents must be at least 2 task robots, got {a.agents}")
    if a.refine_iters < 1:
        raise InputError(f"--refine-iters must be at least 1, got {a.refine_iters}")
    if a.relays < 0:
        raise InputError(f"--relays must be >= 0, got {a.relays}")
    if a.seed is not None and not 0 <= a.seed < 2**32:
        raise InputError(f"--seed must be between 0 and 2**32 - 1, got {a.seed}")
    if not math.isfinite(a.duration) or a.duration <= 0:
        raise InputError(f"--duration must be a positive number of seconds, got {a.duration:g}")
    try:
        check_power(a.power)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if not math.isfinite(a.plan_lead) or not 0.0 <= a.plan_lead <= 30.0:
        raise InputError(f"--plan-lead must be between 0 and 30 s, got {a.plan_lead:g}")
    if math.isnan(a.max_wait) or a.max_wait < 0.0:
        raise InputError(f"--max-wait must be 0 s or more (inf: no limit), got {a.max_wait:g}")
    if not math.isfinite(a.forgive_rate) or not 0.0 <= a.forgive_rate <= 10.0:
        raise InputError(f"--forgive-rate must be between 0 and 10 s per s, got {a.forgive_rate:g}")
    if not math.isfinite(a.reinforce_after) or not 0.0 <= a.reinforce_after <= 3600.0:
        raise InputError(f"--reinforce-after must be between 0 and 3600 s, got {a.reinforce_after:g}")
    if not math.isfinite(a.plan_margin) or not 0.0 <= a.plan_margin <= 10.0:
        raise InputError(f"--plan-margin must be between 0 and 10 dB, got {a.plan_margin:g}")
    for rid, when in a.fail_relay:
        if rid >= a.relays:
            raise InputError(f"--fail-relay {rid}: there are only {a.relays} relays (ids 0..{a.relays - 1})")
        if when >= a.duration:  # a typo more often than an intent, but not wrong: say so and go on
            print(f"sim.patrol: note: --fail-relay {rid}@{when:g} falls after the run's end ({a.duration:g} s); "
                  f"that relay does not fail", file=sys.stderr)
    if a.weights is not None and not a.weights.is_file():
        raise InputError(f"--weights {a.weights}: model file not found")
    if a.weights is not None and a.planner != "convae":
        raise InputError("--weights only applies to --planner convae")
    path = a.summary_json
    if path is not None and (path.is_dir() or not path.parent.is_dir() or not os.access(path.parent, os.W_OK)):
        raise InputError(f"--summary-json {path}: not a writable file path (its folder must exist)")
    if a.live is not None and not a.live.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise InputError(f"--live {a.live}: expected a rerun URL like {LIVE_URL}")
    if a.name is not None and (not a.name.strip() or Path(a.name).name != a.name or a.name in (".", "..")):
        raise InputError(f"--name must be a plain file name without folders, got {a.name!r}")
    _check_writable(a.out)
    return PatrolConfig(n_task=a.agents, n_relay=a.relays, power_dbm=a.power, duration=a.duration, seed=a.seed,
                        planner=a.planner, raw=a.raw, refine_iters=a.refine_iters,
                        refine_ascent=a.refine_ascent, pipelined=a.pipelined, plan_thread=a.plan_thread,
                        plan_process=a.plan_process,
                        plan_margin_db=a.plan_margin,
                        plan_lead_s=a.plan_lead, reinforce=not a.no_reinforce, reinforce_after_s=a.reinforce_after,
                        robust=not a.no_robust, repair=not a.no_repair,
                        motion=MotionConfig(enabled=not a.no_filter, task_yield=a.max_wait > 0,
                                                                     max_lag_s=a.max_wait,
                                                                     forgive_rate=a.forgive_rate,
                                                                     avoid=AvoidConfig(enabled=not a.no_avoid)),
                        weights=a.weights, out_dir=a.out,
                        name=a.name, overwrite=a.overwrite, live_url=a.live, summary_json=a.summary_json,
                        record_process=a.record_process,
                        assert_connected=a.assert_connected, failures=tuple(a.fail_relay),
                        progress=not a.no_progress, precision=a.precision, runtime=a.runtime)


def _check_writable(out: Path) -> None:
    """Create `out` if needed and prove a file can be written there."""
    if out.exists() and not out.is_dir():  # mkdir would say only "File exists"
        raise InputError(f"--out {out}: not writable (a file, not a folder; pass a folder)")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".patrol-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"--out {out}: not writable ({exc.strerror or exc})") from None


def _min_feasible(res: PatrolResult) -> float:
    """Smallest λ2 over the counted control steps (feasible, not excused; nan if none)."""
    lam = res.ctrl_lambda2[res.counted]
    return float(lam.min()) if len(lam) else float("nan")


def summary(res: PatrolResult) -> str:
    """Human-readable end-of-run report."""
    cfg, tm = res.config, res.timing
    lines = []
    for kind, path in res.paths.items():
        lines.append(f"recording ({kind}): {path}")
    if not len(res.lambda2):
        return "\n".join(lines + [f"no planning tick ran ({res.interrupted or 'empty run'})"])
    i = int(np.argmin(res.lambda2))
    lines += [
        f"planner {cfg.planner}{' raw' if cfg.raw else ''}, {cfg.n_task} task + {cfg.n_relay} relay robots, "
        f"{cfg.power_dbm:g} dBm (d_c {cfg.channel.cutoff_distance:.0f} m; planned with a "
        f"{cfg.plan_margin_db:g} dB margin), "
        + (f"{res.sim_time:.1f} of {cfg.duration:g} s simulated (interrupted by {res.interrupted})"
           if res.interrupted else f"{cfg.duration:g} s simulated"),
        (f"connected at {100 * res.feasible_connected_share:.2f}% of {int(res.counted.sum())} feasible "
         f"control steps ({1 / cfg.ctrl_dt:g} Hz; min λ2 {_min_feasible(res):.4g})" if res.counted.any() else
         "no feasible control step to judge (the working relays could never connect the team, or every "
         "break followed a failure that left no spare)")
        + f"; infeasible (the working relays spread over the task team's MST would not connect it) at {100 * res.infeasible_share:.1f}% "
        f"of {len(res.ctrl_times)} steps"
        + (f"; {100 * res.excused_share:.1f}% in breaks after failures that left no spare (not counted)"
           if res.excused.any() else ""),
        f"planning ticks: min λ2 {res.lambda2.min():.4g} at t = {res.times[i]:.1f} s; connected at "
        f"{100 * res.connected_share:.1f}% of {len(res.lambda2)}; relays drove {res.relay_distance / 1e3:.2f} km",
        f"task robots yielded to their relays: at most {res.max_task_lag:.1f} s behind their timetable, "
        f"{float(np.max(res.final_task_lag, initial=0.0)):.1f} s at the end; while they waited, relays staged "
        f"through a certified configuration at {res.staged_ticks} planning ticks"
        + (f"; spares reinforced the team's weakest links at {res.reinforced_ticks} planning ticks"
           if res.reinforced_ticks else "")
        + (f"; relays closed a broken team's gap by the shortest moves at {res.repaired_ticks} planning ticks"
           if res.repaired_ticks else ""),
        f"targets survived the loss of any one relay (1-robust) at {res.robust_ticks} of {len(res.lambda2)} "
        f"planning ticks" + ("" if cfg.robust else " (--no-robust)") + _loss_safe_note(res),
        f"relays used {res.relays_in_use.min()}-{res.relays_in_use.max()} (mean {res.relays_in_use.mean():.2f}) "
        f"of {cfg.n_relay}; planner wanted more than were available at "
        f"{int(np.sum(res.relays_needed > res.relays_available))} ticks (most asked {res.relays_needed.max()})",
        f"real-time factor {res.real_time_factor:.1f}x ({res.wall:.1f} s wall for "
        f"{res.sim_time if res.interrupted else cfg.duration:g} s); "
        f"physics {tm.physics:.1f} s, planning {tm.planning:.1f} s, recording {tm.recording:.1f} s, "
        f"control {tm.control:.1f} s; setup {tm.setup:.1f} s" + _cpu_note(tm),
    ]
    lines.append(f"physics: max lateral acceleration {res.max_lateral:.2f} m/s^2 (cap {cfg.drive.max_lat_accel:g}), "
                 f"min uprightness {res.min_upright:.3f}, MuJoCo warnings {int(np.sum(res.warnings))}")
    if np.any(res.warnings):
        lines.append(f"MuJoCo warnings: {res.warnings.tolist()}")
    if res.robot_contacts or res.building_contacts:
        lines.append(f"collisions: robot-robot at {res.robot_contacts}, robot-building at {res.building_contacts} "
                     f"of {len(res.task_xy)} pose samples")
    if res.min_upright < 0.5:
        lines.append(f"a robot tipped over (min uprightness {res.min_upright:.2f})")
    for fb in res.failure_breaks:
        lines.append(f"relay {fb.relay} failed at t = {fb.t:.1f} s: " + (
            "the team stayed connected" if fb.break_s == 0 else
            f"the team was broken for {fb.break_s:.1f} s" + ("" if fb.recovered else " (to the end of the run)"))
            + f" ({'a spare was left' if fb.spare_left else 'no spare was left'}"
            + ("" if math.isnan(fb.nearest_m) else
               f"; the nearest working relay stood {fb.nearest_m:.0f} m away, "
               f"{fb.nearest_m / res.config.drive.max_speed:.1f} s at {res.config.drive.max_speed:g} m/s") + ")")
    for t, e in res.events[:MAX_EVENT_LINES]:
        lines.append(f"event t = {t:.1f} s: {e}")
    if len(res.events) > MAX_EVENT_LINES:
        lines.append(f"... {len(res.events) - MAX_EVENT_LINES} more events in the recordings")
    return "\n".join(lines)


def _loss_safe_note(res: PatrolResult) -> str:
    """The summary's clause on `loss_safe_share` ('' where no tick had a spare)."""
    share = res.loss_safe_share
    if math.isnan(share):
        return ""
    return (f"; at the {int(np.sum(res.tick_spare & (res.tick_working > 0)))} ticks with a spare, {100 * share:.1f}% "
            f"of the working relays could have failed without a break (the team as it stood)")


def _cpu_note(tm: Timing) -> str:
    """"; CPU in the loop: ..." where helper processes ran (they share the cores with the loop)."""
    if not tm.helper_cpu:
        return ""
    return (f"; CPU in the loop: this process {tm.loop_cpu:.1f} s, "
            + ", ".join(f"{name} process {sec:.1f} s" for name, sec in tm.helper_cpu.items()))


def _one_line(exc: BaseException) -> str:
    """The message of `exc` without its chain, on one line."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text if getattr(exc, "strerror", None) is None or exc.strerror in text else f"{text}: {exc.strerror}"


def summary_record(res: PatrolResult) -> dict:
    """The summary as plain JSON types (`--summary-json`): what CI and scripts check."""
    cfg = res.config
    lam = res.ctrl_lambda2[res.counted]
    return {
        "version": VERSION,
        "environment": environment(),  # the run repeats to the bit only with these (sim.provenance)
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in (
            ("n_task", cfg.n_task), ("n_relay", cfg.n_relay), ("power_dbm", cfg.power_dbm), ("duration_s", cfg.duration),
            ("seed", cfg.seed), ("planner", cfg.planner), ("raw", cfg.raw), ("weights", cfg.weights),
            ("failures", [list(f) for f in cfg.failures]), ("plan_margin_db", cfg.plan_margin_db),
            ("plan_lead_s", cfg.plan_lead_s),
            ("max_wait_s", cfg.motion.max_lag_s if math.isfinite(cfg.motion.max_lag_s) else None),  # None: no limit
            ("forgive_rate", cfg.motion.forgive_rate), ("filter", cfg.motion.enabled),
            ("reinforce_after_s", cfg.reinforce_after_s if cfg.reinforce else None), ("robust", cfg.robust),
            ("repair", cfg.repair), ("precision", cfg.precision), ("runtime", cfg.runtime), ("name", cfg.run_name()))},
        "simulated_s": res.sim_time, "interrupted": res.interrupted or None,
        "control_steps": int(len(res.ctrl_times)), "feasible_steps": int(res.counted.sum()),
        "connected_share_feasible": res.feasible_connected_share, "infeasible_share": res.infeasible_share,
        "excused_share": res.excused_share,
        "always_connected": res.always_connected, "first_break_s": float(res.breaks[0]) if len(res.breaks) else None,
        "min_lambda2_feasible": float(lam.min()) if len(lam) else None,
        "planning_ticks": int(len(res.lambda2)), "connected_share_ticks": res.connected_share,
        "relays_in_use": ({"min": int(res.relays_in_use.min()), "max": int(res.relays_in_use.max()),
                           "mean": float(res.relays_in_use.mean())} if len(res.relays_in_use)
                          else {"min": 0, "max": 0, "mean": 0.0}),
        "relay_km": res.relay_distance / 1e3, "staged_ticks": int(res.staged_ticks),
        "reinforced_ticks": int(res.reinforced_ticks), "repaired_ticks": int(res.repaired_ticks),
        "robust_ticks": int(res.robust_ticks),
        "loss_safe_share": None if math.isnan(res.loss_safe_share) else res.loss_safe_share,
        "task_delay_s": {"max": res.max_task_lag, "end": float(np.max(res.final_task_lag, initial=0.0))},
        "real_time_factor": res.real_time_factor, "wall_s": res.wall,
        "timing_s": {**{k: getattr(res.timing, k) for k in ("physics", "control", "planning", "recording", "setup",
                                                            "loop_cpu")},
                     "helper_cpu": dict(res.timing.helper_cpu)},
        "robot_contacts": int(res.robot_contacts), "building_contacts": int(res.building_contacts),
        "mujoco_warnings": int(np.sum(res.warnings)), "min_upright": res.min_upright,
        "failure_breaks": [{**asdict(fb), "nearest_m": None if math.isnan(fb.nearest_m) else fb.nearest_m}
                           for fb in res.failure_breaks],
        "events": [{"t": t, "text": e} for t, e in res.events],
        "recordings": {k: str(v) for k, v in res.paths.items()},
    }


def write_summary_json(res: PatrolResult, path: Path) -> None:
    """Write `summary_record(res)` to `path` atomically (a temporary file, then rename)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(summary_record(res), indent=2))
    tmp.replace(path)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 not connected or a write failed, 2 bad input,
    130 / 143 stopped by SIGINT / SIGTERM after finishing the recordings)."""
    old = signal.signal(signal.SIGTERM, sigterm_as_interrupt)
    try:
        cfg = config_from_args(argv)
        precompile_with_notice("sim.patrol")
        res = run_patrol(cfg)
    except InputError as exc:
        print(f"sim.patrol: error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, SystemError) as exc:  # before the loop began: nothing was recorded
        stop = interrupt_in(exc)
        if stop is None:
            raise
        print(f"sim.patrol: interrupted by {stop or 'SIGINT'} before the patrol started", file=sys.stderr)
        return 143 if str(stop) == "SIGTERM" else 130
    except OSError as exc:  # a recording could not be written (a full disk, a folder removed)
        print(f"sim.patrol: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, old)
    print(summary(res))
    if cfg.summary_json is not None:
        try:
            write_summary_json(res, cfg.summary_json)
            print(f"summary: {cfg.summary_json}")
        except OSError as exc:
            print(f"sim.patrol: error: cannot write --summary-json {cfg.summary_json}: {exc.strerror or exc}",
                  file=sys.stderr)
            return 1
    if res.interrupted:
        print(f"sim.patrol: interrupted by {res.interrupted} at t = {res.sim_time:.1f} s of {cfg.duration:g} s; "
              f"the recordings are complete up to there", file=sys.stderr)
        return 143 if res.interrupted == "SIGTERM" else 130
    if cfg.assert_connected and not res.always_connected:
        bad = res.breaks
        print(f"sim.patrol: NOT CONNECTED at {len(bad)} feasible control steps (first t = {bad[0]:.1f} s)",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
