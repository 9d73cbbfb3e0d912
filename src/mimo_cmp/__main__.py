"""``python -m mimo_cmp``: the same command line as ``mimo-cmp`` (see :mod:`mimo_cmp.cli`)."""

from mimo_cmp.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
