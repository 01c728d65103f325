"""The cart-pole's dynamics, written once for numpy, torch and CasADi (:class:`kmpc.cases.system.System`).

State ``x = [p, theta, p_dot, theta_dot]``: the cart's position [m], the pole's angle from upright [rad]
(positive: the pole leans towards +p), and their rates. Input ``u = [F]``: the horizontal force on the cart [N].
The pole is a uniform rod of mass ``m`` and half-length ``l`` (its centre of mass at ``l``, inertia about it
``m l^2 / 3``) on a cart of mass ``M``. Lagrange's equations, with the generalised friction forces ``F_c`` (on
the cart) and ``tau_p`` (at the pivot)::

    (M + m) p'' + m l cos(theta) theta'' - m l sin(theta) theta'^2 = F + F_c
    m l cos(theta) p'' + (4/3) m l^2 theta''  - m g l sin(theta)    = tau_p

solved for ``p''`` and ``theta''`` by Cramer's rule (a 2x2 mass matrix, so the three back ends share plain
arithmetic). The friction, ``F_c = -b_c p' - mu_c tanh(p' / v_c)`` (viscous and a smoothed Coulomb part) and
``tau_p = -b_p theta'``, is the true plant's only difference from the nominal model, whose friction
coefficients are zero: the residual a KNODE has to learn.
"""
from __future__ import annotations

import numpy as np

from ..system import System
from . import task
from .params import CARTPOLE


class CartPole(System):
    """Cart-pole on a track with friction the nominal model lacks; the task: balance upright and follow the
    cart-position reference of :mod:`kmpc.cases.cartpole.task`."""

    def __init__(self, config=None):
        config = CARTPOLE if config is None else config
        c, t = config.plant, config.task
        body = dict(M=c["M"], m=c["m"], l=c["l"], g=c["g"])
        super().__init__(
            name="cartpole", nx=4, nu=1, dt=t["dt"], mpc_dt=t["mpc_dt"], config=config,
            reference_is_equilibrium=False,  # a moving cart-position reference
            state_names=("p [m]", "theta [rad]", "p_dot [m/s]", "theta_dot [rad/s]"), input_names=("F [N]",),
            parts=dict(position=slice(0, 1), angle=slice(1, 2), velocity=slice(2, 3), rate=slice(3, 4)),
            u_min=np.array([-c["force_max"]]), u_max=np.array([c["force_max"]]),
            nominal=dict(body, b_c=0.0, mu_c=0.0, v_c=c["v_c"], b_p=0.0),
            true=dict(body, b_c=c["b_c"], mu_c=c["mu_c"], v_c=c["v_c"], b_p=c["b_p"]),
        )

    @staticmethod
    def friction(xs, p, xp):
        """The generalised friction forces ``[F_c, tau_p]`` at states ``xs`` for parameters ``p`` (zeros for the
        nominal model, whose coefficients are zero: then no work is done, as the quadrotor skips its drag)."""
        _, _, v, w = xs
        cart = 0.0
        if p["b_c"]:
            cart = cart - p["b_c"] * v
        if p["mu_c"]:
            cart = cart - p["mu_c"] * xp.tanh(v / p["v_c"])
        pivot = -p["b_p"] * w if p["b_p"] else 0.0
        return [cart, pivot]

    def components(self, xs, us, p, xp):
        _, theta, v, w = xs
        (force,) = us
        M, m, l, g = p["M"], p["m"], p["l"], p["g"]
        s, c = xp.sin(theta), xp.cos(theta)
        cart_friction, pivot_friction = self.friction(xs, p, xp)
        a11, a12, a22 = M + m, m * l * c, 4.0 / 3.0 * m * l * l      # the mass matrix [[a11, a12], [a12, a22]]
        r1 = force + cart_friction + m * l * s * w * w
        r2 = m * g * l * s + pivot_friction
        det = a11 * a22 - a12 * a12
        return [v, w, (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det]

    def linearisation_state(self, x_ref):
        """Terminal ingredients at the upright rest state at the origin for every reference point (the dynamics
        do not depend on the cart's position, so one set serves the whole track)."""
        return self.upright()

    def upright(self, position=0.0):
        """The upright rest state at cart position ``position``."""
        return np.array([position, 0.0, 0.0, 0.0])

    def sample_task(self, rng, duration, closed_loop=False):
        return task.sample_task(self, rng, duration, closed_loop)

    def tracking_error(self, x, x_ref):
        return task.tracking_error(x, x_ref)
