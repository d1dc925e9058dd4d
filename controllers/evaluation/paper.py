"""The numbers the paper prints, to compare against (Mox, Kumar & Ribeiro, RA-L 2022, §III).

Source: the paper's LaTeX (Fig. 7's tables are excerpted in `tests/fixtures/paper_fig7.tex`). Line and
circle configurations come from `controllers.paper_figures` (Figs. 4 and 5); everything
else is copied here with the figure it comes from. Nothing in this module is measured.
"""

from __future__ import annotations

import numpy as np

from controllers.paper_figures import FIGURES

LINE_CASES = ("line_a", "line_b", "line_c", "line_d")  # Fig. 4 (a)-(d)
CIRCLE_CASES = ("circle_a", "circle_b", "circle_c", "circle_d", "circle_e", "circle_f")  # Fig. 5 (a)-(f)

# §III "Dataset Statistics" text and Fig. 6 (2-6 task agents)
TESTSET = {
    "cases": 105_000,
    "connected_at_0dBm": 100_000,  # "100k out of the 105k cases"
    "power_mean_dbm": 0.05,  # "On average our CNN required 0.05 dBm"
    "power_spread_dbm": 0.438,  # "with a variance of +0.438 dBm" (the text calls it a variance)
    "relay_diff_mean": 0.031,  # "0.031 ± 0.344 more agents on average"
    "relay_diff_std": 0.344,
}
POWER_BINS_DBM = np.linspace(-0.8, 9.2, 11)  # Fig. 6a / 8a: data min -0.8, max 9.2, 10 bins
RELAY_DIFF_RANGE = {"testset": (-2, 4), "generalization": (-2, 6)}  # Fig. 6b / Fig. 8b x ranges

# §III "Generalization": test set sizes per team size
GENERALIZATION_CASES = {8: 3_000, 12: 1_500}

# Fig. 9 (generalization examples, 320 m windows): task team, relays deployed, printed λ2
GENERALIZATION_EXAMPLES: dict[str, dict] = {
    "paper_12": {
        "task_xy": [(3.22, 86.97), (76.75, -109.17), (107.15, -26.09), (57.25, -96.18), (-106.92, 45.39),
                    (124.13, -63.43), (94.14, -19.73), (85.91, 0.95), (-35.84, -85.21), (-57.52, 3.52),
                    (-119.20, -115.74), (-40.19, -33.37)],
        "opt_relays": 16, "opt_lambda2": 0.002, "cnn_relays": 16, "cnn_lambda2": 0.002,
    },
    "paper_8": {
        "task_xy": [(-17.39, -42.40), (51.67, -6.17), (-22.09, 31.82), (21.80, 29.83), (-50.97, -13.20),
                    (24.90, 19.74), (2.96, 44.79), (-0.20, 8.45)],
        "opt_relays": 3, "opt_lambda2": 0.005, "cnn_relays": 3, "cnn_lambda2": 0.008,
    },
}

# Fig. 7 (computation time), copied from the figure's pgfplots tables: total agents ->
# (mean s, error bar s). CNN: render + inference + extraction. opt: Eq. 4 until
# convergence or 20 iterations.
TIMING_CNN: dict[int, tuple[float, float]] = {
    3: (0.5197, 0.0256), 4: (0.5314, 0.0244), 5: (0.5164, 0.0321), 6: (0.5555, 0.0308),
    7: (0.5629, 0.0233), 8: (0.5517, 0.0346), 9: (0.6064, 0.1038), 10: (0.5935, 0.0721),
    11: (0.6584, 0.1219), 12: (0.6122, 0.0389), 13: (0.6383, 0.0626), 14: (0.7220, 0.2359),
    15: (0.6187, 0.0335), 16: (0.6576, 0.0869), 17: (0.7360, 0.1666), 18: (0.8617, 0.2867),
    19: (0.9079, 0.4119), 20: (0.8050, 0.1656),
}
TIMING_OPT: dict[int, tuple[float, float]] = {
    3: (0.0181, 0.0010), 4: (0.5052, 0.0758), 5: (0.9129, 0.1488), 6: (1.4478, 0.0804),
    7: (1.8924, 0.1448), 8: (2.8414, 0.1966), 9: (3.4963, 0.3229), 10: (4.8038, 0.3818),
    11: (5.8490, 0.9252), 12: (7.5484, 0.9142), 13: (9.1807, 1.3787), 14: (10.638, 1.4460),
    15: (13.131, 1.9976), 16: (16.084, 2.4575), 17: (18.219, 1.9471), 18: (21.463, 2.4311),
    19: (26.405, 3.5568), 20: (30.089, 2.9983),
}


def figure_case(name: str) -> dict:
    """One printed line/circle snapshot as plain numbers: task team, relay counts, λ2 (P = 0 dBm)."""
    task, opt, opt_l2, cnn, cnn_l2 = FIGURES[name]
    return {"task_xy": np.asarray(task, float), "opt_relays": len(opt), "opt_lambda2": opt_l2,
            "opt_power": 0.0, "cnn_relays": len(cnn), "cnn_lambda2": cnn_l2, "cnn_power": 0.0}
