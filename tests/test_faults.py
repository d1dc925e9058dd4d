"""Bad input and faults, as a demanding user meets them: each case asserts the exact behaviour.

A bad value is a one-line error naming what to change (exit 2 on the command line, a
ValueError / TypeError from the API), never a traceback; a signal finishes the recordings
and prints the summary (exit 130 / 143); a hard kill leaves files `sim.recorders.recover`
makes whole; nothing existing is truncated or overwritten without being asked; no worker
outlives its driver; the same inputs give the same bytes.
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from controllers.training.dataset import GenerateConfig, generate, load, make_sample, shard_path
from controllers.expert import optimize
from controllers.limits import MAX_AGENTS
from controllers.planner import ConvAEPlanner, DisconnectedPlanWarning, ExpertPlanner, allocate_relays
from sim.radio import ChannelModel, adjacency, algebraic_connectivity, check_positions, connected, power_to_connect

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([PY, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def one_line_error(proc: subprocess.CompletedProcess, code: int, *words: str) -> None:
    """Exit `code`, no traceback, and an error line that mentions every one of `words`."""
    assert proc.returncode == code, (proc.returncode, proc.stdout[-500:], proc.stderr[-800:])
    assert "Traceback" not in proc.stderr, proc.stderr
    err = [ln for ln in proc.stderr.splitlines() if "error" in ln.lower()]
    assert len(err) == 1, proc.stderr
    for w in words:
        assert w.lower() in err[0].lower(), (w, err[0])


# ---- the radio model's API ------------------------------------------------------------------


@pytest.mark.parametrize("power", ["5", b"5", True, None, [5.0]])
def test_channel_model_rejects_non_numbers(power: object) -> None:
    with pytest.raises(ValueError, match="must be a number in dBm"):
        ChannelModel(power)  # type: ignore[arg-type]


@pytest.mark.parametrize("power", [float("nan"), float("inf"), -31.0, 40.5])
def test_channel_model_rejects_powers_out_of_range(power: float) -> None:
    with pytest.raises(ValueError, match="outside the supported range"):
        ChannelModel(power)


def test_channel_model_stores_a_float() -> None:
    assert ChannelModel(np.int64(5)).power_dbm == 5.0 and isinstance(ChannelModel(np.int64(5)).power_dbm, float)


@pytest.mark.parametrize("fn", [algebraic_connectivity, adjacency, connected])
@pytest.mark.parametrize("channel", [None, "0", 0.0])
def test_functions_reject_a_missing_channel(fn, channel: object) -> None:  # noqa: ANN001
    with pytest.raises(TypeError, match="channel must be a ChannelModel"):
        fn(np.zeros((3, 2)), channel)


@pytest.mark.parametrize("xy, match", [(np.array([[0.0, np.nan]]), "NaN"), (np.zeros(3), "shape"),
                                       (np.zeros((2, 3)), "shape"), (np.zeros((1, 2)), "at least 2")])
def test_bad_positions_are_named(xy: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        algebraic_connectivity(xy, ChannelModel())


@pytest.mark.parametrize("kw, match", [({"step_db": 0.0}, "step_db"), ({"step_db": float("nan")}, "step_db"),
                                       ({"step_db": -1.0}, "step_db"), ({"start_dbm": 10.0, "max_dbm": 5.0}, "above"),
                                       ({"max_dbm": 99.0}, "outside the supported range")])
def test_power_to_connect_rejects_bad_steps(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        power_to_connect(np.array([[0.0, 0.0], [100.0, 0.0]]), **kw)


def test_power_to_connect_with_coincident_agents_matches_a_brute_force_scan() -> None:
    xy = np.array([[0.0, 0.0], [0.0, 0.0], [100.0, 0.0]])
    p = power_to_connect(xy)
    grid = np.round(np.arange(0.0, 40.0 + 1e-9, 0.2), 10)
    assert p == next(q for q in grid if connected(xy, ChannelModel(q)))


# ---- planners: limits, coincident agents, honest plans ------------------------------------


def test_coincident_task_agents_get_one_chain_of_relays() -> None:
    """SciPy's sparse MST reads a zero distance as "no edge"; the seed and the split must not."""
    two = optimize(np.array([[0.0, 0.0], [100.0, 0.0]]))
    three = optimize(np.array([[0.0, 0.0], [0.0, 0.0], [100.0, 0.0]]))
    assert len(three.relay_xy) == len(two.relay_xy) == 3
    relays = allocate_relays(np.array([[0.0, 0.0], [0.0, 0.0], [100.0, 0.0]]), ChannelModel(), 2)
    assert len(relays) == 2 and np.all(relays[:, 0] > 1.0)  # on the 100 m edge, not the 0 m one


