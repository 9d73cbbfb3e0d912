"""Input checks shared by the whole package: one function, and one message, per kind of mistake.

Every checker takes the parameter's name and its value, returns the value normalised
(a ``float``, an ``int``, a read-only ``ndarray``), and raises an error whose message
names the parameter and the offending value, so that a user can act on it:

* ``TypeError`` when the value is not the kind of object asked for (a string or a
  boolean where a number is expected);
* ``ValueError`` when it is the right kind but outside its range (negative, NaN,
  the wrong shape);
* ``KeyError`` for an unknown name (the message lists the known ones).

The errors are instances of :class:`InputValueError`, :class:`InputTypeError` and
:class:`UnknownNameError`: subclasses of the built-in ``ValueError``, ``TypeError`` and
``KeyError`` (so ``except ValueError`` catches them) that also derive from
:class:`InputError`. The command line prints an :class:`InputError` as one line, even
when it is raised while a study runs, and shows the traceback of any other exception
(a bug). Code outside this module may raise them too, for a check of its own
arguments.

Booleans are refused wherever a number is asked for (``True`` is an ``int`` to Python,
but a flag typed into a time constant is a mistake). Strings are refused too, even when
they look like numbers (``"12"`` as a seed is a mistake, not a request for seed 12).

This module imports nothing of the package (it sits at the bottom of the layers, with
:mod:`mimo_cmp.units`).
"""

from __future__ import annotations

import difflib
import math
import numbers

import numpy as np

__all__ = ["InputError", "InputValueError", "InputTypeError", "UnknownNameError", "real", "positive", "nonnegative", "integer", "positive_int", "nonnegative_int", "seed", "array",
           "per_element", "choice", "boolean", "names", "text", "closest"]


class InputError(Exception):
    """Mixin of every error raised for a bad argument (the message names the parameter and the value)."""


class InputValueError(InputError, ValueError):
    """A value of the right kind, outside its range or of the wrong shape."""


class InputTypeError(InputError, TypeError):
    """A value of the wrong kind (a string or a boolean where a number is expected)."""


class UnknownNameError(InputError, KeyError):
    """An unknown name; the message lists the known ones.

    ``str()`` gives the message itself (a plain ``KeyError`` would quote it).
    """

    def __str__(self):
        return str(self.args[0]) if self.args else ""


def _describe(v) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def real(name: str, value, *, lo=None, hi=None, lo_open=False, hi_open=False, allow_inf=False,
         unit: str = "") -> float:
    """A real number, optionally inside ``[lo, hi]`` (ends open with ``lo_open``/``hi_open``).

    Parameters
    ----------
    name : str
        Parameter name, used in the message.
    value : number
        A Python or NumPy real number; booleans, strings and arrays are refused.
    lo, hi : float, optional
        Bounds.
    lo_open, hi_open : bool
        Exclude the bound itself.
    allow_inf : bool
        Accept ``+-inf`` (NaN is never accepted).
    unit : str
        Unit named in the message (``"s"``, ``"kPa"``).

    Returns
    -------
    float
    """
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if not _is_number(value):
        raise InputTypeError(f"{name} must be a number{f' ({unit})' if unit else ''}, got {_describe(value)}")
    v = float(value)
    u = f" {unit}" if unit else ""
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise InputValueError(f"{name} must be a finite number{f' ({unit})' if unit else ''}, got {v}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise InputValueError(f"{name} must be {'>' if lo_open else '>='} {lo:g}{u}, got {v:g}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise InputValueError(f"{name} must be {'<' if hi_open else '<='} {hi:g}{u}, got {v:g}")
    return v


def positive(name: str, value, *, unit: str = "", allow_inf=False) -> float:
    """A finite number ``> 0`` (see :func:`real`)."""
    return real(name, value, lo=0.0, lo_open=True, unit=unit, allow_inf=allow_inf)


def nonnegative(name: str, value, *, unit: str = "", allow_inf=False) -> float:
    """A finite number ``>= 0`` (see :func:`real`)."""
    return real(name, value, lo=0.0, unit=unit, allow_inf=allow_inf)


def integer(name: str, value, *, lo=None, hi=None) -> int:
    """An integer, optionally inside ``[lo, hi]``.

    Python and NumPy integers are accepted, and floats that hold an integer exactly
    (``3.0``, as TOML and JSON may give them); ``1.5``, booleans and strings are refused.

    Returns
    -------
    int
    """
    if isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
        value = int(value)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral, np.integer)):
        raise InputTypeError(f"{name} must be an integer, got {_describe(value)}")
    v = int(value)
    if lo is not None and v < lo:
        raise InputValueError(f"{name} must be an integer >= {lo}, got {v}")
    if hi is not None and v > hi:
        raise InputValueError(f"{name} must be an integer <= {hi}, got {v}")
    return v


def positive_int(name: str, value) -> int:
    """An integer ``>= 1`` (see :func:`integer`)."""
    return integer(name, value, lo=1)


def nonnegative_int(name: str, value) -> int:
    """An integer ``>= 0`` (see :func:`integer`)."""
    return integer(name, value, lo=0)


def seed(name: str, value) -> int:
    """A random seed: an integer in ``[0, 2**63)`` (what ``numpy.random.default_rng`` takes)."""
    return integer(name, value, lo=0, hi=2**63 - 1)


