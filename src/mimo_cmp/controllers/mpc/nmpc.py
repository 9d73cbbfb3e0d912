r"""Nonlinear MPC on the head's own equations (CasADi, multiple shooting, IPOPT).

Prediction model
----------------
:func:`mimo_cmp.plants.head.dynamics`, the same source as the simulator's
physics, evaluated by CasADi and integrated over each sample by RK4
(``n_substeps`` per sample), with **one deliberate change**: the flow limit
``clip((p_valve - p) / R, -vent_max, fill_max)`` is replaced by the smooth
clip :func:`smooth_clip` of width ``smooth_flow`` (cm^3/s). With the exact
``fmin``/``fmax`` the NLP is non-smooth exactly where large steps operate
(the flow rides its limit), and IPOPT hits its iteration limit on every step
of a large move. The smooth clip differs from the exact one by at most
``smooth_flow * ln 2`` everywhere (:func:`smooth_clip`), and by
``smooth_flow * exp(-limit / smooth_flow)`` (about 1e-16 at the defaults) at
zero flow, so equilibria are not biased. The simulator keeps the exact
physics, so the smoothing is an honest (small) model error, as are the
design head's parameter errors.

Multiple shooting: the states at every sample are decision variables and
continuity is an equality constraint. Costs and limits are those of the
linear MPC (:class:`~mimo_cmp.controllers.mpc.formulation.MPCSettings`):
tracking, command and rate penalties, hard command and rate limits, soft
chamber pressure and wall differential-pressure limits with horizon-wide
slacks and an exact (linear) penalty; no terminal cost.

Admissible references: a set-pressure vector above ``p_max`` or with more than
``dp_max`` across a wall is replaced by the closest one that is not (as the
linear MPC's target calculation does; ``info.reference_clipped``); otherwise
a limit the pressures already exceed would be a sunk cost of the horizon-wide
slack and the NMPC would sit above it.

Estimator and offset-free tracking (``estimator``):

* ``"ekf"`` (default): the extended Kalman filter of
  :mod:`~mimo_cmp.controllers.mpc.estimation` on the design head, augmented with a
  constant disturbance: an offset on each valve command (``disturbance="input"``, the
  default of the NMPC family, :data:`DEFAULT_NMPC_DISTURBANCE`) or a step on each measured
  pressure (``"output"``). The NLP starts from the filtered state and predicts with the
  estimated disturbance (``docs/mpc.md`` compares the two models on the disturbance
  scenarios and says why the input model is the default);
* ``"dmc"``: the model state is propagated with the commands applied (an open-loop
  observer of the design head) and a constant output disturbance ``d = y - p_model``,
  low-pass filtered (``disturbance_filter``), is added to the predicted pressures (the DMC
  scheme; the NMPC's estimator before issue 12). Output disturbance only.

Solver: IPOPT, warm-started from the previous solution shifted by one
sample (primal only: IPOPT's dual warm start was not faster here), with a
small iteration budget (``max_iter``) and a loose ``tol`` (the commands are
applied through a 12-bit D/A, about 2.4 mV). A solve that is not converged
(``max_iter``, infeasible, error, non-finite plan) falls back as in the
linear MPC: the shifted previous plan while it lasts, then hold; the status
(``"max_iter"`` etc.) and ``fallback`` are reported in :attr:`NMPC.info`.

This controller costs a few ms to tens of ms per step (measured in
``docs/mpc.md``): a reference for what the nonlinear model adds.
"""

from __future__ import annotations

import time

import numpy as np

from mimo_cmp import validation
from mimo_cmp.controllers.base import Capabilities, LoopedController, MemberStep
from mimo_cmp.controllers.mpc.controller import DRIVER_SETTINGS
from mimo_cmp.controllers.mpc.formulation import (
    MPCSettings,
    closest_admissible_pressures,
)
from mimo_cmp.plants import head as _head
from mimo_cmp.plants.params import HeadParams, Plant

