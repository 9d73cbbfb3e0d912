"""The paper's sequential identification protocol as an automated experiment.

The paper (section 4) identifies each chamber with its neighbours already
inflated to 3.5 psi, so that their shared walls rest on their supports and the
varying-volume problem becomes a nearly constant-volume one:

1. chamber 1, with chamber 2 at 3.5 psi;
2. chamber 2, with chambers 1 and 3 at 3.5 psi;
3. chambers 3 and 4 stepped together, with chamber 2 at 3.5 psi (the small
   edge chamber cannot be isolated: its squeezed volume would matter).

The *naive* protocol steps the same chambers with every other chamber at 0.
Experiments are open loop: the valves of the pre-inflated chambers hold the
voltage of 3.5 psi, the stepped ones get ``u0`` volts at ``t_step``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mimo_cmp.controllers.base import OpenLoop
from mimo_cmp.identification.step import least_squares, paper_method
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import psi_to_kpa
from mimo_cmp import validation
from mimo_cmp.validation import choice

PREINFLATE_PSI = 3.5


@dataclass(frozen=True)
class StepExperiment:
    """One step test: which zones are stepped, which are pre-inflated (1-based)."""

    name: str
    stepped: tuple
    preinflated: tuple = ()


PROTOCOL = (
    StepExperiment("chamber 1", (1,), (2,)),
    StepExperiment("chamber 2", (2,), (1, 3)),
    StepExperiment("chambers 3+4", (3, 4), (2,)),
)
NAIVE = tuple(StepExperiment(e.name, e.stepped, ()) for e in PROTOCOL)


def run_step_experiment(plant, exp: StepExperiment, *, u0=1.5, preinflate_psi=PREINFLATE_PSI,
                        t_step=0.5, duration=8.0, seed=0, dt=0.01):
    """Simulate one open-loop step test on the nonlinear plant (noise on).

    Parameters
    ----------
    plant : Plant or sequence of Plant
        A sequence runs the same test on a batch of plants in one call.
    exp : StepExperiment
    u0 : float, V
        Step of the stepped valves' command.
    preinflate_psi : float, psi
        Pressure of the pre-inflated chambers.
    t_step, duration, dt : float, s
    seed : int
        Sensor-noise seed.

    Returns
    -------
    SimResult
    """
    plants = _plants(plant)
    if not isinstance(exp, StepExperiment):
        raise validation.InputTypeError(f"exp must be a StepExperiment (e.g. PROTOCOL[0]), got {exp!r:.60}")
    u0 = validation.real("u0", u0, unit="V")
    if u0 == 0:
        raise validation.InputValueError(f"u0 must be non-zero (the step of the command), got {u0}")
    preinflate_psi = validation.nonnegative("preinflate_psi", preinflate_psi, unit="psi")
    t_step = validation.positive("t_step", t_step, unit="s")
    duration = validation.positive("duration", duration, unit="s")
    if t_step >= duration:
        raise validation.InputValueError(f"t_step = {t_step:g} s is at or after the end of the experiment "
                                         f"(duration {duration:g} s)")
    gain = plants[0].head.valve_gain
    p_pre = np.zeros(4)
    for z in exp.preinflated:
        p_pre[z - 1] = psi_to_kpa(preinflate_psi)
    u_before = p_pre / gain
    u_after = u_before.copy()
    for z in exp.stepped:
        u_after[z - 1] += u0
    ctrl = OpenLoop(times=[0.0, t_step], commands=[u_before, u_after], dt=dt)
    sc = Scenario(duration, [0.0, t_step], [p_pre, u_after * gain], p0=p_pre, seed=seed, dt=dt,
                  name=f"step {exp.name}" + (" (pre-inflated)" if exp.preinflated else " (naive)"))
    return simulate(plant, ctrl, sc)


def _plants(plant):
    """A Plant or a non-empty sequence of them, as a list."""
    if isinstance(plant, Plant):
        return [plant]
    if isinstance(plant, (str, bytes, dict)):
        raise validation.InputTypeError(f"plant must be a Plant or a sequence of them, got {type(plant).__name__}")
    try:
        plants = list(plant)
    except TypeError:
        raise validation.InputTypeError(f"plant must be a Plant or a sequence of them, got "
                                        f"{type(plant).__name__}") from None
    if not plants or not all(isinstance(p, Plant) for p in plants):
        raise validation.InputTypeError(f"plant must be a Plant or a non-empty sequence of them, got {plants!r:.80}")
    return plants


def identify(plant, experiments=PROTOCOL, *, method="paper", u0=1.5, seed=0, **kw):
    """Identify ``K`` and ``T`` of every chamber with a list of step experiments.

    Parameters
    ----------
    plant : Plant or sequence of Plant
    experiments : sequence of StepExperiment
        :data:`PROTOCOL` (default) or :data:`NAIVE`.
    method : {"paper", "lsq"}
        :func:`~mimo_cmp.identification.step.paper_method` or
        :func:`~mimo_cmp.identification.step.least_squares`.
    u0 : float, V
    seed : int

    Returns
    -------
    K, T : ndarray, kPa/V and s
        Shape ``(4,)`` for one plant, ``(B, 4)`` for a batch.
    fits : list
        The :class:`StepFit` objects, per plant and zone.
    """
    fits_by_method = {"paper": paper_method, "lsq": least_squares}
    fit_fn = fits_by_method[choice("method", method, fits_by_method)]
    single = isinstance(plant, Plant)
    plants = _plants(plant)
    if isinstance(experiments, StepExperiment):
        experiments = (experiments,)
    if not experiments or not all(isinstance(e, StepExperiment) for e in experiments):
        raise validation.InputTypeError(f"experiments must be a sequence of StepExperiment (PROTOCOL, NAIVE), got "
                                        f"{experiments!r:.80}")
    K = np.full((len(plants), 4), np.nan)
    T = np.full((len(plants), 4), np.nan)
    fits = [[None] * 4 for _ in plants]
    t_step = kw.get("t_step", 0.5)
    for exp in experiments:
        res = run_step_experiment(plants, exp, u0=u0, seed=seed, **kw)
        for b in range(len(plants)):
            for z in exp.stepped:
                f = fit_fn(res.t, res.y[:, b, z - 1], u0, t_step=t_step)
                K[b, z - 1], T[b, z - 1], fits[b][z - 1] = f.K, f.T, f
    if single:
        return K[0], T[0], fits[0]
    return K, T, fits
