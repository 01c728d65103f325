"""The verdict of each claim from an interval over seeds, with the values per seed it rests on.

A number (a reduction or a share of runs, in %): our value is the median over the seeds of each seed's
number. Its 95 % interval ``I`` comes from a stratified bootstrap (as rliable's): the seeds are drawn with
replacement and, inside each drawn seed, its runs too (where a claim has per-run values, :class:`PerRun`),
and the median over the drawn seeds is taken each time. With ``Z`` the value of no effect (0 % for a
reduction, 50 % for a share) and ``P`` the paper's:

* *agrees*: ``P`` in ``I``, ``Z`` not;
* *agrees in direction*: neither in ``I``, and ``I`` on ``P``'s side of ``Z`` (the paper's size excluded);
* *inconclusive*: both ``P`` and ``Z`` in ``I``;
* *disagrees*: ``Z`` in ``I`` and ``P`` not (no effect found, the paper's size excluded), or ``I`` on the
  other side of ``Z`` (the opposite effect).

A yes/no claim: the share of seeds in which it holds, with its Wilson interval; it agrees when the interval
lies above 50 %, disagrees when below, and is inconclusive otherwise.
"""
from __future__ import annotations

import re

import numpy as np

from ..stats import reduction_pct, wilson_interval
from .claims import CLAIMS, lookup

N_BOOT = 4000         # bootstrap resamples of an interval
NO_EFFECT = {"reduction": 0.0, "share": 50.0}
SINGLE = re.compile(r"KNODE \d")  # a single model's row in a per-run table ("KNODE 3 (w=192)")


def interval_verdict(kind, paper, lo, hi):
    """The verdict of a number whose 95 % interval is ``[lo, hi]`` (see the module)."""
    zero = NO_EFFECT[kind]
    has_p, has_z = lo <= paper <= hi, lo <= zero <= hi
    if has_p:
        return "inconclusive" if has_z else "agrees"
    if has_z:
        return "disagrees (no effect found)"
    return "agrees in direction" if (lo > zero) == (paper > zero) else "disagrees (the opposite effect)"


def yes_no_verdict(held, n):
    """``(verdict, (lo, hi))`` of a yes/no claim that holds in ``held`` of ``n`` seeds."""
    lo, hi = wilson_interval(held, n)
    return ("agrees" if lo > 50 else "disagrees" if hi < 50 else "inconclusive"), (lo, hi)


def _run_statistic(claim, results):
    """``f(runs)`` computing the claim's number from one seed's runs ``runs`` (indices), and their count; ``None``
    when the seed has no per-run values for the claim."""
    table = lookup(results, claim.per_run.table) if claim.per_run else None
    if not isinstance(table, dict) or claim.per_run.name not in table:
        return None
    mine = np.asarray(table[claim.per_run.name], float)
    if claim.kind == "share":
        other = np.asarray(table[claim.per_run.against], float)
        return (lambda j: 100 * float(np.mean(mine[j] < other[j]))), mine.size
    singles = np.stack([np.asarray(v, float) for k, v in table.items() if SINGLE.match(k)])
    return (lambda j: reduction_pct(singles[:, j], mine[j])), mine.size


def _resampled(claim, results, r, n_boot):
    """``(n_boot,)`` of one seed's number on its runs resampled with replacement (``None``: no per-run values)."""
    stat = _run_statistic(claim, results)
    if stat is None:
        return None
    f, n = stat
    return np.array([f(j) for j in r.integers(0, n, (n_boot, n))])


def summary(claim, results, n_boot=N_BOOT, seed=0):
    """The claim over ``results`` (``{seed: results}``): ``dict(per_seed, median, interval, verdict, seeds,
    resampled)``; ``resampled`` says what the bootstrap drew ('seeds and runs', 'seeds', or nothing for a
    yes/no claim). ``interval`` is ``None`` and the verdict 'too few seeds' where it cannot be computed."""
    per_seed = {k: lookup(d, claim.ours) for k, d in results.items()}
    per_seed = {k: v for k, v in per_seed.items() if v is not None}
    out = dict(per_seed=per_seed, seeds=len(per_seed), paper=claim.paper)
    if not per_seed:
        return out | dict(median=None, interval=None, verdict="not run", resampled="")
    if claim.kind == "yes/no":
        held = sum(bool(v) == bool(claim.paper) for v in per_seed.values())
        verdict, interval = yes_no_verdict(held, len(per_seed))
        return out | dict(median=100 * held / len(per_seed), interval=interval, verdict=verdict,
                          resampled="", held=held)
    seeds = list(per_seed)
    values = np.array([per_seed[k] for k in seeds], float)
    r = np.random.default_rng(seed)
    inner = [_resampled(claim, results[k], r, n_boot) for k in seeds]
    draw = r.integers(0, len(seeds), (n_boot, len(seeds)))  # seeds, with replacement
    if all(x is not None for x in inner):
        stacked = np.stack(inner)                            # (seeds, n_boot): each seed's runs resampled
        column = r.integers(0, n_boot, draw.shape)           # an independent run resample for every draw
        boot, resampled = np.median(stacked[draw, column], axis=1), "seeds and runs"
    elif len(seeds) >= 2:
        boot, resampled = np.median(values[draw], axis=1), "seeds"
    else:
        return out | dict(median=float(values[0]), interval=None, verdict="too few seeds", resampled="")
    lo, hi = (float(q) for q in np.percentile(boot, [2.5, 97.5]))
    return out | dict(median=float(np.median(values)), interval=(lo, hi), resampled=resampled,
                      verdict=interval_verdict(claim.kind, claim.paper, lo, hi))


def summaries(results, n_boot=N_BOOT):
    """``{claim id: summary(...)}`` of every claim, in the registry's order."""
    return {c.id: summary(c, results, n_boot) for c in CLAIMS.values()}
