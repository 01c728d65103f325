"""``python -m kmpc report``: every claim of the paper beside ours, over seeds, with a verdict.

Reads the committed results (``figures/results.json`` for seed 0, ``figures/seeds/seed<k>/results.json``
for the others) and writes ``figures/REPORT.md``; ``figures/`` follows the output root (:func:`figures_dir`).
Nothing in the report is typed by hand: the claims and baselines come from :mod:`kmpc.study.claims`, and
a test checks that the committed file is what :func:`render` makes from the committed results.

Verdicts. A *number* (a reduction or a share, in %) agrees in direction when our median over the
seeds lies on the same side of the no-effect value as the paper's (a median exactly at it disagrees) (0 % for a reduction, 50 % for a share of runs); it agrees
in size too when the paper's value lies inside our range over the seeds widened by a quarter of the
paper's value. A *yes/no* claim agrees when it holds in every seed, partly when in some.
"""
from __future__ import annotations

import json

import numpy as np

from ..profiles import PROFILES, ROOT, output_root
from ..results import write_atomic
from ..stats import binomial_two_sided_p, bootstrap_reduction, reduction_pct, wilson_interval
from .claims import BASELINES, CLAIMS, lookup
from .variants import CLOSED_LOOP_COLUMNS, PREDICTION_COLUMNS, VARIANTS, closed_loop_table, effects, table

PAPER_RUNS = 30  # test runs behind each of the paper's shares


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


def claim_lines(results):
    """The table of the paper's claims (the README's headline table)."""
    lines = ["| figure | claim | paper | ours (median) | ours (range) | seeds | verdict |", "|---|---|---|---|---|---|---|"]
    for c in CLAIMS.values():
        ours = [lookup(d, c.ours) for d in results.values()]
        p = ("yes" if c.paper else "no") if c.kind == "yes/no" else f"{c.paper:.1f}"
        med, rng = _fmt(c.kind, ours)
        n = sum(v is not None for v in ours)
        unit = " [%]" if c.kind != "yes/no" else ""
        lines.append(f"| {c.figure} | {c.text}{unit} | {p} | {med} | {rng} | {n} | {verdict(c.kind, c.paper, ours)} |")
    return lines


def baseline_lines(results):
    lines = ["| figure | quantity | ours (median) | ours (range) | seeds |", "|---|---|---|---|---|"]
    for b in BASELINES:
        if b.report is None:
            continue
        ours = [lookup(d, b.report) for d in results.values()]
        kind = "yes/no" if any(isinstance(v, bool) for v in ours) else "number"
        med, rng = _fmt(kind, ours)
        lines.append(f"| {b.figure} | {b.text} | {med} | {rng} | {sum(v is not None for v in ours)} |")
    return lines


