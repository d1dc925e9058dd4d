"""Latency of the ConvAE planner (image, inference, extraction) vs the expert, side by side.

Teams are drawn as the paper's test set with enough task agents that the plan has about
`--total` agents in all; prints median and p90 per stage.

    python benchmarks/bench_planner.py [--total 20] [--teams 30] [--weights PATH]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from controllers.convae.dataset import draw_team
from controllers.convae.extract import extract_relays
from controllers.convae.images import render, size_for_extent
from controllers.expert import mst_seed
from controllers.planner import REFERENCE, ConvAEPlanner, ExpertPlanner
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--total", type=int, default=20)
    ap.add_argument("--teams", type=int, default=30)
    ap.add_argument("--weights", default=None)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    teams = teams_with_total(args.total, args.teams, rng)
    raw = ConvAEPlanner.load(args.weights)
    refined = ConvAEPlanner.load(args.weights, refine=True)
    expert = ExpertPlanner()
    stages: dict[str, list[float]] = {k: [] for k in ("render", "inference", "extraction", "plan (raw)",
                                                       "plan (refine)", "expert (hybrid)")}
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
        for name, planner in (("plan (raw)", raw), ("plan (refine)", refined), ("expert (hybrid)", expert)):
            t0 = time.perf_counter()
            planner.plan(team)
            stages[name].append(time.perf_counter() - t0)
    print(f"{args.teams} teams of ~{args.total} total agents (task + expert relays), 256-px test distribution")
    print(f"{'stage':>16} {'median':>10} {'p90':>10}")
    for name, t in stages.items():
        print(f"{name:>16} {np.median(t) * 1e3:>7.1f} ms {np.percentile(t, 90) * 1e3:>7.1f} ms")


if __name__ == "__main__":
    main()
