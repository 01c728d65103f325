"""IPOPT's second opinion on a step the SQP could not solve: the problem of :mod:`kmpc.nmpc.reference`, in the
SQP's stage-wise layout (:class:`kmpc.nmpc.qp.StructuredQp`), with its exact derivatives.

The same problem as the reference's, written over ``w = [x_0 u_0 | ... | x_{N-1} u_{N-1} s | x_N]``:

    min  sum_k e_k'Q e_k + v_k'R v_k + e_N'P e_N + w s
    s.t. F(x_k, u_k) - x_{k+1} = 0,  e_N'P e_N - s <= gamma,  x_0 = x(k) (a bound),  u_min <= u_k <= u_max,  s >= 0

IPOPT (tolerance ``REFERENCE_TOL``, the reference's) is handed the gradient of the cost, the Jacobian of the
constraints and the Hessian of the Lagrangian as functions of their own: the dynamics' rows and curvature come from
:func:`kmpc.nmpc.derivatives.stage_derivatives` (one RK4 step, its Jacobian and its Hessian, the MLP in its C
kernels), mapped over the horizon, so IPOPT never differentiates the model itself (the reference's Opti does so
through CasADi's MX graph of the MLP, which takes most of its time). The functions are MX graphs that call the
model's MLP kernels, which the SQP has compiled already; they are not compiled themselves (measured on a pendulum
handoff: 25 ms with gcc against 39 ms without, but gcc takes 4.6 s per quadrotor model, for each of a seed's nine
models, for steps that are rare). IPOPT's final multipliers are not computed (``no_nlp_grad``: the MLP kernels have
no CasADi derivatives, and the SQP restarts its own multipliers after a handoff). The solver is built once per
model and process (:func:`second_opinion`) when the SQP is: a step that hands over pays no set-up (measured: 40-80 ms).
"""
from __future__ import annotations

import hashlib

import casadi as ca
import numpy as np

from .derivatives import stage_derivatives, step_function
from .qp import _symbols
from .reference import REFERENCE_TOL

_SOLVERS = {}  # per process: (model, layout) digest -> SecondOpinion


