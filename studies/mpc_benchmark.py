"""MPC benchmark: per-step solve time of every backend at N = 10, 20, 50, the
differential-pressure scenario (paper PI vs MPC) and the offset-free table.

The logic lives in ``mimo_cmp.studies.mpc_benchmark``; this script is the same as
``mimo-cmp run mpc_benchmark [options]`` (results in ``results/mpc_benchmark/``)::

    python studies/mpc_benchmark.py --help
    python studies/mpc_benchmark.py --quick --out /tmp/results
"""

import sys

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["run", "mpc_benchmark", *sys.argv[1:]]))
