"""Compile every numba kernel once (or load it from numba's cache): `python -m controllers.precompile`.

`make setup` runs it, so that a user's first plan and first control step do not wait for the
compiler (a few seconds per kernel on a fresh install).
"""

from __future__ import annotations

import time

from controllers import avoidance, drive, expert, motion
from controllers.convae import extract, lloyd
from sim import radio_kernels


def precompile() -> bool:
    """Compile all kernels; True where they run compiled, False where NumPy runs them."""
    done = [radio_kernels.precompile(), motion.precompile(), avoidance.precompile(), drive.precompile(),
            expert.precompile(), extract.precompile(), lloyd.precompile()]
    return all(done)


def main() -> None:
    t0 = time.perf_counter()
    ok = precompile()
    print(f"numba kernels {'compiled' if ok else 'off (NumPy paths run)'} in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
