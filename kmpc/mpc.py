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

from .casadi_bridge import mlp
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


QPSOL_OPTIONS = {  # quiet settings of the QP solvers tried inside sqpmethod
    "qrqp": {"print_iter": False, "print_header": False},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10, "polish": True, "max_iter": 20000}},
    "proxqp": {"proxqp": {"eps_abs": 1e-10}},
    "piqp": {},
    "daqp": {},
}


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
        if cfg.solver not in ("sqpmethod", "ipopt"):
            raise ValueError(f"unknown solver {cfg.solver!r}: use 'sqpmethod' or 'ipopt'")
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
        self._warm, self._lam = None, None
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
        self._warm, self._lam = None, None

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
    with the shifted previous plan (``config.solver``, ``hessian`` and ``max_iter`` are not used)."""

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
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": self.tol})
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


class CompiledNmpc(Nmpc):
    """The same problem on a compiled model: the RK4 step as generated C (with its Jacobian and, for
    ``hessian='exact'``, its second derivatives), gcc -O3, mapped over the horizon; the MLP written
    column by column so that gcc vectorises it. ``hessian='gauss-newton'`` compiles the step and its
    Jacobian only and gives the solver the Hessian without the dynamics' curvature (``hess_lag``;
    exact and constant for this quadratic cost and terminal constraint). ``solver='sqpmethod'``: SQP
    (``qpsol``, default qrqp, at most 100 iterations) warm-started with the previous primal-dual
    solution, IPOPT re-solving when SQP stops short; ``solver='ipopt'``: warm-started IPOPT. Without
    multipliers to start from (first step, after a failure) IPOPT starts cold, with its default
    barrier parameter.
    """

    def __init__(self, system, model, config=None, dt=None, qpsol="qrqp"):
        self.qpsol = qpsol
        super().__init__(system, model, config, dt)

    def _build(self):
        s, nx, nu, N = self.system, self.system.nx, self.system.nu, self.N
        gn = self.hessian == "gauss-newton"
        Fe = compiled_step(self.system, self.model, self.dt, second_order=not gn)
        # decision vector w = [x_0, ..., x_N, u_0, ..., u_{N-1}, s] (time-major, as numpy's ravel)
        w = ca.MX.sym("w", nx * (N + 1) + nu * N + 1)
        p = ca.MX.sym("p", nx + nx * (N + 1) + nu * N + nx * nx)
        X = ca.reshape(w[: nx * (N + 1)], nx, N + 1)
        U = ca.reshape(w[nx * (N + 1): -1], nu, N)
        sl = w[-1]
        x0, o = p[:nx], nx
        Xr = ca.reshape(p[o: o + nx * (N + 1)], nx, N + 1)
        o += nx * (N + 1)
        Ur = ca.reshape(p[o: o + nu * N], nu, N)
        o += nu * N
        Pm = ca.reshape(p[o:], nx, nx)
        Xn = Fe.map(N)(X[:, :N], U)
        E, V = X[:, :N] - Xr[:, :N], U - Ur
        eN = X[:, N] - Xr[:, N]
        pN = ca.bilin(Pm, eN, eN)
        J = ca.sumsqr(ca.mtimes(np.linalg.cholesky(self.Q).T, E)) + ca.sumsqr(ca.mtimes(np.linalg.cholesky(self.R).T, V)) \
            + pN + self.terminal_penalty * sl
        g = ca.vertcat(X[:, 0] - x0, ca.vec(Xn - X[:, 1:]), pN - sl)
        nlp = {"x": w, "p": p, "f": J, "g": g}
        hess = {}
        if gn:
            # Gauss-Newton: the Hessian of the Lagrangian without the dynamics' curvature. The cost and
            # the terminal constraint are quadratic, so what is left is exact and constant in w.
            lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.shape[0])
            H = lam_f * ca.hessian(J, w)[0] + lam_g[-1] * ca.hessian(pN, w)[0]
            hess = {"ipopt": {"hess_lag": ca.Function("H", [w, p, lam_f, lam_g], [ca.triu(H)])},
                    "sqpmethod": {"hess_lag": ca.Function("H", [w, p, lam_f, lam_g], [H])}}
        base = {"print_level": 0, "sb": "yes", "tol": self.tol, "max_iter": self.max_iter}
        ipopt = ca.nlpsol("nmpc_ipopt", "ipopt", nlp, {"print_time": False, **hess.get("ipopt", {}), "ipopt": base | {
            "warm_start_init_point": "yes", "warm_start_bound_push": 1e-9, "warm_start_bound_frac": 1e-9,
            "warm_start_mult_bound_push": 1e-9, "mu_init": 1e-6}})
        # without multipliers from a previous solve (first step, after a failure) IPOPT starts with its
        # default barrier parameter: mu_init = 1e-6 from a guess that is not near a solution stalls
        self._cold = ca.nlpsol("nmpc_ipopt_cold", "ipopt", nlp, {"print_time": False, **hess.get("ipopt", {}), "ipopt": base})
        if self.solver == "ipopt":
            self._solvers = [ipopt]
        else:
            # SQP first; if it stops short of 'Solve_Succeeded', IPOPT re-solves from the same start
            qp_opts = QPSOL_OPTIONS.get(self.qpsol, {}) | {"error_on_fail": False}
            sqp = ca.nlpsol("nmpc_sqp", "sqpmethod", nlp, dict(
                print_time=False, qpsol=self.qpsol, print_header=False, print_iteration=False, print_status=False,
                qpsol_options=qp_opts,
                tol_pr=self.tol, tol_du=self.tol, max_iter=100, **hess.get("sqpmethod", {})))
            self._solvers = [sqp, ipopt]
        ng = nx * (N + 1) + 1
        self._lbg = np.r_[np.zeros(ng - 1), -np.inf]
        self._ubg = np.r_[np.zeros(ng - 1), self.gamma]
        self._lbw = np.r_[np.full(nx * (N + 1), -np.inf), np.tile(s.u_min, N), 0.0]
        self._ubw = np.r_[np.full(nx * (N + 1), np.inf), np.tile(s.u_max, N), np.inf]
        self._lam = None

    def _solve(self, x0, Xr, Ur, P):
        nx, nu, N = self.system.nx, self.system.nu, self.N
        Xg, Ug = self._guess(x0, Xr, Ur)
        w0 = np.r_[Xg.ravel(), Ug.ravel(), 0.0]
        p = np.r_[x0, Xr.ravel(), Ur.ravel(), np.ravel(P, order="F")]
        args = dict(x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg)
        if self._lam is not None:
            args.update(lam_g0=self._lam[0], lam_x0=self._lam[1])
        solvers = self._solvers if self._lam is not None else [self._cold]
        for attempt, solver in enumerate(solvers):
            try:
                sol = solver(**args)
                stats = solver.stats()
                # sqpmethod can report success while stopping short ('Search_Direction_Becomes_Too_Small')
                ok = bool(stats["success"]) and stats["return_status"] != "Search_Direction_Becomes_Too_Small"
            except RuntimeError as err:  # a solver that throws is a failed step, not a crash
                sol, stats, ok = None, {"return_status": f"error: {err}"[:200]}, False
            if ok:
                break
            if attempt + 1 < len(solvers):
                self.stats["retries"] += 1
        if sol is None:
            return False, stats, np.full((N + 1, nx), np.nan), np.full((N, nu), np.nan), np.nan
        w = np.asarray(sol["x"]).ravel()
        if ok:
            self._lam = (np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel())
        else:
            self._lam = None
        X = w[: nx * (N + 1)].reshape(N + 1, nx)
        U = w[nx * (N + 1): nx * (N + 1) + nu * N].reshape(N, nu)
        return ok, stats, X, U, float(w[-1])


NMPC_METHODS = {"opti": ReferenceNmpc, "fast": CompiledNmpc}


def make_nmpc(system, model, config=None, method="fast", **kwargs):
    """The NMPC of ``method``: ``'opti'`` (:class:`ReferenceNmpc`) or ``'fast'`` (:class:`CompiledNmpc`)."""
    if method not in NMPC_METHODS:
        raise ValueError(f"unknown NMPC method {method!r}: use 'fast' or 'opti'")
    return NMPC_METHODS[method](system, model, config, **kwargs)


MAX_GENERATED_C = 5e6  # bytes; the pendulum's 960-unit ensemble needs about 1 MB


_COMPILED = {}  # per process: model digest -> compiled library (generating the C costs about a second)


def _model_digest(system, model, dt, second_order):
    """A digest of everything the generated C depends on, to skip regenerating it within a process."""
    h = hashlib.sha256(repr((system.name, sorted(system._params(model.params).items()), dt, second_order,
                             ca.__version__)).encode())
    for w in model.weights or ():
        h.update(np.ascontiguousarray(w).tobytes())
    return h.hexdigest()


def compiled_step(system, model, dt, second_order=True):
    """The RK4 step of ``model`` as a compiled CasADi external ``F(x, u)``, with ``jac_F`` and (if
    ``second_order``) ``jac_jac_F``.

    The library in ``build/casadi/`` is named by a digest of the generated C text itself (and the
    compiler flags), so any change to the dynamics, the RK4 step, the MLP or the parameters compiles
    a new one and an old library is never used for other dynamics. Concurrent workers compile to a
    temporary name and rename.
    """
    from .profiles import ROOT

    key = _model_digest(system, model, dt, second_order)
    if key in _COMPILED:
        return ca.external("F", _COMPILED[key])
    x, u = ca.MX.sym("x", system.nx), ca.MX.sym("u", system.nu)
    if model.weights is None:
        fx = lambda xx, uu: system.f(xx, uu, model.params)
    else:
        fx = lambda xx, uu: system.f(xx, uu, model.params) + mlp(ca.vertcat(xx, uu), *model.weights, columnwise=True)
    F = ca.Function("F", [x, u], [rk4(fx, x, u, dt)], ["x", "u"], ["xn"])
    JF = F.jacobian()
    folder = ROOT / "build" / "casadi"
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        cg = ca.CodeGenerator("step.c")
        for fun in (F, JF, JF.jacobian()) if second_order else (F, JF):
            cg.add(fun)
        cg.generate(tmp + os.sep)
        src = pathlib.Path(tmp) / "step.c"
        text = src.read_bytes()
        if len(text) > MAX_GENERATED_C:
            raise RuntimeError(
                f"{model.name}: the generated C for the MPC model is {len(text) / 1e6:.1f} MB (limit "
                f"{MAX_GENERATED_C / 1e6:.0f} MB); gcc would take many minutes. This happens for the learned "
                f"quadrotor models (second derivatives of 13 outputs in 17 inputs): use hessian='gauss-newton'.")
        lib = folder / f"step_{hashlib.sha256(text + ' '.join(GCC_FLAGS).encode()).hexdigest()[:20]}.so"
        if not lib.exists():
            if shutil.which("gcc") is None:
                raise RuntimeError("gcc not found: the fast NMPC compiles its model with gcc. Install it "
                                   "(Debian: apt-get install gcc) or use the reference formulation, method='opti'.")
            out = pathlib.Path(tmp) / "step.so"
            res = subprocess.run(["gcc", *GCC_FLAGS, str(src), "-o", str(out), "-lm"], capture_output=True, text=True)
            if res.returncode != 0:
                raise RuntimeError(f"gcc failed to compile the MPC model:\n{res.stderr[-2000:]}")
            os.replace(out, lib)
    _COMPILED[key] = str(lib)
    return ca.external("F", str(lib))


GCC_FLAGS = ("-fPIC", "-shared", "-O3", "-ffast-math", "-march=native")
