"""Write a scenario file for `python -m sim.battery` on routes nothing was tuned on.

With `--seeds`, each route seed gets a random team (3-12 task robots), a power (9-24 dBm), the
relays the task team's MST asks for at its worst moment along the route plus 0-4 (at most 24),
and, for a share of the scenarios, one or two relay failures at random times in 30-150 s. With
`--fig8 K`, K distinct Fig. 8 ring-road patrols instead (2-10 task robots, 12-24 dBm, the MST's
need plus 0-3 relays, one failure in 20-150 s for a share of them). The draw is deterministic
from `--rng`, so a file can be remade from its header.

    .venv/bin/python benchmarks/make_scenarios.py --seeds 951 980 --rng 11 --out sim/scenarios/mixed.toml
    .venv/bin/python benchmarks/make_scenarios.py --fig8 24 --rng 5 --out sim/scenarios/fig8.toml
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.radio import ChannelModel  # noqa: E402
from sim.world.routes import mst_relay_counts_along, routes_for  # noqa: E402

POWERS = (9.0, 12.0, 15.0, 18.0, 21.0, 24.0)  # dBm
MAX_NEED = 16  # relays; a team that needs more at its worst moment is drawn again


def scenario(seed: int, rng: np.random.Generator, fail_share: float, duration: float) -> str:
    """One `[[scenario]]` table on route seed `seed`."""
    for _ in range(50):
        n, power = int(rng.integers(3, 13)), float(rng.choice(POWERS))
        need = int(np.max(mst_relay_counts_along(routes_for(n, seed), ChannelModel(power), duration)))
        if 1 <= need <= MAX_NEED:
            break
    relays = min(need + int(rng.integers(0, 5)), 24)
    failures: list[str] = []
    if rng.random() < fail_share:
        which = rng.choice(relays, size=min(int(rng.integers(1, 3)), relays), replace=False)
        times = np.sort(rng.uniform(30.0, min(150.0, duration), len(which)))
        failures = [f"{int(r)}@{int(t)}" for r, t in zip(which, times)]
    name = f"seed{seed}-{n}task-{int(power)}dBm-{relays}relay" + (f"-fail{len(failures)}" if failures else "")
    return _table(name, n, power, relays, seed, duration, failures, f"need {need}, +{relays - need}")


def _table(name: str, n: int, power: float, relays: int, seed: int | None, duration: float,
           failures: list[str], comment: str) -> str:
    """One `[[scenario]]` table as `sim.battery` reads it (no `seed` line: the Fig. 8 routes)."""
    lines = ["[[scenario]]", f'name = "{name}"', f"agents = {n}", f"power = {power}", f"relays = {relays}"]
    lines += ([] if seed is None else [f"seed = {seed}"]) + [f"duration = {duration}"]
    if failures:
        lines.append("failures = [" + ", ".join(f'"{f}"' for f in failures) + "]")
    return "\n".join(lines + [f"# {comment}"]) + "\n"


def fig8_scenarios(count: int, rng: np.random.Generator, fail_share: float, duration: float) -> list[str]:
    """`count` distinct `[[scenario]]` tables of the Fig. 8 patrol."""
    out: list[str] = []
    names: set[str] = set()
    while len(out) < count:
        n, power = int(rng.integers(2, 11)), float(rng.choice(POWERS[1:]))
        need = int(np.max(mst_relay_counts_along(routes_for(n, None), ChannelModel(power), duration)))
        if need > MAX_NEED:
            continue
        relays = max(1, need + int(rng.integers(0, 4)))
        failures: list[str] = []
        if rng.random() < fail_share and relays > 1:
            failures = [f"{int(rng.integers(0, relays))}@{int(rng.uniform(20.0, min(150.0, duration)))}"]
        name = f"fig8-{n}task-{int(power)}dBm-{relays}relay" + ("-fail1" if failures else "")
        if name in names:
            continue
        names.add(name)
        out.append(_table(name, n, power, relays, None, duration, failures, f"need {need}"))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    kind = p.add_mutually_exclusive_group(required=True)
    kind.add_argument("--seeds", nargs=2, type=int, metavar=("FIRST", "LAST"), help="route seeds, inclusive")
    kind.add_argument("--fig8", type=int, metavar="K", help="K Fig. 8 patrols instead of seeded routes")
    p.add_argument("--rng", type=int, default=0, help="numpy seed of the draw")
    p.add_argument("--fail-share", type=float, default=0.4, help="share of scenarios with relay failures")
    p.add_argument("--duration", type=float, default=180.0, help="s per scenario")
    p.add_argument("--out", type=Path, required=True, help="TOML file to write")
    a = p.parse_args(argv)
    if (a.seeds is not None and a.seeds[1] < a.seeds[0]) or (a.fig8 is not None and not 1 <= a.fig8 <= 100):
        p.error("need FIRST <= LAST, or --fig8 within 1-100")
    if not 0.0 <= a.fail_share <= 1.0 or a.duration < 30.0:
        p.error("need --fail-share within 0-1 and --duration of 30 s or more")
    rng = np.random.default_rng(a.rng)
    made = (f"# Made with `python benchmarks/make_scenarios.py "
            + (f"--seeds {a.seeds[0]} {a.seeds[1]}" if a.seeds is not None else f"--fig8 {a.fig8}")
            + f" --rng {a.rng} --fail-share {a.fail_share:g} --duration {a.duration:g} --out ...`.\n")
    if a.seeds is not None:
        header = (f"# Scenarios on route seeds {a.seeds[0]}-{a.seeds[1]}: 3-12 task robots, 9-24 dBm, 0-4 relays beyond what\n"
                  f"# the task team's MST asks for at its worst moment, relay failures in {a.fail_share:.0%} of them.\n")
        tables = [scenario(s, rng, a.fail_share, a.duration) for s in range(a.seeds[0], a.seeds[1] + 1)]
    else:
        header = (f"# The Fig. 8 ring-road patrol at {a.fig8} other sizes: 2-10 task robots, 12-24 dBm, 0-3 relays beyond\n"
                  f"# what the task team's MST asks for at its worst moment, one relay failure in {a.fail_share:.0%} of them.\n")
        tables = fig8_scenarios(a.fig8, rng, a.fail_share, a.duration)
    header += made + "# \"need\" in a comment is the most relays the task team's MST asks for along the route.\n\n"
    try:
        a.out.write_text(header + "\n".join(tables))
    except OSError as exc:
        p.error(f"cannot write {a.out}: {exc.strerror or exc}")
    print(f"{len(tables)} scenarios in {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
