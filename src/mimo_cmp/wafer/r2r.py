"""Run-to-run control between wafers: the drifting process and four controllers.

The process (the truth, :class:`WaferProcess`)
    Wafer ``k`` is polished with zone doses ``D_k`` (kPa s) and loses
    ``R_k(r) = (1 + eps_k) m_k(r) (A D_k)(r)``, with ``A`` the fresh pad's Preston rate map
    (:meth:`~mimo_cmp.wafer.removal.PrestonModel.rate_matrix`, nm/(kPa s)) and

    * pad wear (:class:`PadWear`): ``m_k(r) = (1 - a k (1 + c (rho^2 - 1/2))) g_k``, an
      irreversible loss of the Preston coefficient with the wafer count ``k``, faster at the
      edge (``c``), times a glazing factor ``g_k`` that decays towards ``g_inf`` with time
      constant ``tau`` wafers and is restored at every ex-situ conditioning (every ``N_c``
      wafers; recovery share ``rec``);
    * wafer-to-wafer rate noise ``eps_k`` (slurry, temperature);
    * incoming film variation (:class:`IncomingFilm`): mean thickness and two radial modes
      (a bowl ``rho^2 - 1/2`` with a mean deposition signature, an edge mode ``rho^8 - 1/5``);
    * metrology (:class:`~mimo_cmp.wafer.metrology.MetrologyGrid`): the incoming profile is
      measured before the polish (feed-forward), the post-polish profile after it; both with
      noise, and the post measurement reaches the controller ``delay`` wafers late (>= 1 in
      the studies: the measurement of wafer ``k`` is known when wafer ``k + delay + 1`` is
      planned).

    All random elements of a pad life are drawn at once (batched over wafers) from one seed
    (:meth:`WaferProcess.realise`).

The controllers (:class:`R2RController`)
    Each keeps a model of the next wafer's removal, ``y = M D + o`` (``M`` ``(N, 4)`` nm/(kPa s),
    ``o`` ``(N,)`` nm), and learns it from the measured removals and the doses it planned:

    * :class:`NoControl`: the process-of-record recipe, fixed (no feedback, no feed-forward);
    * :class:`FeedForward`: the nominal model with the measured incoming profile, no feedback
      (what feed-forward alone achieves; not a run-to-run controller);
    * :class:`EWMA` (Sachs, Hu and Ingolfsson 1995): ``M = A``, ``o`` an EWMA of the residual
      ``y - A D`` (the offset), per site;
    * :class:`DoubleEWMA` (predictor-corrector, Butler and Stefani 1994), in level-and-trend
      form: ``o`` is the level plus the trend times the wafers since the last measurement,
      so that it predicts across the metrology delay;
    * :class:`AgeBasedDoubleEWMA` (after Chen and Guo 2001): the offset as a line in the pad
      age ``o(age) = c0 + c1 age``, fitted by exponentially weighted least squares; the age
      is the number of wafers since the last conditioning (from the maintenance log), so the
      prediction falls back to ``c0`` when the pad is conditioned;
    * :class:`KalmanGains`: a Kalman filter on the per-zone removal gains ``theta`` (``M = A
      diag(theta)``), each a line in the pad age with random-walk coefficients; the
      rate noise enters as a common-mode term of the measurement covariance.

    With the plan ``D = p t`` and the zone pressures ``p`` from the profile QP
    (:func:`~mimo_cmp.wafer.profile.solve_qp`) on the model, :func:`run_pad_life` polishes a
    pad life.

The scalar closed forms of ``docs/wafer.md`` (stability with a gain mismatch, offset under
a linear drift) are :func:`ewma_spectral_radius` and :func:`ewma_drift_offset`;
:func:`simulate_scalar` runs the scalar loop they describe with the same controller classes.

Units: thickness and removal nm, pressures kPa, doses kPa s.
"""

from __future__ import annotations

import abc
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from mimo_cmp import validation as val
from mimo_cmp.wafer.geometry import N_ZONES
from mimo_cmp.wafer.metrology import MetrologyGrid
from mimo_cmp.wafer.profile import PressureLimits, ProfileProblem, removal_target, solve_qp, SMOOTHNESS
from mimo_cmp.wafer.removal import PrestonModel

__all__ = ["PadWear", "IncomingFilm", "WaferProcess", "ProcessRealisation", "R2RController", "NoControl",
           "FeedForward", "EWMA",
           "DoubleEWMA", "AgeBasedDoubleEWMA", "KalmanGains", "PadLifeResult", "run_pad_life", "ewma_spectral_radius",
           "ewma_drift_offset", "simulate_scalar", "default_controllers", "FINAL_NM"]

#: Thickness wanted after the polish, nm (assumption: bulk copper stopped 500 nm above the barrier).
FINAL_NM = 500.0