def array(name: str, value, shape=None, *, finite=True, lo=None, hi=None, lo_open=False, unit: str = "",
          writeable=False) -> np.ndarray:
    """A float array of a given shape, copied.

    Parameters
    ----------
    name : str
    value : array_like
        Numbers; booleans and strings are refused.
    shape : tuple, optional
        Required shape; ``None`` entries match any length (``(None, 4)``). A value of
        another shape is refused, never reshaped or flattened.
    finite : bool
        Refuse NaN and infinity.
    lo, hi : float, optional
        Bounds on every element (``lo_open``: strictly above ``lo``).
    unit : str
        Unit named in the message.
    writeable : bool
        Return a writeable array (default read-only).

    Returns
    -------
    ndarray (float)
    """
    try:
        raw = np.asarray(value)
    except Exception:  # noqa: BLE001 - ragged sequences and the like
        raise InputTypeError(f"{name} must be an array of numbers, got {_describe(value)}") from None
    if raw.dtype == bool or raw.dtype.kind not in "iuf":
        raise InputTypeError(f"{name} must be an array of numbers{f' ({unit})' if unit else ''}, got {_describe(value)}")
    arr = np.array(raw, dtype=float, copy=True)
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, arr.shape))
        if not ok:
            want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
            raise InputValueError(f"{name} must have shape {want}, got shape {arr.shape}: "
                                  f"{_describe(arr.tolist())}")
    u = f" {unit}" if unit else ""
    if finite and not np.all(np.isfinite(arr)):
        raise InputValueError(f"{name} must be finite (no NaN or inf), got {_describe(arr.tolist())}")
    if lo is not None:
        bad = arr <= lo if lo_open else arr < lo
        if np.any(bad):
            raise InputValueError(f"{name} must be {'>' if lo_open else '>='} {lo:g}{u} everywhere, got "
                             f"{_describe(arr.tolist())}")
    if hi is not None and np.any(arr > hi):
        raise InputValueError(f"{name} must be <= {hi:g}{u} everywhere, got {_describe(arr.tolist())}")
    if not writeable:
        arr.setflags(write=False)
    return arr


def per_element(name: str, value, n: int, **kw) -> np.ndarray:
    """``n`` values, or one value for all: a scalar is broadcast to ``(n,)``; see :func:`array` for ``kw``."""
    if _is_number(value) or (isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf"):
        value = np.full(n, float(value))
    return array(name, value, (n,), **kw)


def closest(value, options) -> str:
    """``" (did you mean 'x'?)"`` for the option closest to a mistyped string ``value``, else ``""``."""
    if not isinstance(value, str):
        return ""
    strings = [o for o in options if isinstance(o, str)]
    match = difflib.get_close_matches(value, strings, n=1, cutoff=0.6)
    return f" (did you mean {match[0]!r}?)" if match else ""


def choice(name: str, value, options):
    """One of ``options`` (compared with ``==`` and by type); the message lists them.

    ``ValueError`` (an :class:`InputValueError`) otherwise, with the closest option when
    ``value`` looks like a misspelling of one.
    """
    options = tuple(options)

    def same(o):
        try:
            return type(value) is type(o) and bool(value == o)
        except (TypeError, ValueError):  # an array compared with a string, and the like
            return False

    if not any(same(o) for o in options):
        raise InputValueError(f"{name} must be one of {', '.join(repr(o) for o in options)}; got "
                              f"{_describe(value)}{closest(value, options)}")
    return value


def text(name: str, value, *, empty=False) -> str:
    """A string (``str``), non-empty unless ``empty``; numbers, ``None`` and bytes are refused."""
    if not isinstance(value, str):
        raise InputTypeError(f"{name} must be a string, got {_describe(value)}")
    if not empty and not value.strip():
        raise InputValueError(f"{name} must not be empty, got {value!r}")
    return value


def boolean(name: str, value) -> bool:
    """A ``bool`` (Python or NumPy); ``0``/``1`` and strings are refused."""
    if not isinstance(value, (bool, np.bool_)):
        raise InputTypeError(f"{name} must be True or False, got {_describe(value)}")
    return bool(value)


def names(name: str, value, known, *, what="name") -> list:
    """A non-empty list of distinct strings, each one of ``known`` (the message lists them).

    A single string is taken as a list of one. ``KeyError`` for an unknown entry (with the
    known ones), ``ValueError`` for an empty list or a duplicate, ``TypeError`` for a non-string.
    """
    known = list(known)
    if isinstance(value, str):
        value = [value]
    if isinstance(value, (dict, bytes)):
        raise InputTypeError(f"{name} must be a {what} or a sequence of them, got {_describe(value)}")
    try:
        out = list(value)
    except TypeError:
        raise InputTypeError(f"{name} must be a {what} or a sequence of them, got {_describe(value)}") from None
    if not out:
        raise InputValueError(f"{name} is empty: give at least one {what}")
    for v in out:
        if not isinstance(v, str):
            raise InputTypeError(f"{name}: every {what} must be a string, got {_describe(v)}")
        if v not in known:
            raise UnknownNameError(f"{name}: unknown {what} {v!r}{closest(v, known)}; known: {', '.join(known)}")
    dup = sorted({v for v in out if out.count(v) > 1})
    if dup:
        raise InputValueError(f"{name}: listed more than once: {dup}")
    return out
