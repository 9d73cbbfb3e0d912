"""The simulator's two engines: generated C code (compiled) and NumPy (the fallback and the reference).

Between two controller steps the simulator needs the same things, for every run of a batch:
the D/A converter and the valves' resolution and hysteresis (:mod:`mimo_cmp.plants.actuators`),
the head integrated over the sample by ``n_substeps`` classical Runge-Kutta steps
(:func:`mimo_cmp.plants.head.dynamics`) with the events held, and the sensors' reading at the
next sample. An engine does exactly that, in one call per sample:

* :class:`CompiledEngine` runs C written from the *same* Python functions (the head's equations
  through :func:`mimo_cmp.plants.head.casadi_ops` with NumPy's evaluation order, the actuator and
  sensor models through :func:`mimo_cmp.plants.actuators.casadi_ops`): their CasADi SX graphs are
  written out by :func:`mimo_cmp.codegen.lane_source` as operations on vectors of
  :data:`~mimo_cmp.codegen.LANES` batch members at once (one member's Runge-Kutta stages depend on
  each other and cannot keep a core busy; eight independent members can, in the CPU's vector unit),
  called by a small C loop written here (:data:`DRIVER_C`). There is no second copy of the physics.
  The library is compiled once per machine with the system C compiler, for this CPU
  (``-march=native``), into the cache of :mod:`mimo_cmp.codegen` (no fused multiply-add, so every
  operation rounds as NumPy's does; ``tanh`` and ``exp`` are glibc's vector functions, libmvec,
  where it links, which may differ from the scalar ones by a few ulp). Batches of
  :data:`PAR_MIN` runs or more are split over threads (:func:`engine_threads`); every run is
  computed by one thread and in its own lane, whatever the batch, so a run gives the same bits
  alone, in any batch and on any number of threads;
* :class:`NumpyEngine` evaluates the same functions with NumPy on the whole batch. It is the
  fallback where no compiler is found or compiling fails, and with ``MIMO_CMP_NO_COMPILE=1``.

The compiled engine can also run a controller inside its loop (:meth:`CompiledEngine.run_kernel`),
so that a batch never returns to Python between samples: each lane group then goes through all
its samples on one thread, without a barrier per sample. The only such controller is the paper's
PI (:meth:`mimo_cmp.controllers.pi.IntegralSeparationPI.engine_kernel`); its step is written in C
here by hand (``pi_step``), the same operations in the same order as its NumPy step, and a test
holds the two to the bit (``tests/test_engine.py``). :func:`~mimo_cmp.sim.simulator.simulate`
uses it for batches of :data:`~mimo_cmp.sim.simulator.FUSE_MIN` runs or more (``fuse=``).

:func:`make_engine` chooses; the engine's :meth:`describe` (mode, compiler, library, reason) goes
into ``SimResult.meta["engine"]`` (with the lanes, the ``tanh`` used, the threads and why) and into
the manifests of the studies that time it.
Both engines are tested to agree: the same valve commands replayed open loop give the same
pressures to round-off; closed loops agree to the noise level (a reading that falls on the other
side of an A/D step turns a last-bit difference into a different command).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from mimo_cmp import codegen
from mimo_cmp.plants import actuators as act_mod
from mimo_cmp.plants.head import N_PARAMS, NX, SL_P, casadi_ops, casadi_param_namespace, dynamics, prepare

__all__ = ["EngineSetup", "NumpyEngine", "CompiledEngine", "make_engine", "compiled_library", "engine_mode",
           "engine_threads"]

#: environment variable that forces the NumPy engine (as ``MIMO_CMP_NO_COMPILE=1`` forces every
#: generated function onto CasADi's VM)
NO_COMPILE_ENV = "MIMO_CMP_NO_COMPILE"


@dataclass
class EngineSetup:
    """Everything an engine needs for one :func:`~mimo_cmp.sim.simulator.simulate` call (``n`` samples, ``B`` runs).

    Attributes
    ----------
    heads : list of HeadParams (length B)
    act, sen : ActuatorParams, SensorParams
    x0 : (B, 15) ndarray
        Initial state.
    u0 : (B, 4) ndarray, V
        Bumpless start command (D/A output), applied while ``k < delay``.
    noise : (B, n, 4) ndarray, kPa
        White sensor noise (already scaled by ``noise_std``), run-major: each run's draws are
        contiguous (:func:`~mimo_cmp.sim.simulator.noise_by_run`).
    offset0, span, drift : (B, 4) ndarray
        The runs' sensor errors (:func:`mimo_cmp.plants.actuators.sensor_errors`).
    t : (n,) ndarray, s
    dt : float, s
    n_substeps, delay : int
    ev : EventSchedule
    record_states : bool
    prm : namespace, optional
        ``prepare(heads)``, if the caller has it (the same numbers; saves preparing them again).
    """

    heads: list
    act: object
    sen: object
    x0: np.ndarray
    u0: np.ndarray
    noise: np.ndarray
    offset0: np.ndarray
    span: np.ndarray
    drift: np.ndarray
    t: np.ndarray
    dt: float
    n_substeps: int
    delay: int
    ev: object
    record_states: bool
    prm: object = None


class _Buffers:
    """The records an engine writes (time-major; one extra sample for the reading after the last step)."""

    def __init__(self, s: EngineSetup):
        n, B = s.t.size, s.x0.shape[0]
        self.y = np.empty((n + 1, B, 4))
        self.p = np.empty((n + 1, B, 4))
        self.u = np.empty((n, B, 4))
        self.uv = np.empty((n, B, 4))
        self.x = np.empty((n, B, NX)) if s.record_states else None


def _act_params(act):
    return act.u_min, act.u_max, act_mod.quantizer_step(act.u_min, act.u_max, act.dac_bits), act.deadband, act.hysteresis


def _sen_params(sen):
    return sen.p_min, sen.p_max, act_mod.quantizer_step(sen.p_min, sen.p_max, sen.adc_bits)


class NumpyEngine:
    """The engine in NumPy, vectorised over the batch (the fallback, and the reference of the compiled one).

    :meth:`read` gives the sensors' reading at sample ``k`` from the current state (and records the
    true pressures); :meth:`advance` applies the command of sample ``k`` (``buffers.u[k]``, or the
    bumpless start while ``k < delay``), integrates the head over the sample with the events held
    and reads the sensors at ``k + 1``. Both return the number of readings at the upper rail of the
    measuring range (a saturated sensor).
    """

    mode = "numpy"

    def __init__(self, setup: EngineSetup, reason: str = ""):
        self.s = setup
        self.reason = reason
        self.buf = _Buffers(setup)
        self.prm = prepare(list(setup.heads)) if setup.prm is None else setup.prm
        self.x = np.array(setup.x0, dtype=float, copy=True)
        self.valve = act_mod.Valve(setup.act)
        self.valve.reset(setup.u0)
        self._da = _act_params(setup.act)
        self._sen = _sen_params(setup.sen)
        self._dist = None
        if setup.ev.physical:
            self._dist = SimpleNamespace(valve_scale=None, fill_scale=None, leak=None, pad_volume=None, pad_rate=None)

    def describe(self) -> dict:
        """For manifests: ``{"mode": "numpy", "reason": why not compiled}``."""
        return {"mode": self.mode, "reason": self.reason}

    def read(self, k: int) -> int:
        s, ev = self.s, self.s.ev
        p = self.x[:, SL_P]
        self.buf.p[k] = p
        if self.buf.x is not None and k < s.t.size:
            self.buf.x[k] = self.x
        if k < s.t.size:
            t, noise = s.t[k], s.noise[:, k]
            extra = None if ev.sensor_offset is None else ev.sensor_offset[k]
            if ev.noise_scale is not None:
                noise = noise * ev.noise_scale[k]
        else:  # the reading after the last sample (not recorded by the simulator)
            t, noise, extra = s.t[-1] + s.dt, np.zeros_like(p), None
        offset = act_mod.sensor_offset(s.drift, t, extra)
        p_min, p_max, step = self._sen
        y = act_mod.sensor_reading(p, noise, zero=s.offset0, offset=offset, span=s.span, p_min=p_min, p_max=p_max,
                                   step=step)
        self.buf.y[k] = y
        return int(np.count_nonzero(y >= p_max))

    def advance(self, k: int) -> int:
        s, ev, buf = self.s, self.s.ev, self.buf
        u = buf.u[k - s.delay] if k >= s.delay else s.u0
        if not np.isfinite(u).all():
            raise ValueError("valve command contains NaN or inf")
        u_min, u_max, step, _, _ = self._da
        u_valve = self.valve(act_mod.da_output(u, u_min, u_max, step))
        if ev.stick is not None:
            # a stuck valve keeps what it acted on during the previous sample
            u_valve = np.where(ev.stick[k], buf.uv[k - 1] if k > 0 else s.u0, u_valve)
        buf.uv[k] = u_valve
        dist = self._dist
        if dist is not None:
            if ev.valve_scale is not None:
                dist.valve_scale, dist.fill_scale = ev.valve_scale[k], ev.fill_scale[k]
            if ev.leak is not None:
                dist.leak = ev.leak[k]
            if ev.pad_volume is not None:
                dist.pad_volume = ev.pad_volume[k]
                dist.pad_rate = (ev.pad_volume[k + 1] - ev.pad_volume[k]) / s.dt
        self.x = rk4(self.x, u_valve, self.prm, s.dt / s.n_substeps, s.n_substeps, dist)
        if not np.all(np.isfinite(self.x)):
            raise FloatingPointError(f"plant state became non-finite at t = {s.t[k]:.3f} s")
        return self.read(k + 1)


def rk4(x, u, prm, h, n, dist=None):
    """Integrate the head ``n`` RK4 steps of ``h`` seconds with ``u`` held.

    Parameters
    ----------
    x : (B, 15) ndarray
    u : (B, 4) ndarray, V
    prm : namespace from :func:`~mimo_cmp.plants.head.prepare`
    h : float, s
    n : int
    dist : namespace, optional
        Disturbances held over the ``n h`` seconds (see :func:`~mimo_cmp.plants.head.dynamics`),
        except ``pad_volume``, which is the value at the start and moves at ``pad_rate``.

    Returns
    -------
    (B, 15) ndarray
    """
    h2 = 0.5 * h
    h6 = h / 6.0
    if dist is None or dist.pad_volume is None:
        d1 = d2 = d4 = dist
    for i in range(n):
        if dist is not None and dist.pad_volume is not None:
            v0, rate = dist.pad_volume, dist.pad_rate
            d1 = SimpleNamespace(**{**vars(dist), "pad_volume": v0 + (i * h) * rate})
            d2 = SimpleNamespace(**{**vars(dist), "pad_volume": v0 + (i * h + h2) * rate})
            d4 = SimpleNamespace(**{**vars(dist), "pad_volume": v0 + (i * h + h) * rate})
        k1 = dynamics(x, u, prm, dist=d1)
        k2 = dynamics(x + h2 * k1, u, prm, dist=d2)
        k3 = dynamics(x + h2 * k2, u, prm, dist=d2)
        k4 = dynamics(x + h * k3, u, prm, dist=d4)
        x = x + h6 * (k1 + 2.0 * (k2 + k3) + k4)
    return x


# --------------------------------------------------------------------------------------- generated code
def _casadi_functions():
    """The three CasADi functions of one batch member: valve (D/A, resolution, hysteresis), one RK4 step, sensor."""
    import casadi as ca

    SX = ca.SX
    aops = act_mod.casadi_ops()
    # valve
    u, ueff, uh = SX.sym("u", 4), SX.sym("u_eff", 4), SX.sym("u_h", 4)
    ap = SX.sym("act", 5)  # u_min, u_max, D/A step, deadband, hysteresis
    u_da = act_mod.da_output(u, ap[0], ap[1], ap[2], aops)
    ueff2, uh2 = act_mod.valve_update(u_da, ueff, uh, u_min=ap[0], deadband=ap[3], hysteresis=ap[4], ops=aops)
    f_act = ca.Function("mimo_act", [u, ueff, uh, ap], [ueff2, uh2])
    # one RK4 step, written as rk4() above (the same expressions, the same order)
    x, uv, theta = SX.sym("x", NX), SX.sym("uv", 4), SX.sym("theta", N_PARAMS)
    vs, fs, lk = SX.sym("valve_scale", 4), SX.sym("fill_scale", 4), SX.sym("leak", 4)
    pv1, pv2, pv4, rate = SX.sym("pad1", 4), SX.sym("pad2", 4), SX.sym("pad4", 4), SX.sym("pad_rate", 4)
    h = SX.sym("h")
    prm = casadi_param_namespace(theta)
    hops = casadi_ops(numpy_order=True)

    def dist(pad):
        return SimpleNamespace(valve_scale=vs, fill_scale=fs, leak=lk, pad_volume=pad, pad_rate=rate)

    h2 = 0.5 * h
    h6 = h / 6.0
    k1 = dynamics(x, uv, prm, hops, dist(pv1))
    k2 = dynamics(x + h2 * k1, uv, prm, hops, dist(pv2))
    k3 = dynamics(x + h2 * k2, uv, prm, hops, dist(pv2))
    k4 = dynamics(x + h * k3, uv, prm, hops, dist(pv4))
    x_next = x + h6 * (k1 + 2.0 * (k2 + k3) + k4)
    # (common subexpressions merged: the stages share the disturbed gains; the same values, fewer operations)
    f_rk4 = ca.Function("mimo_rk4", [x, uv, theta, vs, fs, lk, pv1, pv2, pv4, rate, h], [ca.cse(x_next)])
    # sensor
    p, nz, ns, off0, drift, span, evoff = (SX.sym(n, 4) for n in ("p", "noise", "nscale", "off0", "drift", "span",
                                                                    "evoff"))
    t = SX.sym("t")
    sp = SX.sym("sen", 3)  # p_min, p_max, A/D step
    offset = act_mod.sensor_offset(drift, t, evoff)
    y = act_mod.sensor_reading(p, nz * ns, zero=off0, offset=offset, span=span, p_min=sp[0], p_max=sp[1], step=sp[2],
                               ops=aops)
    f_sense = ca.Function("mimo_sense", [p, nz, ns, off0, drift, t, evoff, span, sp], [y])
    return f_act, f_rk4, f_sense


#: The C loop over batch members (hand-written; it gathers the members' numbers into lanes, calls
#: the lane functions written by :func:`mimo_cmp.codegen.lane_source` from the three CasADi
#: functions above, and does nothing else but index the records, hold the events and check for
#: NaN). Lane ``l`` of group ``g`` is member ``g * LANES + l``; the last group is filled up with
#: copies of the last member, whose results are dropped, so a member's numbers never depend on
#: the batch it is in.
DRIVER_C = r"""
@PRELUDE@
@LANES_FN@
#ifdef _OPENMP
#include <omp.h>
#endif

