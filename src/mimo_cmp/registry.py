"""Registered controllers: ``REGISTRY[name](plant_or_model, dt) -> designed Controller``.

Every factory builds a controller with sensible defaults, designed on a
**design model**, never on the truth the studies judge it on:

* given a :class:`~mimo_cmp.plants.params.Plant`, the plant is taken as the
  *design head* (a model of the head). Model-based controllers are designed
  on its linearisation at :data:`DESIGN_P_OP_PSI` (1.5 psi in every zone),
  and loop gains are tuned by simulation on it
  (:mod:`mimo_cmp.tuning`);
* given a :class:`~mimo_cmp.plants.linear.LinearModel`, model-based
  controllers are designed on it directly, and loop gains are not tuned
  (the paper's Table 2 gains are used) because there is no head to simulate.
  ``pi_tuned`` needs a head and raises ``TypeError``.

:func:`design_head` makes the design head used by the studies and tests
from a truth: the calibrated head with documented parameter errors, so that
"designed on a model, judged on the truth" holds.

Designs are deterministic (fixed noise seed in the tuning), so their
results are cached for the session, by the content of the design head and
``dt``, in a bounded least-recently-used cache (:data:`CACHE_SIZE` entries;
:func:`clear_cache` empties it).

Names: ``pi_paper_t2``, ``pi_paper_t3`` (the paper's gains, presets),
``pi_tuned`` (automated sequential tuning, its Table 3 stage),
``static_decoupler``, ``static_decoupler_wc``, ``dynamic_ideal``,
``dynamic_simplified``, ``dynamic_inverted``, ``dynamic_ideal_mid`` (the
ideal decoupler designed at :data:`MID_P_OP_PSI`, the midpoint of the
profile step, instead of the uniform 1.5 psi), ``svd``, ``lqi``, the
gain-scheduled ``lqi_scheduled`` and ``dynamic_ideal_scheduled``
(:mod:`mimo_cmp.controllers.scheduled`: designed on the design head linearised
over a grid of operating points, interpolated at each run's set point; the
decoupler keeps ``dynamic_ideal``'s tuned loop gains), and the model
predictive controllers ``mpc_osqp``, ``mpc_daqp``, ``mpc_cvxpy``,
``mpc_casadi``, the re-linearised ``mpc_ltv_daqp``, ``mpc_ltv_osqp`` and
``nmpc`` (below). Every
dynamic decoupler is realisable on the head's linearisations (their zeros
are all inside the unit circle), so all are registered;
:func:`~mimo_cmp.controllers.decoupling.dynamic_precompensator` raises
``ValueError`` with the reason for a model where one is not.

Model predictive controllers
----------------------------
The linear MPCs (:class:`~mimo_cmp.controllers.mpc.MPC`) are one formulation
with four QP solvers: ``mpc_osqp`` (OSQP, sparse QP), ``mpc_daqp`` (DAQP,
condensed), ``mpc_cvxpy`` (cvxpy with Clarabel: an interior-point solver that
meets its tolerance on this QP, where cvxpy + OSQP needs hundreds of ADMM
iterations, ``docs/mpc.md``) and ``mpc_casadi`` (``casadi.conic`` with
qpOASES). They are designed on :func:`design_model` (the design head's
linearisation at 1.5 psi, 15 states, or the given LinearModel) with the
defaults of :class:`~mimo_cmp.controllers.mpc.MPCSettings` (:data:`MPC_SETTINGS`): horizon N = 10 samples (100 ms, longer than the
valve lag of 73 ms and the fast chamber modes; the DARE terminal cost covers
the tail; N = 20 costs 2-3x the solve time for little gain), tracking weight
``q_y = 1 /kPa^2``, ``r_u = 1 /V^2`` on the distance to the steady-state
command, ``r_du = 0.5 /V^2`` on moves, rate limit 1 V per sample, soft limits
``p_max = 5 psi`` (:data:`~mimo_cmp.controllers.mpc.DEFAULT_P_MAX_KPA`) and
``dp_max = 0.5 psi`` across each shared wall
(:data:`~mimo_cmp.controllers.mpc.DEFAULT_DP_MAX_KPA`). A set pressure above
``p_max`` or a profile with more than 0.5 psi between neighbours is not
tracked: the MPCs go to the closest admissible pressures (by design).

``mpc_ltv_daqp`` and ``mpc_ltv_osqp`` (:class:`~mimo_cmp.controllers.mpc.ltv.LTVMPC`) are the
same linear MPC (weights, limits, N = 10) re-linearised every step: the design head's nonlinear
prediction of the shifted previous plan, its Jacobians at the current estimate, one QP of the same
structure (condensed for DAQP, sparse for OSQP). They need a head, as ``nmpc`` does.

Supervised variants
-------------------
Every registered name with the suffix :data:`SUPERVISED_SUFFIX` (``"pi_paper_t2+sup"``), or
``make(name, head, supervised=True)``, is that controller wrapped in the safety supervisor
(:class:`~mimo_cmp.safety.Supervisor`), whose observer runs the same design head (a Plant is
needed: ``TypeError`` for a LinearModel). Its wall and pressure limits (``dp_max``, ``p_max``,
kPa) are overrides like the MPCs'; a supervised MPC passes them to the MPC as well.
:func:`known_names` lists every name :func:`make` accepts.

``nmpc`` (:class:`~mimo_cmp.controllers.mpc.nmpc.NMPC`) predicts with the
design head's nonlinear equations (smooth flow limit), with the same weights
and limits, N = 10 and IPOPT (warm-started), from the extended Kalman
filter's estimate (input disturbance). It needs a head: given a
LinearModel it raises ``TypeError``, as ``pi_tuned`` does.

``nmpc_rti`` (:class:`~mimo_cmp.controllers.mpc.rti.RTINMPC`) is the
real-time iteration of the same problem (one Gauss-Newton SQP step per sample,
compiled sensitivities, DAQP), with the same weights, limits and estimator and
the horizon :data:`RTI_HORIZON`. Given a LinearModel it runs the same scheme on
it (one iteration is then the linear MPC's QP without terminal cost).
"""

