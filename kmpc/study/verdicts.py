"""The verdict of each claim from an interval over seeds, with the values per seed it rests on: the statistics of
:mod:`kmpc.stats` applied to the claims of :mod:`kmpc.study.claims` and the seeds' results.

A number (a reduction or a share of runs, in %): our value is the median over the seeds of each seed's number. Its
95 % interval comes from a stratified bootstrap (:func:`kmpc.stats.stratified`): the seeds are drawn with replacement
and, inside each drawn seed, its runs too (where a claim has per-run values, :class:`kmpc.study.claims.PerRun`), and
the median over the drawn seeds is taken each time; the verdict is :func:`kmpc.stats.interval_verdict`'s. A yes/no
claim: the share of seeds in which it holds, judged by :func:`kmpc.stats.yes_no_verdict`.

Beside the median, every number has its mean and interquartile mean over the seeds (:data:`kmpc.stats.STATISTICS`),
each with its interval from the same resamples, and the verdict each would give (``summary(...)["by"]``).
:func:`seeds_needed` estimates how many seeds a study would need to tell the paper's value from no effect.
"""
from __future__ import annotations

import numpy as np

from ..stats import (NO_EFFECT, STATISTICS, interval_verdict, percentile_interval, resampled_reduction,
                     resampled_share, share_deciding, stratified, wilson_deciding, yes_no_verdict)
from .claims import CLAIMS, SINGLE, lookup

N_BOOT = 4000         # bootstrap resamples of an interval
STUDY_SIZES = (10, 20, 40, 60, 100)              # the sizes of study :func:`seeds_needed` shows
LARGER_STUDIES = (200, 400, 1000)                # and tries beyond, up to the largest affordable
N_STUDIES = 2000                                 # simulated studies of each size
DECIDED = 0.8                                    # the share of them that must tell P from Z


def _run_statistic(claim, results):
    """``f(J)`` computing the claim's number from one seed's runs for every row of run indices ``J (B, n)``, and
    ``n``, their count; ``None`` when the seed has no per-run values for the claim."""
    table = lookup(results, claim.per_run.table) if claim.per_run else None
    if not isinstance(table, dict) or claim.per_run.name not in table:
        return None
    mine = np.asarray(table[claim.per_run.name], float)
    if claim.kind == "share":
        other = np.asarray(table[claim.per_run.against], float)
        return (lambda J: resampled_share(mine, other, J)), mine.size
    singles = np.stack([np.asarray(v, float) for k, v in table.items() if SINGLE.match(k)])
    return (lambda J: resampled_reduction(mine, singles, J, claim.per_run.measure)), mine.size


def _resampled(claim, results, r, n_boot):
    """``(n_boot,)`` of one seed's number on its runs resampled with replacement (``None``: no per-run values)."""
    stat = _run_statistic(claim, results)
    if stat is None:
        return None
    f, n = stat
    return f(r.integers(0, n, (n_boot, n)))


def summary(claim, results, n_boot=N_BOOT, seed=0):
    """The claim over ``results`` (``{seed: results}``): ``dict(per_seed, median, interval, verdict, seeds,
    resampled)``; ``resampled`` says what the bootstrap drew ('seeds and runs', 'seeds', or nothing for a
    yes/no claim). ``interval`` is ``None`` and the verdict 'too few seeds' where it cannot be computed. A number
    also has ``by``: ``{statistic: dict(value, interval, verdict)}`` for the median, the mean and the IQM from the
    same resamples, and what :func:`seeds_needed` resamples (``values`` per seed, ``draws (seeds, n_boot)`` of each
    seed's number on its runs resampled, ``None`` without per-run values)."""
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
    stacked = np.stack(inner) if all(x is not None for x in inner) else None  # (seeds, n_boot): runs resampled
    if stacked is None and len(seeds) < 2:
        return out | dict(median=float(values[0]), interval=None, verdict="too few seeds", resampled="")
    boot = stratified(r, values, stacked, (n_boot, len(seeds)))
    resampled = "seeds" if stacked is None else "seeds and runs"
    by = {name: _by(claim, f, values, boot) for name, f in STATISTICS.items()}
    return out | dict(median=by["median"]["value"], interval=by["median"]["interval"], resampled=resampled,
                      verdict=by["median"]["verdict"], by=by, values=values, draws=stacked)


def _by(claim, statistic, values, boot):
    """The claim by ``statistic`` over the seeds' ``values``, its interval from the resamples ``boot (B, seeds)``."""
    lo, hi = percentile_interval(statistic(boot, axis=1))
    verdict = interval_verdict(claim.kind, claim.paper, lo, hi)
    return dict(value=float(statistic(values)), interval=(lo, hi), verdict=verdict)


def summaries(results, n_boot=N_BOOT):
    """``{claim id: summary(...)}`` of every claim, in the registry's order."""
    return {c.id: summary(c, results, n_boot) for c in CLAIMS.values()}


def _target(claim, observed):
    """``(wrong, above)``: the value of ``P`` and ``Z`` our ``observed`` number speaks against (the farther; for a
    claim without a size, ``Z``), and whether the truth lies above it; ``None`` where ``P`` and ``Z`` are one."""
    zero = NO_EFFECT[claim.kind]
    if claim.kind == "lower":
        return zero, observed > zero
    if claim.paper == zero:
        return None
    wrong = claim.paper if abs(observed - claim.paper) > abs(observed - zero) else zero
    return wrong, observed > wrong


def seeds_needed(claim, s, statistic="median", seed=0):
    """How many seeds a study would need for its 95 % interval to leave out the one of ``P`` and ``Z`` our number
    speaks against (:func:`_target`) in at least :data:`DECIDED` of studies: ``dict(needed, shares, against)``, with
    ``needed`` the smallest size tried (:data:`STUDY_SIZES`, then :data:`LARGER_STUDIES`) or ``None`` (none
    affordable), ``shares`` ``{size: share of studies deciding}`` and ``against`` ``(wrong, above)``. ``s`` is the
    claim's :func:`summary`. A number: :data:`N_STUDIES` studies of n seeds drawn with replacement from ours, each
    drawn seed's number from its runs resampled (``s["draws"]``, as the bootstrap does) or, without per-run values,
    its own; each study's interval as :func:`kmpc.stats.share_deciding` says. A yes/no claim (``statistic`` aside):
    n seeds each holding with our share, judged by their Wilson interval (:func:`kmpc.stats.wilson_deciding`)."""
    if claim.kind == "yes/no":
        p = s["held"] / s["seeds"]
        decide = lambda n: wilson_deciding(p, n)
        against = None if p == 0.5 else (50.0, p > 0.5)
    else:
        f = STATISTICS[statistic]
        against = _target(claim, s["by"][statistic]["value"])
        r = np.random.default_rng(seed)
        decide = lambda n: share_deciding(f(stratified(r, s["values"], s["draws"], (N_STUDIES, n)), axis=1), *against)
    shares = {}
    if against is not None:
        for n in STUDY_SIZES + LARGER_STUDIES:
            if n in STUDY_SIZES or max(shares.values()) < DECIDED:
                shares[n] = decide(n)
    needed = next((n for n, v in shares.items() if v >= DECIDED), None)
    return dict(needed=needed, shares=shares, against=against)
