"""Write the model card `assets/models/README.md` from a model file and the evaluation records.

Every number in the card comes from the weights' own metadata or from the JSON records
that `python -m controllers.evaluate` wrote; nothing is typed by hand.

    python -m controllers.training.card [--model assets/models/convae.pt] [--results docs/results]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from controllers.convae.model import load_model
from controllers.planner import DEFAULT_WEIGHTS
from sim.version import add_version_flag

ROOT = Path(__file__).resolve().parents[2]
PAPER = {"testset": (95.2, 0.05, "0.031 ± 0.344"), "generalization": (None, None, None)}


def _shown(path: Path) -> str:
    """A path as the card prints it: relative to the repository when it lies inside."""
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def _fmt(x: float | None, f: str = ".2f") -> str:
    return "–" if x is None else format(x, f)


def _learning_curve(history: list[dict], init_history: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=120)
    # (the training loss is what the stage optimized: with the peak-weighted loss it sits above the MSE)
    for hist, label in ((init_history, "previous stage"), (history, "last stage")):
        pts = [h for h in hist if "val_mse" in h]
        if pts:
            ax.plot([h["minutes"] for h in pts], [h["val_mse"] for h in pts], marker=".",
                    label=f"{label}: validation MSE")
            ax.plot([h["minutes"] for h in pts], [h["train_mse"] for h in pts], ls="--",
                    label=f"{label}: training loss")
    ax.set_xlabel("training wall time in the stage (min)")
    ax.set_ylabel("loss per pixel")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def _suite_rows(results: Path) -> list[str]:
    rows = []
    for suite in ("testset", "generalization"):
        for mode in ("full", "quick"):
            f = results / f"{suite}_{mode}.json"
            if not f.exists():
                continue
            rec = json.loads(f.read_text())
            stats = rec["stats"]
            groups = ({k: v for k, v in stats.items() if k != "all" and isinstance(v, dict) and "cnn" in v}
                      if suite == "generalization" else {"2-6 task agents": stats})
            for name, st in groups.items():
                for variant, label in (("cnn", "raw CNN"), ("cnn_peaks", "raw CNN, the paper's peak count"),
                                       ("refine", "CNN + refine")):
                    v = st.get(variant)
                    if not v:
                        continue
                    rows.append(f"| {suite} ({mode}) | {name} | {label} | {v['cases']:,} | "
                                f"{100 * v['fraction_connected']:.1f} % | {_fmt(v['power_mean_dbm'])} | "
                                f"{_fmt(v['relay_diff_mean'], '+.3f')} ± {_fmt(v['relay_diff_std'], '.3f')} |")
            break
    return rows


def _margin_rows(meta: dict) -> list[str]:
    """The validation scores the margin was chosen from (stored by `controllers.evaluation.margin`)."""
    sel = meta.get("margin_selection") or {}
    if not sel.get("rows"):
        return []
    cap = sel.get("max_extra_relays")
    lines = ["", f"  Margins tried on {sel.get('teams')} validation teams"
             + (f" (candidates: at most {cap:+.2f} relays vs the expert on average)" if cap is not None else "") + ":",
             "", "  | margin (dB) | connected at 0 dBm | relays vs expert |", "  |---|---|---|"]
    for r in sel["rows"]:
        mark = " (chosen)" if r.get("margin_db") == meta.get("margin_db") else ""
        lines.append(f"  | {r['margin_db']:.2f}{mark} | {100 * r['connected']:.1f} % | {r['relay_diff_mean']:+.3f} |")
    return lines + [""]


def stages(meta: dict, self_path: Path | None = None) -> list[dict]:
    """The training stages behind a model file, oldest first, from its nested `init_from` records
    (a parent recorded as `self_path`, the file being described, has since been overwritten)."""
    def stage(m: dict) -> dict:
        tc = m.get("train_config", {})
        return {"data": m.get("data"), "minutes": m.get("minutes"), "cpu_minutes": m.get("cpu_minutes"),
                "samples_seen": m.get("samples_seen"),
                "image_size": tc.get("image_size"), "size_buckets": tc.get("size_buckets"), "lr": tc.get("lr"),
                "loss": tc.get("loss"), "peak_weight": tc.get("peak_weight")}

    chain = [stage(meta)]
    parent = meta.get("init_from")
    while parent:
        rec = dict(parent)
        # records written before the loss was stored in them: read it from the parent's file
        path = Path(rec["path"]) if rec.get("path") else None
        readable = path is not None and path.exists() and (self_path is None or path.resolve() != self_path.resolve())
        if (rec.get("image_size") is None or rec.get("loss") is None) and readable:
            pm = load_model(path)[1]
            rec = {**stage(pm), "init_from": pm.get("init_from"), **{k: v for k, v in rec.items() if v is not None}}
        chain.append({k: rec.get(k) for k in ("data", "minutes", "cpu_minutes", "samples_seen", "image_size",
                                              "size_buckets", "lr", "loss", "peak_weight")})
        parent = rec.get("init_from")
    return chain[::-1]


def write_card(model_path: Path, results: Path, out: Path) -> Path:
    _, meta = load_model(model_path)
    cfg = meta.get("train_config", {})
    chain = stages(meta, model_path)
    init = meta.get("init_from") or {}
    init_meta: dict = {"history": init.get("history", [])}  # a parent's curve, where the weights carry it
    # (a stage fine-tuned from the shipped file and written back over it must not read itself as its parent)
    if (not init_meta["history"] and init.get("path") and Path(init["path"]).exists()
            and Path(init["path"]).resolve() != model_path.resolve()):
        init_meta = load_model(Path(init["path"]))[1]
    total_min = sum(st.get("minutes") or 0 for st in chain)
    total_seen = sum(st.get("samples_seen") or 0 for st in chain)
    curve = out.parent / "learning_curve.png"
    _learning_curve(meta.get("history", []), init_meta.get("history", []), curve)
    rows = _suite_rows(results)
    lines = [
        "# Model card: `convae.pt`",
        "",
        "Generated by `python -m controllers.training.card` from the weights' metadata and the evaluation",
        "records in `docs/results/`.",
        "",
        "## What it is",
        f"- ConvAE of the paper's Table I topology, width {cfg.get('width')} (the paper: 128), "
        f"{'with additive U-Net skip connections' if cfg.get('skip') else 'without skip connections (paper)'}; "
        "fully convolutional (any image side that is a multiple of 64).",
        "- Input: the task team rendered at 1.25 m/px with Gaussian blobs (σ = 6.4 m) at 0 dBm; output: the "
        "relay team image the expert would produce. `ConvAEPlanner` extracts relays (peaks, Lloyd, pruning) "
        "and scales positions for other powers. The count adapts: if the peaks leave the team disconnected, "
        "dimmer peaks and more Lloyd centres on the CNN's intensity are admitted until it connects "
        "(`controllers/convae/extract.py`; `ExtractConfig(connect=False)` is the paper's peak count, scored "
        "beside it below, and what `refine=True` starts from: its repair supplies connectivity).",
        f"- Inference margin: {meta.get('margin_db', 0.0):.2f} dB (the planner draws the team as if the radio were "
        "that much weaker, so relays keep slack for sub-metre placement errors; chosen on the validation set "
        "`data/val256`, seed 1003, not on the test set).",
        *_margin_rows(meta),
        "- Format: `torch.save` of a plain dict (format, version, config, state_dict, meta); loads with "
        "`torch.load(weights_only=True)`; `controllers.convae.model.load_model`. Its ONNX twin (the same name, "
        "`.onnx`, written by `python -m controllers.convae.onnx_runtime WEIGHTS.pt`, which records the weights' "
        "SHA-256) is what fp32 inference runs on ONNX Runtime.",
        "",
        "## Training (this machine: 2 CPU cores, no GPU)",
    ]
    for k, st in enumerate(chain, 1):
        frame = "each team in the smallest frame that holds it" if st.get("size_buckets") else "fixed frame"
        cpu = f" ({st['cpu_minutes']:.0f} CPU min: it shared the cores)" if st.get("cpu_minutes") and (
            st["cpu_minutes"] < 0.9 * (st.get("minutes") or 0)) else ""
        lines.append(f"{k}. {st.get('minutes') or 0:.0f} min{cpu} on `{st.get('data')}` ({st.get('image_size')}-px teams, "
                     f"{frame}, peak learning rate {st.get('lr')}, "
                     + (f"squared error weighted 1 + {st.get('peak_weight'):g} x target" if st.get("loss") == "peak"
                        else "MSE") + f"), {st.get('samples_seen') or 0:,} samples seen"
                     + (" (from the previous stage's weights)." if k > 1 else "."))
    lines += [
        f"- Cumulative budget: **{total_min:.0f} min** of wall time, {total_seen:,} samples seen (the paper: "
        "595k samples × 14 epochs on a GPU).",
        f"- Adam, batch {cfg.get('batch')}, peak learning rate {cfg.get('lr')} (last stage), warm-up then cosine decay over "
        "each stage's time budget, bf16 autocast, one torch thread, random square symmetries (8) of every sample; "
        f"final validation MSE {_fmt((meta.get('history') or [{}])[-1].get('val_mse'), '.2e')}.",
        "- Data: generated by the expert (MST seed, quasi-Newton ascent on λ2, SDP polish where λ2 is repeated); "
        "configurations only, images rendered on the fly.",
        "",
        "![learning curve](learning_curve.png)",
        "",
        "## Quality (raw CNN, with the paper's peak count, and with `refine=True`; connected = λ2 > 5e-4 at 0 dBm)",
        "",
        "| suite | teams | planner | cases | connected at 0 dBm | mean power to connect (dBm) | relays vs expert |",
        "|---|---|---|---|---|---|---|",
        *(rows or ["| – | – | – | – | run `python -m controllers.evaluate all --quick --out docs` | – | – |"]),
        "",
        f"The paper: {PAPER['testset'][0]} % connected at 0 dBm on 2-6 task agents, mean power "
        f"{PAPER['testset'][1]} dBm, relays {PAPER['testset'][2]} vs the expert. Full tables: `docs/RESULTS.md`.",
        "",
        "## Retrain",
        "The shipped weights are the last of the stages above; each stage starts from the previous one's weights:",
        "```bash",
        "python -m controllers.training.dataset generate --task-agents 2-6 --samples 31000 --image-size 128 --seed 1 "
        "--out data/train128",
        "python -m controllers.training.dataset generate --task-agents 2-6 --samples 60000 --image-size 256 --seed 2 "
        "--method gradient --out data/train256",
        "python -m controllers.training.dataset generate --task-agents 2-6 --samples 500 --image-size 256 --seed 1003 "
        "--out data/val256",
        "python -m controllers.training.train --data data/train128 --run runs/convae-skip64 --budget-minutes 42 "
        "--epochs 100 --bf16 on --threads 1",
        "python -m controllers.training.train --data data/train256 --run runs/convae-skip64-256 "
        "--init runs/convae-skip64/model.pt --image-size 256 --size-buckets --lr 3e-4 --budget-minutes 45 "
        "--epochs 100 --bf16 on --threads 1",
        "python -m controllers.training.train --data data/train256 --run runs/convae-256-cont "
        "--init runs/convae-skip64-256/model.pt --image-size 256 --size-buckets --lr 2e-4 --budget-cpu-minutes 40 "
        "--epochs 100 --bf16 on --threads 1 --snapshots 4",
        "python -m controllers.training.dataset generate --task-agents 2-6 --samples 90000 --image-size 256 --seed 4 "
        "--method gradient --out data/train256b",
        "python -m controllers.training.train --data data/train256b --run runs/convae-256b-lr1e4 "
        "--init runs/convae-256-cont/model.pt --image-size 256 --size-buckets --lr 1e-4 --budget-cpu-minutes 45 "
        "--epochs 100 --bf16 on --threads 1 --snapshots 3",
        "python -m controllers.training.dataset generate --task-agents 2-6 --samples 60000 --image-size 256 --seed 5 "
        "--method gradient --out data/train256c",
        "python -m controllers.training.train --data data/train256b data/train256c --run runs/convae-s5-peak "
        "--init runs/convae-256b-lr1e4/model.pt --image-size 256 --size-buckets --lr 1e-4 --loss peak "
        "--peak-weight 15 --budget-cpu-minutes 35 --epochs 100 --bf16 on --threads 1",
        "python -m controllers.training.train --data data/train256b data/train256c --run runs/convae-s6-peak-lr2e-4 "
        "--init runs/convae-s5-peak/model.pt --image-size 256 --size-buckets --lr 2e-4 --loss peak "
        "--peak-weight 15 --budget-cpu-minutes 45 --epochs 100 --bf16 on --threads 1 --snapshots 3",
        "python -m controllers.evaluation.margin --model runs/convae-s6-peak-lr2e-4/model.pt --val data/val256 "
        "--margins 0,0.25 --write assets/models/convae.pt",
        "python -m controllers.evaluate all --quick --out docs && python -m controllers.training.card",
        "```",
        "Each command is resumable (`--resume` for training; the same arguments for data generation). To train "
        "further from the shipped weights, pass `--init assets/models/convae.pt`: the new file records this "
        "ancestry, and the card adds its minutes to the cumulative budget.",
        "",
        "## What was tried",
        "The controlled, equal-budget comparison of the levers (topology, CoordConv, loss, data size, fresh data, "
        "width, resolution, schedule) is `docs/MODEL_STUDY.md` (`python -m controllers.evaluation.study`). "
        "Inference margins above the chosen one buy connectivity with extra relays (see the margin selection "
        "stored in the weights' metadata and the study's margin column).",
        "",
    ]
    out.write_text("\n".join(lines))
    return out


def _distilled(m: dict) -> bool:
    """Whether a stage of a student's chain is a distillation (else a fine-tune on expert labels)."""
    return "distill_config" in m or "train_config" not in m


