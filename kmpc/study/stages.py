"""The reproduction's stages, each cached on disk under a key made of everything it depends on.

data -> ensemble (training) -> weights -> test set -> prediction MSE (F1, F2); ensemble, weights -> closed loop.
Every stage takes the :class:`kmpc.systems.System` it runs on (``make_system(name, config)``: a variant is another
config). Seeds: every stage draws from ``numpy.random.default_rng([profile.seed, STAGE])``.

A stage's cache key digests the profile's name, seed and sizes, the ``system.config`` settings it reads, what the
modules and functions it runs do (their meaning, :mod:`kmpc.study.code_keys`: no comment or docstring moves a key)
and its upstream's keys: an edit recomputes exactly what depends on it; new code is served an old entry only where
``python -m kmpc verify`` showed it computes the same. ``python -m kmpc clean`` removes entries no key points to.
"""
from __future__ import annotations

import pickle
import shutil
import sys
from dataclasses import replace

import numpy as np
import torch

from ..casadi_bridge import wide_mlp
from ..ensemble import adam_weights, exact_weights, gram
from ..knode import KnodeEnsemble, make_ensemble, nominal_one_step, one_step, train
from ..metrics import prediction_mse, single_names
from ..nmpc import PredictionModel
from ..profiles import get_profile
from ..progress import progress
from ..results import write_atomic
from ..simulation import controller, run_task
from ..systems import make_system
# the keys (kmpc.study.keys), under the names the package and its tests reach them by here
from .keys import (PACKAGE, STAGE, STAGES, _canon, _source_files, cache_path, code_changed,  # noqa: F401
                   provenance, stage_key)
from .cluster import alone, journal, run_tasks

# stages computed in this process, in order: (system name, stage) (the cache tests read it)
COMPUTED = []


def rng(profile, stage, *more):
    return np.random.default_rng([profile.seed, STAGE[stage], *more])


def scaled(n, scale):
    """A number of epochs scaled by the profile (at least one)."""
    return max(1, int(round(n * scale)))


def _cached(profile, system, stage, make, extra=()):
    """``make()``'s value, from ``<cache_dir>/<system>_<stage>.<key>[.<extra>].pkl`` when that exists
    (``extra``: arguments that change the result, e.g. a subset of controllers). The tasks ``make()`` runs through
    :func:`kmpc.study.cluster.run_tasks` are journaled under the same name with ``.partial``: an interrupted stage
    resumes with the tasks it had ended. One process at a time makes an entry (its ``.lock``,
    :func:`kmpc.study.cluster.alone`): a second that asks for it meanwhile waits and is served the first one's value."""
    path = cache_path(system, stage, profile, extra)
    with alone(path.with_suffix(".lock")):  # another process making this entry: wait for it, then read its value
        if path.exists():
            try:
                return pickle.loads(path.read_bytes())
            except Exception as err:  # a truncated or foreign file: say so and recompute
                print(f"kmpc: cache file {path} is unreadable ({type(err).__name__}: {err}); recomputing it",
                      file=sys.stderr)
        COMPUTED.append((system.name, stage))
        partial = path.with_suffix(".partial")  # the tasks an interrupted make() had ended (cluster.journal)
        with journal(partial):
            value = make()
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, pickle.dumps(value))  # an interrupted write never leaves a half file under the real name
        shutil.rmtree(partial, ignore_errors=True)
        return value


def training_data(system, profile=None):
    """Samples ``(x_k, u_k, x_{k+1})`` from nominal MPC tracking random commands; 75/25 split in time."""
    prof = profile or get_profile()
    c = system.config.data

    def make():
        duration = c.duration * prof.data_duration_scale / c.runs
        nominal = PredictionModel("nominal", "nominal")
        runs = [run_task(system, nominal, rng(prof, "data", *([r] if r else [])), duration,
                         dither=(c.input_dither, rng(prof, "data", 2 * 10 ** 6 + r)) if c.input_dither else None)
                for r in range(c.runs)]
        noise = rng(prof, "data", 10 ** 6)
        for r in runs:  # what a sensor would report; the runs themselves are kept exact
            r["x_measured"] = system.project(r["x"] + c.state_noise * noise.standard_normal(r["x"].shape)) \
                if c.state_noise > 0 else r["x"]
        pairs = [(r["x_measured"][:-1], r["u"], r["x_measured"][1:]) for r in runs]
        if c.runs == 1:  # one run: split in time
            x, u, xn = pairs[0]
            m = int(round(c.train_fraction * len(x)))
            return dict(train=(x[:m], u[:m], xn[:m]), holdout=(x[m:], u[m:], xn[m:]), run=runs[0])
        m = int(round(c.train_fraction * c.runs))  # several runs: whole runs go to training or to the hold-out set
        if not 0 < m < c.runs:
            raise ValueError(f"{system.name}: {c.runs} runs leave no run for training or hold-out at fraction "
                             f"{c.train_fraction}; use at least {int(np.ceil(1 / (1 - c.train_fraction)))} runs")
        stack = lambda ps: tuple(np.concatenate([p[k] for p in ps]) for k in range(3))
        return dict(train=stack(pairs[:m]), holdout=stack(pairs[m:]), run=runs[0])
    return _cached(prof, system, "data", make)


