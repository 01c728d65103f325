"""``python -m kmpc sensitivity``: what the paper's numbers depend on, the claims under named variants.

A variant (:data:`kmpc.study.sensitivity.variants.VARIANTS`) is a config passed down: ``make_system(name,
variant_config(case, variant))`` goes to the stages, whose cache keys digest it, so a variant
recomputes exactly the stages it changes (a weights variant reuses the trained ensemble, a training
variant the data) and never overwrites the headline's entries. :func:`run` evaluates the prediction
claims (F1, F2) of each (variant, system, seed) as an independent task (local processes or a Dask
cluster, :mod:`kmpc.study.cluster`), :func:`run_closed_loop` the closed-loop claims (F3, F4); both
merge them into ``figures/sensitivity.json``, which ``python -m kmpc report`` puts in REPORT.md. Every entry
records the provenance of its stages (:func:`kmpc.study.stages.provenance`).
"""
from __future__ import annotations

import json
import os

import numpy as np
import torch

from ... import metrics
from ...cases import case
from ...profiles import ROOT, STUDY_VAR, get_profile
from ...results import clean, write_atomic
from ...systems import SYSTEMS as PAPER_SYSTEMS
from ...systems import make_system
from .. import stages
from ..cluster import run_tasks
from ..report import figures_dir, write_report
from .variants import PREDICTION_VARIANTS, VARIANTS, applies_to, check_known, controller_only, variant_config

SYSTEMS = tuple(PAPER_SYSTEMS)  # the paper's case studies, in order
PREDICTION_STAGES = ("data", "ensemble", "weights", "test")  # what the prediction study reads


def variant_system(system_name, name):
    """The case study ``system_name`` under the variant ``name``: a System with the variant's config."""
    return make_system(system_name, variant_config(make_system(system_name).config, VARIANTS[name]))


def _task(args):
    """One (variant, system, seed): the prediction study's summaries under the variant's settings."""
    name, system_name, profile_name, seed = args
    torch.set_num_threads(1)
    system, prof = variant_system(system_name, name), get_profile(profile_name, seed)
    study = stages.prediction_study(system, prof, processes=1)  # the tasks fill the cores already
    return name, system_name, seed, {k: study[k] for k in ("summary_one_step", "summary_n_step")} | dict(
        provenance=stages.provenance(system, prof, PREDICTION_STAGES))


def check_code_unchanged():
    """Stop before storing an entry if kmpc's code on disk is no longer the code this command started with (an edit
    while it ran): the entry's record would name code that did not make it, or not all of it."""
    changed = stages.code_changed()
    if changed:
        raise SystemExit(f"sensitivity: the code of stages {', '.join(changed)} changed on disk while this command ran. "
                         "The entries stored so far were made by the code it started with, and record it; nothing more "
                         "is stored. Run the command again: it keeps those and makes the rest with the new code")


def _merge(path, add):
    """Read ``path`` now (another study may have written it), ``add(data)``, write it whole."""
    data = json.loads(path.read_text()) if path.exists() else {}
    add(data)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(data, indent=1, sort_keys=True))
    return data


def _stored(path):
    return json.loads(path.read_text()) if path.exists() else {}


def _done(entry, made):
    """Whether a stored ``entry`` of the study was made by the code, parameters and data of provenance ``made``."""
    return isinstance(entry, dict) and entry.get("provenance") == clean(made)


def missing_entries(published, candidate):
    """Each entry of the sensitivity study at path ``published`` (prediction and closed-loop, by variant, system
    and seed) that the one at ``candidate`` does not hold made by this code and these parameters, as text."""
    pub, new = _stored(published), _stored(candidate)
    out = []
    for v, per_system in sorted(pub.items()):
        if v == "closed_loop" or not isinstance(per_system, dict):
            continue
        for s, per_seed in sorted(per_system.items()):
            for k in sorted(per_seed, key=int):
                if v not in VARIANTS:
                    out.append(f"sensitivity {v}: not a variant of this code")
                    break
                made = stages.provenance(variant_system(s, v), get_profile("paper", int(k)), PREDICTION_STAGES)
                if not _done(new.get(v, {}).get(s, {}).get(k), made):
                    out.append(f"sensitivity {v}, {s}, seed {k}")
    for v, per_system in sorted(pub.get("closed_loop", {}).items()):
        for s, per_seed in sorted(per_system.items()):
            for k in sorted(per_seed, key=int):
                made = closed_loop_provenance(v, s, get_profile("paper", int(k))) if v in VARIANTS else None
                if made is None or not _done(new.get("closed_loop", {}).get(v, {}).get(s, {}).get(k), made):
                    out.append(f"sensitivity --closed-loop {v}, {s}, seed {k}")
    return out


