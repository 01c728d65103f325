"""Torch KNODE residuals as CasADi functions.

The weighted ensemble ``sum_j alpha_j d_j`` is exactly one wide MLP: stack the hidden layers,
scale model j's output layer by ``alpha_j``. ``wide_mlp`` builds those matrices.
"""
from __future__ import annotations

import casadi as ca
import numpy as np


def wide_mlp(ensemble, alpha=None, members=None):
    """``(W1 (H, n_in), b1 (H,), W2 (nx, H), b2 (nx,))`` of ``sum_j alpha_j d_j`` over ``members``.

    ``alpha`` defaults to equal weights over ``members`` (default: all models).
    """
    members = list(range(ensemble.L)) if members is None else list(members)
    alpha = np.full(len(members), 1 / len(members)) if alpha is None else np.asarray(alpha, float)
    if alpha.shape != (len(members),):
        raise ValueError(f"alpha must have one weight per member ({len(members)}), got shape {alpha.shape}")
    parts = [ensemble.numpy_weights(j) for j in members]
    W1 = np.concatenate([p[0] for p in parts], axis=0)
    b1 = np.concatenate([p[1] for p in parts])
    W2 = np.concatenate([a * p[2] for a, p in zip(alpha, parts)], axis=1)
    b2 = sum(a * p[3] for a, p in zip(alpha, parts))
    return W1, b1, W2, b2


def mlp(z, W1, b1, W2, b2):
    """The KNODE residual ``W2 tanh(W1 z + b1) + b2``, written once for every backend.

    ``z``: a CasADi column ``(n_in, 1)``, or numpy / torch rows ``(..., n_in)``. The compiled NMPC
    calls the same formulas as C (``kmpc/native/mlp.c``), tested against this one.
    """
    if isinstance(z, (ca.SX, ca.MX, ca.DM)):
        return ca.mtimes(W2, ca.tanh(ca.mtimes(W1, z) + b1)) + b2
    tanh = getattr(z, "tanh", None)
    h = (z @ W1.T + b1).tanh() if tanh is not None else np.tanh(z @ W1.T + b1)
    return h @ W2.T + b2


def residual_function(nx, nu, weights, name="d"):
    """CasADi Function ``d(x, u) -> (nx, 1)`` of one MLP ``weights = (W1, b1, W2, b2)``, inlined as constants."""
    x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
    W1, b1, W2, b2 = (ca.DM(w) for w in weights)
    return ca.Function(name, [x, u], [mlp(ca.vertcat(x, u), W1, b1, W2, b2)])


def largest_bridge_error(ensemble, weight_sets, x, u):
    """Largest ``|CasADi - torch|`` of the residual on inputs ``x (B, nx)``, ``u (B, nu)``, over every
    single model and every ensemble weighting in ``weight_sets`` (a list of ``(L,)`` arrays)."""
    import torch

    with torch.no_grad():
        d_all = ensemble.residual(torch.tensor(x), torch.tensor(u)).numpy()   # (L, B, nx)
    cases = [([j], [1.0]) for j in range(ensemble.L)] + [(range(ensemble.L), a) for a in weight_sets]
    worst = 0.0
    for members, alpha in cases:
        d_ca = residual_function(ensemble.nx, ensemble.nu, wide_mlp(ensemble, alpha, members)).map(len(x))(x.T, u.T).full().T
        worst = max(worst, float(np.abs(d_ca - np.tensordot(np.asarray(alpha), d_all[list(members)], axes=1)).max()))
    return worst

