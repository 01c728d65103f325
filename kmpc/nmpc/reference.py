"""The NMPC problem, written as the paper writes it (eq. ``ftocp_knode_ensemble``, for tracking).

With ``e_k = x_k - r_k`` and ``v_k = u_k - u_ref_k``

    min   sum_k e_k'Q e_k + v_k'R v_k + e_N'P e_N + w s
    s.t.  x_0 = x(k),  x_{k+1} = F(x_k, u_k),  u_min <= u_k <= u_max,
          e_N'P e_N <= gamma + s,  s >= 0

``F`` is one RK4 step of ``f_c_hat + sum_j alpha_j d_j`` over the MPC step. The terminal set is
softened by an exact penalty (weight ``w``, ``config.terminal_penalty``): when the hard problem is
feasible and ``w`` exceeds the constraint's multiplier, the solution is the hard problem's; when it is
not, the controller still acts and ``s > 0`` records it. This is the package's one definition of the
problem; :class:`kmpc.nmpc.CompiledNmpc` solves the same one faster.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .base import Nmpc

REFERENCE_TOL = 1e-12  # IPOPT's tolerance: tight, so that the reference is the problem's solution


class ReferenceNmpc(Nmpc, method="opti"):
    """The paper's problem as written: CasADi Opti on MX, IPOPT with the exact Hessian, warm-started
    with the shifted previous plan, solved tightly (``REFERENCE_TOL``; the solver settings of ``config``
    are the compiled NMPC's and not used here; ``max_iter``: IPOPT's iteration limit)."""

    def __init__(self, system, model, config=None, dt=None, max_iter=3000):
        self.ipopt_max_iter = max_iter
        super().__init__(system, model, config, dt)

    def _build(self):
        s, nx, nu, N, c = self.system, self.system.nx, self.system.nu, self.N, self.config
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
        opti.minimize(J + pN + c.terminal_penalty * sl)
        opti.subject_to(X[:, 0] == x0)
        opti.subject_to(pN <= c.gamma + sl)
        opti.subject_to(sl >= 0)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": REFERENCE_TOL,
                                                     "max_iter": self.ipopt_max_iter})
        self._opti = dict(opti=opti, X=X, U=U, s=sl, x0=x0, Xr=Xr, Ur=Ur, P=Pm)

    def plan(self, x0, Xr, Ur, P, warm=None):
        """``(ok, stats, X (N+1, nx), U (N, nu), slack)`` from the plan ``warm = (X, U)`` shifted (none:
        a cold start), without the bookkeeping of :meth:`solve` (the compiled NMPC's second opinion)."""
        self._warm = warm
        return self._solve(x0, Xr, Ur, P)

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