@pytest.mark.parametrize("make", [ExpertPlanner, ConvAEPlanner.load])
def test_a_team_of_one_needs_no_relay_and_is_connected(make) -> None:  # noqa: ANN001
    """One agent has no link to keep: no relays, `connected`, and no warning that it is not."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DisconnectedPlanWarning)
        plan = make().plan_detailed(np.array([[3.0, 4.0]]), 10.0)
    assert plan.relay_xy.shape == (0, 2) and plan.connected


@pytest.mark.parametrize("make", [lambda: optimize, lambda: ExpertPlanner().plan, lambda: ConvAEPlanner.load().plan])
def test_a_team_too_wide_is_refused_up_front(make) -> None:  # noqa: ANN001
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=f"limit of {MAX_AGENTS} agents"):
        make()(np.array([[0.0, 0.0], [1e9, 0.0]]))
    assert time.perf_counter() - t0 < 2.0


@pytest.mark.parametrize("make", [lambda: ExpertPlanner(), lambda: ConvAEPlanner.load()])
@pytest.mark.parametrize("cap", [-1, 1.5, "2", True, np.float64(2.0)])
def test_a_bad_relay_cap_is_refused(make, cap: object) -> None:  # noqa: ANN001
    # -1 used to slice the ConvAE's relays as [:-1] (one fewer than found) and the others failed deep inside
    with pytest.raises(ValueError, match="max_relays must be None or a whole number >= 0"):
        make().plan_detailed(np.array([[0.0, 0.0], [100.0, 0.0]]), max_relays=cap)


def test_a_relay_cap_may_be_a_numpy_integer() -> None:
    plan = ExpertPlanner().plan_detailed(np.array([[0.0, 0.0], [100.0, 0.0]]), max_relays=np.int64(1))
    assert len(plan.relay_xy) == 1 and plan.relays_needed > 1


@pytest.mark.parametrize("make", [lambda: optimize, lambda: ExpertPlanner().plan])
def test_more_task_agents_than_the_limit_are_refused_by_count(make) -> None:  # noqa: ANN001
    crowd = np.random.default_rng(0).uniform(0.0, 50.0, (MAX_AGENTS + 1, 2))  # no relays needed: the count alone
    with pytest.raises(ValueError, match=f"{MAX_AGENTS + 1} task agents are over the limit"):
        make()(crowd)


def test_convae_refuses_an_image_past_its_limit() -> None:
    # 3 agents 600 m apart at -10 dBm need ~105 relays (within the agent limit) but a 1,216 px image
    team = np.array([[0.0, 0.0], [600.0, 0.0], [0.0, 600.0]])
    with pytest.raises(ValueError, match="px a side"):
        ConvAEPlanner.load().plan(team, power_dbm=-10.0)


def test_refined_plans_of_large_dense_teams_connect() -> None:
    planner = ConvAEPlanner.load(refine=True)
    for s in range(4):
        team = np.random.default_rng(100 + s).uniform(-150, 150, (40, 2))
        with warnings.catch_warnings():
            warnings.simplefilter("error", DisconnectedPlanWarning)
            assert planner.plan_detailed(team).connected


def test_a_plan_that_does_not_connect_says_so(tmp_path: Path) -> None:
    import torch

    from controllers.convae.model import ConvAE, ConvAEConfig, save_model

    net = ConvAE(ConvAEConfig(widths=(4, 4, 4, 4, 4, 4), kernels=(4,) * 6))
    for p in net.parameters():
        torch.nn.init.zeros_(p)  # an all-dark output: no relays
    save_model(tmp_path / "dark.pt", net, {"train_config": {"size_buckets": True}})
    with pytest.warns(DisconnectedPlanWarning, match="disconnected"):
        plan = ConvAEPlanner.load(tmp_path / "dark.pt").plan_detailed(np.array([[0.0, 0.0], [200.0, 0.0]]))
    assert not plan.connected
    with warnings.catch_warnings():
        warnings.simplefilter("error", DisconnectedPlanWarning)  # capped: asked for fewer than it needs
        ExpertPlanner().plan_detailed(np.array([[0.0, 0.0], [200.0, 0.0]]), max_relays=1)


# ---- determinism ----------------------------------------------------------------------------


def test_expert_results_do_not_depend_on_what_ran_before() -> None:
    cfg = GenerateConfig(samples=20, seed=3, method="sdp")
    alone = make_sample(cfg.seed, 11, cfg)["relay"]
    for i in range(6):
        make_sample(cfg.seed, i, cfg)
    after = make_sample(cfg.seed, 11, cfg)["relay"]
    assert alone.tobytes() == after.tobytes()


def _digests(folder: Path) -> dict[str, str]:
    out = {}
    for f in sorted(folder.glob("shard_*.npz")):
        with np.load(f) as z:
            out[f.name] = hashlib.sha256(b"".join(z[k].tobytes() for k in sorted(z.files))).hexdigest()
    return out


def test_data_set_is_byte_equal_for_one_and_two_workers(tmp_path: Path) -> None:
    cfg = GenerateConfig(task_agents=(2, 4), samples=24, seed=5, image_size=128, shard_size=6, method="hybrid")
    generate(tmp_path / "w1", cfg, workers=1, progress=False)
    generate(tmp_path / "w2", cfg, workers=2, progress=False)
    assert _digests(tmp_path / "w1") == _digests(tmp_path / "w2") and len(_digests(tmp_path / "w1")) == 4


# ---- the data set on disk -------------------------------------------------------------------


@pytest.fixture()
def small_set(tmp_path: Path) -> tuple[Path, GenerateConfig]:
    cfg = GenerateConfig(task_agents=(2, 3), samples=12, seed=9, image_size=128, shard_size=4, method="gradient")
    return generate(tmp_path / "ds", cfg, workers=1, progress=False), cfg


def test_a_torn_shard_is_named_and_regenerated(small_set: tuple[Path, GenerateConfig]) -> None:
    out, cfg = small_set
    good = shard_path(out, 1).read_bytes()
    shard_path(out, 1).write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="shard_00001.npz is torn"):
        load(out)
    proc = run("-m", "controllers.training.dataset", "info", str(out))
    one_line_error(proc, 2, "shard_00001.npz", "torn")
    generate(out, cfg, workers=1, progress=False)  # the same arguments redo the torn shard
    assert len(load(out)) == 12 and shard_path(out, 1).read_bytes() == good


def test_an_undecodable_manifest_is_named(small_set: tuple[Path, GenerateConfig]) -> None:
    out, _ = small_set
    (out / "manifest.json").write_bytes(b"\xff\xfe{not json")
    proc = run("-m", "controllers.training.dataset", "info", str(out))
    one_line_error(proc, 2, "manifest.json", "unreadable")


def test_generate_workers_die_with_a_killed_driver(tmp_path: Path) -> None:
    proc = subprocess.Popen([PY, "-m", "controllers.training.dataset", "generate", "--samples", "5000", "--workers", "2",
                             "--out", str(tmp_path / "ds")], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    kids: list[str] = []
    for _ in range(100):  # wait for the pool
        kids = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        if len(kids) >= 2:
            break
        time.sleep(0.1)
    assert kids, "the pool never started"
    time.sleep(1.0)
    proc.kill()
    proc.wait()
    deadline = time.time() + 5.0
    alive = kids
    while alive and time.time() < deadline:
        time.sleep(0.2)
        alive = [k for k in alive if Path(f"/proc/{k}").exists()
                 and Path(f"/proc/{k}/stat").read_text().split()[2] != "Z"]
    for k in alive:
        os.kill(int(k), signal.SIGKILL)
    assert not alive, f"workers {alive} outlived their driver"


def test_ctrl_c_twice_stops_generate_with_one_line_and_no_worker_left(tmp_path: Path, ctrl_c_twice) -> None:  # noqa: ANN001
    """A terminal's Ctrl-C reaches the driver and its workers alike; twice in a row it must still end
    in the resumable stop (status 130, one line), not a hang in the pool's shutdown or a traceback."""
    from conftest import job_gone

    code, err, job = ctrl_c_twice([PY, "-m", "controllers.training.dataset", "generate", "--samples", "5000",
                                   "--workers", "2", "--task-agents", "8-12", "--no-progress",
                                   "--out", str(tmp_path / "ds")], after_s=6.0, timeout_s=60.0)
    assert code == 130, err
    assert "Traceback" not in err and "interrupted" in err
    assert job_gone(job), "workers outlived the interrupted driver"


