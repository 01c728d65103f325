"""The report is generated, never typed; its verdicts follow their intervals as the report says; it pools only seeds
of one setup and sets beside the claims only a sensitivity study of the same code; every claim is defined once."""
import json
import os
import pathlib

import numpy as np
import pytest

from kmpc.profiles import get_profile
from kmpc.stats import interval_verdict, yes_no_verdict
from kmpc.study.claims import BASELINES, CLAIMS, CLOSED_LOOP_COLUMNS, PREDICTION_COLUMNS, REGISTRY
from kmpc.study.report import README, figures_dir, load_results, pooled, readme_with_table, render
from kmpc.study.sensitivity.report import sensitivity_lines
from kmpc.study.verdicts import summary


def test_committed_report_is_what_the_report_command_makes():
    text = render(load_results())
    assert (figures_dir() / "REPORT.md").read_text() == text, "figures/REPORT.md is stale: run `python -m kmpc report`"
    readme = README.read_text()
    assert readme_with_table(readme, text) == readme, "README's headline table is stale: run `python -m kmpc report`"


def test_verdict_rules():
    assert interval_verdict("reduction", 18.1, 10.0, 30.0) == "agrees"
    assert interval_verdict("reduction", 18.1, -5.0, 30.0) == "inconclusive"
    assert interval_verdict("reduction", 56.2, 20.0, 40.0) == "agrees in direction"
    assert interval_verdict("reduction", 3.8, -1.0, 1.0) == "disagrees (no effect found)"
    assert interval_verdict("reduction", 3.8, -9.0, -2.0) == "disagrees (the opposite effect)"
    assert interval_verdict("share", 60.0, 52.0, 58.0) == "agrees in direction"
    assert interval_verdict("share", 60.0, 10.0, 40.0) == "disagrees (the opposite effect)"
    assert yes_no_verdict(3, 3)[0] == "inconclusive", "three seeds of three cannot exclude a coin flip"
    assert yes_no_verdict(5, 5)[0] == "agrees" and yes_no_verdict(0, 5)[0] == "disagrees"


def fake_seed(seed, ens, singles, setup="a"):
    """A seed's results with one reduction claim's per-run values and a provenance of setup ``setup``."""
    from kmpc.stats import reduction_pct
    table = {"EnKNODE Equal": list(ens)} | {f"KNODE {i + 1} (w=8)": list(v) for i, v in enumerate(singles)}
    return {"F1_stats_pen": {"per_trajectory_one_step": table,
                             "one_step": {"equal_reduction_pct": reduction_pct(np.array(singles), np.array(ens))}},
            "provenance": {"pendulum": {"data": {"key": f"k{seed}", "setup": setup, "code": setup}}}}


def test_the_interval_is_a_stratified_bootstrap_over_seeds_and_their_runs():
    claim = CLAIMS["F1_equal_vs_individual_median_reduction_pct"]
    r = np.random.default_rng(0)
    runs = lambda n, scale: (scale * r.lognormal(0, 0.3, n), r.lognormal(0, 0.3, (5, n)))
    few = {k: fake_seed(k, *runs(10, 0.8)) for k in range(3)}
    many = {k: fake_seed(k, *runs(200, 0.8)) for k in range(10)}
    s_few, s_many = summary(claim, few, 1000), summary(claim, many, 1000)
    assert s_few["resampled"] == "seeds and runs" and s_few["seeds"] == 3
    for s in (s_few, s_many):
        lo, hi = s["interval"]
        assert lo <= s["median"] <= hi and s["median"] == np.median(list(s["per_seed"].values()))
    assert np.ptp(s_many["interval"]) < np.ptp(s_few["interval"]), "more seeds and runs: a narrower interval"
    assert 10 < s_many["median"] < 30 and s_many["verdict"] == "agrees", "an ensemble 20 % below its singles"
    assert summary(claim, {0: fake_seed(0, *runs(10, 0.8))} | {1: {}}, 200)["seeds"] == 1, "a seed without the claim"


