"""Which headline conclusions of the comparison hold on which head (:mod:`mimo_cmp.evaluation.conclusions`).

Reads finished comparison runs, one per head (``mimo-cmp run comparison --params FILE --out DIR``),
and evaluates every headline conclusion of ``docs/results.md`` on each: ``conclusions.csv`` (one
row per conclusion, per head whether it holds and the numbers), ``conclusions.md`` (the same as
Markdown, for ``docs/variants.md``). It runs no simulation; give each run as ``NAME=DIR``::

    mimo-cmp run conclusions --run default=results/default --run damped=results/damped \\
        --run stiff_walls=results/stiff --out results
"""

from __future__ import annotations

from mimo_cmp.evaluation.conclusions import CONCLUSIONS, Tables, compare_heads, markdown

DESCRIPTION = "Which headline conclusions of the comparison hold on the default head and on each variant"


def _run(text):
    import argparse

    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=DIR (a comparison run), got {text!r}")
    return name, path


def add_arguments(parser):
    parser.add_argument("--run", type=_run, action="append", required=True, metavar="NAME=DIR",
                        help="a comparison run (its --out DIR) and the name of its head; repeat for each head")


def run(ctx, args):
    runs = dict(args.run)
    if len(runs) != len(args.run):
        raise SystemExit("conclusions: every --run needs its own NAME")
    tables = {name: Tables.from_dir(path, name=name) for name, path in runs.items()}
    table = compare_heads(tables)
    ctx.record(runs=runs, conclusions=[{"key": c.key, "statement": c.statement} for c in CONCLUSIONS],
               manifests={name: _manifest(path) for name, path in runs.items()})
    ctx.write_table("conclusions", table, title="Headline conclusions on each head", echo=False)
    ctx.write_text("conclusions_by_head.md", markdown(table, list(runs)))
    n_all = int(table["holds_on_every_head"].sum())
    ctx.log(f"{n_all}/{len(table)} conclusions hold on every head ({', '.join(runs)})")
    for _, r in table.iterrows():
        ctx.log(f"  {r['key']}: " + ", ".join(f"{n} {r[f'{n}: holds']}" for n in runs))


def _manifest(path):
    """The git commit and parameter file of a comparison run, from its manifest (for traceability)."""
    import json
    from pathlib import Path

    for p in (Path(path) / "manifest.json", Path(path) / "comparison" / "manifest.json"):
        if p.is_file():
            m = json.loads(p.read_text())
            return {k: m.get(k) for k in ("git_commit", "command", "seed", "version")}
    return None