def solver_lines(results):
    lines = ["| seed | study | controller | MPC steps | failed steps (fallback used) | solved by IPOPT's second opinion | "
             "terminal slack active [%] | median solve [ms] | p99 solve [ms] | worst solve [ms] | "
             "slower than the MPC period [%] |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s, d in results.items():
        for study, where in [("F3 pendulum", ("F3_cl_plots", "steady_state")), ("F4 quadrotor", ("F4_cl_quad", "solver"))]:
            for name, row in (lookup(d, where) or {}).items():
                if "mpc_steps" in row:
                    p99 = f"{row['p99_solve_ms']:.1f}" if "p99_solve_ms" in row else "not recorded"
                    over = f"{row['over_period_pct']:.1f}" if "over_period_pct" in row else "not recorded"
                    second = row.get("second_opinions", "not recorded")
                    lines.append(f"| {s} | {study} | {name} | {row['mpc_steps']} | {row['fallbacks']} | {second} | "
                                 f"{row['slack_active_pct']:.1f} | {row['median_solve_ms']:.1f} | {p99} | "
                                 f"{row['worst_solve_ms']:.0f} | {over} |")
    return lines


def run_lines(results):
    lines = ["| seed | profile | wall time | notebooks | casadi | torch | control | numpy | python |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s, d in results.items():
        run = d.get("run") or d.get("run_partial") or {}
        wall = f"{run['total_seconds'] / 60:.1f} min" if "total_seconds" in run else "not recorded"
        if "note" in run:
            wall += f" ({run['note']})"
        nbs = ", ".join(k[:2] for k in run.get("notebook_seconds", {})) or "-"
        v = d.get("versions", {})
        lines.append(f"| {s} | {d.get('profile')} | {wall} | {nbs} | {v.get('casadi')} | {v.get('torch')} | "
                     f"{v.get('control')} | {v.get('numpy')} | {v.get('python')} |")
    return lines


def render(results, folder=None):
    """The report's Markdown text from ``{seed: results}`` (and ``folder``'s sensitivity study, default
    :func:`figures_dir`)."""
    lines = ["# Reproduction report: Chee, Hsieh, Matni (L4DC 2023), KNODE ensembles for MPC", "",
             "Generated by `python -m kmpc report` from the committed results of the `paper` profile; do not edit.",
             f"Seeds: {', '.join(map(str, results)) or 'none'}. Ours: median over the seeds, and the range (min .. max).",
             "", "## The paper's claims", ""]
    lines += claim_lines(results)
    lines += ["", "Verdict rules: a number agrees in direction when our median lies on the paper's side of no effect (0 % for a",
              "reduction, 50 % for a share of runs) and in size when the paper's value lies within our range over",
              "the seeds widened by a quarter of the paper's value; a yes/no claim agrees when it holds in every seed.", ""]
    lines += ["## Verdicts with their statistics", "",
              "Ours pooled over the seeds' test runs, with a 95 % interval (Wilson for a share of runs, bootstrap over "
              "runs for a reduction of medians); the paper's own noise where its n = 30 runs allow it.", "",
              "| figure | claim | paper | the paper's own noise | ours (pooled) | ours, 95 % interval |",
              "|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join(r) + " |" for r in statistics_rows(results)]
    lines += ["", "## Our baselines (the paper does not report them)", ""] + baseline_lines(results)
    lines += ["", "## Solver statistics (closed loop, per controller)", ""] + solver_lines(results)
    lines += ["", "## Runs", ""] + run_lines(results)
    lines += sensitivity_lines(figures_dir() if folder is None else folder)
    return "\n".join(lines) + "\n"


# ---------------- verdicts with their statistics, and the sensitivity study ----------------

def _share_row(claim, results):
    """A share of runs pooled over the seeds, with its Wilson interval and the paper's binomial noise."""
    wins = n = 0
    for d in results.values():
        t = lookup(d, claim.per_run.table)
        if isinstance(t, dict) and claim.per_run.name in t:
            a, b = np.asarray(t[claim.per_run.name], float), np.asarray(t[claim.per_run.against], float)
            wins, n = wins + int(np.sum(a < b)), n + a.size
    if not n:
        return None
    k = int(round(claim.paper / 100 * PAPER_RUNS))
    p = binomial_two_sided_p(k, PAPER_RUNS)
    noise = (f"{k}/{PAPER_RUNS} runs; two-sided binomial p = {p:.2f} against 50 %: "
             + ("within its own sampling noise of no effect" if p > 0.05 else "distinguishable from a coin flip"))
    lo, hi = wilson_interval(wins, n)
    return (claim.figure, claim.per_run.text, f"{claim.paper:.1f}", noise, f"{100 * wins / n:.1f} ({wins}/{n})",
            f"{lo:.1f} .. {hi:.1f}")


def _reduction_row(claim, results):
    """A reduction of medians below the single models, pooled over the seeds' runs, with a bootstrap interval."""
    singles, ens = [], []
    for d in results.values():
        t = lookup(d, claim.per_run.table)
        if isinstance(t, dict) and claim.per_run.name in t:
            singles.append(np.stack([np.asarray(v, float) for k, v in t.items() if k.startswith("KNODE")]))
            ens.append(np.asarray(t[claim.per_run.name], float))
    if not ens:
        return None
    S, E = np.concatenate(singles, axis=1), np.concatenate(ens)
    lo, hi = bootstrap_reduction(S, E)
    return (claim.figure, claim.per_run.text, f"{claim.paper:.1f}", "not computable (the paper gives no per-run values)",
            f"{reduction_pct(S, E):.1f} ({E.size} runs)", f"{lo:.1f} .. {hi:.1f}")


def statistics_rows(results):
    """Per claim with per-run values: ours pooled over the seeds' test runs with its 95 % interval, and what
    the paper's own n = 30 runs allow (a share: is it distinguishable from a coin flip?); shares first."""
    with_runs = [c for c in CLAIMS.values() if c.per_run is not None]
    rows = [_share_row(c, results) for c in with_runs if c.kind == "share"]
    rows += [_reduction_row(c, results) for c in with_runs if c.kind == "reduction"]
    return [r for r in rows if r is not None]


def _cells(row, labels):  # median [min .. max] over seeds, "-" where a claim was not run
    return ["-" if not row[c] else f"{np.median(row[c]):.1f} [{min(row[c]):.1f} .. {max(row[c]):.1f}]" for c in labels]


def sensitivity_lines(folder):
    """The report's sensitivity section from ``folder/sensitivity.json`` (nothing if it is absent)."""
    path = folder / "sensitivity.json"
    if not path.exists():
        return []
    data = json.loads(path.read_text())
    rows, labels = table(data), list(PREDICTION_COLUMNS)
    lines = ["", "## Sensitivity: what the claims depend on", "",
             "Each variant changes one of our choices (`kmpc.study.variants.VARIANTS`); median over the seeds run and the "
             "range in brackets. Written by `python -m kmpc sensitivity`.", ""]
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
    return lines + effect_lines(data)


def effect_lines(data):
    eff = effects(data)
    if not eff:
        return []
    lines = ["", "What each variant does to the claims with a paper value (`kmpc.study.variants.effect`): the median "
             "paired change over the seeds both have (`seeds`), beside the headline's own range over all its seeds; "
             "'closes the gap': every seed moves towards the paper and the median lands within half the headline's "
             "distance of it; 'partly': towards it by less; 'past the paper': beyond it by more than half the gap; "
             "'no effect': the change is within the seed range; 'no gap': the headline's seeds already bracket the "
             "paper's value. A closed-loop variant run on one seed is judged on that seed's change against "
             "the headline's range over three.", "", "| variant | claim | change | seed range | effect | seeds |",
             "|---|---|---|---|---|---|"]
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
    write_atomic(path, text)
    if readme is not None and readme.exists():
        write_atomic(readme, readme_with_table(readme.read_text(), text))
    return path


# ---------------- the command ----------------

def add_parser(subparsers):
    r = subparsers.add_parser("report", help="write figures/REPORT.md and README's headline table from the committed "
                                             "results of every seed")
    r.set_defaults(main=main)


def main(args):
    print(f"written {write_report()}")
