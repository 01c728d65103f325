"""True plant (scipy RK45 under zero-order hold) and the MPC closed loop."""
from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from .mpc import Nmpc
from .stability import linearise, model_equilibrium, terminal_ingredients


def plant_step(system, x, u, dt=None):
    """True plant over one sample: explicit RK45 (scipy ``solve_ivp``), ``u`` held (ZOH)."""
    dt = system.dt if dt is None else dt
    sol = solve_ivp(lambda _, s: system.f(s, u, "true"), (0.0, dt), x, method="RK45", rtol=1e-10, atol=1e-12)
    if not sol.success:
        raise RuntimeError(f"plant integration failed at x={x}, u={u}: {sol.message}")
    return system.project(sol.y[:, -1])


class TrackingController:
    """NMPC about a reference: per reference point it finds the prediction model's nearest
    equilibrium ``(x_eq, u_eq)`` and the terminal cost ``P`` of Proposition 1 there (cached, so a
    step reference costs one each); the MPC then regulates ``x - x_eq`` and ``u - u_eq``.
    """

    def __init__(self, system, model, N, Q, R, rho, gamma, terminal_penalty, **nmpc_kwargs):
        self.system, self.model, self.N, self.Q, self.R, self.rho = system, model, N, Q, R, rho
        self.nmpc = Nmpc(system, model, N, Q, R, gamma, terminal_penalty, **nmpc_kwargs)
        self._cache = {}

    def ingredients(self, x_ref):
        key = tuple(np.round(self.system.linearisation_state(x_ref), 12))
        if key not in self._cache:
            x_eq, u_eq = model_equilibrium(self.system, self.model, np.array(key))
            A, B = linearise(self.system, self.model, x_eq, u_eq)
            self._cache[key] = (x_eq, u_eq, terminal_ingredients(A, B, self.Q, self.R, self.rho))
        return self._cache[key]

    def __call__(self, x, x_ref_window):
        """Input for state ``x``; ``x_ref_window (N+1, nx)`` is the reference over the horizon."""
        eqs = [self.ingredients(r) for r in x_ref_window]
        X_eq = np.array([e[0] for e in eqs])
        U_eq = np.array([e[1] for e in eqs[:-1]])
        return self.nmpc.solve(x, X_eq, U_eq, eqs[-1][2].P)


def reference_window(x_ref, k, N):
    """Reference states ``k .. k+N``, the last one repeated beyond the end."""
    idx = np.minimum(np.arange(k, k + N + 1), len(x_ref) - 1)
    return x_ref[idx]


def closed_loop(system, controller, x0, x_ref, steps=None):
    """Run ``steps`` samples (default: the reference's length - 1). Returns a dict of arrays and solver counts."""
    steps = len(x_ref) - 1 if steps is None else steps
    X = np.zeros((steps + 1, system.nx))
    U = np.zeros((steps, system.nu))
    X[0] = x0
    slack, fail, times = np.zeros(steps), np.zeros(steps, bool), np.zeros(steps)
    controller.nmpc.reset()
    for k in range(steps):
        u, info = controller(X[k], reference_window(x_ref, k, controller.N))
        U[k], slack[k], fail[k], times[k] = u, info.slack, info.fallback, info.solve_time
        X[k + 1] = plant_step(system, X[k], u)
    return dict(x=X, u=U, x_ref=x_ref[: steps + 1], slack=slack, fallback=fail, solve_time=times)
