"""Caches follow the code: in a temporary copy of the package, an edit recomputes exactly the stages
that depend on it, a corrupt cache file is reported and recomputed, and clean removes only stale entries."""
import json
import os
import re
import shutil
from pathlib import Path

import pytest
import warm_python

ROOT = Path(__file__).resolve().parent.parent

# runs every pendulum stage on a tiny profile (the profile's sizes are part of the keys) and prints
# which stages were computed in this process
PROFILE = """
import dataclasses, json
from kmpc import profiles
from kmpc.study import stages
from kmpc.systems import make_system
profiles.PROFILES["tiny"] = dataclasses.replace(
    profiles.PROFILES["quick"], name="tiny", epoch_scale=0.004, n_test=1, test_duration=0.2, n_closed_loop=1,
    closed_loop_duration={"pendulum": 0.05, "quadrotor": 0.05}, data_duration_scale=0.02)
prof = profiles.get_profile("tiny")
"""
SCRIPT = PROFILE + """
pendulum = make_system("pendulum")
stages.training_data(pendulum, prof)
stages.trained_ensemble(pendulum, prof)
stages.ensemble_weights(pendulum, prof)
stages.test_trajectories(pendulum, prof)
stages.closed_loop_runs(pendulum, ["nominal"], prof, processes=1)
from kmpc.study import clean
stale = clean.clean_stale(prof, dry_run=True)
print(json.dumps(dict(computed=[s for _, s in stages.COMPUTED], stale=[p.name for p in stale])))
"""
# removes the stale entries of the copy's cache and lists what is left
CLEAN = PROFILE + """
from kmpc.study import clean
removed = clean.clean_stale(prof)
print(json.dumps(dict(removed=[p.name for p in removed], kept=sorted(p.name for p in prof.cache_dir.iterdir()),
                      keys=clean.current_cache_keys(prof))))
"""
ALL = ["data", "ensemble", "weights", "test", "closed_loop"]


@pytest.fixture(scope="module")
def copy(tmp_path_factory, copy_package):
    """A copy of the package whose pendulum ensemble is tiny (two models of 3 and 4 units)."""
    root = copy_package(tmp_path_factory.mktemp("kmpc_copy"))
    edit_parameter(root, "widths=(64, 128, 192, 256, 320)", "widths=(3, 4)")
    return root


def edit(path, old, new):
    text = path.read_text()
    assert old in text, f"{old!r} not in {path.name}: the test needs updating"
    path.write_text(text.replace(old, new, 1))


def edit_parameter(root, old, new):
    """``edit`` in the parameters file of the package copy at ``root`` that holds ``old`` (kmpc/params.py, or a case
    study's own, kmpc/cases/<name>/params.py)."""
    files = [root / "kmpc" / "params.py", *sorted((root / "kmpc" / "cases").glob("*/params.py"))]
    holders = [f for f in files if f.exists() and old in f.read_text()]
    assert len(holders) == 1, f"{old!r} is in {len(holders)} parameter files: the test needs updating"
    edit(holders[0], old, new)


