"""KNODE: nominal model plus a learned residual ``d_theta(x, u)``, trained on one-step predictions.

``KnodeEnsemble`` holds L one-hidden-layer tanh MLPs of different widths as one padded batch
(``bmm``), so L models train in one loop with one optimiser. A padded hidden unit has a zero
mask, so it never touches the output and never receives a gradient: the batch trains the same
models as L separate runs (checked in ``tests/test_knode.py``). Everything is float64.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .progress import progress

DTYPE = torch.float64
_ONE_THIRD = 1 / 3  # torchdiffeq's constant


class KnodeEnsemble(torch.nn.Module):
    """L residual MLPs ``d_j(z) = W2_j tanh(W1_j zn + b1_j) + b2_j``, ``zn = (z - mean)/std``, ``z = [x, u]``.

    Parameters: ``W1 (L, n_in, H)``, ``b1 (L, 1, H)``, ``W2 (L, H, nx)``, ``b2 (L, 1, nx)`` with
    ``H = max(widths)``; model j uses the first ``widths[j]`` hidden units. ``seeds[j]`` fixes model
    j's initialisation (PyTorch's ``nn.Linear`` rule), whatever else is in the batch.
    """

    def __init__(self, nx, nu, widths, seeds, in_mean=None, in_std=None):
        super().__init__()
        if len(widths) != len(seeds) or len(widths) == 0:
            raise ValueError(f"need one seed per width, got widths={widths} seeds={seeds}")
        self.nx, self.nu, self.widths, self.seeds = nx, nu, tuple(int(w) for w in widths), tuple(seeds)
        n_in, H, L = nx + nu, max(self.widths), len(self.widths)
        W1 = torch.zeros(L, n_in, H, dtype=DTYPE)
        b1 = torch.zeros(L, 1, H, dtype=DTYPE)
        W2 = torch.zeros(L, H, nx, dtype=DTYPE)
        b2 = torch.zeros(L, 1, nx, dtype=DTYPE)
        mask = torch.zeros(L, 1, H, dtype=DTYPE)
        for j, (w, s) in enumerate(zip(self.widths, self.seeds)):
            g = torch.Generator().manual_seed(int(s))
            a1, a2 = 1 / math.sqrt(n_in), 1 / math.sqrt(w)
            W1[j, :, :w] = (torch.rand(n_in, w, generator=g, dtype=DTYPE) * 2 - 1) * a1
            b1[j, 0, :w] = (torch.rand(w, generator=g, dtype=DTYPE) * 2 - 1) * a1
            W2[j, :w, :] = (torch.rand(w, nx, generator=g, dtype=DTYPE) * 2 - 1) * a2
            b2[j, 0, :] = (torch.rand(nx, generator=g, dtype=DTYPE) * 2 - 1) * a2
            mask[j, 0, :w] = 1
        self.W1, self.b1 = torch.nn.Parameter(W1), torch.nn.Parameter(b1)
        self.W2, self.b2 = torch.nn.Parameter(W2), torch.nn.Parameter(b2)
        self.register_buffer("mask", mask)
        self.register_buffer("in_mean", torch.zeros(n_in, dtype=DTYPE) if in_mean is None else torch.as_tensor(in_mean, dtype=DTYPE))
        self.register_buffer("in_std", torch.ones(n_in, dtype=DTYPE) if in_std is None else torch.as_tensor(in_std, dtype=DTYPE))

    @property
    def L(self):
        return len(self.widths)

    def residual(self, x, u):
        """Residuals of all models: x ``(L, B, nx)`` or ``(B, nx)``, u ``(L, B, nu)`` or ``(B, nu)`` -> ``(L, B, nx)``."""
        if x.dim() == 2:
            x = x.expand(self.L, *x.shape)
        if u.dim() == 2:
            u = u.expand(self.L, *u.shape)
        z = torch.cat([x, u], dim=-1)
        zn = (z - self.in_mean) / self.in_std
        h = torch.tanh(torch.baddbmm(self.b1, zn, self.W1)) * self.mask
        return torch.baddbmm(self.b2, h, self.W2)

    def member(self, j):
        """Model j alone, as a one-model ensemble with the same weights."""
        m = KnodeEnsemble(self.nx, self.nu, [self.widths[j]], [self.seeds[j]], self.in_mean, self.in_std)
        w = self.widths[j]
        with torch.no_grad():
            m.W1[0, :, :w] = self.W1[j, :, :w]
            m.b1[0, 0, :w] = self.b1[j, 0, :w]
            m.W2[0, :w] = self.W2[j, :w]
            m.b2[0] = self.b2[j]
        return m

    def numpy_weights(self, j):
        """Model j's weights with the input scaling folded in: ``d = W2 tanh(W1 z + b1) + b2``.

        Shapes: ``W1 (w, n_in)``, ``b1 (w,)``, ``W2 (nx, w)``, ``b2 (nx,)`` (numpy float64).
        """
        w = self.widths[j]
        W1 = self.W1[j, :, :w].detach().numpy().T / self.in_std.numpy()[None, :]
        b1 = self.b1[j, 0, :w].detach().numpy() - W1 @ self.in_mean.numpy()
        return W1, b1, self.W2[j, :w].detach().numpy().T.copy(), self.b2[j, 0].detach().numpy().copy()


def rk4_step(f, y0, dt):
    """One step of torchdiffeq's ``method="rk4"`` (the 3/8 rule) of ``y' = f(y)``, written out: the
    same operations in the same order as ``odeint(..., method="rk4", options=dict(step_size=dt))``, so
    bitwise the same values and gradients (``tests/test_knode.py``), without odeint's per-call set-up
    (measured: 5-10 % of a training step)."""
    dt = torch.tensor(dt, dtype=y0.dtype)
    k1 = f(y0)
    k2 = f(y0 + dt * k1 * _ONE_THIRD)
    k3 = f(y0 + dt * (k2 - k1 * _ONE_THIRD))
    k4 = f(y0 + dt * (k1 - k2 + k3))
    return y0 + (k1 + 3 * (k2 + k3) + k4) * dt * 0.125


def one_step(system, ensemble, x, u, dt):
    """One-step predictions of every KNODE model by RK4 (:func:`rk4_step`, u held constant): x ``(B, nx)``
    (or per model ``(L, B, nx)``, with u ``(L, B, nu)``), u ``(B, nu)`` -> ``(L, B, nx)``."""
    X0 = x if x.dim() == 3 else x.expand(ensemble.L, *x.shape)
    return rk4_step(lambda X: system.f(X, u) + ensemble.residual(X, u), X0, dt)


def nominal_one_step(system, x, u, dt, which="nominal"):
    """One RK4 step (:func:`rk4_step`) of the nominal model (or ``which``): x ``(B, nx)``, u ``(B, nu)``."""
    return rk4_step(lambda X: system.f(X, u, which), x, dt)


def make_ensemble(system, widths, seed, x, u):
    """A fresh ensemble whose input scaling is the training data's mean and spread.

    The spread is floored by ``system.config.training.input_std_floor``: a component that hardly varies in the data
    (std 0 would divide by zero; the quadrotor's yaw, std 2e-4) would otherwise be scaled up so far
    that the network turns sharply over changes the data never showed.
    """
    z = np.concatenate([x, u], axis=1)
    seeds = [int(seed) * 1000 + j for j in range(len(widths))]
    if not system.config.training.standardise_inputs:  # the inputs as they are
        return KnodeEnsemble(system.nx, system.nu, widths, seeds)
    std = np.maximum(z.std(0), np.asarray(system.config.training.input_std_floor, float))
    return KnodeEnsemble(system.nx, system.nu, widths, seeds, z.mean(0), std)


def _check_training_inputs(x, u, x_next, config):
    for name, a in (("x", x), ("u", u), ("x_next", x_next)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"training data {name} holds NaN or inf: clean the data set before training")
    if not (len(x) == len(u) == len(x_next)):
        raise ValueError(f"x, u, x_next must have the same number of samples, got {len(x)}, {len(u)}, {len(x_next)}")
    if config.epochs < 1 or config.batch_size < 1:
        raise ValueError(f"epochs and batch_size must be >= 1, got {config.epochs} and {config.batch_size}")


def train(system, ensemble, x, u, x_next, config, seed, desc="train"):
    """Adam on the paper's loss, mean over samples of ``||x_hat_next - x_next||^2``, per model, with the
    settings of ``config`` (a :class:`kmpc.params.TrainConfig`: epochs, lr, weight decay, batch size,
    and the switches below), one RK4 step of ``system.dt``.

    The batch loss is the *sum* of the L models' losses, so each model sees exactly its own gradient.
    An epoch's loss is the mean of its mini-batch losses (by size). ``keep_best_epoch``: each model's
    full training loss after every epoch instead (a pass over all samples: half the pendulum's
    training time), and each model keeps its best epoch's weights (Adam can jump out of a very low
    loss late: measured on the quadrotor, 1e-9 to 1e-5), else its last. ``full_batch``: one Adam step
    per epoch on all samples. ``bootstrap``: each model trains on its own resample (with replacement)
    of the samples, drawn from ``seed`` (deep ensembles). Returns the epoch losses, ``(epochs, L)``.
    """
    _check_training_inputs(x, u, x_next, config)
    epochs, dt, M, L = config.epochs, system.dt, len(x), ensemble.L
    batch_size = M if config.full_batch else config.batch_size
    X, U, Y = (torch.as_tensor(a, dtype=DTYPE) for a in (x, u, x_next))
    # the batches are tiny: one thread is fastest (why: docs/decisions/2026-12-13-one-torch-thread-in-training.md)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    opt = torch.optim.Adam(ensemble.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    gen = torch.Generator().manual_seed(int(seed))
    # bag[j]: the samples model j trains on (all of them, or a bootstrap resample)
    bag = torch.randint(M, (L, M), generator=gen) if config.bootstrap else None
    history = np.zeros((epochs, L))
    params = (ensemble.W1, ensemble.b1, ensemble.W2, ensemble.b2)
    best_loss = torch.full((L,), float("inf"), dtype=DTYPE)  # keep_best_epoch: each model's best so far
    best = [p.detach().clone() for p in params]

    def loss(idx):  # per-model loss on the positions idx of each model's bag
        if bag is None:
            return ((one_step(system, ensemble, X[idx], U[idx], dt) - Y[idx]) ** 2).sum(-1).mean(-1)
        j = bag[:, idx]
        return ((one_step(system, ensemble, X[j], U[j], dt) - Y[j]) ** 2).sum(-1).mean(-1)

    for ep in progress(range(epochs), desc=desc):
        perm = torch.randperm(M, generator=gen)
        epoch_loss = torch.zeros(L, dtype=DTYPE)
        for i in range(0, M, batch_size):
            idx = perm[i:i + batch_size]
            per_model = loss(idx)  # (L,)
            opt.zero_grad()
            per_model.sum().backward()
            opt.step()
            epoch_loss += per_model.detach() * len(idx)
        history[ep] = (epoch_loss / M).numpy()
        if config.keep_best_epoch:
            with torch.no_grad():
                full = loss(torch.arange(M))
                better = full < best_loss
                best_loss = torch.where(better, full, best_loss)
                for b, p in zip(best, params):
                    b[better] = p[better]
            history[ep] = full.numpy()
    if config.keep_best_epoch:
        with torch.no_grad():
            for b, p in zip(best, params):
                p.copy_(b)
    torch.set_num_threads(threads)
    return history