# ---- training CLIs ----------------------------------------------------------------------------


@pytest.mark.parametrize("flags, words", [(["--batch", "0"], ["batch"]), (["--lr", "-1"], ["lr"]),
                                          (["--image-size", "100"], ["image size"]), (["--epochs", "0"], ["epochs"])])
def test_train_rejects_bad_settings(small_set: tuple[Path, GenerateConfig], tmp_path: Path, flags: list[str],
                                    words: list[str]) -> None:
    out, _ = small_set
    proc = run("-m", "controllers.training.train", "--data", str(out), "--run", str(tmp_path / "run"), *flags)
    one_line_error(proc, 2, *words)
    assert not (tmp_path / "run" / "last.pt").exists()


@pytest.mark.parametrize("flags, words", [(["--teams", "0"], ["teams"]), (["--margins", "a,b"], ["margins"]),
                                          (["--margins", "-1"], ["margins"])])
def test_margin_rejects_bad_settings(small_set: tuple[Path, GenerateConfig], flags: list[str], words: list[str]) -> None:
    out, _ = small_set
    proc = run("-m", "controllers.evaluation.margin", "--model", "assets/models/convae.pt", "--val", str(out), *flags)
    one_line_error(proc, 2, *words)


@pytest.mark.parametrize("flags, words", [(["--widths", "1,2"], ["widths"]), (["--kernels", "3,3,3,3,3,3"], ["kernels"]),
                                          (["--task-agents", "1-3"], ["task_agents"]), (["--batch", "0"], ["batch"])])
