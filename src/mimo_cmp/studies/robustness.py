"""Robustness to plant uncertainty: Monte Carlo of every registered controller (issue 6).

Every controller of :data:`mimo_cmp.registry.REGISTRY` (read at
run time, so newly registered controllers are included) is designed once on
the design head of the nominal plant and run on the same perturbed heads
(:func:`mimo_cmp.evaluation.montecarlo.run`: +-15 % on resistance, volume, valve gain,
wall displacement, creep gain and creep time constant), on the alternating
profile step 1.5 -> (1.9, 1.5, 1.9, 1.5) psi (2.5 s). Writes:

* ``robustness_plants.csv``: one row per (controller, plant);
* ``robustness_summary.csv`` / ``.md``: per controller, the share meeting the
  paper's spec (response time < 1.5 s, steady-state error < 0.02 psi) and
  the median / p90 / max of the metrics, with a note where a controller was
  run on fewer plants (by its cost class, :data:`mimo_cmp.evaluation.montecarlo.PLANT_CAPS`);
* ``robustness.png``: the distributions and the shares;
* ``manifest.json``.

200 plants by default, ``--full`` 1000, ``--quick`` 4 plants and two cheap
controllers (for the tests). ``--backend serial|joblib|dask``: with
``dask`` and no ``--scheduler`` address, a local
``dask.distributed.LocalCluster`` is started (one single-threaded worker
process per core, or ``--n-jobs``) and closed at the end.
"""

from __future__ import annotations

import os

from mimo_cmp.evaluation import montecarlo
from mimo_cmp.evaluation.perturb import DEFAULT_RANGES
from mimo_cmp.evaluation.plots import plot_robustness
from mimo_cmp.evaluation.runs import SPEC_RESPONSE_TIME_S, SPEC_SSE_PSI
from mimo_cmp.studies.options import n_jobs, positive_int, registered_controllers
from mimo_cmp.validation import InputValueError

DESCRIPTION = ("Monte Carlo over plant uncertainty (+-15 % time constants, gains, coupling, creep) for every "
               "registered controller: share meeting the paper's spec, distributions (serial, joblib or Dask)")

#: plants per controller: default, --full, --quick
N_DEFAULT, N_FULL, N_QUICK = 200, 1000, 4
#: controllers of --quick (cheap to design and to run)
QUICK_NAMES = ("pi_paper_t2", "lqi")


def add_arguments(parser):
    parser.add_argument("--full", action="store_true", help=f"{N_FULL} plants per controller (default {N_DEFAULT})")
    parser.add_argument("--n-plants", type=positive_int, default=None, metavar="N",
                        help="plants per controller (overrides --full / --quick)")
    parser.add_argument("--controllers", default=None, metavar="A,B,...",
                        help="comma-separated registry names (default: every registered controller)")
    parser.add_argument("--backend", choices=("serial", "joblib", "dask"), default="joblib",
                        help="where the tasks run (default joblib on all local cores)")
    parser.add_argument("--n-jobs", type=n_jobs, default=-1, metavar="N",
                        help="joblib workers, or local Dask workers (default -1: all cores)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="Dask scheduler address (tcp://host:8786); default: start a LocalCluster")
    parser.add_argument("--no-caps", action="store_true",
                        help="run every controller on every plant (ignore the caps by cost class, PLANT_CAPS)")


def check_arguments(args):
    """Before the run (the command line calls it): registered names, a usable backend.

    ``--controllers`` must name registered controllers; ``--scheduler`` needs
    ``--backend dask``, and ``--backend dask`` needs ``dask.distributed`` installed.
    """
    if args.controllers is not None:
        registered_controllers("--controllers", [n.strip() for n in args.controllers.split(",") if n.strip()])
    if args.scheduler and args.backend != "dask":
        raise InputValueError(f"--scheduler {args.scheduler!r} needs --backend dask (got --backend {args.backend})")
    if args.backend == "dask":
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise InputValueError("--backend dask needs dask.distributed: pip install 'dask[distributed]'") from None


def _names(args, quick):
    from mimo_cmp.registry import REGISTRY

    if args.controllers is not None:
        return registered_controllers("--controllers",
                                      [n.strip() for n in args.controllers.split(",") if n.strip()])
    if quick:
        return [n for n in QUICK_NAMES if n in REGISTRY]
    return list(REGISTRY)


def _n_plants(args, quick):
    if args.n_plants is not None:
        return args.n_plants
    return N_QUICK if quick else N_FULL if args.full else N_DEFAULT


def _run(ctx, args, names, n, client):
    return montecarlo.run(names, n_plants=n, seed=ctx.seed, backend=args.backend, n_jobs=args.n_jobs,
                          client=client, max_plants={} if args.no_caps else None)


def run(ctx, args):
    quick = ctx.quick
    names = _names(args, quick)
    n = _n_plants(args, quick)
    scenario = montecarlo.default_scenario()
    ctx.record(controllers=names, n_plants=n, seed=ctx.seed, backend=args.backend, n_jobs=args.n_jobs,
               scheduler=args.scheduler, ranges=DEFAULT_RANGES, scenario=scenario.to_dict(),
               scenario_from_psi=montecarlo.SCENARIO_FROM_PSI, scenario_to_psi=montecarlo.SCENARIO_TO_PSI,
               spec={"response_time_s": SPEC_RESPONSE_TIME_S, "sse_psi": SPEC_SSE_PSI},
               plant_caps={} if args.no_caps else montecarlo.PLANT_CAPS, batch_size=montecarlo.BATCH_SIZE,
               design="each controller designed once on design_head(Plant.default()) (a model of the nominal head)")
    ctx.log(f"Monte Carlo: {len(names)} controllers x {n} plants, backend {args.backend} ...")
    if args.backend == "dask":
        from dask.distributed import Client, LocalCluster

        if args.scheduler:
            with Client(args.scheduler) as client:
                df = _run(ctx, args, names, n, client)
        else:
            workers = (os.cpu_count() or 1) if args.n_jobs < 1 else args.n_jobs
            with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                              dashboard_address=None) as cluster, Client(cluster) as client:
                df = _run(ctx, args, names, n, client)
            ctx.record(dask_local_workers=workers)
    else:
        df = _run(ctx, args, names, n, None)

    path = ctx.out_dir / "robustness_plants.csv"
    df.to_csv(path, index=False, float_format="%.10g")
    ctx.files.append(path.name)
    summ = montecarlo.summary(df)
    ctx.write_table("robustness_summary", summ,
                    title=f"Monte Carlo over plant uncertainty ({n} plants, +-15 %): profile step "
                          f"{list(montecarlo.SCENARIO_FROM_PSI)} -> {list(montecarlo.SCENARIO_TO_PSI)} psi; "
                          f"spec: response time < {SPEC_RESPONSE_TIME_S} s and steady-state error < "
                          f"{SPEC_SSE_PSI} psi")
    plot_robustness(df, ctx.out_dir / "robustness.png")
    ctx.files.append("robustness.png")
    ctx.record(plant_counts=df.attrs["plant_counts"], designs=df.attrs["designs"],
               monte_carlo_wall_time_s=round(df.attrs["wall_time_s"], 3))
    worst = summ.loc[summ["share_meets_spec"].idxmin()]
    ctx.log(f"{len(df)} closed loops in {df.attrs['wall_time_s']:.1f} s; lowest share meeting spec: "
            f"{worst['controller']} {worst['share_meets_spec']:.3f}")
