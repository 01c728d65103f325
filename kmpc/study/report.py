"""``python -m kmpc report``: every claim of the paper beside ours, over seeds, with a verdict.

Reads the committed results (``figures/results.json`` for seed 0, ``figures/seeds/seed<k>/results.json``
for the others) and writes ``figures/REPORT.md``; ``figures/`` follows the output root and the study
(:func:`figures_dir`: the next study's report is ``figures/next/REPORT.md``, and only the published one's headline
table goes into the README).
Nothing in the report is typed by hand: the claims and baselines come from :mod:`kmpc.study.claims`, and
a test checks that the committed file is what :func:`render` makes from the committed results.

Verdicts come from a 95 % interval over seeds (:mod:`kmpc.study.verdicts`, by the rules and statistics of
:mod:`kmpc.stats`). Seeds are pooled only when their results were made by the same code, parameters and sizes (the
stages' ``setup`` in each results file's ``provenance``): the largest such group is reported, and every other seed is
named with the reason. The sensitivity study is set beside the claims only where its entries were made by the same
code. Beside the median's verdicts the report gives every number by its mean and interquartile mean too, and how many
seeds a study would need to tell the paper's value from no effect (:func:`kmpc.study.verdicts.seeds_needed`).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import replace

import numpy as np

from ..profiles import PROFILES, ROOT, current_study, output_root
from ..results import write_atomic
from ..stats import NO_EFFECT, binomial_two_sided_p
from .claims import BASELINES, CLAIMS, lookup
from .sensitivity.report import sensitivity_lines
from .verdicts import LARGER_STUDIES, N_STUDIES, STUDY_SIZES, seeds_needed, summaries

PAPER_RUNS = 30  # test runs behind each of the paper's shares


def figures_dir(root=None, study=None):
    """The paper profile's ``figures/`` folder under ``root`` (default: the output root, so staged kernels read
    and write their staging copy) of ``study`` (default :func:`kmpc.profiles.current_study`; the next study's is
    ``figures/next/``)."""
    paper = replace(PROFILES["paper"], study=current_study() if study is None else study)
    return paper.output_dir(output_root() if root is None else root)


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


def setup_of(results):
    """What made one seed's results, seed aside: ``((system, stage, setup), ...)``, ``None`` when not recorded."""
    made = results.get("provenance")
    if not made:
        return None
    return tuple(sorted((system, stage, keys["setup"]) for system, st in made.items() for stage, keys in st.items()))


def pooled(results):
    """``(pooled, excluded)``: the largest group of seeds made by one setup (ties: the group of the smallest
    seed), and ``{seed: why}`` for the others."""
    groups = {}
    for seed, d in results.items():
        groups.setdefault(setup_of(d), []).append(seed)
    if not groups:
        return {}, {}
    best = max(groups, key=lambda g: (len(groups[g]), -min(groups[g])))
    keep = {k: results[k] for k in groups[best]}
    excluded = {}
    for seed, d in results.items():
        if seed in keep:
            continue
        if setup_of(d) is None or best is None:
            excluded[seed] = "records no provenance" if setup_of(d) is None else "made by other code (the pooled "\
                "seeds record none)"
            continue
        ref = dict(((s, st), k) for s, st, k in best)
        differ = sorted({f"{s} {st}" for s, st, k in setup_of(d) if ref.get((s, st)) != k})
        excluded[seed] = "made by other code or parameters (" + ", ".join(differ) + ")"
    return keep, excluded


def made_by(results):
    """A short digest of the setup that made ``results`` (every seed of a pooled group has the same)."""
    setup = setup_of(next(iter(results.values()))) if results else None
    return "not recorded" if setup is None else hashlib.sha256(repr(setup).encode()).hexdigest()[:12]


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


def _pct(v):
    return "-" if v is None else f"{v:.1f}"


