"""The studies: each module has ``DESCRIPTION`` and ``run(ctx)`` (see :mod:`mimo_cmp.reporting`).

The logic of every study lives here, once; the scripts in the repository's
``studies/`` folder and ``mimo-cmp run NAME`` both call it.
"""

from __future__ import annotations

import importlib

#: study name -> module
STUDIES = {
    "calibration": "mimo_cmp.studies.calibration",
    "table1": "mimo_cmp.studies.table1",
    "benchmark": "mimo_cmp.studies.benchmark",
    "identification": "mimo_cmp.studies.identification",
    "controllers": "mimo_cmp.studies.controllers",
    "mpc_benchmark": "mimo_cmp.studies.mpc_benchmark",
    "comparison": "mimo_cmp.studies.comparison",
    "robustness": "mimo_cmp.studies.robustness",
    "wafer": "mimo_cmp.studies.wafer",
}


def get_study(name: str):
    """The module of study ``name``; ``KeyError`` lists the known ones."""
    try:
        return importlib.import_module(STUDIES[name])
    except KeyError:
        raise KeyError(f"unknown study {name!r}; known: {', '.join(sorted(STUDIES))}") from None
