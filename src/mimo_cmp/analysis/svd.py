"""Singular values and principal directions of a frequency response."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mimo_cmp.analysis.frequency import _response_and_omega
from mimo_cmp.validation import InputValueError
from mimo_cmp.analysis.interaction import _cond_from_sigma

__all__ = ["SVDResult", "singular_values"]


@dataclass(frozen=True, eq=False)
class SVDResult:
    """Singular value decomposition ``G(j omega) = U diag(sigma) V^H`` per frequency.

    Attributes
    ----------
    omega : (n,) ndarray, rad/s
        Frequencies (``[0.]`` for a static gain matrix).
    sigma : (n, k) ndarray, output unit per input unit (kPa/V for the head)
        Singular values, descending along axis 1, ``k = min(p, m)``.
    U : (n, p, k) complex ndarray
        Output directions: ``U[f, :, i]`` is the (unit) output direction of
        ``sigma[f, i]``.
    V : (n, m, k) complex ndarray
        Input directions: ``G V[f, :, i] = sigma[f, i] U[f, :, i]``.
    """

    omega: np.ndarray
    sigma: np.ndarray
    U: np.ndarray
    V: np.ndarray

    @property
    def condition_number(self) -> np.ndarray:
        """``sigma_max / sigma_min`` per frequency, shape ``(n,)`` (inf where rank deficient)."""
        return _cond_from_sigma(self.sigma, (self.U.shape[1], self.V.shape[1]))

    @property
    def max_gain(self) -> np.ndarray:
        """Largest gain ``sigma_1`` per frequency, shape ``(n,)``."""
        return self.sigma[:, 0]

    @property
    def min_gain(self) -> np.ndarray:
        """Smallest gain ``sigma_k`` per frequency, shape ``(n,)``."""
        return self.sigma[:, -1]

    def reconstruct(self) -> np.ndarray:
        """``U diag(sigma) V^H``, shape ``(n, p, m)``: the frequency response again."""
        return (self.U * self.sigma[:, None, :]) @ np.conj(np.swapaxes(self.V, -1, -2))


def singular_values(sys, omega, *, layout=None) -> SVDResult:
    """Singular values and directions of ``G(j omega)``.

    Parameters
    ----------
    sys : system accepted by :func:`mimo_cmp.analysis.as_frequency_response`
    omega : (n,) array_like, rad/s
        Angular frequencies (ignored for a static ``(p, m)`` matrix, which is
        decomposed once at ``omega = 0``); for an ``(n, p, m)`` array they
        label its ``n`` frequencies and are required.
    layout : {None, "frequency_first", "control"}, optional
        Layout of a 3-D array ``sys`` (see :func:`mimo_cmp.analysis.rga`).

    Returns
    -------
    SVDResult
        ``omega (n,)``, ``sigma (n, k)`` descending, ``U (n, p, k)``,
        ``V (n, m, k)`` with ``k = min(p, m)`` (thin SVD).

    Raises
    ------
    ValueError
        On bad input (see :func:`as_frequency_response`), or if ``omega`` is
        missing for an ``(n, p, m)`` array.
    """
    G, w = _response_and_omega(sys, omega, layout)
    if w is None:
        raise InputValueError("give omega (rad/s) to label the frequencies of the (n_omega, p, m) response")
    U, s, Vh = np.linalg.svd(G, full_matrices=False)
    V = np.conj(np.swapaxes(Vh, -1, -2))
    for a in (w, s, U, V):
        a.setflags(write=False)
    return SVDResult(omega=w, sigma=s, U=U, V=V)