def test_distill_rejects_bad_settings(tmp_path: Path, flags: list[str], words: list[str]) -> None:
    proc = run("-m", "controllers.training.distill", "--run", str(tmp_path / "run"), *flags)
    one_line_error(proc, 2, *words)


# ---- the patrol: input, outputs, signals, kills -----------------------------------------------

SHORT = ["-m", "sim.patrol", "--duration", "2", "--no-progress", "--planner", "expert"]


@pytest.mark.parametrize("flags, words", [(["--seed", "-1"], ["--seed"]), (["--power", "-30"], ["-30", "limit"]),
                                          (["--power", "-20"], ["-20", "limit"]), (["--power", "nan"], ["range"]),
                                          (["--relays", "-1"], ["--relays"]), (["--duration", "0"], ["--duration"]),
                                          (["--relays", "500"], ["500 relay", "limit of 128"]),
                                          (["--agents", "200"], ["200 task", "limit of 128"])])
def test_patrol_rejects_bad_input_up_front(tmp_path: Path, flags: list[str], words: list[str]) -> None:
    t0 = time.perf_counter()
    proc = run(*SHORT, "--out", str(tmp_path), *flags, timeout=60)
    one_line_error(proc, 2, *words)
    assert time.perf_counter() - t0 < 30 and not list(tmp_path.glob("*.rrd"))


