"""Identification of the head: the paper's protocol, its coupling experiments, a MIMO model, the interaction.

The paper's sequential protocol against the naive one (``protocol.csv``), the
coupling experiments of the paper's Figs. 4-7 (``coupling.csv`` and plots),
a coupled 4x4 model identified from one experiment that excites all four
valves at once and validated on fresh data (``mimo_fit.csv``,
``mimo_coupling.csv``), and the RGA / singular values of the linearised and
identified models (``interaction.csv``, plots).

The logic lives in ``mimo_cmp.studies.identification``; this script is the
same as ``mimo-cmp run identification [options]`` (results in
``results/identification/`` by default)::

    python studies/identification.py --help
    python studies/identification.py --quick --out /tmp/results
"""

import sys

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["run", "identification", *sys.argv[1:]]))
