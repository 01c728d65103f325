"""Where ``python -m kmpc bench`` times and compares the pendulum's plant: random plant calls, and the samples
per call."""
from __future__ import annotations

import numpy as np

PLANT_SAMPLES = 1  # samples per plant call: one sample, one MPC step


def random_calls(system, rng, n):
    """``n`` plant calls ``(x (2,), u (1,))``: the pendulum over a full turn and fast rates, any torque."""
    for _ in range(n):
        yield rng.uniform(-np.pi, np.pi, 2) * [1, 4], rng.uniform(system.u_min, system.u_max)
