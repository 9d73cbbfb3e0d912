"""Reproduction of the paper's Table 1.

Chamber 1 stepped to 0.5-2 psi with chamber 2 pre-inflated, the paper's PI
on the nonlinear plant; response times and steady-state errors next to the
paper's.

The logic lives in ``mimo_cmp.studies.table1``; this script is the same as
``mimo-cmp run table1 [options]`` (results in ``results/table1/`` by default)::

    python studies/table1.py --help
    python studies/table1.py --quick --out /tmp/results
"""

import sys

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["run", "table1", *sys.argv[1:]]))
