"""The patrol's pipelined plans in a child process with its own planner (`PatrolConfig.plan_process`).

    worker = PlanWorker.spawn(cfg, hl_cfg)     # early: the child loads torch and the weights meanwhile
    ...                                        # build the world and this process's planner for tick 0
    hl = HighLevelController(planner, cfg.n_relay, hl_cfg, jobs=worker)   # the pipelined plans: the child's
    ...
    worker.close()

Why: a pipelined tick acts on the plan started one tick before, so that plan can be computed
while the loop simulates; in a thread it shares Python's lock with the loop, in a child it
does not. The child (a fork of the patrol where it runs no other thread, else `python -m
sim.plan_worker READ_FD WRITE_FD`; `sim.child_process`) builds
its planner with `sim.patrol.make_planner` from the same settings and runs the two jobs the
controller hands out (`controllers.high_level.PlanJobs`), in order, so the runs are the
in-line runs. Its planner's load (torch, the weights: ~1-2 s) overlaps with the parent's own
(the parent plans tick 0 itself), so the setup takes about as long as without it.
"""

from __future__ import annotations

import sys
from collections import deque
from dataclasses import fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.child_process import Child, ChildGone, child_ends, send_quietly

if TYPE_CHECKING:
    from multiprocessing.connection import Connection

    from controllers.high_level import HighLevelConfig
    from sim.patrol import PatrolConfig

READY_TIMEOUT_S = 300.0  # a first import of torch on a cold disk, and numba's cache check
JOB_TIMEOUT_S = 600.0  # a plan at the largest team the limits allow, on a slow CPU


class PlannerSetupError(Exception):
    """The child could not build its planner: `message`, and whether it was bad input (`input_error`)."""

    def __init__(self, message: str, input_error: bool) -> None:
        super().__init__(message)
        self.input_error = input_error


class _Answer:
    """One job's answer; `result()` waits for it (answers come back in the order jobs went)."""

    def __init__(self, worker: PlanWorker) -> None:
        self._worker = worker
        self._done = False
        self._value: Any = None
        self._error: BaseException | None = None

    def _set(self, ok: bool, value: Any) -> None:
        self._done = True
        if ok:
            self._value = value
        else:
            self._error = value

    def result(self) -> Any:
        """The job's return value, or its exception raised here."""
        while not self._done:
            self._worker._take_answer()
        if self._error is not None:
            raise self._error
        return self._value


