from dataclasses import replace

import numpy as np
import pytest
import torch

from kmpc.knode import make_ensemble, nominal_one_step, one_step, train
from kmpc.systems import make_system, rk4


def cfg(system, epochs, batch_size, lr=2e-2, weight_decay=1e-8):
    return replace(system.config.training, epochs=epochs, batch_size=batch_size, lr=lr, weight_decay=weight_decay)


def random_transitions(system, n, seed):
    """Random states and inputs, and the true next state (RK4 on the true model)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 2)) * [0.8, 3.0]
    u = rng.uniform(-8, 8, (n, 1))
    xn = rk4(lambda a, b: system.f(a, b, "true"), x, u, system.dt)
    return x, u, xn


def test_batch_training_equals_one_by_one():
    s = make_system("pendulum")
    x, u, xn = random_transitions(s, 256, 0)
    batch = make_ensemble(s, [8, 24, 16], seed=5, x=x, u=u)
    singles = [batch.member(j) for j in range(3)]
    train(s, batch, x, u, xn, cfg(s, 3, 64), seed=1)
    for j, m in enumerate(singles):
        train(s, m, x, u, xn, cfg(s, 3, 64), seed=1)
        got = batch.member(j)
        for name in ("W1", "b1", "W2", "b2"):
            assert torch.allclose(getattr(got, name), getattr(m, name), rtol=0, atol=1e-12), name


def test_padded_units_stay_zero():
    s = make_system("pendulum")
    x, u, xn = random_transitions(s, 128, 2)
    ens = make_ensemble(s, [4, 12], seed=0, x=x, u=u)
    train(s, ens, x, u, xn, cfg(s, 2, 64), seed=0)
    assert torch.all(ens.W1[0, :, 4:] == 0) and torch.all(ens.W2[0, 4:] == 0)


def test_trained_knode_beats_nominal_on_held_out_data():
    s = make_system("pendulum")
    x, u, xn = random_transitions(s, 1024, 3)
    xv, uv, xnv = (torch.tensor(a) for a in random_transitions(s, 512, 4))
    ens = make_ensemble(s, [32], seed=0, x=x, u=u)
    train(s, ens, x, u, xn, cfg(s, 30, 128), seed=0)
    with torch.no_grad():
        knode = float(((one_step(s, ens, xv, uv, s.dt)[0] - xnv) ** 2).sum(-1).mean())
        nominal = float(((nominal_one_step(s, xv, uv, s.dt) - xnv) ** 2).sum(-1).mean())
    assert knode < 0.05 * nominal, (knode, nominal)


def test_nan_in_training_data_raises():
    s = make_system("pendulum")
    x, u, xn = random_transitions(s, 16, 0)
    x[3, 1] = np.nan
    ens = make_ensemble(s, [4], seed=0, x=np.nan_to_num(x), u=u)
    with pytest.raises(ValueError, match="NaN"):
        train(s, ens, x, u, xn, cfg(s, 1, 8), seed=0)


def test_bad_training_settings_raise():
    s = make_system("pendulum")
    x, u, xn = random_transitions(s, 16, 0)
    ens = make_ensemble(s, [4], seed=0, x=x, u=u)
    with pytest.raises(ValueError, match="epochs and batch_size must be >= 1"):
        train(s, ens, x, u, xn, cfg(s, 0, 8), seed=0)
    with pytest.raises(ValueError, match="same number of samples"):
        train(s, ens, x, u[:-1], xn, cfg(s, 1, 8), seed=0)


def test_widths_and_seeds_must_match():
    with pytest.raises(ValueError, match="one seed per width"):
        from kmpc.knode import KnodeEnsemble
        KnodeEnsemble(2, 1, [4, 8], [1])


@pytest.mark.parametrize("name", ["pendulum", "quadrotor"])
def test_written_out_rk4_is_torchdiffeqs_step_bitwise(name):
    """``one_step`` writes out torchdiffeq's ``rk4`` (3/8 rule): the same values and gradients, bit for bit."""
    from torchdiffeq import odeint

    s = make_system(name)
    rng = np.random.default_rng(3)
    x = torch.as_tensor(rng.standard_normal((64, s.nx)))
    u = torch.as_tensor(rng.standard_normal((64, s.nu)))
    ens = make_ensemble(s, [4, 9, 6], seed=2, x=x.numpy(), u=u.numpy())
    weights = torch.as_tensor(rng.standard_normal((3, 64, s.nx)))
    t = torch.tensor([0.0, s.dt], dtype=torch.float64)

    def by_odeint():
        rhs = lambda _, X: s.f(X, u) + ens.residual(X, u)
        return odeint(rhs, x.expand(3, *x.shape), t, method="rk4", options=dict(step_size=s.dt))[-1]

    results = []
    for step in (by_odeint, lambda: one_step(s, ens, x, u, s.dt)):
        ens.zero_grad()
        y = step()
        (y * weights).sum().backward()
        results.append([y.detach()] + [p.grad.clone() for p in ens.parameters()])
    for a, b in zip(*results):
        assert torch.equal(a, b)
    nominal = odeint(lambda _, X: s.f(X, u), x, t, method="rk4", options=dict(step_size=s.dt))[-1]
    assert torch.equal(nominal_one_step(s, x, u, s.dt), nominal)


def test_epoch_loss_is_the_mean_of_its_mini_batch_losses():
    """Without ``keep_best_epoch`` an epoch's loss is read off its training steps: with one Adam step of
    learning rate 0 per epoch (full batch) it is the full training loss of the (unchanged) models."""
    s = make_system("pendulum")
    x, u, xn = random_transitions(s, 200, 4)
    ens = make_ensemble(s, [8, 16], seed=1, x=x, u=u)
    X, U, Y = (torch.as_tensor(a) for a in (x, u, xn))
    with torch.no_grad():
        full = ((one_step(s, ens, X, U, s.dt) - Y) ** 2).sum(-1).mean(-1).numpy()
    history = train(s, ens, x, u, xn, replace(cfg(s, 2, 50, lr=0.0, weight_decay=0.0), full_batch=True), seed=0)
    np.testing.assert_allclose(history, np.tile(full, (2, 1)), rtol=1e-12)
    mini = train(s, ens, x, u, xn, cfg(s, 1, 64, lr=0.0, weight_decay=0.0), seed=0)  # 64+64+64+8 samples
    np.testing.assert_allclose(mini[0], full, rtol=1e-12)


def test_keep_best_epoch_keeps_each_models_best_full_loss():
    s = make_system("pendulum")
    x, u, xn = random_transitions(s, 200, 5)
    ens = make_ensemble(s, [8, 16], seed=1, x=x, u=u)
    history = train(s, ens, x, u, xn, replace(cfg(s, 12, 50, lr=0.3), keep_best_epoch=True), seed=0)
    X, U, Y = (torch.as_tensor(a) for a in (x, u, xn))
    with torch.no_grad():
        kept = ((one_step(s, ens, X, U, s.dt) - Y) ** 2).sum(-1).mean(-1).numpy()
    np.testing.assert_allclose(kept, history.min(0), rtol=1e-12)