typedef struct {
  long long B, n, n_sub, delay;
  double h, dt;
  double *x, *u_rec, *uv_rec, *p_rec, *y_rec, *x_rec, *u_eff, *u_h;
  const double *u0, *actp, *senp, *noise, *nscale, *off0, *span, *drift, *evoff, *t;
  const unsigned char *stick;
  const double *vscale, *fscale, *leakd, *pad;
  long long bad_member;
  const double *theta_soa;  /* the heads' parameters by lane group: (groups, @NP@, MV_L) */
  long long threads;         /* threads of a batch of PAR_MIN runs or more */
} mimo_ctx;

/* batches at least this large are split over threads (OpenMP, if compiled in): every member is
   computed by one thread alone, so the results do not depend on the number of threads; the groups
   are handed out four at a time, so a thread the machine takes away for a while leaves its share
   to the others instead of holding the whole sample up */
#define PAR_MIN 64

/* 1 where OpenMP is compiled in, else 0 */
int mimo_openmp(void) {
#ifdef _OPENMP
  return 1;
#else
  return 0;
#endif
}

static inline long long member(long long g, int l, long long B) { return g * MV_L + l < B ? g * MV_L + l : B - 1; }

/* the sensors' reading at sample k of the members of group g; returns the readings at the upper rail */
static long long read_group(mimo_ctx* c, long long k, long long g) {
  long long B = c->B, count = 0;
  double P[4 * MV_L], NZ[4 * MV_L], NS[4 * MV_L], OF[4 * MV_L], DR[4 * MV_L], EV[4 * MV_L], SP[4 * MV_L];
  double T[MV_L], SEN[3 * MV_L], Y[4 * MV_L];
  double t = (k < c->n) ? c->t[k] : c->t[c->n - 1] + c->dt;
  for (int l = 0; l < MV_L; ++l) {
    long long b = member(g, l, B), e = (k * B + b) * 4;
    const double *xb = c->x + b * @NX@;
    for (int i = 0; i < 4; ++i) {
      int j = i * MV_L + l;
      P[j] = xb[i];
      NZ[j] = (k < c->n) ? c->noise[(b * c->n + k) * 4 + i] : 0.0;
      NS[j] = (c->nscale && k < c->n) ? c->nscale[e + i] : 1.0;
      OF[j] = c->off0[b * 4 + i];
      DR[j] = c->drift[b * 4 + i];
      EV[j] = (c->evoff && k < c->n) ? c->evoff[e + i] : 0.0;
      SP[j] = c->span[b * 4 + i];
    }
    for (int i = 0; i < 3; ++i) SEN[i * MV_L + l] = c->senp[i];
    T[l] = t;
  }
  const double *in[9] = {P, NZ, NS, OF, DR, T, EV, SP, SEN};
  double *out[1] = {Y};
  mimo_sense_lanes(in, out);
  for (int l = 0; l < MV_L && g * MV_L + l < B; ++l) {
    long long b = g * MV_L + l, e = (k * B + b) * 4;
    const double *xb = c->x + b * @NX@;
    for (int i = 0; i < 4; ++i) {
      c->p_rec[e + i] = xb[i];
      c->y_rec[e + i] = Y[i * MV_L + l];
      count += (Y[i * MV_L + l] >= c->senp[1]);
    }
    if (c->x_rec && k < c->n) memcpy(c->x_rec + (k * B + b) * @NX@, xb, sizeof(double) * @NX@);
  }
  return count;
}

