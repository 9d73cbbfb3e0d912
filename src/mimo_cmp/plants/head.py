"""The nonlinear four-chamber head: one set of equations for NumPy and CasADi.

State vector ``x`` (15 entries, kPa and cm^3)::

    x[0:4]    p         chamber pressure, kPa (gauge)          <- the output
    x[4:8]    p_valve   valve outlet pressure, kPa (gauge)
    x[8:12]   v_creep   slow membrane creep volume, cm^3
    x[12:15]  w         volume displaced by the shared walls (1,2), (2,3), (3,4), cm^3
                        (positive: the wall bulges from the inner into the outer chamber)

Input ``u`` (4 entries, V): the command the valves actually see (after the
actuator's saturation, D/A quantisation and dead band, see
:mod:`mimo_cmp.plants.actuators`).

Equations, per chamber ``i`` (PLANT.md), with ``P_i = p_i + p_atm``:

* valve:   ``tau_valve dp_valve/dt = K u - p_valve``
* flow:    ``q = clip((p_valve - p) / R, -vent_max, fill_max) - leak p``  (standard cm^3/s; the
  second term is the chamber's small leak to the atmosphere)
* walls:   ``wall_tau dw/dt = wall_max tanh((p_i - p_j) / wall_psat) - w``
* creep:   ``creep_tau dv_creep/dt = creep_gain p - v_creep``
* volume:  ``V_i = V0_i + compliance_i p_i + v_creep_i + w_(i,i+1) - w_(i-1,i)``
* gas:     ``d(P V)/dt = p_atm q`` (isothermal), i.e.
  ``dp/dt = (p_atm q - P (dv_creep/dt + dw_net/dt)) / (V + P compliance)``.

:func:`dynamics` is written once against a tiny backend shim, so the
simulator (NumPy, batched over runs) and the CasADi models (linearisation,
nonlinear MPC) evaluate literally the same expressions.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from mimo_cmp.plants.params import N_WALLS, N_ZONES, HeadParams

NX = 15
SL_P = slice(0, 4)
#: Classical Runge-Kutta steps per 10 ms sample with which the truth is integrated (the simulator,
#: the identification experiments and the time-optimal bound's replay): 3.33 ms steps against a
#: fastest mode of about 9 ms. The error against DOP853 at tolerance 1e-12 is set by the first
#: samples of a step, where the supply-flow limit switches inside a step and RK4 drops to first
#: order there: 0.0030 kPa at 3 steps (0.0132 at 2, 0.0017 at 4; ``mimo-cmp run benchmark``),
#: under a fifth of the sensor noise.
SIM_SUBSTEPS = 3
SL_VALVE = slice(4, 8)
SL_CREEP = slice(8, 12)
SL_WALL = slice(12, 15)
#: the states that are first-order lags towards a target: valve, creep, walls
SL_LAG = slice(4, 15)
STATE_NAMES = (
    [f"p{i}" for i in range(1, 5)]
    + [f"p_valve{i}" for i in range(1, 5)]
    + [f"v_creep{i}" for i in range(1, 5)]
    + [f"w{i}{i + 1}" for i in range(1, 4)]
)
#: Units of the states, in the order of :data:`STATE_NAMES`.
STATE_UNITS = ["kPa"] * 8 + ["cm^3"] * 7

_ZONE_FIELDS = ("volume", "compliance", "resistance", "fill_max", "vent_max", "creep_gain", "valve_gain", "valve_tau",
                "leak")
_WALL_FIELDS = ("wall_max", "wall_psat")
_SCALAR_FIELDS = ("creep_tau", "wall_tau", "p_atm")

#: (7, 4) map from (creep volumes, wall volumes) to the volume each chamber
#: gains: its own creep, + the wall to its outer neighbour, - the wall to its inner one.
_VOLUME_MAP = np.zeros((N_ZONES + N_WALLS, N_ZONES))
_VOLUME_MAP[:N_ZONES] = np.eye(N_ZONES)
for _j in range(N_WALLS):
    _VOLUME_MAP[N_ZONES + _j, _j] = 1.0
    _VOLUME_MAP[N_ZONES + _j, _j + 1] = -1.0


class _NumpyOps:
    """NumPy backend: states are ``(..., 15)`` arrays (batch axes first)."""

    tanh = staticmethod(np.tanh)

    @staticmethod
    def clip(x, lo, hi):
        return np.minimum(np.maximum(x, lo), hi)

    @staticmethod
    def part(x, sl):
        return x[..., sl]

    @staticmethod
    def split(x):
        # chamber pressures, valve pressures, lag states (valve, creep, walls), volume states (creep, walls)
        return x[..., 0:4], x[..., 4:8], x[..., 4:15], x[..., 8:15]

    @staticmethod
    def wall_dp(p):
        # pressure difference across each shared wall, inner minus outer chamber
        return p[..., 0:3] - p[..., 1:4]

    @staticmethod
    def cat(parts):
        return np.concatenate(parts, axis=-1)

    @staticmethod
    def volume_gain(v):
        # (..., 7) creep and wall volumes -> (..., 4) volume gained by each chamber:
        # own creep, + the wall to the outer neighbour, - the wall to the inner one. Written
        # elementwise, not as a matmul: BLAS may sum in a batch-size-dependent order, and a run
        # must give the same bits alone as inside any batch.
        out = v[..., 0:4].copy()
        out[..., 0:3] += v[..., 4:7]
        out[..., 1:4] -= v[..., 4:7]
        return out


class _CasadiOps:
    """CasADi backend: states are ``(15, 1)`` SX/MX/DM column vectors."""

    def __init__(self):
        import casadi as ca

        self.ca = ca
        self._map_t = ca.DM(_VOLUME_MAP.T)

    def tanh(self, x):
        return self.ca.tanh(x)

    def clip(self, x, lo, hi):
        return self.ca.fmin(self.ca.fmax(x, lo), hi)

    @staticmethod
    def part(x, sl):
        return x[sl]

    @staticmethod
    def split(x):
        return x[0:4], x[4:8], x[4:15], x[8:15]

    @staticmethod
    def wall_dp(p):
        return p[0:3] - p[1:4]

    def cat(self, parts):
        return self.ca.vertcat(*parts)

    def volume_gain(self, v):
        return self.ca.mtimes(self._map_t, v)


class _CasadiEngineOps(_CasadiOps):
    """CasADi backend that evaluates in exactly the order of :class:`_NumpyOps` (for generated C code).

    The simulator's compiled engine (:mod:`mimo_cmp.sim.engine`) generates C from
    :func:`dynamics` through this shim; summing the volumes term by term as NumPy does (and not
    as a sparse product, whose order differs) makes the generated code round as NumPy does,
    operation for operation (``tanh`` comes from the C library, and may differ in the last bit).
    """

    def volume_gain(self, v):
        ca = self.ca
        return ca.vertcat(v[0] + v[4], (v[1] + v[5]) - v[4], (v[2] + v[6]) - v[5], v[3] - v[6])


NUMPY = _NumpyOps()


def dynamics(x, u, prm, ops=NUMPY, dist=None):
    """Right-hand side ``dx/dt = f(x, u)`` of the nonlinear head.

    Parameters
    ----------
    x : (..., 15) ndarray or (15, 1) CasADi expression
        State, see the module docstring (kPa, cm^3).
    u : (..., 4) ndarray or (4, 1) CasADi expression, V
        Command seen by the valves (already saturated).
    prm : namespace
        Parameters prepared by :func:`prepare` (NumPy, optionally batched)
        or :func:`casadi_params` (CasADi).
    ops : backend shim
        ``NUMPY`` (default) or the object made by :func:`casadi_ops`.
    dist : namespace, optional
        Exogenous disturbances (NumPy only; see :mod:`mimo_cmp.sim.events`), each
        ``(..., 4)`` broadcastable against ``x[..., :4]`` or ``None``: ``valve_scale``
        and ``fill_scale`` (factors on ``K`` and ``fill_max``, supply drop), ``leak``
        (cm^3/s per kPa: extra outflow ``leak * p`` on top of the head's own leak),
        ``pad_volume`` (cm^3 taken from each chamber by the pad) and ``pad_rate`` (cm^3/s,
        its time derivative). ``None`` (default): the undisturbed head. (The compiled
        engine passes every field, neutral where no event acts: a factor 1, a leak and a
        pad volume 0, which change no bit of the result.)

    Returns
    -------
    dx : same kind and shape as ``x``, kPa/s and cm^3/s
    """
    p, p_valve, lag_states, volume_states = ops.split(x)
    valve_gain, fill_max = prm.valve_gain, prm.fill_max
    if dist is not None:
        if dist.valve_scale is not None:
            valve_gain = valve_gain * dist.valve_scale
            fill_max = fill_max * dist.fill_scale

    # valve, creep and walls are first-order lags towards these targets
    target = ops.cat([valve_gain * u, prm.creep_gain * p,
                      prm.wall_max * ops.tanh(ops.wall_dp(p) * prm.inv_wall_psat)])
    d_lag = (target - lag_states) * prm.inv_lag_tau

    leak = prm.leak
    if dist is not None and dist.leak is not None:
        leak = leak + dist.leak
    q = ops.clip((p_valve - p) * prm.inv_resistance, prm.neg_vent_max, fill_max) - leak * p
    p_abs = p + prm.p_atm
    volume = prm.volume + prm.compliance * p + ops.volume_gain(volume_states)
    d_volume_other = ops.volume_gain(ops.part(d_lag, slice(4, 11)))
    if dist is not None:
        if dist.pad_volume is not None:
            volume = volume - dist.pad_volume
            d_volume_other = d_volume_other - dist.pad_rate
    d_p = (prm.p_atm * q - p_abs * d_volume_other) / (volume + p_abs * prm.compliance)
    return ops.cat([d_p, d_lag])


def chamber_volume(x, prm, ops=NUMPY):
    """Chamber volumes ``V_i``, cm^3, shape ``(..., 4)``."""
    p = ops.part(x, SL_P)
    return prm.volume + prm.compliance * p + ops.volume_gain(ops.part(x, slice(8, 15)))


def flow(x, prm, ops=NUMPY):
    """Flow from each valve into its chamber (before the leak), standard cm^3/s, shape ``(..., 4)``."""
    p_valve = ops.part(x, SL_VALVE)
    p = ops.part(x, SL_P)
    return ops.clip((p_valve - p) / prm.resistance, -prm.vent_max, prm.fill_max)


def steady_state(p, prm):
    """Equilibrium state and valve command that hold chamber pressures ``p``.

    Parameters
    ----------
    p : (..., 4) array_like, kPa
        Chamber gauge pressures.
    prm : HeadParams or prepared namespace

    Returns
    -------
    x : (..., 15) ndarray
        Equilibrium state (walls and creep settled; the valve feeds exactly the leak,
        ``p_valve = p + R leak p``).
    u : (..., 4) ndarray, V
        Valve command ``p_valve / K`` that holds it.
    """
    p = np.asarray(p, dtype=float)
    if p.shape[-1:] != (N_ZONES,):
        raise ValueError(f"p must have shape (..., {N_ZONES}), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("p must be finite")
    w = prm.wall_max * np.tanh((p[..., :-1] - p[..., 1:]) / prm.wall_psat)
    p_b = np.broadcast_to(p, w.shape[:-1] + (N_ZONES,))
    p_valve = p_b + prm.resistance * (prm.leak * p_b)
    x = np.concatenate([p_b, p_valve, prm.creep_gain * p_b, w], axis=-1)
    return x, p_valve / prm.valve_gain


def held_pressure(u, prm):
    """Chamber pressures that a constant valve command ``u`` (V, ``(..., 4)``) holds at equilibrium, kPa.

    ``K u / (1 + R leak)``: the valve feeds the leak through ``R`` (the inverse of :func:`steady_state`'s
    command, for commands inside the flow limits).
    """
    return np.asarray(u, dtype=float) * prm.valve_gain / (1.0 + prm.resistance * prm.leak)


def _lag_tau(valve_tau, creep_tau, wall_tau):
    n = valve_tau.shape[:-1]
    return np.concatenate(
        [valve_tau, np.broadcast_to(creep_tau, n + (N_ZONES,)), np.broadcast_to(wall_tau, n + (N_WALLS,))], axis=-1
    )


def prepare(params) -> SimpleNamespace:
    """Parameters in the form :func:`dynamics` evaluates with NumPy.

    Parameters
    ----------
    params : HeadParams or sequence of HeadParams (length B)

    Returns
    -------
    namespace
        Same field names as :class:`HeadParams`; for one ``HeadParams``,
        chamber fields ``(4,)``, wall fields ``(3,)``, floats for scalars; for
        a sequence, ``(B, 4)``, ``(B, 3)`` and ``(B, 1)``. Plus derived
        fields: ``lag_tau``, the time constants of the lag states ``x[4:15]``,
        ``neg_vent_max``, and the reciprocals ``inv_lag_tau``, ``inv_resistance``,
        ``inv_wall_psat`` (:func:`dynamics` multiplies by them: a division costs several
        multiplications, and the simulator evaluates the right-hand side 8 times a sample).
    """
    if isinstance(params, SimpleNamespace):
        return params
    single = isinstance(params, HeadParams)
    plist = [params] if single else list(params)
    if not plist or not all(isinstance(p, HeadParams) for p in plist):
        raise TypeError("params must be a HeadParams or a non-empty sequence of HeadParams")
    ns = {}
    for name in _ZONE_FIELDS + _WALL_FIELDS:
        arr = np.stack([getattr(p, name) for p in plist])
        ns[name] = arr[0] if single else arr
    for name in _SCALAR_FIELDS:
        arr = np.array([[getattr(p, name)] for p in plist])
        ns[name] = float(arr[0, 0]) if single else arr
    ns["lag_tau"] = _lag_tau(ns["valve_tau"], ns["creep_tau"], ns["wall_tau"])
    ns["neg_vent_max"] = -ns["vent_max"]
    ns.update(_reciprocals(ns))
    return SimpleNamespace(**ns)


def _reciprocals(ns):
    return {"inv_lag_tau": 1.0 / ns["lag_tau"], "inv_resistance": 1.0 / ns["resistance"],
            "inv_wall_psat": 1.0 / ns["wall_psat"]}


def casadi_ops(*, numpy_order: bool = False):
    """The CasADi backend shim for :func:`dynamics`.

    Parameters
    ----------
    numpy_order : bool
        Evaluate in exactly NumPy's order (for generated C code that must round as the
        NumPy simulator does); default: the plain CasADi shim (linearisation, MPC).
    """
    return _CasadiEngineOps() if numpy_order else _CasadiOps()


#: Layout of the per-run parameter vector of the compiled engine: (field, length), in order; the
#: fields of HeadParams, then the derived reciprocals of :func:`prepare` (computed once per run,
#: not in every evaluation).
PARAM_LAYOUT = tuple([(name, N_ZONES) for name in _ZONE_FIELDS] + [(name, N_WALLS) for name in _WALL_FIELDS]
                     + [(name, 1) for name in _SCALAR_FIELDS]
                     + [("inv_lag_tau", 2 * N_ZONES + N_WALLS), ("inv_resistance", N_ZONES),
                        ("inv_wall_psat", N_WALLS)])
#: Length of that vector.
N_PARAMS = sum(n for _, n in PARAM_LAYOUT)


def param_matrix(heads, prepared=None) -> np.ndarray:
    """The head parameters of a batch as rows of the engine's parameter vector.

    Parameters
    ----------
    heads : sequence of HeadParams (length B)
    prepared : namespace, optional
        ``prepare(heads)``, if the caller has it already (the same numbers).

    Returns
    -------
    (B, N_PARAMS) ndarray, C-contiguous; columns in the order of :data:`PARAM_LAYOUT`.
    """
    heads = list(heads)
    ns = vars(prepare(heads) if prepared is None else prepared)
    return np.ascontiguousarray(np.concatenate([np.asarray(ns[name], dtype=float).reshape(len(heads), n)
                                                for name, n in PARAM_LAYOUT], axis=1))


def casadi_param_namespace(theta):
    """A CasADi parameter vector (``N_PARAMS`` x 1, symbolic) as the namespace :func:`dynamics` reads.

    The same fields as :func:`prepare` returns, taken from ``theta`` in the order of
    :data:`PARAM_LAYOUT`, with the derived ``lag_tau`` and ``neg_vent_max``.
    """
    import casadi as ca

    ns, i = {}, 0
    for name, n in PARAM_LAYOUT:
        ns[name] = theta[i:i + n] if n > 1 else theta[i]
        i += n
    ns["lag_tau"] = ca.vertcat(ns["valve_tau"], ca.repmat(ns["creep_tau"], N_ZONES, 1),
                               ca.repmat(ns["wall_tau"], N_WALLS, 1))
    ns["neg_vent_max"] = -ns["vent_max"]
    return SimpleNamespace(**ns)


def casadi_params(prm: HeadParams) -> SimpleNamespace:
    """Head parameters as CasADi column vectors (numeric)."""
    import casadi as ca

    ns = {}
    for name in _ZONE_FIELDS + _WALL_FIELDS:
        ns[name] = ca.DM(np.asarray(getattr(prm, name)).reshape(-1, 1))
    for name in _SCALAR_FIELDS:
        ns[name] = float(getattr(prm, name))
    lag_tau = _lag_tau(np.asarray(prm.valve_tau), prm.creep_tau, prm.wall_tau)
    ns["lag_tau"] = ca.DM(lag_tau.reshape(-1, 1))
    ns["neg_vent_max"] = -ns["vent_max"]
    rec = _reciprocals({"lag_tau": lag_tau, "resistance": np.asarray(prm.resistance),
                        "wall_psat": np.asarray(prm.wall_psat)})
    ns.update({k: ca.DM(v.reshape(-1, 1)) for k, v in rec.items()})
    return SimpleNamespace(**ns)


def casadi_dynamics(prm: HeadParams, *, symbolic="SX"):
    """The head's right-hand side as a CasADi ``Function`` ``f(x, u) -> dx``.

    Parameters
    ----------
    prm : HeadParams
    symbolic : {"SX", "MX"}

    Returns
    -------
    casadi.Function
        Inputs ``x`` (15x1, kPa/cm^3) and ``u`` (4x1, V); output ``dx`` (15x1).
    """
    import casadi as ca

    sym = {"SX": ca.SX, "MX": ca.MX}[symbolic]
    x = sym.sym("x", NX)
    u = sym.sym("u", N_ZONES)
    dx = dynamics(x, u, casadi_params(prm), casadi_ops())
    return ca.Function("head_dynamics", [x, u], [dx], ["x", "u"], ["dx"])
