"""``python -m kmpc report``: every claim of the paper beside ours, over seeds, with a verdict.

Reads the committed results (``figures/results.json`` for seed 0, ``figures/seeds/seed<k>/results.json``
for the others) and writes ``figures/REPORT.md``; ``figures/`` follows the output root (:func:`figures_dir`).
Nothing in the report is typed by hand: a test checks that the committed file is what :func:`render` makes from
the committed results.

Verdicts. A *number* (a reduction or a share, in %) agrees in direction when our median over the
seeds lies on the same side of the no-effect value as the paper's (a median exactly at it disagrees) (0 % for a reduction, 50 % for a share of runs); it agrees
in size too when the paper's value lies inside our range over the seeds widened by a quarter of the
paper's value. A *yes/no* claim agrees when it holds in every seed, partly when in some.
"""
from __future__ import annotations

import json

import numpy as np

from .paper_claims import CLAIMS
from .profiles import PROFILES, ROOT, output_root
from .metrics import ensembles_below_singles
from .stats import binomial_two_sided_p, bootstrap_reduction, reduction_pct, wilson_interval


def figures_dir(root=None):
    """The paper profile's ``figures/`` folder under ``root`` (default: the output root, so staged kernels read
    and write their staging copy)."""
    return PROFILES["paper"].output_dir(output_root() if root is None else root)


def load_results(folder=None):
    """``{seed: results}`` from the results files in ``folder`` (default :func:`figures_dir`; paper profile only)."""
    folder = figures_dir() if folder is None else folder
    out = {}
    for path in [folder / "results.json", *sorted((folder / "seeds").glob("seed*/results.json"))]:
        if path.exists():
            d = json.loads(path.read_text())
            if d.get("profile") == "paper":
                out[int(d["seed"])] = d
    return dict(sorted(out.items()))


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _value(d, where):
    """Our value in one seed's results: ``where`` is a path of keys, or a function of the results."""
    return where(d) if callable(where) else _get(d, *where)


def _f4_single_case(d):
    sc = _get(d, "F4_cl_quad", "single_case")
    return None if sc is None else ensembles_below_singles(sc)


# (claim key, figure, what is claimed, kind, where ours is in one seed's results: a key path or a function)
ROWS = [
    ("F1_equal_vs_individual_median_reduction_pct", "F1 stats_pen", "one-step MSE: median of Equal below the single models' median, by",
     "reduction", ("F1_stats_pen", "one_step", "equal_reduction_pct")),
    ("F1_different_vs_individual_median_reduction_pct", "F1 stats_pen", "one-step MSE: median of Different below the single models' median, by",
     "reduction", ("F1_stats_pen", "one_step", "different_reduction_pct")),
    ("F2_different_beats_equal_share_pct", "F2 stats_quad", "one-step MSE: share of test runs where Different beats Equal",
     "share", ("F2_stats_quad", "one_step", "different_beats_equal_pct")),
    ("F2_equal_beats_average_share_pct", "F2 stats_quad", "one-step MSE: share of test runs where Equal beats the average model",
     "share", ("F2_stats_quad", "one_step", "equal_beats_average_pct")),
    ("F2_different_beats_average_share_pct", "F2 stats_quad", "one-step MSE: share of test runs where Different beats the average model",
     "share", ("F2_stats_quad", "one_step", "different_beats_average_pct")),
    ("F3_ensembles_lower_median", "F3 cl_plots", "both ensembles: smaller median steady-state error than the single models",
     "yes/no", ("F3_cl_plots", "verdict", "ensembles_lower_median")),
    ("F3_ensembles_lower_spread", "F3 cl_plots", "both ensembles: narrower min-max band of steady-state error",
     "yes/no", ("F3_cl_plots", "verdict", "ensembles_lower_spread")),
    ("F4_position_mse_reduction_equal_pct", "F4 cl_quad", "position MSE: median of Equal below KNODE-MPC's, by",
     "reduction", ("F4_cl_quad", "position_reduction_equal_pct")),
    ("F4_position_mse_reduction_different_pct", "F4 cl_quad", "position MSE: median of Different below KNODE-MPC's, by",
     "reduction", ("F4_cl_quad", "position_reduction_different_pct")),
    ("F4_velocity_mse_reduction_equal_pct", "F4 cl_quad", "velocity MSE: median of Equal below KNODE-MPC's, by",
     "reduction", ("F4_cl_quad", "velocity_reduction_equal_pct")),
    ("F4_velocity_mse_reduction_different_pct", "F4 cl_quad", "velocity MSE: median of Different below KNODE-MPC's, by",
     "reduction", ("F4_cl_quad", "velocity_reduction_different_pct")),
    ("F4_single_case_ensembles_below_singles", "F4 cl_quad", "one test case: both ensembles' position MSE below every single model's",
     "yes/no", _f4_single_case),
]

