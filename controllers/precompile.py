"""Compile every numba kernel once (or load it from numba's cache): `python -m controllers.precompile`.

`make setup` runs it, so that a user's first plan and first control step do not wait for the
compiler (a few seconds per kernel on a fresh install).
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

from controllers import avoidance, drive, expert, motion, separation, traffic
from controllers.convae import extract, lloyd
from sim import jit, radio_kernels
from sim.world import routes, scene


def precompile() -> bool:
    """Compile all kernels; True where they run compiled, False where NumPy runs them.

    Where numba is installed but cannot compile here (a broken LLVM, an unsupported platform),
    every kernel is switched off (`sim.jit.ENABLED`) instead of failing at the first control step."""
    steps = (radio_kernels.precompile, motion.precompile, separation.precompile, avoidance.precompile,
             drive.precompile, traffic.precompile, routes.precompile, scene.precompile, expert.precompile,
             extract.precompile)
    try:
        done = [step() for step in steps]
    except Exception as exc:  # noqa: BLE001 (any compiler failure: the NumPy paths give the same results)
        jit.ENABLED = False
        print(f"numba cannot compile here ({type(exc).__name__}): the NumPy paths run (slower)", file=sys.stderr)
        done = [False]
    return all(done) and lloyd.precompile()


def precompile_with_notice(prog: str, after_s: float = 1.0, stream: TextIO | None = None) -> bool:
    """`precompile`, saying on `stream` (stderr) what the wait is for if it lasts over `after_s`:
    on a fresh install without `make setup` the first run compiles for ~30 s before any output."""
    out = stream if stream is not None else sys.stderr
    notice = threading.Timer(after_s, lambda: print(f"{prog}: compiling the numba kernels, once (~30 s; "
                                                    f"`make setup` does it ahead of time)...", file=out, flush=True))
    notice.daemon = True
    notice.start()
    try:
        return precompile()
    finally:
        notice.cancel()
        notice.join()  # gone before the caller goes on: a patrol forks its planner only while single-threaded


def main() -> None:
    t0 = time.perf_counter()
    ok = precompile()
    print(f"numba kernels {'compiled' if ok else 'off (NumPy paths run)'} in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
