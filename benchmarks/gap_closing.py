"""How far the relays must drive to close each failure's gap, read off a battery's recordings.

For every failure that broke the team in a battery run with `--record`, the team just after the
failure (the first `/team/poses` sample 0.1 s later) is handed to `controllers.repair.reconnect`:
printed are the break the run had, and the longest move the shortest-move configuration asks of
a relay, as metres and as seconds at the relays' 5 m/s (the least a break could last that way).
Not a benchmark of speed: a diagnostic of what `HighLevelConfig.repair` can buy.

    .venv/bin/python -m sim.battery --scenarios sim/scenarios/mixed2.toml --out /tmp/m2 --record --precision fp32
    .venv/bin/python benchmarks/gap_closing.py /tmp/m2
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers.motion import MotionConfig  # noqa: E402
from controllers.repair import reconnect  # noqa: E402
from sim.radio import ChannelModel, algebraic_connectivity  # noqa: E402
from sim.recorders.readback import read_team_poses  # noqa: E402

BREAK = re.compile(r"(\d+)@([\d.]+):([\d.]+)s(\*?)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path, nargs="+", help="battery output folders run with --record")
    args = p.parse_args(argv)
    speed = MotionConfig().max_speed
    print("| scenario | failure | break | spare left | longest move | at 5 m/s | λ2 after | ms |")
    print("|---|---|---|---|---|---|---|---|")
    for run in args.runs:
        rows = json.loads((run / "battery.json").read_text())
        for row in rows:
            breaks = [m for m in BREAK.finditer(row["failure_breaks"]) if float(m.group(3)) > 0]
            if not breaks:
                continue
            mcap = run / "recordings" / f"{row['name']}.mcap"
            if not mcap.exists():
                print(f"error: {mcap} missing: run the battery with --record", file=sys.stderr)
                return 2
            poses, channel = read_team_poses(mcap), ChannelModel(row["power"])
            for m in breaks:
                t = float(m.group(2))
                p0 = min(poses, key=lambda q: abs(q["t"] - t - 0.1))
                task = np.array(p0["task_xy"])
                relay = np.array(p0["relay_xy"])[np.array(p0["relay_active"], dtype=bool)]
                t0 = time.perf_counter()
                fixed = reconnect(task, relay, channel)
                ms = 1e3 * (time.perf_counter() - t0)
                if fixed is None:
                    move = lam = "none"
                    secs = "-"
                else:
                    d = float(np.hypot(*(fixed - relay).T).max())
                    move, secs = f"{d:.1f} m", f"{d / speed:.1f} s"
                    lam = f"{algebraic_connectivity(np.vstack([task, fixed]), channel):.4f}"
                print(f"| {row['name']} | relay {m.group(1)} at {t:g} s | {float(m.group(3)):.1f} s | "
                      f"{'yes' if m.group(4) else 'no'} | {move} | {secs} | {lam} | {ms:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
