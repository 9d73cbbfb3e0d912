r"""Compiled kernels of the real-time NMPC's step: hand-written C that calls SciPy's BLAS and LAPACK, or NumPy.

With move blocking (the default, :mod:`~mimo_cmp.controllers.mpc.rti`) the real-time NMPC's step is small dense
linear algebra on about 30 commands: a few hundred thousand multiply-adds, and on the order of a hundred NumPy
calls of a few microseconds each, which cost more than the arithmetic. Three C functions, compiled once per
machine (:func:`mimo_cmp.codegen.compile_source`) and calling the routines of ``scipy.linalg.cython_blas`` /
``cython_lapack`` (:func:`mimo_cmp.codegen.blas_pointer`: the same library as ``scipy.linalg.blas``), take
those calls into one each:

* :func:`condenser`: the stages' additive rows and the condensing recursion (one ``dgemm`` per stage: the
  calls of the NumPy loop :func:`condense_numpy`; the additive rows' small sums in another order, so the same
  numbers to rounding);
* :func:`preparer`: from the condensed sensitivities to DAQP's least-distance problem (output sensitivities,
  ``dsyrk``, ``dpotrf``, ``dtrtri``, the gradient, ``dtrmm`` and ``dgemm`` for ``R^{-1}``-products, the rows of
  ``M`` and the bounds' affine maps): the NumPy path's numbers to rounding (summed in another order, about
  1e-14; ``tests/test_rti.py``);
* :func:`finisher`: after the QP, the plan, its limits, the full step along the trajectory, the shift by one
  sample and the shifted active set.

Without a compiler (or with ``MIMO_CMP_NO_COMPILE=1``) each returns ``None`` and the controller runs NumPy;
``design_info()["condensing"]`` says which. The two paths agree to rounding; over a long closed loop with
active constraints such differences can grow into visibly different commands (a constraint met within the
solver's tolerance one sample earlier or later), as between any two orders of summation, so a run's numbers
belong to its path (the manifests record it).

The recursion, with ``St[j]`` the transposed sensitivity of the state ``X_j`` to the QP's parameters
``[dx0; dd; 1; Z]`` (``(w, nx)``; ``Z`` the blocks' commands)::

    St[j + 1] = 0, then  St[j + 1][nx:cu] = E_j,  St[j + 1][cu + 4 b_j : cu + 4 b_j + 4] = B_j'
    St[j + 1][:k_j] += St[j][:k_j] A_j'                        (j = 0 .. N - 1)

with ``E_j`` the additive rows ``[dd; 1]`` of stage ``j`` (``B_j'`` for the input disturbance model, else 0; the
multiple-shooting gap ``Fx_j - Xb_{j+1} - B_j Ub_j``), ``b_j`` the block of sample ``j`` and ``k_j`` the rows
in use at that stage (up to those of ``Z_{b_j}``). ``A_j`` and ``B_j`` are read in place from the stage
Jacobians ``[A_j B_j]`` (``(N, nx, nx + 4)``, any row stride).
"""

from __future__ import annotations

import ctypes
import functools

import numpy as np

__all__ = ["CONDENSE_C", "PREPARE_ARRAYS", "condenser", "condense_numpy", "finisher", "linear_stepper",
           "osqp_candidate", "osqp_stepper", "preparer"]

