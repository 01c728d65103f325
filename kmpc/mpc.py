"""Nonlinear MPC with a (learned) prediction model, in error coordinates about a reference.

Problem (paper eq. ``ftocp_knode_ensemble``, written for tracking): with ``e_k = x_k - r_k`` and
``v_k = u_k - u_ref_k``

    min   sum_k e_k'Q e_k + v_k'R v_k + e_N'P e_N + w s
    s.t.  x_0 = x(k),  x_{k+1} = F(x_k, u_k),  u_min <= u_k <= u_max,
          e_N'P e_N <= gamma + s,  s >= 0

``F`` is one RK4 step of ``f_c_hat + sum_j alpha_j d_j`` over the MPC step. The terminal set is
softened by an exact penalty (weight ``w``): when the hard problem is feasible and ``w`` exceeds
the constraint's multiplier, the solution is the hard problem's; when it is not, the controller
still acts and ``s > 0`` records it.

Two formulations of the *same* problem, with one interface (:class:`Nmpc`):
:class:`ReferenceNmpc`  the paper-style formulation, read as the equation above: CasADi Opti, MX,
                        weights inlined as constants, IPOPT with the exact Hessian.
:class:`CompiledNmpc`   one RK4 step generated as C by CasADi with its Jacobian (and, for
                        ``hessian='exact'``, its second derivatives), compiled with gcc -O3 and
                        mapped over the horizon (see the class for the solvers).
:func:`make_nmpc` picks one by name (``'opti'`` or ``'fast'``).
"""
from __future__ import annotations

import hashlib
import os
import pathlib
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .casadi_bridge import mlp, mlp_derivative_source
from .systems import rk4


@dataclass
class PredictionModel:
    """What an MPC predicts with: a nominal (or true) parameter set plus an optional residual.

    ``weights`` is ``(W1, b1, W2, b2)`` of one (wide) MLP from :func:`kmpc.casadi_bridge.wide_mlp`.
    """

    name: str
    params: object = "nominal"
    weights: tuple | None = None

    def continuous(self, system, x, u, W=None):
        f = system.f(x, u, self.params)
        if self.weights is None:
            return f
        W = self.weights if W is None else W
        return f + mlp(ca.vertcat(x, u), *W)

    def step_function(self, system, dt):
        """``F(x, u) -> x_next``: one RK4 step as a CasADi MX Function, weights inlined as constants."""
        x, u = ca.MX.sym("x", system.nx), ca.MX.sym("u", system.nu)
        W = None if self.weights is None else tuple(ca.DM(w) for w in self.weights)
        return ca.Function("F", [x, u], [rk4(lambda xx, uu: self.continuous(system, xx, uu, W), x, u, dt)])

    def discrete_numpy(self, system, dt):
        """Vectorised numpy one-step map ``(B, nx), (B, nu) -> (B, nx)`` of the same model."""
        def fc(x, u):
            f = system.f(x, u, self.params)
            if self.weights is not None:
                f = f + mlp(np.concatenate([x, u], axis=-1), *self.weights)
            return f
        return lambda x, u: rk4(fc, x, u, dt)


@dataclass
class SolveInfo:
    """What one solve did. ``X (N+1, nx)``, ``U (N, nu)``: the predicted plan (NaN if none)."""
    success: bool
    status: str
    slack: float
    solve_time: float
    iterations: int
    fallback: bool = False
    X: np.ndarray | None = None
    U: np.ndarray | None = None


