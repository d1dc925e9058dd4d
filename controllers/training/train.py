"""Train the ConvAE on the expert's data set (paper §II-C), on CPUs, resumably.

Images are rendered on the fly from stored configurations, each sample under a random
one of the 8 symmetries of the square (the expert is equivariant to them, so this is
free data). Adam, MSE, a cosine learning-rate schedule over the planned steps, bf16
autocast where the CPU runs it faster, a validation split, a checkpoint every few
minutes (atomic) and `--resume`. Runs under `torchrun --nproc_per_node K` as DDP on gloo.

    python -m controllers.training.train --data data/train128 --run runs/convae --epochs 4
    python -m controllers.training.train --data data/train128 --run runs/convae --epochs 4 --resume
    torchrun --nproc_per_node 2 -m controllers.training.train --data ... --run ...
"""

from __future__ import annotations

import os

# OpenMP threads that spin at barriers collapse when another process takes a core; sleeping
# waits do not (docs/DESIGN.md, "Performance notes"). Must be set before torch loads OpenMP.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import math
import signal
import threading
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from controllers.training.dataset import TeamDataset, load_many
from controllers.convae.images import render, size_for_extent, usable_half_extent
from controllers.convae.model import ConvAE, ConvAEConfig, cpu_has_bf16, load_model, save_model
from sim.version import add_version_flag
from sim.workers import ignore_further_interrupts, interrupt_in, sigterm_as_interrupt, signals_ignored

# the 8 symmetries of the square as 2x2 matrices acting on row vectors (x, y)
DIHEDRAL = np.array([[[c * a, -s * b], [s * a, c * b]] for a, b in ((1, 1), (1, -1))
                     for c, s in ((1, 0), (0, 1), (-1, 0), (0, -1))], dtype=np.float64)


@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters (stored in checkpoints; a resumed run keeps its own)."""

    image_size: int = 128
    width: int = 64
    skip: bool = True
    widths: tuple[int, ...] = ()  # per level (ConvAEConfig.widths); fine-tuning takes the init model's
    kernels: tuple[int, ...] = ()
    batch: int = 16
    lr: float = 5e-4
    warmup_steps: int = 200
    epochs: float = 4.0
    val_fraction: float = 0.03
    augment: bool = True
    seed: int = 0
    bf16: str = "auto"  # "on" | "off" | "auto": on where the CPU has bf16 units (a timing probe misjudged under load)
    budget_minutes: float | None = None  # if set, the schedule runs on wall time: stop at the budget
    # if set, the schedule runs on this process's CPU time (immune to other load: equal-budget studies)
    budget_cpu_minutes: float | None = None
    size_buckets: bool = False  # centre each team and render it at the smallest size that fits, as the planner does
    checkpoint_minutes: float = 3.0
    eval_every: int = 500  # steps between validation passes
    coord: bool = False  # CoordConv input channels (ConvAEConfig.coord)
    loss: str = "mse"  # "mse" | "peak": squared error weighted by 1 + peak_weight * target
    peak_weight: float = 15.0
    schedule: str = "cosine"  # "cosine" | "constant" (after the warm-up)
    max_samples: int | None = None  # train on a seeded random subset of this many training rows
    fresh_workers: int = 0  # expert processes feeding new samples into a rolling pool while training
    fresh_pool: int = 4096  # size of that pool (it starts as a random part of the fixed set)
    snapshots: int = 0  # also write model files at 1/k, 2/k, ... of the run (learning curves)
    # Oversampling: teams the expert serves with at least `long_chain_relays` relays are drawn
    # `long_chain_factor` times as often (0 / 1: uniform). The raw CNN's failures are long chains.
    long_chain_relays: int = 0
    long_chain_factor: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "widths", tuple(self.widths))
        object.__setattr__(self, "kernels", tuple(self.kernels))
        positive = {"batch": self.batch, "lr": self.lr, "epochs": self.epochs, "width": self.width,
                    "checkpoint_minutes": self.checkpoint_minutes, "eval_every": self.eval_every,
                    "budget_minutes": self.budget_minutes or 1, "budget_cpu_minutes": self.budget_cpu_minutes or 1,
                    "max_samples": self.max_samples or 1, "fresh_pool": self.fresh_pool}
        bad = [f"{k} = {v}" for k, v in positive.items() if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0)]
        if bad:
            raise ValueError(f"training settings must be positive: {', '.join(bad)}")
        if self.image_size % 64 or self.image_size < 128:
            raise ValueError(f"image size must be a multiple of 64 and at least 128, got {self.image_size}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction}")
        if self.peak_weight < 0 or self.warmup_steps < 0 or self.fresh_workers < 0 or self.snapshots < 0:
            raise ValueError("peak_weight, warmup_steps, fresh_workers and snapshots must be >= 0")

    @property
    def oversampled(self) -> bool:
        """True when long chains are drawn more (or less) often than other teams."""
        return self.long_chain_relays > 0 and self.long_chain_factor != 1.0


def team_frames(ds: TeamDataset, max_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, the planner's frame: (task bounding-box centre (S, 2), smallest image size (S,)).

    The planner centres a team on its bounding box and renders it at the smallest size
    (multiple of 64, at least 128) that holds it; training in the same frames shows the net
    what it will see and spends less time on empty pixels.
    """
    centre = 0.5 * (np.nanmin(ds.task_xy, axis=1) + np.nanmax(ds.task_xy, axis=1))  # (S, 2)
    both = np.concatenate([ds.task_xy, ds.relay_xy], axis=1) - centre[:, None]
    reach = np.nanmax(np.abs(both), axis=(1, 2))  # (S,)
    sizes = np.array([size_for_extent(r) for r in reach])
    return centre, np.minimum(sizes, max_size)