#: The kernel's C (compiled with :data:`mimo_cmp.codegen.DEFAULT_FLAGS`: no contraction to fused multiply-adds,
#: though only copies are done here; the products are BLAS's).
CONDENSE_C = r"""
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <string.h>
#include <time.h>

typedef void (*dgemm_t)(char *, char *, int *, int *, int *, double *, double *, int *, double *, int *,
                        double *, double *, int *);

/* St: (N + 1, w, nx) C order. jac: the stage Jacobians, A_j[r][c] = jac[j sj + r lda + c] (c < nx) and
   B_j[r][c] = jac[j sj + r lda + nx + c] (c < 4). Fx (N, nx), Xb (N + 1, nx), Ub (N, 4): the stages' next states,
   the trajectory and its commands, C order; the additive rows E_j = [B_j' (input disturbance) or 0; the gap
   Fx_j - Xb_{j+1} - B_j Ub_j] are written here. */
int mimo_rti_condense(int N, int nx, int w, int cu, const int *k, const int *blk, const double *jac, int sj,
                      int lda, const double *Fx, const double *Xb, const double *Ub, int input, double *St,
                      void *gemm_ptr)
{
    dgemm_t gemm = (dgemm_t) gemm_ptr;
    const size_t sw = (size_t) w * (size_t) nx;
    memset(St + sw, 0, sizeof(double) * sw * (size_t) N);
    for (int j = 0; j < N; ++j) {
        double *nxt = St + (size_t) (j + 1) * sw;
        const double *Bj = jac + (size_t) j * (size_t) sj + nx;
        double *gap = nxt + (size_t) (nx + 4) * (size_t) nx;
        for (int c = 0; c < nx; ++c) {
            double s = 0.0;
            for (int r = 0; r < 4; ++r)
                s += Bj[(size_t) c * (size_t) lda + r] * Ub[j * 4 + r];
            gap[c] = (Fx[(size_t) j * nx + c] - Xb[(size_t) (j + 1) * nx + c]) - s;
        }
        double *rows = nxt + (size_t) (cu + 4 * blk[j]) * (size_t) nx;
        double *dd = nxt + (size_t) nx * (size_t) nx;
        for (int r = 0; r < 4; ++r)
            for (int c = 0; c < nx; ++c) {
                rows[r * nx + c] = Bj[(size_t) c * (size_t) lda + r];
                if (input)
                    dd[r * nx + c] = Bj[(size_t) c * (size_t) lda + r];
            }
    }
    /* in Fortran order St[j + 1]' (nx x k_j) = A_j St[j]' + St[j + 1]': A_j is the transpose of the
       column-major (nx x nx, leading dimension lda) matrix at jac + j sj */
    char ta = 'T', tb = 'N';
    double one = 1.0;
    int n = nx, ld = lda;
    for (int j = 0; j < N; ++j) {
        int kj = k[j];
        gemm(&ta, &tb, &n, &kj, &n, &one, (double *) (jac + (size_t) j * (size_t) sj), &ld, St + (size_t) j * sw,
             &n, &one, St + (size_t) (j + 1) * sw, &n);
    }
    return 0;
}

/* ---- the rest of the preparation (blocked, C = [I 0]): condensed QP -> DAQP's least-distance form ---- */
typedef void (*dsyrk_t)(char *, char *, int *, int *, double *, double *, int *, double *, double *, int *);
typedef void (*dpotrf_t)(char *, int *, double *, int *, int *);
typedef void (*dtrtri_t)(char *, char *, int *, double *, int *, int *);
typedef void (*dtrmm_t)(char *, char *, char *, char *, int *, int *, double *, double *, int *, double *, int *);

/* the least-distance rows' structure on a matrix of `cols` columns (row stride ld): from the commands' rows a
   (nU, stride lda) and the outputs' rows y (nY = 4 N, stride ldy), the bounds' rows a, the rate rows a_i - a_{i-4}
   (a_i for the first 4), the output rows y, the wall rows y_{4j+i} - y_{4j+i+1} twice (upper and lower limits) */
static void rows(double *dst, int ld, int cols, const double *a, int lda, const double *y, int ldy, int nU, int N,
                 int orate, int op, int odh, int odl)
{
    for (int i = 0; i < nU; ++i) {
        const double *ai = a + (size_t) i * lda, *bi = i < 4 ? ai : a + (size_t) (i - 4) * lda;
        double *row = dst + (size_t) i * ld, *rate = dst + (size_t) (orate + i) * ld;
        for (int c = 0; c < cols; ++c) {
            row[c] = ai[c];
            rate[c] = i < 4 ? ai[c] : ai[c] - bi[c];
        }
    }
    for (int r = 0; r < 4 * N; ++r)
        memcpy(dst + (size_t) (op + r) * ld, y + (size_t) r * ldy, sizeof(double) * (size_t) cols);
    for (int j = 0; j < N; ++j)
        for (int i = 0; i < 3; ++i) {
            double *hi = dst + (size_t) (odh + 3 * j + i) * ld, *lo = dst + (size_t) (odl + 3 * j + i) * ld;
            const double *yi = y + (size_t) (4 * j + i) * ldy;
            for (int c = 0; c < cols; ++c)
                hi[c] = lo[c] = yi[c] - yi[c + ldy];
        }
}

/* row-major C (M x Nc) = alpha op(A) op(B) + beta C, by the column-major dgemm on the transposes */
static void mm(dgemm_t g, char ta, char tb, int M, int Nc, int K, double alpha, const double *A, int lda,
               const double *B, int ldb, double beta, double *C, int ldc)
{
    g(&tb, &ta, &Nc, &M, &K, &alpha, (double *) B, &ldb, (double *) A, &lda, &beta, C, &ldc);
}

/* d: N, nx, w, nU, K, m, n, nY, rate, p, dp_hi, dp_lo, n_inf, nUf (row offsets of the least-distance rows).
   p: the arrays (mimo_cmp.controllers.mpc.kernels.PREPARE_ARRAYS order), row-major. Returns 0, or 1 (the
   Hessian is not positive definite), 2 (its factor is singular). */
int mimo_rti_prepare(const int *d, double **p, const int *inf_rows, void **fn)
{
    dgemm_t gemm = (dgemm_t) fn[0];
    dsyrk_t syrk = (dsyrk_t) fn[1];
    dpotrf_t potrf = (dpotrf_t) fn[2];
    dtrtri_t trtri = (dtrtri_t) fn[3];
    dtrmm_t trmm = (dtrmm_t) fn[4];
    const int N = d[0], nx = d[1], w = d[2], nU = d[3], K = d[4], m = d[5], n = d[6], nY = d[7];
    const int orate = d[8], op = d[9], odh = d[10], odl = d[11], ninf = d[12], nUf = d[13];
    const int ne = nx + 4, c1 = nx + 4, cu = nx + 5, R = nU + 2 * m, kc = 1 + ne;
    const double *St = p[0], *Xb = p[1], *db = p[2], *up = p[3], *Cd = p[4], *yoff = p[5], *sq = p[6],
                 *q2 = p[7], *HUc = p[8], *TuT = p[9], *rb2 = p[10], *tm0 = p[11], *tMd = p[12], *DmS = p[13],
                 *rbMd = p[14], *Grc = p[15], *MsvS = p[16], *tmpl = p[17], *infv = p[18];
    double *M = p[19], *c0 = p[20], *Cp = p[21], *RUi = p[22], *wk = p[23];
    double *Sy = wk; wk += (size_t) nY * w;
    double *Gs = wk; wk += (size_t) nY * nU;
    double *GQ = wk; wk += (size_t) nY * nU;
    double *HU = wk; wk += (size_t) nU * nU;
    double *g = wk; wk += (size_t) nU * K;
    double *V = wk; wk += (size_t) nU * K;
    double *RV = wk; wk += (size_t) nU * K;
    double *PV = wk; wk += (size_t) nY * K;
    double *Yc = wk; wk += (size_t) nY * kc;
    double *P = wk; wk += (size_t) nY * nU;
    double *MV = wk; wk += (size_t) m * K;
    double *tr = wk;
    int info = 0;
    /* outputs per unit [dx0; dd; 1; Z]: Sy[4j + i][c] = St[j + 1][c][i], the disturbance's direct term added */
    for (int j = 0; j < N; ++j)
        for (int i = 0; i < 4; ++i) {
            double *row = Sy + (size_t) (4 * j + i) * w;
            const double *src = St + (size_t) (j + 1) * w * nx + i;
            for (int c = 0; c < w; ++c)
                row[c] = src[(size_t) c * nx];
            for (int l = 0; l < 4; ++l)
                row[nx + l] += Cd[i * 4 + l];
        }
    /* Yc = [y0c, Fe]: the predicted outputs along the trajectory, and per unit [dx0; dd] */
    double cdb[4];
    for (int i = 0; i < 4; ++i) {
        double s = 0.0;
        for (int l = 0; l < 4; ++l)
            s += Cd[i * 4 + l] * db[l];
        cdb[i] = s + yoff[i];
    }
    for (int r = 0; r < nY; ++r) {
        const double *row = Sy + (size_t) r * w;
        double *yc = Yc + (size_t) r * kc;
        yc[0] = (Xb[(size_t) (r / 4 + 1) * nx + r % 4] + cdb[r % 4]) + row[c1];
        for (int l = 0; l < ne; ++l)
            yc[1 + l] = row[l];
        for (int c = 0; c < nU; ++c) {
            const double gy = row[cu + c];
            Gs[(size_t) r * nU + c] = gy * sq[r];
            GQ[(size_t) r * nU + c] = q2[r] * gy;
        }
    }
    /* Hessian (upper, column-major) 2 Gy' Q Gy + const; Cholesky; triangular inverse */
    memcpy(HU, HUc, sizeof(double) * (size_t) nU * nU);
    {
        char uplo = 'U', tn = 'N', diag = 'N';
        double two = 2.0, one = 1.0;
        int nn = nU, kk = nY;
        syrk(&uplo, &tn, &nn, &kk, &two, Gs, &nn, &one, HU, &nn);
        potrf(&uplo, &nn, HU, &nn, &info);
        if (info != 0)
            return 1;
        trtri(&uplo, &diag, &nn, HU, &nn, &info);
        if (info != 0)
            return 2;
    }
    for (int i = 0; i < nU; ++i)
        for (int c = 0; c < nU; ++c)
            RUi[(size_t) i * nU + c] = i <= c ? HU[i + (size_t) c * nU] : 0.0;
    /* gradient, per unit [1, dx0, dd, r]: g[:, :kc] = GQ' Yc, then the command target's and u_prev's terms */
    mm(gemm, 'T', 'N', nU, kc, nY, 1.0, GQ, nU, Yc, kc, 0.0, g, K);
    for (int s = 0; s < nUf; ++s) {
        double t = 0.0;
        for (int l = 0; l < 4; ++l)
            t += tMd[(size_t) s * 4 + l] * db[l];
        tr[s] = rb2[s] * (tm0[s] + t);
    }
    for (int c = 0; c < nU; ++c) {
        double a = 0.0, b = 0.0;
        for (int s = 0; s < nUf; ++s)
            a += TuT[(size_t) c * nUf + s] * tr[s];
        for (int l = 0; l < 4; ++l)
            b += DmS[c * 4 + l] * up[l];
        double *gc = g + (size_t) c * K;
        gc[0] = (gc[0] - a) - b;
        for (int l = 0; l < 4; ++l)
            gc[1 + nx + l] -= rbMd[c * 4 + l];
        for (int i = 0; i < 4; ++i) {
            double t = 0.0;
            for (int j = 0; j < N; ++j)
                t += GQ[(size_t) (4 * j + i) * nU + c];
            gc[kc + i] = Grc[c * 4 + i] - t;
        }
    }
    /* V = RUi' g, RV = RUi V, P = Gy RUi (the output rows of M), PV = P V: the triangular products by dtrmm on
       the factor's upper triangle (column-major in HU; the row-major arrays are the transposes) */
    {
        char L = 'L', Rs = 'R', U = 'U', Nt = 'N', T = 'T';
        double one = 1.0;
        int nn = nU, kk = K, yy = nY;
        memcpy(V, g, sizeof(double) * (size_t) nU * K);
        trmm(&Rs, &U, &Nt, &Nt, &kk, &nn, &one, HU, &nn, V, &kk);     /* V' := V' RUi */
        memcpy(RV, V, sizeof(double) * (size_t) nU * K);
        trmm(&Rs, &U, &T, &Nt, &kk, &nn, &one, HU, &nn, RV, &kk);    /* RV' := V' RUi' */
        for (int r = 0; r < nY; ++r)
            memcpy(P + (size_t) r * nU, Sy + (size_t) r * w + cu, sizeof(double) * nU);
        trmm(&L, &U, &T, &Nt, &nn, &yy, &one, HU, &nn, P, &nn);      /* P' := RUi' Gy' */
    }
    mm(gemm, 'N', 'N', nY, K, nU, 1.0, P, nU, V, K, 0.0, PV, K);
    /* M (its first nU columns; the slacks' are constant), and M v per unit [1, dx0, dd, r] (the output rows'
       own values moved to the bounds; the slacks' bound rows zero) */
    rows(M, n, nU, RUi, nU, P, nU, nU, N, orate, op, odh, odl);
    for (int r = 0; r < nY; ++r)
        for (int k = 0; k < kc; ++k)
            PV[(size_t) r * K + k] -= Yc[(size_t) r * kc + k];
    rows(MV, K, K, RV, K, PV, K, nU, N, orate, op, odh, odl);
    memset(MV + (size_t) nU * K, 0, sizeof(double) * (size_t) (n - nU) * K);
    for (int r = 0; r < m; ++r)
        MV[(size_t) r * K] += MsvS[r];
    /* [v; du; dl] = the constant bounds + M v, per unit [1, dx0, dd, r]: c0 (column 1), Cp (the rest) */
    for (int r = 0; r < nU; ++r) {  /* v */
        const double *src = V + (size_t) r * K;
        c0[r] = src[0];
        memcpy(Cp + (size_t) r * (K - 1), src + 1, sizeof(double) * (K - 1));
    }
    for (int half = 0; half < 2; ++half)  /* du, then dl: the constant bounds + M v */
        for (int rr = 0; rr < m; ++rr) {
            const int r = nU + half * m + rr;
            const double *src = MV + (size_t) rr * K, *t = tmpl + (size_t) r * K;
            double *cp = Cp + (size_t) r * (K - 1);
            double v0 = t[0] + src[0];
            if (rr >= orate && rr < orate + 4)
                v0 += up[rr - orate];
            c0[r] = v0;
            for (int k = 1; k < K; ++k)
                cp[k - 1] = t[k] + src[k];
        }
    for (int q = 0; q < ninf; ++q) {
        int r = inf_rows[q];
        c0[r] = infv[q];
        memset(Cp + (size_t) r * (K - 1), 0, sizeof(double) * (K - 1));
    }
    return 0;
}

/* ---- after the QP: the plan, its limits, the full step along the trajectory and the shift by one sample ----
   d: nU, n_slack, N, nx, w, m (rows), ne (the estimate's change), nb (blocks). lim: u_min, u_max, du_max, tol.
   z = RUi (wsol[:nU] - vU) (its blocks' commands); if the plan breaks a command or rate limit by more than tol
   (or is not finite) returns 1 and writes nothing; else U (N x 4) = each block's command over its samples,
   X = Xb + St' [xi; 1; z] shifted by one sample into Xb (the last stage repeated), Ub likewise from U, sense[i] =
   the DAQP state of row shift[i] (1 active, 3 active at the lower bound), out[0] = the largest slack (>= 0). */
int mimo_rti_finish(const int *d, const double *wsol, const double *vU, const double *RUi, const double *vS,
                    double sigma, const double *xi, const double *St, double *Xb, double *Ub, const double *lam,
                    const int *shift, const int *blk, const double *u_prev, const double *lim, double *U,
                    int *sense, double *out, double *p)
{
    const int nU = d[0], ns = d[1], N = d[2], nx = d[3], w = d[4], m = d[5], ne = d[6], nb = d[7];
    double *z = p + ne + 1;
    for (int c = 0; c < nU; ++c) {
        double s = 0.0;
        const double *row = RUi + (size_t) c * nU;
        for (int k = 0; k < nU; ++k)
            s += row[k] * (wsol[k] - vU[k]);
        z[c] = s;
    }
    const double lo = lim[0] - lim[3], hi = lim[1] + lim[3], rate = lim[2] + lim[3];
    for (int b = 0; b < nb; ++b)
        for (int i = 0; i < 4; ++i) {
            const double v = z[4 * b + i], prev = b == 0 ? u_prev[i] : z[4 * (b - 1) + i];
            const double dv = v - prev;
            if (!(v >= lo && v <= hi && dv <= rate && -dv <= rate))
                return 1;
        }
    for (int j = 0; j < N; ++j)
        for (int i = 0; i < 4; ++i)
            U[j * 4 + i] = z[4 * blk[j] + i];
    for (int k = 0; k < ne; ++k)
        p[k] = xi[k];
    p[ne] = 1.0;
    double last[64];
    for (int j = 0; j < N; ++j) {  /* X_{j+1} from the old Xb[j + 1], into Xb[j] */
        const double *S = St + (size_t) (j + 1) * w * nx, *x = Xb + (size_t) (j + 1) * nx;
        for (int c = 0; c < nx; ++c) {
            double s = 0.0;
            for (int r = 0; r < w; ++r)
                s += p[r] * S[(size_t) r * nx + c];
            last[c] = x[c] + s;
        }
        memcpy(Xb + (size_t) j * nx, last, sizeof(double) * nx);
    }
    memcpy(Xb + (size_t) N * nx, last, sizeof(double) * nx);
    memcpy(Ub, U + 4, sizeof(double) * 4 * (N - 1));
    memcpy(Ub + 4 * (N - 1), U + 4 * (N - 1), sizeof(double) * 4);
    double sl = 0.0;
    for (int i = 0; i < ns; ++i) {
        const double v = (wsol[nU + i] - vS[i]) / sigma;
        if (v > sl)
            sl = v;
    }
    out[0] = sl;
    for (int i = 0; i < m; ++i) {
        const double l = lam[shift[i]];
        sense[i] = (l != 0.0 ? 1 : 0) | (l < 0.0 ? 2 : 0);
    }
    return 0;
}

typedef void (*dgemv_t)(char *, int *, int *, double *, double *, int *, double *, int *, double *, double *,
                        int *);
/* DAQP's DAQPResult (its api.h; the declaration of mimo_cmp.controllers.mpc.daqp_capi) and the two functions */
typedef struct {
    double *x, *lam, fval, soft_slack;
    int exitflag, iter, nodes;
    double solve_time, setup_time;
} daqp_result_t;
typedef int (*daqp_update_t)(int, void *, void *);
typedef void (*daqp_solve_t)(daqp_result_t *, void *);
/* a function generated by CasADi */
typedef int (*casadi_fn_t)(const double **, double **, long long *, double *, int);

/* The linear MPC's step on a held reference with DAQP in least-distance mode (controller.MPC._step_member): the
   product buf = W v, the held target's margins, DAQP on the bounds in buf (new bounds: DAQP_UPDATE_d = 8, and a
   solve warm-started from the last active set), z = Rinv w - H^-1 g, and the compiled tail on z.
   d = [rows and columns of W (C order), the margins' rows [d2, d3), the first row of bu' (then bl', then H^-1 g),
   the rows of bu', n, the first entries of the reading y and the set pressure r in v (4 each)]; p = [W, v, buf, Rinv,
   z, DAQP's workspace, its problem, its result, daqp_update_ldp, daqp_solve, dgemv, the tail, its arg, res, iw and
   w arrays]; out = [seconds from the update to z, iterations, DAQP's exit flag]. Returns 0 (z and the tail done),
   1 (a margin below -1e-9 or NaN: only the product done), 2 (DAQP failed: out[2]), 3 (the tail returned an error)
   or 4 (a NaN or an infinity in y or r: nothing done). */
int mimo_lmpc_step(const int *d, void *const *p, double *out)
{
    const dgemv_t gemv = (dgemv_t) p[10];
    char tr = 'T';
    int one = 1, nr = d[0], nc = d[1], n = d[6];
    double d1 = 1.0, d0 = 0.0;
    double *buf = (double *) p[2];
    const double *v = (const double *) p[1];
    for (int i = 0; i < 4; ++i)
        if (!isfinite(v[d[7] + i]) || !isfinite(v[d[8] + i]))
            return 4;
    gemv(&tr, &nc, &nr, &d1, (double *) p[0], &nc, (double *) p[1], &one, &d0, buf, &one);
    for (int i = d[2]; i < d[3]; ++i)
        if (!(buf[i] >= -1e-9))
            return 1;
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    daqp_result_t *res = (daqp_result_t *) p[7];
    int flag = ((daqp_update_t) p[8])(8, p[5], p[6]);
    int iters = 0;
    if (flag >= 0) {
        ((daqp_solve_t) p[9])(res, p[5]);
        flag = res->exitflag;
        iters = res->iter;
    }
    const int ok = flag == 1 || flag == 2;
    if (ok) {
        double *z = (double *) p[4];
        const double *hg = buf + d[4] + 2 * d[5];
        gemv(&tr, &n, &n, &d1, (double *) p[3], &n, res->x, &one, &d0, z, &one);
        for (int i = 0; i < n; ++i)
            z[i] -= hg[i];
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    out[0] = (double) (t1.tv_sec - t0.tv_sec) + 1e-9 * (double) (t1.tv_nsec - t0.tv_nsec);
    out[1] = iters;
    out[2] = flag;
    if (!ok)
        return 2;
    if (((casadi_fn_t) p[11])((const double **) p[12], (double **) p[13], (long long *) p[14], (double *) p[15], 0))
        return 3;
    return 0;
}

/* The OSQP backend's unconstrained candidate (osqp_backend._WarmStartMaps), read from the step's product: whether it
   meets every bound and inequality row (what _WarmStartMaps.feasible checks, the rows' products summed in the order
   of SciPy's CSR product), and if so the warm start written (z_F and the equality multipliers where OSQP reads
   them, -g on the slacks' bounds). d = [nF, nE, bounded entries of z_F, inequality rows, slacks]; p = [the candidate
   (z_F, then the multipliers), g, lba, uba, the bounded entries, their lower and upper bounds, the rows' CSR
   (indptr, indices, data), the rows' indices in lba and uba, z_F's entries in x, the multipliers' and the slacks'
   rows in y, the slacks' entries in g, x, y]. Returns 1 (feasible, written) or 0 (not: nothing written). */
int mimo_osqp_candidate(const int *d, void *const *p)
{
    const int nF = d[0], nE = d[1], nfb = d[2], nI = d[3], ns = d[4];
    const double *xf = (const double *) p[0], *lam = xf + nF, *g = (const double *) p[1];
    const double *lba = (const double *) p[2], *uba = (const double *) p[3];
    const int *fb = (const int *) p[4];
    const double *lo = (const double *) p[5], *hi = (const double *) p[6];
    const int *ip = (const int *) p[7], *ix = (const int *) p[8];
    const double *ax = (const double *) p[9];
    const int *ri = (const int *) p[10], *free_ = (const int *) p[11], *yeq = (const int *) p[12];
    const int *ysl = (const int *) p[13], *gsl = (const int *) p[14];
    double *x = (double *) p[15], *y = (double *) p[16];
    for (int i = 0; i < nfb; ++i) {
        const double r = xf[fb[i]];
        if (!(r >= lo[i] && r <= hi[i]))
            return 0;
    }
    for (int i = 0; i < nI; ++i) {
        double r = 0.0;
        for (int k = ip[i]; k < ip[i + 1]; ++k)
            r += ax[k] * xf[ix[k]];
        if (!(r >= lba[ri[i]] && r <= uba[ri[i]]))
            return 0;
    }
    for (int i = 0; i < nF; ++i)
        x[free_[i]] = xf[i];
    for (int i = 0; i < nE; ++i)
        y[yeq[i]] = lam[i];
    for (int i = 0; i < ns; ++i)
        y[ysl[i]] = -g[gsl[i]];
    return 1;
}

typedef int (*osqp_ws_t)(void *, const double *, const double *);
typedef int (*osqp_vec_t)(void *, const double *, const double *, const double *);
typedef int (*osqp_solve_t)(void *);
typedef int (*osqp_rho_t)(void *, double);
typedef int (*osqp_set_t)(void *, const void *);

/* The linear MPC's step on a held reference with OSQP through its C functions (controller.MPC._step_member and
   osqp_backend.OSQPBackend._solve_core): the product on the rows that depend on v (the constant rows of buf hold
   their values), the held target's margins, the unconstrained candidate's check and warm start
   (mimo_osqp_candidate), osqp_warm_start, the termination test every iteration, osqp_update_data_vec,
   osqp_solve, rho put back if the solve adapted it, z = OSQP's x, and the compiled tail on z.
   d = [rows of Wv, columns, the margins' rows [d2, d3), the first entries of y and r in v, n, the offsets of
   q, l and u in buf, rows of l and u, put rho back (0/1), a shifted warm start exists (0/1), the termination
   test may be set (0/1)];
   p = [Wv, v, buf, tmp, the rows of buf that Wv gives (int), dgemv, the candidate's d and p, the solver,
   osqp_warm_start, osqp_update_data_vec, osqp_solve, osqp_update_rho, osqp_update_settings, its settings,
   &settings.check_termination, &info.status_val, &info.iter, &info.rho_updates, solution x, the warm start x
   and y, z, the backend's flags (int: can shift, last warm start), the tail, its arg, res, iw and w arrays,
   &rho]; out = [seconds from the candidate to z, iterations, OSQP's status, z written (0/1)].
   Returns 0 (solved: z and the tail done), 1 (a margin below -1e-9 or NaN, or the candidate not feasible: only
   the product done), 2 (not solved: out[2]; z written if the status is usable), 3 (the tail or an OSQP call
   returned an error) or 4 (a NaN or an infinity in y or r: nothing done). */
int mimo_osqp_step(const int *d, void *const *p, double *out)
{
    const dgemv_t gemv = (dgemv_t) p[5];
    char tr = 'T';
    int one = 1, nr = d[0], nc = d[1], n = d[6];
    double d1 = 1.0, d0 = 0.0;
    const double *v = (const double *) p[1];
    double *buf = (double *) p[2], *tmp = (double *) p[3];
    const int *rows = (const int *) p[4];
    for (int i = 0; i < 4; ++i)
        if (!isfinite(v[d[4] + i]) || !isfinite(v[d[5] + i]))
            return 4;
    gemv(&tr, &nc, &nr, &d1, (double *) p[0], &nc, v, &one, &d0, tmp, &one);
    for (int i = 0; i < nr; ++i)
        buf[rows[i]] = tmp[i];
    for (int i = d[2]; i < d[3]; ++i)
        if (!(buf[i] >= -1e-9))
            return 1;
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    if (mimo_osqp_candidate((const int *) p[6], (void *const *) p[7]) != 1)
        return 1;
    void *solver = p[8];
    if (((osqp_ws_t) p[9])(solver, (const double *) p[20], (const double *) p[21]))
        return 3;
    int *ct = (int *) p[15];
    if (d[13] && *ct != 1) {  /* the termination test every iteration (a check_termination of 0 stays 0) */
        *ct = 1;
        if (((osqp_set_t) p[13])(solver, p[14]))
            return 3;
    }
    if (((osqp_vec_t) p[10])(solver, buf + d[7], buf + d[8], buf + d[9]))
        return 3;
    if (((osqp_solve_t) p[11])(solver))
        return 3;
    const int status = *(const int *) p[16];
    if (*(const int *) p[18] && d[11]) {  /* a solve that adapted rho: back to the nominal value */
        if (((osqp_rho_t) p[12])(solver, *(const double *) p[29]))
            return 3;
    }
    const int usable = status == 1 || status == 2;
    if (usable) {
        const double *x = (const double *) p[19];
        double *z = (double *) p[22];
        for (int i = 0; i < n; ++i)
            z[i] = x[i];
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    int *flags = (int *) p[23];
    flags[0] = usable && d[12];
    flags[1] = 1;
    out[0] = (double) (t1.tv_sec - t0.tv_sec) + 1e-9 * (double) (t1.tv_nsec - t0.tv_nsec);
    out[1] = *(const int *) p[17];
    out[2] = status;
    out[3] = usable;
    if (status != 1)
        return 2;
    if (((casadi_fn_t) p[24])((const double **) p[25], (double **) p[26], (long long *) p[27], (double *) p[28], 0))
        return 3;
    return 0;
}
"""


