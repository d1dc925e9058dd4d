"""Shared pieces of the evaluation: model loading, scoring a team, run records on disk.

A suite's result is one JSON file, `<out>/results/<suite>_<mode>.json`, holding its
numbers, the command, the machine and the model; `controllers.evaluation.report`
renders RESULTS.md from whatever JSON files exist, so suites run separately never
erase each other.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import platform
import sys
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from controllers.convae.model import RETRAIN_HINT
from controllers.planner import DEFAULT_WEIGHTS, ConvAEPlanner, DisconnectedPlanWarning, Plan
from sim.provenance import environment
from sim.radio import ChannelModel, algebraic_connectivity, power_to_connect

REFERENCE = ChannelModel(0.0)  # the paper scores every configuration at 0 dBm
ROOT = Path(__file__).resolve().parents[2]


class EvalError(ValueError):
    """A user-facing problem (missing model, unwritable folder): printed as one line."""


@dataclass(frozen=True)
class Score:
    """How good one relay configuration is (paper §III): relays used, λ2 at 0 dBm, power to connect."""

    n_relay: int
    lambda2: float
    power_dbm: float  # lowest power (0.2 dB steps from 0 dBm) that connects it; inf if none does

    def as_dict(self) -> dict:
        return {"relays": self.n_relay, "lambda2": self.lambda2, "power_dbm": self.power_dbm}


def score(task_xy: np.ndarray, relay_xy: np.ndarray) -> Score:
    """Score [task; relay] (`(N, 2)`, `(M, 2)`) as the paper does: λ2 at 0 dBm and power to connect."""
    team = np.vstack([task_xy, np.asarray(relay_xy, float).reshape(-1, 2)])
    return Score(len(team) - len(task_xy), algebraic_connectivity(team, REFERENCE), power_to_connect(team))


@dataclass
class LoadedModel:
    """A ConvAE planner plus what the report says about the weights it runs."""

    planner: "EvalPlanner"
    path: Path  # the weights file
    info: dict  # path, sha256, training summary


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _display_path(path: Path) -> str:
    """Repository-relative when inside the checkout, so reports do not leak absolute paths."""
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def model_summary(path: Path, meta: dict, arch: dict) -> dict:
    """The fields of a model's meta that say what it is (not its whole training history)."""
    cfg = {**meta.get("train_config", {}), **arch}
    hist = meta.get("history") or [{}]
    return {
        "path": _display_path(path), "sha256": file_sha256(path)[:16],
        "training_minutes": meta.get("minutes"), "steps": meta.get("steps"),
        "samples_seen": meta.get("samples_seen"), "train_data": meta.get("data"),
        "samples_in_data": meta.get("samples_in_data"), "world_size": meta.get("world_size"),
        "image_size": cfg.get("image_size"), "width": cfg.get("width"), "skip": cfg.get("skip"),
        "batch": cfg.get("batch"), "lr": cfg.get("lr"), "val_mse": hist[-1].get("val_mse"),
        "margin_db": meta.get("margin_db", 0.0), "init_from": meta.get("init_from"),
    }


class EvalPlanner(ConvAEPlanner):
    """ConvAEPlanner that reuses its last inference, so a team's raw and refined plans run the net once."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (input (B, S, S), output (B, S, S))

    def infer(self, images: np.ndarray) -> np.ndarray:
        last = self._last
        if last is not None and last[0].shape == images.shape and np.array_equal(last[0], images):
            return last[1].copy()
        out = super().infer(images)
        self._last = (np.array(images, copy=True), out.copy())
        return out

    def plan_detailed(self, *args, **kwargs) -> Plan:  # noqa: ANN002, ANN003
        """As the planner's, without its DisconnectedPlanWarning: the evaluation scores those plans."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DisconnectedPlanWarning)
            return super().plan_detailed(*args, **kwargs)

    def forget(self) -> None:
        """Drop the remembered inference (timings must include the net every call)."""
        self._last = None

    def plan_variants(self, task_xy: np.ndarray) -> tuple[dict[str, Plan], float]:
        """Plans at 0 dBm of every evaluated variant from one inference: `cnn` (the planner's
        extraction, adaptive count), `cnn_peaks` (the paper's count: the peaks alone) and `refine`;
        and the seconds of the raw pipeline (net included)."""
        extract, refine = self._extract, self.refine  # the explicit setting (None: the defaults)
        self.refine = False
        try:
            t0 = time.perf_counter()
            plans = {"cnn": self.plan_detailed(task_xy, 0.0)}
            seconds = time.perf_counter() - t0
            self.extract = replace(self.extract, connect=False)
            plans["cnn_peaks"] = self.plan_detailed(task_xy, 0.0)
            self.extract, self.refine = extract, True
            plans["refine"] = self.plan_detailed(task_xy, 0.0)
        finally:
            self.extract, self.refine = extract, refine
        return plans, seconds


