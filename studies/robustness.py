"""Robustness to plant uncertainty: Monte Carlo of every registered controller (issue 6).

Each registered controller is designed once on the nominal head and run on
200 perturbed heads (+-15 % on time constants, gains, coupling and creep;
``--full`` 1000) on the alternating profile step 1.5 -> (1.9, 1.5, 1.9, 1.5)
psi: share meeting the paper's spec, distributions, plot. Runs on one core,
all local cores (joblib) or a Dask cluster.

The logic lives in ``mimo_cmp.studies.robustness`` (and ``mimo_cmp.evaluation.montecarlo``);
this script is the same as ``mimo-cmp run robustness [options]`` (results in
``results/robustness/`` by default)::

    python studies/robustness.py --help
    python studies/robustness.py --quick --out /tmp/results
    python studies/robustness.py --backend dask --scheduler tcp://host:8786
"""

import sys

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["run", "robustness", *sys.argv[1:]]))
