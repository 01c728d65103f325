"""Metrics of the studies, written once: prediction errors (F1, F2) and the closed-loop metrics (F3
`cl_plots`, F4 `cl_quad`).

Notebooks 04 and 06 compute the closed-loop metrics from the runs of
:func:`kmpc.study.stages.closed_loop_runs` and record them in ``results.json``; :mod:`kmpc.study.report`
reads them from there. A *run* is the dict of
:func:`kmpc.simulation.closed_loop`: ``x (K+1, nx)``, ``x_ref (K+1, nx)``, ``u (K, nu)``, ...
``runs`` is ``{controller name: [run, ...]}`` with the same number of runs per controller, run i
of every controller started from the same state with the same reference.

Pendulum (F3): the *steady-state error* of a run is the mean ``|theta - theta_ref|`` [rad] over a
window at the end of every command segment. Quadrotor (F4): the *tracking MSE* of a run is the
mean over samples of ``|r - r_ref|^2`` [m^2] (position) or ``|v - v_ref|^2`` [m^2/s^2] (velocity),
and a scheme is compared with KNODE-MPC by the reduction of its median MSE below the median of
the single models' MSEs pooled (:func:`kmpc.stats.median_reduction_pct`; the statistics over runs
and seeds are :mod:`kmpc.stats`'s).
"""
from __future__ import annotations

import numpy as np

from .stats import median_reduction_pct

POOLED = "KNODE-MPC (pooled)"   # the single models' runs taken together (the paper's "KNODE-MPC")
EQUAL, DIFFERENT = "EnKNODE Equal", "EnKNODE Different"


def single_names(names):
    """The single KNODE models among controller ``names`` (named ``'KNODE ...'``), in order."""
    return [n for n in names if n.startswith("KNODE")]


def pool(values, names):
    """The per-run values of the controllers ``names`` concatenated:
    ``{name: (n,)}`` -> ``(n * len(names),)``."""
    return np.concatenate([np.asarray(values[n], float) for n in names])


def tracking_errors(system, runs):
    """``{name: (n_runs, K+1)}``: the error the paper plots, ``system.tracking_error`` per sample
    (pendulum: signed angle error [rad]; quadrotor: position error norm [m])."""
    return {n: np.array([system.tracking_error(r["x"], r["x_ref"]) for r in rs])
            for n, rs in runs.items()}


def steady_state_error(err, dt, step_period, window=1.0, skip=0):
    """Steady-state error of each run [same unit as ``err``], ``(n_runs,)``.

    ``err (n_runs, K+1)`` is the tracking error sampled every ``dt`` s; a new command starts every
    ``step_period`` s. Per command segment the window is its last ``window`` s without its final
    ``skip`` samples (the MPC's horizon: there the next command is already in sight and the
    controller starts to move towards it). The result is the mean ``|err|`` over all windows of a
    run; a run shorter than one segment uses its last ``window`` s.
    """
    err = np.atleast_2d(np.asarray(err, float))
    per, last = int(round(step_period / dt)), int(round(window / dt))
    if not 0 <= skip < last <= per:
        raise ValueError("need 0 <= skip < window <= step_period in samples, "
                         f"got {skip}, {last}, {per}")
    ends = range(per, err.shape[1] + 1, per)           # the sample where each next command starts
    segs = [err[:, s - last:s - skip] for s in ends] or [err[:, -last:]]
    return np.mean(np.abs(np.concatenate(segs, axis=1)), axis=1)


def spread(values):
    """``dict(median, min, max, iqr)`` of per-run values ``(n,)`` (iqr: 75th - 25th percentile)."""
    v = np.asarray(values, float)
    return dict(median=float(np.median(v)), min=float(v.min()), max=float(v.max()),
                iqr=float(np.subtract(*np.percentile(v, [75, 25]))))


def steady_state_table(ss, solver, names):
    """One row per controller of ``names``: :func:`spread` of its steady-state errors ``ss[name]``
    and its solver statistics ``solver[name]`` (from :func:`solver_summary`)."""
    return {n: spread(ss[n]) | dict(solver[n]) for n in names}


def steady_state_verdict(table, pooled=POOLED, equal=EQUAL, different=DIFFERENT,
                         nominal="nominal"):
    """F3's claims, from rows of :func:`steady_state_table`.

    ``ensembles_lower_median``: both ensembles' median steady-state error below the pooled single
    models'; ``ensembles_lower_spread``: both min-max bands narrower than theirs;
    ``learned_beats_nominal``: all three schemes' medians below nominal MPC's.
    """
    k, eq, di = table[pooled], table[equal], table[different]
    band = lambda row: row["max"] - row["min"]
    return dict(
        ensembles_lower_median=bool(eq["median"] < k["median"] and di["median"] < k["median"]),
        ensembles_lower_spread=bool(band(eq) < band(k) and band(di) < band(k)),
        learned_beats_nominal=bool(
            max(eq["median"], di["median"], k["median"]) < table[nominal]["median"]))


