"""The statistics behind the verdicts, and the variants of the sensitivity study."""
from dataclasses import replace

import numpy as np
import pytest

from kmpc import params
from kmpc.sensitivity import CLAIMS, VARIANTS, Variant, table, variant_config
from kmpc.stats import binomial_two_sided_p, bootstrap_reduction, reduction_pct, wilson_interval


def test_binomial_test_and_wilson_interval():
    assert binomial_two_sided_p(15, 30) == pytest.approx(1.0)
    assert binomial_two_sided_p(18, 30) == pytest.approx(0.3616, abs=1e-4)   # the paper's 18 of 30
    assert binomial_two_sided_p(30, 30) == pytest.approx(2 * 0.5 ** 30)
    lo, hi = wilson_interval(18, 30)
    assert lo < 60 < hi and hi - lo < 40
    assert wilson_interval(0, 30)[0] == pytest.approx(0, abs=1e-12)


def test_bootstrap_interval_holds_the_value_and_narrows_with_runs():
    rng = np.random.default_rng(0)
    singles, ens = rng.lognormal(0, 0.3, (5, 30)), 0.8 * rng.lognormal(0, 0.3, 30)
    value = reduction_pct(singles, ens)
    lo, hi = bootstrap_reduction(singles, ens)
    assert lo < value < hi
    big_s, big_e = rng.lognormal(0, 0.3, (5, 3000)), 0.8 * rng.lognormal(0, 0.3, 3000)
    lo2, hi2 = bootstrap_reduction(big_s, big_e, n_boot=500)
    assert hi2 - lo2 < (hi - lo) / 3 and lo2 < 20 < hi2


def test_a_variant_changes_only_its_settings():
    v = VARIANTS["best-epoch"]
    case = variant_config(params.PENDULUM, v)
    assert case.training.keep_best_epoch is True
    assert replace(case, training=params.PENDULUM.training) == params.PENDULUM
    with pytest.raises(ValueError, match="no such settings"):
        variant_config(params.PENDULUM, Variant("bad", "", {"plant": {"m_true": 1.0}}))
    with pytest.raises(TypeError):
        variant_config(params.PENDULUM, Variant("bad", "", {"training": {"epochz": 1}}))


def test_the_table_reads_every_claim_per_seed():
    summary = {"summary_one_step": {k: float(i) for i, (_, _, k) in enumerate(CLAIMS.values())}}
    data = {"headline": {"pendulum": {"0": summary, "1": summary}, "quadrotor": {"0": summary}}}
    rows = table(data)["headline"]
    assert len(rows["F1 Equal below singles, one-step [%]"]) == 2 and len(rows["F2 Equal beats the average model [% of runs]"]) == 1