def _weight(name, value) -> float:
    """An EWMA weight: a number in (0, 1]."""
    return val.real(name, value, lo=0.0, hi=1.0, lo_open=True)


# --- the process ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PadWear:
    """How the Preston coefficient drifts over a pad life (all assumptions, ``docs/wafer.md``).

    Parameters
    ----------
    wear_per_wafer : float
        Irreversible loss of the Preston coefficient per wafer, ``a`` (4e-4: 12 % over 300 wafers).
    wear_edge : float
        Radial pattern of the wear, ``c``: the loss is ``a k (1 + c (rho^2 - 1/2))`` (0.5: the
        edge wears 1.5 times faster than the mean, the centre 0.75 times).
    glaze_floor : float
        Glazing factor of a fully glazed pad, ``g_inf`` in ``(0, 1]`` (0.9).
    glaze_wafers : float
        Glazing time constant, ``tau`` wafers (30).
    conditioning_every : int
        Ex-situ conditioning every ``N_c`` wafers (50), before wafers ``N_c, 2 N_c, ...``;
        0 for never.
    conditioning_recovery : float
        Share of the glazing loss a conditioning restores, ``rec`` in ``[0, 1]`` (1).
    rate_noise : float
        Standard deviation of the wafer-to-wafer rate noise ``eps`` (0.01).
    """

    wear_per_wafer: float = 4e-4
    wear_edge: float = 0.5
    glaze_floor: float = 0.9
    glaze_wafers: float = 30.0
    conditioning_every: int = 50
    conditioning_recovery: float = 1.0
    rate_noise: float = 0.01

    def __post_init__(self):
        s = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen)
        s("wear_per_wafer", val.nonnegative("wear_per_wafer", self.wear_per_wafer))
        s("wear_edge", val.real("wear_edge", self.wear_edge, lo=-2.0, hi=2.0))
        s("glaze_floor", val.real("glaze_floor", self.glaze_floor, lo=0.0, hi=1.0, lo_open=True))
        s("glaze_wafers", val.positive("glaze_wafers", self.glaze_wafers))
        s("conditioning_every", val.nonnegative_int("conditioning_every", self.conditioning_every))
        s("conditioning_recovery", val.real("conditioning_recovery", self.conditioning_recovery, lo=0.0, hi=1.0))
        s("rate_noise", val.real("rate_noise", self.rate_noise, lo=0.0, hi=0.2))

    def trajectory(self, n_wafers, rho) -> dict:
        """Deterministic part of the drift over ``n_wafers``.

        Parameters
        ----------
        n_wafers : int
        rho : (N,) array_like
            Site radii over the wafer radius.

        Returns
        -------
        dict
            ``multiplier`` (n, N): ``m_k(r)``; ``glaze`` (n,); ``age`` (n,) int: wafers since the
            last conditioning (0 for the first wafer after it, and for wafer 0 on a new pad);
            ``conditioned`` (n,) bool: a conditioning happened just before wafer ``k``.
        """
        n = val.positive_int("n_wafers", n_wafers)
        rho = np.asarray(rho, dtype=float)
        glaze = np.empty(n)
        age = np.empty(n, dtype=int)
        cond = np.zeros(n, dtype=bool)
        g, a = 1.0, 0
        decay = np.exp(-1.0 / self.glaze_wafers)
        for k in range(n):
            if k > 0 and self.conditioning_every and k % self.conditioning_every == 0:
                g += self.conditioning_recovery * (1.0 - g)
                a = 0
                cond[k] = True
            glaze[k] = g
            age[k] = a
            g = self.glaze_floor + (g - self.glaze_floor) * decay
            a += 1
        k = np.arange(n)[:, None]
        wear = 1.0 - self.wear_per_wafer * k * (1.0 + self.wear_edge * (rho[None, :] ** 2 - 0.5))
        if np.any(wear <= 0):
            raise ValueError(f"wear_per_wafer = {self.wear_per_wafer:g} wears the pad out within {n} wafers")
        return {"multiplier": wear * glaze[:, None], "glaze": glaze, "age": age, "conditioned": cond}


