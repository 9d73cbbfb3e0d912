"""Reproduction of the paper's Table 1, side by side with the paper's numbers.

The paper's protocol: chamber 1 is stepped from 0 to each set pressure while
chamber 2 is held at 3.5 psi (pre-inflated, "decoupling step 1"); chambers 3
and 4 are held at 0. Every chamber runs the paper's integral-separation PI
with its Table 2 gains (chamber 1: Kp 8, Ki 5) -- the same gains for every
row, no per-row tuning. The plant is the calibrated nonlinear head with sensor
noise, D/A and A/D quantisation and the valve dead band.

Response time and steady-state error are defined in :mod:`mimo_cmp.metrics`
(settling into +-0.02 psi of the set value, the paper's accuracy spec; mean
error over the last second).
"""

from __future__ import annotations

import numpy as np

from mimo_cmp import metrics, paper
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi

DESCRIPTION = "Paper's Table 1: chamber 1 stepped 0.5-2 psi, chamber 2 pre-inflated, paper PI, nonlinear plant"

#: Tolerance of the reproduction: relative error of the response time.
RESPONSE_TOLERANCE = 0.20
DURATION_S = 4.0


def scenarios(*, seed=0, duration=DURATION_S, dt=0.01):
    """The eight Table 1 step scenarios (one per set pressure), kPa inside.

    All rows share the same noise seed (common random numbers), so that the
    rows differ only by their set pressure.
    """
    pre = paper.PREINFLATE_PSI
    return [
        Scenario.step_psi(before_psi=[0.0, pre, 0.0, 0.0], after_psi=[sp, pre, 0.0, 0.0], duration=duration,
                          seed=seed, dt=dt, name=f"table1 {sp} psi")
        for sp, _, _ in paper.TABLE1
    ]


def compute(plant: Plant | None = None, *, seed=0, controller=None):
    """Simulate Table 1 and compare with the paper.

    Parameters
    ----------
    plant : Plant, optional
        Default: ``Plant.default()`` (the calibrated head).
    seed : int
        Sensor-noise seed.
    controller : Controller, optional
        Default: the paper's PI with Table 2 gains.

    Returns
    -------
    table : pandas.DataFrame
        Columns ``set_psi, paper_response_s, sim_response_s, paper_sse_psi,
        sim_sse_psi`` then the residuals ``response_rel_err`` and the checks.
    result : SimResult
        The batch of eight runs.
    """
    import pandas as pd

    plant = Plant.default() if plant is None else plant
    controller = IntegralSeparationPI.paper_table2() if controller is None else controller
    res = simulate(plant, controller, scenarios(seed=seed))
    rt = metrics.response_time(res)[:, 0]
    sse = kpa_to_psi(metrics.steady_state_error(res)[:, 0])
    os_ = metrics.overshoot(res)[:, 0]
    set_psi = np.array([row[0] for row in paper.TABLE1])
    paper_sse = np.array([row[1] for row in paper.TABLE1])
    paper_rt = np.array([row[2] for row in paper.TABLE1])
    rel = rt / paper_rt - 1.0
    table = pd.DataFrame({
        "set_psi": set_psi,
        "paper_response_s": paper_rt,
        "sim_response_s": rt,
        "paper_sse_psi": paper_sse,
        "sim_sse_psi": sse,
        "response_rel_err": rel,
        "sim_overshoot_pct": os_,
        "response_ok": np.abs(rel) <= RESPONSE_TOLERANCE,
        "sse_ok": sse < paper.SSE_SPEC_PSI,
    })
    return table, res


def gain_readings():
    """The paper's chamber gains (Kp 8, Ki 5 and Table 2) under three readings of their units.

    The paper does not say in which units its gains act. Each reading is an
    exact re-parametrisation of :class:`IntegralSeparationPI` (dimensionless
    ideal form): with ``s = K_valve / (1 psi in kPa) = 1.4504`` (volts per psi
    seen by the plant, times V per psi),

    * ``dimensionless, ideal`` (chosen): ``u = Kp (e + Ki int e) / K_valve``;
    * ``V/psi, ideal``: ``u = Kp (e_psi + Ki int e_psi)``, i.e. ``Kp' = s Kp``;
    * ``V/psi, parallel``: ``u = Kp e_psi + Ki int e_psi``, i.e. ``Kp' = s Kp``, ``Ki' = Ki / Kp``.
    """
    from mimo_cmp.units import KPA_PER_PSI

    s = paper.K_KPA_PER_V / KPA_PER_PSI
    kp = np.asarray(paper.TABLE2["kp"])
    ki = np.asarray(paper.TABLE2["ki"])
    return {
        "dimensionless, ideal (chosen)": IntegralSeparationPI(kp=kp, ki=ki),
        "V/psi, ideal": IntegralSeparationPI(kp=s * kp, ki=ki),
        "V/psi, parallel": IntegralSeparationPI(kp=s * kp, ki=ki / kp),
    }


