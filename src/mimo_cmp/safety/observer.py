"""The supervisor's observer: the design head's own nonlinear equations, batched, driven by the commands.

State per run: the head's 15 states (:mod:`mimo_cmp.plants.head`) plus an output offset per
chamber (kPa). Each sample:

1. **predict** -- integrate the design head one sample (classical RK4, ``n_substeps`` steps)
   with the command the valves act on: the supervisor's own output, passed through the same
   D/A quantisation and dead band the observer's head declares (:mod:`mimo_cmp.plants.actuators`);
   the predicted reading is ``p_hat + offset``;
2. **correct** -- where a reading is trusted, move the offset by ``dt / offset_tau`` times the
   innovation ``y - (p_hat + offset)`` (and the chamber pressure by ``injection`` times it; 0 by
   default: the model then runs open loop on the commands, and its predicted changes are the
   commands' doing alone). The offset absorbs static model errors (valve gain, hysteresis), so a
   chamber whose reading is replaced keeps the static correction it had. Untrusted readings are
   ignored: that zone runs open loop on its commands, still coupled to its neighbours through
   the walls. A zone whose *valve* is at fault (its reading trusted) is tracked: its chamber
   pressure is set to the reading (``track``), since the commands say nothing of where it is.

With each prediction the observer also gives ``gross`` (B, 4) kPa, the scale of its error on the
sample's change: the chamber's own predicted change plus ``k_ij`` times each neighbour's
(:func:`wall_coupling`), which the detector's model-error allowances use.

The observer never sees the truth: only the readings and the commands. Everything is
vectorised over the batch (arrays ``(B, 15)`` and ``(B, 4)``), no loop over runs.
"""

from __future__ import annotations

import numpy as np

from mimo_cmp.plants.actuators import Valve, saturate_command
from mimo_cmp.plants.head import SL_P, SL_VALVE, dynamics, prepare, steady_state

__all__ = ["HeadObserver", "rk4_step", "wall_coupling"]


def rk4_step(x, u, prm, h, n):
    """``n`` classical Runge-Kutta steps of ``h`` s of the head with ``u`` (V) held; ``x`` (B, 15).

    The same integrator as the simulator's (the loop layer keeps the simulator and the
    supervisor apart, so each has its four lines of RK4).
    """
    h2, h6 = 0.5 * h, h / 6.0
    for _ in range(n):
        k1 = dynamics(x, u, prm)
        k2 = dynamics(x + h2 * k1, u, prm)
        k3 = dynamics(x + h2 * k2, u, prm)
        k4 = dynamics(x + h * k3, u, prm)
        x = x + h6 * (k1 + 2.0 * (k2 + k3) + k4)
    return x


def wall_coupling(x, prm):
    """Instantaneous coupling of each chamber to its neighbours through their shared walls, ``(B, 4, 2)``.

    ``k[..., i, 0]`` (inner neighbour) and ``k[..., i, 1]`` (outer neighbour): the change of
    chamber ``i``'s pressure per change of that neighbour's pressure at constant flow into ``i``
    (dimensionless), from the pressure equation of :mod:`mimo_cmp.plants.head`: a wall between
    ``i`` and ``j`` takes ``dw = (wall_max / wall_psat) sech^2((p_i - p_j) / wall_psat) dp_j``
    from ``i`` when ``j`` rises (at equilibrium of the wall's fast lag), which raises ``p_i`` by
    ``P_i dw / (V_i + P_i compliance_i)``. 0 for the side without a neighbour.
    """
    p, lag = x[..., SL_P], x[..., 4:15]
    t = np.tanh((p[..., 0:3] - p[..., 1:4]) * prm.inv_wall_psat)
    stiff = prm.wall_max * prm.inv_wall_psat * (1.0 - t * t)  # (B, 3) cm^3/kPa
    p_abs = p + prm.p_atm
    volume = prm.volume + prm.compliance * p + lag[..., 4:8]
    volume[..., 0:3] += lag[..., 8:11]
    volume[..., 1:4] -= lag[..., 8:11]
    scale = p_abs / (volume + p_abs * prm.compliance)  # kPa per cm^3
    k = np.zeros(p.shape + (2,))
    k[..., 1:4, 0] = stiff * scale[..., 1:4]
    k[..., 0:3, 1] = stiff * scale[..., 0:3]
    return k


