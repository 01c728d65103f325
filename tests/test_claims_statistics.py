"""The report's statistics beyond the median's verdict: F3's claims by their size (kind 'lower'), the mean and the
interquartile mean beside the median, and how many seeds a claim would need to tell the paper's value from no
effect; and that none of it moves a number or a verdict of the claims the report had before."""
import time
from statistics import NormalDist

import numpy as np
import pytest

from kmpc import metrics
from kmpc.stats import STATISTICS, band_reduction_pct, bootstrap_reduction, interval_verdict, iqm, \
    median_reduction_pct, percentile_interval, pooled_band, pooled_median, reduction_pct, resampled_reduction, \
    resampled_share, stratified, wilson_deciding
from kmpc.study.claims import CLAIMS, Claim
from kmpc.study.report import _needed, claim_lines, load_results, needed_lines, per_seed_lines, render, \
    statistic_lines
from kmpc.study.verdicts import _run_statistic, seeds_needed, summaries, summary

F3_MEDIAN = {"equal": "F3_equal_vs_individual_median_steady_state_reduction_pct",
             "different": "F3_different_vs_individual_median_steady_state_reduction_pct"}
F3_BAND = {"equal": "F3_equal_vs_individual_band_steady_state_reduction_pct",
           "different": "F3_different_vs_individual_band_steady_state_reduction_pct"}
SINGLES = [f"KNODE {i + 1} (w={8 * (i + 1)})" for i in range(5)]


def test_the_lower_kind_agrees_above_zero_disagrees_below_and_holds_zero_inconclusive():
    v = lambda lo, hi: interval_verdict("lower", True, lo, hi)
    assert v(1e-9, 5.0) == v(0.1, 0.2) == "agrees"
    assert v(0.0, 5.0) == v(-5.0, 0.0) == v(-1.0, 1.0) == v(0.0, 0.0) == "inconclusive", "an interval holding 0"
    assert v(-5.0, -1e-9) == "disagrees (the opposite effect)"
    assert interval_verdict("lower", 50.0, 1.0, 2.0) == "agrees", "the paper gives no size: P plays no part"
    new = [c for c in CLAIMS.values() if c.kind == "lower"]
    assert {c.id for c in new} == set(F3_MEDIAN.values()) | set(F3_BAND.values())
    assert all(c.paper is True and c.sensitivity is None and c.per_run for c in new)
    assert "F3_ensembles_lower_median" in CLAIMS and "F3_ensembles_lower_spread" in CLAIMS, "the yes/no rows stay"


def steady_state(r, ensembles, n=30):
    """A seed's per-run steady-state errors: five single models spread over [0, 4] (pooled median 2, band 4) and the
    ensembles ``{name: (centre, half-width)}`` uniformly about their centres."""
    table = {k: list(np.linspace(0, 4, n)[r.permutation(n)]) for k in SINGLES}
    for name, (c, w) in ensembles.items():
        table[name] = list(c + w * np.linspace(-1, 1, n)[r.permutation(n)])
    return table


def test_f3_by_its_size_on_seeds_whose_answer_is_known():
    r = np.random.default_rng(3)
    # Equal: median 1 (50 % below the singles' 2), band 1 (75 % narrower than 4); Different: median 3.75 (87.5 %
    # above), band 0.5 (87.5 % narrower)
    seeds = {k: {"F3_cl_plots": {"per_run_steady_state": steady_state(r, {metrics.EQUAL: (1.0, 0.5),
                                                                          metrics.DIFFERENT: (3.75, 0.25)})}}
             for k in range(6)}
    s = summaries(seeds, n_boot=500)
    expect = {F3_MEDIAN["equal"]: (50.0, "agrees"), F3_MEDIAN["different"]: (-87.5, "disagrees (the opposite effect)"),
              F3_BAND["equal"]: (75.0, "agrees"), F3_BAND["different"]: (87.5, "agrees")}
    for cid, (value, verdict) in expect.items():
        assert s[cid]["per_seed"] == pytest.approx({k: value for k in seeds}, abs=1e-9), cid
        assert s[cid]["verdict"] == verdict and s[cid]["resampled"] == "seeds and runs", cid
        lo, hi = s[cid]["interval"]
        assert lo <= value + 1e-9 and value - 1e-9 <= hi
    assert s["F3_ensembles_lower_median"]["verdict"] == "not run", "the yes/no rows read the seed's own verdict"
    text = "\n".join(claim_lines(seeds, s))
    assert "| F3 cl_plots | median steady-state error of Equal below the single models' median, by [%] | > 0 | " \
        "50.0 |" in text