def load_planner(path: Path | None) -> LoadedModel:
    """The ConvAE planner for `path` (default: the shipped weights), or a one-line EvalError."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise EvalError(f"ConvAE weights not found: {_display_path(path)}; pass --model PATH "
                        f"(e.g. runs/<run>/model.pt) or {RETRAIN_HINT}")
    try:
        planner = EvalPlanner.load(path)
    except (FileNotFoundError, ValueError) as exc:
        raise EvalError(str(exc)) from None
    return LoadedModel(planner, path, model_summary(path, planner.meta, asdict(planner.model.cfg)))


def machine_info() -> dict:
    """CPU (with its vector width and bf16 units), cores, library versions and the load when the run
    ended: timings mean nothing without them."""
    env = environment()
    return {"cpu": env["cpu"], "cores": os.cpu_count(), "torch": env["torch"],
            "torch_threads": torch.get_num_threads(), "numpy": env["numpy"], "python": env["python"],
            "platform": platform.platform(), "git_commit": env["commit"],
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def source_fingerprint() -> str:
    """Hash of the code that turns a team into a scored plan: cached per-case results go stale with it."""
    import controllers.convae.extract as extract
    import controllers.convae.images as images
    import controllers.expert as expert
    import controllers.planner as planner
    import sim.radio as radio

    h = hashlib.sha256()
    for mod in (planner, extract, images, expert, radio):
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()[:12]


def now_iso() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def ensure_dir(path: Path) -> Path:
    """Create `path` or raise a one-line EvalError naming it."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EvalError(f"cannot create folder {path}: {exc.strerror}") from None
    return path


def _jsonable(x):
    """numpy scalars/arrays and inf/nan to plain JSON (inf -> "inf", so the file stays valid JSON)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if np.isfinite(x) else ("inf" if x > 0 else "-inf" if x < 0 else "nan")
    if isinstance(x, Path):
        return _display_path(x)
    return x


def result_path(out: Path, suite: str, mode: str) -> Path:
    return out / "results" / f"{suite}_{mode}.json"


def write_result(out: Path, record: dict) -> Path:
    """Write one suite's record atomically; returns its path."""
    path = result_path(out, record["suite"], record["mode"])
    ensure_dir(path.parent)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(_jsonable(record), indent=1, ensure_ascii=False) + "\n")
    os.replace(tmp, path)
    return path


def read_results(out: Path) -> list[dict]:
    """Every suite record under `<out>/results/` (unreadable files are skipped with a note)."""
    records = []
    for p in sorted((out / "results").glob("*.json")):
        try:
            records.append(json.loads(p.read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            print(f"warning: skipping unreadable result {p}: {exc}", file=sys.stderr)
    return records


def as_float(x) -> float:
    """Inverse of `_jsonable` for numbers stored as "inf"/"nan"."""
    return float(x) if x is not None else float("nan")


def figure_path(out: Path, suite: str, mode: str, what: str) -> tuple[Path, str]:
    """(absolute path to write, path relative to `out` for the report) of one figure."""
    rel = f"figures/{suite}_{mode}_{what}.png"
    return ensure_dir(out / "figures") / f"{suite}_{mode}_{what}.png", rel
