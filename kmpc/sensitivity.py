"""What the paper's prediction numbers depend on: named variants of our choices, one switch each.

A variant replaces settings of a case study (``kmpc.params``: training, weights, data); the stage
cache keys digest those settings, so a variant recomputes exactly the stages it changes (a weights
variant reuses the trained ensemble, a training variant the data) and never overwrites the
headline's entries. ``run`` evaluates the prediction claims (F1, F2) of each (variant, system,
seed) as an independent task (local processes or a Dask cluster, :mod:`kmpc.cluster`) and merges
them into ``figures/sensitivity.json``; ``python -m kmpc report`` puts them in REPORT.md.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np

from . import params
from .cluster import run_tasks


@dataclass(frozen=True)
class Variant:
    name: str
    hypothesis: str
    changes: dict                 # {config field: {setting: value}}
    systems: tuple = ("pendulum", "quadrotor")


VARIANTS = {v.name: v for v in [
    Variant("headline", "the paper's text (last epoch, Adam weights); where it is silent ours (mini-batches of 128, "
            "standardised inputs)", {}),
    Variant("best-epoch", "each model keeps its best epoch, not its last (Adam at the paper's learning rate can jump "
            "out of a low loss late in training)", {"training": {"keep_best_epoch": True}}),
    Variant("full-batch", "one Adam step per epoch on all samples (the paper does not mention mini-batches)",
            {"training": {"full_batch": True}}),
    Variant("raw-inputs", "no input standardisation (the paper does not mention it)",
            {"training": {"standardise_inputs": False}}),
    Variant("adam-no-decay", "the weight decay of the weight problem holds Different at Equal",
            {"weights": {"weight_decay": 0.0}}),
    Variant("normalised-weights", "the weight problem dominated by the largest state components",
            {"weights": {"normalise": True}}),
    Variant("exact-weights", "Adam stops short of the weight problem's optimum", {"weights": {"method": "exact"}}),
    Variant("bootstrap", "diversity from bootstrap resamples of the data (deep ensembles), not widths alone",
            {"training": {"bootstrap": True}}),
    Variant("noisy-states", "noise (sigma 1e-3) on the measured training states",
            {"data": {"state_noise": 1e-3}}),
    Variant("four-circles", "the quadrotor's 4000 samples over four random circles, the hold-out a circle of its own",
            {"data": {"runs": 4}}, ("quadrotor",)),
    # closed-loop variants: the trained models of the headline, another terminal set
    Variant("no-terminal-set", "the terminal set carries much of the closed-loop result (the paper's gamma against "
            "a set that never binds)", {"mpc": {"gamma": 1e9}}),
    Variant("terminal-set-x10", "the terminal set carries much of the closed-loop result (gamma ten times the paper's)",
            {"mpc": {"gamma_scale": 10.0}}),
]}

# the variants that change the trained models (the others change only the controller: --closed-loop)
PREDICTION_VARIANTS = [n for n, v in VARIANTS.items() if set(v.changes) != {"mpc"}]

ORIGINAL = {"PENDULUM": params.PENDULUM, "QUADROTOR": params.QUADROTOR}  # before any variant is applied

CLAIMS = {  # our number of each prediction claim, in a prediction study's summary
    "F1 Equal below singles, one-step [%]": ("pendulum", "summary_one_step", "equal_reduction_pct"),
    "F1 Different below singles, one-step [%]": ("pendulum", "summary_one_step", "different_reduction_pct"),
    "F1 Different beats Equal, one-step [% of runs]": ("pendulum", "summary_one_step", "different_beats_equal_pct"),
    "F2 Different beats Equal, one-step [% of runs]": ("quadrotor", "summary_one_step", "different_beats_equal_pct"),
    "F2 Equal beats the average model [% of runs]": ("quadrotor", "summary_one_step", "equal_beats_average_pct"),
    "F2 Different beats the average model [% of runs]": ("quadrotor", "summary_one_step", "different_beats_average_pct"),
    "F2 Different below singles, one-step [%]": ("quadrotor", "summary_one_step", "different_reduction_pct"),
}


def _check_known(variants):
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}: choose from {list(VARIANTS)}")


def variant_config(case, variant):
    """``case`` (a :class:`kmpc.params.CaseStudy`) with ``variant``'s changes (``gamma_scale``: the
    terminal set's gamma times this factor)."""
    unknown = set(variant.changes) - {"training", "weights", "data", "mpc"}
    if unknown:
        raise ValueError(f"variant {variant.name}: no such settings {sorted(unknown)}")
    changes = {k: dict(v) for k, v in variant.changes.items()}
    if "gamma_scale" in changes.get("mpc", {}):
        changes["mpc"]["gamma"] = case.mpc.gamma * changes["mpc"].pop("gamma_scale")
    return replace(case, **{k: replace(getattr(case, k), **v) for k, v in changes.items()})


