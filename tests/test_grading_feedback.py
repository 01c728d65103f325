"""Feedback that teaches: each mistake of the grading review gets its own message and scores
nothing, no message prints solution code, an upstream error says "fix it first" once, an answer
that delegates to the package's implementation of the step being taught earns nothing for it, and
the grade is computed on the grader's inputs and data."""
import ast
import difflib
import pathlib

import nbformat
import numpy as np
import pytest
import torch

from kmpc.course.assign import solution_split
from kmpc.course.grade import grade
from kmpc.course.grader import load_checks, run_tests

from test_exercises import message, outcome, solution_functions  # the solutions' functions, edited into mistakes

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE = ROOT / "exercises" / "source"
common, e2_checks = load_checks("_common"), load_checks("E2")


def _solution_code():
    return {s for s in solution_split()[0] if s and not s.startswith("#")}


def _messages_of(tree):
    """The string constants of a check file that are not docstrings (its messages among them)."""
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef)) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    return [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
            and id(n) not in docs and len(n.value) > 20]


def test_no_message_prints_a_line_of_solution_code():
    code = _solution_code()
    for path in sorted((ROOT / "exercises" / "checks").glob("*.py")):
        for text in _messages_of(ast.parse(path.read_text())):
            for line in code:
                m = difflib.SequenceMatcher(None, text, line, autojunk=False).find_longest_match(0, len(text), 0, len(line))
                fragment = text[m.a:m.a + m.size]
                assert not (m.size >= 18 and "(" in fragment), f"{path.name} prints solution code: {fragment!r}"


@pytest.fixture(scope="module")
def e1_ok():
    r = common.nominal_reference()
    ing = r["ing"]
    A_cl = r["A"] + r["B"] @ ing.K
    res = A_cl.T @ ing.P @ A_cl + r["rho"] * (r["Q"] + ing.K.T @ r["R"] @ ing.K) - ing.P
    return dict(u_eq=r["u_eq"], Ac=r["Ac"], Bc=r["Bc"], A=r["A"], B=r["B"], K=ing.K, P=ing.P, residual=res)


def test_e1_a_correct_residual_of_a_wrong_equilibrium_scores(e1_ok):
    r = common.nominal_reference(0.3)  # every upstream result for the wrong equilibrium
    ing = r["ing"]
    A_cl = r["A"] + r["B"] @ ing.K
    res = A_cl.T @ ing.P @ A_cl + r["rho"] * (r["Q"] + ing.K.T @ r["R"] @ ing.K) - ing.P
    ns = dict(e1_ok, u_eq=r["u_eq"], A=r["A"], B=r["B"], K=ing.K, P=ing.P, residual=res)
    assert outcome("E1", ns, "test_6_lyapunov_residual")["message"] == ""
    assert outcome("E1", ns, "test_1_equilibrium")["points"] == 0


