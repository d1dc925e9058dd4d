"""Latency of the ConvAE planner (image, inference, extraction) vs the expert, side by side.

Teams are drawn as the paper's test set with enough task agents that the plan has about
`--total` agents in all; prints median and p90 per stage for every model given, at the
precision asked (fp32 is what a CPU without bf16 units runs), on one torch thread, and
which CPU features ran.

    python benchmarks/bench_planner.py [--total 20] [--teams 30] [--weights PATH ...] [--precision fp32] [--runtime torch] [--repeat 5]
    python benchmarks/bench_planner.py --total 10 --weights assets/models/convae.pt assets/models/student.pt
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from controllers.training.dataset import draw_team
from controllers.convae.extract import extract_relays
from controllers.convae.images import render, size_for_extent
from controllers.expert import mst_seed
from controllers.planner import REFERENCE, ConvAEPlanner, ExpertPlanner
from sim.provenance import cpu_description
from sim.radio import ChannelModel


def teams_with_total(total: int, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Task teams whose MST seed brings the whole team to roughly `total` agents."""
    ch = ChannelModel()
    out = []
    while len(out) < count:
        n = int(rng.integers(4, 11))
        team = draw_team(rng, n, 256, ch)
        if abs(n + len(mst_seed(team, ch)) - total) <= 2:
            out.append(team)
    return out


def bench_model(weights: str | None, precision: str, teams: list[np.ndarray], expert: bool,
                runtime: str = "auto") -> dict[str, list[float]]:
    """Seconds per team of each stage for one model file."""
    raw = ConvAEPlanner.load(weights, precision=precision, runtime=runtime)
    refined = ConvAEPlanner.load(weights, refine=True, precision=precision, runtime=runtime)
    names = ["render", "inference", "extraction", "plan (raw)", "plan (refine)"] + (["expert (hybrid)"] if expert else [])
    stages: dict[str, list[float]] = {k: [] for k in names}
    raw.plan(teams[0])  # warm-up
    for team in teams:
        q = team - 0.5 * (team.min(0) + team.max(0))
        size = size_for_extent(float(np.abs(q).max()), minimum=raw.min_size)
        t0 = time.perf_counter()
        img = render(q, size)
        t1 = time.perf_counter()
        out = raw.infer(img[None])[0]
        t2 = time.perf_counter()
        extract_relays(out, q, REFERENCE, raw.extract)
        t3 = time.perf_counter()
        stages["render"].append(t1 - t0)
        stages["inference"].append(t2 - t1)
        stages["extraction"].append(t3 - t2)
        planners = [("plan (raw)", raw), ("plan (refine)", refined)] + ([("expert (hybrid)", ExpertPlanner())] if expert else [])
        for name, planner in planners:
            t0 = time.perf_counter()
            planner.plan(team)
            stages[name].append(time.perf_counter() - t0)
    return stages


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--total", type=int, default=20, help="agents in all (task + expert relays) per team, ±2")
    ap.add_argument("--teams", type=int, default=30)
    ap.add_argument("--weights", nargs="+", default=[None], help="model files, side by side (default: the shipped model)")
    ap.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="fp32",
                    help="ConvAE inference precision (default fp32: the common CPU's path)")
    ap.add_argument("--runtime", choices=("auto", "torch", "onnx"), default="auto",
                    help="what runs the fp32 net (default auto: ONNX Runtime where the weights have an ONNX twin)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--no-expert", action="store_true", help="skip the expert's column")
    ap.add_argument("--repeat", type=int, default=1,
                    help="time every team this many times and report the smallest median (a shared VM's noise "
                         "only adds time; default 1)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="the plan")  # raw plans that do not connect: timed all the same
    rng = np.random.default_rng(0)
    teams = teams_with_total(args.total, args.teams, rng)
    print(f"{args.teams} teams of ~{args.total} total agents (task + expert relays), 256-px test distribution; "
          f"precision {args.precision}, {args.threads} torch thread(s); {cpu_description()}")
    for k, weights in enumerate(args.weights):
        reps = [bench_model(weights, args.precision, teams, expert=k == 0 and not args.no_expert, runtime=args.runtime)
                for _ in range(max(1, args.repeat))]
        stages = {name: min((r[name] for r in reps), key=np.median) for name in reps[0]}  # per stage, the repeat with the smallest median
        runs = ConvAEPlanner.load(weights, precision=args.precision, runtime=args.runtime).runtime
        print(f"\n{weights or 'shipped model'} (net on {runs})")
        print(f"{'stage':>16} {'median':>10} {'p90':>10}")
        for name, t in stages.items():
            print(f"{name:>16} {np.median(t) * 1e3:>7.1f} ms {np.percentile(t, 90) * 1e3:>7.1f} ms")

if __name__ == "__main__":
    main()
