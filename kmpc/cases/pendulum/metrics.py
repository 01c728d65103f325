"""What the pendulum's closed loops are judged by (F3): the steady-state error of each run, the sensitivity
study's closed-loop numbers, and the size of its plant-model mismatch (the true mass against the nominal one)."""
from __future__ import annotations

from ... import metrics, stats


def steady_state_errors(system, runs):
    """``{controller: (n_runs,)}``: each run's steady-state error [rad] as notebook 04 computes it (the closed-loop
    command period; no controller here: the horizon is the config's)."""
    err = metrics.tracking_errors(system, runs)
    return {n: metrics.steady_state_error(e, system.dt, system.config.task["cl_step_period"], window=1.0,
                                          skip=system.config.mpc.N) for n, e in err.items()}


def steady_state(system, run):
    """One run's steady-state error [rad] (:func:`steady_state_errors`)."""
    return float(steady_state_errors(system, {"run": [run]})["run"][0])


def closed_loop_measures(system, runs, singles):
    """F3's numbers of the sensitivity study from ``runs`` (``{controller: [run, ...]}``): ``(measured, numbers)``,
    the steady-state errors per controller by the prefix of their room keys, and each ensemble's median reduction
    below the single models ``singles`` (pooled) with the yes/no verdicts."""
    ss = steady_state_errors(system, runs)
    ss[metrics.POOLED] = metrics.pool(ss, singles)
    table = metrics.steady_state_table(ss, {n: {} for n in ss}, list(ss))
    verdict = metrics.steady_state_verdict(table)
    base = ss[metrics.POOLED]
    numbers = dict(equal_ss_reduction_pct=stats.median_reduction_pct(ss[metrics.EQUAL], base),
                   different_ss_reduction_pct=stats.median_reduction_pct(ss[metrics.DIFFERENT], base),
                   ensembles_lower_both=float(verdict["ensembles_lower_median"] and verdict["ensembles_lower_spread"]),
                   **{k: float(v) for k, v in verdict.items()})
    return {"ss": ss}, numbers


# the closed-loop metrics of the mismatch sweep: (what, the prefix of its room keys, Equal's and Different's
# reduction below the singles), keys of closed_loop_measures' numbers
MISMATCH_METRICS = (("steady-state error", "ss", "equal_ss_reduction_pct", "different_ss_reduction_pct"),)


def mismatch_level(plant, headline):
    """``(size, label)`` of the plant-model mismatch of the plant parameters ``plant`` (the headline's case study
    ``headline``): the true mass against the nominal one."""
    return abs(plant["m_true"] - plant["m_nominal"]), f"true mass {plant['m_true']:g} kg"