def part_mse(system, run, part):
    """Tracking MSE of one run in the named state part (``system.part``): mean over K+1 samples of
    ``|x_part - x_ref_part|^2``, summed over the part's components (position: [m^2])."""
    d = system.part(run["x"], part) - system.part(run["x_ref"], part)
    return float(np.mean(np.sum(d ** 2, axis=-1)))


def part_mse_runs(system, runs, part):
    """``{name: (n_runs,)}``: :func:`part_mse` of every run of every controller."""
    return {n: np.array([part_mse(system, r, part) for r in rs]) for n, rs in runs.items()}


def mse_reductions(position, velocity, singles, equal=EQUAL, different=DIFFERENT):
    """F4's four numbers: each ensemble's median position and velocity MSE below KNODE-MPC's (the
    single models ``singles`` pooled), in %; ``position``, ``velocity``: ``{name: (n_runs,)}``.
    Keys as in ``results.json``: ``{position,velocity}_reduction_{equal,different}_pct``."""
    out = {}
    for kind, M in (("position", position), ("velocity", velocity)):
        base = pool(M, singles)
        out[f"{kind}_reduction_equal_pct"] = median_reduction_pct(M[equal], base)
        out[f"{kind}_reduction_different_pct"] = median_reduction_pct(M[different], base)
    return out


def single_case(mse, case):
    """``{name: MSE of run number case}`` for every controller of ``mse = {name: (n_runs,)}``."""
    return {n: float(v[case]) for n, v in mse.items()}


def ensembles_below_singles(case_mse, equal=EQUAL, different=DIFFERENT):
    """F4's single-case claim: both ensembles' MSE below every single model's (from
    :func:`single_case`)."""
    singles = [v for n, v in case_mse.items() if n in single_names(case_mse)]
    return bool(max(case_mse[equal], case_mse[different]) < min(singles))


def disturbance_ratio(mse, nominal="nominal", true="true"):
    """What the unknown disturbance costs: median MSE of nominal MPC over true-model MPC's."""
    return float(np.median(mse[nominal]) / np.median(mse[true]))


def prediction_mse(system, model, traj, N):
    """One-step MSE and open-loop MSE over the MPC horizon (N MPC steps = ``N * control_every``
    samples; mean over start times and samples) on one trajectory, the model stepped at the data's dt.

    MSE is ``mean ||x_hat - x||^2`` over samples, summed over state components, as in the loss.
    """
    F = model.discrete_numpy(system, system.dt)
    X, U = traj["x"], traj["u"]
    one = np.mean(np.sum((F(X[:-1], U) - X[1:]) ** 2, axis=1))
    H = N * system.control_every
    starts = np.arange(0, len(U) - H + 1, system.control_every)
    Z = X[starts]
    err = 0.0
    for i in range(H):
        Z = F(Z, U[starts + i])
        err += np.sum((Z - X[starts + i + 1]) ** 2, axis=1)
    return float(one), float(np.mean(err / H))


def solver_summary(runs, period=None):
    """Per controller: share of MPC steps with the terminal slack active, failed steps (fallback used),
    steps that IPOPT's second opinion solved (where the runs record it), median, p99 and worst solve time, and (given the MPC ``period`` in s) the share of solves slower
    than the period, i.e. that would have missed their deadline on this machine."""
    out = {}
    for n, rs in runs.items():
        t = np.concatenate([r["solve_time"] for r in rs])
        out[n] = dict(slack_active_pct=100 * float(np.mean(np.concatenate([r["slack"] for r in rs]) > 1e-6)),
                      fallbacks=int(sum(r["fallback"].sum() for r in rs)), mpc_steps=int(t.size),
                      median_solve_ms=1e3 * float(np.median(t)), p99_solve_ms=1e3 * float(np.percentile(t, 99)),
                      worst_solve_ms=1e3 * float(t.max()))
        if all("second_opinion" in r for r in rs):
            out[n]["second_opinions"] = int(sum(r["second_opinion"].sum() for r in rs))
        if period is not None:
            out[n]["over_period_pct"] = 100 * float(np.mean(t > period))
    return out

