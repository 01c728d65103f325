"""The statistics behind the verdicts, and the variants of the sensitivity study."""
from dataclasses import replace

import numpy as np
import pytest

from kmpc.cases.pendulum import PENDULUM
from kmpc.cases.quadrotor import QUADROTOR
from kmpc.profiles import get_profile
from kmpc.stats import binomial_two_sided_p, bootstrap_reduction, reduction_pct, wilson_interval
from kmpc.study.claims import PREDICTION_COLUMNS
from kmpc.study.sensitivity.variants import (PREDICTION_VARIANTS, VARIANTS, Variant, effect, headline_band, table,
                                             variant_config)
from kmpc.systems import make_system


def test_binomial_test_and_wilson_interval():
    assert binomial_two_sided_p(15, 30) == pytest.approx(1.0)
    assert binomial_two_sided_p(18, 30) == pytest.approx(0.3616, abs=1e-4)   # the paper's 18 of 30
    assert binomial_two_sided_p(30, 30) == pytest.approx(2 * 0.5 ** 30)
    lo, hi = wilson_interval(18, 30)
    assert lo < 60 < hi and hi - lo < 40
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 100.0   # no -0.0 from rounding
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
    case = variant_config(PENDULUM, v)
    assert case.training.keep_best_epoch is True
    assert replace(case, training=PENDULUM.training) == PENDULUM
    with pytest.raises(ValueError, match="no such settings"):
        variant_config(PENDULUM, Variant("bad", "", {"plants": {"m_true": 1.0}}))
    with pytest.raises(ValueError, match="no plant parameters"):
        variant_config(PENDULUM, Variant("bad", "", {"plant": {"drag_k1": 1.0}}))
    with pytest.raises(TypeError):
        variant_config(PENDULUM, Variant("bad", "", {"training": {"epochz": 1}}))


def test_a_mismatch_variant_changes_the_true_plant_alone_and_chaos_the_data_by_1e_12():
    heavy = variant_config(QUADROTOR, VARIANTS["drag-x10"])
    assert heavy.plant["drag_k1"] == pytest.approx(10 * QUADROTOR.plant["drag_k1"])
    assert replace(heavy, plant=QUADROTOR.plant) == QUADROTOR
    light = variant_config(PENDULUM, VARIANTS["mass-0.80"])
    assert light.plant["m_true"] == 0.8 and light.plant["m_nominal"] == PENDULUM.plant["m_nominal"]
    chaos = [variant_config(PENDULUM, VARIANTS[f"chaos-{i}"]).data.state_noise for i in range(1, 6)]
    assert len(set(chaos)) == 5 and max(chaos) <= 5e-12 and PENDULUM.data.state_noise == 0.0


def test_the_table_reads_every_claim_per_seed():
    summary = {"summary_one_step": {q.sensitivity.key[-1]: float(i) for i, q in enumerate(PREDICTION_COLUMNS.values())}}
    data = {"headline": {"pendulum": {"0": summary, "1": summary}, "quadrotor": {"0": summary}}}
    rows = table(data)["headline"]
    assert len(rows["F1 Equal below singles, one-step [%]"]) == 2 and len(rows["F2 Equal beats the average model [% of runs]"]) == 1


def test_a_controller_variant_scales_the_terminal_set_and_stays_out_of_the_prediction_study():
    from kmpc.study.sensitivity.run import run
    case = variant_config(QUADROTOR, VARIANTS["terminal-set-x10"])
    assert case.mpc.gamma == pytest.approx(10 * QUADROTOR.mpc.gamma)
    assert replace(case, mpc=QUADROTOR.mpc) == QUADROTOR
    assert "no-terminal-set" not in PREDICTION_VARIANTS and "best-epoch" in PREDICTION_VARIANTS
    with pytest.raises(ValueError, match="--closed-loop"):
        run(["no-terminal-set"], [0])