/* the sensors' reading at sample k of every member; returns the readings at the upper rail */
long long mimo_read(mimo_ctx* c, long long k) {
  long long G = (c->B + MV_L - 1) / MV_L, count = 0;
  #pragma omp parallel for schedule(dynamic, 4) if (c->B >= PAR_MIN) num_threads(c->threads) reduction(+:count)
  for (long long g = 0; g < G; ++g) count += read_group(c, k, g);
  return count;
}

/* the valves, the head over sample k and the reading at k + 1 of the members of group g (their commands
   finite); returns 1 if a member's state became non-finite (its reading is then not taken) */
static int advance_group(mimo_ctx* c, long long k, long long g, long long* count) {
  long long B = c->B;
  double UC[4 * MV_L], UE[4 * MV_L], UH[4 * MV_L], AP[5 * MV_L], UE2[4 * MV_L], UH2[4 * MV_L];
  double X[@NX@ * MV_L], XN[@NX@ * MV_L], U[4 * MV_L], VS[4 * MV_L], FS[4 * MV_L], LK[4 * MV_L];
  double P1[4 * MV_L], P2[4 * MV_L], P4[4 * MV_L], R[4 * MV_L], V0[4 * MV_L], H[MV_L];
  double h = c->h, h2 = 0.5 * h;
  /* the valves: D/A converter, resolution, hysteresis */
  for (int l = 0; l < MV_L; ++l) {
    long long b = member(g, l, B);
    const double *u = (k >= c->delay) ? c->u_rec + ((k - c->delay) * B + b) * 4 : c->u0 + b * 4;
    for (int i = 0; i < 4; ++i) {
      UC[i * MV_L + l] = u[i]; UE[i * MV_L + l] = c->u_eff[b * 4 + i]; UH[i * MV_L + l] = c->u_h[b * 4 + i];
    }
    for (int i = 0; i < 5; ++i) AP[i * MV_L + l] = c->actp[i];
  }
  {
    const double *in[4] = {UC, UE, UH, AP};
    double *out[2] = {UE2, UH2};
    mimo_act_lanes(in, out);
  }
  for (int l = 0; l < MV_L; ++l) {
    long long b = member(g, l, B), e = (k * B + b) * 4;
    int real = g * MV_L + l < B;
    for (int i = 0; i < 4; ++i) {
      int j = i * MV_L + l;
      double uv = UH2[j];
      /* a stuck valve keeps what it acted on during the previous sample */
      if (c->stick && c->stick[e + i]) uv = (k > 0) ? c->uv_rec[e - B * 4 + i] : c->u0[b * 4 + i];
      U[j] = uv;
      if (real) { c->u_eff[b * 4 + i] = UE2[j]; c->u_h[b * 4 + i] = UH2[j]; c->uv_rec[e + i] = uv; }
      VS[j] = c->vscale ? c->vscale[e + i] : 1.0;
      FS[j] = c->fscale ? c->fscale[e + i] : 1.0;
      LK[j] = c->leakd ? c->leakd[e + i] : 0.0;
      V0[j] = c->pad ? c->pad[e + i] : 0.0;
      R[j] = c->pad ? (c->pad[e + B * 4 + i] - c->pad[e + i]) / c->dt : 0.0;
    }
    for (int i = 0; i < @NX@; ++i) X[i * MV_L + l] = c->x[b * @NX@ + i];
    H[l] = h;
  }
  /* the head over the sample: n_sub RK4 steps with the events held */
  const double *in[11] = {X, U, c->theta_soa + g * @NP@ * MV_L, VS, FS, LK, P1, P2, P4, R, H};
  double *out[1] = {XN};
  for (long long s = 0; s < c->n_sub; ++s) {
    for (int j = 0; j < 4 * MV_L; ++j) {
      P1[j] = V0[j] + (s * h) * R[j];
      P2[j] = V0[j] + (s * h + h2) * R[j];
      P4[j] = V0[j] + (s * h + h) * R[j];
    }
    mimo_rk4_lanes(in, out);
    memcpy(X, XN, sizeof X);
  }
  int bad_g = 0;
  for (int l = 0; l < MV_L && g * MV_L + l < B; ++l) {
    double *xb = c->x + (g * MV_L + l) * @NX@;
    for (int i = 0; i < @NX@; ++i) {
      xb[i] = X[i * MV_L + l];
      if (!isfinite(xb[i])) bad_g = 1;
    }
  }
  /* the reading at k + 1 */
  if (!bad_g) *count += read_group(c, k + 1, g);
  return bad_g;
}

