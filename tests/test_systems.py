import casadi as ca
import numpy as np
import pytest
import torch

from kmpc.profiles import get_profile
from kmpc.systems import make_system


def test_one_definition_three_backends_agree():
    s = make_system("pendulum")
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, u = rng.normal(size=2), rng.normal(size=1)
        for which in ("nominal", "true"):
            f_np = s.f(x, u, which)
            f_t = s.f(torch.tensor(x), torch.tensor(u), which).numpy()
            f_ca = np.array(s.f(ca.DM(x), ca.DM(u), which)).ravel()
            assert np.allclose(f_np, f_t, rtol=0, atol=1e-12)
            assert np.allclose(f_np, f_ca, rtol=0, atol=1e-12)


def test_pendulum_equations_match_the_paper():
    s = make_system("pendulum")
    theta, omega, tau = 0.4, -1.0, 2.0
    f = s.f(np.array([theta, omega]), np.array([tau]), "true")
    assert f[0] == omega
    assert f[1] == pytest.approx(3 * 10 * np.sin(theta) / 2 + 3 * tau / 0.55)


def test_batched_numpy_and_torch():
    s = make_system("pendulum")
    x, u = np.random.default_rng(1).normal(size=(7, 2)), np.ones((7, 1))
    assert s.f(x, u).shape == (7, 2)
    assert s.f(torch.tensor(x), torch.tensor(u)).shape == (7, 2)


def test_bad_inputs_raise_clear_errors():
    s = make_system("pendulum")
    with pytest.raises(ValueError, match="last dimension"):
        s.f(np.zeros(3), np.zeros(1))
    with pytest.raises(ValueError, match="unknown system"):
        make_system("segway")
    with pytest.raises(ValueError, match="unknown profile"):
        get_profile("fast")
    with pytest.raises(ValueError, match="unknown model"):
        s.f(np.zeros(2), np.zeros(1), "heavy")
