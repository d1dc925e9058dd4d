"""Make recorders finish their files on every way a Python process can end, short of SIGKILL.

- Normal return, exceptions and Ctrl-C (KeyboardInterrupt) unwind through `with` blocks
  and `close()`.
- A plain `sys.exit` or an uncaught exception outside a `with` block runs `atexit`.
- SIGTERM's default action ends the process without running either; while a recorder is
  open we turn SIGTERM into `SystemExit(143)` (the shell's code for "terminated"), so the
  stack unwinds and files are finished, then restore the previous handler.
- SIGKILL (and power loss) cannot be caught: what survives is what each recorder had
  already flushed (see their docstrings for the bound).
"""

from __future__ import annotations

import atexit
import signal
import threading
from collections.abc import Callable
from types import FrameType

_lock = threading.Lock()
_open_count = 0
_previous_handler: signal.Handlers | Callable[[int, FrameType | None], object] | int | None = None
_installed = False


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    """Unwind the stack like Ctrl-C does, so `with` blocks and `finally` clauses close files."""
    raise SystemExit(128 + signum)


def register(close: Callable[[], None]) -> None:
    """Call `close` at interpreter exit, and route SIGTERM through it while any recorder is open."""
    global _open_count, _previous_handler, _installed
    atexit.register(close)
    with _lock:
        _open_count += 1
        if _open_count == 1 and threading.current_thread() is threading.main_thread():
            current = signal.getsignal(signal.SIGTERM)
            if current in (signal.SIG_DFL, None):  # never override a handler someone else set
                _previous_handler = current
                signal.signal(signal.SIGTERM, _on_sigterm)
                _installed = True


def unregister(close: Callable[[], None]) -> None:
    """The recorder is finished: drop its atexit hook; the last one out restores SIGTERM."""
    global _open_count, _previous_handler, _installed
    atexit.unregister(close)
    with _lock:
        _open_count = max(0, _open_count - 1)
        if _open_count == 0 and _installed and threading.current_thread() is threading.main_thread():
            if signal.getsignal(signal.SIGTERM) is _on_sigterm:
                signal.signal(signal.SIGTERM, _previous_handler or signal.SIG_DFL)
            _installed = False
            _previous_handler = None
