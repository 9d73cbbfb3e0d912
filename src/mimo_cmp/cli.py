"""Command line: ``mimo-cmp list`` and ``mimo-cmp run NAME [options]``.

Every study is a module registered in :data:`mimo_cmp.studies.STUDIES` with
``DESCRIPTION``, an optional ``add_arguments(parser)`` and ``run(ctx, args)``
(see :mod:`mimo_cmp.reporting`). ``run`` writes ``OUT/NAME/`` (tables,
figures, ``manifest.json``).

A study's own options are only known once its module is imported, so
``run`` parses in two passes: the first finds ``NAME`` (leaving the study's
options aside), the second parses all the arguments with a parser made for
that study, so an unknown option is an error, and ``mimo-cmp run NAME
--help`` lists the study's options. Only the study that is run is
imported; ``list`` imports each study and reports the ones that fail to
import instead of stopping.

A user's mistake is one line on stderr, never a traceback, and exit code 2::

    mimo-cmp: error: --robust-controllers: unknown controller 'lqii' (did you mean 'lqi'?); ...

What can be checked is checked before the study starts, in this order: the options
(argparse, with the types of :mod:`mimo_cmp.studies.options`: numbers, parameter files
that must load), the study's own ``check_arguments(args)`` if it has one (controller
names that must be registered, combinations of options), then that ``--out`` can be
written (:meth:`~mimo_cmp.reporting.StudyContext.check_writable`). A ``ValueError``, ``TypeError``,
``KeyError`` or ``OSError`` (a missing file) raised by these checks is such a mistake.
While the study runs, an :class:`~mimo_cmp.validation.InputError` (a bad value caught
by :mod:`mimo_cmp.validation`) is printed the same way; any other exception is a bug
and shows its traceback. ``--traceback`` shows the traceback of every error.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mimo_cmp import __version__
from mimo_cmp.studies.options import nonnegative_int

PROG = "mimo-cmp"
#: exit code of a user's mistake (argparse's own)
USAGE_ERROR = 2
#: what the checks before a study raise for a user's mistake
ARGUMENT_ERRORS = (ValueError, TypeError, KeyError, OSError)


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line (the usage is in ``--help``)."""

    #: how the error line names the command (``mimo-cmp run NAME``; default ``prog``)
    label = None

    def error(self, message):
        label = self.label or self.prog
        self.exit(USAGE_ERROR, f"{label}: error: {_one_line(message)} (see '{label} --help')\n")


def _one_line(message) -> str:
    return " ".join(str(message).split())


def _message(exc: BaseException) -> str:
    """The text of an error for one line (a ``KeyError``'s message without the quotes ``str`` adds)."""
    text = exc.args[0] if isinstance(exc, KeyError) and len(exc.args) == 1 else exc
    if isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.strerror}: {exc.filename}" if exc.filename else exc.strerror
    return _one_line(text)


def user_error(exc: BaseException) -> int:
    """Print ``mimo-cmp: error: MESSAGE`` (one line) on stderr; returns the exit code 2."""
    print(f"{PROG}: error: {_message(exc)}", file=sys.stderr)
    return USAGE_ERROR


def _add_common_options(parser: argparse.ArgumentParser) -> None:
    """The options every study accepts (they fill the :class:`StudyContext`)."""
    parser.add_argument("--out", default="results", metavar="DIR",
                        help="results folder; the study writes into DIR/NAME/ (default: results)")
    parser.add_argument("--seed", type=nonnegative_int, default=0, metavar="N",
                        help="base seed of the study (default: 0)")
    parser.add_argument("--quick", action="store_true", help="reduced run (fewer points), as used by the tests")
    parser.add_argument("--quiet", action="store_true", help="do not print tables and progress")
    parser.add_argument("--traceback", action="store_true",
                        help="show the full traceback of an error, also of a user's mistake (for bug reports)")


def _top_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Multi-zone pressure control of a CMP polishing head: run the studies.",
        epilog=f"'{PROG} run NAME --help' lists the options of study NAME.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.add_parser("list", help="list the studies with their descriptions",
                   description="List the registered studies with their descriptions.")
    run = sub.add_parser("run", help="run a study and write OUT/NAME/", add_help=False,
                         usage=f"{PROG} run NAME [--out DIR] [--seed N] [--quick] [--quiet] [--traceback] "
                               "[study options]")
    # first pass only: help is printed by the study's parser in the second pass
    run.add_argument("-h", "--help", action="store_true")
    run.add_argument("name", nargs="?", metavar="NAME")
    _add_common_options(run)
    return parser


def _study_parser(name: str | None, study=None) -> argparse.ArgumentParser:
    """Parser of ``run NAME``: the common options plus the study's own."""
    description = getattr(study, "DESCRIPTION", None) if study is not None else "Run a study."
    parser = _Parser(
        prog=f"{PROG} run",
        description=description,
        epilog=None if study is not None else f"Studies: {', '.join(_known())}.",
    )
    parser.label = f"{PROG} run" if name is None else f"{PROG} run {name}"
    parser.add_argument("name", metavar="NAME", choices=None if name is None else [name],
                        help="the study" if name is None else f"the study ({name})")
    _add_common_options(parser)
    add = getattr(study, "add_arguments", None)
    if add is not None:
        add(parser)
    return parser


