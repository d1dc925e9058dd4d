"""Optional compilation of hot loops with numba, shared by the kernels that use it.

`compiled` compiles a function on its first call (cached on disk after that) where numba runs,
and leaves it a plain Python function otherwise; callers check `sim.jit.ENABLED` at call time
(one switch for every kernel) and take their NumPy path when it is False, since the loops are
far too slow as Python. `controllers.precompile` turns it off where numba cannot compile.
"""

from __future__ import annotations

import os
from typing import Callable, TypeVar

NO_NUMBA_ENV = "RELAYNET_NO_NUMBA"  # set to 1 for the NumPy paths everywhere (also relay extraction's Lloyd loop)

try:  # numba is a dependency; the guard only keeps a broken install usable (slower)
    import numba
except ImportError:  # pragma: no cover
    numba = None

ENABLED = numba is not None and os.environ.get(NO_NUMBA_ENV, "") in ("", "0")
"""Whether compiled kernels run (numba installed and not switched off)."""

F = TypeVar("F", bound=Callable)


def compiled(fn: F) -> F:
    """`fn` compiled (nopython, no GIL, cached, NumPy's float semantics) where `ENABLED`, else `fn`."""
    if not ENABLED:
        return fn
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    except Exception:  # no writable cache folder anywhere (a read-only install, no home): compile in memory
        return numba.njit(nogil=True, error_model="numpy")(fn)
