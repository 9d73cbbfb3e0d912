"""Which headline conclusions of the comparison hold on the default head and on each variant.

The logic lives in ``mimo_cmp.studies.conclusions``; this script is the same as
``mimo-cmp run conclusions [options]``::

    python studies/conclusions.py --run default=results/default --run damped=results/damped --out results
"""

import sys

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["run", "conclusions", *sys.argv[1:]]))