__all__ = [
    "DEFAULT_IPOPT_OPTIONS",
    "DEFAULT_NMPC_DISTURBANCE",
    "DEFAULT_SMOOTH_FLOW",
    "ESTIMATORS",
    "NMPC",
    "NMPC_KF_Q_D",
    "NMPC_KF_Q_P",
    "AdmissibleReferences",
    "SmoothFlowOps",
    "filter_noise",
    "smooth_clip",
]

N_U = 4
N_SLACK = 10
#: Default smoothing width of the flow limit in the prediction, cm^3/s (the limits are 18-46 cm^3/s).
DEFAULT_SMOOTH_FLOW = 0.5
#: Disturbance model of the NMPC family's estimator and prediction (``docs/mpc.md``: why)
DEFAULT_NMPC_DISTURBANCE = "input"
#: Estimators of the NMPC: the extended Kalman filter, or the open-loop model with a filtered output offset
ESTIMATORS = ("ekf", "dmc")
#: The NMPC family's filter tuning over :class:`~mimo_cmp.controllers.mpc.formulation.MPCSettings`: the
#: disturbance's random walk, kPa^2 per sample in pressure units (``docs/mpc.md``: measured on the
#: disturbance and step scenarios), and the process noise of the chamber pressures, kPa^2 per sample
NMPC_KF_Q_D = 1.0
NMPC_KF_Q_P = 1e-3
#: IPOPT options of the NMPC (over CasADi's defaults); ``ipopt_options`` entries override them.
DEFAULT_IPOPT_OPTIONS = {
    "ipopt.tol": 1e-6,
    "ipopt.max_iter": 100,
    "ipopt.mu_strategy": "adaptive",
    "ipopt.mu_init": 1e-4,
    "ipopt.warm_start_init_point": "yes",
    "ipopt.warm_start_bound_push": 1e-3,
    "ipopt.warm_start_slack_bound_push": 1e-3,
    "ipopt.warm_start_mult_bound_push": 1e-3,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
}


def _softplus(z, width, m):
    # width * log(1 + exp(z / width)), finite for any z; m is numpy or casadi
    return m.fmax(z, 0) + width * m.log1p(m.exp(-m.fabs(z) / width))


def smooth_clip(x, lo, hi, width, backend=np):
    r"""Smooth approximation of ``clip(x, lo, hi)`` built from two softplus functions.

    ``s(z) = width * log(1 + exp(z / width))`` is a smooth ``max(z, 0)`` with
    ``0 <= s(z) - max(z, 0) <= width ln 2``. The clip is
    ``hi - s(hi - (lo + s(x - lo)))``: a smooth max with ``lo``, then a smooth
    min with ``hi``. Both errors are at most ``width ln 2`` and of opposite
    sign, and ``min`` is 1-Lipschitz, so for ``lo < hi``
    ``|smooth_clip(x) - clip(x, lo, hi)| <= width ln 2 < width`` for every ``x``.

    Parameters
    ----------
    x, lo, hi : array_like or CasADi expressions
        Value and limits (any common unit; here cm^3/s), ``lo < hi``.
    width : float
        Smoothing width, same unit as ``x``, > 0.
    backend : module
        ``numpy`` (default) or ``casadi``: anything with ``fmax``, ``fabs``,
        ``exp`` and ``log1p``.

    Returns
    -------
    Same kind and shape as ``x``.
    """
    y = lo + _softplus(x - lo, width, backend)
    return hi - _softplus(hi - y, width, backend)


