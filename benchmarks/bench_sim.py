"""Wall-time benchmark of the simulator.

One 10 s closed-loop run and a batch of 1000 perturbed plants with
``mimo_cmp.sim.simulate``, against the same closed loop integrated per sample
with ``scipy.integrate.solve_ivp`` and with python-control's
``input_output_response``; also the accuracy of the fast integrator.

The logic lives in ``mimo_cmp.studies.benchmark``; this script is the same as
``mimo-cmp run benchmark [options]`` (results in ``results/benchmark/`` by default)::

    python benchmarks/bench_sim.py --help
    python benchmarks/bench_sim.py --quick --out /tmp/results
"""

import sys

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["run", "benchmark", *sys.argv[1:]]))