def trained_ensemble(system, profile=None):
    """The KNODE ensemble trained (one vectorised batch) on the training split; with its loss history."""
    prof = profile or get_profile()
    c = system.config.training

    def make():
        x, u, xn = training_data(system, prof)["train"]
        torch.manual_seed(prof.seed)
        ens = make_ensemble(system, c.widths, prof.seed, x, u)
        cfg = replace(c, epochs=scaled(c.epochs, prof.epoch_scale))
        hist = train(system, ens, x, u, xn, cfg, seed=prof.seed, desc=f"{system.name} ensemble")
        return dict(state=ens.state_dict(), widths=ens.widths, seeds=ens.seeds, history=hist, epochs=cfg.epochs)
    d = _cached(prof, system, "ensemble", make)
    ens = KnodeEnsemble(system.nx, system.nu, d["widths"], d["seeds"])
    ens.load_state_dict(d["state"])
    return ens, d["history"]


def holdout_predictions(system, ens, holdout):
    """Every model's one-step predictions on ``holdout = (x, u, x_next)``, ``(L, M, nx)``, and the targets."""
    x, u, xn = (torch.as_tensor(a) for a in holdout)
    with torch.no_grad():
        return one_step(system, ens, x, u, system.dt).numpy(), xn.numpy()


def holdout_mse(system, profile=None):
    """One-step MSE on the hold-out split: ``(nominal model, (L,) per KNODE model)``."""
    prof = profile or get_profile()
    ens, _ = trained_ensemble(system, prof)
    x, u, xn = (torch.as_tensor(a) for a in training_data(system, prof)["holdout"])
    with torch.no_grad():
        nominal = float(((nominal_one_step(system, x, u, system.dt) - xn) ** 2).sum(-1).mean())
        knode = ((one_step(system, ens, x, u, system.dt) - xn) ** 2).sum(-1).mean(-1).numpy()
    return nominal, knode


def ensemble_weights(system, profile=None):
    """``{'equal', 'different', 'different_affine', 'exact_simplex', 'exact_affine'}`` -> alpha, plus G."""
    prof = profile or get_profile()
    c = system.config.weights

    def make():
        ens, _ = trained_ensemble(system, prof)
        pred, target = holdout_predictions(system, ens, training_data(system, prof)["holdout"])
        if c.normalise:  # every state component counts alike, whatever its unit
            scale = np.maximum(target.std(0), 1e-12)
            pred, target = pred / scale, target / scale
        G = gram(pred, target)
        cfg = replace(c, epochs=scaled(c.epochs, prof.epoch_scale))
        a_s, h_s = adam_weights(pred, target, cfg, simplex=True)
        a_a, h_a = adam_weights(pred, target, cfg, simplex=False)
        L = ens.L
        exact_s, exact_a = exact_weights(G, True), exact_weights(G, False)
        if c.method not in ("adam", "exact"):
            raise ValueError(f"unknown weight method {c.method!r}: use 'adam' or 'exact'")
        return dict(equal=np.full(L, 1 / L), different=a_s if c.method == "adam" else exact_s, different_affine=a_a,
                    adam_simplex=a_s, exact_simplex=exact_s, exact_affine=exact_a,
                    G=G, history_simplex=h_s, history_affine=h_a)
    return _cached(prof, system, "weights", make)


def prediction_models(system, profile=None):
    """Every prediction model of the study as a :class:`kmpc.nmpc.PredictionModel`, by the paper's names."""
    prof = profile or get_profile()
    ens, _ = trained_ensemble(system, prof)
    w = ensemble_weights(system, prof)
    models = {f"KNODE {j + 1} (w={ens.widths[j]})": PredictionModel(f"knode{j + 1}", "nominal", wide_mlp(ens, [1.0], [j]))
              for j in range(ens.L)}
    models["EnKNODE Equal"] = PredictionModel("equal", "nominal", wide_mlp(ens, w["equal"]))
    models["EnKNODE Different"] = PredictionModel("different", "nominal", wide_mlp(ens, w["different"]))
    models["nominal"] = PredictionModel("nominal", "nominal")
    models["true"] = PredictionModel("true", "true")
    return models


