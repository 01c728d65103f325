"""Torch KNODE residuals as CasADi functions.

The weighted ensemble ``sum_j alpha_j d_j`` is exactly one wide MLP: stack the hidden layers,
scale model j's output layer by ``alpha_j``. ``wide_mlp`` builds those matrices.
"""
from __future__ import annotations

import casadi as ca
import numpy as np


def wide_mlp(ensemble, alpha=None, members=None):
    """``(W1 (H, n_in), b1 (H,), W2 (nx, H), b2 (nx,))`` of ``sum_j alpha_j d_j`` over ``members``.

    ``alpha`` defaults to equal weights over ``members`` (default: all models).
    """
    members = list(range(ensemble.L)) if members is None else list(members)
    alpha = np.full(len(members), 1 / len(members)) if alpha is None else np.asarray(alpha, float)
    if alpha.shape != (len(members),):
        raise ValueError(f"alpha must have one weight per member ({len(members)}), got shape {alpha.shape}")
    parts = [ensemble.numpy_weights(j) for j in members]
    W1 = np.concatenate([p[0] for p in parts], axis=0)
    b1 = np.concatenate([p[1] for p in parts])
    W2 = np.concatenate([a * p[2] for a, p in zip(alpha, parts)], axis=1)
    b2 = sum(a * p[3] for a, p in zip(alpha, parts))
    return W1, b1, W2, b2


def mlp(z, W1, b1, W2, b2):
    """The KNODE residual ``W2 tanh(W1 z + b1) + b2``, written once for every backend.

    ``z``: a CasADi column ``(n_in, 1)``, or numpy / torch rows ``(..., n_in)``. The compiled NMPC
    calls the same formulas as C (:func:`mlp_derivative_source`), tested against this one.
    """
    if isinstance(z, (ca.SX, ca.MX, ca.DM)):
        return ca.mtimes(W2, ca.tanh(ca.mtimes(W1, z) + b1)) + b2
    tanh = getattr(z, "tanh", None)
    h = (z @ W1.T + b1).tanh() if tanh is not None else np.tanh(z @ W1.T + b1)
    return h @ W2.T + b2


def residual_function(nx, nu, weights, name="d"):
    """CasADi Function ``d(x, u) -> (nx, 1)`` of one MLP ``weights = (W1, b1, W2, b2)``, inlined as constants."""
    x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
    W1, b1, W2, b2 = (ca.DM(w) for w in weights)
    return ca.Function(name, [x, u], [mlp(ca.vertcat(x, u), W1, b1, W2, b2)])


def largest_bridge_error(ensemble, weight_sets, x, u):
    """Largest ``|CasADi - torch|`` of the residual on inputs ``x (B, nx)``, ``u (B, nu)``, over every
    single model and every ensemble weighting in ``weight_sets`` (a list of ``(L,)`` arrays)."""
    import torch

    with torch.no_grad():
        d_all = ensemble.residual(torch.tensor(x), torch.tensor(u)).numpy()   # (L, B, nx)
    cases = [([j], [1.0]) for j in range(ensemble.L)] + [(range(ensemble.L), a) for a in weight_sets]
    worst = 0.0
    for members, alpha in cases:
        d_ca = residual_function(ensemble.nx, ensemble.nu, wide_mlp(ensemble, alpha, members)).map(len(x))(x.T, u.T).full().T
        worst = max(worst, float(np.abs(d_ca - np.tensordot(np.asarray(alpha), d_all[list(members)], axes=1)).max()))
    return worst