def test_the_effect_of_a_variant_is_judged_against_the_headlines_interval():
    head = [28.0, 27.0, 35.0, 30.0, 29.0]           # a gap to the paper's 56.2; the median over seeds 29
    lo, hi = headline_band(head, 5)
    assert 27.0 <= lo < 29.0 < hi <= 35.0
    assert effect(head, [50.0, 52.0, 55.0, 51.0, 49.0], 56.2)["verdict"] == "closes the gap"
    assert effect(head, [29.0, 26.0, 36.0, 31.0, 28.0], 56.2)["verdict"] == "no effect found"
    assert effect(head, [18.0, 15.0, 20.0, 17.0, 19.0], 56.2)["verdict"] == "away from the paper"
    assert effect(head, [38.0, 36.0, 44.0, 39.0, 40.0], 56.2)["verdict"] == "partly"
    assert effect(head, [80.0, 85.0, 90.0, 84.0, 88.0], 56.2)["verdict"] == "past the paper"
    wide = [50.0, 60.0, 70.0, 55.0, 65.0]           # its interval holds the paper's 60
    assert effect(wide, [50.0, 61.0, 69.0, 56.0, 64.0], 60.0)["verdict"] == "no effect found"
    assert effect(wide, [10.0, 20.0, 30.0, 15.0, 25.0], 60.0)["verdict"] == "no gap; the variant moves it"
    # one seed of a variant: judged against where one headline seed lands (the band of a median of one seed)
    one = effect([28.0], [29.0], 56.2, headline_all=head)
    assert one["band"] == pytest.approx((27.0, 35.0)) and one["verdict"] == "no effect found"
    assert effect([28.0], [50.0], 56.2, headline_all=head)["verdict"] == "closes the gap"
    assert effect([28.0, 27.0], [50.0, 52.0], 56.2)["verdict"] == "not judged (fewer than 3 headline seeds)"
    e = effect(head, [50.0, 52.0, 55.0, 51.0, 49.0], 56.2)
    assert e["shift"] == pytest.approx(21.0) and e["median"] == pytest.approx(51.0)  # changes 22, 25, 20, 21, 20
    with pytest.raises(ValueError, match="same seeds"):
        effect(head, [1.0], 56.2)


def test_closed_loop_claims_are_computed_as_the_notebooks_compute_them():
    """F4's reductions from synthetic runs whose position errors are known."""
    from kmpc.study.sensitivity.run import closed_loop_summary
    quad = make_system("quadrotor")
    K = 20

    def run(offset):
        x_ref = np.zeros((K + 1, quad.nx))
        x_ref[:, 6] = 1.0                       # a unit quaternion
        x = x_ref.copy()
        x[:, 0] += offset                       # a constant position error: MSE = offset**2
        x[:, 3] += 2 * offset                   # and velocity error: MSE = 4 offset**2
        return dict(x=x, x_ref=x_ref, u=np.zeros((K, quad.nu)), solve_time=np.full(K, 1e-3),
                    slack=np.zeros(K), fallback=np.zeros(K, bool))
    runs = {f"KNODE {j}": [run(1.0), run(1.0)] for j in range(1, 4)}
    runs |= {"EnKNODE Equal": [run(0.5), run(0.5)], "EnKNODE Different": [run(1.0), run(1.0)]}
    assert "position_room_pct" not in closed_loop_summary(quad, runs)   # no true-model MPC: no room measured
    runs |= {"true": [run(0.5), run(0.5)], "nominal": [run(2.0), run(2.0)]}
    out = closed_loop_summary(quad, runs)
    # the room: single models 1, true model 0.25, nominal 4 (position MSE): they leave 0.75 of nominal's excess 3.75
    assert out["position_room_pct"] == pytest.approx(20.0) and out["velocity_room_pct"] == pytest.approx(20.0)
    assert out["position_nominal_gap_pct"] == pytest.approx(1500.0)
    assert out["position_reduction_equal_pct"] == pytest.approx(75.0)
    assert out["position_reduction_different_pct"] == pytest.approx(0.0)
    assert out["velocity_reduction_equal_pct"] == pytest.approx(75.0)
    assert out["fallbacks"] == 0 and out["median_solve_ms"] == pytest.approx(1.0)
    assert "second_opinions" not in out                                 # the runs do not record the handoffs
    # the handoffs to IPOPT and the tail of the solve times: one step of one run handed over, and slow
    for r in (r for rs in runs.values() for r in rs):
        r["second_opinion"] = np.zeros(K, bool)
    slow = run(1.0) | dict(second_opinion=np.zeros(K, bool))
    slow["second_opinion"][3], slow["solve_time"][3] = True, 0.25
    runs["KNODE 1"] = [slow, runs["KNODE 1"][1]]
    out = closed_loop_summary(quad, runs)
    assert out["second_opinions"] == 1 and out["worst_solve_ms"] == pytest.approx(250.0)
    assert out["median_solve_ms"] == pytest.approx(1.0) and 1.0 <= out["p99_solve_ms"] <= 250.0