class Nmpc:
    """The shared interface: a parametric NMPC problem built once; :meth:`solve` warm-starts from the
    last solution, counts failures and falls back to the shifted previous plan.

    ``config`` is the case study's :class:`kmpc.params.MpcConfig` (default ``system.config.mpc``;
    ``dataclasses.replace`` it for a variant). Subclasses build the problem in ``_build`` and solve
    it in ``_solve(x0, x_ref, u_ref, P) -> (ok, stats, X, U, slack)``.
    """

    def __init__(self, system, model, config=None, dt=None):
        cfg = system.config.mpc if config is None else config
        if cfg.hessian not in ("exact", "gauss-newton"):
            raise ValueError(f"unknown Hessian {cfg.hessian!r}: use 'exact' or 'gauss-newton'")
        self.system, self.model, self.config = system, model, cfg
        self.N, self.gamma, self.terminal_penalty = cfg.N, cfg.gamma, cfg.terminal_penalty
        self.solver, self.hessian, self.tol, self.max_iter = cfg.solver, cfg.hessian, cfg.tol, cfg.max_iter
        self.dt = system.mpc_dt if dt is None else dt
        self.Q, self.R = np.atleast_2d(cfg.Q), np.atleast_2d(cfg.R)
        nx, nu = system.nx, system.nu
        if self.Q.shape != (nx, nx) or self.R.shape != (nu, nu):
            raise ValueError(f"Q must be {nx}x{nx} and R {nu}x{nu}, got {self.Q.shape} and {self.R.shape}")
        if not np.all(system.u_min <= system.u_max):
            raise ValueError(f"input bounds are empty: u_min {system.u_min} > u_max {system.u_max}")
        self.stats = dict(solves=0, failures=0, fallbacks=0, retries=0, slack_active=0, times=[])
        self._warm = None
        self._build()

    def _build(self):  # pragma: no cover - abstract
        raise NotImplementedError

    def _solve(self, x0, Xr, Ur, P):  # pragma: no cover - abstract
        raise NotImplementedError

    def _guess(self, x0, Xr, Ur):
        """Warm start: the last solution shifted by one step; a cold start rolls the model at u_ref."""
        if self._warm is not None:
            X, U = self._warm
            return np.vstack([x0, X[2:], X[-1]]), np.vstack([U[1:], U[-1]])
        return np.vstack([x0] + [Xr[k] for k in range(1, self.N + 1)]), Ur.copy()

    def reset(self):
        self._warm = None

    def solve(self, x0, x_ref, u_ref, P):
        """First input for state ``x0`` given references ``x_ref (N+1, nx)``, ``u_ref (N, nu)`` and terminal ``P``.

        A failed solve is counted; the shifted previous plan's first input is applied instead
        (or ``u_ref[0]`` clipped when there is none) and ``info.fallback`` is set.
        """
        x0 = np.asarray(x0, float)
        nx, nu, N = self.system.nx, self.system.nu, self.N
        if x0.shape != (nx,) or x_ref.shape != (N + 1, nx) or u_ref.shape != (N, nu) or np.shape(P) != (nx, nx):
            raise ValueError(f"solve expects x0 ({nx},), x_ref ({N + 1},{nx}), u_ref ({N},{nu}), P ({nx},{nx}); "
                             f"got {x0.shape}, {x_ref.shape}, {u_ref.shape}, {np.shape(P)}")
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"state x0 is not finite: {x0}")
        t0 = time.perf_counter()
        ok, stats, X, U, sl = self._solve(x0, x_ref, u_ref, P)
        dt = time.perf_counter() - t0
        ok = bool(ok) and np.all(np.isfinite(U))
        st = self.stats
        st["solves"] += 1
        st["times"].append(dt)
        fallback = False
        if ok:
            self._warm = (X, U)
            u0 = U[0]
            if sl > 1e-6:
                st["slack_active"] += 1
        else:
            st["failures"] += 1
            fallback = True
            st["fallbacks"] += 1
            if self._warm is not None:
                Xw, Uw = self._warm
                u0 = Uw[1] if len(Uw) > 1 else Uw[0]
                self._warm = (np.vstack([Xw[1:], Xw[-1]]), np.vstack([Uw[1:], Uw[-1]]))
            else:
                u0 = np.clip(u_ref[0], self.system.u_min, self.system.u_max)
        return np.clip(u0, self.system.u_min, self.system.u_max), SolveInfo(
            ok, str(stats.get("return_status", "")), sl, dt, int(stats.get("iter_count", -1)), fallback, X, U)



class ReferenceNmpc(Nmpc):
    """The paper's problem as written: CasADi Opti on MX, IPOPT with the exact Hessian, warm-started
    with the shifted previous plan, solved tightly (``REFERENCE_TOL``; the solver settings of ``config``
    are the compiled NMPC's and not used here; ``max_iter``: IPOPT's iteration limit)."""

    def __init__(self, system, model, config=None, dt=None, max_iter=3000):
        self.ipopt_max_iter = max_iter
        super().__init__(system, model, config, dt)

    def _build(self):
        s, nx, nu, N = self.system, self.system.nx, self.system.nu, self.N
        F = self.model.step_function(s, self.dt)
        opti = ca.Opti()
        X, U, sl = opti.variable(nx, N + 1), opti.variable(nu, N), opti.variable()
        x0, Xr, Ur, Pm = opti.parameter(nx), opti.parameter(nx, N + 1), opti.parameter(nu, N), opti.parameter(nx, nx)
        J = 0
        for k in range(N):
            e, v = X[:, k] - Xr[:, k], U[:, k] - Ur[:, k]
            J += ca.bilin(self.Q, e, e) + ca.bilin(self.R, v, v)
            opti.subject_to(X[:, k + 1] == F(X[:, k], U[:, k]))
            opti.subject_to(opti.bounded(s.u_min, U[:, k], s.u_max))
        eN = X[:, N] - Xr[:, N]
        pN = ca.bilin(Pm, eN, eN)
        opti.minimize(J + pN + self.terminal_penalty * sl)
        opti.subject_to(X[:, 0] == x0)
        opti.subject_to(pN <= self.gamma + sl)
        opti.subject_to(sl >= 0)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": REFERENCE_TOL,
                                                     "max_iter": self.ipopt_max_iter})
        self._opti = dict(opti=opti, X=X, U=U, s=sl, x0=x0, Xr=Xr, Ur=Ur, P=Pm)

    def _solve(self, x0, Xr, Ur, P):
        o = self._opti
        opti = o["opti"]
        opti.set_value(o["x0"], x0)
        opti.set_value(o["Xr"], Xr.T)
        opti.set_value(o["Ur"], Ur.T)
        opti.set_value(o["P"], P)
        Xg, Ug = self._guess(x0, Xr, Ur)
        opti.set_initial(o["X"], Xg.T)
        opti.set_initial(o["U"], Ug.T)
        opti.set_initial(o["s"], 0.0)
        try:
            sol = opti.solve()
            ok = True
            stats = sol.stats()
            X, U, sl = sol.value(o["X"]), sol.value(o["U"]), sol.value(o["s"])
        except RuntimeError:
            ok = False
            stats = opti.stats()
            X, U, sl = opti.debug.value(o["X"]), opti.debug.value(o["U"]), opti.debug.value(o["s"])
        X = np.asarray(X).reshape(self.system.nx, -1).T
        U = np.asarray(U).reshape(self.system.nu, -1).T
        return ok, stats, X, U, float(sl)