class HeadObserver:
    """Batched nonlinear observer of the head (see the module docstring).

    Parameters
    ----------
    plant : Plant
        The observer's head (the design head, never the truth), with its actuator parameters.
    dt : float, s
        Sample time.
    injection : float
        Output injection on the chamber pressure per sample (0..1, default 0).
    offset_tau : float, s
        Time constant of the output offset.
    n_substeps : int
        RK4 steps per sample (default 1: 10 ms at dt = 10 ms, inside RK4's stability limit of
        about 2.8 x the fastest mode's 9 ms; its integration error is far below the design
        head's parameter errors, which the thresholds allow for).
    """

    def __init__(self, plant, dt, *, injection=0.0, offset_tau=0.5, n_substeps=1):
        self.plant = plant
        self.prm = prepare(plant.head)
        self.act = plant.actuator
        self.dt = float(dt)
        self.injection = float(injection)
        self.offset_gain = min(1.0, self.dt / float(offset_tau))
        self.n_substeps = int(n_substeps)
        self.x = None
        self.offset = None
        self.gross = None  # (B, 4) kPa, set by predict(): the scale of the model's error on the sample's change
        self._valve = Valve(self.act)  # resolution and hysteresis, as the valves act

    @property
    def started(self) -> bool:
        return self.x is not None

    def start(self, y, u0=None):
        """Start at readings ``y`` (B, 4) kPa, held by ``u0`` (B, 4) V if given (else at equilibrium at ``y``).

        With ``u0`` the model sits at its own equilibrium for ``u0`` (so it does not move by
        itself) and the offset takes up the difference to the readings.
        """
        y = np.array(y, dtype=float)
        y = np.where(np.isfinite(y), y, 0.0)
        if u0 is None:
            u_eff = np.maximum(y, 0.0) / self.prm.valve_gain
        else:
            u_eff = np.broadcast_to(np.asarray(u0, dtype=float), y.shape)
        u_eff = saturate_command(u_eff, self.act)
        self.x, _ = steady_state(self.prm.valve_gain * u_eff, self.prm)
        self.x = np.array(self.x, dtype=float)
        self.offset = y - self.x[:, SL_P]
        self._valve.reset(u_eff)

    def predict(self):
        """Advance one sample with the command last applied; returns the predicted readings (B, 4), kPa."""
        x0 = self.x
        self.x = rk4_step(x0, self._valve.u_h, self.prm, self.dt / self.n_substeps, self.n_substeps)
        # the scale of the model's error on each chamber's change: its own change, plus what its
        # neighbours' changes did to it through the walls (each with its own parameter errors)
        c = np.abs(self.x[:, SL_P] - x0[:, SL_P])
        k = wall_coupling(x0, self.prm)
        self.gross = c.copy()
        self.gross[:, 1:4] += k[:, 1:4, 0] * c[:, 0:3]
        self.gross[:, 0:3] += k[:, 0:3, 1] * c[:, 1:4]
        return self.output()

    def output(self):
        """Estimated readings ``p_hat + offset`` (B, 4), kPa: the estimate of the true pressure."""
        return self.x[:, SL_P] + self.offset

    @property
    def valve_pressure(self):
        """Modelled valve outlet pressures (B, 4), kPa."""
        return self.x[:, SL_VALVE]

    def correct(self, y, weight, learn=None, limit=None, track=None):
        """Correct with readings ``y`` (B, 4) kPa.

        Parameters
        ----------
        y : (B, 4) ndarray, kPa
        weight : (B, 4) ndarray in [0, 1]
            Trust in each reading (0: ignored).
        learn : (B, 4) bool ndarray, optional
            Zones whose offset may learn (default all): a zone whose valve is at fault is tracked
            but teaches the offset nothing (its discrepancy is the fault, not a static model error).
        limit : (B, 4) ndarray, kPa, optional
            The offset learns from the innovation clipped to ``+-limit``: a large innovation is a
            suspect (a fault building up, to be detected), so the offset follows it only slowly.
        track : (B, 4) bool ndarray, optional
            Zones whose chamber pressure is set to the reading (injection 1, the offset kept): a
            zone whose valve is at fault while its sensor is trusted. The commands say nothing of
            where such a chamber is (its valve does not follow them), its reading does; so the model
            stays with the chamber, each sample predicts what the commands would do from where the
            chamber really is (the valve test keeps seeing a valve that does not follow), and when
            the valve follows again the model agrees with the reading at once (no residual from an
            open-loop estimate that ran away, and the fault clears as soon as the valve responds).
        """
        nu = np.where(weight > 0, y - self.output(), 0.0)
        nu = np.where(np.isfinite(nu), nu, 0.0)
        inj = self.injection * weight
        if track is not None:
            inj = np.where(track & (weight > 0), 1.0, inj)
        self.x[:, SL_P] += inj * nu
        w_off = weight if learn is None else np.where(learn, weight, 0.0)
        nu_off = nu if limit is None else np.minimum(np.maximum(nu, -limit), limit)
        self.offset += (self.offset_gain * w_off) * nu_off

    def absorb(self, y, mask):
        """Take the discrepancy ``y - output`` of zones ``mask`` (B, 4) into the offset (the plant changed)."""
        self.offset = np.where(mask & np.isfinite(y), y - self.x[:, SL_P], self.offset)

    def apply(self, u):
        """The command (B, 4) V the supervisor applies: D/A and dead band as the valves see it."""
        self._valve(saturate_command(u, self.act))

    def steady_pressure(self, u):
        """Chamber pressures (B, 4) kPa the model settles at under command ``u`` V (with the offset)."""
        return self.prm.valve_gain * np.asarray(u, dtype=float) + self.offset

    def command_for(self, p):
        """Command (B, 4) V under which the model settles at pressures ``p`` kPa (inverse of :meth:`steady_pressure`)."""
        return (np.asarray(p, dtype=float) - self.offset) / self.prm.valve_gain