def test_the_pendulum_closed_loop_claims_read_the_steady_state_windows():
    """F3 from synthetic runs: constant angle errors, so the steady-state error is that constant."""
    from kmpc.study.sensitivity.run import closed_loop_summary
    pen = make_system("pendulum")
    K = int(round(2 * pen.config.task["cl_step_period"] / pen.dt))

    def run(err):
        x_ref = np.zeros((K + 1, pen.nx))
        x = x_ref.copy()
        x[:, 0] = err
        return dict(x=x, x_ref=x_ref, u=np.zeros((K, 1)), solve_time=np.full(K, 1e-3), slack=np.zeros(K),
                    fallback=np.zeros(K, bool))
    runs = {"KNODE 1": [run(1e-3), run(3e-3)], "KNODE 2": [run(2e-3), run(4e-3)],
            "EnKNODE Equal": [run(1e-3), run(1.5e-3)], "EnKNODE Different": [run(2e-3), run(2e-3)],
            "nominal": [run(1e-2), run(1e-2)], "true": [run(1e-3), run(1e-3)]}
    out = closed_loop_summary(pen, runs)
    assert out["ss_room_pct"] == pytest.approx(100 * 1.5 / 9) and out["ss_nominal_gap_pct"] == pytest.approx(900.0)
    assert out["equal_ss_reduction_pct"] == pytest.approx(100 * (1 - 1.25 / 2.5))
    assert out["different_ss_reduction_pct"] == pytest.approx(100 * (1 - 2 / 2.5))
    assert out["ensembles_lower_median"] == 1.0 and out["ensembles_lower_spread"] == 1.0
    assert out["ensembles_lower_both"] == 1.0 and out["learned_beats_nominal"] == 1.0


def changed_stages(variant, system_name="pendulum"):
    """The stages whose cache key the variant changes."""
    from kmpc.study import stages
    from kmpc.study.sensitivity.run import variant_system
    prof, headline = get_profile("quick"), make_system(system_name)
    system = variant_system(system_name, variant)
    return [st for st in stages.STAGES if stages.stage_key(system, st, prof) != stages.stage_key(headline, st, prof)]


def test_a_variant_changes_exactly_the_stages_that_read_its_settings():
    assert changed_stages("headline") == []
    assert changed_stages("adam-no-decay") == ["weights", "closed_loop", "prediction"]  # the trained ensemble is reused
    assert changed_stages("best-epoch") == ["ensemble", "weights", "closed_loop", "prediction"]  # the data are reused
    assert changed_stages("noisy-states") == ["data", "ensemble", "weights", "closed_loop", "prediction"]  # not the tests
    # the MPC settings are read by every stage that simulates (the data too): a controller-only variant
    # therefore controls with the headline's models (below)
    assert changed_stages("no-terminal-set") == ["data", "ensemble", "weights", "test", "closed_loop", "prediction"]


def test_a_dither_on_the_datas_inputs_keys_only_where_it_is_set():
    """``DataConfig.input_dither`` came after the published study: at its default (0) it is in no key, so that every
    key of the paper's configs is what it was; set, it moves the data and what is trained on them, not the test set."""
    from kmpc.study import stages
    prof = get_profile("quick")
    for name, case in [("pendulum", PENDULUM), ("quadrotor", QUADROTOR)]:
        assert "input_dither" not in repr(stages._canon(case.data))
        assert stages._canon(replace(case.data, input_dither=0.0)) == stages._canon(case.data)
        dithered = make_system(name, replace(case, data=replace(case.data, input_dither=0.3)))
        moved = [st for st in stages.STAGES if stages.stage_key(dithered, st, prof) != stages.stage_key(
            make_system(name), st, prof)]
        assert moved == ["data", "ensemble", "weights", "closed_loop", "prediction"], moved


