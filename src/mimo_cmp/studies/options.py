"""Command-line option types and checks shared by the studies (argparse ``type=`` callables).

They live with the studies, not in :mod:`mimo_cmp.cli`, so that a study never imports the
command line that runs it. An argparse ``type`` turns a bad value into a one-line error
(``mimo-cmp run NAME: error: argument --n-plants: expected a positive integer, got '0'``)
before anything runs; :func:`registered_controllers` is for a study's
``check_arguments(args)``, which the command line also calls before the study starts.
"""

from __future__ import annotations

import argparse
import math


def int_at_least(lo: int, what: str):
    """An argparse ``type`` for integers ``>= lo`` (``what`` names them in the error, e.g. "positive")."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {what} integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected a {what} integer, got {v}")
        return v

    parse.__name__ = f"{what.replace('-', '_')}_int"
    return parse


#: argparse ``type``: an integer >= 0
nonnegative_int = int_at_least(0, "non-negative")
#: argparse ``type``: an integer >= 1
positive_int = int_at_least(1, "positive")


def positive_float(text: str) -> float:
    """argparse ``type``: a finite number > 0 (``nan``, ``inf`` and ``0`` are refused)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite positive number, got {text!r}")
    return v


def n_jobs(text: str) -> int:
    """argparse ``type``: joblib's worker count, ``>= 1`` or negative (``-1``: every core); ``0`` is refused."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer (-1: every core), got {text!r}") from None
    if v == 0:
        raise argparse.ArgumentTypeError("expected a worker count >= 1, or -1 for every core, got 0")
    return v


def plant_file(text: str) -> str:
    """argparse ``type``: a parameter TOML file that :meth:`~mimo_cmp.plants.params.Plant.from_toml` loads.

    The file is read once here, so a missing, unreadable, empty or invalid file is reported
    before the study runs; the path is returned unchanged (the study loads it again).
    """
    from mimo_cmp.plants.params import Plant

    try:
        Plant.from_toml(text)
    except FileNotFoundError:
        raise argparse.ArgumentTypeError(f"no such parameter file: {text!r}") from None
    except IsADirectoryError:
        raise argparse.ArgumentTypeError(f"{text!r} is a folder, not a parameter TOML file") from None
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot read {text!r}: {exc.strerror or exc}") from None
    except (ValueError, TypeError) as exc:
        raise argparse.ArgumentTypeError(" ".join(str(exc).split())) from None
    return text


def registered_controllers(option: str, names) -> list:
    """Check registry names given on the command line (``KeyError`` lists the registered ones).

    Parameters
    ----------
    option : str
        The option, for the message (``"--controllers"``).
    names : sequence of str or None
        ``None`` (the option was not given) passes.

    Returns
    -------
    list of str or None
    """
    if names is None:
        return None
    from mimo_cmp import validation
    from mimo_cmp.registry import REGISTRY

    return validation.names(option, names, REGISTRY, what="controller")
