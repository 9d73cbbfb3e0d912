"""One call that gathers the interaction measures of a square plant."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mimo_cmp import validation
from mimo_cmp.analysis.frequency import _response_and_omega, _steady_state_gain
from mimo_cmp.analysis.interaction import (
    _cond_from_sigma,
    _pairing_matrix,
    _rga_number_from_rga,
    _rga_stack,
    _sigma,
    min_condition_number,
    niederlinski_index,
)

__all__ = ["DEFAULT_COUPLING_THRESHOLD", "InteractionReport", "interaction_report"]

#: RGA number above which coupling is taken to matter: sum |Lambda - P| > 0.1.
#: For a real 2x2 the RGA number is 4 |lambda_11 - 1|, so 0.1 means a relative
#: gain 2.5 % away from 1.
DEFAULT_COUPLING_THRESHOLD = 0.1


@dataclass(frozen=True, eq=False)
class InteractionReport:
    """Interaction measures of a square plant, at steady state and over frequency.

    Attributes
    ----------
    omega : (n,) ndarray, rad/s
        Frequencies of the frequency-dependent entries, ascending.
    pairing : (p, p) ndarray
        Permutation matrix used (``pairing[i, j] = 1``: output ``i`` with
        input ``j``); the identity by default.
    steady_state_gain : (p, p) ndarray, output unit per input unit
        Gain ``G0`` the steady-state entries are computed on: the real DC
        gain (``G(0)``, or ``G(z = 1)`` if discrete) or a real static matrix;
        if the system has no finite DC gain (an integrator) or is only known
        at some frequencies, the complex response at the lowest frequency.
    steady_state_source : str
        ``"DC gain"``, ``"static gain matrix"``, or the lowest frequency used.
    rga_steady : (p, p) ndarray
        Real part of the RGA of ``G0`` (the RGA itself when ``G0`` is real;
        at the lowest frequency its imaginary part is ``O(omega_min)``).
    rga_number_steady : float
        ``sum |rga_steady - pairing|``.
    niederlinski_steady : float
        Niederlinski index of ``G0`` with the paired gains on the diagonal
        (``G0 @ pairing.T``); NaN where undefined: a paired gain exactly 0, or
        no real steady-state gain (``G0`` taken at the lowest frequency).
    condition_steady, min_condition_steady : float
        Condition number of ``G0`` and its minimum over diagonal scalings.
    rga : (n, p, p) complex ndarray
        RGA of ``G(j omega)``.
    rga_number : (n,) ndarray
        RGA number over frequency.
    condition_number, min_condition_number : (n,) ndarray
        Condition number of ``G(j omega)`` and its minimum over (real,
        positive) diagonal scalings.
    coupling_threshold : float
        RGA number above which coupling is reported as significant.
    coupled_bands : tuple of (float, float), rad/s
        Contiguous runs of grid frequencies ``(first, last)`` where
        ``rga_number > coupling_threshold``; empty if none. Resolved only to
        the grid: the true band edges lie within one grid step outside.
    """

    omega: np.ndarray
    pairing: np.ndarray
    steady_state_gain: np.ndarray
    steady_state_source: str
    rga_steady: np.ndarray
    rga_number_steady: float
    niederlinski_steady: float
    condition_steady: float
    min_condition_steady: float
    rga: np.ndarray
    rga_number: np.ndarray
    condition_number: np.ndarray
    min_condition_number: np.ndarray
    coupling_threshold: float
    coupled_bands: tuple

    @property
    def rga_number_peak(self) -> float:
        """Largest RGA number on the grid."""
        return float(np.max(self.rga_number))

    @property
    def omega_rga_peak(self) -> float:
        """Grid frequency (rad/s) of the largest RGA number."""
        return float(self.omega[int(np.argmax(self.rga_number))])


def _bands(omega, mask):
    bands = []
    k, n = 0, mask.size
    while k < n:
        if mask[k]:
            j = k
            while j + 1 < n and mask[j + 1]:
                j += 1
            bands.append((float(omega[k]), float(omega[j])))
            k = j + 1
        else:
            k += 1
    return tuple(bands)


def interaction_report(sys, omega, *, pairing=None, coupling_threshold=DEFAULT_COUPLING_THRESHOLD, layout=None):
    """Steady-state and frequency-dependent interaction measures of a square plant.

    Parameters
    ----------
    sys : system accepted by :func:`mimo_cmp.analysis.as_frequency_response`
        A square plant (``p == m``).
    omega : (n,) array_like, rad/s
        Strictly increasing frequencies (ignored for a static matrix).
    pairing : (p, p) array_like of 0/1, optional
        Permutation matrix of the pairing (default: diagonal).
    coupling_threshold : float, optional
        RGA number above which coupling is reported (default
        :data:`DEFAULT_COUPLING_THRESHOLD` = 0.1), > 0.
    layout : {None, "frequency_first", "control"}, optional
        Layout of a 3-D array ``sys`` (see :func:`mimo_cmp.analysis.rga`).

    Returns
    -------
    InteractionReport

    Raises
    ------
    ValueError
        If the plant is not square, ``omega`` is not strictly increasing,
        ``G`` is singular at steady state or at a frequency, ``pairing`` is
        not a permutation matrix, or the threshold is not positive; and on
        the errors of :func:`as_frequency_response`.

    Notes
    -----
    The steady-state gain is the system's exact DC gain when it has a finite
    one (LinearModel, python-control LTI), else the response at the lowest
    frequency in ``omega`` (put a low one in the grid).
    """
    G, w = _response_and_omega(sys, omega, layout)
    if w is None:
        raise validation.InputValueError("give omega (rad/s) to label the frequencies of the (n_omega, p, m) response")
    n, p, m = G.shape
    if p != m:
        raise validation.InputValueError(f"interaction_report needs a square plant, got {p} outputs and {m} inputs")
    if np.any(np.diff(w) <= 0):
        raise validation.InputValueError(f"omega must be strictly increasing, got {w.tolist()[:8]}")
    thr = validation.positive("coupling_threshold", coupling_threshold)
    P = _pairing_matrix(pairing, p)

    G0, source, exact = _steady_state_gain(sys, G, w)
    L0 = _rga_stack(G0[None], "the steady-state gain")[0]
    if exact:
        try:
            ni = niederlinski_index(G0 @ P.T)
        except ValueError:  # a paired gain is exactly 0: the index is undefined
            ni = float("nan")
    else:  # defined for a real steady-state gain only
        ni = float("nan")
    L0 = np.real(L0)

    L = _rga_stack(G, "G(j omega)", w)
    rn = _rga_number_from_rga(L, P)
    cond = _cond_from_sigma(_sigma(G), (p, m))
    gmin = min_condition_number(G).gamma
    out = dict(
        omega=w, pairing=P, steady_state_gain=G0, steady_state_source=source, rga_steady=L0,
        rga_number_steady=float(_rga_number_from_rga(L0, P)), niederlinski_steady=ni,
        condition_steady=float(_cond_from_sigma(_sigma(G0), (p, m))),
        min_condition_steady=float(min_condition_number(G0).gamma),
        rga=L, rga_number=rn, condition_number=cond, min_condition_number=gmin,
        coupling_threshold=thr, coupled_bands=_bands(w, rn > thr),
    )
    for v in out.values():
        if isinstance(v, np.ndarray):
            v.setflags(write=False)
    return InteractionReport(**out)