def condense_numpy(St, A, B, E, k, blk, cu, St_B):
    """The recursion (module docstring) in NumPy: one ``scipy.linalg.blas.dgemm`` per stage.

    Parameters
    ----------
    St : (N + 1, w, nx) ndarray
        Written in place from ``St[1]`` on (``St[0]`` is the start's, given).
    A : (N, nx, nx) ndarray
    B : (N, nx, 4) ndarray
    E : (N, cu - nx, nx) ndarray
    k : sequence of int
        Rows in use at each stage.
    blk : (N,) int ndarray
        The block of each sample.
    cu : int
        First row of the commands.
    St_B : (4 N nx,) int ndarray
        Flat indices of the rows of ``B_j'`` in ``St`` (in the order of ``B.transpose(0, 2, 1)``).
    """
    from scipy.linalg import blas

    nx = St.shape[2]
    St[1:] = 0.0
    St[1:, nx:cu] = E
    St.reshape(-1)[St_B] = B.transpose(0, 2, 1).reshape(-1)
    gemm = blas.dgemm
    for j, kj in enumerate(k):
        gemm(1.0, A[j].T, St[j, :kj].T, beta=1.0, c=St[j + 1, :kj].T, trans_a=1, overwrite_c=1)


class _Condenser:
    """The compiled recursion, callable as ``(St, A, B, E) -> None`` for one controller's layout."""

    def __init__(self, fn, source, N, nx, w, cu, k, blk):
        self._fn, self.source = fn, source
        self._dims = (N, nx, w, cu)
        self._k = np.ascontiguousarray(k, dtype=np.intc)
        self._blk = np.ascontiguousarray(blk, dtype=np.intc)
        self._k_p = self._k.ctypes.data_as(ctypes.POINTER(ctypes.c_int))
        self._blk_p = self._blk.ctypes.data_as(ctypes.POINTER(ctypes.c_int))
        from mimo_cmp.codegen import blas_pointer

        self._gemm = ctypes.c_void_p(blas_pointer("dgemm"))

    def bind(self, St, Xb, Ub, Fx, J, input_disturbance):
        """A call without arguments on these arrays (the member's ``St``, ``Xb``, ``Ub``; the evaluator's output
        buffers ``Fx`` (N nx,) and ``J`` (N nx (nx + 4),): :attr:`StageEvaluator.buffers`), their addresses taken
        once, here. ``ValueError`` if their layout is not this condenser's."""
        N, nx, w, cu = self._dims
        if not (St.shape == (N + 1, w, nx) and Xb.shape == (N + 1, nx) and Ub.shape == (N, 4)
                and Fx.size == N * nx and J.size == N * nx * (nx + 4)
                and all(a.dtype == np.float64 and a.flags.c_contiguous for a in (St, Xb, Ub, Fx, J))):
            raise ValueError("the arrays do not have the layout of this condenser")
        v = ctypes.c_void_p
        args = (N, nx, w, cu, self._k_p, self._blk_p, v(J.ctypes.data), nx * (nx + 4), nx + 4, v(Fx.ctypes.data),
                v(Xb.ctypes.data), v(Ub.ctypes.data), int(bool(input_disturbance)), v(St.ctypes.data), self._gemm)
        call = functools.partial(self._fn, *args)
        call.keep = (St, Xb, Ub, Fx, J)  # (the addresses stay valid while the call lives)
        return call


