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

import math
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


@dataclass
class PIKernel:
    """The PI's state and constants for a run of the compiled engine's loop (:meth:`IntegralSeparationPI.engine_kernel`).

    Attributes
    ----------
    controller : IntegralSeparationPI
        The controller whose state this is (:meth:`finish` gives it back).
    ref : (n, B, 4) ndarray, kPa
        Set pressures of every sample and run (C-contiguous).
    integ : (B, 4) ndarray, kPa of demand
        Integrators, updated in place by the engine.
    kp, kpki : (B, 4) ndarray
        ``Kp`` (dimensionless) and ``Kp Ki dt`` of every run and chamber.
    sep, band_abs, vg, u_min, u_max, lo, hi : float
        ``separation``, the smallest band (kPa), ``valve_gain`` (kPa/V), the command limits (V)
        and the demand limits ``u_min vg``, ``u_max vg`` (kPa).
    sat, on : (B, 4) uint8 ndarray
        The last step's saturated and integrating loops (written by the engine).
    """

    controller: object
    ref: np.ndarray
    integ: np.ndarray
    kp: np.ndarray
    kpki: np.ndarray
    sep: float
    band_abs: float
    vg: float
    u_min: float
    u_max: float
    lo: float
    hi: float
    sat: np.ndarray
    on: np.ndarray

    def finish(self) -> None:
        """Leave the controller as its own :meth:`~IntegralSeparationPI.step` would have after the last sample."""
        c = self.controller
        c._integ = self.integ.copy()
        c._info = PIStepInfo(saturated=self.sat.astype(bool), integrating=self.on.astype(bool))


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

    def _fast_constants(self):
        """The gains as Python floats, for :meth:`_step_one` (rebuilt when the gains change)."""
        fc = getattr(self, "_fast", None)
        if fc is None or fc[0] is not self.kp or fc[1] is not self._kpki_dt:
            kp = self.kp.tolist()
            fc = (self.kp, self._kpki_dt, kp, self._kpki_dt.tolist(), [1.0 + k for k in kp],
                  float(psi_to_kpa(self.separation_abs)))
            self._fast = fc
        return fc

    def _step_one(self, y, r):
        """:meth:`step` for one run in Python floats: the same operations in the same order, so the same bits.

        Returns ``None`` (and changes nothing) when the input is not one finite run of float64
        arrays with ``(4,)`` gains; :meth:`step` then takes the vectorised path, which also
        raises the errors.
        """
        if (type(y) is not np.ndarray or type(r) is not np.ndarray or y.dtype != np.float64
                or r.dtype != np.float64 or self.kp.ndim != 1):
            return None
        shape = y.shape
        if not (shape == (4,) or shape == (1, 4)) or not (r.shape == shape or r.shape == (4,)):
            return None
        yl = y.ravel().tolist()
        rl = r.ravel().tolist()
        if not math.isfinite(sum(yl) + sum(rl)):
            return None
        _, _, kp, kpki, opk, band_abs = self._fast_constants()
        integ = self._integ
        if integ is None:
            integ = ([0.0] * 4 if self._u0 is None
                     else np.broadcast_to(self._u0 * self.valve_gain, shape).ravel().tolist())
        elif type(integ) is not list:
            integ = integ.ravel().tolist()
        vg, u_min, u_max, sep = self.valve_gain, self.u_min, self.u_max, self.separation
        lo, hi = u_min * vg, u_max * vg
        u, new, sat, on = [0.0] * 4, [0.0] * 4, [False] * 4, [False] * 4
        for i in range(4):
            ri = rl[i]
            e = ri - yl[i]
            ii = integ[i]
            demand = kp[i] * e + ii
            band = sep * abs(ri) / opk[i]
            if band < band_abs:
                band = band_abs
            vent = ri <= 0.0
            integrate = (abs(e) <= band and not (demand >= hi and e > 0) and not (demand <= lo and e < 0)
                         and not vent)
            if vent:
                u[i] = u_min
                new[i] = ii if integrate else 0.0
            else:
                v = demand / vg
                u[i] = u_max if v > u_max else (u_min if v < u_min else v)
                if integrate:
                    v = ii + kpki[i] * e
                    new[i] = hi if v > hi else (lo if v < lo else v)
                elif abs(e) <= band:
                    new[i] = ii
                else:  # frozen outside the band, within integral_hold_range (the same operations)
                    half = opk[i] * band / sep
                    h_lo, h_hi = ri - half, ri + half
                    v = ii if ii > h_lo else h_lo
                    new[i] = v if v < h_hi else h_hi
            sat[i] = not vent and (demand <= lo or demand >= hi)
            on[i] = integrate
        self._integ = new
        self._info = PIStepInfo(saturated=np.array(sat).reshape(shape), integrating=np.array(on).reshape(shape))
        return np.array(u).reshape(shape)

    def integral_hold_range(self, r, hold=None):
        """Range ``[lo, hi]`` (kPa of demand) a frozen integrator is kept in while outside the band.

        Parameters
        ----------
        r : (..., k) array_like, kPa
            Set values of the loops.
        hold : (..., k) array_like, kPa, optional
            Integral demand that holds ``r`` at steady state on the design model (default ``r``:
            the plain PI's loops have unit design gain, ``valve_gain`` kPa/V on ``K`` kPa/V).

        Returns
        -------
        lo, hi : (..., k) ndarray, kPa
            ``hold -+ (1 + Kp) eps(r) / separation``. With the integrator in this range, P plus the
            frozen integrator settle (on the design model) at most the P-only offset
            ``max(|r|, (1 + Kp) separation_abs / separation) / (1 + Kp)`` from ``r``, which is inside
            the band because ``separation > 1``: a loop outside the band always comes back to it.
        """
        r = np.asarray(r, dtype=float)
        hold = r if hold is None else np.asarray(hold, dtype=float)
        half = (1.0 + self.kp) * self.integral_band(r) / self.separation
        return hold - half, hold + half

    def step(self, y, r):
        u = self._step_one(y, r)
        if u is not None:
            return u
        y, r = self._check_io(y, r)
        if type(self._integ) is list:  # state left by the one-run path
            self._integ = np.array(self._integ).reshape(y.shape)
        if self._integ is None:  # integrator state: pressure demand, kPa
            self._integ = (np.zeros_like(y) if self._u0 is None
                           else np.broadcast_to(self._u0 * self.valve_gain, y.shape).copy())
        e = r - y
        band, h_lo, h_hi, vent, not_vent, any_vent, (u_min, u_max, lo, hi, kp, kpki_dt) = self._set_point_terms(r)
        demand = kp * e + self._integ
        near = np.abs(e) <= band
        at_hi, at_lo = demand >= hi, demand <= lo
        # integrate inside the band, unless the demand is at a limit and the error pushes it further
        integrate = near & ~((at_hi & (e > 0)) | (at_lo & (e < 0)))
        u = np.minimum(np.maximum(demand / self.valve_gain, u_min), u_max)
        # the integrator update acts from the next sample on (forward Euler); outside the band it is
        # frozen, but never beyond what lets the loop come back into the band (integral_hold_range)
        frozen = np.where(near, self._integ, np.minimum(np.maximum(self._integ, h_lo), h_hi))
        integrated = np.minimum(np.maximum(self._integ + kpki_dt * e, lo), hi)
        saturated = at_lo | at_hi
        if any_vent:  # a zone set to 0 vents: valve closed, integrator cleared
            integrate &= not_vent
            u = np.where(vent, self.u_min, u)
            frozen = np.where(vent, 0.0, frozen)
            saturated &= not_vent
        self._integ = np.where(integrate, integrated, frozen)
        self._info = PIStepInfo(saturated=saturated, integrating=integrate)
        return u

    def engine_kernel(self, ref):
        """This controller's step as the compiled engine runs it inside its loop, or ``None``.

        The engine's C (:func:`mimo_cmp.sim.engine.CompiledEngine.run_kernel`) does what :meth:`step`
        does, operation for operation, for every run of a batch without returning to Python between
        samples: the same commands and integrators to the bit (``tests/test_engine.py`` asserts it).

        Parameters
        ----------
        ref : (n, B, 4) array_like, kPa
            Set pressures of the whole run (finite: the simulator checks them).

        Returns
        -------
        PIKernel or None
            ``None`` where the engine cannot run this controller: a subclass with its own
            :meth:`step` (the precompensated PIs), or gains of a batch of another size (then the
            ordinary step raises its error).
        """
        if type(self).step is not IntegralSeparationPI.step or type(self)._set_point_terms is not \
                IntegralSeparationPI._set_point_terms:
            return None
        ref = np.ascontiguousarray(ref, dtype=float)
        if ref.ndim != 3 or ref.shape[2] != 4:
            return None
        shape = ref.shape[1:]
        try:
            kp, kpki = (np.ascontiguousarray(np.broadcast_to(g, shape), dtype=float) for g in (self.kp, self._kpki_dt))
        except ValueError:
            return None
        integ = self._integ
        if integ is None:
            integ = (np.zeros(shape) if self._u0 is None else np.broadcast_to(self._u0 * self.valve_gain, shape))
        try:
            integ = np.array(np.broadcast_to(np.asarray(integ, dtype=float).reshape(-1, 4) if type(integ) is list
                                             else integ, shape), dtype=float, order="C")
        except ValueError:
            return None
        return PIKernel(controller=self, ref=ref, integ=integ, kp=kp, kpki=kpki, sep=float(self.separation),
                        band_abs=float(psi_to_kpa(self.separation_abs)), vg=float(self.valve_gain),
                        u_min=float(self.u_min), u_max=float(self.u_max), lo=self.u_min * self.valve_gain,
                        hi=self.u_max * self.valve_gain, sat=np.zeros(shape, dtype=np.uint8),
                        on=np.zeros(shape, dtype=np.uint8))

    def _set_point_terms(self, r):
        """What the vectorised :meth:`step` needs of ``r`` and the gains, kept while they stay the same.

        ``integral_band(r)``, ``integral_hold_range(r)``, ``r <= 0``, its negation and whether any
        zone vents, the limits ``u_min, u_max`` (V) and ``lo, hi`` (kPa of demand) and the gains ``Kp`` and
        ``Kp Ki dt`` as arrays of ``r``'s shape (NumPy takes a minimum against an array three times
        faster than against a scalar, and multiplies five times faster without broadcasting a (4,)
        row). A batch's set points change a few times per run; the values are the same bits.
        """
        key = (self.kp, self._kpki_dt, self.separation, self.separation_abs, self.u_min, self.u_max, self.valve_gain)
        c = getattr(self, "_r_terms", None)
        if (c is not None and c[0][0] is key[0] and c[0][1] is key[1] and c[0][2:] == key[2:] and c[1].shape == r.shape
                and np.array_equal(c[1], r)):
            return c[2]
        vent = r <= 0.0
        limits = (*(np.full(r.shape, v) for v in (self.u_min, self.u_max, self.u_min * self.valve_gain,
                                                     self.u_max * self.valve_gain)),
                  *(np.ascontiguousarray(np.broadcast_to(g, np.broadcast_shapes(g.shape, r.shape)))
                    for g in (self.kp, self._kpki_dt)))
        terms = (self.integral_band(r), *self.integral_hold_range(r), vent, ~vent, bool(vent.any()), limits)
        self._r_terms = (key, r.copy(), terms)
        return terms
