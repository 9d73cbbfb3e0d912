"""The MPC benchmarks: per-step solve time of every backend, OSQP's cost breakdown, agreement, limits.

The numbers of the ``mpc_benchmark`` study (``docs/mpc.md``): :func:`speed_table` (every
backend at every horizon, one closed-loop run each, solver time and whole step time, the step
over the solve and over the DAQP linear MPC's step in the same run; ``ltv:BACKEND`` rows are the
re-linearised MPC, :class:`~mimo_cmp.controllers.mpc.ltv.LTVMPC`; for the
real-time NMPC also its feedback and preparation phases, and every step's CPU time, which a
loaded machine inflates less than the wall time), :func:`rti_table` (the real-time NMPC
against the converged NMPC and the DAQP linear MPC on the same scenarios, as ratios in one
run), :func:`rti_qp_table` (the real-time NMPC's QPs replayed through the QP solvers it could
use), :func:`osqp_cost_table`, :func:`agreement_table` (first moves of every backend against
DAQP's on the same QPs), :func:`dp_table` (the wall differential limit) and
:func:`offset_free_table`. Timings are machine dependent and reported, never asserted.
"""


from __future__ import annotations

import time

import numpy as np

from mimo_cmp import metrics, validation
from mimo_cmp.controllers.base import Controller
from mimo_cmp.controllers.mpc import MPC
from mimo_cmp.controllers.mpc.nmpc import NMPC_KF_Q_P
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.evaluation.realtime import reference_us
from mimo_cmp.plants.linear import linearize, paper_model
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi, psi_to_kpa

#: The profile of the differential-pressure scenario, psi.
DP_PROFILE_PSI = (1.0, 1.4, 1.8, 1.8)
#: Default wall limit of the scenario, kPa (0.5 psi).
DP_MAX_KPA = psi_to_kpa(0.5)
HORIZONS = (10, 20, 50)
BACKENDS = ("osqp", "daqp", "cvxpy:osqp", "cvxpy:clarabel", "casadi:qpoases", "casadi:osqp", "casadi:daqp", "ltv:daqp",
            "ltv:osqp", "do-mpc", "nmpc", "nmpc_rti")
#: the real-time NMPC's entry of the speed table (:class:`~mimo_cmp.controllers.mpc.rti.RTINMPC`)
RTI_BACKEND = "nmpc_rti"


def design_model_linearised(plant: Plant):
    """The head linearised at the profile's end point (15 states)."""
    return linearize(plant, psi_to_kpa(np.array(DP_PROFILE_PSI)))


def dp_scenario(duration=3.0, seed=0) -> Scenario:
    """Vented head to the radial profile :data:`DP_PROFILE_PSI` at t = 0."""
    return Scenario.step_psi(before_psi=[0.0] * 4, after_psi=list(DP_PROFILE_PSI), duration=duration, seed=seed,
                             name="dp_profile")


def nmpc_scenario(duration=0.5, seed=0) -> Scenario:
    """A small profile change from 1 psi (where the NMPC's NLP converges, see docs/mpc.md)."""
    return Scenario.step_psi(before_psi=[1.0] * 4, after_psi=[1.2, 1.3, 1.3, 1.2], duration=duration, seed=seed,
                             name="nmpc_small_step")


def speed_scenario(duration=4.0, seed=0) -> Scenario:
    """The profile, then (at 2 s) all zones to 1.2 psi."""
    sp = psi_to_kpa(np.array([DP_PROFILE_PSI, [1.2] * 4]))
    return Scenario(duration, [0.0, duration / 2], sp, p0=np.zeros(4), seed=seed, name="mpc_speed")


def parse_backend_spec(spec):
    """Backend name, QP form and solver settings of a speed-table entry.

    Parameters
    ----------
    spec : str
        ``NAME[/FORM][@KEY=VALUE,...]``: a backend of
        :func:`~mimo_cmp.controllers.mpc.controller.make_backend`, optionally
        the QP form (``condensed`` or ``sparse``) and settings over the
        backend's defaults (values: ``true``/``false``, numbers, else strings),
        e.g. ``"osqp@lq_warm_start=false"``.

    Returns
    -------
    name : str
    form : {"condensed", "sparse"} or None
        ``None``: the backend's default form.
    settings : dict
    """
    head, _, tail = str(spec).partition("@")
    name, form = head, None
    if head.endswith("/condensed") or head.endswith("/sparse"):
        name, form = head.rsplit("/", 1)
    settings = {}
    for item in filter(None, tail.split(",")):
        key, eq, val = item.partition("=")
        if not eq or not key:
            raise ValueError(f"backend spec {spec!r}: settings must be KEY=VALUE, got {item!r}")
        low = val.strip().lower()
        if low in ("true", "false"):
            v = low == "true"
        else:
            try:
                v = int(val)
            except ValueError:
                try:
                    v = float(val)
                except ValueError:
                    v = val
        settings[key.strip()] = v
    return name, form, settings


class _Recorder(Controller):
    """Delegates to a controller and keeps ``info.solve_time``, statuses, the two phases of a real-time NMPC
    (``feedback_time``, ``preparation_time``, NaN for others), the wall time of every step (``perf_counter`` around
    the controller's ``step`` alone: the recorder's own bookkeeping, and its CPU clock, a system call of a
    microsecond or more, are outside it), its CPU time, and the wall time of reading the step's record
    (``info``) after it: a controller that assembles its record when it is read (the linear MPC's one-run path)
    spends that time after the command is out, and the tables show it (``record_median_us``)."""

    def __init__(self, inner):
        super().__init__(dt=inner.dt, u_min=inner.u_min, u_max=inner.u_max)
        self.inner = inner
        self.name = inner.name
        self._clear()

    def _clear(self):
        self.solve_times, self.statuses, self.iterations, self.step_times = [], [], [], []
        self.feedback_times, self.preparation_times, self.cpu_times, self.record_times = [], [], [], []

    def reset(self, *, y0=None, u0=None):
        self.inner.reset(y0=y0, u0=u0)
        self._clear()

    def step(self, y, r):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        u = self.inner.step(y, r)
        t1 = time.perf_counter()
        self.cpu_times.append(time.thread_time() - c0)
        self.step_times.append(t1 - t0)
        t2 = time.perf_counter()
        self._info = self.inner.info
        self.record_times.append(time.perf_counter() - t2)
        self.solve_times.append(self._info.solve_time)
        self.statuses.append(self._info.status)
        self.iterations.append(self._info.iterations)
        self.feedback_times.append(getattr(self._info, "feedback_time", np.nan))
        self.preparation_times.append(getattr(self._info, "preparation_time", np.nan))
        return u

    def hyperparameters(self):
        return self.inner.hyperparameters()


