r"""MIMO identification of the head: a 4x4 discrete model with the cross-couplings.

The paper identifies each chamber alone, as ``K / (T s + 1)``, and fights the
coupling with its experimental protocol (neighbours pre-inflated). Here all
four valves are excited at once around an operating point and one coupled
model is fitted to the data, so that the couplings *are* the result.

Model structure (and why)
-------------------------
A **MIMO ARX model with full matrix polynomials**, in deviation variables
``du = u - u_op`` (V) and ``dy = y - y_op`` (kPa), sample time ``dt``::

    dy(k) + A_1 dy(k-1) + ... + A_na dy(k-na)
          = B_1 du(k-nk) + ... + B_nb du(k-nk-nb+1) + e(k)

with ``A_l`` (4, 4) and ``B_l`` (4, 4). Row ``i`` is a MISO regression of
chamber ``i`` on the past of *all* pressures and *all* commands, so it is one
linear least-squares problem per output (all four share the regressor
matrix). Default orders ``na = nb = 2``, ``nk = 1`` (8 states).

* Why full ``A_l`` and not one MISO model per output with only its own past
  (``structure="diagonal"``): physically, the neighbour's pressure moves
  because the shared wall moves with the *pressure difference*; a regression
  on the neighbour's past pressure captures that with two coefficients per
  lag, while a diagonal ``A`` must build the coupling from the commands
  through the wrong poles. On the default head (same data, same refinement)
  the diagonal structure reaches 85-95 % validation fit and misses coupling
  peaks by up to 24 %, the full one 93-97 % and 2 % (``docs/identification.md``).
* Why order 2: per chamber the dominant dynamics are the valve lag (72 ms)
  and the pressure mode (0.1-0.34 s); the wall modes (8-16 ms) are about one
  sample and the membrane creep (1.5 s) is small. Order 3 buys < 1 point of
  fit. What order 2 misses is most of the creep: the static gain comes out
  about 5 % below the true 10 kPa/V.
* Why ARX first: linear least squares, no start value, no local minima, fast.
  **Its bias.** The equation error ``e(k) = A(q) v(k)`` of white sensor noise
  ``v`` is coloured and correlated with the regressors ``dy(k-l)``, so the
  least-squares ARX estimate is biased. The signal-to-noise ratio is high
  (swings of several kPa against 0.014 kPa noise), but at ``dt = 10 ms`` the
  information that separates the poles is in the *sample-to-sample change*
  of the pressure, which is far smaller than the swing. On the default head
  the bias costs plain ARX(2,2) 15-27 points of free-run fit (93-97 % on the
  noise-free plant, 70-80 % with the default noise). So the bias is removed,
  not argued away: the ARX estimate is the start of an **output-error
  refinement** (:func:`refine_output_error`), which minimises the free-run
  simulation error ``y - A(q)^-1 B(q) u`` over the same polynomials
  (Levenberg-Marquardt, analytic Jacobian by sensitivity filtering). The
  output-error estimate is consistent for white measurement noise, and it
  recovers the noise-free quality.

The model is returned as :class:`ArxModel` (coefficients, one-step
``predict``, free-run ``simulate``) and converted to a discrete state-space
:class:`~mimo_cmp.plants.linear.LinearModel` by :meth:`ArxModel.to_linear_model`
(block observer canonical form, observable by construction; python-control's
``minreal`` needs slycot, which is not a dependency).

Validation
----------
:func:`nrmse_fit` per channel, on the **free-run simulation** (not the
one-step prediction, which any model with the measured past gets right at
10 ms) of a **fresh** data set: another seed and another excitation kind,
never used for fitting. :func:`coupling_peaks` compares the off-diagonal
step responses of the model with those of the noise-free nonlinear plant.

Excitation
----------
:func:`excitation`: a random-phase multisine on zippered frequency grids
(each valve its own frequencies in 0.05-5 Hz, so the four inputs are
orthogonal over the record), or a seeded random multi-level signal
("multi-level PRBS": levels held for a whole number of clock periods,
independent per valve). :func:`identify_mimo` estimates on a multisine of
``+-0.5 V`` peak around 1 psi (0.69 V: the largest symmetric amplitude is
0.69 V) and validates on a PRBS. Why this way round: the shared walls
saturate (``tanh`` of the pressure difference over 4.5 kPa), so the best
linear approximation of the head depends on the amplitude *distribution*. A
PRBS of the same peak spends most of its time at large levels (RMS 0.35 V
against 0.17 V) and identifies couplings 5-23 % too small; the multisine's
model matches the coupling peaks of small steps within a few percent, keeps
swings of +-5 kPa (several hundred times the sensor noise), concentrates the
power where the chamber and wall dynamics are, and never reaches the
fill/vent limits.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mimo_cmp.plants.params import N_ZONES, VALVE_RATED_RANGE_V, Plant

__all__ = [
    "ArxModel",
    "CouplingPeak",
    "MimoIdentReport",
    "coupling_peaks",
    "dac_operating_point",
    "excitation",
    "fit_arx",
    "flow_limit_fraction",
    "identify_mimo",
    "nrmse_fit",
    "refine_output_error",
    "run_excitation",
    "step_comparison",
]

#: Default operating point of the identification: every chamber at 1 psi.
OP_PSI = 1.0
#: Default excitation amplitude, V (see the module docstring).
AMPLITUDE_V = 0.5
#: Default step of the coupling-peak check, V.
COUPLING_STEP_V = 0.3
_STRUCTURES = ("full", "diagonal")
_KINDS = ("prbs", "multisine")


# --- signals ---------------------------------------------------------------------------------------------

def excitation(kind="prbs", n_samples=6000, dt=0.01, amplitude=AMPLITUDE_V, seed=0, u_op=None, *,
               n_inputs=N_ZONES, clock=0.1, levels=5, f_min=0.05, f_max=5.0, u_range=None):
    """Excitation of all valves at once around an operating command.

    Parameters
    ----------
    kind : {"prbs", "multisine"}
        ``"prbs"``: a random multi-level signal, independent per valve: at
        every clock tick the valve switches, with probability 1/2, to another
        of ``levels`` equally spaced levels in ``[-amplitude, amplitude]``
        (for ``levels=2`` a random binary signal). ``"multisine"``: a sum of
        sines with random phases, frequencies ``k / (n_samples dt)`` in
        ``[f_min, f_max]``, valve ``j`` taking every ``n_inputs``-th
        frequency starting at the ``j``-th (zippered: the inputs are
        orthogonal over the record), scaled to peak ``amplitude``.
    n_samples : int
        Length of the signal (samples).
    dt : float, s
        Sample time.
    amplitude : float, V
        Largest deviation from ``u_op``.
    seed : int
        Seed of the levels/switches (PRBS) or of the phases (multisine).
    u_op : (n_inputs,) array_like, V, optional
        Operating command added to the signal (default 0: a deviation signal).
    n_inputs : int
        Number of valves.
    clock : float, s
        Clock period of the PRBS (a whole number of samples).
    levels : int
        Number of PRBS levels (>= 2).
    f_min, f_max : float, Hz
        Frequency band of the multisine (``f_max`` below Nyquist).
    u_range : (float, float), V, optional
        Range the signal must stay in (checked, not clipped). Default: the
        valves' rated 0..10 V when ``u_op`` is given, no check for a
        deviation signal (``u_op`` omitted).

    Returns
    -------
    (n_samples, n_inputs) ndarray, V
        ``u_op`` plus the excitation.

    Raises
    ------
    ValueError
        Unknown kind, bad sizes, or a signal that leaves ``u_range``.
    """
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {_KINDS}, got {kind!r}")
    n_samples = _positive_int("n_samples", n_samples)
    n_inputs = _positive_int("n_inputs", n_inputs)
    dt = _positive_float("dt", dt)
    amplitude = _positive_float("amplitude", amplitude)
    op_given = u_op is not None
    u_op = np.zeros(n_inputs) if u_op is None else np.asarray(u_op, dtype=float).reshape(-1)
    if u_op.shape != (n_inputs,) or not np.all(np.isfinite(u_op)):
        raise ValueError(f"u_op must be {n_inputs} finite values in V, got {u_op.tolist()}")
    rng = np.random.default_rng(seed)
    if kind == "prbs":
        hold = int(round(_positive_float("clock", clock) / dt))
        if hold < 1:
            raise ValueError(f"clock {clock} s is shorter than the sample time {dt} s")
        if not isinstance(levels, (int, np.integer)) or levels < 2:
            raise ValueError(f"levels must be an integer >= 2, got {levels!r}")
        grid = np.linspace(-amplitude, amplitude, int(levels))
        n_ticks = -(-n_samples // hold)
        idx = np.empty((n_ticks, n_inputs), dtype=int)
        idx[0] = rng.integers(0, levels, n_inputs)
        switch = rng.random((n_ticks, n_inputs)) < 0.5
        # another level than the current one, uniformly
        jump = rng.integers(1, levels, (n_ticks, n_inputs))
        for k in range(1, n_ticks):
            idx[k] = np.where(switch[k], (idx[k - 1] + jump[k]) % levels, idx[k - 1])
        du = np.repeat(grid[idx], hold, axis=0)[:n_samples]
    else:
        T = n_samples * dt
        if not 0 < f_min < f_max < 0.5 / dt:
            raise ValueError(f"need 0 < f_min < f_max < Nyquist {0.5 / dt} Hz, got [{f_min}, {f_max}]")
        k_all = np.arange(max(1, int(np.ceil(f_min * T))), int(np.floor(f_max * T)) + 1)
        if k_all.size < n_inputs:
            raise ValueError(f"the record ({T} s) holds fewer than {n_inputs} frequencies in [{f_min}, {f_max}] Hz")
        t = np.arange(n_samples) * dt
        du = np.empty((n_samples, n_inputs))
        for j in range(n_inputs):
            kj = k_all[j::n_inputs]
            phase = rng.uniform(0.0, 2.0 * np.pi, kj.size)
            s = np.cos(2.0 * np.pi * np.outer(t, kj / T) + phase).sum(axis=1)
            du[:, j] = amplitude * s / np.max(np.abs(s))
    u = u_op + du
    if u_range is None and op_given:
        u_range = VALVE_RATED_RANGE_V
    lo, hi = u_range if u_range is not None else (-np.inf, np.inf)
    if np.any(u < lo) or np.any(u > hi):
        raise ValueError(f"the excitation leaves the valve range [{lo}, {hi}] V "
                         f"(u_op {u_op.tolist()} V +- {amplitude} V): lower the amplitude or move u_op")
    return u


def nrmse_fit(y_true, y_model):
    """Normalised fit per channel, percent: ``100 (1 - ||y - yhat|| / ||y - mean(y)||)``.

    100 is a perfect model, 0 is no better than the mean, negative is worse.

    Parameters
    ----------
    y_true, y_model : (n,) or (n, p) array_like
        Measured and modelled outputs (time-major).

    Returns
    -------
    float or (p,) ndarray, %
    """
    y = np.asarray(y_true, dtype=float)
    yh = np.asarray(y_model, dtype=float)
    if y.shape != yh.shape:
        raise ValueError(f"y_true and y_model must have the same shape, got {y.shape} and {yh.shape}")
    if y.ndim not in (1, 2) or y.shape[0] < 2:
        raise ValueError(f"expected (n,) or (n, p) arrays with n >= 2, got shape {y.shape}")
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(yh))):
        raise ValueError("y_true or y_model contains NaN or inf")
    den = np.linalg.norm(y - y.mean(axis=0), axis=0)
    if np.any(den == 0):
        raise ValueError("y_true is constant on a channel: the fit is undefined")
    out = 100.0 * (1.0 - np.linalg.norm(y - yh, axis=0) / den)
    return float(out) if y.ndim == 1 else out


# --- the model ---------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ArxModel:
    """A MIMO ARX model ``A(q) dy = B(q) du + e`` (see the module docstring).

    ``A(q) = I + A_1 q^-1 + ... + A_na q^-na`` and
    ``B(q) = B_1 q^-nk + ... + B_nb q^-(nk + nb - 1)``; ``dy = y - y_op``,
    ``du = u - u_op``. Every method takes and returns signals in the frame of
    the data given to :func:`fit_arx` (``u`` in V, ``y`` in kPa for the head):
    ``u_op`` and ``y_op`` are subtracted on the way in and ``y_op`` added on
    the way out (both default to 0: the data were deviations already).

    Attributes
    ----------
    A : (na, p, p) ndarray
        Output polynomial coefficients ``A_1 .. A_na``.
    B : (nb, p, m) ndarray
        Input polynomial coefficients ``B_1 .. B_nb`` (kPa/V for the head).
    nk : int
        Input delay, samples.
    dt : float, s
        Sample time.
    u_op : (m,) ndarray
    y_op : (p,) ndarray
    structure : {"full", "diagonal"}
        ``"diagonal"``: every ``A_l`` is diagonal (each output regressed on its own past only).
    method : str
        ``"arx"`` (least squares) or ``"arx+oe"`` (output-error refinement).
    info : dict
        Fit diagnostics (residual standard deviation per output, ridge,
        condition number of the regression, optimiser status).
    """

    A: np.ndarray
    B: np.ndarray
    nk: int = 1
    dt: float = 0.01
    u_op: np.ndarray = None
    y_op: np.ndarray = None
    structure: str = "full"
    method: str = "arx"
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        A = np.array(self.A, dtype=float)
        B = np.array(self.B, dtype=float)
        if A.ndim != 3 or A.shape[1] != A.shape[2] or A.shape[0] < 1:
            raise ValueError(f"A must have shape (na, p, p) with na >= 1, got {A.shape}")
        if B.ndim != 3 or B.shape[1] != A.shape[1] or B.shape[0] < 1:
            raise ValueError(f"B must have shape (nb, p, m) with p = {A.shape[1]}, got {B.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            raise ValueError("ARX coefficients contain NaN or inf")
        if self.structure not in _STRUCTURES:
            raise ValueError(f"structure must be one of {_STRUCTURES}, got {self.structure!r}")
        nk = self.nk
        if not isinstance(nk, (int, np.integer)) or isinstance(nk, bool) or nk < 0:
            raise ValueError(f"nk must be an integer >= 0, got {nk!r}")
        dt = _positive_float("dt", self.dt)
        p, m = B.shape[1], B.shape[2]
        u_op = np.zeros(m) if self.u_op is None else np.array(self.u_op, dtype=float).reshape(-1)
        y_op = np.zeros(p) if self.y_op is None else np.array(self.y_op, dtype=float).reshape(-1)
        if u_op.shape != (m,) or y_op.shape != (p,):
            raise ValueError(f"u_op must have shape ({m},) and y_op ({p},), got {u_op.shape} and {y_op.shape}")
        for name, v in (("A", A), ("B", B), ("u_op", u_op), ("y_op", y_op)):
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        object.__setattr__(self, "nk", int(nk))
        object.__setattr__(self, "dt", dt)

    # --- sizes --------------------------------------------------------------------------------------------
    @property
    def na(self) -> int:
        """Order of ``A(q)``."""
        return self.A.shape[0]

    @property
    def nb(self) -> int:
        """Number of ``B(q)`` coefficients."""
        return self.B.shape[0]

    @property
    def n_outputs(self) -> int:
        return self.A.shape[1]

    @property
    def n_inputs(self) -> int:
        return self.B.shape[2]

    @property
    def n_lags(self) -> int:
        """``max(na, nk + nb - 1)``: the memory of the model, samples."""
        return max(self.na, self.nk + self.nb - 1)

    def __repr__(self):
        return (f"ArxModel({self.n_outputs}x{self.n_inputs}, na={self.na}, nb={self.nb}, nk={self.nk}, "
                f"dt={self.dt} s, {self.structure}, {self.method})")

    def _b_bar(self):
        """``Bbar_l`` for lags ``l = 0 .. n_lags``: coefficient of ``du(k - l)``."""
        out = np.zeros((self.n_lags + 1, self.n_outputs, self.n_inputs))
        out[self.nk:self.nk + self.nb] = self.B
        return out

    def _a_bar(self):
        """``A_l`` for lags ``l = 1 .. n_lags`` (zeros beyond ``na``), shape ``(n_lags, p, p)``."""
        out = np.zeros((self.n_lags, self.n_outputs, self.n_outputs))
        out[:self.na] = self.A
        return out

    # --- conversions ---------------------------------------------------------------------------------------
    def to_linear_model(self, *, input_names=None, output_names=None):
        """The model as a discrete state-space :class:`~mimo_cmp.plants.linear.LinearModel`.

        Block observer canonical form with ``N = n_lags`` blocks of ``p``
        states (``x_1 = dy - D du``)::

            x_l(k+1) = -A_l x_1(k) + x_(l+1)(k) + (Bbar_l - A_l D) du(k),   l = 1..N
            dy(k)    = x_1(k) + D du(k),    D = Bbar_0 (0 unless nk = 0)

        It is observable by construction and reproduces :meth:`simulate`
        exactly (same zero initial conditions).

        Returns
        -------
        LinearModel
            ``dt = self.dt``, ``p N`` states, ``u_op`` and ``y_op`` of the
            model (``x_op = 0``).
        """
        from mimo_cmp.plants.linear import LinearModel

        p, m, N = self.n_outputs, self.n_inputs, self.n_lags
        Ab, Bb = self._a_bar(), self._b_bar()
        D = Bb[0]
        n = p * N
        F = np.zeros((n, n))
        G = np.zeros((n, m))
        for l in range(N):
            F[l * p:(l + 1) * p, :p] = -Ab[l]
            if l + 1 < N:
                F[l * p:(l + 1) * p, (l + 1) * p:(l + 2) * p] = np.eye(p)
            G[l * p:(l + 1) * p] = Bb[l + 1] - Ab[l] @ D
        H = np.zeros((p, n))
        H[:, :p] = np.eye(p)
        kw = {}
        if input_names is not None:
            kw["input_names"] = input_names
        if output_names is not None:
            kw["output_names"] = output_names
        return LinearModel(A=F, B=G, C=H, D=D, dt=self.dt, u_op=self.u_op, y_op=self.y_op,
                           state_names=[f"x{l + 1}_{i + 1}" for l in range(N) for i in range(p)], **kw)

    def poles(self) -> np.ndarray:
        """Poles (z plane) of the model, shape ``(p n_lags,)``."""
        return np.linalg.eigvals(_companion(self._a_bar()))

    def is_stable(self) -> bool:
        """All poles strictly inside the unit circle."""
        return bool(np.max(np.abs(self.poles())) < 1.0)

    def dcgain(self) -> np.ndarray:
        """Steady-state gain ``A(1)^-1 B(1)``, ``(p, m)`` (kPa/V for the head)."""
        A1 = np.eye(self.n_outputs) + self.A.sum(axis=0)
        return np.linalg.solve(A1, self.B.sum(axis=0))

    # --- evaluations -------------------------------------------------------------------------------------------
    def _deviations(self, u, y=None):
        u = _as_2d("u", u, self.n_inputs) - self.u_op
        if y is None:
            return u, None
        y = _as_2d("y", y, self.n_outputs) - self.y_op
        if y.shape[0] != u.shape[0]:
            raise ValueError(f"u and y must have the same number of samples, got {u.shape[0]} and {y.shape[0]}")
        return u, y

    def predict(self, u, y):
        """One-step-ahead prediction ``yhat(k) = y_op + B(q) du(k) - (A(q) - I) dy(k)``.

        Signals before the first sample are taken at the operating point.

        Parameters
        ----------
        u : (n, m) array_like
        y : (n, p) array_like
            Measured signals (same frame as the fitting data).

        Returns
        -------
        (n, p) ndarray
        """
        du, dy = self._deviations(u, y)
        n = du.shape[0]
        out = np.zeros((n, self.n_outputs))
        for l in range(1, self.na + 1):
            out[l:] -= dy[:n - l] @ self.A[l - 1].T
        Bb = self._b_bar()
        for l in range(self.n_lags + 1):
            if np.any(Bb[l]):
                out[l:] += du[:n - l] @ Bb[l].T
        return out + self.y_op

    def simulate(self, u):
        """Free-run simulation from rest at the operating point (the model's own past outputs).

        Parameters
        ----------
        u : (n, m) array_like

        Returns
        -------
        (n, p) ndarray
        """
        du, _ = self._deviations(u)
        return _simulate_arx(self._a_bar(), self._b_bar(), du) + self.y_op


def _companion(Ab):
    N, p, _ = Ab.shape
    F = np.zeros((N * p, N * p))
    for l in range(N):
        F[l * p:(l + 1) * p, :p] = -Ab[l]
        if l + 1 < N:
            F[l * p:(l + 1) * p, (l + 1) * p:(l + 2) * p] = np.eye(p)
    return F


def _inverse_a_impulse(Ab, n):
    """Impulse response ``h(k)`` of ``A(q)^-1`` (p x p), ``k = 0 .. n-1``: ``h(0) = I``, ``h(k) = -sum A_l h(k-l)``."""
    N, p = Ab.shape[0], Ab.shape[1]
    h = np.zeros((n + N, p, p))
    h[N] = np.eye(p)
    quiet = 0
    for k in range(1, n):
        acc = np.zeros((p, p))
        for l in range(N):
            acc -= Ab[l] @ h[N + k - 1 - l]
        h[N + k] = acc
        # a stable response that has decayed below 1e-15 of h(0) stays there: the rest is zeros
        quiet = quiet + 1 if np.max(np.abs(acc)) < 1e-15 else 0
        if quiet >= N:
            break
    return h[N:]


def _simulate_arx(Ab, Bb, du):
    """Free run in deviations; ``Ab`` (N, p, p) for lags 1..N, ``Bb`` (N+1, p, m) for lags 0..N."""
    N, p = Ab.shape[0], Ab.shape[1]
    n = du.shape[0]
    # input part for every sample at once, then the autoregressive recursion
    forced = np.zeros((n, p))
    for l in range(N + 1):
        if np.any(Bb[l]):
            forced[l:] += du[:n - l] @ Bb[l].T
    y = np.zeros((n + N, p))  # N leading zeros: rest before the record
    AT = [-Ab[l].T for l in range(N)]
    for k in range(n):
        acc = forced[k].copy()
        for l in range(N):
            acc += y[N + k - 1 - l] @ AT[l]
        y[N + k] = acc
    return y[N:]


# --- fitting --------------------------------------------------------------------------------------------------

def _positive_int(name, v):
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return int(v)


def _positive_float(name, v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not np.isfinite(f) or f <= 0:
        raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    return f


def _as_2d(name, a, width=None):
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array") from None
    if arr.ndim == 1 and width in (None, 1):
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"{name} must be time-major (n_samples, n_signals), got shape {arr.shape}")
    if width is not None and arr.shape[1] != width:
        raise ValueError(f"{name} must have {width} columns, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: refusing to fit or evaluate")
    return arr


def _regressors(du, dy, na, nb, nk):
    """Rows ``k = k0 .. n-1`` of ``[-dy(k-1) .. -dy(k-na), du(k-nk) .. du(k-nk-nb+1)]``."""
    n = dy.shape[0]
    k0 = max(na, nk + nb - 1)
    cols = [-dy[k0 - l:n - l] for l in range(1, na + 1)]
    cols += [du[k0 - nk - l:n - nk - l] for l in range(nb)]
    return np.hstack(cols), dy[k0:], k0


def _theta_to_ab(theta, p, m, na, nb):
    """``theta`` (d, p) (column i = row i of the model) -> A (na, p, p), B (nb, p, m)."""
    A = np.stack([theta[l * p:(l + 1) * p].T for l in range(na)])
    off = na * p
    B = np.stack([theta[off + l * m:off + (l + 1) * m].T for l in range(nb)])
    return A, B


def _ab_to_theta(A, B):
    return np.vstack([a.T for a in A] + [b.T for b in B])


def _free_mask(p, m, na, nb, structure):
    """(d, p) boolean: which regression coefficients are free."""
    mask = np.ones((na * p + nb * m, p), dtype=bool)
    if structure == "diagonal":
        for l in range(na):
            mask[l * p:(l + 1) * p] = np.eye(p, dtype=bool)
    return mask


def fit_arx(u, y, dt, na=2, nb=2, nk=1, *, u_op=None, y_op=None, structure="full", ridge=0.0):
    """Least-squares MIMO ARX fit (see the module docstring for the model).

    Parameters
    ----------
    u : (n, m) array_like
        Inputs (V for the head), time-major.
    y : (n, p) array_like
        Outputs (kPa for the head), time-major, same ``n``.
    dt : float, s
        Sample time.
    na, nb : int
        Orders of ``A(q)`` (>= 1) and number of ``B(q)`` coefficients (>= 1).
    nk : int
        Input delay, samples (>= 0; 1 for a sampled plant without feedthrough).
    u_op, y_op : array_like, optional
        Operating point subtracted from ``u`` and ``y`` (default 0: the data
        are deviations already); stored in the model.
    structure : {"full", "diagonal"}
        Full matrix ``A_l`` (each output regressed on the past of all
        outputs) or diagonal (own past only).
    ridge : float
        Tikhonov regularisation ``lambda >= 0`` on the coefficients, relative
        to the mean diagonal of ``Phi^T Phi`` (0: plain least squares).

    Returns
    -------
    ArxModel
        ``method="arx"``; ``info`` holds the residual standard deviation per
        output, the regression's condition number, ``ridge`` and ``n_rows``.

    Raises
    ------
    ValueError
        NaN/inf, wrong shapes, bad orders, fewer regression rows than twice
        the coefficients per output, an input that does not move, or a
        rank-deficient regression (not persistently exciting).
    """
    for name, v, lo in (("na", na, 1), ("nb", nb, 1), ("nk", nk, 0)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    if structure not in _STRUCTURES:
        raise ValueError(f"structure must be one of {_STRUCTURES}, got {structure!r}")
    dt = _positive_float("dt", dt)
    ridge = float(ridge)
    if not np.isfinite(ridge) or ridge < 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    u = _as_2d("u", u)
    y = _as_2d("y", y)
    if u.shape[0] != y.shape[0]:
        raise ValueError(f"u and y must have the same number of samples, got {u.shape[0]} and {y.shape[0]}")
    n, m = u.shape
    p = y.shape[1]
    u_op = np.zeros(m) if u_op is None else np.asarray(u_op, dtype=float).reshape(-1)
    y_op = np.zeros(p) if y_op is None else np.asarray(y_op, dtype=float).reshape(-1)
    if u_op.shape != (m,) or y_op.shape != (p,):
        raise ValueError(f"u_op must have shape ({m},) and y_op ({p},), got {u_op.shape} and {y_op.shape}")
    du, dy = u - u_op, y - y_op
    d = na * p + nb * m
    k0 = max(na, nk + nb - 1)
    n_rows = n - k0
    if n_rows < 2 * d:
        raise ValueError(f"too few samples for the orders: {n} samples give {max(n_rows, 0)} regression rows, "
                         f"need at least {2 * d} (twice the {d} coefficients per output)")
    spread = np.ptp(du, axis=0)
    scale = np.maximum(np.max(np.abs(du), axis=0), 1e-300)
    dead = np.nonzero(spread <= 1e-9 * np.maximum(scale, 1.0))[0]
    if dead.size:
        raise ValueError(f"input(s) {[int(j) + 1 for j in dead]} are constant: no excitation, nothing to identify")
    Phi, Y, _ = _regressors(du, dy, na, nb, nk)
    mask = _free_mask(p, m, na, nb, structure)
    theta = np.zeros((d, p))
    conds = [float("nan")] * p
    # outputs with the same free regressors share one least-squares solve (all of them when structure="full")
    groups = {}
    for i in range(p):
        groups.setdefault(tuple(np.nonzero(mask[:, i])[0]), []).append(i)
    for cols, outs in groups.items():
        cols = np.asarray(cols)
        P = Phi[:, cols]
        # column scaling keeps the conditioning honest (pressures and volts differ in size)
        s = np.linalg.norm(P, axis=0)
        s[s == 0] = 1.0
        Ps = P / s
        sv = np.linalg.svd(Ps, compute_uv=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
        if ridge > 0:
            lam = ridge * np.mean(sv**2)
            th = np.linalg.solve(Ps.T @ Ps + lam * np.eye(cols.size), Ps.T @ Y[:, outs])
        else:
            if sv[-1] <= sv[0] * 1e-10:
                raise ValueError(
                    f"the regression of output(s) {[o + 1 for o in outs]} is rank deficient (condition {cond:.3g}): "
                    "the data are not persistently exciting for these orders (excite more, lower the orders, or "
                    "set ridge > 0)")
            th = np.linalg.lstsq(Ps, Y[:, outs], rcond=None)[0]
        theta[np.ix_(cols, outs)] = th / s[:, None]
        for o in outs:
            conds[o] = cond
    resid = Y - Phi @ theta
    A, B = _theta_to_ab(theta, p, m, na, nb)
    info = {"residual_std": resid.std(axis=0).tolist(), "condition": conds, "ridge": ridge, "n_rows": int(n_rows)}
    return ArxModel(A=A, B=B, nk=int(nk), dt=dt, u_op=u_op, y_op=y_op, structure=structure, method="arx",
                    info=info)


def refine_output_error(model: ArxModel, u, y, *, max_nfev=50, skip=0):
    """Output-error refinement of an ARX model: minimise the free-run simulation error.

    Minimises ``sum_i sum_k ((y_i(k) - ysim_i(k)) / std(y_i))^2`` over the
    free coefficients of ``A(q)`` and ``B(q)`` (same structure as
    ``model``), where ``ysim`` is :meth:`ArxModel.simulate` from rest, by
    Levenberg-Marquardt on the normal equations (the Jacobian has ``n p``
    rows and a few dozen columns: one ``J^T J`` per iteration, where
    ``scipy.optimize.least_squares``'s trust-region solvers would factor the
    tall Jacobian itself, an SVD per iteration, several seconds on a loaded
    machine). The Jacobian is analytic: ``d ysim / d theta_iq`` obeys
    ``A(q) s = e_i R_q``, with ``R`` the simulated regressors, so it is the
    impulse response of ``A(q)^-1`` convolved with ``R`` (all coefficients
    at once, by FFT). Unstable iterates are rejected. The data must start at
    rest at the operating point (the simulation starts there).

    Parameters
    ----------
    model : ArxModel
        Start (usually :func:`fit_arx`).
    u, y : array_like
        Estimation data in the model's frame (as given to :func:`fit_arx`).
    max_nfev : int
        Budget of residual evaluations.
    skip : int
        Leading samples left out of the loss (transient of unknown initial conditions).

    Returns
    -------
    ArxModel
        ``method="arx+oe"`` if the refinement lowered the loss, else the
        start model with ``info["oe"]`` saying why it was kept.
    """
    from scipy.fft import next_fast_len

    du, dy = model._deviations(u, y)
    n = du.shape[0]
    skip = int(skip)
    if not 0 <= skip < n - 10:
        raise ValueError(f"skip must be in [0, n - 10), got {skip}")
    p, m, na, nb, nk = model.n_outputs, model.n_inputs, model.na, model.nb, model.nk
    N = model.n_lags
    mask = _free_mask(p, m, na, nb, model.structure)
    free = np.nonzero(mask.T.reshape(-1))[0]  # index into theta.T.ravel(): row i of the model, coefficient q
    d = na * p + nb * m
    scale = dy[skip:].std(axis=0)
    scale[scale == 0] = 1.0
    theta0 = _ab_to_theta(model.A, model.B).T.reshape(-1)  # (p*d,) row-major over outputs

    def unpack(x):
        th = theta0.copy()
        th[free] = x
        return _theta_to_ab(th.reshape(p, d).T, p, m, na, nb)

    def bars(A, B):
        Ab = np.zeros((N, p, p))
        Ab[:na] = A
        Bb = np.zeros((N + 1, p, m))
        Bb[nk:nk + nb] = B
        return Ab, Bb

    bad = np.full((n - skip) * p, 1e3)
    cache = {}

    def simulate(x):
        key = x.tobytes()
        if key not in cache:
            A, B = unpack(x)
            Ab, Bb = bars(A, B)
            if np.max(np.abs(np.linalg.eigvals(_companion(Ab)))) >= 1.0:
                cache.clear()
                cache[key] = None
            else:
                cache.clear()
                cache[key] = (Ab, _simulate_arx(Ab, Bb, du))
        return cache[key]

    def residual(x):
        s = simulate(x)
        if s is None:
            return bad
        return ((s[1] - dy)[skip:] / scale).reshape(-1)

    def jacobian(x):
        s = simulate(x)
        if s is None:
            return np.zeros((bad.size, x.size))
        Ab, ysim = s
        # regressors of the simulation: [-ysim(k-1)..-ysim(k-na), du(k-nk)..du(k-nk-nb+1)], (n, d), zero before 0
        ypad = np.vstack([np.zeros((N, p)), ysim])
        upad = np.vstack([np.zeros((N + nk + nb, m)), du])
        regs = [-ypad[N - l:N - l + n] for l in range(1, na + 1)]
        off = N + nk + nb
        regs += [upad[off - nk - l:off - nk - l + n] for l in range(nb)]
        R = np.hstack(regs)  # (n, d)
        # sensitivity of ysim(k) to theta[i, q] (row i of the model, regressor q):
        #   A(q) s_iq = e_i R_q   =>   s_iq = h(q) e_i R_q,  h = A(q)^-1 (p x p impulse response)
        # all p*p*d convolutions at once by FFT (exact for the first n samples: zero padding to 2n)
        h = _inverse_a_impulse(Ab, n)  # (n, p, p)
        nfft = next_fast_len(2 * n)
        Hf = np.fft.rfft(h, nfft, axis=0)  # (f, p, p)
        Rf = np.fft.rfft(R, nfft, axis=0)  # (f, d)
        S = np.fft.irfft(Hf[:, :, :, None] * Rf[:, None, None, :], nfft, axis=0)[:n]  # (n, p_out, p_row, d)
        J = S.reshape(n, p, p * d)[skip:, :, free] / scale[None, :, None]
        return J.reshape(-1, free.size)

    x0 = theta0[free]
    r0 = residual(x0)
    cost0 = 0.5 * float(r0 @ r0)
    t0 = time.perf_counter()
    x, cost, nfev, status = _levenberg_marquardt(residual, jacobian, x0, max_nfev=max_nfev)
    elapsed = time.perf_counter() - t0
    oe = {"cost_start": cost0, "cost_end": cost, "nfev": nfev, "status": status, "time_s": elapsed}
    A, B = unpack(x)
    cand = ArxModel(A=A, B=B, nk=nk, dt=model.dt, u_op=model.u_op, y_op=model.y_op, structure=model.structure,
                    method="arx+oe", info={**model.info, "oe": oe})
    if not (cost < cost0 and cand.is_stable()):
        oe["kept"] = "start model (the refinement did not lower the loss or was unstable)"
        return ArxModel(A=model.A, B=model.B, nk=nk, dt=model.dt, u_op=model.u_op, y_op=model.y_op,
                        structure=model.structure, method=model.method, info={**model.info, "oe": oe})
    return cand


def _levenberg_marquardt(residual, jacobian, x0, *, max_nfev=50, ftol=1e-9, xtol=1e-10):
    """Levenberg-Marquardt on the normal equations, Marquardt's diagonal scaling.

    The Jacobian is tall (``n p`` rows, a few dozen columns), so the
    ``d x d`` normal equations are solved instead of factoring it: this keeps
    one iteration at one ``J^T J`` product (trust-region solvers on the full
    Jacobian, as in ``scipy.optimize.least_squares``, cost an SVD or many
    products per iteration). Returns ``(x, cost, nfev, status)``, with
    ``cost = 0.5 ||r||^2``.
    """
    x = np.array(x0, dtype=float)
    r = residual(x)
    cost = 0.5 * float(r @ r)
    nfev, lam, status = 1, 1e-3, "max_nfev"
    while nfev < max_nfev:
        J = jacobian(x)
        g = J.T @ r
        H = J.T @ J
        dg = np.maximum(np.diag(H), 1e-12 * max(np.max(np.diag(H)), 1e-300))
        improved = False
        while nfev < max_nfev:
            try:
                step = -np.linalg.solve(H + lam * np.diag(dg), g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            x_new = x + step
            r_new = residual(x_new)
            nfev += 1
            cost_new = 0.5 * float(r_new @ r_new)
            if cost_new < cost:
                improved = True
                break
            lam *= 4.0
            if lam > 1e10:
                break
        if not improved:
            status = "no further decrease" if lam > 1e10 else status
            break
        rel = (cost - cost_new) / max(cost, 1e-300)
        small = np.linalg.norm(step) <= xtol * (np.linalg.norm(x) + xtol)
        x, r, cost = x_new, r_new, cost_new
        lam = max(lam / 3.0, 1e-12)
        if rel < ftol or small:
            status = "converged"
            break
    return x, cost, nfev, status


# --- experiments on the plant -------------------------------------------------------------------------------

def run_excitation(plant, u, *, dt=0.01, p0=None, seed=0, n_substeps=2, record_states=False):
    """Apply a command sequence open loop to the nonlinear plant (sensor noise of ``plant``).

    Parameters
    ----------
    plant : Plant
    u : (n, 4) array_like, V
        Command per sample (held by the D/A converter).
    dt : float, s
    p0 : (4,) array_like, kPa, optional
        Initial equilibrium pressures (default ``K u[0]``: at rest under the first command).
    seed : int
        Sensor-noise seed.
    n_substeps : int
        RK4 steps per sample (see :func:`~mimo_cmp.sim.simulator.simulate`).
    record_states : bool
        Keep the plant state (for :func:`flow_limit_fraction`).

    Returns
    -------
    SimResult
    """
    from mimo_cmp.controllers.base import OpenLoop
    from mimo_cmp.sim.scenario import Scenario
    from mimo_cmp.sim.simulator import simulate

    u = _as_2d("u", u, N_ZONES)
    n = u.shape[0]
    p0 = plant.head.valve_gain * u[0] if p0 is None else np.asarray(p0, dtype=float)
    t = np.arange(n) * dt
    keep = np.ones(n, dtype=bool)
    keep[1:] = np.any(u[1:] != u[:-1], axis=1)  # switching instants only
    ctrl = OpenLoop(times=t[keep], commands=u[keep], dt=dt, u_min=plant.actuator.u_min, u_max=plant.actuator.u_max)
    sc = Scenario(n * dt, [0.0], [np.maximum(p0, 0.0)], p0=np.maximum(p0, 0.0), seed=int(seed), dt=dt,
                  name="open-loop excitation")
    return simulate(plant, ctrl, sc, n_substeps=n_substeps, record_states=record_states)


def flow_limit_fraction(plant: Plant, res) -> np.ndarray:
    """Fraction of the samples at which each chamber's fill or vent flow is at its limit, shape ``(4,)``.

    ``res`` must hold the states (``record_states=True``).
    """
    from mimo_cmp.plants.head import flow, prepare

    if res.x is None:
        raise ValueError("the result holds no states: simulate with record_states=True")
    h = plant.head
    q = flow(res.x, prepare(h))
    at = (q >= h.fill_max * (1 - 1e-9)) | (q <= -h.vent_max * (1 - 1e-9))
    return at.reshape(-1, N_ZONES).mean(axis=0)


def dac_operating_point(plant: Plant, p_op_kpa):
    """Valve command on the D/A grid nearest to ``p_op / K`` and the pressures it holds.

    Holding a command that the D/A converter can put out exactly means the
    plant really rests at the operating point (no slow drift by a
    quantisation step at the start of every record).

    Returns
    -------
    u_op : (4,) ndarray, V
    p_op : (4,) ndarray, kPa
    """
    act = plant.actuator
    u = np.asarray(p_op_kpa, dtype=float) / plant.head.valve_gain
    if act.dac_bits:
        q = (act.u_max - act.u_min) / (2**act.dac_bits - 1)
        u = act.u_min + np.round((u - act.u_min) / q) * q
    return u, u * plant.head.valve_gain


@dataclass(frozen=True)
class CouplingPeak:
    """Peak deviation of neighbour ``zone`` when ``stepped`` is stepped: model vs nonlinear plant (kPa)."""

    stepped: int
    zone: int
    model_kpa: float
    plant_kpa: float
    ratio: float
    t_peak_model_s: float
    t_peak_plant_s: float


def step_comparison(model, plant: Plant, *, step=COUPLING_STEP_V, p_op=None, duration=3.0, zones=(1, 2, 3, 4)):
    """Step responses of a model and of the noise-free nonlinear plant, each zone stepped alone.

    Each zone ``j`` in ``zones`` is stepped by ``step`` V from the operating
    point, open loop. The plant's response is its true pressure with the
    sensor noise switched off, minus the run without a step (so only the
    step's effect remains, not the slow settling of a D/A-rounded operating
    point). The model's is its exact discrete step response.

    Parameters
    ----------
    model : ArxModel or LinearModel (discrete)
    plant : Plant
    step : float, V
    p_op : (4,) array_like, kPa, optional
        Operating pressures (default: the model's ``y_op``); the plant holds
        them with the D/A-grid command of :func:`dac_operating_point`.
    duration : float, s
    zones : iterable of int, 1-based

    Returns
    -------
    dict
        ``t`` (n,) s from the step; ``model`` and ``plant`` (n, 4, 4) kPa,
        ``[k, i, j]``: deviation of chamber ``i + 1`` after the step of zone
        ``j + 1`` (NaN for zones not stepped); ``step`` V; ``u_op`` V.
    """
    lin = model.to_linear_model() if isinstance(model, ArxModel) else model
    if not lin.is_discrete:
        raise ValueError("step_comparison needs a discrete model (its sample time sets the plant's)")
    dt = lin.dt
    p_op = lin.y_op if p_op is None else np.asarray(p_op, dtype=float)
    u_op, p_hold = dac_operating_point(plant, p_op)
    quiet = plant.replace(sensor=plant.sensor.replace(noise_std=0.0))
    n = int(round(duration / dt)) + 1
    sr = lin.step_response((n - 1) * dt)
    ym = np.full((n, 4, 4), np.nan)
    yp = np.full((n, 4, 4), np.nan)
    base = run_excitation(quiet, np.repeat(u_op[None], n + 1, axis=0), dt=dt, p0=p_hold).p
    for j in zones:
        u = np.repeat(u_op[None], n + 1, axis=0)
        u[1:, j - 1] += step  # the first sample is the rest state, the step acts from the second on
        yp[:, :, j - 1] = (run_excitation(quiet, u, dt=dt, p0=p_hold).p - base)[1:]
        ym[:, :, j - 1] = step * sr.y[:, :, j - 1]
    return {"t": np.arange(n) * dt, "model": ym, "plant": yp, "step": float(step), "u_op": u_op}


def coupling_peaks(model, plant: Plant, *, step=COUPLING_STEP_V, p_op=None, duration=3.0, pairs=None,
                   comparison=None):
    """Off-diagonal step responses of a model against the noise-free nonlinear plant.

    For each zone ``j`` stepped by ``step`` V from the operating point (open
    loop), the peak ``|dp_i|`` of each adjacent neighbour ``i`` (``|i - j| = 1``)
    over ``duration`` s, from the model's step response and from the
    nonlinear plant (see :func:`step_comparison`).

    Parameters
    ----------
    model : ArxModel or LinearModel (discrete)
    plant : Plant
        The truth (its sensor noise is switched off here).
    step : float, V
    p_op : (4,) array_like, kPa, optional
        Operating pressures (default: the model's ``y_op``).
    duration : float, s
    pairs : iterable of (stepped, zone), 1-based, optional
        Default: all adjacent pairs.
    comparison : dict, optional
        A :func:`step_comparison` result to reuse (then ``step``,
        ``p_op`` and ``duration`` are ignored).

    Returns
    -------
    list of CouplingPeak
    """
    pairs = [(j, i) for j in range(1, 5) for i in (j - 1, j + 1) if 1 <= i <= 4] if pairs is None else list(pairs)
    if comparison is None:
        comparison = step_comparison(model, plant, step=step, p_op=p_op, duration=duration,
                                     zones=sorted({j for j, _ in pairs}))
    dt = float(comparison["t"][1] - comparison["t"][0])
    out = []
    for j, i in pairs:
        ym = comparison["model"][:, i - 1, j - 1]
        yp = comparison["plant"][:, i - 1, j - 1]
        km, kp = int(np.argmax(np.abs(ym))), int(np.argmax(np.abs(yp)))
        pm, pp = float(abs(ym[km])), float(abs(yp[kp]))
        out.append(CouplingPeak(j, i, pm, pp, pm / pp if pp > 0 else float("nan"), km * dt, kp * dt))
    return out


@dataclass(frozen=True, eq=False)
class MimoIdentReport:
    """What :func:`identify_mimo` did and how good the model is.

    Attributes
    ----------
    fit_validation : (4,) ndarray, %
        :func:`nrmse_fit` of the free-run simulation on the validation set.
    fit_estimation : (4,) ndarray, %
        The same on the estimation set.
    fit_validation_arx : (4,) ndarray, %
        Validation fit of the plain least-squares ARX start (before the
        output-error refinement): shows the equation-error bias.
    coupling : list of CouplingPeak
        Model vs nonlinear plant for every adjacent pair (empty if not checked).
    u_op, y_op : (4,) ndarray
        Operating point (V; kPa, the mean of the pre-excitation samples).
    estimation, validation : dict
        ``t`` (s), ``u`` (V), ``y`` (kPa, measured), ``y_model`` (kPa, free run)
        of each data set (pre-excitation samples included).
    arx : ArxModel
        The least-squares start.
    settings : dict
        Everything needed to repeat the run (kinds, seeds, amplitude, orders, lengths).
    timings : dict
        Wall time of the steps, s.
    flow_limit : dict
        ``{"estimation": (4,), "validation": (4,)}``: fraction of the samples
        with the fill or vent flow at its limit (:func:`flow_limit_fraction`).
    steps : dict or None
        The :func:`step_comparison` behind ``coupling`` (None if not checked).
    """

    fit_validation: np.ndarray
    fit_estimation: np.ndarray
    fit_validation_arx: np.ndarray
    coupling: list
    u_op: np.ndarray
    y_op: np.ndarray
    estimation: dict
    validation: dict
    arx: ArxModel
    settings: dict
    timings: dict
    flow_limit: dict = field(default_factory=dict)
    steps: dict | None = None

    def coupling_table(self):
        """The coupling comparison as a ``pandas.DataFrame`` (kPa, s)."""
        import pandas as pd

        return pd.DataFrame([{"stepped": c.stepped, "zone": c.zone, "model_peak_kpa": c.model_kpa,
                              "plant_peak_kpa": c.plant_kpa, "ratio": c.ratio, "model_t_peak_s": c.t_peak_model_s,
                              "plant_t_peak_s": c.t_peak_plant_s} for c in self.coupling])

    def fit_table(self):
        """Fits per channel as a ``pandas.DataFrame`` (%)."""
        import pandas as pd

        return pd.DataFrame({"chamber": np.arange(1, 5), "fit_validation_pct": self.fit_validation,
                             "fit_estimation_pct": self.fit_estimation,
                             "fit_validation_arx_only_pct": self.fit_validation_arx})


def identify_mimo(plant: Plant | None = None, *, seed=0, kind="multisine", validation_kind="prbs",
                  validation_seed=None, amplitude=AMPLITUDE_V, op_psi=OP_PSI, na=2, nb=2, nk=1,
                  structure="full", ridge=0.0, refine="oe", duration=60.0, validation_duration=30.0, dt=0.01,
                  pre=1.0, clock=0.1, check_coupling=True, coupling_step=COUPLING_STEP_V, max_nfev=50):
    """Identify a coupled 4x4 model of the head from one open-loop experiment; validate it on another.

    1. Hold every valve at ``u_op`` (``op_psi`` psi / K, on the D/A grid) for
       ``pre`` s, then excite all four at once with :func:`excitation`
       (``kind``, ``seed``, ``amplitude``) for ``duration`` s, on the
       nonlinear plant with its sensor noise (:func:`run_excitation`).
    2. Deviation variables: ``du = u - u_op``; ``dy = y - y_op`` with
       ``y_op`` the mean measured pressure over the ``pre`` samples.
    3. :func:`fit_arx`, then (``refine="oe"``) :func:`refine_output_error`.
    4. Validation on a fresh record (``validation_kind``, ``validation_seed``
       default ``seed + 1000``, other noise seed): free-run fit per channel.
    5. ``check_coupling``: :func:`coupling_peaks` against the noise-free plant.

    Parameters
    ----------
    plant : Plant, optional
        Default ``Plant.default()``.
    seed : int
        Seed of the estimation excitation and of its sensor noise.
    kind, validation_kind : {"prbs", "multisine"}
    validation_seed : int, optional
    amplitude : float, V
    op_psi : float or (4,) array_like, psi
        Operating pressures.
    na, nb, nk, structure, ridge
        See :func:`fit_arx`.
    refine : {"oe", None}
        Output-error refinement or plain ARX.
    duration, validation_duration, pre, dt, clock : float, s
    check_coupling : bool
    coupling_step : float, V
    max_nfev : int
        Budget of the output-error refinement.

    Returns
    -------
    model : ArxModel
        Deviation model with ``u_op`` (V) and ``y_op`` (kPa); ``to_linear_model()``
        gives the discrete ``LinearModel``.
    report : MimoIdentReport
    """
    from mimo_cmp.units import psi_to_kpa

    plant = Plant.default() if plant is None else plant
    if refine not in ("oe", None):
        raise ValueError(f"refine must be 'oe' or None, got {refine!r}")
    validation_seed = seed + 1000 if validation_seed is None else validation_seed
    timings = {}
    p_target = psi_to_kpa(np.broadcast_to(np.asarray(op_psi, dtype=float), (N_ZONES,)).copy())
    u_op, p_op = dac_operating_point(plant, p_target)
    n_pre = int(round(pre / dt))
    if n_pre < 10:
        raise ValueError(f"pre must hold at least 10 samples to estimate y_op, got {pre} s")

    def experiment(kind_, seed_, dur):
        u = excitation(kind_, int(round(dur / dt)), dt, amplitude, seed_, u_op, clock=clock,
                       u_range=(plant.actuator.u_min, plant.actuator.u_max))
        # the plant rests at the operating point for n_pre samples, then the excitation starts
        u = np.vstack([np.repeat(u_op[None], n_pre, axis=0), u])
        return run_excitation(plant, u, dt=dt, p0=p_op, seed=seed_, record_states=True)

    t0 = time.perf_counter()
    est = experiment(kind, seed, duration)
    val = experiment(validation_kind, validation_seed, validation_duration)
    timings["experiments_s"] = time.perf_counter() - t0
    y_op = est.y[:n_pre].mean(axis=0)

    t0 = time.perf_counter()
    arx = fit_arx(est.u, est.y, dt, na, nb, nk, u_op=u_op, y_op=y_op, structure=structure, ridge=ridge)
    timings["arx_s"] = time.perf_counter() - t0
    model = arx
    if refine == "oe":
        t0 = time.perf_counter()
        model = refine_output_error(arx, est.u, est.y, max_nfev=max_nfev)
        timings["oe_s"] = time.perf_counter() - t0

    # validation: the model's own operating-point estimate is used on the fresh record too
    y_est = model.simulate(est.u)
    y_val = model.simulate(val.u)
    fit_est = nrmse_fit(est.y[n_pre:], y_est[n_pre:])
    fit_val = nrmse_fit(val.y[n_pre:], y_val[n_pre:])
    fit_val_arx = nrmse_fit(val.y[n_pre:], arx.simulate(val.u)[n_pre:])
    coupling, steps = [], None
    if check_coupling:
        t0 = time.perf_counter()
        steps = step_comparison(model, plant, step=coupling_step, p_op=p_op)
        coupling = coupling_peaks(model, plant, comparison=steps)
        timings["coupling_s"] = time.perf_counter() - t0
    settings = {
        "kind": kind, "seed": seed, "validation_kind": validation_kind, "validation_seed": validation_seed,
        "amplitude_v": amplitude, "op_psi": np.broadcast_to(np.asarray(op_psi, dtype=float), (N_ZONES,)).tolist(),
        "u_op_v": u_op.tolist(), "y_op_kpa": y_op.tolist(), "na": na, "nb": nb, "nk": nk, "structure": structure,
        "ridge": ridge, "refine": refine, "duration_s": duration, "validation_duration_s": validation_duration,
        "pre_s": pre, "dt_s": dt, "clock_s": clock, "coupling_step_v": coupling_step, "max_nfev": max_nfev,
        "noise_std_kpa": plant.sensor.noise_std, "n_substeps": est.meta["n_substeps"],
    }
    limits = {"estimation": flow_limit_fraction(plant, est), "validation": flow_limit_fraction(plant, val)}
    report = MimoIdentReport(
        fit_validation=fit_val, fit_estimation=fit_est, fit_validation_arx=fit_val_arx, coupling=coupling,
        u_op=u_op, y_op=y_op,
        estimation={"t": est.t, "u": est.u, "y": est.y, "y_model": y_est},
        validation={"t": val.t, "u": val.u, "y": val.y, "y_model": y_val},
        arx=arx, settings=settings, timings=timings, flow_limit=limits, steps=steps,
    )
    return model, report