def batch_images(ds: TeamDataset, rows: np.ndarray, size: int, rng: np.random.Generator | None,
                 offset: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Render task and relay images `(B, 1, S, S)` for `rows`, optionally under random symmetries.

    `offset` `(S, 2)`, if given, is subtracted from every position of a sample first."""
    task, relay = ds.task_xy[rows], ds.relay_xy[rows]
    if offset is not None:
        task, relay = task - offset[rows, None], relay - offset[rows, None]
    if rng is not None:
        g = DIHEDRAL[rng.integers(0, 8, len(rows))]  # (B, 2, 2)
        task = np.einsum("bkj,bij->bki", task, g)
        relay = np.einsum("bkj,bij->bki", relay, g)
    x = torch.from_numpy(render(task, size))[:, None]
    y = torch.from_numpy(render(relay, size))[:, None]
    return x, y


def row_sampler(ds: TeamDataset, buckets: dict[int, np.ndarray], cfg: TrainConfig
                ) -> dict[int, np.ndarray] | None:
    """Per image-size bucket, the cumulative draw probabilities `(R,)` of its rows under
    `cfg.long_chain_*` oversampling, or None for uniform draws."""
    if not cfg.oversampled:
        return None
    if cfg.long_chain_factor <= 0:
        raise ValueError(f"--long-chain-factor must be positive, got {cfg.long_chain_factor:g}")
    cdfs = {}
    for size, rows in buckets.items():
        w = np.where(ds.n_relay[rows] >= cfg.long_chain_relays, cfg.long_chain_factor, 1.0)
        cdfs[size] = np.cumsum(w) / w.sum()
    return cdfs


def draw_rows(pool: np.ndarray, cdf: np.ndarray | None, n: int, rng: np.random.Generator) -> np.ndarray:
    """`n` rows of `pool` `(R,)`, uniformly or by the cumulative probabilities `cdf` `(R,)`."""
    if cdf is None:
        return pool[rng.integers(0, len(pool), n)]
    return pool[np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(pool) - 1)]


def lr_at(step: int, progress: float, cfg: TrainConfig) -> float:
    """Linear warm-up over `warmup_steps`, then cosine decay to 2% of the peak at progress 1
    (or the peak throughout, for `schedule="constant"`)."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.schedule == "constant":
        return cfg.lr
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def _split(n: int, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic train/validation split of sample rows."""
    perm = np.random.default_rng(cfg.seed).permutation(n)
    n_val = max(1, int(round(cfg.val_fraction * n)))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


@torch.no_grad()
def validate(model: nn.Module, ds: TeamDataset, rows: np.ndarray, cfg: TrainConfig, bf16: bool) -> float:
    model.eval()
    total, count = 0.0, 0
    for lo in range(0, len(rows), 64):
        x, y = batch_images(ds, rows[lo:lo + 64], cfg.image_size, None)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred = model(x.contiguous(memory_format=torch.channels_last)).float()
        total += float(((pred - y) ** 2).mean()) * len(x)
        count += len(x)
    model.train()
    return total / count


def loss_fn(pred: torch.Tensor, y: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """MSE, or for `loss="peak"` squared error weighted toward the blobs (1 + w * target)."""
    err = (pred.float() - y) ** 2
    if cfg.loss == "peak":
        return ((1.0 + cfg.peak_weight * y) * err).mean()
    return err.mean()


class FreshFeed:
    """Expert worker processes that keep replacing the oldest rows of a training pool.

    The pool is a `TeamDataset` (NaN padded); `drain()` copies whatever the workers have
    solved into it, oldest slot first, and never waits: the trainer never idles on data.
    """

    def __init__(self, ds: TeamDataset, rows: np.ndarray, data: Path, cfg: TrainConfig) -> None:
        import multiprocessing as mp

        from controllers.training.dataset import GenerateConfig, stream_samples

        manifest = json.loads((data / "manifest.json").read_text()) if (data / "manifest.json").exists() else {}
        self.gen = GenerateConfig(task_agents=tuple(manifest.get("task_agents", (2, 6))),
                                  image_size=int(manifest.get("image_size", cfg.image_size)),
                                  method=manifest.get("method", "hybrid"),
                                  seed=10_000 + int(manifest.get("seed", 0)) + cfg.seed)  # never the fixed set's
        pick = np.random.default_rng([cfg.seed, 7]).choice(rows, min(cfg.fresh_pool, len(rows)), replace=False)
        base = ds.subset(np.sort(pick))
        pad_t, pad_r = max(base.task_xy.shape[1], 8), max(base.relay_xy.shape[1], 32)
        self.pool = TeamDataset(_widen(base.task_xy, pad_t), _widen(base.relay_xy, pad_r), base.n_task.copy(),
                                base.n_relay.copy(), base.lambda2.copy(), base.index.copy())
        self.received, self.next_slot, self.worker_cpu = 0, 0, {}
        ctx = mp.get_context("spawn")  # a fork of a process running torch's thread pools can hang
        self.queue, self.stop = ctx.Queue(maxsize=256), ctx.Event()
        self.procs = [ctx.Process(target=stream_samples, args=(self.gen, w, cfg.fresh_workers, self.queue, self.stop),
                                  daemon=True) for w in range(cfg.fresh_workers)]
        for proc in self.procs:
            proc.start()

    def drain(self) -> int:
        """Move every solved sample into the pool; returns how many arrived."""
        import queue as _queue

        got = 0
        while True:
            try:
                task, relay, worker, cpu = self.queue.get_nowait()
            except _queue.Empty:
                return got
            k, pt, pr = self.next_slot, self.pool.task_xy.shape[1], self.pool.relay_xy.shape[1]
            self.pool.task_xy[k] = np.nan
            self.pool.relay_xy[k] = np.nan
            self.pool.task_xy[k, : min(len(task), pt)] = task[:pt]
            self.pool.relay_xy[k, : min(len(relay), pr)] = relay[:pr]
            self.pool.n_task[k], self.pool.n_relay[k] = len(task), len(relay)
            self.next_slot = (k + 1) % len(self.pool)
            self.received += 1
            self.worker_cpu[worker] = cpu
            got += 1

    def close(self) -> None:
        self.stop.set()
        for proc in self.procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()


def _widen(xy: np.ndarray, k: int) -> np.ndarray:
    """NaN-pad `(S, K, 2)` to `(S, max(K, k), 2)`."""
    out = np.full((len(xy), max(xy.shape[1], k), 2), np.nan)
    out[:, : xy.shape[1]] = xy
    return out


def parent_record(path: Path, meta: dict) -> dict:
    """What a fine-tune stores about the weights it started from, with *their* ancestry
    (`init_from` nested), so a model file alone tells its whole training budget."""
    tc = meta.get("train_config", {})
    record = {"path": str(path), "samples_seen": meta.get("samples_seen"), "minutes": meta.get("minutes"),
              "cpu_minutes": meta.get("cpu_minutes"), "data": meta.get("data"), "image_size": tc.get("image_size"),
              "size_buckets": tc.get("size_buckets"), "lr": tc.get("lr"), "loss": tc.get("loss"),
              "peak_weight": tc.get("peak_weight"), "history": meta.get("history", []),  # the card draws it
              "init_from": meta.get("init_from")}
    # a distilled student's own records (`controllers.training.distill`), which its card reads
    for key in ("distill_config", "distilled_from", "train_config", "data_sets"):
        if key in meta:
            record[key] = meta[key]
    return record


def data_set_records(paths: list[Path]) -> list[dict]:
    """Each data set's folder and manifest settings (what regenerates it: seed, samples, team sizes)."""
    from controllers.training.dataset import read_manifest

    out = []
    for p in paths:
        try:
            m = read_manifest(Path(p) / "manifest.json")
        except ValueError:
            m = {}
        out.append({"path": str(p), **{k: m[k] for k in ("samples", "seed", "task_agents", "image_size", "method")
                                       if k in m}})
    return out


def _save_checkpoint(path: Path, model: nn.Module, opt: torch.optim.Optimizer, step: int, cfg: TrainConfig,
                     history: list[dict], rng: np.random.Generator, elapsed: float,
                     init_from: dict | None = None, cpu_elapsed: float = 0.0) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "cfg": asdict(cfg),
                "history": history, "rng": rng.bit_generator.state, "elapsed": elapsed,
                "init_from": init_from, "cpu_elapsed": cpu_elapsed}, tmp)
    tmp.replace(path)