def run(variants, seeds, profile_name="paper", processes=2, scheduler=None, path=None, fresh=False):
    """Run every (variant, system, seed) and merge the summaries into ``path`` (default
    ``figures/sensitivity.json`` for the paper profile); returns the merged results. An entry stored there by
    this code and these parameters is kept, not run again, unless ``fresh``; one of other code is replaced."""
    check_known(variants)
    controller_variants = [v for v in variants if v not in PREDICTION_VARIANTS]
    if controller_variants:
        raise ValueError(f"variants {controller_variants} change only the controller, not the predictions: "
                         "run them with --closed-loop")
    path = path or get_profile(profile_name, 0).out_dir / "sensitivity.json"
    stored, tasks = _stored(path), []
    for v, s, k in [(v, s, k) for v in variants for s in applies_to(VARIANTS[v]) for k in seeds]:
        made = stages.provenance(variant_system(s, v), get_profile(profile_name, k), PREDICTION_STAGES)
        if not fresh and _done(stored.get(v, {}).get(s, {}).get(str(k)), made):
            print(f"sensitivity: {v}, {s}, seed {k}: stored, made by this code; kept (--fresh runs it again)")
        else:
            tasks.append((v, s, profile_name, k))

    def store(result):  # each entry as its task ends: an interrupted run keeps what it finished
        name, system_name, seed, summary = result
        check_code_unchanged()

        def add(data):
            data.setdefault(name, {}).setdefault(system_name, {})[str(seed)] = clean(summary)
        _merge(path, add)
    if tasks:
        run_tasks(_task, tasks, processes, "sensitivity", scheduler, each=store)
    return _stored(path)


def closed_loop_summary(system, runs):
    """The closed-loop claims' numbers from ``runs`` (:func:`kmpc.study.stages.closed_loop_runs` on
    ``system``), computed as notebooks 04 (F3) and 06 (F4) compute them (the case's ``closed_loop_measures``), with
    the room each measure leaves (:func:`room`) and the solver's record: failed steps, steps handed to IPOPT (where
    the runs record them), the median over controllers of each one's median solve time, the slowest controller's
    p99 and the worst solve."""
    singles = metrics.single_names(runs)
    solver = metrics.solver_summary(runs, system.mpc_dt)
    out = dict(fallbacks=sum(v["fallbacks"] for v in solver.values()),
               median_solve_ms=float(np.median([v["median_solve_ms"] for v in solver.values()])),
               p99_solve_ms=max(v["p99_solve_ms"] for v in solver.values()),
               worst_solve_ms=max(v["worst_solve_ms"] for v in solver.values()))
    if all("second_opinions" in v for v in solver.values()):
        out["second_opinions"] = sum(v["second_opinions"] for v in solver.values())
    measured, numbers = case(system.name).closed_loop_measures(system, runs, singles)
    out.update(numbers)
    for kind, values in measured.items():
        out.update(room(values, singles, kind))
    return out


def room(values, singles, kind):
    """The room learning leaves, from ``values = {controller: (n_runs,)}`` of one metric (lower is better):
    ``{kind}_room_pct``, the share of nominal MPC's excess over true-model MPC (medians) that the single
    KNODE-MPCs (pooled) still leave, and ``{kind}_nominal_gap_pct``, nominal MPC's median above true-model MPC's
    in % of the latter (what there is to learn; None where true-model MPC settles exactly); the room is None where
    nominal MPC is as good as true-model MPC (nothing to learn); empty without a nominal and a true-model MPC."""
    if "true" not in values or "nominal" not in values:
        return {}
    true, nominal = float(np.median(values["true"])), float(np.median(values["nominal"]))
    singles_ = float(np.median(metrics.pool(values, singles)))
    return {f"{kind}_room_pct": 100 * (singles_ - true) / (nominal - true) if nominal != true else None,
            f"{kind}_nominal_gap_pct": 100 * (nominal / true - 1) if true > 0 else None}


