"""The pendulum's task (Sec. 5.1): step angle commands from a random initial state; the error the paper plots
(F3) is the signed angle error."""
from __future__ import annotations

import numpy as np


def sample_task(system, rng, duration, closed_loop=False):
    """Random initial state; step angle commands, a new level from U[-ref_max, ref_max] every
    ``step_period`` s (``cl_step_period`` for the closed-loop study)."""
    c = system.config.task
    step_period = c["cl_step_period"] if closed_loop else c["step_period"]
    x0 = rng.uniform(-1, 1, 2) * np.asarray(c["init_max"])
    k_total = int(round(duration / system.dt))
    per = int(round(step_period / system.dt))
    n_steps = -(-(k_total + 1) // per)
    levels = rng.uniform(-c["ref_max"], c["ref_max"], n_steps)
    theta_ref = np.repeat(levels, per)[: k_total + 1]
    return x0, np.stack([theta_ref, np.zeros_like(theta_ref)], axis=1)


def tracking_error(x, x_ref):
    """The angle error ``theta - theta_ref`` [rad] per sample (signed)."""
    return x[..., 0] - x_ref[..., 0]
