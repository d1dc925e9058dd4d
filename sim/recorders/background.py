"""The recorders in a child process, so that the patrol loop only hands frames over.

    rec = BackgroundRecorders.spawn()            # early: the child imports rerun and mcap meanwhile
    ...                                          # load the planner, build the world
    rec.open(out_dir, name, buildings, n_task=5, n_relay=5, overwrite=True)   # as open_recorders
    with rec:
        rec.log_poses(frame); rec.log_plan(plan); rec.log_event(t, "relay 3 failed")
    rec.paths  # {"rrd": Path(...), "mcap": Path(...)}

Why: encoding a pose frame for both files costs ~0.4 ms of the loop's thread, sending it to a
child ~0.02 ms; on a machine with a second core the child encodes while the loop simulates.
The child (`python -m sim.recorders.background READ_FD WRITE_FD`, `sim.child_process`) runs `open_recorders` and
writes exactly what an in-process `Recorders` writes. Its end is the files' end in every case:
the parent's `close()`, the parent's death (the pipe's end of file, SIGKILL included: the files
are then finished, not cut at the last flush), or SIGTERM sent to the child. A write failure in
the child comes back as the same `OSError` message on the next call in the parent; Ctrl-C in a
terminal reaches the child too, and it leaves that to the parent.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator
from multiprocessing.connection import Connection
from pathlib import Path
from types import TracebackType
from typing import Any

from sim.child_process import Child, ChildGone, child_ends, send_quietly
from sim.frames import Buildings, PlanFrame, PoseFrame

START_TIMEOUT_S = 60.0  # importing rerun on a cold disk can take seconds
CLOSE_TIMEOUT_S = 120.0  # finishing the files: the rerun footer and the MCAP index

# Pose frames (10 Hz) go to the child this many at a time, or sooner with a plan or an event: one
# message and one wake-up of the child per planning tick instead of six. What a parent killed
# outright leaves unsent is the last few poses of its run (0.4 s of simulated time, a few ms of wall).
POSE_BATCH = 5

# The child's niceness above the parent's: where the cores are fewer than the patrol's processes, the
# loop and the planner, which the simulation waits for, run first; what the recorder defers waits
# in the pipe (a plan or a few pose batches) and is written once a core frees up.
RECORDER_NICE = 10

# exceptions `open` re-raises by name, so that callers tell them apart as they do in process
_ERRORS: dict[str, type[Exception]] = {e.__name__: e for e in (
    OSError, FileExistsError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError, ValueError)}


class BackgroundRecorders:
    """`sim.recorders.Recorders`' interface, served by a child process (see the module docstring)."""

    def __init__(self, child: Child) -> None:
        self._child = child
        self.paths: dict[str, Path] = {}
        self._opened = False
        self._closed = False
        self._poses: list[tuple] = []  # packed pose frames not sent yet (at most POSE_BATCH - 1)

    @classmethod
    def spawn(cls) -> BackgroundRecorders:
        """Start the child; it imports the recorders and waits for `open`."""
        return cls(Child.spawn("sim.recorders.background", "recorder"))

    def open(self, out_dir: str | os.PathLike[str], name: str, buildings: Buildings, n_task: int, n_relay: int,
             **kwargs: Any) -> BackgroundRecorders:
        """`open_recorders(out_dir, name, buildings, n_task, n_relay, **kwargs)` in the child; its
        errors (a file in the way, an unwritable folder) are raised here, as the same type."""
        self._request(("open", (str(out_dir), name, buildings, n_task, n_relay), kwargs))
        reply = self._reply(START_TIMEOUT_S)
        if reply[0] == "error":
            self._closed = True
            self._stop()
            raise _ERRORS.get(reply[1], OSError)(reply[2])
        self.paths = reply[1]
        self._opened = True
        return self

    def log_poses(self, frame: PoseFrame) -> None:
        """One control step's poses, to every recorder: sent with the next plan or event, or
        `POSE_BATCH` at a time, whichever comes first (packed, `PoseFrame.packed`)."""
        self._check_usable()
        self._poses.append(frame.packed())
        if len(self._poses) >= POSE_BATCH:
            self._log(None)

    def log_plan(self, frame: PlanFrame) -> None:
        """One planning tick, to every recorder."""
        self._log(("log_plan", frame))

    def log_event(self, t: float, text: str) -> None:
        """An event line, to every recorder."""
        self._log(("log_event", t, text))

    def _check_usable(self) -> None:
        if self._closed or not self._opened:
            raise ValueError("the recorders are closed" if self._closed else "open the recorders first")

    def _log(self, msg: tuple | None) -> None:
        """Send the pose frames held back, then `msg` (if any), in one message, in the order logged."""
        self._check_usable()
        if self._child.recv.poll():  # the child reports a failed write once, then drops what follows
            reply = self._reply(0.0)
            self._poses.clear()
            raise OSError(reply[2] if reply[0] == "error" else f"unexpected reply from the recorder process: {reply}")
        poses, self._poses = self._poses, []
        self._request(("batch", poses, msg))

    def close(self) -> None:
        """Finish every file and end the child; raises the first write failure, if any. Idempotent."""
        if self._closed:
            return
        self._closed = True
        error: BaseException | None = None
        try:
            if self._opened and self._poses:  # the pose frames held back
                poses, self._poses = self._poses, []
                self._request(("batch", poses, None))
            self._request(("close",))
            while True:  # a write failure reported before the close's own answer
                reply = self._reply(CLOSE_TIMEOUT_S)
                if reply[0] == "closed":
                    break
                error = error or OSError(reply[2])
        except ChildGone as exc:
            error = exc
        finally:
            self._stop()
        if error is not None:
            raise error

    def cpu_seconds(self) -> float | None:
        """CPU seconds the child has used so far (None where the OS does not say)."""
        return self._child.cpu_seconds()

    def _request(self, msg: tuple) -> None:
        try:
            self._child.put(msg)
        except ChildGone:
            raise self._gone() from None

    def _reply(self, timeout: float) -> tuple:
        try:
            return self._child.get(timeout)
        except ChildGone:
            if self._child.proc.poll() is None:  # alive but silent: that message as it is
                raise
            raise self._gone() from None

    def _gone(self) -> ChildGone:
        files = ", ".join(str(p) for p in self.paths.values()) or "no file"
        return self._child.gone(f"; {files} hold what it had written before")

    def _stop(self) -> None:
        """Close the pipes (the child's end of input) and reap the child."""
        self._child.stop()

    def __enter__(self) -> BackgroundRecorders:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:  # an instance dropped without close(): the child still finishes its files
        if not getattr(self, "_closed", True):
            self._closed = True
            for c in (self._child.send, self._child.recv):
                c.close()


