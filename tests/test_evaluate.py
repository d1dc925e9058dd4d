"""The evaluation command: every suite on tiny sizes with a tiny untrained model.

Checks what a reader of RESULTS.md relies on: records, figures and report sections are
written for every suite; the expert is connected at 0 dBm in every case; histogram
counts add up to the case counts; a rerun continues from the per-case cache; the
paper's constants match the paper's text.
"""

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from controllers.convae.model import ConvAE, ConvAEConfig, save_model
from controllers.evaluation import paper
from controllers.evaluation.cli import main, run
from controllers.evaluation.common import result_path
from controllers.evaluation.config import SUITES, DatasetSpec, SnapshotConfig, TeamSetConfig, TimingConfig, quick
from controllers.evaluation.plots import diff_hist_counts, power_hist_counts
from controllers.evaluation.report import TITLES, render
from controllers.expert import mst_seed
from sim.radio import ChannelModel

PAPER_TEXT = Path(__file__).parent / "fixtures" / "paper_fig7.tex"  # the paper's Fig. 7 tables, verbatim


def tiny_config(root: Path, model: Path):
    """Every suite at the smallest size that still exercises its code paths (a few seconds each)."""
    return replace(
        quick(), mode="tiny", out=root / "docs", model=model, data_root=root / "data", cache_root=root / "cache",
        progress=False, command="pytest tiny run",
        line=SnapshotConfig(("line_a",), (15.0,), (30.0,)),
        circle=SnapshotConfig(("circle_b",), (), ()),
        testset=TeamSetConfig((DatasetSpec("t", (2, 4), 6, 5, shard_size=3),), chunk=4),
        generalization=TeamSetConfig((DatasetSpec("g8", (8, 8), 2, 6, shard_size=2),
                                      DatasetSpec("g12", (12, 12), 2, 7, shard_size=2)), chunk=2, examples=True),
        timing=TimingConfig(totals=(3, 4), repeats=2),
    )


def tiny_model(path: Path, skip: bool) -> Path:
    """An untrained width-8 ConvAE. With skips its output echoes the task blobs (relays on
    the task agents, a real extraction path); without, it is dark (no relays)."""
    torch.manual_seed(0)
    save_model(path, ConvAE(ConvAEConfig(width=8, skip=skip)), {"train_config": {"image_size": 128}, "minutes": 0.0})
    return path


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    cfg = tiny_config(root, tiny_model(root / "tiny.pt", skip=True))
    threads = torch.get_num_threads()
    try:
        run([s for s in SUITES if s != "generalization"], cfg)
        # relays echoed onto 8-12 task agents make `refine=True` spend tens of seconds in SDP
        # polish steps; the dark model keeps this suite to seconds (its raw CNN deploys nothing)
        run(["generalization"], replace(cfg, model=tiny_model(root / "dark.pt", skip=False)))
    finally:
        torch.set_num_threads(threads)
    return cfg


def record(cfg, suite: str) -> dict:
    return json.loads(result_path(cfg.out, suite, cfg.mode).read_text())


