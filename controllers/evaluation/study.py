"""A controlled model study: named ConvAE variants, one training budget, one score.

Every variant trains from scratch for the same CPU time of its training process
(`--budget-cpu-minutes`: other load on the machine slows a run down but does not change
what it gets), on one thread, so that two variants can share the 2 cores ("lanes").
Each run writes model snapshots at equal fractions of its budget; every snapshot is
scored the same way, on the same held-out validation teams, with the planner's own
pipeline and the evaluation's own scoring (`controllers.evaluation`): raw CNN, 0 dBm,
no refine, no margin, relays extracted as the paper describes (the count is the peaks'); the
planner's adaptive count (`controllers.convae.extract`) is scored beside it. Results are JSON files under `docs/results/study/`; the report
`docs/MODEL_STUDY.md` and its figure are generated from them, never typed.

    python -m controllers.evaluation.study list
    python -m controllers.evaluation.study run --variants skip,paper,skip-coord --lanes 2
    python -m controllers.evaluation.study report

A finished variant is skipped on the next `run` (its result file exists); an
interrupted one resumes from its training checkpoint.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from sim.version import add_version_flag
from sim.workers import interrupt_in

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Variant:
    """One arm of the study: what it changes relative to the baseline, as training flags."""

    name: str
    lever: str  # which question it answers ("baseline", "topology", "loss", ...)
    summary: str
    flags: tuple[str, ...] = ()  # extra `controllers.training.train` arguments
    data: str = "train128"  # key of StudyConfig.data


BASE_FLAGS = ("--image-size", "128", "--width", "64", "--topology", "skip")

VARIANTS: dict[str, Variant] = {v.name: v for v in [
    Variant("skip", "baseline", "skip connections, width 64, 128-px teams, fixed 31k set, MSE, cosine LR"),
    Variant("paper", "topology", "the paper's topology (no skips), otherwise the baseline",
            ("--topology", "paper")),
    Variant("skip-coord", "topology", "baseline + CoordConv input channels", ("--coord",)),
    Variant("skip-peak", "loss", "squared error weighted 1 + 15 x target (toward blob peaks)",
            ("--loss", "peak", "--peak-weight", "15")),
    Variant("skip-4k", "data size", "a 4,000-sample subset of the fixed set (repeated ~7x)",
            ("--max-samples", "4000")),
    Variant("skip-fresh", "fresh data", "one expert worker feeding new samples into a rolling 4,096 pool",
            ("--fresh-workers", "1", "--fresh-pool", "4096")),
    Variant("skip-w32", "width", "width 32", ("--width", "32")),
    Variant("skip-w128", "width", "width 128 (the paper's)", ("--width", "128")),
    Variant("skip-256", "resolution", "trained on 256-px teams (60k), each at the smallest image that holds it",
            ("--image-size", "256", "--size-buckets"), data="train256"),
    Variant("skip-256-long", "long chains", "skip-256, teams the expert serves with 8+ relays drawn 3x as often",
            ("--image-size", "256", "--size-buckets", "--long-chain-relays", "8", "--long-chain-factor", "3"),
            data="train256"),
    Variant("skip-const", "LR schedule", "constant learning rate after the warm-up (no cosine decay)",
            ("--schedule", "constant")),
]}

DATA_HINTS = {
    "train128": "python -m controllers.training.dataset generate --task-agents 2-6 --samples 31000 --seed 1 "
                "--image-size 128 --out data/train128",
    "train256": "python -m controllers.training.dataset generate --task-agents 2-6 --samples 60000 --seed 2 "
                "--image-size 256 --method gradient --out data/train256",
    "val": "python -m controllers.training.dataset generate --task-agents 2-6 --samples 500 --seed 1003 "
           "--image-size 256 --out data/val256",
}


@dataclass
class StudyConfig:
    """Where the study reads and writes, and the budget every variant gets."""

    budget_cpu_minutes: float = 8.0
    snapshots: int = 4
    lanes: int = 2  # variants trained at once, one thread each
    val: Path = ROOT / "data" / "val256"
    teams: int = 500
    runs: Path = ROOT / "runs" / "study"
    results: Path = ROOT / "docs" / "results" / "study"
    data: dict[str, Path] = field(default_factory=lambda: {"train128": ROOT / "data" / "train128",
                                                           "train256": ROOT / "data" / "train256"})
    seed: int = 0
    progress: bool = True
    extra_flags: tuple[str, ...] = ()  # appended to every variant's training flags (tests: tiny runs)


class StudyError(ValueError):
    """A user-facing problem, printed as one line."""


def _merged_flags(v: Variant) -> list[str]:
    """The baseline's flags with the variant's own values replacing them (one value per flag)."""
    own = set(a for a in v.flags if a.startswith("--"))
    base = [x for k, x in zip(BASE_FLAGS[::2], zip(BASE_FLAGS[::2], BASE_FLAGS[1::2])) if k not in own]
    return [t for pair in base for t in pair] + list(v.flags)


def train_command(v: Variant, cfg: StudyConfig) -> list[str]:
    """The `controllers.training.train` command line of variant `v` under the study's budget."""
    data = cfg.data.get(v.data)
    if data is None:
        raise StudyError(f"variant {v.name} needs data set {v.data!r}, which this study does not define")
    return [sys.executable, "-m", "controllers.training.train", "--data", str(data), "--run", str(run_dir(cfg, v.name)),
            *_merged_flags(v), "--budget-cpu-minutes", str(cfg.budget_cpu_minutes),
            "--snapshots", str(cfg.snapshots), "--threads", "1", "--seed", str(cfg.seed),
            "--eval-every", "1000", *cfg.extra_flags]


