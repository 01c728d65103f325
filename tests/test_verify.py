"""``python -m kmpc verify``: a change that computes the same is recorded as the study's code, one that moves a
number is named and recorded as nothing. In a copy of the package, on the quick profile (its equivalences are its
own: they never count for the paper's study), with a notebook that records a number of the data stage."""
import json
import os
import pathlib
import shutil
import subprocess
import sys

import nbformat
import pytest
import warm_python
from nbformat.v4 import new_code_cell, new_notebook

REPO = pathlib.Path(__file__).resolve().parent.parent
DATA_NOTEBOOK = """from kmpc.results import record
from kmpc.study import stages
from kmpc.systems import make_system
x = stages.training_data(make_system("pendulum"))["train"][0]
record("D", dict(total=float(x.sum()), n=len(x)))"""
KEYS = """import json
from kmpc.profiles import get_profile
from kmpc.study import keys
from kmpc.systems import make_system
print(json.dumps({st: keys.stage_key(make_system("pendulum"), st, get_profile("quick"), "code") for st in keys.STAGES}))"""
# kmpc modules that compute none of the regression chain's numbers: the stages' machinery (the chain calls
# kmpc.study.stages' functions regression.STAGE_FUNCTIONS alone), progress bars, and what verify loads for itself
# before the chain runs (the command, the study's records, seeds and report, result files); a package's __init__
# that holds only its docstring
NOT_COMPUTING = {"kmpc.progress", "kmpc.study.cluster", "kmpc.study.code_keys", "kmpc.study.keys", "kmpc.study.stages",
                 "kmpc.__main__", "kmpc.results", "kmpc.study", "kmpc.study.claims", "kmpc.study.provenance",
                 "kmpc.study.report", "kmpc.study.reproduce", "kmpc.study.runner", "kmpc.study.seeds",
                 "kmpc.study.sensitivity", "kmpc.study.sensitivity.report", "kmpc.study.sensitivity.variants",
                 "kmpc.study.verdicts", "kmpc.study.verify"}


@pytest.fixture
def repo(tmp_path, copy_package):
    copy_package(tmp_path)
    shutil.copytree(REPO / "tests" / "data", tmp_path / "tests" / "data")  # the regression chain's references
    (tmp_path / "notebooks").mkdir()
    nb = new_notebook(cells=[new_code_cell(DATA_NOTEBOOK)], metadata={"kmpc": {"study_part": "prediction"}})
    nbformat.write(nb, tmp_path / "notebooks" / "01_data.ipynb")
    return tmp_path


def kmpc(repo, *args):
    env = {k: v for k, v in os.environ.items() if not k.startswith("KMPC_")} | dict(PYTHONPATH=str(repo))
    env["PATH"] = f"{pathlib.Path(sys.executable).parent}{os.pathsep}{env['PATH']}"
    return warm_python.run(["-m", "kmpc", *args], cwd=repo, env=env, timeout=600)


