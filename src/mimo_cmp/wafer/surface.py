"""Pressure on the wafer surface from the four zone pressures.

The linear working form (``docs/wafer.md``)::

    p_s(r) = sum_i g_i(r) p_i + e(r) p_4

Influence functions ``g_i``
    The wafer (a plate of bending stiffness ``D``) lies on the pad (an elastic,
    Winkler foundation of modulus ``k``), and the membrane presses it with the zone
    pressures. A plate on a Winkler foundation passes a back pressure ``q`` to the
    foundation through the filter ``1 / (1 + (l xi)^4)`` (``xi`` the spatial frequency),
    ``l = (D / k)^(1/4)``; its line-load response is Hetenyi's
    ``K(x) = (beta / 2) exp(-beta |x|) (cos(beta x) + sin(beta |x|))``, ``beta = 1 / (sqrt(2) l)``.
    Each ``g_i`` is the zone's back-pressure footprint convolved with ``K`` (the strip
    approximation of the axisymmetric plate, good for radii much larger than ``l``), so a
    step between zones is smooth over a few ``l`` and rings slightly (3.4 % over- and
    undershoot, the plate's own). The footprints tile the wafer except for an unsupported
    gap of ``wall_gap_mm`` under the root of each of the three internal walls; with no
    gap ``sum_i g_i = 1`` exactly, at every radius.

Edge term ``e``
    The pad rebounds at the wafer edge and raises the pressure there (the "edge
    effect"); the retaining ring, pressing the pad just outside the wafer, relieves it.
    Surrogate: ``e(r) = edge_gain (1 - ring_relief ring_ratio) exp(-(R - r) / edge_decay_mm)``,
    with the ring pressure ``ring_ratio p_4`` (the ring is scheduled with the edge zone), so
    the map stays linear in the four zone pressures.

Parameters and their sources are in :class:`SurfaceModel` and ``docs/wafer.md``. Pressures
in kPa, radii in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mimo_cmp import validation as val
from mimo_cmp.wafer.geometry import N_ZONES, ZoneGeometry

__all__ = ["SurfaceModel", "plate_length_mm", "plate_step"]

#: Silicon's Young's modulus in the wafer plane, GPa (130-169 GPa for (100) silicon by direction,
#: Hopcroft, Nix and Kenny 2010; a middle value).
SILICON_E_GPA = 150.0
#: Silicon's Poisson ratio in the wafer plane (0.06-0.28 by direction, same source; a middle value).
SILICON_POISSON = 0.22
#: Thickness of a 300 mm wafer, um (SEMI M1: 775 +- 25 um).
WAFER_THICKNESS_UM = 775.0
#: Compressive modulus of the pad stack, MPa: a stiff top pad on a soft subpad, dominated by the
#: subpad (assumption: a few MPa, e.g. a polyurethane-impregnated felt).
PAD_MODULUS_MPA = 7.0
#: Thickness of the compressible pad layer, mm (assumption: a 50 mil subpad).
PAD_THICKNESS_MM = 1.27


def plate_length_mm(*, e_gpa=SILICON_E_GPA, poisson=SILICON_POISSON, thickness_um=WAFER_THICKNESS_UM,
                    pad_modulus_mpa=PAD_MODULUS_MPA, pad_thickness_mm=PAD_THICKNESS_MM) -> float:
    """Characteristic length ``l = (D / k)^(1/4)`` of the wafer on the pad, mm.

    Parameters
    ----------
    e_gpa : float, GPa
        Young's modulus of the wafer.
    poisson : float
        Poisson ratio of the wafer, in ``[0, 0.5)``.
    thickness_um : float, um
        Wafer thickness ``t``; ``D = E t^3 / (12 (1 - nu^2))``.
    pad_modulus_mpa : float, MPa
        Compressive modulus of the pad layer.
    pad_thickness_mm : float, mm
        Its thickness; the foundation modulus is ``k = E_pad / h_pad``.

    Returns
    -------
    float, mm
        5.77 mm with the defaults.
    """
    e = val.positive("e_gpa", e_gpa, unit="GPa") * 1e9
    nu = val.real("poisson", poisson, lo=0.0, hi=0.5, hi_open=True)
    t = val.positive("thickness_um", thickness_um, unit="um") * 1e-6
    k = val.positive("pad_modulus_mpa", pad_modulus_mpa, unit="MPa") * 1e6 / (
        val.positive("pad_thickness_mm", pad_thickness_mm, unit="mm") * 1e-3)
    d = e * t**3 / (12.0 * (1.0 - nu**2))
    return float((d / k) ** 0.25 * 1e3)


def plate_step(x_mm, length_mm) -> np.ndarray:
    """Pressure under a plate on a Winkler foundation loaded by a unit step at ``x = 0``.

    The integral of Hetenyi's line-load response:
    ``S(x) = 1 - exp(-b x) cos(b x) / 2`` for ``x >= 0`` and ``exp(b x) cos(b x) / 2`` for
    ``x < 0``, with ``b = 1 / (sqrt(2) l)``. ``S(-inf) = 0``, ``S(0) = 1/2``, ``S(+inf) = 1``.

    Parameters
    ----------
    x_mm : array_like, mm
        Distance from the step (``+-inf`` allowed).
    length_mm : float, mm
        Plate length ``l`` (:func:`plate_length_mm`).

    Returns
    -------
    ndarray, same shape as ``x_mm`` (dimensionless)
    """
    x = np.asarray(x_mm, dtype=float)
    b = 1.0 / (np.sqrt(2.0) * length_mm)
    with np.errstate(invalid="ignore", over="ignore"):
        bx = b * np.abs(x)
        half = 0.5 * np.exp(-bx) * np.cos(np.where(np.isfinite(bx), bx, 0.0))
    half = np.where(np.isfinite(x), half, 0.0)
    return np.where(x >= 0, 1.0 - half, half)


@dataclass(frozen=True, eq=False)
class SurfaceModel:
    """Linear map from the four zone pressures to the pressure on the wafer surface.

    Parameters
    ----------
    geometry : ZoneGeometry
        Zone layout (default: fitted to the default head's volumes).
    transition_mm : float, mm
        Plate length ``l`` of the wafer on the pad (default :func:`plate_length_mm`,
        5.77 mm, from silicon's modulus, the SEMI wafer thickness and an assumed pad
        modulus); sets how smoothly the pressure passes from one zone to the next.
    wall_gap_mm : float, mm
        Unsupported width under the root of each internal wall (assumption: 0.3 mm);
        makes the shallow dips at the zone transitions when all zones are equal. 0 for none.
    edge_gain : float
        Edge-effect pressure at ``r = R`` as a share of ``p_4`` with no retaining ring
        (assumption: 0.5, the order of the edge peaks in finite-element studies of CMP).
    edge_decay_mm : float, mm
        Decay length of the edge effect (assumption: 2 mm, of the order of the pad's
        thickness).
    ring_relief : float
        Share of the edge effect removed per unit of ``ring_ratio`` (assumption: 0.6).
    ring_ratio : float
        Retaining-ring pressure over the edge zone's pressure (assumption: 1, the ring
        scheduled with the edge zone). ``ring_relief * ring_ratio > 1`` makes the edge slow.

    Notes
    -----
    With ``wall_gap_mm = 0`` and ``edge_gain = 0`` equal zone pressures give a uniform
    surface pressure, exactly (a test).
    """

    geometry: ZoneGeometry = field(default_factory=ZoneGeometry.default)
    transition_mm: float = field(default_factory=plate_length_mm)
    wall_gap_mm: float = 0.3
    edge_gain: float = 0.5
    edge_decay_mm: float = 2.0
    ring_relief: float = 0.6
    ring_ratio: float = 1.0

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen)
        if not isinstance(self.geometry, ZoneGeometry):
            raise TypeError(f"geometry must be a ZoneGeometry, got {type(self.geometry).__name__}")
        set_("transition_mm", val.positive("transition_mm", self.transition_mm, unit="mm"))
        gap = val.nonnegative("wall_gap_mm", self.wall_gap_mm, unit="mm")
        narrowest = float(np.min(self.geometry.widths_mm))
        if gap >= 0.5 * narrowest:
            raise ValueError(f"wall_gap_mm = {gap:g} mm must stay below half the narrowest zone "
                             f"({narrowest:.3g} mm)")
        set_("wall_gap_mm", gap)
        set_("edge_gain", val.nonnegative("edge_gain", self.edge_gain))
        set_("edge_decay_mm", val.positive("edge_decay_mm", self.edge_decay_mm, unit="mm"))
        set_("ring_relief", val.nonnegative("ring_relief", self.ring_relief))
        set_("ring_ratio", val.nonnegative("ring_ratio", self.ring_ratio))

    def _radii(self, r_mm):
        return val.array("r_mm", r_mm, (None,), lo=0.0, hi=self.geometry.wafer_radius_mm, unit="mm")

    def influence(self, r_mm) -> np.ndarray:
        """Influence functions ``g_i(r)`` without the edge term.

        Parameters
        ----------
        r_mm : (N,) array_like, mm
            Radii in ``[0, R]``.

        Returns
        -------
        (N, 4) ndarray
            Column ``i``: surface pressure per kPa of zone ``i + 1`` alone.
        """
        r = self._radii(r_mm)
        b = self.geometry.boundaries_mm
        h = 0.5 * self.wall_gap_mm
        lo = np.concatenate([[-np.inf], b + h])
        hi = np.concatenate([b - h, [np.inf]])
        step = lambda edge: plate_step(r[:, None] - edge[None, :], self.transition_mm)  # noqa: E731
        return step(lo) - step(hi)

    def edge_shape(self, r_mm) -> np.ndarray:
        """Edge term per kPa of ``p_4``: ``e(r)``, ``(N,)`` (see the module docstring)."""
        r = self._radii(r_mm)
        amp = self.edge_gain * (1.0 - self.ring_relief * self.ring_ratio)
        return amp * np.exp(-(self.geometry.wafer_radius_mm - r) / self.edge_decay_mm)

    def matrix(self, r_mm) -> np.ndarray:
        """The full linear map at ``r``: ``p_s = matrix(r) @ p``, shape ``(N, 4)`` (kPa per kPa)."""
        g = self.influence(r_mm)
        g[:, N_ZONES - 1] += self.edge_shape(r_mm)
        return g

    def pressure(self, p_kpa, r_mm) -> np.ndarray:
        """Surface pressure at the radii ``r`` for zone pressures ``p``.

        Parameters
        ----------
        p_kpa : (4,) or (B, 4) array_like, kPa
        r_mm : (N,) array_like, mm

        Returns
        -------
        (N,) or (B, N) ndarray, kPa
        """
        p = val.array("p_kpa", p_kpa, unit="kPa")
        if p.shape[-1:] != (N_ZONES,) or p.ndim > 2:
            raise ValueError(f"p_kpa must have shape (4,) or (B, 4), got {p.shape}")
        return p @ self.matrix(r_mm).T

    def pressure_map(self, p_kpa, n=201):
        """The surface pressure on a square grid over the wafer (NaN outside it), for maps.

        Parameters
        ----------
        p_kpa : (4,) array_like, kPa
        n : int
            Grid points per side.

        Returns
        -------
        x_mm, y_mm : (n,) ndarray, mm
        p : (n, n) ndarray, kPa (``p[iy, ix]``)
        """
        n = val.integer("n", n, lo=3)
        R = self.geometry.wafer_radius_mm
        x = np.linspace(-R, R, n)
        rr = np.hypot(x[None, :], x[:, None])
        inside = rr <= R
        out = np.full(rr.shape, np.nan)
        out[inside] = self.pressure(np.asarray(p_kpa, dtype=float), rr[inside])
        return x, x.copy(), out

    def to_dict(self) -> dict:
        """Plain description for manifests (mm, dimensionless)."""
        return {"geometry": self.geometry.to_dict(), "transition_mm": self.transition_mm,
                "wall_gap_mm": self.wall_gap_mm, "edge_gain": self.edge_gain, "edge_decay_mm": self.edge_decay_mm,
                "ring_relief": self.ring_relief, "ring_ratio": self.ring_ratio}