def test_only_seeds_of_one_setup_are_pooled_and_the_others_are_named():
    r = np.random.default_rng(1)
    seed = lambda k, setup: fake_seed(k, r.lognormal(0, 0.3, 10), r.lognormal(0, 0.3, (5, 10)), setup)
    results = {0: seed(0, "new"), 1: seed(1, "new"), 2: seed(2, "old"), 3: {"F1_stats_pen": {}}}
    keep, excluded = pooled(results)
    assert list(keep) == [0, 1]
    assert "made by other code or parameters (pendulum data)" in excluded[2] and "no provenance" in excluded[3]
    text = render(results, folder=pathlib.Path("no such folder"))
    assert "Seeds pooled: 0, 1," in text and "Not pooled: seed 2, made by other code" in text


def test_the_sensitivity_headline_is_made_by_the_claims_stages_and_other_code_is_labelled(tmp_path):
    from kmpc.study import stages
    from kmpc.study.sensitivity import run as sensitivity
    from kmpc.study.provenance import seed_provenance
    prof = get_profile("paper", 3)
    for name in sensitivity.SYSTEMS:  # the same keys: the headline variant reads the claims' cached stages
        assert stages.provenance(sensitivity.variant_system(name, "headline"), prof) == seed_provenance(prof)[name]
    results = {0: fake_seed(0, [1.0, 2.0], [[2.0, 3.0]] * 5)}
    value = results[0]["F1_stats_pen"]["one_step"]["equal_reduction_pct"]
    entry = lambda v, code: {"summary_one_step": {"equal_reduction_pct": v, "different_reduction_pct": 1.0,
                                                  "different_beats_equal_pct": 50.0},
                             "provenance": {"data": {"key": "k0", "setup": code, "code": code}}}
    (tmp_path / "sensitivity.json").write_text(json.dumps({"headline": {"pendulum": {"0": entry(value, "a")}}}))
    text = "\n".join(sensitivity_lines(tmp_path, results))
    assert "Made by the code of the claims above" in text and "headline row holds seeds" not in text
    # a headline row over other seeds than the claims' (a study made seed by seed) says so, beside the two tables
    (tmp_path / "sensitivity.json").write_text(json.dumps({"headline": {"pendulum": {"0": entry(value, "a"),
                                                                                     "1": entry(2.0, "a")}}}))
    assert "Its headline row holds seeds 0, 1, the claims above seeds 0: where the seeds differ, so may the " \
        "medians." in "\n".join(sensitivity_lines(tmp_path, results))
    (tmp_path / "sensitivity.json").write_text(json.dumps({"headline": {"pendulum": {"0": entry(value + 1, "a")}}}))
    text = "\n".join(sensitivity_lines(tmp_path, results))  # said in one line, with what to run; no table
    assert "Stale, not shown**: the sensitivity study's headline" in text and "python -m kmpc sensitivity" in text
    assert "differs from the claims' results of the same stages" in text and "| variant |" not in text
    (tmp_path / "sensitivity.json").write_text(json.dumps({"headline": {"pendulum": {"0": entry(value + 1, "b")}}}))
    assert "Made by other code than the claims above" in "\n".join(sensitivity_lines(tmp_path, results))

    # the closed-loop headline too: F4's value of a seed must be the claims' own
    results[0]["F4_cl_quad"] = {"position_reduction_equal_pct": 1.5}
    results[0]["provenance"]["quadrotor"] = {"data": {"key": "q0", "setup": "a", "code": "a"}}
    from kmpc.study.claims import CLOSED_LOOP_COLUMNS
    keys = {q.sensitivity.key[-1]: 0.0 for q in CLOSED_LOOP_COLUMNS.values() if q.sensitivity.system == "quadrotor"}
    closed = lambda v: {"closed_loop": {"headline": {"quadrotor": {"0": keys | {
        "position_reduction_equal_pct": v, "provenance": {"data": {"key": "q0", "setup": "a", "code": "a"}}}}}}}
    (tmp_path / "sensitivity.json").write_text(json.dumps(closed(1.5)))
    assert "Made by the code of the claims above" in "\n".join(sensitivity_lines(tmp_path, results))
    (tmp_path / "sensitivity.json").write_text(json.dumps(closed(2.5)))
    assert "headline (F4 Equal below KNODE-MPC, position MSE [%], seed 0: 2.5)" in \
        "\n".join(sensitivity_lines(tmp_path, results))