# ---- the run, step by step: open_run, setup_data, restore, train_step, checkpoint, finish ----

@dataclass
class TrainData:
    """What one run draws batches from and validates on (`setup_data`)."""

    ds: TeamDataset  # the fixed data set: validation rows, and the training rows unless fresh
    label: Path  # the data sets' names, as runs and model cards record them
    train_ds: TeamDataset  # batches come from here: `ds`, or the fresh feed's rolling pool
    feed: FreshFeed | None
    train_rows: np.ndarray  # (T,) rows of `ds` trained on
    val_rows: np.ndarray  # (V,) rows of `ds` validated on, V <= 1,000
    offset: np.ndarray | None  # per-team frame centres with size buckets (`team_frames`)
    buckets: dict[int, np.ndarray]  # image size -> rows of `train_ds` rendered at it
    cdfs: dict[int, np.ndarray]  # image size -> oversampling CDF over its rows (absent: uniform)

    def draw(self, cfg: TrainConfig, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """One batch (inputs, targets), each `(B, 1, S, S)`: a bucket by its share of rows, then rows."""
        sizes = np.array(sorted(self.buckets))
        p = np.array([len(self.buckets[b]) for b in sizes], float)
        size = int(sizes[rng.choice(len(sizes), p=p / p.sum())])
        rows = draw_rows(self.buckets[size], self.cdfs.get(size), cfg.batch, rng)
        return batch_images(self.train_ds, rows, size, rng if cfg.augment else None, self.offset)


@dataclass
class RunState:
    """Everything a checkpoint holds: `restore` makes it, `train_step` advances it."""

    cfg: TrainConfig
    model: ConvAE
    opt: torch.optim.Optimizer
    rng: np.random.Generator
    step: int = 0
    history: list[dict] = field(default_factory=list)
    elapsed: float = 0.0  # wall s trained by earlier processes of this run
    cpu_elapsed: float = 0.0  # their CPU s
    init_from: dict | None = None  # the weights a fine-tune started from (`parent_record`)


class Clock:
    """This process's share of the run's wall and CPU time, added to what the state carried in."""

    def __init__(self, state: RunState) -> None:
        self.elapsed0, self.cpu0 = state.elapsed, state.cpu_elapsed
        self.t_start, self.cpu_start = time.perf_counter(), time.process_time()

    def wall(self) -> float:
        return self.elapsed0 + time.perf_counter() - self.t_start

    def cpu(self) -> float:
        return self.cpu0 + time.process_time() - self.cpu_start


def open_run(run: Path, resume: bool) -> dict | None:
    """Create the run folder; its checkpoint when resuming (None for a new run). A folder that
    already holds a run is an error unless `resume`."""
    try:
        run.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot write to run folder {run}: {exc.strerror}") from None
    ckpt = run / "last.pt"
    if ckpt.exists() and not resume:
        raise ValueError(f"{run} already holds a run; pass --resume to continue it or choose another --run")
    return torch.load(ckpt, map_location="cpu", weights_only=False) if resume and ckpt.exists() else None


def setup_data(paths: Sequence[Path], cfg: TrainConfig) -> TrainData:
    """Load the data sets, split them, and arrange the training rows (subset, size buckets,
    oversampling, or a fresh feed of new expert samples)."""
    ds = load_many(list(paths))
    label = Path(",".join(map(str, paths)))
    reach = float(np.nanmax(np.abs(np.concatenate([ds.task_xy, ds.relay_xy], axis=1))))
    if reach > usable_half_extent(cfg.image_size) + 1e-6:
        raise ValueError(f"{label} has agents up to {reach:.0f} m from the centre; --image-size {cfg.image_size} "
                         f"covers {usable_half_extent(cfg.image_size):.0f} m: use a larger image or other data")
    train_rows, val_rows = _split(len(ds), cfg)
    val_rows = val_rows[:1000]
    if cfg.max_samples is not None and cfg.max_samples < len(train_rows):
        sub = np.random.default_rng([cfg.seed, 3]).choice(train_rows, cfg.max_samples, replace=False)
        train_rows = np.sort(sub)
    offset, buckets = None, {cfg.image_size: train_rows}
    train_ds, feed = ds, None
    if cfg.fresh_workers:
        if cfg.size_buckets:
            raise ValueError("fresh samples (--fresh-workers) train at one image size: drop --size-buckets")
        if cfg.oversampled:
            raise ValueError("--long-chain-* oversampling draws from a fixed data set: drop --fresh-workers")
        feed = FreshFeed(ds, train_rows, Path(paths[0]), cfg)
        train_ds = feed.pool
        buckets = {cfg.image_size: np.arange(len(train_ds))}
    if cfg.size_buckets:
        offset, sizes = team_frames(ds, cfg.image_size)
        buckets = {int(sz): train_rows[sizes[train_rows] == sz] for sz in np.unique(sizes[train_rows])}
    return TrainData(ds, label, train_ds, feed, train_rows, val_rows, offset, buckets,
                     row_sampler(train_ds, buckets, cfg) or {})


def restore(cfg: TrainConfig, ck: dict | None, init: Path | None = None, rank: int = 0,
            budget_minutes: float | None = None, budget_cpu_minutes: float | None = None) -> RunState:
    """A new run's state (fresh weights, or `init`'s for a fine-tune, which keeps its architecture),
    or a resumed one's from its checkpoint `ck`, optionally with new time budgets."""
    if init is not None and ck is None:
        a = load_model(init)[0].cfg
        cfg = replace(cfg, width=a.width, skip=a.skip, coord=a.coord, widths=a.widths, kernels=a.kernels)
    model = ConvAE(ConvAEConfig(cfg.width, cfg.skip, cfg.coord, tuple(cfg.widths), tuple(cfg.kernels))
                   ).to(memory_format=torch.channels_last)
    state = RunState(cfg, model, torch.optim.Adam(model.parameters(), lr=cfg.lr), np.random.default_rng([cfg.seed, rank]))
    if ck is None:
        if init is not None:
            start, start_meta = load_model(init)
            model.load_state_dict(start.state_dict())
            state.init_from = parent_record(init, start_meta)
        return state
    state.init_from = ck.get("init_from")
    if init is not None and state.init_from is None:  # record where a resumed fine-tune began
        state.init_from = parent_record(init, load_model(init)[1])
    model.load_state_dict(ck["model"])
    state.opt.load_state_dict(ck["opt"])
    state.step, state.history, state.elapsed = ck["step"], ck["history"], ck["elapsed"]
    state.cpu_elapsed = ck.get("cpu_elapsed", 0.0)
    state.rng.bit_generator.state = ck["rng"]
    if budget_minutes is not None:  # a resumed run may be given a new time budget
        state.cfg = replace(state.cfg, budget_minutes=budget_minutes)
    if budget_cpu_minutes is not None:
        state.cfg = replace(state.cfg, budget_cpu_minutes=budget_cpu_minutes)
    return state


def done_fraction(state: RunState, clock: Clock, total_steps: int, distributed: bool = False) -> float:
    """Fraction of the run done: by steps, or by time when a budget is set (rank 0's clock)."""
    cfg = state.cfg
    frac = state.step / total_steps  # a time budget, if set, replaces --epochs as the end of the run
    if cfg.budget_minutes is not None:
        frac = clock.wall() / (60 * cfg.budget_minutes)
    if cfg.budget_cpu_minutes is not None:
        cpu_frac = clock.cpu() / (60 * cfg.budget_cpu_minutes)
        frac = cpu_frac if cfg.budget_minutes is None else max(frac, cpu_frac)
    if distributed and (cfg.budget_minutes is not None or cfg.budget_cpu_minutes is not None):
        t = torch.tensor([frac])  # every rank must stop at the same step
        dist.broadcast(t, 0)
        frac = float(t)
    return frac


def train_step(state: RunState, data: TrainData, net: nn.Module, lr: float, use_bf16: bool) -> float:
    """One optimizer step on a fresh batch at learning rate `lr`; returns the batch loss."""
    x, y = data.draw(state.cfg, state.rng)
    for group in state.opt.param_groups:
        group["lr"] = lr
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
        pred = net(x.contiguous(memory_format=torch.channels_last))
    loss = loss_fn(pred, y, state.cfg)
    state.opt.zero_grad(set_to_none=True)
    loss.backward()
    state.opt.step()
    state.step += 1
    return float(loss.detach())


def checkpoint(path: Path, state: RunState, clock: Clock) -> None:
    """Write the state atomically: a resumed run continues from exactly this step."""
    _save_checkpoint(path, state.model, state.opt, state.step, state.cfg, state.history, state.rng, clock.wall(),
                     state.init_from, clock.cpu())


def finish(run: Path, state: RunState, data: TrainData, clock: Clock, total_steps: int, use_bf16: bool,
           world: int = 1, export: Path | None = None) -> Path:
    """Checkpoint, then write `run/model.pt` (and `export`) with the run's metadata; returns model.pt."""
    checkpoint(run / "last.pt", state, clock)
    cfg = state.cfg
    meta = {"train_config": asdict(cfg), "data": str(data.label), "samples_in_data": len(data.ds), "steps": state.step,
            "total_steps": total_steps, "samples_seen": state.step * cfg.batch * world,
            "minutes": clock.wall() / 60, "bf16": use_bf16, "history": state.history, "torch": torch.__version__,
            "world_size": world, "init_from": state.init_from, "cpu_minutes": clock.cpu() / 60,
            "data_sets": data_set_records([Path(p) for p in str(data.label).split(",")])}
    feed = data.feed
    if feed is not None:
        meta["fresh"] = {"workers": cfg.fresh_workers, "samples_received": feed.received,
                         "worker_cpu_minutes": sum(feed.worker_cpu.values()) / 60, "seed": feed.gen.seed}
    final = run / "model.pt"
    save_model(final, state.model, meta)
    if export is not None:
        save_model(export, state.model, meta)
    return final


def train(data: Path | Sequence[Path], run: Path, cfg: TrainConfig, resume: bool = False, export: Path | None = None,
          max_minutes: float | None = None, progress: bool = True, threads: int | None = None,
          init: Path | None = None, budget_minutes: float | None = None,
          budget_cpu_minutes: float | None = None) -> Path:
    """Train (or continue) a run on one data set or several (`data`); returns the final model file.

    The loop around the steps above: validation every `eval_every` steps, snapshots, a
    checkpoint every `checkpoint_minutes` and on Ctrl-C / SIGTERM, DDP under torchrun.
    """
    paths = [Path(data)] if isinstance(data, (str, Path)) else [Path(p) for p in data]
    if threads:
        torch.set_num_threads(threads)
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank = 0
    if distributed:
        dist.init_process_group("gloo")
        rank = dist.get_rank()
        torch.set_num_threads(max(1, (os.cpu_count() or 2) // dist.get_world_size()))
    is_main = rank == 0
    ck = open_run(run, resume)
    if ck is not None:  # a resumed run keeps its own hyperparameters
        cfg = TrainConfig(**ck["cfg"])
    torch.manual_seed(cfg.seed)  # before the net is built: its initial weights
    torch.set_flush_denormal(True)  # subnormal activations would slow the CPU kernels
    td = setup_data(paths, cfg)
    try:
        state = restore(cfg, ck, init, rank, budget_minutes, budget_cpu_minutes)
    except BaseException:
        if td.feed is not None:
            td.feed.close()
        raise
    cfg = state.cfg
    if ck is not None and is_main:
        print(f"resumed {run} at step {state.step} ({state.elapsed / 60:.1f} min trained so far)")
    world = dist.get_world_size() if distributed else 1
    total_steps = int(math.ceil(cfg.epochs * len(td.train_rows) / (cfg.batch * world)))
    use_bf16 = {"on": True, "off": False}.get(cfg.bf16)
    if use_bf16 is None:
        use_bf16 = cpu_has_bf16()
    net: nn.Module = nn.parallel.DistributedDataParallel(state.model) if distributed else state.model
    from tqdm import tqdm

    bar = tqdm(total=total_steps, initial=state.step, unit="step", disable=not (progress and is_main),
               desc=f"train {run.name} ({'bf16' if use_bf16 else 'fp32'})")
    clock = Clock(state)
    t_ckpt = time.perf_counter()
    snaps_done = len(list(run.glob("snap_*.pt")))
    loss_ema = None
    net.train()

    def fraction() -> float:
        return done_fraction(state, clock, total_steps, distributed)

    old_handler = None
    if threading.current_thread() is threading.main_thread():
        old_handler = signal.signal(signal.SIGTERM, sigterm_as_interrupt)  # `kill` checkpoints like Ctrl-C
    try:
        while fraction() < 1.0:
            if td.feed is not None:
                td.feed.drain()
            lr = lr_at(state.step, fraction(), cfg)
            loss_now = train_step(state, td, net, lr, use_bf16)
            loss_ema = loss_now if loss_ema is None else 0.98 * loss_ema + 0.02 * loss_now
            bar.update(1)
            bar.set_postfix(loss=f"{loss_ema:.2e}", lr=f"{lr:.1e}", refresh=False)
            now = time.perf_counter()
            finishing = fraction() >= 1.0
            if is_main and (state.step % cfg.eval_every == 0 or finishing):
                state.history.append({"step": state.step, "samples": state.step * cfg.batch * world,
                                      "train_mse": loss_ema, "val_mse": validate(state.model, td.ds, td.val_rows, cfg,
                                                                                 use_bf16),
                                      "minutes": clock.wall() / 60})
                bar.write(f"step {state.step}: train {loss_ema:.3e} val {state.history[-1]['val_mse']:.3e}")
            if is_main and cfg.snapshots and fraction() >= (snaps_done + 1) / cfg.snapshots - 1e-9:
                snaps_done += 1
                save_model(run / f"snap_{snaps_done:02d}.pt", state.model, {
                    "train_config": asdict(cfg), "data": str(td.label), "steps": state.step,
                    "samples_seen": state.step * cfg.batch * world, "minutes": clock.wall() / 60,
                    "cpu_minutes": clock.cpu() / 60, "fraction": snaps_done / cfg.snapshots})
            if is_main and (now - t_ckpt > cfg.checkpoint_minutes * 60 or finishing):
                checkpoint(run / "last.pt", state, clock)
                t_ckpt = now
            if max_minutes is not None and now - clock.t_start > max_minutes * 60:
                break
    except (KeyboardInterrupt, SystemError) as exc:
        if interrupt_in(exc) is None:
            raise
        if is_main:  # keep every finished step: the run resumes exactly here (a second Ctrl-C waits for it)
            with signals_ignored():
                checkpoint(run / "last.pt", state, clock)
        raise
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
        if td.feed is not None:
            td.feed.close()
    bar.close()
    final = run / "model.pt"
    if is_main:
        final = finish(run, state, td, clock, total_steps, use_bf16, world, export)
        print(f"{'finished' if fraction() >= 1.0 else 'paused'} at step {state.step} ({100 * fraction():.0f}% of the "
              f"run); model written to {final}" + (f" and {export}" if export else ""))
    if distributed:
        dist.barrier()
        dist.destroy_process_group()
    return final


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    ap = argparse.ArgumentParser(prog="python -m controllers.training.train", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_version_flag(ap)
    ap.add_argument("--data", type=Path, nargs="+", required=True,
                    help="data set folder(s) (controllers.training.dataset); several are trained on as one")
    ap.add_argument("--run", type=Path, required=True, help="run folder: checkpoints and the final model.pt")
    ap.add_argument("--resume", action="store_true", help="continue the run in --run from its checkpoint")
    ap.add_argument("--export", type=Path, default=None, help="also write the final model here")
    ap.add_argument("--init", type=Path, default=None, help="start from this model file's weights and architecture (fine-tuning)")
    ap.add_argument("--max-minutes", type=float, default=None, help="stop (resumably) after this wall time")
    ap.add_argument("--image-size", type=int, default=d.image_size,
                    help="px, a multiple of 64; the largest image with --size-buckets (default %(default)s)")
    ap.add_argument("--width", type=int, default=d.width, help="channels of every hidden layer (default %(default)s)")
    ap.add_argument("--topology", choices=["skip", "paper"], default="skip",
                    help="skip: additive U-Net skips (default); paper: Table I as published")
    ap.add_argument("--batch", type=int, default=d.batch, help="samples per step (default %(default)s)")
    ap.add_argument("--lr", type=float, default=d.lr, help="peak learning rate (default %(default)s)")
    ap.add_argument("--epochs", type=float, default=d.epochs,
                    help="passes over the data, unless a budget ends the run first (default %(default)s)")
    ap.add_argument("--budget-minutes", type=float, default=None,
                    help="train for this wall time, the LR schedule following the clock")
    ap.add_argument("--budget-cpu-minutes", type=float, default=None,
                    help="train for this much CPU time of the training process (equal-budget runs that other "
                         "load on the machine does not distort)")
    ap.add_argument("--coord", action="store_true", help="add CoordConv coordinate input channels")
    ap.add_argument("--loss", choices=["mse", "peak"], default=d.loss,
                    help="peak: squared error weighted by 1 + --peak-weight * target")
    ap.add_argument("--peak-weight", type=float, default=d.peak_weight,
                    help="w of --loss peak (default %(default)s)")
    ap.add_argument("--schedule", choices=["cosine", "constant"], default=d.schedule,
                    help="learning rate after the warm-up (default %(default)s)")
    ap.add_argument("--max-samples", type=int, default=None, help="train on a random subset of this many samples")
    ap.add_argument("--fresh-workers", type=int, default=d.fresh_workers,
                    help="expert processes that keep feeding new samples (drawn like --data's) into the pool")
    ap.add_argument("--fresh-pool", type=int, default=d.fresh_pool, help="rolling pool size with --fresh-workers")
    ap.add_argument("--snapshots", type=int, default=d.snapshots,
                    help="also write snap_XX.pt model files at 1/k ... k/k of the run")
    ap.add_argument("--long-chain-relays", type=int, default=d.long_chain_relays,
                    help="oversample teams the expert serves with at least this many relays (0: off)")
    ap.add_argument("--long-chain-factor", type=float, default=d.long_chain_factor,
                    help="how many times as often those teams are drawn")
    ap.add_argument("--no-augment", action="store_true", help="no random square symmetries of the samples")
    ap.add_argument("--size-buckets", action="store_true",
                    help="centre teams and render each batch at the smallest image size that fits (as the planner)")
    ap.add_argument("--seed", type=int, default=d.seed, help="split, sampling and init seed (default %(default)s)")
    ap.add_argument("--bf16", choices=["auto", "on", "off"], default=d.bf16,
                    help="bf16 autocast (auto: where the CPU has bf16 units; default %(default)s)")
    ap.add_argument("--checkpoint-minutes", type=float, default=d.checkpoint_minutes,
                    help="wall minutes between checkpoints (default %(default)s)")
    ap.add_argument("--eval-every", type=int, default=d.eval_every,
                    help="steps between validation passes (default %(default)s)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads (default: all cores; 1 keeps its speed when other processes share the cores)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar (logs)")
    return ap


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig a command line asks for."""
    return TrainConfig(image_size=args.image_size, width=args.width, skip=args.topology == "skip", batch=args.batch,
                      lr=args.lr, epochs=args.epochs, budget_minutes=args.budget_minutes,
                      budget_cpu_minutes=args.budget_cpu_minutes, coord=args.coord, loss=args.loss,
                      peak_weight=args.peak_weight, schedule=args.schedule, max_samples=args.max_samples,
                      fresh_workers=args.fresh_workers, fresh_pool=args.fresh_pool, snapshots=args.snapshots,
                      size_buckets=args.size_buckets, augment=not args.no_augment, seed=args.seed, bf16=args.bf16,
                      checkpoint_minutes=args.checkpoint_minutes, eval_every=args.eval_every,
                      long_chain_relays=args.long_chain_relays, long_chain_factor=args.long_chain_factor)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        train(args.data, args.run, cfg, resume=args.resume, export=args.export, max_minutes=args.max_minutes,
              threads=args.threads, init=args.init, progress=not args.no_progress,
              budget_minutes=args.budget_minutes if args.resume else None,
              budget_cpu_minutes=args.budget_cpu_minutes if args.resume else None)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, SystemError) as exc:
        if interrupt_in(exc) is None:
            raise
        ignore_further_interrupts()
        print(f"\ninterrupted: the last checkpoint in {args.run} is kept; rerun with --resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