class SecondOpinion:
    """IPOPT on the stage-wise problem of ``layout`` (a built :class:`kmpc.nmpc.qp.StructuredQp`) for ``model``
    with MPC step ``dt``, at most ``max_iter`` iterations. :meth:`plan` solves one step."""

    def __init__(self, layout, model, dt, max_iter):
        self.layout, self.max_iter = layout, max_iter
        L, s, c = layout, layout.system, layout.config
        v = _symbols(L)
        N, nx, nu, nz = v.N, v.nx, v.nu, v.nx + v.nu
        Q, R = np.atleast_2d(c.Q), np.atleast_2d(c.R)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", N * nx + 1)
        lam_dyn = ca.reshape(lam_g[:N * nx], nx, N)
        Xn = step_function(s, model, dt).map(N)(v.X[:, :N], v.U)
        Xj, J = stage_derivatives(s, model, dt, exact=False).map(N)(v.X[:, :N], v.U)
        Hdyn = stage_derivatives(s, model, dt, exact=True).map(N)(v.X[:, :N], v.U, lam_dyn)[2]
        terminal = ca.bilin(v.Pm, v.eN, v.eN)
        cost = sum(ca.bilin(Q, v.X[:, k] - v.Xr[:, k], v.X[:, k] - v.Xr[:, k])
                   + ca.bilin(R, v.U[:, k] - v.Ur[:, k], v.U[:, k] - v.Ur[:, k]) for k in range(N)) \
            + terminal + c.terminal_penalty * v.sl
        g, gj = (ca.vertcat(ca.vec(X - v.X[:, 1:]), terminal - v.sl) for X in (Xn, Xj))
        grad = ca.vertcat(*sum([[2 * ca.mtimes(Q, v.X[:, k] - v.Xr[:, k]), 2 * ca.mtimes(R, v.U[:, k] - v.Ur[:, k])]
                                for k in range(N)], []), ca.MX(c.terminal_penalty), v.Pe2)
        # the constraints' Jacobian, stage by stage: d(F_k - x_{k+1}) = J_k dz_k - dx_{k+1}; the terminal row 2 e_N'P, -1
        rows, eye = [], ca.MX(ca.DM.eye(nx))
        for k in range(N):
            row = ([ca.MX(nx, L.off[k])] if L.off[k] else []) + [J[:, k * nz:(k + 1) * nz]]
            row += ([ca.MX(nx, 1)] if k == N - 1 else []) + [-eye]
            if L.nw - L.off[k + 1] - nx:
                row.append(ca.MX(nx, L.nw - L.off[k + 1] - nx))
            rows.append(ca.horzcat(*row))
        rows.append(ca.horzcat(ca.MX(1, L.islk), ca.MX(-1), v.Pe2.T))
        jac = ca.vertcat(*rows)
        # the Hessian of lam_f f + lam_g'g: per stage lam_f blkdiag(2Q, 2R) + the dynamics' curvature, the slack
        # none, x_N (lam_f + lam_terminal) 2P
        Wc = np.block([[2 * Q, np.zeros((nx, nu))], [np.zeros((nu, nx)), 2 * R]])
        blocks = []
        for k in range(N):
            Hk = lam_f * ca.MX(Wc) + Hdyn[:, k * nz:(k + 1) * nz]
            blocks.append(ca.diagcat(Hk, ca.MX(1, 1)) if k == N - 1 else Hk)
        blocks.append(2 * (lam_f + lam_g[-1]) * v.Pm)
        hess = ca.triu(ca.diagcat(*blocks))
        fg = ca.Function("so_fg", [v.w, v.p], [cost, g])
        grad_f = ca.Function("so_grad_f", [v.w, v.p], [cost, grad])
        jac_g = ca.Function("so_jac_g", [v.w, v.p], [gj, jac])
        hess_lag = ca.Function("so_hess_lag", [v.w, v.p, lam_f, lam_g], [hess])
        w, p = ca.MX.sym("w", L.nw), ca.MX.sym("p", v.p.shape[0])
        f_, g_ = fg(w, p)
        opts = {"print_time": False, "no_nlp_grad": True, "calc_lam_p": False, "calc_lam_x": False, "calc_f": False,
                "calc_g": False, "grad_f": grad_f, "jac_g": jac_g, "hess_lag": hess_lag,
                "ipopt": {"print_level": 0, "sb": "yes", "tol": REFERENCE_TOL, "max_iter": max_iter}}
        self.solver = ca.nlpsol("second_opinion", "ipopt", {"x": w, "p": p, "f": f_, "g": g_}, opts)
        self.lbg = np.r_[np.zeros(N * nx), -np.inf]
        self.ubg = np.r_[np.zeros(N * nx), c.gamma]
        lbw, ubw = np.full(L.nw, -np.inf), np.full(L.nw, np.inf)
        lbw[L.iu.ravel()], ubw[L.iu.ravel()] = np.tile(s.u_min, N), np.tile(s.u_max, N)
        lbw[L.islk] = 0.0
        self.lbw, self.ubw = lbw, ubw

    def plan(self, x0, Xr, Ur, P, X, U):
        """``(ok, X (N+1, nx), U (N, nu), slack)`` for state ``x0``, references ``Xr``, ``Ur``, terminal ``P``,
        started from the plan ``X``, ``U`` (slack 0)."""
        L = self.layout
        p = np.r_[x0, np.ravel(Xr), np.ravel(Ur), np.ravel(P, order="F")]
        lbw, ubw = self.lbw.copy(), self.ubw.copy()
        lbw[:len(x0)] = ubw[:len(x0)] = x0
        sol = self.solver(x0=L.pack(X, U, 0.0), p=p, lbx=lbw, ubx=ubw, lbg=self.lbg, ubg=self.ubg)
        w = np.asarray(sol["x"]).ravel()
        ok = bool(self.solver.stats()["success"]) and bool(np.all(np.isfinite(w)))
        return ok, w[L.ix], w[L.iu], float(w[L.islk])


def second_opinion(layout, model, dt, max_iter):
    """The :class:`SecondOpinion` of ``model`` on ``layout`` (built once per process for the same model, system
    configuration, MPC settings and step)."""
    s = layout.system
    weights = None if model.weights is None else [np.asarray(w).tobytes() for w in model.weights]
    key = hashlib.sha256(repr((model.name, s._params(model.params), weights, s.name, s.config, layout.config, dt,
                               max_iter)).encode()).hexdigest()
    if key not in _SOLVERS:
        _SOLVERS[key] = SecondOpinion(layout, model, dt, max_iter)
    return _SOLVERS[key]