def test_every_claim_and_baseline_is_defined_once_and_read_from_the_results():
    assert len({q.id for q in REGISTRY}) == len(REGISTRY) == len(CLAIMS) + len(BASELINES)
    assert all(c.kind in ("reduction", "share", "lower", "yes/no") and c.paper is not None for c in CLAIMS.values())
    assert all(b.paper is None for b in BASELINES)
    labels = [q.sensitivity.label for q in REGISTRY if q.sensitivity]
    assert len(set(labels)) == len(labels) == len(PREDICTION_COLUMNS) + len(CLOSED_LOOP_COLUMNS)
    text = render(load_results())
    assert all(c.text in text for c in CLAIMS.values()) and all(b.text in text for b in BASELINES if b.report)


def test_seed_switch_moves_cache_and_results_and_rejects_bad_values(monkeypatch):
    p0, p2 = get_profile("paper", 0), get_profile("paper", 2)
    assert p2.seed == 2 and p2.cache_dir != p0.cache_dir and p2.out_dir == figures_dir() / "seeds" / "seed2"
    monkeypatch.setenv("KMPC_SEED", "two")
    with pytest.raises(ValueError, match="KMPC_SEED must be a non-negative integer"):
        get_profile("quick")
    monkeypatch.setenv("KMPC_SEED", "-1")
    with pytest.raises(ValueError, match="non-negative"):
        get_profile("quick")


def test_output_root_moves_figures_and_results_but_not_the_cache(monkeypatch, tmp_path):
    p = get_profile("paper", 1)
    cache = p.cache_dir
    monkeypatch.setenv("KMPC_OUTPUT_ROOT", str(tmp_path))
    assert figures_dir() == tmp_path / "figures" and p.out_dir == tmp_path / "figures" / "seeds" / "seed1"
    assert get_profile("quick").out_dir == tmp_path / "build" / "quick" and p.cache_dir == cache


def test_the_mismatch_sweep_sets_the_ensembles_gain_beside_the_room_single_models_leave():
    from kmpc.study.sensitivity.report import headroom_pct, mismatch_lines, mismatch_rows
    entry = lambda room, gain: {"position_room_pct": room, "position_nominal_gap_pct": 100.0,
                                "position_reduction_equal_pct": gain, "position_reduction_different_pct": gain / 2,
                                "velocity_room_pct": room, "velocity_nominal_gap_pct": 100.0,
                                "velocity_reduction_equal_pct": gain, "velocity_reduction_different_pct": gain / 2}
    data = {"closed_loop": {"headline": {"quadrotor": {"0": entry(4.0, 0.1), "1": entry(3.0, -0.2)},
                                         "pendulum": {"0": {"equal_ss_reduction_pct": 5.0}}},   # no room recorded
                            "drag-x10": {"quadrotor": {"0": entry(40.0, 10.0)}},
                            "drag-x3": {"quadrotor": {"1": entry(20.0, 2.0)}},
                            "no-terminal-set": {"quadrotor": {"0": entry(1.0, 1.0)}}}}          # not a mismatch level
    rows = mismatch_rows(data)
    assert [r[:5] for r in rows] == [("quadrotor", "headline", "drag x1", "position MSE", 2),
                                     ("quadrotor", "headline", "drag x1", "velocity MSE", 2),
                                     ("quadrotor", "drag-x3", "drag x3", "position MSE", 1),   # by the size of the drag
                                     ("quadrotor", "drag-x3", "drag x3", "velocity MSE", 1),
                                     ("quadrotor", "drag-x10", "drag x10", "position MSE", 1),
                                     ("quadrotor", "drag-x10", "drag x10", "velocity MSE", 1)]
    assert rows[0][5]["room"] == [4.0, 3.0] and rows[0][5]["equal"] == [0.1, -0.2]
    # T = 1, N = 2 (gap 100 %), room 40 %: S = 1.4, so true-model MPC lies 0.4 / 1.4 below the singles
    assert rows[4][5]["headroom"] == [pytest.approx(100 * 0.4 / 1.4)]
    assert headroom_pct(50.0, None) == 100.0   # true-model MPC settles exactly: all of the singles' error is room
    text = "\n".join(mismatch_lines(data))
    assert ("| quadrotor | drag-x10 | drag x10 | position MSE | 28.6 [28.6 .. 28.6] | 40.0 [40.0 .. 40.0] "
            "| 10.0 [10.0 .. 10.0] | 5.0 [5.0 .. 5.0] | 1 |") in text
    assert mismatch_lines({"closed_loop": {}}) == []


