"""Worker processes that do not outlive their driver.

A process pool's workers are ordinary children: when the driver is killed outright
(SIGKILL, the OOM killer), nothing tells them, and they solve on forever. `die_with_parent`
runs as a pool's initializer: on Linux the kernel sends the worker SIGTERM when its parent
dies (prctl PR_SET_PDEATHSIG); everywhere a daemon thread also checks once a second that
the parent is still the one that started it. Ctrl-C is the driver's to handle: a terminal
sends it to every process of the job, so pool workers ignore it (`quiet_worker`) and the
driver stops them (`stop_workers`), with further signals ignored while it winds down.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

PR_SET_PDEATHSIG = 1


def die_with_parent(poll_s: float = 1.0) -> None:
    """Make this process end when its parent does (call it first thing in a worker)."""
    parent = os.getppid()
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the watchdog below still ends it
        pass
    if os.getppid() != parent or parent == 1:  # the parent died before the call took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


def quiet_worker() -> None:
    """Pool initializer for workers whose driver handles Ctrl-C: end with the parent
    (`die_with_parent`) and ignore SIGINT, which a terminal sends to every process of the job;
    the driver stops its workers itself (`stop_workers`)."""
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def signals_ignored() -> Iterator[None]:
    """SIGINT and SIGTERM ignored inside the block (main thread only): cleanup after a first
    Ctrl-C must not be cut short by a second."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def sigterm_as_interrupt(signum: int, frame: object) -> None:
    """SIGTERM handler for a command's main: unwind like Ctrl-C, as KeyboardInterrupt("SIGTERM"),
    so that `except KeyboardInterrupt` keeps finished work and says which signal stopped it."""
    raise KeyboardInterrupt("SIGTERM")


def interrupt_in(exc: BaseException | None) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt `exc` is or was caused by, else None. Why: where Ctrl-C (or
    `sigterm_as_interrupt`) lands while a numba kernel calls back into Python, numba raises a
    SystemError from it, which an `except KeyboardInterrupt` would let through as a traceback."""
    while exc is not None:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def ignore_further_interrupts() -> None:
    """A command that is winding down after Ctrl-C ignores SIGINT and SIGTERM from here on (main
    thread only): a second Ctrl-C must not turn a clean stop into a traceback."""
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)


def stop_workers(pool: Any) -> None:
    """Cancel a ProcessPoolExecutor's pending jobs and send its running workers SIGTERM (a patrol
    in one finishes its files and ends), then wait for the pool to wind down."""
    with signals_ignored():
        for proc in list((getattr(pool, "_processes", None) or {}).values()):  # no public API before 3.14
            if proc.is_alive():
                proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)


class RayUnavailable(RuntimeError):
    """Ray could not be started here or joined at the address given (one line, for the user)."""


def ray_map(fn: Callable[..., Any], calls: Sequence[tuple], address: str | None = None, num_cpus: float = 1,
            common: tuple = ()) -> Iterator[tuple[int, Any]]:
    """`fn(*common, *calls[k])` as Ray tasks; yields `(k, result)` in completion order.

    `common` arguments go into the object store once, not with every task (model weights).
    Starts a local Ray instance (or joins `address`) unless one is running, and shuts down
    what it started; tasks still pending when the caller stops (an error, Ctrl-C) are
    cancelled. Raises ImportError at once without Ray (the 'cluster' extra), so that
    callers can say which flag needs it; RayUnavailable (when iterated) where Ray cannot be
    started or the cluster at `address` joined.
    """
    import ray

    def results() -> Iterator[tuple[int, Any]]:
        started_here = not ray.is_initialized()
        if started_here:
            try:
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
            except Exception as exc:  # noqa: BLE001 (Ray raises ValueError, ConnectionError, RuntimeError...)
                where = f"join the Ray cluster at {address!r}" if address else "start Ray here"
                line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                raise RayUnavailable(f"cannot {where}: {line}") from None
        remote = ray.remote(num_cpus=num_cpus)(fn)
        shared = [ray.put(a) for a in common]
        pending = {remote.remote(*shared, *args): k for k, args in enumerate(calls)}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    yield pending.pop(ref), ray.get(ref)
        finally:
            for ref in pending:
                ray.cancel(ref)
            if started_here:
                ray.shutdown()

    return results()