def test_e2_a_wrong_loss_says_fix_it_first_instead_of_cascading():
    ns = solution_functions("E2", [("((pred - target) ** 2).sum(-1).mean(-1)", "((pred - target) ** 2).sum(-1).sum(-1)")])
    ref = e2_checks.e2_reference()
    ns["grads"] = {n: 64 * g for n, g in ref["grads"].items()}  # what the summed loss gives
    from kmpc.knode import one_step
    ens, cfg = e2_checks.e2_fresh_ensemble(), common.pendulum().config.training
    X, U, Y = (torch.as_tensor(a) for a in e2_checks.e2_problem())
    opt = torch.optim.Adam(ens.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ((one_step(common.pendulum(), ens, X, U, common.pendulum().dt) - Y) ** 2).sum(-1).sum(-1).sum().backward()
    opt.step()  # one step on the wrong loss
    ns["ens"] = ens
    for test in ("test_4_gradients", "test_5_adam_step"):
        msg = message("E2", ns, test)
        assert "one_step_loss (test 3)" in msg and "fix it first" in msg, msg


def test_e4_radius_drawn_as_u():
    ns = solution_functions("E4", [("rng.uniform(size=(n, 1)) ** (1 / nx)", "rng.uniform(size=(n, 1))")])
    assert "drawn as U" in message("E4", ns, "test_1_sampler")


def test_e5_reversed_terminal_inequality():
    ns = solution_functions("E5", [("pN <= config.gamma + s", "pN >= config.gamma + s")])
    assert "points the wrong way" in message("E5", ns, "test_1_first_input")


def test_e6_a_repeated_model_is_not_three_models():
    ns = dict(members={"all five": [0, 1, 2, 3, 4], "without the widest": [0, 1, 2, 3], "three models": [4, 3, 4, 2]})
    assert "three different" in message("E6", ns, "test_1_members")


def test_e6_a_written_answer_awaits_review():
    words = " ".join(["word"] * 45)
    (row,) = run_tests("E6", dict(answer=words), only=["test_5_answer"])
    assert row["points"] == 0 and row["review"] == words and "awaiting review" in row["message"]


SUBMISSIONS = {
    "E1_delegates": ("E1", "from kmpc.stability import terminal_ingredients\n"
                           "K, P = (lambda i: (i.K, i.P))(terminal_ingredients(A, B, Q, R, rho))"),
    "E3_delegates": ("E3", "from kmpc.ensemble import exact_weights\n"
                           "def kkt_weights(G):\n    return exact_weights(G, simplex=False)"),
    "E3_training_G": ("E3", "x_t, u_t, target = small['train']\nwith torch.no_grad():\n"
                            "    pred = one_step(pendulum, ens, torch.as_tensor(x_t), torch.as_tensor(u_t), pendulum.dt).numpy()\n"
                            "G = gram_matrix(pred, target)\nalpha_affine, alpha_simplex = kkt_weights(G), simplex_weights(G)"),
    "E5_delegates": ("E5", "def build_nmpc(F, config, u_min, u_max):\n    nmpc = ReferenceNmpc(pendulum, model, config)\n"
                           "    def solve(x0, x_ref, u_ref, P):\n        nmpc.reset()\n"
                           "        u, _ = nmpc.solve(x0, x_ref, u_ref, P)\n"
                           "        return u, np.tile(x0, (config.N + 1, 1)), np.tile(u, (config.N, 1))\n    return solve"),
}


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("feedback")
    for name, (ex, code) in SUBMISSIONS.items():
        nb = nbformat.read(next(SOURCE.glob(f"{ex}_*.ipynb")), as_version=4)
        nb.cells.insert(len(nb.cells) - 1, nbformat.v4.new_code_cell(code))
        nbformat.write(nb, folder / f"{name}.ipynb")
    # a check cell to which the student added the line that defines `residual`
    nb = nbformat.read(next(SOURCE.glob("E1_*.ipynb")), as_version=4)
    cell = next(c for c in nb.cells if c.cell_type == "code" and "residual = A_cl.T" in c.source)
    line = next(s for s in cell.source.splitlines() if s.startswith("residual = "))
    cell.source = cell.source.replace(line, "")
    check = next(c for c in nb.cells if c.cell_type == "code" and c.source.startswith("check("))
    check.source = line + "\n" + check.source
    nbformat.write(nb, folder / "E1_check_cell_with_a_line.ipynb")
    rows = grade(folder, timeout=240, jobs=2)
    return {pathlib.Path(r["file"]).stem: {t["name"]: t for t in r["tests"]} for r in rows}


@pytest.mark.parametrize("name, test, called", [
    ("E1_delegates", "test_4_lqr_gain", "terminal_ingredients"),
    ("E1_delegates", "test_5_terminal_cost", "terminal_ingredients"),
    ("E3_delegates", "test_2_kkt", "exact_weights"),
    ("E5_delegates", "test_1_first_input", "ReferenceNmpc"),
])
def test_delegating_to_the_package_earns_nothing_and_says_why(graded, name, test, called):
    t = graded[name][test]
    assert t["points"] == 0 and f"`{called}`" in t["message"] and "earns nothing" in t["message"], t


def test_g_from_training_errors_is_named(graded):
    t = graded["E3_training_G"]["test_4_notebook"]
    assert t["points"] == 0 and "training errors" in t["message"], t


def test_a_line_added_to_the_check_cell_still_runs(graded):
    tests = graded["E1_check_cell_with_a_line"]
    assert all(t["points"] == t["max_points"] for t in tests.values()), tests