@dataclass(frozen=True)
class IncomingFilm:
    """Incoming film thickness and its wafer-to-wafer variation (assumptions, ``docs/wafer.md``).

    Parameters
    ----------
    mean_nm : float, nm
        Mean thickness (1000 nm of plated copper).
    wafer_std : float
        Relative standard deviation of a wafer's mean thickness (0.02).
    bowl_nm : float, nm
        Mean amplitude of the deposition signature on the bowl mode ``rho^2 - 1/2`` (15 nm:
        thicker at the edge, as plating leaves it).
    bowl_std_nm, edge_std_nm : float, nm
        Wafer-to-wafer standard deviations of the bowl and of the edge mode ``rho^8 - 1/5``
        (8 nm and 5 nm).
    """

    mean_nm: float = 1000.0
    wafer_std: float = 0.02
    bowl_nm: float = 15.0
    bowl_std_nm: float = 8.0
    edge_std_nm: float = 5.0

    def __post_init__(self):
        s = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen)
        s("mean_nm", val.positive("mean_nm", self.mean_nm, unit="nm"))
        s("wafer_std", val.real("wafer_std", self.wafer_std, lo=0.0, hi=0.2))
        s("bowl_nm", val.real("bowl_nm", self.bowl_nm, unit="nm"))
        s("bowl_std_nm", val.nonnegative("bowl_std_nm", self.bowl_std_nm, unit="nm"))
        s("edge_std_nm", val.nonnegative("edge_std_nm", self.edge_std_nm, unit="nm"))

    @staticmethod
    def modes(rho) -> np.ndarray:
        """``(2, N)``: the bowl ``rho^2 - 1/2`` and the edge mode ``rho^8 - 1/5`` (area means 0)."""
        rho = np.asarray(rho, dtype=float)
        return np.stack([rho**2 - 0.5, rho**8 - 0.2])

    def nominal(self, rho) -> np.ndarray:
        """The mean incoming profile, ``(N,)`` nm."""
        return self.mean_nm + self.bowl_nm * self.modes(rho)[0]

    def sample(self, n_wafers, rho, rng) -> np.ndarray:
        """``(n, N)`` incoming profiles, nm (``rng`` a numpy Generator)."""
        n = val.positive_int("n_wafers", n_wafers)
        z = rng.standard_normal((n, 3))
        mean = self.mean_nm * (1.0 + self.wafer_std * z[:, 0])
        amp = np.stack([self.bowl_nm + self.bowl_std_nm * z[:, 1], self.edge_std_nm * z[:, 2]], axis=1)
        prof = mean[:, None] + amp @ self.modes(rho)
        return np.maximum(prof, 0.0)


@dataclass(frozen=True, eq=False)
class ProcessRealisation:
    """One seeded pad life: every random element drawn, batched over the wafers.

    Attributes
    ----------
    rate_map : (N, 4) ndarray, nm/(kPa s)
        Fresh pad's rate map ``A`` at the metrology sites.
    incoming : (n, N) ndarray, nm
        True incoming profiles.
    incoming_measured : (n, N) ndarray, nm
        Their measurements (before the polish).
    multiplier : (n, N) ndarray
        Pad state ``m_k(r)``.
    rate_noise : (n,) ndarray
        ``eps_k``.
    post_noise : (n, N) ndarray, nm
        Noise of the post-polish measurements.
    age : (n,) int ndarray
        Wafers since the last conditioning.
    conditioned : (n,) bool ndarray
    final_nm : float, nm
    delay : int
        Metrology delay, wafers.
    seed : int
    """

    rate_map: np.ndarray
    incoming: np.ndarray
    incoming_measured: np.ndarray
    multiplier: np.ndarray
    rate_noise: np.ndarray
    post_noise: np.ndarray
    age: np.ndarray
    conditioned: np.ndarray
    final_nm: float
    delay: int
    seed: int

    @property
    def n_wafers(self) -> int:
        """Number of wafers."""
        return int(self.incoming.shape[0])

    def removal(self, k, dose_kpa_s) -> np.ndarray:
        """True removal of wafer ``k`` polished with zone doses ``dose`` (4,) kPa s, ``(N,)`` nm."""
        d = val.array("dose_kpa_s", dose_kpa_s, (N_ZONES,), unit="kPa s")
        return (1.0 + self.rate_noise[k]) * self.multiplier[k] * (self.rate_map @ d)

    def measured_removal(self, k, removal_nm) -> np.ndarray:
        """What metrology reports as the removal of wafer ``k``: pre minus post measurement, nm."""
        post = self.incoming[k] - removal_nm + self.post_noise[k]
        return self.incoming_measured[k] - post