#: the arrays of ``mimo_rti_prepare``, in its order: the member's (per call), the controller's constants, the outputs
#: and the workspace
PREPARE_ARRAYS = ("St", "Xb", "db", "u_prev", "Cd", "y_off", "sqrt_qb", "qb2", "HU_const", "TuT", "rb2", "tm0", "tMd",
                  "DmS_first", "rb2tMd", "Gr_const", "MsvS", "template", "inf_values", "M", "c0", "Cp", "RUi", "work")


class _Preparer:
    """The compiled rest of the preparation (after the condensing) for one controller's layout."""

    def __init__(self, fn, source, dims, consts, inf_rows):
        from mimo_cmp.codegen import blas_pointer

        self._fn, self.source = fn, source
        N, nx, w, nU, K, m, n, nY = dims[:8]
        self.shapes = {"c0": (nU + 2 * m,), "Cp": (nU + 2 * m, K - 1), "RUi": (nU, nU), "M": (m, n),
                       "St": (N + 1, w, nx), "Xb": (N + 1, nx), "db": (4,), "u_prev": (4,)}
        self._dims = np.ascontiguousarray(dims, dtype=np.intc)
        self._consts = {k: np.ascontiguousarray(v, dtype=float) for k, v in consts.items()}  # kept alive here
        nUf = int(dims[13])
        size = (nY * w + 3 * nY * nU + nU * nU + 3 * nU * K + nY * K + nY * (nx + 5) + m * K + nUf)
        self._work = np.zeros(size)
        self._inf = np.ascontiguousarray(inf_rows, dtype=np.intc)
        self._ptrs = (ctypes.c_void_p * len(PREPARE_ARRAYS))()
        self._slot = {k: i for i, k in enumerate(PREPARE_ARRAYS)}
        for k, v in self._consts.items():
            self._ptrs[self._slot[k]] = v.ctypes.data
        self._ptrs[self._slot["work"]] = self._work.ctypes.data
        self._fns = (ctypes.c_void_p * 5)(*[blas_pointer(f) for f in ("dgemm", "dsyrk", "dpotrf", "dtrtri", "dtrmm")])

    def bind(self, St, Xb, db, u_prev, M, c0, Cp, RUi):
        """A call without arguments on these arrays (inputs ``St``, ``Xb``, ``db``, ``u_prev``; outputs ``M``, ``c0``,
        ``Cp``, ``RUi``, all the member's, written in place), returning the C function's code (0 ok, 1 the Hessian is
        not positive definite, 2 its factor singular). ``ValueError`` if their layout is not this preparer's."""
        arrays = {"St": St, "Xb": Xb, "db": db, "u_prev": u_prev, "M": M, "c0": c0, "Cp": Cp, "RUi": RUi}
        for k, a in arrays.items():
            if a.dtype != np.float64 or not a.flags.c_contiguous or a.shape != self.shapes[k]:
                raise ValueError(f"{k} does not have the layout of this preparer")
        ptrs = (ctypes.c_void_p * len(PREPARE_ARRAYS))(*self._ptrs)
        for k, a in arrays.items():
            ptrs[self._slot[k]] = a.ctypes.data
        call = functools.partial(self._fn, self._dims.ctypes.data, ptrs, self._inf.ctypes.data, self._fns)
        call.keep = (ptrs, arrays)  # (the addresses stay valid while the call lives)
        return call