from __future__ import annotations

import json
from collections import OrderedDict

import numpy as np

from mimo_cmp.controllers.decoupling import DynamicDecoupler, StaticDecoupler
from mimo_cmp.controllers.lqi import LQI
from mimo_cmp.controllers.mpc.formulation import MPCSettings
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.controllers.svd import SVDController
from mimo_cmp.plants.linear import LinearModel, linearize
from mimo_cmp.plants.params import Plant
from mimo_cmp.units import psi_to_kpa

__all__ = [
    "CACHE_SIZE",
    "DESIGN_P_OP_PSI",
    "MID_P_OP_PSI",
    "MPC_BACKENDS",
    "MPC_LTV_BACKENDS",
    "MPC_SETTINGS",
    "NEEDS_HEAD",
    "NMPC_NAMES",
    "OMEGA_C",
    "REGISTRY",
    "RTI_HORIZON",
    "SUPERVISED_SUFFIX",
    "clear_cache",
    "design_head",
    "design_model",
    "design_model_for",
    "known_names",
    "make",
    "midpoint_decouplers",
    "rebuild",
    "sequential_gains",
    "split_supervised",
    "supports_overrides",
]

#: Operating point of the design linearisation, psi.
DESIGN_P_OP_PSI = (1.5, 1.5, 1.5, 1.5)
#: Operating point of the "_mid" design: the midpoint of the profile step 1.5 -> (2, 1, 2, 1) psi,
#: where the shared walls are half-saturated (a secant linearisation of the move).
MID_P_OP_PSI = (1.75, 1.25, 1.75, 1.25)
#: Crossover frequency of the "_wc" static decoupler and of the SVD controller, rad/s
#: (the chambers' bandwidths are 1-30 rad/s; the coupling peaks at 3-10 rad/s).
OMEGA_C = 5.0
#: Parameter errors of the design head relative to the truth.
DESIGN_HEAD_ERRORS = {"volume": 1.10, "wall_max": 1.20, "resistance": 0.90}