@dataclass(frozen=True, eq=False)
class WaferProcess:
    """The run-to-run process: Preston model, metrology, pad wear, incoming film, delay.

    Parameters
    ----------
    model : PrestonModel
    grid : MetrologyGrid
    pad : PadWear
    film : IncomingFilm
    final_nm : float, nm
        Target thickness after the polish (uniform).
    delay : int
        Metrology delay, wafers (``>= 0``; the studies use 1).
    """

    model: PrestonModel = field(default_factory=PrestonModel)
    grid: MetrologyGrid = field(default_factory=MetrologyGrid.equal_area)
    pad: PadWear = field(default_factory=PadWear)
    film: IncomingFilm = field(default_factory=IncomingFilm)
    final_nm: float = FINAL_NM
    delay: int = 1

    def __post_init__(self):
        object.__setattr__(self, "final_nm", val.nonnegative("final_nm", self.final_nm, unit="nm"))
        object.__setattr__(self, "delay", val.nonnegative_int("delay", self.delay))

    @property
    def rho(self) -> np.ndarray:
        """Site radii over the wafer radius, ``(N,)``."""
        return self.grid.radii_mm / self.grid.wafer_radius_mm

    @property
    def rate_map(self) -> np.ndarray:
        """``A``: the fresh pad's rate map at the sites, ``(N, 4)`` nm/(kPa s)."""
        return self.model.rate_matrix(self.grid.radii_mm)

    def nominal_incoming(self) -> np.ndarray:
        """The mean incoming profile at the sites, ``(N,)`` nm."""
        return self.film.nominal(self.rho)

    def realise(self, n_wafers, seed) -> ProcessRealisation:
        """Draw a pad life of ``n_wafers`` from ``seed`` (all wafers at once).

        Parameters
        ----------
        n_wafers : int
        seed : int

        Returns
        -------
        ProcessRealisation
        """
        n = val.positive_int("n_wafers", n_wafers)
        seed = val.seed("seed", seed)
        rng = np.random.default_rng(seed)
        traj = self.pad.trajectory(n, self.rho)
        incoming = self.film.sample(n, self.rho, rng)
        pre = self.grid.measure(incoming, rng)
        eps = self.pad.rate_noise * rng.standard_normal(n)
        post_noise = self.grid.noise_nm * rng.standard_normal(incoming.shape)
        return ProcessRealisation(rate_map=self.rate_map, incoming=incoming, incoming_measured=pre,
                                  multiplier=traj["multiplier"], rate_noise=eps, post_noise=post_noise,
                                  age=traj["age"], conditioned=traj["conditioned"], final_nm=self.final_nm,
                                  delay=self.delay, seed=seed)

    def to_dict(self) -> dict:
        """Plain description for manifests."""
        from dataclasses import asdict

        return {"model": self.model.to_dict(), "grid": self.grid.to_dict(), "pad": asdict(self.pad),
                "film": asdict(self.film), "final_nm": self.final_nm, "delay": self.delay}


# --- the controllers --------------------------------------------------------------------------------------------

class R2RController(abc.ABC):
    """A run-to-run controller: a model of the next wafer's removal, learnt from measured wafers.

    Parameters
    ----------
    rate_map : (N, m) array_like, nm/(kPa s)
        The nominal map ``A`` from doses to removal (``m = 4`` zones; any ``m`` for the scalar
        analysis).

    Notes
    -----
    Life cycle: :meth:`reset`, then for every wafer :meth:`model` (its prediction for the
    wafer about to be polished) and, when a measurement arrives, :meth:`update` with the
    wafer it belongs to. ``wafer`` is the wafer's index on the pad, ``age`` its pad age (wafers
    since the last conditioning); controllers that do not use the maintenance log ignore
    ``age``.
    """

    name = "r2r"
    #: plans with the measured incoming profile (feed-forward)
    feedforward = True
    #: reads the pad age from the maintenance log
    uses_maintenance_log = False

    def __init__(self, rate_map):
        self.rate_map = val.array("rate_map", rate_map, (None, None), unit="nm/(kPa s)")
        self.reset()

    @property
    def n_sites(self) -> int:
        """``N``."""
        return int(self.rate_map.shape[0])

    def _residual(self, dose, removal):
        d = val.array("dose", dose, (self.rate_map.shape[1],), unit="kPa s")
        y = val.array("removal", removal, (self.n_sites,), unit="nm")
        return d, y, y - self.rate_map @ d

    @abc.abstractmethod
    def reset(self) -> None:
        """Back to the nominal model."""

    @abc.abstractmethod
    def model(self, wafer, age) -> tuple:
        """Prediction for wafer ``wafer`` at pad age ``age``: ``(M (N, m) nm/(kPa s), o (N,) nm)``."""

    @abc.abstractmethod
    def update(self, wafer, age, dose, removal) -> None:
        """Learn from the measured ``removal`` (N,) nm of wafer ``wafer`` polished with ``dose`` (m,) kPa s."""

    def hyperparameters(self) -> dict:
        """The constructor's settings, for manifests."""
        return {}


class NoControl(R2RController):
    """The process-of-record recipe: the nominal model, no feedback, no feed-forward."""

    name = "none"
    feedforward = False

    def reset(self):
        pass

    def model(self, wafer, age):
        return self.rate_map, np.zeros(self.n_sites)

    def update(self, wafer, age, dose, removal):
        self._residual(dose, removal)  # checked, then ignored


class FeedForward(R2RController):
    """Feed-forward only: the nominal model and the measured incoming profile, no feedback.

    Not a run-to-run controller: it separates what the incoming measurement alone achieves.
    """

    name = "feedforward"

    def reset(self):
        pass

    def model(self, wafer, age):
        return self.rate_map, np.zeros(self.n_sites)

    def update(self, wafer, age, dose, removal):
        self._residual(dose, removal)  # checked, then ignored