def _student_stage(m: dict) -> str:
    """One stage of a student's chain, for its card: a distillation or a fine-tune on expert labels."""
    if _distilled(m):
        dc = m.get("distill_config", {})
        lo, hi = dc.get("task_agents", ("?", "?"))
        return (f"{m.get('minutes')} min, {m.get('samples_seen', 0):,} teams of {lo}-{hi} task agents, peak "
                f"learning rate {dc.get('lr')}, squared error weighted 1 + {dc.get('peak_weight')} x target")
    tc = m["train_config"]
    sets = ", ".join(f"`{d['path']}` ({d.get('samples', 0):,} teams of {_agents(d)} task agents, seed {d.get('seed')})"
                     for d in m.get("data_sets", [])) or f"`{m.get('data')}`"
    over = (f", teams the expert serves with at least {tc['long_chain_relays']} relays drawn "
            f"{tc['long_chain_factor']:g}x as often" if tc.get("long_chain_relays") else "")
    return (f"{m.get('minutes', 0):.0f} min fine-tuning on the expert's own labels: {sets}{over}; "
            f"{m.get('samples_seen', 0):,} samples seen, peak learning rate {tc.get('lr')}, squared error weighted "
            f"1 + {tc.get('peak_weight')} x target")


def _agents(d: dict) -> str:
    lo, hi = d.get("task_agents", ("?", "?"))
    return f"{lo}-{hi}"


