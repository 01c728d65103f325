"""Theorem 1's conditions (Sec. 3) for several models and references at once (notebooks 03 and 06).

Each case is the recipe the notebooks teach, for one prediction model and one reference: the model's
equilibrium nearest the reference (:func:`kmpc.stability.model_equilibrium`), its linearisation, the terminal
ingredients of Proposition 1, conditions (a)-(e) on samples of X_f, and the largest gamma for which (d, e) and
(c, d, e) hold. The cases are independent tasks of :func:`kmpc.study.cluster.run_tasks` (two local processes of
one BLAS thread each, or the Dask cluster of ``$KMPC_SCHEDULER``). Each is deterministic in its arguments (the
samples are drawn from a fixed seed), so the results are bitwise those of one process, case after case.
"""
from __future__ import annotations

import numpy as np

from ..stability import check_conditions, largest_gamma, linearise, model_equilibrium, terminal_ingredients
from ..systems import make_system
from .cluster import run_tasks


def terminal_cases(system, cases, n_check, n_gamma, iters=30, processes=2):
    """Theorem 1's check for each ``(model, x_ref)`` of ``cases`` on ``system``.

    ``n_check``: samples of X_f for (a)-(e) at the configured gamma; ``n_gamma`` and ``iters``: samples and
    bisection steps of each largest gamma. Returns, per case and in the order of ``cases``,
    ``(x_eq, u_eq, ing, checks, largest_gamma_de, largest_gamma_cde)``; ``processes=1`` computes them here.
    """
    cases = [(model, np.asarray(x_ref, float)) for model, x_ref in cases]
    for _, x_ref in cases:
        if x_ref.shape != (system.nx,):
            raise ValueError(f"a reference of {system.name} has {system.nx} states, got shape {x_ref.shape}")
    for name, n in (("n_check", n_check), ("n_gamma", n_gamma), ("iters", iters), ("processes", processes)):
        if int(n) != n or n < 1:
            raise ValueError(f"{name} must be a positive whole number, got {n!r}")
    tasks = [(system.name, system.config, model, x_ref, int(n_check), int(n_gamma), int(iters))
             for model, x_ref in cases]
    if processes == 1:
        return [_case(t) for t in tasks]
    return run_tasks(_case, tasks, processes, f"{system.name} Theorem 1, {len(tasks)} cases")


def _case(task):
    system_name, config, model, x_ref, n_check, n_gamma, iters = task
    system = make_system(system_name, config)
    c = system.config.mpc
    x_eq, u_eq = model_equilibrium(system, model, x_ref)
    ing = terminal_ingredients(*linearise(system, model, x_eq, u_eq), c.Q, c.R, c.rho, system.chart)
    checks = check_conditions(system, model, x_eq, u_eq, ing, c.gamma, n=n_check)
    g_de = largest_gamma(system, model, x_eq, u_eq, ing, ("d", "e"), n=n_gamma, iters=iters)
    g_cde = largest_gamma(system, model, x_eq, u_eq, ing, ("c", "d", "e"), n=n_gamma, iters=iters)
    return x_eq, u_eq, ing, checks, g_de, g_cde