def test_the_mismatch_levels_are_read_from_the_variants():
    from kmpc.study.sensitivity.report import mismatch_level
    assert mismatch_level("pendulum", "mass-0.40")[1] == "true mass 0.4 kg"
    assert mismatch_level("pendulum", "mass-0.80")[0] < mismatch_level("pendulum", "headline")[0] \
        < mismatch_level("pendulum", "mass-0.40")[0]
    assert [mismatch_level("quadrotor", n)[0] for n in ("headline", "drag-x3", "drag-x10")] == [1.0, 3.0, 10.0]


def test_results_record_the_machine_and_the_report_names_it(monkeypatch, tmp_path):
    """Float results agree across CPUs only to rounding: every results file says which CPU made it."""
    from kmpc.results import load, machine, record
    from kmpc.study.report import run_lines
    monkeypatch.setenv("KMPC_OUTPUT_ROOT", str(tmp_path))
    prof = get_profile("quick", 3)
    record("A", dict(x=1), prof)
    m = load(prof)["machine"]
    assert m == machine() and isinstance(m["cpu"], str) and m["cpu"] and set(m["simd"]) <= {"avx2", "fma", "avx512f"}
    lines = run_lines({3: load(prof), 4: {"profile": "quick"}})
    assert m["cpu"] in lines[2] and "not recorded" in lines[3]
    # seen from a notebook of a seed's run (07): its provenance is recorded first, its time at the end
    record("provenance", {"pendulum": {}}, prof)
    assert "| in progress (this run) |" in run_lines({3: load(prof)})[2]
    record("run_partial", dict(notebook_seconds={"01_a.ipynb": 6.0}, prediction_stages_seconds=0.0,
                               total_seconds=6.0), prof)
    assert "| 0.1 min (its notebooks, summed over partial runs) | 0 s | 01 |" in run_lines({3: load(prof)})[2]
    record("run", dict(notebook_seconds={"01_a.ipynb": 6.0}, prediction_stages_seconds=50.0, total_seconds=60.0), prof)
    assert "| 1.0 min | 50 s | 01 |" in run_lines({3: load(prof)})[2]


def test_no_sensitivity_study_no_section(tmp_path):
    assert sensitivity_lines(tmp_path) == []
    (tmp_path / "sensitivity.json").write_text("{}")
    assert "## Sensitivity: what the claims depend on" in sensitivity_lines(tmp_path)


def _record_many(args):
    root, worker, n = args
    os.environ["KMPC_OUTPUT_ROOT"] = root
    from kmpc.results import record
    for k in range(n):
        record(f"w{worker}_{k}", dict(k=k), get_profile("quick", 5))


def test_notebooks_recording_at_once_lose_no_section(monkeypatch, tmp_path):
    """Two processes of one profile merge their sections into one results.json at once (the test suite's workers
    run two notebooks side by side): every section of both is there."""
    import multiprocessing
    from kmpc.results import load
    n = 25
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        pool.map(_record_many, [(str(tmp_path), w, n) for w in range(2)])
    monkeypatch.setenv("KMPC_OUTPUT_ROOT", str(tmp_path))
    data = load(get_profile("quick", 5))
    assert {f"w{w}_{k}" for w in range(2) for k in range(n)} <= set(data), sorted(data)
