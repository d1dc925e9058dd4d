"""Issue 15's figures side by side in one run: plan latency, and the patrol loop against `mj_step`.

For the shipped full model (`assets/models/convae.pt`) and the distilled one
(`assets/models/convae_fast.pt`), in fp32 (forced: what a CPU without bf16 units runs) on ONNX
Runtime (this code) and on PyTorch eager (the code before), and in bf16, on one thread:

- `plan()` median at about 10 and 20 agents in all (raw CNN and refined; teams as in
  `benchmarks/bench_planner.py`);
- the default patrol (5 + 5 robots, 21 dBm, both recorders) on this code's fp32 and bf16 paths,
  with the pipelined plan in a child process (the default) and in line, and on the code before (fp32 on PyTorch, the pipelined plan in a background thread, the full
  model in fp32), each a fresh `python -m sim.patrol` as a user runs it: the loop's wall time,
  its `mj_step` time, and `mj_step` alone on the same world for the same simulated time; the CPU
  time of the loop's process and of its helper processes (planner, recorder), and the floor they
  set where cores are fewer than processes.

    .venv/bin/python benchmarks/bench_cpu.py                  # ~5 min on 2 cores
    .venv/bin/python benchmarks/bench_cpu.py --teams 10 --duration 30
    .venv/bin/python benchmarks/bench_cpu.py --emulated-bf16   # bf16 patrols on a CPU without bf16 units too

Rows print as each patrol ends. Where the CPU has no bf16 units the bf16 patrols are left out
unless asked for: PyTorch emulates bf16 there, ~1 s a plan, and a 180 s patrol takes minutes.

Quality is not re-measured here (`python -m controllers.evaluate testset --quick --model W`).
Not a test: timings depend on the machine and on what else runs on it; the header says which
CPU features ran and how much CPU time the hypervisor took.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))

from bench_patrol import cpu_times, steal_share  # noqa: E402
from sim.provenance import cpu_description  # noqa: E402
from bench_planner import bench_model, teams_with_total  # noqa: E402
from controllers.convae.model import cpu_has_bf16  # noqa: E402
from controllers.planner import DEFAULT_WEIGHTS, FAST_WEIGHTS  # noqa: E402
from sim.patrol import PatrolConfig, usable_cpus  # noqa: E402
from sim.world.scene import SceneConfig, build_world  # noqa: E402


# (precision, runtime) of the net: fp32 on ONNX Runtime (this code's fp32 path), fp32 on PyTorch
# eager (the code before it), bf16 on PyTorch (the path on CPUs with bf16 units)
PATHS = (("fp32", "onnx"), ("fp32", "torch"), ("bf16", "torch"))


def latency_rows(teams: int) -> list[str]:
    """Median raw / refined plan() ms per model, net path and team size, as table rows."""
    rng = np.random.default_rng(0)
    sets = {total: teams_with_total(total, teams, rng) for total in (10, 20)}
    rows = []
    for weights in (DEFAULT_WEIGHTS, FAST_WEIGHTS):
        for precision, runtime in PATHS:
            cells = []
            for total, team_set in sets.items():
                stages = bench_model(str(weights), precision, team_set, expert=False, runtime=runtime)
                cells += [1e3 * float(np.median(stages["plan (raw)"])), 1e3 * float(np.median(stages["plan (refine)"]))]
            rows.append(f"| {weights.name} | {precision} | {runtime} | " + " | ".join(f"{c:.1f}" for c in cells) + " |")
    return rows


def mj_step_alone(cfg: PatrolConfig) -> float:
    """Seconds of `mj_step` for the patrol's world and simulated time, every robot driving straight."""
    world = build_world(cfg.n_task, cfg.n_relay, SceneConfig(city_xml=cfg.city_xml, robot_xml=cfg.robot_xml,
                                                             sim_dt=cfg.sim_dt))
    per_ctrl = int(round(cfg.ctrl_dt / cfg.sim_dt))
    wheel = np.full((world.n_robots, 2), 4.0)  # rad/s, both wheels: a slow straight drive
    t0 = time.perf_counter()
    for _ in range(int(round(cfg.duration / cfg.ctrl_dt))):
        world.set_wheel_speeds(wheel)
        world.step(per_ctrl)
    return time.perf_counter() - t0


# (precision, runtime, weights, where the pipelined plan runs: "line", "thread" or "process"): this
# code's fp32 and bf16 patrols with the plan in a child process (the default) and in line, then the
# paths before (fp32 on PyTorch eager; the plan in a thread; the full model in fp32)
PATROLS = (("fp32", "onnx", FAST_WEIGHTS, "process"), ("fp32", "onnx", FAST_WEIGHTS, "line"),
           ("fp32", "torch", FAST_WEIGHTS, "line"), ("fp32", "torch", FAST_WEIGHTS, "thread"),
           ("fp32", "torch", DEFAULT_WEIGHTS, "line"), ("bf16", "torch", DEFAULT_WEIGHTS, "process"),
           ("bf16", "torch", DEFAULT_WEIGHTS, "line"), ("bf16", "torch", DEFAULT_WEIGHTS, "thread"))
