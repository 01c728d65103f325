"""The cart-pole's task and its metric: balance the pole upright while the cart follows a moving reference.

The reference swings the cart to and fro about the track's centre, ``p_ref(t) = s A cos(w t)`` with a random
amplitude ``A``, period ``2 pi / w`` and direction ``s = +-1``, and asks for the pole upright (``theta_ref = 0``,
``theta_dot_ref = 0``); the cart's velocity reference is ``p_ref'``. The cart must keep moving, so the friction the
nominal model lacks acts the whole time. The reference starts at rest, at one end of the swing; the run starts at
rest near it, the pole tilted a little. The metric: the mean squared cart-position error of a run
(:func:`kmpc.metrics.part_mse` with the part ``"position"``).
"""
from __future__ import annotations

import numpy as np

from ...metrics import part_mse


def sample_task(system, rng, duration, closed_loop=False):
    """``(x0 (4,), x_ref (K+1, 4))`` for ``duration`` s at the system's ``dt`` (the closed-loop study draws
    from the same distribution: ``closed_loop`` changes nothing)."""
    c = system.config.task
    amplitude, period = rng.uniform(*c["amplitude"]), rng.uniform(*c["period"])
    direction = rng.choice([-1.0, 1.0])
    w = 2 * np.pi / period
    t = system.dt * np.arange(int(round(duration / system.dt)) + 1)
    x_ref = np.zeros((len(t), 4))
    x_ref[:, 0] = direction * amplitude * np.cos(w * t)
    x_ref[:, 2] = -direction * amplitude * w * np.sin(w * t)
    x0 = system.upright(x_ref[0, 0] + rng.uniform(-1, 1) * c["init_pos_max"])
    x0[1] = rng.uniform(-1, 1) * c["init_angle_max"]
    return x0, x_ref


def tracking_error(x, x_ref):
    """The cart-position error ``p - p_ref`` [m] per sample (signed)."""
    return x[..., 0] - x_ref[..., 0]


def position_mse(system, run):
    """The run's mean squared cart-position error [m^2]."""
    return part_mse(system, run, "position")