def _yield_cpu() -> None:
    """Lower this process's scheduling priority by `RECORDER_NICE` where the OS allows it: this
    thread's and the threads it starts (`os.nice`), and on Linux those already running (each
    thread has its own niceness there: numpy's, started at import)."""
    with contextlib.suppress(AttributeError, OSError):  # no os.nice (Windows), or not permitted
        nice = os.nice(RECORDER_NICE)
        tasks = Path("/proc/self/task")
        for tid in tasks.iterdir() if tasks.is_dir() else ():
            with contextlib.suppress(OSError, ValueError):  # a thread that ended meanwhile
                os.setpriority(os.PRIO_PROCESS, int(tid.name), nice)


def serve(recv: Connection, send: Connection) -> int:
    """The child's loop: open on request, then write every frame until `close` or the parent's end."""
    _yield_cpu()  # before rerun's import starts its threads
    from sim.recorders import open_recorders
    import sim.recorders.mcap_recorder  # noqa: F401 (imported now, while the parent loads its planner)
    import sim.recorders.rerun_recorder  # noqa: F401

    rec = None
    failed = False
    term = _DeferredTerm()
    try:
        while not term.pending:
            try:
                msg = recv.recv()
            except EOFError:  # the parent ended without closing: finish the files anyway
                break
            kind = msg[0]
            if kind == "open":
                try:
                    rec = open_recorders(*msg[1], **msg[2])
                except (OSError, ValueError) as exc:
                    send.send(("error", type(exc).__name__, str(exc)))
                    return 0
                send.send(("opened", dict(rec.paths)))
            elif kind == "close":
                break
            elif rec is not None and not failed:
                # ("batch", packed pose frames, then a call or None) or a call (kind, *args)
                calls = ([("log_poses", PoseFrame.unpacked(*p)) for p in msg[1]] + ([msg[2]] if msg[2] else [])
                         if kind == "batch" else [msg])
                try:
                    with term.deferred():
                        for call in calls:
                            getattr(rec, call[0])(*call[1:])
                except OSError as exc:
                    failed = True  # reported once; the frames that follow are dropped
                    send.send(("error", type(exc).__name__, str(exc)))
    finally:
        if rec is not None:
            try:
                rec.close()
            except OSError as exc:
                send_quietly(send, ("error", type(exc).__name__, str(exc)))
        send_quietly(send, ("closed", None))
    return 128 + signal.SIGTERM if term.pending else 0


class _DeferredTerm:
    """SIGTERM in the child: at once (`SystemExit(143)`, the stack unwinds and the files are
    finished) while it waits for a message, after the frame it is writing while it writes one
    (`pending` then True). Why: raised in the middle of a plan frame, it left the rerun recorder's
    per-plan columns of unequal length, and finishing the file failed (exit 1, no last chunk).
    A no-op off the main thread (the tests' in-thread `serve`)."""

    def __init__(self) -> None:
        self.pending = False
        self._busy = False
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._on_term)  # before open_recorders, which leaves it in place

    def _on_term(self, signum: int, frame: object) -> None:
        if not self._busy:
            raise SystemExit(128 + signum)
        self.pending = True

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """SIGTERM waits for the end of this block."""
        self._busy = True
        try:
            yield
        finally:
            self._busy = False


if __name__ == "__main__":
    sys.exit(serve(*child_ends(sys.argv[1:])))
