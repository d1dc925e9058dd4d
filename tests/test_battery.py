"""The scenario battery: a scenario file, parallel runs, resumable rows and the tables."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from sim import battery
from sim.provenance import describe, environment

SHORT = """
[[scenario]]
name = "fig8"
duration = 20.0

[[scenario]]
name = "loop-4task-15dBm"
agents = 4
power = 15.0
relays = 6
seed = 31
duration = 20.0

[[scenario]]
name = "loop-fail"
agents = 3
power = 18.0
relays = 4
seed = 44
duration = 20.0
failures = ["1@8"]
"""


def test_a_short_battery_holds_and_writes_its_tables(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "short.toml"
    spec.write_text(SHORT)
    out = tmp_path / "out"
    code = battery.main(["--scenarios", str(spec), "--out", str(out), "--workers", "2", "--no-progress"])
    text = capsys.readouterr().out
    assert code == 0, text
    rows = json.loads((out / "battery.json").read_text())
    assert [r["name"] for r in rows] == ["fig8", "loop-4task-15dBm", "loop-fail"]
    assert all(r["connected_pct"] == 100.0 and r["feasible_steps"] > 0 and r["real_time_factor"] > 0 for r in rows)
    assert all(0.0 <= r["robust_pct"] <= 100.0 for r in rows)
    assert (out / "battery.csv").read_text().count("\n") == 4
    table = (out / "battery.md").read_text()
    assert "3 of 3 scenarios connected" in table
    # each row says what it ran with, and so does the table (a patrol repeats only there)
    env = environment()
    assert all(r["extra"]["environment"] == env for r in rows)
    assert f"Run with {describe(env)}." in table and f"mujoco {env['mujoco']}" in table
    # resumable: a second run finds every row and runs nothing
    mtime = (out / "rows" / "fig8.json").stat().st_mtime_ns
    assert battery.main(["--scenarios", str(spec), "--out", str(out), "--no-progress"]) == 0
    assert (out / "rows" / "fig8.json").stat().st_mtime_ns == mtime


def test_a_resumed_battery_reruns_edited_and_failed_scenarios(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A finished row is reused only for the scenario it measured and only if it holds no error."""
    ran: list[tuple[str, float]] = []

    def measure(sc, record_dir):  # noqa: ANN001, ANN202
        ran.append((sc.name, sc.power))
        if sc.name == "bad" and len(ran) <= 2:
            raise RuntimeError("a bug, fixed before the rerun")
        return battery.Row(name=sc.name, agents=sc.agents, power=sc.power, relays=sc.relays, seed=sc.seed,
                           failures="", duration=sc.duration, connected_pct=100.0, feasible_steps=1,
                           infeasible_pct=0.0, break_steps=0, longest_break_s=0.0, min_lambda2=0.1,
                           relays_in_use=1.0, relay_km=0.0, real_time_factor=1.0, robot_contacts=0)

    monkeypatch.setattr(battery, "_measure", measure)
    spec, out = tmp_path / "s.toml", tmp_path / "out"
    spec.write_text("[[scenario]]\nname = 'a'\npower = 21.0\n[[scenario]]\nname = 'bad'\n")
    args = ["--scenarios", str(spec), "--out", str(out), "--workers", "1", "--no-progress"]
    assert battery.main(args) == 1  # 'bad' raised: its row holds the error
    assert battery.main(args) == 0 and ran[2:] == [("bad", 21.0)]  # only the failed one again
    spec.write_text("[[scenario]]\nname = 'a'\npower = 18.0\n[[scenario]]\nname = 'bad'\n")
    assert battery.main(args) == 0 and ran[3:] == [("a", 18.0)]  # the edited one again
    assert battery.main(args) == 0 and len(ran) == 4  # nothing left to run
    # a row made with another MuJoCo release, or one that does not say, is another run's: again
    row_a, row_bad = out / "rows" / "a.json", out / "rows" / "bad.json"
    edited = json.loads(row_a.read_text())
    edited["extra"]["environment"]["mujoco"] = "0.0.1"
    row_a.write_text(json.dumps(edited))
    old = json.loads(row_bad.read_text())
    del old["extra"]["environment"]
    row_bad.write_text(json.dumps(old))
    assert battery.main(args) == 0 and sorted(ran[4:]) == [("a", 18.0), ("bad", 21.0)]
    assert battery.main(args) == 0 and len(ran) == 6
    # the CPU is reported, not compared: a cluster's rows stay done
    edited = json.loads(row_a.read_text())
    edited["extra"]["environment"]["cpu"] = "another CPU (avx512f, bf16 units)"
    row_a.write_text(json.dumps(edited))
    assert battery.main(args) == 0 and len(ran) == 6
    table = (out / "battery.md").read_text()
    assert "Rows from 2 environments" in table and "1 row: " in table and "another CPU" in table


