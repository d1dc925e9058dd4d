"""How fault-tolerant the relay team was, read off a battery's recordings.

A failure breaks the team exactly when the relay that fails is a cut vertex of the team as it
stands. Over a patrol, the share of working relays whose loss keeps the measured team connected
(λ2 without it above the connectivity tolerance) is therefore the chance that one relay failing at
a random moment leaves the team connected. It is read off every planning tick of every recording,
so it measures fault tolerance on failure-free routes, with far less noise than a handful of
scripted failures, whose outcome hangs on which relay happens to fail when.

The battery's *loss-safe relays* column (`PatrolResult.loss_safe_share`) is the first figure below,
counted in the patrol itself; this reads it back from the recordings and adds the others.

Printed per scenario and pooled: that share over the ticks where the plan left a spare (where
fault tolerance is the spares' job) and over all connected ticks; the cut vertices and spares
per working relay; and how many relays stood within `--pair-m` of another one (a shadow at its
post).

    .venv/bin/python -m sim.battery --scenarios sim/scenarios/tuning.toml --out /tmp/tun --record --precision fp32
    .venv/bin/python benchmarks/fault_tolerance.py /tmp/tun [/tmp/other ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.patrol import loss_safe  # noqa: E402
from sim.radio import ChannelModel  # noqa: E402
from sim.recorders.mcap_recorder import T_STATE  # noqa: E402
from sim.recorders.readback import read_mcap  # noqa: E402


@dataclass
class Tally:
    """Counts over relay-ticks (one working relay at one planning tick)."""

    safe: int = 0  # relays whose loss keeps the team connected (ticks with a spare)
    relays: int = 0  # working relays (ticks with a spare)
    cut: int = 0  # cut vertices (ticks with a spare)
    spares: int = 0  # working relays the plan left over (ticks with a spare)
    paired: int = 0  # relays within pair_m of another relay (ticks with a spare)
    safe_all: int = 0  # as `safe`, every connected tick
    relays_all: int = 0

    def add(self, other: Tally) -> None:
        for k in vars(self):
            setattr(self, k, getattr(self, k) + getattr(other, k))


def tally(mcap: Path, pair_m: float) -> Tally:
    """The counts of one recording's `/team/state` ticks."""
    ticks = [json.loads(data) for _, _, data in read_mcap(mcap, {T_STATE}).messages]
    out = Tally()
    if not ticks:
        return out
    channel = ChannelModel(ticks[0]["power_dbm"])
    for s in ticks:
        active = np.asarray(s["relay_active"], dtype=bool)
        relay_xy = np.asarray(s["relay_xy"], dtype=float).reshape(-1, 2)[active]  # (W, 2)
        if not s["connected"] or not len(relay_xy):
            continue
        task_xy = np.asarray(s["task_xy"], dtype=float).reshape(-1, 2)  # (N, 2)
        safe = int(loss_safe([(task_xy, relay_xy)], channel)[0][0])  # the patrol's own count
        out.safe_all += safe
        out.relays_all += len(relay_xy)
        spares = len(relay_xy) - int(s["relays_in_use"])
        if spares <= 0:
            continue
        gap = relay_xy[:, None, :] - relay_xy[None, :, :]
        dist = np.sqrt(np.einsum("abk,abk->ab", gap, gap)) + np.diag(np.full(len(relay_xy), np.inf))  # (W, W)
        out.safe += safe
        out.relays += len(relay_xy)
        out.cut += len(relay_xy) - safe
        out.spares += spares
        out.paired += int(np.sum(dist.min(axis=1) < pair_m))
    return out


def share(a: int, b: int) -> str:
    """a / b to three places, or a dash where b is 0."""
    return f"{a / b:.3f}" if b else "–"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("battery", type=Path, nargs="+", help="a `sim.battery --record` output folder")
    ap.add_argument("--pair-m", type=float, default=8.0, help="m; relays this close count as a pair (default %(default)s)")
    ap.add_argument("--quiet", action="store_true", help="pooled figures only")
    args = ap.parse_args(argv)
    for folder in args.battery:
        files = sorted((folder / "recordings").glob("*.mcap"))
        if not files:
            print(f"error: no recordings in {folder}/recordings/ (run sim.battery with --record)", file=sys.stderr)
            return 2
        pooled = Tally()
        print(f"{folder}: {len(files)} recordings")
        print("  scenario | safe share (spare ticks) | safe share (all) | cut / relay | spare / relay | paired / relay")
        shares = []
        for f in files:
            t = tally(f, args.pair_m)
            pooled.add(t)
            if t.relays:
                shares.append(t.safe / t.relays)
            if not args.quiet:
                print(f"  {f.stem} | {share(t.safe, t.relays)} | {share(t.safe_all, t.relays_all)} | "
                      f"{share(t.cut, t.relays)} | {share(t.spares, t.relays)} | {share(t.paired, t.relays)}")
        mean = f"{np.mean(shares):.3f}" if shares else "–"
        print(f"  pooled | {share(pooled.safe, pooled.relays)} (mean per scenario {mean}) | "
              f"{share(pooled.safe_all, pooled.relays_all)} | {share(pooled.cut, pooled.relays)} | "
              f"{share(pooled.spares, pooled.relays)} | {share(pooled.paired, pooled.relays)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
