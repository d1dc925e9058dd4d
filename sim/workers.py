"""Worker processes that do not outlive their driver.

A process pool's workers are ordinary children: when the driver is killed outright
(SIGKILL, the OOM killer), nothing tells them, and they solve on forever. `die_with_parent`
runs as a pool's initializer: on Linux the kernel sends the worker SIGTERM when its parent
dies (prctl PR_SET_PDEATHSIG); everywhere a daemon thread also checks once a second that
the parent is still the one that started it.
"""

from __future__ import annotations

import os
import signal
import threading
import time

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
