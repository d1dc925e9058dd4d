"""Where a relay failure would break the team: relays in transit to 1-robust targets, or no
1-robust targets at all.

Each scenario of a battery file runs without its failures. At every planning tick with a spare
(working relays beyond what the plan itself uses) and a connected team, the working relays that
are cut vertices of the team as it stands (λ2 without one at or below the connectivity
tolerance) are counted, split by whether that tick's targets were 1-robust: there the cut
vertices are relays on their way (a transition the motion does not keep robust), elsewhere no
1-robust placement fitted the working relays. `benchmarks/fault_tolerance.py` gives the pooled
share from recordings; this says which of the two a remedy has to address.

    .venv/bin/python benchmarks/fault_exposure.py sim/scenarios/failures-tuning.toml [--only NAME ...] [--workers 2]

Not a test: a diagnostic (minutes per set of 20-30 scenarios on 2 cores).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers.robust import removal_lambda2  # noqa: E402
from sim.battery import Scenario, load_scenarios, patrol_config  # noqa: E402
from sim.radio import CONNECTED_TOL  # noqa: E402


def exposure(sc: Scenario) -> tuple[str, np.ndarray]:
    """(name, counts `(2, 2)`): rows robust targets / not, columns cut relay-ticks / relay-ticks."""
    from sim.patrol import run_patrol

    counts = np.zeros((2, 2), dtype=int)
    with tempfile.TemporaryDirectory(prefix="exposure-") as tmp:
        res = run_patrol(patrol_config(replace(sc, failures=()), Path(tmp)))
    cfg = res.config
    n = cfg.n_task
    for k, t in enumerate(res.times):
        spare = int(res.relays_available[k]) - int(res.relays_planned[k])
        if spare <= 0 or res.lambda2[k] <= CONNECTED_TOL or cfg.n_relay == 0:
            continue
        s = int(round(t / cfg.record_dt))  # the record sample at this tick (no failures: every relay works)
        team = np.vstack([res.task_xy[s], res.relay_xy[s]])  # (N + M, 2)
        lam = removal_lambda2(team, n + np.arange(cfg.n_relay), cfg.channel)  # (M,)
        row = 0 if res.tick_robust[k] else 1
        counts[row] += (int(np.sum(lam <= CONNECTED_TOL)), cfg.n_relay)
    return sc.name, counts


def _share(c: np.ndarray) -> str:
    return f"{c[0]} of {c[1]} ({c[0] / c[1]:.3f})" if c[1] else "–"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenarios", type=Path, help="a battery TOML file")
    ap.add_argument("--only", nargs="+", default=None, metavar="NAME", help="these scenarios only")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default %(default)s)")
    args = ap.parse_args(argv)
    scenarios = [s for s in load_scenarios(args.scenarios) if args.only is None or s.name in args.only]
    print("| scenario | robust targets: cut relay-ticks | not robust: cut relay-ticks |\n|---|---|---|")
    pooled = np.zeros((2, 2), dtype=int)
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        for name, c in pool.map(exposure, scenarios):
            pooled += c
            print(f"| {name} | {_share(c[0])} | {_share(c[1])} |", flush=True)
    cut = pooled[:, 0].sum()
    print(f"| pooled | {_share(pooled[0])} | {_share(pooled[1])} |")
    if cut:
        print(f"\ncut relay-ticks while the targets were 1-robust (relays in transit): {pooled[0, 0] / cut:.0%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
