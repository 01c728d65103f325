"""The exercises' small problems, one definition for the exercise notebooks and their checks."""
from __future__ import annotations

import os
import pathlib
from dataclasses import replace

import numpy as np


def transitions(system, n, seed, state_scale=(1.0, 3.0)):
    """``n`` transitions ``(x, u, x_next)`` of the true plant from states and inputs drawn uniformly
    (pendulum: |theta| <= 1 rad, |theta_dot| <= 3 rad/s, the full torque range), one sample ``dt`` each."""
    from ..simulation import plant_step

    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, system.nx)) * np.asarray(state_scale)
    u = rng.uniform(system.u_min, system.u_max, (n, system.nu))
    x_next = np.array([plant_step(system, xi, ui) for xi, ui in zip(x, u)])
    return x, u, x_next


def small_ensemble(system, widths=(8, 16, 32), epochs=100, n=600, seed=0, holdout_fraction=0.25):
    """A small KNODE ensemble trained in seconds on :func:`transitions`.

    Returns ``dict(ensemble, train=(x, u, x_next), holdout=(x, u, x_next), losses)`` (losses per epoch and model).
    """
    from ..knode import make_ensemble, train

    x, u, xn = transitions(system, n, seed)
    m = int(round((1 - holdout_fraction) * n))
    ens = make_ensemble(system, widths, seed, x[:m], u[:m])
    losses = train(system, ens, x[:m], u[:m], xn[:m], replace(system.config.training, epochs=epochs), seed)
    return dict(ensemble=ens, train=(x[:m], u[:m], xn[:m]), holdout=(x[m:], u[m:], xn[m:]), losses=losses)


def closed_loop_tasks(system, n=2, duration=5.0, seed=7):
    """``n`` closed-loop test cases ``(x0, x_ref)`` with the closed-loop study's command schedule."""
    return [system.sample_task(np.random.default_rng([seed, i]), duration, closed_loop=True) for i in range(n)]


COURSE_DATA_VAR = "KMPC_COURSE_DATA"  # a folder of the grader's stage data (npz), set in graded kernels


def stage_data(system):
    """The trained ensemble, the hold-out Gram matrix ``G`` and the test trajectories of the active
    profile, ``dict(ens, G, tests)``: from ``$KMPC_COURSE_DATA/<system>_stages.npz`` when that is set
    (the grader's data, plain arrays), else from :mod:`kmpc.study.stages` (cached per profile)."""
    folder = os.environ.get(COURSE_DATA_VAR)
    if not folder:
        from ..study import stages
        ens, _ = stages.trained_ensemble(system)
        return dict(ens=ens, G=stages.ensemble_weights(system)["G"], tests=stages.test_trajectories(system))
    import torch

    from ..knode import KnodeEnsemble

    with np.load(pathlib.Path(folder) / f"{system.name}_stages.npz", allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    ens = KnodeEnsemble(system.nx, system.nu, tuple(int(w) for w in d["widths"]), tuple(int(s) for s in d["seeds"]))
    ens.load_state_dict({k[4:]: torch.as_tensor(v) for k, v in d.items() if k.startswith("ens/")})
    n = int(d["n_tests"])
    tests = [{k.split("/", 2)[2]: v for k, v in d.items() if k.startswith(f"test/{i}/")} for i in range(n)]
    return dict(ens=ens, G=d["G"], tests=tests)


def reordered(ens, order):
    """``ens`` (a :class:`kmpc.knode.KnodeEnsemble`) with its models in the order ``order`` (a permutation)."""
    import torch

    from ..knode import KnodeEnsemble

    order = [int(i) for i in order]
    if sorted(order) != list(range(ens.L)):
        raise ValueError(f"order must be a permutation of 0..{ens.L - 1}, got {order}")
    out = KnodeEnsemble(ens.nx, ens.nu, [ens.widths[i] for i in order], [ens.seeds[i] for i in order])
    state = ens.state_dict()
    per_model = ("W1", "b1", "W2", "b2", "mask")
    out.load_state_dict({k: (v[torch.as_tensor(order)] if k in per_model else v).clone() for k, v in state.items()})
    return out


def export_stage_data(system, folder, order=None):
    """Write :func:`stage_data` of ``system`` (from :mod:`kmpc.study.stages`) as plain arrays to
    ``folder/<system>_stages.npz``, for :func:`stage_data` to read in a graded kernel; with ``order``,
    the ensemble's models (and the Gram matrix) in that order: the grader's hidden input, so that answers
    computed on the committed order fail."""
    from ..study import stages
    ens, _ = stages.trained_ensemble(system)
    data = dict(G=np.asarray(stages.ensemble_weights(system)["G"]), tests=stages.test_trajectories(system))
    if order is not None:
        ens, data["G"] = reordered(ens, order), data["G"][np.ix_(list(order), list(order))]
    arrays = {f"ens/{k}": v.detach().cpu().numpy() for k, v in ens.state_dict().items()}
    arrays.update(widths=np.array(ens.widths), seeds=np.array(ens.seeds), G=np.asarray(data["G"]),
                  n_tests=np.array(len(data["tests"])))
    for i, tr in enumerate(data["tests"]):
        arrays.update({f"test/{i}/{k}": np.asarray(v) for k, v in tr.items()})
    path = pathlib.Path(folder) / f"{system.name}_stages.npz"
    np.savez(path, **arrays)
    return path
