"""The report's sections on the sensitivity study (``figures/sensitivity.json``, :mod:`kmpc.study.sensitivity.run`):
the variants' tables and effects, how much of each claim is chaos, and where ensembles pay off.

Only the entries made by the code of the report's pooled seeds are set beside the claims (:func:`current_study`);
where there are none, the whole study is shown, labelled as other code's.
"""
from __future__ import annotations

import json

import numpy as np

from ..claims import lookup
from .variants import (CLOSED_LOOP_COLUMNS, PREDICTION_COLUMNS, VARIANTS, applies_to, chaos_spread, closed_loop_table,
                       effects, entry_code, perturbed_pairs, table, variant_config)



def results_code(results):
    """``{(system, stage): code digest}`` of one seed's results (empty when not recorded)."""
    return {(system, stage): keys["code"] for system, st in (results.get("provenance") or {}).items()
            for stage, keys in st.items()}


def current_study(data, claims):
    """``(data, excluded)``: the sensitivity study's entries made by the claims' code, and how many were not."""
    out, excluded = {}, 0
    ref = results_code(next(iter(claims.values()))) if claims else {}
    for study, block in [("prediction", {k: v for k, v in data.items() if k != "closed_loop"}),
                         ("closed_loop", data.get("closed_loop", {}))]:
        for name, systems in block.items():
            for system, seeds in systems.items():
                for seed, entry in seeds.items():
                    code = entry_code(entry)
                    if code and all(ref.get((system, stage)) == c for stage, c in code):
                        target = out.setdefault("closed_loop", {}) if study == "closed_loop" else out
                        target.setdefault(name, {}).setdefault(system, {})[seed] = entry
                    else:
                        excluded += 1
    return out, excluded


def _cells(row, labels):  # median [min .. max] over seeds, "-" where a claim was not run
    return ["-" if not row[c] else f"{np.median(row[c]):.1f} [{min(row[c]):.1f} .. {max(row[c]):.1f}]" for c in labels]


def check_headline(study, claims):
    """The sensitivity study's headline is the claims' by construction (the same stages): the disagreements (one
    line each) of every seed both have, in a column (prediction or closed loop) that is also a claim or a reported
    baseline; none when they agree."""
    out = []
    columns = [(q, study) for q in PREDICTION_COLUMNS.values()] + \
        [(q, study.get("closed_loop", {})) for q in CLOSED_LOOP_COLUMNS.values()]
    for q, block in columns:
        label, where = q.sensitivity.label, getattr(q, "ours", None) or getattr(q, "report", None)
        if where is None:
            continue
        head = block.get("headline", {}).get(q.sensitivity.system, {})
        for seed, entry in head.items():
            if int(seed) in claims:
                a = lookup(claims[int(seed)], where)
                b = lookup(entry, q.sensitivity.key)
                if a is not None and b is not None and abs(a - b) > 1e-9 * max(1.0, abs(a)):
                    out.append(f"the sensitivity study's headline ({label}, seed {seed}: {b}) differs from the "
                               f"claims' results of the same stages ({a})")
    return out


def _seeds_apart(study, claims):
    """A sentence when the headline row's seeds are not the pooled seeds of the claims (e.g. while a study is made
    seed by seed), so that a reader who sets the two tables side by side knows why their medians differ."""
    head = sorted({int(k) for seeds in study.get("headline", {}).values() for k in seeds})
    pooled = sorted(claims)
    if not head or head == pooled:
        return ""
    return (f" Its headline row holds seeds {', '.join(map(str, head))}, the claims above seeds "
            f"{', '.join(map(str, pooled))}: where the seeds differ, so may the medians.")


