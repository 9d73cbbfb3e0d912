"""Frequency responses of every kind of system the analysis accepts.

One entry point, :func:`as_frequency_response`, turns a static gain matrix, an
already evaluated frequency response, a :class:`~mimo_cmp.plants.linear.LinearModel`
or a python-control LTI system into one complex array ``(n_omega, p, m)``
(frequency-major, like every time series in the package). All analysis
functions go through it, so a system is evaluated in one way only.

Layout of an evaluated response. python-control stores a frequency response
as ``(outputs, inputs, frequencies)``; this package puts the frequency first,
``(n_omega, p, m)``. A raw 3-D array is read frequency first. An array of shape
``(p, p, n)`` with ``n != p`` -- python-control's layout of a square system, the
4x4 head's ``resp.fresp`` or ``resp.complex`` -- would then be read as ``p``
frequencies of a ``p x n`` system and give wrong numbers without an error, so it
is refused unless the layout is stated: ``layout="control"`` reads
``(p, m, n_omega)``, ``layout="frequency_first"`` confirms ``(n_omega, p, m)``. A
python-control ``FrequencyResponseData`` (what ``sys.frequency_response(omega)``
returns) is accepted as it is: its layout is known. An ``(n, n, n)`` array
cannot be told apart and is read frequency first.
"""

from __future__ import annotations

import numbers
import warnings

import numpy as np

from mimo_cmp import validation

__all__ = ["LAYOUTS", "as_frequency_response"]

#: Layouts of a 3-D response array: frequency first ``(n_omega, p, m)`` (this package's), or
#: python-control's ``(p, m, n_omega)``.
LAYOUTS = ("frequency_first", "control")


def _omega(omega, *, name="omega") -> np.ndarray:
    """Validate angular frequencies: real, finite, >= 0, scalar or 1-D -> (n,) float."""
    w = np.asarray(omega)
    if w.dtype == object or w.dtype == bool or not np.issubdtype(w.dtype, np.number) or np.iscomplexobj(w):
        raise validation.InputTypeError(
            f"{name} must be real angular frequencies in rad/s, got {_short(omega)} (dtype {w.dtype})")
    if w.ndim > 1:
        raise validation.InputValueError(f"{name} must be a scalar or a 1-D array in rad/s, got shape {w.shape}")
    w = np.atleast_1d(w.astype(float))
    if w.size == 0:
        raise validation.InputValueError(f"{name} is empty: give at least one frequency in rad/s")
    if not np.all(np.isfinite(w)):
        raise validation.InputValueError(f"{name} contains NaN or inf: {_short(w)}")
    if np.any(w < 0):
        raise validation.InputValueError(f"{name} must be >= 0 rad/s, got a minimum of {w.min()}")
    return w


def _short(v) -> str:
    try:
        text = repr(np.asarray(v).tolist())
    except Exception:  # noqa: BLE001 - only for a message
        text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def _numeric_array(name, value, *, allow_bool=False) -> np.ndarray:
    """A numeric (real or complex) array: ``TypeError`` for strings, objects and booleans, ``ValueError`` if empty or NaN."""
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001 - ragged sequences and the like
        raise validation.InputTypeError(f"{name} must be a numeric array, got {_short(value)}") from None
    if arr.dtype == bool and allow_bool:
        arr = arr.astype(float)
    if arr.dtype == object or arr.dtype == bool or not np.issubdtype(arr.dtype, np.number):
        raise validation.InputTypeError(f"{name} must be a numeric array, got {_short(value)} (dtype {arr.dtype})")
    if arr.size == 0:
        raise validation.InputValueError(f"{name} is empty (shape {arr.shape})")
    if not np.all(np.isfinite(arr)):
        raise validation.InputValueError(f"{name} contains NaN or inf: {_short(arr)}")
    return arr


def _layout(layout):
    return None if layout is None else validation.choice("layout", layout, LAYOUTS)


def _frd_stack(frd) -> np.ndarray:
    """A python-control FrequencyResponseData as ``(n_omega, p, m)`` complex."""
    data = frd.frdata if hasattr(frd, "frdata") else frd.fresp  # ``fresp`` is deprecated in python-control 0.10
    return np.moveaxis(np.asarray(data, dtype=complex).reshape(frd.noutputs, frd.ninputs, -1), -1, 0)


