"""The MPC closed loop on the true plant (:mod:`kmpc.plant`: RK45 under zero-order hold, compiled), and the
study's controller and task."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .nmpc import make_nmpc
from .plant import plant_hold, plant_step  # noqa: F401  (plant_step: kmpc.simulation.plant_step in notebooks)
from .stability import linearise, model_equilibrium, terminal_ingredients

MAX_WINDOWS = 1024  # reference windows whose targets a controller keeps (a step schedule has a few per command)


class TrackingController:
    """NMPC about a reference.

    Step commands (``system.reference_is_equilibrium``): per reference point the prediction model's
    nearest equilibrium ``(x_eq, u_eq)`` and the terminal cost ``P`` of Proposition 1 there (cached,
    so a step reference costs one each); the MPC regulates ``x - x_eq`` and ``u - u_eq``. The targets of
    a whole reference window are kept too (a step schedule repeats its windows: between two commands
    every window is the same), read-only, so that a solver cannot change what the next step reads.
    Moving references (quadrotor): one set of ingredients at ``system.linearisation_state`` (hover),
    the model linearised there with its learned equilibrium's input; the MPC tracks the reference
    states with ``u_ref = u_eq``.
    """

    def __init__(self, system, model, config=None, method="fast", **nmpc_kwargs):
        """``config``: the :class:`kmpc.params.MpcConfig` (default ``system.config.mpc``)."""
        self.system, self.model = system, model
        self.config = system.config.mpc if config is None else config
        self.nmpc = make_nmpc(system, model, self.config, method, **nmpc_kwargs)
        self._cache, self._targets = {}, {}

    @property
    def N(self):
        """The horizon [MPC steps], the NMPC's."""
        return self.nmpc.N

    def ingredients(self, x_ref):
        key = tuple(np.round(self.system.linearisation_state(x_ref), 12))
        if key not in self._cache:
            x_eq, u_eq = model_equilibrium(self.system, self.model, np.array(key))
            # moving references (quadrotor): the learned equilibrium may sit at another yaw (or
            # drift in position); the terminal cost is wanted at the reference's attitude, so the
            # model is linearised there, with the learned equilibrium's (hover) input
            x_lin = x_eq if self.system.reference_is_equilibrium else np.array(key)
            A, B = linearise(self.system, self.model, x_lin, u_eq)
            c = self.config
            self._cache[key] = (x_eq, u_eq, terminal_ingredients(A, B, c.Q, c.R, c.rho, self.system.chart))
        return self._cache[key]

    def __call__(self, x, x_ref_window):
        """Input for state ``x``; ``x_ref_window (N+1, nx)`` is the reference over the horizon.

        Step commands (``system.reference_is_equilibrium``): each reference point is replaced by the
        model's nearest equilibrium. Moving references (quadrotor): the reference states are used as
        they are, with the model's hover input as ``u_ref`` and the terminal cost at hover.
        """
        if self.system.reference_is_equilibrium:
            key = np.ascontiguousarray(x_ref_window, float).tobytes()
            if key not in self._targets:
                eqs = [self.ingredients(r) for r in x_ref_window]
                targets = (np.array([e[0] for e in eqs]), np.array([e[1] for e in eqs[:-1]]), np.array(eqs[-1][2].P))
                for a in targets:
                    a.flags.writeable = False
                if len(self._targets) >= MAX_WINDOWS:
                    self._targets.clear()
                self._targets[key] = targets
            X_t, U_t, P = self._targets[key]
        else:
            _, u_eq, ing = self.ingredients(x_ref_window[-1])
            X_t, U_t, P = x_ref_window, np.tile(u_eq, (self.N, 1)), ing.P
        return self.nmpc.solve(x, X_t, U_t, P)


def reference_window(x_ref, k, N, every=1):
    """Reference states at samples ``k, k+every, ..., k+N*every``, the last one repeated beyond the end."""
    idx = np.minimum(k + every * np.arange(N + 1), len(x_ref) - 1)
    return x_ref[idx]


def closed_loop(system, controller, x0, x_ref, steps=None, dither=None):
    """Run ``steps`` plant samples (default: the reference's length - 1); the MPC acts every
    ``system.control_every`` samples and its input is held in between. ``dither``: ``(amplitude, generator)``, a
    random offset added to each MPC input before it is held, uniform in ``amplitude`` times half the input range and
    clipped to the bounds (training data that excites the inputs, a variant); the inputs returned are those applied.

    Returns states ``x (steps+1, nx)``, inputs ``u (steps, nu)``, the reference, and per MPC step the
    terminal slack, whether the fallback was used, whether IPOPT's second opinion solved it, and the solve time.
    """
    steps = len(x_ref) - 1 if steps is None else steps
    every = system.control_every
    X = np.zeros((steps + 1, system.nx))
    U = np.zeros((steps, system.nu))
    X[0] = x0
    n_mpc = -(-steps // every)
    slack, fail, second, times = np.zeros(n_mpc), np.zeros(n_mpc, bool), np.zeros(n_mpc, bool), np.zeros(n_mpc)
    controller.nmpc.reset()
    for k in range(0, steps, every):
        u, info = controller(X[k], reference_window(x_ref, k, controller.N, every))
        if dither is not None:
            amplitude, gen = dither
            half = (system.u_max - system.u_min) / 2
            u = np.clip(u + amplitude * half * gen.uniform(-1.0, 1.0, system.nu), system.u_min, system.u_max)
        i = k // every
        slack[i], fail[i], second[i], times[i] = info.slack, info.fallback, info.second_opinion, info.solve_time
        n = min(every, steps - k)
        U[k:k + n] = u
        X[k + 1:k + 1 + n] = plant_hold(system, X[k], u, n)
    return dict(x=X, u=U, x_ref=x_ref[: steps + 1], slack=slack, fallback=fail, second_opinion=second,
                solve_time=times)


def controller(system, model, method="fast", **overrides):
    """The system's NMPC (paper parameters, ``system.config.mpc``) around ``model``; ``overrides``
    replace settings of the MPC config (e.g. ``solver``, ``hessian``, ``tol``)."""
    return TrackingController(system, model, replace(system.config.mpc, **overrides), method=method)


def run_task(system, model, r, duration, study=False, dither=None):
    """One closed-loop run under ``model``'s MPC from a random initial state and reference drawn from the
    generator ``r``, ``duration`` s long (``study=True``: the closed-loop study's command schedule; ``dither``: see
    :func:`closed_loop`)."""
    ctl = controller(system, model)
    if system.reference_is_equilibrium:
        x0, x_ref = system.sample_task(r, duration, study)
        return closed_loop(system, ctl, x0, x_ref, dither=dither)
    # a moving reference is drawn one horizon longer than the run, so that the MPC's last windows
    # see the reference go on instead of a frozen position with a non-zero velocity command
    x0, x_ref = system.sample_task(r, duration + ctl.N * system.mpc_dt, study)
    return closed_loop(system, ctl, x0, x_ref, steps=int(round(duration / system.dt)), dither=dither)
