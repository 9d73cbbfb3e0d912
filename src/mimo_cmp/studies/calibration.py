"""Calibration of the default head parameters to the targets of PLANT.md.

Fits the flow resistances (to the paper's identified time constants), the
valve lag and the fill/vent limit (to the paper's Table 1 response times),
starting from the documented assumptions (``plants.params.HEAD_ASSUMPTIONS``); then evaluates
every target and prints one row per target: ``target, paper, simulated,
tolerance, ok``. Writes ``calibrated_head.toml``; with ``--install`` it also
replaces the package's shipped default (``src/mimo_cmp/data/default_head.toml``).
With ``--evaluate-only`` it skips the fit and evaluates the current default.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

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


def run(ctx, args):
    start = Plant.from_toml(args.params) if args.params else None
    if args.evaluate_only:
        plant = start or Plant.default()
        info = {"fitted": False}
    else:
        grid, refine = ((3, 2), 4) if ctx.quick else ((5, 3), 20)
        ctx.log(f"fitting R, valve_tau and the fill factor ({grid[0] * grid[1] + refine} evaluations) ...")
        plant, info = calibration.fit(start, seed=ctx.seed, grid=grid, refine=refine, progress=ctx.progress)
        info["fitted"] = True
        ctx.log(f"fitted valve_tau = {info['valve_tau_s']:.4f} s, fill factor c = {info['fill_factor']:.3f}")
    meta = {
        "generated_by": "mimo-cmp run calibration --install" if not args.evaluate_only else "evaluation only",
        "seed": ctx.seed,
        "fitted": ("resistance (T targets), valve_tau and fill/vent limits (Table 1 response times); "
                   "all other values are the documented assumptions of HeadParams"),
    }
    toml_path = ctx.out_dir / "calibrated_head.toml"
    plant.to_toml(toml_path, meta=meta)
    ctx.files.append(toml_path.name)
    rows = calibration.evaluate(plant, seed=ctx.seed)
    table = calibration.rows_to_frame(rows)
    ctx.write_table("calibration", table, title="Calibration targets (PLANT.md)")
    n_ok = int(table["ok"].sum())
    ctx.log(f"{n_ok}/{len(table)} targets ok")
    ctx.record(plant=plant.to_dict(), fit={k: v for k, v in info.items() if k != "evaluations"},
               evaluations=info.get("evaluations", []), tolerances={
                   "T": calibration.T_TOL, "K": calibration.K_TOL, "fig9_r2_min": calibration.FIG9_R2_MIN,
                   "coupling_ratio_min": calibration.COUPLING_RATIO_MIN})
    if args.install:
        ref = resources.files("mimo_cmp.data").joinpath(DEFAULT_PARAMS_FILE)
        with resources.as_file(ref) as dest:
            plant.to_toml(Path(dest), meta=meta)
            ctx.log(f"installed as the package default: {dest}")
