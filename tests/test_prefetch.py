"""The prefetch computes every stage the notebooks need on a two-worker Dask cluster, and the notebooks then only read
the cache: the values are those of the notebooks' own route (a local pool of spawned processes), bitwise. Run in a
temporary copy of the package with a tiny profile (known to the cluster's workers too) and a two-model ensemble."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

TINY = """
    "tiny": Profile("tiny", epoch_scale=0.004, n_test=1, test_duration=0.2, n_closed_loop=2,
                    closed_loop_duration={"pendulum": 0.05, "quadrotor": 0.05}, data_duration_scale=0.02),
"""
# prefetch into the cache, then every stage again in-process (what the notebooks do); then the same stages by the
# notebooks' own route into a fresh cache; prints what each computed and whether the values agree bitwise
SCRIPT = """
import json, pickle, shutil, sys
import numpy as np
from kmpc.profiles import get_profile
from kmpc.study import stages
from kmpc.study.prefetch import compute_stages, _compute_stage
from kmpc.study.cluster import run_tasks
from kmpc.systems import make_system

prof, pendulum = get_profile("tiny"), make_system("pendulum")
shutil.rmtree(prof.cache_dir, ignore_errors=True)
compute_stages("tiny", 0, ["pendulum"], ["pendulum"])
made = {p.name: pickle.loads(p.read_bytes()) for p in prof.cache_dir.iterdir()}
stages.COMPUTED.clear()  # the prefetch computed the closed loops in this process
stages.training_data(pendulum, prof); stages.ensemble_weights(pendulum, prof); stages.test_trajectories(pendulum, prof)
stages.closed_loop_runs(pendulum, profile=prof)
read_only = list(stages.COMPUTED)

shutil.rmtree(prof.cache_dir)
run_tasks(_compute_stage, [("tiny", 0, "pendulum", s) for s in ("ensemble_weights", "test_trajectories")], processes=1)
stages.closed_loop_runs(pendulum, profile=prof, processes=2)
again = {p.name: pickle.loads(p.read_bytes()) for p in prof.cache_dir.iterdir()}

def same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a if k != "solve_time")
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if hasattr(a, "numpy"):
        a, b = a.numpy(), b.numpy()
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    return a == b or (isinstance(a, float) and np.isnan(a) and np.isnan(b))

print(json.dumps(dict(files=sorted(made), again=sorted(again), read_only=read_only,
                      differ=[k for k in made if not same(made[k], again[k])])))
"""


def test_the_prefetch_fills_the_cache_the_notebooks_read_with_the_values_of_their_own_route(tmp_path):
    shutil.copytree(ROOT / "kmpc", tmp_path / "kmpc", ignore=shutil.ignore_patterns("__pycache__"))
    for path, old, new in [("params.py", "widths=(64, 128, 192, 256, 320)", "widths=(3, 4)"),
                           ("profiles.py", 'PROFILES = {\n', 'PROFILES = {\n' + TINY.strip("\n") + "\n")]:
        text = (tmp_path / "kmpc" / path).read_text()
        assert old in text, f"{old!r} not in {path}: the test needs updating"
        (tmp_path / "kmpc" / path).write_text(text.replace(old, new, 1))
    (tmp_path / "build").mkdir()
    (ROOT / "build" / "casadi").mkdir(parents=True, exist_ok=True)
    (tmp_path / "build" / "casadi").symlink_to(ROOT / "build" / "casadi")  # compiled models are named by their C
    env = {k: v for k, v in os.environ.items() if not k.startswith("KMPC_")} | dict(PYTHONPATH=str(tmp_path),
                                                                                     KMPC_PROGRESS="0")
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    stems = sorted(name.split(".")[0] for name in got["files"])
    assert stems == [f"pendulum_{s}" for s in ("closed_loop", "data", "ensemble", "test", "weights")], got
    assert got["read_only"] == [], f"the notebooks' calls computed {got['read_only']} again"
    assert got["again"] == got["files"], "the notebooks' route names its stages by other keys"
    assert got["differ"] == [], f"the prefetch's values differ from the notebooks' route in {got['differ']}"
