"""Calibration of the default head.

Fits the head parameters to the targets of PLANT.md and reports every
target (paper value, simulated value, tolerance, pass/fail); see
``mimo-cmp run calibration --help`` for its options.

The logic lives in ``mimo_cmp.studies.calibration``; this script is the same as
``mimo-cmp run calibration [options]`` (results in ``results/calibration/`` by default)::

    python studies/calibration.py --help
    python studies/calibration.py --quick --out /tmp/results
"""

import sys

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["run", "calibration", *sys.argv[1:]]))