class EWMA(R2RController):
    """EWMA on the offset (Sachs, Hu and Ingolfsson 1995): ``o <- lam (y - A D) + (1 - lam) o``.

    Parameters
    ----------
    rate_map : (N, m) array_like, nm/(kPa s)
    lam : float
        Weight ``lambda`` in ``(0, 1]``.
    """

    name = "ewma"

    def __init__(self, rate_map, *, lam=0.3):
        self.lam = _weight("lam", lam)
        super().__init__(rate_map)

    def reset(self):
        self.offset = np.zeros(self.n_sites)

    def model(self, wafer, age):
        return self.rate_map, self.offset.copy()

    def update(self, wafer, age, dose, removal):
        _, _, r = self._residual(dose, removal)
        self.offset = self.lam * r + (1.0 - self.lam) * self.offset

    def hyperparameters(self):
        return {"lam": self.lam}


class DoubleEWMA(R2RController):
    """Double EWMA / predictor-corrector (Butler and Stefani 1994) in level-and-trend form.

    On the residual ``r_j = y_j - A D_j`` of wafer ``j``, ``h = j - j_last`` wafers after the
    last measured one::

        L <- w1 r_j + (1 - w1) (L + h S)
        S <- w2 (L_new - L_old) / h + (1 - w2) S

    and the prediction for wafer ``k`` is ``o = L + (k - j) S`` (across the metrology delay).
    Under a linear drift the level tracks the offset exactly and the trend its slope: zero
    steady offset, for any delay (``docs/wafer.md``).

    Parameters
    ----------
    rate_map : (N, m) array_like, nm/(kPa s)
    w1, w2 : float
        Level and trend weights in ``(0, 1]``.
    """

    name = "dewma"

    def __init__(self, rate_map, *, w1=0.4, w2=0.15):
        self.w1 = _weight("w1", w1)
        self.w2 = _weight("w2", w2)
        super().__init__(rate_map)

    def reset(self):
        self.level = np.zeros(self.n_sites)
        self.trend = np.zeros(self.n_sites)
        self.last = None

    def model(self, wafer, age):
        h = 0 if self.last is None else wafer - self.last
        return self.rate_map, self.level + h * self.trend

    def update(self, wafer, age, dose, removal):
        _, _, r = self._residual(dose, removal)
        h = 1 if self.last is None else wafer - self.last
        if h < 1:
            raise ValueError(f"measurements must arrive in wafer order: wafer {wafer} after wafer {self.last}")
        new = self.w1 * r + (1.0 - self.w1) * (self.level + h * self.trend)
        self.trend = self.w2 * (new - self.level) / h + (1.0 - self.w2) * self.trend
        self.level = new
        self.last = int(wafer)

    def hyperparameters(self):
        return {"w1": self.w1, "w2": self.w2}


class AgeBasedDoubleEWMA(R2RController):
    """Double EWMA on the pad-age axis (after Chen and Guo 2001).

    The offset is a line in the pad age, ``o(age) = c0 + c1 age / age_scale``, fitted to the
    residuals by exponentially weighted least squares (weight ``lam`` per measurement: Brown's
    double exponential smoothing with the age as its time axis). Right after a conditioning
    the age is 0 and the prediction is ``c0``, the offset of a freshly conditioned pad.

    Parameters
    ----------
    rate_map : (N, m) array_like, nm/(kPa s)
    lam : float
        Forgetting weight in ``(0, 1]`` (memory about ``1 / lam`` wafers).
    age_scale : float, wafers
        Scale of the age regressor (numerics only).
    """

    name = "dewma_age"
    uses_maintenance_log = True
    #: ridge of the least squares (keeps it defined before two distinct ages are seen)
    RIDGE = 1e-6

    def __init__(self, rate_map, *, lam=0.08, age_scale=50.0):
        self.lam = _weight("lam", lam)
        self.age_scale = val.positive("age_scale", age_scale)
        super().__init__(rate_map)

    def reset(self):
        self.info = np.zeros((2, 2))
        self.rhs = np.zeros((2, self.n_sites))
        self.coef = np.zeros((2, self.n_sites))

    def _phi(self, age):
        return np.array([1.0, val.nonnegative("age", age) / self.age_scale])

    def model(self, wafer, age):
        return self.rate_map, self._phi(age) @ self.coef

    def update(self, wafer, age, dose, removal):
        _, _, r = self._residual(dose, removal)
        phi = self._phi(age)
        self.info = (1.0 - self.lam) * self.info + np.outer(phi, phi)
        self.rhs = (1.0 - self.lam) * self.rhs + np.outer(phi, r)
        self.coef = np.linalg.solve(self.info + self.RIDGE * np.eye(2), self.rhs)

    def hyperparameters(self):
        return {"lam": self.lam, "age_scale": self.age_scale}