/* command of sample k to the valves, the head over the sample, the reading at k + 1;
   returns the readings at the upper rail, -2 for a non-finite command, -1 for a non-finite state */
long long mimo_advance(mimo_ctx* c, long long k) {
  long long B = c->B, G = (B + MV_L - 1) / MV_L, count = 0;
  int bad = 0;
  for (long long b = 0; b < B; ++b) {
    const double *u = (k >= c->delay) ? c->u_rec + ((k - c->delay) * B + b) * 4 : c->u0 + b * 4;
    for (int i = 0; i < 4; ++i) if (!isfinite(u[i])) { c->bad_member = b; return -2; }
  }
  #pragma omp parallel for schedule(dynamic, 4) if (B >= PAR_MIN) num_threads(c->threads) reduction(|:bad) \
    reduction(+:count)
  for (long long g = 0; g < G; ++g) bad |= advance_group(c, k, g, &count);
  if (bad) {
    for (long long b = 0; b < B; ++b)
      for (int i = 0; i < @NX@; ++i) if (!isfinite(c->x[b * @NX@ + i])) { c->bad_member = b; return -1; }
  }
  return count;
}

/* The paper's integral-separation PI inside the engine's loop (mimo_cmp.controllers.pi, the same
   operations in the same order as its NumPy step, so the same bits). Arrays (B, 4) unless said. */