def _student_commands(m: dict, k: int) -> list[str]:
    """The commands that redo stage `k` (0-based) of a student's chain into runs/student-{k + 1}."""
    init = f" --init runs/student-{k}/model.pt" if k else ""
    if _distilled(m):
        dc = m.get("distill_config", {})
        lo, hi = dc.get("task_agents", (2, 8))
        return [f"python -m controllers.training.distill --run runs/student-{k + 1}{init} --task-agents {lo}-{hi} "
                f"--lr {dc.get('lr')} --budget-minutes {dc.get('budget_minutes'):g}"]
    tc = m["train_config"]
    out = [f"python -m controllers.training.dataset generate --task-agents {_agents(d)} --samples {d.get('samples')} "
           f"--seed {d.get('seed')} --image-size {d.get('image_size', 256)}"
           + (f" --method {d['method']}" if d.get("method") else "") + f" --out {d['path']}"
           for d in m.get("data_sets", [])]
    opts = (f" --loss {tc.get('loss')} --image-size {tc.get('image_size')}" + (" --size-buckets" if tc.get("size_buckets") else "")
            + (f" --long-chain-relays {tc['long_chain_relays']} --long-chain-factor {tc['long_chain_factor']:g}"
               if tc.get("long_chain_relays") else ""))
    data = " ".join(d["path"] for d in m.get("data_sets", [])) or str(m.get("data", "")).replace(",", " ")
    out.append(f"python -m controllers.training.train --run runs/student-{k + 1}{init} --data {data} --lr {tc.get('lr')}"
               f"{opts} --budget-minutes {tc.get('budget_minutes'):g}")
    return out