#: Hyperparameters of every registered MPC and of the NMPC: the defaults of
#: :class:`~mimo_cmp.controllers.mpc.MPCSettings` (weights in 1/kPa^2 and 1/V^2, ``du_max`` in V per
#: sample; ``p_max`` and ``dp_max`` are 5 psi and 0.5 psi).
MPC_SETTINGS = {k: getattr(MPCSettings(), k) for k in ("horizon", "q_y", "r_u", "r_du", "du_max")}
#: Horizon of the registered real-time NMPC ``nmpc_rti``, samples (``docs/mpc.md``: why).
RTI_HORIZON = 20
#: Registered linear MPC name -> QP backend of :class:`~mimo_cmp.controllers.mpc.MPC`.
MPC_BACKENDS = {"mpc_osqp": "osqp", "mpc_daqp": "daqp", "mpc_cvxpy": "cvxpy:clarabel", "mpc_casadi": "casadi:qpoases"}

#: Registered re-linearised (LTV) MPC name -> QP backend of :class:`~mimo_cmp.controllers.mpc.ltv.LTVMPC`.
MPC_LTV_BACKENDS = {"mpc_ltv_daqp": "daqp", "mpc_ltv_osqp": "osqp"}

#: Most designs kept by the session cache (a design is a few kB to a few MB; tuning one takes seconds).
CACHE_SIZE = 128


class _DesignCache:
    """A bounded least-recently-used cache of deterministic designs (key -> value)."""

    def __init__(self, maxsize):
        self.maxsize = maxsize
        self._data = OrderedDict()

    def get(self, key, compute):
        """The cached value of ``key``, or ``compute()`` stored under it."""
        if key in self._data:
            self._data.move_to_end(key)
            return self._data[key]
        value = compute()
        self._data[key] = value
        while len(self._data) > self.maxsize:
            self._data.popitem(last=False)
        return value

    def clear(self):
        self._data.clear()

    def __len__(self):
        return len(self._data)


_CACHE = _DesignCache(CACHE_SIZE)


def clear_cache() -> None:
    """Forget every cached design (linearisations, tunings)."""
    _CACHE.clear()


def design_head(truth: Plant, errors=None) -> Plant:
    """A design head: the truth with multiplicative parameter errors (default :data:`DESIGN_HEAD_ERRORS`)."""
    errors = DESIGN_HEAD_ERRORS if errors is None else errors
    h = truth.head
    return truth.replace(head=h.replace(**{k: np.asarray(getattr(h, k)) * f for k, f in errors.items()}))


def _key(plant, dt, what):
    if isinstance(plant, Plant):
        return (what, json.dumps(plant.to_dict(), sort_keys=True, default=str), float(dt))
    return None


def design_model(plant_or_model, p_op_psi=DESIGN_P_OP_PSI) -> LinearModel:
    """The linear design model: a LinearModel as given, or a head's linearisation at ``p_op_psi``."""
    if isinstance(plant_or_model, LinearModel):
        return plant_or_model
    if isinstance(plant_or_model, Plant):
        key = ("lin", json.dumps(plant_or_model.to_dict(), sort_keys=True, default=str), tuple(p_op_psi))
        return _CACHE.get(key, lambda: linearize(plant_or_model.head, psi_to_kpa(np.asarray(p_op_psi, dtype=float))))
    raise TypeError(f"expected a Plant (design head) or a LinearModel, got {type(plant_or_model).__name__}")


def sequential_gains(plant: Plant, dt=0.01):
    """The automated sequential tuning of the design head (cached): a SequentialTuning."""
    from mimo_cmp.tuning import sequential_tuning

    if not isinstance(plant, Plant):
        raise TypeError("pi_tuned runs the paper's sequential tuning on a head: give a Plant (design head), "
                        f"not a {type(plant).__name__}")
    if abs(dt - 0.01) > 1e-12:
        raise ValueError("the sequential tuning simulates at the scenarios' dt = 0.01 s")
    return _CACHE.get(_key(plant, dt, "sequential"), lambda: sequential_tuning(plant))


