"""The safety supervisor: wraps any controller behind the same contract.

Each sample, for every run of a batch at once:

1. the **observer** (:class:`~mimo_cmp.safety.observer.HeadObserver`, the design head's
   equations driven by the commands the supervisor applied, started from the first readings:
   :meth:`Supervisor._start_readings`) predicts the readings;
2. the **detector** (:class:`~mimo_cmp.safety.detection.FaultDetector`) validates every reading
   (dropout, range, rate, frozen, noise, model residual) and every valve (does its chamber
   follow the commands?), and keeps each zone's fault state;
3. the **reactions**, per zone, in this order:

   * a reading at fault whose estimate is trusted is **replaced** by the observer's estimate
     (``act_replace``): the wrapped controller never sees it, and the observer stops learning
     from it (a noisy reading is still used, weighted by ``(sigma / sigma_now)^2``). Opt-in
     (``keep_small_slow``): a reading at fault by the slow residual alone stays in the loop while
     its discrepancy is within ``absorb_psi`` (a leak and a drift that has just begun look the
     same to one sensor, and replacing a good reading costs the loop the leak);
   * the loop of a zone is **held** (``act_hold``) when its estimate is no longer trustworthy
     (its uncertainty bound ``gain_error |yhat - yhat_fault| + estimate_drift (t - t_fault)`` has
     passed ``trust_kpa``, or its valve is at fault too), or when its valve alone does not
     respond: the wrapped controller is then given the set point as the measurement of that
     zone, so it neither acts on a zone it cannot trust nor winds up against a valve that does
     not move. Every valve at once (a common-mode fault: the supply) is *not* held: a supply that
     drops by 30 % still answers a larger command, and holding the loops there leaves every
     chamber at 70 % of its set point for as long as the drop lasts (event IAE x80 on
     ``dist_supply_drop``, never back); a loop that acts through a total loss winds up instead
     (bounded by its own anti-wind-up), and the interlock, armed ``hold_off_s`` = 1 s past the
     fault, keeps its recovery inside the wall allowances. While a valve is at fault its
     zone's observer follows the (trusted) reading, so the hand-back is bumpless: the fault
     clears as soon as the chamber follows its commands again, and the estimate then agrees with
     the reading (no residual from an estimate that ran open loop on commands the valve ignored);
   * the **interlock** (:class:`~mimo_cmp.safety.interlock.Interlock`) clips every command whose
     target would take a wall differential or a chamber pressure past its limit
     (``act_interlock``). It is armed while any fault is detected and ``hold_off_s`` after (or
     always, ``interlock="always"``).

What it reports: ``info.flags`` has one ``(..., 4)`` bool array per name of :data:`FLAGS`
(detections latched for as long as the zone is at fault, interventions per sample); the
simulator records them in ``SimResult.flags``. With no fault detected, the supervisor passes
the readings through and the interlock is not armed: its commands are the wrapped
controller's, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mimo_cmp import validation
from mimo_cmp.controllers.base import COST_CLASSES, Capabilities, Controller, StepInfo
from mimo_cmp.plants.params import Plant
from mimo_cmp.safety.detection import DETECTIONS, FaultDetector
from mimo_cmp.safety.interlock import Interlock
from mimo_cmp.safety.observer import HeadObserver
from mimo_cmp.safety.settings import SupervisorSettings, Thresholds
from mimo_cmp.units import psi_to_kpa

__all__ = ["Supervisor", "SupervisorStepInfo", "FLAGS", "INTERVENTIONS", "INTERLOCK_MODES"]

#: the interventions, one flag each
INTERVENTIONS = ("act_replace", "act_hold", "act_interlock")
#: every flag a supervisor reports, detections first
FLAGS = DETECTIONS + INTERVENTIONS
#: when the interlock acts: while a fault is detected (and ``hold_off_s`` after), always, or never
INTERLOCK_MODES = ("fault", "always", "off")
_COSTS = list(COST_CLASSES)


@dataclass(frozen=True)
class SupervisorStepInfo(StepInfo):
    """:class:`~mimo_cmp.controllers.base.StepInfo` of a supervised step.

    ``status``, ``fallback``, ``iterations`` and ``solve_time`` are the wrapped controller's;
    ``flags`` holds :data:`FLAGS`; ``inner`` is the wrapped controller's own record.
    """

    inner: StepInfo | None = None


class Supervisor(Controller):
    """A safety supervisor around ``controller`` (see the module docstring).

    Parameters
    ----------
    controller : Controller
        The wrapped controller, designed. The supervisor owns it (resets and steps it); a
        :func:`~mimo_cmp.controllers.base.clone` of the supervisor shares it.
    head : Plant
        The observer's head: the *design head* the wrapped controller was designed on (never
        the truth), with its sensor and actuator parameters, from which every threshold is
        derived (:class:`~mimo_cmp.safety.settings.Thresholds`).
    dp_max : float, kPa
        Wall limit of the interlock (where the set points ask for less; default 0.5 psi).
    p_max : float, kPa
        Chamber pressure limit of the interlock (default 5 psi).
    interlock : {"fault", "always", "off"}
        When the interlock acts (default: while a fault is detected, and ``hold_off_s`` after).
    settings : SupervisorSettings, optional
        Margins of the tests and reactions (default ``SupervisorSettings()``).
    """

    name = "supervised"

    def __init__(self, *, controller, head, dp_max=psi_to_kpa(0.5), p_max=psi_to_kpa(5.0), interlock="fault",
                 settings=None):
        if not isinstance(controller, Controller):
            raise TypeError(f"controller must be a mimo_cmp Controller, got {type(controller).__name__}")
        if isinstance(controller, Supervisor):
            raise TypeError("controller is already supervised: wrap the bare controller once")
        if not isinstance(head, Plant):
            raise TypeError(f"head must be a Plant (the design head the observer runs), got {type(head).__name__}")
        super().__init__(dt=controller.dt, u_min=controller.u_min, u_max=controller.u_max)
        self.controller = controller
        self.head = head
        self.dp_max = validation.positive("dp_max", dp_max, unit="kPa")
        self.p_max = validation.positive("p_max", p_max, unit="kPa")
        self.interlock = validation.choice("interlock", interlock, INTERLOCK_MODES)
        settings = SupervisorSettings() if settings is None else settings
        if not isinstance(settings, SupervisorSettings):
            raise TypeError(f"settings must be a SupervisorSettings, got {type(settings).__name__}")
        self.settings = settings
        inner = controller.capabilities
        self.capabilities = Capabilities(batched=inner.batched, settings=inner.settings | {"dp_max", "p_max"},
                                         cost=_COSTS[max(_COSTS.index(inner.cost), _COSTS.index("fast"))])
        self.thresholds = Thresholds.from_plant(head, self.dt, settings)
        self._interlock = Interlock(self.dp_max, self.p_max, psi_to_kpa(settings.margin_dp_psi),
                                    psi_to_kpa(settings.margin_p_psi), settings.headroom)
        self.name = f"{getattr(controller, 'name', type(controller).__name__)}+sup"
        self._start = (None, None)
        self._obs = None

    # --- contract --------------------------------------------------------------------------------------------------
    def design(self, model=None):
        """Design the wrapped controller on ``model`` (if given); returns ``self``."""
        if model is not None:
            self.controller.design(model)
        return self

    def design_info(self) -> dict:
        return {"wrapped": self.controller.describe(), "thresholds": self.thresholds.to_dict(),
                "settings": self.settings.to_dict(), "flags": list(FLAGS)}

    def hyperparameters(self) -> dict:
        return {"controller": self.controller, "head": self.head, "dp_max": self.dp_max, "p_max": self.p_max,
                "interlock": self.interlock, "settings": self.settings}

    def describe(self) -> dict:
        hp = {**self.hyperparameters(), "controller": self.controller.name, "head": self.head.to_dict(),
              "settings": self.settings.to_dict()}
        return {"class": type(self).__name__, "name": self.name, "hyperparameters": hp,
                "capabilities": self.capabilities.to_dict(), "design": self.design_info()}

    def reset(self, *, y0=None, u0=None):
        """Reset the wrapped controller (bumpless at ``y0`` kPa, ``u0`` V) and forget every fault."""
        self.controller.reset(y0=y0, u0=u0)
        self._start = (None if y0 is None else np.array(y0, dtype=float),
                       None if u0 is None else np.array(u0, dtype=float))
        self._obs = None
        self._info = None

    def _check(self, y, r):
        y, r = self._check_shapes(y, r)  # a NaN reading is the supervisor's to judge: values checked here
        if not np.isfinite(r).all():
            raise ValueError("reference r contains NaN or inf")
        dead = ~np.any(np.isfinite(y), axis=-1)
        if np.any(dead):
            raise ValueError("measurement y has no finite reading in some run (every zone NaN or inf): "
                             "a dropout of one sensor is supervised, no sensor at all is a wiring error")
        return y, r

    def _start_readings(self, Y, y0):
        """Where the observer starts: the first readings ``Y`` (B, 4) kPa, checked against the held pressures ``y0``.

        The observer estimates what the *sensor* reads (pressure plus the sensor's static error),
        so it starts from the readings: starting it from ``y0`` (the pressures the plant is held
        at, which carry no sensor error) would show each sensor's zero and span error as an
        innovation from the first sample on, up to ``offset_max + span_max |p|`` (0.2 kPa on the
        default head: more than the slow test's static threshold), on top of which any model
        error during a move alarms. A first reading that is not finite or lies further from
        ``y0`` than the sensor's accuracy allows (``offset_max + span_max |y0|``, plus the noise part
        ``innovation``) is not taken: the observer starts there at ``y0`` and the detector judges
        the reading.
        """
        if y0 is None:
            return Y
        y0 = np.broadcast_to(y0, Y.shape)
        th = self.thresholds
        accuracy = th.zero_error + th.span_error * np.abs(y0) + th.innovation
        ok = np.isfinite(Y) & (np.abs(np.where(np.isfinite(Y), Y, 0.0) - y0) <= accuracy)
        return np.where(ok, Y, y0)

    def _begin(self, Y):
        B = Y.shape[0]
        y0, u0 = self._start
        y_init = self._start_readings(Y, y0)
        obs = HeadObserver(self.head, self.dt, injection=self.settings.injection,
                           offset_tau=self.settings.offset_tau_s)
        obs.start(y_init, None if u0 is None else np.broadcast_to(u0, Y.shape))
        self._obs = obs
        self._det = FaultDetector(self.thresholds, self.settings, (B, 4))
        self._k = 0
        self._k_fault = np.full((B, 4), -1)
        self._hard = np.zeros((B, 4), dtype=bool)  # zones at fault whose reading has been taken out of the loop
        self._y_fault = np.zeros((B, 4))
        self._last_alarm = np.full(B, -10 ** 9)

    def step(self, y, r):
        y, r = self._check(y, r)
        single = y.ndim == 1
        Y, R = (y[None, :], r[None, :]) if single else (y, r)
        if self._obs is None:
            self._begin(Y)
        elif self._det.shape[0] != Y.shape[0]:
            raise ValueError(f"batch size changed from {self._det.shape[0]} to {Y.shape[0]} without reset()")
        obs, det, st = self._obs, self._det, self.settings
        yhat_prev = obs.output()
        if self._k > 0:
            yp, gross = obs.predict(), obs.gross
        else:
            yp, gross = yhat_prev.copy(), np.zeros_like(yhat_prev)
        det.step(Y, yp, yhat_prev, R, gross)
        if det.absorb.any():  # a discrepancy attributed to the plant: the model takes it in
            obs.absorb(Y, det.absorb)
        sensor, valve = det.sensor_fault, det.valve_fault
        # the observer learns from every trusted reading; a noisy one counts as much as its noise allows
        noisy_only = det.latched["det_noise"] & ~(sensor & ~det.latched["det_noise"])
        weight = np.where(sensor, 0.0, 1.0)
        weight = np.where(noisy_only, np.minimum(1.0, (self.thresholds.sigma / np.maximum(
            det.noise_level, 1e-12)) ** 2), weight)
        # the offset follows a large innovation only slowly: it may be a fault building up (a drift)
        # a zone whose valve is at fault (its reading trusted) is tracked: the model stays with the chamber
        obs.correct(Y, weight, learn=~valve, limit=0.5 * det.learn_limit, track=valve & ~sensor)
        yhat = obs.output()
        # trust of the estimates that replace readings
        new = sensor & (self._k_fault < 0)
        self._k_fault = np.where(new, self._k, np.where(sensor, self._k_fault, -1))
        self._y_fault = np.where(new, yhat, self._y_fault)
        uncert = (st.gain_error * np.abs(yhat - self._y_fault)
                  + st.estimate_drift_kpa_s * (self._k - self._k_fault) * self.dt)
        trusted = sensor & (uncert <= st.trust_kpa) & ~valve
        # a small slow discrepancy (the residual alone, within what the plant may explain: a leak or a drift
        # just begun) keeps its reading in the loop; once it has passed that, the reading is out until it clears
        held = (sensor & ~trusted) | (valve & ~det.common)
        out = sensor  # the zones whose reading is taken out of the loop
        if st.keep_small_slow:
            small = det.residual_only & ~valve & (np.abs(np.where(np.isfinite(Y), Y - yp, np.inf))
                                                  <= self.thresholds.absorb)
            self._hard = sensor & (self._hard | ~small)
            out = self._hard
            held &= out | ~sensor
        replaced = out & trusted & ~held
        y_fed = np.where(replaced, yhat, Y)
        y_fed = np.where(held, R, y_fed)
        u = np.asarray(self.controller.step(y_fed[0] if single else y_fed, r), dtype=float)
        U = u[None, :] if single else u
        # the interlock
        alarm = np.any(sensor | valve, axis=-1)
        self._last_alarm = np.where(alarm, self._k, self._last_alarm)
        if self.interlock == "always":
            armed = np.ones(U.shape[0], dtype=bool)
        elif self.interlock == "fault":
            armed = self._k - self._last_alarm <= self.thresholds.hold_off_n
        else:
            armed = np.zeros(U.shape[0], dtype=bool)
        acted = np.zeros(U.shape, dtype=bool)
        if armed.any():
            p_est = np.where(sensor, yhat, np.where(np.isfinite(Y), Y, yhat))
            U2, acted = self._interlock.apply(U, p_est, R, obs, self.u_min, self.u_max)
            acted &= armed[:, None]
            U = np.where(armed[:, None], U2, U)
        obs.apply(U)
        self._k += 1
        flags = {name: det.latched[name].copy() for name in DETECTIONS}
        flags.update(act_replace=replaced, act_hold=held, act_interlock=acted)
        if single:
            flags = {k: v[0] for k, v in flags.items()}
        inner = self.controller.info
        sat = (U <= self.u_min) | (U >= self.u_max)
        self._info = SupervisorStepInfo(
            saturated=sat[0] if single else sat, status=getattr(inner, "status", "ok"),
            fallback=bool(getattr(inner, "fallback", False)), iterations=int(getattr(inner, "iterations", 0)),
            solve_time=float(getattr(inner, "solve_time", 0.0)), flags=flags, inner=inner)
        return U[0] if single else U
