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

A claim the paper makes without a size (kind ``'lower'``, ``P`` "above 0"): it agrees when ``I`` lies above 0,
disagrees (the opposite effect) when below, and is inconclusive when it holds 0.

A yes/no claim: the share of seeds in which it holds, with its Wilson interval; it agrees when the interval
lies above 50 %, disagrees when below, and is inconclusive otherwise.

Beside the median, every number has its mean and interquartile mean over the seeds (:data:`kmpc.stats.STATISTICS`),
each with its interval from the same resamples, and the verdict each would give (``summary(...)["by"]``).
:func:`seeds_needed` estimates how many seeds a study would need to tell ``P`` from ``Z``.
"""
from __future__ import annotations

import numpy as np

from ..stats import STATISTICS, share_deciding, wilson_deciding, wilson_interval
from .claims import CLAIMS, SINGLE, lookup

N_BOOT = 4000         # bootstrap resamples of an interval
NO_EFFECT = {"reduction": 0.0, "share": 50.0, "lower": 0.0}
STUDY_SIZES = (10, 20, 40, 60, 100)              # the sizes of study :func:`seeds_needed` shows
LARGER_STUDIES = (200, 400, 1000)                # and tries beyond, up to the largest affordable
N_STUDIES = 2000                                 # simulated studies of each size
DECIDED = 0.8                                    # the share of them that must tell P from Z


def interval_verdict(kind, paper, lo, hi):
    """The verdict of a number whose 95 % interval is ``[lo, hi]`` (see the module)."""
    zero = NO_EFFECT[kind]
    if kind == "lower":
        return "agrees" if lo > zero else "disagrees (the opposite effect)" if hi < zero else "inconclusive"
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


def _pooled_median(x, J):
    """``np.median(x[:, j])`` (the values of runs ``j`` of every row of ``x (L, n)`` pooled) for every row ``j`` of
    ``J (B, n)``, bit for bit, without forming them: the median of ``x``'s values sorted once, each counted as often
    as its run is drawn."""
    L, n = x.shape
    flat = x.T.ravel()                                   # run i, row l at i L + l
    order = np.argsort(flat, kind="stable")
    drawn = np.bincount((J + n * np.arange(len(J))[:, None]).ravel(), minlength=J.size).reshape(J.shape)
    below = np.cumsum(drawn[:, order // L], axis=1)      # how many drawn values up to each sorted one
    middle = [(L * n - 1) // 2, L * n // 2]              # the middle ranks (one, for an odd count)
    lo, hi = ((below <= k).sum(axis=1) for k in middle)
    return (flat[order][lo] + flat[order][hi]) / 2


def _pooled_band(x, J):
    """The min-max band of ``x[:, j]`` pooled for every row ``j`` of ``J (B, n)``."""
    return x.max(axis=0)[J].max(axis=1) - x.min(axis=0)[J].min(axis=1)


MEASURES = {"median": _pooled_median, "band": _pooled_band}  # what a reduction compares


def _run_statistic(claim, results):
    """``f(J)`` computing the claim's number from one seed's runs for every row of run indices ``J (B, n)``, and
    ``n``, their count; ``None`` when the seed has no per-run values for the claim."""
    table = lookup(results, claim.per_run.table) if claim.per_run else None
    if not isinstance(table, dict) or claim.per_run.name not in table:
        return None
    mine = np.asarray(table[claim.per_run.name], float)
    if claim.kind == "share":
        other = np.asarray(table[claim.per_run.against], float)
        return (lambda J: 100 * np.mean(mine[J] < other[J], axis=1)), mine.size
    singles = np.stack([np.asarray(v, float) for k, v in table.items() if SINGLE.match(k)])
    measure = MEASURES[claim.per_run.measure]
    return (lambda J: 100 * (1 - measure(mine[None], J) / measure(singles, J))), mine.size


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
    draw = r.integers(0, len(seeds), (n_boot, len(seeds)))  # seeds, with replacement
    stacked = None
    if all(x is not None for x in inner):
        stacked = np.stack(inner)                            # (seeds, n_boot): each seed's runs resampled
        column = r.integers(0, n_boot, draw.shape)           # an independent run resample for every draw
        boot, resampled = stacked[draw, column], "seeds and runs"
    elif len(seeds) >= 2:
        boot, resampled = values[draw], "seeds"
    else:
        return out | dict(median=float(values[0]), interval=None, verdict="too few seeds", resampled="")
    by = {name: _by(claim, f, values, boot) for name, f in STATISTICS.items()}
    return out | dict(median=by["median"]["value"], interval=by["median"]["interval"], resampled=resampled,
                      verdict=by["median"]["verdict"], by=by, values=values, draws=stacked)


def _by(claim, statistic, values, boot):
    """The claim by ``statistic`` over the seeds' ``values``, its interval from the resamples ``boot (n_boot, seeds)``."""
    lo, hi = (float(q) for q in np.percentile(statistic(boot, axis=1), [2.5, 97.5]))
    return dict(value=float(statistic(values)), interval=(lo, hi), verdict=interval_verdict(claim.kind, claim.paper,
                                                                                            lo, hi))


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
        draws, k = s["draws"], len(s["values"])

        def decide(n):
            pick = r.integers(0, k, (N_STUDIES, n))
            study = s["values"][pick] if draws is None else draws[pick, r.integers(0, draws.shape[1], pick.shape)]
            return share_deciding(f(study, axis=1), *against)
    shares = {}
    if against is not None:
        for n in STUDY_SIZES + LARGER_STUDIES:
            if n in STUDY_SIZES or max(shares.values()) < DECIDED:
                shares[n] = decide(n)
    needed = next((n for n, v in shares.items() if v >= DECIDED), None)
    return dict(needed=needed, shares=shares, against=against)
