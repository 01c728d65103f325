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
]}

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


def variant_config(case, variant):
    """``case`` (a :class:`kmpc.params.CaseStudy`) with ``variant``'s changes."""
    unknown = set(variant.changes) - {"training", "weights", "data", "mpc"}
    if unknown:
        raise ValueError(f"variant {variant.name}: no such settings {sorted(unknown)}")
    return replace(case, **{k: replace(getattr(case, k), **v) for k, v in variant.changes.items()})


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
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}: choose from {list(VARIANTS)}")
    tasks = [(v, s, profile_name, k) for v in variants for s in VARIANTS[v].systems for k in seeds]
    path = path or get_profile(profile_name, 0).out_dir / "sensitivity.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    from .results import clean
    for name, system_name, seed, summary in run_tasks(_task, tasks, processes, "sensitivity", scheduler):
        data.setdefault(name, {}).setdefault(system_name, {})[str(seed)] = clean(summary)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, sort_keys=True))
    return data


def table(data):
    """``{variant: {claim: [value per seed]}}`` from the merged results."""
    out = {}
    for name, per_system in data.items():
        row = {}
        for claim, (system_name, summary, key) in CLAIMS.items():
            seeds = per_system.get(system_name, {})
            row[claim] = [seeds[k][summary][key] for k in sorted(seeds, key=int)]
        out[name] = row
    return out
