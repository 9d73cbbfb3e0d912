"""Radial metrology: the measurement grid, its noise, and within-wafer non-uniformity.

Grids
    :meth:`MetrologyGrid.equal_area` (the default): 49 radii from the centre to the edge
    exclusion, ``r_j = (R - e) sqrt(j / 48)``, so that every site stands for the same wafer
    area (the two end sites for half of it: the trapezoid rule in ``r^2``). Weighted means
    and standard deviations over it are area averages, and the edge, where the zones are
    narrow, gets the most sites (3 in the 6.6 mm edge zone). :meth:`MetrologyGrid.polar49`
    is the usual 49-site polar map (1 + 8 + 16 + 24 sites on the rings at 0, 1/3, 2/3 and
    1 of ``R - e``), which on an axisymmetric wafer sees only 4 radii: too few to tell 4 zones
    apart, but the number fabs quote.

WIWNU
    Within-wafer non-uniformity: ``100 std / mean`` (population standard deviation, site
    weights), in %, over the sites inside the edge exclusion (every site of these grids).

Noise
    Gaussian, independent per site and measurement (assumption: 1 nm, the repeatability
    of an optical or eddy-current thickness gauge on a ~1 um film).

Thickness and removal in nm, radii in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mimo_cmp import validation as val
from mimo_cmp.wafer.geometry import EDGE_EXCLUSION_MM, WAFER_RADIUS_MM

__all__ = ["MetrologyGrid", "wiwnu", "weighted_mean", "METROLOGY_NOISE_NM"]

#: Thickness noise per site and measurement, nm (assumption).
METROLOGY_NOISE_NM = 1.0


def _weights(name, weights, n):
    if weights is None:
        return np.full(n, 1.0 / n)
    w = val.array(name, weights, (n,), lo=0.0)
    if not w.sum() > 0:
        raise ValueError(f"{name} must not all be zero")
    return w / w.sum()


def weighted_mean(values, weights=None) -> np.ndarray:
    """Site-weighted mean over the last axis.

    Parameters
    ----------
    values : (..., N) array_like
    weights : (N,) array_like, optional
        Non-negative site weights (default equal).

    Returns
    -------
    ndarray of shape ``values.shape[:-1]``
    """
    v = np.asarray(values, dtype=float)
    w = _weights("weights", weights, v.shape[-1])
    return v @ w


def wiwnu(values, weights=None) -> np.ndarray:
    """Within-wafer non-uniformity ``100 std / mean``, %, over the last axis.

    Parameters
    ----------
    values : (..., N) array_like
        A thickness, removal or pressure profile at the sites (inside the edge exclusion).
    weights : (N,) array_like, optional
        Site weights (default equal).

    Returns
    -------
    ndarray of shape ``values.shape[:-1]``, %

    Raises
    ------
    ValueError
        If a mean is not positive (the figure is undefined).
    """
    v = np.asarray(values, dtype=float)
    w = _weights("weights", weights, v.shape[-1])
    mean = v @ w
    if np.any(~(mean > 0)):
        raise ValueError(f"WIWNU needs a positive mean, got {np.min(mean):g}")
    var = ((v - mean[..., None]) ** 2) @ w
    return 100.0 * np.sqrt(var) / mean


@dataclass(frozen=True, eq=False)
class MetrologyGrid:
    """Measurement sites of a radial thickness scan.

    Parameters
    ----------
    radii_mm : (N,) array_like, mm
        Radius of each site, inside ``[0, R - edge_exclusion]``.
    weights : (N,) array_like
        Area each site stands for (normalised to sum to 1).
    noise_nm : float, nm
        Standard deviation of the thickness noise per site and measurement.
    wafer_radius_mm, edge_exclusion_mm : float, mm
    name : str
    """

    radii_mm: np.ndarray
    weights: np.ndarray
    noise_nm: float = METROLOGY_NOISE_NM
    wafer_radius_mm: float = WAFER_RADIUS_MM
    edge_exclusion_mm: float = EDGE_EXCLUSION_MM
    name: str = "grid"

    def __post_init__(self):
        R = val.positive("wafer_radius_mm", self.wafer_radius_mm, unit="mm")
        ex = val.real("edge_exclusion_mm", self.edge_exclusion_mm, lo=0.0, hi=0.5 * R, hi_open=True, unit="mm")
        r = val.array("radii_mm", self.radii_mm, (None,), lo=0.0, hi=R - ex + 1e-9, unit="mm")
        if r.size < 2:
            raise ValueError(f"radii_mm must hold at least 2 sites, got {r.size}")
        object.__setattr__(self, "radii_mm", r)
        w = _weights("weights", self.weights, r.size)
        w.setflags(write=False)
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "noise_nm", val.nonnegative("noise_nm", self.noise_nm, unit="nm"))
        object.__setattr__(self, "wafer_radius_mm", R)
        object.__setattr__(self, "edge_exclusion_mm", ex)

    @classmethod
    def equal_area(cls, n=49, *, wafer_radius_mm=WAFER_RADIUS_MM, edge_exclusion_mm=EDGE_EXCLUSION_MM,
                   noise_nm=METROLOGY_NOISE_NM) -> "MetrologyGrid":
        """``n`` sites at equal-area spacing, ``r_j = (R - e) sqrt(j / (n - 1))`` (the default grid).

        Parameters
        ----------
        n : int
            Number of sites (49), at least 5.
        wafer_radius_mm, edge_exclusion_mm : float, mm
        noise_nm : float, nm

        Returns
        -------
        MetrologyGrid
        """
        n = val.integer("n", n, lo=5)
        R = val.positive("wafer_radius_mm", wafer_radius_mm, unit="mm")
        rm = R - val.nonnegative("edge_exclusion_mm", edge_exclusion_mm, unit="mm")
        j = np.arange(n)
        w = np.ones(n)
        w[[0, -1]] = 0.5
        return cls(rm * np.sqrt(j / (n - 1)), w, noise_nm=noise_nm, wafer_radius_mm=R,
                   edge_exclusion_mm=edge_exclusion_mm, name=f"equal-area {n}")

    @classmethod
    def polar49(cls, *, wafer_radius_mm=WAFER_RADIUS_MM, edge_exclusion_mm=EDGE_EXCLUSION_MM,
                noise_nm=METROLOGY_NOISE_NM) -> "MetrologyGrid":
        """The 49-site polar map: 1, 8, 16, 24 sites on rings at 0, 1/3, 2/3, 1 of ``R - e``."""
        R = val.positive("wafer_radius_mm", wafer_radius_mm, unit="mm")
        rm = R - val.nonnegative("edge_exclusion_mm", edge_exclusion_mm, unit="mm")
        radii = np.repeat(rm * np.array([0.0, 1 / 3, 2 / 3, 1.0]), [1, 8, 16, 24])
        return cls(radii, None, noise_nm=noise_nm, wafer_radius_mm=R, edge_exclusion_mm=edge_exclusion_mm,
                   name="polar 49")

    @property
    def n(self) -> int:
        """Number of sites."""
        return int(self.radii_mm.size)

    def check_profile(self, name, values, *, nonnegative=False) -> np.ndarray:
        """A profile on this grid: ``(N,)`` or ``(B, N)`` finite values (``ValueError`` names ``name``)."""
        v = val.array(name, values, unit="nm")
        if v.ndim not in (1, 2) or v.shape[-1] != self.n:
            raise ValueError(f"{name} must have {self.n} values (one per site of the {self.name} grid), "
                             f"got shape {v.shape}")
        if nonnegative and np.any(v < 0):
            raise ValueError(f"{name} must be >= 0 nm at every site (a thickness), got min {v.min():g} nm")
        return v

    def mean(self, values) -> np.ndarray:
        """Area-weighted mean over the sites (last axis)."""
        return weighted_mean(self.check_profile("values", values), self.weights)

    def wiwnu(self, values) -> np.ndarray:
        """:func:`wiwnu` over the sites with the grid's weights, %."""
        return wiwnu(self.check_profile("values", values), self.weights)

    def measure(self, thickness_nm, rng) -> np.ndarray:
        """A noisy measurement of a thickness profile.

        Parameters
        ----------
        thickness_nm : (N,) or (B, N) array_like, nm
        rng : numpy.random.Generator

        Returns
        -------
        ndarray, nm, same shape
        """
        t = self.check_profile("thickness_nm", thickness_nm)
        return t + self.noise_nm * rng.standard_normal(t.shape)

    def to_dict(self) -> dict:
        """Plain description for manifests."""
        return {"name": self.name, "radii_mm": self.radii_mm.tolist(), "weights": self.weights.tolist(),
                "noise_nm": self.noise_nm, "edge_exclusion_mm": self.edge_exclusion_mm}
