"""The hard interlock: no command may take a wall differential or a chamber pressure past its limit.

The rule, per zone ``i`` and sample, on the supervisor's best estimate ``p`` of the true
pressures (the readings, and the observer's estimate where a reading is at fault):

* each shared wall ``(i, j)`` has the allowance ``A_ij = max(dp_max, |r_i - r_j| + 2 band)``
  (the set points' own demand across the wall plus both zones' accuracy band, as the
  comparison judges it: :func:`mimo_cmp.metrics.wall_allowance`), less ``margin_dp``;
* zone ``i``'s pressure target ``T_i`` (where its command would settle it on the observer's
  model, :meth:`~mimo_cmp.safety.observer.HeadObserver.steady_pressure`) must lie in
  ``[lo_i, hi_i]`` with ``hi_i = min(p_max - margin_p, min_j (p_j + A_ij))`` and
  ``lo_i = max_j (p_j - A_ij)``: no zone is sent further than its allowance from a neighbour
  (the upper bound *overrides* a rising command, the lower bound *brings a lagging neighbour
  along*); a zone between two neighbours further apart than both allowances gets the middle;
* the target may pass a bound by ``headroom`` times the distance the chamber still has to it
  (``hi + headroom (hi - p)``): a chamber far from its bound is not slowed down, one that
  approaches it is led onto it; a zone already beyond a bound is sent as far inside it as it
  is outside (``hi - (p - hi)``), so that it vents (or fills) faster than its own time constant
  would bring it back; zones on both sides of a venting chamber follow it down through their
  own lower bounds (the head vents *together*).

The command that realises the clipped target replaces the controller's; the zones it changed
are reported (``act_interlock``).
"""

from __future__ import annotations

import numpy as np

from mimo_cmp.units import psi_to_kpa

__all__ = ["Interlock", "wall_allowances"]

#: accuracy band of one zone, psi (the comparison's DEFAULT_BAND_PSI)
BAND_PSI = 0.02


def wall_allowances(r, dp_max, band_psi=BAND_PSI):
    """Allowance of each wall for set points ``r`` (..., 4) kPa: ``max(dp_max, |r_i - r_j| + 2 band)``, (..., 3)."""
    asked = np.abs(np.diff(np.asarray(r, dtype=float), axis=-1))
    return np.maximum(dp_max, asked + 2.0 * psi_to_kpa(band_psi))


class Interlock:
    """The rule of the module docstring.

    Parameters
    ----------
    dp_max : float, kPa
        Wall limit (the allowance where the set points ask for less).
    p_max : float, kPa
        Chamber pressure limit.
    margin_dp, margin_p : float, kPa
        Distance kept inside the allowance and below ``p_max``.
    """

    def __init__(self, dp_max, p_max, margin_dp, margin_p, headroom=1.0):
        self.headroom = float(headroom)
        self.dp_max = float(dp_max)
        self.p_max = float(p_max)
        self.margin_dp = float(margin_dp)
        self.margin_p = float(margin_p)

    def bounds(self, p, r):
        """Target bounds ``lo, hi`` (B, 4) kPa for estimated pressures ``p`` and set points ``r`` (B, 4) kPa."""
        A = wall_allowances(r, self.dp_max) - self.margin_dp  # (B, 3)
        inf = np.full(p.shape[:-1] + (1,), np.inf)
        up_left = np.concatenate([inf, p[..., :-1] + A], axis=-1)     # from the inner neighbour
        up_right = np.concatenate([p[..., 1:] + A, inf], axis=-1)     # from the outer neighbour
        lo_left = np.concatenate([-inf, p[..., :-1] - A], axis=-1)
        lo_right = np.concatenate([p[..., 1:] - A, -inf], axis=-1)
        hi = np.minimum(np.minimum(up_left, up_right), self.p_max - self.margin_p)
        lo = np.maximum(lo_left, lo_right)
        squeezed = lo > hi
        mid = 0.5 * (lo + hi)
        lo = np.where(squeezed, np.minimum(mid, self.p_max - self.margin_p), lo)
        hi = np.where(squeezed, lo, hi)
        return lo, hi

    def apply(self, u, p, r, observer, u_min, u_max):
        """Clip commands ``u`` (B, 4) V so that their targets respect the bounds; returns ``(u, acted)``.

        Parameters
        ----------
        u : (B, 4) ndarray, V
            The controller's commands.
        p : (B, 4) ndarray, kPa
            Estimated true pressures.
        r : (B, 4) ndarray, kPa
            Set points.
        observer : HeadObserver
            Maps commands to the pressures they settle at, and back.
        u_min, u_max : float, V

        Returns
        -------
        u : (B, 4) ndarray, V
        acted : (B, 4) bool ndarray
            Zones whose command was changed.
        """
        lo, hi = self.bounds(p, r)
        hi_eff = np.where(p > hi, hi - (p - hi), hi + self.headroom * (hi - p))
        lo_eff = np.where(p < lo, lo + (lo - p), lo - self.headroom * (p - lo))
        lo_eff = np.minimum(lo_eff, hi_eff)
        target = observer.steady_pressure(u)
        clipped = np.minimum(np.maximum(target, lo_eff), hi_eff)
        acted = (target > hi_eff) | (target < lo_eff)
        u_new = np.where(acted, observer.command_for(clipped), u)
        u_new = np.minimum(np.maximum(u_new, u_min), u_max)
        return u_new, acted & (u_new != u)