def write_student_card(model_path: Path, results: Path, out: Path, speed: list[str] | None = None) -> Path:
    """The card of a distilled student (`controllers.training.distill`): what it is, how it was
    distilled (from its metadata, stage by stage), its quality (from `results`) and, if given,
    speed lines measured beside its teacher."""
    model, meta = load_model(model_path)
    chain = [meta]
    parent = meta.get("init_from")
    while isinstance(parent, dict):  # each stage nests its parent's record
        chain.append(parent)
        parent = parent.get("init_from")
    chain = chain[::-1]
    n_params = sum(p.numel() for p in model.parameters())
    teacher = next((m["distilled_from"] for m in chain if m.get("distilled_from")), {})
    lines = [
        f"# Model card: `{model_path.name}` (distilled student)",
        "",
        "Generated by `python -m controllers.training.card --student` from the weights' metadata and the evaluation",
        f"records in `{_shown(results)}`.",
        "",
        "## What it is",
        f"- The ConvAE's encoder-decoder with per-level widths {list(model.cfg.level_widths)} and kernels "
        f"{list(model.cfg.level_kernels)}, additive skips; {n_params:,} parameters (the teacher: 1,057,473). The "
        "paper's 8x8 kernels at the two high-resolution levels held most of the teacher's multiply-adds.",
        f"- Distilled from `{teacher.get('file')}` (sha256 {str(teacher.get('sha256'))[:16]}): trained on the "
        "teacher's output images for fresh random task teams drawn as the paper's data set, in the planner's "
        "frames; the same extraction, margin and refinement run on its output.",
        f"- Its ONNX twin `{model_path.with_suffix('.onnx').name}` (written by `python -m controllers.convae.onnx_runtime`, "
        "which records the weights' SHA-256) is what fp32 inference runs on ONNX Runtime.",
        "",
        "## Distillation and fine-tuning (this machine: 2 CPU cores, no GPU)",
    ]
    for k, m in enumerate(chain, 1):
        lines.append(f"{k}. {_student_stage(m)}" + (" (from the previous stage's weights)." if k > 1 else "."))
    lines += ["", "## Quality (connected = λ2 > 5e-4 at 0 dBm)", "",
              "| suite | teams | planner | cases | connected at 0 dBm | mean power to connect (dBm) | relays vs expert |",
              "|---|---|---|---|---|---|---|", *(_suite_rows(results) or ["| – | – | – | – | not evaluated | – | – |"]), ""]
    if speed:
        lines += ["## Speed", "", *speed, ""]
    lines += ["## Reproduce", "```bash"]
    for k, m in enumerate(chain):
        lines += _student_commands(m, k)
    lines += [f"cp runs/student-{len(chain)}/model.pt assets/models/{model_path.name}",
              f"python -m controllers.convae.onnx_runtime assets/models/{model_path.name}",
              f"python -m controllers.evaluate all --quick --model assets/models/{model_path.name} --out docs/fast",
              "```", "The budgets are wall time on this 2-core machine: a faster or idle CPU sees more teams in them.", ""]
    out.write_text("\n".join(lines))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m controllers.training.card", description=__doc__.split("\n\n")[0])
    add_version_flag(ap)
    ap.add_argument("--model", type=Path, default=DEFAULT_WEIGHTS, help="weights to describe (default the shipped model)")
    ap.add_argument("--results", type=Path, default=ROOT / "docs" / "results",
                    help="evaluation records to quote (default docs/results)")
    ap.add_argument("--out", type=Path, default=None, help="card file (default assets/models/README.md)")
    ap.add_argument("--student", action="store_true", help="the card of a distilled student (--model, --results, --out)")
    args = ap.parse_args(argv)
    try:
        if args.student:
            out = args.out or args.model.with_suffix(".md")
            print(f"wrote {write_student_card(args.model, args.results, out)}")
        else:
            print(f"wrote {write_card(args.model, args.results, args.out or ROOT / 'assets' / 'models' / 'README.md')}")
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
