"""The closed-loop metrics (kmpc.metrics) on small synthetic runs whose answers are known."""
import json
import pathlib
import re

import numpy as np
import pytest

from kmpc import metrics as M
from kmpc.stats import band, band_reduction_pct, median_reduction_pct
from kmpc.systems import make_system

NOTEBOOKS = pathlib.Path(__file__).resolve().parent.parent / "notebooks"


def test_steady_state_error_reads_only_the_window_before_each_command():
    dt, period = 0.1, 1.0                 # 10 samples per command, 21 samples in all
    e = np.full((2, 21), 100.0)           # large everywhere outside the windows
    # windows of 0.3 s without the last skip=1 sample: samples 7, 8 and 17, 18
    e[0, [7, 8, 17, 18]] = [1.0, -1.0, 3.0, -3.0]
    e[1, [7, 8, 17, 18]] = 0.5
    ss = M.steady_state_error(e, dt, period, window=0.3, skip=1)
    assert ss.shape == (2,)
    np.testing.assert_allclose(ss, [2.0, 0.5])   # mean |e|: the sign does not matter


def test_steady_state_error_of_a_short_run_uses_its_end():
    e = np.r_[np.full(5, 9.0), np.full(3, -2.0)][None]
    np.testing.assert_allclose(M.steady_state_error(e, 0.1, 1.0, window=0.3), [2.0])


def test_steady_state_error_rejects_a_window_outside_the_segment():
    with pytest.raises(ValueError, match="skip < window"):
        M.steady_state_error(np.zeros((1, 30)), 0.1, 1.0, window=0.3, skip=3)


def test_spread_table_and_verdict():
    ss = {"KNODE 1": np.array([1.0, 3.0]), "KNODE 2": np.array([2.0, 6.0]),
          M.EQUAL: np.array([0.5, 0.7]), M.DIFFERENT: np.array([0.4, 1.0]),
          "nominal": np.array([10.0, 20.0])}
    singles = M.single_names(ss)
    assert singles == ["KNODE 1", "KNODE 2"]
    ss[M.POOLED] = M.pool(ss, singles)
    np.testing.assert_array_equal(ss[M.POOLED], [1.0, 3.0, 2.0, 6.0])
    s = M.spread(ss[M.POOLED])
    assert s == dict(median=2.5, min=1.0, max=6.0, iqr=pytest.approx(3.75 - 1.75))
    solver = {n: dict(fallbacks=0) for n in ss}
    table = M.steady_state_table(ss, solver, list(ss))
    assert table[M.EQUAL]["fallbacks"] == 0 and table[M.EQUAL]["median"] == pytest.approx(0.6)
    v = M.steady_state_verdict(table)
    assert v == dict(ensembles_lower_median=True, ensembles_lower_spread=True,
                     learned_beats_nominal=True)
    table[M.DIFFERENT] = M.spread([0.05, 0.1, 6.0])   # low median, a wider band than the singles'
    assert M.steady_state_verdict(table)["ensembles_lower_spread"] is False
    assert M.steady_state_verdict(table)["ensembles_lower_median"] is True


def test_part_mse_is_the_mean_squared_norm_of_the_named_part():
    quad = make_system("quadrotor")
    K = 4
    x_ref = np.tile(quad.hover_state(), (K, 1))
    x = x_ref.copy()
    quad.part(x, "position")[:] = [3.0, 4.0, 0.0]      # |r - r_ref| = 5 m at every sample
    quad.part(x, "velocity")[:2] = [[1.0, 0, 0], [0, 2.0, 0]]  # 1 and 4 m^2/s^2 at 2 of 4 samples
    run = dict(x=x, x_ref=x_ref)
    assert M.part_mse(quad, run, "position") == pytest.approx(25.0)
    assert M.part_mse(quad, run, "velocity") == pytest.approx(5.0 / 4)
    assert M.part_mse(quad, run, "quaternion") == 0.0
    out = M.part_mse_runs(quad, {"a": [run, dict(x=x_ref, x_ref=x_ref)]}, "position")
    np.testing.assert_allclose(out["a"], [25.0, 0.0])
    np.testing.assert_allclose(M.tracking_errors(quad, {"a": [run]})["a"], np.full((1, K), 5.0))


def test_reductions_against_the_pooled_single_models():
    assert median_reduction_pct([1.0, 1.0], [2.0, 2.0]) == pytest.approx(50.0)
    assert median_reduction_pct([3.0], [2.0]) == pytest.approx(-50.0)
    assert median_reduction_pct([1.0], [[1.0, 3.0], [2.0, 4.0]]) == pytest.approx(100 * (1 - 1 / 2.5)), "pooled"
    assert band([3.0, 1.0, 2.0]) == 2.0 and band_reduction_pct([1.0, 2.0], [0.0, 4.0]) == pytest.approx(75.0)
    assert band_reduction_pct([0.0, 8.0], [0.0, 4.0]) == pytest.approx(-100.0), "wider: negative"
    pos = {"KNODE 1": np.array([4.0, 4.0]), "KNODE 2": np.array([4.0, 4.0]),
           M.EQUAL: np.array([3.0, 3.0]), M.DIFFERENT: np.array([4.0, 4.0])}
    vel = {k: 2 * v for k, v in pos.items()} | {M.DIFFERENT: np.array([1.0, 1.0])}
    red = M.mse_reductions(pos, vel, M.single_names(pos))
    assert red == pytest.approx(dict(
        position_reduction_equal_pct=25.0, position_reduction_different_pct=0.0,
        velocity_reduction_equal_pct=25.0, velocity_reduction_different_pct=87.5))


def test_single_case_and_disturbance_ratio():
    mse = {"KNODE 1": np.array([1.0, 2.0]), "KNODE 2": np.array([1.5, 0.5]),
           M.EQUAL: np.array([0.9, 0.6]), M.DIFFERENT: np.array([0.8, 0.7]),
           "nominal": np.array([4.0, 8.0]), "true": np.array([2.0, 2.0])}
    case0, case1 = M.single_case(mse, 0), M.single_case(mse, 1)
    assert case0 == {n: float(v[0]) for n, v in mse.items()}
    assert M.ensembles_below_singles(case0) is True
    assert M.ensembles_below_singles(case1) is False     # KNODE 2's 0.5 beats both ensembles here
    assert M.disturbance_ratio(mse) == pytest.approx(3.0)


def test_every_metric_a_notebook_calls_is_in_kmpc_metrics():
    """The notebooks call ``metrics.<name>`` (after ``from kmpc import metrics``) and import from ``kmpc.metrics``: each
    such name is there, so that moving the statistics out of the module left the notebooks' calls alone."""
    called = set()
    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        source = "\n".join("".join(c["source"]) for c in json.loads(path.read_text())["cells"]
                           if c["cell_type"] == "code")
        called |= set(re.findall(r"\bmetrics\.(\w+)", source))
        for names in re.findall(r"from kmpc\.metrics import ([\w, ]+)", source):
            called |= {n.strip() for n in names.split(",")}
    assert {"spread", "pool", "solver_summary", "prediction_mse", "mse_reductions"} <= called, called
    assert [n for n in sorted(called) if not hasattr(M, n)] == []