def test_patrol_with_no_relays_reports_instead_of_failing(tmp_path: Path) -> None:
    proc = run(*SHORT, "--out", str(tmp_path), "--relays", "0")
    assert proc.returncode == 0 and "Traceback" not in proc.stderr
    assert "planner needs" in proc.stdout and "connected at" in proc.stdout


def test_patrol_never_overwrites_without_being_asked(tmp_path: Path) -> None:
    assert run(*SHORT, "--out", str(tmp_path), "--name", "r").returncode == 0
    before = {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in tmp_path.glob("r.*")}
    assert set(before) == {"r.rrd", "r.mcap"}
    one_line_error(run(*SHORT, "--out", str(tmp_path), "--name", "r"), 2, "r.rrd exists", "--overwrite")
    assert before == {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in tmp_path.glob("r.*")}
    assert run(*SHORT, "--out", str(tmp_path), "--name", "r", "--overwrite").returncode == 0
    assert not list(tmp_path.glob(".r.lock"))


def test_run_names_carry_the_settings_that_change_them() -> None:
    from sim.patrol import PatrolConfig

    a = PatrolConfig(duration=60.0).run_name()
    assert a == "patrol-5task-5relay-21dBm-convae-60s"
    assert PatrolConfig(duration=120.0).run_name() != a
    assert PatrolConfig(duration=60.0, failures=((2, 20.0),)).run_name() == a + "-fail2at20s"
    tuned = PatrolConfig(duration=60.0, plan_lead_s=5.0).run_name()
    assert tuned.startswith(a + "-x") and tuned != PatrolConfig(duration=60.0, plan_lead_s=6.0).run_name()
    assert PatrolConfig(duration=60.0, progress=False, overwrite=True).run_name() == a


def test_a_read_only_recording_fails_before_anything_is_truncated(tmp_path: Path) -> None:
    assert run(*SHORT, "--out", str(tmp_path), "--name", "r").returncode == 0
    rrd, mcap = tmp_path / "r.rrd", tmp_path / "r.mcap"
    size = rrd.stat().st_size
    mcap.chmod(0o444)
    try:
        if os.access(mcap, os.W_OK):
            pytest.skip("running as a user who can write read-only files (root)")
        one_line_error(run(*SHORT, "--out", str(tmp_path), "--name", "r", "--overwrite"), 2, "not writable")
        assert rrd.stat().st_size == size
    finally:
        mcap.chmod(0o644)


def test_a_folder_in_the_way_is_a_one_line_error(tmp_path: Path) -> None:
    (tmp_path / "r.mcap").mkdir()
    one_line_error(run(*SHORT, "--out", str(tmp_path), "--name", "r", "--overwrite"), 2, "r.mcap is a folder")
    assert not (tmp_path / "r.rrd").exists()


def test_no_output_is_truncated_before_every_output_checks_out(tmp_path: Path) -> None:
    assert run(*SHORT, "--out", str(tmp_path), "--name", "r").returncode == 0
    rrd = tmp_path / "r.rrd"
    size = rrd.stat().st_size
    (tmp_path / "r.mcap").unlink()
    (tmp_path / "r.mcap").mkdir()  # the second output cannot be opened: the first must survive
    one_line_error(run(*SHORT, "--out", str(tmp_path), "--name", "r", "--overwrite"), 2, "r.mcap is a folder")
    assert rrd.stat().st_size == size


