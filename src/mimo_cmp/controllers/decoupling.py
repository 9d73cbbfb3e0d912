r"""Decoupling controllers: a precompensator and diagonal integral-separation PI loops.

Structure, shared by every controller of this module (and by
:class:`mimo_cmp.controllers.svd.SVDController`)::

    e  = r - y                       zone errors, kPa (4,)
    e' = W e                         errors in the loop directions (W = I except for SVD)
    v  = Kp e' + I                   loop demands, kPa (the integral-separation PI of
                                     :mod:`mimo_cmp.controllers.pi`, one per loop)
    u  = sat( P(v) )                 precompensator P: kPa demand -> V

``P`` is a discrete linear system (``X+ = A X + Bv v + Bu u_applied``,
``u = Cx X + Dv v``): a constant matrix for the static decouplers and SVD,
a state-space system for the dynamic decouplers. ``P`` is scaled so that
every decoupled loop ``(W G P)_ii`` has unit steady-state gain (kPa of
pressure per kPa of demand), like the plant seen by the paper's PI through
its nominal valve gain, so the PI gains keep their meaning.

Decouplers (``G`` is the design model discretised with zero-order hold at
the controller's ``dt``; exact statements are about that discrete model):

static (:class:`StaticDecoupler`)
    ``P = G(1)^-1`` (steady state), or, with ``omega_c``, the real matrix
    closest in least squares to ``G(e^{j w_c dt})^-1 diag G(e^{j w_c dt})``
    (``argmin_X ||G(jw) X - diag G(jw)||_F`` over real ``X``, a simple form of
    the ALIGN idea). The head's static gain is exactly ``diag(K)``
    (``docs/model.md``), so the steady-state decoupler is diagonal and only
    the crossover variant can act on the (dynamic) coupling.
ideal (:class:`DynamicDecoupler`, ``kind="ideal"``)
    ``P = G^-1 diag(G_ii)``: the decoupled plant is the diagonal of ``G``.
    Realised by model inversion: the head has output relative degree 1 in
    discrete time with ``C Gamma`` invertible, so
    ``u_k = (C Gamma)^-1 (y*_{k+1} - C Phi x_k)`` makes a copy ``x`` of the
    model follow the targets ``y* = diag(G_ii) v``. Proper by construction;
    stable iff the transmission zeros of ``G`` lie inside the unit circle.
simplified (``kind="simplified"``)
    ``P = G^-1 diag((G^-1)_ii)^-1``: unit diagonal. Column ``j`` is the
    response of a model copy in which ``u_j = v_j`` and the other three
    inputs keep the other three outputs at zero. Stable iff the zeros of each
    3x3 sub-plant lie inside the unit circle.
inverted (``kind="inverted"``)
    ``u_i = v_i - sum_j (G_ii^-1 G_ij) u_j`` with the *applied* commands
    ``u_j`` fed back through the decoupler: the decoupled plant is again
    ``diag(G_ii)``, and saturation is seen by the decoupler itself (its
    classical anti-windup property). The algebraic loop (the elements have a
    small feedthrough ``C_i Gamma_j / C_i Gamma_i``) is solved exactly.
    Stable iff the zeros of every ``G_ii`` and the internal loop are stable.

If a decoupler is not realisable (unstable zeros, singular ``C Gamma``),
:meth:`design` raises ``ValueError`` saying which condition failed.

Anti-windup. Saturation happens on ``u``, not on ``v``. Loop ``k`` stops
integrating when its *dominant* actuator ``j = argmax_j |M_jk|`` is
saturated in the direction the loop pushes it (``sign(M_jk e'_k)``, ``M``
the precompensator's steady-state gain), and its integrator is clamped to
the demand range that maps into the valve box. Blocking a loop on *any*
saturated actuator it touches was tried first and deadlocks: with a full
decoupler matrix a large demand of loop 3 saturates valve 2 through
``M_23``, which then freezes loop 3's integrator for good (a 0 -> 9 psi step
with the crossover static decoupler stalled 3.5 psi short).

Zero set pressure, as in the paper's PI: a zone whose set pressure is 0 is
vented (``u_i = u_min``); its valve counts as saturated low for the
anti-windup, and with ``W = I`` its loop's integrator is reset.

Integral separation as in the paper's PI, in the loop directions: loop
``k`` integrates only while ``|e'_k| <= eps(r'_k)``, ``r' = W r`` (for
``W = I`` this is exactly the paper's rule per zone).
Reset is bumpless: integrators and decoupler states start at the steady
state that produces ``u0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mimo_cmp import paper, validation
from mimo_cmp.controllers.pi import PAPER_TABLE2, IntegralSeparationPI, PIStepInfo
from mimo_cmp.plants.linear import LinearModel

__all__ = [
    "Precompensator",
    "PrecompensatedPI",
    "StaticDecoupler",
    "DynamicDecoupler",
    "discrete_design_model",
    "static_decoupler_matrix",
    "dynamic_precompensator",
    "DYNAMIC_KINDS",
]

DYNAMIC_KINDS = ("ideal", "simplified", "inverted")
#: Largest pole magnitude accepted for a realised decoupler (strictly inside the unit circle).
STABILITY_MARGIN = 1.0 - 1e-9


@dataclass(frozen=True, eq=False)
class Precompensator:
    """Discrete linear precompensator ``v (kPa demand) -> u (V)``.

    ``u = Cx X + Dv v``;  ``X+ = A X + Bv v + Bu u_applied``.

    Attributes
    ----------
    A : (n, n) ndarray
    Bv : (n, m) ndarray
    Bu : (n, m) ndarray
        Input of the *applied* (saturated) command; zero for feed-forward
        decouplers, non-zero for the inverted decoupler.
    Cx : (m, n) ndarray
    Dv : (m, m) ndarray
    kind : str
    """

    A: np.ndarray
    Bv: np.ndarray
    Bu: np.ndarray
    Cx: np.ndarray
    Dv: np.ndarray
    kind: str = "static"

    @classmethod
    def static(cls, M, kind="static"):
        """A constant precompensator ``u = M v``."""
        M = np.asarray(M, dtype=float)
        m = M.shape[0]
        z = np.zeros((0, m))
        return cls(A=np.zeros((0, 0)), Bv=np.zeros((0, M.shape[1])), Bu=z, Cx=np.zeros((m, 0)), Dv=M, kind=kind)

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    def closed_A(self):
        """State matrix when the applied command equals the nominal one (no saturation)."""
        return self.A + self.Bu @ self.Cx

    def closed_Bv(self):
        return self.Bv + self.Bu @ self.Dv

    def dcgain(self):
        """Steady-state gain ``M`` (V per kPa of demand), unsaturated."""
        if self.n_states == 0:
            return self.Dv.copy()
        Acl = self.closed_A()
        return self.Cx @ np.linalg.solve(np.eye(self.n_states) - Acl, self.closed_Bv()) + self.Dv

    def steady_state(self, v):
        """States that hold the demand ``v`` (..., m) at steady state (unsaturated)."""
        if self.n_states == 0:
            return np.zeros(np.shape(v)[:-1] + (0,))
        Acl = self.closed_A()
        T = np.linalg.solve(np.eye(self.n_states) - Acl, self.closed_Bv())
        return np.asarray(v) @ T.T

    def spectral_radius(self):
        return 0.0 if self.n_states == 0 else float(np.max(np.abs(np.linalg.eigvals(self.closed_A()))))


def discrete_design_model(model, dt) -> LinearModel:
    """The design model as a discrete (zero-order hold) :class:`LinearModel` at ``dt``."""
    if not isinstance(model, LinearModel):
        raise TypeError(f"a design model must be a LinearModel, got {type(model).__name__}")
    if model.is_discrete:
        if abs(model.dt - dt) > 1e-12:
            raise ValueError(f"the design model's sample time {model.dt} s differs from the controller's {dt} s")
        return model
    return model.discretize(dt)


def _freq_point(md: LinearModel, omega):
    z = np.exp(1j * omega * md.dt)
    return md.C @ np.linalg.solve(z * np.eye(md.n_states) - md.A, md.B) + md.D


def static_decoupler_matrix(model, dt, omega_c=None):
    """Constant decoupler ``X`` (V per kPa-of-pressure target), before loop normalisation.

    ``omega_c = None``: ``X = G(1)^-1`` (steady state). Otherwise the real
    ``X`` minimising ``||G(jw_c) X - diag G(jw_c)||_F``:
    ``X = Re(G^H G)^-1 Re(G^H diag G)``.
    """
    md = discrete_design_model(model, dt)
    if md.n_inputs != md.n_outputs:
        raise ValueError("a decoupler needs a square design model (use the SVD controller for non-square plants)")
    if omega_c is None:
        G = md.dcgain()
        if np.linalg.cond(G) > 1e10:
            raise ValueError("the design model's steady-state gain is singular: no static decoupler")
        return np.linalg.inv(G)
    omega_c = validation.real("omega_c", omega_c, lo=0.0, lo_open=True, hi=np.pi / dt, hi_open=True, unit="rad/s")
    G = _freq_point(md, omega_c)
    Gd = np.diag(np.diag(G))
    H = np.real(G.conj().T @ G)
    return np.linalg.solve(H, np.real(G.conj().T @ Gd))


def _check_stable(A, what):
    if A.shape[0] == 0:
        return
    rho = float(np.max(np.abs(np.linalg.eigvals(A))))
    if not rho < STABILITY_MARGIN:
        raise ValueError(
            f"{what}: not realisable as a stable decoupler for this model: the model inverse it contains has "
            f"a zero (pole of the decoupler) at |z| = {rho:.6g} >= 1 (non-minimum-phase or on the unit circle)"
        )


def _solve_cg(CG, what):
    if np.linalg.cond(CG) > 1e10:
        raise ValueError(f"{what}: C Gamma (first Markov parameter) is singular: the model cannot be inverted "
                         "one sample ahead, so this decoupler is not proper")
    return np.linalg.inv(CG)


def dynamic_precompensator(model, dt, kind) -> tuple[Precompensator, LinearModel]:
    """Dynamic decoupler of the discrete design model (before loop normalisation).

    Returns
    -------
    pre : Precompensator
        ``v -> u``, in V per kPa of target (unnormalised).
    decoupled : LinearModel
        The discrete decoupled plant ``G P`` seen by the loops (diagonal
        structure, 4 outputs), from which the loop normalisation is taken.
    """
    if kind not in DYNAMIC_KINDS:
        raise ValueError(f"kind must be one of {DYNAMIC_KINDS}, got {kind!r}")
    md = discrete_design_model(model, dt)
    if md.n_inputs != md.n_outputs:
        raise ValueError("a dynamic decoupler needs a square design model")
    P, G, C = md.A, md.B, md.C
    if np.any(md.D != 0):
        raise ValueError("the design model has a direct feedthrough D != 0; the decoupler expects D = 0")
    n, m = G.shape
    CG = C @ G
    if kind == "ideal":
        inv = _solve_cg(CG, "ideal decoupling")
        # targets: four copies of the model, copy i driven by v_i only, output C_i
        Pd = np.kron(np.eye(m), P)
        Gd = np.zeros((m * n, m))
        Cd = np.zeros((m, m * n))
        for i in range(m):
            Gd[i * n:(i + 1) * n, i] = G[:, i]
            Cd[i, i * n:(i + 1) * n] = C[i]
        # u = inv (Cd Pd xd + Cd Gd v - C P x)
        Kx = -inv @ C @ P
        Kd = inv @ Cd @ Pd
        Kv = inv @ Cd @ Gd
        A = np.block([[P + G @ Kx, G @ Kd], [np.zeros((m * n, n)), Pd]])
        Bv = np.vstack([G @ Kv, Gd])
        Cx = np.hstack([Kx, Kd])
        pre = Precompensator(A=A, Bv=Bv, Bu=np.zeros((n + m * n, m)), Cx=Cx, Dv=Kv, kind="ideal")
        _check_stable(P + G @ Kx, "ideal decoupling (transmission zeros of the model)")
    elif kind == "simplified":
        blocks_A, blocks_B, rows_C, rows_D = [], [], np.zeros((m, m * n)), np.zeros((m, m))
        for j in range(m):
            o = [k for k in range(m) if k != j]
            inv = _solve_cg(C[o] @ G[:, o], f"simplified decoupling, column {j + 1}")
            Kx = -inv @ C[o] @ P  # u_o = Kx x + Kv v_j
            Kv = -inv @ C[o] @ G[:, j]
            Aj = P + G[:, o] @ Kx
            _check_stable(Aj, f"simplified decoupling, column {j + 1} (zeros of the sub-plant without input {j + 1})")
            blocks_A.append(Aj)
            blocks_B.append(G[:, j] + G[:, o] @ Kv)
            rows_C[o, j * n:(j + 1) * n] = Kx
            rows_D[o, j] = Kv
            rows_D[j, j] = 1.0
        A = np.zeros((m * n, m * n))
        Bv = np.zeros((m * n, m))
        for j in range(m):
            A[j * n:(j + 1) * n, j * n:(j + 1) * n] = blocks_A[j]
            Bv[j * n:(j + 1) * n, j] = blocks_B[j]
        pre = Precompensator(A=A, Bv=Bv, Bu=np.zeros((m * n, m)), Cx=rows_C, Dv=rows_D, kind="simplified")
    else:  # inverted
        A = np.zeros((m * n, m * n))
        Bu = np.zeros((m * n, m))
        F = np.zeros((m, m * n))
        E = np.zeros((m, m))
        for i in range(m):
            if abs(CG[i, i]) < 1e-12 * max(1.0, np.abs(CG).max()):
                raise ValueError(f"inverted decoupling: C_{i + 1} Gamma_{i + 1} = 0, G_{i + 1}{i + 1} cannot be "
                                 "inverted one sample ahead: not proper")
            o = [k for k in range(m) if k != i]
            g = 1.0 / CG[i, i]
            Ai = P - g * np.outer(G[:, i], C[i] @ P)
            _check_stable(Ai, f"inverted decoupling, row {i + 1} (zeros of G_{i + 1}{i + 1})")
            sl = slice(i * n, (i + 1) * n)
            A[sl, sl] = Ai
            Bu[sl, o] = G[:, o] - g * np.outer(G[:, i], C[i] @ G[:, o])
            F[i, sl] = -g * (C[i] @ P)
            E[i, o] = -g * (C[i] @ G[:, o])
        L = np.eye(m) - E
        if np.linalg.cond(L) > 1e8:
            raise ValueError("inverted decoupling: the algebraic loop I - D(inf) is singular: not well posed")
        Linv = np.linalg.inv(L)
        pre = Precompensator(A=A, Bv=np.zeros((m * n, m)), Bu=Bu, Cx=Linv @ F, Dv=Linv, kind="inverted")
        _check_stable(pre.closed_A(), "inverted decoupling (internal loop u = v + D u)")
    _check_stable(pre.closed_A(), f"{kind} decoupling")
    decoupled = series(md, pre)
    return pre, decoupled


def series(md: LinearModel, pre: Precompensator) -> LinearModel:
    """The discrete series connection ``G P`` (unsaturated): input ``v``, output ``y``."""
    n = md.n_states
    Acl, Bcl = pre.closed_A(), pre.closed_Bv()
    q = pre.n_states
    A = np.block([[md.A, md.B @ pre.Cx], [np.zeros((q, n)), Acl]]) if q else md.A
    B = np.vstack([md.B @ pre.Dv, Bcl]) if q else md.B @ pre.Dv
    C = np.hstack([md.C, md.D @ pre.Cx]) if q else md.C
    D = md.D @ pre.Dv
    return LinearModel(A=A, B=B, C=C, D=D, dt=md.dt)


def _normalise(pre: Precompensator, S) -> Precompensator:
    """``P S``: scale the demand input (``S`` diagonal, (m,))."""
    S = np.asarray(S, dtype=float)
    return Precompensator(A=pre.A, Bv=pre.Bv * S, Bu=pre.Bu, Cx=pre.Cx, Dv=pre.Dv * S, kind=pre.kind)


class PrecompensatedPI(IntegralSeparationPI):
    """Diagonal integral-separation PI loops behind a precompensator (see the module docstring).

    Subclasses set, in :meth:`design`, ``self.W`` (loop directions, (k, 4))
    and ``self.pre`` (:class:`Precompensator`, demand (k,) -> command (4,))
    through :meth:`_set_structure`. Parameters as
    :class:`~mimo_cmp.controllers.pi.IntegralSeparationPI`; the gains act on
    the decoupled loops, whose steady-state gain is 1 kPa/kPa.
    """

    name = "precompensated_pi"

    def __init__(self, *, kp=PAPER_TABLE2["kp"], ki=PAPER_TABLE2["ki"], separation=1.35, separation_abs=0.05,
                 valve_gain=paper.K_KPA_PER_V, dt=0.01, u_min=0.0, u_max=10.0):
        super().__init__(kp=kp, ki=ki, separation=separation, separation_abs=separation_abs,
                         valve_gain=valve_gain, dt=dt, u_min=u_min, u_max=u_max)
        self.W = None
        self.pre = None
        self._X = None

    # --- structure -----------------------------------------------------------
    def _set_structure(self, W, pre: Precompensator, decoupled=None):
        W = np.asarray(W, dtype=float)
        M = pre.dcgain()
        if not np.all(np.isfinite(M)):
            raise ValueError("the precompensator's steady-state gain is not finite")
        self.W = W
        self._diagonal_loops = W.shape == (4, 4) and np.array_equal(W, np.eye(4))
        self.pre = pre
        self.decoupled = decoupled
        self._M = M
        # (4, k): direction in which loop k pushes its dominant actuator (0 elsewhere)
        dom = np.argmax(np.abs(M), axis=0)
        self._S = np.zeros_like(M)
        self._S[dom, np.arange(M.shape[1])] = np.sign(M[dom, np.arange(M.shape[1])])
        Minv = np.linalg.pinv(M)
        umax = max(abs(self.u_min), abs(self.u_max))
        self._ibound = np.abs(Minv) @ np.full(M.shape[0], umax) * 1.05
        self._Minv = Minv
        return self

    def _require_design(self):
        if self.pre is None:
            raise RuntimeError(f"{type(self).__name__}: call design(model) before reset/step")

    def reset(self, *, y0=None, u0=None):
        super().reset(y0=y0, u0=u0)
        self._X = None

    def _start(self, shape):
        B = shape[:-1]
        if self._u0 is None:
            v0 = np.zeros(B + (self.W.shape[0],))
        else:
            u0 = np.broadcast_to(self._u0, B + (self._M.shape[0],))
            v0 = u0 @ self._Minv.T
        self._integ = np.array(v0, dtype=float, copy=True)
        self._X = np.array(self.pre.steady_state(v0), dtype=float, copy=True)

    def step(self, y, r):
        self._require_design()
        y, r = self._check_io(y, r)
        if self._integ is None:
            self._start(y.shape)
        e = r - y
        el = e @ self.W.T
        v = self.kp * el + self._integ
        pre = self.pre
        u_raw = self._X @ pre.Cx.T + v @ pre.Dv.T
        vent = r <= 0.0  # zero set pressure: the valve is vented, as in the paper's PI
        u = np.where(vent, self.u_min, np.minimum(np.maximum(u_raw, self.u_min), self.u_max))
        hi = (u_raw >= self.u_max) & ~vent
        lo = (u_raw <= self.u_min) | vent
        # loop k pushes actuator j up when S_jk e'_k > 0
        push = self._S * el[..., None, :]  # (..., 4, k)
        blocked = np.any((hi[..., :, None] & (push > 0)) | (lo[..., :, None] & (push < 0)), axis=-2)
        near = np.abs(el) <= self.integral_band(r @ self.W.T)
        integrate = near & ~blocked
        integ = self._integ
        if self._diagonal_loops:
            integrate &= ~vent
            integ = np.where(vent, 0.0, integ)
        self._integ = np.where(integrate, np.clip(integ + self._kpki_dt * el, -self._ibound, self._ibound), integ)
        if pre.n_states:
            self._X = self._X @ pre.A.T + v @ pre.Bv.T + u @ pre.Bu.T
        self._info = PIStepInfo(saturated=hi | (lo & ~vent), integrating=integrate)
        return u

    def loop_transfer(self, model, omega):
        """``W G(e^{jw dt}) P(e^{jw dt})`` of a design model at ``omega`` (rad/s): (n_omega, k, k) complex."""
        self._require_design()
        md = discrete_design_model(model, self.dt)
        return self.W @ series(md, self.pre).freqresp(omega)

    def design_info(self) -> dict:
        return {"form": ("u[V] = sat(P(v)), v = Kp*(e' + Ki*int(e' dt)) in kPa, e' = W (r - y); "
                         "loop integrates only inside the band and when no actuator it pushes is saturated")}


def _loop_gains(decoupled: LinearModel, W):
    """Steady-state gain of each decoupled loop ``(W G P)_kk``."""
    Q = W @ decoupled.dcgain()
    d = np.diag(Q)
    if np.any(np.abs(d) < 1e-9):
        raise ValueError("a decoupled loop has zero steady-state gain: it cannot be controlled with integral action")
    return d


def design_frequency(name, omega, dt):
    """Validate an optional design frequency, rad/s: ``None`` or in ``(0, pi/dt)``."""
    if omega is None:
        return None
    return validation.real(name, omega, lo=0.0, lo_open=True, hi=np.pi / dt, hi_open=True, unit="rad/s (< pi/dt)")


class StaticDecoupler(PrecompensatedPI):
    """Constant decoupler ``P`` and diagonal PI loops.

    Parameters
    ----------
    omega_c : float, rad/s, optional
        ``None`` (default): decouple at steady state, ``P ~ G(1)^-1``.
        Otherwise the real least-squares approximation of
        ``G(jw_c)^-1 diag G(jw_c)`` at this crossover frequency.
    **kw
        Loop gains and limits, as :class:`PrecompensatedPI`.
    """

    name = "static_decoupler"

    def __init__(self, *, omega_c=None, **kw):
        super().__init__(**kw)
        self.omega_c = design_frequency("omega_c", omega_c, self.dt)

    def design(self, model):
        X = static_decoupler_matrix(model, self.dt, self.omega_c)
        md = discrete_design_model(model, self.dt)
        pre = Precompensator.static(X)
        dec = series(md, pre)
        S = 1.0 / _loop_gains(dec, np.eye(4))
        pre = _normalise(pre, S)
        self.matrix = pre.Dv
        return self._set_structure(np.eye(4), pre, series(md, pre))

    def design_info(self) -> dict:
        return {**super().design_info(), "matrix_v_per_kpa": None if self.pre is None else self.pre.Dv.tolist()}


class DynamicDecoupler(PrecompensatedPI):
    """Dynamic decoupler (ideal, simplified or inverted) and diagonal PI loops.

    Parameters
    ----------
    kind : {"ideal", "simplified", "inverted"}
    **kw
        Loop gains and limits, as :class:`PrecompensatedPI`.
    """

    name = "dynamic_decoupler"

    def __init__(self, *, kind="ideal", **kw):
        super().__init__(**kw)
        self.kind = validation.choice("kind", kind, DYNAMIC_KINDS)
        self.name = f"dynamic_{kind}"

    def design(self, model):
        pre, dec = dynamic_precompensator(model, self.dt, self.kind)
        S = 1.0 / _loop_gains(dec, np.eye(4))
        pre = _normalise(pre, S)
        md = discrete_design_model(model, self.dt)
        return self._set_structure(np.eye(4), pre, series(md, pre))

    def design_info(self) -> dict:
        return {**super().design_info(), "decoupler_states": None if self.pre is None else self.pre.n_states}
