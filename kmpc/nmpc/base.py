"""What every NMPC of the package shares: the prediction model, what a solve reports, the interface
(warm start, failure counting, fallback to the shifted plan) and the factory by method name."""
from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..casadi_bridge import mlp
from ..systems import rk4

NMPC_METHODS = {}  # method name -> Nmpc subclass (each registers itself: class X(Nmpc, method="..."))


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
    second_opinion: bool = False  # solved by IPOPT after the SQP could not (:class:`kmpc.nmpc.CompiledNmpc`)


class Nmpc:
    """The shared interface: a parametric NMPC problem built once; :meth:`solve` warm-starts from the
    last solution, counts failures and falls back to the shifted previous plan.

    ``config`` is the case study's :class:`kmpc.params.MpcConfig` (default ``system.config.mpc``;
    ``dataclasses.replace`` it for a variant), the one place of ``N``, ``gamma``, the terminal
    penalty and the solver settings. Subclasses build the problem in ``_build`` and solve it in
    ``_solve(x0, x_ref, u_ref, P) -> (ok, stats, X, U, slack)``.
    """

    def __init_subclass__(cls, method=None, **kwargs):
        super().__init_subclass__(**kwargs)
        if method is not None:
            NMPC_METHODS[method] = cls

    def __init__(self, system, model, config=None, dt=None):
        cfg = system.config.mpc if config is None else config
        if cfg.hessian not in ("exact", "gauss-newton"):
            raise ValueError(f"unknown Hessian {cfg.hessian!r}: use 'exact' or 'gauss-newton'")
        self.system, self.model, self.config = system, model, cfg
        self.dt = system.mpc_dt if dt is None else dt
        nx, nu = system.nx, system.nu
        if self.Q.shape != (nx, nx) or self.R.shape != (nu, nu):
            raise ValueError(f"Q must be {nx}x{nx} and R {nu}x{nu}, got {self.Q.shape} and {self.R.shape}")
        if not np.all(system.u_min <= system.u_max):
            raise ValueError(f"input bounds are empty: u_min {system.u_min} > u_max {system.u_max}")
        self.stats = dict(solves=0, failures=0, fallbacks=0, retries=0, slack_active=0, times=[])
        self._warm = None
        self._build()

    @property
    def N(self):
        """The horizon [MPC steps], ``config.N``."""
        return self.config.N

    @property
    def Q(self):
        """The state weight ``(nx, nx)`` of ``config``."""
        return np.atleast_2d(self.config.Q)

    @property
    def R(self):
        """The input weight ``(nu, nu)`` of ``config``."""
        return np.atleast_2d(self.config.R)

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
        self.stats["solves"] += 1
        self.stats["times"].append(dt)
        u0 = U[0] if ok else self._fallback(u_ref)
        if ok:
            self._warm = (X, U)
            if sl > 1e-6:
                self.stats["slack_active"] += 1
        return np.clip(u0, self.system.u_min, self.system.u_max), SolveInfo(
            ok, str(stats.get("return_status", "")), sl, dt, int(stats.get("iter_count", -1)), not ok, X, U,
            ok and bool(stats.get("second_opinion", False)))

    def _fallback(self, u_ref):
        """A failed solve, counted: the shifted previous plan's first input (the plan shifted for the
        next warm start), else ``u_ref[0]`` clipped to the bounds."""
        self.stats["failures"] += 1
        self.stats["fallbacks"] += 1
        if self._warm is None:
            return np.clip(u_ref[0], self.system.u_min, self.system.u_max)
        Xw, Uw = self._warm
        self._warm = (np.vstack([Xw[1:], Xw[-1]]), np.vstack([Uw[1:], Uw[-1]]))
        return Uw[1] if len(Uw) > 1 else Uw[0]


def make_nmpc(system, model, config=None, method="fast", **kwargs):
    """The NMPC of ``method``: ``'opti'`` (:class:`kmpc.nmpc.ReferenceNmpc`) or ``'fast'``
    (:class:`kmpc.nmpc.CompiledNmpc`)."""
    if method not in NMPC_METHODS:
        names = " or ".join(repr(m) for m in sorted(NMPC_METHODS))
        raise ValueError(f"unknown NMPC method {method!r}: use {names}")
    return NMPC_METHODS[method](system, model, config, **kwargs)