# baselines the paper does not report; ours only, no verdict
BASELINES = [
    ("F1 stats_pen", "one-step MSE: share of runs where Different beats Equal (pendulum) [%]",
     ("F1_stats_pen", "one_step", "different_beats_equal_pct")),
    ("F1 stats_pen", "MSE over the MPC horizon: median of Equal below the single models' [%]",
     ("F1_stats_pen", "n_step", "equal_reduction_pct")),
    ("F1 stats_pen", "MSE over the MPC horizon: median of Different below the single models' [%]",
     ("F1_stats_pen", "n_step", "different_reduction_pct")),
    ("F2 stats_quad", "MSE over the MPC horizon: share of runs where Different beats Equal [%]",
     ("F2_stats_quad", "n_step", "different_beats_equal_pct")),
    ("F3 cl_plots", "learned models (all three schemes) settle closer than nominal MPC (yes/no)",
     ("F3_cl_plots", "verdict", "learned_beats_nominal")),
    ("F4 cl_quad", "the disturbance matters: median position MSE, nominal MPC / true-model MPC",
     ("F4_cl_quad", "disturbance_ratio_nominal_over_true")),
]


def verdict(kind, paper, ours):
    """Verdict of one claim from our per-seed values (``None`` where a seed lacks the number)."""
    vals = [v for v in ours if v is not None]
    if not vals:
        return "not run"
    if kind == "yes/no":
        held = sum(bool(v) == bool(paper) for v in vals)
        return "agrees" if held == len(vals) else ("disagrees" if held == 0 else f"agrees in {held} of {len(vals)} seeds")
    neutral = 0.0 if kind == "reduction" else 50.0
    med = float(np.median(vals))
    if np.sign(med - neutral) != np.sign(paper - neutral):
        return "disagrees"
    slack = 0.25 * abs(paper)
    if min(vals) - slack <= paper <= max(vals) + slack:
        return "agrees in direction and size"
    return "agrees in direction only"


def _fmt(kind, vals):
    vals = [v for v in vals if v is not None]
    if not vals:
        return "not run", "-"
    if kind == "yes/no":
        return ("yes" if all(vals) else "no" if not any(vals) else f"yes in {sum(map(bool, vals))}/{len(vals)}"), "-"
    if isinstance(vals[0], bool):
        return ("yes" if all(vals) else "no" if not any(vals) else f"yes in {sum(vals)}/{len(vals)}"), "-"
    med = float(np.median(vals))
    rng = f"{min(vals):.1f} .. {max(vals):.1f}" if len(vals) > 1 else "(one seed)"
    return f"{med:.1f}", rng