def _row(be, N, rec, res, run_sc):
    """One row of the speed table from a recorded closed-loop run (the first step, with the setup, left out)."""
    st = np.array(rec.solve_times[1:]) * 1e6
    full = np.array(rec.step_times[1:]) * 1e6
    cpu = np.array(rec.cpu_times[1:]) * 1e6
    fb = np.array(rec.feedback_times[1:]) * 1e6
    pr = np.array(rec.preparation_times[1:]) * 1e6
    phases = np.all(np.isfinite(fb))
    return {
        "backend": be, "N": N,
        "solve_median_us": np.median(st), "solve_p99_us": np.percentile(st, 99), "solve_max_us": st.max(),
        "step_median_us": np.median(full), "step_p99_us": np.percentile(full, 99),
        "step_cpu_median_us": np.median(cpu), "step_cpu_p99_us": np.percentile(cpu, 99),
        "record_median_us": np.median(np.array(rec.record_times[1:]) * 1e6),
        "feedback_median_us": np.median(fb) if phases else np.nan,
        "feedback_p99_us": np.percentile(fb, 99) if phases else np.nan,
        "preparation_median_us": np.median(pr) if phases else np.nan,
        "preparation_p99_us": np.percentile(pr, 99) if phases else np.nan,
        "iter_median": float(np.median(rec.iterations[1:])),
        "n_not_ok": int(sum(s != "ok" for s in rec.statuses)), "n_fallback": int(res.fallback.sum()),
        "scenario": run_sc.name, "n_steps": run_sc.n_steps,
        "max_dp_psi": kpa_to_psi(float(np.max(np.abs(np.diff(res.p, axis=-1))))),
    }


def speed_table(plant, *, horizons=HORIZONS, backends=BACKENDS, duration=4.0, nmpc_duration=0.5,
                nmpc_max_horizon=20, seed=0, design_model="linearised", log=print):
    """Per-step times of every backend at every horizon (one closed-loop run each).

    The NMPC and do-mpc run :func:`nmpc_scenario` / a short :func:`speed_scenario` (their steps
    cost milliseconds); the real-time NMPC runs the speed scenario like the linear MPCs.
    ``ratio_to_osqp`` is the solve median over OSQP's at the same N; ``step_ratio_to_daqp``
    the whole-step median over the DAQP linear MPC's at the same N, in the same run. ``step_*``: the controller's
    ``step`` call (:class:`_Recorder`); ``record_median_us``: reading its record (``info``) after it, outside
    ``step_*``; ``reference_us``: the machine's speed index
    (:func:`~mimo_cmp.evaluation.realtime.reference_us`) just before each run (this 2-core machine's speed moves
    by up to 2x within minutes: compare rows of one run, or normalise by it).
    """
    import pandas as pd

    model = design_model_linearised(plant) if design_model == "linearised" else paper_model()
    sc = speed_scenario(duration, seed)
    rows, settings = [], {}
    for N in horizons:
        for be in backends:
            if be == "nmpc" and N > nmpc_max_horizon:
                log(f"  skip nmpc at N={N} (> {nmpc_max_horizon}: seconds per step)")
                continue
            try:
                if be == RTI_BACKEND:
                    from mimo_cmp.controllers.mpc.rti import RTINMPC

                    ctrl = RTINMPC(head=plant.head, horizon=N, dp_max=DP_MAX_KPA).design()
                elif be == "nmpc":
                    from mimo_cmp.controllers.mpc.nmpc import NMPC

                    ctrl = NMPC(head=plant.head, horizon=N, dp_max=DP_MAX_KPA).design()
                elif be.startswith("ltv:"):  # the re-linearised MPC on the same head
                    from mimo_cmp.controllers.mpc.ltv import LTVMPC

                    name, form, st = parse_backend_spec(be[4:])
                    ctrl = LTVMPC(head=plant.head, backend=name, qp_form=form, solver_settings=st, horizon=N,
                                  dp_max=DP_MAX_KPA).design()
                elif be == "do-mpc":
                    import do_mpc  # noqa: F401  (optional)

                    from mimo_cmp.controllers.mpc.dompc_baseline import DoMPCBaseline

                    ctrl = DoMPCBaseline(horizon=N, dp_max=DP_MAX_KPA).design(model)
                else:  # e.g. "osqp", "osqp/condensed", "osqp@lq_warm_start=false,rho=0.01"
                    name, form, st = parse_backend_spec(be)
                    ctrl = MPC(backend=name, qp_form=form, solver_settings=st, horizon=N,
                               dp_max=DP_MAX_KPA).design(model)
            except (ImportError, ValueError) as exc:  # optional solvers that are not installed
                log(f"  skip {be}: {exc}")
                continue
            rec = _Recorder(ctrl)
            ref_us = reference_us(50)  # the machine's speed just before this run
            # the NLP is slow: a shorter run (the profile transient) is enough to time it
            if be == "nmpc":
                run_sc = nmpc_scenario(min(duration, nmpc_duration), seed)
            elif be == "do-mpc":
                run_sc = speed_scenario(min(duration, nmpc_duration), seed)
            else:
                run_sc = sc
            res = simulate(plant, rec, run_sc)
            hp = ctrl.hyperparameters()
            settings[be] = hp.get("solver_settings", hp.get("ipopt_options"))
            if be == RTI_BACKEND:
                settings[be] = {"daqp": hp["solver_settings"], "sensitivities": ctrl.design_info()["sensitivities"]}
            rows.append({**_row(be, N, rec, res, run_sc), "reference_us": ref_us})
            log(f"  N={N} {be}: median {rows[-1]['solve_median_us']:.0f} us, p99 {rows[-1]['solve_p99_us']:.0f} us")
    df = pd.DataFrame(rows)
    ref = df[df.backend == "osqp"].set_index("N")["solve_median_us"] if (df.backend == "osqp").any() else {}
    df["ratio_to_osqp"] = [r.solve_median_us / ref.get(r.N, np.nan) for r in df.itertuples()]
    # the whole step against the solver's own call, and against the DAQP linear MPC's step in the same run
    # (the machine's load scales both: the ratios are what a loaded machine can still compare)
    df["step_over_solve"] = df["step_median_us"] / df["solve_median_us"]
    dref = df[df.backend == "daqp"].set_index("N")["step_median_us"] if (df.backend == "daqp").any() else {}
    df["step_ratio_to_daqp"] = [r.step_median_us / dref.get(r.N, np.nan) for r in df.itertuples()]
    df["p99_under_10ms"] = df["solve_p99_us"] < 1e4
    return df, settings


