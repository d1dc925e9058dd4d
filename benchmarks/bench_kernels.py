"""The compiled kernels against their NumPy references, side by side in one run.

1. Each kernel against the NumPy code it replaces, on the same inputs (teams of ~10 and ~20
   robots): µs per call, median of `--calls`.
2. The default patrol (5 + 5 robots, 21 dBm, both recorders, fp32 on one thread), compiled and
   with `RELAYNET_NO_NUMBA=1` (the NumPy paths), alternated `--repeat` times, each a fresh
   `python -m sim.patrol` process: the loop's stages, its wall time against `mj_step`'s inside it,
   and the real-time factor; connectivity beside it (the two are the same controller up to
   rounding, not the same run bit for bit). `RELAYNET_NO_NUMBA=1` also runs relay extraction's
   Lloyd loop in NumPy; `--ref REV` adds the patrol of an earlier commit (a temporary worktree).

    .venv/bin/python benchmarks/bench_kernels.py                       # ~3 min on 2 cores
    .venv/bin/python benchmarks/bench_kernels.py --duration 180 --repeat 3 --ref 539d15c

Not a test: timings depend on the machine and what else runs on it (the header says which CPU
features ran and the share of CPU time the hypervisor took).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))

from bench_patrol import cpu_times, steal_share  # noqa: E402
from sim.provenance import cpu_description  # noqa: E402
from controllers import avoidance, drive, expert, motion, traffic  # noqa: E402
from controllers.convae import extract  # noqa: E402
from sim import jit, radio  # noqa: E402
from sim.world import routes  # noqa: E402

STAGES = ("physics", "control", "planning", "recording")


def _median_us(fn: Callable[[], object], calls: int) -> float:
    fn()  # compile / warm up
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times))


def _team(n: int, rng: np.random.Generator, ch: radio.ChannelModel) -> np.ndarray:
    """A random walk of n robots `(n, 2)` with hops of 0.4-0.8 d_c: connected, λ2 well above 0."""
    heading = rng.uniform(0.0, 2.0 * np.pi, n)
    hop = rng.uniform(0.4, 0.8, n) * ch.cutoff_distance  # (n,) m
    return np.cumsum(hop[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1), axis=0)


def kernel_rows(calls: int) -> list[str]:
    """One table row per kernel and team size: NumPy µs, compiled µs, ratio."""
    rng = np.random.default_rng(0)
    ch = radio.ChannelModel(21.0)
    cfg = motion.MotionConfig()
    rows = []
    for n in (10, 20):
        xy = _team(n, rng, ch)
        yaw, v = rng.uniform(-3, 3, n), rng.uniform(0, 5, n)
        m = n // 2
        u = rng.normal(0, 3, (m, 2))
        task = xy[: n - n // 2]  # the rest, m robots, relays
        task_vel = rng.normal(0, 3, task.shape)
        seed = expert.mst_seed(task * 3.0, ch)
        qn_cfg = expert.ExpertConfig(max_iters=20)
        pr = (u, u[::-1], 1e3, 5.0, v[:m], v[:m] + 1.0, np.ones(m), np.zeros(m), np.full(m, 2.0))  # bisection
        cases: list[tuple[str, Callable[[], object]]] = [
            ("λ2 and gradient", lambda: radio.lambda2_gradient_unchecked(xy, ch)),
            ("λ2", lambda: radio.algebraic_connectivity(xy, ch)),
            ("smooth bound h, ∇h", lambda: motion.smooth_lambda2(xy, ch, cfg.beta)),
            ("braking check", lambda: motion.stopping_lambda2(xy, yaw, v, ch, cfg)),
            ("barrier projection", lambda: motion.project_halfspace_balls(*pr)),
            ("avoidance", lambda: avoidance.avoid(xy[:m], u, u, xy[m:], np.zeros((n - m, 2)), 5.0)),
            ("drive law", lambda: drive.track_velocity(yaw, v, xy, drive.DriveConfig(), 0.1)),
            (f"L-BFGS ascent, 20 steps, {len(seed)} relays", lambda: expert._quasi_newton(task * 3.0, seed, ch, qn_cfg, [])),
            ("greedy pruning", lambda: extract.prune_mask(task * 3.0, np.vstack([seed, seed + 1.0]), ch)),
            ("connectivity filter", lambda: motion.filter_velocities(
                task, task_vel, xy[len(task):], u, ch, relay_vel=u, task_lag=np.zeros(len(task)),
                task_scale_max=np.ones(len(task)))),
            ("guard, filtered commands", lambda: motion.guard_commands(
                xy, yaw, v[:m], v[m:], drive.brake(v[:m], drive.DriveConfig(), 0.1),
                drive.brake(v[m:], drive.DriveConfig(), 0.1), np.ones(m), np.zeros(m), np.zeros(m), ch, cfg,
                drive.DriveConfig(), 0.1)),
            ("clearance push", lambda: motion.clearance_velocity(xy[:m], xy[m:], cfg)),
            ("headway rule", lambda: traffic.headway_scale(xy, np.stack([np.cos(yaw), np.sin(yaw)], axis=1))),
            ("off the lanes", lambda: routes.off_street(xy)),
        ]
        for name, call in cases:  # the reference: the same call with every kernel switched off
            ref_us = _with_kernels_off(lambda: _median_us(call, calls))  # noqa: B023 (called at once)
            fast_us = _median_us(call, calls)
            rows.append(f"| {name} | {n} | {ref_us:.1f} | {fast_us:.1f} | {ref_us / fast_us:.1f}x |")
    return rows


def _with_kernels_off(fn: Callable[[], float]) -> float:
    """`fn()` with every compiled path switched off (`sim.jit.ENABLED`: the NumPy references run)."""
    saved, jit.ENABLED = jit.ENABLED, False
    try:
        return fn()
    finally:
        jit.ENABLED = saved


def patrol_once(tree: Path, numpy_paths: bool, duration: float, out: Path) -> dict:
    """One `python -m sim.patrol` of the code in `tree` in a fresh process; its summary JSON."""
    summary = out / "summary.json"
    env = {**os.environ, "RELAYNET_NO_NUMBA": "1" if numpy_paths else "0", "PYTHONPATH": str(tree)}
    cmd = [sys.executable, "-m", "sim.patrol", "--duration", str(duration), "--precision", "fp32", "--out", str(out),
           "--overwrite", "--no-progress", "--summary-json", str(summary)]
    subprocess.run(cmd, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
    return json.loads(summary.read_text())


def patrol_rows(duration: float, repeat: int, ref: str | None) -> list[str]:
    """Table rows: the patrol on this code compiled, on its NumPy paths and (with `ref`) on that
    commit, alternated `repeat` times."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        variants = [("this code, compiled", ROOT, False), ("this code, NumPy paths", ROOT, True)]
        if ref:
            old = Path(tmp) / "ref"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old), ref], check=True,
                           capture_output=True)
            variants.append((ref, old, False))
        try:
            if ref:
                patrol_once(old, False, 1.0, Path(tmp))  # numba compiles that tree's loops once, not in a timed run
            for k in range(repeat):
                for label, tree, numpy_paths in variants:
                    s = patrol_once(tree, numpy_paths, duration, Path(tmp))
                    t = s["timing_s"]
                    loop = s["wall_s"]  # the loop's own clock (tick 0's plan and the set-up are outside it)
                    rows.append(f"| {k + 1} | {label} | {loop:.2f} | " + " | ".join(f"{t[x]:.2f}" for x in STAGES)
                                + f" | {loop / t['physics']:.1f}x | {s['real_time_factor']:.1f}x | "
                                f"{100 * s['connected_share_feasible']:.1f} % |")
                    print(rows[-1], flush=True)
        finally:
            if ref:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], capture_output=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds per patrol")
    p.add_argument("--repeat", type=int, default=2, help="alternated pairs of patrols")
    p.add_argument("--calls", type=int, default=300, help="calls per kernel timing")
    p.add_argument("--ref", default=None, help="an earlier commit whose patrol runs alternated with this code's")
    args = p.parse_args()
    if not jit.ENABLED:
        print("numba is off (RELAYNET_NO_NUMBA) or missing: nothing to compare")
        return 1
    import torch

    torch.set_num_threads(1)
    before = cpu_times()
    print(f"CPU: {cpu_description()}; fp32, 1 torch thread\n")
    print("| kernel | robots | NumPy µs | compiled µs | speed-up |\n|---|---|---|---|---|")
    for row in kernel_rows(args.calls):
        print(row)
    print(f"\nDefault patrol, {args.duration:g} s simulated, alternated (fresh process each):\n")
    print("| run | code | loop s | " + " | ".join(f"{s} s" for s in STAGES)
          + " | loop / mj_step | real time | connected |\n|---|---|---|---|---|---|---|---|---|---|")
    patrol_rows(args.duration, args.repeat, args.ref)
    print(f"\nhypervisor steal during the run: {steal_share(before, cpu_times())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