def test_a_seeds_number_and_its_bootstrap_are_one_definition_the_sensitivity_studys():
    """On the committed seeds: each new claim's value is its bootstrap statistic on the runs as drawn, and the median's
    is the sensitivity study's ``equal_ss_reduction_pct`` (``stats.median_reduction_pct`` of the pooled singles)."""
    results = load_results()
    checked = 0
    for d in results.values():
        table = d.get("F3_cl_plots", {}).get("per_run_steady_state")
        if table is None:
            continue
        singles = [k for k in table if k.startswith("KNODE ") and "pooled" not in k]
        base = metrics.pool(table, singles)
        for cid in list(F3_MEDIAN.values()) + list(F3_BAND.values()):
            c = CLAIMS[cid]
            f, n = _run_statistic(c, d)
            assert f(np.arange(n)[None])[0] == pytest.approx(c.ours(d), abs=1e-9)
        assert CLAIMS[F3_MEDIAN["equal"]].ours(d) == median_reduction_pct(table[metrics.EQUAL], base)
        assert CLAIMS[F3_BAND["different"]].ours(d) == band_reduction_pct(table[metrics.DIFFERENT], base)
        checked += 1
    assert checked >= 5


def test_the_bootstraps_pooled_median_and_band_are_numpys_bit_for_bit():
    r = np.random.default_rng(5)
    for L, n in ((5, 30), (1, 30), (3, 7), (1, 1), (2, 5)):
        x = np.round(r.lognormal(size=(L, n)), 1)    # ties too
        J = r.integers(0, n, (50, n))
        assert np.array_equal(pooled_median(x, J), [np.median(x[:, j]) for j in J]), (L, n)
        assert np.array_equal(pooled_band(x, J), [np.ptp(x[:, j]) for j in J]), (L, n)


def test_a_resampled_reduction_or_share_is_the_estimator_on_each_row_of_drawn_runs():
    r = np.random.default_rng(8)
    singles, mine, other = np.round(r.lognormal(size=(5, 30)), 2), r.lognormal(size=30), r.lognormal(size=30)
    J = r.integers(0, 30, (40, 30))
    assert np.array_equal(resampled_reduction(mine, singles, J),
                          [median_reduction_pct(mine[j], singles[:, j]) for j in J])
    assert np.array_equal(resampled_reduction(mine, singles, J, "band"),
                          [band_reduction_pct(mine[j], singles[:, j]) for j in J])
    assert np.array_equal(resampled_share(mine, other, J), [100 * np.mean(mine[j] < other[j]) for j in J])
    assert reduction_pct(singles, mine) == median_reduction_pct(mine, singles.ravel())
    idx = np.random.default_rng(0).integers(0, 30, (300, 30))
    assert bootstrap_reduction(singles, mine, 300) == percentile_interval(resampled_reduction(mine, singles, idx))


