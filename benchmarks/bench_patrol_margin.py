"""Connectivity of 17 patrols at several planning margins (the patrol's `--plan-margin`).

The Fig. 8 ring and 16 seeded street loops (3-8 task robots at 4 m/s), 180 s each, refined
ConvAE (`--raw`: the raw CNN), pipelined planning, no recordings kept. For each margin: every patrol's share of
planning ticks connected, mean relays in use and min λ2, then how many stayed connected
at every tick. Robot-robot contacts count the pose samples (10 Hz) with one.

    .venv/bin/python benchmarks/bench_patrol_margin.py                    # 0 and 2 dB, ~3 min on 2 cores
    .venv/bin/python benchmarks/bench_patrol_margin.py --margins 0,1.5,2,2.5 --duration 600

Not a test: it takes minutes. The README's margin numbers come from it.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CASES: tuple[dict, ...] = (
    *({"seed": k} for k in (1, 2, 3, 7, 8, 9, 10, 11, 12)),
    {"n_task": 3, "seed": 13}, {"n_task": 4, "seed": 14}, {"n_task": 4, "seed": 5}, {"n_task": 6, "seed": 15},
    {"n_task": 6, "seed": 4}, {"n_task": 8, "n_relay": 8, "seed": 16}, {"n_task": 7, "n_relay": 6, "seed": 17},
    {},  # the Fig. 8 ring
)


def _label(case: dict) -> str:
    if not case:
        return "Fig. 8 ring, 5 task + 5 relay"
    return f"seed {case['seed']:2d}, {case.get('n_task', 5)} task + {case.get('n_relay', 5)} relay"


def _run(job: tuple[float, int, float, bool]) -> tuple[float, int, float, float, float, int]:
    """(margin, case index, connected share, mean relays in use, min λ2, pose samples with a
    robot-robot contact) of one patrol."""
    import torch

    from sim.patrol import PatrolConfig, run_patrol

    torch.set_num_threads(1)
    margin, i, duration, raw = job
    with tempfile.TemporaryDirectory() as tmp:
        cfg = replace(PatrolConfig(), plan_margin_db=margin, duration=duration, raw=raw, progress=False,
                      out_dir=Path(tmp), **CASES[i])
        r = run_patrol(cfg)
    return margin, i, r.connected_share, float(r.relays_in_use.mean()), float(r.lambda2.min()), r.robot_contacts


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--margins", default="0,2", help="comma-separated planning margins in dB (default 0,2)")
    p.add_argument("--duration", type=float, default=180.0, help="simulated seconds per patrol (default 180)")
    p.add_argument("--workers", type=int, default=2, help="patrols run side by side (default 2)")
    p.add_argument("--raw", action="store_true", help="the raw CNN instead of the refined ConvAE")
    a = p.parse_args()
    try:
        margins = [float(m) for m in a.margins.split(",")]
    except ValueError:
        print(f"bench_patrol_margin: --margins wants numbers like 0,2, got {a.margins!r}", file=sys.stderr)
        return 2
    jobs = [(m, i, a.duration, a.raw) for m in margins for i in range(len(CASES))]
    results: dict[tuple[float, int], tuple[float, float, float, int]] = {}
    from tqdm import tqdm

    with mp.get_context("spawn").Pool(max(1, a.workers)) as pool:
        for m, i, share, relays, lam, hits in tqdm(pool.imap_unordered(_run, jobs), total=len(jobs), unit="patrol"):
            results[(m, i)] = (share, relays, lam, hits)
    for m in margins:
        print(f"\n{'raw CNN' if a.raw else 'refined ConvAE'}, planning margin {m:g} dB, {a.duration:g} s per patrol:")
        for i, case in enumerate(CASES):
            share, relays, lam, hits = results[(m, i)]
            print(f"  {_label(case):32s} connected {100 * share:5.1f} %  relays {relays:.2f}  min λ2 {lam:.4f}"
                  f"  robot-robot contacts {hits}")
        shares = [results[(m, i)][0] for i in range(len(CASES))]
        print(f"  -> connected at every tick: {sum(s == 1.0 for s in shares)} of {len(CASES)}; "
              f"worst {100 * min(shares):.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
