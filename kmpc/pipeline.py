"""The reproduction's stages, each cached on disk per profile so that any notebook can start cold.

data -> ensemble (training) -> weights -> test set -> prediction MSE -> closed loop.
Seeds: every stage draws from ``numpy.random.default_rng([profile.seed, STAGE])``.
"""
from __future__ import annotations

import multiprocessing as mp
import pickle

import numpy as np
import torch

from . import params as PARAMS
from .casadi_bridge import wide_mlp
from .ensemble import adam_weights, exact_weights, gram
from .knode import KnodeEnsemble, make_ensemble, one_step, train
from .mpc import PredictionModel
from .profiles import get_profile
from .progress import progress
from .simulation import TrackingController, closed_loop
from .systems import make_system

STAGE = dict(data=1, test=2, closed_loop=3, train=4)


def config(system):
    return getattr(PARAMS, system.name.upper())


def rng(profile, stage, *more):
    return np.random.default_rng([profile.seed, STAGE[stage], *more])


def controller(system, model, **kw):
    c = config(system)
    return TrackingController(system, model, c["N"], c["Q"], c["R"], c["rho"], c["gamma"], c["terminal_penalty"], **kw)


def _cached(profile, name, make):
    path = profile.cache_dir / f"{name}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    value = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(value))
    return value


def run_task(system, model, r, duration):
    """One closed-loop run under ``model``'s MPC from a random initial state and reference."""
    x0 = system.sample_initial_state(r)
    _, x_ref = system.sample_reference(r, duration, x0)
    return closed_loop(system, controller(system, model), x0, x_ref)


def training_data(system_name, profile=None):
    """Samples ``(x_k, u_k, x_{k+1})`` from nominal MPC tracking random commands; 75/25 split in time."""
    prof = profile or get_profile()
    system = make_system(system_name)
    c = config(system)

    def make():
        duration = c["data_duration"] * prof.data_duration_scale
        run = run_task(system, PredictionModel("nominal", "nominal"), rng(prof, "data"), duration)
        x, u, xn = run["x"][:-1], run["u"], run["x"][1:]
        m = int(round(c["train_fraction"] * len(x)))
        return dict(train=(x[:m], u[:m], xn[:m]), holdout=(x[m:], u[m:], xn[m:]), run=run)
    return _cached(prof, f"{system_name}_data", make)


def trained_ensemble(system_name, profile=None):
    """The KNODE ensemble trained (one vectorised batch) on the training split; with its loss history."""
    prof = profile or get_profile()
    system = make_system(system_name)
    c = config(system)

    def make():
        x, u, xn = training_data(system_name, prof)["train"]
        torch.manual_seed(prof.seed)
        ens = make_ensemble(system, c["widths"], prof.seed, x, u)
        epochs = max(1, int(round(c["epochs"] * prof.epoch_scale)))
        hist = train(system, ens, x, u, xn, system.dt, epochs, c["lr"], c["weight_decay"], c["batch_size"],
                     seed=prof.seed, desc=f"{system_name} ensemble")
        return dict(state=ens.state_dict(), widths=ens.widths, seeds=ens.seeds, history=hist, epochs=epochs)
    d = _cached(prof, f"{system_name}_ensemble", make)
    ens = KnodeEnsemble(system.nx, system.nu, d["widths"], d["seeds"])
    ens.load_state_dict(d["state"])
    return ens, d["history"]


def holdout_predictions(system, ens, holdout):
    x, u, xn = (torch.as_tensor(a) for a in holdout)
    with torch.no_grad():
        return one_step(system, ens, x, u, system.dt).numpy(), xn.numpy()