def run(root, script=SCRIPT, fresh=False):
    """``python -c script`` in the package copy at ``root``: its last line of output (JSON) and its stderr. In a
    process forked with the numeric libraries loaded (:mod:`warm_python`), or in a new interpreter (``fresh``)."""
    env = dict(os.environ, PYTHONPATH=str(root), KMPC_PROGRESS="0")
    out = warm_python.run(["-c", script], cwd=root, env=env, timeout=600, fresh=fresh)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def test_an_edit_recomputes_exactly_the_stages_that_depend_on_it(copy):
    first, _ = run(copy)
    assert first["computed"] == ALL
    again, _ = run(copy, fresh=True)  # a new interpreter: another string-hash seed than the forked runs share
    assert again["computed"] == [], "nothing changed, so nothing may be recomputed"

    # a parameter of the weight problem: the weights and what uses them
    edit_parameter(copy, "weights=WeightConfig(lr=2e-3,", "weights=WeightConfig(lr=2.5e-3,")
    r, _ = run(copy)
    assert r["computed"] == ["weights", "closed_loop"]
    assert len(r["stale"]) == 2, "the replaced weights and closed-loop entries are stale"

    # a quadrotor parameter: no pendulum stage depends on it
    edit_parameter(copy, "drag_k1=0.01,", "drag_k1=0.02,")
    assert run(copy)[0]["computed"] == []

    # a comment or a docstring in a function the training stage uses: nothing (keys by meaning)
    edit(copy / "kmpc" / "knode.py", "    batch_size = M if config.full_batch else config.batch_size\n",
         "    batch_size = M if config.full_batch else config.batch_size  # edited\n")
    assert run(copy)[0]["computed"] == []

    # a statement in it: training and everything downstream, not the data or test set
    edit(copy / "kmpc" / "knode.py", "config.batch_size  # edited\n", "config.batch_size\n    batch_size = int(batch_size)\n")
    assert run(copy)[0]["computed"] == ["ensemble", "weights", "closed_loop"]

    # the simulation: every stage (the data feed training)
    edit(copy / "kmpc" / "simulation.py", "def reference_window(", "EDITED = True\n\n\ndef reference_window(")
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
    run(copy)
    stale = copy / "build" / "tiny" / "cache" / "pendulum_data.0000000000deadbeef00.pkl"
    stale.write_bytes(b"old")
    journal = stale.with_name("pendulum_closed_loop.0000000000deadbeef00.partial")  # an interrupted run's tasks
    journal.mkdir()
    (journal / "0_0_0123456789abcdef.pkl").write_bytes(b"old")
    lock = stale.with_suffix(".lock")  # the file its makers locked (kmpc.study.cluster.alone)
    lock.write_text("12345")
    from kmpc.study.cluster import alone
    held = stale.with_name("pendulum_test.0000000000deadbeef00.lock")  # a process of other code making it now
    with alone(held):
        r, _ = run(copy, CLEAN)
        assert held.name not in r["removed"] and held.exists(), "clean removed a lock a process holds"
    assert stale.name in r["removed"] and not stale.exists()
    assert journal.name in r["removed"] and not journal.exists()
    assert lock.name in r["removed"] and not lock.exists()
    current = lambda name: r["keys"].get(name.split(".")[0]) == name.split(".")[1]
    assert not any(map(current, r["removed"])), "an entry the current code points to was removed"
    assert all(current(n) for n in r["kept"] if n != held.name), "a stale entry was kept"
    assert {f"pendulum_{stage}" for stage in ALL} <= {n.split(".")[0] for n in r["kept"]}


# the prediction study computed and stored, served from the cache, and computed without it; every leaf of each
PREDICTION = PROFILE + """
import numpy as np
pendulum = make_system("pendulum")
first = stages.prediction_study(pendulum, prof, processes=1)
served = stages.prediction_study(pendulum, prof, processes=1)
fresh = stages.prediction_study(pendulum, prof, processes=1, cached=False)
def leaves(d, path=""):
    for k, v in d.items():
        yield from leaves(v, f"{path}/{k}") if isinstance(v, dict) else [(f"{path}/{k}", v)]
show = lambda d: {k: [type(v).__name__, np.asarray(v).dtype.str, list(np.shape(v)), np.asarray(v).tobytes().hex()]
                  for k, v in leaves(d)}
print(json.dumps(dict(computed=[s for _, s in stages.COMPUTED], first=show(first), served=show(served),
                      fresh=show(fresh), cached=sorted(p.name.split(".")[0] for p in prof.cache_dir.iterdir()))))
"""


def test_the_prediction_study_is_a_stage_served_bitwise_as_computed(copy):
    """Notebooks 02 and 05's prediction study is cached like the other stages: what the cache serves is bitwise, type
    by type, what the function computes without it, and a statement in the metrics it runs recomputes it alone."""
    r, _ = run(copy, PREDICTION)
    assert r["computed"].count("prediction") == 1, r["computed"]
    assert "pendulum_prediction" in r["cached"]
    assert r["served"] == r["first"] == r["fresh"]
    leaves = r["served"]
    assert {"/summary_one_step/median_equal", "/one_step/nominal", "/n_step/EnKNODE Different"} <= set(leaves)
    assert {kind for kind, *_ in leaves.values()} == {"ndarray", "float64"}, "numpy arrays and floats, as computed"
    assert all(shape == [1] for kind, _, shape, _ in leaves.values() if kind == "ndarray"), "one test trajectory"

    edit(copy / "kmpc" / "metrics.py", "    X, U = traj[\"x\"], traj[\"u\"]\n",
         "    X, U = traj[\"x\"], traj[\"u\"]\n    X = X + 0.0\n")
    again, _ = run(copy, PREDICTION)
    assert again["computed"] == ["prediction"] and again["served"] == r["served"]


