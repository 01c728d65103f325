import numpy as np
import pytest
import scipy.optimize
import torch

from kmpc.casadi_bridge import mlp, residual_function, wide_mlp
from kmpc.ensemble import adam_weights, exact_weights, gram, objective
from kmpc.knode import make_ensemble
from kmpc.params import WeightConfig
from kmpc.systems import make_system


@pytest.fixture(scope="module")
def ensemble():
    s = make_system("pendulum")
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(100, 2)), rng.normal(size=(100, 1))
    return make_ensemble(s, [64, 128, 192, 256, 320], seed=3, x=x, u=u)


def test_casadi_matches_torch_for_every_model_and_the_ensemble(ensemble):
    rng = np.random.default_rng(1)
    x, u = rng.normal(size=(300, 2)) * [1, 5], rng.normal(size=(300, 1)) * 8
    with torch.no_grad():
        d = ensemble.residual(torch.tensor(x), torch.tensor(u)).numpy()
    alpha = np.array([0.1, 0.3, 0.2, 0.15, 0.25])
    cases = [([j], [1.0]) for j in range(5)] + [(range(5), None), (range(5), alpha)]
    for members, a in cases:
        a_eff = np.full(len(list(members)), 1 / len(list(members))) if a is None else np.asarray(a)
        got = residual_function(2, 1, wide_mlp(ensemble, a, members)).map(300)(x.T, u.T).full().T
        want = np.tensordot(a_eff, d[list(members)], axes=1)
        assert np.max(np.abs(got - want)) < 1e-9


def test_the_c_kernel_computes_the_bridge_mlp_of_the_ensemble(ensemble):
    """kmpc/native/mlp.c with the generated weights header gives the bridge's MLP of the wide ensemble, and
    its hidden layer; weights that do not fit together are refused before any C is written."""
    from kmpc.nmpc import mlp_kernels
    from kmpc.nmpc.codegen import mlp_weights_header
    W = wide_mlp(ensemble)
    val, fwd, _ = mlp_kernels(W)
    rng = np.random.default_rng(6)
    for z in rng.normal(size=(5, 3)) * [1, 5, 8]:
        want = mlp(z[None], *W)[0]
        assert np.max(np.abs(np.asarray(val(z)).ravel() - want)) < 1e-12 * max(1.0, np.abs(want).max())
        h = np.asarray(fwd(z)[2]).ravel()
        assert np.max(np.abs(h - np.tanh(W[0] @ z + W[1]))) < 1e-14
    with pytest.raises(ValueError, match="MLP weights do not fit"):
        mlp_weights_header(W[0], W[1][:-1], W[2], W[3], "kmpc_mlp_bad")


def test_wide_mlp_rejects_wrong_alpha(ensemble):
    with pytest.raises(ValueError, match="one weight per member"):
        wide_mlp(ensemble, [0.5, 0.5])


def test_exact_weights_solve_the_constrained_least_squares():
    rng = np.random.default_rng(2)
    pred, target = rng.normal(size=(5, 400, 2)) * 0.1, rng.normal(size=(400, 2)) * 0.01
    G = gram(pred, target)
    a_aff = exact_weights(G, simplex=False)
    assert a_aff.sum() == pytest.approx(1)
    grad = 2 * G @ a_aff   # KKT: gradient is a multiple of the all-ones vector
    assert np.ptp(grad) < 1e-10 * np.abs(grad).max()
    a_sim = exact_weights(G, simplex=True)
    ref = scipy.optimize.minimize(lambda a: a @ G @ a, np.full(5, 0.2), method="SLSQP", bounds=[(0, 1)] * 5,
                                  constraints=[dict(type="eq", fun=lambda a: a.sum() - 1)], options=dict(ftol=1e-15))
    assert objective(G, a_sim) <= ref.fun + 1e-12
    assert np.all(a_sim >= 0) and a_sim.sum() == pytest.approx(1)


def test_adam_reaches_the_exact_solution_on_a_well_conditioned_problem():
    rng = np.random.default_rng(3)
    target = rng.normal(size=(300, 2))
    pred = target[None] + rng.normal(size=(4, 300, 2)) * np.array([0.5, 1.0, 2.0, 1.5])[:, None, None]
    G = gram(pred, target)
    for simplex in (True, False):
        a, _ = adam_weights(pred, target, WeightConfig(lr=2e-2, weight_decay=0, epochs=3000), simplex=simplex)
        assert objective(G, a) == pytest.approx(objective(G, exact_weights(G, simplex)), rel=1e-6)


def test_gram_rejects_nan():
    with pytest.raises(ValueError, match="NaN"):
        gram(np.full((2, 3, 2), np.nan), np.zeros((3, 2)))