typedef struct {
  const double *ref;              /* (n, B, 4) set pressures, kPa */
  double *integ;                  /* integrators, kPa of demand (in: the start, out: the end) */
  const double *kp, *kpki;        /* Kp and Kp Ki dt of every run and chamber */
  double sep, band_abs, vg, u_min, u_max, lo, hi;
  unsigned char *sat, *on;        /* out: the last step's saturated and integrating loops */
  long long *bad;                 /* (groups, 3): first failure of a group (k, kind, member), k = -1 none */
} mimo_pi;

/* NumPy's maximum and minimum: a NaN in either argument is the result */
static inline double np_max(double a, double b) { return (a >= b || a != a) ? a : b; }
static inline double np_min(double a, double b) { return (a <= b || a != a) ? a : b; }

static void pi_step(const mimo_pi* p, mimo_ctx* c, long long k, long long b) {
  const double *y = c->y_rec + (k * c->B + b) * 4, *r = p->ref + (k * c->B + b) * 4;
  double *u = c->u_rec + (k * c->B + b) * 4;
  for (int i = 0; i < 4; ++i) {
    long long j = b * 4 + i;
    double kp = p->kp[j], ri = r[i], ii = p->integ[j];
    double e = ri - y[i];
    double demand = kp * e + ii;
    double band = np_max(p->sep * fabs(ri) / (1.0 + kp), p->band_abs);  /* integral_band */
    int near = fabs(e) <= band, at_hi = demand >= p->hi, at_lo = demand <= p->lo;
    int integrate = near && !((at_hi && e > 0) || (at_lo && e < 0));
    double v = np_min(np_max(demand / p->vg, p->u_min), p->u_max);
    double frozen = ii;
    if (!near) {  /* integral_hold_range */
      double half = (1.0 + kp) * band / p->sep;
      frozen = np_min(np_max(ii, ri - half), ri + half);
    }
    double w = np_min(np_max(ii + p->kpki[j] * e, p->lo), p->hi);
    int sat = at_lo || at_hi;
    if (ri <= 0.0) { integrate = 0; v = p->u_min; frozen = 0.0; sat = 0; }  /* a zone set to 0 vents */
    u[i] = v;
    p->integ[j] = integrate ? w : frozen;
    p->sat[j] = (unsigned char)sat;
    p->on[j] = (unsigned char)integrate;
  }
}

/* samples k0 .. k1 - 1 of the closed loop with the PI, for the lane groups g0 .. g1 - 1: each group goes
   through them on its own (one thread a group, no barrier between samples; from k0 = 0 it first takes its
   reading at sample 0). A group stops at its first non-finite command (kind 2) or state (kind 1) and
   records where in p->bad; returns the number of groups that stopped. */