class SmoothFlowOps:
    """CasADi shim for :func:`~mimo_cmp.plants.head.dynamics` with a smooth flow clip.

    Every operation is that of :func:`~mimo_cmp.plants.head.casadi_ops`
    except ``clip``, which is :func:`smooth_clip` of width ``width`` (cm^3/s).
    ``clip`` is used by ``dynamics`` for the flow limit only.

    Parameters
    ----------
    width : float, cm^3/s
        Smoothing width, > 0.
    """

    def __init__(self, width):
        width = float(width)
        if not np.isfinite(width) or width <= 0:
            raise ValueError(f"smoothing width must be a finite number > 0 cm^3/s, got {width}")
        self._base = _head.casadi_ops()
        self.width = width

    def __getattr__(self, name):
        return getattr(self._base, name)

    def clip(self, x, lo, hi):
        return smooth_clip(x, lo, hi, self.width, self._base.ca)


def filter_noise(model, settings, kf_q_p):
    """``(q_x, q_d)`` of the NMPC family's extended Kalman filter for a prediction model.

    Parameters
    ----------
    model : PredictionModel
    settings : MPCSettings
        ``kf_q_x`` (every model state), ``kf_q_d`` (the disturbance, kPa^2 in pressure units).
    kf_q_p : float, kPa^2
        Process noise of the chamber pressures (the first 4 states of a head model; a linear
        model has no such states and gets ``kf_q_x`` everywhere).

    Returns
    -------
    q_x : (nx,) ndarray
    q_d : (4,) ndarray
        In the disturbance's unit (:meth:`~mimo_cmp.controllers.mpc.estimation.PredictionModel.disturbance_variance`).
    """
    q_x = np.full(model.nx, float(settings.kf_q_x))
    if model.kind == "head":
        q_x[:4] = kf_q_p
    return q_x, model.disturbance_variance(np.full(4, float(settings.kf_q_d)))


class AdmissibleReferences:
    """The set pressures the nonlinear MPC family tracks: ``r`` itself if admissible, else the closest admissible.

    ``r`` is admissible when it respects ``p_max`` and ``dp_max`` (kPa); otherwise it is replaced by
    :func:`~mimo_cmp.controllers.mpc.formulation.closest_admissible_pressures` (``p_min = 0``),
    cached per ``r``. Without this the slack of a limit that the current state already exceeds
    is a sunk cost (the slacks are horizon-wide), and a reference beyond the limit would hold
    the pressures there.

    Parameters
    ----------
    settings : MPCSettings
    """

    def __init__(self, settings):
        self.p_max, self.dp_max = float(settings.p_max), float(settings.dp_max)
        self._cache = {}  # set pressures (bytes) -> admissible set pressures, kPa

    def __call__(self, r):
        """``(r_adm, clipped)`` for set pressures ``r`` (4,) kPa."""
        dp = np.abs(np.diff(r))
        if np.all(r <= self.p_max + 1e-9) and np.all(dp <= self.dp_max + 1e-9):
            return r, False
        key = r.tobytes()
        if key not in self._cache:
            self._cache[key] = closest_admissible_pressures(r, self.p_max, self.dp_max, p_min=0.0)
        return self._cache[key], True