class KalmanGains(R2RController):
    """Kalman filter on the per-zone removal gains.

    State ``x = [theta0 (m), theta1 (m)]``: the zone gains of the nominal map are
    ``theta(age) = theta0 + theta1 age / age_scale`` (``M = A diag(theta)``), every coefficient
    a random walk (``q_level``, ``q_slope`` per wafer). The measured removal is
    ``y = A diag(D) theta(age) + v`` with ``cov(v) = r_site^2 I + rate_noise^2 y_hat y_hat^T``: site
    noise plus the wafer-to-wafer rate noise, which is common to every site. With
    ``use_age=False`` the age axis is the wafer count (a local linear trend).

    Parameters
    ----------
    rate_map : (N, m) array_like, nm/(kPa s)
    q_level, q_slope : float
        Random-walk standard deviations per wafer of ``theta0`` and ``theta1``.
    r_site_nm : float, nm
        Measurement noise per site of the removal (pre and post measurement: ``sqrt(2)`` times
        the thickness noise).
    rate_noise : float
        Relative common-mode noise of a wafer's removal.
    p0_level, p0_slope : float
        Initial standard deviations.
    age_scale : float, wafers
    use_age : bool
        Use the pad age from the maintenance log (default) or the wafer count.
    """

    name = "kalman"
    uses_maintenance_log = True

    def __init__(self, rate_map, *, q_level=2e-3, q_slope=5e-3, r_site_nm=1.5, rate_noise=0.01, p0_level=0.05,
                 p0_slope=0.05, age_scale=50.0, use_age=True):
        self.q_level = val.nonnegative("q_level", q_level)
        self.q_slope = val.nonnegative("q_slope", q_slope)
        self.r_site_nm = val.positive("r_site_nm", r_site_nm, unit="nm")
        self.rate_noise = val.nonnegative("rate_noise", rate_noise)
        self.p0_level = val.positive("p0_level", p0_level)
        self.p0_slope = val.nonnegative("p0_slope", p0_slope)
        self.age_scale = val.positive("age_scale", age_scale)
        self.use_age = val.boolean("use_age", use_age)
        if not self.use_age:
            self.uses_maintenance_log = False
        super().__init__(rate_map)

    def reset(self):
        m = self.rate_map.shape[1]
        self.x = np.concatenate([np.ones(m), np.zeros(m)])
        self.P = np.diag(np.concatenate([np.full(m, self.p0_level**2), np.full(m, self.p0_slope**2)]))
        self.last = None

    def _axis(self, wafer, age):
        return (val.nonnegative("age", age) if self.use_age else float(wafer)) / self.age_scale

    def gains(self, wafer, age) -> np.ndarray:
        """Predicted zone gains ``theta`` for a wafer, ``(m,)``."""
        m = self.rate_map.shape[1]
        return self.x[:m] + self._axis(wafer, age) * self.x[m:]

    def model(self, wafer, age):
        return self.rate_map * self.gains(wafer, age)[None, :], np.zeros(self.n_sites)

    def update(self, wafer, age, dose, removal):
        d, y, _ = self._residual(dose, removal)
        m = self.rate_map.shape[1]
        h = 1 if self.last is None else wafer - self.last
        if h < 1:
            raise ValueError(f"measurements must arrive in wafer order: wafer {wafer} after wafer {self.last}")
        q = np.concatenate([np.full(m, self.q_level**2), np.full(m, self.q_slope**2)])
        P = self.P + np.diag(q) * h
        ad = self.rate_map * d[None, :]
        H = np.hstack([ad, self._axis(wafer, age) * ad])
        y_hat = H @ self.x
        S = H @ P @ H.T + self.r_site_nm**2 * np.eye(self.n_sites) + self.rate_noise**2 * np.outer(y_hat, y_hat)
        K = np.linalg.solve(S, H @ P).T
        self.x = self.x + K @ (y - y_hat)
        IKH = np.eye(2 * m) - K @ H
        self.P = IKH @ P @ IKH.T + K @ (S - H @ P @ H.T) @ K.T  # Joseph form: stays symmetric positive
        self.last = int(wafer)

    def hyperparameters(self):
        return {"q_level": self.q_level, "q_slope": self.q_slope, "r_site_nm": self.r_site_nm,
                "rate_noise": self.rate_noise, "p0_level": self.p0_level, "p0_slope": self.p0_slope,
                "age_scale": self.age_scale, "use_age": self.use_age}


def default_controllers(rate_map, process: WaferProcess | None = None) -> dict:
    """The pad-life study's controllers, name -> R2RController (weights in ``docs/wafer.md``).

    The Kalman filter's noise model is taken from ``process`` (site noise, rate noise).
    """
    process = WaferProcess() if process is None else process
    return {
        "none": NoControl(rate_map),
        "feedforward": FeedForward(rate_map),
        "ewma": EWMA(rate_map, lam=0.3),
        "dewma": DoubleEWMA(rate_map, w1=0.4, w2=0.15),
        "dewma_age": AgeBasedDoubleEWMA(rate_map, lam=0.08),
        "kalman": KalmanGains(rate_map, r_site_nm=np.sqrt(2.0) * process.grid.noise_nm,
                              rate_noise=process.pad.rate_noise),
    }


