"""The named variants of our choices (one switch each), and what their results in
``figures/sensitivity.json`` say about the claims.

A variant is a config: :func:`variant_config` applies its changes to a case study
(:class:`kmpc.params.CaseStudy`), and ``make_system(name, config)`` hands that to the stages, whose
cache keys digest it (:mod:`kmpc.study.sensitivity.run` runs them). The tables read the columns of
:mod:`kmpc.study.claims`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import reduce

import numpy as np

from ..claims import CLOSED_LOOP_COLUMNS, PREDICTION_COLUMNS
from ..verdicts import N_BOOT


@dataclass(frozen=True)
class Variant:
    name: str
    hypothesis: str
    changes: dict                 # {config field: {setting: value}}
    group: str = "choice"         # 'choice': one of our open choices; 'chaos': the training's own noise; 'mismatch'
    perturbs: str | None = None   # the variant it is on data perturbed by chaos-1's 1e-12 (a 'chaos' variant)


# the quadrotor's data dither (kmpc.params.DataConfig.input_dither): a fraction of half of each input's range, the
# thrust first, then the three moments
THRUST_LED_DITHER = (1.0, 0.1, 0.1, 0.1)
CHAOS_LEVELS = [f"chaos-{i}" for i in range(1, 6)]  # the headline's retrainings on perturbed data (chaos_spread)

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
            {"data": {"runs": 4}}),
    # closed-loop variants: the trained models of the headline, another terminal set
    Variant("no-terminal-set", "the terminal set carries much of the closed-loop result (the paper's gamma against "
            "a set that never binds)", {"mpc": {"gamma": 1e9}}),
    Variant("terminal-set-x10", "the terminal set carries much of the closed-loop result (gamma ten times the paper's)",
            {"mpc": {"gamma_scale": 10.0}}),
    # the training process's own noise: the same data but for a perturbation of 1e-12 (the states' scale is about 1),
    # each level another one; set beside the spread over seeds
    *[Variant(name, f"the same seed's data perturbed by {i}e-12: how much of a claim is the training itself",
              {"data": {"state_noise": i * 1e-12}}, group="chaos", perturbs="headline" if i == 1 else None)
      for i, name in enumerate(CHAOS_LEVELS, 1)],
    # the same perturbation (chaos-1's: the same noise draws, 1e-12 times them) of two variants' training: is
    # their training chaotic too? Not part of chaos_spread, which is the headline's
    Variant("full-batch-chaos-1", "full-batch on its data perturbed by 1e-12 (chaos-1's perturbation): is one step "
            "per epoch on all samples chaotic too?", {"training": {"full_batch": True}, "data": {"state_noise": 1e-12}},
            group="chaos", perturbs="full-batch"),
    Variant("noisy-states-chaos-1", "noisy-states with its noise's sigma 1e-12 larger (chaos-1's perturbation on top "
            "of its noise): is training on noisy data chaotic too?", {"data": {"state_noise": 1e-3 + 1e-12}},
            group="chaos", perturbs="noisy-states"),
    # beyond the paper: the room single models leave, by the plant-model mismatch
    Variant("drag-x3", "ensembles pay off when learning leaves room: the quadrotor's unknown drag three times as large",
            {"plant": {"drag_scale": 3.0}}, "mismatch"),
    Variant("drag-x10", "ensembles pay off when learning leaves room: the quadrotor's unknown drag ten times as large",
            {"plant": {"drag_scale": 10.0}}, "mismatch"),
    # the same levels with training data that excites the inputs over the range a closed loop drives them to: a
    # dither on the nominal MPC's inputs while the data is taken, the thrust over its whole range, the moments a
    # tenth of theirs (docs/decisions/2026-12-24-dithered-training-data.md; the headline's data stays the paper's)
    *[Variant(f"{level}dithered", f"better-excited data does more than an ensemble: {what}, the training data taken "
              "under a dither on the inputs (the thrust over its range, the moments a tenth of theirs)",
              {"data": {"input_dither": THRUST_LED_DITHER}} | ({"plant": {"drag_scale": scale}} if scale else {}),
              "mismatch")
      for level, what, scale in [("", "the headline's drag", None), ("drag-x3-", "three times the drag", 3.0),
                                 ("drag-x10-", "ten times the drag", 10.0)]],
    Variant("mass-0.80", "ensembles pay off when learning leaves room: the pendulum's true mass 0.8 kg (less mismatch)",
            {"plant": {"m_true": 0.8}}, "mismatch"),
    Variant("mass-0.40", "ensembles pay off when learning leaves room: the pendulum's true mass 0.4 kg (more mismatch)",
            {"plant": {"m_true": 0.4}}, "mismatch"),
]}


def applies_to(variant):
    """The paper's case studies ``variant`` runs on, in order: those that name it among their own variants
    (:attr:`kmpc.cases.Case.variants`: the quadrotor's drag, the pendulum's mass), else every one."""
    from ...cases import CASES  # torch and CasADi: only where a variant is run or its mismatch measured
    paper = [name for name, c in CASES.items() if c.paper]
    own = tuple(name for name in paper if variant.name in CASES[name].variants)
    return own or tuple(paper)


def controller_only(variant):
    """Whether ``variant`` changes only the controller (the trained models stay the headline's)."""
    return set(variant.changes) == {"mpc"}


# the variants that change the trained models (the others change only the controller: --closed-loop)
PREDICTION_VARIANTS = [n for n, v in VARIANTS.items() if not controller_only(v)]


def check_known(variants):
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}: choose from {list(VARIANTS)}")