def stage_derivatives(system, model, dt, exact=True):
    """One RK4 step with its derivatives, written out from the one-hidden-layer structure of the MLP.

    Returns a CasADi Function ``(x, u[, lam]) -> (x_next, J[, H])``: ``J = d x_next / d[x; u]`` and
    (``exact``) ``H`` the Hessian of ``lam' x_next`` in ``[x; u]``. With ``h = tanh(W1 z + b1)`` the
    MLP's Jacobian is ``W2 diag(1 - h^2) W1`` and the Hessian of ``m' mlp`` is
    ``W1' diag((W2' m) (-2 h (1 - h^2))) W1``; the RK4 stage inputs are affine in the stage slopes, so
    ``Hess(lam' x_next) = sum_i M_i' Hess(mu_i' f)(z_i) M_i`` with ``M_i = d z_i / d z`` and ``mu_i`` the
    adjoint of slope i. Measured: the Jacobian costs about one evaluation of the step (CasADi's AD
    of the same step 2.5-7x more, and its second derivatives take minutes of gcc for the quadrotor).
    The MLP and its derivatives are C kernels (:func:`mlp_kernels`) that the generated C calls.
    """
    nx, nu = system.nx, system.nu
    nz = nx + nu
    x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
    if model.weights is None:  # no residual: AD of the first-principles step is cheap
        xn = rk4(lambda a, b: system.f(a, b, model.params), x, u, dt)
        z = ca.vertcat(x, u)
        if not exact:
            return ca.Function("FJ", [x, u], [xn, ca.jacobian(xn, z)])
        lam = ca.MX.sym("lam", nx)
        return ca.Function("FJH", [x, u, lam], [xn, ca.jacobian(xn, z), ca.hessian(ca.dot(lam, xn), z)[0]])
    zs, ms = ca.MX.sym("z", nz), ca.MX.sym("m", nx)
    f_nom = system.f(zs[:nx], zs[nx:], model.params)
    J_nom = ca.Function("J_nom", [zs], [ca.jacobian(f_nom, zs)])
    H_nom = ca.Function("H_nom", [zs, ms], [ca.hessian(ca.dot(ms, f_nom), zs)[0]])
    _, mlp_fwd, mlp_hess = mlp_kernels(model.weights)

    def slope(y, v):  # f(z), its Jacobian, and the hidden layer (what the Hessian needs)
        z = ca.vertcat(y, v)
        fm, Jm, h = mlp_fwd(z)
        return z, h, system.f(y, v, model.params) + fm, J_nom(z) + Jm

    def hessian_of(z, h, m):  # Hessian of m' f at z
        return H_nom(z, m) + mlp_hess(h, m)

    Sx, E = ca.DM.eye(nz)[:nx, :], ca.DM.eye(nz)[nx:, :]
    c_in = [0, dt / 2, dt / 2, dt]
    y, S, stages = x, ca.MX(Sx), []
    for i in range(4):
        z, h, f, J = slope(y, u)
        M = ca.vertcat(S, ca.MX(E))
        D = ca.mtimes(J, M)
        stages.append((z, h, f, J, M, D))
        if i < 3:
            y, S = x + c_in[i + 1] * f, Sx + c_in[i + 1] * D
    k, D = [st[2] for st in stages], [st[5] for st in stages]
    xn = x + dt / 6 * (k[0] + 2 * k[1] + 2 * k[2] + k[3])
    Jn = Sx + dt / 6 * (D[0] + 2 * D[1] + 2 * D[2] + D[3])
    if not exact:
        return ca.Function("FJ", [x, u], [xn, Jn])
    lam = ca.MX.sym("lam", nx)
    Jy = [st[3][:, :nx] for st in stages]
    mu = [None] * 4  # adjoints of the four slopes for lam' x_next
    mu[3] = dt / 6 * lam
    mu[2] = dt / 3 * lam + dt * ca.mtimes(Jy[3].T, mu[3])
    mu[1] = dt / 3 * lam + dt / 2 * ca.mtimes(Jy[2].T, mu[2])
    mu[0] = dt / 6 * lam + dt / 2 * ca.mtimes(Jy[1].T, mu[1])
    Hs = 0
    for i in range(4):
        z, h, f, J, M, _ = stages[i]
        Hs = Hs + ca.mtimes([M.T, hessian_of(z, h, mu[i]), M])
    return ca.Function("FJH", [x, u, lam], [xn, Jn, 0.5 * (Hs + Hs.T)])


def step_function(system, model, dt):
    """One RK4 step of ``model`` as a CasADi Function ``F(x, u)``, the MLP as the C kernel of
    :func:`mlp_kernels` (what the compiled NMPC simulates with; ``model.step_function`` is the same
    step with CasADi's expression of the MLP)."""
    x, u = ca.MX.sym("x", system.nx), ca.MX.sym("u", system.nu)
    if model.weights is None:
        f = lambda a, b: system.f(a, b, model.params)
    else:
        val = mlp_kernels(model.weights)[0]
        f = lambda a, b: system.f(a, b, model.params) + val(ca.vertcat(a, b))
    return ca.Function("F", [x, u], [rk4(f, x, u, dt)])