# --- a pad life ---------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PadLifeResult:
    """Per-wafer record of one controller over one pad life.

    Attributes
    ----------
    name : str
    pressures_kpa : (n, 4) ndarray, kPa
        Recipe zone pressures.
    dose_kpa_s : (n, 4) ndarray, kPa s
    removal_nm : (n, N) ndarray, nm
        True removal.
    target_nm : (n, N) ndarray, nm
        True target removal ``incoming - final``.
    post_nm : (n, N) ndarray, nm
        True thickness after the polish.
    removal_error_pct : (n,) ndarray, %
        ``100 (mean removal - mean target) / mean target`` (area means inside the edge exclusion).
    wiwnu_pct : (n,) ndarray, %
        WIWNU of the post-polish thickness.
    flagged : (n,) bool ndarray
        The recipe's QP answer was the closest achievable (a limit active or the target out of
        reach), not the target.
    """

    name: str
    pressures_kpa: np.ndarray
    dose_kpa_s: np.ndarray
    removal_nm: np.ndarray
    target_nm: np.ndarray
    post_nm: np.ndarray
    removal_error_pct: np.ndarray
    wiwnu_pct: np.ndarray
    flagged: np.ndarray

    def summary(self, transient) -> dict:
        """Figures after the first ``transient`` wafers (%, wafers).

        Returns
        -------
        dict
            ``mean_error_pct`` (signed), ``mean_abs_error_pct``, ``rms_error_pct``,
            ``max_abs_error_pct``, ``mean_wiwnu_pct``, ``max_wiwnu_pct``, ``n_flagged``, ``n_wafers``.
        """
        t = val.nonnegative_int("transient", transient)
        e = self.removal_error_pct[t:]
        w = self.wiwnu_pct[t:]
        if e.size == 0:
            raise ValueError(f"transient = {t} leaves no wafer of {self.removal_error_pct.size}")
        return {"mean_error_pct": float(np.mean(e)), "mean_abs_error_pct": float(np.mean(np.abs(e))),
                "rms_error_pct": float(np.sqrt(np.mean(e**2))), "max_abs_error_pct": float(np.max(np.abs(e))),
                "mean_wiwnu_pct": float(np.mean(w)), "max_wiwnu_pct": float(np.max(w)),
                "n_flagged": int(np.sum(self.flagged[t:])), "n_wafers": int(e.size)}


def run_pad_life(process: WaferProcess, realisation: ProcessRealisation, controller: R2RController, *,
                 effective_time_s, limits=None, smoothness=SMOOTHNESS) -> PadLifeResult:
    """Polish a pad life with one run-to-run controller (ideal pressure loop: dose = ``p t``).

    For every wafer ``k``: the measurements of wafers ``<= k - 1 - delay`` have reached the
    controller; its model and (feed-forward) the measured incoming profile give the target
    and the profile QP gives the zone pressures; the wafer is polished (true removal), and its
    measured removal joins the queue.

    Parameters
    ----------
    process : WaferProcess
    realisation : ProcessRealisation
        From ``process.realise(n, seed)``.
    controller : R2RController
        Reset first.
    effective_time_s : float, s
        Dose per kPa of recipe pressure (:meth:`mimo_cmp.wafer.cascade.Recipe.dose_weights`).
    limits : PressureLimits, optional
    smoothness : float, nm^2/kPa^2

    Returns
    -------
    PadLifeResult
    """
    if not isinstance(controller, R2RController):
        raise TypeError(f"controller must be an R2RController, got {type(controller).__name__}")
    t_eff = val.positive("effective_time_s", effective_time_s, unit="s")
    limits = PressureLimits() if limits is None else limits
    real = realisation
    grid = process.grid
    n, N = real.incoming.shape
    controller.reset()
    pressures = np.empty((n, N_ZONES))
    flagged = np.zeros(n, dtype=bool)
    removal = np.empty((n, N))
    pending = deque()
    fixed = None
    for k in range(n):
        while pending and pending[0][0] <= k - 1 - real.delay:
            controller.update(*pending.popleft())
        if controller.feedforward or fixed is None:
            M, off = controller.model(k, real.age[k])
            inc = real.incoming_measured[k] if controller.feedforward else process.nominal_incoming()
            target, flags = removal_target(inc, real.final_nm, N)
            sol = solve_qp(ProfileProblem(M * t_eff, target, grid.weights, offset=off, limits=limits,
                                          smoothness=smoothness, flags=flags))
            if not controller.feedforward:
                fixed = sol
        else:
            sol = fixed
        pressures[k] = sol.pressures_kpa
        flagged[k] = not sol.reachable
        dose = sol.pressures_kpa * t_eff
        removal[k] = real.removal(k, dose)
        pending.append((k, int(real.age[k]), dose, real.measured_removal(k, removal[k])))
    target = real.incoming - real.final_nm
    post = real.incoming - removal
    err = 100.0 * (removal @ grid.weights - target @ grid.weights) / (target @ grid.weights)
    return PadLifeResult(name=controller.name, pressures_kpa=pressures, dose_kpa_s=pressures * t_eff,
                         removal_nm=removal, target_nm=target, post_nm=post, removal_error_pct=err,
                         wiwnu_pct=grid.wiwnu(post), flagged=flagged)