def mlp_derivative_source(W1, b1, W2, b2, name):
    """C source of the MLP ``W2 tanh(W1 z + b1) + b2`` with its derivatives, for the compiled NMPC.

    Two functions in CasADi's external API (so that an MX graph can call them and CasADi's generated
    C links them), the weights compiled in as constants:

    ``<name>_val(z) -> f``          the MLP alone (the simulation and the merit function)
    ``<name>_fwd(z) -> (f, J, h)``  the MLP, its Jacobian ``W2 diag(1 - h^2) W1`` and the hidden layer
    ``<name>_hess(h, m) -> H``      the Hessian of ``m' mlp``: ``W1' diag((W2' m) (-2 h (1 - h^2))) W1``

    The same formulas as :func:`mlp`; written as loops over the hidden units, which gcc vectorises,
    instead of one CasADi dot product per entry of ``J`` and ``H``. ``tanh(a)`` is computed as
    ``1 - 2 / (1 + exp(2a))`` (``|a|`` clamped to 20, where tanh rounds to 1): within 4e-16 of libm's
    tanh, and its vectorised exp is 2.4x faster than the vectorised tanh (measured, 960 units).
    Tested against CasADi's AD.
    """
    W1, b1, W2, b2 = (np.asarray(w, float) for w in (W1, b1, W2, b2))
    nh, nz = W1.shape
    nx = W2.shape[0]
    if b1.shape != (nh,) or W2.shape != (nx, nh) or b2.shape != (nx,):
        raise ValueError(f"MLP weights do not fit: W1 {W1.shape}, b1 {b1.shape}, W2 {W2.shape}, b2 {b2.shape}")

    def arr(a):
        rows = np.atleast_2d(a)
        return "{" + ",\n".join("{" + ",".join(f"{v:.17g}" for v in r) + "}" for r in rows) + "}"

    nzp = -(-nz // 4) * 4  # the input dimension padded to whole AVX vectors
    W1p = np.zeros((nh, nzp))
    W1p[:, :nz] = W1
    return f"""/* {name}: one-hidden-layer MLP ({nz} -> {nh} -> {nx}) with its derivatives (kmpc.casadi_bridge) */
#include <math.h>
/* the kernels' loops in 512-bit vectors where the CPU has them (measured: 30 % faster than 256 on
   AVX-512); an x86 option of gcc, so only there */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#pragma GCC target("prefer-vector-width=512")
#endif
typedef double casadi_real;
typedef long long int casadi_int;
#define NZ {nz}
#define NZP {nzp}
#define NH {nh}
#define NX {nx}
static const casadi_real W1T[NZ][NH] __attribute__((aligned(64))) = {arr(W1.T)};
static const casadi_real W1R[NH][NZP] __attribute__((aligned(64))) = {arr(W1p)};
static const casadi_real B1[1][NH] __attribute__((aligned(64))) = {arr(b1)};
static const casadi_real W2[NX][NH] __attribute__((aligned(64))) = {arr(W2)};
static const casadi_real B2[1][NX] = {arr(b2)};
/* tanh(a) = 1 - 2 / (1 + exp(2a)); |a| clamped to 20 (tanh(20) rounds to 1, and exp cannot overflow) */
static inline casadi_real kmpc_tanh(casadi_real a) {{
  a = a > 20 ? 20 : (a < -20 ? -20 : a);
  return 1 - 2 / (1 + exp(2 * a));
}}

/* h = tanh(W1 z + b1) */
static void hidden(const casadi_real* z, casadi_real* h) {{
  int i, j;
  for (j = 0; j < NH; ++j) h[j] = B1[0][j];
  if (z) for (i = 0; i < NZ; ++i) {{ const casadi_real zi = z[i]; for (j = 0; j < NH; ++j) h[j] += W1T[i][j] * zi; }}
  for (j = 0; j < NH; ++j) h[j] = kmpc_tanh(h[j]);
}}

/* f = W2 h + b2 */
static void output(const casadi_real* h, casadi_real* f) {{
  int j, k;
  for (k = 0; k < NX; ++k) {{
    casadi_real s = 0; for (j = 0; j < NH; ++j) s += W2[k][j] * h[j];
    f[k] = s + B2[0][k];
  }}
}}

static const casadi_int sp_z[3] = {{NZ, 1, 1}}, sp_f[3] = {{NX, 1, 1}}, sp_J[3] = {{NX, NZ, 1}};
static const casadi_int sp_h[3] = {{NH, 1, 1}}, sp_m[3] = {{NX, 1, 1}}, sp_H[3] = {{NZ, NZ, 1}};

/* out[r][i] = sum_j L[r][j] W1[j][i] for the rows r of L (its rows NH apart): two rows at a time, the
   accumulators of a row pair in registers (a small GEMM against the padded, row-major W1) */
static void times_w1(const casadi_real* L, int rows, casadi_real out[][NZP]) {{
  int r, i, j;
  for (r = 0; r + 1 < rows; r += 2) {{
    casadi_real a0[NZP] __attribute__((aligned(64))) = {{0}}, a1[NZP] __attribute__((aligned(64))) = {{0}};
    const casadi_real *l0 = L + (long)r * NH, *l1 = l0 + NH;
    for (j = 0; j < NH; ++j) {{
      const casadi_real t0 = l0[j], t1 = l1[j];
      for (i = 0; i < NZP; ++i) {{ a0[i] += t0 * W1R[j][i]; a1[i] += t1 * W1R[j][i]; }}
    }}
    for (i = 0; i < NZP; ++i) {{ out[r][i] = a0[i]; out[r + 1][i] = a1[i]; }}
  }}
  if (r < rows) {{
    casadi_real a0[NZP] __attribute__((aligned(64))) = {{0}};
    const casadi_real *l0 = L + (long)r * NH;
    for (j = 0; j < NH; ++j) {{ const casadi_real t0 = l0[j]; for (i = 0; i < NZP; ++i) a0[i] += t0 * W1R[j][i]; }}
    for (i = 0; i < NZP; ++i) out[r][i] = a0[i];
  }}
}}

int {name}_val(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {{
  casadi_real h[NH] __attribute__((aligned(64)));
  if (!res[0]) return 0;
  hidden(arg[0], h);
  output(h, res[0]);
  return 0;
}}

int {name}_fwd(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {{
  casadi_real T[NX][NH] __attribute__((aligned(64)));
  casadi_real h[NH] __attribute__((aligned(64))), dh[NH] __attribute__((aligned(64)));
  casadi_real J[NX][NZP] __attribute__((aligned(64)));
  int i, j, k;
  hidden(arg[0], h);
  for (j = 0; j < NH; ++j) dh[j] = 1 - h[j] * h[j];
  if (res[0]) output(h, res[0]);
  if (res[1]) {{  /* J = (W2 diag(dh)) W1 */
    for (k = 0; k < NX; ++k) for (j = 0; j < NH; ++j) T[k][j] = W2[k][j] * dh[j];
    times_w1(&T[0][0], NX, J);
    for (k = 0; k < NX; ++k) for (i = 0; i < NZ; ++i) res[1][k + NX * i] = J[k][i];
  }}
  if (res[2]) for (j = 0; j < NH; ++j) res[2][j] = h[j];
  return 0;
}}

int {name}_hess(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {{
  const casadi_real *hv = arg[0], *m = arg[1];
  casadi_real c[NH] __attribute__((aligned(64))), u[NH] __attribute__((aligned(64)));
  int i, j, k;
  if (!res[0]) return 0;
  for (j = 0; j < NH; ++j) c[j] = 0;
  if (m) for (k = 0; k < NX; ++k) {{ const casadi_real mk = m[k]; for (j = 0; j < NH; ++j) c[j] += W2[k][j] * mk; }}
  for (j = 0; j < NH; ++j) {{ const casadi_real hj = hv ? hv[j] : 0; c[j] *= -2 * hj * (1 - hj * hj); }}
  /* H = W1' diag(c) W1, its upper triangle */
  for (i = 0; i < NZ; ++i) {{
    for (j = 0; j < NH; ++j) u[j] = W1T[i][j] * c[j];
    for (k = i; k < NZ; ++k) {{
      casadi_real s = 0; for (j = 0; j < NH; ++j) s += u[j] * W1T[k][j];
      res[0][i + NZ * k] = s; res[0][k + NZ * i] = s;
    }}
  }}
  return 0;
}}

casadi_int {name}_val_n_in(void) {{ return 1; }}
casadi_int {name}_val_n_out(void) {{ return 1; }}
const casadi_int* {name}_val_sparsity_in(casadi_int i) {{ return i == 0 ? sp_z : 0; }}
const casadi_int* {name}_val_sparsity_out(casadi_int i) {{ return i == 0 ? sp_f : 0; }}
int {name}_val_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {{
  if (sz_arg) *sz_arg = 1; if (sz_res) *sz_res = 1; if (sz_iw) *sz_iw = 0; if (sz_w) *sz_w = 0; return 0;
}}
casadi_int {name}_fwd_n_in(void) {{ return 1; }}
casadi_int {name}_fwd_n_out(void) {{ return 3; }}
const casadi_int* {name}_fwd_sparsity_in(casadi_int i) {{ return i == 0 ? sp_z : 0; }}
const casadi_int* {name}_fwd_sparsity_out(casadi_int i) {{ return i == 0 ? sp_f : i == 1 ? sp_J : i == 2 ? sp_h : 0; }}
int {name}_fwd_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {{
  if (sz_arg) *sz_arg = 1; if (sz_res) *sz_res = 3; if (sz_iw) *sz_iw = 0; if (sz_w) *sz_w = 0; return 0;
}}
casadi_int {name}_hess_n_in(void) {{ return 2; }}
casadi_int {name}_hess_n_out(void) {{ return 1; }}
const casadi_int* {name}_hess_sparsity_in(casadi_int i) {{ return i == 0 ? sp_h : i == 1 ? sp_m : 0; }}
const casadi_int* {name}_hess_sparsity_out(casadi_int i) {{ return i == 0 ? sp_H : 0; }}
int {name}_hess_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {{
  if (sz_arg) *sz_arg = 2; if (sz_res) *sz_res = 1; if (sz_iw) *sz_iw = 0; if (sz_w) *sz_w = 0; return 0;
}}
"""
