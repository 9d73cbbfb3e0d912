"""The wafer-level layer: surface pressure at 1 psi, profile control, run to run, the cascade.

(a) the Fig. 13 counterpart (surface pressure with all chambers at 1 psi); (b) single-wafer
profile control (least squares, truncated SVD, constrained QP) on four incoming shapes;
(c) a pad life of 300 wafers under no control, EWMA, double EWMA (and its age-based
variant) and a Kalman filter; (d) every registered controller as the inner loop of the
cascade, scored at the wafer.

The logic lives in ``mimo_cmp.studies.wafer``; this script is the same as
``mimo-cmp run wafer [options]`` (results in ``results/wafer/`` by default)::

    python studies/wafer.py --help
    python studies/wafer.py --quick --out /tmp/results
"""

import sys

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["run", "wafer", *sys.argv[1:]]))