def test_a_controller_variant_runs_its_config_with_the_headline_models(monkeypatch, tmp_path):
    from kmpc.study.sensitivity import run as S
    from kmpc.study import stages
    before = PENDULUM
    headline_models, asked = {"KNODE 1": object()}, []

    def prediction_models(system, profile=None):
        asked.append(system.config)
        return headline_models

    def closed_loop_runs(system, *args, models=None, **kwargs):
        assert system.config.mpc.gamma == 1e9 and system.config.training == PENDULUM.training
        assert models is headline_models
        raise RuntimeError("closed loop failed")
    monkeypatch.setattr(stages, "prediction_models", prediction_models)
    monkeypatch.setattr(stages, "closed_loop_runs", closed_loop_runs)
    with pytest.raises(RuntimeError, match="closed loop failed"):
        S.run_closed_loop(["no-terminal-set"], [0], ("pendulum",), "quick", path=tmp_path / "s.json")
    assert len(asked) == 1 and asked[0] is PENDULUM, "the models are the headline's"
    assert PENDULUM is before and not (tmp_path / "s.json").exists()


def test_the_chaos_spread_sets_one_seeds_retrainings_beside_the_seeds():
    from kmpc.study.sensitivity.report import chaos_lines
    from kmpc.study.sensitivity.variants import chaos_spread
    label = "F1 Equal below singles, one-step [%]"
    entry = lambda v: {"summary_one_step": {"equal_reduction_pct": v, "different_reduction_pct": 1.0,
                                            "different_beats_equal_pct": 50.0}}
    data = {"headline": {"pendulum": {"0": entry(30.0), "1": entry(10.0)}}}
    data |= {f"chaos-{i}": {"pendulum": {"0": entry(30.0 + i)}} for i in range(1, 6)}
    claims = {k: {"F1_stats_pen": {"one_step": {"equal_reduction_pct": v}}} for k, v in enumerate([30.0, 10.0, -5.0])}
    s = chaos_spread(data, claims)[label]
    assert s["chaos"] == [30.0, 31.0, 32.0, 33.0, 34.0, 35.0] and s["seeds"] == [30.0, 10.0, -5.0] and s["seed"] == 0
    text = "\n".join(chaos_lines(data, claims))
    assert f"| {label} | 0 | 30.0 .. 35.0 (1.9) | -5.0 .. 30.0 (17.6) | 0.11 | 6 | 3 |" in text
    del data["chaos-3"]
    assert label not in chaos_spread(data, claims), "every chaos variant is needed"


def test_the_sensitivity_study_resumes_and_reruns_what_other_code_made(tmp_path, monkeypatch):
    """Entries this code made are kept; one recorded with other provenance is run again; --fresh runs all."""
    import json

    from kmpc.study import stages
    from kmpc.study.sensitivity import run as sensitivity
    ran = []

    def fake_run_tasks(f, tasks, processes, desc, scheduler, each):
        ran.append([t[:2] + (t[3],) for t in tasks])
        for v, s, p, k in tasks:
            made = stages.provenance(sensitivity.variant_system(s, v), get_profile(p, k), sensitivity.PREDICTION_STAGES)
            each((v, s, k, dict(summary_one_step={}, provenance=made)))
            if (v, s, k) == interrupt_after:
                raise KeyboardInterrupt
    monkeypatch.setattr(sensitivity, "run_tasks", fake_run_tasks)
    path = tmp_path / "sensitivity.json"
    # an interrupted run keeps each entry that ended before the interrupt, and the next run resumes after it
    interrupt_after = ("headline", "pendulum", 0)
    with pytest.raises(KeyboardInterrupt):
        sensitivity.run(["headline"], [0, 1], "quick", path=path)
    assert list(json.loads(path.read_text())["headline"]["pendulum"]) == ["0"]
    interrupt_after = None
    sensitivity.run(["headline"], [0, 1], "quick", path=path)
    assert ("headline", "pendulum", 0) not in ran[-1] and len(ran[-1]) == 3
    path.unlink()
    sensitivity.run(["headline", "four-circles"], [0, 1], "quick", path=path)
    assert sorted(ran[-1]) == sorted([("headline", "pendulum", 0), ("headline", "pendulum", 1),
                                      ("headline", "quadrotor", 0), ("headline", "quadrotor", 1),
                                      ("four-circles", "quadrotor", 0), ("four-circles", "quadrotor", 1)])
    sensitivity.run(["headline", "four-circles"], [0, 1, 2], "quick", path=path)
    assert sorted(ran[-1]) == [("four-circles", "quadrotor", 2), ("headline", "pendulum", 2), ("headline", "quadrotor", 2)]
    data = json.loads(path.read_text())
    data["headline"]["pendulum"]["1"]["provenance"]["ensemble"]["code"] = "other code"
    path.write_text(json.dumps(data))
    sensitivity.run(["headline"], [0, 1, 2], "quick", path=path)
    assert ran[-1] == [("headline", "pendulum", 1)]
    assert json.loads(path.read_text())["headline"]["pendulum"]["1"]["provenance"]["ensemble"]["code"] != "other code"
    n = len(ran)
    sensitivity.run(["headline"], [0], "quick", path=path)
    assert len(ran) == n                                   # nothing to do: no task runs at all
    sensitivity.run(["headline"], [0], "quick", path=path, fresh=True)
    assert sorted(ran[-1]) == [("headline", "pendulum", 0), ("headline", "quadrotor", 0)]