def test_trajectories(system, profile=None):
    """``profile.n_test`` trajectories under nominal MPC, random initial state and commands (unseen data)."""
    prof = profile or get_profile()

    def make():
        return [run_task(system, PredictionModel("nominal", "nominal"), rng(prof, "test", i), prof.test_duration)
                for i in progress(range(prof.n_test), desc=f"{system.name} test set")]
    return _cached(prof, system, "test", make)


def _worker(args):
    system_name, config, name, model, seed_parts, duration = args
    torch.set_num_threads(1)
    system = make_system(system_name, config)
    out = run_task(system, model, np.random.default_rng(seed_parts), duration, study=True)
    return name, seed_parts[-1], out


def _compile(args):
    """Build (and so compile) one controller's MPC model in a worker."""
    system_name, config, model = args
    controller(make_system(system_name, config), model)


def closed_loop_runs(system, names=None, profile=None, processes=2, scheduler=None, models=None):
    """``profile.n_closed_loop`` runs per controller, the same initial states and references for all:
    ``{name: [run, ...]}``. The runs are independent tasks (:func:`kmpc.study.cluster.run_tasks`): ``processes``
    local worker processes (one core each), or the Dask cluster at ``scheduler`` / ``$KMPC_SCHEDULER``; the numbers
    are the same either way. ``models``: the prediction models to control with (default :func:`prediction_models` of
    ``system``; a controller-only variant passes the headline's)."""
    prof = profile or get_profile()
    models = prediction_models(system, prof) if models is None else models
    everything = names is None
    names = list(models) if everything else list(names)
    unknown = [n for n in names if n not in models]
    if unknown:
        raise ValueError(f"unknown controllers {unknown}: choose from {list(models)}")

    def make():
        duration = prof.closed_loop_seconds(system.name)
        # compile each model's MPC once, models side by side, before the runs need them
        run_tasks(_compile, [(system.name, system.config, models[n]) for n in names], processes,
                  f"{system.name} MPC models (gcc)", scheduler)
        tasks = [(system.name, system.config, n, models[n], [prof.seed, STAGE["closed_loop"], i], duration)
                 for n in names for i in range(prof.n_closed_loop)]
        res = {n: [None] * prof.n_closed_loop for n in names}
        for name, i, out in run_tasks(_worker, tasks, processes, f"{system.name} closed loop", scheduler):
            res[name][i] = out
        return res
    return _cached(prof, system, "closed_loop", make, extra=() if everything else tuple(names))


def prediction_study(system, profile=None, processes=2, cached=True):
    """F1/F2 (cached; ``cached=False``: computed, stored nowhere): one-step and horizon MSE of every model on every
    test trajectory, ``{'one_step': {model: (n_test,)}, 'n_step': {...}, 'summary_one_step': {...}, 'summary_n_step':
    {...}}``. The "average model" is the mean of the single models' MSEs on each trajectory (as in the paper); the
    horizon is the config's. The models are independent tasks (:func:`kmpc.study.cluster.run_tasks`) in
    ``processes`` local workers or ``$KMPC_SCHEDULER``'s cluster (``processes=1``: in this one), the same numbers."""
    prof = profile or get_profile()

    def make():
        tests = test_trajectories(system, prof)
        models = prediction_models(system, prof)
        names = single_names(models) + ["EnKNODE Equal", "EnKNODE Different", "nominal"]
        tasks = [(system.name, system.config, models[n], tests) for n in names]
        per_model = (run_tasks(_prediction_mse, tasks, processes, f"{system.name} prediction MSE") if processes > 1
                     else [_prediction_mse(t) for t in tasks])
        mse = dict(zip(names, per_model))
        out = dict(one_step={n: v[:, 0] for n, v in mse.items()}, n_step={n: v[:, 1] for n, v in mse.items()})
        for kind in ("one_step", "n_step"):
            m = out[kind]
            ind = np.stack([m[n] for n in single_names(models)])
            med = np.median(ind)
            eq, di = m["EnKNODE Equal"], m["EnKNODE Different"]
            out["summary_" + kind] = dict(
                median_individual=med, median_equal=np.median(eq), median_different=np.median(di),
                median_nominal=np.median(m["nominal"]), equal_reduction_pct=100 * (1 - np.median(eq) / med),
                different_reduction_pct=100 * (1 - np.median(di) / med),
                different_beats_equal_pct=100 * np.mean(di < eq),
                equal_beats_average_pct=100 * np.mean(eq < ind.mean(0)),
                different_beats_average_pct=100 * np.mean(di < ind.mean(0)))
        return out
    return _cached(prof, system, "prediction", make) if cached else make()


def _prediction_mse(args):
    """One model's :func:`kmpc.metrics.prediction_mse` on every test trajectory: ``(n_test, 2)`` (one-step, horizon)."""
    system_name, config, model, tests = args
    system = make_system(system_name, config)
    return np.array([prediction_mse(system, model, tr, system.config.mpc.N) for tr in tests])