def ensemble_weights(system_name, profile=None):
    """``{'equal', 'different', 'different_affine', 'exact_simplex', 'exact_affine'}`` -> alpha, plus G."""
    prof = profile or get_profile()
    system = make_system(system_name)
    c = config(system)
    ens, _ = trained_ensemble(system_name, prof)
    pred, target = holdout_predictions(system, ens, training_data(system_name, prof)["holdout"])
    G = gram(pred, target)
    epochs = max(1, int(round(c["weight_epochs"] * prof.epoch_scale)))
    a_s, h_s = adam_weights(pred, target, c["weight_lr"], c["weight_decay_alpha"], epochs, simplex=True)
    a_a, h_a = adam_weights(pred, target, c["weight_lr"], c["weight_decay_alpha"], epochs, simplex=False)
    L = ens.L
    return dict(equal=np.full(L, 1 / L), different=a_s, different_affine=a_a,
                exact_simplex=exact_weights(G, True), exact_affine=exact_weights(G, False),
                G=G, history_simplex=h_s, history_affine=h_a)


def prediction_models(system_name, profile=None):
    """Every prediction model of the study as a :class:`PredictionModel`, by the paper's names."""
    prof = profile or get_profile()
    ens, _ = trained_ensemble(system_name, prof)
    w = ensemble_weights(system_name, prof)
    models = {f"KNODE {j + 1} (w={ens.widths[j]})": PredictionModel(f"knode{j + 1}", "nominal", wide_mlp(ens, [1.0], [j]))
              for j in range(ens.L)}
    models["EnKNODE Equal"] = PredictionModel("equal", "nominal", wide_mlp(ens, w["equal"]))
    models["EnKNODE Different"] = PredictionModel("different", "nominal", wide_mlp(ens, w["different"]))
    models["nominal"] = PredictionModel("nominal", "nominal")
    models["true"] = PredictionModel("true", "true")
    return models


def test_trajectories(system_name, profile=None):
    """``profile.n_test`` trajectories under nominal MPC, random initial state and commands (unseen data)."""
    prof = profile or get_profile()
    system = make_system(system_name)

    def make():
        return [run_task(system, PredictionModel("nominal", "nominal"), rng(prof, "test", i), prof.test_duration)
                for i in progress(range(prof.n_test), desc=f"{system_name} test set")]
    return _cached(prof, f"{system_name}_test", make)


def prediction_mse(system, model, traj, N):
    """One-step MSE and N-step open-loop MSE (mean over start times and horizon steps) on one trajectory.

    MSE is ``mean ||x_hat - x||^2`` over samples, summed over state components, as in the loss.
    """
    F = model.discrete_numpy(system, system.dt)
    X, U = traj["x"], traj["u"]
    one = np.mean(np.sum((F(X[:-1], U) - X[1:]) ** 2, axis=1))
    starts = np.arange(len(U) - N + 1)
    Z = X[starts]
    err = 0.0
    for i in range(N):
        Z = F(Z, U[starts + i])
        err += np.sum((Z - X[starts + i + 1]) ** 2, axis=1)
    return float(one), float(np.mean(err / N))


def _worker(args):
    system_name, name, model, seed_parts, duration = args
    torch.set_num_threads(1)
    system = make_system(system_name)
    out = run_task(system, model, np.random.default_rng(seed_parts), duration)
    return name, seed_parts[-1], out


def closed_loop_runs(system_name, names=None, profile=None, processes=2):
    """``profile.n_closed_loop`` runs per controller, the same initial states and references for all.

    Runs go to ``processes`` worker processes (one core each). Returns ``{name: [run, ...]}``.
    """
    prof = profile or get_profile()
    models = prediction_models(system_name, prof)
    names = list(models) if names is None else names

    def make():
        duration = prof.closed_loop_duration[system_name]
        tasks = [(system_name, n, models[n], [prof.seed, STAGE["closed_loop"], i], duration)
                 for n in names for i in range(prof.n_closed_loop)]
        res = {n: [None] * prof.n_closed_loop for n in names}
        with mp.get_context("fork").Pool(processes) as pool:
            for name, i, out in progress(pool.imap_unordered(_worker, tasks), total=len(tasks), desc=f"{system_name} closed loop"):
                res[name][i] = out
        return res
    return _cached(prof, f"{system_name}_closed_loop", make)