class CompiledNmpc(Nmpc):
    """The same problem, solved fast: a full-step SQP on one compiled C function per problem.

    * Decision vector stage-wise, ``[x_0 u_0 | ... | x_{N-1} u_{N-1} s | x_N]``: the slack is an extra
      input of the last stage and the terminal row is written in stage N-1 (the linearised dynamics
      substituted), so the QP has the optimal-control structure.
    * ``qpdata(w, p, mu, lam_dyn) -> (H, g, A, lba, uba, lbx, ubx)`` builds each QP in one call of
      generated C (gcc -O3), from :func:`stage_derivatives` mapped over the horizon. ``hessian='exact'``:
      the Hessian of the Lagrangian (the dynamics' curvature weighted by their multipliers, the
      terminal constraint's by its own); ``'gauss-newton'``: without the dynamics' curvature.
    * The QP (``config.solver``): ``'qrqp'``, an active-set solver that gives exact solutions and
      takes the indefinite exact Hessian, warm-started with the last multipliers; or ``'hpipm'``,
      Riccati-based (0.6-0.8 ms against qrqp's 1.2 ms on the quadrotor's 354 variables), with qrqp as
      its retry when it fails (it can on an indefinite Hessian). An iteration whose QP fails every
      retry is retried with the Gauss-Newton Hessian.
    * Warm start: the previous primal-dual solution shifted by one step, the new tail simulated.
    * Stops when the step, scaled by the input range, is below ``config.tol``, or when quadratic
      convergence predicts the next one below ``config.predicted_tol`` (exact Hessian; see
      :meth:`_predicted_converged`): measured, two iterations on most steps of steady tracking (one
      where the warm start is close enough: the quick profile's pendulum), first inputs within 5e-7
      (relative) of the reference.
    * The worst case is bounded: at most ``config.max_iter`` SQP iterations (three times as many
      for the first solve and after a failed step), ``QP_MAX_ITER`` active-set and ``HPIPM_MAX_ITER``
      interior-point iterations per QP, and ``config.time_budget`` seconds of wall time if set (off in
      the studies, so that their numbers do not depend on the machine's load). A step that does not
      converge within them is a failed step (the base class applies the shifted previous plan and
      counts it). ``config.rti``: one iteration per sample, the real-time iteration of acados (a
      different controller: it does not solve to convergence).
    """

    def _build(self):
        s, N, nx, nu = self.system, self.N, self.system.nx, self.system.nu
        exact = self.hessian == "exact"
        if self.solver not in QP_SOLVERS:
            raise ValueError(f"unknown QP solver {self.solver!r}: use one of {sorted(QP_SOLVERS)}")
        self.nus = [nu] * (N - 1) + [nu + 1] + [0]
        self.off = [int(v) for v in np.cumsum([0] + [nx + self.nus[k] for k in range(N)])]
        self.nw = self.off[N] + nx
        self.ix = np.array([self.off[k] + np.arange(nx) for k in range(N + 1)])
        self.iu = np.array([self.off[k] + nx + np.arange(nu) for k in range(N)])
        self.islk = self.off[N - 1] + nx + nu
        self.gap_rows = np.arange(N * nx).reshape(N, nx)
        FJ = stage_derivatives(s, self.model, self.dt, exact)
        w = ca.MX.sym("w", self.nw)
        p = ca.MX.sym("p", nx + nx * (N + 1) + nu * N + nx * nx)
        mu, lam_dyn = ca.MX.sym("mu"), ca.MX.sym("lam_dyn", nx, N)
        o = nx
        Xr = ca.reshape(p[o:o + nx * (N + 1)], nx, N + 1)
        o += nx * (N + 1)
        Ur = ca.reshape(p[o:o + nu * N], nu, N)
        o += nu * N
        Pm = ca.reshape(p[o:], nx, nx)
        X = ca.horzcat(*[w[self.off[k]:self.off[k] + nx] for k in range(N + 1)])
        U = ca.horzcat(*[w[self.off[k] + nx:self.off[k] + nx + nu] for k in range(N)])
        sl = w[self.islk]
        eN = X[:, N] - Xr[:, N]
        Pe2 = 2 * ca.mtimes(Pm, eN)
        if exact:  # the multiplier of F_{N-1} - x_N in the NLP: its gap multiplier plus mu 2 P e_N
            res = FJ.map(N)(X[:, :N], U, ca.horzcat(lam_dyn[:, :N - 1], lam_dyn[:, N - 1] + mu * Pe2))
        else:
            res = FJ.map(N)(X[:, :N], U)
        Xn, J = res[0], res[1]
        nz = nx + nu
        Wc = np.block([[2 * self.Q, np.zeros((nx, nu))], [np.zeros((nu, nx)), 2 * self.R]])
        blocks = []
        for k in range(N):
            Hk = ca.MX(Wc) + (res[2][:, k * nz:(k + 1) * nz] if exact else 0)
            blocks.append(ca.diagcat(Hk, ca.MX(1, 1)) if k == N - 1 else Hk)
        blocks.append(2 * (1 + mu) * Pm)  # the exact curvature of e'Pe (cost and constraint)
        H = ca.diagcat(*blocks)
        g = ca.vertcat(*sum([[2 * ca.mtimes(self.Q, X[:, k] - Xr[:, k]), 2 * ca.mtimes(self.R, U[:, k] - Ur[:, k])]
                             for k in range(N)], []), ca.MX(self.terminal_penalty), Pe2)
        rows, rhs, eye = [], [], ca.MX(ca.DM.eye(nx))
        for k in range(N):
            row = ([ca.MX(nx, self.off[k])] if self.off[k] else []) + [J[:, k * nz:(k + 1) * nz]]
            row += ([ca.MX(nx, 1)] if k == N - 1 else []) + [-eye]
            if self.nw - self.off[k + 1] - nx:
                row.append(ca.MX(nx, self.nw - self.off[k + 1] - nx))
            rows.append(ca.horzcat(*row))
            rhs.append(X[:, k + 1] - Xn[:, k])
        cN = Xn[:, N - 1] - X[:, N]
        rows.append(ca.horzcat(ca.MX(1, self.off[N - 1]), ca.mtimes(Pe2.T, J[:, (N - 1) * nz:]), ca.MX(-1), ca.MX(1, nx)))
        A = ca.vertcat(*rows)
        lba = ca.vertcat(*rhs, -1e20)
        uba = ca.vertcat(*rhs, self.gamma - ca.bilin(Pm, eN, eN) + sl - ca.dot(Pe2, cN))
        lbw, ubw = np.full(self.nw, -1e20), np.full(self.nw, 1e20)
        lbw[self.iu.ravel()], ubw[self.iu.ravel()] = np.tile(s.u_min, N), np.tile(s.u_max, N)
        lbw[self.islk] = 0.0
        first = np.zeros(self.nw)
        first[:nx] = 1  # x_0 is fixed by its bounds
        d0 = ca.vertcat(p[:nx] - w[:nx], ca.MX(self.nw - nx, 1))
        lbx = (1 - first) * ca.fmax(ca.DM(lbw) - w, -1e20) + first * d0
        ubx = (1 - first) * ca.fmin(ca.DM(ubw) - w, 1e20) + first * d0
        self.qpdata = compiled(ca.Function("qpdata", [w, p, mu, lam_dyn], [H, g, A, lba, uba, lbx, ubx]), self.model.name)
        # the l1 merit function's parts: the cost, and the violation of the dynamics and the terminal set
        cost = sum(ca.bilin(self.Q, X[:, k] - Xr[:, k], X[:, k] - Xr[:, k]) + ca.bilin(self.R, U[:, k] - Ur[:, k],
                   U[:, k] - Ur[:, k]) for k in range(N)) + ca.bilin(Pm, eN, eN) + self.terminal_penalty * sl
        Xn_only = step_function(s, self.model, self.dt).map(N)(X[:, :N], U)
        violation = ca.sum1(ca.fabs(ca.vec(X[:, 1:] - Xn_only))) + ca.fmax(0, ca.bilin(Pm, eN, eN) - self.gamma - sl)
        self.merit_parts = compiled(ca.Function("merit", [w, p], [cost, violation]), self.model.name)
        self.na = A.shape[0]
        struct = {"h": H.sparsity(), "a": A.sparsity()}
        qrqp_opts = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False,
                     "max_iter": QP_MAX_ITER}
        self.qrqp = ca.conic("nmpc_qp", "qrqp", struct, qrqp_opts)
        if self.solver == "hpipm":  # first choice; qrqp is the retry (the exact Hessian need not be convex)
            self.hpipm = ca.conic("nmpc_hpipm", "hpipm", struct, {
                "N": N, "nx": [nx] * (N + 1), "nu": self.nus, "ng": [0] * (N - 1) + [1, 0], "error_on_fail": False,
                "hpipm": {"mode": "balance", "iter_max": HPIPM_MAX_ITER, "warm_start": 0}})
        self._prox = PROXIMAL * ca.DM.eye(self.nw)
        self.qp_prox = ca.conic("nmpc_qp_prox", "qrqp", {"h": (H + self._prox).sparsity(), "a": A.sparsity()}, qrqp_opts)
        self.sim = compiled(step_function(s, self.model, self.dt), self.model.name)
        self.scale = np.ones(self.nw)
        self.scale[self.iu.ravel()] = np.tile(s.u_max - s.u_min, N)
        self._pd, self._converged, self._reference = None, False, None
        self._C, self._C_uses = None, 0  # the last measured Newton contraction, and solves that reused it
        self._steady = False  # the last solve converged within STEADY_STEPS iterations, every QP solved first time
        self.stats.update(qp_failures=0, iterations=[])

    def reset(self):
        super().reset()
        self._pd, self._converged, self._steady = None, False, False
        self._C, self._C_uses = None, 0

    def _step(self, w, p, mu, lam_dyn, lam_a, lam_x, d=None, hpipm=False):
        """One SQP step's QP, with retries when the solver fails (the active set can on an indefinite
        Hessian or from poor multipliers): HPIPM first if ``hpipm`` (its interior point needs finite
        bounds: ``HPIPM_INF`` stands for none), then qrqp warm, then cold, then
        Gauss-Newton with a proximal term ``PROXIMAL * I`` (which changes the step, not the solution
        the iteration converges to). ``d``: the QP data at ``w`` if already computed."""
        if d is None:
            d = self.qpdata(w, p, mu, lam_dyn)
        attempts = ["hpipm"] if hpipm else []
        for attempt in attempts + ["warm", "cold", "proximal"]:
            if attempt == "proximal":
                d = self.qpdata(w, p, mu, np.zeros_like(lam_dyn))
            if attempt == "hpipm":
                qp = self.hpipm
                sol = qp(h=d[0], g=d[1], a=d[2], lba=ca.fmax(d[3], -HPIPM_INF), uba=d[4],
                         lbx=ca.fmax(d[5], -HPIPM_INF), ubx=ca.fmin(d[6], HPIPM_INF))
            else:
                qp = self.qp_prox if attempt == "proximal" else self.qrqp
                warm = dict(lam_a0=lam_a, lam_x0=lam_x) if attempt == "warm" else {}
                H = d[0] + self._prox if attempt == "proximal" else d[0]
                sol = qp(h=H, g=d[1], a=d[2], lba=d[3], uba=d[4], lbx=d[5], ubx=d[6], **warm)
            if qp.stats()["success"] and np.all(np.isfinite(np.asarray(sol["x"]))):
                return sol, d
            self.stats["qp_failures"] += 1
        return None, None

    def _second_opinion(self, x0, Xr, Ur, P):
        """The reference formulation (IPOPT, exact Hessian) from the shifted last plan, at most
        ``SECOND_OPINION_ITER`` iterations: ``(X, U, slack)`` if it solves, else ``None``. Needed on the
        pendulum's transients, where the full-step SQP meets indefinite QPs it cannot solve."""
        if self._reference is None:
            self._reference = ReferenceNmpc(self.system, self.model, self.config, self.dt, SECOND_OPINION_ITER)
        self._reference._warm = self._warm
        ok, _, X, U, sl = self._reference._solve(x0, Xr, Ur, P)
        return (X, U, sl) if ok and np.all(np.isfinite(U)) else None

    def _multipliers(self, lam_a):
        """What the QP data take of the constraint multipliers ``lam_a``: the terminal set's (``mu``,
        at least 0) and the dynamics gaps' as ``(nx, N)``."""
        return max(float(lam_a[-1]), 0.0), lam_a[self.gap_rows].T

    def _merit_at_iterate(self, w, d, Xr, Ur, P, nu):
        """The l1 merit at the current iterate from this iteration's QP data (its equality rows hold
        the dynamics' gaps), without another pass of the model over the horizon."""
        X, U, sl = w[self.ix], w[self.iu], w[self.islk]
        e, v, eN = X[:-1] - Xr[:-1], U - Ur, X[-1] - Xr[-1]
        terminal = float(eN @ P @ eN)
        cost = float(np.sum((e @ self.Q) * e) + np.sum((v @ self.R) * v)) + terminal + self.terminal_penalty * sl
        gaps = np.asarray(d[3]).ravel()[:self.N * self.system.nx]
        return cost + nu * (float(np.sum(np.abs(gaps))) + max(0.0, terminal - self.gamma - sl))

    def _line_search(self, w, dw, p, nu, m0, trial):
        """The step length and, for a full step, the QP data at the new iterate (else ``None``): the
        full step when it lowers the l1 merit ``cost + nu * violation`` (``m0()`` at ``w``; or when the
        step is already small: near the solution SQP converges quadratically with full steps), else the
        first of 1/2, 1/4, 1/8 that does (else the full step). Keeps the full-step SQP from cycling
        when the active set changes, e.g. as the terminal set stops binding. ``trial(v) -> (merit, d)``
        takes the merit of the full step from the next iteration's QP data, so an accepted step costs
        no extra pass of the model."""
        if np.max(np.abs(dw) / self.scale) < 1e-3 or self.config.rti:
            return 1.0, None
        m0 = m0()
        m1, d1 = trial(w + dw)
        if m1 < m0:
            return 1.0, d1
        merit = lambda v: (lambda c: float(c[0]) + nu * float(c[1]))(self.merit_parts(v, p))
        for t in (0.5, 0.25, 0.125):
            if merit(w + t * dw) < m0:
                return t, None
        return 1.0, d1

    def _predicted_converged(self, steps, t):
        """Whether the next step, predicted from quadratic convergence, is below ``predicted_tol``.

        Near the solution Newton-type steps contract as ``n_{k+1} ~ C n_k^2``. ``C`` is measured from
        this solve's last two steps, ``n_k / n_{k-1}^2``; that is conservative early on (the first pair
        is not yet in the quadratic regime). When the last solve converged within ``STEADY_STEPS``
        steps, its last measured ``C`` also serves for a full step below 1e-3 (steady tracking, where
        the warm start is close), at most ``C_REUSE`` solves in a row, so that ``C`` stays current;
        a step after a transient, a failure or a reset measures its own.
        """
        n = steps[-1]
        reuse = (self._C is not None and self._C_uses < C_REUSE and t == 1.0 and n < 1e-3
                 and self._C * n ** 2 < self.config.predicted_tol)
        if reuse:
            self._C_uses += 1
            return True
        if len(steps) >= 2 and steps[-2] > 0 and n < 1e-2:
            C = n / steps[-2] ** 2
            if C * n ** 2 < self.config.predicted_tol:
                self._C, self._C_uses = (C, 0) if len(steps) <= STEADY_STEPS else (None, 0)
                return True
        return False

    def _pack(self, X, U, sl):
        w = np.zeros(self.nw)
        w[self.ix.ravel()], w[self.iu.ravel()], w[self.islk] = X.ravel(), U.ravel(), sl
        return w

    def _start(self, x0, Xr, Ur):
        """The first iterate: the shifted primal-dual solution, else a roll-out of the model from x0."""
        nx, N = self.system.nx, self.N
        if self._pd is not None:
            wp, mu, lam_a, lam_x = self._pd
            X, U, sl = wp[self.ix], wp[self.iu], wp[self.islk]
            tail = np.asarray(self.sim(X[-1], U[-1])).ravel()
            G = lam_a[self.gap_rows]
            return self._pack(np.vstack([x0, X[2:], tail]), np.vstack([U[1:], U[-1]]), sl), mu, lam_a, lam_x, \
                np.vstack([G[1:], G[-1]]).T
        _, U = self._guess(x0, Xr, Ur)  # the shifted last plan after a failure, else u_ref
        U = np.clip(U, self.system.u_min, self.system.u_max)
        X = [x0]
        for k in range(N):
            X.append(np.asarray(self.sim(X[-1], U[k])).ravel())
        return self._pack(np.array(X), U, 0.0), 0.0, np.zeros(self.na), np.zeros(self.nw), np.zeros((nx, N))

    def _solve(self, x0, Xr, Ur, P):
        nx, N = self.system.nx, self.N
        p = np.r_[x0, np.ravel(Xr), np.ravel(Ur), np.ravel(P, order="F")]
        w, mu, lam_a, lam_x, lam_dyn = self._start(x0, Xr, Ur)
        start = (w, mu, lam_a, lam_x) if self._pd is not None else None
        exact, zero = self.hessian == "exact", np.zeros((nx, N))
        ok, it, steps, status, nu_merit = False, 0, [], "iteration budget reached", 0.0
        # a start from a converged plan gets the real-time budget; the first solve and the one after a
        # failed step (the loop's start-up and recovery) get three times as much
        budget = self.max_iter if self._converged else RECOVERY_BUDGET * self.max_iter
        deadline = None if self.config.time_budget is None else time.perf_counter() + self.config.time_budget
        # HPIPM (if chosen) in steady tracking only, after a solve that converged within STEADY_STEPS
        # iterations with no HPIPM failure, and only until it fails: from a start far off (start-up,
        # transients) the exact Hessian can be indefinite and HPIPM takes its whole budget to fail
        # (measured: first steps of 50-170 ms on the quadrotor, against 10-15 ms with qrqp)
        hpipm = self.solver == "hpipm" and self._steady
        failures = self.stats["qp_failures"]
        d = None  # the QP data at w, when the line search has computed them
        while it < budget:
            if deadline is not None and it and time.perf_counter() > deadline:
                status = "over the wall-time budget"
                break
            it += 1
            sol, d = self._step(w, p, mu, lam_dyn if exact else zero, lam_a, lam_x, d, hpipm=hpipm)
            hpipm = hpipm and self.stats["qp_failures"] == failures
            if sol is None:
                status = "QP failed (every retry)"
                break
            dw = np.asarray(sol["x"]).ravel()
            qp_a, qp_x = np.asarray(sol["lam_a"]).ravel(), np.asarray(sol["lam_x"]).ravel()
            nu_merit = max(nu_merit, 2 * float(np.max(np.abs(qp_a))))

            def trial(v, nu=nu_merit):  # the merit of the full step, from the QP data there
                m, l_dyn = self._multipliers(qp_a)
                d1 = self.qpdata(v, p, m, l_dyn if exact else zero)
                return self._merit_at_iterate(v, d1, Xr, Ur, P, nu), d1
            t, d = self._line_search(w, dw, p, nu_merit, lambda w0=w, d0=d: self._merit_at_iterate(w0, d0, Xr, Ur, P, nu_merit), trial)
            w = w + t * dw
            lam_a, lam_x = lam_a + t * (qp_a - lam_a), lam_x + t * (qp_x - lam_x)
            mu, lam_dyn = self._multipliers(lam_a)
            scale = self.scale.copy()
            scale[self.islk] = max(1.0, abs(w[self.islk]))
            n = float(np.max(np.abs(t * dw) / scale))
            steps.append(n)
            if self.config.rti:
                ok, status = True, "one real-time iteration"
                break
            if exact and self._predicted_converged(steps, t):
                ok, status = True, "converged"
                break
            if n < self.tol:
                ok, status = True, "converged"
                self._C = None if len(steps) > STEADY_STEPS else self._C
                break
        ok = ok and bool(np.all(np.isfinite(w)))
        over = deadline is not None and time.perf_counter() > deadline
        if not ok and not over:  # a second opinion, within its own budget, before the step counts as failed
            second = self._second_opinion(x0, Xr, Ur, P)
            if second is not None:
                self.stats["retries"] += 1
                X2, U2, sl2 = second
                self._pd, self._converged = (self._pack(X2, U2, sl2), 0.0, np.zeros(self.na), np.zeros(self.nw)), False
                self._steady = False
                self.stats["iterations"].append(it)
                return True, {"return_status": "solved by IPOPT (second opinion)", "iter_count": it}, X2, U2, sl2
        # after a failed step the next one starts from this one's start, the last converged plan shifted:
        # a failed iterate can be far off (measured: QPs that fail from it in the steps after)
        self._pd = (w, mu, lam_a, lam_x) if ok else start
        self._converged = ok
        self._steady = ok and it <= STEADY_STEPS and self.stats["qp_failures"] == failures
        if not ok:
            self._C = None
        self.stats["iterations"].append(it)
        return ok, {"return_status": status, "iter_count": it}, w[self.ix], w[self.iu], float(w[self.islk])


