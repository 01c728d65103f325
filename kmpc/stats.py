"""The uncertainty of a verdict: intervals for our numbers, and what the paper's own n = 30 runs allow.

A share of runs ("Different beats Equal in 60 % of the runs") is a binomial count: ours gets a
Wilson interval, the paper's a two-sided binomial test against a coin flip. A reduction of medians
("Equal's median MSE 18 % below the single models'") gets a bootstrap interval over test runs; the
paper gives no per-run values, so its own noise cannot be computed.

Over seeds, a number is summarised by a statistic of :data:`STATISTICS` (the median, the mean, or the interquartile
mean); :func:`share_deciding` and :func:`wilson_deciding` say how often a study of a given size would tell two values
apart.
"""
from __future__ import annotations

from math import comb, exp, lgamma, log

import numpy as np


def binomial_two_sided_p(k, n, p0=0.5):
    """Exact two-sided binomial test of ``k`` successes in ``n`` trials against ``p0``."""
    pk = [comb(n, i) * p0 ** i * (1 - p0) ** (n - i) for i in range(n + 1)]
    return float(min(1.0, sum(q for q in pk if q <= pk[k] * (1 + 1e-12))))


def wilson_interval(k, n, z=1.96):
    """The 95 % Wilson score interval of the share ``k / n``, in %."""
    if n == 0:
        return float("nan"), float("nan")
    ph = k / n
    centre = (ph + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # within [0, 100] in exact arithmetic; clipped against rounding (0/n gave -1e-15)
    return max(0.0, 100 * (centre - half)), min(100.0, 100 * (centre + half))


def reduction_pct(singles, ensemble):
    """``100 (1 - median(ensemble) / median(singles))``: ``singles (L, n)`` pooled, ``ensemble (n,)``."""
    return float(100 * (1 - np.median(ensemble) / np.median(singles)))


def bootstrap_reduction(singles, ensemble, n_boot=2000, seed=0):
    """95 % bootstrap interval of :func:`reduction_pct`, resampling test runs (columns) with replacement."""
    singles, ensemble = np.asarray(singles, float), np.asarray(ensemble, float)
    n = ensemble.size
    idx = np.random.default_rng(seed).integers(0, n, (n_boot, n))
    pooled = singles[:, idx].transpose(1, 0, 2).reshape(n_boot, -1)
    red = 100 * (1 - np.median(ensemble[idx], axis=1) / np.median(pooled, axis=1))
    return float(np.percentile(red, 2.5)), float(np.percentile(red, 97.5))


def iqm(x, axis=-1):
    """The interquartile mean along ``axis`` (rliable's IQM, ``scipy.stats.trim_mean(x, 0.25)``): the mean of the
    values left when the ``int(n / 4)`` lowest and as many highest of the ``n`` are cut."""
    x = np.moveaxis(np.asarray(x, float), axis, -1)
    n = x.shape[-1]
    k = int(0.25 * n)
    return np.mean(np.partition(x, (k, n - k - 1), axis=-1)[..., k:n - k], axis=-1)


STATISTICS = {"median": np.median, "mean": np.mean, "IQM": iqm}  # each f(x, axis): a number over seeds


def share_deciding(estimates, wrong, above):
    """The share of simulated studies (their estimates ``(S,)``) whose 95 % interval leaves out ``wrong`` on the side
    ``above`` (the interval above ``wrong``) or below it. A study's interval is its estimate plus the 2.5 and 97.5 %
    quantiles of all the studies' estimates about their median (the spread of a study of that size)."""
    estimates = np.asarray(estimates, float)
    lo, hi = np.percentile(estimates, [2.5, 97.5]) - np.median(estimates)
    return float(np.mean(estimates + lo > wrong) if above else np.mean(estimates + hi < wrong))


def wilson_deciding(p, n):
    """The chance that ``n`` trials, each a success with chance ``p``, give a Wilson interval (:func:`wilson_interval`)
    that leaves out 50 % on ``p``'s side (0 where ``p`` is 50 %)."""
    if p == 0.5:
        return 0.0
    total = 0.0
    for k in range(n + 1):
        lo, hi = wilson_interval(k, n)
        if (lo > 50) if p > 0.5 else (hi < 50):
            total += _binomial_pmf(k, n, p)
    return min(1.0, total)


def _binomial_pmf(k, n, p):
    if p in (0.0, 1.0):
        return float(k == n * p)
    return exp(lgamma(n + 1) - lgamma(k + 1) - lgamma(n - k + 1) + k * log(p) + (n - k) * log(1 - p))