def compare_gain_readings(plant, *, seed=0):
    """Response time and overshoot of Table 1 under each reading of :func:`gain_readings`."""
    import pandas as pd

    cols = {"set_psi": [row[0] for row in paper.TABLE1], "paper_response_s": [row[2] for row in paper.TABLE1]}
    for name, ctrl in gain_readings().items():
        t, _ = compute(plant, seed=seed, controller=ctrl)
        cols[f"{name}: response_s"] = t["sim_response_s"].to_numpy()
        cols[f"{name}: overshoot_pct"] = t["sim_overshoot_pct"].to_numpy()
    return pd.DataFrame(cols)


def plot(res, table):
    """Chamber 1 responses of the eight rows (psi), with the +-0.02 psi bands."""
    import matplotlib.pyplot as plt

    fig, (ax, axu) = plt.subplots(2, 1, sharex=True, figsize=(7.5, 6))
    for b, sp in enumerate(table["set_psi"]):
        (line,) = ax.plot(res.t, kpa_to_psi(res.y[:, b, 0]), lw=1.0, label=f"{sp:g} psi")
        ax.axhspan(sp - paper.SSE_SPEC_PSI, sp + paper.SSE_SPEC_PSI, color=line.get_color(), alpha=0.12)
        t_resp = table["sim_response_s"].iloc[b]
        if np.isfinite(t_resp):
            ax.plot([t_resp], [sp], "o", color=line.get_color(), ms=4)
        ax.plot([table["paper_response_s"].iloc[b]], [sp], "x", color=line.get_color(), ms=6)
        axu.plot(res.t, res.u[:, b, 0], lw=0.8, color=line.get_color())
    ax.set_ylim(-0.1, 2.4)
    ax.set_ylabel("chamber 1 pressure [psi]")
    ax.set_title("Table 1 reproduction (chamber 2 held at 3.5 psi): o simulated, x paper response time",
                 fontsize="medium")
    ax.legend(fontsize="x-small", ncol=3, loc="lower right")
    axu.set_ylabel("valve 1 command [V]")
    axu.set_xlabel("t [s]")
    axu.set_xlim(0, 2.0)
    return fig


def add_arguments(parser):
    parser.add_argument("--params", default=None, help="plant parameter TOML file (default: the calibrated default)")


def run(ctx, args):
    plant = Plant.default() if getattr(args, "params", None) is None else Plant.from_toml(args.params)
    controller = IntegralSeparationPI.paper_table2()
    table, res = compute(plant, seed=ctx.seed, controller=controller)
    ctx.record(plant=plant.to_dict(), controller=controller.hyperparameters(),
               scenarios=[sc.to_dict() for sc in scenarios(seed=ctx.seed)], n_substeps=res.meta["n_substeps"],
               response_tolerance=RESPONSE_TOLERANCE, metric_definitions=metrics.__doc__)
    ctx.write_table("table1", table, title="Table 1: paper vs simulation (chamber 1, chamber 2 pre-inflated)")
    n_ok = int(table["response_ok"].sum())
    ctx.log(f"response time within {RESPONSE_TOLERANCE:.0%} of the paper: {n_ok}/{len(table)} rows; "
            f"max |relative error| {np.max(np.abs(table['response_rel_err'])):.1%}; "
            f"steady-state error < {paper.SSE_SPEC_PSI} psi: {int(table['sse_ok'].sum())}/{len(table)} rows")
    ctx.save_figure(plot(res, table), "table1_responses")
    readings = compare_gain_readings(plant, seed=ctx.seed)
    ctx.write_table("gain_readings", readings, title="Why the gains are read as dimensionless (ideal form): "
                    "Table 1 response times under three readings of the paper's gain units", echo=ctx.verbose)
