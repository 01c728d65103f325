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
from pathlib import Path

import numpy as np
import pytest

from kmpc.study.regression import ATOL, CHAIN, DATA, RTOL, chain

UPDATE = os.environ.get("KMPC_UPDATE_REFERENCES") == "1"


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