def rti_table(plant, *, horizon=20, duration=4.0, nmpc_duration=0.5, seed=0, log=print):
    """The real-time NMPC against the converged NMPC and the DAQP linear MPC, as ratios within one run.

    Three controllers at horizon ``horizon``: ``nmpc_rti`` (:class:`~mimo_cmp.controllers.mpc.rti.RTINMPC`),
    ``nmpc`` (IPOPT, the accuracy reference) and ``mpc_daqp`` (the linear MPC on the linearised head),
    each on the speed scenario (``duration`` s; the NMPC only on its first ``nmpc_duration`` s, an
    NLP per step is slow) and on :func:`nmpc_scenario` (a small step from 1 psi, where all three run
    the same samples). Wall and CPU time per step, the real-time NMPC's feedback and preparation
    phases, and the ratios of the real-time NMPC's medians to each other controller's on the same
    scenario.

    Returns
    -------
    table : DataFrame
        One row per (controller, scenario): the columns of :func:`speed_table` plus
        ``rti_step_ratio`` (this row's whole-step median over the real-time NMPC's on the same
        scenario) and ``rti_cpu_ratio`` (the same for CPU time).
    settings : dict
        Solver settings and how the sensitivities were evaluated (compiled or VM).
    """
    import pandas as pd

    from mimo_cmp.controllers.mpc.nmpc import NMPC
    from mimo_cmp.controllers.mpc.rti import RTINMPC

    model = design_model_linearised(plant)
    makers = {
        RTI_BACKEND: lambda: RTINMPC(head=plant.head, horizon=horizon, dp_max=DP_MAX_KPA).design(),
        "nmpc": lambda: NMPC(head=plant.head, horizon=horizon, dp_max=DP_MAX_KPA).design(),
        "mpc_daqp": lambda: MPC(backend="daqp", horizon=horizon, dp_max=DP_MAX_KPA).design(model),
    }
    scenarios = {"mpc_speed": speed_scenario(duration, seed), "nmpc_small_step": nmpc_scenario(nmpc_duration, seed)}
    rows, settings = [], {}
    for sc_name, sc in scenarios.items():
        for name, make in makers.items():
            run_sc = speed_scenario(min(duration, nmpc_duration), seed) if (name == "nmpc" and sc_name == "mpc_speed") \
                else sc
            ctrl = make()
            rec = _Recorder(ctrl)
            ref_us = reference_us(50)  # the machine's speed just before this run (it moves by up to 2x)
            res = simulate(plant, rec, run_sc)
            row = _row(name, horizon, rec, res, run_sc)
            row["scenario_group"] = sc_name
            row["reference_us"] = ref_us
            rows.append(row)
            settings[name] = ctrl.design_info() if name == RTI_BACKEND else ctrl.hyperparameters().get(
                "solver_settings", ctrl.hyperparameters().get("ipopt_options"))
            log(f"  {name} on {run_sc.name}: step median {row['step_median_us']:.0f} us")
    df = pd.DataFrame(rows)
    for grp, sub in df.groupby("scenario_group"):
        r = sub[sub.backend == RTI_BACKEND].iloc[0]
        df.loc[sub.index, "rti_step_ratio"] = sub.step_median_us / r.step_median_us
        df.loc[sub.index, "rti_cpu_ratio"] = sub.step_cpu_median_us / r.step_cpu_median_us
    df["step_median_under_1ms"] = df["step_median_us"] < 1e3
    df["step_p99_under_5ms"] = df["step_p99_us"] < 5e3
    df["feedback_median_under_300us"] = df["feedback_median_us"] < 300.0
    return df, settings


#: disturbance models compared by :func:`disturbance_model_table`, and the cheap controllers shown beside them
DISTURBANCE_MODELS = ("input", "output")
DISTURBANCE_REFERENCES = ("pi_paper_t2", "lqi", "mpc_daqp")


def disturbance_model_table(truth, *, horizon=20, seed=0):
    """The real-time NMPC with each disturbance model on the comparison's disturbance scenarios.

    Designed on the design head of ``truth`` (:func:`mimo_cmp.registry.design_head`), judged on
    ``truth`` with noise, on the supply drop, the leak and the pad load of the comparison's suite
    (same noise seeds as the default comparison with ``seed``), each against its event-free twin
    (:func:`mimo_cmp.evaluation.runs.run_controller`). The linear PI, LQI and DAQP MPC of the
    registry are shown beside them (each scenario's best of all controllers is in the comparison).

    Returns
    -------
    DataFrame
        One row per (controller, scenario): event IAE, peak deviation and recovery time (psi s,
        psi, s), and ``ratio_to_best`` (over the best row of the same scenario in this table).
    """
    import pandas as pd

    from mimo_cmp import scenarios as suite_mod
    from mimo_cmp.controllers.mpc.rti import RTINMPC
    from mimo_cmp.evaluation.runs import run_controller
    from mimo_cmp.registry import design_head, make

    design = design_head(truth)
    entries = [e for e in suite_mod.suite(seed=seed) if e.group == "disturbance"]
    ctrls = {f"nmpc_rti ({d} disturbance)": RTINMPC(head=design, horizon=horizon, disturbance=d).design()
             for d in DISTURBANCE_MODELS}
    ctrls.update({name: make(name, design) for name in DISTURBANCE_REFERENCES})
    rows = []
    for name, c in ctrls.items():
        out, _, _ = run_controller(name, c, entries, truth)
        for e, r in zip(entries, out):
            rows.append({"controller": name, "scenario": e.name, "event_iae_psi_s": r["event_iae_psi_s"],
                         "event_peak_dev_psi": r["event_peak_dev_psi"], "event_recovery_s": r["event_recovery_s"],
                         "n_fallback": r["n_fallback"]})
    df = pd.DataFrame(rows)
    df["ratio_to_best"] = df.event_iae_psi_s / df.groupby("scenario").event_iae_psi_s.transform("min")
    return df


