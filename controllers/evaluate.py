"""Reproduce the paper's evaluation with one command (Mox, Kumar & Ribeiro, RA-L 2022, §III).

    python -m controllers.evaluate all --quick               # minutes: every suite, small sizes
    python -m controllers.evaluate all --full                # the paper's sizes (hours, resumable)
    python -m controllers.evaluate testset --full --model runs/convae-skip64/model.pt
    python -m controllers.evaluate report                    # re-render docs/RESULTS.md only

Suites: line, circle (Figs. 4, 5), testset (Fig. 6), generalization (Figs. 8, 9), timing
(Fig. 7). The implementation is the `controllers.evaluation` package.
"""

import sys

from controllers.evaluation.cli import main

if __name__ == "__main__":
    sys.exit(main())
