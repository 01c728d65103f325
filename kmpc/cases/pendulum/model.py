"""The inverted pendulum's dynamics (Sec. 5.1), written once for numpy, torch and CasADi
(:class:`kmpc.cases.system.System`)."""
from __future__ import annotations

import numpy as np

from ..system import System
from . import task
from .params import PENDULUM


class Pendulum(System):
    """Inverted pendulum, Sec. 5.1: ``theta_ddot = 3 g sin(theta)/(2 l) + 3 tau/(m l^2)``, theta = 0 upright."""

    def __init__(self, config=None):
        config = PENDULUM if config is None else config
        c, torque_max = config.plant, config.plant["torque_max"]
        super().__init__(
            name="pendulum", nx=2, nu=1, dt=config.task["dt"], config=config,
            state_names=("theta [rad]", "theta_dot [rad/s]"), input_names=("tau [N m]",),
            parts=dict(angle=slice(0, 1), rate=slice(1, 2)),
            u_min=np.array([-torque_max]), u_max=np.array([torque_max]),
            nominal=dict(g=c["g"], l=c["l"], m=c["m_nominal"]),
            true=dict(g=c["g"], l=c["l"], m=c["m_true"]),
        )

    def components(self, xs, us, p, xp):
        theta, omega = xs
        (tau,) = us
        g, l, m = p["g"], p["l"], p["m"]
        return [omega, 3 * g * xp.sin(theta) / (2 * l) + 3 * tau / (m * l ** 2)]

    def sample_task(self, rng, duration, closed_loop=False):
        return task.sample_task(self, rng, duration, closed_loop)

    def tracking_error(self, x, x_ref):
        return task.tracking_error(x, x_ref)