class NMPC(LoopedController):
    """Nonlinear MPC with the head equations (CasADi + IPOPT), smooth flow limit in the prediction.

    Parameters
    ----------
    head : HeadParams or Plant, optional
        The design head (default: ``Plant.default().head``).
    horizon, q_y, r_u, r_du, du_max, p_max, dp_max, slack_weight, slack_quad :
        As for :class:`~mimo_cmp.controllers.mpc.MPC` (``p_max``, ``dp_max`` in
        kPa, ``du_max`` in V per sample); ``horizon`` in samples.
    estimator : {"ekf", "dmc"}
        State estimator (see the module docstring).
    disturbance : {"output", "input"}
        Disturbance model of the estimator and the prediction (default
        :data:`DEFAULT_NMPC_DISTURBANCE`; ``"dmc"`` needs ``"output"``).
    kf_q_x, kf_q_d, kf_r :
        The extended Kalman filter's process noise of the model states, the disturbance's
        random-walk variance *in pressure units* (kPa^2 per sample; for the input model
        divided by the square of the valve gain; default :data:`NMPC_KF_Q_D`) and the
        measurement noise variance (kPa^2).
    kf_q_p : float, kPa^2
        The filter's process noise of the chamber pressures, per sample (default :data:`NMPC_KF_Q_P`).
    disturbance_filter : float in (0, 1]
        Weight of the newest sample in the output-disturbance filter (``"dmc"`` only).
    n_substeps : int
        RK4 steps per sample in the prediction.
    smooth_flow : float, cm^3/s
        Smoothing width of the flow limit in the prediction (see
        :func:`smooth_clip`); ``None`` keeps the exact, non-smooth clip.
    ipopt_options : dict, optional
        Options over :data:`DEFAULT_IPOPT_OPTIONS` (CasADi ``nlpsol`` keys,
        e.g. ``{"ipopt.max_iter": 20}``).
    dt : float, s
    u_min, u_max : float, V
    """

    name = "nmpc_casadi"
    capabilities = Capabilities(batched=False, settings=DRIVER_SETTINGS, cost="very_slow")

    def __init__(self, *, head=None, horizon=10, estimator="ekf", kf_q_p=NMPC_KF_Q_P, disturbance_filter=0.2,
                 n_substeps=1, smooth_flow=DEFAULT_SMOOTH_FLOW, ipopt_options=None, dt=0.01, u_min=0.0, u_max=10.0,
                 **settings):
        super().__init__(dt=dt, u_min=u_min, u_max=u_max)
        unknown = set(settings) - set(MPCSettings.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown NMPC hyperparameter(s) {sorted(unknown)}; "
                             f"known: {sorted(MPCSettings.__dataclass_fields__)}")
        self.estimator = validation.choice("estimator", estimator, ESTIMATORS)
        settings.setdefault("disturbance", "output" if self.estimator == "dmc" else DEFAULT_NMPC_DISTURBANCE)
        settings.setdefault("kf_q_d", NMPC_KF_Q_D)
        self.kf_q_p = validation.nonnegative("kf_q_p", kf_q_p, unit="kPa^2")
        self.settings = MPCSettings(horizon=horizon, **settings)
        if self.estimator == "dmc" and self.settings.disturbance != "output":
            raise ValueError(f"estimator 'dmc' estimates an output disturbance only, got disturbance="
                             f"{self.settings.disturbance!r}")
        if head is None:
            head = Plant.default().head
        self.head = head.head if isinstance(head, Plant) else head
        if not isinstance(self.head, HeadParams):
            raise TypeError(f"head must be a HeadParams or a Plant, got {type(head).__name__}")
        self.disturbance_filter = validation.real("disturbance_filter", disturbance_filter, lo=0.0, lo_open=True,
                                                  hi=1.0)
        self.n_substeps = validation.positive_int("n_substeps", n_substeps)
        if smooth_flow is not None:
            smooth_flow = validation.positive("smooth_flow", smooth_flow, unit="cm^3/s")
        self.smooth_flow = smooth_flow
        self.ipopt_options = {**DEFAULT_IPOPT_OPTIONS, **(ipopt_options or {})}
        self._solver = None
        self._refs = AdmissibleReferences(self.settings)

    @classmethod
    def hyperparameter_names(cls) -> tuple:
        """The constructor's keyword arguments, and the fields of :class:`MPCSettings` it takes as ``**settings``."""
        own = super().hyperparameter_names()
        return own + tuple(f for f in MPCSettings.__dataclass_fields__ if f not in own)

    def hyperparameters(self):
        return {"head": self.head, "horizon": self.settings.horizon, "estimator": self.estimator, "kf_q_p": self.kf_q_p,
                "disturbance_filter": self.disturbance_filter,
                "n_substeps": self.n_substeps, "smooth_flow": self.smooth_flow,
                "ipopt_options": dict(self.ipopt_options), "dt": self.dt, "u_min": self.u_min, "u_max": self.u_max,
                **{k: v for k, v in self.settings.to_dict().items() if k != "horizon"}}

    def design_info(self) -> dict:
        return {"solver": "ipopt", "prediction": "head.dynamics via CasADi (smooth flow clip), RK4, multiple shooting",
                "warm_start": "previous solution shifted by one sample (primal)",
                "estimator": ("extended Kalman filter, disturbance model " + self.settings.disturbance
                              if self.estimator == "ekf" else "open-loop model, filtered output disturbance (DMC)")}

    def _designed(self) -> bool:
        return self._solver is not None

    def prediction_step(self):
        """The prediction model over one sample, a CasADi ``Function`` ``F(x, u, d) -> x_next`` (15, 4, 4 -> 15)."""
        if self._solver is None:
            self.design()
        return self._F

    def design(self, model=None):
        """Build the NLP. ``model`` must be ``None``: the prediction model is the head."""
        import casadi as ca

        if model is not None:
            raise TypeError("the NMPC predicts with its head (give it as head=...), not with a design model")
        from mimo_cmp.controllers.mpc.estimation import PredictionModel

        s = self.settings
        N, nx = s.horizon, _head.NX
        # the prediction model (the simulator's RK4 of head.dynamics, smooth flow clip), shared with the EKF
        self.model = PredictionModel.head(self.head, dt=self.dt, n_substeps=self.n_substeps,
                                          smooth_flow=self.smooth_flow, disturbance=s.disturbance)
        self._F = self.model.casadi_step()
        output = s.disturbance == "output"

        X = ca.SX.sym("X", nx, N + 1)
        U = ca.SX.sym("U", N_U, N)
        S = ca.SX.sym("S", N_SLACK)
        x0 = ca.SX.sym("x0", nx)
        d = ca.SX.sym("d", N_U)
        uprev = ca.SX.sym("uprev", N_U)
        R = ca.SX.sym("R", N_U, N)  # set pressures at samples 1..N
        Xn = self._F.map(N)(X[:, :N], U, ca.repmat(d, 1, N))
        g = [ca.vec(X[:, 0] - x0), ca.vec(X[:, 1:] - Xn)]
        Q, Ru, Rdu = (ca.DM(np.diag(v)) for v in (s.q_y, s.r_u, s.r_du))
        K = ca.DM(np.asarray(self.head.valve_gain, dtype=float))
        J = 0
        du_rows, p_rows, dp_rows = [], [], []
        for j in range(N):
            # steady command of the model for the set pressure: K (u + d_in) = p, or K u = p - d_out
            p = X[0:4, j + 1] + d if output else X[0:4, j + 1]
            e = p - R[:, j]
            J += ca.mtimes([e.T, Q, e])
            us = (R[:, j] - d) / K if output else R[:, j] / K - d
            J += ca.mtimes([(U[:, j] - us).T, Ru, U[:, j] - us])
            dU = U[:, j] - (uprev if j == 0 else U[:, j - 1])
            J += ca.mtimes([dU.T, Rdu, dU])
            du_rows.append(dU)
            p_rows.append(p - S[0:4])
            dpp = p[0:3] - p[1:4]
            dp_rows.append(ca.vertcat(dpp - S[4:7], dpp + S[7:10]))
        J += s.slack_weight * ca.sum1(S) + s.slack_quad * ca.sumsqr(S)
        g += du_rows + p_rows + dp_rows
        z = ca.vertcat(ca.vec(X), ca.vec(U), S)
        par = ca.vertcat(x0, d, uprev, ca.vec(R))
        self._nlp_dims = (nx, N)
        self._solver = ca.nlpsol("nmpc", "ipopt", {"x": z, "f": J, "g": ca.vertcat(*g), "p": par},
                                 dict(self.ipopt_options))
        n_eq = nx * (N + 1)
        inf = np.inf
        self._lbg = np.concatenate([np.zeros(n_eq), np.full(N_U * N, -s.du_max), np.full(N_U * N, -inf),
                                    np.tile(np.concatenate([np.full(3, -inf), np.full(3, -s.dp_max)]), N)])
        self._ubg = np.concatenate([np.zeros(n_eq), np.full(N_U * N, s.du_max), np.full(N_U * N, s.p_max),
                                    np.tile(np.concatenate([np.full(3, s.dp_max), np.full(3, inf)]), N)])
        nz = z.shape[0]
        self._lbz = np.full(nz, -inf)
        self._ubz = np.full(nz, inf)
        o = nx * (N + 1)
        self._lbz[o:o + N_U * N] = self.u_min
        self._ubz[o:o + N_U * N] = self.u_max
        self._lbz[o + N_U * N:] = 0.0
        self._dual_warm = self.ipopt_options.get("ipopt.warm_start_init_point", "no") == "yes"
        self._members = []
        return self

    def _init_member(self, b, y):
        y0, u0 = self._member_start(b, y)
        m = {"u_prev": u0.copy(), "plan": None, "age": 0, "w": None, "ekf": None}
        if self.estimator == "ekf":
            from mimo_cmp.controllers.mpc.estimation import ExtendedKalmanFilter

            s = self.settings
            q_x, q_d = filter_noise(self.model, s, self.kf_q_p)
            m["ekf"] = ExtendedKalmanFilter(self.model, q_x=q_x, q_d=q_d, r=s.kf_r)
            m["ekf"].start(y0, u0)
            m["x"], m["d"] = m["ekf"].x_prior.copy(), m["ekf"].d_prior.copy()
        else:
            x, _ = _head.steady_state(np.asarray(u0) * self.head.valve_gain, self.head)
            m["x"], m["d"] = x, y0 - x[:4]
        return m

    def _admissible_reference(self, r):
        """``(r_adm, clipped)``: the set pressures (4,) kPa the NLP tracks (:class:`AdmissibleReferences`)."""
        return self._refs(r)

    def solve_at(self, x0, d, u_prev, r):
        """The NLP solved at a fixed state (no estimator, no warm start): the accuracy reference.

        Parameters
        ----------
        x0 : (15,) ndarray
            Model state (kPa, cm^3).
        d : (4,) ndarray
            Disturbance (kPa for ``"output"``, V for ``"input"``).
        u_prev : (4,) ndarray, V
        r : (4,) ndarray, kPa
            Set pressures (made admissible as in a sample).

        Returns
        -------
        U : (N, 4) ndarray, V
            The optimal plan.
        status : str
        """
        if self._solver is None:
            self.design()
        nx, N = self._nlp_dims
        x0 = validation.array("x0", x0, (nx,))
        d = validation.array("d", d, (N_U,))
        u_prev = validation.array("u_prev", u_prev, (N_U,), unit="V")
        r_adm, _ = self._refs(validation.array("r", r, (N_U,), unit="kPa"))
        par = np.concatenate([x0, d, u_prev, np.tile(r_adm, N)])
        w0 = np.concatenate([np.tile(x0, N + 1), np.tile(u_prev, N), np.zeros(N_SLACK)])
        sol = self._solver(x0=w0, p=par, lbx=self._lbz, ubx=self._ubz, lbg=self._lbg, ubg=self._ubg)
        stats = self._solver.stats()
        w = np.array(sol["x"]).ravel()
        U = w[nx * (N + 1):nx * (N + 1) + N_U * N].reshape(N, N_U)
        return U, "ok" if stats.get("success", False) else stats.get("return_status", "error")

    @staticmethod
    def _shift(v, n_blocks, size):
        """Blocks ``v = [b_0 .. b_{n-1}]`` of ``size`` -> ``[b_1 .. b_{n-1}, b_{n-1}]``."""
        b = v.reshape(n_blocks, size)
        return np.vstack([b[1:], b[-1:]]).ravel()

    def _guess(self, m):
        """Starting point: the last solution shifted by one sample, or a hold at the model state.

        Returns ``(x0, lam_x0, lam_g0)``; the multipliers are ``None`` without a previous solution.
        """
        nx, N = self._nlp_dims
        if m["w"] is None:
            return np.concatenate([np.tile(m["x"], N + 1), np.tile(m["u_prev"], N), np.zeros(N_SLACK)]), None, None
        w, lx, lg = m["w"], m["lam_x"], m["lam_g"]
        nX, nU = nx * (N + 1), N_U * N
        X = self._shift(w[:nX], N + 1, nx)
        X[:nx] = m["x"]
        U = self._shift(w[nX:nX + nU], N, N_U)
        X[-nx:] = np.asarray(self._F(X[-2 * nx:-nx], U[-N_U:], m["d"])).ravel()  # the new last sample, by the model
        w0 = np.concatenate([X, U, w[nX + nU:]])
        lx0 = np.concatenate([self._shift(lx[:nX], N + 1, nx), self._shift(lx[nX:nX + nU], N, N_U), lx[nX + nU:]])
        parts, o = [lg[:nx]], nx
        for size in (nx, N_U, N_U, 6):  # dynamics, rate, pressure, wall rows: one block per sample
            parts.append(self._shift(lg[o:o + size * N], N, size))
            o += size * N
        return w0, lx0, np.concatenate(parts)

    def _step_member(self, m, y, r):
        s = self.settings
        nx, N = self._nlp_dims
        if m["ekf"] is not None:
            m["x"], m["d"] = m["ekf"].correct(y)
        else:
            a = self.disturbance_filter
            m["d"] = (1 - a) * m["d"] + a * (y - m["x"][:4])
        r_adm, clipped = self._refs(r)
        par = np.concatenate([m["x"], m["d"], m["u_prev"], np.tile(r_adm, N)])
        t0 = time.perf_counter()
        try:
            w0, lx0, lg0 = self._guess(m)
            args = {"x0": w0, "p": par, "lbx": self._lbz, "ubx": self._ubz, "lbg": self._lbg, "ubg": self._ubg}
            if lx0 is not None and self._dual_warm:
                args.update(lam_x0=lx0, lam_g0=lg0)
            sol = self._solver(**args)
            stats = self._solver.stats()
            native = stats.get("return_status", "")
            iters = int(stats.get("iter_count", 0))
            status = ("ok" if stats.get("success", False) else
                      "max_iter" if "Maximum_Iterations" in native else
                      "infeasible" if "Infeasible" in native else "error")
        except Exception:  # noqa: BLE001 - a solver crash must not stop the loop
            sol, status, iters = None, "error", 0
        ts = time.perf_counter() - t0
        fallback = status != "ok"
        slack = np.nan
        if not fallback:
            w = np.array(sol["x"]).ravel()
            U = w[nx * (N + 1):nx * (N + 1) + N_U * N].reshape(N, N_U)
            if not np.all(np.isfinite(w)):
                fallback, status = True, "invalid_solution"
        if not fallback:
            m["w"], m["lam_x"], m["lam_g"] = w, np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel()
            m["plan"], m["age"] = U, 0
            u = U[0]
            slack = float(np.max(w[-N_SLACK:]))
        else:
            m["w"] = None  # restart cold next time
            if m["plan"] is not None and m["age"] + 1 < N:
                m["age"] += 1
                u = m["plan"][m["age"]]
            else:
                m["plan"] = None
                u = m["u_prev"]
        u = np.clip(np.clip(u, m["u_prev"] - s.du_max, m["u_prev"] + s.du_max), self.u_min, self.u_max)
        if m["ekf"] is not None:
            m["x"], m["d"] = m["ekf"].predict(u)
        else:
            m["x"] = np.array(self._F(m["x"], u, m["d"])).ravel()
        m["u_prev"] = u
        return MemberStep(u, status, fallback, iters, ts, slack, clipped)
