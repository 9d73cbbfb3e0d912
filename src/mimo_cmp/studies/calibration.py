"""Calibration of the default head parameters to the targets of PLANT.md and issue 11.

Fits the flow resistances (to the paper's identified time constants), the
valve lag, the fill/vent limit and the valves' hysteresis (to the mean over 5 noise seeds
of the paper's Table 1 response times) and the sensors' zero-error half-width (to the
distribution of Table 1's steady-state errors), starting from the documented assumptions
(``plants.params.HEAD_ASSUMPTIONS``); then evaluates every target and prints one row per
target: ``target, paper, simulated, tolerance, ok``. Writes ``calibrated_head.toml``; with ``--install`` it also
replaces the package's shipped default (``src/mimo_cmp/data/default_head.toml``).
With ``--evaluate-only`` it skips the fit and evaluates the current default.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from mimo_cmp import calibration
from mimo_cmp.plants.params import DEFAULT_PARAMS_FILE, Plant
from mimo_cmp.studies.options import plant_file

DESCRIPTION = "Fit the default head to PLANT.md's targets and report every target (paper, simulated, tolerance, ok)"


def add_arguments(parser):
    parser.add_argument("--evaluate-only", action="store_true",
                        help="evaluate the targets on the shipped default (or --params) without fitting")
    parser.add_argument("--params", type=plant_file, default=None, help="plant TOML to evaluate or to start the fit from")
    parser.add_argument("--install", action="store_true",
                        help="write the fitted parameters into the package's default parameter file")
    parser.add_argument("--write-variants", action="store_true",
                        help="write the documented variant heads (partial files relative to the result, "
                             "resistances refitted) next to it, and evaluate every target on each")


def run(ctx, args):
    start = Plant.from_toml(args.params) if args.params else None
    if args.evaluate_only:
        plant = start or Plant.default()
        info = {"fitted": False}
    else:
        grid, refine = ((2, 2, 2), 4) if ctx.quick else ((3, 3, 3), 30)
        ctx.log(f"fitting R, valve_tau, the fill factor and the hysteresis ({int(np.prod(grid)) + refine} "
                f"evaluations), then the sensor offset ({len(calibration.OFFSET_GRID)}) ...")
        plant, info = calibration.fit(start, seed=ctx.seed, grid=grid, refine=refine, progress=ctx.progress)
        info["fitted"] = True
        ctx.log(f"fitted valve_tau = {info['valve_tau_s']:.4f} s, fill factor c = {info['fill_factor']:.3f}, "
                f"hysteresis = {info['hysteresis_v']:.4f} V, sensor offset_max = {info['offset_max_kpa']:.3f} kPa")
    meta = {
        "generated_by": "mimo-cmp run calibration --install" if not args.evaluate_only else "evaluation only",
        "seed": ctx.seed,
        "fitted": ("resistance (T targets); valve_tau, fill/vent limits and actuator hysteresis (Table 1 response "
                   "times, mean over 5 seeds); sensor offset_max (Table 1 steady-state errors of the true "
                   "pressure, as a distribution); all other values are the documented assumptions (docs/model.md)"),
    }
    toml_path = ctx.out_dir / "calibrated_head.toml"
    plant.to_toml(toml_path, meta=meta)
    ctx.files.append(toml_path.name)
    rows = calibration.evaluate(plant, seed=ctx.seed)
    table = calibration.rows_to_frame(rows)
    ctx.write_table("calibration", table, title="Calibration targets (PLANT.md)")
    n_ok = int(table["ok"].sum())
    ctx.log(f"{n_ok}/{len(table)} targets ok")
    from mimo_cmp import reproduction

    ctx.record(plant=plant.to_dict(), fit={k: v for k, v in info.items() if k not in ("evaluations", "offset_grid")},
               evaluations=info.get("evaluations", []), offset_grid=info.get("offset_grid", []),
               table1_seeds=calibration.table1_seeds(ctx.seed), tolerances={
                   "T": calibration.T_TOL, "K": calibration.K_TOL, "fig9_r2_min": calibration.FIG9_R2_MIN,
                   "coupling_ratio_min": calibration.COUPLING_RATIO_MIN,
                   "table1_mean_response": reproduction.RESPONSE_MEAN_TOLERANCE,
                   "sse_median_factor": reproduction.SSE_MEDIAN_FACTOR,
                   "sse_coverage_min": reproduction.SSE_COVERAGE_MIN})
    if args.install:
        ref = resources.files("mimo_cmp.data").joinpath(DEFAULT_PARAMS_FILE)
        with resources.as_file(ref) as dest:
            plant.to_toml(Path(dest), meta=meta)
            ctx.log(f"installed as the package default: {dest}")
    if getattr(args, "write_variants", False):
        ref = resources.files("mimo_cmp.data").joinpath(DEFAULT_PARAMS_FILE)
        folder = Path(str(ref)).parent if args.install else ctx.out_dir
        paths = calibration.write_variants(folder, plant, seed=ctx.seed)
        summary = {}
        for name, path in paths.items():
            ctx.log(f"variant {name}: {path}")
            # read relative to the fitted head (the shipped default this process loaded may be the old one)
            vrows = calibration.evaluate(_partial(plant, path), seed=ctx.seed)
            vt = calibration.rows_to_frame(vrows)
            ctx.write_table(f"calibration_{name}", vt, title=f"Calibration targets on the variant {name}",
                            echo=False)
            summary[name] = {"file": str(path), "ok": int(vt["ok"].sum()), "of": len(vt)}
            ctx.log(f"  {int(vt['ok'].sum())}/{len(vt)} targets ok")
        ctx.record(variants=summary)


def _partial(plant, path):
    """A partial file read relative to ``plant`` (not the shipped default): for variants of a head not installed."""
    import sys

    if sys.version_info >= (3, 11):  # pragma: no cover - version switch
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    data = tomllib.loads(Path(path).read_text())
    return plant.replace(**{sec: getattr(plant, sec).replace(**data[sec]) for sec in ("head", "actuator", "sensor")
                            if sec in data})
