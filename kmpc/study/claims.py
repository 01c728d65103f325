"""The paper's claims and our baselines, each defined once: what is claimed, the paper's value, and
where our number is.

The paper's value is the *reference column* beside ours, never a result. Our number lives in a
seed's ``results.json`` (``ours``: a key path, or a function of the results), and for the
quantities the sensitivity study follows also in a summary of ``figures/sensitivity.json``
(``sensitivity``). :mod:`kmpc.study.report`, :mod:`kmpc.study.sensitivity.variants` and the notebooks read
this registry; the order of :data:`REGISTRY` is the order of every table.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Callable

from ..metrics import ensembles_below_singles, pool
from ..stats import band_reduction_pct, median_reduction_pct

SINGLE = re.compile(r"KNODE \d")  # a single model's row in a per-run table ("KNODE 3 (w=192)")


@dataclass(frozen=True)
class InSensitivity:
    """Where a quantity is in the sensitivity study: its column label, and the key path in the summary
    of one (variant, system, seed) (``closed_loop``: in ``data["closed_loop"]``, else the prediction study)."""
    label: str
    system: str
    key: tuple
    closed_loop: bool = False


@dataclass(frozen=True)
class PerRun:
    """Where the per-run values behind a claim are: ``table`` is a key path in a seed's results to
    ``{controller: [value per run]}``; ``name`` the controller the claim is about, compared with the
    single models (a reduction) or with ``against`` (a share of runs); ``text`` the row's label; ``measure`` what a
    reduction compares: the ``'median'`` of the runs, or their min-max ``'band'``."""
    table: tuple
    name: str
    text: str
    against: str | None = None
    measure: str = "median"


@dataclass(frozen=True)
class Claim:
    """One claim of the paper. ``kind``: ``'reduction'`` or ``'share'`` (in %), ``'lower'`` (a reduction in % the
    paper claims without a size: ``paper`` is ``True``, "above 0"), or ``'yes/no'``."""
    id: str
    figure: str
    text: str
    kind: str
    paper: float | bool
    ours: tuple | Callable
    per_run: PerRun | None = None
    sensitivity: InSensitivity | None = None


@dataclass(frozen=True)
class Baseline:
    """A quantity of ours that the paper does not report (no verdict). ``report``: its key path in a
    seed's results for the report's baseline table (``None``: in the sensitivity study only)."""
    id: str
    figure: str
    text: str
    report: tuple | None = None
    sensitivity: InSensitivity | None = None
    paper = None  # the paper reports none


def _f4_single_case(results):
    single = lookup(results, ("F4_cl_quad", "single_case"))
    return None if single is None else ensembles_below_singles(single)


def _f3_gain(name, measure):
    """One seed's reduction of ``name``'s median (``measure='median'``, as the sensitivity study's
    ``equal_ss_reduction_pct``) or min-max band (``'band'``) of steady-state error below the single models' pooled."""
    reduction = median_reduction_pct if measure == "median" else band_reduction_pct

    def ours(results):
        table = lookup(results, F3_RUNS)
        if not isinstance(table, dict) or name not in table:
            return None
        return reduction(table[name], pool(table, [k for k in table if SINGLE.match(k)]))
    return ours


def _f3_claim(name, short, measure):
    what = "median steady-state error" if measure == "median" else "min-max band of steady-state error"
    below = "below the single models' median" if measure == "median" else "narrower than the single models' band"
    return Claim(f"F3_{short}_vs_individual_{measure}_steady_state_reduction_pct", F3, f"{what} of {short.title()} "
                 f"{below}, by", "lower", True, _f3_gain(name, measure),
                 PerRun(F3_RUNS, name, f"{what} of {short.title()} {below} [%]", measure=measure))


def _predicted(label, system, key):
    """A one-step quantity of the prediction study of case study ``system`` (the one its figure concerns)."""
    return InSensitivity(label, system, ("summary_one_step", key))


def _closed(label, system, key):
    """A quantity of the closed-loop study of case study ``system``."""
    return InSensitivity(label, system, (key,), closed_loop=True)