def test_the_simulating_stages_follow_the_plants_code():
    """The true plant (kmpc/plant.py and its C kernel), the NMPC's C and their gcc build (kmpc/native/) are part of
    what data, test sets and closed loops run, each file digested once."""
    from kmpc.study.stages import PACKAGE, STAGES, _source_files

    native = {p.relative_to(PACKAGE).as_posix() for p in (PACKAGE / "native").iterdir() if p.suffix in (".py", ".c")}
    assert {"native/rk45.c", "native/mlp.c", "native/build.py"} <= native
    for stage in ("data", "test", "closed_loop"):
        files = [p.relative_to(PACKAGE).as_posix() for m in STAGES[stage].modules for p in _source_files(m)]
        assert len(files) == len(set(files)), stage
        assert {"plant.py", "simulation.py", "nmpc/codegen.py", "cpu.py"} | native <= set(files), stage
        assert not [f for f in files if f.endswith(".c") and not f.startswith("native/")], "every C file in native/"


LOADED = """
import json, pathlib
from kmpc.profiles import get_profile
from kmpc.study import stages
from kmpc.systems import make_system
prof, pen = get_profile("quick"), make_system("pendulum")
keys = lambda: {st: stages.stage_key(pen, st, prof) for st in stages.STAGES}
before, out = keys(), {}
def step(name, path, old, new):
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, 1))
    out[name] = dict(moved=[st for st, k in keys().items() if k != before[st]], changed=stages.code_changed())
src = pathlib.Path(stages.__file__)
step("lines above every function", src, "from __future__", "# a\\n# b\\n# c\\nfrom __future__")
step("rng", src, "def rng(profile, stage, *more):\\n", "def rng(profile, stage, *more):\\n    more = more + ()\\n")
step("plant", stages.PACKAGE / "plant.py", "\\nimport", "\\nEDITED = 1\\nimport")
out["keys"] = before
print(json.dumps(out))
"""


def test_a_running_process_keys_the_code_it_loaded_and_names_an_edit_since(tmp_path, copy_package):
    """A long command (a sensitivity study, a seed) keeps keying and recording the code it loaded while the files
    are edited, and ``code_changed`` names the stages whose code on disk is no longer that code: lines inserted
    above the stage functions move nothing (``inspect.getsource`` alone would read shifted lines)."""
    copy_package(tmp_path)
    r, _ = run(tmp_path, LOADED)
    assert r["lines above every function"] == dict(moved=[], changed=[])
    assert r["rng"] == dict(moved=[], changed=["data", "test"])
    assert r["plant"] == dict(moved=[], changed=["data", "test", "closed_loop"])
    # a new process keys the edited code: the stages that run the plant or rng, and those downstream of them
    fresh, _ = run(tmp_path, LOADED.split("before, out")[0] + "print(json.dumps(keys()))")
    assert sorted(fresh) == sorted(ALL + ["prediction"]) and all(fresh[st] != r["keys"][st] for st in fresh)


# what a command that names stages and records results loads: the keys and the versions, then the stages themselves
LIGHT = """
import json, sys
from kmpc.profiles import get_profile
from kmpc.results import versions
from kmpc.study.provenance import seed_provenance
prof = get_profile("paper")
named, recorded = seed_provenance(prof), versions()
loaded = sorted(m for m in ("torch", "casadi", "control", "matplotlib", "scipy") if m in sys.modules)
import casadi, control, numpy, scipy, torch, torchdiffeq
from kmpc.study import stages
from kmpc.systems import SYSTEMS, make_system
print(json.dumps(dict(loaded=loaded, same_keys=named == {s: stages.provenance(make_system(s), prof) for s in SYSTEMS},
                      same_versions=all(recorded[m.__name__] == m.__version__
                                        for m in (casadi, control, numpy, scipy, torch, torchdiffeq)))))
"""


