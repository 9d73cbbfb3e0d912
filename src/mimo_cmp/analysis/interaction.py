"""Interaction measures: RGA, RGA number, Niederlinski index, condition numbers.

All functions take a gain matrix ``G`` of shape ``(p, m)`` (output ``i``,
input ``j``, e.g. kPa/V) or a stack ``(n, p, m)`` of them (for instance a
frequency response from :func:`mimo_cmp.analysis.as_frequency_response`),
real or complex. Pairings follow the RGA layout: ``pairing[i, j] = 1`` means
output ``i`` is controlled by input ``j``.

References
----------
.. [1] E. H. Bristol, "On a new measure of interaction for multivariable
   process control", IEEE Trans. Autom. Control 11 (1966) 133-134.
.. [2] J.-W. Chang, C.-C. Yu, "The relative gain for non-square
   multivariable systems", Chem. Eng. Sci. 45 (1990) 1309-1323.
.. [3] S. Skogestad, I. Postlethwaite, *Multivariable Feedback Control*,
   2nd ed., Wiley 2005, sections 3.4 and A.4.
.. [4] A. Niederlinski, "A heuristic approach to the design of linear
   multivariable interacting control systems", Automatica 7 (1971) 691-701.
.. [5] R. D. Braatz, M. Morari, "Minimizing the Euclidean condition number",
   SIAM J. Control Optim. 32 (1994) 1763-1768.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.optimize

from mimo_cmp import validation
from mimo_cmp.analysis.frequency import _frd_stack, _numeric_array, _response_and_omega, frequency_first

__all__ = [
    "RGA_COND_LIMIT",
    "MinConditionNumber",
    "condition_number",
    "min_condition_number",
    "niederlinski_index",
    "rga",
    "rga_number",
    "rga_over_frequency",
]

_EPS = np.finfo(float).eps
#: Largest condition number for which :func:`rga` computes an RGA. The
#: inverse of ``G`` then carries a relative error up to about
#: ``cond(G) * eps = 1e-4``: beyond it, the RGA's digits are noise and ``G``
#: is treated as singular.
RGA_COND_LIMIT = 1.0 / (1e4 * _EPS)


def _control_system(G):
    """``G`` if it is a python-control LTI object (imported lazily), else ``None``."""
    if isinstance(G, (np.ndarray, list, tuple, float, int, complex)):
        return None
    try:
        import control
    except ImportError:  # pragma: no cover - python-control is a dependency
        return None
    return G if isinstance(G, control.LTI) else None


def _gain_stack(name, G, layout=None):
    """Validate a (p, m) matrix or (n, p, m) stack; return (stack (n, p, m), was_2d).

    A python-control ``FrequencyResponseData`` is taken at its frequencies (its layout is
    known); another python-control system is refused (it has no single gain: evaluate it
    first). A 3-D array goes through :func:`~mimo_cmp.analysis.frequency.frequency_first`.
    """
    lti = _control_system(G)
    if lti is not None:
        import control

        if isinstance(lti, control.FrequencyResponseData):
            return _gain_stack(name, _frd_stack(lti), "frequency_first")
        raise validation.InputTypeError(
            f"{name} is a python-control {type(lti).__name__}, not a gain: give G.dcgain(), "
            f"G.frequency_response(omega), or use rga_over_frequency(G, omega)")
    arr = _numeric_array(name, G)
    if arr.ndim not in (2, 3):
        raise validation.InputValueError(
            f"{name} must be a (p, m) matrix or an (n, p, m) stack, got shape {arr.shape}")
    if arr.ndim == 3:
        arr = frequency_first(name, arr, layout)
    elif layout is not None:
        validation.choice("layout", layout, ("frequency_first", "control"))
    if np.iscomplexobj(arr):
        arr = arr.astype(complex)
    else:
        arr = arr.astype(float)
    return (arr[None] if arr.ndim == 2 else arr), arr.ndim == 2


def _sigma(stack):
    """Singular values (n, k), descending."""
    return np.linalg.svd(stack, compute_uv=False)


def _cond_from_sigma(sigma, shape):
    """Condition number ``sigma_1 / sigma_k`` (inf when numerically rank deficient).

    ``sigma`` : (..., k) descending; ``shape`` : (p, m). The rank tolerance is
    numpy's ``matrix_rank`` default ``max(p, m) * eps * sigma_1``.
    """
    s1, sk = sigma[..., 0], sigma[..., -1]
    singular = sk <= max(shape) * _EPS * s1
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(singular, np.inf, s1 / np.where(singular, 1.0, sk))
    return c


def _unstack(values, was_2d):
    return values[0] if was_2d else values


def _rga_stack(stack, what="G", omega=None):
    n, p, m = stack.shape
    cond = _cond_from_sigma(_sigma(stack), (p, m))
    bad = np.flatnonzero(~(cond <= RGA_COND_LIMIT))
    if bad.size:
        k = bad[0]
        where = ""
        if n > 1 or omega is not None:
            where = f" at omega = {omega[k]:g} rad/s" if omega is not None else f" at index {k}"
            if bad.size > 1:
                where += f" (and {bad.size - 1} more)"
        shape = "full-rank" if p != m else "nonsingular"
        raise ValueError(
            f"{what} is singular{where}: condition number {cond[k]:.3g} > {RGA_COND_LIMIT:.3g} "
            f"(= 1 / (1e4 * eps)); the RGA needs a {shape} matrix"
        )
    # Square: G * inv(G)^T; non-square: the pseudo-inverse form of Chang & Yu.
    inv = np.linalg.inv(stack) if p == m else np.linalg.pinv(stack)
    return stack * np.swapaxes(inv, -1, -2)


def rga(G, *, layout=None) -> np.ndarray:
    """Relative gain array ``Lambda = G * inv(G)^T`` (elementwise product).

    Parameters
    ----------
    G : (p, m) or (n, p, m) array_like, real or complex, or FrequencyResponseData
        Gain matrix (output unit per input unit, e.g. kPa/V) or a stack of
        them (frequency first), or a python-control ``FrequencyResponseData``
        (``sys.frequency_response(omega)``: taken at its frequencies). For a
        non-square ``G`` the pseudo-inverse is used,
        ``Lambda = G * pinv(G)^T`` (Chang & Yu [2]_).
    layout : {None, "frequency_first", "control"}, optional
        Layout of a 3-D array: ``"control"`` reads python-control's
        ``(p, m, n)``. By default a ``(p, p, n)`` array with ``n != p`` (that
        layout, of a square system) is refused instead of being read as ``p``
        non-square gains (:func:`mimo_cmp.analysis.frequency.frequency_first`).

    Returns
    -------
    (p, m) or (n, p, m) ndarray, dimensionless
        Real for real ``G``, complex for complex ``G``. ``Lambda[i, j]`` is
        the relative gain of output ``i`` with input ``j``.

    Raises
    ------
    ValueError
        If ``G`` is not 2-D or 3-D, is empty, contains NaN/inf, is in
        python-control's layout without ``layout="control"``, or is
        singular (rank deficient if non-square): condition number above
        :data:`RGA_COND_LIMIT` ``= 1 / (1e4 eps)``, about ``4.5e11``.
    TypeError
        If ``G`` is not numeric (strings, booleans) or is a python-control
        system other than a ``FrequencyResponseData``.

    Notes
    -----
    For square nonsingular ``G`` every row and every column of ``Lambda``
    sums to 1, and ``Lambda`` is unchanged by diagonal scalings of inputs and
    outputs; permuting rows or columns of ``G`` permutes ``Lambda`` alike.
    For a tall ``G`` (``p > m``) of full column rank, ``pinv(G) G = I``, so
    every *column* sums to 1 (the row sums are the diagonal of the projector
    ``G pinv(G)``, in [0, 1], and add up to ``m``); for a wide full-row-rank
    ``G`` every *row* sums to 1. The non-square RGA is invariant to output
    scaling only when ``p <= m`` and to input scaling only when ``p >= m``.
    """
    stack, was_2d = _gain_stack("G", G, layout)
    return _unstack(_rga_stack(stack), was_2d)


def rga_over_frequency(sys, omega, *, layout=None) -> np.ndarray:
    """RGA of the frequency response, ``Lambda(G(j omega))``, at each frequency.

    Parameters
    ----------
    sys : system accepted by :func:`mimo_cmp.analysis.as_frequency_response`
        LinearModel, python-control LTI system, or an array.
    omega : (n_omega,) array_like, rad/s
        Angular frequencies (ignored for a static ``(p, m)`` matrix).
    layout : {None, "frequency_first", "control"}, optional
        Layout of a 3-D array ``sys`` (see :func:`rga`).

    Returns
    -------
    (n_omega, p, m) complex ndarray, dimensionless

    Raises
    ------
    ValueError
        On bad ``omega``/``sys`` (see :func:`as_frequency_response`), or if
        ``G(j omega)`` is singular at some frequency (the error names it).
    """
    G, w = _response_and_omega(sys, omega, layout)
    return _rga_stack(G, "G(j omega)", w)


def _pairing_matrix(pairing, p):
    if pairing is None:
        return np.eye(p)
    P = _numeric_array("pairing", pairing, allow_bool=True)
    if P.shape != (p, p):
        raise validation.InputValueError(f"pairing must be a ({p}, {p}) permutation matrix, got shape {P.shape}")
    if np.iscomplexobj(P) or not np.all((P == 0) | (P == 1)):
        raise validation.InputValueError(f"pairing must contain only 0 and 1 (or booleans), got {P.tolist()}")
    if not (np.all(P.sum(axis=0) == 1) and np.all(P.sum(axis=1) == 1)):
        raise validation.InputValueError(
            "pairing must be a permutation matrix: exactly one 1 in every row (output) and column (input), "
            f"got row sums {P.sum(axis=1).tolist()} and column sums {P.sum(axis=0).tolist()}"
        )
    return P.astype(float)


def _rga_number_from_rga(L, P):
    return np.sum(np.abs(L - P), axis=(-2, -1))


def rga_number(G, pairing=None, *, layout=None):
    """RGA number ``sum_ij |Lambda_ij - P_ij|`` for a pairing ``P``.

    Parameters
    ----------
    G : (p, p) or (n, p, p) array_like, real or complex
        Square gain matrix, or a stack (e.g. a frequency response).
    pairing : (p, p) array_like of 0/1 (or bool), optional
        Permutation matrix, ``pairing[i, j] = 1`` if output ``i`` is paired
        with input ``j``. Default: the identity (the diagonal pairing).
    layout : {None, "frequency_first", "control"}, optional
        Layout of a 3-D ``G`` (see :func:`rga`).

    Returns
    -------
    float or (n,) ndarray, dimensionless
        0 for a plant without interaction under this pairing; small values
        favour the pairing (Skogestad & Postlethwaite [3]_, section 3.4).

    Raises
    ------
    ValueError
        If ``G`` is not square, or is singular or invalid (see :func:`rga`),
        or ``pairing`` is not a ``(p, p)`` permutation matrix.
    """
    stack, was_2d = _gain_stack("G", G, layout)
    if stack.shape[1] != stack.shape[2]:
        raise validation.InputValueError(f"rga_number needs a square G (a pairing of p outputs with p inputs), got {stack.shape[1:]}")
    P = _pairing_matrix(pairing, stack.shape[1])
    out = _rga_number_from_rga(_rga_stack(stack), P)
    return float(out[0]) if was_2d else out


def niederlinski_index(G) -> float:
    """Niederlinski index ``N = det(G) / prod(diag(G))`` of a steady-state gain.

    Parameters
    ----------
    G : (p, p) array_like, real
        Square steady-state gain matrix, with the paired gains on the
        diagonal (reorder the inputs as ``G @ P.T`` for a pairing ``P``).

    Returns
    -------
    float, dimensionless
        1 for a diagonal plant. For a stable plant under decentralised
        control with integral action in every loop (and otherwise stable
        controllers), ``N < 0`` is sufficient for the closed loop to be
        unstable under this pairing, whatever the tuning ([4]_; Grosdidier,
        Morari & Holt 1985). For ``p = 2``, ``N = 1 / lambda_11``.

    Raises
    ------
    ValueError
        If ``G`` is not a 2-D square matrix, is complex with a nonzero
        imaginary part, contains NaN/inf, or has a zero diagonal element
        (the index is then undefined).
    """
    arr = _numeric_array("G", G)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise validation.InputValueError(
            f"the Niederlinski index needs a square (p, p) gain matrix, got shape {arr.shape}")
    if np.iscomplexobj(arr):
        if np.any(np.imag(arr) != 0):
            raise validation.InputValueError(
                "the Niederlinski index is defined for a real steady-state gain; G is complex")
        arr = np.real(arr)
    arr = arr.astype(float)
    d = np.diag(arr)
    if np.any(d == 0):
        zeros = np.flatnonzero(d == 0).tolist()
        raise validation.InputValueError(
            f"G has zero diagonal element(s) at {zeros}: the Niederlinski index is undefined")
    sign, logdet = np.linalg.slogdet(arr)
    return float(sign * np.exp(logdet - np.sum(np.log(np.abs(d)))) * np.prod(np.sign(d)))


def condition_number(G, *, layout=None):
    """Condition number ``sigma_max / sigma_min`` of a gain matrix.

    Parameters
    ----------
    G : (p, m) or (n, p, m) array_like, real or complex, or FrequencyResponseData
    layout : {None, "frequency_first", "control"}, optional
        Layout of a 3-D ``G`` (see :func:`rga`).

    Returns
    -------
    float or (n,) ndarray, dimensionless, >= 1
        ``sigma_1 / sigma_k`` with ``k = min(p, m)``; ``inf`` where ``G`` is
        numerically rank deficient (``sigma_k <= max(p, m) eps sigma_1``, the
        tolerance of ``numpy.linalg.matrix_rank``).

    Raises
    ------
    ValueError
        If ``G`` is not 2-D or 3-D, is empty or contains NaN/inf.
    """
    stack, was_2d = _gain_stack("G", G, layout)
    c = _cond_from_sigma(_sigma(stack), stack.shape[1:])
    return float(c[0]) if was_2d else c


class MinConditionNumber(NamedTuple):
    """Minimised condition number and the scalings that achieve it.

    Attributes
    ----------
    gamma : float or (n,) ndarray, dimensionless
        ``min cond(D_out G D_in)`` over positive diagonal scalings.
    d_out : (p,) or (n, p) ndarray
        Diagonal of the output scaling ``D_out`` (left factor).
    d_in : (m,) or (n, m) ndarray
        Diagonal of the input scaling ``D_in`` (right factor).
        Both are normalised to a geometric mean of 1 (the condition number
        does not change when either is multiplied by a constant).
    """

    gamma: object
    d_out: np.ndarray
    d_in: np.ndarray


def _log_cond_and_grad(x, A, p):
    """log cond(diag(e^a) A diag(e^b)) and its gradient in x = (a, b).

    d log sigma_i / d a_r = |u_ri|^2 and d log sigma_i / d b_c = |v_ci|^2 for a
    simple singular value sigma_i with singular vectors u_i, v_i.
    """
    a, b = x[:p], x[p:]
    M = np.exp(a)[:, None] * A * np.exp(b)[None, :]
    U, s, Vh = np.linalg.svd(M, full_matrices=False)
    if not s[-1] > 0:
        return np.inf, np.zeros_like(x)
    f = np.log(s[0]) - np.log(s[-1])
    ga = np.abs(U[:, 0]) ** 2 - np.abs(U[:, -1]) ** 2
    gb = np.abs(Vh[0]) ** 2 - np.abs(Vh[-1]) ** 2
    return f, np.concatenate([ga, gb])


def _balance(A, x0=None, n_iter=30):
    """Log-scalings equalising the row and column 2-norms of diag(e^a) A diag(e^b) (a starting point)."""
    p, m = A.shape
    x = np.zeros(p + m) if x0 is None else x0.copy()
    absA = np.abs(A)
    for _ in range(n_iter):
        M = np.exp(x[:p])[:, None] * absA * np.exp(x[p:])[None, :]
        r = np.linalg.norm(M, axis=1)
        if np.any(r == 0):
            break
        x[:p] -= np.log(r)
        M = np.exp(x[:p])[:, None] * absA * np.exp(x[p:])[None, :]
        c = np.linalg.norm(M, axis=0)
        if np.any(c == 0):
            break
        x[p:] -= np.log(c)
    return x


def _min_cond_one(A, x_warm=None):
    p, m = A.shape
    if not np.isfinite(_cond_from_sigma(_sigma(A), A.shape)):
        return np.inf, np.ones(p), np.ones(m), None
    # Convex problem (square case): one local run suffices; start from the better point.
    best_x = _balance(A)
    best_f, _ = _log_cond_and_grad(best_x, A, p)
    if x_warm is not None:
        f_warm, _ = _log_cond_and_grad(x_warm, A, p)
        if f_warm < best_f:
            best_f, best_x = f_warm, x_warm
    res = scipy.optimize.minimize(
        _log_cond_and_grad, best_x, args=(A, p), jac=True, method="BFGS", options={"gtol": 1e-8, "maxiter": 500}
    )
    # BFGS may stop on "precision loss" at the (non-smooth) optimum; keep the best point seen.
    if res.fun < best_f:
        best_f, best_x = res.fun, res.x
    a, b = best_x[:p] - best_x[:p].mean(), best_x[p:] - best_x[p:].mean()
    return float(np.exp(best_f)), np.exp(a), np.exp(b), best_x


def min_condition_number(G, *, layout=None) -> MinConditionNumber:
    """Condition number minimised over diagonal scalings, ``min cond(D_out G D_in)``.

    Parameters
    ----------
    G : (p, m) or (n, p, m) array_like, real or complex, or FrequencyResponseData
    layout : {None, "frequency_first", "control"}, optional
        Layout of a 3-D ``G`` (see :func:`rga`).

    Returns
    -------
    MinConditionNumber
        ``(gamma, d_out, d_in)``, unpackable; ``gamma`` is a float (or an
        ``(n,)`` array for a stack), ``d_out`` the ``(p,)`` (``(n, p)``)
        output scalings, ``d_in`` the ``(m,)`` (``(n, m)``) input scalings,
        positive, geometric mean 1, such that
        ``condition_number(d_out[:, None] * G * d_in) == gamma``.
        ``gamma = inf`` (scalings 1) where ``G`` is rank deficient: no
        nonsingular scaling changes the rank.

    Raises
    ------
    ValueError
        If ``G`` is not 2-D or 3-D, is empty or contains NaN/inf.

    Notes
    -----
    The optimisation is over the log-scalings ``a = log d_out``,
    ``b = log d_in`` of ``f(a, b) = log sigma_1 - log sigma_k`` of
    ``diag(e^a) G diag(e^b)``, by BFGS with the analytic gradient, started
    from the row/column-norm balancing of ``|G|`` or, along a stack, from the
    previous element's optimum if that is better. For square nonsingular ``G``,
    ``f`` is convex in ``(a, b)``: ``log sigma_1(e^A G e^B)`` is convex
    (Sezginer & Overton), and so is ``-log sigma_k = log sigma_1`` of the
    inverse; the problem is the squared ``mu``-upper-bound problem of
    Braatz & Morari [5]_, so the local minimum found is the global one (to
    the optimiser's accuracy, about 1e-8 relative; the optimum is usually
    non-smooth, where singular values coincide). For non-square ``G`` the
    result is a local minimum. For ``2 x 2`` matrices the minimum is known
    in closed form, ``gamma* = ||Lambda||_1 + sqrt(||Lambda||_1^2 - 1)``
    with the induced 1-norm (largest column sum of ``|Lambda|``) [3]_
    (eq. A.79); the tests check this.
    """
    stack, was_2d = _gain_stack("G", G, layout)
    n, p, m = stack.shape
    gamma = np.empty(n)
    d_out = np.empty((n, p))
    d_in = np.empty((n, m))
    x_warm = None
    for k in range(n):
        gamma[k], d_out[k], d_in[k], x = _min_cond_one(stack[k], x_warm)
        x_warm = x if x is not None else x_warm
    if was_2d:
        return MinConditionNumber(float(gamma[0]), d_out[0], d_in[0])
    return MinConditionNumber(gamma, d_out, d_in)
