"""Held-out team sets: the 2-6 test set (paper Fig. 6) and 8/12-agent generalization (Fig. 8).

Each case is one task team with the expert's relays from the data set (hybrid expert,
MST seed); the CNN is run raw and with `refine=True`, and all three are scored at 0 dBm.
Per-case results are cached in chunks (`<cache>/<set>/<how it was made>/<model sha>-<code sha>/chunk_*.npz`,
written atomically), so an interrupted run continues where it stopped and a changed
model or pipeline never reuses stale numbers.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from tqdm import tqdm

from controllers.training.dataset import TeamDataset, generate, load, write_atomic
from controllers.evaluation import paper
from controllers.evaluation.common import (REFERENCE, EvalError, EvalPlanner, LoadedModel, ensure_dir, figure_path, load_planner, score,
                                           source_fingerprint)
from controllers.evaluation.config import VARIANT_LABEL, VARIANTS, DatasetSpec, EvalConfig, TeamSetConfig
from controllers.evaluation.plots import (SnapshotPanel, diff_hist_counts, histograms, power_hist_counts,
                                          snapshot_grid, snapshot_title)
from controllers.evaluation.snapshots import plan_background
from controllers.expert import FAST_METHOD, optimize
from sim.radio import CONNECTED_TOL
from sim.workers import RayUnavailable, quiet_worker, ray_map, stop_workers



def ensure_dataset(spec: DatasetSpec, cfg: EvalConfig) -> tuple[Path, TeamDataset]:
    """Generate (or finish) the data set of `spec` under the data root, then load it."""
    path = cfg.data_root / spec.name
    try:
        generate(path, spec.generate_config(), workers=cfg.workers, progress=cfg.progress,
                 use_ray=cfg.use_ray, ray_address=cfg.ray_address)
    except ValueError as exc:  # a folder made with other arguments, or an unwritable one
        raise EvalError(str(exc)) from None
    return path, load(path)


def team(ds: TeamDataset, row: int) -> tuple[np.ndarray, np.ndarray]:
    """(task_xy (N, 2), expert relay_xy (M, 2)) of one data set row, padding removed."""
    return ds.task_xy[row, : ds.n_task[row]], ds.relay_xy[row, : ds.n_relay[row]]


def evaluate_chunk(planner: EvalPlanner, part: TeamDataset) -> dict[str, np.ndarray]:
    """Per-case arrays `(C,)` for the rows of `part`: the expert's and every variant's scores."""
    out: dict[str, list] = {f"{k}_{q}": [] for k in ("expert", *VARIANTS) for q in ("relays", "lambda2", "power")}
    out["cnn_seconds"] = []
    for r in range(len(part)):
        task_xy, expert_xy = team(part, r)
        plans, seconds = planner.plan_variants(task_xy)
        for key, relays in (("expert", expert_xy), *((v, plans[v].relay_xy) for v in VARIANTS)):
            s = score(task_xy, relays)
            out[f"{key}_relays"].append(s.n_relay)
            out[f"{key}_lambda2"].append(s.lambda2)
            out[f"{key}_power"].append(s.power_dbm)
        out["cnn_seconds"].append(seconds)
    arrays = {k: np.asarray(v, np.int64 if k.endswith("_relays") else np.float64) for k, v in out.items()}
    arrays["index"] = part.index
    arrays["n_task"] = part.n_task
    return arrays


_WORKER: dict[str, EvalPlanner] = {}  # the planner of a worker process
_RAY_PLANNERS: dict[str, EvalPlanner] = {}  # a Ray worker's planners, by the weights' sha256


def _init_worker(model_path: str, threads: int) -> None:
    quiet_worker()
    torch.set_num_threads(threads)
    _WORKER["planner"] = load_planner(Path(model_path)).planner


def _evaluate_in_worker(k: int, part: TeamDataset) -> tuple[int, dict[str, np.ndarray]]:
    return k, evaluate_chunk(_WORKER["planner"], part)


def _chunks_ray(cfg: EvalConfig, model: LoadedModel, todo: list[tuple[int, TeamDataset]]
                ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    # the weights travel as bytes through the object store: a cluster's nodes need not share a disk
    common = (model.path.read_bytes(), model.info["sha256"], cfg.threads)
    try:
        results = ray_map(_evaluate_on_ray, [(k, part) for k, part in todo], cfg.ray_address,
                          num_cpus=cfg.threads, common=common)
    except ImportError:  # pragma: no cover - depends on the environment
        raise EvalError("--ray needs the 'cluster' extra: pip install 'relaynet[cluster]'") from None
    try:
        yield from (res for _, res in results)
    except RayUnavailable as exc:
        raise EvalError(f"--ray: {exc}") from None


def _evaluate_on_ray(blob: bytes, sha256: str, threads: int, k: int, part: TeamDataset
                     ) -> tuple[int, dict[str, np.ndarray]]:
    """One chunk as a Ray task. The weights come as bytes, are written once per node (named by
    their checksum) and loaded once per Ray worker process, which keeps them for later tasks."""
    planner = _RAY_PLANNERS.get(sha256)
    if planner is None:
        import tempfile

        path = Path(tempfile.gettempdir()) / f"relaynet-eval-{sha256[:16]}.pt"
        if not path.exists():
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_bytes(blob)
            os.replace(tmp, path)
        torch.set_num_threads(threads)
        planner = _RAY_PLANNERS[sha256] = load_planner(path).planner
    return k, evaluate_chunk(planner, part)


def evaluated_chunks(cfg: EvalConfig, model: LoadedModel, todo: list[tuple[int, TeamDataset]]
                     ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """(chunk number, arrays) for every chunk in `todo`: in this process, in `cfg.workers`
    processes, or as Ray tasks (`cfg.use_ray` / `cfg.ray_address`).

    Workers are spawned (not forked: a fork after torch's OpenMP started can hang) and
    each loads the model once; results come back in completion order.
    """
    if (cfg.use_ray or cfg.ray_address) and todo:
        yield from _chunks_ray(cfg, model, todo)
        return
    if cfg.workers <= 1 or len(todo) <= 1:
        for k, part in todo:
            yield k, evaluate_chunk(model.planner, part)
        return
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(min(cfg.workers, len(todo)), mp_context=ctx, initializer=_init_worker,
                             initargs=(str(model.path), cfg.threads)) as pool:
        futures = [pool.submit(_evaluate_in_worker, k, part) for k, part in todo]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        except BaseException:  # Ctrl-C, a dead worker: unfinished chunks are scratch work
            stop_workers(pool)
            raise


def cache_dir(cfg: EvalConfig, spec: DatasetSpec, model: LoadedModel) -> Path:
    """Where per-case results of this data set, model and pipeline code live."""
    made = f"seed{spec.seed}-agents{spec.task_agents[0]}-{spec.task_agents[1]}-px{spec.image_size}"
    return cfg.cache_root / spec.name / made / f"{model.info['sha256'][:12]}-{source_fingerprint()}"


def evaluate_set(cfg: EvalConfig, spec: DatasetSpec, ts: TeamSetConfig, model: LoadedModel
                 ) -> tuple[dict[str, np.ndarray], dict]:
    """All per-case arrays `(S,)` of one data set (cached chunks reused), and where they came from."""
    path, ds = ensure_dataset(spec, cfg)
    cache = ensure_dir(cache_dir(cfg, spec, model))
    meta = {"data": str(path), "model": model.info, "code": source_fingerprint(), "chunk": ts.chunk}
    (cache / "meta.json").write_text(json.dumps(meta, indent=1))
    chunks = [np.arange(lo, min(lo + ts.chunk, len(ds))) for lo in range(0, len(ds), ts.chunk)]
    parts: list[dict | None] = []
    for k, rows in enumerate(chunks):
        f = cache / f"chunk_{k:05d}.npz"
        part = dict(np.load(f)) if f.exists() else None
        parts.append(part if part is not None and np.array_equal(part["index"], ds.index[rows]) else None)
    done = sum(len(rows) for rows, p in zip(chunks, parts) if p is not None)
    bar = tqdm(total=len(ds), initial=done, unit="team", disable=not cfg.progress, smoothing=0.05,
               desc=f"{spec.name}: expert vs CNN")
    t0 = time.perf_counter()
    todo = [(k, ds.subset(rows)) for k, rows in enumerate(chunks) if parts[k] is None]
    for k, arrays in evaluated_chunks(cfg, model, todo):
        parts[k] = arrays
        write_atomic(cache / f"chunk_{k:05d}.npz", arrays)
        bar.update(len(arrays["index"]))
    bar.close()
    arrays = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]} if parts else {}
    source = {"name": spec.name, "path": str(path), "cases": len(ds), "seed": spec.seed,
              "task_agents": list(spec.task_agents), "image_size": spec.image_size,
              "cache": str(cache), "cached_cases": done, "seconds_this_run": time.perf_counter() - t0}
    return arrays, source


def variant_stats(a: dict[str, np.ndarray], v: str, diff_range: tuple[int, int]) -> dict:
    """The paper's numbers for one variant over cases `a` (arrays `(S,)`), with histograms.

    Connected = power to connect is 0 dBm (λ2 > 5e-4 at 0 dBm). The relay difference and
    λ2 ratio are taken, like the paper's Fig. 6b, over the cases connected at 0 dBm.
    """
    power, n = a[f"{v}_power"], len(a[f"{v}_power"])
    conn = power == 0.0
    finite = np.isfinite(power)
    diff = a[f"{v}_relays"][conn] - a["expert_relays"][conn]
    ratio = a[f"{v}_lambda2"][conn] / np.maximum(a["expert_lambda2"][conn], CONNECTED_TOL)
    counts, over = power_hist_counts(power, paper.POWER_BINS_DBM)
    values, dcounts = diff_hist_counts(diff, *diff_range)
    nan = float("nan")
    return {
        "cases": n, "connected_at_0dBm": int(conn.sum()), "fraction_connected": float(conn.mean()) if n else nan,
        "never_connected": int((~finite).sum()),
        "power_mean_dbm": float(power[finite].mean()) if finite.any() else nan,
        "power_std_dbm": float(power[finite].std()) if finite.any() else nan,
        "power_max_dbm": float(power[finite].max()) if finite.any() else nan,
        "relay_diff_mean": float(diff.mean()) if len(diff) else nan,
        "relay_diff_std": float(diff.std()) if len(diff) else nan,
        "relays_mean": float(a[f"{v}_relays"].mean()) if n else nan,
        "lambda2_ratio_median": float(np.median(ratio)) if len(ratio) else nan,
        "lambda2_ratio_mean": float(ratio.mean()) if len(ratio) else nan,
        "lambda2_ratio_p10": float(np.percentile(ratio, 10)) if len(ratio) else nan,
        "fraction_lambda2_at_least_expert": float((ratio >= 1.0).mean()) if len(ratio) else nan,
        "power_hist": {"edges": paper.POWER_BINS_DBM, "counts": counts, "above_or_never": over},
        "relay_diff_hist": {"values": values, "counts": dcounts},
    }


def expert_stats(a: dict[str, np.ndarray]) -> dict:
    """Sanity of the reference: the expert must be connected at 0 dBm in every case."""
    return {"cases": len(a["expert_power"]), "connected_at_0dBm": int((a["expert_power"] == 0.0).sum()),
            "power_max_dbm": float(a["expert_power"].max()) if len(a["expert_power"]) else float("nan"),
            "relays_mean": float(a["expert_relays"].mean()) if len(a["expert_relays"]) else float("nan"),
            "lambda2_median": float(np.median(a["expert_lambda2"])) if len(a["expert_lambda2"]) else float("nan")}


def summarize(a: dict[str, np.ndarray], diff_range: tuple[int, int]) -> dict:
    """Whole-set and per-team-size statistics of expert and both CNN variants."""
    by_size = {}
    for n in np.unique(a["n_task"]):
        sel = {k: v[a["n_task"] == n] for k, v in a.items()}
        by_size[int(n)] = {"expert": expert_stats(sel), **{v: variant_stats(sel, v, diff_range) for v in VARIANTS}}
    return {"expert": expert_stats(a), **{v: variant_stats(a, v, diff_range) for v in VARIANTS},
            "by_size": by_size, "cnn_seconds_median": float(np.median(a["cnn_seconds"])) if len(a["cnn_seconds"]) else None}


def draw_histograms(cfg: EvalConfig, suite: str, a: dict[str, np.ndarray], diff_range: tuple[int, int],
                    title: str) -> str:
    """The Fig. 6/8 histograms of both variants; returns the figure's path relative to the output folder."""
    conn = {v: a[f"{v}_power"] == 0.0 for v in VARIANTS}
    path, rel = figure_path(cfg.out, suite, cfg.mode, "histograms")
    histograms({VARIANT_LABEL[v]: a[f"{v}_power"] for v in VARIANTS},
               {VARIANT_LABEL[v]: (a[f"{v}_relays"] - a["expert_relays"])[conn[v]] for v in VARIANTS},
               paper.POWER_BINS_DBM, diff_range, path, title)
    return rel


def run_testset(cfg: EvalConfig, model: LoadedModel) -> dict:
    """The 2-6 test set suite (paper Fig. 6); returns its record."""
    spec = cfg.testset.sets[0]
    a, source = evaluate_set(cfg, spec, cfg.testset, model)
    rng = paper.RELAY_DIFF_RANGE["testset"]
    rel = draw_histograms(cfg, "testset", a, rng, f"{source['cases']} test teams of "
                          f"{spec.task_agents[0]}-{spec.task_agents[1]} task agents ({spec.name})")
    return {"data": [source], "stats": summarize(a, rng), "figures": [rel]}


def example_panels(model: LoadedModel, examples: list[tuple[str, np.ndarray, np.ndarray, dict | None]]
                   ) -> list[tuple[SnapshotPanel, dict]]:
    """Panels (and their numbers) for example teams: (label, task (N, 2), expert relays or None, paper values)."""
    out = []
    for label, task_xy, expert_xy, printed in examples:
        seconds = 0.0
        if expert_xy is None:  # the paper's teams: solve them with the generalization expert (hybrid, MST seed)
            t0 = time.perf_counter()
            expert_xy = optimize(task_xy, None, REFERENCE, method=FAST_METHOD).relay_xy
            seconds = time.perf_counter() - t0
        raw = model.planner.plan_detailed(task_xy, 0.0)  # refine is off by default
        e, c = score(task_xy, expert_xy), score(task_xy, raw.relay_xy)
        bg, extent = plan_background(raw, task_xy)
        note = ""
        if printed:
            note = (f"paper: {snapshot_title((printed['opt_lambda2'], 0.0), (printed['cnn_lambda2'], 0.0))}, "
                    f"relays {printed['opt_relays']} | {printed['cnn_relays']}")
        panel = SnapshotPanel(f"{label} ({len(task_xy)} task agents)", task_xy, expert_xy, raw.relay_xy, bg, extent,
                              snapshot_title((e.lambda2, e.power_dbm), (c.lambda2, c.power_dbm)), note)
        out.append((panel, {"label": label, "task_agents": len(task_xy), "expert": e.as_dict(), "cnn": c.as_dict(),
                            "expert_seconds": seconds, "paper": printed}))
    return out


def run_generalization(cfg: EvalConfig, model: LoadedModel) -> dict:
    """8- and 12-agent teams with the model trained on 2-6 (paper Figs. 8, 9); returns its record."""
    ts = cfg.generalization
    rng = paper.RELAY_DIFF_RANGE["generalization"]
    per_set, sources, arrays = {}, [], []
    examples = []
    for spec in ts.sets:
        a, source = evaluate_set(cfg, spec, ts, model)
        sources.append(source)
        arrays.append(a)
        per_set[spec.name] = summarize(a, rng)
        per_set[spec.name]["paper_cases"] = paper.GENERALIZATION_CASES.get(spec.task_agents[0])
        if ts.examples and source["cases"]:
            task_xy, expert_xy = team(load(cfg.data_root / spec.name), 0)
            examples.append((f"{spec.name} case 0", task_xy, expert_xy, None))
    both = {k: np.concatenate([a[k] for a in arrays]) for k in arrays[0]}
    names = " + ".join(f"{s['cases']} × {s['task_agents'][0]}" for s in sources)
    figures = [draw_histograms(cfg, "generalization", both, rng, f"generalization: {names} task agents")]
    example_rows = []
    if ts.examples:
        paper_ex = [(name, np.asarray(ex["task_xy"], float), None,
                     {k: v for k, v in ex.items() if k != "task_xy"}) for name, ex in paper.GENERALIZATION_EXAMPLES.items()]
        drawn = example_panels(model, paper_ex + examples)
        path, rel = figure_path(cfg.out, "generalization", cfg.mode, "examples")
        snapshot_grid([p for p, _ in drawn], path, 160.0, ncols=2,
                      suptitle="generalization examples (320 m windows); title: method (λ2, power to connect in dBm)")
        figures.append(rel)
        example_rows = [r for _, r in drawn]
    return {"data": sources, "stats": {"all": summarize(both, rng), **per_set}, "examples": example_rows,
            "figures": figures}
