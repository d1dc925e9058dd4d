"""Render RESULTS.md from the per-suite JSON records (never from typed numbers).

Each suite's section shows the paper's figure beside ours, the command, the machine,
the model and the data it ran on, and embeds its figures. Suites absent from
`<out>/results/` are listed with the command that produces them.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from controllers.evaluation import paper
from controllers.evaluation.common import as_float, read_results
from controllers.evaluation.config import SUITES, VARIANT_LABEL, VARIANTS
from controllers.evaluation.plots import fmt_lambda2, fmt_power

TITLES = {
    "line": "Line test (paper Fig. 4)",
    "circle": "Circle test (paper Fig. 5)",
    "testset": "Test set statistics, 2-6 task agents (paper Fig. 6)",
    "generalization": "Generalization to 8 and 12 task agents (paper Figs. 8, 9)",
    "timing": "Scalability: computation time (paper Fig. 7)",
}
MODE_ORDER = {"full": 0, "quick": 1}
DASH = "–"


def _num(x, fmt: str = ".3f") -> str:
    x = as_float(x) if isinstance(x, (str, int, float)) or x is None else x
    return DASH if x is None or (isinstance(x, float) and math.isnan(x)) else (
        "inf" if math.isinf(x) else format(x, fmt))


def _pct(k: int, n: int) -> str:
    return f"{100 * k / n:.1f} % ({k:,} of {n:,})" if n else DASH


def _cfg(s: dict) -> str:
    """'(λ2, P) [relays]' as in the paper's panel titles and legends."""
    return f"({fmt_lambda2(as_float(s['lambda2']))}, {fmt_power(as_float(s['power_dbm']))}) [{s['relays']}]"


def _paper_cfg(p: dict, who: str) -> str:
    return f"({fmt_lambda2(p[who + '_lambda2'])}, {fmt_power(p.get(who + '_power', 0.0))}) [{p[who + '_relays']}]"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def run_block(rec: dict) -> list[str]:
    """Command, time, machine, model and data of one record."""
    m, mod = rec["machine"], rec["model"]
    lines = [f"- **Command:** `{rec['command']}` (mode `{rec['mode']}`; started {rec['started']}, "
             f"{_num(rec['seconds'], '.0f')} s wall)",
             f"- **Machine:** {m['cpu']}, {m['cores']} cores; torch {m['torch']} ({m['torch_threads']} threads), "
             f"numpy {m['numpy']}, Python {m['python']}; git {m.get('git_commit') or DASH}; load average "
             f"{'/'.join(f'{x:.1f}' for x in m['load_average']) if m.get('load_average') else DASH} (1/5/15 min, at the end)"]
    train = (f"trained {_num(mod.get('training_minutes'), '.0f')} min, {mod.get('steps') or DASH} steps, "
             f"{mod.get('samples_seen') or DASH} samples seen on `{mod.get('train_data') or DASH}` "
             f"({mod.get('samples_in_data') or DASH} teams); {mod.get('image_size')} px, width {mod.get('width')}, "
             f"skips {mod.get('skip')}; final validation MSE {_num(mod.get('val_mse'), '.2e')}; "
             f"inference margin {_num(mod.get('margin_db', 0.0), '.2f')} dB")
    init = mod.get("init_from")
    if init:
        train += (f"; fine-tuned from a model trained {_num(init.get('minutes'), '.0f')} min "
                  f"({init.get('samples_seen') or DASH} samples) on `{init.get('data') or DASH}`")
    lines.append(f"- **Model:** `{mod['path']}` (sha256 {mod['sha256']}): {train}")
    for d in rec.get("data", []):
        lines.append(f"- **Data:** `{d['path']}`: {d['cases']:,} teams of {d['task_agents'][0]}-{d['task_agents'][1]} "
                     f"task agents, seed {d['seed']}, {d['image_size']} px (expert: hybrid, MST seed); "
                     f"per-case cache `{d['cache']}`")
    return lines


def _figures(rec: dict) -> list[str]:
    return [f"![{Path(f).stem}]({f})" for f in rec.get("figures", [])]


def section_snapshots(rec: dict) -> list[str]:
    what = "h = ±" if rec["suite"] == "line" else "r = "
    rows = []
    for r in rec["rows"]:
        if not r.get("panel"):
            continue
        p = r.get("paper")
        rows.append([r["name"], f"{what}{r['size']:g} m", _paper_cfg(p, "opt") if p else DASH, _cfg(r["expert"]),
                     _paper_cfg(p, "cnn") if p else DASH, *(_cfg(r[v]) if v in r else DASH for v in VARIANTS)])
    out = ["Entries are (λ2 at 0 dBm, power to connect in dBm) [relays]. opt. = SDP of Eq. 4 from the MST seed; "
           "CNN = ConvAE pipeline (render, infer, extract with the adaptive count); peak count = the same with the "
           "paper's count (the peaks alone); refine = the planner's `refine=True`.", ""]
    out += _table(["snapshot", "team", "paper opt.", "ours opt.", "paper CNN",
                   *(f"ours {VARIANT_LABEL[v]}" for v in VARIANTS)], rows)
    n_sweep = sum(1 for r in rec["rows"] if not r.get("panel"))
    if n_sweep:
        out += ["", f"The sweep figure adds {n_sweep} more team sizes (numbers in the JSON record)."]
    return out