def variant_config(case, variant):
    """``case`` (a :class:`kmpc.params.CaseStudy`) with ``variant``'s changes (``gamma_scale``: the
    terminal set's gamma times this factor; ``plant``: physical parameters, ``drag_scale`` the unknown drag's
    coefficients times this factor)."""
    unknown = set(variant.changes) - {"training", "weights", "data", "mpc", "plant"}
    if unknown:
        raise ValueError(f"variant {variant.name}: no such settings {sorted(unknown)}")
    changes = {k: dict(v) for k, v in variant.changes.items()}
    if "gamma_scale" in changes.get("mpc", {}):
        changes["mpc"]["gamma"] = case.mpc.gamma * changes["mpc"].pop("gamma_scale")
    plant = changes.pop("plant", {})
    if "drag_scale" in plant:
        scale = plant.pop("drag_scale")
        plant |= {k: case.plant[k] * scale for k in ("drag_k1", "drag_k2")}
    missing = set(plant) - set(case.plant)
    if missing:
        raise ValueError(f"variant {variant.name}: {case.name} has no plant parameters {sorted(missing)}")
    return replace(case, plant=case.plant | plant, **{k: replace(getattr(case, k), **v) for k, v in changes.items()})


# ---------------- reading the merged results ----------------

def _summaries(data, name, column):
    """``{seed: summary}`` of variant ``name`` for the study and system of ``column`` (a claims entry)."""
    s = column.sensitivity
    study = data.get("closed_loop", {}) if s.closed_loop else data
    return study.get(name, {}).get(s.system, {})


def _row(data, name, columns):
    row = {}
    for label, column in columns.items():
        seeds = _summaries(data, name, column)
        row[label] = [reduce(dict.__getitem__, column.sensitivity.key, seeds[k]) for k in sorted(seeds, key=int)]
    return row


def table(data):
    """``{variant: {column label: [value per seed]}}`` of the prediction study from the merged results."""
    return {name: _row(data, name, PREDICTION_COLUMNS) for name in data if name != "closed_loop"}


def closed_loop_table(data):
    """``{variant: {column label: [value per seed]}}`` of the closed-loop results (``data["closed_loop"]``)."""
    return {name: _row(data, name, CLOSED_LOOP_COLUMNS) for name in data.get("closed_loop", {})}


def headline_band(every, n, n_boot=N_BOOT, seed=0):
    """The 95 % interval of the median of ``n`` seeds drawn with replacement from the headline's per-seed values
    ``every``: where a variant run on ``n`` seeds lands by a change of seed alone."""
    every = np.asarray(every, float)
    draws = np.random.default_rng(seed).integers(0, every.size, (n_boot, n))
    lo, hi = np.percentile(np.median(every[draws], axis=1), [2.5, 97.5])
    return float(lo), float(hi)


def effect(headline, variant, paper, headline_all=None, n_boot=N_BOOT):
    """What a variant does to one claim, judged against the headline's interval, from per-seed values of the
    headline and the variant (the same seeds, in order) and the paper's value ``paper``. Returns
    ``dict(shift, median, band, verdict)`` (``median``: the variant's over its seeds):

    * ``shift``: the median over seeds of the paired change ``variant - headline``;
    * ``band``: the headline's 95 % interval for a median of as many seeds as the variant ran
      (:func:`headline_band`, over ``headline_all``: every seed the headline ran, default ``headline``);
    * ``verdict``: ``'no effect found'`` when the variant's median lies in ``band``; else ``'away from the paper'``
      when it lies on the other side of the headline's median than the paper; ``'closes the gap'`` when it lands
      within half of the headline's distance from the paper; ``'past the paper'`` when it lies beyond the paper by
      more than that; else ``'partly'``. ``'no gap; the variant moves it'`` when the band holds the paper's value
      already and the variant leaves it; ``'not judged (fewer than 3 headline seeds)'`` with too few seeds.
    """
    h, v = np.asarray(headline, float), np.asarray(variant, float)
    if h.size == 0 or h.size != v.size:
        raise ValueError(f"need the same seeds for headline and variant, got {h.size} and {v.size} values")
    every = np.asarray(h if headline_all is None else headline_all, float)
    shift, mine, centre = float(np.median(v - h)), float(np.median(v)), float(np.median(every))
    if every.size < 3:
        return dict(shift=shift, median=mine, band=None, verdict="not judged (fewer than 3 headline seeds)")
    lo, hi = headline_band(every, v.size, n_boot)
    gap = paper - centre
    if lo <= mine <= hi:
        verdict = "no effect found"
    elif lo <= paper <= hi:
        verdict = "no gap; the variant moves it"
    elif np.sign(mine - centre) != np.sign(gap):
        verdict = "away from the paper"
    elif abs(paper - mine) <= 0.5 * abs(gap):
        verdict = "closes the gap"
    elif np.sign(paper - mine) != np.sign(gap):
        verdict = "past the paper"
    else:
        verdict = "partly"
    return dict(shift=shift, median=mine, band=(lo, hi), verdict=verdict)


