"""Where to time and compare the cart-pole's plant and controller (as ``python -m kmpc bench`` does for the
paper's two systems): random plant calls over the states the task reaches and beyond, and the samples per call."""
from __future__ import annotations

import numpy as np

PLANT_SAMPLES = 1  # samples per plant call: the MPC acts at every sample


def random_calls(system, rng, n):
    """``n`` plant calls ``(x (4,), u (1,))``: the cart anywhere on +-1 m of track at up to 3 m/s, the pole up to
    a quarter turn from upright and turning at up to 5 rad/s, any force within the bound."""
    for _ in range(n):
        x = rng.uniform(-1, 1, 4) * [1.0, np.pi / 2, 3.0, 5.0]
        yield x, rng.uniform(system.u_min, system.u_max)
