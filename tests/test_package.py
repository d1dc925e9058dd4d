"""The wheel works where users install it: outside the checkout, in a fresh virtual environment.

Opt-in (`pytest -m slow`): it builds the wheel, creates a venv, installs torch's CPU build
and the wheel's dependencies (minutes, and the package index must be reachable), then runs
the planner, a 10 s patrol and the line test from an empty folder.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_wheel_carries_the_assets(tmp_path: Path) -> None:
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "-q", "-w", str(tmp_path)],
                   check=True, capture_output=True, timeout=300)
    names = zipfile.ZipFile(next(tmp_path.glob("relaynet-*.whl"))).namelist()
    for need in ("assets/models/convae.pt", "assets/models/README.md", "assets/models/convae_fast.pt",
                 "assets/models/convae_fast.md", "assets/models/convae.onnx", "assets/models/convae_fast.onnx", "assets/city/city.xml",
                 "assets/robots/diffbot/diffbot.xml", "sim/scenarios/battery.toml"):
        assert need in names, need


def test_every_result_the_docs_cite_is_in_the_repository() -> None:
    """Each `docs/results/...` path that README.md and docs/*.md cite is tracked by git, so a fresh
    clone has the tables (a `battery/` ignore rule once kept every results folder of that name out)."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    text = "\n".join(p.read_text() for p in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))])
    cited = sorted({m.rstrip(".,)`") for m in re.findall(r"docs/results/[A-Za-z0-9_./-]+", text)})
    tracked = subprocess.run(["git", "ls-files", "docs/results"], cwd=REPO, check=True, capture_output=True,
                             text=True).stdout.splitlines()
    missing = [c for c in cited if not any(t == c or t.startswith(c.rstrip("/") + "/") for t in tracked)]
    assert cited and not missing, missing


@pytest.mark.slow
def test_wheel_installs_and_runs_outside_the_checkout(tmp_path: Path) -> None:
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "-q", "-w", str(tmp_path / "whl")],
                   check=True, capture_output=True, timeout=300)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    torch_req = "torch==" + __import__("torch").__version__.split("+")[0]
    subprocess.run([py, "-m", "pip", "install", "-q", torch_req], check=True, timeout=900)
    subprocess.run([py, "-m", "pip", "install", "-q", str(next((tmp_path / "whl").glob("*.whl")))], check=True,
                   timeout=1800)
    work = tmp_path / "elsewhere"
    work.mkdir()

    def run(*args: str) -> str:
        proc = subprocess.run([py, *args], cwd=work, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return proc.stdout

    out = run("-c", "import numpy as np; from controllers.planner import ConvAEPlanner, DEFAULT_WEIGHTS; "
                    "print(DEFAULT_WEIGHTS); print(len(ConvAEPlanner.load().plan(np.array([[-34.91, 0], [34.91, 0]]))))")
    assert "site-packages" in out and out.strip().endswith("2")
    # the fp32 path runs the shipped ONNX twin from the installed package
    out = run("-c", "from controllers.planner import ConvAEPlanner, FAST_WEIGHTS; "
                    "print(ConvAEPlanner.load(FAST_WEIGHTS, precision='fp32').runtime)")
    assert out.strip() == "onnx"
    assert "connected at 100.00%" in run("-m", "sim.patrol", "--duration", "10", "--no-progress", "--out", "rec")
    assert "relaynet" in run("-m", "sim.patrol", "--version")
    run("-m", "controllers.evaluate", "line", "--quick", "--out", "eval", "--no-progress")
    assert (work / "eval" / "RESULTS.md").exists()