REFERENCE_TOL = 1e-12  # IPOPT's tolerance in the reference formulation
QP_SOLVERS = ("qrqp", "hpipm")
QP_MAX_ITER = 200  # active-set iterations per QP (bounds the worst case)
HPIPM_INF = 1e8   # HPIPM's infinity (1e20 stalls its interior point)
HPIPM_MAX_ITER = 15  # interior-point iterations per QP (measured: 4-6 in the quadrotor's steady tracking)
PROXIMAL = 1e-6    # the proximal term of the last QP retry
C_REUSE = 4        # solves in a row that may stop on the last solve's measured contraction
STEADY_STEPS = 3   # a solve that converged within this many steps measured a contraction for the next
RECOVERY_BUDGET = 3  # SQP budget factor for a start that is not a converged plan
SECOND_OPINION_ITER = 100  # IPOPT's budget when it re-solves a step the SQP could not


NMPC_METHODS = {"opti": ReferenceNmpc, "fast": CompiledNmpc}


def make_nmpc(system, model, config=None, method="fast", **kwargs):
    """The NMPC of ``method``: ``'opti'`` (:class:`ReferenceNmpc`) or ``'fast'`` (:class:`CompiledNmpc`)."""
    if method not in NMPC_METHODS:
        raise ValueError(f"unknown NMPC method {method!r}: use 'fast' or 'opti'")
    return NMPC_METHODS[method](system, model, config, **kwargs)


