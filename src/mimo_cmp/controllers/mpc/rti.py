r"""Real-time nonlinear MPC: one Gauss-Newton SQP iteration per sample (the real-time iteration scheme).

The problem
-----------
The same multiple-shooting problem as the converged NMPC (:class:`~mimo_cmp.controllers.mpc.nmpc.NMPC`):
states ``X_0..X_N`` and commands ``U_0..U_{N-1}`` with ``X_0 = x^``, ``X_{j+1} = F(X_j, U_j, d)``
(:class:`~mimo_cmp.controllers.mpc.estimation.PredictionModel`: the head's ``dynamics()``
integrated by the simulator's RK4, smooth flow limit), predicted pressures
``Y_j = C X_j + Cd d``, and the costs and limits of the linear MPC without a terminal cost::

    sum_j |Y_j - r|^2_Q + |U_j - us|^2_R + |U_j - U_{j-1}|^2_S + rho sum(s) + rho2 |s|^2
    u_min <= U_j <= u_max,  |U_j - U_{j-1}| <= du_max            (hard)
    Y_j <= p_max + s_p,  |Y_{i,j} - Y_{i+1,j}| <= dp_max + s_dp     (soft, 10 horizon-wide slacks)

with ``us = Mr r + m0 + Md d`` the model's steady command for ``r`` under ``d``, and ``r``
the closest admissible set pressures (as in the NMPC).

One iteration per sample
------------------------
Each sample is one Gauss-Newton SQP step on this problem (the cost is quadratic in the
outputs and commands, so Gauss-Newton uses its exact Hessian; only the constraint
curvature is dropped), split in two phases:

* **preparation** (after the command of sample ``k`` is applied, before ``y_{k+1}``
  arrives): the estimator's prediction ``x^-_{k+1}``, ``d^-_{k+1}`` and its gain ``L``
  (:class:`~mimo_cmp.controllers.mpc.estimation.ExtendedKalmanFilter`); the previous
  solution shifted by one sample, its first state replaced by ``x^-_{k+1}``; ``F`` and its
  Jacobians at all ``N`` stages in one call of compiled CasADi code
  (:class:`~mimo_cmp.controllers.mpc.estimation.StageEvaluator`); the linearised dynamics,
  with their multiple-shooting gaps, *condensed* onto ``[dx0, dd, U]`` (with move blocking, the
  default: onto the blocks' commands, in one call of compiled C that calls SciPy's ``dgemm`` per
  stage, :mod:`~mimo_cmp.controllers.mpc.kernels`, or the same products from NumPy); the condensed
  QP's Hessian factorised (Cholesky, LAPACK) and the QP transformed into DAQP's
  least-distance form ``min |w|^2 / 2  s.t.  dl <= M w <= du``. Everything the next QP
  needs is then affine in the estimator's correction ``[dx0; dd]`` and the set pressures
  ``r``. The estimator's prediction is one call of generated code as well
  (:class:`~mimo_cmp.controllers.mpc.estimation.FilterStep`), and the whole step runs its
  linear algebra on one BLAS thread (:class:`~mimo_cmp.codegen.SingleThreadedBLAS`: about
  100 x 100 matrices, for which threads cost more than they save);
* **feedback** (when ``y_{k+1}`` arrives; the latency a real head sees): the estimator's
  correction (a prepared gain, then the estimate made physical: no chamber below the
  atmosphere), the bounds ``du, dl`` (one matrix-vector product), DAQP's dual active-set solve
  warm-started from the previous active set (shifted), the first command, the limits.
  Then the full step on the primal trajectory and the next preparation.

On a linear model one such iteration is the linear MPC's QP, so the first move is the
linear MPC's (``tests/test_rti.py``); repeated to convergence at a fixed state the
iterations reach the converged NMPC's solution (the fixed points of SQP are the NLP's KKT
points, whatever the Hessian approximation).

Why DAQP on a least-distance form factorised here: the condensed QP's Hessian and
constraint matrix change every sample, and DAQP's own refactorisation
(``Model.update(H=..., A=...)``) runs its factorisation and ``A R^{-1}`` in plain loops,
about 1 ms at N = 20 on the development machine; the same with LAPACK and BLAS (exploiting
that the slacks' Hessian is diagonal and that the rate and wall rows are differences of
other rows) costs about a tenth of that, and DAQP then solves the least-distance problem
directly (``H = None, f = None``). Measured in ``docs/mpc.md``.

Disturbance hold after a set-point change
-----------------------------------------
With the input (valve offset) disturbance model, the design head's model error during a fast
step is read as a valve offset, which then has to unwind. For ``disturbance_hold`` seconds
after the set pressure of a zone changes (at the first sample: a set pressure away from the
start), the estimator does not correct the disturbance (its Kalman gain rows are not applied, the
covariance follows the gain used, Joseph form) of every zone (``hold_scope = "all"``, the default)
or of the stepped zones only (``"stepped"``); the states are corrected as usual, and after the hold
(and a linear ``disturbance_release``) the filter is the plain EKF again: offset-free as before,
and at a constant set point (every disturbance event) the commands are bit-identical to those
without a hold. That lets the disturbance estimate be faster (:data:`RTI_KF_Q_D`) without the steps
paying for it. Every zone by default, because a step in one zone moves its neighbours through the
walls, and the design head's error in that coupling (its walls +20 %) is a transient of the
neighbours, not a valve offset of theirs: read as one, it has to unwind as well. Measured in
``docs/mpc.md``.

Computation delay
-----------------
A head may apply each command only at the next sample tick (``delay = 1``; the simulator's
``simulate(..., delay=...)``): the command computed at ``k`` then acts from ``k + delay`` on, and the
commands of the samples in between are already on their way. With ``delay`` set, the controller keeps
those pending commands, gives the estimator the command actually applied over each sample (not the one
just computed), and starts the problem from the state ``delay`` samples ahead: the preparation
propagates the estimator's prediction through the pending commands (one compiled stage each) and keeps
the product ``Psi`` of their Jacobians, and the feedback phase maps the estimate's correction through
it (``Psi [dx; dd]``, one product), so the feedback phase costs the same. Uncompensated, one sample of
delay makes the real-time NMPC cycle on the fast chamber 4 (``docs/mpc.md``).

Move blocking
-------------
With ``move_blocking = (n_1, ..., n_b)`` (block lengths in samples, summing to the horizon; default
``"auto"``, :func:`default_move_blocks`: ``(1, 1, 1, 2, 3, 5, 7)`` at 20) the plan holds its command over
each block: ``U = Tu Z`` with ``4 b`` commands ``Z``. The prediction is unchanged (every stage, every
output and wall row); the condensing runs onto ``[dx0, dd, Z]`` directly (``B_j`` of sample ``j`` is added to
the rows of its block's command, so the sensitivities have ``4 b`` command rows, not ``4 N``); the costs are
those of the held plan (``Tu' H Tu``: the rate penalty and the rate limit act only where one block meets
the next); the command bounds are one row per block. The dense linear algebra of the preparation
(Hessian, Cholesky, triangular inverse, the output rows ``Gy R^{-1}``) shrinks with the square to the cube
of ``4 b``, and DAQP's problem with it (266 x 38 instead of 370 x 90 at N = 20); the active set is shifted
by sample (a block takes the rows of the block its second sample was in). Short blocks first keep the next
moves free; the tail's commands only shape the prediction. On a linear model one iteration is the linear
MPC's QP over held plans (``tests/test_rti.py``); on the comparison's suite the closed loop is that without
blocking (``docs/mpc.md``, table ``rti_blocking`` of ``mimo-cmp run mpc_benchmark --rti-only``).
``move_blocking=None`` is the scheme without blocking, bit for bit as before.

Failure handling as in the other MPCs: a QP that DAQP does not solve (after a cold retry
when the warm start was refused) or a plan that breaks a hard limit falls back to the
previous plan shifted by one sample, then hold; ``info.status`` and ``info.fallback`` say
so. The estimator keeps running.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from scipy.linalg import blas as _blas
from scipy.linalg import lapack as _lapack

from mimo_cmp import validation
from mimo_cmp.codegen import SingleThreadedBLAS
from mimo_cmp.units import psi_to_kpa
from mimo_cmp.controllers.base import (
    Capabilities,
    LoopedController,
    LoopedStepInfo,
    MemberStep,
)
from mimo_cmp.controllers.mpc import kernels as _kernels
from mimo_cmp.controllers.mpc.controller import DRIVER_SETTINGS
from mimo_cmp.controllers.mpc.estimation import DisturbanceAdaptation, ExtendedKalmanFilter, PredictionModel
from mimo_cmp.controllers.mpc.formulation import MPCSettings
from mimo_cmp.controllers.mpc.nmpc import (
    DEFAULT_NMPC_DISTURBANCE,
    DEFAULT_SMOOTH_FLOW,
    AdmissibleReferences,
    filter_noise,
)
from mimo_cmp.plants.linear import LinearModel
from mimo_cmp.plants.params import HeadParams, Plant

__all__ = ["DEFAULT_DAQP_SETTINGS", "DEFAULT_DISTURBANCE_HOLD", "DEFAULT_DISTURBANCE_RELEASE", "HOLD_SCOPES", "RTINMPC",
           "RTIStepInfo", "RTI_KF_ADAPT", "RTI_KF_Q_D", "RTI_KF_Q_P", "RTI_MOVE_BLOCKS", "default_move_blocks"]

N_U = 4
N_WALL = 3
N_SLACK = 10
#: DAQP settings of the QP (over DAQP's defaults): those of the linear MPC's DAQP backend
DEFAULT_DAQP_SETTINGS = {"primal_tol": 1e-6, "dual_tol": 1e-12, "iter_limit": 1000}
#: DAQP's infinity
_INF = 1e30
#: the reductions as ufunc methods (a microsecond less each than ndarray.min and friends)
_MIN, _MAX, _SUM = np.minimum.reduce, np.maximum.reduce, np.add.reduce
#: a returned plan that violates a hard limit by more than this is rejected, V
_CHECK_TOL = 1e-2
#: default :attr:`RTINMPC.disturbance_hold` and :attr:`RTINMPC.disturbance_release`, s (``docs/mpc.md``: why)
DEFAULT_DISTURBANCE_HOLD = 0.2
DEFAULT_DISTURBANCE_RELEASE = 0.1
#: which zones' disturbance estimates a set-point step holds (:attr:`RTINMPC.hold_scope`): every zone's, or the
#: stepped zones' only; the default first (``docs/mpc.md``: why)
HOLD_SCOPES = ("all", "stepped")
#: default :attr:`RTINMPC.hold_min_step`, kPa (0.4 psi): a zone's set-point step at least this large starts a hold;
#: smaller steps, and the 0.125 psi stairs of a ramped recipe, do not (their transients are short, and a hold would
#: only delay the correction of the model error)
DEFAULT_HOLD_MIN_STEP = psi_to_kpa(0.4)
#: default ``kf_q_d`` of the real-time NMPC, kPa^2 per sample in pressure units: the converged NMPC's
#: :data:`~mimo_cmp.controllers.mpc.nmpc.NMPC_KF_Q_D`. On the recalibrated head (issue 11) the faster 3.0 chosen
#: on the previous head leaves profile_wall_limit 3.13 s slow with a 0.45 psi wall excess (the valve-offset
#: estimate runs away while the walls saturate); 1.0 gives 0.34 s and no excess, the same steps, and event IAEs
#: 15-23 % higher (supply drop 0.0212, leak 0.0019, pad load 0.0392 psi s; comparison judge, seed 0)
RTI_KF_Q_D = 1.0
#: default :attr:`RTINMPC.kf_adapt`: the estimator's disturbance noise scheduled on its innovations, 2 % of
#: :data:`RTI_KF_Q_D` at rest (0.02 kPa^2 per sample) and all of it on an event. With the plain filter
#: (``kf_adapt=None``, ``kf_q_p`` 1e-3) the sensor's noise reaches the commands (43-54 mV std at rest against the
#: paper's PI's 11-25 mV) and the single-chamber steps' coupling peaks are 1.00 / 1.19 / 0.94 / 1.05x the PI's; with
#: it (and :data:`RTI_KF_Q_P`) 1.00 / 1.00 / 0.92 / 1.00x, the event IAEs 0.73 / 1.28 / 1.29x the better of the PI's
#: and LQI's (supply drop, leak, pad load; comparison judge, seed 0; over noise seeds 0-5: 2 of 24 steps above the
#: PI's, every event IAE within 1.48x; ``docs/mpc.md``, "Quiet at rest, fast on an event")
RTI_KF_ADAPT = DisturbanceAdaptation(quiet_ratio=0.02)
#: default :attr:`RTINMPC.kf_q_p` with :data:`RTI_KF_ADAPT`, kPa^2 per sample: twice the converged NMPC's
#: :data:`~mimo_cmp.controllers.mpc.nmpc.NMPC_KF_Q_P`; with the quiet disturbance the pressure states take more of
#: a slow model error (the membrane's creep after a neighbour's step), and the held zones stay closer to their set
#: pressures (``docs/mpc.md``: the grid it was chosen on)
RTI_KF_Q_P = 2e-3
#: the default move blocks at the registered horizon (20 samples; :func:`default_move_blocks`): 7 blocks, 28 commands
#: in the QP instead of 80. On the comparison's suite every response time is the one without blocking or shorter
#: (chamber 4: 0.11 against 0.15 s with the adaptive filter), the coupling peaks and disturbance IAEs within a few per
#: cent (``docs/mpc.md``, table ``rti_blocking``); with the compiled
#: kernels (:mod:`~mimo_cmp.controllers.mpc.kernels`) that it makes worthwhile, the step costs half as much
RTI_MOVE_BLOCKS = (1, 1, 1, 2, 3, 5, 7)
#: DAQP's constraint-state bits (warm start): active, and active at the lower bound
_ACTIVE, _LOWER = 1, 2


def default_move_blocks(horizon):
    """The default move blocks of a horizon (``move_blocking="auto"``), samples.

    Three single samples (the moves the loop is about to make stay free), then blocks of 2, 3, 5, 8, ...
    samples (each the sum of the two before) while they fit, the rest of the horizon as the last block (merged
    into the one before when it is shorter than that one). At the registered horizon of 20:
    :data:`RTI_MOVE_BLOCKS`.

    Parameters
    ----------
    horizon : int, samples

    Returns
    -------
    tuple of int or None
        Block lengths summing to ``horizon``; ``None`` when they would all be single samples (``horizon <= 4``).
    """
    horizon = validation.positive_int("horizon", horizon)
    blocks, a, b = [1] * min(3, horizon), 1, 2
    while sum(blocks) + b <= horizon:
        blocks.append(b)
        a, b = b, a + b
    rest = horizon - sum(blocks)
    if rest:
        if rest < blocks[-1]:
            blocks[-1] += rest
        else:
            blocks.append(rest)
    return None if all(x == 1 for x in blocks) else tuple(blocks)


def _move_blocks(blocks, horizon):
    """``move_blocking`` resolved against ``horizon``: ``"auto"`` (:func:`default_move_blocks`), ``None`` (a command
    per sample) or positive block lengths (samples) that sum to ``horizon``; all ones is ``None``."""
    if blocks is None:
        return None
    if isinstance(blocks, str):
        if blocks != "auto":
            raise ValueError(f"move_blocking must be 'auto', None or block lengths (samples), got {blocks!r}")
        return default_move_blocks(horizon)
    if not hasattr(blocks, "__iter__"):
        raise TypeError(f"move_blocking must be 'auto', None or a sequence of block lengths (samples), got {blocks!r}")
    out = tuple(validation.positive_int(f"move_blocking[{i}]", b) for i, b in enumerate(blocks))
    if sum(out) != horizon:
        raise ValueError(f"move_blocking {list(out)} covers {sum(out)} samples; the horizon is {horizon}: "
                         f"the block lengths must sum to it")
    return None if all(b == 1 for b in out) else out


@dataclass(frozen=True)
class RTIStepInfo(LoopedStepInfo):
    """:class:`~mimo_cmp.controllers.base.LoopedStepInfo` of the real-time NMPC, with its two phases.

    Attributes
    ----------
    feedback_time : float, s
        Wall time from the measurement to the command (innovation, QP vectors, QP solve,
        limits), summed over the batch: the latency a real head sees.
    preparation_time : float, s
        Wall time of the rest of the step (estimator, full step, shift, sensitivities,
        condensing, factorisation), summed over the batch: done before the next measurement.
    feedback_times, preparation_times : (B,) ndarray, s
        Per batch member.
    """

    feedback_time: float = 0.0
    preparation_time: float = 0.0
    feedback_times: np.ndarray | None = None
    preparation_times: np.ndarray | None = None


class _Member:
    """Per-run state: estimator, linearisation trajectory, prepared QP, last plan, warm start."""

    __slots__ = ("M", "Psi", "St", "Ub", "Xb", "age", "ekf", "kern", "last_qp", "pending", "plan", "prep", "r_adm",
                 "r_key", "r_last", "sense", "settled", "since_change", "slack", "t_feedback", "t_prep", "u_prev",
                 "vented")

    def __init__(self):
        self.plan, self.age, self.sense, self.prep, self.slack = None, 0, None, None, np.nan
        self.pending, self.Psi = None, None  # commands computed but not yet applied (delay); their sensitivity
        self.r_last, self.since_change = None, np.full(N_U, np.inf)
        self.r_key, self.r_adm, self.settled = None, None, False  # the last set pressures (bytes), their targets
        self.vented = None  # the zones whose set pressure is 0 (their disturbance estimates held), or None: none
        self.St = self.M = self.last_qp = None
        self.kern = None  # the compiled kernels bound to this member's arrays (RTINMPC._bind)
        self.t_feedback = self.t_prep = 0.0


class RTINMPC(LoopedController):
    """Real-time iteration NMPC on the head's equations (compiled sensitivities, DAQP), with an EKF.

    Parameters
    ----------
    head : HeadParams or Plant, optional
        The design head (default ``Plant.default().head``); the prediction model unless
        :meth:`design` is given a linear model.
    horizon, q_y, r_u, r_du, du_max, p_max, dp_max, slack_weight, slack_quad :
        As for :class:`~mimo_cmp.controllers.mpc.nmpc.NMPC` (``p_max``, ``dp_max`` in kPa,
        ``du_max`` in V per sample; ``horizon`` in samples). No terminal cost (``terminal``
        is ignored, as by the NMPC).
    disturbance : {"output", "input"}
        Disturbance model of the prediction and the estimator (default
        :data:`~mimo_cmp.controllers.mpc.nmpc.DEFAULT_NMPC_DISTURBANCE`).
    kf_q_x, kf_q_d, kf_r :
        The extended Kalman filter's process noise of the model states, the disturbance's
        random-walk variance *in pressure units* (kPa^2 per sample; for the input model
        divided by the square of the valve gain; default :data:`RTI_KF_Q_D`, with the disturbance hold;
        the converged NMPC's is :data:`~mimo_cmp.controllers.mpc.nmpc.NMPC_KF_Q_D`; with ``kf_adapt`` the
        level on an event) and the measurement noise variance (kPa^2).
    kf_adapt : DisturbanceAdaptation or None
        Schedule each zone's disturbance variance on its innovations, between ``kf_adapt.quiet_ratio kf_q_d`` at
        rest and ``kf_q_d`` on an event (default :data:`RTI_KF_ADAPT`); None: ``kf_q_d`` always.
    kf_q_p : float, kPa^2
        The filter's process noise of the chamber pressures, per sample (default :data:`RTI_KF_Q_P`; the
        converged NMPC's is :data:`~mimo_cmp.controllers.mpc.nmpc.NMPC_KF_Q_P`).
    disturbance_hold : float, s
        After the set pressure of a zone changes, the disturbance estimates of :attr:`hold_scope` are held
        (their Kalman correction not applied; the states are still corrected) for this long, so that the
        model error of a fast transient is not read as a disturbance (default
        :data:`DEFAULT_DISTURBANCE_HOLD`; 0: never held, the plain EKF, ``disturbance_release`` unused).
    hold_scope : {"all", "stepped"}
        Whose disturbance estimate a step holds: every zone's (default; the neighbours' transient through
        the walls is model error too) or only the stepped zones'. Each zone's hold and release are timed from
        the last step of any zone (``"all"``) or of that zone (``"stepped"``).
    disturbance_release : float, s
        After the hold, the correction's weight rises linearly from 0 to 1 over this long
        (default :data:`DEFAULT_DISTURBANCE_RELEASE`).
    hold_min_step : float, kPa
        Smallest change of a zone's set pressure (from one sample to the next; at the first sample:
        from the start pressure) that starts a hold (default :data:`DEFAULT_HOLD_MIN_STEP`, 0.4 psi).
    vent_hold : bool
        Hold the disturbance estimate of every zone whose set pressure is 0 (vented) for as long as it is
        (default True): at the vent the chamber sits at atmospheric pressure whatever its valve's offset, so
        the readings say nothing about it, and a filter that follows their noise opens the valve (a
        disturbance estimate's windup at the physical limit). Its variance grows meanwhile, as an unobserved
        random walk's does (measured over a 30 s vent: 12-15 V^2; the response out of it the same as with the
        variance frozen; ``docs/mpc.md``).
    delay : int, samples
        Computation delay to compensate: the command computed at sample ``k`` reaches the valves at
        ``k + delay`` (a head that applies each command at the next sample tick: 1; the simulator's
        ``simulate(..., delay=...)``). The estimator is then told the commands actually applied, and the
        problem starts from the state predicted ``delay`` samples ahead through the commands already sent
        (module docstring). Default 0: applied at once (the scheme as before, bit for bit).
    move_blocking : "auto", sequence of int (samples), or None
        Block lengths that sum to ``horizon``: the command is held over each block, so the QP has 4 commands
        per block instead of per sample (module docstring, "Move blocking"). Default ``"auto"``:
        :func:`default_move_blocks` of the horizon (:data:`RTI_MOVE_BLOCKS` at 20: 28 commands instead of 80;
        the closed loop of the comparison is the same, ``docs/mpc.md``). ``None`` (or all ones): a command per
        sample, the scheme without blocking. The blocks used are :attr:`blocks`.
    n_substeps : int
        RK4 steps per sample in the prediction.
    smooth_flow : float or None, cm^3/s
        Width of the smooth flow limit in the prediction.
    solver_settings : dict, optional
        DAQP settings over :data:`DEFAULT_DAQP_SETTINGS`.
    dt : float, s
    u_min, u_max : float, V
    """

    name = "nmpc_rti"
    capabilities = Capabilities(batched=False, settings=DRIVER_SETTINGS, cost="moderate")

    def __init__(self, *, head=None, horizon=20, kf_q_p=RTI_KF_Q_P, disturbance_hold=DEFAULT_DISTURBANCE_HOLD,
                 disturbance_release=DEFAULT_DISTURBANCE_RELEASE, hold_scope=HOLD_SCOPES[0],
                 hold_min_step=DEFAULT_HOLD_MIN_STEP, vent_hold=True, delay=0, move_blocking="auto", n_substeps=1,
                 smooth_flow=DEFAULT_SMOOTH_FLOW, kf_adapt=RTI_KF_ADAPT, solver_settings=None, dt=0.01, u_min=0.0,
                 u_max=10.0, **settings):
        super().__init__(dt=dt, u_min=u_min, u_max=u_max)
        self.delay = validation.nonnegative_int("delay", delay)
        self.kf_adapt = DisturbanceAdaptation.check("kf_adapt", kf_adapt)
        self.disturbance_hold = validation.nonnegative("disturbance_hold", disturbance_hold, unit="s")
        self.disturbance_release = validation.nonnegative("disturbance_release", disturbance_release, unit="s")
        self.hold_scope = validation.choice("hold_scope", hold_scope, HOLD_SCOPES)
        self.hold_min_step = validation.positive("hold_min_step", hold_min_step, unit="kPa")
        self.vent_hold = validation.boolean("vent_hold", vent_hold)
        unknown = set(settings) - set(MPCSettings.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown RTI NMPC hyperparameter(s) {sorted(unknown)}; "
                             f"known: {sorted(MPCSettings.__dataclass_fields__)}")
        settings.setdefault("disturbance", DEFAULT_NMPC_DISTURBANCE)
        settings.setdefault("kf_q_d", RTI_KF_Q_D)
        self.settings = MPCSettings(horizon=horizon, **settings)
        self.blocks = _move_blocks(move_blocking, self.settings.horizon)
        self.move_blocking = move_blocking if isinstance(move_blocking, str) or self.blocks is None else self.blocks
        self.kf_q_p = validation.nonnegative("kf_q_p", kf_q_p, unit="kPa^2")
        if head is None:
            head = Plant.default().head
        self.head = head.head if isinstance(head, Plant) else head
        if not isinstance(self.head, HeadParams):
            raise TypeError(f"head must be a HeadParams or a Plant, got {type(head).__name__}")
        self.n_substeps = validation.positive_int("n_substeps", n_substeps)
        if smooth_flow is not None:
            smooth_flow = validation.positive("smooth_flow", smooth_flow, unit="cm^3/s")
        self.smooth_flow = smooth_flow
        solver_settings = dict(solver_settings or {})
        unknown = set(solver_settings) - {"primal_tol", "dual_tol", "iter_limit", "zero_tol", "pivot_tol",
                                          "progress_tol", "cycle_tol"}
        if unknown:
            raise ValueError(f"unknown DAQP setting(s) {sorted(unknown)}")
        self.solver_settings = {**DEFAULT_DAQP_SETTINGS, **solver_settings}
        self.model = None
        self._refs = AdmissibleReferences(self.settings)
        self._blas = SingleThreadedBLAS()

    # --- contract --------------------------------------------------------------------
    @classmethod
    def hyperparameter_names(cls) -> tuple:
        """The constructor's keyword arguments, and the fields of :class:`MPCSettings` it takes as ``**settings``."""
        own = super().hyperparameter_names()
        return own + tuple(f for f in MPCSettings.__dataclass_fields__ if f not in own)

    def hyperparameters(self):
        return {"head": self.head, "horizon": self.settings.horizon, "kf_q_p": self.kf_q_p,
                "disturbance_hold": self.disturbance_hold, "disturbance_release": self.disturbance_release,
                "hold_scope": self.hold_scope, "hold_min_step": self.hold_min_step, "vent_hold": self.vent_hold,
                "delay": self.delay,
                "move_blocking": self.move_blocking, "n_substeps": self.n_substeps,
                "smooth_flow": self.smooth_flow, "kf_adapt": self.kf_adapt,
                "solver_settings": dict(self.solver_settings), "dt": self.dt,
                "u_min": self.u_min, "u_max": self.u_max,
                **{k: v for k, v in self.settings.to_dict().items() if k != "horizon"}}

    def design_info(self) -> dict:
        if self.model is None:
            return {}
        return {"scheme": "real-time iteration: one Gauss-Newton SQP step per sample, multiple shooting, condensed",
                "prediction": self.model.describe(), "qp": "DAQP on the least-distance form (LAPACK factorisation)",
                "decision_commands": "one per sample" if self.blocks is None else
                                     f"one per block of {list(self.blocks)} samples",
                "estimator": "extended Kalman filter, disturbance model " + self.settings.disturbance,
                "estimator_adaptation": "none (kf_q_d always)" if self.kf_adapt is None else self.kf_adapt.to_dict(),
                "disturbance_hold": {"hold_s": self.disturbance_hold, "release_s": self.disturbance_release,
                                     "scope": self.hold_scope, "min_step_kpa": self.hold_min_step,
                                     "vented_zones": self.vent_hold},
                "sensitivities": self._eval.describe(),
                "condensing": ("BLAS products per stage (NumPy)" if not self._blocked else
                               _kernels.describe(self._condense, self._prepk)),
                "estimator_sensitivities": self.model.evaluator(1).describe(),
                "estimator_prediction": self.model.filter_step().describe(),
                "blas": "one thread per step (OpenBLAS thread-local setting)" if self._blas.active else
                        "as configured (no OpenBLAS thread setting found)"}

    def _designed(self) -> bool:
        return self.model is not None

    def design(self, model=None):
        """Build the prediction model (the head, or a given ``LinearModel``), compile the sensitivities.

        Parameters
        ----------
        model : LinearModel, optional
            Predict with this linear model instead of the head (used to check the scheme
            against the linear MPC); ``None``: the head's equations.
        """
        s = self.settings
        if model is None:
            self.model = PredictionModel.head(self.head, dt=self.dt, n_substeps=self.n_substeps,
                                              smooth_flow=self.smooth_flow, disturbance=s.disturbance)
        elif isinstance(model, LinearModel):
            self.model = PredictionModel.linear(model, dt=self.dt, disturbance=s.disturbance)
        else:
            raise TypeError(f"model must be None (the head) or a LinearModel, got {type(model).__name__}")
        pm = self.model
        N, nx = s.horizon, pm.nx
        nUf = N_U * N  # the commands of the trajectory
        blocks = self.blocks
        nb = N if blocks is None else len(blocks)
        nU = N_U * nb  # the QP's commands: one per block (move blocking) or per sample
        self._N, self._nx, self._nU, self._n = N, nx, nU, nU + N_SLACK
        # move blocking: U = Tu Z (Tu: (nUf, nU), ones); the sample each block starts at, the block of each sample
        self._blocked = nb < N
        self._blk_of_sample = np.repeat(np.arange(nb), blocks) if self._blocked else np.arange(N)
        self._blk_starts = np.flatnonzero(np.diff(np.concatenate([[-1], self._blk_of_sample])))
        Tu = np.kron(np.eye(nb)[self._blk_of_sample], np.eye(N_U)) if self._blocked else None
        self._TuT = np.ascontiguousarray(Tu.T) if self._blocked else None
        self._eval = pm.evaluator(N)
        pm.evaluator(1)  # the estimator's start, compiled now rather than at the first step
        pm.filter_step()  # the estimator's prediction, likewise
        q, ru, rdu = (np.asarray(v, dtype=float) for v in (s.q_y, s.r_u, s.r_du))
        self._qb = np.tile(q, N)
        self._rb = np.tile(ru, N)
        Dm = np.eye(nUf) - np.eye(nUf, k=-N_U)  # Delta U = Dm U - [u_prev; 0]
        HU = 2.0 * (np.diag(self._rb) + Dm.T @ (np.tile(rdu, N)[:, None] * Dm))
        self._HU_const = np.asfortranarray(HU if Tu is None else Tu.T @ HU @ Tu)
        self._sqrt_qb = np.sqrt(self._qb)
        self._qb2 = (2.0 * self._qb)[:, None]
        self._C_first = bool(np.array_equal(pm.C, np.eye(N_U, nx)))
        self._DmS_first = 2.0 * (Dm.T[:, :N_U] * rdu[None, :])  # 2 Dm' Sb E: the u_prev term of the gradient
        if Tu is not None:
            self._DmS_first = Tu.T @ self._DmS_first
        Mr, m0, Md = pm.steady_maps()
        self._tMr, self._tm0, self._tMd = np.tile(Mr, (N, 1)), np.tile(m0, N), np.tile(Md, (N, 1))
        self._T4 = np.tile(np.eye(N_U), (N, 1))
        self._tCd = np.tile(pm.Cd, (N, 1))
        self._sigma = np.sqrt(2.0 * s.slack_quad)
        self._w = nx + N_U + 1 + nU  # columns of the condensed sensitivities [dx0, dd, 1, U (per block)]
        # row layout of the least-distance problem: bounds (n), rate (4 per block), p (4N), dp_hi (3N), dp_lo (3N)
        n, nY = self._n, N_U * N
        o = {"bounds": 0, "rate": n, "p": n + nU, "dp_hi": n + nU + nY, "dp_lo": n + nU + nY + N_WALL * N}
        self._rows = o
        self._m = n + nU + nY + 2 * N_WALL * N
        m = self._m
        # constant parts of the bounds (before the M v shift); infinite entries stay at +-_INF
        lo, hi = np.full(m, -_INF), np.full(m, _INF)
        lo[:nU], hi[:nU] = self.u_min, self.u_max
        lo[nU:n] = 0.0
        lo[o["rate"]:o["p"]], hi[o["rate"]:o["p"]] = -s.du_max, s.du_max
        hi[o["p"]:o["dp_hi"]] = s.p_max
        hi[o["dp_hi"]:o["dp_lo"]] = s.dp_max
        lo[o["dp_lo"]:] = -s.dp_max
        self._lo0, self._hi0 = lo, hi
        self._lo_inf, self._hi_inf = lo <= -_INF, hi >= _INF
        # slack columns of the rows, divided by sigma (the slacks' Cholesky factor): constant
        Ms = np.zeros((m, N_SLACK))
        Ms[nU:n] = np.eye(N_SLACK) / self._sigma
        Ms[o["p"]:o["dp_hi"], 0:4] = -np.tile(np.eye(N_U), (N, 1)) / self._sigma
        Ms[o["dp_hi"]:o["dp_lo"], 4:7] = -np.tile(np.eye(N_WALL), (N, 1)) / self._sigma
        Ms[o["dp_lo"]:, 7:10] = np.tile(np.eye(N_WALL), (N, 1)) / self._sigma
        self._Ms = Ms
        self._vS = np.full(N_SLACK, s.slack_weight) / self._sigma  # R^{-T} g for the slacks (constant)
        self._MsvS = self._Ms @ self._vS
        self._rb2 = 2.0 * self._rb
        self._rb2tMd = self._rb2[:, None] * self._tMd
        self._Gr_const = -self._rb2[:, None] * self._tMr
        if Tu is not None:
            self._rb2tMd, self._Gr_const = Tu.T @ self._rb2tMd, Tu.T @ self._Gr_const
        # [v; du; dl] before the per-step terms: the constant bounds, +-inf rows fixed
        tmpl = np.zeros((nU + 2 * m, 1 + nx + 2 * N_U))
        tmpl[nU:nU + m, 0] = hi
        tmpl[nU + m:, 0] = lo
        self._out_template = tmpl
        inf_rows = np.concatenate([nU + np.flatnonzero(self._hi_inf), nU + m + np.flatnonzero(self._lo_inf)])
        self._inf_rows = inf_rows
        self._inf_values = np.zeros((inf_rows.size, 1 + nx + 2 * N_U))
        self._inf_values[:, 0] = np.concatenate([np.full(int(self._hi_inf.sum()), _INF),
                                                 np.full(int(self._lo_inf.sum()), -_INF)])
        self._shift_rows = self._row_shift()
        self._prepk = None  # the compiled rest of the preparation (move blocking, C = [I 0]; set below)
        # condensing: the additive rows [dd; 1] per stage, and where B_j' goes in the (N + 1, w, nx) sensitivities
        self._E = np.zeros((N, N_U + 1, nx))
        j, r, col = np.meshgrid(np.arange(N), np.arange(N_U), np.arange(nx), indexing="ij")  # the samples' U_j
        self._St_B = ((j + 1) * self._w * nx + (nx + N_U + 1 + N_U * j + r) * nx + col).ravel()
        # blocked: the rows of St[j] in use at sample j, up to those of its block's command (the later ones are zero),
        # and where each stage's B_j' goes (the rows of its block's command in St[j + 1])
        self._blk_rows = [nx + N_U + 1 + N_U * (int(b) + 1) for b in self._blk_of_sample]
        self._St_Bb = ((j + 1) * self._w * nx + (nx + N_U + 1 + N_U * self._blk_of_sample[j] + r) * nx + col).ravel()
        self._condense = (_kernels.condenser(N, nx, self._w, nx + N_U + 1, self._blk_rows, self._blk_of_sample)
                          if self._blocked else None)
        if self._condense is not None and self._C_first:
            dims = [N, nx, self._w, nU, 1 + nx + 2 * N_U, m, n, nY, o["rate"], o["p"], o["dp_hi"], o["dp_lo"],
                    self._inf_rows.size, nUf]
            consts = {"Cd": pm.Cd, "y_off": pm.y_off, "sqrt_qb": self._sqrt_qb, "qb2": self._qb2.ravel(),
                      "HU_const": self._HU_const, "TuT": self._TuT, "rb2": self._rb2, "tm0": self._tm0,
                      "tMd": self._tMd, "DmS_first": self._DmS_first, "rb2tMd": self._rb2tMd,
                      "Gr_const": self._Gr_const, "MsvS": self._MsvS, "template": self._out_template,
                      "inf_values": self._inf_values[:, 0]}
            self._prepk = _kernels.preparer(dims, consts, self._inf_rows)
        self._finish = None
        if self._prepk is not None:
            self._finish = _kernels.finisher([nU, N_SLACK, N, nx, self._w, m, nx + N_U, nU // N_U], self._vS,
                                             self._sigma, self._shift_rows, self._blk_of_sample,
                                             [self.u_min, self.u_max, s.du_max, _CHECK_TOL])
        self._members = []
        return self

    def _row_shift(self):
        """Row indices that shift the active set of the least-distance problem by one sample."""
        N, nU, n = self._N, self._nU, self._n
        stages = np.minimum(np.arange(N) + 1, N - 1)  # stage j takes stage j + 1's rows, the last its own
        cmds = self._blk_of_sample[np.minimum(self._blk_starts + 1, N - 1)]  # a block: the block its 2nd sample was in

        def rows(offset, w, src):
            return np.arange(offset, offset + src.size * w).reshape(src.size, w)[src].ravel()

        o = self._rows
        return np.concatenate([rows(0, N_U, cmds), np.arange(nU, n), rows(o["rate"], N_U, cmds),
                               rows(o["p"], N_U, stages), rows(o["dp_hi"], N_WALL, stages),
                               rows(o["dp_lo"], N_WALL, stages)])

    # --- members ---------------------------------------------------------------------
    def _new_filter(self):
        s = self.settings
        q_x, q_d = filter_noise(self.model, s, self.kf_q_p)
        return ExtendedKalmanFilter(self.model, q_x=q_x, q_d=q_d, r=s.kf_r, adapt=self.kf_adapt)

    def _init_member(self, b, y):
        y0, u0 = self._member_start(b, y)
        m = _Member()
        t0 = time.perf_counter()
        m.ekf = self._new_filter()
        m.ekf.start(y0, u0)
        if self.delay:  # what the valves get over the first samples: the start command (as the simulator does)
            m.pending = deque(np.array(u0, dtype=float) for _ in range(self.delay))
        N = self._N
        m.Xb = np.tile(m.ekf.x_prior, (N + 1, 1))
        m.Ub = np.tile(u0, (N, 1))
        m.u_prev = np.array(u0, dtype=float)
        self._prepare_safely(m)
        m.t_prep = time.perf_counter() - t0
        return m

    def step(self, y, r):
        """One sample (see :meth:`~mimo_cmp.controllers.base.Controller.step`), its linear algebra on one BLAS
        thread (:class:`~mimo_cmp.codegen.SingleThreadedBLAS`: the matrices are small, and threads cost more than
        they save)."""
        with self._blas:
            u = super().step(y, r)
        fb = np.array([m.t_feedback for m in self._members])
        pr = np.array([m.t_prep for m in self._members])
        info = object.__new__(RTIStepInfo)  # the base's info and the two phases, without the dataclass's checks
        info.__dict__.update(self._info.__dict__)
        info.__dict__.update(feedback_time=float(fb.sum()), preparation_time=float(pr.sum()), feedback_times=fb,
                             preparation_times=pr)
        self._info = info
        return u

    # --- preparation -------------------------------------------------------------------
    def _prepare_safely(self, m):
        """:meth:`_prepare`; if it fails (a Hessian that is not positive definite, non-finite sensitivities
        far outside the model's range), the next sample falls back (status ``"error"``) and the trajectory is
        restarted from the estimate held."""
        try:
            self._prepare(m)
            ok = np.isfinite(m.prep["c0"]).all() and np.isfinite(m.prep["Cp"]).all()
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            ok = False
        if not ok:
            m.prep, m.sense, m.Psi = None, None, None
            m.Xb[:] = m.ekf.x_prior  # (in place: the kernels stay bound to the member's arrays)
            m.Ub[:] = m.u_prev

    def _prepare(self, m):
        """Linearise along ``m.Xb, m.Ub`` (first state: the estimator's prediction), condense, factorise.

        With move blocking and a C compiler, the condensing (with the stages' additive rows) and the rest
        are one call of compiled C each (:mod:`~mimo_cmp.controllers.mpc.kernels`); otherwise NumPy
        (:meth:`_condense_numpy`, :meth:`_prepare_numpy`): the same numbers to rounding."""
        N, nx, nU, w = self._N, self._nx, self._nU, self._w
        pm = self.model
        ekf = m.ekf
        Xb, Ub = m.Xb, m.Ub
        if self.delay:
            Xb[0], m.Psi = self._ahead(m)
        else:
            Xb[0] = ekf.x_prior
        db = ekf.d_prior
        # condensed sensitivities, transposed: X_j - Xb_j = St[j]' [dx0; dd; 1; U] (multiple-shooting gaps included)
        if m.St is None:
            m.St = np.zeros((N + 1, w, nx))
            m.St[0, :nx] = np.eye(nx)
            m.M = np.zeros((self._m, self._n))
            m.M[:, nU:] = self._Ms
        St = m.St
        k = m.kern
        if k is None or k.Xb is not Xb or k.Ub is not Ub:  # (re)bound when the member's arrays were replaced
            k = m.kern = self._bind(m)
        if k is not None:  # blocked, compiled: the sensitivities, the condensing and the rest, three calls
            self._eval.run(Xb[:N], Ub + db if pm.disturbance == "input" else Ub)
            k.condense()
            k.db[:] = db
            k.up[:] = m.u_prev
            rc = k.prepare()
            if rc:
                raise np.linalg.LinAlgError("condensed Hessian not positive definite (compiled preparation)" if rc == 1
                                            else "Cholesky factor singular (compiled preparation)")
            m.prep = k.prep
            return
        Fx, A, B = self._eval.evaluate(Xb[:N], Ub + db if pm.disturbance == "input" else Ub)
        self._condense_numpy(St, Fx, A, B, Xb, Ub)
        self._prepare_numpy(m, St, Xb, db)

    def _bind(self, m):
        """The compiled kernels bound to member ``m``'s arrays, with its buffers (``None``: no kernels here).

        The member's ``St``, ``M``, ``Xb`` and ``Ub`` are read and written in place; the QP data (``c0``, ``Cp``,
        ``RUi``) and the plan are the member's buffers, overwritten every sample (``m.prep`` is this sample's)."""
        if self._prepk is None or self._finish is None or self._condense is None or self._eval.buffers is None:
            return None
        N, nU, mr = self._N, self._nU, self._m
        k = SimpleNamespace(Xb=m.Xb, Ub=m.Ub, db=np.zeros(N_U), up=np.zeros(N_U), up_fin=np.zeros(N_U),
                            c0=np.empty(nU + 2 * mr), Cp=np.empty((nU + 2 * mr, self._nx + 2 * N_U)),
                            RUi=np.zeros((nU, nU)), wsol=np.zeros(self._n), lam=np.zeros(mr), vU=np.zeros(nU),
                            xi=np.zeros(self._nx + N_U), U=np.zeros((N, N_U)), sense=np.zeros(mr, dtype=np.intc))
        Fx, J = self._eval.buffers
        try:
            k.condense = self._condense.bind(m.St, m.Xb, m.Ub, Fx, J, self.model.disturbance == "input")
            k.prepare = self._prepk.bind(m.St, m.Xb, k.db, k.up, m.M, k.c0, k.Cp, k.RUi)
            k.finish = self._finish.bind(k.wsol, k.vU, k.RUi, k.xi, m.St, m.Xb, m.Ub, k.lam, k.up_fin, k.U, k.sense)
        except ValueError:  # arrays of another layout (not made here): NumPy
            return None
        k.prep = {"M": m.M, "c0": k.c0, "Cp": k.Cp, "RUi": k.RUi, "RUi4": k.RUi[:N_U], "split": (nU, nU + mr)}
        return k

    def _condense_numpy(self, St, Fx, A, B, Xb, Ub):
        """The condensing in NumPy (a command per sample; or blocked without the compiled kernel)."""
        N, nx = self._N, self._nx
        cu = nx + N_U + 1
        pm = self.model
        AT = A.transpose(0, 2, 1)
        BT = B.transpose(0, 2, 1)
        # the rows [dd; 1] of each stage's additive term (B_j' for the input model, the gap c_j'), all stages at once
        E = self._E
        if pm.disturbance == "input":
            E[:, :N_U] = BT
        np.subtract(Fx, Xb[1:], out=E[:, N_U])
        E[:, N_U] -= np.matmul(B, Ub[:, :, None])[:, :, 0]
        if not self._blocked:
            St.reshape(-1)[self._St_B] = BT.reshape(-1)  # the rows of U_j in St[j + 1]: B_j' (not touched below)
            for j in range(N):  # St[j + 1][:k] = St[j][:k] A_j' + [0; E_j; 0]
                nxt = St[j + 1]
                np.matmul(St[j, :cu + N_U * j], AT[j], out=nxt[:cu + N_U * j])
                nxt[nx:cu] += E[j]
        else:  # onto the blocks' commands: U_j is Z_b of the block b of sample j (its rows zero before j)
            # St[j + 1][:k] = St[j][:k] A_j' + Add_j, Add_j: E_j in the rows [dd; 1], B_j' in the rows of Z_b. The
            # additive terms of every stage are written first (St[1:] zeroed but for them), then one BLAS call per
            # stage adds the product: in Fortran order St[j + 1]' = A_j St[j]' + St[j + 1]' (dgemm, beta = 1)
            # (mimo_cmp.controllers.mpc.kernels.condense_numpy; the compiled kernel in _prepare: the same bits)
            _kernels.condense_numpy(St, A, B, E, self._blk_rows, self._blk_of_sample, cu, self._St_Bb)

    def _prepare_numpy(self, m, St, Xb, db):
        """From the condensed sensitivities to the least-distance problem, in NumPy (``m.prep``)."""
        N, nx, nU, w = self._N, self._nx, self._nU, self._w
        c1, cu = nx + N_U, nx + N_U + 1
        pm = self.model
        # predicted outputs Y = y0c + Fxi [dx0; dd] + Gy U
        if self._C_first:  # C = [I 0] (the head's pressures): the first columns, no product
            Sy = St[1:, :, :N_U].transpose(0, 2, 1).reshape(N * N_U, w)
        else:
            Sy = np.matmul(St[1:], pm.C.T).transpose(0, 2, 1).reshape(N * N_U, w)
        Sy[:, nx:c1] += self._tCd
        y0c = (Xb[1:] @ pm.C.T + (pm.Cd @ db + pm.y_off)).ravel()
        y0c += Sy[:, c1]
        Fe = Sy[:, :c1]  # outputs per unit change of the estimate [dx0; dd]
        Gy = Sy[:, cu:]
        # Hessian (upper triangle, BLAS syrk) and gradient of the commands; the slacks' part is constant
        HU = _blas.dsyrk(2.0, Gy * self._sqrt_qb[:, None], beta=1.0, c=self._HU_const, trans=1, lower=0)
        GQ2 = self._qb2 * Gy
        ne = c1  # columns of the estimate's change
        g = np.empty((nU, 1 + ne + N_U))
        tr = self._rb2 * (self._tm0 + self._tMd @ db)  # the command target's term, per sample
        g[:, 0] = y0c @ GQ2 - (tr if self._TuT is None else self._TuT @ tr) - self._DmS_first @ m.u_prev
        g[:, 1:1 + ne] = GQ2.T @ Fe
        g[:, 1 + nx:1 + ne] -= self._rb2tMd
        g[:, 1 + ne:] = self._Gr_const - GQ2.T @ self._T4
        # factorise HU = RU' RU (LAPACK); the least-distance variables are w = R z + R^{-T} g
        RU, info = _lapack.dpotrf(HU, lower=0, clean=1, overwrite_a=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"condensed Hessian not positive definite (dpotrf info {info})")
        RUi, info = _lapack.dtrtri(RU, lower=0, overwrite_c=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"Cholesky factor singular (dtrtri info {info})")
        o = self._rows
        M = m.M
        MU = M[:, :nU]
        MU[:nU] = RUi
        rate = MU[o["rate"]:o["p"]]
        rate[:N_U] = RUi[:N_U]
        np.subtract(RUi[N_U:], RUi[:-N_U], out=rate[N_U:])
        P = _blas.dtrmm(1.0, RUi, Gy, side=1, lower=0)  # Gy RU^{-1}: the output rows
        MU[o["p"]:o["dp_hi"]] = P
        Pw = P.reshape(N, N_U, nU)  # (per stage, outputs, commands)
        np.subtract(Pw[:, :3], Pw[:, 1:], out=MU[o["dp_hi"]:o["dp_lo"]].reshape(N, N_WALL, nU))
        MU[o["dp_lo"]:] = MU[o["dp_hi"]:o["dp_lo"]]
        # v = R^{-T} g; M v by the rows' structure; the rows' own bounds move with u_prev and y0c + Fe e
        V = RUi.T @ g
        RV = RUi @ V
        PV = Gy @ RV  # = P V
        out = self._out_template.copy()  # [v (nU); du (m); dl (m)] x [1, [dx0; dd] (nx + 4), r (4)]
        i1, i2 = nU, nU + self._m
        out[:nU] = V
        Y = np.empty((N * N_U, 1 + ne + N_U))  # rows p: P V - [y0c, Fe, 0]
        np.subtract(PV[:, :1 + ne], np.column_stack([y0c, Fe]), out=Y[:, :1 + ne])
        Y[:, 1 + ne:] = PV[:, 1 + ne:]
        Yw = Y.reshape(N, N_U, -1)
        dY = (Yw[:, :3] - Yw[:, 1:]).reshape(N * N_WALL, -1)
        MVd = np.empty((self._m, 1 + ne + N_U))
        MVd[:nU] = RV
        MVd[nU:self._n] = 0.0
        rv = MVd[o["rate"]:o["p"]]
        rv[:N_U] = RV[:N_U]
        np.subtract(RV[N_U:], RV[:-N_U], out=rv[N_U:])
        MVd[o["p"]:o["dp_hi"]] = Y
        MVd[o["dp_hi"]:o["dp_lo"]] = dY
        MVd[o["dp_lo"]:] = dY
        MVd[:, 0] += self._MsvS
        out[i1:i2] += MVd
        out[i2:] += MVd
        out[i1 + o["rate"]:i1 + o["rate"] + N_U, 0] += m.u_prev
        out[i2 + o["rate"]:i2 + o["rate"] + N_U, 0] += m.u_prev
        out[self._inf_rows] = self._inf_values
        m.prep = {"M": M, "c0": np.ascontiguousarray(out[:, 0]), "Cp": np.ascontiguousarray(out[:, 1:]),
                  "RUi": RUi, "RUi4": np.ascontiguousarray(RUi[:N_U]), "split": (i1, i2)}

    def _ahead(self, m):
        """The state :attr:`delay` samples after the estimator's prediction, through the pending commands, and
        ``Psi`` ((nx + 4) x (nx + 4)): its sensitivity to the prediction ``[x; d]`` (the disturbance held; each
        stage :meth:`~mimo_cmp.controllers.mpc.estimation.ExtendedKalmanFilter.transition`)."""
        x, d = m.ekf.x_prior, m.ekf.d_prior
        Psi = np.eye(self._nx + N_U)
        for u in m.pending:
            z, Az = m.ekf.transition(x, u, d)
            Psi = Az @ Psi
            x = z[:self._nx]
        return x, Psi

    # --- one sample ----------------------------------------------------------------------
    def _solve_ldp(self, m, du, dl):
        """DAQP on the prepared least-distance problem, warm-started; ``(w, lam, status, iterations)``."""
        import daqp

        M = m.prep["M"]
        tries = [m.sense, None] if m.sense is not None else [None]
        status, iters = "error", 0
        for sense in tries:
            try:
                args = (None, None, M, du, dl) if sense is None else (None, None, M, du, dl, sense.copy())
                w, _, flag, info = daqp.solve(*args, **self.solver_settings)
            except Exception:  # noqa: BLE001 - a solver crash must not stop the loop
                flag, info = -100, {}
            iters += int(info.get("iterations", 0))
            if flag in (1, 2):
                return np.asarray(w), np.asarray(info["lam"]), "ok", iters
            status = "infeasible" if flag == -1 else "max_iter" if flag == -4 else "error"
        return None, None, status, iters

    def _step_member(self, m, y, r):
        t0 = time.perf_counter()
        s = self.settings
        N, nU = self._N, self._nU
        prep = m.prep
        ekf = m.ekf
        # --- feedback: innovation, QP vectors, solve, first command
        x_prior, d_prior = ekf.x_prior, ekf.d_prior
        key = r.tobytes()
        same = key == m.r_key  # the set pressures of the last sample (the usual case): their targets again
        if not same:
            r_adm, clipped = self._refs(r)
            m.r_key, m.r_adm = key, (np.array(r_adm), clipped)
        r_adm, clipped = m.r_adm
        weight = self._disturbance_weight(m, r_adm, same)
        # the gain was computed in the preparation; the estimate made physical
        x_hat, d_hat = ekf.correct(y, disturbance_weight=weight)
        xi = np.concatenate([x_hat - x_prior, d_hat - d_prior])
        if self.delay and m.Psi is not None:  # the correction carried to the problem's first state, delay ahead
            xi = m.Psi @ xi
        if prep is None:  # the preparation failed (see _prepare_safely): no QP this sample
            wsol, lam, status, iters, vU = None, None, "error", 0, None
        else:
            vec = prep["Cp"] @ np.concatenate([xi, r_adm])
            vec += prep["c0"]
            i1, i2 = prep["split"]
            vU, du, dl = vec[:nU], vec[i1:i2], vec[i2:]
            m.last_qp = (prep, vU, du, dl)  # this sample's QP (replayed by mimo_cmp.evaluation.mpc_speed.rti_qp_table)
            wsol, lam, status, iters = self._solve_ldp(m, du, dl)
        fallback = status != "ok"
        if not fallback:
            u = prep["RUi4"] @ (wsol[:nU] - vU)
            if not math.isfinite(_SUM(u)):  # a NaN or an infinity anywhere (or an overflow: garbage too)
                fallback, status = True, "invalid_solution"
        if fallback:
            if m.plan is not None and m.age + 1 < N:
                m.age += 1
                u = m.plan[m.age]
            else:
                m.plan = None
                u = m.u_prev
        u = np.minimum(np.maximum(u, m.u_prev - s.du_max), m.u_prev + s.du_max)
        u = np.minimum(np.maximum(u, self.u_min), self.u_max)
        t1 = time.perf_counter()
        # --- preparation of the next sample
        slack = np.nan
        k = m.kern
        if not fallback and k is not None and prep is k.prep and k.Xb is m.Xb and k.Ub is m.Ub:
            # the plan, its limits, the full step and the shift in one call of compiled C (kernels.finisher)
            k.wsol[:] = wsol
            k.lam[:] = lam
            k.vU[:] = vU
            k.xi[:] = xi
            k.up_fin[:] = m.u_prev
            if k.finish():
                fallback, status = True, "invalid_solution"
            else:
                m.plan, m.sense, m.age = k.U, k.sense, 0
                slack = self._finish.slack
        elif not fallback:
            z = prep["RUi"] @ (wsol[:nU] - vU)
            Z = z.reshape(-1, N_U)  # per block (move blocking) or per sample
            slack_v = (wsol[nU:] - self._vS) / self._sigma
            if not self._valid(Z, m.u_prev):
                fallback, status = True, "invalid_solution"
            else:
                U = Z[self._blk_of_sample] if self._blocked else Z  # each block's command over its samples
                X = m.Xb + np.concatenate([xi, [1.0], z]) @ m.St  # (N + 1, nx)
                m.plan, m.age = U, 0
                slack = float(max(slack_v.max(), 0.0))
                Xb, Ub = m.Xb, m.Ub  # the trajectory shifted by one sample, the last stage repeated (in place)
                Xb[:-1], Xb[-1] = X[1:], X[-1]
                Ub[:-1], Ub[-1] = U[1:], U[-1]
                act = lam != 0.0
                sense = np.where(act, _ACTIVE, 0) | np.where(lam < 0.0, _LOWER, 0)
                m.sense = sense[self._shift_rows].astype(np.intc)
        if fallback:
            m.sense = None
            m.Xb[:-1] = m.Xb[1:]  # shifted by one sample, the last stage repeated (in place, as above)
            m.Ub[:-1] = m.Ub[1:]
        if self.delay:  # the valves get the oldest pending command this sample; u joins the queue
            m.pending.append(u)
            ekf.predict(m.pending.popleft())
        else:
            ekf.predict(u)
        m.u_prev = u
        self._prepare_safely(m)
        t2 = time.perf_counter()
        m.t_feedback, m.t_prep = t1 - t0, t2 - t1
        return MemberStep(u, status, fallback, iters, t2 - t0, slack, clipped)

    def _disturbance_weight(self, m, r_adm, same=False):
        """:meth:`_hold_weight`, and 0 for every zone whose set pressure is 0 (:attr:`vent_hold`)."""
        w = self._hold_weight(m, r_adm, same)
        if not same and self.vent_hold:
            vented = r_adm <= 0.0
            m.vented = vented if vented.any() else None
        if m.vented is None:
            return w
        return np.where(m.vented, 0.0, w)

    def _hold_weight(self, m, r_adm, same=False):
        """Weight of each zone's disturbance correction this sample: 0 for :attr:`disturbance_hold` s after the
        zone's set pressure (:attr:`hold_scope` ``"stepped"``) or any zone's (``"all"``) steps by
        :attr:`hold_min_step` or more, then rising linearly to 1 over :attr:`disturbance_release` s.
        ``same``: the set pressures are the last sample's (no zone changes)."""
        if self.disturbance_hold == 0.0:  # no hold, no release: the plain EKF
            return 1.0
        if same and m.settled:  # no change, and every zone past its release (by more than a sample): weight 1
            m.since_change += self.dt
            return 1.0
        if m.r_last is None:  # the first sample: a step where the set pressures are away from the start
            changed = np.abs(r_adm - self.model.output(m.ekf.x_prior, m.ekf.d_prior)) >= self.hold_min_step
        else:
            changed = np.abs(r_adm - m.r_last) >= self.hold_min_step
        m.r_last = r_adm.copy()
        if self.hold_scope == "all" and changed.any():
            changed[:] = True  # a step anywhere: every zone's transient is the design head's model error
        m.since_change[changed] = 0.0
        t = m.since_change.copy()
        m.since_change += self.dt
        m.settled = bool(t.min() > self.disturbance_hold + self.disturbance_release + self.dt)
        ramp = (t - self.disturbance_hold + self.dt) / (self.disturbance_release + self.dt)
        return np.clip(np.where(t < self.disturbance_hold, 0.0, ramp), 0.0, 1.0)

    def _valid(self, U, u_prev):
        """The plan ``U`` (its commands per sample or per block: the same limits) respects the command and rate
        limits (to :data:`_CHECK_TOL`) and is finite (a NaN or an infinity fails every comparison below)."""
        lo, hi = _MIN(U, axis=None), _MAX(U, axis=None)
        if not (lo >= self.u_min - _CHECK_TOL and hi <= self.u_max + _CHECK_TOL):
            return False
        return bool(_MAX(np.abs(np.diff(U, axis=0, prepend=u_prev[None, :])), axis=None)
                    <= self.settings.du_max + _CHECK_TOL)

    # --- iterations at a fixed state (tests, accuracy reference) -----------------------------
    def iterate(self, x0, d, u_prev, r, *, iterations=1, guess=None, tol=0.0, step_size=1.0):
        """Real-time iterations at a fixed state, without the estimator (for accuracy checks).

        Each iteration linearises at the current trajectory (first state ``x0``), solves the
        QP and takes the full step, exactly as a sample does.

        Parameters
        ----------
        x0 : (nx,) ndarray
            Model state (kPa, cm^3).
        d : (4,) ndarray
            Disturbance (kPa for ``"output"``, V for ``"input"``).
        u_prev : (4,) ndarray, V
            Last command.
        r : (4,) ndarray, kPa
            Set pressures (made admissible as in a sample).
        iterations : int
            Most iterations.
        guess : tuple (X (N+1, nx), U (N, 4)), optional
            Starting trajectory (default: ``x0`` and ``u_prev`` held).
        tol : float, V
            Stop when no command of the plan moves by more than ``tol``.
        step_size : float in (0, 1]
            Fraction of the QP step taken (1: the full step of the real-time iteration; a
            smaller one damps the two-cycles that full Gauss-Newton steps can fall into far
            from the solution, see ``docs/mpc.md``).

        Returns
        -------
        U : (N, 4) ndarray, V
            The plan after the last iteration.
        X : (N + 1, nx) ndarray
        n_iter : int
        """
        if not self._designed():
            self.design()
        N, nx = self._N, self._nx
        x0 = validation.array("x0", x0, (nx,))
        d = validation.array("d", d, (N_U,))
        u_prev = validation.array("u_prev", u_prev, (N_U,), unit="V")
        r = validation.array("r", r, (N_U,), unit="kPa")
        iterations = validation.positive_int("iterations", iterations)
        step_size = validation.real("step_size", step_size, lo=0.0, lo_open=True, hi=1.0)
        m = _Member()
        m.ekf = SimpleNamespace(x_prior=np.array(x0), d_prior=np.array(d), gain=np.zeros((nx + N_U, N_U)))
        m.u_prev = np.array(u_prev)
        if guess is None:
            m.Xb, m.Ub = np.tile(x0, (N + 1, 1)), np.tile(u_prev, (N, 1))
        else:
            m.Xb, m.Ub = np.array(guess[0], dtype=float), np.array(guess[1], dtype=float)
        r_adm, _ = self._refs(r)
        nU = self._nU
        U = m.Ub.copy()
        X = m.Xb.copy()
        k = 0
        for k in range(1, iterations + 1):
            self._prepare(m)
            prep = m.prep
            vec = prep["Cp"] @ np.concatenate([np.zeros(nx + N_U), r_adm]) + prep["c0"]
            i1, i2 = prep["split"]
            wsol, lam, status, _ = self._solve_ldp(m, vec[i1:i2], vec[i2:])
            if status != "ok":
                raise RuntimeError(f"the QP of iteration {k} failed: {status}")
            z = prep["RUi"] @ (wsol[:nU] - vec[:nU])
            U_full = z.reshape(-1, N_U)[self._blk_of_sample]
            xi = np.concatenate([np.zeros(nx + N_U), [1.0], z])
            X_full = m.Xb + xi @ m.St
            step = float(np.max(np.abs(U_full - m.Ub)))
            U = m.Ub + step_size * (U_full - m.Ub)
            X = m.Xb + step_size * (X_full - m.Xb)
            m.Xb[:], m.Ub[:] = X, U
            act = lam != 0.0
            m.sense = (np.where(act, _ACTIVE, 0) | np.where(lam < 0.0, _LOWER, 0)).astype(np.intc)
            if step <= tol:
                break
        return U, X, k

