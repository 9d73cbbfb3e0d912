"""The controller comparison (issue 6).

Every registered controller on the named scenario suite (single-chamber steps,
all chambers at once, profile steps, a process recipe, disturbances, faults)
on the nonlinear head; the time-optimal bound of every step; the ranking; the
Monte Carlo robustness over perturbed plants.

The logic lives in ``mimo_cmp.studies.comparison``; this script is the same as
``mimo-cmp run comparison [options]`` (results in ``results/comparison/`` by
default)::

    python studies/comparison.py --help
    python studies/comparison.py --out results          # the default run (~5 min)
    python studies/comparison.py --full --out results   # everything
"""

import sys

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["run", "comparison", *sys.argv[1:]]))