def sensitivity_lines(folder, claims=None):
    """The report's sensitivity section from ``folder/sensitivity.json`` (nothing if it is absent): the entries made
    by the code of the pooled seeds ``claims``, or, where there are none, the whole study labelled as other code's."""
    path = folder / "sensitivity.json"
    if not path.exists():
        return []
    data, claims = json.loads(path.read_text()), claims or {}
    current, excluded = current_study(data, claims)
    stale = check_headline(current, claims) if current else []
    if stale:
        return ["", "## Sensitivity: what the claims depend on", "",
                f"**Stale, not shown**: {stale[0]}" + (f" (and {len(stale) - 1} more)" if len(stale) > 1 else "") +
                "; the study or the claims' results are out of date. Run `python -m kmpc sensitivity` (and "
                "`--closed-loop`) on this code to make it again."]
    if current:
        data = current
        made = ("Made by the code of the claims above (its entries' provenance); its headline row is the claims' by "
                "construction (the same stages)." + (f" {excluded} entries made by other code are left out."
                                                      if excluded else "") + _seeds_apart(current, claims))
    else:
        made = ("**Made by other code than the claims above** (its entries record no provenance, or other code's): "
                "shown as that study found it and never pooled with the claims; its headline row is that code's and "
                "differs from the claims table. `python -m kmpc sensitivity` on this code sets it beside them.")
    rows, labels = table(data), list(PREDICTION_COLUMNS)
    lines = ["", "## Sensitivity: what the claims depend on", "",
             "Each variant changes one of our choices (`kmpc.study.sensitivity.variants.VARIANTS`); median over the "
             "seeds run and the range in brackets. Written by `python -m kmpc sensitivity`.", "", made, ""]
    if rows:
        lines += ["| variant | what it tests | " + " | ".join(labels) + " | seeds |",
                  "|---|---|" + "---|" * len(labels) + "---|"]
    for name in [v for v in VARIANTS if v in rows]:
        n = max((len(v) for v in rows[name].values()), default=0)
        lines.append(f"| {name} | {VARIANTS[name].hypothesis} | " + " | ".join(_cells(rows[name], labels)) + f" | {n} |")
    cl = closed_loop_table(data)
    if cl:
        labels = [c for c in CLOSED_LOOP_COLUMNS if any(cl[n][c] for n in cl)]
        lines += ["", "Closed loop (`python -m kmpc sensitivity --closed-loop`): every controller's closed-loop study "
                  "under the variant; F3's yes/no claim as 1 (holds) or 0.", "",
                  "| variant | " + " | ".join(labels) + " | seeds |", "|---|" + "---|" * len(labels) + "---|"]
        for name in [v for v in VARIANTS if v in cl]:
            n = max((len(v) for v in cl[name].values()), default=0)
            lines.append(f"| {name} | " + " | ".join(_cells(cl[name], labels)) + f" | {n} |")
    return lines + effect_lines(data) + chaos_lines(data, claims) + mismatch_lines(data)


def headroom_pct(room_pct, nominal_gap_pct):
    """The most an ensemble could gain below the single KNODE-MPCs, were it as good as MPC on the true model: how
    far true-model MPC's median lies below the singles', in % of the singles'. With T, N, S the medians of
    true-model, nominal and single KNODE-MPCs, room = (S - T) / (N - T) and gap = N / T - 1 (the stored
    ``*_room_pct`` and ``*_nominal_gap_pct``), so (S - T) / S = room gap / (1 + room gap); 100 where true-model MPC
    settles exactly (no gap stored)."""
    if nominal_gap_pct is None:
        return 100.0
    rg = room_pct / 100 * nominal_gap_pct / 100
    return 100 * rg / (1 + rg)


def mismatch_level(system, name):
    """``(size, label)`` of the plant-model mismatch of case study ``system`` under variant ``name`` (its case's
    ``mismatch_level``: the pendulum's true mass against its nominal one, the quadrotor's unknown drag against the
    headline's)."""
    from ...cases import case  # torch and CasADi: only where a table needs a case study
    headline = case(system).config
    return case(system).mismatch_level(variant_config(headline, VARIANTS[name]).plant, headline)


def mismatch_rows(data):
    """``[(system, variant, level, what, seeds, {"headroom", "room", "equal", "different": [value per seed]})]`` of
    the headline and the mismatch variants' closed-loop entries that measure the room (each case's
    ``mismatch_metrics``), each system's levels from the smallest mismatch to the largest; ``level`` is
    :func:`mismatch_level`'s label."""
    closed = data.get("closed_loop", {})
    if not closed:
        return []
    from ...cases import case
    from ...systems import SYSTEMS
    names = ["headline"] + [n for n, v in VARIANTS.items() if v.group == "mismatch"]
    rows = []
    for system in SYSTEMS:
        levels = {n: mismatch_level(system, n) for n in names
                  if system in applies_to(VARIANTS[n]) and system in closed.get(n, {})}
        for name in sorted(levels, key=lambda n: levels[n][0]):
            for what, kind, equal, different in case(system).mismatch_metrics:   # each over the seeds measuring its room
                per = [e for k, e in sorted(closed[name][system].items(), key=lambda ke: int(ke[0]))
                       if e.get(f"{kind}_room_pct") is not None]
                if not per:
                    continue
                rows.append((system, name, levels[name][1], what, len(per), dict(
                    headroom=[headroom_pct(e[f"{kind}_room_pct"], e.get(f"{kind}_nominal_gap_pct")) for e in per],
                    room=[e[f"{kind}_room_pct"] for e in per], equal=[e[equal] for e in per],
                    different=[e[different] for e in per])))
    return rows