def frequency_first(name, arr, layout=None, *, n_omega=None) -> np.ndarray:
    """A 3-D response array in the layout ``(n_omega, p, m)``; see the module docstring.

    Parameters
    ----------
    name : str
        Parameter name for the messages.
    arr : (n_omega, p, m) or (p, m, n_omega) ndarray
    layout : {None, "frequency_first", "control"}
        ``None``: frequency first, but python-control's layout of a square system
        (``(p, p, n)`` with ``n != p``, or a last axis that matches ``n_omega`` when the
        first does not) is refused.
    n_omega : int, optional
        Number of frequencies the caller expects (the length of its ``omega``).

    Returns
    -------
    (n_omega, p, m) ndarray

    Raises
    ------
    ValueError
        An array in python-control's layout without ``layout="control"``.
    """
    layout = _layout(layout)
    if layout == "control":
        return np.moveaxis(arr, -1, 0)
    if layout is None:
        a, b, c = arr.shape
        looks_control = (a == b != c) or (n_omega is not None and a != n_omega and c == n_omega)
        if looks_control:
            raise validation.InputValueError(
                f"{name} has shape {arr.shape}: that is python-control's layout (outputs, inputs, frequencies) of "
                f"a {a}x{b} system at {c} frequencies, but mimo_cmp reads a 3-D response frequency first, "
                f"(n_omega, p, m). Pass np.moveaxis({name}, -1, 0), the FrequencyResponseData itself, or "
                f"layout='control'; if it really holds {a} frequencies of a {b}x{c} system, pass "
                "layout='frequency_first'")
    return arr


def _is_linear_model(sys) -> bool:
    from mimo_cmp.plants.linear import LinearModel

    return isinstance(sys, LinearModel)


def _control_lti(sys):
    """``sys`` if it is a python-control LTI system, else ``None`` (python-control imported lazily)."""
    try:
        import control
    except ImportError:  # pragma: no cover - python-control is a dependency
        return None
    if isinstance(sys, control.LTI):
        if sys.dt is True:
            raise validation.InputValueError(
                "the python-control system is discrete with an unspecified sample time (dt=True): "
                "frequencies in rad/s are undefined; give it a numeric dt"
            )
        return sys
    if isinstance(sys, control.InputOutputSystem):
        raise validation.InputTypeError(
            f"{type(sys).__name__} is not linear: linearise it first (e.g. mimo_cmp.plants.linear.linearize "
            "or control.linearize) and pass the linear model"
        )
    return None


def _response_and_omega(sys, omega, layout=None):
    """Frequency response and the frequencies it belongs to (``layout``: of a 3-D array, see the module docstring).

    Returns
    -------
    G : (n, p, m) complex ndarray
    w : (n,) ndarray, rad/s
        ``[0.]`` for a static ``(p, m)`` matrix (its response is the same at every
        frequency; it is returned once, as the steady-state gain).
    """
    lti = None if isinstance(sys, np.ndarray) else _control_lti(sys)
    if _is_linear_model(sys) or lti is not None:
        import control

        if lti is not None and isinstance(lti, control.FrequencyResponseData) and omega is None:
            w = _omega(lti.omega)
        elif omega is None:
            raise validation.InputValueError(f"omega (rad/s) is required to evaluate a dynamic system ({type(sys).__name__})")
        else:
            w = _omega(omega)
        if lti is None:
            G = sys.freqresp(w)
        else:
            # squeeze=False: always (p, m, n), also for SISO systems.
            with warnings.catch_warnings():  # a pole on the axis is reported below, as an error
                warnings.filterwarnings(
                    "ignore", message="(divide by zero|invalid value) encountered", category=RuntimeWarning
                )
                G = np.moveaxis(np.asarray(lti.frequency_response(w, squeeze=False).complex), -1, 0)
        G = np.asarray(G, dtype=complex)
        if not np.all(np.isfinite(G)):
            bad = w[~np.all(np.isfinite(G), axis=(1, 2))]
            raise validation.InputValueError(f"the frequency response is infinite or NaN at omega = {bad.tolist()} rad/s (a pole)")
        return G, w
    if isinstance(sys, (list, tuple, np.ndarray, numbers.Number)):
        arr = _numeric_array("sys", sys)
        if arr.ndim == 2:
            return arr.astype(complex)[None], np.zeros(1)
        if arr.ndim == 3:
            w = None if omega is None else _omega(omega)
            arr = frequency_first("sys", arr, layout, n_omega=None if w is None else w.size)
            if w is None:
                return arr.astype(complex), None
            if w.size != arr.shape[0]:
                raise validation.InputValueError(
                    f"omega has {w.size} frequencies but the (n_omega, p, m) response has {arr.shape[0]} "
                    f"(shape {arr.shape})"
                )
            return arr.astype(complex), w
        raise validation.InputValueError(
            f"an array system must be a (p, m) gain or an (n_omega, p, m) frequency response, got shape {arr.shape}"
        )
    raise validation.InputTypeError(
        f"cannot evaluate a {type(sys).__name__}: give a (p, m) or (n_omega, p, m) array, a "
        "mimo_cmp LinearModel, or a python-control StateSpace/TransferFunction/FrequencyResponseData"
    )