def claim_lines(results, summary=None):
    """The table of the paper's claims (the README's headline table): per claim the median over the seeds, its 95 %
    interval and the verdict (:mod:`kmpc.study.verdicts`); a yes/no claim as the share of seeds where it holds."""
    summary = summaries(results) if summary is None else summary
    lines = ["| figure | claim | paper | ours: median over seeds | 95 % interval | seeds | verdict |",
             "|---|---|---|---|---|---|---|"]
    for c in CLAIMS.values():
        q = summary[c.id]
        lo_hi = "-" if q["interval"] is None else f"{q['interval'][0]:.1f} .. {q['interval'][1]:.1f}"
        if c.kind == "yes/no":
            p = "yes" if c.paper else "no"
            ours = "-" if q["median"] is None else f"holds in {q['held']} of {q['seeds']} seeds"
            unit, lo_hi = "", "-" if q["interval"] is None else lo_hi + " % of seeds"
        else:
            p, ours, unit = _paper(c), _pct(q["median"]), " [%]"
        lines.append(f"| {c.figure} | {c.text}{unit} | {p} | {ours} | {lo_hi} | {q['seeds']} | {q['verdict']} |")
    return lines


def _paper(c):
    """The paper's value of a claim as the tables show it (a claim without a size: "> 0")."""
    return ("yes" if c.paper else "no") if c.kind == "yes/no" else "> 0" if c.kind == "lower" else f"{c.paper:.1f}"


def _with_interval(b):
    return f"{b['value']:.1f} ({b['interval'][0]:.1f} .. {b['interval'][1]:.1f})"


def statistic_lines(summary):
    """Every numeric claim by the median over seeds (its verdict's statistic), the mean and the IQM, each with its
    interval, and the verdict of the mean or the IQM where it differs from the median's."""
    lines = ["| figure | claim | paper | median (95 % interval) | mean (95 % interval) | IQM (95 % interval) | seeds | "
             "verdict (by the median) | verdict by the mean / IQM, where it differs |", "|---|---|---|---|---|---|---|---|---|"]
    for c in CLAIMS.values():
        q = summary[c.id]
        if c.kind == "yes/no":
            continue
        if "by" not in q:
            cells, differs = ["-", "-", "-"], "-"
        else:
            cells = [_with_interval(b) for b in q["by"].values()]
            differs = "; ".join(f"{m}: {b['verdict']}" for m, b in q["by"].items()
                                if m != "median" and b["verdict"] != q["verdict"]) or "the same"
        lines.append(f"| {c.figure} | {c.text} [%] | {_paper(c)} | " + " | ".join(cells)
                     + f" | {q['seeds']} | {q['verdict']} | {differs} |")
    return lines


def _needed(r):
    n, last = r["needed"], STUDY_SIZES[-1]
    if n is None:
        return "no affordable study" + (" (P = Z)" if r["against"] is None else f" (not by {LARGER_STUDIES[-1]})")
    return f"≤ {n}" if n == STUDY_SIZES[0] else str(n) if n <= last else f"> {last} (reached at {n})"


def _against(c, against):
    """Which of P and Z a study must leave out (:func:`kmpc.study.verdicts.seeds_needed`'s ``against``), in words."""
    if against is None:
        return "-"
    if c.kind == "yes/no":
        return "50 % of seeds"
    return f"{'Z' if against[0] == NO_EFFECT[c.kind] else 'P'} ({against[0]:.1f})"