def _stat_row(label: str, paper_val: str, st: dict, fn) -> list[str]:
    return [label, paper_val] + [fn(st[v]) for v in _present(st)]


def section_testset(rec: dict) -> list[str]:
    st, tp = rec["stats"], paper.TESTSET
    rows = [
        _stat_row("cases", f"{tp['cases']:,}", st, lambda s: f"{s['cases']:,}"),
        _stat_row("connected at 0 dBm", _pct(tp["connected_at_0dBm"], tp["cases"]), st,
                  lambda s: _pct(s["connected_at_0dBm"], s["cases"])),
        _stat_row("power to connect, mean ± std (dBm)", f"{tp['power_mean_dbm']} ± {tp['power_spread_dbm']} "
                  "(the paper calls it a variance)", st,
                  lambda s: f"{_num(s['power_mean_dbm'])} ± {_num(s['power_std_dbm'])}"),
        _stat_row("power to connect, max (dBm)", "about 9 (Fig. 6a)", st, lambda s: _num(s["power_max_dbm"], ".1f")),
        _stat_row("never connected (≤ 40 dBm)", DASH, st, lambda s: str(s["never_connected"])),
        _stat_row("# CNN − # opt. relays at 0 dBm, mean ± std", f"{tp['relay_diff_mean']} ± {tp['relay_diff_std']}",
                  st, lambda s: f"{_num(s['relay_diff_mean'])} ± {_num(s['relay_diff_std'])}"),
        _stat_row("λ2 / λ2 of opt. at 0 dBm, median (10th pct.)", DASH, st,
                  lambda s: f"{_num(s['lambda2_ratio_median'])} ({_num(s['lambda2_ratio_p10'])})"),
        _stat_row("λ2 ≥ opt.'s (fraction)", DASH, st, lambda s: _num(s["fraction_lambda2_at_least_expert"])),
    ]
    e = st["expert"]
    out = _table(["metric", "paper", *(f"ours: {VARIANT_LABEL[v]}" for v in _present(st))], rows)
    out += ["", f"Expert (reference, from the data set): connected at 0 dBm in {_pct(e['connected_at_0dBm'], e['cases'])}"
            f" cases, {_num(e['relays_mean'], '.2f')} relays on average. CNN pipeline: "
            f"{_num(st.get('cnn_seconds_median'), '.3f')} s per team (median, timed when each case was evaluated; "
            "the timing suite measures it properly).", ""]
    out += ["By task team size:", ""] + _by_size_table(st["by_size"])
    out += ["", "Histogram counts behind the figure (power bins in dBm; the last column counts cases above "
            f"{paper.POWER_BINS_DBM[-1]:g} dBm or never connected):", ""] + _power_hist_table(st)
    return out


def _present(st: dict) -> list[str]:
    """The variants a record has (records written before a variant existed lack it)."""
    return [v for v in VARIANTS if v in st]


def _by_size_table(by_size: dict) -> list[str]:
    rows = []
    present = _present(next(iter(by_size.values()), {}))
    for n, s in sorted(by_size.items(), key=lambda kv: int(kv[0])):
        row = [str(n), f"{s['expert']['cases']:,}", _num(s["expert"]["relays_mean"], ".2f")]
        for v in present:
            x = s[v]
            row += [_pct(x["connected_at_0dBm"], x["cases"]).split(" (")[0], _num(x["power_mean_dbm"]),
                    f"{_num(x['relay_diff_mean'])} ± {_num(x['relay_diff_std'])}", _num(x["lambda2_ratio_median"])]
        rows.append(row)
    head = ["task agents", "cases", "opt. relays"]
    for v in (VARIANT_LABEL[v] for v in present):
        head += [f"{v}: connected", f"{v}: power mean", f"{v}: Δ relays", f"{v}: λ2 ratio"]
    return _table(head, rows)


def _power_hist_table(st: dict) -> list[str]:
    edges = st["cnn"]["power_hist"]["edges"]
    head = ["variant"] + [f"[{edges[i]:g}, {edges[i + 1]:g})" for i in range(len(edges) - 1)] + ["above / never"]
    rows = [[VARIANT_LABEL[v]] + [str(c) for c in st[v]["power_hist"]["counts"]]
            + [str(st[v]["power_hist"]["above_or_never"])] for v in _present(st)]
    return _table(head, rows)