def as_frequency_response(sys, omega=None, *, layout=None) -> np.ndarray:
    """Frequency response of ``sys`` as one complex array.

    Parameters
    ----------
    sys : array_like, LinearModel, or python-control LTI system
        * ``(p, m)`` array (real or complex): a static gain; ``omega`` is
          ignored and the result has ``n_omega = 1``.
        * ``(n_omega, p, m)`` array: an evaluated frequency response, returned
          as complex; if ``omega`` is given its length must be ``n_omega``.
          python-control's ``(p, m, n_omega)`` needs ``layout="control"`` (see
          the module docstring: a square system in that layout is refused).
        * :class:`mimo_cmp.plants.linear.LinearModel`: evaluated with its
          ``freqresp`` (``G(j omega)``, or ``G(exp(j omega dt))`` if discrete).
        * python-control ``StateSpace`` or ``TransferFunction``, continuous or
          discrete (numeric ``dt``): evaluated with
          ``sys.frequency_response(omega)``. A ``FrequencyResponseData`` is
          evaluated at its own frequencies when ``omega`` is None.
    omega : float or (n_omega,) array_like, rad/s, optional
        Real, finite, non-negative angular frequencies; required for the
        dynamic systems. For discrete systems, frequencies above the Nyquist
        frequency ``pi / dt`` alias.
    layout : {None, "frequency_first", "control"}, optional
        Layout of a 3-D array ``sys`` (see the module docstring).

    Returns
    -------
    (n_omega, p, m) complex ndarray
        Output unit per input unit (kPa/V for the head), frequency-major.

    Raises
    ------
    ValueError
        If ``omega`` is missing for a dynamic system, is not finite,
        non-negative and at most 1-D, does not match an evaluated response, if
        an array has the wrong number of dimensions or NaN/inf, is in
        python-control's layout without ``layout="control"``, or if the
        response is infinite at some frequency (a pole on the axis).
    TypeError
        For an unsupported kind of system (e.g. a nonlinear python-control
        system: linearise it first), or ``omega`` or an array that is not
        numeric (strings, booleans, complex frequencies).
    """
    return _response_and_omega(sys, omega, layout)[0]


def _steady_state_gain(sys, G, w):
    """Steady-state gain, where it came from, and whether it is exact.

    Uses the exact DC gain (``s = 0`` or ``z = 1``) when the system provides a
    finite one; else the (complex) response at the lowest frequency in ``w``,
    the best available approximation of the limit ``omega -> 0`` (for an
    integrating channel that limit is infinite, but the RGA's limit exists).

    Returns
    -------
    G0 : (p, m) ndarray
        Real if exact, else complex ``G(j w_min)``.
    source : str
    exact : bool
    """
    p, m = G.shape[1:]
    if isinstance(sys, (list, tuple, np.ndarray)) and np.ndim(sys) == 2:
        arr = G[0]
        if np.all(arr.imag == 0):
            return arr.real.copy(), "static gain matrix", True
        return arr.copy(), "static gain matrix (complex)", False
    dc = None
    if _is_linear_model(sys):
        try:
            dc = np.asarray(sys.dcgain())
        except ValueError:  # a pole at s = 0 (z = 1): no finite DC gain
            dc = None
    else:
        lti = None if isinstance(sys, (list, tuple, np.ndarray)) else _control_lti(sys)
        import control

        if lti is not None and not isinstance(lti, control.FrequencyResponseData):
            with np.errstate(divide="ignore", invalid="ignore"):
                dc = np.asarray(lti.dcgain(), dtype=complex).reshape(p, m)
    if dc is not None and np.all(np.isfinite(dc)) and np.all(np.abs(np.imag(dc)) <= 1e-12 * (1 + np.abs(dc))):
        return np.real(dc).astype(float).reshape(p, m), "DC gain", True
    if w is None:
        raise validation.InputValueError("omega (rad/s) is needed to pick the lowest frequency of an (n_omega, p, m) response")
    k = int(np.argmin(w))
    return G[k].copy(), f"G(j*{w[k]:g} rad/s), the lowest frequency (no finite DC gain available)", False