def _tuned(ctrl_cls, plant_or_model, dt, name, per_loop=True, p_op_psi=DESIGN_P_OP_PSI, **kw):
    """Design ``ctrl_cls(**kw)`` on the design model; with a head, tune its loop gains on it."""
    model = design_model(plant_or_model, p_op_psi)
    proto = ctrl_cls(dt=dt, **kw).design(model)
    if not isinstance(plant_or_model, Plant):
        return proto
    from mimo_cmp.tuning import tune_loops

    if abs(dt - 0.01) > 1e-12:
        raise ValueError("loop tuning simulates at the scenarios' dt = 0.01 s")
    kp, ki = _CACHE.get(_key(plant_or_model, dt, name), lambda: tune_loops(plant_or_model, proto, per_loop=per_loop))
    return ctrl_cls(dt=dt, kp=kp, ki=ki, **kw).design(model)


def _pi_paper_t2(plant_or_model, dt=0.01):
    return IntegralSeparationPI.paper_table2(dt=dt)


def _pi_paper_t3(plant_or_model, dt=0.01):
    return IntegralSeparationPI.paper_table3(dt=dt)


def _pi_tuned(plant_or_model, dt=0.01):
    st = sequential_gains(plant_or_model, dt)
    return IntegralSeparationPI(dt=dt, **st.table3)


def _static(plant_or_model, dt=0.01):
    return _tuned(StaticDecoupler, plant_or_model, dt, "static_decoupler")


def _static_wc(plant_or_model, dt=0.01):
    return _tuned(StaticDecoupler, plant_or_model, dt, "static_decoupler_wc", omega_c=OMEGA_C)


def _dynamic(kind, p_op_psi=DESIGN_P_OP_PSI, suffix=""):
    def make_dynamic(plant_or_model, dt=0.01):
        return _tuned(DynamicDecoupler, plant_or_model, dt, f"dynamic_{kind}{suffix}", kind=kind,
                      p_op_psi=p_op_psi)

    make_dynamic.__name__ = f"make_dynamic_{kind}{suffix}"
    return make_dynamic


def _svd(plant_or_model, dt=0.01):
    # one common gain pair: the loops are directions, not zones
    return _tuned(SVDController, plant_or_model, dt, "svd", per_loop=False, omega=OMEGA_C)


def _lqi(plant_or_model, dt=0.01):
    return LQI(dt=dt).design(design_model(plant_or_model))


def _lqi_scheduled(plant_or_model, dt=0.01):
    from mimo_cmp.controllers.scheduled import ScheduledLQI

    if not isinstance(plant_or_model, Plant):
        raise TypeError("lqi_scheduled is designed on the design head's linearisations over a grid: give a Plant "
                        f"(design head), not a {type(plant_or_model).__name__}")
    return ScheduledLQI(head=plant_or_model, dt=dt).design()


def _dynamic_scheduled(kind):
    def make_dynamic_scheduled(plant_or_model, dt=0.01):
        from mimo_cmp.controllers.scheduled import ScheduledDecoupler

        if not isinstance(plant_or_model, Plant):
            raise TypeError(f"dynamic_{kind}_scheduled is designed on the design head's linearisations over a grid: "
                            f"give a Plant (design head), not a {type(plant_or_model).__name__}")
        fixed = _dynamic(kind)(plant_or_model, dt)  # its loop gains: tuned behind the nominal decoupler
        return ScheduledDecoupler(head=plant_or_model, kind=kind, kp=fixed.kp, ki=fixed.ki, dt=dt).design()

    make_dynamic_scheduled.__name__ = f"make_dynamic_{kind}_scheduled"
    return make_dynamic_scheduled


def _mpc(backend):
    def make_mpc(plant_or_model, dt=0.01, **overrides):
        from mimo_cmp.controllers.mpc import MPC

        return MPC(backend=backend, dt=dt, **overrides).design(design_model(plant_or_model))

    make_mpc.__name__ = f"make_mpc_{backend.replace(':', '_')}"
    return make_mpc