def test_the_edge_case_set_runs_every_row(tmp_path: Path) -> None:
    """`sim/scenarios/edge.toml` (two robots, no relay, every relay failing, failures at t = 0, ...):
    every row finishes without an error and holds its feasible steps, and task robots do not stand
    waiting for relays that cannot connect them: none left (at most the 5 s before the last
    failure), or twelve at 0 dBm where the team needs ~27."""
    out = tmp_path / "edge"
    spec = Path(battery.__file__).parent / "scenarios" / "edge.toml"
    assert battery.main(["--scenarios", str(spec), "--out", str(out), "--duration", "20", "--no-progress",
                         "--workers", "2", "--precision", "fp32"]) == 0
    rows = {r["name"]: r for r in json.loads((out / "battery.json").read_text())}
    assert len(rows) == len(battery.load_scenarios(spec)) and not any(r["extra"].get("error") for r in rows.values())
    assert rows["fig8-24dBm-0relay"]["final_task_lag_s"] < 1.0
    assert rows["all-relays-fail"]["final_task_lag_s"] < 10.5  # waited while relays 0 and 1 still worked
    assert rows["quiet-0dBm-12relay"]["max_task_lag_s"] < 1.0
    assert "– (no feasible step)" in (out / "battery.md").read_text()


def test_a_scenario_with_no_feasible_step_reads_as_nothing_to_judge(tmp_path: Path) -> None:
    """A row whose working relays could never connect the team has no step to judge: its table cell
    says so instead of a vacuous 100 %, and the heading counts such rows."""
    def row(name: str, steps: int, pct: float) -> battery.Row:
        return battery.Row(name=name, agents=6, power=9.0, relays=2, seed=1, failures="", duration=10.0,
                           connected_pct=pct, feasible_steps=steps, infeasible_pct=100.0 if steps == 0 else 0.0,
                           break_steps=0, longest_break_s=0.0, min_lambda2=float("nan") if steps == 0 else 0.1,
                           relays_in_use=2.0, relay_km=0.0, real_time_factor=1.0, robot_contacts=0)

    paths = battery.write_tables([row("none", 0, 100.0), row("some", 101, 100.0)], tmp_path)
    text = paths["md"].read_text()
    assert "2 of 2 scenarios connected" in text and "1 of them had no feasible step to judge" in text
    none = next(line for line in text.splitlines() if line.startswith("| none |"))
    assert "– (no feasible step)" in none and "nan" not in none
    some = next(line for line in text.splitlines() if line.startswith("| some |"))
    assert "100.00 %" in some


