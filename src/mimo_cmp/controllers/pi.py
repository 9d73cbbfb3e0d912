r"""The paper's integral-separation PI, one loop per chamber.

Control law per chamber ``i`` at sample ``k`` (pressures in kPa)::

    e_k     = r_k - y_k
    u_k     = sat( (Kp_i e_k + I_k) / K_valve )                  [V]
    I_{k+1} = I_k + Kp_i Ki_i e_k dt    only while |e_k| <= eps(r_k)   (integral separation)
                                        and not pushing a saturated command further (anti-windup)
    eps(r)  = max(separation * |r| / (1 + Kp_i), separation_abs)

Units and form, stated once (the paper does not give them; PLANT.md asks us
to choose): the gains are **dimensionless**. The PI turns a pressure error
into a pressure demand on the valve, ``Kp (e + Ki \int e dt)``, in the same
unit as the error (so psi or kPa give the same law), and the valve's nominal
gain ``K_valve = 10 kPa/V`` (the paper's identified K) turns that demand into
volts. ``Ki`` is the reset rate ``1/Ti`` of the ideal (ISA) form, in 1/s.
Two other readings were tried and rejected (``docs/model.md`` has the
numbers, the ``table1`` study recomputes them): gains in V/psi in the parallel
form leave a proportional offset that ``Ki = 5`` removes only after 2-4 s, far
slower than Table 1; gains in V/psi in the ideal form (loop gain 11.6) fit the
response times too but overshoot twice as much (45 % at 0.5 psi).

Switching rule: integral action is off ("P only", the paper's Ki = 0 at the
beginning of inflation) while ``|e| > eps``, on once ``|e| <= eps``; while off
the integrator is frozen, not reset. "Close to the set value" is measured
against what P alone can do: P alone settles at an offset of ``|r| / (1 + Kp)``
(11 % of ``r`` for Kp = 8, 17 % for Kp = 5), and the integral switches on
once the error is within ``separation`` times that offset (default 1.35,
i.e. 15 % of ``r`` for Kp = 8). ``separation <= 1`` would never switch the
integral on after a large step, and is refused.

Zero set pressure: a zone whose set pressure is 0 is vented, as in the paper
("the electrical proportional valve is set to zero in advance"): its command
is ``u_min`` and its integrator is reset. Without this rule the loop would
regulate sensor noise around 0 through a valve that cannot pull below 0, and
the rectified noise would keep the chamber slightly pressurised.

Anti-windup: conditional integration (the integrator does not move when the
command is saturated and the error would drive it further), and the
integrator is clamped to the demand range of the valves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mimo_cmp import paper, validation
from mimo_cmp.controllers.base import Controller, StepInfo
from mimo_cmp.units import psi_to_kpa

#: The paper's Table 2 (tuned with neighbours pre-inflated): Kp dimensionless, Ki in 1/s.
PAPER_TABLE2 = paper.TABLE2
#: The paper's Table 3 (optimised with neighbours inflated together).
PAPER_TABLE3 = paper.TABLE3


@dataclass(frozen=True)
class PIStepInfo(StepInfo):
    """:class:`StepInfo` plus which loops integrated in the last step."""

    integrating: np.ndarray | None = None


def _gains(name, v):
    return validation.per_element(name, v, 4, lo=0.0)


class IntegralSeparationPI(Controller):
    """Decentralised integral-separation PI (the paper's controller).

    Parameters
    ----------
    kp : float or (4,) array_like, dimensionless
        Proportional gains (pressure demand per pressure error).
    ki : float or (4,) array_like, 1/s
        Reset rates (``1/Ti``) of the ideal form.
    separation : float
        Half-width of the integral band in units of the P-only offset
        ``|r| / (1 + Kp)``; must be > 1.
    separation_abs : float, psi
        Smallest half-width of the integral band.
    valve_gain : float, kPa/V
        Nominal valve gain that converts the pressure demand to volts.
    dt : float, s
        Sample time.
    u_min, u_max : float, V
        Command limits.
    """

    name = "pi_paper"

    def __init__(self, *, kp=PAPER_TABLE2["kp"], ki=PAPER_TABLE2["ki"], separation=1.35,
                 separation_abs=0.05, valve_gain=paper.K_KPA_PER_V, dt=0.01, u_min=0.0, u_max=10.0):
        super().__init__(dt=dt, u_min=u_min, u_max=u_max)
        self.kp = _gains("kp", kp)
        self.ki = _gains("ki", ki)
        if np.any(self.kp == 0):
            raise validation.InputValueError(f"kp must be > 0 for every chamber, got {self.kp.tolist()}")
        separation = validation.real("separation", separation)
        if not 1 < separation <= 10:
            raise validation.InputValueError(
                f"separation must be in (1, 10] (multiples of the P-only offset |r|/(1+Kp)), got {separation}: "
                "at or below 1 the integral would never switch on"
            )
        self.separation = separation
        self.separation_abs = validation.nonnegative("separation_abs", separation_abs, unit="psi")
        self.valve_gain = validation.positive("valve_gain", valve_gain, unit="kPa/V")
        self._kpki_dt = self.kp * self.ki * self.dt
        self._integ = None
        self._u0 = None

    def with_gains(self, kp, ki):
        """A copy with other gains, possibly one set per run of a batch.

        Parameters
        ----------
        kp, ki : (4,) or (B, 4) array_like (dimensionless, 1/s)
            Gains; ``(B, 4)`` gives run ``b`` of a batch the gains ``kp[b], ki[b]``
            (batched gain searches simulate many candidates in one call). Finite,
            ``kp > 0``, ``ki >= 0``, both of the same shape.

        Returns
        -------
        IntegralSeparationPI (or subclass), reset; everything else shared.

        Raises
        ------
        ValueError
            Another shape (never flattened), NaN, ``kp <= 0`` or ``ki < 0``.
        TypeError
            Booleans or strings.
        """
        import copy

        n = self.kp.shape[-1]
        shape = (n,) if np.ndim(kp) <= 1 else (None, n)
        kp = validation.array("kp", kp, shape, lo=0.0, lo_open=True, writeable=True)
        ki = validation.array("ki", ki, shape, lo=0.0, writeable=True)
        if kp.shape != ki.shape:
            raise validation.InputValueError(f"kp and ki must have the same shape, got {kp.shape} and {ki.shape}")
        c = copy.copy(self)
        c.kp, c.ki = kp, ki
        c._kpki_dt = kp * ki * c.dt
        c.reset()
        return c

    @classmethod
    def paper_table2(cls, **kw):
        """The paper's tuned gains (Table 2)."""
        return cls(**{**PAPER_TABLE2, **kw})

    @classmethod
    def paper_table3(cls, **kw):
        """The paper's optimised gains (Table 3)."""
        return cls(**{**PAPER_TABLE3, **kw})

    def design_info(self) -> dict:
        return {"form": "u[V] = Kp*(e + Ki*int(e dt)) / valve_gain, e in kPa; integral only while |e| <= eps(r)",
                "units": {"kp": "1", "ki": "1/s", "separation": "x P-only offset |r|/(1+Kp)",
                          "separation_abs": "psi", "valve_gain": "kPa/V"}}

    def reset(self, *, y0=None, u0=None):
        """Clear the integrators; with ``u0`` (V) start them where they hold ``u0`` (bumpless)."""
        self._u0 = None if u0 is None else np.clip(np.asarray(u0, dtype=float), self.u_min, self.u_max)
        self._integ = None
        self._info = None

    def integral_band(self, r):
        """Half-width ``eps(r)`` of the integral band, kPa, for set pressures ``r`` in kPa."""
        return np.maximum(self.separation * np.abs(r) / (1.0 + self.kp), psi_to_kpa(self.separation_abs))

    def step(self, y, r):
        y, r = self._check_io(y, r)
        if self._integ is None:  # integrator state: pressure demand, kPa
            self._integ = (np.zeros_like(y) if self._u0 is None
                           else np.broadcast_to(self._u0 * self.valve_gain, y.shape).copy())
        e = r - y
        demand = self.kp * e + self._integ
        lo, hi = self.u_min * self.valve_gain, self.u_max * self.valve_gain
        near = np.abs(e) <= self.integral_band(r)
        pushes_up = (demand >= hi) & (e > 0)
        pushes_down = (demand <= lo) & (e < 0)
        integrate = near & ~pushes_up & ~pushes_down
        vent = r <= 0.0
        integrate &= ~vent
        u = np.where(vent, self.u_min, np.minimum(np.maximum(demand / self.valve_gain, self.u_min), self.u_max))
        # the integrator update acts from the next sample on (forward Euler)
        self._integ = np.where(integrate, np.minimum(np.maximum(self._integ + self._kpki_dt * e, lo), hi),
                               np.where(vent, 0.0, self._integ))
        self._info = PIStepInfo(saturated=~vent & ((demand <= lo) | (demand >= hi)), integrating=integrate)
        return u