def preparer(dims, consts, inf_rows):
    """The compiled rest of the real-time NMPC's preparation, or ``None`` (no compiler or no SciPy LAPACK pointer).

    Parameters
    ----------
    dims : sequence of int
        ``N, nx, w, nU, K, m, n, nY``, the row offsets ``rate, p, dp_hi, dp_lo`` of the least-distance rows, the
        number of rows with an infinite bound, and ``4 N``.
    consts : dict of ndarray
        The controller's constants by the names of :data:`PREPARE_ARRAYS` (``Cd`` ... ``inf_values``).
    inf_rows : (n_inf,) int ndarray
        Rows of ``[v; du; dl]`` with an infinite bound.

    Returns
    -------
    callable or None
        ``p.bind(St, Xb, db, u_prev, M, c0, Cp, RUi)``: a call on one member's arrays.
    """
    return _make(1, _Preparer, dims, consts, inf_rows)


class _Finisher:
    """The compiled tail of the step after the QP (:meth:`~mimo_cmp.controllers.mpc.rti.RTINMPC._step_member`)."""

    def __init__(self, fn, source, dims, vS, sigma, shift_rows, blk, limits):
        self._fn, self.source = fn, source
        nU, ns, N, nx, w, m, ne, nb = dims
        self._N, self._m, self._nU, self._ne, self._w = N, m, nU, ne, w
        self._dims = np.ascontiguousarray(dims, dtype=np.intc)
        self._vS = np.ascontiguousarray(vS, dtype=float)
        self._sigma = ctypes.c_double(float(sigma))
        self._shift = np.ascontiguousarray(shift_rows, dtype=np.intc)
        self._blk = np.ascontiguousarray(blk, dtype=np.intc)
        self._lim = np.ascontiguousarray(limits, dtype=float)
        self._p = np.zeros(w)
        self._out = np.zeros(1)
        if nx > 64:
            raise ValueError("the compiled tail holds one stage of at most 64 states")

    def bind(self, wsol, vU, RUi, xi, St, Xb, Ub, lam, u_prev, U, sense):
        """A call without arguments on these arrays (the member's: ``wsol``, ``vU``, ``xi``, ``lam``, ``u_prev`` filled
        before each call; ``Xb``, ``Ub`` shifted in place, ``U`` and ``sense`` written, the slack in :attr:`slack`),
        returning the C function's code (0: the plan kept, 1: refused, nothing written). ``ValueError`` if their
        layout is not this finisher's."""
        for a in (wsol, vU, RUi, xi, St, Xb, Ub, lam, u_prev, U):
            if a.dtype != np.float64 or not a.flags.c_contiguous:
                raise ValueError("an array does not have the layout of this finisher")
        if not (sense.dtype == np.intc and sense.shape == (self._m,) and U.shape == (self._N, 4)
                and RUi.shape == (self._nU,) * 2 and xi.shape == (self._ne,) and lam.size > int(self._shift.max())
                and wsol.size >= self._nU + self._vS.size and Xb.shape[0] == self._N + 1 and St.shape[1] == self._w
                and Ub.shape == (self._N, 4) and vU.shape == (self._nU,) and u_prev.shape == (4,)):
            raise ValueError("the arrays do not have the shapes of this finisher")
        v = ctypes.c_void_p
        args = [v(self._dims.ctypes.data), v(wsol.ctypes.data), v(vU.ctypes.data), v(RUi.ctypes.data),
                v(self._vS.ctypes.data), self._sigma, v(xi.ctypes.data), v(St.ctypes.data), v(Xb.ctypes.data),
                v(Ub.ctypes.data), v(lam.ctypes.data), v(self._shift.ctypes.data), v(self._blk.ctypes.data),
                v(u_prev.ctypes.data), v(self._lim.ctypes.data), v(U.ctypes.data), v(sense.ctypes.data),
                v(self._out.ctypes.data), v(self._p.ctypes.data)]
        call = functools.partial(self._fn, *args)
        call.keep = (wsol, vU, RUi, xi, St, Xb, Ub, lam, u_prev, U, sense)
        return call

    @property
    def slack(self):
        """The largest slack of the last plan kept by a bound call (>= 0)."""
        return float(self._out[0])