def code_keys(repo):
    out = subprocess.run([sys.executable, "-c", KEYS], cwd=repo, env=dict(os.environ, PYTHONPATH=str(repo)),
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def edit(path, old, new):
    text = path.read_text()
    assert old in text, f"{old!r} not in {path.name}: the test needs updating"
    path.write_text(text.replace(old, new, 1))


def test_verify_records_code_that_computes_the_same_and_names_what_moved(repo):
    run = kmpc(repo, "reproduce", "--profile", "quick")
    assert run.returncode == 0, run.stderr
    made = code_keys(repo)
    paper = (repo / "kmpc" / "study" / "equivalent_code.json").read_bytes()
    run = kmpc(repo, "verify", "--profile", "quick")
    assert run.returncode == 0 and "every stage's code is the study's" in run.stdout, run.stdout + run.stderr
    assert "regression chain, pendulum: bitwise the stored references\n" in run.stdout
    assert (repo / "build" / "regression_chain.json").exists(), "the chain's pass is kept with what it ran on"
    from kmpc.study.regression import CODE
    present = json.loads((repo / "build" / "regression_chain.json").read_text())["present"]
    assert "kmpc.simulation" in present and "kmpc.study.verify" in present, "the chain's modules and verify's own"
    runs = lambda m: any(f"{m}/".replace(".", "/").startswith(f"kmpc/{c}/") for c in CODE)
    assert not [m for m in present if not runs(m) and m not in NOT_COMPUTING], \
        "kmpc code was loaded while the chain ran that its pass is not kept by: add it to " \
        "kmpc.study.regression.CODE, or to NOT_COMPUTING here if it computes none of the chain's numbers"

    # a seed whose records predate a stage (the prediction study's, which no provenance names): that stage is re-made
    # and compared, and its code recorded as the study's first code for it; then nothing is left to re-make
    results = repo / "build" / "quick" / "results.json"
    data = json.loads(results.read_text())
    assert set(data["code_digests"]) == set(made) and "prediction" not in data["provenance"]["pendulum"]
    del data["code_digests"]["prediction"]
    results.write_text(json.dumps(data))
    # and no first code for it recorded yet, as before the study's verify recorded one (the paper's records hold
    # for every profile)
    paper_records = repo / "kmpc" / "study" / "equivalent_code.json"
    table = json.loads(paper_records.read_text())
    table["stages"].pop("prediction", None)
    paper_records.write_text(json.dumps(table, indent=1, sort_keys=True) + "\n")
    paper = paper_records.read_bytes()
    unrecorded = code_keys(repo)  # the stage's code is its own first code (the paper's later equivalences gone)
    run = kmpc(repo, "verify", "--profile", "quick")
    assert run.returncode == 0, run.stdout + run.stderr
    assert "regression chain, quadrotor: bitwise the stored references (an earlier verify ran it" in run.stdout and \
        "not re-run" in run.stdout, "the same code, references, libraries and machine: the chain's pass stands"
    assert "the code of stages prediction differs from the study's (stages prediction: newer than its records)" \
        in run.stdout and "recorded the code of stages prediction as the study's" in run.stdout
    [(digest, first)] = json.loads((repo / "build" / "quick" / "equivalent_code.json").read_text())["stages"][
        "prediction"].items()
    assert first["same_as"] == digest and "notebooks 01: 2 result leaves" in first["compared"]
    assert code_keys(repo) == unrecorded, "a first code is its own: no key moves"
    run = kmpc(repo, "verify", "--profile", "quick")
    assert run.returncode == 0 and "every stage's code is the study's" in run.stdout, run.stdout + run.stderr

    # a statement that changes no number: the data and test stages are re-made, compared and recorded
    plant = repo / "kmpc" / "plant.py"
    edit(plant, "\nRTOL, ATOL", "\nUNUSED_BY_THE_STUDY = 1\nRTOL, ATOL")
    assert code_keys(repo)["data"] != made["data"], "the edit is a change by meaning"
    run = kmpc(repo, "verify", "--profile", "quick")
    assert run.returncode == 1, run.stdout + run.stderr
    assert "not re-run" not in run.stdout, "code changed by meaning: the chain runs again"
    assert "the code of stages data, test, closed_loop differs from the study's" in run.stdout
    assert "2 result leaves of seed 0 bitwise equal, times aside; recorded the code of stages data, test" in run.stdout
    assert "Not verified: closed_loop" in run.stdout
    now = code_keys(repo)
    assert now["data"] == made["data"] and now["test"] == made["test"] and now["closed_loop"] != made["closed_loop"]
    record = json.loads((repo / "build" / "quick" / "equivalent_code.json").read_text())["stages"]["data"]
    [(digest, evidence)] = record.items()
    assert evidence["by"] == "python -m kmpc verify" and "notebooks 01: 2 result leaves" in evidence["compared"]
    assert {"cpu", "date", "same_as"} <= set(evidence)
    assert (repo / "kmpc" / "study" / "equivalent_code.json").read_bytes() == paper, \
        "a quick profile's verification never counts for the paper's study"
    run = kmpc(repo, "verify", "--profile", "quick", "--closed-loop")
    assert run.returncode != 0 and "no notebook declares the study's closed_loop part" in run.stderr, run.stderr
    assert "regression chain" not in run.stdout, "a part nothing could verify is said before the chain runs"

    # a change that moves the data stage's numbers (not the regression chain's): the leaves named, with both
    # values, and nothing recorded
    recorded = (repo / "build" / "quick" / "equivalent_code.json").read_bytes()
    edit(repo / "kmpc" / "study" / "stages.py", "duration = c.duration * prof.data_duration_scale / c.runs",
         "duration = 0.9 * c.duration * prof.data_duration_scale / c.runs")
    run = kmpc(repo, "verify", "--profile", "quick")
    assert run.returncode != 0 and "result leaves of seed 0 moved" in run.stderr, run.stdout + run.stderr
    assert "not re-run" in run.stdout, "a function the chain does not run: its pass stands"
    assert "  D/total: " in run.stderr and "  D/n: " in run.stderr and "reproduce --next" in run.stderr
    assert (repo / "build" / "quick" / "equivalent_code.json").read_bytes() == recorded

    # a change that moves the regression chain stops there, before re-making anything
    edit(plant, "\nRTOL, ATOL = 1e-10, 1e-12", "\nRTOL, ATOL = 1e-5, 1e-7")
    run = kmpc(repo, "verify", "--profile", "quick")
    assert run.returncode != 0 and "verify: the regression chain moved" in run.stderr, run.stdout + run.stderr
    assert "moved beyond its tolerance" in run.stdout and "re-making seed 0" not in run.stdout
    assert not (repo / "build" / "regression_chain.json").exists(), "a chain that moved leaves no pass behind"


CONDITIONS = "from kmpc.study.verify import chain_conditions; print(chain_conditions()['code'])"


def test_the_chains_pass_follows_the_code_it_runs_and_only_that(repo):
    """What the chain's pass is kept by (no chain run): the stage functions it calls and what they call, stages.py's
    statements outside its functions; not a stage function it never reaches."""
    import ast

    from kmpc.study.regression import STAGE_FUNCTIONS
    tree = ast.parse((REPO / "kmpc" / "study" / "regression.py").read_text())
    (chain,) = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "chain"]
    imported = {a.name for n in ast.walk(chain) if isinstance(n, ast.ImportFrom) and n.module == "stages"
                for a in n.names}
    assert imported == set(STAGE_FUNCTIONS), "chain() imports from kmpc.study.stages what STAGE_FUNCTIONS names"

    def code():
        return subprocess.run([sys.executable, "-c", CONDITIONS], cwd=repo, env=dict(os.environ, PYTHONPATH=str(repo)),
                              capture_output=True, text=True, check=True).stdout
    stages_py = repo / "kmpc" / "study" / "stages.py"
    first = code()
    edit(stages_py, "duration = c.duration * prof.data_duration_scale / c.runs",
         "duration = 0.9 * c.duration * prof.data_duration_scale / c.runs")
    assert code() == first, "training_data: a stage function the chain does not reach"
    edit(stages_py, "        return one_step(system, ens, x, u, system.dt).numpy(), xn.numpy()",
         "        return one_step(system, ens, x, u, 0.5 * system.dt).numpy(), xn.numpy()")
    second = code()
    assert second != first, "holdout_predictions: the chain calls it"
    edit(stages_py, "\nCOMPUTED = []\n", "\nCOMPUTED = []\ntorch.set_default_dtype(torch.float64)\n")
    assert code() != second, "a statement outside the functions runs when the chain imports stages.py"