def _task(args):
    """One (variant, system, seed): the prediction study's summaries under the variant's settings."""
    import torch

    from . import pipeline as pl
    from .profiles import get_profile

    name, system_name, profile_name, seed = args
    torch.set_num_threads(1)
    attr = system_name.upper()
    setattr(params, attr, variant_config(ORIGINAL[attr], VARIANTS[name]))  # make_system reads it
    study = pl.prediction_study(system_name, get_profile(profile_name, seed))
    return name, system_name, seed, {k: study[k] for k in ("summary_one_step", "summary_n_step")}


def run(variants, seeds, profile_name="paper", processes=2, scheduler=None, path=None):
    """Run every (variant, system, seed) and merge the summaries into ``path`` (default
    ``figures/sensitivity.json`` for the paper profile); returns the merged results."""
    from .profiles import get_profile
    _check_known(variants)
    controller_only = [v for v in variants if v not in PREDICTION_VARIANTS]
    if controller_only:
        raise ValueError(f"variants {controller_only} change only the controller, not the predictions: "
                         "run them with --closed-loop")
    tasks = [(v, s, profile_name, k) for v in variants for s in VARIANTS[v].systems for k in seeds]
    path = path or get_profile(profile_name, 0).out_dir / "sensitivity.json"
    from .results import clean
    results = list(run_tasks(_task, tasks, processes, "sensitivity", scheduler))
    data = json.loads(path.read_text()) if path.exists() else {}  # read now: another study may have written
    for name, system_name, seed, summary in results:
        data.setdefault(name, {}).setdefault(system_name, {})[str(seed)] = clean(summary)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, sort_keys=True))
    return data


def table(data):
    """``{variant: {claim: [value per seed]}}`` from the merged results."""
    out = {}
    for name, per_system in data.items():
        if name == "closed_loop":
            continue
        row = {}
        for claim, (system_name, summary, key) in CLAIMS.items():
            seeds = per_system.get(system_name, {})
            row[claim] = [seeds[k][summary][key] for k in sorted(seeds, key=int)]
        out[name] = row
    return out


# ---------------- the closed-loop claims (F3, F4) under a variant ----------------

CLOSED_LOOP_CLAIMS = {  # our number of each closed-loop claim, in a closed-loop summary
    "F3 Equal below singles, median steady-state error [%]": ("pendulum", "equal_ss_reduction_pct"),
    "F3 Different below singles, median steady-state error [%]": ("pendulum", "different_ss_reduction_pct"),
    "F3 both ensembles: lower median and narrower band [1 = yes]": ("pendulum", "ensembles_lower_both"),
    "F4 Equal below KNODE-MPC, position MSE [%]": ("quadrotor", "position_reduction_equal_pct"),
    "F4 Different below KNODE-MPC, position MSE [%]": ("quadrotor", "position_reduction_different_pct"),
    "F4 Equal below KNODE-MPC, velocity MSE [%]": ("quadrotor", "velocity_reduction_equal_pct"),
    "F4 Different below KNODE-MPC, velocity MSE [%]": ("quadrotor", "velocity_reduction_different_pct"),
}