def finisher(dims, vS, sigma, shift_rows, blk, limits):
    """The compiled tail of the real-time NMPC's step after the QP, or ``None`` (no compiler).

    Parameters
    ----------
    dims : sequence of int
        ``nU, n_slack, N, nx, w, m, ne, nb``.
    vS : (n_slack,) ndarray
        The slacks' constant least-distance shift; ``sigma`` their factor.
    shift_rows : (m,) int ndarray
        The rows that shift the active set by one sample.
    blk : (N,) int ndarray
        The block of each sample.
    limits : sequence of float
        ``u_min, u_max`` (V), ``du_max`` (V per sample) and the check's tolerance (V).

    Returns
    -------
    callable or None
        ``f.bind(wsol, vU, RUi, xi, St, Xb, Ub, lam, u_prev, U, sense)``: a call on one member's arrays.
    """
    return _make(2, _Finisher, dims, vS, sigma, shift_rows, blk, limits)


class _LinearStepper:
    """The compiled step of the linear MPC with DAQP's C interface (:meth:`~mimo_cmp.controllers.mpc.controller.MPC.
    _step_member`)."""

    def __init__(self, fn, source):
        from mimo_cmp.codegen import blas_pointer

        self._fn, self.source = fn, source
        self._gemv = blas_pointer("dgemv")

    def bind(self, W, v, buf, margins, i_vec, Rinv, workspace, raw, iy, ir):
        """A call without arguments on one member's arrays, returning the C function's code (0: done, the tail's
        outputs in ``raw.outputs``; 1: a margin failed, only ``buf = W v`` done; 2: DAQP failed; 3: the tail
        failed; 4: a NaN or an infinity in ``v[iy:iy + 4]`` or ``v[ir:ir + 4]``, nothing done), with ``[seconds,
        iterations, exit flag]`` in ``call.out``.

        Parameters
        ----------
        W : (rows, cols) ndarray
            The step's product (C order); ``v`` (cols,) its vector, ``buf`` (rows,) its output.
        margins : slice
            Rows of ``buf`` that must be >= -1e-9 (the held target's margins).
        i_vec : int
            First row of DAQP's bounds in ``buf`` (``bu'``, ``bl'``, ``H^-1 g``, each as
            :meth:`~mimo_cmp.controllers.mpc.daqp_backend.DAQPBackend.vector_layout` says).
        Rinv : (n, n) ndarray
            The QP Hessian's inverse factor (C order).
        workspace : daqp_capi.LDPWorkspace
            DAQP set up on the least-distance problem, reading its bounds from ``buf`` (:meth:`LDPWorkspace.point`).
        raw : mimo_cmp.codegen.RawCall
            The compiled tail; ``z`` is written into its first input, ``buf`` must be its second.
        iy, ir : int
            First entries of the reading ``y`` (kPa, 4) and of the set pressure ``r`` (kPa, 4) in ``v``: checked
            finite before anything is done.

        Raises
        ------
        ValueError
            An array's layout or size is not what the step needs.
        """
        nr, nc = W.shape
        n = Rinv.shape[0]
        nb = workspace.qp.m
        z = raw.inputs[0]
        for a in (W, v, buf, Rinv, z):
            if a.dtype != np.float64 or not a.flags.c_contiguous:
                raise ValueError("an array does not have the layout of the linear MPC's compiled step")
        if not (v.shape == (nc,) and buf.shape == (nr,) and Rinv.shape == (n, n) and z.shape == (n,)
                and raw.inputs[1] is buf and workspace.w.shape == (n,) and i_vec + 2 * nb + n <= nr
                and 0 <= margins.start <= margins.stop <= nr and 0 <= iy <= nc - 4 and 0 <= ir <= nc - 4
                and workspace.qp.bupper == buf[i_vec:].ctypes.data
                and workspace.qp.blower == buf[i_vec + nb:].ctypes.data):
            raise ValueError("the arrays do not have the sizes of the linear MPC's compiled step")
        dims = np.array([nr, nc, margins.start, margins.stop, i_vec, nb, n, iy, ir], dtype=np.intc)
        ptrs = (ctypes.c_void_p * 16)(W.ctypes.data, v.ctypes.data, buf.ctypes.data, Rinv.ctypes.data, z.ctypes.data,
                                      *workspace.addresses(), self._gemv, *raw.addresses())
        out = np.zeros(3)
        call = functools.partial(self._fn, dims.ctypes.data, ptrs, out.ctypes.data)
        call.out = out
        call.keep = (W, v, buf, Rinv, dims, ptrs, workspace, raw)  # (the addresses stay valid while the call lives)
        return call


