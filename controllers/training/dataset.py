"""The expert's data set: random task teams and the relay configurations that maximize λ2.

Teams are drawn as in the paper (§II-B): n task agents uniform in a square box whose half
side is uniform between the densest box, sqrt(π n 0.4) · 29 / 2, and the image's usable
half extent; teams whose MST needs no relay are redrawn. The expert is seeded from the
MST. Configurations are stored, not images: images are rendered when read.

Generation is split into shards of consecutive sample indices. Sample i is drawn from
its own seed (SeedSequence([seed, i])), so the result does not depend on worker count,
scheduling or interruptions. Each shard is written atomically (temporary file, then
rename) by the driver; a restart with the same arguments skips finished shards.

    python -m controllers.training.dataset generate --task-agents 2-6 --samples 60000 --out data/train
    python -m controllers.training.dataset generate ... --ray            # local Ray instance
    python -m controllers.training.dataset generate ... --ray-address ADDR
    python -m controllers.training.dataset info data/train
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import zipfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from controllers.convae.images import usable_half_extent
from controllers.expert import FAST_METHOD, mst_seed, optimize
from sim.radio import ChannelModel
from sim.workers import RayUnavailable, ignore_further_interrupts, interrupt_in, quiet_worker, ray_map, stop_workers
from sim.version import add_version_flag

FORMAT_VERSION = 1


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that determines a data set's content (stored in its manifest)."""

    task_agents: tuple[int, int] = (2, 6)  # inclusive range of task team sizes
    samples: int = 10_000
    seed: int = 0
    image_size: int = 256  # px: bounds where agents may be drawn
    shard_size: int = 500
    method: str = FAST_METHOD  # expert method (controllers.expert.optimize)
    format_version: int = FORMAT_VERSION

    @property
    def n_shards(self) -> int:
        return -(-self.samples // self.shard_size)


def densest_half_side(n: int) -> float:
    """Half side (m) of the smallest box the paper draws n agents in."""
    return float(np.sqrt(np.pi * n * 0.4) * 29.0 / 2.0)


def draw_team(rng: np.random.Generator, n: int, image_size: int, channel: ChannelModel) -> np.ndarray:
    """A task team `(n, 2)` that needs at least one relay, drawn as the paper's data set."""
    hi = usable_half_extent(image_size)
    lo = min(densest_half_side(n), hi)
    while True:
        half = rng.uniform(lo, hi)
        team = rng.uniform(-half, half, (n, 2))
        if len(mst_seed(team, channel)) > 0:
            return team


def sample_seed(seed: int, index: int) -> int:
    """Independent seed of sample `index`: same sample whatever the shard layout or workers."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1, np.uint64)[0])


def make_sample(seed: int, index: int, cfg: GenerateConfig) -> dict:
    """Draw sample `index` and solve it with the expert."""
    rng = np.random.default_rng(sample_seed(seed, index))
    n = int(rng.integers(cfg.task_agents[0], cfg.task_agents[1] + 1))
    channel = ChannelModel(0.0)
    team = draw_team(rng, n, cfg.image_size, channel)
    res = optimize(team, channel=channel, method=cfg.method)
    return {"task": team, "relay": res.relay_xy, "seed_relay": res.seed_xy, "lambda2": res.lambda2}


def stream_samples(cfg: GenerateConfig, worker: int, workers: int, queue, stop) -> None:
    """Feed fresh samples to a trainer: put `(task (n, 2), relay (m, 2), worker, cpu_seconds)` on `queue`.

    Worker `worker` of `workers` solves samples worker, worker + workers, ... of `cfg.seed`
    (the same per-sample seeds as `generate`), until `stop` (an Event) is set. Runs in its
    own process; `cpu_seconds` is the process's CPU time so far, so the trainer can
    report what the fresh data cost.
    """
    import queue as _queue

    i = worker
    while not stop.is_set():
        s = make_sample(cfg.seed, i, cfg)
        item = (s["task"], s["relay"], worker, time.process_time())
        while not stop.is_set():
            try:
                queue.put(item, timeout=0.5)
                break
            except _queue.Full:
                continue
        i += workers


def _pad(arrays: list[np.ndarray]) -> np.ndarray:
    k = max(len(a) for a in arrays)
    out = np.full((len(arrays), k, 2), np.nan, np.float64)
    for i, a in enumerate(arrays):
        out[i, : len(a)] = a
    return out


def generate_shard(shard: int, cfg: GenerateConfig) -> dict[str, np.ndarray]:
    """Solve the samples of one shard; returns arrays ready for `np.savez`."""
    lo = shard * cfg.shard_size
    idx = np.arange(lo, min(lo + cfg.shard_size, cfg.samples))
    rows = [make_sample(cfg.seed, int(i), cfg) for i in idx]
    return {
        "index": idx,
        "task_xy": _pad([r["task"] for r in rows]),
        "relay_xy": _pad([r["relay"] for r in rows]),
        "seed_relay_xy": _pad([r["seed_relay"] for r in rows]),
        "n_task": np.array([len(r["task"]) for r in rows]),
        "n_relay": np.array([len(r["relay"]) for r in rows]),
        "lambda2": np.array([r["lambda2"] for r in rows]),
        "sample_seed": np.array([sample_seed(cfg.seed, int(i)) for i in idx], np.uint64),
    }


def shard_path(out: Path, shard: int) -> Path:
    return out / f"shard_{shard:05d}.npz"


def write_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write an .npz so that a reader sees the whole file or none of it."""
    tmp = path.with_suffix(".tmp.npz")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_manifest(path: Path) -> dict:
    """The manifest's settings, or a one-line ValueError naming the file."""
    try:
        have = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is unreadable ({type(exc).__name__}); delete it and its shards, or "
                         f"regenerate into a new --out") from None
    if not isinstance(have, dict) or not {"samples", "shard_size"} <= set(have):
        raise ValueError(f"{path} is not a data set manifest (no samples / shard_size)")
    return have