def test_a_stratified_draw_picks_seeds_then_one_of_each_picked_seeds_run_resamples():
    values, draws = np.array([1.0, 2.0, 3.0]), np.arange(12.0).reshape(3, 4)   # seed i's resamples: 4 i .. 4 i + 3
    assert np.array_equal(stratified(np.random.default_rng(1), values, None, (5, 3)),
                          values[np.random.default_rng(1).integers(0, 3, (5, 3))])
    got = stratified(np.random.default_rng(2), values, draws, (500, 7))
    r = np.random.default_rng(2)
    pick = r.integers(0, 3, (500, 7))
    assert np.array_equal(got, draws[pick, r.integers(0, 4, (500, 7))]), "seeds first, then their runs, as drawn"
    assert np.array_equal(got // 4, pick) and set(np.unique(got % 4)) == {0, 1, 2, 3}


def test_the_mean_and_the_iqm_are_numpys_and_scipys():
    x = np.array([76.7, 36.7, 3.3, 73.3, 13.3, 30.0, 36.7, 66.7, 56.7, 13.3])
    assert iqm(x) == pytest.approx(np.mean(np.sort(x)[2:8])) and STATISTICS["mean"](x) == np.mean(x)
    scipy_stats = pytest.importorskip("scipy.stats")
    m = np.random.default_rng(0).lognormal(size=(9, 13))
    for axis in (0, 1):
        assert iqm(m, axis=axis) == pytest.approx(scipy_stats.trim_mean(m, 0.25, axis=axis))
    assert iqm([5.0, 1.0, 3.0]) == 3.0, "fewer than four values: none cut"
    claim = Claim("x_pct", "F0", "a number", "reduction", 10.0, ("x",))
    s = summary(claim, {k: {"x": v} for k, v in enumerate(x)}, n_boot=400)
    assert s["by"]["mean"]["value"] == pytest.approx(np.mean(x)) and s["by"]["IQM"]["value"] == pytest.approx(40.0167, 1e-4)
    assert s["by"]["median"]["value"] == s["median"] == np.median(x) and s["by"]["median"]["interval"] == s["interval"]


def test_f2s_share_by_median_iqm_and_mean_on_the_committed_ten_seeds():
    """An independent recomputation gave 36.7 [15.0, 66.7] (median), 40.0 [20.6, 61.7] (IQM), 40.7 [25.0, 57.0] (mean)."""
    ten = {k: d for k, d in load_results().items() if k < 10}
    s = summary(CLAIMS["F2_different_beats_equal_share_pct"], ten)
    if s["seeds"] < 10:
        pytest.skip("the ten seeds' F2 results are not all committed")
    for name, (value, lo, hi) in {"median": (36.7, 15.0, 66.7), "IQM": (40.0, 20.6, 61.7),
                                  "mean": (40.7, 25.0, 57.0)}.items():
        b = s["by"][name]
        assert round(b["value"], 1) == value and b["interval"] == pytest.approx((lo, hi), abs=2.5), (name, b)
    assert s["by"]["mean"]["verdict"] == "disagrees (no effect found)" and s["verdict"] == "inconclusive"


def spread_claim(sd, paper=30.0, centre=15.0, k=41):
    """A reduction claim over ``k`` seeds (no per-run values) whose values are the normal distribution's quantiles
    about ``centre`` (their median and mean) with standard deviation ``sd`` exactly, and its summary."""
    z = np.array([NormalDist().inv_cdf((i + 0.5) / k) for i in range(k)])
    values = centre + sd * z / z.std()
    claim = Claim("x_pct", "F0", "a number", "reduction", paper, ("x",))
    return claim, summary(claim, {i: {"x": v} for i, v in enumerate(values)}, n_boot=400)


def test_more_spread_needs_more_seeds_and_p_equal_to_z_no_study():
    needed = {}
    for sd in (5.0, 20.0, 40.0, 60.0, 150.0, 300.0):
        claim, s = spread_claim(sd)
        r = {m: seeds_needed(claim, s, m) for m in STATISTICS}
        assert r["median"] == seeds_needed(claim, s, "median"), "deterministic"
        assert r["median"]["against"] == (0.0, True), "15 lies nearer P = 30 than Z = 0: Z is the one to leave out"
        needed[sd] = {m: x["needed"] or np.inf for m, x in r.items()}
        # the mean: 80 % of studies decide where 15 > (1.96 + 0.84) sd / sqrt(n): the first size of at least that n
        n_mean = (2.8 * sd / 15) ** 2
        assert needed[sd]["mean"] == min((n for n in (10, 20, 40, 60, 100, 200, 400, 1000) if n >= n_mean),
                                         default=np.inf), (sd, needed[sd])
    for m in STATISTICS:
        by = [needed[sd][m] for sd in needed]
        assert by == sorted(by) and by[0] == 10 and by[-1] == np.inf, (m, by)
    assert needed[40.0]["median"] > needed[40.0]["mean"], "the median needs more seeds than the mean for normal values"
    assert _needed(dict(needed=10, against=(0.0, True))) == "≤ 10" and _needed(dict(needed=40, against=(0, 1))) == "40"
    assert _needed(dict(needed=400, against=(0.0, True))) == "> 100 (reached at 400)"
    assert _needed(dict(needed=None, against=(0.0, True))) == "no affordable study (not by 1000)"
    claim, s = spread_claim(5.0, paper=0.0)      # P = Z: nothing to tell apart
    r = seeds_needed(claim, s)
    assert r["needed"] is None and r["against"] is None and _needed(r) == "no affordable study (P = Z)"
    # yes/no: the Wilson interval of a study of n seeds
    yes = CLAIMS["F3_ensembles_lower_median"]
    assert seeds_needed(yes, dict(held=5, seeds=5))["needed"] == 10
    assert seeds_needed(yes, dict(held=2, seeds=4))["needed"] is None and wilson_deciding(0.5, 100) == 0.0
    four = seeds_needed(yes, dict(held=4, seeds=5))
    assert four["shares"][10] < 0.8 <= four["shares"][20] and four["needed"] == 20


def test_the_claims_the_report_had_keep_their_numbers_and_verdicts():
    """Today's committed rows of the claims that were there before, from the same seeds (F1 and F2: seeds 0-9, F3 and
    F4: seeds 0-4), are rendered unchanged beside the new ones."""
    results = load_results()
    if not set(range(10)) <= set(results):
        pytest.skip("seeds 0-9 are not all committed")
    ten, five = {k: results[k] for k in range(10)}, {k: results[k] for k in range(5)}
    old = [c for c in CLAIMS.values() if c.kind != "lower"]
    s = {c.id: summary(c, five if c.id.startswith(("F3", "F4")) else ten) for c in CLAIMS.values()}
    text = "\n".join(claim_lines(ten, s) + per_seed_lines(ten, s))
    assert len(old) == 12 and all(row in text for row in BEFORE.strip().splitlines())


BEFORE = """
| F1 stats_pen | one-step MSE: median of Equal below the single models' median, by [%] | 18.1 | 27.4 | 11.0 .. 35.8 | 10 | agrees |
| F1 stats_pen | one-step MSE: median of Different below the single models' median, by [%] | 56.2 | 47.5 | 41.8 .. 53.1 | 10 | agrees in direction |
| F2 stats_quad | one-step MSE: share of test runs where Different beats Equal [%] | 60.0 | 36.7 | 16.7 .. 66.7 | 10 | inconclusive |
| F2 stats_quad | one-step MSE: share of test runs where Equal beats the average model [%] | 100.0 | 100.0 | 100.0 .. 100.0 | 10 | agrees |
| F2 stats_quad | one-step MSE: share of test runs where Different beats the average model [%] | 100.0 | 100.0 | 100.0 .. 100.0 | 10 | agrees |
| F3 cl_plots | both ensembles: smaller median steady-state error than the single models | yes | holds in 4 of 5 seeds | 37.6 .. 96.4 % of seeds | 5 | inconclusive |
| F3 cl_plots | both ensembles: narrower min-max band of steady-state error | yes | holds in 5 of 5 seeds | 56.6 .. 100.0 % of seeds | 5 | agrees |
| F4 cl_quad | position MSE: median of Equal below KNODE-MPC's, by [%] | 3.8 | -0.2 | -0.6 .. 0.8 | 5 | disagrees (no effect found) |
| F4 cl_quad | position MSE: median of Different below KNODE-MPC's, by [%] | 1.7 | -0.2 | -0.6 .. 0.8 | 5 | disagrees (no effect found) |
| F4 cl_quad | velocity MSE: median of Equal below KNODE-MPC's, by [%] | 24.1 | 0.0 | -0.4 .. 0.3 | 5 | disagrees (no effect found) |
| F4 cl_quad | velocity MSE: median of Different below KNODE-MPC's, by [%] | 10.4 | -0.0 | -0.4 .. 0.3 | 5 | disagrees (no effect found) |
| F4 cl_quad | one test case: both ensembles' position MSE below every single model's | yes | holds in 0 of 5 seeds | 0.0 .. 43.4 % of seeds | 5 | disagrees |
| F1_equal_vs_individual_median_reduction_pct | 47.5 | 6.7 | 32.1 | 28.5 | 26.2 | 16.1 | 33.8 | 31.7 | -19.1 | 12.5 | seeds and runs |
| F1_different_vs_individual_median_reduction_pct | 55.6 | 48.5 | 54.4 | 46.4 | 34.6 | 49.4 | 43.8 | 51.3 | 36.1 | 43.3 | seeds and runs |
| F2_different_beats_equal_share_pct | 76.7 | 36.7 | 3.3 | 73.3 | 13.3 | 30.0 | 36.7 | 66.7 | 56.7 | 13.3 | seeds and runs |
| F2_equal_beats_average_share_pct | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | seeds |
| F2_different_beats_average_share_pct | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 96.7 | 100.0 | seeds |
| F3_ensembles_lower_median | yes | yes | yes | yes | no | - | - | - | - | - | - |
| F3_ensembles_lower_spread | yes | yes | yes | yes | yes | - | - | - | - | - | - |
| F4_position_mse_reduction_equal_pct | -0.3 | 1.6 | -0.5 | 0.5 | -0.2 | - | - | - | - | - | seeds and runs |
| F4_position_mse_reduction_different_pct | -0.3 | 1.6 | -0.5 | 0.5 | -0.2 | - | - | - | - | - | seeds and runs |
| F4_velocity_mse_reduction_equal_pct | 0.3 | 0.0 | -0.7 | 0.3 | -0.1 | - | - | - | - | - | seeds and runs |
| F4_velocity_mse_reduction_different_pct | 0.2 | -0.0 | -0.7 | 0.3 | -0.2 | - | - | - | - | - | seeds and runs |
| F4_single_case_ensembles_below_singles | no | no | no | no | no | - | - | - | - | - | - |
"""


def synthetic_seed(seed, r, n=30):
    """One seed's results with every claim's values (per run where the claims have them), of one setup."""
    runs = lambda gain: {metrics.EQUAL: list(r.lognormal(0, 0.3, n) * (1 - gain)),
                         metrics.DIFFERENT: list(r.lognormal(0, 0.3, n) * (1 - 2 * gain))} | \
        {k: list(r.lognormal(0, 0.3, n)) for k in SINGLES}
    red = lambda t, name: reduction_pct(np.array([t[k] for k in SINGLES]), np.array(t[name]))
    beats = lambda t: 100 * float(np.mean(np.array(t[metrics.DIFFERENT]) < np.array(t[metrics.EQUAL])))
    f1, f2, f3, pos, vel = runs(0.2), runs(0.05), runs(0.1), runs(0.01), runs(0.0)
    case = {k: float(v[0]) for k, v in pos.items()}
    return {"profile": "paper", "seed": seed, "provenance": {"pendulum": {"data": {"setup": "s", "key": str(seed)}}},
            "F1_stats_pen": {"per_trajectory_one_step": f1, "one_step": {
                "equal_reduction_pct": red(f1, metrics.EQUAL), "different_reduction_pct": red(f1, metrics.DIFFERENT)}},
            "F2_stats_quad": {"per_trajectory_one_step": f2, "one_step": {
                "different_beats_equal_pct": beats(f2), "equal_beats_average_pct": 100.0,
                "different_beats_average_pct": 100.0 - 3.3 * (seed % 2)}},
            "F3_cl_plots": {"per_run_steady_state": f3, "verdict": {
                "ensembles_lower_median": bool(seed % 4), "ensembles_lower_spread": True}},
            "F4_cl_quad": {"position_mse": pos, "velocity_mse": vel, "single_case": case} | {
                f"{part}_reduction_{short}_pct": red(t, name) for part, t in (("position", pos), ("velocity", vel))
                for short, name in (("equal", metrics.EQUAL), ("different", metrics.DIFFERENT))}}


def test_the_report_of_sixty_seeds(tmp_path):
    """Every new table over sixty seeds, and the time the report takes (printed: the report is made after every seed,
    and should take well under 20 s; not asserted, machines differ)."""
    r = np.random.default_rng(60)
    results = {k: synthetic_seed(k, r) for k in range(60)}
    start = time.perf_counter()
    text = render(results, folder=tmp_path)
    seconds = time.perf_counter() - start
    print(f"\nthe report of 60 synthetic seeds: {seconds:.1f} s")
    s = summaries(results)
    assert all(q["seeds"] == 60 for q in s.values()) and "Seeds pooled: 0, 1, 2," in text
    stats, needed = statistic_lines(s), needed_lines(s)
    assert len(stats) == 2 + sum(c.kind != "yes/no" for c in CLAIMS.values()) and len(needed) == 2 + len(CLAIMS)
    assert all(row in text for row in stats + needed)
    row = next(x for x in needed if f"| {F3_MEDIAN['equal']} |" in x)
    assert "| > 0 |" in row and "| Z (0.0) | seeds and runs | 60 |" in row