def render(results, folder=None):
    """The report's Markdown text from ``{seed: results}`` (and ``folder``'s sensitivity study, default
    :func:`figures_dir`)."""
    seeds = list(results)
    lines = ["# Reproduction report: Chee, Hsieh, Matni (L4DC 2023), KNODE ensembles for MPC", "",
             "Generated by `python -m kmpc report` from the committed results of the `paper` profile; do not edit.",
             f"Seeds: {', '.join(map(str, seeds)) or 'none'}. Ours: median over the seeds, and the range (min .. max).", ""]
    lines += ["## The paper's claims", "",
              "| figure | claim | paper | ours (median) | ours (range) | seeds | verdict |", "|---|---|---|---|---|---|---|"]
    for key, fig, text, kind, get in ROWS:
        ours = [_value(results[s], get) for s in seeds]
        paper = CLAIMS[key]
        p = ("yes" if paper else "no") if kind == "yes/no" else f"{paper:.1f}"
        med, rng = _fmt(kind, ours)
        n = sum(v is not None for v in ours)
        unit = " %" if kind != "yes/no" else ""
        lines.append(f"| {fig} | {text}{unit and ' [%]'} | {p} | {med} | {rng} | {n} | {verdict(kind, paper, ours)} |")
    lines += ["", "Verdict rules: a number agrees in direction when our median lies on the paper's side of no effect (0 % for a",
              "reduction, 50 % for a share of runs) and in size when the paper's value lies within our range over",
              "the seeds widened by a quarter of the paper's value; a yes/no claim agrees when it holds in every seed.", ""]
    lines += ["## Verdicts with their statistics", "",
              "Ours pooled over the seeds' test runs, with a 95 % interval (Wilson for a share of runs, bootstrap over "
              "runs for a reduction of medians); the paper's own noise where its n = 30 runs allow it.", "",
              "| figure | claim | paper | the paper's own noise | ours (pooled) | ours, 95 % interval |",
              "|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join(r) + " |" for r in statistics_rows(results)]
    lines += ["", "## Our baselines (the paper does not report them)", "", "| figure | quantity | ours (median) | ours (range) | seeds |",
              "|---|---|---|---|---|"]
    for fig, text, get in BASELINES:
        ours = [_value(results[s], get) for s in seeds]
        kind = "yes/no" if any(isinstance(v, bool) for v in ours) else "number"
        med, rng = _fmt(kind, ours)
        lines.append(f"| {fig} | {text} | {med} | {rng} | {sum(v is not None for v in ours)} |")
    lines += ["", "## Solver statistics (closed loop, per controller)", "",
              "| seed | study | controller | MPC steps | failed steps (fallback used) | terminal slack active [%] | median solve [ms] | p99 solve [ms] | worst solve [ms] | slower than the MPC period [%] |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for s in seeds:
        for study, table in [("F3 pendulum", _get(results[s], "F3_cl_plots", "steady_state")),
                             ("F4 quadrotor", _get(results[s], "F4_cl_quad", "solver"))]:
            for name, row in (table or {}).items():
                if "mpc_steps" in row:
                    p99 = f"{row['p99_solve_ms']:.1f}" if "p99_solve_ms" in row else "not recorded"
                    over = f"{row['over_period_pct']:.1f}" if "over_period_pct" in row else "not recorded"
                    lines.append(f"| {s} | {study} | {name} | {row['mpc_steps']} | {row['fallbacks']} | {row['slack_active_pct']:.1f} | "
                                 f"{row['median_solve_ms']:.1f} | {p99} | {row['worst_solve_ms']:.0f} | {over} |")
    lines += ["", "## Runs", "", "| seed | profile | wall time | notebooks | casadi | torch | control | numpy | python |",
              "|---|---|---|---|---|---|---|---|---|"]
    for s in seeds:
        d = results[s]
        run = d.get("run") or d.get("run_partial") or {}
        wall = f"{run['total_seconds'] / 60:.1f} min" if "total_seconds" in run else "not recorded"
        if "note" in run:
            wall += f" ({run['note']})"
        nbs = ", ".join(k[:2] for k in run.get("notebook_seconds", {})) or "-"
        v = d.get("versions", {})
        lines.append(f"| {s} | {d.get('profile')} | {wall} | {nbs} | {v.get('casadi')} | {v.get('torch')} | {v.get('control')} | "
                     f"{v.get('numpy')} | {v.get('python')} |")
    lines += sensitivity_lines(figures_dir() if folder is None else folder)
    return "\n".join(lines) + "\n"


# ---------------- verdicts with their statistics, and the sensitivity study ----------------

def _per_run(d, where):
    table = _get(d, *where)
    return table if isinstance(table, dict) else None


def statistics_rows(results):
    """Per claim: ours pooled over the seeds' test runs with its 95 % interval, and what the paper's
    own n = 30 runs allow (a share: is it distinguishable from a coin flip?)."""
    rows = []
    wins = n = 0
    for d in results.values():
        t = _per_run(d, ("F2_stats_quad", "per_trajectory_one_step"))
        if t and "EnKNODE Different" in t:
            a, b = np.asarray(t["EnKNODE Different"], float), np.asarray(t["EnKNODE Equal"], float)
            wins, n = wins + int(np.sum(a < b)), n + a.size
    if n:
        paper = CLAIMS["F2_different_beats_equal_share_pct"]
        k = int(round(paper / 100 * 30))
        p = binomial_two_sided_p(k, 30)
        noise = (f"{k}/30 runs; two-sided binomial p = {p:.2f} against 50 %: "
                 + ("within its own sampling noise of no effect" if p > 0.05 else "distinguishable from a coin flip"))
        lo, hi = wilson_interval(wins, n)
        rows.append(("F2 stats_quad", "one-step MSE: share of test runs where Different beats Equal [%]", f"{paper:.1f}",
                     noise, f"{100 * wins / n:.1f} ({wins}/{n})", f"{lo:.1f} .. {hi:.1f}"))
    for fig, text, where, name, key in [
            ("F1 stats_pen", "one-step MSE: median of Equal below the single models' [%]",
             ("F1_stats_pen", "per_trajectory_one_step"), "EnKNODE Equal", "F1_equal_vs_individual_median_reduction_pct"),
            ("F1 stats_pen", "one-step MSE: median of Different below the single models' [%]",
             ("F1_stats_pen", "per_trajectory_one_step"), "EnKNODE Different", "F1_different_vs_individual_median_reduction_pct"),
            ("F4 cl_quad", "position MSE: median of Equal below KNODE-MPC's [%]", ("F4_cl_quad", "position_mse"),
             "EnKNODE Equal", "F4_position_mse_reduction_equal_pct"),
            ("F4 cl_quad", "velocity MSE: median of Equal below KNODE-MPC's [%]", ("F4_cl_quad", "velocity_mse"),
             "EnKNODE Equal", "F4_velocity_mse_reduction_equal_pct")]:
        singles, ens = [], []
        for d in results.values():
            t = _per_run(d, where)
            if t and name in t:
                singles.append(np.stack([np.asarray(v, float) for k_, v in t.items() if k_.startswith("KNODE")]))
                ens.append(np.asarray(t[name], float))
        if ens:
            S, E = np.concatenate(singles, axis=1), np.concatenate(ens)
            lo, hi = bootstrap_reduction(S, E)
            rows.append((fig, text, f"{CLAIMS[key]:.1f}", "not computable (the paper gives no per-run values)",
                         f"{reduction_pct(S, E):.1f} ({E.size} runs)", f"{lo:.1f} .. {hi:.1f}"))
    return rows


def sensitivity_lines(folder):
    """The report's sensitivity section from ``folder/sensitivity.json`` (nothing if it is absent)."""
    path = folder / "sensitivity.json"
    if not path.exists():
        return []
    from .sensitivity import CLAIMS as S_CLAIMS, CLOSED_LOOP_CLAIMS, VARIANTS, closed_loop_table, effects, table
    data = json.loads(path.read_text())
    rows = table(data)
    claims = list(S_CLAIMS)

    def cells(row, claims):  # median [min .. max] over seeds, "-" where a claim was not run
        return ["-" if not row[c] else f"{np.median(row[c]):.1f} [{min(row[c]):.1f} .. {max(row[c]):.1f}]"
                for c in claims]
    lines = ["", "## Sensitivity: what the claims depend on", "",
             "Each variant changes one of our choices (`kmpc.sensitivity.VARIANTS`); median over the seeds run and the "
             "range in brackets. Written by `python -m kmpc sensitivity`.", ""]
    if rows:
        lines += ["| variant | what it tests | " + " | ".join(claims) + " | seeds |",
                  "|---|---|" + "---|" * len(claims) + "---|"]
    for name in [v for v in VARIANTS if v in rows]:
        n = max((len(v) for v in rows[name].values()), default=0)
        lines.append(f"| {name} | {VARIANTS[name].hypothesis} | " + " | ".join(cells(rows[name], claims)) + f" | {n} |")
    cl = closed_loop_table(data)
    if cl:
        claims = [c for c in CLOSED_LOOP_CLAIMS if any(cl[n][c] for n in cl)]
        lines += ["", "Closed loop (`python -m kmpc sensitivity --closed-loop`): every controller's closed-loop study "
                  "under the variant; F3's yes/no claim as 1 (holds) or 0.", "",
                  "| variant | " + " | ".join(claims) + " | seeds |", "|---|" + "---|" * len(claims) + "---|"]
        for name in [v for v in VARIANTS if v in cl]:
            n = max((len(v) for v in cl[name].values()), default=0)
            lines.append(f"| {name} | " + " | ".join(cells(cl[name], claims)) + f" | {n} |")
    eff = effects(data)
    if eff:
        lines += ["", "What each variant does to the claims with a paper value (`kmpc.sensitivity.effect`): the median "
                  "paired change over the seeds both have (`seeds`), beside the headline's own range over all its seeds; "
                  "'closes the gap': every seed moves towards the paper and the median lands within half the headline's "
                  "distance of it; 'partly': towards it by less; 'past the paper': beyond it by more than half the gap; "
                  "'no effect': the change is within the seed range; 'no gap': the headline's seeds already bracket the "
                  "paper's value. A closed-loop variant run on one seed is judged on that seed's change against "
                  "the headline's range over three.", "", "| variant | claim | change | seed range | effect | seeds |", "|---|---|---|---|---|---|"]
        for name in [v for v in VARIANTS if v in eff]:
            for claim, e in eff[name].items():
                lines.append(f"| {name} | {claim} | {e['shift']:+.1f} | {e['noise']:.1f} | {e['verdict']} | {e['seeds']} |")
    return lines


README = ROOT / "README.md"
START, END = "<!-- report:claims:start -->", "<!-- report:claims:end -->"


def claims_table(report_text):
    """The claims table of a rendered report (the README's headline table)."""
    lines = report_text.splitlines()
    i = lines.index("## The paper's claims") + 2
    j = lines.index("", i)
    return "\n".join(lines[i:j])


def readme_with_table(readme_text, report_text):
    """``readme_text`` with the block between the report markers replaced by the claims table."""
    if START not in readme_text or END not in readme_text:
        raise ValueError(f"README.md has no {START} ... {END} block for the headline table")
    head, rest = readme_text.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{claims_table(report_text)}\n{END}{tail}"


def write_report(folder=None, readme=README):
    """Write ``REPORT.md`` in ``folder`` (default :func:`figures_dir`) and the README's headline table from the
    results there."""
    folder = figures_dir() if folder is None else folder
    text = render(load_results(folder), folder)
    path = folder / "REPORT.md"
    path.write_text(text)
    if readme is not None and readme.exists():
        readme.write_text(readme_with_table(readme.read_text(), text))
    return path