def score_model(path: Path, ds, rows: np.ndarray, margin_db: float = 0.0, adaptive: bool = False) -> dict:
    """Raw-CNN statistics of a model file on data set rows (see `score_planner`).

    `adaptive=False` extracts relays as the paper describes (the count is the peaks'), the
    study's yardstick for comparing models; `adaptive=True` with the planner's default
    extraction, whose count adapts until the team connects (`controllers.convae.extract`).
    """
    import torch

    from controllers.convae.extract import ExtractConfig
    from controllers.planner import ConvAEPlanner

    torch.set_num_threads(1)
    return score_planner(ConvAEPlanner.load(path, margin_db=margin_db, extract=ExtractConfig(connect=adaptive)),
                         ds, rows)


def score_planner(planner, ds, rows: np.ndarray) -> dict:
    """Raw-CNN statistics of a `ConvAEPlanner` (its refine flag ignored) on data set rows.

    The evaluation's own scoring: per-case `score()`s summarized by
    `controllers.evaluation.teams.variant_stats`, as the test-set suite scores its "CNN" column.
    """
    from controllers.evaluation.common import score
    from controllers.evaluation.teams import team, variant_stats
    from controllers.planner import DisconnectedPlanWarning

    a: dict[str, list] = {f"{k}_{q}": [] for k in ("expert", "cnn") for q in ("relays", "lambda2", "power")}
    refine, planner.refine = planner.refine, False
    margin_db = planner.margin_db  # the raw CNN's
    try:
        with warnings.catch_warnings():  # disconnected plans are what this scores
            warnings.simplefilter("ignore", DisconnectedPlanWarning)
            plans = [(task_xy, expert_xy, planner.plan_detailed(task_xy, 0.0).relay_xy)
                     for task_xy, expert_xy in (team(ds, int(r)) for r in rows)]
    finally:
        planner.refine = refine
    for task_xy, expert_xy, relays in plans:
        for key, rel in (("expert", expert_xy), ("cnn", relays)):
            s = score(task_xy, rel)
            a[f"{key}_relays"].append(s.n_relay)
            a[f"{key}_lambda2"].append(s.lambda2)
            a[f"{key}_power"].append(s.power_dbm)
    arrays = {k: np.asarray(v, np.int64 if k.endswith("_relays") else np.float64) for k, v in a.items()}
    st = variant_stats(arrays, "cnn", (-3, 3))
    conn = arrays["cnn_power"] == 0.0
    exact = arrays["cnn_relays"] == arrays["expert_relays"]
    return {"cases": st["cases"], "connected": st["fraction_connected"], "power_mean_dbm": st["power_mean_dbm"],
            "never_connected": st["never_connected"], "relay_diff_mean": st["relay_diff_mean"],
            "relays_mean": st["relays_mean"], "expert_relays_mean": float(arrays["expert_relays"].mean()),
            "exact_count": float(exact.mean()), "missing_relay_failures": int((~conn & (
                arrays["cnn_relays"] < arrays["expert_relays"])).sum()),
            "lambda2_ratio_median": st["lambda2_ratio_median"], "margin_db": margin_db,
            "by_expert_relays": by_relay_count(arrays["expert_relays"], conn)}


