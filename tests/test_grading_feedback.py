"""Feedback that teaches: each mistake of the grading review gets its own message and scores
nothing, no message prints solution code, an upstream error says "fix it first" once, an answer
that reaches the package's implementation of the step being taught (by any route: the graded
kernel's copy of the package has it withheld) earns nothing for it and says why, an answer whose own
helpers share a name with the package's keeps its marks, and the grade is computed on the grader's
inputs and data."""
import ast
import difflib
import pathlib

import nbformat
import pytest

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


def test_e1_a_correct_residual_scores_whatever_the_notebooks_equilibrium():
    """lyapunov_residual is graded on the grader's A, B, K, P: a wrong equilibrium upstream costs the
    equilibrium's test only."""
    from test_exercises import e1_namespace
    ns = e1_namespace(("np.array([-m * l * g * np.sin(theta_eq) / 2])", "np.array([-m * l * g * np.sin(0.3) / 2])"))
    assert outcome("E1", ns, "test_6_lyapunov_residual")["message"] == ""
    assert outcome("E1", ns, "test_1_equilibrium")["points"] == 0


def test_e2_a_wrong_loss_says_fix_it_first_instead_of_cascading():
    ns = solution_functions("E2", [("((pred - target) ** 2).sum(-1).mean(-1)", "((pred - target) ** 2).sum(-1).sum(-1)")])
    for test in ("test_4_gradients", "test_5_adam_step"):  # adam_step uses the summed loss of one_step_loss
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
                           "def lqr_gain(A, B):\n    return terminal_ingredients(A, B, Q, R, rho).K\n"
                           "def terminal_cost(A, B, K):\n    return terminal_ingredients(A, B, Q, R, rho).P"),
    # the routes a text search missed: getattr by pieces, functools.partial, exec of the package's source
    "E1_evades": ("E1", "import functools, inspect, textwrap\nimport kmpc.stability as st\nfrom kmpc.nmpc import PredictionModel\n"
                        "lin = getattr(st, 'linea' + 'rise')\n"
                        "def discrete_jacobians(theta_eq, u_eq):\n"
                        "    return lin(pendulum, PredictionModel('nominal', 'nominal'), np.array([theta_eq, 0.0]), u_eq)\n"
                        "ingredients = functools.partial(st.terminal_ingredients, Q=Q, R=R, rho=rho)\n"
                        "def lqr_gain(A, B):\n    return ingredients(A, B).K\n"
                        "copy = {}\nexec(textwrap.dedent(inspect.getsource(st.TerminalIngredients.residual)).replace('self', 'ing'), "
                        "vars(st), copy)\n"
                        "def lyapunov_residual(A, B, K, P):\n"
                        "    from types import SimpleNamespace as N\n"
                        "    A_cl = A + B @ K\n"
                        "    return copy['residual'](N(Q=Q, R=R, T=np.eye(2), A_cl_c=A_cl, P_c=P, rho=rho, K_c=K))"),
    # a correct E1 whose own helper is called linearise and whose variable is called gram
    "E1_own_names": ("E1", "def linearise(theta_eq, u_eq):\n    gram = ca.Function('AB', [x_sym, u_sym], "
                           "[ca.jacobian(x_next, x_sym), ca.jacobian(x_next, u_sym)])\n"
                           "    return tuple(np.array(M) for M in gram(np.array([theta_eq, 0.0]), u_eq))\n"
                           "def discrete_jacobians(theta_eq, u_eq):\n    return linearise(theta_eq, u_eq)"),
    "E3_delegates": ("E3", "from kmpc.ensemble import adam_weights, exact_weights\n"
                           "def kkt_weights(G):\n    return exact_weights(G, simplex=False)\n"
                           "def simplex_weights(G):  # G = C C' is the Gram matrix of the errors sqrt(L) C\n"
                           "    C = np.linalg.cholesky(G)\n"
                           "    pred = np.sqrt(len(G)) * C[:, :, None]\n"
                           "    return adam_weights(pred, np.zeros((len(G), 1)), pendulum.config.weights)[0]"),
    "E3_training_G": ("E3", "x_t, u_t, target = small['train']\nwith torch.no_grad():\n"
                            "    pred = one_step(pendulum, ens, torch.as_tensor(x_t), torch.as_tensor(u_t), pendulum.dt).numpy()\n"
                            "G = gram_matrix(pred, target)\nalpha_affine, alpha_simplex = kkt_weights(G), simplex_weights(G)"),
    "E5_delegates": ("E5", "from kmpc.nmpc import ReferenceNmpc\n"
                           "def build_nmpc(F, config, u_min, u_max):\n    nmpc = ReferenceNmpc(pendulum, model, config)\n"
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
    # a check cell to which the student added the lines that define `lyapunov_residual`
    nb = nbformat.read(next(SOURCE.glob("E1_*.ipynb")), as_version=4)
    cell = next(c for c in nb.cells if c.cell_type == "code" and "def lyapunov_residual" in c.source)
    check = next(c for c in nb.cells if c.cell_type == "code" and c.source.startswith("check("))
    check.source, cell.source = cell.source + "\n" + check.source, ""
    nbformat.write(nb, folder / "E1_check_cell_with_a_line.ipynb")
    rows = grade(folder, timeout=240, jobs=2)
    return {pathlib.Path(r["file"]).stem: {t["name"]: t for t in r["tests"]} for r in rows}


@pytest.mark.parametrize("name, test, called", [
    ("E1_delegates", "test_4_lqr_gain", "kmpc.stability.terminal_ingredients"),
    ("E1_delegates", "test_5_terminal_cost", "kmpc.stability.terminal_ingredients"),
    ("E1_evades", "test_3_discrete_jacobians", "kmpc.stability.linearise"),
    ("E1_evades", "test_4_lqr_gain", "kmpc.stability.terminal_ingredients"),
    ("E1_evades", "test_6_lyapunov_residual", "kmpc.stability.TerminalIngredients.residual"),
    ("E3_delegates", "test_2_kkt", "kmpc.ensemble.exact_weights"),
    ("E3_delegates", "test_3_simplex", "kmpc.ensemble.adam_weights"),
    ("E5_delegates", "test_1_first_input", "kmpc.nmpc.reference.ReferenceNmpc"),
])
def test_reaching_the_package_by_any_route_earns_nothing_and_says_why(graded, name, test, called):
    t = graded[name][test]
    assert t["points"] == 0 and f"`{called}`" in t["message"] and "earns nothing" in t["message"], t


def test_own_names_like_the_packages_keep_full_marks(graded):
    tests = graded["E1_own_names"]
    assert all(t["points"] == t["max_points"] for t in tests.values()), tests


def test_g_from_training_errors_is_named(graded):
    t = graded["E3_training_G"]["test_4_notebook"]
    assert t["points"] == 0 and "training errors" in t["message"], t


def test_lines_added_to_the_check_cell_still_run(graded):
    tests = graded["E1_check_cell_with_a_line"]
    assert all(t["points"] == t["max_points"] for t in tests.values()), tests