def _nmpc(plant_or_model, dt=0.01, **overrides):
    from mimo_cmp.controllers.mpc.nmpc import NMPC

    if not isinstance(plant_or_model, Plant):
        raise TypeError("nmpc predicts with the nonlinear head: give a Plant (design head), "
                        f"not a {type(plant_or_model).__name__}")
    return NMPC(head=plant_or_model, dt=dt, **overrides).design()


def _mpc_ltv(backend):
    def make_mpc_ltv(plant_or_model, dt=0.01, **overrides):
        from mimo_cmp.controllers.mpc.ltv import LTVMPC

        if not isinstance(plant_or_model, Plant):
            raise TypeError("the re-linearised MPC linearises the design head every step: give a Plant (design "
                            f"head), not a {type(plant_or_model).__name__}")
        return LTVMPC(head=plant_or_model, backend=backend, dt=dt, **{**MPC_SETTINGS, **overrides}).design()

    make_mpc_ltv.__name__ = f"make_mpc_ltv_{backend.replace(':', '_')}"
    return make_mpc_ltv


def _nmpc_rti(plant_or_model, dt=0.01, **overrides):
    from mimo_cmp.controllers.mpc.rti import RTINMPC

    kw = {"horizon": RTI_HORIZON, **overrides}
    if isinstance(plant_or_model, LinearModel):  # the same scheme on a linear model (= the linear MPC's QP)
        return RTINMPC(dt=dt, **kw).design(plant_or_model)
    if not isinstance(plant_or_model, Plant):
        raise TypeError(f"nmpc_rti is designed on a Plant (design head) or a LinearModel, got "
                        f"{type(plant_or_model).__name__}")
    return RTINMPC(head=plant_or_model, dt=dt, **kw).design()


#: the nonlinear MPC family (predicts with the head; takes hyperparameter overrides)
NMPC_NAMES = ("nmpc", "nmpc_rti")


#: Suffix of the supervised variant of a registered controller (:class:`~mimo_cmp.safety.Supervisor`).
SUPERVISED_SUFFIX = "+sup"
#: The overrides a supervisor takes (kPa): its interlock's limits.
_SUPERVISOR_OVERRIDES = ("dp_max", "p_max")


def split_supervised(name) -> tuple:
    """``(registered name, supervised)`` of a name: ``"lqi+sup"`` -> ``("lqi", True)``."""
    if isinstance(name, str) and name.endswith(SUPERVISED_SUFFIX):
        return name[: -len(SUPERVISED_SUFFIX)], True
    return name, False


def known_names() -> list:
    """Every name :func:`make` accepts: the registered controllers, then their supervised variants."""
    return list(REGISTRY) + [n + SUPERVISED_SUFFIX for n in REGISTRY]


def supports_overrides(name) -> bool:
    """Whether :func:`make` accepts hyperparameter overrides for ``name`` (the MPC family, supervised variants)."""
    base, supervised = split_supervised(name)
    return supervised or base in MPC_BACKENDS or base in MPC_LTV_BACKENDS or base in NMPC_NAMES


#: name -> factory(plant_or_model, dt) -> designed Controller
REGISTRY = {
    "pi_paper_t2": _pi_paper_t2,
    "pi_paper_t3": _pi_paper_t3,
    "pi_tuned": _pi_tuned,
    "static_decoupler": _static,
    "static_decoupler_wc": _static_wc,
    "dynamic_ideal": _dynamic("ideal"),
    "dynamic_simplified": _dynamic("simplified"),
    "dynamic_inverted": _dynamic("inverted"),
    "dynamic_ideal_mid": _dynamic("ideal", MID_P_OP_PSI, "_mid"),
    "svd": _svd,
    "lqi": _lqi,
    "lqi_scheduled": _lqi_scheduled,
    "dynamic_ideal_scheduled": _dynamic_scheduled("ideal"),
    **{name: _mpc(backend) for name, backend in MPC_BACKENDS.items()},
    **{name: _mpc_ltv(backend) for name, backend in MPC_LTV_BACKENDS.items()},
    "nmpc": _nmpc,
    "nmpc_rti": _nmpc_rti,
}