def test_naming_the_stages_and_recording_load_no_numeric_library():
    """``reproduce`` decides which seeds this code made, and every notebook records its results, without loading
    torch, CasADi, python-control, matplotlib or scipy (seconds a process); the keys are those of the stages
    themselves, and the recorded versions those of the libraries the stages run."""
    r, _ = run(ROOT, LIGHT, fresh=True)  # what a new interpreter loads
    assert r == dict(loaded=[], same_keys=True, same_versions=True), r


# every stage's key for every system, and each digested file's path relative to the package
KEYS = """
import json
from kmpc.profiles import get_profile
from kmpc.study import stages
from kmpc.systems import SYSTEMS, make_system
prof = get_profile("paper")
files = sorted({p.relative_to(stages.PACKAGE).as_posix() for spec in stages.STAGES.values() for m in spec.modules
                for p in stages._source_files(m)})
print(json.dumps(dict(keys={f"{s}:{st}:{part}": stages.stage_key(make_system(s), st, prof, part) for s in SYSTEMS
                            for st in stages.STAGES for part in ("key", "setup", "code")}, files=files)))
"""


def _comment_and_docstring(text, suffix):
    """``text`` of a Python or C file with a comment added to each line that opens a block, and a docstring added
    to (or changed in) every function of a Python file."""
    if suffix in (".c", ".h"):
        return "/* a comment\n   over two lines */\n" + text.replace("{\n", "{ // a comment\n").replace(";\n", ";  \n")
    import ast
    tree = ast.parse(text)
    lines = text.splitlines(keepends=True)
    for node in sorted((n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))),
                       key=lambda n: -n.body[0].lineno):
        first = node.body[0]
        indent = " " * first.col_offset
        if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
            lines[first.lineno - 1:first.end_lineno] = [f'{indent}"""Another docstring."""\n']
        elif first.lineno > node.lineno:  # a body on lines of its own
            lines.insert(first.lineno - 1, f'{indent}"""A new docstring."""  # and a comment\n')
    return "# a comment at the top\n" + "".join(lines)


def test_comments_and_docstrings_move_no_key_a_constant_moves_exactly_its_readers(tmp_path, copy_package):
    """Keys by meaning: a comment and a docstring in every digested module (Python and C) move no stage key of any
    system; a changed constant of the NMPC moves exactly the stages that run the NMPC, and one of the weights'
    code exactly the weights stage and what reads it."""
    copy_package(tmp_path)
    before, _ = run(tmp_path, KEYS)
    edited = 0
    for rel in before["files"] + ["study/stages.py"]:
        path = tmp_path / "kmpc" / rel
        if path.suffix in (".py", ".c", ".h"):
            new = _comment_and_docstring(path.read_text(), path.suffix)
            assert new != path.read_text()
            path.write_text(new)
            edited += 1
    assert edited >= 15, before["files"]
    after, _ = run(tmp_path, KEYS)
    assert after["keys"] == before["keys"], [k for k in before["keys"] if after["keys"][k] != before["keys"][k]]
    # what a case holds (its variants, claims, notebooks) is not what its stages run: registering a variant moves no key
    edit(tmp_path / "kmpc" / "cases" / "quadrotor" / "__init__.py", 'variants=("', 'variants=("a-new-variant", "')
    registered, _ = run(tmp_path, KEYS)
    assert registered["keys"] == before["keys"]

    edit(tmp_path / "kmpc" / "nmpc" / "sqp.py", "\nimport", "\nA_NEW_CONSTANT = 2\nimport")
    nmpc, _ = run(tmp_path, KEYS)
    moved = lambda keys: {k.split(":")[1] for k in before["keys"] if keys[k] != before["keys"][k]}
    # the data run the NMPC: every stage
    assert moved(nmpc["keys"]) == {"data", "ensemble", "weights", "test", "closed_loop", "prediction"}

    shutil.rmtree(tmp_path / "kmpc")
    copy_package(tmp_path)
    edit(tmp_path / "kmpc" / "ensemble.py", "\nimport", "\nA_NEW_CONSTANT = 2\nimport")
    weights, _ = run(tmp_path, KEYS)
    assert moved(weights["keys"]) == {"weights", "closed_loop", "prediction"}