def needed_lines(summary):
    """Per claim, how many seeds a study would need to tell P from Z (:func:`kmpc.study.verdicts.seeds_needed`)."""
    sizes = " / ".join(map(str, STUDY_SIZES))
    lines = [f"| figure | claim | paper (P) | ours (median) | speaks against | resampled | seeds now | studies deciding "
             f"at {sizes} seeds, by the median [%] | seeds needed, by the median (yes/no: the share of seeds) | "
             "by the mean | by the IQM |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in CLAIMS.values():
        q = summary[c.id]
        if q["interval"] is None:
            lines.append(f"| {c.figure} | {c.id} | {_paper(c)} | - | - | - | {q['seeds']} | - | - | - | - |")
            continue
        by = {m: seeds_needed(c, q, m) for m in (["median"] if c.kind == "yes/no" else q["by"])}
        first = by["median"]
        cells = [_needed(r) + ("" if r["against"] == first["against"] else f", against {_against(c, r['against'])}")
                 for r in by.values()] + ["-"] * (3 - len(by))
        ours = f"holds in {q['held']} of {q['seeds']}" if c.kind == "yes/no" else _pct(q["median"])
        shares = " / ".join(f"{100 * first['shares'][n]:.0f}" for n in STUDY_SIZES) if first["shares"] else "-"
        lines.append(f"| {c.figure} | {c.id} | {_paper(c)} | {ours} | {_against(c, first['against'])} | "
                     f"{q['resampled'] or 'the share of seeds'} | {q['seeds']} | {shares} | " + " | ".join(cells) + " |")
    return lines


def per_seed_lines(results, summary):
    """Every claim's value in every pooled seed (the numbers the medians and intervals rest on)."""
    seeds = list(results)
    lines = ["| claim | " + " | ".join(f"seed {k}" for k in seeds) + " | resampled |",
             "|---|" + "---|" * (len(seeds) + 1)]
    for c in CLAIMS.values():
        q = summary[c.id]["per_seed"]
        cell = lambda v: ("yes" if v else "no") if isinstance(v, bool) else _pct(v)
        lines.append(f"| {c.id} | " + " | ".join(cell(q[k]) if k in q else "-" for k in seeds)
                     + f" | {summary[c.id]['resampled'] or '-'} |")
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
    lines = ["| seed | made by (setup) | profile | wall time | of it, prediction stages | notebooks | CPU | casadi | torch | "
             "control | numpy | python |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s, d in results.items():
        run = d.get("run") or d.get("run_partial") or {}
        # a seed whose run records its provenance but not yet its time is the one running (a notebook's own view)
        wall = f"{run['total_seconds'] / 60:.1f} min" if "total_seconds" in run else \
            "in progress (this run)" if not run and "provenance" in d else "not recorded"
        if "total_seconds" in run and "run" not in d:
            wall += " (its notebooks, summed over partial runs)"
        if "note" in run:
            wall += f" ({run['note']})"
        stages_s = f"{run['prediction_stages_seconds']:.0f} s" if "prediction_stages_seconds" in run else "-"
        nbs = ", ".join(k[:2] for k in run.get("notebook_seconds", {})) or "-"
        v, m = d.get("versions", {}), d.get("machine")
        pinned = f"; pinned to {m['pinned']['ATEN_CPU_CAPABILITY']}" if m and "ATEN_CPU_CAPABILITY" in m.get("pinned", {}) else ""
        cpu = f"{m['cpu']} ({', '.join(m['simd']) or 'no AVX'}{pinned})" if m else "not recorded"
        lines.append(f"| {s} | `{made_by({s: d})}` | {d.get('profile')} | {wall} | {stages_s} | {nbs} | {cpu} | "
                     f"{v.get('casadi')} | {v.get('torch')} | {v.get('control')} | {v.get('numpy')} | {v.get('python')} |")
    return lines + ["", "A whole run's wall time includes its prediction stages (data, ensembles, weights and test sets of "
                        "both systems, made side by side before the notebooks). A partial run (`--only`) records only its "
                        "notebooks' times. Stages found in the cache (made by the sensitivity study, or by an earlier run "
                        "of the same code) take about 0 s: such a time is a warm run's, not a seed's cost."]


RULES = ("Verdicts (`kmpc.study.verdicts`), with I our 95 % interval, Z no effect (0 % for a reduction, 50 % for a share "
         "of runs) and P the paper's value: *agrees*: P in I, Z not; *agrees in direction*: neither in I, I on P's side "
         "of Z; *inconclusive*: both in I; *disagrees*: Z in I and P not (no effect found), or I on the other side of Z "
         "(the opposite effect). A yes/no claim: the share of seeds where it holds, with its Wilson interval; it agrees "
         "when the interval lies above 50 %, disagrees below, is inconclusive otherwise.")
LOWER = ("A claim the paper makes without a size (paper \"> 0\": lower, by how much not said): it agrees when I lies "
         "above 0, disagrees (the opposite effect) when below, is inconclusive when I holds 0.")
STATISTICS_TEXT = ("Every number's verdict above is the median's over seeds. Here each number also by the mean and the "
                   "interquartile mean (IQM: the mean of the middle half of the seeds' values, `int(n / 4)` cut at each "
                   "end, rliable's recommendation when runs are few), each with its 95 % interval from the same "
                   "stratified bootstrap (the same resamples); the last column gives the verdict by the mean or the IQM "
                   "where it differs from the median's.")
NEEDED_TEXT = (f"The smallest study (of {', '.join(map(str, STUDY_SIZES))}, then {', '.join(map(str, LARGER_STUDIES))} "
               "seeds) whose 95 % interval leaves out the one of P and Z our number speaks against (the farther from "
               "it; for a claim without a size, Z) in at least 80 % of studies: "
               f"{N_STUDIES} studies of each size are drawn from our seeds with replacement, each drawn seed with its "
               "runs resampled as the bootstrap does (else, without per-run values, from the per-seed values alone), "
               "each study's interval being its estimate plus the 2.5 .. 97.5 % spread of all the studies' estimates "
               "about their median (fixed RNG seed); a yes/no claim: n seeds that each hold with our share, judged by "
               "their Wilson interval against 50 %.")


def render(results, folder=None):
    """The report's Markdown text from ``{seed: results}`` (and ``folder``'s sensitivity study, default
    :func:`figures_dir`): the seeds of one setup pooled (:func:`pooled`), the others named."""
    keep, excluded = pooled(results)
    summary = summaries(keep)
    lines = ["# Reproduction report: Chee, Hsieh, Matni (L4DC 2023), KNODE ensembles for MPC", "",
             "Generated by `python -m kmpc report` from the committed results of the `paper` profile; do not edit.",
             f"Seeds pooled: {', '.join(map(str, keep)) or 'none'}, made by one setup (code, parameters and sizes: "
             f"`{made_by(keep)}`). Ours: the median over these seeds, and its 95 % interval from a stratified "
             "bootstrap (the seeds resampled, and the runs inside each where a claim has per-run values)."]
    if excluded:
        lines += ["", "Not pooled: " + "; ".join(f"seed {k}, {why}" for k, why in excluded.items()) + "."]
    lines += ["", "## The paper's claims", ""] + claim_lines(keep, summary) + ["", RULES, "", LOWER, ""]
    lines += ["## Per seed", "", "The value of each claim in each pooled seed, and what the bootstrap resampled.", ""]
    lines += per_seed_lines(keep, summary)
    lines += ["", "## Median, mean and interquartile mean over seeds", "", STATISTICS_TEXT, ""] + statistic_lines(summary)
    lines += ["", "## Seeds needed to tell the paper's value from no effect", "", NEEDED_TEXT, ""] + needed_lines(summary)
    lines += ["", "## The paper's own noise", "",
              "What the paper's n = 30 runs allow for its shares of runs: a two-sided binomial test against a coin flip. "
              "The paper gives no per-run values, so the noise of its reductions cannot be computed.", "",
              "| figure | claim | paper | the paper's own noise |", "|---|---|---|---|"]
    lines += [f"| {c.figure} | {c.text} | {c.paper:.1f} | {paper_noise(c.paper)} |"
              for c in CLAIMS.values() if c.kind == "share"]
    lines += ["", "## Our baselines (the paper does not report them)", ""] + baseline_lines(keep)
    lines += ["", "## Solver statistics (closed loop, per controller)", ""] + solver_lines(keep)
    lines += ["", "## Runs", ""] + run_lines(results)
    lines += sensitivity_lines(figures_dir() if folder is None else folder, keep)
    return "\n".join(lines) + "\n"


def paper_noise(share):
    """The paper's share of ``PAPER_RUNS`` runs against a coin flip, in words."""
    k = int(round(share / 100 * PAPER_RUNS))
    p = binomial_two_sided_p(k, PAPER_RUNS)
    return (f"{k}/{PAPER_RUNS} runs; two-sided binomial p = {p:.2f} against 50 %: "
            + ("within its own sampling noise of no effect" if p > 0.05 else "distinguishable from a coin flip"))


# ---------------- the sensitivity study ----------------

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
    """Write ``REPORT.md`` in ``folder`` (default :func:`figures_dir`) and, for the published study, the README's
    headline table from the results there."""
    if folder is None:
        folder = figures_dir()
    if current_study() != "published":  # the README shows the published study's numbers only
        readme = None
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
