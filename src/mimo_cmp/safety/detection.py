"""Sensor and actuator validation, per zone and per sample, vectorised over a batch.

Inputs each sample: the reading ``y`` (B, 4) kPa (NaN allowed: a dropout), the observer's
predicted reading ``yp`` (before its correction) and its estimate ``yhat`` after the previous
correction. Two quantities carry most tests:

* the **surprise** ``s_k = (y_k - y_(k-1)) - (yp_k - yhat_(k-1))``: how much the reading
  changed beyond what the design head predicted from the commands, in one sample;
* the **predicted change** ``c_k = yp_k - yhat_(k-1)``: what the model expected.

Over a window, ``D = sum(s)`` is the change of the reading the model cannot explain,
``P = sum(c)`` the change the commands should have caused, ``M = D + P`` the change measured and
``TV = sum(g)`` how much the model moved; the window is exponential (time constant
``window_s``, the same weights for all four: a model error made during a move stays in
proportion to the move after the model has stopped). The slow test compares the innovation
``nu = y - yp`` itself (the reading against the estimate, whose offset learns with
``offset_tau_s``) with ``TVs``, the exponential sum of ``g`` over ``offset_tau_s``.

``g`` is the scale of the model's error on the sample's change (the observer's ``gross``):
``|c|`` plus what the neighbours' predicted changes did to the chamber through the shared walls
(``k_ij |c_j|``, :func:`~mimo_cmp.safety.observer.wall_coupling`). The design head's error is
relative to each physical cause of a change (the chamber's own valve and flow; the wall
displacement a neighbour's move causes), not to their sum: a zone squeezed by both stepping
neighbours while its own valve vents against them (a MIMO controller holding it) has a small net
change made of two large ones, and a 15 % spread of the walls or volumes (the Monte Carlo's)
then leaves a discrepancy far larger than ``model_error |c|``.

The tests (each one a flag of :data:`DETECTIONS`; thresholds: :class:`~mimo_cmp.safety.settings.Thresholds`):

``det_dropout``   the reading is NaN, infinite, or at a rail of the sensor's range;
``det_range``     below the lowest physically possible gauge pressure;
``det_rate``      a one-sample surprise no chamber can make: ``|s| > rate + model_error g``;
``det_frozen``    ``frozen_n`` consecutive readings identical within half an A/D step (``frozen_n``
                  chosen from the noise and the A/D step so that a healthy reading of a steady
                  pressure does this with probability below ``p_false_frozen`` per sample);
``det_noise``     the noise level too high: more than half of the last ``noise_window`` second
                  differences of the innovation exceed ``noise`` (a median test, counted);
``det_residual``  the reading left the model: ``|D| > residual + model_error TV`` (abrupt), or
                  ``|nu| > slow + model_error TVs`` (slow: drifts);
``det_valve``     the same alarm when the chamber did not follow the commands: it moved by less
                  than ``valve_response`` of the model's change ``P`` in that direction, and the
                  reading is short of its set point in the direction the commands push, and did not
                  move against the commands by more than its noise. (A loop that
                  holds a drifting reading at its set point moves the model away with it: that is
                  the sensor; a loop that pushes and gets nowhere is the valve.)

Isolation. Residual or valve alarms starting within one short window in ``common_mode_zones``
zones have one common cause, not as many sensor faults: below the model (every chamber lost
authority: the supply) they are ``det_valve`` of each zone concerned; above it (the pad pushed
every chamber) they are a disturbance and flag nothing. A zone's detections are *latched* (its
fault state, by cause) from the first one until the zone has been quiet for ``clear_s``: every
test silent and, for a sensor fault, the reading back within ``innovation`` of the estimate.

The plant, not the sensor. A fault found by the residual alone (no jump, no freeze, no noise)
whose discrepancy has stopped growing for ``absorb_s`` while smaller than ``absorb_psi`` is
attributed to the plant (a leak, a change the model does not know: a sensor drift does not stop,
and a bias arrives as a jump): the zone is cleared and the observer takes the discrepancy into
its offset (:attr:`FaultDetector.absorb`). A slow fault of one sensor and an unmodelled flow in
its chamber are the same signal to a single sensor; this rule bounds what such a fault can cost
either way (docs/safety.md).
"""

from __future__ import annotations