def entry_code(entry):
    """The code that made a stored entry of the study: its stages' code digests (``None``: it records none)."""
    made = entry.get("provenance") if isinstance(entry, dict) else None
    return tuple(sorted((stage, keys["code"]) for stage, keys in made.items())) if made else None


def effects(data):
    """``{variant: {column label: effect(...) | dict(seeds)}}`` for every variant and every column with a paper value
    (prediction and closed-loop columns). A variant is paired only with headline entries made by the same code
    (:func:`entry_code`; the largest such group of its seeds): the seeds both have, against the headline's over every
    seed of that code."""
    out = {}
    for rows, columns in ((table(data), PREDICTION_COLUMNS), (closed_loop_table(data), CLOSED_LOOP_COLUMNS)):
        head = rows.get("headline", {})
        for name, row in rows.items():
            if name == "headline":
                continue
            for label, vals in row.items():
                column = columns[label]
                if column.paper is None or not vals or not head.get(label):
                    continue
                mine, theirs = _summaries(data, name, column), _summaries(data, "headline", column)
                value = lambda summaries, k: reduce(dict.__getitem__, column.sensitivity.key, summaries[k])
                groups = {}
                for k in mine:
                    code = entry_code(mine[k])
                    if k in theirs and entry_code(theirs[k]) == code:
                        groups.setdefault(code, []).append(k)
                if not groups:
                    continue
                code, common = max(groups.items(), key=lambda g: len(g[1]))
                common = sorted(common, key=int)
                every = [value(theirs, k) for k in sorted(theirs, key=int) if entry_code(theirs[k]) == code]
                out.setdefault(name, {})[label] = effect(
                    [value(theirs, k) for k in common], [value(mine, k) for k in common], column.paper,
                    every) | dict(seeds=len(common), headline_seeds=len(every))
    return out


def chaos_spread(data, claims):
    """``{column label: dict(chaos=[...], seeds=[...])}``: each column's values in the seed the chaos variants ran,
    from the headline and every ``chaos-*`` variant (the same data but for 1e-12), beside its values over the
    seeds: the claims' results ``claims`` (``{seed: results}``) where the column is a claim or reported baseline,
    else the headline's entries. Only columns with at least two chaos values."""
    from ..claims import lookup
    chaos = CHAOS_LEVELS
    out = {}
    for rows, columns in ((table(data), PREDICTION_COLUMNS), (closed_loop_table(data), CLOSED_LOOP_COLUMNS)):
        for label, column in columns.items():
            runs = {n: _summaries(data, n, column) for n in ["headline"] + chaos}
            seeds = sorted(set.intersection(*[set(runs[n]) for n in chaos]) & set(runs["headline"]), key=int) \
                if all(runs[n] for n in chaos) else []
            if not seeds:
                continue
            k = seeds[0]
            values = [reduce(dict.__getitem__, column.sensitivity.key, runs[n][k]) for n in ["headline"] + chaos]
            where = getattr(column, "ours", None) or getattr(column, "report", None)
            over = [lookup(d, where) for d in claims.values()] if where is not None and not callable(where) else []
            over = [v for v in over if v is not None] or rows.get("headline", {}).get(label, [])
            out[label] = dict(chaos=values, seeds=list(over), seed=int(k))
    return out


def perturbed_pairs(data):
    """``{variant: {column label: dict(seeds, plain, perturbed)}}``: each prediction column of the variant a
    twin (a variant with ``perturbs``: ``chaos-1`` for the headline, ``<variant>-chaos-1`` for a variant) perturbs,
    unperturbed and perturbed by the same 1e-12, in each seed both ran by the same code: how far the same tiny change
    of the data moves each training's claims. A twin whose base has not run is left out; two twins of one base are an
    error."""
    out, twin = {}, {}
    rows = table(data)
    for name, v in VARIANTS.items():
        if v.perturbs is None or name not in rows or v.perturbs not in rows:
            continue
        if twin.setdefault(v.perturbs, name) != name:
            raise ValueError(f"{v.perturbs} has two perturbed twins, {twin[v.perturbs]} and {name}: keep one")
        for label, column in PREDICTION_COLUMNS.items():
            mine, theirs = _summaries(data, name, column), _summaries(data, v.perturbs, column)
            common = sorted((k for k in mine if k in theirs and entry_code(mine[k]) == entry_code(theirs[k])), key=int)
            if not common:
                continue
            value = lambda summaries, k: reduce(dict.__getitem__, column.sensitivity.key, summaries[k])
            out.setdefault(v.perturbs, {})[label] = dict(seeds=[int(k) for k in common],
                                                         plain=[value(theirs, k) for k in common],
                                                         perturbed=[value(mine, k) for k in common])
    return out
