"""The wafer-level layer: surface pressure, Preston removal, profile control, run to run, the cascade.

One module per idea, above the plant and the simulator and below the studies:

* :mod:`~mimo_cmp.wafer.geometry`: zone boundaries of a 300 mm head fitted to the chamber volumes;
* :mod:`~mimo_cmp.wafer.surface`: surface pressure from zone pressures (plate-on-foundation influence
  functions, wall gaps, edge term);
* :mod:`~mimo_cmp.wafer.removal`: Preston's equation, head/platen kinematics averaged over rotation, the
  zone dose of a simulated run;
* :mod:`~mimo_cmp.wafer.metrology`: radial grids, noise, WIWNU;
* :mod:`~mimo_cmp.wafer.profile`: least squares, truncated SVD and constrained QP on the N x 4 map, its SVD;
* :mod:`~mimo_cmp.wafer.r2r`: the drifting process (pad wear, conditioning, incoming film, metrology noise and
  delay) and EWMA, double EWMA (and its age-based variant), a Kalman filter on the zone gains;
* :mod:`~mimo_cmp.wafer.cascade`: recipes, the steady-state shortcut, the cascade of the outer loop, an inner
  pressure controller and the nonlinear head;
* :mod:`~mimo_cmp.wafer.plotting`: figures (matplotlib imported inside the functions).

The layer consumes pressure trajectories (from :func:`mimo_cmp.sim.simulate`) and never reaches into a
controller: the cascade receives controller factories from its caller. Model, parameters and sources:
``docs/wafer.md``.
"""

from mimo_cmp.wafer.cascade import (
    CascadeResult,
    PolishRecord,
    Recipe,
    RecipePlan,
    long_polish,
    polish_doses,
    run_cascade,
    run_cascades,
    short_polish,
)
from mimo_cmp.wafer.geometry import EDGE_EXCLUSION_MM, WAFER_RADIUS_MM, ZoneGeometry
from mimo_cmp.wafer.metrology import MetrologyGrid, weighted_mean, wiwnu
from mimo_cmp.wafer.profile import (
    MapSVD,
    evaluate,
    PressureLimits,
    ProfileProblem,
    ProfileSolution,
    incoming_shapes,
    map_svd,
    recipe_gain,
    removal_target,
    solve_ls,
    solve_qp,
    solve_tsvd,
    uniform_pressure,
)
from mimo_cmp.wafer.r2r import (
    EWMA,
    AgeBasedDoubleEWMA,
    DoubleEWMA,
    FeedForward,
    IncomingFilm,
    KalmanGains,
    NoControl,
    PadLifeResult,
    PadWear,
    ProcessRealisation,
    R2RController,
    WaferProcess,
    default_controllers,
    ewma_drift_offset,
    ewma_spectral_radius,
    run_pad_life,
    simulate_scalar,
)
from mimo_cmp.wafer.removal import Kinematics, PrestonModel, mean_relative_speed, pressure_dose, relative_speed
from mimo_cmp.wafer.surface import SurfaceModel, plate_length_mm, plate_step

__all__ = [
    "AgeBasedDoubleEWMA", "CascadeResult", "default_controllers", "DoubleEWMA", "EDGE_EXCLUSION_MM", "evaluate",
    "EWMA", "ewma_drift_offset", "ewma_spectral_radius", "FeedForward", "incoming_shapes", "IncomingFilm",
    "KalmanGains", "Kinematics", "long_polish", "map_svd", "MapSVD", "mean_relative_speed", "MetrologyGrid",
    "NoControl", "PadLifeResult", "PadWear", "plate_length_mm", "plate_step", "polish_doses", "PolishRecord",
    "pressure_dose", "PressureLimits", "PrestonModel", "ProcessRealisation", "ProfileProblem", "ProfileSolution",
    "R2RController", "Recipe", "recipe_gain", "RecipePlan", "relative_speed",
    "removal_target", "run_cascade", "run_cascades", "run_pad_life", "short_polish", "simulate_scalar", "solve_ls",
    "solve_qp", "solve_tsvd", "SurfaceModel", "uniform_pressure", "WAFER_RADIUS_MM", "WaferProcess",
    "weighted_mean", "wiwnu", "ZoneGeometry",
]