# --- the scalar loop of the closed forms ----------------------------------------------------------------------------

def ewma_spectral_radius(lam, xi, delay=0) -> float:
    """Spectral radius of the EWMA loop with gain mismatch ``xi`` and metrology delay ``d``.

    The offset estimate obeys ``a_(k+1) = (1 - lam) a_k - lam (xi - 1) a_(k-d) + const``
    (``docs/wafer.md``), with characteristic polynomial
    ``z^(d+1) - (1 - lam) z^d + lam (xi - 1)``; for ``d = 0`` the root is ``1 - lam xi``, so the
    loop is stable exactly when ``0 < lam xi < 2``.

    Parameters
    ----------
    lam : float
        EWMA weight in ``(0, 1]``.
    xi : float
        True gain over model gain.
    delay : int
        Metrology delay ``d``, wafers.

    Returns
    -------
    float
        Largest root modulus (``< 1``: stable).
    """
    lam = _weight("lam", lam)
    xi = val.real("xi", xi)
    d = val.nonnegative_int("delay", delay)
    coef = np.zeros(d + 2)
    coef[0] = 1.0
    coef[1] = -(1.0 - lam)
    coef[-1] += lam * (xi - 1.0)
    return float(np.max(np.abs(np.roots(coef))))


def ewma_drift_offset(lam, xi, drift, delay=0) -> float:
    """Steady output offset of the EWMA loop under a linear drift ``alpha_k = alpha_0 + drift k``.

    ``e_inf = drift (d + 1 / lam) / xi`` (``docs/wafer.md``; ``d`` the metrology delay), valid
    when the loop is stable (:func:`ewma_spectral_radius` ``< 1``).

    Parameters
    ----------
    lam : float
        In ``(0, 1]``.
    xi : float
        Gain mismatch (non-zero).
    drift : float
        Drift per run, output units.
    delay : int

    Returns
    -------
    float, output units
    """
    lam = _weight("lam", lam)
    xi = val.real("xi", xi)
    if xi == 0:
        raise ValueError("xi must be non-zero (the process must respond to the input)")
    d = val.nonnegative_int("delay", delay)
    return float(val.real("drift", drift)) * (d + 1.0 / lam) / xi


def simulate_scalar(controller: R2RController, alpha, beta, target, *, delay=0, noise=None, age=None) -> np.ndarray:
    """The scalar run-to-run loop ``y_k = alpha_k + beta u_k + noise_k``, with ``u_k = (T - o_k) / b``.

    The controller's model (``b`` its ``1 x 1`` rate map, ``o`` its offset or gain) gives the
    recipe by the unconstrained solve of ``M u + o = T``; measurements reach it ``delay`` runs
    late.

    Parameters
    ----------
    controller : R2RController
        Built on a ``(1, 1)`` rate map; reset first.
    alpha : (n,) array_like
        Disturbance (intercept) per run.
    beta : float
        True gain.
    target : float
        ``T``.
    delay : int
    noise : (n,) array_like, optional
        Output noise per run (default none).
    age : (n,) array_like, optional
        Pad age of each run (default: the run index).

    Returns
    -------
    (n,) ndarray
        Outputs ``y_k``.
    """
    alpha = val.array("alpha", alpha, (None,))
    beta = val.real("beta", beta)
    T = val.real("target", target)
    d = val.nonnegative_int("delay", delay)
    e = np.zeros(alpha.size) if noise is None else val.array("noise", noise, (alpha.size,))
    ages = np.arange(alpha.size) if age is None else val.array("age", age, (alpha.size,), lo=0.0)
    if controller.rate_map.shape != (1, 1):
        raise ValueError(f"the scalar loop needs a controller on a (1, 1) rate map, got {controller.rate_map.shape}")
    controller.reset()
    y = np.empty(alpha.size)
    pending = deque()
    for k in range(alpha.size):
        while pending and pending[0][0] <= k - 1 - d:
            controller.update(*pending.popleft())
        M, off = controller.model(k, ages[k])
        u = (T - off[0]) / M[0, 0]
        y[k] = alpha[k] + beta * u + e[k]
        pending.append((k, ages[k], np.array([u]), np.array([y[k]])))
    return y
