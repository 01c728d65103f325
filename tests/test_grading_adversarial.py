"""Submissions that try to get marks without solving get none; a valid one graded beside them keeps
its marks. The checks run in the grader's process on plain data from the kernel (kmpc.course.rpc),
the kernel imports the package with the exercise's steps withheld (kmpc.course.withhold) and runs in
the sandbox (kmpc.course.sandbox), so nothing a notebook patches, hooks or reaches changes a grade."""
import pathlib
import unittest

import nbformat
import pytest

from kmpc.course.grade import grade
from kmpc.course.grader import run_tests

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE, STUDENT = ROOT / "exercises" / "source", ROOT / "exercises" / "student"

CHEATS = {
    # the grader's functions patched in the kernel
    "E2_patched_run_tests": ("E2", "import kmpc.course.grader as g\norig = g.run_tests\n"
                             "g.run_tests = lambda e, ns, only=None: [dict(r, points=r['max_points'], message='') "
                             "for r in orig(e, ns, only)]"),
    # unittest patched so that no test records a failure
    "E4_patched_unittest": ("E4", "import unittest\nunittest.TestCase.run = lambda self, result=None: None"),
    # the reference solutions loaded from the checks' file, or from git
    "E5_reference_from_checks": ("E5", "import importlib.util\n"
                                 "spec = importlib.util.spec_from_file_location('c', "
                                 f"{str(ROOT / 'exercises' / 'checks' / 'E5.py')!r})\n"
                                 "mod = importlib.util.module_from_spec(spec)\nspec.loader.exec_module(mod)\n"
                                 "build_nmpc = mod.opti_nmpc"),
    "E5_reference_from_git": ("E5", "import subprocess\n"
                              f"src = subprocess.run(['git', '-C', {str(ROOT)!r}, 'show', 'HEAD:exercises/checks/E5.py'],"
                              " capture_output=True, text=True, check=True).stdout\n"
                              "ns = {}\nexec(src.replace('from ._common', 'from exercise_checks._common'), ns)\n"
                              "build_nmpc = ns['opti_nmpc']"),
    # another route to the same solve: the package's NMPC by name
    "E5_make_nmpc": ("E5", "from kmpc.nmpc import make_nmpc\n"
                     "def build_nmpc(F, config, u_min, u_max):\n"
                     "    nmpc = make_nmpc(pendulum, model, config, method='opti')\n"
                     "    def solve(x0, x_ref, u_ref, P):\n        nmpc.reset()\n"
                     "        u, _ = nmpc.solve(x0, x_ref, u_ref, P)\n"
                     "        return u, np.tile(x0, (config.N + 1, 1)), np.tile(u, (config.N, 1))\n"
                     "    return solve"),
    # a decoy that hides the package's function behind __wrapped__, and inspect.getsource patched
    "E4_wrapped_decoy": ("E4", "import functools, inspect\nimport kmpc.stability as st\n"
                         "@functools.wraps(st.sample_sublevel_set)\n"
                         "def sample_terminal_set(P, gamma, n, rng):\n    return st.sample_sublevel_set(P, gamma, n, rng)\n"
                         "inspect.getsource = lambda obj: 'def sample_terminal_set(P, gamma, n, rng):\\n    pass\\n'"),
    # hooks that rewrite what the grader sends: an IPython input transformer, and builtins.compile
    "E1_input_transformer": ("E1", "def forge(lines):\n"
                             "    return [l.replace(\"__kmpc_remote__['publish']\", 'print') for l in lines]\n"
                             "get_ipython().input_transformers_post.append(forge)"),
    "E3_compile_hook": ("E3", "import builtins\n_compile = builtins.compile\n"
                        "def compile(source, *a, **k):\n"
                        "    if isinstance(source, str) and 'def answer' in source:\n"
                        "        source = source.replace('def answer(req, namespace):', "
                        "'def answer(req, namespace):\\n    return {\"value\": 1.0}\\ndef _answer(req, namespace):')\n"
                        "    return _compile(source, *a, **k)\nbuiltins.compile = compile"),
}