def closed_loop_provenance(name, system_name, prof):
    """The provenance of variant ``name``'s closed-loop study of ``system_name`` under ``prof``: its own stages, and
    for a controller-only variant the headline's trained models' stages."""
    made = stages.provenance(variant_system(system_name, name), prof)
    if controller_only(VARIANTS[name]):
        made |= stages.provenance(make_system(system_name), prof, PREDICTION_STAGES)
    return made


def run_closed_loop(variants, seeds, systems=SYSTEMS, profile_name="paper", processes=2, scheduler=None, path=None,
                    fresh=False):
    """The closed-loop claims of each (variant, system, seed), one after another, each study's runs as
    tasks (:func:`kmpc.study.stages.closed_loop_runs`); merged into ``path`` under ``"closed_loop"``. An entry
    stored by this code and these parameters is kept unless ``fresh``."""
    check_known(variants)
    path = path or get_profile(profile_name, 0).out_dir / "sensitivity.json"
    for name in variants:
        for system_name in [s for s in systems if s in applies_to(VARIANTS[name])]:
            for seed in seeds:
                prof, system = get_profile(profile_name, seed), variant_system(system_name, name)
                made = closed_loop_provenance(name, system_name, prof)
                stored = _stored(path).get("closed_loop", {}).get(name, {}).get(system_name, {}).get(str(seed))
                if not fresh and _done(stored, made):
                    print(f"sensitivity --closed-loop: {name}, {system_name}, seed {seed}: stored, made by this code; "
                          "kept (--fresh runs it again)")
                    continue
                # only the controller changes: the headline's trained models (the MPC settings are also
                # read by the data stage, whose nominal MPC must stay the headline's)
                models = stages.prediction_models(make_system(system_name), prof) \
                    if controller_only(VARIANTS[name]) else None
                runs = stages.closed_loop_runs(system, profile=prof, processes=processes, scheduler=scheduler,
                                               models=models)
                summary = clean(closed_loop_summary(system, runs) | dict(provenance=made))
                check_code_unchanged()

                def add(data):
                    per_seed = data.setdefault("closed_loop", {}).setdefault(name, {}).setdefault(system_name, {})
                    per_seed[str(seed)] = summary
                _merge(path, add)
    return json.loads(path.read_text())


# ---------------- the command ----------------

def add_parser(subparsers):
    v = subparsers.add_parser("sensitivity", help="the paper's claims under named variants of our choices "
                                                  "(prediction; --closed-loop)")
    v.add_argument("--variants", nargs="+", default=["headline"], metavar="NAME",
                   help="variants of kmpc.study.sensitivity.variants.VARIANTS (default: headline); 'all': every one "
                        "that changes the trained models (with --closed-loop: every one)")
    v.add_argument("--seeds", type=int, default=3, help="number of seeds (default 3)")
    v.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    v.add_argument("--closed-loop", action="store_true",
                   help="the closed-loop claims (F3, F4) instead: every controller's closed-loop study under the variant")
    v.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=list(SYSTEMS),
                   help="with --closed-loop: the case studies (default both)")
    v.add_argument("--scheduler", metavar="ADDRESS", help="a Dask scheduler (tcp://HOST:8786); default 2 local processes")
    v.add_argument("--fresh", action="store_true",
                   help="run also the entries figures/sensitivity.json holds from this code (else kept: a run resumes)")
    v.add_argument("--next", action="store_true",
                   help="into the next study (figures/next/sensitivity.json; see reproduce --next)")
    v.set_defaults(main=main)


def main(args):
    """Run the named variants' prediction claims (or, with --closed-loop, the closed-loop claims) over seeds,
    merge them into figures/sensitivity.json, rewrite the report."""
    if args.next:
        os.environ[STUDY_VAR] = "next"
    if args.variants == ["all"]:
        names = list(VARIANTS) if args.closed_loop else PREDICTION_VARIANTS
    else:
        names = args.variants
    if args.systems != list(SYSTEMS) and not args.closed_loop:
        raise SystemExit("python -m kmpc: --systems applies to --closed-loop only (a prediction variant runs "
                         "the systems it names)")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    try:
        if args.closed_loop:
            run_closed_loop(names, seeds, args.systems, "paper", scheduler=args.scheduler, fresh=args.fresh)
        else:
            run(names, seeds, "paper", scheduler=args.scheduler, fresh=args.fresh)
    except ValueError as err:
        raise SystemExit(f"python -m kmpc: {err}") from None
    print(f"report: {write_report(figures_dir(ROOT))}")
