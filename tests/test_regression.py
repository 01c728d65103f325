"""Regression references (do-mpc style): a short deterministic chain per case study, data -> a few
training epochs -> weights -> a few MPC steps -> prediction MSE, compared with the results stored
in ``tests/data/regression_<system>.json``.

Same seed and same machine kind: the numbers are bitwise equal. Across machines (another CPU,
BLAS kernel or compiler) they may differ in the last digits; the comparison allows ``RTOL``.
A change that is meant to move numbers updates the references deliberately:
``KMPC_UPDATE_REFERENCES=1 python -m pytest tests/test_regression.py``, then commit the JSON files
with a note on why the numbers moved.
"""
import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from kmpc.casadi_bridge import wide_mlp
from kmpc.ensemble import adam_weights, exact_weights, gram
from kmpc.knode import make_ensemble, train
from kmpc.metrics import prediction_mse
from kmpc.nmpc import PredictionModel
from kmpc.simulation import closed_loop, controller, run_task
from kmpc.study.stages import holdout_predictions
from kmpc.systems import make_system

DATA = Path(__file__).resolve().parent / "data"
RTOL, ATOL = 1e-7, 1e-12
UPDATE = os.environ.get("KMPC_UPDATE_REFERENCES") == "1"
# small sizes so that the chain takes seconds; the settings are otherwise the case study's own
CHAIN = dict(pendulum=dict(duration=1.0, widths=(8, 16, 24), epochs=3, weight_epochs=50, mpc_steps=5),
             quadrotor=dict(duration=1.5, widths=(4, 8), epochs=3, weight_epochs=50, mpc_steps=4))


def chain(system_name, seed=0):
    """The regression chain's numbers, as a flat dict of lists."""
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


@pytest.mark.parametrize("system_name", list(CHAIN))
def test_numbers_match_the_stored_references(system_name):
    got = {k: np.asarray(v, float).ravel().tolist() for k, v in chain(system_name).items()}
    path = DATA / f"regression_{system_name}.json"
    if UPDATE:
        DATA.mkdir(exist_ok=True)
        path.write_text(json.dumps(got, indent=1) + "\n")
        pytest.skip(f"references written to {path.name}")
    assert path.exists(), f"no references yet: run KMPC_UPDATE_REFERENCES=1 python -m pytest {Path(__file__).name}"
    want = json.loads(path.read_text())
    assert set(got) == set(want), f"the chain's quantities changed: {sorted(set(got) ^ set(want))}"
    moved = []
    for k in want:
        a, b = np.array(got[k]), np.array(want[k])
        if a.shape != b.shape or not np.allclose(a, b, rtol=RTOL, atol=ATOL):
            moved.append(f"  {k}: stored {np.array2string(b, precision=10)}, now {np.array2string(a, precision=10)}")
    assert not moved, (
        f"{system_name}: numbers moved beyond rtol {RTOL} (same seed; on the same machine kind they are bitwise "
        f"equal):\n" + "\n".join(moved) + "\nIf the change is meant to move them, update the references deliberately: "
        f"KMPC_UPDATE_REFERENCES=1 python -m pytest tests/test_regression.py, and say why in the commit.")