F1, F2, F3, F4 = "F1 stats_pen", "F2 stats_quad", "F3 cl_plots", "F4 cl_quad"
PEN, QUAD = "pendulum", "quadrotor"  # the case studies F1, F3 and F2, F4 concern (each case's Case.claims)
F1_RUNS, F2_RUNS = ("F1_stats_pen", "per_trajectory_one_step"), ("F2_stats_quad", "per_trajectory_one_step")
F3_RUNS = ("F3_cl_plots", "per_run_steady_state")
EQUAL, DIFFERENT = "EnKNODE Equal", "EnKNODE Different"

REGISTRY = (
    Claim("F1_equal_vs_individual_median_reduction_pct", F1,
          "one-step MSE: median of Equal below the single models' median, by", "reduction", 18.1,
          ("F1_stats_pen", "one_step", "equal_reduction_pct"),
          PerRun(F1_RUNS, EQUAL, "one-step MSE: median of Equal below the single models' [%]"),
          _predicted("F1 Equal below singles, one-step [%]", PEN, "equal_reduction_pct")),
    Claim("F1_different_vs_individual_median_reduction_pct", F1,
          "one-step MSE: median of Different below the single models' median, by", "reduction", 56.2,
          ("F1_stats_pen", "one_step", "different_reduction_pct"),
          PerRun(F1_RUNS, DIFFERENT, "one-step MSE: median of Different below the single models' [%]"),
          _predicted("F1 Different below singles, one-step [%]", PEN, "different_reduction_pct")),
    Baseline("F1_different_beats_equal_share_pct", F1,
             "one-step MSE: share of runs where Different beats Equal (pendulum) [%]",
             ("F1_stats_pen", "one_step", "different_beats_equal_pct"),
             _predicted("F1 Different beats Equal, one-step [% of runs]", PEN, "different_beats_equal_pct")),
    Baseline("F1_equal_horizon_reduction_pct", F1,
             "MSE over the MPC horizon: median of Equal below the single models' [%]",
             ("F1_stats_pen", "n_step", "equal_reduction_pct")),
    Baseline("F1_different_horizon_reduction_pct", F1,
             "MSE over the MPC horizon: median of Different below the single models' [%]",
             ("F1_stats_pen", "n_step", "different_reduction_pct")),
    Claim("F2_different_beats_equal_share_pct", F2, "one-step MSE: share of test runs where Different beats Equal",
          "share", 60.0, ("F2_stats_quad", "one_step", "different_beats_equal_pct"),
          PerRun(F2_RUNS, DIFFERENT, "one-step MSE: share of test runs where Different beats Equal [%]", EQUAL),
          _predicted("F2 Different beats Equal, one-step [% of runs]", QUAD, "different_beats_equal_pct")),
    # "both beat the average model in every run"
    Claim("F2_equal_beats_average_share_pct", F2, "one-step MSE: share of test runs where Equal beats the average model",
          "share", 100.0, ("F2_stats_quad", "one_step", "equal_beats_average_pct"),
          sensitivity=_predicted("F2 Equal beats the average model [% of runs]", QUAD, "equal_beats_average_pct")),
    Claim("F2_different_beats_average_share_pct", F2,
          "one-step MSE: share of test runs where Different beats the average model",
          "share", 100.0, ("F2_stats_quad", "one_step", "different_beats_average_pct"),
          sensitivity=_predicted("F2 Different beats the average model [% of runs]", QUAD, "different_beats_average_pct")),
    Baseline("F2_different_reduction_pct", F2, "one-step MSE: median of Different below the single models' [%]",
             sensitivity=_predicted("F2 Different below singles, one-step [%]", QUAD, "different_reduction_pct")),
    Baseline("F2_different_beats_equal_horizon_share_pct", F2,
             "MSE over the MPC horizon: share of runs where Different beats Equal [%]",
             ("F2_stats_quad", "n_step", "different_beats_equal_pct")),
    # "ensembles: lower variance and smaller median steady-state error"
    Claim("F3_ensembles_lower_median", F3, "both ensembles: smaller median steady-state error than the single models",
          "yes/no", True, ("F3_cl_plots", "verdict", "ensembles_lower_median")),
    Claim("F3_ensembles_lower_spread", F3, "both ensembles: narrower min-max band of steady-state error",
          "yes/no", True, ("F3_cl_plots", "verdict", "ensembles_lower_spread")),
    # the same two claims by their size, seed by seed (the paper gives none: "> 0")
    _f3_claim(EQUAL, "equal", "median"),
    _f3_claim(DIFFERENT, "different", "median"),
    _f3_claim(EQUAL, "equal", "band"),
    _f3_claim(DIFFERENT, "different", "band"),
    Baseline("F3_equal_steady_state_reduction_pct", F3, "median steady-state error of Equal below the single models' [%]",
             sensitivity=_closed("F3 Equal below singles, median steady-state error [%]", PEN,
                                 "equal_ss_reduction_pct")),
    Baseline("F3_different_steady_state_reduction_pct", F3,
             "median steady-state error of Different below the single models' [%]",
             sensitivity=_closed("F3 Different below singles, median steady-state error [%]", PEN,
                                 "different_ss_reduction_pct")),
    Baseline("F3_ensembles_lower_both", F3, "both ensembles: lower median and narrower band (1 = yes)",
             sensitivity=_closed("F3 both ensembles: lower median and narrower band [1 = yes]", PEN,
                                 "ensembles_lower_both")),
    Baseline("F3_learned_beats_nominal", F3, "learned models (all three schemes) settle closer than nominal MPC (yes/no)",
             ("F3_cl_plots", "verdict", "learned_beats_nominal")),
    Claim("F4_position_mse_reduction_equal_pct", F4, "position MSE: median of Equal below KNODE-MPC's, by",
          "reduction", 3.8, ("F4_cl_quad", "position_reduction_equal_pct"),
          PerRun(("F4_cl_quad", "position_mse"), EQUAL, "position MSE: median of Equal below KNODE-MPC's [%]"),
          _closed("F4 Equal below KNODE-MPC, position MSE [%]", QUAD, "position_reduction_equal_pct")),
    Claim("F4_position_mse_reduction_different_pct", F4, "position MSE: median of Different below KNODE-MPC's, by",
          "reduction", 1.7, ("F4_cl_quad", "position_reduction_different_pct"),
          PerRun(("F4_cl_quad", "position_mse"), DIFFERENT, "position MSE: median of Different below KNODE-MPC's [%]"),
          sensitivity=_closed("F4 Different below KNODE-MPC, position MSE [%]", QUAD,
                              "position_reduction_different_pct")),
    Claim("F4_velocity_mse_reduction_equal_pct", F4, "velocity MSE: median of Equal below KNODE-MPC's, by",
          "reduction", 24.1, ("F4_cl_quad", "velocity_reduction_equal_pct"),
          PerRun(("F4_cl_quad", "velocity_mse"), EQUAL, "velocity MSE: median of Equal below KNODE-MPC's [%]"),
          _closed("F4 Equal below KNODE-MPC, velocity MSE [%]", QUAD, "velocity_reduction_equal_pct")),
    Claim("F4_velocity_mse_reduction_different_pct", F4, "velocity MSE: median of Different below KNODE-MPC's, by",
          "reduction", 10.4, ("F4_cl_quad", "velocity_reduction_different_pct"),
          PerRun(("F4_cl_quad", "velocity_mse"), DIFFERENT, "velocity MSE: median of Different below KNODE-MPC's [%]"),
          sensitivity=_closed("F4 Different below KNODE-MPC, velocity MSE [%]", QUAD,
                              "velocity_reduction_different_pct")),
    # "single case: ensembles 1.125 vs singles 1.128 to 1.260"
    Claim("F4_single_case_ensembles_below_singles", F4,
          "one test case: both ensembles' position MSE below every single model's", "yes/no", True, _f4_single_case),
    Baseline("F4_disturbance_ratio", F4, "the disturbance matters: median position MSE, nominal MPC / true-model MPC",
             ("F4_cl_quad", "disturbance_ratio_nominal_over_true")),
)

CLAIMS = {c.id: c for c in REGISTRY if isinstance(c, Claim)}
BASELINES = tuple(b for b in REGISTRY if isinstance(b, Baseline))
# the sensitivity study's columns, {label: Claim or Baseline}: the prediction study's and the closed loop's
PREDICTION_COLUMNS = {q.sensitivity.label: q for q in REGISTRY if q.sensitivity and not q.sensitivity.closed_loop}
CLOSED_LOOP_COLUMNS = {q.sensitivity.label: q for q in REGISTRY if q.sensitivity and q.sensitivity.closed_loop}


def lookup(results, where):
    """Our value in one seed's ``results``: ``where`` is a key path (``None`` where a key is missing) or a
    function of the results."""
    if callable(where):
        return where(results)
    d = results
    for k in where:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d