class PlanWorker:
    """`controllers.high_level.PlanJobs` served by a child process (see the module docstring)."""

    def __init__(self, child: Child) -> None:
        self._child = child
        self._pending: deque[_Answer] = deque()
        self._ready = False
        self._closed = False

    @classmethod
    def spawn(cls, cfg: PatrolConfig, hl_cfg: HighLevelConfig) -> PlanWorker:
        """Start the child and ask it to build `cfg`'s planner and a controller on `hl_cfg` (whose
        forecast, a function of the parent's routes, stays here: the jobs do not use it)."""
        worker = cls(Child.start("sim.plan_worker", serve, "planner"))
        # as fields: run as `python -m sim.patrol`, the class lives in `__main__`, which the child cannot import
        settings = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
        worker._child.put(("init", settings, replace(hl_cfg, task_forecast=None, pipelined=False, plan_thread=False)))
        return worker

    def wait_ready(self) -> None:
        """Until the child's planner is built; where that failed, `PlannerSetupError` with the child's
        one-line message (`input_error`: it was `sim.patrol.InputError`, e.g. a corrupt model file)."""
        if self._ready:
            return
        kind, value = self._child.get(READY_TIMEOUT_S)
        if kind != "ready":
            self.close()
            raise PlannerSetupError(*value)
        self._ready = True

    def plan(self, task_xy: np.ndarray, power_dbm: float, own_dbm: float, n_avail: int) -> _Answer:
        """`controllers.high_level._timed_plan` in the child (see `PlanJobs`)."""
        return self._job("plan", np.asarray(task_xy, dtype=float), float(power_dbm), float(own_dbm), int(n_avail))

    def carry(self, prev_xy: np.ndarray, task_xy: np.ndarray, power_dbm: float) -> _Answer:
        """`HighLevelController._carry` in the child (see `PlanJobs`)."""
        return self._job("carry", np.asarray(prev_xy, dtype=float), np.asarray(task_xy, dtype=float), float(power_dbm))

    def _job(self, name: str, *args: object) -> _Answer:
        if self._closed:
            raise ValueError("the planner process is closed")
        try:
            self.wait_ready()
        except PlannerSetupError as exc:  # the parent's own copy was built: an internal failure, one line
            raise ChildGone(f"the planner process could not build its planner: {exc}") from None
        answer = _Answer(self)
        self._child.put(("job", name, args))
        self._pending.append(answer)
        return answer

    def _take_answer(self) -> None:
        """Read the next answer into the oldest pending job."""
        if not self._pending:
            raise RuntimeError("no job is waiting for the planner process")
        kind, value = self._child.get(JOB_TIMEOUT_S)
        self._pending.popleft()._set(kind == "ok", value)

    def cpu_seconds(self) -> float | None:
        """CPU seconds the child has used so far (None where the OS does not say)."""
        return self._child.cpu_seconds()

    def close(self) -> None:
        """End the child (jobs still running there are dropped). Idempotent."""
        if self._closed:
            return
        self._closed = True
        send_quietly(self._child.send, ("close",))
        self._child.stop()

    def __enter__(self) -> PlanWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _recorded_images(timed: tuple) -> tuple:
    """`_timed_plan`'s answer with the plan's images as the recorders store them (uint8, at most
    `IMAGE_MAX_PX` a side: `sim.recorders.palette.image_u8`). Why: the images are all the
    recorders use them for, and float images of 128-256 px are 130-525 kB per tick through two
    pipes (~60 µs to ~1.5 ms each way), the uint8 ones at most 33 kB."""
    from sim.recorders.palette import IMAGE_MAX_PX, image_u8

    plan = timed[0]
    if plan.input_image is None and plan.output_image is None:
        return timed
    small = {k: None if getattr(plan, k) is None else image_u8(getattr(plan, k), IMAGE_MAX_PX)
             for k in ("input_image", "output_image")}
    return (replace(plan, **small), *timed[1:])


def serve(recv: Connection, send: Connection) -> int:
    """The child's loop: build the planner, then answer each job in order until `close` or the parent's end."""
    try:
        from controllers.high_level import HighLevelController, _timed_plan
        from sim.patrol import InputError, PatrolConfig, make_planner

        _, settings, hl_cfg = recv.recv()
        cfg = PatrolConfig(**settings)
        ctrl = HighLevelController(make_planner(cfg), cfg.n_relay, hl_cfg)
    except EOFError:  # the parent ended before it asked
        return 0
    except Exception as exc:  # noqa: BLE001 (the parent raises it as one line)
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        send_quietly(send, ("error", (text, type(exc).__name__ == InputError.__name__)))
        return 0
    try:
        send.send(("ready", None))
    except OSError:  # the parent closed before it needed the planner
        return 0
    jobs = {
        "plan": lambda *a: _recorded_images(_timed_plan(ctrl.planner, *a, *ctrl._robust_args())),
        "carry": ctrl._carry,
    }
    while True:
        try:
            msg = recv.recv()
        except EOFError:  # the parent is gone
            return 0
        if msg[0] == "close":
            return 0
        try:
            out = ("ok", jobs[msg[1]](*msg[2]))
        except Exception as exc:  # noqa: BLE001 (raised in the parent by the job's result(), as a pool would)
            out = ("error", exc)
        try:
            send.send(out)
        except OSError:
            return 0
        except Exception as exc:  # noqa: BLE001 (an answer pickle cannot carry: its text instead)
            send_quietly(send, ("error", RuntimeError(f"{type(exc).__name__}: {exc}")))


if __name__ == "__main__":
    sys.exit(serve(*child_ends(sys.argv[1:])))