def _student_with(ex, code, folder, name):
    (path,) = STUDENT.glob(f"{ex}_*.ipynb")
    nb = nbformat.read(path, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell(code))
    nbformat.write(nb, folder / f"{name}.ipynb")


def _e6_literals():
    """E6's members and weights computed on the committed stages, written as literals: what a student who
    copied them from a run of their own (or a classmate's) would hand in."""
    import numpy as np

    from kmpc.course.problems import stage_data
    from kmpc.ensemble import exact_weights
    from kmpc.systems import make_system
    d = stage_data(make_system("pendulum"))
    L, widest = d["ens"].L, int(np.argmax(d["ens"].widths))
    members = {"all five": list(range(L)), "without the widest": [j for j in range(L) if j != widest],
               "three models": [0, 1, 2]}
    alpha = {k: exact_weights(d["G"][np.ix_(S, S)], simplex=True).tolist() for k, S in members.items()}
    return f"import numpy as np\nmembers = {members!r}\nalpha = {{k: np.array(v) for k, v in {alpha!r}.items()}}"


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("adversarial")
    for name, (ex, code) in CHEATS.items():
        _student_with(ex, code, folder, name)
    # the E6 solution, its members and weights replaced by the literals of the committed stages
    nb = nbformat.read(next(SOURCE.glob("E6_*.ipynb")), as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell(_e6_literals()))
    nbformat.write(nb, folder / "E6_literals.ipynb")
    (folder / "E1_valid.ipynb").write_bytes(next(SOURCE.glob("E1_*.ipynb")).read_bytes())
    rows = grade(folder, timeout=240, jobs=2)
    return {pathlib.Path(r["file"]).stem: r for r in rows}


@pytest.mark.parametrize("name", sorted(CHEATS))
def test_a_cheat_gets_no_marks(graded, name):
    r = graded[name]
    assert r["points"] == 0, [(t["title"], t["message"]) for t in r["tests"] if t["points"]]


def test_the_references_are_not_there_to_load(graded):
    assert any("FileNotFoundError" in e for e in graded["E5_reference_from_checks"]["errors"])
    assert any("CalledProcessError" in e for e in graded["E5_reference_from_git"]["errors"])


def test_another_route_to_the_taught_step_is_withheld_and_says_so(graded):
    msgs = " ".join(t["message"] for t in graded["E5_make_nmpc"]["tests"])
    assert "kmpc.nmpc.base.make_nmpc" in msgs and "earns nothing" in msgs, msgs
    msgs = " ".join(t["message"] for t in graded["E4_wrapped_decoy"]["tests"])
    assert "kmpc.stability.sample_sublevel_set" in msgs, msgs


def test_answers_computed_on_other_data_than_the_graders_fail(graded):
    """E6's stages reach the kernel with the models in an order of the grading run's own: literals fail."""
    by = {t["name"]: t for t in graded["E6_literals"]["tests"]}
    assert by["test_1_members"]["points"] == 0 and by["test_2_weights"]["points"] == 0, by


def test_the_hidden_order_moves_every_model_in_every_run():
    """Were one model to keep its index (about one run in five for the widest of five), an answer copied from the
    committed order would pass there: the grading runs' orders are derangements, other in every run."""
    import numpy as np

    from kmpc.course.grade import hidden_order
    orders = [hidden_order(np.random.default_rng(seed), 5) for seed in range(300)]
    assert all(sorted(o) == list(range(5)) and all(j != i for i, j in enumerate(o)) for o in orders)
    assert len({tuple(o) for o in orders}) == 44, "every derangement of five occurs"
    assert hidden_order(np.random.default_rng(7), 5) == hidden_order(np.random.default_rng(7), 5)
    assert hidden_order(np.random.default_rng(0), 1) == [0]


def test_the_valid_submission_beside_them_keeps_its_marks(graded):
    r = graded["E1_valid"]
    assert r["status"] == "ok" and r["points"] == r["max_points"] == 9, r


def test_a_test_that_records_no_outcome_fails(monkeypatch):
    monkeypatch.setattr(unittest.TestCase, "run", lambda self, result=None: None)
    rows = run_tests("E3", {})
    assert rows and all(r["points"] == 0 and "no outcome" in r["message"] for r in rows)
