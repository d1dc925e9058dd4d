"""What a result depends on besides its inputs: the code's commit, the libraries and the CPU.

Why: a patrol is deterministic in one environment, and only there. The physics (MuJoCo), the
linear algebra (NumPy, SciPy), the compiled kernels (numba) and the planner's runtime (ONNX
Runtime, PyTorch) each round differently from one release to the next. A difference in the last
bit grows over 180 s of closed-loop control into other trajectories, so two battery rows compare
like with like only when they ran with the same code and the same libraries.
"""

from __future__ import annotations

import functools
import platform
import subprocess
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the packages whose releases move a patrol's numbers (the rest only read or write files)
LIBRARIES = ("mujoco", "numpy", "scipy", "numba", "onnxruntime", "torch", "cvxpy", "clarabel")
# what must match for a resumed battery to reuse a row. The CPU moves the numbers too (its vector
# instructions), but is reported, not compared: a Ray cluster's nodes differ, and a resume on one
# would rerun every other node's rows each time
COMPARED = ("commit",) + LIBRARIES


def _commit(root: Path = ROOT) -> str:
    """The checkout's short commit, `+dirty` where tracked files differ from it; `unknown` outside git."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()

    try:
        commit = git("rev-parse", "--short=10", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


def _version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "not installed"


def cpu_description(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name, its widest vector instructions (they choose the kernels NumPy, numba and
    ONNX Runtime run, and so the rounding) and whether it has bf16 matrix units (they choose the
    planner's precision)."""
    info: dict[str, str] = {}
    try:
        for line in cpuinfo.read_text().splitlines():
            key, sep, value = line.partition(":")
            if sep and key.strip() in ("model name", "flags"):
                info.setdefault(key.strip(), value.strip())  # the first core's
    except OSError:
        pass
    flags = info.get("flags", "").split()
    isa = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "")  # the widest vectors
    units = "bf16 units" if ("amx_bf16" in flags or "avx512_bf16" in flags) else "no bf16 units"
    return f"{info.get('model name') or platform.processor() or platform.machine()} ({', '.join(filter(None, (isa, units)))})"


@functools.lru_cache(maxsize=1)
def environment() -> dict[str, str]:
    """This process's commit, library versions (`LIBRARIES`), Python and CPU, as strings (cached:
    one git call per process)."""
    env = {"commit": _commit(), **{name: _version(name) for name in LIBRARIES}}
    env["python"] = platform.python_version()
    env["cpu"] = cpu_description()
    return env


def same_environment(a: dict[str, str] | None, b: dict[str, str]) -> bool:
    """Whether results made in environment `a` compare with those made in `b` (`COMPARED` all equal;
    False where `a` is unknown, e.g. a row written before rows carried it)."""
    return a is not None and all(a.get(k) == b.get(k) for k in COMPARED)


def describe(env: dict[str, str]) -> str:
    """One line: `commit abc, mujoco 4.2.0, numpy 2.4.6, ... on <CPU> (<bf16 units>)`."""
    libs = ", ".join(f"{k} {env.get(k, '?')}" for k in LIBRARIES)
    return f"commit {env.get('commit', '?')}, Python {env.get('python', '?')}, {libs}, on {env.get('cpu', '?')}"