def test_a_next_study_lacks_every_sensitivity_entry_it_does_not_hold_made_by_this_code(tmp_path):
    """What ``reproduce --promote`` checks of the sensitivity study: each published entry (prediction and closed
    loop, by variant, system and seed) must be in the next study, made by this code; every other is named."""
    import json

    from kmpc.study import stages
    from kmpc.study.sensitivity import run as sensitivity
    made = stages.provenance(sensitivity.variant_system("pendulum", "headline"), get_profile("paper", 0),
                             sensitivity.PREDICTION_STAGES)
    closed = sensitivity.closed_loop_provenance("headline", "pendulum", get_profile("paper", 0))
    pub = {"headline": {"pendulum": {"0": {"provenance": {}}, "1": {"provenance": {}}}},
           "closed_loop": {"headline": {"pendulum": {"0": {"provenance": {}}}}}}
    nxt = {"headline": {"pendulum": {"0": {"provenance": made}, "1": {"provenance": made | {"data": "other"}}}}}
    (tmp_path / "pub.json").write_text(json.dumps(pub))
    (tmp_path / "next.json").write_text(json.dumps(nxt))
    missing = sensitivity.missing_entries(tmp_path / "pub.json", tmp_path / "next.json")
    assert missing == ["sensitivity headline, pendulum, seed 1", "sensitivity --closed-loop headline, pendulum, seed 0"]
    nxt["headline"]["pendulum"]["1"]["provenance"] = stages.provenance(
        sensitivity.variant_system("pendulum", "headline"), get_profile("paper", 1), sensitivity.PREDICTION_STAGES)
    nxt["closed_loop"] = {"headline": {"pendulum": {"0": {"provenance": closed}}}}
    (tmp_path / "next.json").write_text(json.dumps(nxt))
    assert sensitivity.missing_entries(tmp_path / "pub.json", tmp_path / "next.json") == []
    assert sensitivity.missing_entries(tmp_path / "pub.json", tmp_path / "none.json") != [], "no next file: all missing"