long long mimo_run_pi(mimo_ctx* c, mimo_pi* p, long long k0, long long k1, long long g0, long long g1) {
  long long B = c->B, stopped = 0;
  #pragma omp parallel for schedule(dynamic, 1) if (B >= PAR_MIN) num_threads(c->threads) reduction(+:stopped)
  for (long long g = g0; g < g1; ++g) {
    long long count = 0, *bad = p->bad + g * 3;
    if (bad[0] >= 0) continue;
    if (k0 == 0) count += read_group(c, 0, g);
    for (long long k = k0; k < k1; ++k) {
      int fail = 0;
      for (int l = 0; l < MV_L && g * MV_L + l < B; ++l) pi_step(p, c, k, g * MV_L + l);
      for (int l = 0; l < MV_L && g * MV_L + l < B && !fail; ++l) {
        long long b = g * MV_L + l;
        const double *u = (k >= c->delay) ? c->u_rec + ((k - c->delay) * B + b) * 4 : c->u0 + b * 4;
        for (int i = 0; i < 4; ++i) if (!isfinite(u[i])) { bad[0] = k; bad[1] = 2; bad[2] = b; fail = 1; break; }
      }
      if (!fail && advance_group(c, k, g, &count)) {
        for (int l = 0; l < MV_L && g * MV_L + l < B && !fail; ++l)
          for (int i = 0; i < @NX@; ++i)
            if (!isfinite(c->x[(g * MV_L + l) * @NX@ + i])) { bad[0] = k; bad[1] = 1; bad[2] = g * MV_L + l; fail = 1; break; }
      }
      if (fail) { stopped += 1; break; }
    }
  }
  return stopped;
}
"""


_DP = ctypes.POINTER(ctypes.c_double)


class _Ctx(ctypes.Structure):
    _fields_ = ([(n, ctypes.c_longlong) for n in ("B", "n", "n_sub", "delay")]
                + [(n, ctypes.c_double) for n in ("h", "dt")]
                + [(n, _DP) for n in ("x", "u_rec", "uv_rec", "p_rec", "y_rec", "x_rec", "u_eff", "u_h")]
                + [(n, _DP) for n in ("u0", "actp", "senp", "noise", "nscale", "off0", "span", "drift",
                                      "evoff", "t")]
                + [("stick", ctypes.POINTER(ctypes.c_ubyte))]
                + [(n, _DP) for n in ("vscale", "fscale", "leakd", "pad")]
                + [("bad_member", ctypes.c_longlong), ("theta_soa", _DP), ("threads", ctypes.c_longlong)])


class _PICtx(ctypes.Structure):
    _fields_ = ([("ref", _DP), ("integ", _DP), ("kp", _DP), ("kpki", _DP)]
                + [(n, ctypes.c_double) for n in ("sep", "band_abs", "vg", "u_min", "u_max", "lo", "hi")]
                + [("sat", ctypes.POINTER(ctypes.c_ubyte)), ("on", ctypes.POINTER(ctypes.c_ubyte)),
                   ("bad", ctypes.POINTER(ctypes.c_longlong))])


@dataclass
class _Library:
    mode: str                 # "compiled" or "numpy"
    reason: str = ""
    path: Path | None = None
    compiler: str | None = None
    compile_time_s: float = 0.0
    cdll: object = None
    openmp: bool = False      # compiled with OpenMP (batches can be split over threads)
    tanh: str = ""            # the lanes' tanh: "libmvec-avx512", "libmvec-avx2", "libmvec-sse" or "libm"
    target: str = ""          # the driver's target flags ("-march=native" where the compiler has it)


_LOCK = threading.Lock()
#: The driver's flags after :data:`mimo_cmp.codegen.DEFAULT_FLAGS` (which keep every operation
#: rounded as NumPy rounds it: no fused multiply-add): C99 with GNU vector extensions, and -O3
#: (measured 20 % faster on the lanes than -O2; it reorders no floating-point operation).
DRIVER_FLAGS = ("-std=gnu99", "-O3")
#: OpenMP for the C loop over batch members (batches of 64 runs or more are split over threads; each
#: run is computed by one thread, so the numbers do not depend on the threads). Without OpenMP the
#: loop runs on one thread.
OPENMP_FLAGS = ("-fopenmp",)
#: environment variable with the number of threads of the compiled engine (a positive integer);
#: unset: :func:`engine_threads` chooses.
THREADS_ENV = "MIMO_CMP_THREADS"
#: batches of at least this many runs are split over threads (the C code's ``PAR_MIN``)
PAR_MIN = 64


def engine_mode() -> str:
    """``"compiled"`` if the compiled engine is available on this machine (compiling it if needed), else ``"numpy"``."""
    return compiled_library().mode


@functools.lru_cache(maxsize=1)
def _sources():
    """The engine's C: the driver with the three lane functions written from the CasADi functions."""
    f_act, f_rk4, f_sense = _casadi_functions()
    lanes = "".join(codegen.lane_source(f, f"{f.name()}_lanes") for f in (f_act, f_rk4, f_sense))
    driver = DRIVER_C.replace("@PRELUDE@", codegen.LANE_PRELUDE_C).replace("@LANES_FN@", lanes)
    for k, v in {"@NX@": NX, "@NP@": N_PARAMS, "@LANES@": codegen.LANES}.items():
        driver = driver.replace(k, str(v))
    return driver


def compiled_library() -> _Library:
    """The engine's shared library (compiled once per machine into the codegen cache), or why there is none.

    Never raises: where no compiler is found (or ``MIMO_CMP_NO_COMPILE=1``), or generating,
    compiling or loading fails, the result has ``mode == "numpy"`` and says why.
    """
    with _LOCK:
        return _compiled_library()


@functools.lru_cache(maxsize=2)
def _cached_library(cc, disabled):
    if disabled or cc is None:
        return _Library("numpy", reason="compiling disabled (MIMO_CMP_NO_COMPILE)" if disabled
                        else "no C compiler found")
    import casadi as ca

    t0 = time.perf_counter()
    try:
        driver = _sources()
        flags = (*codegen.DEFAULT_FLAGS, *DRIVER_FLAGS)
        native, target = _native_target(cc)
        key = hashlib.sha256("\n".join([driver, cc, " ".join((*flags, *native)), target, ca.__version__]).encode()
                             ).hexdigest()[:20]
        folder = codegen.cache_dir() / f"engine_{key}"
        lib = folder / "libmimo_engine.so"
        compile_time = 0.0
        if not lib.is_file():
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory() as tmp:
                src = Path(tmp) / "mimo_engine.c"
                src.write_text(driver)
                tmp_lib = folder / f".libmimo_engine.{os.getpid()}.so"

                def build(omp, mvec):
                    cmd = [cc, *flags, *native, *omp, *(("-DMV_MVEC",) if mvec else ()), str(src), "-o",
                           str(tmp_lib), *(("-lmvec",) if mvec else ()), "-lm"]
                    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
                    if proc.returncode != 0:
                        return f"{Path(cc).name} failed: {proc.stderr.strip()[-400:]}"
                    try:  # a shared library links with undefined symbols (an older libmvec): load it to know
                        ctypes.CDLL(str(tmp_lib))
                    except OSError as exc:
                        return f"the library does not load: {exc}"
                    return ""

                # with OpenMP if the compiler has it (threads over lane groups), and glibc's vector
                # tanh if the C library has it; else without, one after the other
                err = "not built"
                for omp, mvec in ((OPENMP_FLAGS, True), (OPENMP_FLAGS, False), ((), True), ((), False)):
                    err = build(omp, mvec)
                    if not err:
                        break
                if err:
                    raise RuntimeError(err)
                os.replace(tmp_lib, lib)  # atomic: parallel workers never load a half-written library
            compile_time = time.perf_counter() - t0
        cdll = ctypes.CDLL(str(lib))
        for name in ("mimo_read", "mimo_advance"):
            fn = getattr(cdll, name)
            fn.argtypes = [ctypes.POINTER(_Ctx), ctypes.c_longlong]
            fn.restype = ctypes.c_longlong
        cdll.mimo_run_pi.argtypes = [ctypes.POINTER(_Ctx), ctypes.POINTER(_PICtx), *(ctypes.c_longlong,) * 4]
        cdll.mimo_run_pi.restype = ctypes.c_longlong
        cdll.mimo_openmp.restype = ctypes.c_int
        cdll.mv_tanh_kind.restype = ctypes.c_char_p
        tanh = cdll.mv_tanh_kind().decode()
        return _Library("compiled", path=lib, compiler=cc, compile_time_s=compile_time, cdll=cdll,
                        openmp=bool(cdll.mimo_openmp()),
                        tanh=tanh, target=" ".join(native))
    except Exception as exc:  # noqa: BLE001 - any failure falls back to NumPy, and says why
        return _Library("numpy", reason=f"compilation failed ({type(exc).__name__}: {exc})", compiler=cc)