#: the filter tunings of :func:`estimator_tradeoff_table`: process noise of the chamber pressures ``kf_q_p`` and
#: the disturbance's random walk ``kf_q_d`` (kPa^2 per sample), in pairs; the first is the real-time NMPC's default
#: (:data:`~mimo_cmp.controllers.mpc.nmpc.NMPC_KF_Q_P`, :data:`~mimo_cmp.controllers.mpc.rti.RTI_KF_Q_D`), the
#: next three raise ``kf_q_p`` alone, the last two raise ``kf_q_d`` with it
ESTIMATOR_KF_Q_P = (1e-3, 0.03, 0.1, 1.0, 0.1, 0.1)
ESTIMATOR_KF_Q_D = (1.0, 1.0, 1.0, 1.0, 3.0, 10.0)
#: controllers shown beside the real-time NMPC in :func:`estimator_tradeoff_table`
ESTIMATOR_REFERENCES = ("pi_paper_t2", "lqi")


def estimator_tradeoff_table(truth, *, horizon=20, seed=0, kf_q_p=ESTIMATOR_KF_Q_P, kf_q_d=ESTIMATOR_KF_Q_D,
                             kf_adapt=None):
    """The real-time NMPC's filter: coupling on the single-chamber steps against disturbance rejection.

    The real-time NMPC (designed on the design head of ``truth``, told each scenario's wall limit as the
    comparison tells it, :func:`~mimo_cmp.evaluation.table.told_limits`) with each filter tuning
    ``(kf_q_p[i], kf_q_d[i])`` (the plain filter unless ``kf_adapt`` is given; with it ``kf_q_d`` is the
    event level) on the comparison's four single-chamber steps and three disturbance
    scenarios (same noise seeds as the default comparison with ``seed``), and the paper's PI and LQI on the
    same. A larger ``kf_q_p`` lets the filter follow the measured pressures, so the neighbours of a stepped
    chamber are held closer, but the innovation then goes to the pressure states instead of the
    valve-offset estimate, and disturbances are rejected more slowly; a larger ``kf_q_d`` moves the other
    way (``docs/mpc.md``).

    Parameters
    ----------
    truth : Plant
    horizon : int
    seed : int
    kf_q_p, kf_q_d : sequence of float, kPa^2 per sample
        The pressures' process noise and the disturbance's random walk, in pairs (the same length; ``kf_q_d``
        > 0); ``kf_q_d = None``: :data:`~mimo_cmp.controllers.mpc.rti.RTI_KF_Q_D` for every one.
    kf_adapt : DisturbanceAdaptation, optional
        The filter's adaptation (default None: a sweep of fixed noises; the registered real-time NMPC has
        :data:`~mimo_cmp.controllers.mpc.rti.RTI_KF_ADAPT`, :func:`estimator_adaptation_table`).

    Returns
    -------
    DataFrame
        One row per (controller, scenario): ``kf_q_p`` and ``kf_q_d`` (NaN for the references), the coupling peak (psi) and
        response time (s) of the steps, the event IAE (psi s) of the disturbances, and
        ``coupling_over_pi`` (over the paper's PI's on the same step) and ``iae_over_best_reference`` (over
        the best reference controller's on the same disturbance).
    """
    import pandas as pd

    from mimo_cmp import scenarios as suite_mod
    from mimo_cmp.controllers.mpc.rti import RTI_KF_Q_D, RTINMPC
    from mimo_cmp.evaluation.table import controller_rows
    from mimo_cmp.registry import design_head, make

    kf_q_p = [float(q) for q in kf_q_p]
    if not kf_q_p or not all(np.isfinite(q) and q >= 0 for q in kf_q_p):
        raise ValueError(f"kf_q_p must be finite and >= 0, got {kf_q_p}")
    kf_q_d = [RTI_KF_Q_D] * len(kf_q_p) if kf_q_d is None else [float(q) for q in kf_q_d]
    if len(kf_q_d) != len(kf_q_p) or not all(np.isfinite(q) and q > 0 for q in kf_q_d):
        raise ValueError(f"kf_q_d must be finite, > 0 and one per kf_q_p ({len(kf_q_p)}), got {kf_q_d}")
    design = design_head(truth)
    entries = [e for e in suite_mod.suite(seed=seed) if e.group in ("single", "disturbance")]
    rows = []

    def add(name, q, qd, e, r):
        rows.append({"controller": name, "kf_q_p": q, "kf_q_d": qd, **_filter_metrics(e, r)})

    for q, qd in zip(kf_q_p, kf_q_d):
        rti = RTINMPC(head=design, horizon=horizon, kf_q_p=q, kf_q_d=qd, kf_adapt=kf_adapt).design()
        by_name, _, _ = controller_rows("nmpc_rti", rti, entries, design, truth)
        for e in entries:
            add("nmpc_rti", q, qd, e, by_name[e.name])
    for name in ESTIMATOR_REFERENCES:
        by_name, _, _ = controller_rows(name, make(name, design), entries, design, truth)
        for e in entries:
            add(name, np.nan, np.nan, e, by_name[e.name])
    return _with_reference_ratios(pd.DataFrame(rows), ["scenario"])


def _filter_metrics(entry, row):
    """The filter tables' columns of one run: scenario, group, and the coupling peak (psi) and response time (s)
    of a single-chamber step or the event IAE (psi s) of a disturbance (NaN where they do not apply)."""
    step, event = entry.group == "single", entry.group == "disturbance"
    return {"scenario": entry.name, "group": entry.group,
            "coupling_peak_psi": row["coupling_peak_psi"] if step else np.nan,
            "response_time_s": row["response_time_s"] if step else np.nan,
            "event_iae_psi_s": row["event_iae_psi_s"] if event else np.nan}


def _with_reference_ratios(df, keys):
    """``df`` with ``coupling_over_pi`` (over the paper's PI's coupling peak with the same ``keys``) and
    ``iae_over_best_reference`` (over the smallest event IAE of :data:`ESTIMATOR_REFERENCES` with the same ``keys``)."""
    ref = df[df.controller.isin(ESTIMATOR_REFERENCES)]
    pi = ref[ref.controller == "pi_paper_t2"].set_index(keys)["coupling_peak_psi"]
    best = ref.groupby(keys)["event_iae_psi_s"].min()
    at = list(zip(*(df[k] for k in keys))) if len(keys) > 1 else list(df[keys[0]])
    df["coupling_over_pi"] = np.where(df.group == "single", df.coupling_peak_psi / pi.reindex(at).to_numpy(), np.nan)
    df["iae_over_best_reference"] = np.where(df.group == "disturbance",
                                             df.event_iae_psi_s / best.reindex(at).to_numpy(), np.nan)
    return df


