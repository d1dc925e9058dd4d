"""Where a battery scenario loses connectivity: the plan, or the motion toward it.

Not a benchmark of speed: a diagnostic that runs one scenario of `sim/scenarios/battery.toml` (or `--scenarios FILE`)
with wrappers around the controllers (the patrol itself is unchanged) and prints

- `plans` (default): at every planning tick, whether the plan's waypoints (targets and spare
  posts) connect the task team at the positions the plan was made for, whether the simplest
  placement (every working relay spread over the task team's minimum spanning tree, longest
  hops first) would, and whether the team as it stands is connected. A plan that connects
  while the team does not points at the motion layer, not the planner.
- `guard T0 T1`: between T0 and T1 s, every 0.5 s, the braking guard's candidates (filtered
  command; stretching task robots wait; all task robots wait; the relays slide; they climb; everyone brakes),
  the λ2 each would keep while braking (with the guard's margin) and the one chosen.

    .venv/bin/python benchmarks/diag_motion.py seed107-9task-9dBm-14relay            # ~1 min
    .venv/bin/python benchmarks/diag_motion.py seed113-5task-9dBm-12relay --guard 100 110
    .venv/bin/python benchmarks/diag_motion.py seed954-6task-9dBm-11relay --scenarios sim/scenarios/mixed.toml --guard 60 62
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import tomllib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import controllers.motion as motion  # noqa: E402
import sim.patrol as patrol  # noqa: E402
from controllers import high_level  # noqa: E402
from sim.radio import CONNECTED_TOL, algebraic_connectivity, mst_edges, split_edges  # noqa: E402

BATTERY = Path(__file__).resolve().parents[1] / "sim" / "scenarios" / "battery.toml"


def spread_over_mst(task_xy: np.ndarray, budget: int) -> np.ndarray:
    """`budget` relays `(K, 2)` on the MST edges of `task_xy` `(N, 2)`, each to the edge whose hops are longest."""
    i, j, length = mst_edges(task_xy)
    count = np.zeros(len(length), int)
    for _ in range(budget):
        count[np.argmax(length / (count + 1))] += 1
    return split_edges(task_xy, i, j, count)


def scenario_config(name: str, out: Path, duration: float | None, path: Path = BATTERY) -> patrol.PatrolConfig:
    """The scenario `name` of the scenario file `path` as a PatrolConfig writing into `out`."""
    try:
        scenarios = {s["name"]: s for s in tomllib.loads(path.read_text())["scenario"]}
    except (OSError, tomllib.TOMLDecodeError, KeyError) as exc:
        raise SystemExit(f"diag_motion: cannot read scenarios from {path}: {exc}") from None
    if name not in scenarios:
        raise SystemExit(f"diag_motion: no scenario {name!r} in {path}")
    sc = scenarios[name]
    fails = tuple((int(f.split("@")[0]), float(f.split("@")[1])) for f in sc.get("failures", []))
    return patrol.PatrolConfig(n_task=sc["agents"], n_relay=sc["relays"], power_dbm=sc["power"],
                               duration=duration or sc["duration"], seed=sc.get("seed"), failures=fails,
                               progress=False, out_dir=out, name="diag", overwrite=True)


def plans(cfg: patrol.PatrolConfig) -> None:
    """Per tick: plan connected at its own positions, the MST spread connected, the team connected."""
    rows = []
    tick = high_level.HighLevelController.tick

    def traced(self, t, task_xy, relay_xy, stalled=False):
        res = tick(self, t, task_xy, relay_xy, stalled=stalled)
        w, ch = self.available, self._channel
        lead = self.cfg.task_forecast(t + self.cfg.plan_lead_s) if self.cfg.task_forecast else task_xy
        rows.append((algebraic_connectivity(np.vstack([lead, self.goal_xy[w]]), ch),
                     algebraic_connectivity(np.vstack([lead, spread_over_mst(lead, int(w.sum()))]), ch),
                     algebraic_connectivity(np.vstack([task_xy, relay_xy[w]]), ch)))
        return res

    high_level.HighLevelController.tick = traced
    patrol.run_patrol(cfg)
    r = np.array(rows) > CONNECTED_TOL
    print(f"{len(r)} planning ticks: the plan's waypoints connect the team they were planned for at "
          f"{100 * r[:, 0].mean():.0f} %, every working relay spread over the MST at {100 * r[:, 1].mean():.0f} %, "
          f"the team as it stood at {100 * r[:, 2].mean():.0f} %")
    broken = ~r[:, 2]
    if broken.any():
        print(f"while the team was broken ({broken.sum()} ticks) its plan connected at {100 * r[broken, 0].mean():.0f} %")


def guard(cfg: patrol.PatrolConfig, t0: float, t1: float) -> None:
    """The guard's candidates and choice every 0.5 s between t0 and t1."""
    now = {"t": 0.0}
    choose, step = motion.guarded_choice, patrol._PatrolLoop.control_step
    names = ("filtered", "stretching wait", "all tasks wait", "slide", "climb", "brake")

    def traced(xy, yaw, candidates, channel, cfg_m, dt, broken):
        k = choose(xy, yaw, candidates, channel, cfg_m, dt, broken)
        if t0 <= now["t"] <= t1 and round(now["t"] * 10) % 5 == 0:
            lam = []
            for c in candidates:
                v, om = c() if callable(c) else c
                nxt, nyaw = motion.after_step(xy, yaw, v, om, dt)
                lam.append(motion.stopping_lambda2(nxt, nyaw, v, channel, cfg_m))
            cells = " ".join(f"{names[i] if len(candidates) == len(names) else i}={1e3 * x:.4f}" for i, x in enumerate(lam))
            print(f"t={now['t']:6.1f}  chose {names[k] if len(candidates) == len(names) else k:>15}  λ2 while braking (1e-3): {cells}")
        return k

    def stepped(self, t):
        now["t"] = t
        return step(self, t)

    motion.guarded_choice = traced
    patrol._PatrolLoop.control_step = stepped
    print(f"guard floor {1e3 * 2 * CONNECTED_TOL:.4f}e-3 (λ2 with every distance {cfg.motion.guard_margin_m} m longer)")
    patrol.run_patrol(cfg)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario", help="a scenario name from the scenario file")
    p.add_argument("--scenarios", type=Path, default=BATTERY, help="scenario file (default: sim/scenarios/battery.toml)")
    p.add_argument("--guard", nargs=2, type=float, metavar=("T0", "T1"), help="trace the guard between T0 and T1 s")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if a.guard:
            guard(scenario_config(a.scenario, Path(tmp), a.guard[1], a.scenarios), *a.guard)
        else:
            plans(scenario_config(a.scenario, Path(tmp), None, a.scenarios))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
