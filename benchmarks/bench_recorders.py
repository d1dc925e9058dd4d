"""Recorder cost per 600 s of simulated patrol (PoseFrame at 10 Hz, PlanFrame at 2 Hz).

The patrol must run >= 20x real time, so its recorders get a budget of < 3 s per 600 s
simulated. Frames come from the synthetic patrol and are built before the clock starts:
only the recorders' own work (including close) is timed, as wall and process CPU time:
each recorder alone, then both behind `open_recorders` as the patrol uses them (the
budgeted number; it shares the planner-image conversion between the two).

    .venv/bin/python benchmarks/bench_recorders.py [--sim-s 600] [--image-px 64] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from sim.frames import PlanFrame
from sim.recorders import open_recorders
from sim.recorders.mcap_recorder import McapRecorder
from sim.recorders.rerun_recorder import RerunRecorder
from sim.recorders.synthetic import SyntheticPatrol

BUDGET_S = 3.0


def _time_one(make, frames: list) -> tuple[float, float]:
    """(wall s, CPU s) to log every frame and close."""
    w0, c0 = time.perf_counter(), time.process_time()
    rec = make()
    for f in frames:
        (rec.log_plan if isinstance(f, PlanFrame) else rec.log_poses)(f)
    rec.close()
    return time.perf_counter() - w0, time.process_time() - c0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sim-s", type=float, default=600.0, help="simulated seconds (default 600)")
    p.add_argument("--image-px", type=int, default=64, help="planner image side, 0 for none (default 64)")
    p.add_argument("--agents", type=int, default=5)
    p.add_argument("--relays", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    if args.sim_s <= 0 or args.repeats < 1 or args.agents < 1 or args.relays < 1:
        print("error: --sim-s, --repeats, --agents and --relays must be positive", file=sys.stderr)
        return 2
    sp = SyntheticPatrol(
        n_task=args.agents, n_relay=args.relays, duration_s=args.sim_s, image_px=args.image_px or None
    )
    frames = list(sp.frames())
    n_plan = sum(isinstance(f, PlanFrame) for f in frames)
    print(f"{len(frames) - n_plan} pose frames, {n_plan} plan frames, {args.agents}+{args.relays} robots, "
          f"images {args.image_px or 'none'}")  # fmt: skip
    scale = 600.0 / args.sim_s
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        makers = {
            "rrd": lambda: RerunRecorder(out / "bench.rrd", buildings=sp.buildings),
            "mcap": lambda: McapRecorder(out / "bench.mcap", buildings=sp.buildings),
            "both": lambda: open_recorders(out / "both", "bench", sp.buildings, args.agents, args.relays, overwrite=True),
        }
        walls: dict[str, list[float]] = {k: [] for k in makers}
        cpus: dict[str, list[float]] = {k: [] for k in makers}
        for _ in range(args.repeats):
            for kind, make in makers.items():
                w, c = _time_one(make, frames)
                walls[kind].append(w * scale)
                cpus[kind].append(c * scale)
        sizes = {k: (out / f"bench.{k}").stat().st_size / 2**20 for k in ("rrd", "mcap")}
    for kind in makers:
        size = f"; file {sizes[kind]:.1f} MiB" if kind in sizes else " (open_recorders: what the patrol pays)"
        print(f"{kind:>5}: {statistics.median(walls[kind]):.2f} s wall, {statistics.median(cpus[kind]):.2f} s CPU "
              f"per 600 s simulated (median of {args.repeats}){size}")  # fmt: skip
    total = statistics.median(walls["both"])
    print(f"total: {total:.2f} s wall per 600 s simulated, best {min(walls['both']):.2f} s "
          f"(budget {BUDGET_S:.0f} s; the recorders alone run {600.0 / total:.0f}x real time)")
    return 0 if total < BUDGET_S else 1


if __name__ == "__main__":
    raise SystemExit(main())