#: name -> operating point (psi) of the linear design model a registered controller is designed on
#: (``None``: designed on no linear model: the PIs' gains, the NMPC's head)
DESIGN_OP_PSI = {name: DESIGN_P_OP_PSI for name in REGISTRY}
DESIGN_OP_PSI.update({"pi_paper_t2": None, "pi_paper_t3": None, "pi_tuned": None, "nmpc": None, "nmpc_rti": None,
                      **{name: None for name in MPC_LTV_BACKENDS},
                      "lqi_scheduled": None, "dynamic_ideal_scheduled": None,
                      "dynamic_ideal_mid": MID_P_OP_PSI})


#: registered controllers whose factory needs a head (a Plant: to tune by simulation, to predict with, or to
#: linearise every step or over a grid); given a bare LinearModel they raise ``TypeError``
NEEDS_HEAD = frozenset({"pi_tuned", "nmpc", *MPC_LTV_BACKENDS, "lqi_scheduled", "dynamic_ideal_scheduled"})


def design_model_for(name, plant_or_model):
    """The design model the registered controller ``name`` is designed on (``None`` if none).

    With it, ``clone(make(name, p)).design(design_model_for(name, p))`` rebuilds the design.
    """
    name = split_supervised(name)[0]
    if name not in REGISTRY:
        raise KeyError(f"unknown controller {name!r}; registered: {', '.join(REGISTRY)}")
    if name == "nmpc_rti" and isinstance(plant_or_model, LinearModel):
        return plant_or_model  # the real-time scheme on a linear model (see its factory)
    op = DESIGN_OP_PSI[name]
    return None if op is None else design_model(plant_or_model, op)


def rebuild(name, ctrl, plant_or_model, **changes):
    """``ctrl`` with some hyperparameters changed, designed the way the registry designs ``name``.

    Unlike ``make(name, plant_or_model, **changes)``, every other hyperparameter of ``ctrl`` is
    kept (a non-default horizon, filter noise, tuned gains), and nothing is tuned again: the new
    controller is ``clone(ctrl, **changes)`` designed on :func:`design_model_for` ``(name,
    plant_or_model)``. For a controller built by :func:`make` with the same ``changes`` the two
    are the same controller (its commands bit for bit, ``tests/test_comparison.py``).

    Parameters
    ----------
    name : str
        Registry name of ``ctrl`` (with :data:`SUPERVISED_SUFFIX` for a supervised one).
    ctrl : Controller
        Built by :func:`make` ``(name, plant_or_model)`` or by hand with the same class.
    plant_or_model : Plant or LinearModel
        What ``ctrl`` is designed on.
    **changes
        As :func:`make`'s overrides: hyperparameters of the MPC family (e.g. ``dp_max=``, kPa); for a
        supervised controller also its interlock's ``dp_max`` and ``p_max`` (kPa), given to the
        wrapped controller too when it is of the MPC family, as :func:`make` does.

    Returns
    -------
    Controller
        A new controller (``ctrl`` is not changed), designed, with ``ctrl``'s ``name``.
    """
    from mimo_cmp.controllers.base import clone

    base, suffixed = split_supervised(name)
    if base not in REGISTRY:
        raise KeyError(f"unknown controller {base!r}; registered: {', '.join(REGISTRY)}")
    if suffixed:
        from mimo_cmp.safety import Supervisor

        if not isinstance(ctrl, Supervisor):
            raise TypeError(f"{name} names a supervised controller, got a {type(ctrl).__name__}")
        sup_kw = {k: changes[k] for k in _SUPERVISOR_OVERRIDES if k in changes}
        inner_kw = dict(changes) if supports_overrides(base) else {
            k: v for k, v in changes.items() if k not in _SUPERVISOR_OVERRIDES}
        inner = rebuild(base, ctrl.controller, plant_or_model, **inner_kw)
        out = Supervisor(**{**ctrl.hyperparameters(), "controller": inner, **sup_kw})
        out.name = ctrl.name
        return out
    if changes and not supports_overrides(base):
        raise TypeError(f"{base} takes no hyperparameter overrides (got {sorted(changes)}); only the MPCs do: "
                        f"{', '.join([*MPC_BACKENDS, *MPC_LTV_BACKENDS, *NMPC_NAMES])}")
    out = clone(ctrl, **changes)
    out.design(design_model_for(base, plant_or_model))
    return out


