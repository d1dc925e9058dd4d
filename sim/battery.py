"""`python -m sim.battery`: run a named set of patrol scenarios and tabulate whether the team stayed connected.

Scenarios live in a TOML file users can edit (the default, `sim/scenarios/battery.toml`, is
the project's own acceptance battery); each `[[scenario]]` table names a patrol:

    [[scenario]]
    name = "seed7-6task-15dBm-9relay-fail"
    agents = 6          # task robots
    power = 15.0        # dBm
    relays = 9
    seed = 7            # street loops; leave out for the Fig. 8 ring
    duration = 180.0    # s
    failures = ["2@60"] # relay ID @ time s (optional)

Optional too: `planner` ("convae" / "expert"), `plan_margin` (dB), `filter` (false: no motion
layer), `max_wait`, `forgive_rate` and `reinforce_after` (as `--max-wait`, `--forgive-rate` and
`--reinforce-after` of `sim.patrol`), `reinforce` (false: as `--no-reinforce`), `robust` (false: as
`--no-robust`), `repair` (false: as `--no-repair`), `precision` ("auto" / "fp32" / "bf16").

Scenarios run in parallel in local processes (`--workers`, default the core count) or on a
Ray cluster (`--ray`, `--ray-address`). Each finished scenario is written at once to
`<out>/rows/<name>.json`, so a rerun skips what is done (resumable; a scenario whose table changed,
a row from another commit or other library releases, or a row that holds an error runs again;
`--force` reruns all); then `<out>/battery.json`, `battery.csv` and `battery.md` hold the table,
the last naming the commit, libraries and CPU the rows ran with (`sim.provenance`: a patrol is
deterministic only within one such environment). Connectivity is
measured at every control step (10 Hz) over the task robots and the working relays, and
counted only where the working relays can connect the team at all (`sim.patrol.can_connect`)
and outside the break after a relay failure that left no spare (`PatrolResult.excused`; each
failure's break is reported in the last column, and `connected_with_excused_pct` in the JSON and
CSV counts those steps too).

Exit status: 0 every scenario held 100 % of its feasible control steps, 1 some did not,
2 bad input.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import signal
import sys
import tempfile
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

import numpy as np

from controllers.drive import DriveConfig
from controllers.limits import check_robot_count
from controllers.motion import MotionConfig
from controllers.planner import PRECISIONS
from sim.provenance import describe, environment, same_environment
from sim.radio import check_power
from sim.workers import (RayUnavailable, ignore_further_interrupts, interrupt_in, quiet_worker, ray_map,
                         sigterm_as_interrupt, stop_workers)
from sim.version import add_version_flag

if TYPE_CHECKING:  # sim.patrol imports torch and mujoco: a worker imports it when it runs a scenario
    from sim.patrol import PatrolConfig

DEFAULT_SCENARIOS = Path(__file__).resolve().parent / "scenarios" / "battery.toml"


class BatteryError(Exception):
    """Bad scenario file or arguments: one line on stderr, exit status 2."""


@dataclass(frozen=True)
class Scenario:
    """One patrol of the battery (the fields of a `[[scenario]]` table)."""

    name: str
    agents: int = 5
    power: float = 21.0  # dBm
    relays: int = 5
    seed: int | None = None  # None: the Fig. 8 ring
    duration: float = 180.0  # s
    failures: tuple[str, ...] = ()  # "ID@T"
    planner: str = "convae"
    plan_margin: float = 2.0  # dB
    filter: bool = True  # the connectivity filter of the motion layer
    max_wait: float = MotionConfig.max_lag_s  # s a task robot waits for its relays at most (`--max-wait`)
    forgive_rate: float = MotionConfig.forgive_rate  # s of delay forgiven per s driven on schedule (`--forgive-rate`)
    # spares reinforce a team that waited this long for a stuck relay (`--reinforce-after`, `--no-reinforce`);
    # the same defaults as PatrolConfig's (a test holds them equal: sim.patrol is not imported here)
    reinforce: bool = True
    reinforce_after: float = 10.0  # s
    robust: bool = True  # 1-robust targets while the working relays allow (`--no-robust`)
    repair: bool = True  # a broken team's relays close the gap by the shortest moves (`--no-repair`)
    # ConvAE inference: "auto" (bf16 and the full model where the CPU has bf16 units), "fp32" (the
    # distilled model on ONNX Runtime: what other CPUs run) or "bf16"
    precision: str = "auto"


@dataclass
class Row:
    """What one scenario measured (one line of the table)."""

    name: str
    agents: int
    power: float
    relays: int
    seed: int | None
    failures: str
    duration: float
    connected_pct: float  # % of counted control steps (feasible, not excused) with λ2 > 5e-4
    feasible_steps: int  # counted control steps
    infeasible_pct: float  # % of control steps the working relays could not connect the team
    break_steps: int  # counted control steps with λ2 <= 5e-4
    longest_break_s: float
    min_lambda2: float  # over counted control steps
    relays_in_use: float  # mean planned relays per planning tick
    relay_km: float  # distance all relays drove together
    real_time_factor: float
    robot_contacts: int  # pose samples with a robot-robot contact
    max_task_lag_s: float = 0.0  # the most a task robot ran behind its timetable, yielding to its relays
    final_task_lag_s: float = 0.0  # the most a task robot was behind at the end
    # per failure: "relay@t:break_s" (+ "*" where a spare was left; + "(Dm)" after a break: the
    # nearest working relay stood D m from the failed one)
    failure_breaks: str = ""
    # % of control steps in breaks after failures that left no spare (`PatrolResult.excused`), not counted
    excused_pct: float = 0.0
    connected_with_excused_pct: float = 100.0  # % of feasible control steps connected, excused ones included
    robust_pct: float = 0.0  # % of planning ticks whose targets survived the loss of any one relay (1-robust)
    # % of the working relays whose loss would have left the team as it stood connected, over the planning
    # ticks with a spare and a connected team (`PatrolResult.loss_safe_share`; nan: no such tick)
    loss_safe_pct: float = float("nan")
    extra: dict[str, Any] = field(default_factory=dict)


def _failure(text: str, relays: int, where: str) -> tuple[int, float]:
    rid, sep, when = str(text).partition("@")
    try:
        r, t = int(rid), float(when)
    except ValueError:
        raise BatteryError(f"{where}: failure {text!r} must be ID@T, e.g. 2@60") from None
    if not sep or r < 0 or r >= relays or not math.isfinite(t) or t < 0:
        raise BatteryError(f"{where}: failure {text!r} needs 0 <= ID < {relays} relays and T >= 0 s")
    return r, t


# what each `[[scenario]]` key must hold, as TOML gives it (a whole number is a float too)
_KEY_TYPES: dict[str, tuple[type, ...]] = {
    "name": (str,), "agents": (int,), "power": (int, float), "relays": (int,), "seed": (int,),
    "duration": (int, float), "failures": (list,), "planner": (str,), "plan_margin": (int, float),
    "filter": (bool,), "max_wait": (int, float), "forgive_rate": (int, float), "precision": (str,),
    "reinforce": (bool,), "reinforce_after": (int, float), "robust": (bool,), "repair": (bool,),
}
_TYPE_WORDS = {str: "a string", int: "a whole number", float: "a number", bool: "true or false", list: "a list"}


def _check_types(row: dict[str, Any], where: str) -> None:
    """BatteryError naming the first key whose value has the wrong type (TOML's bool is no number)."""
    for key, value in row.items():
        want = _KEY_TYPES[key]
        ok = isinstance(value, want) and not (isinstance(value, bool) and bool not in want)
        if key == "failures" and ok:
            ok = all(isinstance(f, str) for f in value)
        if not ok:
            words = "a number" if want == (int, float) else _TYPE_WORDS[want[0]]
            words += " of \"ID@T\" strings" if key == "failures" else ""
            raise BatteryError(f"{where}: {key} must be {words}, got {value!r}")


def load_scenarios(path: Path) -> list[Scenario]:
    """The scenarios of a TOML file (`[[scenario]]` tables), checked; BatteryError names what to fix."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BatteryError(f"scenario file {path} not found") from None
    except OSError as exc:  # a folder, no permission
        raise BatteryError(f"scenario file {path} cannot be read: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise BatteryError(f"scenario file {path} is not valid TOML: {exc}") from None
    rows = data.get("scenario")
    if not isinstance(rows, list) or not rows:
        raise BatteryError(f"scenario file {path} has no [[scenario]] tables")
    known = set(Scenario.__dataclass_fields__)
    out, names = [], set()
    for i, row in enumerate(rows):
        where = f"{path} scenario {i + 1}"
        unknown = set(row) - known
        if unknown:
            raise BatteryError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(known)})")
        if "name" not in row:
            raise BatteryError(f"{where}: every scenario needs a name")
        _check_types(row, where)
        try:
            sc = Scenario(**{**row, "failures": tuple(row.get("failures", ()))})
        except TypeError as exc:
            raise BatteryError(f"{where}: {exc}") from None
        if sc.name in names or not sc.name or Path(sc.name).name != sc.name:
            raise BatteryError(f"{where}: name {sc.name!r} must be unique and a plain file name")
        names.add(sc.name)
        if sc.agents < 2 or sc.relays < 0 or not (sc.duration > 0 and math.isfinite(sc.duration)):
            raise BatteryError(f"{where}: needs agents >= 2, relays >= 0 and a positive duration")
        if sc.planner not in ("convae", "expert"):
            raise BatteryError(f"{where}: planner must be convae or expert, got {sc.planner!r}")
        if sc.seed is not None and not 0 <= sc.seed < 2**32:
            raise BatteryError(f"{where}: seed must be between 0 and 2**32 - 1, got {sc.seed}")
        try:
            check_power(sc.power)
        except ValueError as exc:
            raise BatteryError(f"{where}: {exc}") from None
        if not (0.0 <= sc.max_wait and 0.0 <= sc.forgive_rate <= 10.0):
            raise BatteryError(f"{where}: max_wait must be 0 s or more (inf: no limit) and forgive_rate within "
                               f"0-10 s per s")
        if not 0.0 <= sc.reinforce_after <= 3600.0:
            raise BatteryError(f"{where}: reinforce_after must be within 0-3600 s, got {sc.reinforce_after}")
        try:
            check_robot_count(sc.agents, sc.relays)
        except ValueError as exc:
            raise BatteryError(f"{where}: {exc}") from None
        for f in sc.failures:
            _failure(f, sc.relays, where)
        if sc.precision not in PRECISIONS:
            raise BatteryError(f"{where}: precision must be one of {', '.join(PRECISIONS)}, got {sc.precision!r}")
        out.append(sc)
    return out


def run_scenario(sc: Scenario, record_dir: str | None = None) -> Row:
    """Run one scenario's patrol (recordings to `record_dir`, else a scratch folder) and measure it.

    A scenario that raises becomes a row with `extra["error"]` (and 0 % connected), so one bad
    scenario never costs the others' results. Every row carries the scenario it measured
    (`extra["scenario"]`), so that a resumed battery reruns a scenario whose table changed, and
    the environment it ran in (`extra["environment"]`: `sim.provenance.environment`)."""
    try:
        row = _measure(sc, record_dir)
    except Exception as exc:  # noqa: BLE001 (reported in the row and the table)
        row = Row(name=sc.name, agents=sc.agents, power=sc.power, relays=sc.relays, seed=sc.seed,
                   failures=" ".join(sc.failures), duration=sc.duration, connected_pct=0.0, feasible_steps=0,
                   infeasible_pct=float("nan"), break_steps=0, longest_break_s=float("nan"),
                   min_lambda2=float("nan"), relays_in_use=float("nan"), relay_km=float("nan"),
                   real_time_factor=float("nan"), robot_contacts=0,
                   extra={"error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"})
    row.extra["scenario"] = scenario_key(sc)
    row.extra["environment"] = environment()
    return row


def scenario_key(sc: Scenario) -> dict[str, Any]:
    """`sc`'s fields as they read back from a row's JSON (tuples as lists)."""
    return json.loads(json.dumps(asdict(sc)))


def patrol_config(sc: Scenario, out_dir: Path) -> PatrolConfig:
    """The patrol scenario `sc` describes, recorded under `out_dir`, in one process (a battery
    worker takes a core already)."""
    from sim.patrol import PatrolConfig

    failures = tuple(_failure(f, sc.relays, sc.name) for f in sc.failures)
    return PatrolConfig(n_task=sc.agents, n_relay=sc.relays, power_dbm=sc.power, duration=sc.duration,
                        seed=sc.seed, planner=sc.planner, plan_margin_db=sc.plan_margin, failures=failures,
                        reinforce=sc.reinforce, reinforce_after_s=float(sc.reinforce_after), robust=sc.robust,
                        repair=sc.repair,
                        motion=MotionConfig(enabled=sc.filter, task_yield=sc.max_wait > 0, max_lag_s=sc.max_wait,
                                            forgive_rate=sc.forgive_rate), progress=False, precision=sc.precision,
                        out_dir=out_dir, name=sc.name, record_process=False, plan_process=False)


def _measure(sc: Scenario, record_dir: str | None) -> Row:
    """`run_scenario` without the error row."""
    from sim.patrol import run_patrol

    with tempfile.TemporaryDirectory(prefix="battery-") as scratch:
        res = run_patrol(patrol_config(sc, Path(record_dir or scratch)))
    if res.interrupted:  # a cut-short patrol is no result: the scenario reruns next time
        raise KeyboardInterrupt(res.interrupted)
    ok = res.counted  # feasible, and not a break after a failure that left no spare
    bad = ok & (res.ctrl_lambda2 <= 5e-4)
    feasible = res.ctrl_feasible
    with_excused = 100.0 * float(np.mean(res.ctrl_lambda2[feasible] > 5e-4)) if feasible.any() else 100.0
    return Row(
        name=sc.name, agents=sc.agents, power=sc.power, relays=sc.relays, seed=sc.seed,
        failures=" ".join(sc.failures), duration=sc.duration,
        connected_pct=100.0 * res.feasible_connected_share, feasible_steps=int(ok.sum()),
        infeasible_pct=100.0 * res.infeasible_share, excused_pct=100.0 * res.excused_share,
        connected_with_excused_pct=with_excused,
        break_steps=int(bad.sum()),
        longest_break_s=_longest_run(bad) * res.config.ctrl_dt,
        min_lambda2=float(res.ctrl_lambda2[ok].min()) if ok.any() else float("nan"),
        relays_in_use=float(np.mean(res.relays_in_use)), relay_km=res.relay_distance / 1e3,
        real_time_factor=res.real_time_factor, robot_contacts=int(res.robot_contacts),
        max_task_lag_s=res.max_task_lag, final_task_lag_s=float(np.max(res.final_task_lag, initial=0.0)),
        robust_pct=100.0 * res.robust_ticks / max(len(res.times), 1), loss_safe_pct=100.0 * res.loss_safe_share,
        failure_breaks=" ".join(f"{fb.relay}@{fb.t:g}:{fb.break_s:.1f}s{'*' if fb.spare_left else ''}"
                                + ("" if fb.break_s == 0 or math.isnan(fb.nearest_m) else f"({fb.nearest_m:.0f}m)")
                                for fb in res.failure_breaks),
    )


def _longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True in a bool array."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))  # starts, ends alternate
    return int(np.max(edges[1::2] - edges[::2])) if len(edges) else 0


def _run_local(todo: list[Scenario], workers: int, record_dir: str | None) -> Iterator[Row]:
    if workers <= 1:
        for sc in todo:
            yield run_scenario(sc, record_dir)
        return
    pool = ProcessPoolExecutor(max_workers=workers, initializer=quiet_worker)
    try:  # run_scenario reports its own errors; what reaches here is an interrupt or a dead worker
        yield from (fut.result() for fut in as_completed([pool.submit(run_scenario, sc, record_dir) for sc in todo]))
    except BaseException:  # Ctrl-C, SIGTERM, a dead worker, the caller giving up: stop what still runs
        stop_workers(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_ray(todo: list[Scenario], address: str | None, record_dir: str | None) -> Iterator[Row]:
    try:
        results = ray_map(run_scenario, [(sc, record_dir) for sc in todo], address)
    except ImportError:
        raise BatteryError("--ray needs the 'cluster' extra: pip install 'relaynet[cluster]'") from None
    try:
        yield from (row for _, row in results)
    except RayUnavailable as exc:
        raise BatteryError(f"--ray: {exc}") from None


COLUMNS = ("name", "agents", "power", "relays", "failures", "connected_pct", "infeasible_pct", "longest_break_s",
           "min_lambda2", "relays_in_use", "relay_km", "real_time_factor", "robot_contacts")


def _pct(r: Row) -> str:
    """The table's connected cell: a percentage, or – where no control step was feasible (nothing to judge)."""
    return "– (no feasible step)" if r.feasible_steps == 0 else f"{r.connected_pct:.2f} %"


def _min_lambda2(r: Row) -> str:
    """The table's min λ2 cell: – where no control step was counted."""
    return "–" if math.isnan(r.min_lambda2) else f"{r.min_lambda2:.2g}"


def write_tables(rows: list[Row], out: Path) -> dict[str, Path]:
    """battery.json (every field), battery.csv and battery.md (the table) under `out`."""
    rows = sorted(rows, key=lambda r: r.name)
    paths = {"json": out / "battery.json", "csv": out / "battery.csv", "md": out / "battery.md"}
    paths["json"].write_text(json.dumps([asdict(r) for r in rows], indent=1) + "\n")
    with open(paths["csv"], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[k for k in asdict(rows[0]) if k != "extra"], extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(asdict(r))
    held = sum(r.connected_pct >= 100.0 for r in rows)
    vacuous = sum(r.feasible_steps == 0 and "error" not in r.extra for r in rows)
    lines = [f"{held} of {len(rows)} scenarios connected at 100 % of their feasible control steps (10 Hz)"
             + (f"; {vacuous} of them had no feasible step to judge (–)" if vacuous else "") + ".", "",
             "| scenario | task | dBm | relays | failures | connected (feasible steps) | infeasible | longest break | "
             "min λ2 | relays in use | relay km | task delay (max / end) | real time | contacts | loss-safe relays | "
             "breaks after failures |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r.extra:
            lines.append(f"| {r.name} | {r.agents} | {r.power:g} | {r.relays} | {r.failures or '–'} | "
                         f"error: {r.extra['error']} | | | | | | | | | | |")
            continue
        lines.append(f"| {r.name} | {r.agents} | {r.power:g} | {r.relays} | {r.failures or '–'} | "
                     f"{_pct(r)} | {r.infeasible_pct:.1f} % | {r.longest_break_s:.1f} s | {_min_lambda2(r)} | "
                     f"{r.relays_in_use:.2f} | {r.relay_km:.2f} | "
                     f"{r.max_task_lag_s:.1f} / {r.final_task_lag_s:.1f} s | {r.real_time_factor:.1f}x | {r.robot_contacts} | "
                     f"{_loss_safe(r)} | {r.failure_breaks or '–'} |")
    lines += ["", "Loss-safe relays: of the working relays at planning ticks with a spare (the team connected), "
              "the share whose loss would have left the team as it stood connected, i.e. the chance that a relay "
              "failing at a random such moment is no break (– where no tick had a spare); over the rows "
              f"with such ticks, mean {_mean_loss_safe(rows)}.",
              "", "Breaks after failures: `relay@t:s`, how long the team stayed disconnected after relay `relay` "
              "failed at `t` s (0.0s: it stayed connected); `*`: as many relays worked after it as the plan used; "
              f"`(Dm)`: the nearest working relay stood D m from the failed one (at {DriveConfig().max_speed:g} m/s, "
              f"the relays' top speed while the team is broken, D / {DriveConfig().max_speed:g} s away). "
              "The break after a failure without `*` (no spare was left) is not counted in the connected column; "
              "counted, it gives: " + (", ".join(f"{r.name} {r.connected_with_excused_pct:.2f} %" for r in rows
                                                  if r.excused_pct > 0) or "no change") + "."]
    lines += ["", *_environment_lines(rows)]
    paths["md"].write_text("\n".join(lines) + "\n")
    return paths


def _loss_safe(r: Row) -> str:
    """A row's loss-safe share for the table, or a dash where it had no tick with a spare."""
    return "–" if math.isnan(r.loss_safe_pct) else f"{r.loss_safe_pct:.1f} %"


def _mean_loss_safe(rows: list[Row]) -> str:
    """The mean loss-safe share over the rows that have one (a dash where none has)."""
    vals = [r.loss_safe_pct for r in rows if not math.isnan(r.loss_safe_pct) and "error" not in r.extra]
    return f"{sum(vals) / len(vals):.1f} % ({len(vals)} rows)" if vals else "–"


def _environment_lines(rows: list[Row]) -> list[str]:
    """Where the rows ran (`sim.provenance.describe`), one line per environment with its row count:
    rows compare like with like only within one."""
    envs: dict[str, int] = {}
    for r in rows:
        env = r.extra.get("environment")
        key = describe(env) if env else "an environment it did not record"
        envs[key] = envs.get(key, 0) + 1
    if len(envs) == 1:
        return [f"Run with {next(iter(envs))}."]
    return [f"Rows from {len(envs)} environments (rows compare only within one; `--force` reruns every row here):",
            "", *(f"- {n} row{'s' if n > 1 else ''}: {key}" for key, n in envs.items())]


def run_battery(scenarios: list[Scenario], out: Path, workers: int = 0, force: bool = False,
                use_ray: bool = False, ray_address: str | None = None, record: bool = False,
                progress: bool = True) -> list[Row]:
    """Run the scenarios not yet in `<out>/rows/` (all with `force`), then write the tables.

    A row counts as done only for the scenario it measured, with the code and libraries this
    process has (`sim.provenance.same_environment`), and never when it holds an error: a scenario
    edited in its file, a row from another commit or another MuJoCo, NumPy, ... release, or one
    that failed (e.g. on a bug since fixed), runs again."""
    from sim.recorders import writable_dir

    rows_dir = out / "rows"
    try:
        writable_dir(rows_dir)
    except OSError as exc:
        raise BatteryError(f"--out {out}: {exc}") from None
    record_dir = str(out / "recordings") if record else None
    if record_dir:
        os.makedirs(record_dir, exist_ok=True)
    done: dict[str, Row] = {}
    wanted = {sc.name for sc in scenarios}
    for p in rows_dir.glob("*.json"):
        try:
            row = Row(**json.loads(p.read_text()))
        except (ValueError, TypeError):
            continue  # a torn row is rerun
        if row.name in wanted and not force and "error" not in row.extra:
            done[row.name] = row
    keys = {sc.name: scenario_key(sc) for sc in scenarios}
    here = environment()
    done = {name: row for name, row in done.items()
            if row.extra.get("scenario") == keys[name] and same_environment(row.extra.get("environment"), here)}
    todo = [sc for sc in scenarios if sc.name not in done]
    workers = workers or (os.cpu_count() or 1)
    bar = _bar(len(scenarios), len(done), progress)
    results = (_run_ray(todo, ray_address, record_dir) if use_ray or ray_address
               else _run_local(todo, min(workers, max(len(todo), 1)), record_dir))
    try:
        for row in results:
            tmp = rows_dir / f".{row.name}.tmp"
            tmp.write_text(json.dumps(asdict(row)))
            os.replace(tmp, rows_dir / f"{row.name}.json")
            done[row.name] = row
            bar.set_postfix_str(f"{row.name}: {row.connected_pct:.1f} %", refresh=False)
            bar.update(1)
    finally:
        bar.close()
    rows = [done[sc.name] for sc in scenarios if sc.name in done]
    write_tables(rows, out)
    return rows


def _bar(total: int, initial: int, progress: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="scenario", desc="battery", disable=not progress,
                dynamic_ncols=True)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(prog="python -m sim.battery", description=__doc__.split("\n\n")[0],
                                epilog="exit status: 0 every scenario connected at 100 % of its feasible control "
                                       "steps, 1 some were not, 2 bad input")
    add_version_flag(p)
    p.add_argument("--scenarios", type=Path, default=DEFAULT_SCENARIOS,
                   help="TOML file of [[scenario]] tables (default: the project's battery, sim/scenarios/battery.toml)")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="run only these scenarios")
    p.add_argument("--duration", type=float, default=None, help="override every scenario's duration (s)")
    p.add_argument("--out", type=Path, default=Path("battery"), help="output folder (default battery/)")
    p.add_argument("--workers", type=int, default=0, help="local worker processes (default 0: the core count)")
    p.add_argument("--ray", action="store_true", help="run on a local Ray instance (needs the 'cluster' extra)")
    p.add_argument("--ray-address", default=None, help="run on this Ray cluster")
    p.add_argument("--force", action="store_true", help="rerun scenarios already in <out>/rows/ (without it, a row is reused only for "
                        "the scenario it measured and only if it holds no error)")
    p.add_argument("--record", action="store_true", help="keep each patrol's .rrd and .mcap in <out>/recordings/")
    p.add_argument("--no-filter", action="store_true", help="every scenario without the connectivity filter")
    p.add_argument("--precision", choices=PRECISIONS, default=None,
                   help="every scenario's ConvAE precision (fp32: the distilled model on ONNX Runtime, what a "
                        "CPU without bf16 units runs; default: each scenario's own, auto)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (0 all held, 1 some broke, 2 bad input, 130 / 143 stopped
    by SIGINT / SIGTERM: the finished scenarios are kept)."""
    a = build_parser().parse_args(argv)
    old = signal.signal(signal.SIGTERM, sigterm_as_interrupt)
    try:
        if a.workers < 0:
            raise BatteryError(f"--workers must be >= 0, got {a.workers}")
        scenarios = load_scenarios(a.scenarios)
        if a.only:
            missing = set(a.only) - {s.name for s in scenarios}
            if missing:
                raise BatteryError(f"--only: no scenarios named {sorted(missing)} in {a.scenarios}")
            scenarios = [s for s in scenarios if s.name in a.only]
        if a.duration is not None:
            if not (a.duration > 0 and math.isfinite(a.duration)):
                raise BatteryError(f"--duration must be a positive number of seconds, got {a.duration:g}")
            scenarios = [Scenario(**{**asdict(s), "duration": a.duration}) for s in scenarios]
        if a.no_filter:
            scenarios = [Scenario(**{**asdict(s), "filter": False}) for s in scenarios]
        if a.precision is not None:
            scenarios = [Scenario(**{**asdict(s), "precision": a.precision}) for s in scenarios]
        t0 = time.perf_counter()
        rows = run_battery(scenarios, a.out, a.workers, a.force, a.ray, a.ray_address, a.record, not a.no_progress)
    except BatteryError as exc:
        print(f"sim.battery: error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, SystemError) as exc:
        stop = interrupt_in(exc)
        if stop is None:
            raise
        exc = stop
        ignore_further_interrupts()
        kept = len(list((a.out / "rows").glob("*.json")))
        print(f"sim.battery: interrupted by {str(exc) or 'SIGINT'}; {kept} finished scenarios are kept in {a.out}/rows/ "
              f"(the same command goes on from them)", file=sys.stderr)
        return 143 if str(exc) == "SIGTERM" else 130
    finally:
        signal.signal(signal.SIGTERM, old)
    held = sum(r.connected_pct >= 100.0 for r in rows)
    print((a.out / "battery.md").read_text(), end="")
    print(f"{held} of {len(rows)} held; {time.perf_counter() - t0:.0f} s; tables in {a.out}/battery.md, "
          f"battery.csv, battery.json")
    return 0 if held == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
