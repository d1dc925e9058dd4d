"""Command line of the evaluation: one suite, or all, then RESULTS.md re-rendered."""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from controllers.evaluation.common import EvalError, LoadedModel, load_planner, machine_info, now_iso, write_result
from controllers.evaluation.config import PRESETS, SUITES, EvalConfig
from controllers.evaluation.report import render
from controllers.evaluation.snapshots import run_snapshots
from controllers.evaluation.teams import run_generalization, run_testset
from controllers.evaluation.timing import run_timing
from sim.version import add_version_flag
from sim.workers import ignore_further_interrupts, interrupt_in

RUNNERS = {
    "line": lambda cfg, model: run_snapshots("line", cfg, model),
    "circle": lambda cfg, model: run_snapshots("circle", cfg, model),
    "testset": run_testset,
    "generalization": run_generalization,
    "timing": run_timing,
}


def run_suite(suite: str, cfg: EvalConfig, model: LoadedModel) -> Path:
    """Run one suite, write its JSON record and re-render the report; returns the record's path."""
    started, t0 = now_iso(), time.perf_counter()
    result = RUNNERS[suite](cfg, model)
    record = {"suite": suite, "mode": cfg.mode, "command": cfg.command, "started": started,
              "seconds": time.perf_counter() - t0, "machine": machine_info(), "model": model.info, **result}
    return write_result(cfg.out, record)


def run(suites: list[str], cfg: EvalConfig) -> list[Path]:
    """Run `suites` in order with one loaded model; returns the JSON records written."""
    torch.set_num_threads(cfg.threads)
    model = load_planner(cfg.model)
    written = []
    for s in suites:
        path = run_suite(s, cfg, model)
        written.append(path)
        report = render(cfg.out)
        print(f"{s}: record {path}, figures under {cfg.out / 'figures'}, report {report}")
    return written


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m controllers.evaluate",
        description="Reproduce the paper's evaluation (§III): line, circle, test set, generalization, timing. "
                    "Writes <out>/results/<suite>_<mode>.json, <out>/figures/*.png and <out>/RESULTS.md.",
        epilog="quick: minutes (2,000 test teams, 200 + 100 large teams, 3 timing repeats); full: the paper's "
               "sizes (105,000 + 3,000 + 1,500 teams, 10 repeats), hours, resumable. Missing data sets are "
               "generated from their seeds under --data-root; per-case results are cached under --cache.")
    add_version_flag(ap)
    ap.add_argument("suite", choices=[*SUITES, "all", "report"], help="what to run ('report': only re-render RESULTS.md)")
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--quick", dest="mode", action="store_const", const="quick", help="small sizes (default)")
    size.add_argument("--full", dest="mode", action="store_const", const="full", help="the paper's sizes")
    ap.add_argument("--model", type=Path, default=None, help="ConvAE weights (default assets/models/convae.pt)")
    ap.add_argument("--out", type=Path, default=Path("evaluation"),
                    help="output folder (default evaluation/, git-ignored; --out docs regenerates the shipped report)")
    ap.add_argument("--data-root", type=Path, default=Path("data"), help="where test sets live (default data)")
    ap.add_argument("--cache", type=Path, default=Path("data/eval"), help="per-case result cache (default data/eval)")
    ap.add_argument("--workers", type=int, default=1, help="processes for generating data sets and evaluating cases (default 1)")
    ap.add_argument("--ray", action="store_true",
                    help="run data set shards and case chunks as Ray tasks on a local Ray instance (needs the 'cluster' extra)")
    ap.add_argument("--ray-address", default=None, metavar="ADDR",
                    help="run them on an existing Ray cluster instead (e.g. auto or ray://host:10001); implies --ray")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: a shared 2-core machine runs one thread several times faster)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    ap.set_defaults(mode="quick")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    try:
        if args.suite == "report":
            if not args.out.is_dir():
                raise EvalError(f"no folder {args.out} to report on; run a suite first "
                                f"(e.g. python -m controllers.evaluate line --quick --out {args.out})")
            try:
                print(f"report written to {render(args.out)}")
            except OSError as exc:
                raise EvalError(f"cannot write {args.out / 'RESULTS.md'}: {exc.strerror or exc}") from None
            return 0
        if args.workers < 1 or args.threads < 1:
            raise EvalError("--workers and --threads must be at least 1")
        cfg = replace(PRESETS[args.mode](), out=args.out, model=args.model, data_root=args.data_root,
                      cache_root=args.cache, workers=args.workers, threads=args.threads, progress=not args.no_progress,
                      use_ray=args.ray or args.ray_address is not None, ray_address=args.ray_address,
                      command="python -m controllers.evaluate " + shlex.join(argv))
        run(list(SUITES) if args.suite == "all" else [args.suite], cfg)
    except EvalError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, SystemError) as exc:
        if interrupt_in(exc) is None:
            raise
        ignore_further_interrupts()
        print("\ninterrupted: cached per-case results and finished data set shards are kept; "
              "rerun the same command to continue", file=sys.stderr)
        return 130
    return 0