@pytest.mark.parametrize("text, message", [
    ("[[scenario]]\nagents = 3\n", "needs a name"),
    ("[[scenario]]\nname = 'a'\nrelays = 2\nfailures = ['5@3']\n", "failure '5@3'"),
    ("[[scenario]]\nname = 'a'\nspeed = 3\n", "unknown keys ['speed']"),
    ("[[scenario]]\nname = 'a'\n[[scenario]]\nname = 'a'\n", "must be unique"),
    ("not toml [", "not valid TOML"),
    ("x = 1\n", "no [[scenario]] tables"),
    ("[[scenario]]\nname = 'a'\nprecision = 'fp16'\n", "precision must be one of"),
    ("[[scenario]]\nname = 'a'\nagents = 5\nrelays = 300\n", "over the limit of 128 robots"),
    ("[[scenario]]\nname = 'a'\nforgive_rate = -1\n", "forgive_rate within 0-10"),
    ("[[scenario]]\nname = 'a'\nagents = '5'\n", "agents must be a whole number, got '5'"),
    ("[[scenario]]\nname = 'a'\nagents = true\n", "agents must be a whole number"),
    ("[[scenario]]\nname = 'a'\npower = 'x'\n", "power must be a number"),
    ("[[scenario]]\nname = 'a'\nseed = 1.5\n", "seed must be a whole number"),
    ("[[scenario]]\nname = 'a'\nfailures = [3]\n", "failures must be a list of"),
    ("[[scenario]]\nname = 'a'\nfilter = 1\n", "filter must be true or false"),
    ("[[scenario]]\nname = 'a'\nseed = -1\n", "seed must be between"),
    ("[[scenario]]\nname = 'a'\npower = nan\n", "outside the supported range"),
    ("[[scenario]]\nname = 'a'\nplanner = 'foo'\n", "planner must be convae or expert"),
    ("[[scenario]]\nname = 'a'\nmax_wait = nan\n", "max_wait must be 0 s or more"),
    ("[[scenario]]\nname = 'a'\nreinforce_after = -1\n", "reinforce_after must be within"),
    ("[[scenario]]\nname = 'a'\nreinforce = 1\n", "reinforce must be true or false"),
    ("[[scenario]]\nname = 'a'\nrobust = 'yes'\n", "robust must be true or false"),
    ("[[scenario]]\nname = 'a'\nrepair = 0\n", "repair must be true or false"),
])
def test_bad_scenario_files_get_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str,
                                         message: str) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    assert battery.main(["--scenarios", str(spec), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_every_scenario_key_has_a_type_check() -> None:
    assert set(battery._KEY_TYPES) == set(battery.Scenario.__dataclass_fields__)


def test_the_shipped_battery_has_what_the_issue_asks_for() -> None:
    sc = battery.load_scenarios(battery.DEFAULT_SCENARIOS)
    assert len(sc) >= 40 and all(s.duration == 180.0 for s in sc)
    assert {s.agents for s in sc} >= set(range(3, 13)) and min(s.power for s in sc) <= 9 and max(s.power for s in sc) >= 24
    assert sum(bool(s.failures) for s in sc) >= 10 and any(s.seed is None for s in sc)


def test_precision_applies_to_every_scenario(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`--precision fp32` runs each patrol on the path a CPU without bf16 units takes."""
    seen = []

    class Handed(Exception):
        """The stub's stop: only the scenarios handed to the runner matter here."""

    def runner(scenarios, *args):
        seen.extend(scenarios)
        raise Handed

    monkeypatch.setattr(battery, "run_battery", runner)
    spec = tmp_path / "short.toml"
    spec.write_text(SHORT)
    with pytest.raises(Handed):
        battery.main(["--scenarios", str(spec), "--out", str(tmp_path / "o"), "--precision", "fp32", "--no-progress"])
    assert [s.precision for s in seen] == ["fp32"] * 3
    assert {s.precision for s in battery.load_scenarios(spec)} == {"auto"}


def test_the_held_out_scenarios_share_no_route_with_the_tuning_battery() -> None:
    """Scenarios to judge a change of the motion layer on must be routes no tuning has seen."""
    tuning = battery.load_scenarios(battery.DEFAULT_SCENARIOS)
    tuning += battery.load_scenarios(battery.DEFAULT_SCENARIOS.with_name("tuning.toml"))
    held = battery.load_scenarios(battery.DEFAULT_SCENARIOS.with_name("holdout.toml"))
    assert len(held) >= 20 and all(s.duration == 180.0 for s in held)
    assert len(tuning) >= 65 and {s.seed for s in held}.isdisjoint({s.seed for s in tuning})
    assert max(s.power for s in held) <= 15 and None not in {s.seed for s in held}


def test_the_failure_scenarios_are_routes_of_their_own_and_each_has_a_failure() -> None:
    """`failures.toml` judges fault tolerance on routes neither the battery, the tuning set nor
    the held-out set uses; every scenario fails one or two relays inside its run."""
    others = []
    for name in ("battery.toml", "tuning.toml", "holdout.toml"):
        others += battery.load_scenarios(battery.DEFAULT_SCENARIOS.with_name(name))
    fails = battery.load_scenarios(battery.DEFAULT_SCENARIOS.with_name("failures.toml"))
    assert len(fails) >= 10 and {s.seed for s in fails}.isdisjoint({s.seed for s in others})
    assert all(1 <= len(s.failures) <= 2 for s in fails)
    assert all(0 < float(f.split("@")[1]) < s.duration for s in fails for f in s.failures)
    tune = battery.load_scenarios(battery.DEFAULT_SCENARIOS.with_name("failures-tuning.toml"))
    assert len(tune) >= 10 and {s.seed for s in tune}.isdisjoint({s.seed for s in others + fails})
    assert all(1 <= len(s.failures) <= 2 for s in tune)


FRESH_SETS = ("mixed.toml", "mixed2.toml", "mixed3.toml", "mixed4.toml", "mixed5.toml", "mixed6.toml", "fig8.toml",
              "failures-wide.toml", "failures-wide-holdout.toml")


@pytest.mark.parametrize("name", FRESH_SETS)
def test_the_fresh_sets_are_routes_of_their_own_and_remade_from_their_headers(tmp_path: Path, name: str) -> None:
    """The sets made by `benchmarks/make_scenarios.py` are on route seeds (or, Fig. 8, names) no
    other set uses, and the script with the arguments a file's header names makes it again."""
    import re
    import subprocess
    import sys

    path = battery.DEFAULT_SCENARIOS.with_name(name)
    fresh = battery.load_scenarios(path)
    others = []
    for other in ("battery.toml", "tuning.toml", "holdout.toml", "failures.toml", "failures-tuning.toml", *FRESH_SETS):
        if other != name:
            others += battery.load_scenarios(battery.DEFAULT_SCENARIOS.with_name(other))
    assert len(fresh) >= 20 and {s.seed for s in fresh if s.seed is not None}.isdisjoint({s.seed for s in others})
    assert {s.name for s in fresh}.isdisjoint({s.name for s in others})
    failing = sum(bool(s.failures) for s in fresh)
    assert failing == len(fresh) if name.startswith("failures-") else 0 < failing < len(fresh)
    args = re.search(r"make_scenarios.py (.*) --out", path.read_text()).group(1).split()
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "make_scenarios.py"
    subprocess.run([sys.executable, str(script), *args, "--out", str(tmp_path / "m.toml")], check=True,
                   capture_output=True)
    assert battery.load_scenarios(tmp_path / "m.toml") == fresh


@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_stops_the_battery_keeps_finished_rows_and_records_no_cut_short_one(tmp_path: Path, workers: int,
                                                                                   ctrl_c_twice) -> None:  # noqa: ANN001
    """Ctrl-C from a terminal (to the whole job, twice) ends the battery with a one-line message and
    status 130, leaves no worker behind, and writes no row for a scenario it cut short."""
    import sys

    from conftest import job_gone

    long = "\n".join(line.replace("duration = 20.0", "duration = 600.0") for line in SHORT.splitlines())
    (tmp_path / "s.toml").write_text(long)
    out = tmp_path / "out"
    code, err, job = ctrl_c_twice([sys.executable, "-m", "sim.battery", "--scenarios", str(tmp_path / "s.toml"),
                                   "--out", str(out), "--workers", str(workers), "--no-progress"], after_s=12.0)
    assert code == 130, err
    assert "Traceback" not in err and "interrupted by SIGINT" in err
    assert job_gone(job), "a worker outlived the battery"
    assert list((out / "rows").glob("*.json")) == []  # 600 s patrols: none finished, none recorded


def test_a_ray_address_that_cannot_be_joined_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "one.toml"
    spec.write_text("[[scenario]]\nname = 'a'\nduration = 1\n")
    assert battery.main(["--scenarios", str(spec), "--out", str(tmp_path / "o"), "--no-progress",
                         "--ray-address", "not-an-address"]) == 2
    err = capsys.readouterr().err.strip()
    assert ("cannot join the Ray cluster at 'not-an-address'" in err or "cluster' extra" in err)
    assert len(err.splitlines()) == 1


def test_a_folder_as_scenario_file_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert battery.main(["--scenarios", str(tmp_path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot be read" in err and len(err.splitlines()) == 1


def test_a_scenario_left_at_its_defaults_is_the_patrol_at_its_defaults() -> None:
    """The battery keeps its own copies of the patrol's defaults (its driver does not import the
    simulator); a default changed in one place must change in both."""
    from sim.patrol import PatrolConfig

    sc, cfg = battery.Scenario(name="a"), PatrolConfig()
    assert (sc.agents, sc.power, sc.relays, sc.duration, sc.planner) == (cfg.n_task, cfg.power_dbm, cfg.n_relay,
                                                                          cfg.duration, cfg.planner)
    assert (sc.plan_margin, sc.max_wait, sc.forgive_rate, sc.filter) == (cfg.plan_margin_db, cfg.motion.max_lag_s,
                                                                         cfg.motion.forgive_rate, cfg.motion.enabled)
    assert (sc.reinforce, sc.reinforce_after, sc.precision) == (cfg.reinforce, cfg.reinforce_after_s, cfg.precision)
    assert (sc.robust, sc.repair) == (cfg.robust, cfg.repair)


def test_reinforce_settings_reach_the_patrol(monkeypatch: pytest.MonkeyPatch) -> None:
    import sim.patrol

    seen = []

    def capture(cfg, planner=None):  # noqa: ANN001, ANN202
        seen.append(cfg)
        raise RuntimeError("captured")

    monkeypatch.setattr(sim.patrol, "run_patrol", capture)
    row = battery.run_scenario(battery.Scenario(name="a", reinforce=False, reinforce_after=3.0, robust=False,
                                                repair=False))
    assert "captured" in row.extra["error"]
    assert seen[0].reinforce is False and seen[0].reinforce_after_s == 3.0 and seen[0].robust is False
    assert seen[0].repair is False


def test_max_wait_inf_in_a_scenario_file_waits_without_limit(tmp_path: Path) -> None:
    """TOML's `inf` is the patrol's default budget (none); a finite one reaches the motion layer."""
    spec = tmp_path / "w.toml"
    spec.write_text("[[scenario]]\nname = 'a'\nmax_wait = inf\n\n[[scenario]]\nname = 'b'\nmax_wait = 60\n")
    a, b = battery.load_scenarios(spec)
    assert math.isinf(a.max_wait) and b.max_wait == 60.0