def test_a_second_run_on_the_same_name_is_refused_while_the_first_writes(tmp_path: Path) -> None:
    (tmp_path / ".r.lock").write_text(str(os.getpid()))  # this (live) process holds the name
    one_line_error(run(*SHORT, "--out", str(tmp_path), "--name", "r"), 2, "another run", str(os.getpid()))
    dead = subprocess.Popen([PY, "-c", "pass"])
    dead.wait()
    (tmp_path / ".r.lock").write_text(str(dead.pid))  # a killed writer's lock is taken over
    assert run(*SHORT, "--out", str(tmp_path), "--name", "r").returncode == 0


def test_a_full_disk_is_a_one_line_error(tmp_path: Path) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    (tmp_path / "r.mcap").symlink_to("/dev/full")
    proc = run(*SHORT, "--out", str(tmp_path), "--name", "r", "--overwrite")
    one_line_error(proc, 1, "r.mcap", "no space left")


def _start_long_patrol(out: Path, *extra: str) -> subprocess.Popen:
    # a shell that started us in the background ignores SIGINT, and children inherit that: restore
    # the default so the patrol sees Ctrl-C as a user's terminal would send it
    proc = subprocess.Popen([PY, "-m", "sim.patrol", "--duration", "900", "--no-progress", "--out", str(out),
                             "--name", "long", *extra], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    for _ in range(300):  # until the recorders are open and the loop has run a while
        if (out / "long.mcap").exists() and (out / "long.mcap").stat().st_size > 50_000:
            break
        time.sleep(0.1)
    time.sleep(1.0)
    return proc


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_finishes_both_files_and_prints_the_summary(tmp_path: Path, sig: int, code: int) -> None:
    from mcap.reader import make_reader

    from sim.recorders import readback

    proc = _start_long_patrol(tmp_path)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert "Traceback" not in err and "interrupted by" in err
    assert "connected at" in out and "interrupted by" in out
    assert readback.verify_rrd(tmp_path / "long.rrd")
    with open(tmp_path / "long.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 100
    assert not (tmp_path / ".long.lock").exists()


def test_more_signals_while_the_files_finish_do_not_cut_them_short(tmp_path: Path) -> None:
    """A user who presses Ctrl-C again (or a supervisor that follows with SIGTERM) still gets whole files."""
    from mcap.reader import make_reader

    from sim.recorders import readback

    proc = _start_long_patrol(tmp_path)
    for sig in (signal.SIGINT, signal.SIGINT, signal.SIGTERM, signal.SIGINT):
        proc.send_signal(sig)
        time.sleep(0.01)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted by SIGINT" in err
    assert readback.verify_rrd(tmp_path / "long.rrd")
    with open(tmp_path / "long.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 100
    assert not (tmp_path / ".long.lock").exists()


def test_a_signal_between_two_series_of_one_step_still_gives_a_summary(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """A signal can land after one series of a control step grew and before the next did."""
    import sim.patrol as patrol

    real, calls = patrol._PatrolLoop.measure, [0]

    def measure(self: patrol._PatrolLoop, t: float) -> None:
        calls[0] += 1
        if calls[0] == 25:
            self.ctrl_t.append(t)
            raise KeyboardInterrupt("SIGTERM")
        real(self, t)

    monkeypatch.setattr(patrol._PatrolLoop, "measure", measure)
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    res = patrol.run_patrol(patrol.PatrolConfig(duration=10.0, planner="expert", out_dir=tmp_path, progress=False))
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before  # a library call leaves none behind
    assert res.interrupted == "SIGTERM"
    assert len(res.ctrl_times) == len(res.ctrl_lambda2) == len(res.ctrl_feasible) == 24
    assert "connected at" in patrol.summary(res)
    assert patrol.summary_record(res)["control_steps"] == 24


def test_a_hard_kill_of_the_patrol_leaves_whole_files_that_the_recorder_process_finished(tmp_path: Path) -> None:
    """SIGKILL cannot be caught, but the recorder process outlives the patrol and ends the files."""
    from mcap.reader import make_reader

    from sim.recorders import readback

    proc = _start_long_patrol(tmp_path)
    proc.kill()
    proc.communicate(timeout=60)  # the child holds the same stdout: this returns once it ended too
    with open(tmp_path / "long.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 100
    assert readback.verify_rrd(tmp_path / "long.rrd")
    assert not (tmp_path / ".long.lock").exists()


def test_after_a_hard_kill_recover_makes_both_files_whole(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader

    from sim.recorders import readback

    proc = _start_long_patrol(tmp_path, "--no-record-process")  # recording in the killed process itself
    proc.kill()
    proc.communicate(timeout=60)
    with open(tmp_path / "long.mcap", "rb") as f:  # what a kill leaves: a seeking reader fails
        with pytest.raises(Exception):
            make_reader(f).get_summary().statistics.message_count  # noqa: B018
    streamed = 0
    with open(tmp_path / "long.mcap", "rb") as f:
        try:
            for r in StreamReader(f).records:
                streamed += type(r).__name__ == "Message"
        except Exception:  # noqa: BLE001 (the torn tail)
            pass
    rec = run("-m", "sim.recorders.recover", str(tmp_path / "long.mcap"), str(tmp_path / "long.rrd"))
    assert rec.returncode == 0, rec.stderr
    with open(tmp_path / "long.recovered.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == streamed > 0
    assert readback.verify_rrd(tmp_path / "long.recovered.rrd")
    # the stale lock does not block the next run of that name
    assert run(*SHORT, "--out", str(tmp_path), "--name", "long", "--overwrite").returncode == 0


@pytest.mark.parametrize("name", ["missing.mcap", "notes.txt"])
def test_recover_names_what_it_cannot_read(tmp_path: Path, name: str) -> None:
    if name.endswith(".txt"):
        (tmp_path / name).write_text("x")
    proc = run("-m", "sim.recorders.recover", str(tmp_path / name))
    one_line_error(proc, 1, name)


def test_check_positions_accepts_an_empty_list() -> None:
    assert check_positions([]).shape == (0, 2)


def test_summary_json_is_written_for_scripts(tmp_path: Path) -> None:
    import json

    proc = run(*SHORT, "--out", str(tmp_path), "--summary-json", str(tmp_path / "s.json"))
    assert proc.returncode == 0, proc.stderr
    def strict(token: str) -> None:
        raise AssertionError(f"{token} is not JSON")

    rec = json.loads((tmp_path / "s.json").read_text(), parse_constant=strict)
    assert rec["always_connected"] is True and rec["connected_share_feasible"] == 1.0
    assert rec["config"]["max_wait_s"] is None  # the default: no limit on waiting
    assert rec["control_steps"] == 21 and rec["config"]["planner"] == "expert"
    assert rec["staged_ticks"] == 0  # nobody waited on a 2 s patrol
    from sim.provenance import environment
    assert rec["environment"] == environment()  # what the run repeats with
    assert set(rec["recordings"]) == {"rrd", "mcap"} and rec["real_time_factor"] > 0
    one_line_error(run(*SHORT, "--out", str(tmp_path), "--overwrite", "--summary-json", str(tmp_path / "no" / "s.json")),
                   2, "--summary-json")


def test_mcap_says_what_run_it_is(tmp_path: Path) -> None:
    """The MCAP carries the run's settings, version and commit in a metadata record, and every
    channel numbers its messages 1, 2, 3, ..."""
    from mcap.reader import make_reader

    assert run(*SHORT, "--out", str(tmp_path), "--name", "m", "--relays", "4").returncode == 0
    with open(tmp_path / "m.mcap", "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}["relaynet.run"]
        seqs: dict[str, list[int]] = {}
        for _, ch, msg in reader.iter_messages():
            seqs.setdefault(ch.topic, []).append(msg.sequence)
    assert meta["n_relay"] == "4" and meta["planner"] == "'expert'" and meta["name"] == "m"
    assert meta["relaynet_version"] and "duration" in meta
    from sim.provenance import describe, environment
    assert meta["environment"] == describe(environment()) and meta["git_commit"] == environment()["commit"]
    for topic, seq in seqs.items():
        assert seq == list(range(1, len(seq) + 1)), topic


def test_the_expert_planner_does_not_load_torch() -> None:
    code = ("import sys, numpy as np; from controllers.planner import ExpertPlanner; import sim.patrol; "
            "ExpertPlanner().plan(np.array([[0.0, 0.0], [100.0, 0.0]])); print('torch' in sys.modules)")
    proc = run("-c", code)
    assert proc.returncode == 0 and proc.stdout.strip() == "False", proc.stderr


def test_live_viewing_streams_the_run_as_well_as_writing_the_file(tmp_path: Path) -> None:
    """`--live URL` sends the rerun recording to a viewer while it runs; here a headless rerun
    gRPC server that saves what it receives stands in for the viewer."""
    import socket

    from sim.recorders import readback

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([readback.rerun_cli(), "--serve-grpc", "--port", str(port), "--save",
                               str(tmp_path / "live.rrd")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)  # its own group: the launcher's viewer child ends with it
    try:
        time.sleep(2.0)
        proc = run(*SHORT, "--out", str(tmp_path), "--name", "r", "--live", f"rerun+http://127.0.0.1:{port}/proxy")
        assert proc.returncode == 0, proc.stderr
        time.sleep(1.0)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)
    assert readback.verify_rrd(tmp_path / "r.rrd")
    assert "world/robots/task" in " ".join(readback.rrd_entity_paths(tmp_path / "live.rrd"))
    one_line_error(run(*SHORT, "--out", str(tmp_path), "--name", "q", "--live", "http://x"), 2, "--live")


def test_an_interrupt_numba_wrapped_in_a_system_error_still_counts_as_one() -> None:
    """Ctrl-C landing while a compiled kernel calls back into Python arrives as a SystemError
    caused by the KeyboardInterrupt: the commands unwrap it (`sim.workers.interrupt_in`)."""
    from sim.workers import interrupt_in

    try:
        try:
            raise KeyboardInterrupt("SIGTERM")
        except KeyboardInterrupt as ki:
            raise SystemError("CPUDispatcher(...) returned a result with an exception set") from ki
    except SystemError as exc:
        assert str(interrupt_in(exc)) == "SIGTERM"
    assert interrupt_in(SystemError("other")) is None and interrupt_in(ValueError()) is None


def _wrapped_interrupt(*_args: object, **_kwargs: object) -> None:
    """What numba raises where Ctrl-C lands inside a compiled kernel's call back into Python."""
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as ki:
        raise SystemError("CPUDispatcher(...) returned a result with an exception set") from ki


@pytest.mark.parametrize("module, target, argv", [
    ("controllers.training.dataset", "generate", ["generate", "--out", "{tmp}/d", "--samples", "2"]),
    ("controllers.training.train", "train", ["--data", "{tmp}/d", "--run", "{tmp}/r"]),
    ("controllers.evaluation.cli", "run", ["line", "--quick", "--out", "{tmp}/e"]),
    ("controllers.evaluation.study", "run_study", ["run", "--results", "{tmp}/s"]),
])
def test_every_long_command_stops_cleanly_on_an_interrupt_numba_wrapped(
        module: str, target: str, argv: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """The data set, training, evaluation and study commands exit 130 with their one line on
    what is kept, not a traceback, when the interrupt comes wrapped in a SystemError."""
    import importlib

    mod = importlib.import_module(module)
    monkeypatch.setattr(mod, target, _wrapped_interrupt)
    monkeypatch.setattr(signal, "signal", lambda *_a: None)  # leave pytest's own handlers alone
    assert mod.main([a.format(tmp=tmp_path) for a in argv]) == 130
    assert "interrupted" in capsys.readouterr().err
