"""Terminal ingredients (Proposition 1) and a numerical check of Theorem 1's conditions (a)-(e).

Conventions (paper Sec. 4.1, Proposition 1): the paper writes the local law as ``u = K x``; python-control's ``dlqr``
returns ``K_pc`` for ``u = -K_pc x``, so ``K = -K_pc``. ``P`` solves
``A_cl' P A_cl + rho (Q + K'RK) - P = 0``, i.e. ``control.dlyap(A_cl.T, rho (Q + K'RK))``.
Everything is in error coordinates ``e = x - x_eq``, ``v = u - u_eq`` about an equilibrium of the
*prediction model* (for the learned model, the learned equilibrium); the quadrotor's tracking MPC
linearises at hover with the learned equilibrium's input instead (see ``TrackingController``).
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import control
import numpy as np


def model_equilibrium(system, model, x_ref):
    """The model's equilibrium nearest to ``x_ref``: ``min |x - x_ref|^2 s.t. f_c(x, u) = 0`` and ``x``
    on the state manifold (the quadrotor's unit quaternion), by IPOPT.

    A learned residual is not exactly zero in every component, so ``x_ref`` with some input is in
    general *not* an equilibrium of the learned model; the nearest one is. Returns ``(x_eq, u_eq)``.
    """
    x, u = ca.MX.sym("x", system.nx), ca.MX.sym("u", system.nu)
    W = None if model.weights is None else tuple(ca.DM(w) for w in model.weights)
    x_ref = np.asarray(x_ref, float)
    nlp = {"x": ca.vertcat(x, u), "f": ca.sumsqr(x - x_ref), "g": ca.vertcat(model.continuous(system, x, u, W), *system.manifold(x))}
    solver = ca.nlpsol("equilibrium", "ipopt", nlp, {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-14}})
    sol = solver(x0=np.r_[x_ref, np.zeros(system.nu)], lbg=0, ubg=0)
    z = np.asarray(sol["x"]).ravel()
    # IPOPT may stop at 'Search_Direction_Becomes_Too_Small' at this tolerance: the point is then
    # still accepted if it is an equilibrium to 1e-9 (the check that matters)
    status = solver.stats()["return_status"]
    stalled = status in ("Search_Direction_Becomes_Too_Small", "Solved_To_Acceptable_Level")
    if not (solver.stats()["success"] or stalled) or np.max(np.abs(np.asarray(sol["g"]))) > 1e-9:
        raise RuntimeError(f"{model.name}: no equilibrium found near {x_ref} ({solver.stats()['return_status']})")
    return z[: system.nx], z[system.nx:]


def linearise(system, model, x_eq, u_eq, dt=None):
    """``A, B`` of the discrete (RK4, MPC step) model at ``(x_eq, u_eq)``, exact by CasADi AD."""
    dt = system.mpc_dt if dt is None else dt
    F = model.step_function(system, dt)
    x, u = ca.MX.sym("x", system.nx), ca.MX.sym("u", system.nu)
    jac = ca.Function("AB", [x, u], [ca.jacobian(F(x, u), x), ca.jacobian(F(x, u), u)])
    A, B = jac(x_eq, u_eq)
    return np.array(A), np.array(B)


@dataclass
class TerminalIngredients:
    """In full error coordinates (``K``, ``P``) and in the chart (``*_c``), where P_c > 0."""
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray      # paper convention: v = K e
    P: np.ndarray
    A_cl: np.ndarray
    rho: float
    T: np.ndarray      # chart: e_c = T e
    K_c: np.ndarray
    P_c: np.ndarray
    A_cl_c: np.ndarray
    Q: np.ndarray      # the stage cost they were computed for (full error coordinates)
    R: np.ndarray

    def residual(self):
        """``A_cl' P A_cl + rho (Q + K'RK) - P`` in the chart: zero up to rounding when P is right."""
        Q, R = self.Q, self.R
        Qc = self.T @ Q @ self.T.T
        return self.A_cl_c.T @ self.P_c @ self.A_cl_c + self.rho * (Qc + self.K_c.T @ R @ self.K_c) - self.P_c


def terminal_ingredients(A, B, Q, R, rho, chart=None):
    """LQR gain and terminal cost of Proposition 1 for the pair ``(A, B)``; rho must exceed 1.

    ``chart`` lists the state components kept for the LQR and Lyapunov equation (default: all).
    The quadrotor drops ``q_w``: on the unit sphere near hover ``dq_w = -|dq_vec|^2 / 2`` is second
    order, so its linearisation has an uncontrollable unit eigenvalue and no stabilising LQR; in
    the 12-state chart it has. ``K = K_c T`` and ``P = T' P_c T`` then act on full error vectors.
    """
    if not rho > 1:
        raise ValueError(f"rho must be greater than 1 (Proposition 1), got {rho}")
    n = A.shape[0]
    T = np.eye(n)[list(range(n)) if chart is None else list(chart)]
    Ac, Bc, Qc = T @ A @ T.T, T @ B, T @ Q @ T.T
    K_pc, _, _ = control.dlqr(Ac, Bc, Qc, R)
    Kc = -np.asarray(K_pc)
    A_cl_c = Ac + Bc @ Kc
    if np.max(np.abs(np.linalg.eigvals(A_cl_c))) >= 1:
        raise ValueError("A + BK is not Schur stable: (A, B) is not stabilisable with these Q, R")
    Pc = np.asarray(control.dlyap(A_cl_c.T, rho * (Qc + Kc.T @ R @ Kc)))
    Pc = 0.5 * (Pc + Pc.T)
    K = Kc @ T
    return TerminalIngredients(A, B, K, T.T @ Pc @ T, A + B @ K, rho, T, Kc, Pc, A_cl_c, np.asarray(Q), np.asarray(R))


def sample_sublevel_set(P, gamma, n, rng):
    """``n`` points of ``{e : e'Pe <= gamma}``: uniform inside, a quarter of them on the boundary."""
    nx = P.shape[0]
    z = rng.standard_normal((n, nx))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    r = rng.uniform(size=(n, 1)) ** (1 / nx)
    r[: n // 4] = 1.0
    Linv_T = np.linalg.inv(np.linalg.cholesky(P)).T  # e = L^{-T} z has e'Pe = |z|^2
    return np.sqrt(gamma) * (r * z) @ Linv_T.T


def check_conditions(system, model, x_eq, u_eq, ing, gamma, n=20000, seed=0, dt=None):
    """Check (a)-(e) of Theorem 1 on ``n`` samples of X_f for the model's own discrete dynamics, with the
    stage cost ``ing.Q``, ``ing.R`` the ingredients were computed for.

    Returns a dict: a boolean per condition and the worst margin seen for (c), (d), (e).
    (b) X_f is closed with the origin inside because P > 0 and gamma > 0; X = R^n here.
    Samples are drawn in the chart and, for the quadrotor, projected back onto the unit sphere.
    """
    if not gamma > 0:
        raise ValueError(f"gamma must be positive (X_f = {{e : e'Pe <= gamma}}), got {gamma}")
    Q, R = ing.Q, ing.R
    rng = np.random.default_rng(seed)
    dt = system.mpc_dt if dt is None else dt
    F = model.discrete_numpy(system, dt)
    Ec = sample_sublevel_set(ing.P_c, gamma, n, rng)
    X = system.project(x_eq + Ec @ ing.T)
    E = X - x_eq
    V = E @ ing.K.T
    U = u_eq + V
    En = F(X, U) - x_eq
    p = lambda e: np.einsum("bi,ij,bj->b", e, ing.P, e)
    q = np.einsum("bi,ij,bj->b", E, Q, E) + np.einsum("bi,ij,bj->b", V, R, V)
    d_margin = p(En) - gamma                     # (d): <= 0
    e_margin = p(En) - p(E) + q                  # (e): <= 0
    c_margin = np.max(np.maximum(U - system.u_max, system.u_min - U), axis=1)  # (c): <= 0
    pos = lambda M: bool(np.all(np.linalg.eigvalsh(0.5 * (M + M.T)) > 0))
    return dict(
        a=pos(ing.T @ Q @ ing.T.T) and pos(R) and pos(ing.P_c), b=bool(gamma > 0 and pos(ing.P_c)),
        c=bool(np.all(c_margin <= 0)), d=bool(np.all(d_margin <= 1e-12)), e=bool(np.all(e_margin <= 1e-12)),
        c_worst=float(c_margin.max()), d_worst=float(d_margin.max()), e_worst=float(e_margin.max()), samples=n)


def largest_gamma(system, model, x_eq, u_eq, ing, conditions=("d", "e"), n=4000, seed=0, lo=1e-8, hi=1e4,
                  iters=30, dt=None):
    """Largest gamma in ``[lo, hi]`` (bisection in log scale) for which ``conditions`` hold on the samples of X_f.

    Returns 0 if they fail already at ``lo`` and ``hi`` if they hold up to ``hi``.
    """
    ok = lambda g: (lambda r: all(r[c] for c in conditions))(check_conditions(system, model, x_eq, u_eq, ing, g, n, seed, dt))
    if not ok(lo):
        return 0.0
    if ok(hi):
        return hi
    for _ in range(iters):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo
