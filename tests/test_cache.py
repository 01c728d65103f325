"""Caches follow the code: in a temporary copy of the package, an edit recomputes exactly the stages
that depend on it, and a corrupt cache file is reported and recomputed."""
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# runs every pendulum stage on a tiny profile (the profile's sizes are part of the keys) and prints
# which stages were computed in this process
SCRIPT = """
import dataclasses, json
from kmpc import pipeline as pl, profiles
profiles.PROFILES["tiny"] = dataclasses.replace(
    profiles.PROFILES["quick"], name="tiny", epoch_scale=0.004, n_test=1, test_duration=0.2, n_closed_loop=1,
    closed_loop_duration={"pendulum": 0.05, "quadrotor": 0.05}, data_duration_scale=0.02)
prof = profiles.get_profile("tiny")
pl.training_data("pendulum", prof)
pl.trained_ensemble("pendulum", prof)
pl.ensemble_weights("pendulum", prof)
pl.test_trajectories("pendulum", prof)
pl.closed_loop_runs("pendulum", ["nominal"], prof, processes=1)
stale = pl.clean_stale(prof, dry_run=True)
print(json.dumps(dict(computed=[s for _, s in pl.COMPUTED], stale=[p.name for p in stale])))
"""
ALL = ["data", "ensemble", "weights", "test", "closed_loop"]


@pytest.fixture(scope="module")
def copy(tmp_path_factory):
    """A copy of the package whose pendulum ensemble is tiny (two models of 3 and 4 units)."""
    root = tmp_path_factory.mktemp("kmpc_copy")
    shutil.copytree(ROOT / "kmpc", root / "kmpc", ignore=shutil.ignore_patterns("__pycache__"))
    edit(root / "kmpc" / "params.py", "widths=(64, 128, 192, 256, 320)", "widths=(3, 4)")
    return root


def edit(path, old, new):
    text = path.read_text()
    assert old in text, f"{old!r} not in {path.name}: the test needs updating"
    path.write_text(text.replace(old, new, 1))


def run(root):
    env = dict(os.environ, PYTHONPATH=str(root), KMPC_PROGRESS="0")
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=root, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def test_an_edit_recomputes_exactly_the_stages_that_depend_on_it(copy):
    first, _ = run(copy)
    assert first["computed"] == ALL
    again, _ = run(copy)
    assert again["computed"] == [], "nothing changed, so nothing may be recomputed"

    # a parameter of the weight problem: the weights and what uses them
    edit(copy / "kmpc" / "params.py", "weights=WeightConfig(lr=2e-3,", "weights=WeightConfig(lr=2.5e-3,")
    r, _ = run(copy)
    assert r["computed"] == ["weights", "closed_loop"]
    assert len(r["stale"]) == 2, "the replaced weights and closed-loop entries are stale"

    # a quadrotor parameter: no pendulum stage depends on it
    edit(copy / "kmpc" / "params.py", "drag_k1=0.01,", "drag_k1=0.02,")
    assert run(copy)[0]["computed"] == []

    # a function the training stage uses: training and everything downstream, not the data or test set
    edit(copy / "kmpc" / "knode.py", "    batch_size = M if config.full_batch else config.batch_size\n",
         "    batch_size = M if config.full_batch else config.batch_size  # edited\n")
    assert run(copy)[0]["computed"] == ["ensemble", "weights", "closed_loop"]

    # the simulation: every stage (the data feed training)
    edit(copy / "kmpc" / "simulation.py", "def reference_window(", "# edited\ndef reference_window(")
    assert run(copy)[0]["computed"] == ALL


def test_a_corrupt_cache_file_is_reported_and_recomputed(copy):
    run(copy)
    cache = copy / "build" / "tiny" / "cache"
    entry = max(cache.glob("pendulum_weights.*.pkl"), key=lambda p: p.stat().st_mtime)  # the current one
    entry.write_bytes(b"not a pickle")
    r, err = run(copy)
    assert r["computed"] == ["weights"]
    assert re.search(r"cache file .*pendulum_weights.* is unreadable .*recomputing it", err), err


def test_clean_removes_stale_entries_only(copy):
    from kmpc import pipeline as pl
    from kmpc.profiles import get_profile
    prof = get_profile("quick")
    folder = prof.cache_dir
    folder.mkdir(parents=True, exist_ok=True)
    stale = folder / "pendulum_data.0000000000deadbeef00.pkl"
    stale.write_bytes(b"old")
    assert stale in pl.clean_stale(prof, dry_run=True) and stale.exists()
    removed = pl.clean_stale(prof)
    assert stale in removed and not stale.exists()
    keys = pl.current_cache_keys(prof)
    assert all(keys.get(p.name.split('.')[0]) != p.name.split('.')[1] for p in removed)
