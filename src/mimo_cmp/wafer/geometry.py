"""Zone geometry of a 300 mm head: where each chamber presses on the wafer.

Four concentric zones behind one membrane: zone 1 is a disc at the centre, zones 2 and 3
are rings, zone 4 is the narrow edge ring that runs to the wafer edge. The boundary radii
are *fitted to the chamber volumes* of the head (:class:`~mimo_cmp.plants.params.HeadParams`,
default 70, 50, 40 and 15 cm^3): with one chamber depth for all chambers (the assumption;
the package has no drawing of the head), a chamber's volume is proportional to the wafer
area it covers, so

    A_i = V_i / h,    h = sum(V) / (pi R^2)

(the depth ``h`` that makes the four zones tile the wafer; 2.48 mm for the default head),
and the outer radius of zone ``i`` is ``R sqrt(sum_{j<=i} V_j / sum(V))``: 94.9, 124.2 and
143.4 mm for the default head, an edge ring 6.6 mm wide.

Lengths in mm, volumes in cm^3, areas in mm^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mimo_cmp import validation as val

__all__ = ["ZoneGeometry", "WAFER_RADIUS_MM", "EDGE_EXCLUSION_MM", "N_ZONES"]

#: Radius of a 300 mm wafer, mm.
WAFER_RADIUS_MM = 150.0
#: Edge exclusion of every uniformity figure, mm (the usual 3 mm for 300 mm wafers).
EDGE_EXCLUSION_MM = 3.0
#: Number of zones (chambers).
N_ZONES = 4
#: A fitted depth may make the zones cover the wafer to within this share of its area.
AREA_TOLERANCE = 0.02


@dataclass(frozen=True, eq=False)
class ZoneGeometry:
    """Radial layout of the four zones on the wafer.

    Parameters
    ----------
    boundaries_mm : (3,) array_like, mm
        Outer radius of zones 1, 2 and 3 (zone 4 runs from the third boundary to the
        wafer edge). Strictly increasing, inside ``(0, R - edge_exclusion)``: the edge
        zone must reach into the measured area, or no uniformity figure could see it.
    wafer_radius_mm : float, mm
        Wafer radius ``R`` (150 mm).
    edge_exclusion_mm : float, mm
        Band at the edge left out of every uniformity figure (3 mm), ``0 <= e < R / 2``.
    depth_mm : float or None, mm
        Chamber depth of the volume fit (:meth:`from_volumes`), for the record; ``None``
        when the boundaries were given directly.

    Raises
    ------
    ValueError
        If the zones do not fit the head (boundaries not increasing, outside the wafer or
        leaving the edge zone inside the edge exclusion).
    """

    boundaries_mm: np.ndarray
    wafer_radius_mm: float = WAFER_RADIUS_MM
    edge_exclusion_mm: float = EDGE_EXCLUSION_MM
    depth_mm: float | None = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen)
        R = val.positive("wafer_radius_mm", self.wafer_radius_mm, unit="mm")
        ex = val.real("edge_exclusion_mm", self.edge_exclusion_mm, lo=0.0, hi=0.5 * R, hi_open=True, unit="mm")
        b = val.array("boundaries_mm", self.boundaries_mm, (N_ZONES - 1,), unit="mm")
        if not (b[0] > 0 and np.all(np.diff(b) > 0)):
            raise ValueError(f"boundaries_mm must increase strictly from above 0 mm, got {b.tolist()}: "
                             "the zone geometry does not fit the head")
        if b[-1] >= R - ex:
            raise ValueError(
                f"boundaries_mm {b.tolist()} leave the edge zone (from {b[-1]:g} mm to the edge at {R:g} mm) "
                f"inside the {ex:g} mm edge exclusion (it must start below {R - ex:g} mm): the zone geometry "
                "does not fit the head")
        set_("wafer_radius_mm", R)
        set_("edge_exclusion_mm", ex)
        set_("boundaries_mm", b)
        if self.depth_mm is not None:
            set_("depth_mm", val.positive("depth_mm", self.depth_mm, unit="mm"))

    # --- construction -------------------------------------------------------------------------------------------
    @classmethod
    def from_volumes(cls, volumes_cm3=None, *, wafer_radius_mm=WAFER_RADIUS_MM, edge_exclusion_mm=EDGE_EXCLUSION_MM,
                     depth_mm=None) -> "ZoneGeometry":
        """Boundaries fitted to chamber volumes at one chamber depth (the module docstring).

        Parameters
        ----------
        volumes_cm3 : (4,) array_like, cm^3, optional
            Chamber volumes, centre to edge (default: the default head's, 70/50/40/15).
        wafer_radius_mm, edge_exclusion_mm : float, mm
        depth_mm : float, mm, optional
            Chamber depth. Default: the depth at which the four areas tile the wafer. If
            given, the areas ``V_i / depth`` must cover the wafer to within 2 % of its
            area, or the chambers do not fit the head (``ValueError``).

        Returns
        -------
        ZoneGeometry
        """
        if volumes_cm3 is None:
            from mimo_cmp.plants.params import HeadParams

            volumes_cm3 = HeadParams().volume
        v = val.array("volumes_cm3", volumes_cm3, (N_ZONES,), lo=0.0, lo_open=True, unit="cm^3")
        R = val.positive("wafer_radius_mm", wafer_radius_mm, unit="mm")
        wafer_area = np.pi * R**2
        fitted_depth = 1000.0 * float(v.sum()) / wafer_area  # mm (1 cm^3 = 1000 mm^3)
        if depth_mm is not None:
            depth = val.positive("depth_mm", depth_mm, unit="mm")
            covered = 1000.0 * float(v.sum()) / depth
            if abs(covered / wafer_area - 1.0) > AREA_TOLERANCE:
                raise ValueError(
                    f"chambers of {v.sum():g} cm^3 at depth_mm={depth:g} mm cover {covered:.0f} mm^2, but the "
                    f"wafer (radius {R:g} mm) has {wafer_area:.0f} mm^2: the zone geometry does not fit the head "
                    f"(the depth that fits is {fitted_depth:.4g} mm)")
        else:
            depth = fitted_depth
        frac = np.cumsum(v)[:-1] / v.sum()
        return cls(R * np.sqrt(frac), wafer_radius_mm=R, edge_exclusion_mm=edge_exclusion_mm, depth_mm=depth)

    @classmethod
    def default(cls) -> "ZoneGeometry":
        """The geometry fitted to the calibrated default head's chamber volumes."""
        from mimo_cmp.plants.params import Plant

        return cls.from_volumes(Plant.default().head.volume)

    # --- derived quantities -------------------------------------------------------------------------------------
    @property
    def edges_mm(self) -> np.ndarray:
        """``(5,)`` radii ``[0, b1, b2, b3, R]``, mm."""
        return np.concatenate([[0.0], self.boundaries_mm, [self.wafer_radius_mm]])

    @property
    def areas_mm2(self) -> np.ndarray:
        """``(4,)`` wafer area under each zone, mm^2."""
        return np.pi * np.diff(self.edges_mm**2)

    @property
    def widths_mm(self) -> np.ndarray:
        """``(4,)`` radial width of each zone, mm."""
        return np.diff(self.edges_mm)

    @property
    def measured_radius_mm(self) -> float:
        """Outer radius of the measured area, ``R - edge_exclusion``, mm."""
        return self.wafer_radius_mm - self.edge_exclusion_mm

    def zone_of(self, r_mm) -> np.ndarray:
        """Zone index (0-based, 0 = centre) of each radius.

        Parameters
        ----------
        r_mm : array_like, mm
            Radii in ``[0, R]``.

        Returns
        -------
        ndarray of int, same shape as ``r_mm``
        """
        r = val.array("r_mm", r_mm, lo=0.0, hi=self.wafer_radius_mm, unit="mm")
        return np.searchsorted(self.boundaries_mm, r, side="right")

    def to_dict(self) -> dict:
        """Plain description for manifests (mm)."""
        return {"boundaries_mm": self.boundaries_mm.tolist(), "wafer_radius_mm": self.wafer_radius_mm,
                "edge_exclusion_mm": self.edge_exclusion_mm, "depth_mm": self.depth_mm,
                "areas_mm2": self.areas_mm2.tolist()}
