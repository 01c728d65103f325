"""Where ``python -m kmpc bench`` times and compares the quadrotor's plant and training: random plant calls, the
samples per call, and random states about hover."""
from __future__ import annotations

import numpy as np

PLANT_SAMPLES = 10  # samples per plant call: one MPC step (mpc_dt / dt)


def random_calls(system, rng, n):
    """``n`` plant calls ``(x (13,), u (4,))``: the quadrotor anywhere, moving and turning at any attitude, any
    thrust, moments of the whole or a tenth of their range."""
    for _ in range(n):
        x = system.hover_state(rng.uniform(-2, 2, 3))
        x[3:6], x[10:13] = rng.uniform(-2, 2, 3), rng.uniform(-3, 3, 3)
        q = rng.normal(size=4)
        x[6:10] = q / np.linalg.norm(q)
        yield x, rng.uniform(system.u_min, system.u_max) * np.r_[1.0, np.full(3, rng.choice([1.0, 0.1]))]


def near_rest(x):
    """Random states ``x (M, 13)`` about zero moved to about hover: the upright attitude (in place)."""
    x[:, 6] += 1
    return x