def _known() -> list[str]:
    from mimo_cmp.studies import STUDIES

    return sorted(STUDIES)


def _describe_error(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _parse(parser: argparse.ArgumentParser, args: list[str], *, known: bool = False):
    """Parse; argparse's exits (``--help``, errors) become return codes."""
    try:
        return (parser.parse_known_args(args) if known else parser.parse_args(args)), None
    except SystemExit as exc:
        code = exc.code
        return None, (0 if code is None else code if isinstance(code, int) else 2)


def cmd_list() -> int:
    """Print every registered study with its description."""
    from mimo_cmp.studies import STUDIES, get_study

    names = sorted(STUDIES)
    width = max((len(n) for n in names), default=0)
    for name in names:
        try:
            study = get_study(name)
        except Exception as exc:  # a broken study must not hide the others
            text = f"[cannot import {STUDIES[name]}: {_describe_error(exc)}]"
        else:
            text = getattr(study, "DESCRIPTION", None) or "(no DESCRIPTION)"
        print(f"{name:<{width}}  {text}")
    return 0


def cmd_run(name: str | None, run_args: list[str], want_help: bool) -> int:
    """Load study ``name``, parse ``run_args`` with its parser, check, run it, write the manifest.

    Returns
    -------
    int
        0, or 2 for a user's mistake (one line on stderr), 1 for a study that cannot be loaded.
    """
    from mimo_cmp.reporting import StudyContext
    from mimo_cmp.studies import STUDIES, get_study
    from mimo_cmp.validation import InputError

    if name is None:
        if want_help:
            _study_parser(None).print_help()
            return 0
        print(f"{PROG}: error: a study NAME is required; known studies: {', '.join(_known())}", file=sys.stderr)
        return USAGE_ERROR
    if name not in STUDIES:
        # ``run --opt VALUE NAME``: the first pass cannot know that --opt takes a value
        candidates = {a for a in run_args if not a.startswith("-") and a in STUDIES}
        if len(candidates) == 1:
            name = candidates.pop()
    if name not in STUDIES:
        from mimo_cmp.validation import closest

        print(f"{PROG}: error: unknown study {name!r}{closest(name, STUDIES)}; known studies: "
              f"{', '.join(_known())}", file=sys.stderr)
        return USAGE_ERROR
    try:
        study = get_study(name)
    except Exception as exc:
        print(f"{PROG} run: cannot import study {name!r} ({STUDIES[name]}): {_describe_error(exc)}\n"
              f"  (python -c 'import {STUDIES[name]}' shows the traceback)", file=sys.stderr)
        return 1
    if not callable(getattr(study, "run", None)):
        print(f"{PROG} run: study {name!r} ({STUDIES[name]}) has no run(ctx, args) function", file=sys.stderr)
        return 1
    try:
        parser = _study_parser(name, study)
    except argparse.ArgumentError as exc:
        print(f"{PROG} run: study {name!r} defines conflicting options: {exc}", file=sys.stderr)
        return 1
    args, code = _parse(parser, run_args)
    if args is None:
        return code

    ctx = StudyContext(name, out_root=Path(args.out), seed=args.seed, quick=args.quick, verbose=not args.quiet,
                       argv=[PROG, "run", *run_args])
    # everything that can be checked before the study starts (a user's mistake: one line, exit 2)
    try:
        check = getattr(study, "check_arguments", None)
        if check is not None:
            check(args)
        ctx.check_writable(option="--out")
    except ARGUMENT_ERRORS as exc:
        if args.traceback:
            raise
        return user_error(exc)
    t0 = time.perf_counter()
    ctx.start()
    try:
        study.run(ctx, args)
    except InputError as exc:  # a bad value caught while running; any other exception is a bug: traceback
        if args.traceback:
            raise
        return user_error(exc)
    manifest = ctx.write_manifest()
    files = sorted(set(ctx.files)) + [manifest.name]
    print(f"[{name}] {len(files)} files in {ctx.out_dir}/ ({time.perf_counter() - t0:.1f} s): {', '.join(files)}")
    return 0


def main(argv=None) -> int:
    """Entry point of ``mimo-cmp`` and ``python -m mimo_cmp``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _top_parser()
    parsed, code = _parse(parser, argv, known=True)
    if parsed is None:
        return code
    ns, extra = parsed
    if ns.command is None:
        parser.print_help(sys.stderr)
        return 2
    if ns.command == "list":
        if extra:
            print(f"{PROG}: error: list takes no arguments, got {' '.join(extra)}", file=sys.stderr)
            return USAGE_ERROR
        return cmd_list()
    # "run": everything after the word "run" goes to the study's parser
    run_args = argv[argv.index("run") + 1:]
    try:
        return cmd_run(ns.name, run_args, ns.help)
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
