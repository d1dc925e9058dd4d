"""Benchmark the patrol: 5 task + 5 relay robots, 600 s simulated, 2 Hz planning, both recorders.

The issue's target is >= 20x real time. Prints wall seconds per stage (physics = mj_step,
control = routes + drive law + state reads, planning = planner + assignment + λ2/links,
recording = rerun + MCAP calls) and the real-time factor of the loop (setup excluded:
building the world, loading the planner, opening the recorders).

    .venv/bin/python benchmarks/bench_patrol.py                 # ConvAE (refined), 600 s
    .venv/bin/python benchmarks/bench_patrol.py --planner expert --duration 120
    .venv/bin/python benchmarks/bench_patrol.py --planner seed  # MST seed only: the loop without planner cost

Not a test: timings depend on the machine and on whatever else runs on it. The header line
shows the share of CPU time the hypervisor took from this VM during the run (/proc/stat
"steal"): on this project's VM it ranged from ~3 % to over 40 %, which is most of the
2-3x spread in mj_step/s between runs.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers.motion import MotionConfig  # noqa: E402
from sim.patrol import InputError, PatrolConfig, run_patrol  # noqa: E402
from sim.provenance import cpu_description  # noqa: E402


class _SeedPlanner:
    """MST-seed relays only (no optimization, no CNN): isolates the cost of everything but planning."""

    def plan_detailed(self, task_xy, power_dbm: float = 21.0, max_relays: int | None = None):  # noqa: ANN001
        from controllers.planner import Plan, allocate_relays
        from controllers.expert import mst_seed
        from sim.radio import ChannelModel

        ch = ChannelModel(power_dbm)
        need = len(mst_seed(task_xy, ch))
        relays = allocate_relays(task_xy, ch, need if max_relays is None else min(need, max_relays))
        return Plan(relays, need)


def cpu_times() -> np.ndarray | None:
    """Aggregate CPU jiffies from /proc/stat (user, nice, system, idle, iowait, irq, softirq, steal), or None."""
    try:
        with open("/proc/stat") as f:
            return np.array(f.readline().split()[1:9], dtype=float)
    except (OSError, ValueError):
        return None


def steal_share(before: np.ndarray | None, after: np.ndarray | None) -> str:
    """Share of CPU time the hypervisor took from this VM between two `cpu_times()` readings."""
    if before is None or after is None or (after - before).sum() <= 0:
        return "n/a"
    d = after - before
    return f"{100 * d[7] / d.sum():.0f}%"


def main() -> int:
    """Run one benchmark patrol and print the breakdown."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--planner", choices=("convae", "expert", "seed"), default="convae")
    p.add_argument("--raw", action="store_true")
    p.add_argument("--refine-iters", type=int, default=PatrolConfig.refine_iters,
                   help="L-BFGS iterations of the ConvAE refinement per tick")
    p.add_argument("--refine-ascent", choices=("repair", "always"), default=PatrolConfig.refine_ascent)
    p.add_argument("--pipelined", action=argparse.BooleanOptionalAction, default=PatrolConfig.pipelined,
                   help="act on the plan started one tick before (default on, as the patrol)")
    p.add_argument("--plan-process", action=argparse.BooleanOptionalAction, default=PatrolConfig.plan_process,
                   help="compute that plan in a child process (default on where two CPUs are free, as the patrol)")
    p.add_argument("--plan-thread", action=argparse.BooleanOptionalAction, default=PatrolConfig.plan_thread,
                   help="compute that plan in a background thread instead (implies --no-plan-process)")
    p.add_argument("--plan-margin", type=float, default=PatrolConfig.plan_margin_db, metavar="DB",
                   help="plan for a radio this many dB weaker (as the patrol's --plan-margin)")
    p.add_argument("--seed", type=int, default=None, help="seeded street loops instead of the Fig. 8 ring")
    p.add_argument("--weights", type=Path, default=None, help="ConvAE weights (default: the shipped model)")
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--sim-dt", type=float, default=PatrolConfig.sim_dt)
    p.add_argument("--ctrl-dt", type=float, default=PatrolConfig.ctrl_dt)
    p.add_argument("--out", type=Path, default=None, help="keep the recordings here (default: a temp dir)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="ConvAE inference precision (fp32: what a CPU without bf16 units runs)")
    p.add_argument("--runtime", choices=("auto", "torch", "onnx"), default="auto",
                   help="what runs the fp32 net (default auto: ONNX Runtime where the weights have an ONNX twin)")
    p.add_argument("--no-filter", action="store_true", help="without the motion layer's connectivity filter")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = a.out or Path(tmp)
        planner = _SeedPlanner() if a.planner == "seed" else None
        cfg = replace(PatrolConfig(), duration=a.duration, planner=a.planner, raw=a.raw, weights=a.weights,
                      refine_iters=a.refine_iters, refine_ascent=a.refine_ascent, pipelined=a.pipelined, plan_thread=a.plan_thread,
                      plan_process=a.plan_process and not a.plan_thread, sim_dt=a.sim_dt,
                      plan_margin_db=a.plan_margin, seed=a.seed, precision=a.precision, runtime=a.runtime,
                      motion=MotionConfig(enabled=not a.no_filter),
                      ctrl_dt=a.ctrl_dt, out_dir=out, name="bench", progress=False)
        t0, cpu0 = time.perf_counter(), cpu_times()
        try:
            res = run_patrol(cfg, planner=planner)
        except InputError as exc:
            print(f"bench_patrol: {exc}", file=sys.stderr)
            return 2
        total, cpu1 = time.perf_counter() - t0, cpu_times()
        sizes = {k: os.path.getsize(v) for k, v in res.paths.items() if Path(v).exists()}
    tm = res.timing
    n_plan = len(res.lambda2)
    print(f"patrol benchmark: {cfg.n_task} task + {cfg.n_relay} relay, {cfg.duration:g} s simulated, "
          f"planner {cfg.planner}{' raw' if cfg.raw else f' (refine {cfg.refine_iters} its, ascent {cfg.refine_ascent})'}{', pipelined' if cfg.pipelined else ''}{' in a thread' if cfg.plan_thread else ' in a child process' if cfg.plan_process else ''}, "
          f"margin {cfg.plan_margin_db:g} dB{'' if cfg.seed is None else f', seed {cfg.seed}'}, sim_dt {cfg.sim_dt:g} s, ctrl_dt {cfg.ctrl_dt:g} s, "
          f"plan_dt {cfg.plan_dt:g} s, record_dt {cfg.record_dt:g} s; cpus {os.cpu_count()}, "
          f"load {os.getloadavg()[0]:.1f}, CPU time stolen by the hypervisor {steal_share(cpu0, cpu1)}")
    print(f"  CPU: {cpu_description()}; ConvAE precision {a.precision}, runtime {a.runtime}, 1 torch thread; "
          f"filter {'off' if a.no_filter else 'on'}")
    print(f"  physics   {tm.physics:7.2f} s  ({cfg.duration / cfg.sim_dt / max(tm.physics, 1e-9):,.0f} mj_step/s)")
    print(f"  control   {tm.control:7.2f} s  ({1e6 * tm.control / (cfg.duration / cfg.ctrl_dt):.0f} µs per tick)")
    print(f"  planning  {tm.planning:7.2f} s  ({1e3 * tm.planning / max(n_plan, 1):.1f} ms per tick, {n_plan} ticks"
          + (f"; waiting for the background planner, whose own time was {tm.planner_compute:.2f} s)"
             if cfg.plan_thread or cfg.plan_process else ")"))
    print(f"  recording {tm.recording:7.2f} s  ({', '.join(f'{k} {v / 1e6:.1f} MB' for k, v in sizes.items())})")
    print(f"  loop      {res.wall:7.2f} s  -> real-time factor {res.real_time_factor:.1f}x "
          f"(target >= 20x: {'met' if res.real_time_factor >= 20 else 'NOT met'})")
    print(f"  setup     {tm.setup:7.2f} s, end to end {total:.1f} s")
    print(f"  connected at {100 * res.feasible_connected_share:.2f}% of {int(res.ctrl_feasible.sum())} feasible "
          f"control steps, relays drove {res.relay_distance / 1e3:.2f} km")
    print(f"  min λ2 {res.lambda2.min():.4g}, connected at {100 * res.connected_share:.1f}% of ticks, "
          f"relays in use {res.relays_in_use.mean():.2f} on average")
    return 0


if __name__ == "__main__":
    sys.exit(main())
