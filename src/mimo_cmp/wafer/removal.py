"""Removal: Preston's equation, the head/platen kinematics, the time integral over a recipe.

Preston (1927): the local removal rate is ``k_p p_s(r) v(r)``. A wafer point at radius
``r`` and angle ``theta`` on a head turning at ``w_h`` whose centre is ``e`` from the centre
of a platen turning at ``w_p`` moves over the pad at

    v(r, theta) = sqrt((w_p - w_h)^2 r^2 + w_p^2 e^2 + 2 w_p (w_p - w_h) r e cos(theta)),

which is ``w_p e`` everywhere when ``w_h = w_p``. The wafer turns many times per polish,
so the radial profile sees the average over ``theta``; with ``a = |w_p - w_h| r`` and
``b = w_p e`` it is ``(2 / pi) (a + b) E(4 a b / (a + b)^2)`` (``E`` the complete elliptic
integral of the second kind, parameter ``m``), exact.

The removal over a polish is the time integral of the rate. The Preston rate is linear in
the zone pressures, so the removal profile is the rate map times the *zone dose*
``D_i = int p_i(t) dt`` (kPa s) of the pressures the chambers actually held:
:func:`pressure_dose` integrates a :class:`~mimo_cmp.sim.SimResult`, so the pressure
loop's transients (ramp up, profile changes, ramp down) enter the removal.

Units: radii in mm, speeds in mm/s, angular speeds in rad/s, pressures in kPa, time in s,
removal in nm, ``k_p`` in nm / (kPa mm) (``1 nm/(kPa mm) = 1e-9 1/Pa``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import ellipe

from mimo_cmp import validation as val
from mimo_cmp.wafer.geometry import N_ZONES
from mimo_cmp.wafer.surface import SurfaceModel

__all__ = ["Kinematics", "PrestonModel", "relative_speed", "mean_relative_speed", "pressure_dose",
           "PRESTON_NM_PER_KPA_MM"]

_RPM = 2.0 * np.pi / 60.0  # rad/s per rpm (angular speeds are given in rad/s; rpm only in the comments)
#: Preston coefficient, nm / (kPa mm) = 1e-9 / Pa (assumption: 4.6e-13 / Pa, copper at low down force:
#: 500 nm/min at 1.5 psi and 1.75 m/s).
PRESTON_NM_PER_KPA_MM = 4.6e-4


def relative_speed(r_mm, theta_rad, *, head_rad_s, platen_rad_s, offset_mm) -> np.ndarray:
    """Speed of a wafer point over the pad, mm/s (the module docstring).

    Parameters
    ----------
    r_mm : array_like, mm
        Radius of the point on the wafer.
    theta_rad : array_like, rad
        Its angle from the line of the centres (broadcast with ``r_mm``).
    head_rad_s, platen_rad_s : float, rad/s
        Angular speeds of the head (wafer) and the platen, same sense of rotation.
    offset_mm : float, mm
        Distance ``e`` from the platen's centre to the head's.

    Returns
    -------
    ndarray, mm/s (broadcast shape)
    """
    r = np.asarray(r_mm, dtype=float)
    th = np.asarray(theta_rad, dtype=float)
    d = platen_rad_s - head_rad_s
    v2 = d**2 * r**2 + platen_rad_s**2 * offset_mm**2 + 2.0 * platen_rad_s * d * r * offset_mm * np.cos(th)
    return np.sqrt(np.maximum(v2, 0.0))


def mean_relative_speed(r_mm, *, head_rad_s, platen_rad_s, offset_mm) -> np.ndarray:
    """Speed over the pad averaged over one turn of the wafer, mm/s (closed form, exact).

    Parameters
    ----------
    r_mm : array_like, mm
    head_rad_s, platen_rad_s : float, rad/s
    offset_mm : float, mm

    Returns
    -------
    ndarray, mm/s, same shape as ``r_mm``
    """
    r = np.asarray(r_mm, dtype=float)
    a = np.abs(platen_rad_s - head_rad_s) * r
    b = np.abs(platen_rad_s) * offset_mm
    s = a + b
    with np.errstate(invalid="ignore", divide="ignore"):
        m = np.where(s > 0, 4.0 * a * b / np.where(s > 0, s, 1.0) ** 2, 0.0)
    return 2.0 / np.pi * s * ellipe(np.clip(m, 0.0, 1.0))


@dataclass(frozen=True)
class Kinematics:
    """Head and platen motion.

    Parameters
    ----------
    platen_rad_s : float, rad/s
        Platen speed (assumption: 93 rpm = 9.74 rad/s, a common 300 mm recipe).
    head_rad_s : float, rad/s
        Head speed (assumption: 87 rpm = 9.11 rad/s; slightly slower than the platen, as
        usual, so the two do not turn in lock-step).
    offset_mm : float, mm
        Distance between the platen's and the head's centres (assumption: 180 mm on a
        30 inch platen). Mean speed over the pad about 1.75 m/s.
    """

    platen_rad_s: float = 93.0 * _RPM
    head_rad_s: float = 87.0 * _RPM
    offset_mm: float = 180.0

    def __post_init__(self):
        object.__setattr__(self, "platen_rad_s", val.positive("platen_rad_s", self.platen_rad_s, unit="rad/s"))
        object.__setattr__(self, "head_rad_s", val.nonnegative("head_rad_s", self.head_rad_s, unit="rad/s"))
        object.__setattr__(self, "offset_mm", val.positive("offset_mm", self.offset_mm, unit="mm"))

    def speed(self, r_mm, theta_rad) -> np.ndarray:
        """:func:`relative_speed` with these speeds, mm/s."""
        return relative_speed(r_mm, theta_rad, head_rad_s=self.head_rad_s, platen_rad_s=self.platen_rad_s,
                              offset_mm=self.offset_mm)

    def mean_speed(self, r_mm) -> np.ndarray:
        """:func:`mean_relative_speed` with these speeds, mm/s."""
        return mean_relative_speed(r_mm, head_rad_s=self.head_rad_s, platen_rad_s=self.platen_rad_s,
                                   offset_mm=self.offset_mm)

    def to_dict(self) -> dict:
        """Plain description (rad/s, mm)."""
        return {"platen_rad_s": self.platen_rad_s, "head_rad_s": self.head_rad_s, "offset_mm": self.offset_mm}


@dataclass(frozen=True, eq=False)
class PrestonModel:
    """Removal from zone doses: Preston's equation with the rotation-averaged speed.

    Parameters
    ----------
    surface : SurfaceModel
        Zone pressures to surface pressure.
    kinematics : Kinematics
    preston : float, nm / (kPa mm)
        Preston coefficient of a fresh, conditioned pad (default
        :data:`PRESTON_NM_PER_KPA_MM`, an assumption).
    """

    surface: SurfaceModel = field(default_factory=SurfaceModel)
    kinematics: Kinematics = field(default_factory=Kinematics)
    preston: float = PRESTON_NM_PER_KPA_MM

    def __post_init__(self):
        if not isinstance(self.surface, SurfaceModel):
            raise TypeError(f"surface must be a SurfaceModel, got {type(self.surface).__name__}")
        if not isinstance(self.kinematics, Kinematics):
            raise TypeError(f"kinematics must be a Kinematics, got {type(self.kinematics).__name__}")
        object.__setattr__(self, "preston", val.positive("preston", self.preston, unit="nm/(kPa mm)"))

    def rate_matrix(self, r_mm) -> np.ndarray:
        """Removal rate per kPa of each zone at the radii ``r``.

        Parameters
        ----------
        r_mm : (N,) array_like, mm

        Returns
        -------
        (N, 4) ndarray, nm / (kPa s)
            ``rate = rate_matrix(r) @ p``; the removal of a polish is ``rate_matrix(r) @ D``
            with ``D`` the zone dose in kPa s.
        """
        m = self.surface.matrix(r_mm)
        v = self.kinematics.mean_speed(np.asarray(r_mm, dtype=float))
        return self.preston * v[:, None] * m

    def removal(self, dose_kpa_s, r_mm) -> np.ndarray:
        """Removal profile of zone doses.

        Parameters
        ----------
        dose_kpa_s : (4,) or (B, 4) array_like, kPa s
            ``int p_i dt`` over the polish (:func:`pressure_dose`).
        r_mm : (N,) array_like, mm

        Returns
        -------
        (N,) or (B, N) ndarray, nm
        """
        d = val.array("dose_kpa_s", dose_kpa_s, unit="kPa s")
        if d.shape[-1:] != (N_ZONES,) or d.ndim > 2:
            raise ValueError(f"dose_kpa_s must have shape (4,) or (B, 4), got {d.shape}")
        return d @ self.rate_matrix(r_mm).T

    def to_dict(self) -> dict:
        """Plain description for manifests."""
        return {"surface": self.surface.to_dict(), "kinematics": self.kinematics.to_dict(),
                "preston_nm_per_kpa_mm": self.preston}


def pressure_dose(res, *, signal="true", t0=None, t1=None) -> np.ndarray:
    """Zone dose ``int p_i dt`` of a simulated run, kPa s.

    The simulator holds each command over a sample and records the pressures at the
    sample instants ``t_k = k dt``; the dose is the rectangle sum ``dt sum_k p_k`` over
    ``[t0, t1)`` (the samples held over the interval they start).

    Parameters
    ----------
    res : SimResult
        One run (arrays ``(n, 4)``) or a batch (``(n, B, 4)``).
    signal : {"true", "measured"}
        The true chamber pressures (what presses the wafer; default) or the sensor readings.
    t0, t1 : float, s, optional
        Interval (default: the whole run).

    Returns
    -------
    (4,) or (B, 4) ndarray, kPa s
    """
    val.choice("signal", signal, ("true", "measured"))
    p = res.p if signal == "true" else res.y
    t = np.asarray(res.t, dtype=float)
    dt = res.dt
    lo = -np.inf if t0 is None else val.real("t0", t0, unit="s")
    hi = np.inf if t1 is None else val.real("t1", t1, unit="s")
    if not lo < hi:
        raise ValueError(f"t0 = {t0} s must be before t1 = {t1} s")
    sel = (t >= lo - 1e-9 * dt) & (t < hi - 1e-9 * dt)
    return dt * np.sum(p[sel], axis=0)
