"""``python -m kmpc bench --part plant|training|prediction|theorem1`` (kmpc.study.bench) at tiny sizes: what it reports
holds (agreement of the plants, bitwise equality of the RK4 routes) and it is written; times are not asserted."""
import json

import pytest

from kmpc.__main__ import main, parser
from kmpc.profiles import get_profile
from kmpc.study import bench
from kmpc.systems import make_system

PLANT_KEYS = {"samples", "calls_timed", "scipy_us", "compiled_us", "ratio", "random_calls", "share_bitwise",
              "max_abs_diff"}
TRAINING_KEYS = {"samples", "batch_size", "widths", "step_ms_one_step", "step_ms_odeint", "step_ratio",
                 "bitwise_equal", "epoch_s", "epoch_s_keep_best", "keep_best_ratio", "paper_epochs", "paper_s",
                 "paper_s_keep_best"}
PREDICTION_KEYS = {"tests", "models", "one_process_s", "two_processes_s", "ratio", "bitwise_equal"}
THEOREM1_KEYS = {"cases", "one_process_s", "two_processes_s", "ratio", "bitwise_equal"}
BOTH = {"pendulum", "quadrotor"}


def test_the_compiled_plant_agrees_with_scipy():
    out = bench.run_plant(n=20)
    assert set(out) == {"pendulum", "quadrotor"}
    for r in out.values():
        assert r["random_calls"] == 20 and r["calls_timed"] >= 1
        assert r["share_bitwise"] == 1.0 or r["max_abs_diff"] <= 1e-9
        assert r["scipy_us"] > 0 and r["compiled_us"] > 0


def test_both_rk4_routes_give_the_same_step_bitwise():
    out = bench.run_training(steps=3, epochs=1)
    for name, r in out.items():
        assert set(r) == TRAINING_KEYS
        assert r["bitwise_equal"] is True, name
        c = make_system(name).config.training
        assert tuple(r["widths"]) == tuple(c.widths) and r["batch_size"] == c.batch_size
        assert r["paper_epochs"] == c.epochs and r["paper_s"] == pytest.approx(c.epochs * r["epoch_s"])


@pytest.mark.parametrize("part, argv, keys, sizes, systems", [
    ("plant", ["--steps", "5"], PLANT_KEYS, {"random_calls": 5}, BOTH),
    ("training", ["--steps", "2", "--epochs", "1"], TRAINING_KEYS, {"steps": 2, "epochs": 1}, BOTH),
    ("prediction", [], PREDICTION_KEYS, {"profile": "quick", "seed": 0}, BOTH),
    ("theorem1", [], THEOREM1_KEYS, {"profile": "quick", "seed": 0}, {"pendulum"})])
def test_the_command_writes_its_json(tmp_path, monkeypatch, capsys, part, argv, keys, sizes, systems):
    monkeypatch.setenv("KMPC_OUTPUT_ROOT", str(tmp_path))
    main(["bench", "--part", part, "--profile", "quick", *argv])
    path = get_profile("quick").out_dir / f"bench_{part}.json"
    assert path.parent == tmp_path / "build" / "quick"
    d = json.loads(path.read_text())
    assert {k: d[k] for k in sizes} == sizes and "torch" in d["versions"] and "scipy" in d["versions"]
    assert set(d["results"]) == systems
    assert all(set(r) == keys for r in d["results"].values())
    if part == "prediction":  # the models' MSEs in two worker processes: the numbers of this process, bitwise
        assert all(r["bitwise_equal"] is True and r["tests"] == 4 for r in d["results"].values()), d["results"]
    if part == "theorem1":  # notebook 03's eight cases in two worker processes: this process's numbers, bitwise
        assert d["results"]["pendulum"]["bitwise_equal"] is True and d["results"]["pendulum"]["cases"] == 8
    printed = capsys.readouterr().out
    assert all(name in printed for name in systems) and str(path) in printed


def test_an_unknown_part_or_no_steps_is_rejected():
    with pytest.raises(SystemExit) as exit_:
        parser().parse_args(["bench", "--part", "bogus"])
    assert exit_.value.code == 2  # argparse's usage error
    assert parser().parse_args(["bench"]).part == "nmpc"
    with pytest.raises(SystemExit, match="at least 1"):
        main(["bench", "--part", "training", "--steps", "0"])