MAX_GENERATED_C = 1e7  # bytes; the quadrotor ensemble's QP data are about 4 MB


_COMPILED = {}  # per process: digest of the CasADi function -> compiled library
_KERNELS = {}   # symbol prefix -> C source of an MLP kernel (linked into every library that calls it)


def mlp_kernels(weights):
    """The MLP ``weights = (W1, b1, W2, b2)`` with its derivatives as CasADi externals ``(val, fwd, hess)``
    (:func:`kmpc.casadi_bridge.mlp_derivative_source`): callable in an MX graph, and linked as C into
    the library of every function :func:`compiled` generates from such a graph."""
    weights = tuple(np.ascontiguousarray(w, float) for w in weights)
    digest = hashlib.sha256(b"".join(w.tobytes() + str(w.shape).encode() for w in weights)).hexdigest()[:16]
    name = f"kmpc_mlp_{digest}"
    if name not in _KERNELS:
        _KERNELS[name] = mlp_derivative_source(*weights, name)
    lib = _compile_c(f"{name}.c", _KERNELS[name].encode(), "the MLP kernel", [])
    return tuple(ca.external(name + part, lib) for part in ("_val", "_fwd", "_hess"))


def compiled(fun, what="model"):
    """``fun`` as generated C compiled with gcc (``build/casadi/``), loaded as a CasADi external.

    The library is named by a digest of the generated C text itself (with the MLP kernels it calls)
    and the compiler flags, so any change to the dynamics, the RK4 step, the MLP, the problem or the
    parameters compiles a new one and a library is never used for other code. Concurrent workers
    compile to a temporary name and rename. Within a process, the same function (by its serialised
    form) is generated once.
    """
    name = fun.name()
    key = hashlib.sha256(fun.serialize().encode()).hexdigest()
    if key in _COMPILED:
        return ca.external(name, _COMPILED[key])
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c")
        cg.add(fun)
        cg.generate(tmp + os.sep)
        text = (pathlib.Path(tmp) / f"{name}.c").read_bytes()
    if len(text) > MAX_GENERATED_C:
        raise RuntimeError(f"{what}: the generated C for the MPC is {len(text) / 1e6:.1f} MB (limit "
                           f"{MAX_GENERATED_C / 1e6:.0f} MB); gcc would take many minutes")
    kernels = [(f"{k}.c", src.encode()) for k, src in _KERNELS.items() if k.encode() + b"_" in text]
    _COMPILED[key] = _compile_c(f"{name}.c", text, what, kernels)
    return ca.external(name, _COMPILED[key])