RELAY_BUCKETS = ((1, 1), (2, 3), (4, 5), (6, 7), (8, 9), (10, 10**6))


def by_relay_count(expert_relays: np.ndarray, conn: np.ndarray) -> list[dict]:
    """Connected share per bucket of the expert's relay count `(S,)`: where the failures are."""
    out = []
    for lo, hi in RELAY_BUCKETS:
        m = (expert_relays >= lo) & (expert_relays <= hi)
        if m.any():
            label = str(lo) if lo == hi else (f"{lo}+" if hi > 10**5 else f"{lo}-{hi}")
            out.append({"relays": label, "cases": int(m.sum()), "connected": float(conn[m].mean())})
    return out


def expert_slack(ds, rows: np.ndarray) -> dict:
    """Share of the expert's own configurations still connected 0.5 and 1 dB below 0 dBm:
    how much placement error the targets the CNN imitates can absorb."""
    from controllers.evaluation.teams import team
    from sim.radio import ChannelModel, connected

    out = {}
    for db in (0.5, 1.0):
        ch = ChannelModel(-db)
        out[f"connected_at_minus_{db:g}dB"] = float(np.mean([connected(np.vstack(team(ds, int(r))), ch)
                                                              for r in rows]))
    return out


def _load_val(cfg: StudyConfig):
    from controllers.training.dataset import load

    try:
        ds = load(cfg.val)
    except ValueError:
        raise StudyError(f"no validation teams in {cfg.val}; make them with `{DATA_HINTS['val']}`") from None
    return ds, np.arange(min(cfg.teams, len(ds)))


def budget_tag(cfg: StudyConfig) -> str:
    """`8cpumin`: results and runs of different budgets live side by side."""
    return f"{cfg.budget_cpu_minutes:g}cpumin"


def result_path(cfg: StudyConfig, name: str) -> Path:
    return cfg.results / f"{name}--{budget_tag(cfg)}.json"


def run_dir(cfg: StudyConfig, name: str) -> Path:
    return cfg.runs / budget_tag(cfg) / name


def run_variant(v: Variant, cfg: StudyConfig, log) -> dict:
    """Train (or resume) variant `v`, score its snapshots, write and return its result record."""
    from controllers.convae.model import load_model

    run = run_dir(cfg, v.name)
    cmd = train_command(v, cfg)
    if (run / "last.pt").exists():
        cmd.append("--resume")
    run.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(run / "train.log", "a") as out:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
        rc = subprocess.call(cmd + ["--no-progress"], stdout=out, stderr=subprocess.STDOUT,
                             cwd=ROOT, env=env)
    if rc != 0:
        tail = (run / "train.log").read_text().strip().splitlines()[-1:] or ["(no output)"]
        raise StudyError(f"training {v.name} failed (exit {rc}): {tail[0]}; see {run / 'train.log'}")
    log(f"{v.name}: trained in {(time.perf_counter() - t0) / 60:.1f} min wall; scoring snapshots")
    ds, rows = _load_val(cfg)
    curve = []
    for snap in sorted(run.glob("snap_*.pt")):
        meta = load_model(snap)[1]
        s = score_model(snap, ds, rows)
        curve.append({"snapshot": snap.name, "cpu_minutes": meta.get("cpu_minutes"), "steps": meta.get("steps"),
                      "samples_seen": meta.get("samples_seen"), "wall_minutes": meta.get("minutes"), **s})
        log(f"{v.name}: {snap.name} ({meta.get('cpu_minutes', 0):.1f} CPU min): "
            f"connected {100 * s['connected']:.1f} %")
    model_meta = load_model(run / "model.pt")[1]
    final = score_model(run / "model.pt", ds, rows)
    record = {
        "variant": asdict(v), "budget_cpu_minutes": cfg.budget_cpu_minutes, "val": _rel(cfg.val),
        "teams": int(len(rows)),
        "command": " ".join(["python", *[c for c in cmd[1:] if c != "--resume"]]).replace(str(ROOT) + "/", ""),
        "train": {k: model_meta.get(k) for k in ("steps", "samples_seen", "samples_in_data", "minutes",
                                                 "cpu_minutes", "bf16", "fresh", "torch")},
        "final": final, "final_margin_0p5": score_model(run / "model.pt", ds, rows, margin_db=0.5),
        "final_adaptive": score_model(run / "model.pt", ds, rows, adaptive=True),
        "val_expert": expert_slack(ds, rows),
        "curve": curve, "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count()},
    }
    cfg.results.mkdir(parents=True, exist_ok=True)
    tmp = result_path(cfg, v.name).with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(result_path(cfg, v.name))
    log(f"{v.name}: connected {100 * final['connected']:.1f} % -> {_rel(result_path(cfg, v.name))}")
    return record


