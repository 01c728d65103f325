"""Ensemble weights: Equal, and Different from the hold-out problem (paper eq. ``nnls``).

With the one-step predictions ``xhat_ij`` of model j on hold-out sample i, and ``E_i`` the
``(nx, L)`` matrix of errors ``xhat_ij - x_i``, the constraint ``sum_j alpha_j = 1`` turns the
objective into ``alpha' G alpha`` with ``G = sum_i E_i' E_i / (M_v - 1)``: a small constrained
least-squares problem. ``exact_weights`` solves it exactly (KKT system; for the simplex, every
support set is tried); ``adam_weights`` solves it the paper's way, with Adam.
"""
from __future__ import annotations

import itertools

import numpy as np
import torch

from .progress import progress


def gram(pred, target):
    """``G (L, L)`` from per-model predictions ``pred (L, M, nx)`` and targets ``(M, nx)``."""
    E = np.asarray(pred) - np.asarray(target)[None]
    if not np.all(np.isfinite(E)):
        raise ValueError("hold-out predictions hold NaN or inf: the models or the data are broken")
    return np.einsum("jmk,lmk->jl", E, E) / (E.shape[1])


def objective(G, alpha):
    return float(alpha @ G @ alpha)


def exact_weights(G, simplex=True):
    """Minimiser of ``alpha' G alpha`` with ``sum alpha = 1`` (and ``alpha >= 0`` if ``simplex``)."""
    L = G.shape[0]

    def kkt(support):
        S = list(support)
        M = np.zeros((len(S) + 1, len(S) + 1))
        M[:-1, :-1], M[:-1, -1], M[-1, :-1] = 2 * G[np.ix_(S, S)], 1, 1
        sol = np.linalg.lstsq(M, np.r_[np.zeros(len(S)), 1.0], rcond=None)[0]
        a = np.zeros(L)
        a[S] = sol[:-1]
        return a

    if not simplex:
        return kkt(range(L))
    best = None
    for k in range(1, L + 1):
        for S in itertools.combinations(range(L), k):
            a = kkt(S)
            if np.all(a >= -1e-12) and (best is None or objective(G, a) < objective(G, best)):
                best = np.clip(a, 0, None) / np.clip(a, 0, None).sum()
    return best


def adam_weights(pred, target, config, simplex=True):
    """The paper's procedure: Adam on the hold-out MSE of ``sum_j alpha_j xhat_j``, with the settings of
    ``config`` (a :class:`kmpc.params.WeightConfig`: lr, weight decay, epochs).

    Simplex: ``alpha = softmax(beta)``; affine: ``alpha = 1/L + beta - mean(beta)``. Starts at equal weights.
    Returns ``(alpha, history)``.
    """
    P = torch.as_tensor(np.asarray(pred), dtype=torch.float64)
    T = torch.as_tensor(np.asarray(target), dtype=torch.float64)
    L = P.shape[0]
    beta = torch.zeros(L, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([beta], lr=config.lr, weight_decay=config.weight_decay)
    epochs = config.epochs
    alpha_of = (lambda b: torch.softmax(b, 0)) if simplex else (lambda b: 1 / L + b - b.mean())
    hist = np.zeros(epochs)
    for ep in progress(range(epochs), desc="weights"):
        a = alpha_of(beta)
        loss = (((a[:, None, None] * P).sum(0) - T) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        hist[ep] = loss.item()
    return alpha_of(beta).detach().numpy(), hist
