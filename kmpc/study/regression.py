"""The regression chain (do-mpc style): a short deterministic chain per case study, data -> a few training epochs
-> weights -> a few MPC steps -> prediction MSE, whose numbers ``tests/data/regression_<system>.json`` stores.
``tests/test_regression.py`` checks them; ``python -m kmpc verify`` runs them first (:func:`compare`).
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from ..profiles import ROOT

DATA = ROOT / "tests" / "data"  # the references, beside the test that checks them
RTOL, ATOL = 1e-7, 1e-12
# small sizes so that the chain takes seconds; the settings are otherwise the case study's own
CHAIN = dict(pendulum=dict(duration=1.0, widths=(8, 16, 24), epochs=3, weight_epochs=50, mpc_steps=5),
             quadrotor=dict(duration=1.5, widths=(4, 8), epochs=3, weight_epochs=50, mpc_steps=4))
# the code the chain runs (verify keeps its pass while this code is the same by meaning): kmpc modules and
# sub-packages, and the functions of kmpc.study.stages it calls; tests/test_verify.py checks that every kmpc module
# the chain loads is one of these or computes nothing of its numbers (progress bars, the stages' key machinery)
CODE = ("__init__", "systems", "cases", "params", "profiles", "plant", "native", "simulation", "nmpc", "stability",
        "casadi_bridge", "cpu", "knode", "ensemble", "metrics", "stats", "study/regression")
STAGE_FUNCTIONS = ("holdout_predictions",)  # chain() imports these from kmpc.study.stages (a test checks it)


def chain(system_name, seed=0):
    """The regression chain's numbers, as a flat dict of lists."""
    import torch

    from ..casadi_bridge import wide_mlp
    from ..ensemble import adam_weights, exact_weights, gram
    from ..knode import make_ensemble, train
    from ..metrics import prediction_mse
    from ..nmpc import PredictionModel
    from ..simulation import closed_loop, controller, run_task
    from ..systems import make_system
    from .stages import holdout_predictions
    c = CHAIN[system_name]
    system = make_system(system_name)
    rng = np.random.default_rng([seed, 77])
    run = run_task(system, PredictionModel("nominal", "nominal"), rng, c["duration"])
    x, u, xn = run["x"][:-1], run["u"], run["x"][1:]
    m = int(round(system.config.data.train_fraction * len(x)))
    torch.manual_seed(seed)
    ens = make_ensemble(system, c["widths"], seed, x[:m], u[:m])
    history = train(system, ens, x[:m], u[:m], xn[:m], replace(system.config.training, epochs=c["epochs"]), seed=seed)
    pred, target = holdout_predictions(system, ens, (x[m:], u[m:], xn[m:]))
    alpha, _ = adam_weights(pred, target, replace(system.config.weights, epochs=c["weight_epochs"]), simplex=True)
    model = PredictionModel("different", "nominal", wide_mlp(ens, alpha))
    ctl = controller(system, model)
    x0, x_ref = system.sample_task(np.random.default_rng([seed, 78]), (c["mpc_steps"] + ctl.N) * system.mpc_dt)
    cl = closed_loop(system, ctl, x0, x_ref, steps=c["mpc_steps"] * system.control_every)
    one, horizon = prediction_mse(system, model, run, ctl.N)
    return dict(data_final_state=run["x"][-1], data_inputs_sum=[run["u"].sum()], train_loss_last=history[-1],
                alpha_different=alpha, alpha_exact=exact_weights(gram(pred, target), True),
                mpc_inputs=cl["u"][:: system.control_every].ravel(), mpc_final_state=cl["x"][-1],
                mpc_fallbacks=[float(cl["fallback"].sum())], prediction_mse=[one, horizon])




def compare(system_name):
    """``(bitwise, moved)``: whether the chain's numbers now are bitwise the stored references, and the quantities
    that moved beyond ``RTOL`` (each a line: stored, now)."""
    path = DATA / f"regression_{system_name}.json"
    if not path.exists():
        return False, [f"no references at {path}: make them with KMPC_UPDATE_REFERENCES=1 python -m pytest "
                       "tests/test_regression.py"]
    got = {k: np.asarray(v, float).ravel() for k, v in chain(system_name).items()}
    want = {k: np.asarray(v, float) for k, v in json.loads(path.read_text()).items()}
    if set(got) != set(want):
        return False, [f"the chain's quantities changed: {sorted(set(got) ^ set(want))}"]
    bitwise = all(got[k].shape == want[k].shape and np.array_equal(got[k], want[k]) for k in want)
    moved = [f"{k}: stored {np.array2string(want[k], precision=10)}, now {np.array2string(got[k], precision=10)}"
             for k in want if got[k].shape != want[k].shape or not np.allclose(got[k], want[k], rtol=RTOL, atol=ATOL)]
    return bitwise, moved
