"""One RK4 step of a prediction model with its derivatives, as CasADi Functions.

With ``h = tanh(W1 z + b1)`` the MLP's Jacobian is ``W2 diag(1 - h^2) W1`` and the Hessian of
``m' mlp`` is ``W1' diag((W2' m) (-2 h (1 - h^2))) W1``; the RK4 stage inputs are affine in the stage
slopes, so ``Hess(lam' x_next) = sum_i M_i' Hess(mu_i' f)(z_i) M_i`` with ``M_i = d z_i / d z`` and
``mu_i`` the adjoint of slope i. The MLP and its derivatives are the C kernels of
:func:`kmpc.nmpc.codegen.mlp_kernels`, which the generated C calls.
"""
from __future__ import annotations

import casadi as ca

from ..systems import rk4
from .codegen import mlp_kernels


def stage_derivatives(system, model, dt, exact=True):
    """One RK4 step with its derivatives, written out from the one-hidden-layer structure of the MLP.

    Returns a CasADi Function ``(x, u[, lam]) -> (x_next, J[, H])``: ``J = d x_next / d[x; u]``
    ``(nx, nx + nu)`` and (``exact``) ``H (nx + nu, nx + nu)`` the Hessian of ``lam' x_next`` in
    ``[x; u]``. Measured: the Jacobian costs about one evaluation of the step (CasADi's AD of the same
    step 2.5-7x more, and its second derivatives take minutes of gcc for the quadrotor).
    """
    x, u = ca.MX.sym("x", system.nx), ca.MX.sym("u", system.nu)
    if model.weights is None:
        return _first_principles_derivatives(system, model, dt, exact, x, u)
    slope = _Slope(system, model)
    stages, xn, Jn = _rk4_stages(slope, x, u, dt)
    if not exact:
        return ca.Function("FJ", [x, u], [xn, Jn])
    lam = ca.MX.sym("lam", system.nx)
    return ca.Function("FJH", [x, u, lam], [xn, Jn, _step_hessian(slope, stages, lam, dt)])


def _first_principles_derivatives(system, model, dt, exact, x, u):
    """No residual: CasADi's AD of the first-principles step is cheap."""
    xn = rk4(lambda a, b: system.f(a, b, model.params), x, u, dt)
    z = ca.vertcat(x, u)
    if not exact:
        return ca.Function("FJ", [x, u], [xn, ca.jacobian(xn, z)])
    lam = ca.MX.sym("lam", system.nx)
    return ca.Function("FJH", [x, u, lam], [xn, ca.jacobian(xn, z), ca.hessian(ca.dot(lam, xn), z)[0]])


class _Slope:
    """The model's slope ``f(z) = f_nom(z) + mlp(z)``, ``z = [x; u]``, with its Jacobian (``(nx, nz)``)
    and the Hessian of ``m' f`` (``(nz, nz)``): the first-principles part by CasADi's AD, the MLP by
    its kernels."""

    def __init__(self, system, model):
        nx, nz = system.nx, system.nx + system.nu
        zs, ms = ca.MX.sym("z", nz), ca.MX.sym("m", nx)
        f_nom = system.f(zs[:nx], zs[nx:], model.params)
        self.J_nom = ca.Function("J_nom", [zs], [ca.jacobian(f_nom, zs)])
        self.H_nom = ca.Function("H_nom", [zs, ms], [ca.hessian(ca.dot(ms, f_nom), zs)[0]])
        _, self.mlp_fwd, self.mlp_hess = mlp_kernels(model.weights)
        self.system, self.model = system, model

    def __call__(self, y, v):
        """``(z, h, f, J)``: the input, the hidden layer (what the Hessian needs), the slope and its Jacobian."""
        z = ca.vertcat(y, v)
        fm, Jm, h = self.mlp_fwd(z)
        return z, h, self.system.f(y, v, self.model.params) + fm, self.J_nom(z) + Jm

    def hessian(self, z, h, m):
        """The Hessian of ``m' f`` at ``z``."""
        return self.H_nom(z, m) + self.mlp_hess(h, m)


def _rk4_stages(slope, x, u, dt):
    """The four RK4 stages ``(z, h, f, J, M, D)`` (stage input, hidden layer, slope, its Jacobian,
    ``M = d z_i / d[x; u]`` and ``D = J M``), the next state and its Jacobian ``(nx, nz)``."""
    nx, nz = x.shape[0], x.shape[0] + u.shape[0]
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
    return stages, xn, Jn


def _step_hessian(slope, stages, lam, dt):
    """The Hessian of ``lam' x_next`` from the stages of :func:`_rk4_stages`: the adjoints ``mu_i`` of
    the four slopes, then ``sum_i M_i' Hess(mu_i' f)(z_i) M_i``, symmetrised."""
    nx = lam.shape[0]
    Jy = [st[3][:, :nx] for st in stages]
    mu = [None] * 4
    mu[3] = dt / 6 * lam
    mu[2] = dt / 3 * lam + dt * ca.mtimes(Jy[3].T, mu[3])
    mu[1] = dt / 3 * lam + dt / 2 * ca.mtimes(Jy[2].T, mu[2])
    mu[0] = dt / 6 * lam + dt / 2 * ca.mtimes(Jy[1].T, mu[1])
    Hs = 0
    for i in range(4):
        z, h, f, J, M, _ = stages[i]
        Hs = Hs + ca.mtimes([M.T, slope.hessian(z, h, mu[i]), M])
    return 0.5 * (Hs + Hs.T)


def step_function(system, model, dt):
    """One RK4 step of ``model`` as a CasADi Function ``F(x, u) -> x_next``, the MLP as the C kernel
    of :func:`kmpc.nmpc.codegen.mlp_kernels` (what the compiled NMPC simulates with;
    ``model.step_function`` is the same step with CasADi's expression of the MLP)."""
    x, u = ca.MX.sym("x", system.nx), ca.MX.sym("u", system.nu)
    if model.weights is None:
        f = lambda a, b: system.f(a, b, model.params)
    else:
        val = mlp_kernels(model.weights)[0]
        f = lambda a, b: system.f(a, b, model.params) + val(ca.vertcat(a, b))
    return ca.Function("F", [x, u], [rk4(f, x, u, dt)])