#: the noise seeds of :func:`estimator_adaptation_table` (the default comparison's is 0)
ADAPTATION_SEEDS = (0, 1, 2, 3, 4, 5)
#: the real-time NMPC's filters compared by :func:`estimator_adaptation_table`: the registered one, and the plain
#: filter with the converged NMPC's pressure process noise (the default before the adaptation)
ADAPTATION_VARIANTS = {"adaptive": {}, "plain": {"kf_adapt": None, "kf_q_p": NMPC_KF_Q_P}}


def estimator_adaptation_table(truth, *, horizon=20, seeds=ADAPTATION_SEEDS, variants=None):
    """The real-time NMPC with and without its filter's adaptation, over several noise seeds.

    The coupling peak of a single-chamber step, read on the measured pressures, is a maximum over a few
    hundred noisy samples of three neighbours: it moves by a few per cent with the noise's seed and is
    quantised by the sensor's converter (0.00023 psi a count). This table says what the real-time NMPC's
    filter (:class:`~mimo_cmp.controllers.mpc.estimation.DisturbanceAdaptation`) does beyond one seed:
    each variant, and the paper's PI and LQI, on the comparison's four single-chamber steps and three
    disturbances (told each scenario's wall limit as the comparison tells it) for every seed in ``seeds``.

    Parameters
    ----------
    truth : Plant
    horizon : int, samples
    seeds : sequence of int
        Suite seeds (:func:`mimo_cmp.scenarios.suite`).
    variants : dict of str -> dict, optional
        Label to the real-time NMPC's keyword overrides (default :data:`ADAPTATION_VARIANTS`: the registered
        filter, and the plain filter with the converged NMPC's ``kf_q_p``, the default before the adaptation).

    Returns
    -------
    DataFrame
        One row per (seed, controller or variant, scenario): ``variant`` ("" for the references), the coupling
        peak (psi) and response time (s) of the steps, the event IAE (psi s) of the disturbances,
        ``coupling_over_pi`` (over the paper's PI's, same step and seed) and ``iae_over_best_reference``
        (over the better of the PI's and LQI's, same disturbance and seed).
    """
    import pandas as pd

    from mimo_cmp import scenarios as suite_mod
    from mimo_cmp.controllers.mpc.rti import RTINMPC
    from mimo_cmp.evaluation.table import controller_rows
    from mimo_cmp.registry import design_head, make

    seeds = [validation.nonnegative_int("seed", s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must name at least one seed")
    variants = dict(ADAPTATION_VARIANTS if variants is None else variants)
    if not variants or not all(isinstance(kw, dict) for kw in variants.values()):
        raise ValueError("variants must map at least one label to a dict of the real-time NMPC's keyword overrides")
    design = design_head(truth)
    rows = []
    for seed in seeds:
        entries = [e for e in suite_mod.suite(seed=seed) if e.group in ("single", "disturbance")]
        runs = [(label, "nmpc_rti", RTINMPC(head=design, horizon=horizon, **kw).design())
                for label, kw in variants.items()]
        runs += [("", name, make(name, design)) for name in ESTIMATOR_REFERENCES]
        for label, name, ctrl in runs:
            by_name, _, _ = controller_rows(name, ctrl, entries, design, truth)
            rows += [{"seed": seed, "controller": name, "variant": label, **_filter_metrics(e, by_name[e.name])}
                     for e in entries]
    return _with_reference_ratios(pd.DataFrame(rows), ["seed", "scenario"])


def adaptation_summary(df):
    """Per variant of :func:`estimator_adaptation_table`: over all seeds, the coupling ratios' median and
    maximum and how many steps exceed the PI's, and the event-IAE ratios' maximum per disturbance."""
    import pandas as pd

    out = []
    for label, g in df[df.controller == "nmpc_rti"].groupby("variant", sort=False):
        c = g[g.group == "single"].coupling_over_pi
        row = {"variant": label, "n_seeds": g.seed.nunique(), "coupling_over_pi_median": float(c.median()),
               "coupling_over_pi_max": float(c.max()), "steps_above_pi": int((c > 1.0).sum()), "n_steps": int(c.size)}
        for sc, gi in g[g.group == "disturbance"].groupby("scenario"):
            row[f"{sc}_iae_over_best_max"] = float(gi.iae_over_best_reference.max())
        out.append(row)
    return pd.DataFrame(out)


#: the move blocks compared by :func:`move_blocking_table`: the default (``"auto"``) and a command per sample
BLOCKING_VARIANTS = ("auto", None)


def move_blocking_table(truth, *, horizon=20, seed=0, blocks=BLOCKING_VARIANTS, scenarios=None):
    """The real-time NMPC with and without move blocking on the comparison's nominal scenarios.

    The real-time NMPC designed on the design head of ``truth`` and told each scenario's wall limit as the
    comparison tells it, with each ``move_blocking`` in ``blocks``, on every step and disturbance scenario of
    the default suite (seed ``seed``; the fault scenarios are left out: a bare controller's outcome there is
    the supervisor's business, :mod:`mimo_cmp.safety`), timed in the same run.

    Parameters
    ----------
    truth : Plant
    horizon : int, samples
    seed : int
    blocks : sequence
        ``move_blocking`` values (``"auto"``, ``None``, or block lengths summing to ``horizon``).
    scenarios : sequence of str, optional
        Only these suite entries (default: every non-fault entry).

    Returns
    -------
    DataFrame
        One row per (blocking, scenario): ``move_blocking`` (its blocks, or "none"), ``qp_commands``, the
        response time (s) and coupling peak (psi) of the steps, the event IAE (psi s) of the disturbances, the
        wall excess (psi), ``step_median_us`` (the median of the controller's per-scenario step medians in this
        run), and ``response_minus_unblocked_s`` / ``coupling_over_unblocked`` / ``iae_over_unblocked`` against
        the rows of ``move_blocking=None`` (when it is among ``blocks``).
    """
    import pandas as pd

    from mimo_cmp import scenarios as suite_mod
    from mimo_cmp.controllers.mpc.rti import RTINMPC
    from mimo_cmp.evaluation.table import controller_rows
    from mimo_cmp.registry import design_head

    design = design_head(truth)
    entries = [e for e in suite_mod.suite(seed=seed) if e.group != "fault"]
    if scenarios is not None:
        known = {e.name for e in entries}
        unknown = sorted(set(scenarios) - known)
        if unknown:
            raise ValueError(f"unknown or fault scenario(s) {unknown}; known: {sorted(known)}")
        entries = [e for e in entries if e.name in set(scenarios)]
    rows = []
    for b in blocks:
        rti = RTINMPC(head=design, horizon=horizon, move_blocking=b).design()
        label = "none" if rti.blocks is None else "-".join(str(x) for x in rti.blocks)
        by_name, timing, _ = controller_rows("nmpc_rti", rti, entries, design, truth)
        step_us = float(np.median([t["step_median_us"] for t in timing])) if timing else np.nan
        for e in entries:
            r = by_name[e.name]
            rows.append({"move_blocking": label, "qp_commands": rti._nU, "scenario": e.name, "group": e.group,
                         "response_time_s": r["response_time_s"] if e.group != "disturbance" else np.nan,
                         "coupling_peak_psi": r["coupling_peak_psi"] if e.group == "single" else np.nan,
                         "event_iae_psi_s": r["event_iae_psi_s"] if e.group == "disturbance" else np.nan,
                         "dp_excess_peak_psi": r["dp_excess_peak_psi"], "step_median_us": step_us})
    df = pd.DataFrame(rows)
    if (df.move_blocking == "none").any():
        ref = df[df.move_blocking == "none"].set_index("scenario")
        df["response_minus_unblocked_s"] = df.response_time_s - ref.response_time_s.reindex(df.scenario).to_numpy()
        df["coupling_over_unblocked"] = df.coupling_peak_psi / ref.coupling_peak_psi.reindex(df.scenario).to_numpy()
        df["iae_over_unblocked"] = df.event_iae_psi_s / ref.event_iae_psi_s.reindex(df.scenario).to_numpy()
    return df


def _rti_qps(plant, horizon, duration, seed):
    """The QPs of one closed-loop run of the real-time NMPC on the speed scenario, as explicit dense QPs.

    Returns the controller and, per step, ``(H, g, A, lo, hi, M, du, dl, u0)``: the Hessian, the gradient,
    every row (the bounds first), their bounds (``+-inf``), the least-distance form the controller solved,
    and the first move it applied (V).
    """
    from scipy.linalg import lapack

    from mimo_cmp.controllers.mpc.rti import RTINMPC

    ctrl = RTINMPC(head=plant.head, horizon=horizon, dp_max=DP_MAX_KPA).design()
    taken = []
    step_member = ctrl._step_member

    def tap(m, y, r):
        # this sample's QP data, copied: the controller reuses its buffers in the next preparation
        prep = {k: np.array(v) if isinstance(v, np.ndarray) else v for k, v in (m.prep or {}).items()}
        out = step_member(m, y, r)
        _, vU, du, dl = m.last_qp
        taken.append((prep, vU, du, dl, out.u))
        return out

    ctrl._step_member = tap
    simulate(plant, ctrl, speed_scenario(duration, seed))
    nU, n, sig = ctrl._nU, ctrl._n, ctrl._sigma
    qps = []
    for prep, vU, du, dl, u in taken:
        RU, _ = lapack.dtrtri(prep["RUi"], lower=0)
        R = np.zeros((n, n))
        R[:nU, :nU] = RU
        R[nU:, nU:] = sig * np.eye(n - nU)
        v = np.concatenate([vU, ctrl._vS])
        M = np.array(prep["M"])
        A = M @ R
        Mv = M @ v
        hi = np.where(du >= 1e30, np.inf, du - Mv)
        lo = np.where(dl <= -1e30, -np.inf, dl - Mv)
        qps.append((R.T @ R, R.T @ v, A, lo, hi, M, du.copy(), dl.copy(), np.array(u)))
    return ctrl, qps


def rti_qp_table(plant, *, horizon=20, duration=4.0, seed=0):
    """The real-time NMPC's QPs replayed through the QP solvers it could use: which to choose, measured.

    The condensed QPs of one closed-loop run (speed scenario) are solved again, each split the way
    the real-time scheme needs it: what can be done before the measurement (``prepare_*``: the
    matrices change every sample) and what must wait for it (``feedback_*``: new vectors, the solve).
    Each replay runs on one BLAS thread, as the controller's step does
    (:class:`~mimo_cmp.codegen.SingleThreadedBLAS`).

    * ``daqp, least-distance form (the RTI's)``: Cholesky and triangular inverse (LAPACK) and the
      rows ``A R^{-1}`` (one BLAS product here; the controller uses the rows' structure) before;
      DAQP on ``min |w|^2 / 2  s.t.  dl <= M w <= du`` after, warm-started from the last active set;
    * ``daqp, own factorisation``: ``daqp.Model.update(H=..., A=...)`` before (DAQP factorises in
      its own loops), ``update(f, bounds)`` and ``solve`` after;
    * ``osqp, condensed``: the new matrix values (``update(Px, Ax)``, a refactorisation) before,
      the vectors and a warm-started solve after (the linear MPC's OSQP settings).

    Returns
    -------
    DataFrame
        Median and p99 of both phases (us), median iterations, failures, and the largest difference
        of the first move from the one the controller applied (V).
    """
    import daqp
    import osqp
    import pandas as pd
    import scipy.sparse as sp
    from scipy.linalg import lapack

    from mimo_cmp.codegen import SingleThreadedBLAS
    from mimo_cmp.controllers.mpc.osqp_backend import OSQPBackend

    ctrl, qps = _rti_qps(plant, horizon, duration, seed)
    nU, n = ctrl._nU, ctrl._n
    big = 1e30
    rows = []

    blas = SingleThreadedBLAS()  # as in the controller's step: one BLAS thread for these small matrices

    def run(name, prepare, feedback):
        prep_t, fb_t, iters, dev, fails = [], [], [], [], 0
        for q in qps:
            with blas:
                t0 = time.perf_counter()
                state = prepare(q)
                t1 = time.perf_counter()
                u, it = feedback(q, state)
                t2 = time.perf_counter()
            prep_t.append(t1 - t0)
            fb_t.append(t2 - t1)
            iters.append(it)
            if u is None:
                fails += 1
            else:
                dev.append(float(np.max(np.abs(u - q[8]))))
        prep_t, fb_t = np.array(prep_t[1:]) * 1e6, np.array(fb_t[1:]) * 1e6
        rows.append({"method": name, "prepare_median_us": np.median(prep_t),
                     "prepare_p99_us": np.percentile(prep_t, 99), "feedback_median_us": np.median(fb_t),
                     "feedback_p99_us": np.percentile(fb_t, 99), "total_median_us": np.median(prep_t + fb_t),
                     "iter_median": float(np.median(iters[1:])), "n_failed": fails,
                     "max_first_move_diff_V": max(dev) if dev else np.nan})

    # 1. the real-time NMPC's own path: factorise with LAPACK, DAQP on the least-distance form
    warm = {"sense": None}

    def ldp_prepare(q):
        RU, _ = lapack.dpotrf(q[0][:nU, :nU], lower=0, clean=1)
        RUi, _ = lapack.dtrtri(RU, lower=0)
        q[2][:, :nU] @ RUi
        return RU, RUi

    def ldp_feedback(q, state):
        RU, RUi = state
        sense = warm["sense"]
        w, _, flag, info = daqp.solve(None, None, q[5], q[6], q[7], *(() if sense is None else (sense.copy(),)),
                                      **ctrl.solver_settings)
        if flag not in (1, 2):
            warm["sense"] = None
            return None, info.get("iterations", 0)
        lam = info["lam"]
        warm["sense"] = (np.where(lam != 0, 1, 0) | np.where(lam < 0, 2, 0)).astype(np.intc)
        vU = np.linalg.solve(RU.T, q[1][:nU])
        return (RUi @ (w[:nU] - vU))[:4], info["iterations"]

    run("daqp, least-distance form (the RTI's)", ldp_prepare, ldp_feedback)

    # 2. DAQP factorising each QP itself
    q0 = qps[0]
    mdl = daqp.Model()
    mdl.setup(np.ascontiguousarray(q0[0]), q0[1].copy(), np.ascontiguousarray(q0[2][n:]),
              np.clip(q0[4], -big, big), np.clip(q0[3], -big, big))
    mdl.settings = dict(ctrl.solver_settings)

    def own_prepare(q):
        mdl.update(H=np.ascontiguousarray(q[0]), A=np.ascontiguousarray(q[2][n:]))

    def own_feedback(q, state):
        mdl.update(f=q[1], bupper=np.clip(q[4], -big, big), blower=np.clip(q[3], -big, big))
        x, _, flag, info = mdl.solve()
        return (np.array(x[:4]) if flag in (1, 2) else None), info.get("iterations", 0)

    run("daqp, own factorisation (Model.update(H, A))", own_prepare, own_feedback)

    # 3. OSQP on the condensed QP, the matrices' values updated every sample (dense patterns)
    st = {k: v for k, v in OSQPBackend.DEFAULTS.items() if k not in ("shift_warm_start", "lq_warm_start")}
    cols, rws = np.meshgrid(np.arange(n), np.arange(n))
    keep = rws <= cols
    P_rows, P_cols = rws.T[keep.T], cols.T[keep.T]  # upper triangle, column by column (CSC order)
    P0 = sp.csc_matrix((q0[0][P_rows, P_cols], (P_rows, P_cols)), shape=(n, n))
    A_pattern = sp.csc_matrix(np.ones_like(q0[2]))
    solver = osqp.OSQP()
    solver.setup(P0, q0[1], sp.csc_matrix((q0[2].T.ravel(), A_pattern.indices, A_pattern.indptr), shape=q0[2].shape),
                 np.clip(q0[3], -big, big), np.clip(q0[4], -big, big), **st)

    def osqp_prepare(q):
        solver.update(Px=q[0][P_rows, P_cols], Ax=q[2].T.ravel())

    def osqp_feedback(q, state):
        solver.update(q=q[1], l=np.clip(q[3], -big, big), u=np.clip(q[4], -big, big))
        res = solver.solve()
        return (np.array(res.x[:4]) if res.info.status_val in (1, 2) else None), res.info.iter

    run("osqp, condensed (matrices updated)", osqp_prepare, osqp_feedback)
    return pd.DataFrame(rows)


#: OSQP settings of :func:`osqp_cost_table` (over the backend's defaults): what each row isolates
OSQP_COST_CASES = (
    ("defaults", {}),
    ("no candidate (plain ADMM, shifted warm start)", {"lq_warm_start": False}),
    ("no candidate, test every iteration", {"lq_warm_start": False, "check_termination": 1}),
    ("no candidate, no shift, test every iteration",
     {"lq_warm_start": False, "shift_warm_start": False, "check_termination": 1}),
    ("1 iteration, no termination test", {"lq_warm_start": False, "max_iter": 1, "check_termination": 0}),
    ("21 iterations, no termination test", {"lq_warm_start": False, "max_iter": 21, "check_termination": 0}),
    ("21 iterations, test every iteration",
     {"lq_warm_start": False, "max_iter": 21, "check_termination": 1, "eps_abs": 1e-12}),
)


def osqp_cost_table(plant, *, horizon=20, duration=4.0, seed=0):
    """Where OSQP's time goes: the speed scenario's QPs replayed through OSQP with other settings.

    The QP vectors of every step are recorded from one closed-loop run with
    the default OSQP controller (sparse form), then each setting of
    :data:`OSQP_COST_CASES` solves the same sequence, warm-started as in the
    controller. The rows with a fixed iteration count give the cost of one
    solve call (``1 iteration``) and of one ADMM iteration with and without
    the termination test (difference of 21 and 1 iterations, divided by 20).

    Returns
    -------
    DataFrame
        One row per case: median and p99 of the solve time (us), median and
        largest iteration count, and ``us_per_iteration`` (fixed-count rows).
    """
    import pandas as pd

    from mimo_cmp.controllers.mpc import make_backend

    model = design_model_linearised(plant)
    ctrl = MPC(backend="osqp", horizon=horizon, dp_max=DP_MAX_KPA).design(model)
    qps = []

    class _Tap:  # records the vectors the controller passes to its backend
        def __init__(self, inner):
            self.inner = inner
            self._ready = False

        def setup(self, form, g, lba, uba, z0=None):
            self.z0 = z0
            self.inner.setup(form, g, lba, uba, z0)

        def solve(self, g, lba, uba):
            qps.append((g.copy(), lba.copy(), uba.copy()))
            return self.inner.solve(g, lba, uba)

    orig_init = ctrl._init_member

    def init_member(b, y):
        m = orig_init(b, y)
        m.backend = _Tap(m.backend)
        return m

    ctrl._init_member = init_member
    simulate(plant, ctrl, speed_scenario(duration, seed))
    z0 = ctrl._members[0].backend.z0
    rows, fixed = [], {}
    for name, st in OSQP_COST_CASES:
        be = make_backend("osqp", st)
        be.setup(ctrl.qp, *qps[0], z0)
        res = [be.solve(*v) for v in qps]
        t = np.array([r.solve_time for r in res[1:]]) * 1e6
        it = np.array([r.iterations for r in res[1:]])
        rows.append({"case": name, "solve_median_us": np.median(t), "solve_p99_us": np.percentile(t, 99),
                     "iter_median": float(np.median(it)), "iter_max": int(it.max()),
                     "n_not_ok": int(sum(r.status != "ok" for r in res[1:]))})
        fixed[name] = np.median(t)
    one = fixed["1 iteration, no termination test"]
    per = {"21 iterations, no termination test": (fixed["21 iterations, no termination test"] - one) / 20,
           "21 iterations, test every iteration": (fixed["21 iterations, test every iteration"] - one) / 20}
    for r in rows:
        r["us_per_iteration"] = per.get(r["case"], np.nan)
    return pd.DataFrame(rows)


def dp_table(plant, *, seed=0):
    """Largest wall differential pressure, PI vs MPC, on :func:`dp_scenario`."""
    import pandas as pd

    sc = dp_scenario(seed=seed)
    out = []
    ctrls = {
        "pi_paper (Table 2)": IntegralSeparationPI.paper_table2(),
        "mpc osqp, linearised model": MPC(backend="osqp", horizon=20, dp_max=DP_MAX_KPA).design(design_model_linearised(plant)),
        "mpc osqp, paper model": MPC(backend="osqp", horizon=20, dp_max=DP_MAX_KPA).design(paper_model()),
    }
    for name, c in ctrls.items():
        res = simulate(plant, c, sc)
        dp = kpa_to_psi(np.abs(np.diff(res.p, axis=-1)))
        sse = kpa_to_psi(metrics.steady_state_error(res))
        out.append({"controller": name, "max_dp12_psi": dp[:, 0].max(), "max_dp23_psi": dp[:, 1].max(),
                    "max_dp34_psi": dp[:, 2].max(), "limit_psi": kpa_to_psi(DP_MAX_KPA),
                    "final_max_dp_psi": dp[-1].max(), "max_sse_psi": sse.max(),
                    "response_time_max_s": float(np.max(metrics.response_time(res))),
                    "n_fallback": int(res.fallback.sum())})
    return pd.DataFrame(out)


def offset_free_table(plant, *, seed=0):
    """Steady-state error of the MPC designed on the paper's model, all zones 0 -> 0.5..2 psi."""
    import pandas as pd

    sps = (0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)
    scs = [Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[sp] * 4, duration=3.0, seed=seed) for sp in sps]
    res = simulate(plant, MPC(backend="osqp", horizon=20).design(paper_model()), scs)
    sse = kpa_to_psi(metrics.steady_state_error(res))
    rt = metrics.response_time(res)
    return pd.DataFrame({"set_psi": sps, **{f"sse_zone{i + 1}_psi": sse[:, i] for i in range(4)},
                         "max_response_s": rt.max(axis=1), "max_overshoot_pct": metrics.overshoot(res).max(axis=1)})


#: tight settings for the agreement check (the defaults trade accuracy for speed)
AGREEMENT_SETTINGS = {
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 200000},
    "daqp": {},
    "cvxpy:osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 200000},
    "cvxpy:clarabel": {},
    "casadi:qpoases": {},
    "casadi:osqp": {"osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 200000,
                             "verbose": False}},
    "casadi:daqp": {},
}