WHERE = {"line": "in line", "thread": "thread", "process": "child process"}


def patrol_once(args: list[str], out: Path) -> dict:
    """One `python -m sim.patrol ARGS` in a fresh process (what a user runs); its summary JSON."""
    summary = out / "summary.json"
    cmd = [sys.executable, "-m", "sim.patrol", *args, "--out", str(out), "--overwrite", "--no-progress",
           "--summary-json", str(summary)]
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return json.loads(summary.read_text())


def patrol_rows(duration: float, bf16: bool) -> Iterator[str]:
    """One row per patrol of `PATROLS` (the bf16 ones only with `bf16`), each a fresh process, as
    each ends; `mj_step` alone in this one."""
    with tempfile.TemporaryDirectory() as tmp:
        alone = mj_step_alone(PatrolConfig(duration=duration))
        for precision, runtime, weights, where in PATROLS:
            if precision == "bf16" and not bf16:
                continue
            s = patrol_once(["--duration", str(duration), "--precision", precision, "--runtime", runtime,
                             "--weights", str(weights), "--plan-thread" if where == "thread" else "--no-plan-thread",
                             "--plan-process" if where == "process" else "--no-plan-process"], Path(tmp))
            t = s["timing_s"]
            loop = s["wall_s"]  # the loop's own clock (tick 0's plan and the set-up are outside it)
            helpers = t["helper_cpu"].get("planner", 0.0), t["helper_cpu"].get("recorder", 0.0)
            yield (f"| {precision} | {runtime} | {weights.name} | {WHERE[where]} | "
                   f"{s['real_time_factor']:.1f}x | {loop:.2f} s | {t['physics']:.2f} s | {alone:.2f} s | "
                   f"{loop / alone:.2f}x | {t['control']:.2f} / {t['planning']:.2f} / {t['recording']:.2f} s | "
                   f"{t['loop_cpu']:.2f} / {helpers[0]:.2f} / {helpers[1]:.2f} s | "
                   f"{cpu_floor(t['loop_cpu'], sum(helpers)) / alone:.2f}x | "
                   f"{100 * s['connected_share_feasible']:.1f} % |")


def cpu_floor(loop_cpu: float, helper_cpu: float) -> float:
    """The least wall time the loop can take, s: its own CPU time, or the CPU time of it and its
    helper processes spread over the usable cores, whichever is longer."""
    return max(loop_cpu, (loop_cpu + helper_cpu) / usable_cpus())


def main() -> int:
    """Run both parts and print the tables."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--teams", type=int, default=20, help="teams per size for the latency medians")
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds per patrol")
    p.add_argument("--emulated-bf16", action="store_true",
                   help="also run the bf16 patrols on a CPU without bf16 units (emulated there: ~1 s a plan, "
                        "several minutes a patrol)")
    a = p.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    cpu0 = cpu_times()
    print(f"CPU: {cpu_description()}; bf16 path {'native' if cpu_has_bf16() else 'emulated (slow)'}; 1 torch thread")
    print("\nplan() median, ms (raw / refined)\n")
    print("| model | precision | runtime | ~10 agents raw | ~10 refined | ~20 agents raw | ~20 refined |")
    print("|---|---|---|---|---|---|---|")
    for row in latency_rows(a.teams):
        print(row, flush=True)
    print(f"\npatrol, 5 + 5 robots, 21 dBm, {a.duration:g} s simulated, both recorders\n")
    print(f"CPU columns: the loop's own process / the planner process / the recorder process during the loop; "
          f"the floor is the larger of the loop's CPU and all three spread over the {usable_cpus()} usable cores, "
          f"over mj_step alone\n")
    print("| precision | runtime | model | pipelined plan | real time | loop | mj_step in loop | mj_step alone | "
          "loop / mj_step alone | control / planning / recording | CPU: loop / planner / recorder | CPU floor | "
          "connected |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    bf16 = cpu_has_bf16() or a.emulated_bf16
    for row in patrol_rows(a.duration, bf16):
        print(row, flush=True)
    if not bf16:
        print("\n(bf16 patrols skipped: this CPU has no bf16 units and would emulate them; --emulated-bf16 runs them)")
    print(f"\nCPU time stolen by the hypervisor during the run: {steal_share(cpu0, cpu_times())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
