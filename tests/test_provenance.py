"""What a run records of its environment: commit, libraries, CPU (`sim.provenance`)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from sim import provenance
from sim.provenance import LIBRARIES, describe, environment, same_environment


def _git(root: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, check=True).stdout.strip()


def test_the_commit_says_when_tracked_files_changed(tmp_path: Path) -> None:
    if subprocess.run(["git", "--version"], capture_output=True).returncode != 0:
        pytest.skip("no git")
    assert provenance._commit(tmp_path) == "unknown"  # not a checkout (e.g. an installed wheel)
    _git(tmp_path, "init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    _git(tmp_path, "add", "a.py")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one")
    head = _git(tmp_path, "rev-parse", "--short=10", "HEAD")
    assert provenance._commit(tmp_path) == head
    (tmp_path / "notes.txt").write_text("untracked files do not run\n")
    assert provenance._commit(tmp_path) == head
    (tmp_path / "a.py").write_text("x = 2\n")
    assert provenance._commit(tmp_path) == head + "+dirty"


@pytest.mark.parametrize("flags, expect", [
    ("fpu sse4_2 avx avx2 fma", "(avx2, no bf16 units)"),
    ("fpu sse4_2 avx avx2 avx512f avx512_bf16", "(avx512f, bf16 units)"),
    ("fpu sse4_2 avx avx2 avx512f amx_bf16 amx_tile", "(avx512f, bf16 units)"),
    ("fp asimd", "(no bf16 units)"),
])
def test_the_cpu_names_its_vector_width_and_bf16_units(tmp_path: Path, flags: str, expect: str) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: {flags}\n\n"
                    f"processor\t: 1\nmodel name\t: Other\nflags\t\t: fpu\n")
    assert provenance.cpu_description(info) == f"Test CPU 9000 {expect}"


def test_this_environment_names_every_library_and_compares_without_the_cpu() -> None:
    env = environment()
    assert set(LIBRARIES) <= set(env) and env["commit"] and env["python"] and "bf16 units" in env["cpu"]
    assert env["numpy"] == __import__("numpy").__version__
    assert environment() is env  # one git call per process
    line = describe(env)
    assert line.startswith(f"commit {env['commit']}, Python ") and all(f"{k} {env[k]}" in line for k in LIBRARIES)
    assert same_environment(dict(env), env)
    assert same_environment({**env, "cpu": "another"}, env)  # a cluster's nodes differ: reported only
    assert not same_environment({**env, "numpy": "0.1"}, env)
    assert not same_environment({**env, "commit": "abc"}, env)
    assert not same_environment(None, env)  # a row written before rows said