def _compile_c(filename, text, what, extra):
    """The path of a shared library compiled from C ``text`` (and the ``extra`` ``(filename, text)``
    sources), in ``build/casadi/``, named by a digest of all of it and the compiler flags."""
    from .profiles import ROOT

    folder = ROOT / "build" / "casadi"
    digest = hashlib.sha256(text + b"".join(t for _, t in extra) + " ".join(GCC_FLAGS).encode()).hexdigest()[:20]
    lib = folder / f"{pathlib.Path(filename).stem}_{digest}.so"
    if lib.exists():
        return str(lib)
    if shutil.which("gcc") is None:
        raise RuntimeError("gcc not found: the fast NMPC compiles its model with gcc. Install it "
                           "(Debian: apt-get install gcc) or use the reference formulation, method='opti'.")
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        sources = []
        for fname, t in [(filename, text), *extra]:
            sources.append(pathlib.Path(tmp) / fname)
            sources[-1].write_bytes(t)
        out = pathlib.Path(tmp) / "lib.so"
        res = subprocess.run(["gcc", *GCC_FLAGS, *map(str, sources), "-o", str(out), "-lm"], capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"gcc failed to compile the MPC ({what}):\n{res.stderr[-2000:]}")
        os.replace(out, lib)
    return str(lib)


GCC_FLAGS = ("-fPIC", "-shared", "-O3", "-ffast-math", "-march=native")