SHARD_KEYS = ("index", "task_xy", "relay_xy", "n_task", "n_relay", "lambda2")


def read_shard(path: Path) -> dict[str, np.ndarray]:
    """One shard's arrays, or a one-line ValueError saying that it is torn and how to redo it."""
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ValueError(f"{path} is torn or not a shard ({type(exc).__name__}); rerun `generate` with the "
                         f"same arguments: it redoes torn shards") from None
    missing = [k for k in SHARD_KEYS if k not in arrays]
    if missing or len({len(arrays[k]) for k in SHARD_KEYS if k in arrays}) > 1:
        raise ValueError(f"{path} is torn or not a shard (missing {missing or 'nothing'}, or rows disagree); "
                         f"rerun `generate` with the same arguments: it redoes torn shards")
    return arrays


def shard_ok(path: Path, cfg: "GenerateConfig", shard: int) -> bool:
    """True when the shard file exists, reads back whole and holds the samples it should."""
    if not path.exists():
        return False
    try:
        arrays = read_shard(path)
    except ValueError:
        return False
    return np.array_equal(arrays["index"], np.asarray(_shard_indices(shard, cfg)))


def _check_manifest(out: Path, cfg: GenerateConfig) -> None:
    """Create or update the manifest; refuse to mix shards made with other arguments.

    `samples` alone may change: sample i depends only on (seed, i), so a data set can be
    extended, or a shorter prefix of it declared complete, without touching finished shards.
    """
    manifest = out / "manifest.json"
    want = asdict(cfg)
    want["task_agents"] = list(cfg.task_agents)
    if manifest.exists():
        have = read_manifest(manifest)
        diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v and k != "samples"}
        if diff:
            raise ValueError(f"{out} holds a data set made with other arguments {diff}; "
                             "use the same arguments to resume or a new --out")
        if have == want:
            return
    tmp = manifest.with_suffix(".tmp")
    tmp.write_text(json.dumps(want, indent=2))
    os.replace(tmp, manifest)


def _results_local(todo: list[int], cfg: GenerateConfig, workers: int) -> Iterator[tuple[int, dict]]:
    if workers <= 1:
        for s in todo:
            yield s, generate_shard(s, cfg)
        return
    with ProcessPoolExecutor(max_workers=workers, initializer=quiet_worker) as pool:
        futures = {pool.submit(generate_shard, s, cfg): s for s in todo}
        try:
            for fut in as_completed(futures):
                yield futures[fut], fut.result()
        except BaseException:  # Ctrl-C, a dead worker: unfinished shards are scratch work
            stop_workers(pool)
            raise