def agreement_cases(form):
    """Named parameter vectors: free, rate-, bound-, p_max- and dp-limited, slack > 0, with disturbance."""
    N = form.N
    cases = []

    def add(name, p_now, u_prev, r, d=np.zeros(4)):
        _, xs, _, _ = form.targets(np.asarray(p_now, float)[None, :], d)
        refs = np.broadcast_to(np.asarray(r, float), (N + 1, 4))
        ysr, xsr, usr, _ = form.targets(refs, d)
        cases.append((name, form.theta(xs[0], d, np.asarray(u_prev, float) - form.u_op, ysr[1:], usr[:-1], xsr[-1])))

    p1 = psi_to_kpa(np.full(4, 1.0))
    add("hold", p1, p1 / 10, p1)
    add("small step", p1, p1 / 10, p1 + 0.5)
    add("rate limited", np.zeros(4), np.zeros(4), psi_to_kpa(np.full(4, 2.0)))
    add("dp limit active", np.zeros(4), np.zeros(4), psi_to_kpa(np.array([1.0, 1.4, 1.8, 1.8])))
    add("vent, u at 0", p1, p1 / 10, np.zeros(4))
    add("p_max active (infeasible ref)", psi_to_kpa(np.full(4, 4.95)), psi_to_kpa(np.full(4, 4.95)) / 10,
        psi_to_kpa(np.full(4, 6.0)))
    add("dp target clipped", p1, p1 / 10, psi_to_kpa(np.array([1.0, 2.0, 1.0, 2.0])))
    p_bad = psi_to_kpa(np.array([1.0, 1.8, 1.0, 1.0]))
    add("dp violated now (slack > 0)", p_bad, p_bad / 10, p_bad)
    add("with disturbance", p1, p1 / 10, p1 + np.array([1.0, -0.5, 0.3, 0.0]), d=np.array([0.3, -0.2, 0.1, 0.4]))
    return cases


