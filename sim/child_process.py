"""A helper process on two pipes: what the recorder and planner processes start from.

    child = Child.spawn("sim.recorders.background")   # python -m sim.recorders.background R W
    child = Child.start("sim.plan_worker", serve)     # serve(recv, send) in a fork, where that is safe
    child.send.send(obj); child.recv.poll(0); child.recv.recv()

The child gets the project on its path, its own ends of two pipes (both widened so that a
planning tick's frame, or a plan with its images, rarely waits for the reader), SIGINT ignored
from its first instruction (Ctrl-C in a terminal reaches the whole process group; the parent
decides when a child ends) and Linux's batch scheduling (`batch_scheduling`). Why a
fresh interpreter rather than `multiprocessing`'s spawn: that re-imports the parent's `__main__`
(`sim.patrol`: cvxpy, numba, ~1 s) before it can do anything. A fork (`Child.start`) copies what
the parent imported already, and is taken only while the parent runs no other thread.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.process
import os
import signal
import subprocess
from subprocess import Popen
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

# a planning tick's frame with its two images is ~130 kB; Linux's default pipe holds 64 kB. Both ways:
# a plan coming back that does not fit blocks the planner process until the loop reads it, a tick later
PIPE_BYTES = 1 << 20
REAP_TIMEOUT_S = 120.0


class _Forked:
    """A forked `multiprocessing.Process` behind the part of `subprocess.Popen` that `Child` uses."""

    def __init__(self, proc: multiprocessing.process.BaseProcess) -> None:
        self._proc = proc
        self.pid = proc.pid

    def poll(self) -> int | None:
        return self._proc.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        if self._proc.exitcode is None:
            raise subprocess.TimeoutExpired("forked child", timeout or 0.0)
        return self._proc.exitcode

    def kill(self) -> None:
        self._proc.kill()


class ChildGone(OSError):
    """The child process ended, or stopped answering (one line: which, and its exit code)."""


@dataclass
class Child:
    """A running helper: its process, the parent's ends of the pipes, and what to call it in messages."""

    proc: Popen | _Forked
    send: Connection  # parent -> child
    recv: Connection  # child -> parent
    what: str = "helper"  # "the <what> process ended ..."

    def put(self, msg: object) -> None:
        """Send `msg`; `ChildGone` where the child is gone."""
        try:
            self.send.send(msg)
        except OSError:
            raise self.gone() from None

    def get(self, timeout: float) -> Any:
        """The child's next message, waiting at most `timeout` s; `ChildGone` where it is gone or silent."""
        try:
            ready = self.recv.poll(timeout)
            if ready:
                return self.recv.recv()
        except (EOFError, OSError):
            raise self.gone() from None
        raise ChildGone(f"the {self.what} process did not answer within {timeout:g} s")

    def cpu_seconds(self) -> float | None:
        """CPU seconds the child has used so far, every thread (`cpu_seconds`)."""
        return cpu_seconds(self.proc.pid)

    def gone(self, detail: str = "") -> ChildGone:
        """The error for a child that ended (`detail`: what that left, e.g. the files)."""
        return ChildGone(f"the {self.what} process ended (exit code {self.proc.poll()}){detail}")

    @classmethod
    def start(cls, module: str, serve: Callable[[Connection, Connection], int], what: str = "helper") -> Child:
        """`serve(from_parent, to_parent)` in a forked copy of this process where it runs no other
        thread, on Linux (nothing to import again: the child starts in milliseconds), else
        `spawn(module)`."""
        # a fork copies no other thread (nor the locks they hold); outside Linux system libraries may
        # not survive one (Python's own default there is a fresh interpreter too)
        if threading.active_count() > 1 or not sys.platform.startswith("linux"):
            return cls.spawn(module, what)
        ctx = multiprocessing.get_context("fork")
        to_child_r, to_child_w = ctx.Pipe(duplex=False)
        to_parent_r, to_parent_w = ctx.Pipe(duplex=False)
        _widen(to_child_w.fileno())
        _widen(to_parent_w.fileno())
        proc = ctx.Process(target=_forked_main, args=(serve, to_child_r, to_parent_w, (to_child_w, to_parent_r)),
                           name=module, daemon=True)
        proc.start()
        to_child_r.close()
        to_parent_w.close()
        return cls(_Forked(proc), to_child_w, to_parent_r, what)

    @classmethod
    def spawn(cls, module: str, what: str = "helper") -> Child:
        """`python -m module READ_FD WRITE_FD`; raises OSError (or ValueError where the OS passes
        no file descriptors, i.e. Windows) when it cannot start."""
        to_child_r, to_child_w = os.pipe()
        to_parent_r, to_parent_w = os.pipe()
        _widen(to_child_w)
        _widen(to_parent_w)
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])  # the folder holding the `sim` package
        env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        # an ignored signal stays ignored across exec, so the child starts with SIGINT ignored
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            proc = subprocess.Popen([sys.executable, "-m", module, str(to_child_r), str(to_parent_w)],
                                    pass_fds=(to_child_r, to_parent_w), env=env, stdin=subprocess.DEVNULL)
        except (OSError, ValueError):
            for fd in (to_child_w, to_parent_r):
                os.close(fd)
            raise
        finally:
            if main:
                signal.signal(signal.SIGINT, previous)
            os.close(to_child_r)
            os.close(to_parent_w)
        return cls(proc, Connection(to_child_w, readable=False), Connection(to_parent_r, writable=False), what)

    def stop(self) -> None:
        """Close the pipes (the child's end of input) and reap it; killed if it does not end."""
        for c in (self.send, self.recv):
            c.close()
        try:
            self.proc.wait(REAP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _forked_main(serve: Callable[[Connection, Connection], int], recv: Connection, send: Connection,
                 parent_ends: tuple[Connection, ...]) -> None:
    """The forked child: the parent's ends closed (so that its death is this end of file), Ctrl-C
    left to the parent, SIGTERM its default (the parent's handler would unwind the parent's code)."""
    for c in parent_ends:
        c.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    batch_scheduling()
    sys.exit(serve(recv, send))


def child_ends(argv: list[str]) -> tuple[Connection, Connection]:
    """In the child: (from the parent, to the parent) from `argv` [READ_FD, WRITE_FD]."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    batch_scheduling()
    return Connection(int(argv[0]), writable=False), Connection(int(argv[1]), readable=False)


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of process `pid` so far, all its threads (Linux's /proc; None
    elsewhere or once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # past the command name, which may hold spaces
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def batch_scheduling() -> None:
    """Run this process under Linux's SCHED_BATCH (elsewhere, or where refused: as it is).

    Why: a helper woken by the loop's message otherwise preempts the loop on its own core, so
    on a machine with fewer free cores than processes every hand-over costs the loop the
    helper's turn; a batch task waits for the next tick of the scheduler instead and takes
    the same share of the CPU (docs/DESIGN.md, "The loop against `mj_step`, and the CPU floor of a
    2-core machine")."""
    policy = getattr(os, "SCHED_BATCH", None)
    if policy is None:
        return
    try:
        os.sched_setscheduler(0, policy, os.sched_param(0))
    except OSError:
        pass


def send_quietly(conn: Connection, msg: object) -> None:
    """Send, or nothing where the other side is gone (nobody left to tell)."""
    try:
        conn.send(msg)
    except OSError:
        pass


def _widen(fd: int) -> None:
    """Let the pipe hold a few planning ticks (Linux only; elsewhere the default size)."""
    try:
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
    except (ImportError, OSError):  # another OS, or a lower /proc/sys/fs/pipe-max-size
        pass