def _results_ray(todo: list[int], cfg: GenerateConfig, address: str | None) -> Iterator[tuple[int, dict]]:
    try:
        results = ray_map(generate_shard, [(s, cfg) for s in todo], address)
    except ImportError:  # pragma: no cover - depends on the environment
        raise SystemExit("--ray needs the 'cluster' extra: pip install 'relaynet[cluster]'") from None
    try:
        yield from ((todo[k], arrays) for k, arrays in results)
    except RayUnavailable as exc:
        raise SystemExit(f"--ray: {exc}") from None


def generate(out: Path, cfg: GenerateConfig, workers: int = 2, ray_address: str | None = None,
             use_ray: bool = False, progress: bool = True) -> Path:
    """Generate (or finish) the data set in `out`; returns `out`."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_probe"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"cannot write to output folder {out}: {exc.strerror}") from None
    _check_manifest(out, cfg)
    todo = [s for s in range(cfg.n_shards) if not shard_ok(shard_path(out, s), cfg, s)]  # missing or torn
    done_samples = cfg.samples - sum(len(_shard_indices(s, cfg)) for s in todo)
    from tqdm import tqdm

    bar = tqdm(total=cfg.samples, initial=done_samples, unit="sample", disable=not progress,
               desc=f"expert solves -> {out}", smoothing=0.1)
    results = (_results_ray(todo, cfg, ray_address) if (use_ray or ray_address)
               else _results_local(todo, cfg, workers))
    for shard, arrays in results:
        write_atomic(shard_path(out, shard), arrays)
        bar.update(len(arrays["index"]))
    bar.close()
    return out


def _shard_indices(shard: int, cfg: GenerateConfig) -> range:
    lo = shard * cfg.shard_size
    return range(lo, min(lo + cfg.shard_size, cfg.samples))


@dataclass
class TeamDataset:
    """A loaded data set: NaN-padded configurations, one row per sample, by index."""

    task_xy: np.ndarray  # (S, Kt, 2)
    relay_xy: np.ndarray  # (S, Kr, 2)
    n_task: np.ndarray  # (S,)
    n_relay: np.ndarray  # (S,)
    lambda2: np.ndarray  # (S,)
    index: np.ndarray  # (S,) global sample index

    def __len__(self) -> int:
        return len(self.index)

    def subset(self, rows: np.ndarray) -> "TeamDataset":
        return TeamDataset(self.task_xy[rows], self.relay_xy[rows], self.n_task[rows], self.n_relay[rows],
                           self.lambda2[rows], self.index[rows])


def load(path: Path) -> TeamDataset:
    """Read every finished shard under `path` (sorted by sample index)."""
    path = Path(path)
    files = sorted(path.glob("shard_*.npz"))
    files = [f for f in files if ".tmp" not in f.name]
    if not files:
        raise ValueError(f"no data set shards in {path}; generate one with "
                         f"`python -m controllers.training.dataset generate --out {path}`")
    manifest = path / "manifest.json"
    if manifest.exists():  # a data set may have been declared shorter than what lies on disk
        cfg = read_manifest(manifest)
        files = [f for f in files if int(f.stem.split("_")[1]) * cfg["shard_size"] < cfg["samples"]]
    parts = [read_shard(f) for f in files]
    kt = max(p["task_xy"].shape[1] for p in parts)
    kr = max(p["relay_xy"].shape[1] for p in parts)

    def cat(key: str, k: int) -> np.ndarray:
        return np.concatenate([_pad_to(p[key], k) for p in parts])

    ds = TeamDataset(cat("task_xy", kt), cat("relay_xy", kr), np.concatenate([p["n_task"] for p in parts]),
                     np.concatenate([p["n_relay"] for p in parts]), np.concatenate([p["lambda2"] for p in parts]),
                     np.concatenate([p["index"] for p in parts]))
    ds = ds.subset(np.argsort(ds.index, kind="stable"))
    return ds.subset(np.flatnonzero(ds.index < cfg["samples"])) if manifest.exists() else ds


def _pad_to(a: np.ndarray, k: int) -> np.ndarray:
    return np.pad(a, ((0, 0), (0, k - a.shape[1]), (0, 0)), constant_values=np.nan)


def load_many(paths: Sequence[Path]) -> TeamDataset:
    """Several data sets as one, in the order given (e.g. a new seed's set beside an older one).

    Sample indices are offset past the previous sets' so that they stay unique.
    """
    parts = [load(p) for p in paths]
    if len(parts) == 1:
        return parts[0]
    kt = max(p.task_xy.shape[1] for p in parts)
    kr = max(p.relay_xy.shape[1] for p in parts)
    offsets = np.cumsum([0] + [int(p.index.max()) + 1 for p in parts[:-1]])
    return TeamDataset(np.concatenate([_pad_to(p.task_xy, kt) for p in parts]),
                       np.concatenate([_pad_to(p.relay_xy, kr) for p in parts]),
                       np.concatenate([p.n_task for p in parts]), np.concatenate([p.n_relay for p in parts]),
                       np.concatenate([p.lambda2 for p in parts]),
                       np.concatenate([p.index + o for p, o in zip(parts, offsets)]))


def _parse_range(text: str) -> tuple[int, int]:
    try:
        lo, _, hi = text.partition("-")
        rng = (int(lo), int(hi or lo))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a range like 2-6, got {text!r}") from None
    if not 2 <= rng[0] <= rng[1] <= 64:
        raise argparse.ArgumentTypeError(f"task agents must satisfy 2 <= lo <= hi <= 64, got {text!r}")
    return rng


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m controllers.training.dataset", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_version_flag(ap)
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="solve random teams with the expert (resumable)")
    g.add_argument("--task-agents", type=_parse_range, default=(2, 6), help="team sizes, e.g. 2-6 (default)")
    g.add_argument("--samples", type=int, default=10_000, help="teams to solve (default %(default)s)")
    g.add_argument("--seed", type=int, default=0, help="data set seed: sample i is drawn from (seed, i) (default %(default)s)")
    g.add_argument("--image-size", type=int, default=256, help="px; teams fit this image (default 256 = 320 m)")
    g.add_argument("--shard-size", type=int, default=500, help="samples per shard file (default %(default)s)")
    g.add_argument("--method", choices=["hybrid", "sdp", "gradient"], default=FAST_METHOD,
                   help="expert method (default hybrid: quasi-Newton + SDP where λ2 is repeated)")
    g.add_argument("--out", type=Path, required=True, help="output folder (shards and manifest.json)")
    g.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="local worker processes")
    g.add_argument("--ray", action="store_true", help="run on a local Ray instance")
    g.add_argument("--ray-address", default=None, help="run on the Ray cluster at ADDR (e.g. auto)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    i = sub.add_parser("info", help="summarize a data set")
    i.add_argument("path", type=Path, help="data set folder")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "generate":
            if args.samples < 1 or args.shard_size < 1:
                raise ValueError("--samples and --shard-size must be positive")
            if args.image_size % 64 or args.image_size < 128:
                raise ValueError("--image-size must be a multiple of 64, at least 128")
            cfg = GenerateConfig(tuple(args.task_agents), args.samples, args.seed, args.image_size, args.shard_size,
                                 args.method)
            t0 = time.perf_counter()
            if args.workers < 1 or args.seed < 0:
                raise ValueError("--workers must be at least 1 and --seed >= 0")
            generate(args.out, cfg, workers=args.workers, ray_address=args.ray_address, use_ray=args.ray,
                     progress=not args.no_progress)
            print(f"wrote {cfg.samples} samples in {cfg.n_shards} shards to {args.out} "
                  f"({time.perf_counter() - t0:.0f} s this run)")
        else:
            ds = load(args.path)
            print(f"{args.path}: {len(ds)} samples; task agents {np.bincount(ds.n_task).tolist()} (count by size); "
                  f"relays mean {ds.n_relay.mean():.2f} max {ds.n_relay.max()}; λ2 median {np.median(ds.lambda2):.4f}")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, SystemError) as exc:
        if interrupt_in(exc) is None:
            raise
        ignore_further_interrupts()
        print("\ninterrupted: finished shards are kept; rerun the same command to resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