def test_a_variant_is_paired_only_with_headline_entries_of_its_own_code():
    """Entries of two codes in one file: each variant's effect is judged against the headline of its own code."""
    from kmpc.study.sensitivity.variants import effects
    label = "F1 Different below singles, one-step [%]"

    def entry(value, code):  # every pendulum column holds ``value``
        e = {"provenance": {"ensemble": {"code": code, "key": "k", "setup": "s"}}}
        for q in PREDICTION_COLUMNS.values():
            if q.sensitivity.system == "pendulum":
                *path, last = q.sensitivity.key
                target = e
                for k in path:
                    target = target.setdefault(k, {})
                target[last] = value
        return e
    old_head, new_head = [30.0, 31.0, 29.0, 30.5], [50.0, 51.0, 52.0, 49.0]
    data = {"headline": {"pendulum": {str(k): entry(v, "new") for k, v in enumerate(new_head)}
                         | {str(k + 10): entry(v, "old") for k, v in enumerate(old_head)}},
            "best-epoch": {"pendulum": {str(k + 10): entry(v + 25.0, "old") for k, v in enumerate(old_head)}}}
    e = effects(data)["best-epoch"][label]
    # against the old code's headline (about 30): a shift of 25 that closes the gap to 56.2 (against the new code's
    # headline, about 50, it would be judged otherwise; that one is not used)
    assert e["seeds"] == 4 and e["headline_seeds"] == 4 and e["shift"] == pytest.approx(25.0)
    assert e["band"][1] <= 31.0 and e["verdict"] == "closes the gap"


def test_the_room_is_not_a_division_by_zero_when_there_is_nothing_to_learn():
    from kmpc.study.sensitivity.run import room
    from kmpc.study.sensitivity.report import mismatch_rows
    values = {"true": np.array([1.0, 1.0]), "nominal": np.array([1.0, 1.0]), "KNODE 1": np.array([1.5, 1.5])}
    out = room(values, ["KNODE 1"], "position")
    assert out == {"position_room_pct": None, "position_nominal_gap_pct": 0.0}
    entry = out | {"position_reduction_equal_pct": 1.0, "position_reduction_different_pct": 1.0,
                   "velocity_room_pct": None, "velocity_reduction_equal_pct": 1.0,
                   "velocity_reduction_different_pct": 1.0}
    assert mismatch_rows({"closed_loop": {"drag-x3": {"quadrotor": {"0": entry}}}}) == []   # left out, not a crash


def test_a_metric_without_room_in_a_seed_leaves_out_that_metric_only():
    from kmpc.study.sensitivity.report import mismatch_rows
    entry = {"position_room_pct": 50.0, "position_nominal_gap_pct": 100.0, "position_reduction_equal_pct": 1.0,
             "position_reduction_different_pct": 2.0, "velocity_room_pct": None, "velocity_nominal_gap_pct": 0.0,
             "velocity_reduction_equal_pct": 3.0, "velocity_reduction_different_pct": 4.0}
    rows = mismatch_rows({"closed_loop": {"drag-x3": {"quadrotor": {"0": entry}}}})
    assert [(r[1], r[3], r[4]) for r in rows] == [("drag-x3", "position MSE", 1)]
    assert rows[0][5] == {"headroom": [pytest.approx(100 / 3)], "room": [50.0], "equal": [1.0], "different": [2.0]}


def test_a_variants_perturbed_twin_is_the_variant_on_chaos_1s_data():
    fb, fbc = (variant_config(PENDULUM, VARIANTS[n]) for n in ("full-batch", "full-batch-chaos-1"))
    assert fbc.training == fb.training and fbc.data == variant_config(PENDULUM, VARIANTS["chaos-1"]).data
    ns, nsc = (variant_config(PENDULUM, VARIANTS[n]).data for n in ("noisy-states", "noisy-states-chaos-1"))
    assert 0 < nsc.state_noise - ns.state_noise == pytest.approx(1e-12, rel=1e-3) and replace(nsc, state_noise=0) == replace(ns, state_noise=0)
    assert VARIANTS["chaos-1"].perturbs == "headline" and VARIANTS["chaos-5"].perturbs is None, "chaos-1 is the twin"
    assert all(VARIANTS[n].group == "chaos" for n in ("chaos-1", "full-batch-chaos-1", "noisy-states-chaos-1"))


