"""Settings of the safety supervisor, and the thresholds they give on a given head.

Every threshold of :mod:`mimo_cmp.safety` is derived here, once, from three things:

* the **sensor** of the observer's head (``Plant.sensor``): noise standard deviation
  ``sigma`` (kPa), A/D step ``q = (p_max - p_min) / (2**bits - 1)`` (kPa) and range;
* the **head's physics** (``Plant.head``): how fast a chamber can possibly change (fill and
  vent capacity over its volume), the valve gain;
* a few dimensionless **margins** (:class:`SupervisorSettings`): how many noise standard
  deviations, which false-alarm probability, how much relative error the design model is
  allowed.

So a noisier sensor or a coarser A/D converter moves every threshold with it; nothing is
tuned to the numbers of one head. ``docs/safety.md`` lists the formulas and the values they
give on the default head.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from mimo_cmp import validation
from mimo_cmp.units import psi_to_kpa

__all__ = ["SupervisorSettings", "Thresholds", "adc_step", "frozen_window"]


@dataclass(frozen=True)
class SupervisorSettings:
    """Margins of the supervisor's tests and reactions (dimensionless unless a unit is given).

    Parameters
    ----------
    n_sigma : float
        Noise standard deviations in every noise part of a threshold (8: a Gaussian tail of
        about 1e-15 per sample, so that 1e6 zone-samples of a Monte Carlo see no noise alarm).
    p_false_frozen : float
        False-alarm probability per zone and sample of the frozen-sensor test, from which its
        window is chosen (:func:`frozen_window`).
    frozen_max_window_s : float, s
        Longest window of the frozen test (a sensor whose noise is so small that a longer window
        would be needed has the test disarmed: a steady noiseless reading looks frozen).
    noise_factor : float
        Noise test: alarm when the noise level of a reading exceeds this many times the nominal
        (4: a sensor twice as noisy as its data sheet still never alarms).
    noise_window_s : float, s
        Window of the noise test (a median over it).
    window_s : float, s
        Time constant of the exponential window of the fast residual and valve tests.
    model_error : float
        Relative error the design model is allowed on a predicted change: every residual
        threshold grows by ``model_error`` times how much the model moved over its window
        (the chamber's own predicted change plus its neighbours' through the walls:
        :mod:`mimo_cmp.safety.detection`).
    static_error_v : float, V
        Static valve error tolerated between the model and the head (hysteresis, offset); times
        the valve gain it is the static part of the residual thresholds.
    unmodelled_rate : float
        Rate test: the unmodelled change a chamber may show in one sample, as a fraction of
        its full-authority rate (fill or vent capacity times ``p_atm`` over its volume).
    valve_response : float
        A chamber that moved by less than this fraction of the change the model predicts from the
        commands did not respond (the valve test).
    common_mode_zones : int
        Residual or valve alarms of the same sign in this many zones within ``window_s`` are one
        common cause (the supply, the pad), not as many sensor faults.
    clear_s : float, s
        A fault clears after its tests have been quiet, and the reading has agreed with the
        estimate, for this long.
    injection : float
        Observer output injection per sample on the chamber pressure (0..1; default 0: the model
        runs open loop on the commands and only its output offset learns, so a predicted change is
        the commands' doing alone and a static model error never looks like a change).
    offset_tau_s : float, s
        Time constant of the observer's output offset (static model error).
    trust_kpa : float, kPa
        An estimate that replaces a reading is trusted while its uncertainty bound stays below
        this; beyond it the zone's loop is held.
    gain_error : float
        Relative valve-gain uncertainty of the design model, for the estimate's uncertainty bound.
    estimate_drift_kpa_s : float, kPa/s
        Slow drift of an open-loop estimate (creep, temperature), for its uncertainty bound.
    absorb_psi : float, psi
        A discrepancy found by the residual alone that has stopped growing while below this is
        attributed to the plant and absorbed (:mod:`mimo_cmp.safety.detection`).
    absorb_s : float, s
        How long it must have stopped growing.
    keep_small_slow : bool
        Opt-in (default ``False``: a reading at fault is replaced from its first detection). With
        ``True`` a reading at fault by the residual alone (no jump, freeze, dropout or noise)
        stays in the loop while its discrepancy is below ``absorb_psi``: it is flagged and the
        interlock is armed, and it is replaced by the estimate only once the discrepancy passes
        what the plant may explain (and from then on until the fault clears). A leak, which a
        single sensor cannot tell from a drift until the discrepancy stops growing, then keeps its
        loop (event IAE on ``dist_leak_c1`` as the bare loop's instead of 5.7-30x); but a drift is
        followed until it is ``absorb_psi`` off, and the switch to the estimate then jumps by that
        much: the real-time NMPC's estimator does not recover from it (chamber 3 ends 0.48 psi low,
        held at the interlock's bound, on ``fault_sensor_drift_c3``; docs/safety.md).
    hold_off_s : float, s
        The interlock stays armed this long after the last detection has cleared (1 s: a loop
        that acted through a fault carries its wind-up into the recovery; after the 0.5 s supply
        loss the linear MPC's overshoot peaks 0.6 s after the fault has cleared, and passed its
        wall allowance by 0.1 psi with 0.5 s).
    margin_dp_psi, margin_p_psi : float, psi
        The interlock keeps the estimated wall differentials this far inside their allowance
        and the chamber pressures this far below ``p_max``.
    headroom : float
        The interlock lets a command's target pass a bound by ``headroom`` times the distance
        the chamber still has to it (so a zone far from its bound is not slowed down, and one
        that approaches it is led onto it).
    """

    n_sigma: float = 8.0
    p_false_frozen: float = 1e-8
    frozen_max_window_s: float = 0.1
    noise_factor: float = 4.0
    noise_window_s: float = 0.12
    window_s: float = 0.15
    model_error: float = 0.4
    static_error_v: float = 0.02
    unmodelled_rate: float = 1.0
    valve_response: float = 0.5
    common_mode_zones: int = 3
    clear_s: float = 0.1
    injection: float = 0.0
    offset_tau_s: float = 0.5
    trust_kpa: float = 0.69
    gain_error: float = 0.15
    estimate_drift_kpa_s: float = 0.1
    absorb_psi: float = 0.15
    absorb_s: float = 0.5
    keep_small_slow: bool = False
    hold_off_s: float = 1.0
    margin_dp_psi: float = 0.02
    margin_p_psi: float = 0.05
    headroom: float = 1.0

    def __post_init__(self):
        pos = ("n_sigma", "frozen_max_window_s", "noise_factor", "noise_window_s", "window_s", "clear_s",
               "offset_tau_s", "trust_kpa", "absorb_s")
        nonneg = ("model_error", "static_error_v", "unmodelled_rate", "gain_error", "estimate_drift_kpa_s",
                  "hold_off_s", "margin_dp_psi", "margin_p_psi", "headroom", "absorb_psi")
        for name in pos:
            object.__setattr__(self, name, validation.positive(name, getattr(self, name)))
        for name in nonneg:
            object.__setattr__(self, name, validation.nonnegative(name, getattr(self, name)))
        object.__setattr__(self, "p_false_frozen", validation.real("p_false_frozen", self.p_false_frozen, lo=0.0,
                                                                   hi=1.0, lo_open=True, hi_open=True))
        object.__setattr__(self, "injection", validation.real("injection", self.injection, lo=0.0, hi=1.0))
        object.__setattr__(self, "keep_small_slow", validation.boolean("keep_small_slow", self.keep_small_slow))
        object.__setattr__(self, "valve_response", validation.real("valve_response", self.valve_response, lo=0.0,
                                                                   hi=1.0, lo_open=True, hi_open=True))
        if self.noise_factor <= 1.0:
            raise ValueError(f"noise_factor must be > 1 (multiples of the nominal noise), got {self.noise_factor}")
        if self.model_error >= 1.0:
            raise ValueError(f"model_error must be < 1 (a relative error of 1 hides every fault), got "
                             f"{self.model_error}")
        object.__setattr__(self, "common_mode_zones",
                           validation.integer("common_mode_zones", self.common_mode_zones, lo=2, hi=4))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def field_names(cls) -> tuple:
        return tuple(f.name for f in fields(cls))


def adc_step(sensor) -> float:
    """A/D step of a sensor, kPa (0 when it does not quantise)."""
    if sensor.adc_bits == 0:
        return 0.0
    return (sensor.p_max - sensor.p_min) / (2 ** sensor.adc_bits - 1)


def _p_all_equal(m, sigma, q):
    """Probability that ``m`` independent readings ``round((p + n) / q)`` of a steady pressure are equal.

    Worst case over the position of ``p`` within an A/D step (``p`` on a code centre).
    """
    if q <= 0.0:
        return 0.0 if sigma > 0 else 1.0
    if sigma <= 0.0:
        return 1.0
    from scipy.special import ndtr

    kmax = int(math.ceil(10.0 * sigma / q)) + 1
    k = np.arange(-kmax, kmax + 1)
    pk = ndtr((k + 0.5) * q / sigma) - ndtr((k - 0.5) * q / sigma)
    return float(np.sum(pk ** m))


def frozen_window(sigma, q, p_false, max_samples):
    """Samples of the frozen test: the smallest ``m >= 3`` whose false-alarm probability is below ``p_false``.

    Parameters
    ----------
    sigma : float, kPa
        Sensor noise standard deviation.
    q : float, kPa
        A/D step (0: no quantisation).
    p_false : float
        Largest false-alarm probability per zone and sample.
    max_samples : int
        Longest window allowed.

    Returns
    -------
    m : int or None
        ``None``: disarmed (the noise is too small for a healthy reading to change within
        ``max_samples``, so a steady healthy reading cannot be told from a frozen one).
    p : float
        Its false-alarm probability (:func:`_p_all_equal`, readings of a steady pressure).
    """
    for m in range(3, int(max_samples) + 1):
        p = _p_all_equal(m, sigma, q)
        if p <= p_false:
            return m, p
    return None, _p_all_equal(int(max_samples), sigma, q)


@dataclass(frozen=True, eq=False)
class Thresholds:
    """The supervisor's thresholds on one head (kPa, samples), derived by :meth:`from_plant`.

    Attributes
    ----------
    sigma, q : float, kPa
        Nominal sensor noise and A/D step.
    rail_lo, rail_hi : float, kPa
        A reading at or beyond these is at a rail of the sensor's range (dropout).
    range_lo : float, kPa
        Lowest plausible gauge pressure: a chamber cannot be pulled further below the
        atmosphere than its neighbour's wall can expand it (``p_atm wall_max / V``), plus noise.
    rate : (4,) ndarray, kPa
        Largest one-sample surprise (measured minus predicted change) a healthy reading shows:
        ``n_sigma sqrt(2) sigma + 2 q + unmodelled_rate * p_atm max(fill_max, vent_max) / V * dt``
        (the noise of two readings, plus an unmodelled change as fast as the valve at full authority).
    frozen_n : int or None
        Readings that must be unchanged (within ``q / 2``) for the frozen test (``None``: disarmed).
    frozen_p : float
        Its false-alarm probability per zone-sample (steady pressure, worst case).
    noise : float, kPa
        Noise test: median ``|second difference of the innovation|`` over the window above this
        (``noise_factor`` x its nominal value ``0.6745 sqrt(6) sigma_eff``).
    residual : float, kPa
        Static part of the thresholds on changes (the short residual, the valve test):
        ``n_sigma sqrt(2) sigma + 2 q + K static_error_v`` (a change is the difference of two noisy
        readings).
    innovation : float, kPa
        Static part of the thresholds on one reading against the estimate (the agreement that
        clears a fault, the clip of the offset's learning): ``n_sigma sigma + q + K static_error_v``.
    slow : float, kPa
        Static part of the slow residual (drifts): ``n_sigma sqrt(2) sigma + 2 q``, the noise of a
        reading against an estimate whose offset was learnt from earlier readings. It carries no
        static valve error: the observer starts at the readings and its offset learns the static
        model error (``offset_tau_s``); what a move does to the model's error is the test's
        ``model_error`` part. (With the static part the drift of ``fault_sensor_drift_c3`` was
        found 0.22-0.24 s after it started by the slowest finders; without it 0.05-0.17 s over every
        supervised controller, while the largest slow-test ratio over the 200-plant Monte Carlo x 3
        noise seeds went from 0.68 to 0.75 of its threshold: docs/safety.md.)
    absorb : float, kPa
        Largest discrepancy attributed to the plant (``absorb_psi``).
    zero_error : float, kPa
        The sensor's zero error at the start of a run (its accuracy class, ``offset_max``).
    span_error : float
        Its relative span error (``span_max``): a reading may differ from the pressure by
        ``zero_error + span_error |p|`` before any noise.
    window, noise_window, clear_n, hold_off_n, slow_n, absorb_n : int
        Samples.
    valve_gain : (4,) ndarray, kPa/V
        The observer head's valve gains.
    """

    sigma: float
    q: float
    rail_lo: float
    rail_hi: float
    range_lo: float
    rate: np.ndarray
    frozen_n: int | None
    frozen_p: float
    noise: float
    residual: float
    innovation: float
    slow: float
    window: int
    noise_window: int
    clear_n: int
    hold_off_n: int
    slow_n: int
    absorb: float
    absorb_n: int
    valve_gain: np.ndarray
    zero_error: float = 0.0
    span_error: float = 0.0

    @classmethod
    def from_plant(cls, plant, dt, settings: SupervisorSettings) -> "Thresholds":
        """Thresholds of the supervisor on ``plant`` (the observer's head) at sample time ``dt`` s."""
        s, head = plant.sensor, plant.head
        sigma, q = float(s.noise_std), adc_step(s)
        n = settings.n_sigma
        noise_inc = n * math.sqrt(2.0) * sigma + 2.0 * q  # a one-sample (or telescoped) change of pure noise
        vol = np.asarray(head.volume, dtype=float)
        authority = head.p_atm * np.maximum(head.fill_max, head.vent_max) / vol  # kPa/s, fastest a valve moves it
        rate = noise_inc + settings.unmodelled_rate * authority * dt
        wall_pull = head.p_atm * float(np.max(np.asarray(head.wall_max) / np.minimum(vol[:-1], vol[1:])))
        sigma_eff = math.sqrt(sigma ** 2 + q ** 2 / 12.0)
        noise = settings.noise_factor * 0.6745 * math.sqrt(6.0) * max(sigma_eff, q, 1e-9)
        gain = np.asarray(head.valve_gain, dtype=float)
        static = float(np.max(gain)) * settings.static_error_v
        residual = noise_inc + static
        innovation = n * sigma + q + static
        samples = lambda t: max(1, int(round(t / dt)))  # noqa: E731
        m, p = frozen_window(sigma, q, settings.p_false_frozen, samples(settings.frozen_max_window_s) + 1)
        return cls(sigma=sigma, q=q, rail_lo=s.p_min + 0.5 * q, rail_hi=s.p_max - 0.5 * q,
                   range_lo=-(wall_pull + noise_inc), rate=rate, frozen_n=m, frozen_p=p, noise=noise,
                   residual=residual, innovation=innovation, slow=noise_inc, window=max(2, samples(settings.window_s)),
                   noise_window=max(3, samples(settings.noise_window_s)), clear_n=samples(settings.clear_s),
                   hold_off_n=samples(settings.hold_off_s) if settings.hold_off_s > 0 else 0,
                   slow_n=samples(settings.offset_tau_s), absorb=float(psi_to_kpa(settings.absorb_psi)),
                   absorb_n=samples(settings.absorb_s), valve_gain=gain,
                   zero_error=float(getattr(s, "offset_max", 0.0)), span_error=float(getattr(s, "span_max", 0.0)))

    def to_dict(self) -> dict:
        """Plain values for manifests and docs (kPa, samples)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out