@functools.lru_cache(maxsize=4)
def _native_target(cc):
    """``(("-march=native",), what it means on this CPU)`` where the compiler takes it, else ``((), "")``.

    The lanes are compiled for this machine's vector unit; the cache key holds what ``-march=native``
    resolves to, so a cache folder shared by different CPUs never loads a library built for another.
    """
    try:
        proc = subprocess.run([cc, "-march=native", "-Q", "--help=target"], capture_output=True, text=True,
                              timeout=60)
    except (OSError, subprocess.SubprocessError):
        return (), ""
    if proc.returncode != 0 or not proc.stdout.strip():
        return (), ""
    return ("-march=native",), hashlib.sha256(proc.stdout.encode()).hexdigest()


def _compiled_library():
    disabled = os.environ.get(NO_COMPILE_ENV, "").strip() not in ("", "0")
    return _cached_library(None if disabled else codegen.compiler(), disabled)


def _ptr(a, kind=ctypes.c_double):
    return None if a is None else a.ctypes.data_as(ctypes.POINTER(kind))


def _c(a, dtype=float):
    return None if a is None else np.ascontiguousarray(a, dtype=dtype)


class CompiledEngine:
    """The engine in generated C (one call per sample for the whole batch); see the module docstring."""

    mode = "compiled"

    def __init__(self, setup: EngineSetup, lib: _Library):
        s, ev = setup, setup.ev
        self.s, self.lib = s, lib
        self.buf = _Buffers(s)
        B = s.x0.shape[0]
        from mimo_cmp.plants.head import param_matrix

        # everything the C code reads, kept alive (and contiguous) as attributes
        self._x = np.array(s.x0, dtype=float, order="C", copy=True)
        self._u_eff = np.array(s.u0, dtype=float, order="C", copy=True)
        self._u_h = self._u_eff.copy()
        self._u0 = _c(s.u0)
        theta = param_matrix(s.heads, s.prm)
        # by lane group (groups, N_PARAMS, LANES), the last group filled up with the last head
        L = codegen.LANES
        G = -(-B // L)
        padded = theta[np.minimum(np.arange(G * L), B - 1)]
        self._theta_soa = np.ascontiguousarray(padded.reshape(G, L, N_PARAMS).transpose(0, 2, 1))
        self._actp = np.array(_act_params(s.act), dtype=float)
        self._senp = np.array(_sen_params(s.sen), dtype=float)
        self._noise = _c(s.noise)
        self._off0, self._span, self._drift = _c(s.offset0), _c(s.span), _c(s.drift)
        self._t = _c(s.t)
        self._nscale, self._evoff = _c(ev.noise_scale), _c(ev.sensor_offset)
        self._stick = _c(ev.stick, np.uint8)
        self._vscale, self._fscale = _c(ev.valve_scale), _c(ev.fill_scale)
        self._leakd, self._pad = _c(ev.leak), _c(ev.pad_volume)
        b = self.buf
        self.ctx = _Ctx(B=B, n=s.t.size, n_sub=s.n_substeps, delay=s.delay, h=s.dt / s.n_substeps, dt=s.dt,
                        x=_ptr(self._x), u_rec=_ptr(b.u), uv_rec=_ptr(b.uv), p_rec=_ptr(b.p), y_rec=_ptr(b.y),
                        x_rec=_ptr(b.x), u_eff=_ptr(self._u_eff), u_h=_ptr(self._u_h), u0=_ptr(self._u0),
                        actp=_ptr(self._actp), senp=_ptr(self._senp),
                        noise=_ptr(self._noise), nscale=_ptr(self._nscale), off0=_ptr(self._off0),
                        span=_ptr(self._span), drift=_ptr(self._drift), evoff=_ptr(self._evoff), t=_ptr(self._t),
                        stick=_ptr(self._stick, ctypes.c_ubyte), vscale=_ptr(self._vscale),
                        fscale=_ptr(self._fscale), leakd=_ptr(self._leakd), pad=_ptr(self._pad), bad_member=-1,
                        theta_soa=_ptr(self._theta_soa))
        self.ctx.threads, self.threads_reason = engine_threads(B, lib.openmp)
        self._ref = ctypes.byref(self.ctx)
        self._read = lib.cdll.mimo_read
        self._advance = lib.cdll.mimo_advance

    @property
    def x(self):
        return self._x

    def describe(self) -> dict:
        """For manifests: mode, compiler, library, compile time."""
        return {"mode": self.mode, "compiler": self.lib.compiler, "library": str(self.lib.path),
                "threads": int(self.ctx.threads), "threads_reason": self.threads_reason, "lanes": codegen.LANES,
                "tanh": self.lib.tanh,
                "target": self.lib.target, "reason": ""}

    def read(self, k: int) -> int:
        return self._read(self._ref, k)

    @property
    def groups(self) -> int:
        """Lane groups of the batch: runs ``8 g .. 8 g + 7`` form group ``g`` (:data:`~mimo_cmp.codegen.LANES`)."""
        return -(-int(self.ctx.B) // codegen.LANES)

    def run_kernel(self, kernel, k0: int, k1: int, groups=None) -> None:
        """Samples ``k0 .. k1 - 1`` of the closed loop with a controller run inside the C loop.

        Releases the GIL while it runs (ctypes), so a caller may draw the next groups' noise meanwhile.

        Parameters
        ----------
        kernel : PIKernel
            The controller's state and constants
            (:meth:`~mimo_cmp.controllers.pi.IntegralSeparationPI.engine_kernel`); its integrators and
            last-step flags are updated in place.
        k0, k1 : int
            The samples. From ``k0 = 0`` each group takes its reading at sample 0 first (do not call
            :meth:`read`); later calls continue where the previous one for the same groups ended.
        groups : (int, int), optional
            Lane groups ``g0 .. g1 - 1`` only (default: all, :attr:`groups`); their runs' noise must be
            drawn, the other runs' is not read.

        Raises
        ------
        ValueError, FloatingPointError
            As :meth:`advance`, at the first sample where a run's command or state is not finite (call
            :meth:`raise_kernel_failure` after the last call when calls ran in threads).
        """
        pc = getattr(self, "_pi_ctx", None)
        if pc is None or pc[0] is not kernel:
            bad = np.full((self.groups, 3), -1, dtype=np.int64)
            ctx = _PICtx(ref=_ptr(kernel.ref), integ=_ptr(kernel.integ), kp=_ptr(kernel.kp), kpki=_ptr(kernel.kpki),
                         sep=kernel.sep, band_abs=kernel.band_abs, vg=kernel.vg, u_min=kernel.u_min,
                         u_max=kernel.u_max, lo=kernel.lo, hi=kernel.hi, sat=_ptr(kernel.sat, ctypes.c_ubyte),
                         on=_ptr(kernel.on, ctypes.c_ubyte), bad=_ptr(bad, ctypes.c_longlong))
            pc = self._pi_ctx = (kernel, ctx, bad)
        g0, g1 = (0, self.groups) if groups is None else groups
        if not (0 <= g0 <= g1 <= self.groups):
            raise ValueError(f"groups must lie in [0, {self.groups}], got {groups}")
        if self.lib.cdll.mimo_run_pi(self._ref, ctypes.byref(pc[1]), k0, k1, g0, g1) and groups is None:
            self.raise_kernel_failure()

    def raise_kernel_failure(self) -> None:
        """Raise what the Python loop would have raised for the earliest failure of :meth:`run_kernel`, if any."""
        pc = getattr(self, "_pi_ctx", None)
        if pc is None:
            return
        bad = pc[2]
        failed = bad[bad[:, 0] >= 0]
        if not failed.size:
            return
        k, kind, b = failed[np.lexsort((failed[:, 2], -failed[:, 1], failed[:, 0]))[0]]
        if kind == 2:
            raise ValueError("valve command contains NaN or inf")
        raise FloatingPointError(f"plant state became non-finite at t = {self.s.t[k]:.3f} s (run {b} of the batch)")

    def advance(self, k: int) -> int:
        r = self._advance(self._ref, k)
        if r < 0:
            if r == -2:
                raise ValueError("valve command contains NaN or inf")
            raise FloatingPointError(f"plant state became non-finite at t = {self.s.t[k]:.3f} s "
                                     f"(run {self.ctx.bad_member} of the batch)")
        return r


def engine_threads(batch: int, openmp: bool = True) -> tuple[int, str]:
    """Threads the compiled engine uses for a batch, and why (for the manifest).

    Every run is computed by one thread alone, so the numbers never depend on this choice; only
    the wall time does. In order: no OpenMP or a batch below :data:`PAR_MIN` runs: 1;
    ``MIMO_CMP_THREADS``; ``OMP_NUM_THREADS`` (joblib's workers get ``cpu_count // n_jobs``);
    else the CPUs this process may use that the one-minute load average leaves free, counting
    this process as one of the load (a shared machine gets 1: two threads contending with other
    work for a core cost more in barriers than they gain).

    Parameters
    ----------
    batch : int
        Runs in the batch.
    openmp : bool
        Whether the engine was compiled with OpenMP.

    Returns
    -------
    threads : int
    reason : str

    Raises
    ------
    ValueError
        ``MIMO_CMP_THREADS`` set to something other than a positive integer.
    """
    env = os.environ.get(THREADS_ENV, "").strip()
    if env and not (env.isdigit() and int(env) > 0):
        raise ValueError(f"{THREADS_ENV} must be a positive integer, got {env!r}")
    if not openmp:
        return 1, "compiled without OpenMP"
    if batch < PAR_MIN:
        return 1, f"batch of {batch} runs (< {PAR_MIN})"
    if env:
        return int(env), THREADS_ENV
    omp = os.environ.get("OMP_NUM_THREADS", "").strip().split(",")[0]
    if omp.isdigit() and int(omp) > 0:
        return int(omp), "OMP_NUM_THREADS"
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        return 1, "no load average"
    n = max(1, min(cpus, int(cpus - max(load - 1.0, 0.0) + 0.5)))
    return n, f"auto: {cpus} CPUs, load {load:.2f}"


def make_engine(setup: EngineSetup, engine: str = "auto"):
    """The engine for one simulation.

    Parameters
    ----------
    setup : EngineSetup
    engine : {"auto", "compiled", "numpy"}
        ``"auto"``: compiled where available, else NumPy (the reason is recorded); ``"compiled"``:
        raise ``RuntimeError`` if it is not available; ``"numpy"``: the reference path.
    """
    if engine == "numpy":
        return NumpyEngine(setup, reason="asked for")
    lib = compiled_library()
    if lib.mode != "compiled":
        if engine == "compiled":
            raise RuntimeError(f"the compiled engine is not available: {lib.reason}")
        return NumpyEngine(setup, reason=lib.reason)
    return CompiledEngine(setup, lib)