def test_every_suite_writes_record_figures_and_report_section(tiny_run):
    text = (tiny_run.out / "RESULTS.md").read_text()
    for suite in SUITES:
        rec = record(tiny_run, suite)
        assert rec["suite"] == suite and rec["command"] == "pytest tiny run"
        assert rec["machine"]["cores"] >= 1 and rec["model"]["sha256"]
        assert rec["figures"]
        for fig in rec["figures"]:
            assert (tiny_run.out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert f"]({fig})" in text  # embedded, relative to RESULTS.md
        assert f"## {TITLES[suite]}: tiny" in text
    assert "not run yet" not in text


def test_expert_is_connected_at_0dbm_in_every_case(tiny_run):
    for suite in ("line", "circle"):
        rows = record(tiny_run, suite)["rows"]
        assert rows and all(r["expert"]["power_dbm"] == 0.0 and r["expert"]["lambda2"] > 5e-4 for r in rows)
    for suite in ("testset", "generalization"):
        stats = record(tiny_run, suite)["stats"]
        for st in ([stats] if suite == "testset" else stats.values()):
            assert st["expert"]["connected_at_0dBm"] == st["expert"]["cases"] > 0
            for by in st["by_size"].values():
                assert by["expert"]["connected_at_0dBm"] == by["expert"]["cases"]


def test_histogram_counts_equal_case_counts(tiny_run):
    ts, gen = record(tiny_run, "testset"), record(tiny_run, "generalization")
    groups = [(ts["stats"], 6)] + [(st, n) for st, n in zip(gen["stats"].values(), (4, 2, 2))]
    for st, n in groups:
        for v in ("cnn", "refine"):
            s = st[v]
            assert s["cases"] == n
            assert sum(s["power_hist"]["counts"]) + s["power_hist"]["above_or_never"] == n
            assert sum(s["relay_diff_hist"]["counts"]) == s["connected_at_0dBm"]
            assert sum(b[v]["cases"] for b in st["by_size"].values()) == n


def test_line_expert_reproduces_the_paper(tiny_run):
    """The radio model's worked example: task agents at ±23.39 m and one relay give λ2 = 0.1110 (paper: 0.11)."""
    row = next(r for r in record(tiny_run, "line")["rows"] if r["name"] == "line_a")
    assert row["expert"]["relays"] == 1 and row["expert"]["lambda2"] == pytest.approx(0.111, abs=0.002)
    assert row["paper"]["opt_lambda2"] == 0.11
    assert {r["name"] for r in record(tiny_run, "line")["rows"]} == {"line_a", "line_15", "line_30"}


def test_generalization_examples_include_the_papers_teams(tiny_run):
    ex = {e["label"]: e for e in record(tiny_run, "generalization")["examples"]}
    assert ex["paper_8"]["task_agents"] == 8 and ex["paper_12"]["task_agents"] == 12
    for name in ("paper_8", "paper_12"):
        assert ex[name]["expert"]["power_dbm"] == 0.0
        assert ex[name]["expert"]["relays"] == ex[name]["paper"]["opt_relays"]


def test_timing_teams_have_the_wanted_total(tiny_run):
    rec = record(tiny_run, "timing")
    assert [r["total"] for r in rec["rows"]] == [3, 4] and not rec["missing_totals"]
    for r in rec["rows"]:
        assert r["teams"] == 2 and r["paper_opt"] == list(paper.TIMING_OPT[r["total"]])
        assert all(n + 1 <= r["total"] for n in r["task_agents"])
        for m in ("CNN", "CNN + refine", "opt. (SDP, 20 it.)", "opt. (hybrid, full)"):
            assert 0 < r[m]["p25"] <= r[m]["median"] <= r[m]["p75"]
        assert all(1 <= k <= 20 for k in r["sdp_iterations"])


def test_rerun_continues_from_cache_and_keeps_other_sections(tiny_run):
    cfg = tiny_run
    (made,) = (cfg.cache_root / "t").iterdir()
    (cache,) = made.iterdir()
    chunks = sorted(cache.glob("chunk_*.npz"))
    assert len(chunks) == 2  # 6 cases in chunks of 4
    before = record(cfg, "testset")["stats"]
    chunks[1].unlink()  # as if interrupted before the last chunk
    threads = torch.get_num_threads()
    try:
        run(["testset"], cfg)
    finally:
        torch.set_num_threads(threads)
    rec = record(cfg, "testset")
    assert rec["data"][0]["cached_cases"] == 4
    for v in ("cnn", "refine"):  # recomputed cases give the same numbers
        assert rec["stats"][v]["power_hist"] == before[v]["power_hist"]
    text = render(cfg.out).read_text()
    assert all(f"## {TITLES[s]}: tiny" in text for s in SUITES)


def test_missing_model_is_one_line_error(tmp_path, capsys):
    code = main(["line", "--model", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "docs")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and err.startswith("error: ConvAE weights not found")
    assert "--model" in err and "controllers.training.train" in err
    assert not (tmp_path / "docs" / "results").exists()


def test_report_only_renders_what_exists(tmp_path, capsys):
    assert main(["report", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "RESULTS.md").read_text()
    assert all("not run yet" in line for line in text.splitlines() if line.startswith("- "))


def test_report_on_a_folder_that_does_not_exist_is_one_line(tmp_path, capsys):
    assert main(["report", "--out", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "run a suite first" in err and not (tmp_path / "nothing").exists()


def test_histogram_helpers():
    edges = paper.POWER_BINS_DBM
    counts, over = power_hist_counts(np.array([0.0, 0.0, 0.2, 9.2, 9.4, np.inf]), edges)
    assert counts[0] == 2 and counts[1] == 1 and counts[-1] == 1 and over == 2 and counts.sum() + over == 6
    values, c = diff_hist_counts(np.array([-3, 0, 0, 1]), -2, 4)
    assert values[0] == -3 and values[-1] == 4 and c.sum() == 4 and c[values == 0][0] == 2


def test_timing_constants_match_the_papers_table():
    """Fig. 7's numbers are copied from the LaTeX; parse the two tables and compare."""
    text = PAPER_TEXT.read_text()
    tables = re.findall(r"x\s+y\s+error\s*\n(.*?)\};", text, flags=re.S)
    assert len(tables) == 2
    parsed = [{int(x): (float(y), float(e)) for x, y, e in (ln.split() for ln in t.strip().splitlines())}
              for t in tables]
    assert parsed[0] == paper.TIMING_CNN and parsed[1] == paper.TIMING_OPT


def test_timing_teams_draw_exact_totals():
    from controllers.evaluation.timing import draw_teams

    teams = draw_teams(TimingConfig(totals=(3, 7, 12), repeats=2, seed=1))
    ch = ChannelModel(0.0)
    for total, ts in teams.items():
        assert len(ts) == 2 and all(len(t) + len(mst_seed(t, ch)) == total for t in ts)


def _same_testset_numbers(tiny_run, cfg) -> None:
    """`cfg` (another way of running the tiny test set, nothing cached) gives the serial run's numbers."""
    serial = record(tiny_run, "testset")["stats"]
    threads = torch.get_num_threads()
    try:
        run(["testset"], cfg)
    finally:
        torch.set_num_threads(threads)
    rec = record(cfg, "testset")
    assert rec["data"][0]["cached_cases"] == 0
    for v in ("cnn", "refine"):
        for key in ("power_hist", "relay_diff_hist", "connected_at_0dBm", "relays_mean"):
            assert rec["stats"][v][key] == serial[v][key]


@pytest.mark.slow  # spawns two processes that each import torch (~25 s on the shared 2-core box)
def test_worker_processes_give_the_same_numbers(tiny_run):
    _same_testset_numbers(tiny_run, replace(tiny_run, workers=2, cache_root=tiny_run.cache_root.parent / "cache_workers"))


@pytest.mark.slow  # starts a local Ray instance (~15 s)
def test_ray_tasks_give_the_same_numbers(tiny_run, tmp_path):
    pytest.importorskip("ray")
    # the data set too is made again, as Ray tasks
    _same_testset_numbers(tiny_run, replace(tiny_run, use_ray=True, out=tmp_path / "out", cache_root=tmp_path / "cache",
                                            data_root=tmp_path / "data"))