def midpoint_decouplers(dh):
    """The simplified and inverted dynamic decouplers designed at :data:`MID_P_OP_PSI` (not registered).

    The ``controllers`` study shows them beside the registered ``dynamic_ideal_mid``: name
    (``dynamic_simplified_mid``, ``dynamic_inverted_mid``) -> designed controller, loops tuned on ``dh``.
    """
    from mimo_cmp.tuning import tune_loops

    out = {}
    model = design_model(dh, MID_P_OP_PSI)
    for kind in ("simplified", "inverted"):
        proto = DynamicDecoupler(kind=kind).design(model)
        kp, ki = tune_loops(dh, proto)
        c = DynamicDecoupler(kind=kind, kp=kp, ki=ki).design(model)
        c.name = f"dynamic_{kind}_mid"
        out[c.name] = c
    return out


def make(name, plant_or_model, dt=0.01, *, supervised=False, **overrides):
    """Build the registered controller ``name`` (``KeyError`` lists the names).

    Parameters
    ----------
    name : str
        Registry name, optionally with :data:`SUPERVISED_SUFFIX`.
    plant_or_model : Plant or LinearModel
        What the controller is designed on (see the module docstring).
    dt : float, s
        Sample time.
    supervised : bool
        Wrap it in the safety supervisor (as the suffix does); its observer runs ``plant_or_model``.
    **overrides
        Only for the model predictive controllers (:data:`MPC_BACKENDS`, :data:`MPC_LTV_BACKENDS`
        and :data:`NMPC_NAMES`): hyperparameters over :data:`MPC_SETTINGS`, e.g. ``dp_max=`` (kPa);
        and for supervised variants ``dp_max`` and ``p_max`` (kPa, the interlock's limits). Any other
        controller given overrides raises ``TypeError``.

    Returns
    -------
    Controller
        Designed, with ``name`` set (``"<name>+sup"`` when supervised).
    """
    base, suffixed = split_supervised(name)
    if suffixed or supervised:
        return _make_supervised(base, plant_or_model, dt, overrides)
    try:
        factory = REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown controller {name!r}; registered: {', '.join(REGISTRY)}") from None
    if overrides and not supports_overrides(name):
        raise TypeError(f"{name} takes no hyperparameter overrides (got {sorted(overrides)}); only the MPCs do: "
                        f"{', '.join([*MPC_BACKENDS, *MPC_LTV_BACKENDS, *NMPC_NAMES])}")
    ctrl = factory(plant_or_model, dt, **overrides)
    ctrl.name = name
    return ctrl


def _make_supervised(base, plant_or_model, dt, overrides):
    """``base`` built by :func:`make` and wrapped in a :class:`~mimo_cmp.safety.Supervisor` on the same head."""
    from mimo_cmp.safety import Supervisor

    if base not in REGISTRY:
        raise KeyError(f"unknown controller {base!r}; registered: {', '.join(REGISTRY)}")
    if not isinstance(plant_or_model, Plant):
        raise TypeError("a supervised controller's observer runs the design head's equations: give a Plant "
                        f"(design head), not a {type(plant_or_model).__name__}")
    sup_kw = {k: overrides[k] for k in _SUPERVISOR_OVERRIDES if k in overrides}
    inner_kw = dict(overrides) if supports_overrides(base) else {
        k: v for k, v in overrides.items() if k not in _SUPERVISOR_OVERRIDES}
    inner = make(base, plant_or_model, dt, **inner_kw)
    ctrl = Supervisor(controller=inner, head=plant_or_model, **sup_kw)
    ctrl.name = base + SUPERVISED_SUFFIX
    return ctrl
