"""The planner process: its plans are the in-process planner's, its errors come back where they belong."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controllers.high_level import HighLevelController, _timed_plan
from sim import patrol
from sim.plan_worker import PlannerSetupError, PlanWorker

REPO = Path(__file__).resolve().parents[1]
TEAM = np.array([[0.0, 0.0], [180.0, 20.0], [60.0, 150.0]])  # (3, 2) m, needs relays at 15 dBm


def _plans_like_the_parent(start: str) -> None:
    """The worker's plan and carry equal the in-process planner's, and a failing job's error comes
    back at its own result(); `start` is the way the child must have started."""
    import sim.child_process

    cfg = patrol.PatrolConfig(power_dbm=15.0, n_relay=6, progress=False, plan_process=True)
    hl_cfg = patrol.high_level_config(cfg)
    with PlanWorker.spawn(cfg, hl_cfg) as worker:
        assert isinstance(worker._child.proc, sim.child_process.Popen) == (start == "interpreter")
        worker.wait_ready()
        bad = worker.plan(np.array([[0.0, np.nan], [1.0, 1.0]]), 13.0, 15.0, 6)
        good = worker.plan(TEAM, 13.0, 15.0, 6)  # queued behind the failing job
        with pytest.raises(ValueError, match="finite"):
            bad.result()
        plan, ms, spare, robust = good.result()
        carried = worker.carry(plan.relay_xy, TEAM + 2.0, 13.0).result()
    here = HighLevelController(patrol.make_planner(cfg), cfg.n_relay, hl_cfg)
    ref, _, ref_spare, ref_robust = _timed_plan(here.planner, TEAM, 13.0, 15.0, 6, *here._robust_args())
    np.testing.assert_array_equal(plan.relay_xy, ref.relay_xy)
    assert (spare, robust) == (ref_spare, ref_robust) and ms > 0
    np.testing.assert_array_equal(carried, here._carry(ref.relay_xy, TEAM + 2.0, 13.0))
    with pytest.raises(ValueError, match="closed"):
        worker.plan(TEAM, 13.0, 15.0, 6)
    worker.close()  # idempotent


def test_a_child_started_as_a_fresh_interpreter_plans_what_the_parent_would(monkeypatch: pytest.MonkeyPatch) -> None:
    import sim.child_process

    monkeypatch.setattr(sim.child_process.threading, "active_count", lambda: 2)  # a parent running threads
    _plans_like_the_parent("interpreter")


def test_a_forked_child_plans_what_the_parent_would() -> None:
    """In a fresh single-threaded interpreter (pytest's own may run threads, where no fork is made)."""
    code = "import tests.test_plan_worker as t; t._plans_like_the_parent('fork'); print('ok')"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-2000:]


def test_a_model_the_child_cannot_load_is_an_input_error_at_setup(tmp_path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    cfg = patrol.PatrolConfig(weights=bad, progress=False)
    worker = PlanWorker.spawn(cfg, patrol.high_level_config(cfg))
    with pytest.raises(PlannerSetupError, match="corrupt") as err:
        worker.wait_ready()
    assert err.value.input_error
    with pytest.raises(patrol.InputError, match="corrupt"):
        patrol.run_patrol(patrol.PatrolConfig(weights=bad, progress=False, out_dir=tmp_path / "rec",
                                                plan_process=True))
    assert not list((tmp_path / "rec").glob("*.mcap"))  # no recording started
