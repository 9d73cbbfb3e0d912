"""Multivariable controllers compared on the nonlinear head (issue 4).

The paper's sequential PI tuning automated (gains beside the paper's Tables
2 and 3, all-chambers-together test), then every registered controller
(paper PI, tuned PI, static and dynamic decouplers, SVD, LQI) on a
non-uniform profile step: coupling peak, response time, steady-state error.

The logic lives in ``mimo_cmp.studies.controllers``; this script is the same
as ``mimo-cmp run controllers [options]`` (results in ``results/controllers/``
by default)::

    python studies/controllers.py --help
    python studies/controllers.py --quick --out /tmp/results
"""

import sys

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["run", "controllers", *sys.argv[1:]]))