def linear_stepper():
    """The compiled step of the linear MPC with DAQP's C interface, or ``None`` (no compiler).

    Returns
    -------
    callable or None
        ``s.bind(W, v, buf, margins, i_vec, Rinv, workspace, raw)``: a call on one member's arrays.
    """
    return _make(3, _LinearStepper)


class _OSQPCandidate:
    """The OSQP backend's candidate check and warm start on the step's product (:class:`~mimo_cmp.controllers.mpc.
    osqp_backend.OSQPBackend`, ``lq_warm_start``)."""

    def __init__(self, fn, source):
        self._fn, self.source = fn, source

    def bind(self, cand, g, lba, uba, fb, lo, hi, Ain, rows, free, y_eq, y_slack, g_slack, x, y):
        """A call without arguments returning 1 (the candidate is feasible: written into ``x`` and ``y``) or 0.

        Parameters
        ----------
        cand : (nF + nE,) ndarray
            The candidate ``z_F`` and its equality multipliers (rows of the step's product).
        g, lba, uba : ndarray
            The QP's linear term (n,) and its rows' bounds (m,), where the product writes them.
        fb : (nfb,) int ndarray
            Entries of ``z_F`` with a bound; ``lo``, ``hi`` (nfb,) the bounds.
        Ain : scipy.sparse.csr_matrix
            The inequality rows on ``z_F`` (nI, nF); ``rows`` (nI,) their indices in ``lba``, ``uba``.
        free, y_eq, y_slack, g_slack : int ndarray
            Where ``z_F`` goes in ``x`` (nF), the multipliers and the slacks' bounds in ``y``, the slacks in ``g``.
        x, y : ndarray
            OSQP's warm start (n,) and (rows,), written only when the candidate is feasible.

        Raises
        ------
        ValueError
            An array's size, layout or index range is not what the check needs.
        """
        nF, nI = Ain.shape[1], Ain.shape[0]
        nE = cand.size - nF
        ints = [np.ascontiguousarray(a, dtype=np.intc) for a in (fb, Ain.indptr, Ain.indices, rows, free, y_eq, y_slack,
                                                                 g_slack)]
        fb_, ip, ix, ri, fr, ye, ys, gs = ints
        dbl = [cand, g, lba, uba, lo, hi, x, y]
        ax = np.ascontiguousarray(Ain.data, dtype=np.float64)
        for a in dbl:
            if a.dtype != np.float64 or not a.flags.c_contiguous:
                raise ValueError("an array does not have the layout of the OSQP candidate check")
        ok = (nE >= 0 and ip[0] == 0 and ip[-1] == ix.size == ax.size and np.all(np.diff(ip) >= 0)
              and lba.shape == uba.shape and lo.shape == hi.shape == fb_.shape and ip.shape == (nI + 1,)
              and ri.shape == (nI,) and fr.shape == (nF,) and ye.shape == (nE,) and ys.shape == gs.shape
              and (fb_.size == 0 or 0 <= fb_.min() <= fb_.max() < nF) and (ix.size == 0 or ix.max() < nF)
              and (ri.size == 0 or ri.max() < lba.size) and (fr.size == 0 or fr.max() < x.size)
              and (ye.size == 0 or ye.max() < y.size) and (ys.size == 0 or ys.max() < y.size)
              and (gs.size == 0 or gs.max() < g.size) and min((a.min() for a in ints if a.size), default=0) >= 0)
        if not ok:
            raise ValueError("the arrays do not have the sizes of the OSQP candidate check")
        dims = np.array([nF, nE, fb_.size, nI, gs.size], dtype=np.intc)
        ptrs = (ctypes.c_void_p * 17)(cand.ctypes.data, g.ctypes.data, lba.ctypes.data, uba.ctypes.data,
                                      fb_.ctypes.data, lo.ctypes.data, hi.ctypes.data, ip.ctypes.data, ix.ctypes.data,
                                      ax.ctypes.data, ri.ctypes.data, fr.ctypes.data, ye.ctypes.data, ys.ctypes.data,
                                      gs.ctypes.data, x.ctypes.data, y.ctypes.data)
        call = functools.partial(self._fn, dims.ctypes.data, ptrs)
        call.keep = (dims, ptrs, ints, dbl, ax)  # (the addresses stay valid while the call lives)
        return call


