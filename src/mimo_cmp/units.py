"""Units and physical constants: the one place where pressures are converted.

Everything inside :mod:`mimo_cmp` is in **kPa** (gauge, unless a name says
``abs``), seconds, volts and cm^3. People read psi; convert at the edges with
:func:`psi_to_kpa` and :func:`kpa_to_psi` and nowhere else.
"""

from __future__ import annotations

import numpy as np

#: kPa per psi (exact by definition of the psi via the pound-force and inch).
KPA_PER_PSI = 6.894757293168361
#: Standard atmosphere, kPa (absolute).
P_ATM_KPA = 101.325


def psi_to_kpa(p_psi):
    """Convert pressure from psi to kPa.

    Parameters
    ----------
    p_psi : float or array_like, psi

    Returns
    -------
    float or ndarray, kPa (same shape as the input)
    """
    return np.asarray(p_psi, dtype=float) * KPA_PER_PSI if np.ndim(p_psi) else float(p_psi) * KPA_PER_PSI


def kpa_to_psi(p_kpa):
    """Convert pressure from kPa to psi.

    Parameters
    ----------
    p_kpa : float or array_like, kPa

    Returns
    -------
    float or ndarray, psi (same shape as the input)
    """
    return np.asarray(p_kpa, dtype=float) / KPA_PER_PSI if np.ndim(p_kpa) else float(p_kpa) / KPA_PER_PSI