def _rel(p: Path) -> str:
    try:
        return str(Path(p).resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


def score_run(model: Path, label: str, summary: str, cfg: StudyConfig) -> Path:
    """Score any model file (e.g. a longer, multi-stage run) the study's way; written to
    `<results>/longer/<label>.json` and reported beside, not inside, the equal-budget tables."""
    from controllers.training.card import stages
    from controllers.convae.model import load_model

    try:
        meta = load_model(model)[1]
    except (FileNotFoundError, ValueError) as exc:
        raise StudyError(str(exc)) from None
    ds, rows = _load_val(cfg)
    chain = stages(meta)
    record = {"variant": {"name": label, "lever": "longer run", "summary": summary}, "model": _rel(model),
              "val": _rel(cfg.val), "teams": int(len(rows)), "stages": chain,
              "train": {"minutes": sum(st.get("minutes") or 0 for st in chain),
                        "samples_seen": sum(st.get("samples_seen") or 0 for st in chain)},
              "final": score_model(model, ds, rows), "final_margin_0p5": score_model(model, ds, rows, margin_db=0.5),
              "final_adaptive": score_model(model, ds, rows, adaptive=True),
              "val_expert": expert_slack(ds, rows)}
    out = cfg.results / "longer" / f"{label}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1))
    return out


def rescore_adaptive(cfg: StudyConfig, log=print, force: bool = False) -> int:
    """Add the adaptive-count score (`final_adaptive`) to every result record that lacks it (every
    record with `force`, after the extraction changed) and whose model file is still on disk;
    returns how many were updated."""
    ds, rows = _load_val(cfg)
    done = 0
    for path in sorted(cfg.results.glob("*.json")) + sorted((cfg.results / "longer").glob("*.json")):
        rec = json.loads(path.read_text())
        if "final_adaptive" in rec and not force:
            continue
        model = (ROOT / rec["model"] if "model" in rec
                 else cfg.runs / f"{rec['budget_cpu_minutes']:g}cpumin" / rec["variant"]["name"] / "model.pt")
        if not model.is_file() or rec.get("val") != _rel(cfg.val) or rec.get("teams") != len(rows):
            log(f"{path.name}: skipped (model {_rel(model)} missing, or scored on other teams)")
            continue
        rec["final_adaptive"] = score_model(model, ds, rows, adaptive=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(rec, indent=1))
        tmp.replace(path)
        log(f"{path.name}: adaptive count {100 * rec['final_adaptive']['connected']:.1f} % connected")
        done += 1
    return done


def run_study(names: list[str], cfg: StudyConfig) -> list[dict]:
    """Run every named variant not yet finished, `cfg.lanes` at a time; returns all their records."""
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise StudyError(f"unknown variant(s) {', '.join(unknown)}; `python -m controllers.evaluation.study list` "
                         "shows them")
    for key in {VARIANTS[n].data for n in names}:
        if key not in cfg.data or not any(Path(cfg.data[key]).glob("shard_*.npz")):
            raise StudyError(f"training data {key!r} missing in {cfg.data.get(key)}; make it with "
                             f"`{DATA_HINTS.get(key, 'controllers.training.dataset generate')}`")
    _load_val(cfg)
    try:
        cfg.results.mkdir(parents=True, exist_ok=True)
        cfg.runs.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StudyError(f"cannot write the study's folders: {exc}") from None
    todo = [n for n in names if not result_path(cfg, n).exists()]
    from tqdm import tqdm

    bar = tqdm(total=len(names), initial=len(names) - len(todo), unit="variant", disable=not cfg.progress,
               desc=f"study ({cfg.budget_cpu_minutes:g} CPU min each, {cfg.lanes} lanes)")

    def one(name: str) -> dict:
        rec = run_variant(VARIANTS[name], cfg, bar.write)
        bar.update(1)
        return rec

    with ThreadPoolExecutor(max_workers=max(1, cfg.lanes)) as pool:
        list(pool.map(one, todo))
    bar.close()
    return [json.loads(result_path(cfg, n).read_text()) for n in names]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m controllers.evaluation.study", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    add_version_flag(ap)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="the registered variants")
    r = sub.add_parser("run", help="train and score variants (skips finished ones)")
    d = StudyConfig()
    r.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names (default: all)")
    r.add_argument("--budget-cpu-minutes", type=float, default=d.budget_cpu_minutes)
    r.add_argument("--snapshots", type=int, default=d.snapshots, help="learning-curve points per run")
    r.add_argument("--lanes", type=int, default=d.lanes, help="variants trained at once (one core each)")
    r.add_argument("--val", type=Path, default=d.val, help="held-out validation teams")
    r.add_argument("--teams", type=int, default=d.teams)
    r.add_argument("--runs", type=Path, default=d.runs, help="training runs (checkpoints, snapshots)")
    r.add_argument("--results", type=Path, default=d.results, help="result JSON files")
    sc = sub.add_parser("score", help="score a model file (a longer run) the study's way, for the report")
    sc.add_argument("--model", type=Path, required=True)
    sc.add_argument("--label", required=True, help="its name in the report")
    sc.add_argument("--summary", default="", help="one line: how it was trained")
    sc.add_argument("--val", type=Path, default=d.val)
    sc.add_argument("--teams", type=int, default=d.teams)
    sc.add_argument("--results", type=Path, default=d.results)
    rs = sub.add_parser("rescore", help="add the adaptive-count extraction's score to result files lacking it")
    rs.add_argument("--val", type=Path, default=d.val)
    rs.add_argument("--teams", type=int, default=d.teams)
    rs.add_argument("--runs", type=Path, default=d.runs)
    rs.add_argument("--results", type=Path, default=d.results)
    rs.add_argument("--force", action="store_true", help="rescore records that already have the score")
    rep = sub.add_parser("report", help="write docs/MODEL_STUDY.md and its figure from the result files")
    rep.add_argument("--results", type=Path, default=d.results)
    rep.add_argument("--out", type=Path, default=ROOT / "docs" / "MODEL_STUDY.md")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "list":
            for v in VARIANTS.values():
                print(f"{v.name:12s} {v.lever:12s} {v.summary}")
            return 0
        if args.cmd == "run":
            cfg = StudyConfig(budget_cpu_minutes=args.budget_cpu_minutes, snapshots=args.snapshots,
                              lanes=args.lanes, val=args.val, teams=args.teams, runs=args.runs,
                              results=args.results)
            recs = run_study([n for n in args.variants.split(",") if n], cfg)
            for rec in recs:
                print(f"{rec['variant']['name']:12s} connected {100 * rec['final']['connected']:.1f} %")
            print(f"results in {_rel(cfg.results)}; `python -m controllers.evaluation.study report` writes the report")
            return 0
        if args.cmd == "score":
            cfg = StudyConfig(val=args.val, teams=args.teams, results=args.results)
            print(f"wrote {_rel(score_run(args.model, args.label, args.summary, cfg))}")
            return 0
        if args.cmd == "rescore":
            cfg = StudyConfig(val=args.val, teams=args.teams, runs=args.runs, results=args.results)
            print(f"updated {rescore_adaptive(cfg, force=args.force)} result file(s) in {_rel(cfg.results)}")
            return 0
        from controllers.evaluation.study_report import write_report

        path = write_report(args.results, args.out)
        print(f"wrote {_rel(path)}")
        return 0
    except StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, SystemError) as exc:
        if interrupt_in(exc) is None:
            raise
        print("\ninterrupted: finished variants are kept, the running ones resume from their checkpoints",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