def agreement_table(plant, *, horizon=20):
    """Largest first-move difference (V) of every backend against DAQP, per case and design model."""
    import pandas as pd

    from mimo_cmp.controllers.mpc import (
        MPCFormulation,
        MPCSettings,
        SparseForm,
        make_backend,
    )

    rows = []
    for model_name, model in (("paper", paper_model()), ("linearised", design_model_linearised(plant))):
        form = MPCFormulation(model, MPCSettings(horizon=horizon, dp_max=DP_MAX_KPA), dt=0.01, u_min=0.0,
                              u_max=10.0)
        sparse = SparseForm(form)
        for case, theta in agreement_cases(form):
            moves = {}
            for be_name, st in AGREEMENT_SETTINGS.items():
                for qp_name, qp in (("condensed", form), ("sparse", sparse)):
                    if qp_name == "sparse" and be_name not in ("osqp", "cvxpy:clarabel"):
                        continue
                    g, lba, uba = qp.vectors(theta)
                    try:
                        be = make_backend(be_name, st)
                        be.setup(qp, g, lba, uba, None)
                    except (ImportError, ValueError):
                        continue
                    res = be.solve(g, lba, uba)
                    moves[f"{be_name} ({qp_name})"] = (res.z[:4] + form.u_op) if res.z is not None else None
            ref = moves["daqp (condensed)"]
            row = {"model": model_name, "case": case, "u0_daqp_V": np.round(ref, 4).tolist()}
            for k, v in moves.items():
                row[k] = np.nan if v is None else float(np.max(np.abs(v - ref)))
            rows.append(row)
    return pd.DataFrame(rows)
