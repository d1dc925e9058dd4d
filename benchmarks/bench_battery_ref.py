"""The scenario battery on this code and on an earlier commit, side by side, alternated.

    .venv/bin/python benchmarks/bench_battery_ref.py --ref 7d789e9 --out runs/battery-ref
    .venv/bin/python benchmarks/bench_battery_ref.py --ref HEAD~3 --only fig8-5task-21dBm --duration 60

The earlier commit is checked out into a temporary git worktree; each scenario runs once per
code in its own process (the two runs of a scenario back to back, the order alternating),
two processes at a time by default. Both codes are measured the same way from their
`PatrolResult`: connectivity at planning ticks (what every version records; λ2 over task
robots and the relays each version counts as active), relays in use, the distance relays
drove (from the recorded positions) and the loop's real-time factor; where the code records
it, connectivity at every feasible control step too. Writes `<out>/compare.json` and
`<out>/compare.md`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.battery import DEFAULT_SCENARIOS, Scenario, load_scenarios  # noqa: E402

PROBE = r"""
import json, sys, tempfile
import numpy as np
from sim.patrol import PatrolConfig, run_patrol
sc = json.loads(sys.argv[1])
fails = tuple((int(f.split("@")[0]), float(f.split("@")[1])) for f in sc["failures"])
with tempfile.TemporaryDirectory() as tmp:
    cfg = PatrolConfig(n_task=sc["agents"], n_relay=sc["relays"], power_dbm=sc["power"], seed=sc["seed"],
                       duration=sc["duration"], failures=fails, progress=False, out_dir=tmp, name="probe")
    r = run_patrol(cfg)
d = np.diff(r.relay_xy, axis=0) if len(r.relay_xy) > 1 else np.zeros((0, 0, 2))
out = {"tick_pct": 100.0 * float(np.mean(r.lambda2 > 5e-4)), "relays_in_use": float(np.mean(r.relays_in_use)),
       "relay_km": float(np.sum(np.hypot(d[..., 0], d[..., 1]))) / 1e3, "rtf": r.real_time_factor}
if hasattr(r, "feasible_connected_share"):
    out["control_pct"] = 100.0 * r.feasible_connected_share
print("RESULT " + json.dumps(out))
"""


def run_one(tree: Path, sc: Scenario) -> dict:
    """One scenario on the code in `tree`, in a fresh interpreter."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    p = subprocess.run([sys.executable, "-c", PROBE, json.dumps(asdict(sc))], cwd=tree, env=env,
                       capture_output=True, text=True)
    line = next((ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if line is None:
        return {"error": (p.stderr.strip().splitlines() or ["no output"])[-1]}
    return json.loads(line[7:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", required=True, help="the earlier commit (any git revision)")
    ap.add_argument("--scenarios", type=Path, default=DEFAULT_SCENARIOS)
    ap.add_argument("--only", nargs="+", default=None)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/battery-ref"))
    a = ap.parse_args()
    scenarios = [s for s in load_scenarios(a.scenarios) if not a.only or s.name in a.only]
    if a.duration:
        scenarios = [Scenario(**{**asdict(s), "duration": a.duration}) for s in scenarios]
    a.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "ref"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old), a.ref], check=True,
                       capture_output=True)
        try:
            def both(k_sc: tuple[int, Scenario]) -> dict:
                k, sc = k_sc
                order = [("ref", old), ("this", ROOT)][:: 1 if k % 2 == 0 else -1]
                res = {label: run_one(tree, sc) for label, tree in order}
                print(f"{sc.name}: ref {res['ref']} | this {res['this']}", flush=True)
                return {"name": sc.name, **{f"{lab}_{key}": v for lab in res for key, v in res[lab].items()}}

            with ThreadPoolExecutor(a.workers) as pool:
                rows = list(pool.map(both, enumerate(scenarios)))
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], capture_output=True)
    (a.out / "compare.json").write_text(json.dumps(rows, indent=1) + "\n")
    lines = [f"Battery: this code vs {a.ref} (alternated, {a.workers} at a time)", "",
             "| scenario | ticks connected ref / this | control steps this | relays ref / this | "
             "relay km ref / this | real time ref / this |", "|---|---|---|---|---|---|"]

    def g(r: dict, k: str, fmt: str) -> str:
        return format(r[k], fmt) if k in r else "–"

    for r in rows:
        lines.append(f"| {r['name']} | {g(r, 'ref_tick_pct', '.1f')} / {g(r, 'this_tick_pct', '.1f')} % | "
                     f"{g(r, 'this_control_pct', '.2f')} % | {g(r, 'ref_relays_in_use', '.2f')} / "
                     f"{g(r, 'this_relays_in_use', '.2f')} | {g(r, 'ref_relay_km', '.2f')} / "
                     f"{g(r, 'this_relay_km', '.2f')} | {g(r, 'ref_rtf', '.1f')} / {g(r, 'this_rtf', '.1f')}x |")
    ok = [r for r in rows if "ref_tick_pct" in r and "this_tick_pct" in r]
    if ok:
        def mean(k: str) -> float:
            return sum(r[k] for r in ok) / len(ok)

        lines += ["", f"means over {len(ok)} scenarios: ticks connected {mean('ref_tick_pct'):.1f} / "
                  f"{mean('this_tick_pct'):.1f} %, held at every tick {sum(r['ref_tick_pct'] >= 100 for r in ok)} / "
                  f"{sum(r['this_tick_pct'] >= 100 for r in ok)}, relays {mean('ref_relays_in_use'):.2f} / "
                  f"{mean('this_relays_in_use'):.2f}, relay km {mean('ref_relay_km'):.2f} / {mean('this_relay_km'):.2f}, "
                  f"real time {mean('ref_rtf'):.1f} / {mean('this_rtf'):.1f}x"]
    (a.out / "compare.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {a.out}/compare.md and compare.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