def mismatch_lines(data):
    """Where ensembles pay off: for each level of plant-model mismatch, the room the single KNODE-MPCs leave to
    true-model MPC beside the ensembles' reductions (median [range] over seeds)."""
    rows = mismatch_rows(data)
    if not rows:
        return []
    cell = lambda v: f"{np.median(v):.1f} [{min(v):.1f} .. {max(v):.1f}]"
    lines = ["", "## Where ensembles pay off: the room single models leave", "",
             "The plant-model mismatch swept (`mismatch` variants: the quadrotor's unknown drag times 3 and 10, the "
             "pendulum's true mass), everything retrained. For each level: the *headroom*, how far MPC on the true "
             "model lies below the single KNODE-MPCs (pooled), in % of the singles, the most an ensemble could gain "
             "by being as good as MPC on the true model; the *room*, the share of nominal MPC's excess over "
             "true-model MPC that the single KNODE-MPCs still leave; and how far each ensemble lies below the single "
             "KNODE-MPCs (F3's and F4's metrics). Medians over each study's runs; median [range] over seeds, in %.",
             "", "| system | variant | mismatch | metric | headroom | room | Equal below singles "
             "| Different below singles | seeds |", "|---|---|---|---|---|---|---|---|---|"]
    for system, name, level, what, n, values in rows:
        lines.append(f"| {system} | {name} | {level} | {what} | " + " | ".join(cell(v) for v in values.values())
                     + f" | {n} |")
    return lines


def chaos_lines(data, claims):
    """How much of each claim is the training process itself: its spread over retrainings of one seed on data
    perturbed by 1e-12 beside its spread over the seeds (:func:`kmpc.study.sensitivity.variants.chaos_spread`)."""
    spread = chaos_spread(data, claims)
    if not spread:
        return perturbed_lines(data)
    lines = ["", "## How much is chaos", "",
             "One seed retrained on its own data perturbed by 1e-12 .. 5e-12 (the `chaos-*` variants) beside the same seed "
             "unperturbed: the spread of a claim over these retrainings is the training process's own noise; beside it "
             "the spread over the seeds. A ratio near 1: the seed changes a claim no more than a perturbation at the "
             "last digits does.", "",
             "| claim | seed | over the retrainings: range (sd) | over the seeds: range (sd) | sd ratio | retrainings | seeds |",
             "|---|---|---|---|---|---|---|"]
    cell = lambda v: f"{min(v):.1f} .. {max(v):.1f} ({np.std(v, ddof=1):.1f})" if len(v) > 1 else "-"
    for label, s in spread.items():
        ratio = (f"{np.std(s['chaos'], ddof=1) / np.std(s['seeds'], ddof=1):.2f}"
                 if len(s["seeds"]) > 1 and np.std(s["seeds"]) > 0 else "-")
        lines.append(f"| {label} | {s['seed']} | {cell(s['chaos'])} | {cell(s['seeds'])} | {ratio} | "
                     f"{len(s['chaos'])} | {len(s['seeds'])} |")
    return lines + perturbed_lines(data)


def perturbed_lines(data):
    """The same perturbation of the data (chaos-1's 1e-12) under other trainings (:func:`perturbed_pairs`): is
    each training chaotic, or only the headline's?"""
    pairs = perturbed_pairs(data)
    if set(pairs) <= {"headline"}:
        return []
    lines = ["", "### The same perturbation under other trainings", "",
             "Chaos-1's perturbation (1e-12 times the same noise draws) under each training that has a perturbed twin "
             "(`chaos-1` for the headline, `<variant>-chaos-1` for a variant): each column unperturbed, perturbed, and "
             "the change, in the seeds both ran.", "",
             "| training | column | seed | unperturbed | perturbed | change |", "|---|---|---|---|---|---|"]
    for name, columns in pairs.items():
        for label, p in columns.items():
            for k, a, b in zip(p["seeds"], p["plain"], p["perturbed"]):
                lines.append(f"| {name} | {label} | {k} | {a:.2f} | {b:.2f} | {b - a:+.3g} |")
    return lines


def effect_lines(data):
    eff = effects(data)
    eff = {n: e for n, e in eff.items() if VARIANTS[n].group != "chaos"}  # the chaos variants: their own section
    if not eff:
        return []
    lines = ["", "What each variant does to the claims with a paper value (`kmpc.study.sensitivity.variants.effect`), "
             "judged against the headline's interval: the variant's median over its seeds beside the headline's 95 % "
             "interval for a median of as many seeds (seeds drawn with replacement from the headline's own), which is "
             "where a change of seed alone puts it. Inside: 'no effect found'. Outside: 'closes the gap' "
             "(within half the headline's distance of the paper's value), 'partly' (towards it by less), "
             "'past the paper' (beyond it by more than half that distance), 'away from the paper'; 'no gap; the "
             "variant moves it': the headline's interval holds the paper's value and the variant leaves it. The "
             "change: the median paired change over the seeds both ran.", "",
             "| variant | claim | variant (median) | change | headline's interval | effect | seeds |",
             "|---|---|---|---|---|---|---|"]
    for name in [v for v in VARIANTS if v in eff]:
        for claim, e in eff[name].items():
            band = f"{e['band'][0]:.1f} .. {e['band'][1]:.1f}" if e["band"] else "-"
            lines.append(f"| {name} | {claim} | {e['median']:.1f} | {e['shift']:+.1f} | {band} | {e['verdict']} | {e['seeds']} |")
    return lines
