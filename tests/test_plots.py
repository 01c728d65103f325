"""The figures draw what they say: F2's per-trajectory panel relative to the average model."""
import numpy as np

from kmpc.plots import mse_statistics  # the root conftest sets the Agg backend


def test_the_relative_panel_shows_each_scheme_in_per_cent_of_the_baseline():
    rng = np.random.default_rng(0)
    ind = rng.lognormal(0, 0.1, (5, 30))
    avg = ind.mean(0)
    fig = mse_statistics({"individual": ind, "average model": avg[None], "Equal": 0.98 * avg,
                          "Different": 1.01 * avg}, "one-step MSE", "quadrotor", relative_to="average model")
    ax = fig.axes[1]
    lines = {ln.get_label(): ln.get_ydata() for ln in ax.get_lines()}
    np.testing.assert_allclose(lines["Equal"], -2.0, atol=1e-12)
    np.testing.assert_allclose(lines["Different"], 1.0, atol=1e-12)
    np.testing.assert_allclose(lines["average model"], 0.0)
    assert ax.get_yscale() == "linear" and "[%]" in ax.get_ylabel() and ax.get_xlabel() == "test trajectory"
    # without a baseline: the paper's panel, absolute MSEs on a log axis
    plain = mse_statistics({"individual": ind, "average model": avg[None]}, "one-step MSE", "pendulum").axes[1]
    assert plain.get_yscale() == "log" and plain.get_ylabel() == "one-step MSE"