class _OSQPStepper:
    """The compiled step of the linear MPC with OSQP's C interface (:meth:`~mimo_cmp.controllers.mpc.controller.MPC.
    _step_member`, :meth:`~mimo_cmp.controllers.mpc.osqp_backend.OSQPBackend._solve_core`)."""

    def __init__(self, fn, source):
        from mimo_cmp.codegen import blas_pointer

        self._fn, self.source = fn, source
        self._gemv = blas_pointer("dgemv")

    def bind(self, Wv, rows, v, buf, margins, iy, ir, backend, raw):
        """A call without arguments on one member's arrays, returning the C function's code (0: solved, the tail's
        outputs in ``raw.outputs``; 1: a margin failed or the candidate is not feasible, only the product done;
        2: not solved, OSQP's status in ``call.out[2]``, ``z`` written if ``call.out[3]``; 3: an error; 4: a NaN or
        an infinity in ``y`` or ``r``, nothing done), with ``[seconds, iterations, status, z written]`` in
        ``call.out``.

        Parameters
        ----------
        Wv : (k, cols) ndarray
            The rows of the step's product that depend on ``v`` (C order); ``rows`` (k,) int their rows in ``buf``.
        v : (cols,) ndarray
            The member vector; ``buf`` the product's output (its constant rows already written).
        margins : slice
            Rows of ``buf`` that must be >= -1e-9 (the held target's margins).
        iy, ir : int
            First entries of the reading and the set pressure in ``v`` (checked finite first).
        backend : OSQPBackend
            Set up on OSQP's C interface and attached to ``buf`` (its vectors and candidate read from it), with a
            compiled candidate check.
        raw : mimo_cmp.codegen.RawCall
            The compiled tail; ``z`` is written into its first input, ``buf`` must be its second.

        Raises
        ------
        ValueError
            The backend or an array is not what the step needs.
        """
        from mimo_cmp.controllers.mpc import osqp_capi

        solver, cand = backend._ext, backend._cand_call
        if not isinstance(solver, osqp_capi.Solver) or cand is None:
            raise ValueError("the OSQP step needs the backend on OSQP's C interface with a compiled candidate check")
        k, nc = Wv.shape
        z = raw.inputs[0]
        rows = np.ascontiguousarray(rows, dtype=np.intc)
        for a in (Wv, v, buf, z):
            if a.dtype != np.float64 or not a.flags.c_contiguous:
                raise ValueError("an array does not have the layout of the linear MPC's compiled OSQP step")
        base = buf.ctypes.data
        off = [(a.ctypes.data - base) // 8 for a in (backend._q_v, backend._l, backend._u)]
        if not (v.shape == (nc,) and rows.shape == (k,) and (k == 0 or 0 <= rows.min() <= rows.max() < buf.size)
                and raw.inputs[1] is buf and z.shape == (solver.n,) and backend._q_v.size == solver.n
                and backend._l.size == backend._u.size == solver.m and 0 <= iy <= nc - 4 and 0 <= ir <= nc - 4
                and 0 <= margins.start <= margins.stop <= buf.size
                and all(0 <= o and o + sz <= buf.size for o, sz in zip(off, (solver.n, solver.m, solver.m)))):
            raise ValueError("the arrays do not have the sizes of the linear MPC's compiled OSQP step")
        tmp = np.empty(k)
        info, st = solver.info, solver.settings
        addr = ctypes.addressof
        rho = ctypes.c_double(backend._rho)
        flags = backend._flags
        dims = np.array([k, nc, margins.start, margins.stop, iy, ir, solver.n, off[0], off[1], off[2],
                         solver.m, int(backend._reset_rho), int(backend._shift is not None), int(backend._ct > 0)],
                        dtype=np.intc)
        cd, cp = cand.args
        ws, upd, slv, urho = solver.addresses()[1:]
        ptrs = (ctypes.c_void_p * 30)(
            Wv.ctypes.data, v.ctypes.data, base, tmp.ctypes.data, rows.ctypes.data, self._gemv, cd,
            ctypes.addressof(cp), solver.handle, ws, upd, slv, urho,
            ctypes.cast(solver._lib.osqp_update_settings, ctypes.c_void_p).value, addr(st),
            addr(st) + type(st).check_termination.offset, addr(info) + type(info).status_val.offset,
            addr(info) + type(info).iter.offset, addr(info) + type(info).rho_updates.offset, solver._x.ctypes.data,
            backend._x.ctypes.data, backend._y.ctypes.data, z.ctypes.data, flags.ctypes.data, *raw.addresses(),
            addr(rho))
        out = np.zeros(4)
        call = functools.partial(self._fn, dims.ctypes.data, ptrs, out.ctypes.data)
        call.out = out
        # (the addresses stay valid while the call lives: it holds everything they point into, the solver included)
        call.keep = (Wv, rows, v, buf, tmp, dims, ptrs, rho, backend, solver, backend._x, backend._y, flags, cand,
                     raw)
        return call


def osqp_stepper():
    """The compiled step of the linear MPC with OSQP's C interface, or ``None`` (no compiler).

    Returns
    -------
    callable or None
        ``s.bind(Wv, rows, v, buf, margins, iy, ir, backend, raw)``: a call on one member's arrays.
    """
    return _make(5, _OSQPStepper)


def osqp_candidate():
    """The OSQP backend's compiled candidate check, or ``None`` (no compiler).

    Returns
    -------
    callable or None
        ``c.bind(cand, g, lba, uba, fb, lo, hi, Ain, rows, free, y_eq, y_slack, g_slack, x, y)``.
    """
    return _make(4, _OSQPCandidate)


def _disabled():
    """No compiled kernels here: no C compiler, or ``MIMO_CMP_NO_COMPILE=1`` (:func:`mimo_cmp.codegen.compiler`,
    read at every call, so the library cached by :func:`_library` is not used once compiling is disabled)."""
    from mimo_cmp.codegen import compiler

    return compiler() is None


def _make(slot, cls, *args):
    """``cls(function, library, *args)`` on the library's C function number ``slot``, or ``None`` (compiling
    disabled or impossible here, or SciPy without the BLAS pointer)."""
    if _disabled():
        return None
    lib, fns = _library()
    if fns is None:
        return None
    try:
        return cls(fns[slot], lib, *args)
    except (KeyError, AttributeError, ImportError, ValueError):
        return None


@functools.lru_cache(maxsize=1)
def _library():
    from mimo_cmp.codegen import compile_source

    lib = compile_source(CONDENSE_C, "mimo_rti_kernels")
    if lib.mode == "compiled":
        fn = lib.cdll.mimo_rti_condense
        i = ctypes.c_int
        fn.argtypes = [i, i, i, i, ctypes.POINTER(i), ctypes.POINTER(i), ctypes.c_void_p, i, i, ctypes.c_void_p,
                       ctypes.c_void_p, ctypes.c_void_p, i, ctypes.c_void_p, ctypes.c_void_p]
        fn.restype = i
        prep = lib.cdll.mimo_rti_prepare
        prep.argtypes = [ctypes.c_void_p] * 4
        prep.restype = i
        fin = lib.cdll.mimo_rti_finish
        fin.argtypes = [ctypes.c_void_p] * 5 + [ctypes.c_double] + [ctypes.c_void_p] * 13
        fin.restype = i
        step = lib.cdll.mimo_lmpc_step
        step.argtypes = [ctypes.c_void_p] * 3
        step.restype = i
        cand = lib.cdll.mimo_osqp_candidate
        cand.argtypes = [ctypes.c_void_p] * 2
        cand.restype = i
        ostep = lib.cdll.mimo_osqp_step
        ostep.argtypes = [ctypes.c_void_p] * 3
        ostep.restype = i
        return lib, (fn, prep, fin, step, cand, ostep)
    return lib, None


def condenser(N, nx, w, cu, k, blk):
    """The compiled condensing recursion for this layout, or ``None`` (no compiler, or no SciPy BLAS pointer).

    Parameters
    ----------
    N, nx, w, cu : int
        Stages, states, rows of ``St`` (``[dx0; dd; 1; Z]``) and the first command row.
    k : sequence of int
        Rows in use at each stage.
    blk : sequence of int
        The block of each sample.

    Returns
    -------
    callable or None
        ``c.bind(St, Xb, Ub, Fx, J, input_disturbance)``: a call on one member's arrays (the additive rows from
        the stages' next states ``Fx``, the trajectory ``Xb, Ub`` and the disturbance model, then the recursion);
        ``c.source`` describes the library.
    """
    return _make(0, _Condenser, N, nx, w, cu, k, blk)


def describe(c, p=None) -> dict:
    """For manifests: how the preparation runs (``c`` from :func:`condenser`, ``p`` from :func:`preparer`, or
    ``None``): ``mode`` of the condensing, ``least_distance_form`` (the rest), the library and why not."""
    if c is None:
        why = "no C compiler, or compiling disabled (MIMO_CMP_NO_COMPILE)" if _disabled() else (
            _library()[0].reason or "no compiled kernel")
        return {"mode": "numpy", "least_distance_form": "numpy", "reason": why}
    return {"mode": "compiled", "least_distance_form": "compiled" if p is not None else "numpy",
            **c.source.describe(), "blas": "scipy.linalg.cython_blas / cython_lapack (dgemm, dsyrk, dpotrf, dtrtri, "
                                           "dtrmm)"}