def closed_loop_summary(system_name, runs):
    """The closed-loop claims' numbers from ``runs`` (:func:`kmpc.pipeline.closed_loop_runs`), computed
    as notebooks 04 (F3) and 06 (F4) compute them, with the solver's failed steps beside them."""
    from . import metrics
    from . import pipeline as pl
    from .systems import make_system
    system = make_system(system_name)
    singles = metrics.single_names(runs)
    solver = pl.solver_summary(runs, system.mpc_dt)
    out = dict(fallbacks=sum(v["fallbacks"] for v in solver.values()),
               median_solve_ms=float(np.median([v["median_solve_ms"] for v in solver.values()])))
    if system_name == "pendulum":
        err = metrics.tracking_errors(system, runs)
        ss = {n: metrics.steady_state_error(e, system.dt, system.config.task["cl_step_period"], window=1.0,
                                            skip=system.config.mpc.N) for n, e in err.items()}
        ss[metrics.POOLED] = metrics.pool(ss, singles)
        table = metrics.steady_state_table(ss, {n: {} for n in ss}, list(ss))
        verdict = metrics.steady_state_verdict(table)
        base = ss[metrics.POOLED]
        out.update(equal_ss_reduction_pct=metrics.median_reduction_pct(ss[metrics.EQUAL], base),
                   different_ss_reduction_pct=metrics.median_reduction_pct(ss[metrics.DIFFERENT], base),
                   ensembles_lower_both=float(verdict["ensembles_lower_median"] and verdict["ensembles_lower_spread"]),
                   **{k: float(v) for k, v in verdict.items()})
    else:
        pos = metrics.part_mse_runs(system, runs, "position")
        vel = metrics.part_mse_runs(system, runs, "velocity")
        out.update(metrics.mse_reductions(pos, vel, singles))
    return out


def run_closed_loop(variants, seeds, systems=("pendulum", "quadrotor"), profile_name="paper", processes=2,
                    scheduler=None, path=None):
    """The closed-loop claims of each (variant, system, seed), one after another, each study's runs as
    tasks (:func:`kmpc.pipeline.closed_loop_runs`); merged into ``path`` under ``"closed_loop"``."""
    from . import pipeline as pl
    from .profiles import get_profile
    from .results import clean
    _check_known(variants)
    path = path or get_profile(profile_name, 0).out_dir / "sensitivity.json"
    for name in variants:
        for system_name in [s for s in systems if s in VARIANTS[name].systems]:
            for seed in seeds:
                attr, prof = system_name.upper(), get_profile(profile_name, seed)
                case = variant_config(ORIGINAL[attr], VARIANTS[name])
                # only the controller changes: the headline's trained models (the MPC settings are also
                # read by the data stage, whose nominal MPC must stay the headline's)
                models = pl.prediction_models(system_name, prof) if set(VARIANTS[name].changes) == {"mpc"} else None
                try:
                    setattr(params, attr, case)
                    runs = pl.closed_loop_runs(system_name, profile=prof, processes=processes, scheduler=scheduler,
                                               models=models)
                    summary = closed_loop_summary(system_name, runs)
                finally:
                    setattr(params, attr, ORIGINAL[attr])
                data = json.loads(path.read_text()) if path.exists() else {}
                data.setdefault("closed_loop", {}).setdefault(name, {}).setdefault(system_name, {})[str(seed)] = \
                    clean(summary)
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(data, indent=1, sort_keys=True))
    return json.loads(path.read_text())


def closed_loop_table(data):
    """``{variant: {claim: [value per seed]}}`` of the closed-loop results (``data["closed_loop"]``)."""
    out = {}
    for name, per_system in data.get("closed_loop", {}).items():
        row = {}
        for claim, (system_name, key) in CLOSED_LOOP_CLAIMS.items():
            seeds = per_system.get(system_name, {})
            row[claim] = [seeds[k][key] for k in sorted(seeds, key=int)]
        out[name] = row
    return out


# ---------------- what a variant does to a claim, against the paper's value ----------------

PAPER_VALUE = {  # the claim of this study -> the key of its reference value in kmpc.paper_claims
    "F1 Equal below singles, one-step [%]": "F1_equal_vs_individual_median_reduction_pct",
    "F1 Different below singles, one-step [%]": "F1_different_vs_individual_median_reduction_pct",
    "F2 Different beats Equal, one-step [% of runs]": "F2_different_beats_equal_share_pct",
    "F2 Equal beats the average model [% of runs]": "F2_equal_beats_average_share_pct",
    "F2 Different beats the average model [% of runs]": "F2_different_beats_average_share_pct",
    "F4 Equal below KNODE-MPC, position MSE [%]": "F4_position_mse_reduction_equal_pct",
    "F4 Different below KNODE-MPC, position MSE [%]": "F4_position_mse_reduction_different_pct",
    "F4 Equal below KNODE-MPC, velocity MSE [%]": "F4_velocity_mse_reduction_equal_pct",
    "F4 Different below KNODE-MPC, velocity MSE [%]": "F4_velocity_mse_reduction_different_pct",
}


