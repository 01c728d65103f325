"""Dynamics models: one definition serves numpy (simulation), torch (training) and CasADi (MPC).

A system writes its continuous-time dynamics once, as a function of the lists of state and
input components and a math module ``xp`` (``numpy``, ``torch`` or ``casadi``: all three provide
``sin``, ``cos`` and ``sqrt``). :meth:`System.f` unpacks the argument, picks ``xp`` from its type
and stacks the result, so ``f(x, u)`` works on a numpy array ``(..., nx)``, a torch tensor
``(..., nx)`` or a CasADi column ``(nx, 1)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import torch

from . import params as P


def _backend(x):
    if isinstance(x, torch.Tensor):
        return torch
    if isinstance(x, (ca.SX, ca.MX, ca.DM)):
        return ca
    return np


def rk4(f, x, u, h):
    """One explicit RK4 step of ``xdot = f(x, u)`` with ``u`` held over the step (ZOH)."""
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass
class System:
    """Shared interface of the case studies (pendulum, quadrotor).

    Subclasses define ``components(xs, us, p, xp) -> list`` (the continuous dynamics),
    the bounds, the reference generator and the initial-state sampler.
    """

    name: str = ""
    nx: int = 0
    nu: int = 0
    dt: float = 0.01
    state_names: tuple = ()
    input_names: tuple = ()
    u_min: np.ndarray = field(default_factory=lambda: np.zeros(0))
    u_max: np.ndarray = field(default_factory=lambda: np.zeros(0))
    nominal: dict = field(default_factory=dict)   # parameters of the nominal model f_c_hat
    true: dict = field(default_factory=dict)      # parameters of the true plant f_c

    # ----- the one definition, evaluated on any backend -----
    def components(self, xs, us, p, xp):  # pragma: no cover - abstract
        raise NotImplementedError

    def f(self, x, u, which="nominal"):
        """Continuous dynamics ``xdot``; ``which`` is ``'nominal'``, ``'true'`` or a parameter dict."""
        p = self._params(which)
        xp = _backend(x)
        if xp is ca:
            x = ca.vec(x) if not isinstance(x, ca.DM) else x
            xs = [x[i] for i in range(self.nx)]
            us = [u[i] for i in range(self.nu)]
            return ca.vertcat(*self.components(xs, us, p, ca))
        self.check_shapes(x, u)
        xs = [x[..., i] for i in range(self.nx)]
        us = [u[..., i] for i in range(self.nu)]
        out = self.components(xs, us, p, xp)
        if xp is torch:
            out = torch.broadcast_tensors(*[torch.as_tensor(o, dtype=x.dtype) for o in out])
            return torch.stack(out, dim=-1)
        return np.stack(np.broadcast_arrays(*out), axis=-1)

    def _params(self, which):
        if isinstance(which, dict):
            return which
        if which == "nominal":
            return self.nominal
        if which == "true":
            return self.true
        raise ValueError(f"unknown model {which!r}: use 'nominal', 'true' or a parameter dict")

    def check_shapes(self, x, u):
        if x.shape[-1] != self.nx or u.shape[-1] != self.nu:
            raise ValueError(
                f"{self.name}: expected x with last dimension {self.nx} and u with last dimension "
                f"{self.nu}, got shapes {tuple(x.shape)} and {tuple(u.shape)}")

    def linearisation_state(self, x_ref):
        """The equilibrium about which terminal ingredients are computed for reference ``x_ref``."""
        return x_ref

    def project(self, x):
        """Map a simulated state back onto the state manifold (identity unless overridden)."""
        return x

    # ----- task-specific pieces, overridden -----
    def sample_initial_state(self, rng):  # pragma: no cover - abstract
        raise NotImplementedError

    def sample_reference(self, rng, duration, x0):  # pragma: no cover - abstract
        """Return ``(t, x_ref)``: times ``(K+1,)`` and reference states ``(K+1, nx)`` at ``dt``."""
        raise NotImplementedError

    def tracking_error(self, x, x_ref):
        """The error the paper plots (pendulum: angle; quadrotor: position)."""
        raise NotImplementedError


class Pendulum(System):
    """Inverted pendulum, Sec. 5.1: ``theta_ddot = 3 g sin(theta)/(2 l) + 3 tau/(m l^2)``, theta = 0 upright."""

    def __init__(self, torque_max=P.PENDULUM["torque_max"]):
        c = P.PENDULUM
        super().__init__(
            name="pendulum", nx=2, nu=1, dt=c["dt"],
            state_names=("theta [rad]", "theta_dot [rad/s]"), input_names=("tau [N m]",),
            u_min=np.array([-torque_max]), u_max=np.array([torque_max]),
            nominal=dict(g=c["g"], l=c["l"], m=c["m_nominal"]),
            true=dict(g=c["g"], l=c["l"], m=c["m_true"]),
        )

    def components(self, xs, us, p, xp):
        theta, omega = xs
        (tau,) = us
        g, l, m = p["g"], p["l"], p["m"]
        return [omega, 3 * g * xp.sin(theta) / (2 * l) + 3 * tau / (m * l ** 2)]

    def sample_initial_state(self, rng):
        return rng.uniform(-1, 1, 2) * P.PENDULUM["init_max"]

    def sample_reference(self, rng, duration, x0=None):
        """Step angle commands: a new level from U[-ref_max, ref_max] every ``step_period`` s."""
        c = P.PENDULUM
        k_total = int(round(duration / self.dt))
        per = int(round(c["step_period"] / self.dt))
        n_steps = -(-(k_total + 1) // per)
        levels = rng.uniform(-c["ref_max"], c["ref_max"], n_steps)
        theta_ref = np.repeat(levels, per)[: k_total + 1]
        x_ref = np.stack([theta_ref, np.zeros_like(theta_ref)], axis=1)
        return np.arange(k_total + 1) * self.dt, x_ref

    def tracking_error(self, x, x_ref):
        return x[..., 0] - x_ref[..., 0]


SYSTEMS = {"pendulum": Pendulum}


def make_system(name: str) -> System:
    """The case study called ``name`` (``'pendulum'`` or ``'quadrotor'``)."""
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}: choose one of {sorted(SYSTEMS)}")
    return SYSTEMS[name]()