def test_perturbed_pairs_set_each_training_beside_its_perturbed_twin_of_the_same_code(monkeypatch):
    from kmpc.study.sensitivity import variants as V
    from kmpc.study.sensitivity.report import chaos_lines, effect_lines, perturbed_lines
    label = "F1 Equal below singles, one-step [%]"
    entry = lambda v, code="a": {"summary_one_step": {"equal_reduction_pct": v, "different_reduction_pct": 1.0,
                                                      "different_beats_equal_pct": 50.0},
                                 "provenance": {"ensemble": {"code": code}}}
    data = {"headline": {"pendulum": {"0": entry(30.0), "2": entry(12.0), "10": entry(10.0)}},
            "chaos-1": {"pendulum": {"0": entry(45.0)}}, "chaos-2": {"pendulum": {"0": entry(40.0)}},
            "full-batch": {"pendulum": {"0": entry(8.0), "1": entry(9.0, "b"), "2": entry(7.0), "10": entry(6.0)}},
            "full-batch-chaos-1": {"pendulum": {"10": entry(6.5), "0": entry(8.1), "1": entry(9.0), "2": entry(7.0)}},
            "noisy-states-chaos-1": {"pendulum": {"0": entry(3.0)}}}
    pairs = V.perturbed_pairs(data)
    assert set(pairs) == {"headline", "full-batch"}, "chaos-2 is not chaos-1's twin; noisy-states' base did not run"
    assert pairs["headline"][label] == dict(seeds=[0], plain=[30.0], perturbed=[45.0])
    assert pairs["full-batch"][label] == dict(seeds=[0, 2, 10], plain=[8.0, 7.0, 6.0], perturbed=[8.1, 7.0, 6.5]), \
        "seed 1 is other code's; seeds in numeric order"
    text = "\n".join(perturbed_lines(data))
    assert f"| full-batch | {label} | 10 | 6.00 | 6.50 | +0.5 |" in text and f"| headline | {label} | 0 | 30.00 | 45.00 | +15 |" in text
    assert "full-batch-chaos-1" not in "\n".join(effect_lines(data)), "a perturbed twin is not a choice to judge"
    assert "### The same perturbation" in "\n".join(chaos_lines(data, {})), "shown without a complete chaos study too"
    data["chaos-3"] = data["chaos-4"] = data["chaos-5"] = data["chaos-2"]
    assert V.chaos_spread(data, {})[label]["chaos"] == [30.0, 45.0, 40.0, 40.0, 40.0, 40.0], "the twins are not chaos-k"
    monkeypatch.setitem(V.VARIANTS, "full-batch-chaos-2", replace(V.VARIANTS["full-batch-chaos-1"], name="full-batch-chaos-2"))
    data["full-batch-chaos-2"] = data["full-batch-chaos-1"]
    with pytest.raises(ValueError, match="two perturbed twins"):
        V.perturbed_pairs(data)
    del data["full-batch-chaos-1"], data["full-batch-chaos-2"]
    assert perturbed_lines(data) == [], "the headline's alone is the chaos table's"


def test_a_sensitivity_command_stores_nothing_more_once_its_code_changes_on_disk(tmp_path, monkeypatch):
    """An entry's record names the code its command loaded: once that code is edited on disk, the command stops
    before storing the next entry and says so, keeping the entries stored before."""
    import json

    from kmpc.study import stages
    from kmpc.study.sensitivity import run as sensitivity
    changed = []
    monkeypatch.setattr(stages, "code_changed", lambda: list(changed))

    def fake_run_tasks(f, tasks, processes, desc, scheduler, each):
        for i, (v, s, p, k) in enumerate(tasks):
            if i == 1:
                changed.append("data")  # an edit while the second task ran
            each((v, s, k, dict(summary_one_step={}, provenance={})))
    monkeypatch.setattr(sensitivity, "run_tasks", fake_run_tasks)
    path = tmp_path / "sensitivity.json"
    with pytest.raises(SystemExit, match="the code of stages data changed on disk while this command ran"):
        sensitivity.run(["headline"], [0, 1], "quick", path=path)
    assert json.loads(path.read_text())["headline"] == {"pendulum": {"0": {"summary_one_step": {}, "provenance": {}}}}
    # the closed loop: checked after its runs, before the entry is stored
    monkeypatch.setattr(stages, "closed_loop_runs", lambda *a, **k: [])
    monkeypatch.setattr(sensitivity, "closed_loop_summary", lambda system, runs: {})
    with pytest.raises(SystemExit, match="nothing more is stored"):
        sensitivity.run_closed_loop(["headline"], [0], ("pendulum",), "quick", path=path)
    assert "closed_loop" not in json.loads(path.read_text())
