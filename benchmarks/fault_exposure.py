"""Where a relay failure would break the team: relays in transit to 1-robust targets, or no
1-robust targets at all.

Each scenario of a battery file runs without its failures. At every planning tick with a spare
(working relays beyond what the plan itself uses) and a connected team, the working relays that
are cut vertices of the team as it stands (λ2 without one at or below the connectivity
tolerance) are counted, split by whether that tick's targets were 1-robust: there the cut
vertices are relays on their way (a transition the motion does not keep robust), elsewhere no
1-robust placement fitted the working relays. The first kind is split further: relays still
driving to their posts (to a post without a twin, to one of a twin pair whose other relay is
elsewhere, or beside their twin) and relays at their posts. `benchmarks/fault_tolerance.py` gives
the pooled share from recordings; this says which a remedy has to address.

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
from sim.radio import CONNECTED_TOL, algebraic_connectivity, pairwise_distances  # noqa: E402


AT_POST_M = 10.0  # m; a relay closer than this to its waypoint stands at its post
TWIN_NEAR_M = 8.0  # m; posts (or relays) this close are twins (the pairs stand TWIN_M = 5.4 m apart)
KINDS = ("driving, post without a twin", "driving, its twin's relay elsewhere", "driving beside its twin",
         "at its post")


def _kinds(relay_xy: np.ndarray, goal_xy: np.ndarray, cut: np.ndarray) -> np.ndarray:
    """Counts `(4,)` of the cut relays `cut` `(W,)` bool by `KINDS`, from the working relays'
    positions and waypoints `(W, 2)`."""
    away = np.hypot(*(goal_xy - relay_xy).T)  # (W,)
    post_gap = pairwise_distances(goal_xy)[1] + np.diag(np.full(len(away), np.inf))  # (W, W)
    out = np.zeros(len(KINDS), dtype=int)
    for i in np.flatnonzero(cut):
        if away[i] <= AT_POST_M:
            out[3] += 1
            continue
        twins = np.flatnonzero(post_gap[i] < TWIN_NEAR_M)
        if not len(twins):
            out[0] += 1
        else:
            out[2 if np.hypot(*(relay_xy[twins] - relay_xy[i]).T).min() < TWIN_NEAR_M else 1] += 1
    return out


def exposure(sc: Scenario) -> tuple[str, np.ndarray, np.ndarray]:
    """(name, counts `(2, 2)`, kinds `(4,)`): rows robust targets / not, columns cut relay-ticks /
    relay-ticks; the cut relays at ticks with 1-robust targets by `KINDS`.

    Read at each planning tick, after it set the waypoints, from the positions it was given (a
    wrapper around `HighLevelController.tick`)."""
    import controllers.high_level as high_level
    from sim.patrol import run_patrol

    counts = np.zeros((2, 2), dtype=int)
    kinds = np.zeros(len(KINDS), dtype=int)
    tick = high_level.HighLevelController.tick

    def counted(hl: high_level.HighLevelController, t: float, task_xy: np.ndarray, relay_xy: np.ndarray,
                *args: object, **kwargs: object) -> high_level.TickResult:
        res = tick(hl, t, task_xy, relay_xy, *args, **kwargs)
        w = np.flatnonzero(hl.available)
        team = np.vstack([task_xy, relay_xy[w]])  # (N + W, 2)
        if len(w) - res.relays_planned <= 0 or algebraic_connectivity(team, hl.cfg.channel) <= CONNECTED_TOL:
            return res
        cut = removal_lambda2(team, len(task_xy) + np.arange(len(w)), hl.cfg.channel) <= CONNECTED_TOL  # (W,)
        counts[0 if res.robust else 1] += (int(cut.sum()), len(w))
        if res.robust:
            kinds[:] += _kinds(relay_xy[w], hl.goal_xy[w], cut)
        return res

    high_level.HighLevelController.tick = counted  # this worker process runs one patrol at a time
    try:
        with tempfile.TemporaryDirectory(prefix="exposure-") as tmp:
            run_patrol(patrol_config(replace(sc, failures=()), Path(tmp)))
    finally:
        high_level.HighLevelController.tick = tick
    return sc.name, counts, kinds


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
    pooled_kinds = np.zeros(len(KINDS), dtype=int)
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        for name, c, k in pool.map(exposure, scenarios):
            pooled += c
            pooled_kinds += k
            print(f"| {name} | {_share(c[0])} | {_share(c[1])} |", flush=True)
    cut = pooled[:, 0].sum()
    print(f"| pooled | {_share(pooled[0])} | {_share(pooled[1])} |")
    if cut:
        print(f"\ncut relay-ticks while the targets were 1-robust (relays in transit): {pooled[0, 0] / cut:.0%}")
    if pooled[0, 0]:
        print(f"\nthose {pooled[0, 0]} cut relays, by kind (driving: more than {AT_POST_M:g} m from the waypoint; "
              f"twins: posts within {TWIN_NEAR_M:g} m):")
        for kind, count in zip(KINDS, pooled_kinds):
            print(f"  {kind}: {count}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
