"""The exercises' small problems, one definition for the exercise notebooks and their checks."""
from __future__ import annotations

from dataclasses import replace

import numpy as np


def transitions(system, n, seed, state_scale=(1.0, 3.0)):
    """``n`` transitions ``(x, u, x_next)`` of the true plant from states and inputs drawn uniformly
    (pendulum: |theta| <= 1 rad, |theta_dot| <= 3 rad/s, the full torque range), one sample ``dt`` each."""
    from ..simulation import plant_step

    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, system.nx)) * np.asarray(state_scale)
    u = rng.uniform(system.u_min, system.u_max, (n, system.nu))
    x_next = np.array([plant_step(system, xi, ui) for xi, ui in zip(x, u)])
    return x, u, x_next


def small_ensemble(system, widths=(8, 16, 32), epochs=100, n=600, seed=0, holdout_fraction=0.25):
    """A small KNODE ensemble trained in seconds on :func:`transitions`.

    Returns ``dict(ensemble, train=(x, u, x_next), holdout=(x, u, x_next), losses)`` (losses per epoch and model).
    """
    from ..knode import make_ensemble, train

    x, u, xn = transitions(system, n, seed)
    m = int(round((1 - holdout_fraction) * n))
    ens = make_ensemble(system, widths, seed, x[:m], u[:m])
    losses = train(system, ens, x[:m], u[:m], xn[:m], replace(system.config.training, epochs=epochs), seed)
    return dict(ensemble=ens, train=(x[:m], u[:m], xn[:m]), holdout=(x[m:], u[m:], xn[m:]), losses=losses)


def closed_loop_tasks(system, n=2, duration=5.0, seed=7):
    """``n`` closed-loop test cases ``(x0, x_ref)`` with the closed-loop study's command schedule."""
    return [system.sample_task(np.random.default_rng([seed, i]), duration, closed_loop=True) for i in range(n)]