def effect(headline, variant, paper, headline_all=None):
    """What a variant does to one claim, from per-seed values of the headline and the variant (the same
    seeds, in order) and the paper's value. Returns ``dict(shift, noise, verdict)``:

    * ``shift``: the median over seeds of the paired change ``variant - headline``;
    * ``noise``: the headline's range over ``headline_all`` (every seed the headline ran, default
      ``headline``): what a change of seed alone does; with fewer than two seeds nothing is judged;
    * ``verdict``: ``'closes the gap'`` when every seed moves towards the paper and the variant's median
      lies within half of the headline's distance from it; ``'no effect'`` when ``|shift|`` is within the
      seed noise; ``'away from the paper'`` when it moves the other way; ``'past the paper'`` when its
      median overshoots the paper's value by more than half the gap; else ``'partly'``; ``'no gap'``
      when the headline's seeds already bracket the paper's value (``'no gap; the variant moves away'``
      when the variant then moves by more than the seed noise).
    """
    h, v = np.asarray(headline, float), np.asarray(variant, float)
    if h.size == 0 or h.size != v.size:
        raise ValueError(f"need the same seeds for headline and variant, got {h.size} and {v.size} values")
    d, every = v - h, np.asarray(h if headline_all is None else headline_all, float)
    shift, noise, gap = float(np.median(d)), float(np.ptp(every)), paper - float(np.median(every))
    if every.size < 2:
        verdict = "not judged (one headline seed)"
    elif every.min() <= paper <= every.max():
        verdict = "no gap" if abs(shift) <= noise else "no gap; the variant moves away"
    elif abs(shift) <= noise:
        verdict = "no effect"
    elif np.sign(shift) != np.sign(gap):
        verdict = "away from the paper"
    elif np.all(np.sign(d) == np.sign(gap)) and abs(paper - float(np.median(v))) <= 0.5 * abs(gap):
        verdict = "closes the gap"
    elif np.sign(paper - float(np.median(v))) != np.sign(gap):
        verdict = "past the paper"
    else:
        verdict = "partly"
    return dict(shift=shift, noise=noise, verdict=verdict)


def effects(data):
    """``{variant: {claim: effect(...)}}`` for every variant and every claim with a paper value, over the
    seeds both the variant and the headline have (prediction and closed-loop claims)."""
    from .paper_claims import CLAIMS as PAPER
    out = {}
    for rows, seeds_of in ((table(data), _seeds_prediction), (closed_loop_table(data), _seeds_closed_loop)):
        head = rows.get("headline", {})
        for name, row in rows.items():
            if name == "headline":
                continue
            for claim, vals in row.items():
                if claim not in PAPER_VALUE or not vals or not head.get(claim):
                    continue
                common = sorted(set(seeds_of(data, name, claim)) & set(seeds_of(data, "headline", claim)), key=int)
                if not common:
                    continue
                hv = [_value_of(data, "headline", claim, k) for k in common]
                vv = [_value_of(data, name, claim, k) for k in common]
                every = [_value_of(data, "headline", claim, k) for k in seeds_of(data, "headline", claim)]
                out.setdefault(name, {})[claim] = effect(hv, vv, PAPER[PAPER_VALUE[claim]], every) | dict(
                    seeds=len(common))
    return out


def _seeds_prediction(data, name, claim):
    if claim not in CLAIMS:
        return []
    return list(data.get(name, {}).get(CLAIMS[claim][0], {}))


def _seeds_closed_loop(data, name, claim):
    if claim not in CLOSED_LOOP_CLAIMS:
        return []
    return list(data.get("closed_loop", {}).get(name, {}).get(CLOSED_LOOP_CLAIMS[claim][0], {}))


def _value_of(data, name, claim, seed):
    if claim in CLAIMS:
        system_name, summary, key = CLAIMS[claim]
        return data[name][system_name][seed][summary][key]
    system_name, key = CLOSED_LOOP_CLAIMS[claim]
    return data["closed_loop"][name][system_name][seed][key]