import numpy as np

__all__ = ["DETECTIONS", "SENSOR_DETECTIONS", "FaultDetector"]

#: every detection flag, in the order of the docs
DETECTIONS = ("det_dropout", "det_range", "det_rate", "det_frozen", "det_noise", "det_residual", "det_valve")
#: the detections that say the reading is wrong (the last one says the valve is)
SENSOR_DETECTIONS = DETECTIONS[:-1]


class _WindowSums:
    """Running sums of a per-zone signal over the last ``w`` samples, for several ``w`` at once."""

    def __init__(self, shape, windows):
        self.windows = tuple(int(w) for w in windows)
        self.n = max(self.windows) + 1
        self.ring = np.zeros(tuple(shape) + (self.n,))
        self.sums = [np.zeros(shape) for _ in self.windows]
        self.k = 0

    def push(self, v):
        i = self.k % self.n
        for w, s in zip(self.windows, self.sums):
            s += v - self.ring[..., (self.k - w) % self.n]
        self.ring[..., i] = v
        self.k += 1

    def clear(self, mask):
        self.ring[mask] = 0.0
        for s in self.sums:
            s[mask] = 0.0


class FaultDetector:
    """The tests of the module docstring, with their latched fault states, for a batch of ``B`` runs.

    Parameters
    ----------
    thresholds : Thresholds
    settings : SupervisorSettings
    shape : tuple
        ``(B, 4)``.
    """

    def __init__(self, thresholds, settings, shape):
        self.th, self.st, self.shape = thresholds, settings, tuple(shape)
        th = thresholds
        W = th.window
        # the slow test: the innovation against the motion of the model over the offset's memory
        self._lam_slow = float(np.exp(-1.0 / max(th.slow_n, 1)))
        self._Ts = np.zeros(shape)
        # the short window is exponential (time constant W samples), the same for D, P and TV, so that a
        # model error made during a move stays in proportion to the move after the model has stopped
        self._lam = float(np.exp(-1.0 / W))
        self._De = np.zeros(shape)
        self._Pe = np.zeros(shape)
        self._Te = np.zeros(shape)
        self._loud = _WindowSums(shape, (th.noise_window,))
        self._d2sq = _WindowSums(shape, (th.noise_window,))
        self._nu1 = np.full(shape, np.nan)
        self._nu2 = np.full(shape, np.nan)
        self._y_prev = np.zeros(shape)
        self._prev_valid = np.zeros(shape, dtype=bool)
        self._same = np.zeros(shape, dtype=int)  # consecutive readings equal to the one before
        self._filled = np.zeros(shape, dtype=int)  # consecutive samples with a surprise
        self._d2n = np.zeros(shape, dtype=int)  # consecutive samples with a second difference
        self.latched = {name: np.zeros(shape, dtype=bool) for name in DETECTIONS}
        self._common = np.zeros(shape, dtype=bool)
        self._quiet = np.zeros(shape, dtype=int)
        self._onset = np.full(shape, -10 ** 9)
        self._sign = np.zeros(shape)
        self._alarm_prev = np.zeros(shape, dtype=bool)
        self.k = 0
        self.noise_level = np.full(shape, thresholds.sigma)
        self.slow_threshold = np.full(shape, thresholds.slow)
        #: (B, 4) kPa: the largest innovation the observer's offset learns from at once (the supervisor clips at half)
        self.learn_limit = np.full(shape, thresholds.innovation)
        self._nu_ref = np.zeros(shape)
        self._alarm = np.zeros(shape, dtype=bool)
        self._still = np.zeros(shape, dtype=int)
        self.absorb = np.zeros(shape, dtype=bool)  # zones whose discrepancy was just attributed to the plant

    # --- state ---------------------------------------------------------------------------------------------------
    @property
    def sensor_fault(self):
        """(B, 4) bool: the reading is not to be trusted (some sensor detection latched)."""
        out = self.latched["det_dropout"].copy()
        for name in SENSOR_DETECTIONS[1:]:
            out |= self.latched[name]
        return out

    @property
    def valve_fault(self):
        """(B, 4) bool: the zone's valve does not respond (``det_valve`` latched)."""
        return self.latched["det_valve"]

    @property
    def common(self):
        """(B, 4) bool: valve faults of a common cause (the supply), latched with them."""
        return self._common & self.latched["det_valve"]

    @property
    def residual_only(self):
        """(B, 4) bool: zones whose only latched sensor detection is the residual (a slow discrepancy)."""
        out = self.latched["det_residual"].copy()
        for name in SENSOR_DETECTIONS:
            if name != "det_residual":
                out &= ~self.latched[name]
        return out

    def _reset_residual(self, mask):
        """Forget the surprises of zones ``mask`` (after a fault, what it left in the windows is no news)."""
        for a in (self._De, self._Pe, self._Te, self._Ts):
            a[mask] = 0.0
        self._filled[mask] = 0

    # --- one sample ----------------------------------------------------------------------------------------------
    def step(self, y, yp, yhat_prev, r, gross=None):
        """Run every test on readings ``y`` (B, 4) kPa given the prediction ``yp``, the last estimate ``yhat_prev``
        and the set points ``r`` (B, 4) kPa.

        ``gross`` (B, 4) kPa is the sum of the magnitudes of the terms that make the predicted change
        (:func:`~mimo_cmp.safety.observer.gross_rate` over the sample; default ``|yp - yhat_prev|``): the
        scale of the model's error, which the model-error allowances use.

        Returns
        -------
        dict of str -> (B, 4) bool ndarray
            The tests that fired *this* sample (the latched states are in :attr:`latched`).
        """
        th, st = self.th, self.st
        finite = np.isfinite(y)
        y0 = np.where(finite, y, 0.0)
        dropout = ~finite | (y0 <= th.rail_lo) | (y0 >= th.rail_hi)
        rng = ~dropout & (y0 < th.range_lo)
        valid = ~(dropout | rng)
        prev_ok = valid & self._prev_valid
        c = np.where(prev_ok, yp - yhat_prev, 0.0)
        dy = y0 - self._y_prev
        s = np.where(prev_ok, dy - c, 0.0)
        g = np.abs(c) if gross is None else np.where(prev_ok, np.maximum(gross, np.abs(c)), 0.0)
        lam = self._lam
        self._Ts = self._lam_slow * self._Ts + g
        self._De = lam * self._De + s
        self._Pe = lam * self._Pe + c
        self._Te = lam * self._Te + g
        self._filled = np.where(prev_ok, self._filled + 1, 0)
        # rate
        rate = prev_ok & (np.abs(s) > th.rate + st.model_error * g)
        # frozen: consecutive unchanged readings
        same = prev_ok & (np.abs(dy) <= 0.5 * th.q)
        self._same = np.where(same, self._same + 1, 0)
        frozen = (self._same >= th.frozen_n - 1) if th.frozen_n is not None else np.zeros(self.shape, dtype=bool)
        # noise: second difference of the innovation, counted above the threshold (a median test)
        nu = np.where(valid, y0 - yp, np.nan)
        d2 = nu - 2.0 * self._nu1 + self._nu2
        ok2 = np.isfinite(d2)
        d2 = np.where(ok2, d2, 0.0)
        self._d2n = np.where(ok2, self._d2n + 1, 0)
        self._loud.push((np.abs(d2) > th.noise).astype(float))
        self._d2sq.push(d2 * d2)
        self._nu2, self._nu1 = self._nu1, nu
        nwin = th.noise_window
        full = self._d2n >= nwin
        noise = full & (self._loud.sums[0] > 0.5 * nwin)
        self.noise_level = np.where(full, np.sqrt(np.maximum(self._d2sq.sums[0], 0.0) / (6.0 * nwin)), th.sigma)
        # residual and valve, short and long windows
        D, P, TV = self._De, self._Pe, self._Te
        nu_ok = np.where(valid, y0 - yp, 0.0)
        M = D + P
        enough = self._filled >= 2
        thr = th.residual + st.model_error * TV
        self.slow_threshold = th.slow + st.model_error * self._Ts
        self.learn_limit = th.innovation + st.model_error * self._Ts
        r_short = np.abs(D) / thr
        level = np.where(enough, np.maximum(r_short, np.abs(nu_ok) / self.slow_threshold), 0.0)
        # isolation: the valve if the commands moved the model while the chamber did not follow (it moved by less
        # than valve_response of the model's change in that direction) and the reading is short of its set
        # point in the direction the commands push; otherwise the reading left the model on its own (the
        # sensor). A loop that holds a drifting reading at its set point moves the model away with it: that
        # is the sensor; a loop that pushes and gets nowhere is the valve.
        alarm = level > 1.0
        # a reading that moved against the commands by more than its noise (the noise part of ``residual``) did
        # so on its own: the sensor (a stuck valve leaves its chamber where it is)
        along = np.sign(P) * M
        noise_move = th.residual - float(np.max(th.valve_gain)) * st.static_error_v
        stalled = ((along < st.valve_response * np.abs(P)) & (along > -noise_move)
                   & (np.sign(P) * (r - y0) > th.innovation))
        resid = alarm & ~stalled
        valve = alarm & stalled
        self._alarm = alarm
        Dsig = np.where(r_short > 1.0, D, nu_ok)
        fired = {"det_dropout": dropout, "det_range": rng, "det_rate": rate, "det_frozen": frozen,
                 "det_noise": noise, "det_residual": resid, "det_valve": valve}
        self._latch(fired, Dsig, alarm, valid, y0 - yp)
        self.k += 1
        self._y_prev = y0
        self._prev_valid = valid
        return fired

    def _latch(self, fired, D, alarm, valid, nu):
        th, st = self.th, self.st
        k = self.k
        sensor_before, valve_before = self.sensor_fault, self.valve_fault
        # a zone at fault keeps its cause: a bad reading fakes a valve fault and a stuck valve a residual
        new = {n: fired[n] & ~valve_before for n in SENSOR_DETECTIONS}
        new["det_dropout"], new["det_range"] = fired["det_dropout"], fired["det_range"]
        new["det_valve"] = fired["det_valve"] & ~sensor_before
        # common mode: residual or valve alarms starting within one window in several zones of a run
        start = alarm & ~self._alarm_prev
        self._alarm_prev = alarm
        self._onset = np.where(start, k, self._onset)
        self._sign = np.where(start, np.sign(D), self._sign)
        recent = (k - self._onset <= th.window) & (alarm | self.latched["det_residual"] | self.latched["det_valve"])
        for sgn in (-1.0, 1.0):
            zones = recent & (self._sign == sgn)
            cm = zones & (np.sum(zones, axis=-1, keepdims=True) >= st.common_mode_zones)
            if cm.any():
                self.latched["det_residual"] &= ~cm
                new["det_residual"] &= ~cm
                if sgn < 0:
                    new["det_valve"] |= cm
                    self._common |= cm
                else:
                    new["det_valve"] &= ~cm
                    self.latched["det_valve"] &= ~cm
        for n in DETECTIONS:
            self.latched[n] |= new[n]
        # clearing: the zone's tests quiet (and its reading back with the estimate) for clear_n samples
        sensor, valve = self.sensor_fault, self.valve_fault
        at_fault = sensor | valve
        quiet_sensor = ~(fired["det_dropout"] | fired["det_range"] | fired["det_frozen"] | fired["det_noise"])
        agree = valid & (np.abs(nu) <= th.innovation)
        quiet_valve = ~self._alarm
        ok = np.where(sensor, quiet_sensor & agree, True) & np.where(valve, quiet_valve, True)
        self._quiet = np.where(at_fault & ok, self._quiet + 1, 0)
        clear = at_fault & (self._quiet >= th.clear_n)
        # a slow discrepancy that has stopped growing while still small is the plant's (a leak, a change the
        # model does not know), not the sensor's: a drift does not stop, a bias arrives as a jump (det_rate)
        only_residual = self.latched["det_residual"] & ~(sensor & ~self.residual_only) & ~valve
        moved = ~valid | (np.abs(nu - self._nu_ref) > th.innovation)
        self._nu_ref = np.where(moved | ~only_residual, nu, self._nu_ref)
        self._still = np.where(only_residual & ~moved, self._still + 1, 0)
        self.absorb = only_residual & (self._still >= th.absorb_n) & (np.abs(nu) <= th.absorb)
        clear |= self.absorb
        self._still[self.absorb] = 0
        if clear.any():
            for n in DETECTIONS:
                self.latched[n] &= ~clear
            self._common &= ~clear
            self._quiet[clear] = 0
            self._reset_residual(clear)
