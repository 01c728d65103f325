"""The quadrotor's task (Sec. 5.2): circles in the plane z = 0, position and velocity commands over time; the
error the paper plots (F4) is the position error's norm."""
from __future__ import annotations

import numpy as np


def sample_task(system, rng, duration, closed_loop=False):
    """A circle in the plane z = 0 about the origin (random radius, speed, phase and direction),
    position and velocity commands over time; the initial state is hover near the circle's start,
    offset and moving at random."""
    c = system.config.task
    R, speed = rng.uniform(*c["radius"]), rng.uniform(*c["speed"])
    phase, w = rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0]) * speed / R
    ang = phase + w * np.arange(int(round(duration / system.dt)) + 1) * system.dt
    x_ref = np.zeros((len(ang), 13))
    x_ref[:, 0], x_ref[:, 1] = R * np.cos(ang), R * np.sin(ang)
    x_ref[:, 3], x_ref[:, 4] = -R * w * np.sin(ang), R * w * np.cos(ang)
    x_ref[:, 6] = 1.0
    x0 = system.hover_state(x_ref[0, :3] + rng.uniform(-1, 1, 3) * c["init_pos_max"])
    system.part(x0, "velocity")[:] = rng.uniform(-1, 1, 3) * c["init_vel_max"]
    return x0, x_ref


def tracking_error(x, x_ref):
    """Position error norm [m]."""
    return np.linalg.norm(x[..., :3] - x_ref[..., :3], axis=-1)