def section_generalization(rec: dict) -> list[str]:
    rows = []
    for name, s in rec["stats"].items():
        cases = f"{s['expert']['cases']:,}" + (f" (paper {s['paper_cases']:,})" if s.get("paper_cases") else "")
        for v in _present(s):
            x, label = s[v], VARIANT_LABEL[v]
            rows.append([name, cases, label, _pct(x["connected_at_0dBm"], x["cases"]),
                         f"{_num(x['power_mean_dbm'])} ± {_num(x['power_std_dbm'])}",
                         f"{_num(x['relay_diff_mean'])} ± {_num(x['relay_diff_std'])}",
                         _num(x["lambda2_ratio_median"]), _pct(s["expert"]["connected_at_0dBm"], s["expert"]["cases"])])
    out = ["The paper prints only histograms for these sets (Fig. 8: most cases connected at 0 dBm, relay counts "
           "within ±1 of the optimization's), so the comparison is against the figures below. opt. = hybrid "
           "expert from the MST seed.", ""]
    out += _table(["set", "cases", "variant", "connected at 0 dBm", "power mean ± std (dBm)",
                   "Δ relays at 0 dBm", "λ2 ratio median", "opt. connected"], rows)
    if rec.get("examples"):
        ex_rows = []
        for e in rec["examples"]:
            p = e.get("paper")
            ex_rows.append([e["label"], str(e["task_agents"]), _paper_cfg(p, "opt") if p else DASH, _cfg(e["expert"]),
                            _paper_cfg(p, "cnn") if p else DASH, _cfg(e["cnn"])])
        out += ["", "Examples (the paper's two Fig. 9 teams, and the first team of each of our sets):", ""]
        out += _table(["example", "task agents", "paper opt.", "ours opt.", "paper CNN", "ours CNN"], ex_rows)
    return out


def _t(s: dict | None) -> str:
    return DASH if not s else f"{s['median']:.3f} [{s['p25']:.3f}–{s['p75']:.3f}]"


def section_timing(rec: dict) -> list[str]:
    rows = []
    for r in rec["rows"]:
        pc, po = r.get("paper_cnn"), r.get("paper_opt")
        cnn, sdp = r.get("CNN"), r.get("opt. (SDP, 20 it.)")
        speed = f"{sdp['median'] / cnn['median']:.1f}×" if cnn and sdp and cnn["median"] > 0 else DASH
        rows.append([str(r["total"]), f"{r['teams']} ({', '.join(map(str, r['task_agents']))})",
                     f"{pc[0]:.3f} ± {pc[1]:.3f}" if pc else DASH, _t(cnn), _t(r.get("CNN + refine")),
                     f"{po[0]:.3f} ± {po[1]:.3f}" if po else DASH, _t(sdp),
                     "/".join(map(str, r["sdp_iterations"])) or DASH, _t(r.get("opt. (hybrid, full)")), speed])
    out = [f"Seconds per team: ours median [25th–75th percentile] over {rec['repeats']} teams per size, the paper "
           f"mean ± error bar. opt. (SDP) = Eq. 4 from the MST seed, at most {rec['sdp_iters']} iterations, as the "
           "paper timed it; hybrid = our quasi-Newton + SDP expert run to convergence. Before each team a warm-up "
           "call (one SDP step, which includes cvxpy's problem build when the team shape is new; median "
           f"{_num(rec.get('warmup_seconds_median'), '.2f')} s) and one CNN plan are run and not counted.",
           ""]
    out += _table(["total agents", "teams (task agents)", "paper CNN", "ours CNN", "ours CNN + refine",
                   "paper opt. (20 it.)", "ours opt. SDP (20 it.)", "SDP steps", "ours opt. hybrid", "SDP / CNN"],
                  rows)
    if rec.get("missing_totals"):
        out += ["", f"Sizes with fewer teams than asked (rejection sampling budget): {rec['missing_totals']}"]
    return out


SECTIONS = {"line": section_snapshots, "circle": section_snapshots, "testset": section_testset,
            "generalization": section_generalization, "timing": section_timing}


def render(out: Path) -> Path:
    """Write `<out>/RESULTS.md` from every record in `<out>/results/`; returns its path."""
    records = sorted(read_results(out), key=lambda r: (SUITES.index(r["suite"]) if r["suite"] in SUITES else 99,
                                                       MODE_ORDER.get(r["mode"], 2)))
    have = {r["suite"] for r in records}
    lines = ["# Results: reproducing Mox, Kumar & Ribeiro, RA-L 2022, §III", "",
             "Generated by `python -m controllers.evaluate` from the records in `results/` (one JSON file per suite "
             "and mode); do not edit by hand. Rerun a suite to refresh its section, "
             "`python -m controllers.evaluate report` to re-render this file.", ""]
    for r in records:
        anchor = f"{r['suite']}-{r['mode']}"
        lines.append(f"- [{TITLES.get(r['suite'], r['suite'])}, {r['mode']}](#{anchor}): {r['started']}")
    for s in SUITES:
        if s not in have:
            lines.append(f"- {TITLES[s]}: not run yet (`python -m controllers.evaluate {s} --quick`)")
    for r in records:
        lines += ["", f"<a id=\"{r['suite']}-{r['mode']}\"></a>", f"## {TITLES.get(r['suite'], r['suite'])}: {r['mode']}",
                  ""]
        lines += run_block(r) + [""]
        lines += SECTIONS[r["suite"]](r) + [""]
        lines += _figures(r)
    path = out / "RESULTS.md"
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path
