"""Helpers shared by the test modules."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _ctrl_c_twice(argv: Sequence[str], after_s: float, timeout_s: float = 90.0) -> tuple[int, str, int]:
    """Start `argv` as its own job (SIGINT not ignored), press Ctrl-C twice as a terminal would
    (to the whole process group) after `after_s`, and return (status, stderr, job's process group)."""
    proc = subprocess.Popen(list(argv), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(after_s)
    for _ in range(2):
        os.killpg(proc.pid, signal.SIGINT)
        time.sleep(0.05)
    _, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, err, proc.pid


@pytest.fixture
def ctrl_c_twice() -> Callable[..., tuple[int, str, int]]:
    """`_ctrl_c_twice` as a fixture."""
    return _ctrl_c_twice


def job_gone(pgid: int, within_s: float = 5.0) -> bool:
    """Whether every process of the group `pgid` has ended within `within_s` (the rest are killed)."""
    deadline = time.time() + within_s
    while time.time() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.2)
    os.killpg(pgid, signal.SIGKILL)
    return False


def compiled_and_numpy(monkeypatch: pytest.MonkeyPatch, fn: Callable, *args: object, **kwargs: object
                       ) -> tuple[object, object]:
    """fn(*args, **kwargs) with the compiled kernels, then with the NumPy paths (`sim.jit.ENABLED` off):
    what a test holding a compiled twin to its NumPy reference compares."""
    from sim import jit

    fast = fn(*args, **kwargs)
    with monkeypatch.context() as mp:
        mp.setattr(jit, "ENABLED", False)
        return fast, fn(*args, **kwargs)


def twins_agree(monkeypatch: pytest.MonkeyPatch, fn: Callable, draw: Callable, seed: int, trials: int = 300
                ) -> list[object]:
    """Hold `fn`'s compiled twin to its NumPy reference, bit for bit, on `trials` random inputs:
    `draw(rng)` gives (args, kwargs). Returns the outputs, for a test to check it saw each kind
    of answer; skips where numba is off."""
    import numpy as np

    from sim import jit

    if not jit.ENABLED:
        pytest.skip("numba off")
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(trials):
        args, kwargs = draw(rng)
        fast, ref = compiled_and_numpy(monkeypatch, fn, *args, **kwargs)
        np.testing.assert_array_equal(ref, fast)
        out.append(fast)
    return out
