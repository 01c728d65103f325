"""The course's exercises (exercises/): solutions score full marks, student copies run and score zero,
every typical mistake gets its own message, and the committed student copies are what `assign` writes.

The student copies are not collected by nbval (they live outside notebooks/), so they are executed
here through kmpc.course.grade, two notebooks side by side. The checks are exercises/checks/E<k>.py.
"""
import ast
import itertools
import linecache
import pathlib
import textwrap

import casadi as ca
import nbformat
import numpy as np
import pytest
import torch

from kmpc.course.assign import BEGIN, DEFAULT, END, assign, strip_solutions
from kmpc.course.checks import exercises
from kmpc.course.grade import grade
from kmpc.course.grader import exercise_tests, format_table, load_checks, run_tests
from kmpc.course.public_check import form_tests

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE, STUDENT = ROOT / "exercises" / "source", ROOT / "exercises" / "student"
EXERCISES = exercises()  # discovered from exercises/checks/E*.py
common, e2_checks = load_checks("_common"), load_checks("E2")  # the checks' references


def source_path(ex):
    (path,) = SOURCE.glob(f"{ex}_*.ipynb")
    return path


def _edited(code, edits, what):
    for old, new in edits:
        assert old in code, f"edit target not in {what}: {old!r}"
        code = code.replace(old, new)
    return code


def _compile(code, filename):
    """``code`` compiled under ``filename``, its text kept in ``linecache`` (as IPython keeps a cell's),
    so that ``inspect.getsource`` reads the functions it defines."""
    linecache.cache[filename] = (len(code), None, code.splitlines(keepends=True), filename)
    return compile(code, filename, "exec")


def solution_functions(ex, edits=()):
    """The functions the solution of ``ex`` defines (its ``def`` cells), after the text ``edits``
    ``(old, new)`` that turn the solution into a typical mistake."""
    nb = nbformat.read(source_path(ex), as_version=4)
    code = "\n\n".join(c.source for c in nb.cells if c.cell_type == "code" and not c.source.startswith("%"))
    code = _edited(code, edits, f"the solution of {ex}")
    tree = ast.parse(code)
    keep = {n for n in tree.body if isinstance(n, ast.FunctionDef)}  # the definitions only
    code = "\n".join(ast.get_source_segment(code, n) if n in keep else "" for n in tree.body)
    ns = dict(np=np, torch=torch, ca=ca, itertools=itertools)
    exec(_compile(code, f"<{ex} solution {len(linecache.cache)}>"), ns)
    return ns


def notebook_namespace(path, edits=()):
    """The namespace a notebook's code cells leave, run here top to bottom (its check cell and
    ``%`` lines left out), after the text ``edits``; with IPython's ``In``, the cells as they ran. As in
    the grader, every cell runs even after an error (a mistake may break the cells that use its result)."""
    import matplotlib
    matplotlib.use("Agg")
    nb = nbformat.read(path, as_version=4)
    cells = ["\n".join(line for line in c.source.splitlines() if not line.startswith("%"))
             for c in nb.cells if c.cell_type == "code" and "check" not in c.metadata.get("tags", [])]
    code = _edited("\n# -- cell --\n".join(cells), edits, path.name).split("\n# -- cell --\n")
    ns = {"__name__": "__main__", "In": [""]}
    for i, cell in enumerate(code):
        ns["In"].append(cell)
        try:
            exec(_compile(cell, f"<{path.stem} cell {i} {len(linecache.cache)}>"), ns)
        except Exception:
            pass
    import matplotlib.pyplot as plt
    plt.close("all")
    return ns


def outcome(ex, ns, test):
    (row,) = run_tests(ex, ns, only=[test])
    return row


def message(ex, ns, test):
    row = outcome(ex, ns, test)
    assert row["points"] == 0, f"{ex} {test} passed a mistaken submission"
    return row["message"]


# ----- notebooks: solutions, student copies, a broken and a hanging submission -----

@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("submissions")
    for ex in EXERCISES:
        (folder / "solutions").mkdir(exist_ok=True)
        (folder / "students").mkdir(exist_ok=True)
        (folder / "solutions" / source_path(ex).name).write_bytes(source_path(ex).read_bytes())
        (folder / "students" / source_path(ex).name).write_bytes((STUDENT / source_path(ex).name).read_bytes())
    # a submission that fails part-way: the cell of P raises, the tests before it still score
    nb = nbformat.read(source_path("E1"), as_version=4)
    cell = next(c for c in nb.cells if c.cell_type == "code" and "control.dlyap" in c.source)
    cell.source = 'raise RuntimeError("stopped on purpose")\n' + cell.source
    (folder / "broken").mkdir()
    nbformat.write(nb, folder / "broken" / "E1_broken.ipynb")
    rows = grade(folder, timeout=300, jobs=2)
    return folder, {str(pathlib.Path(r["file"]).relative_to(folder)): r for r in rows}


@pytest.mark.parametrize("ex", EXERCISES)
def test_every_solution_gets_full_marks(graded, ex):
    _, rows = graded
    r = rows[f"solutions/{source_path(ex).name}"]
    assert not r["errors"], r["errors"]
    awaiting = [t for t in r["tests"] if t.get("review") is not None]  # E6's written answer: a person scores it
    assert r["status"] == ("awaiting review" if awaiting else "ok")
    assert r["points"] == r["max_points"] - sum(t["max_points"] for t in awaiting) > 0, \
        [t["message"] for t in r["tests"] if t["message"] and t not in awaiting]


@pytest.mark.parametrize("ex", EXERCISES)
def test_every_student_copy_runs_and_scores_zero_with_messages(graded, ex):
    _, rows = graded
    r = rows[f"students/{source_path(ex).name}"]
    assert r["status"] == "ok" and not r["errors"], r["errors"]
    assert r["points"] == 0
    assert all(len(t["message"]) > 20 for t in r["tests"]), r["tests"]


def test_a_broken_submission_keeps_the_points_of_what_passed(graded):
    folder, rows = graded
    r = rows["broken/E1_broken.ipynb"]
    assert r["status"] == "error"
    assert any("stopped on purpose" in e for e in r["errors"])
    scored = {t["name"] for t in r["tests"] if t["points"] == t["max_points"]}
    # the cell of terminal_cost stopped before defining it; lyapunov_residual, below it, is still defined
    assert scored == {"test_1_equilibrium", "test_2_continuous_jacobians", "test_3_discrete_jacobians",
                      "test_4_lqr_gain", "test_6_lyapunov_residual"}
    md = (folder / "grades.md").read_text()
    assert "| broken/E1_broken.ipynb | broken | E1 | 7 | 9 | error |" in md and "stopped on purpose" in md
    csv = (folder / "grades.csv").read_text().splitlines()
    assert csv[0] == "file,student,exercise,points,max_points,status,seconds,messages" and len(csv) == 1 + len(rows)


def test_a_hanging_submission_times_out_and_is_still_graded(tmp_path):
    nb = nbformat.v4.new_notebook()
    nb.metadata["kmpc"] = {"exercise": "E1"}
    nb.cells = [nbformat.v4.new_code_cell("import numpy as np\ndef equilibrium_input(theta_eq):\n    return np.zeros(1)"),
                nbformat.v4.new_code_cell("import time\ntime.sleep(600)")]
    nbformat.write(nb, tmp_path / "hangs.ipynb")
    (r,) = grade(tmp_path, timeout=12)
    assert r["status"] == "time-out" and r["points"] == 0
    assert any("time-out of 12 s" in e for e in r["errors"])
    assert "theta_ddot" in r["tests"][0]["message"]  # the grader saw the function defined before the hang


def test_a_cell_that_ignores_the_interrupt_is_killed_and_skipped(tmp_path):
    nb = nbformat.read(source_path("E1"), as_version=4)
    last = max(i for i, c in enumerate(nb.cells) if c.cell_type == "code" and "residual =" in c.source)
    nb.cells.insert(last + 1, nbformat.v4.new_code_cell(
        "import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\nwhile True:\n    pass"))
    nbformat.write(nb, tmp_path / "E1_spins.ipynb")
    (r,) = grade(tmp_path, timeout=20)
    assert r["status"] == "time-out"  # that the grade ended at all is the kill working
    assert r["points"] == r["max_points"] == 9, r["tests"]  # graded on what the cells without it define
    assert any(e.startswith(f"cell {last + 1} did not stop") and "skipped" in e for e in r["errors"]), r["errors"]
    assert f"cell {last + 1} did not stop" in (tmp_path / "grades.md").read_text()


# ----- the student copies -----

def test_a_missing_check_file_is_named():
    with pytest.raises(ValueError, match=r"exercises/checks/E9\.py"):
        run_tests("E9", {})


def test_committed_student_copies_are_what_assign_writes(tmp_path):
    written = assign(SOURCE, tmp_path)
    assert sorted(p.name for p in written) == sorted(p.name for p in STUDENT.glob("*.ipynb"))
    for p in written:
        assert p.read_bytes() == (STUDENT / p.name).read_bytes(), \
            f"exercises/student/{p.name} is stale: run `python -m kmpc assign`"


def test_student_copies_hold_no_solution_and_no_outputs():
    for path in sorted(STUDENT.glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        text = path.read_text()
        assert BEGIN not in text and END not in text and DEFAULT not in text
        assert not any("solution" in c.metadata.get("tags", []) for c in nb.cells)
        assert all(not c.outputs and c.execution_count is None for c in nb.cells if c.cell_type == "code")
        assert nb.metadata["kmpc"]["exercise"] == path.name[:2]


def test_assign_replaces_a_region_by_its_defaults_keeping_their_indentation():
    src = textwrap.dedent("""\
        def f(x):
            y = 1
            # BEGIN SOLUTION
            # STUDENT DEFAULT: if x:
            # STUDENT DEFAULT:     return 0
            return x + y
            # END SOLUTION
            return y""")
    assert strip_solutions(src) == textwrap.dedent("""\
        def f(x):
            y = 1
            # YOUR CODE HERE
            if x:
                return 0
            return y""")
    with pytest.raises(ValueError):
        strip_solutions("# BEGIN SOLUTION\nx = 1")


# ----- E1: every typical mistake has its message, on the grader's operating point -----

def e1_namespace(*edits):
    return notebook_namespace(source_path("E1"), edits)


@pytest.fixture(scope="module")
def e1_ok():
    return e1_namespace()


def test_e1_solution_scores_full_marks_in_process(e1_ok):
    rows = run_tests("E1", e1_ok)
    assert all(r["points"] == r["max_points"] for r in rows), [r["message"] for r in rows]


def e1_literals():
    """An E1 written as numbers: every function returns the notebook's values at theta_eq = 0.5,
    whatever it is given (and the notebook's variables are those values)."""
    r = common.nominal_reference(common.E1_THETA)
    ing = r["ing"]
    A_cl = r["A"] + r["B"] @ ing.K
    res = A_cl.T @ ing.P @ A_cl + r["rho"] * (r["Q"] + ing.K.T @ r["R"] @ ing.K) - ing.P
    values = dict(u_eq=r["u_eq"], Ac=r["Ac"], Bc=r["Bc"], A=r["A"], B=r["B"], K=ing.K, P=ing.P, residual=res)
    return dict(values, equilibrium_input=lambda theta_eq: values["u_eq"],
                continuous_jacobians=lambda theta_eq, u_eq: (values["Ac"], values["Bc"]),
                discrete_jacobians=lambda theta_eq, u_eq: (values["A"], values["B"]),
                lqr_gain=lambda A, B: values["K"], terminal_cost=lambda A, B, K: values["P"],
                lyapunov_residual=lambda A, B, K, P: values["residual"])


def test_e1_written_as_literals_at_the_notebooks_operating_point_scores_nothing():
    rows = run_tests("E1", e1_literals())
    assert [r["points"] for r in rows] == [0] * 6, [(r["name"], r["message"]) for r in rows]
    for r in rows[:5]:  # the functions of the operating point and of the matrices: the same message
        assert "returns its value at the notebook's theta_eq = 0.5" in r["message"], r
    assert "~0 for a P that does not solve the equation" in rows[5]["message"]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_e1_hidden_operating_points_differ_from_the_notebooks_and_from_each_other(seed):
    thetas = {load_checks("E1").hidden_operating_point(np.random.default_rng([101, s])) for s in (seed, seed + 10)}
    assert len(thetas) == 2 and all(0.15 <= abs(t) <= 1.2 and abs(abs(t) - 0.5) > 0.15 for t in thetas)


@pytest.mark.parametrize("edit, test, expected", [
    (("np.array([-m * l * g * np.sin(theta_eq) / 2])", "np.array([m * l * g * np.sin(theta_eq) / 2])"),
     "test_1_equilibrium", "wrong sign"),
    (("np.array([-m * l * g * np.sin(theta_eq) / 2])", "np.array([-0.55 * l * g * np.sin(theta_eq) / 2])"),
     "test_1_equilibrium", "true mass"),
    (("3 * g * np.cos(theta_eq) / (2 * l)", "3 * g / (2 * l)"), "test_2_continuous_jacobians", "value at theta = 0"),
    (("Ac = np.array([[0.0, 1.0], [3 * g * np.cos(theta_eq) / (2 * l), 0.0]])",
      "Ac = np.array([[0.0, 3 * g * np.cos(theta_eq) / (2 * l)], [1.0, 0.0]])"), "test_2_continuous_jacobians",
     "transposed"),
    (("A, B = (np.array(M) for M in jac(x_eq, u_eq))", "A, B = continuous_jacobians(theta_eq, u_eq)"),
     "test_3_discrete_jacobians", "continuous-time Jacobians"),
    (("A, B = (np.array(M) for M in jac(x_eq, u_eq))",
      "Ac_, B = continuous_jacobians(theta_eq, u_eq)\n    A, B = np.eye(2) + h * Ac_, h * B"),
     "test_3_discrete_jacobians", "forward Euler"),
    (("A, B = (np.array(M) for M in jac(x_eq, u_eq))",
      "A, B = (np.array(M) for M in jac(np.array([0.5, 0.0]), -np.array([m * l * g * np.sin(0.5) / 2])))"),
     "test_3_discrete_jacobians", "returns its value at the notebook's theta_eq = 0.5"),
    (("return -np.asarray(K_pc)", "return np.asarray(K_pc)"), "test_4_lqr_gain", "wrong sign"),
    (("K_pc, S, _ = control.dlqr(A, B, Q, R)", "K_pc, S, _ = control.lqr(A, B, Q, R)"), "test_4_lqr_gain",
     "continuous-time LQR gain"),
    (("K_pc, S, _ = control.dlqr(A, B, Q, R)", "K_pc, S, _ = control.dlqr(Ac, Bc, Q, R)"), "test_4_lqr_gain",
     "continuous Ac, Bc"),
    (("control.dlyap(A_cl.T, rho * (Q + K.T @ R @ K))", "control.dlyap(A_cl.T, Q + K.T @ R @ K)"),
     "test_5_terminal_cost", "rho is left out"),
    (("control.dlyap(A_cl.T, rho * (Q + K.T @ R @ K))", "control.dlyap(A_cl, rho * (Q + K.T @ R @ K))"),
     "test_5_terminal_cost", "transposed equation"),
    (("    A_cl = A + B @ K\n    return np.asarray(control.dlyap", "    A_cl = A - B @ K\n    return np.asarray(control.dlyap"),
     "test_5_terminal_cost", "A_cl = A - B K"),
    (("return A_cl.T @ P @ A_cl + rho * (Q + K.T @ R @ K) - P", "return A_cl.T @ P @ A_cl + Q + K.T @ R @ K - P"),
     "test_6_lyapunov_residual", "rho is left out"),
    (("    A_cl = A + B @ K\n    return A_cl.T @ P", "    A_cl = A - B @ K\n    return A_cl.T @ P"),
     "test_6_lyapunov_residual", "A_cl = A - B K"),
], ids=["u_eq_sign", "u_eq_true_mass", "Ac_at_zero", "Ac_transposed", "A_continuous", "A_euler", "A_at_0.5",
        "K_sign", "K_continuous_lqr", "K_dlqr_of_Ac", "P_rho_left_out", "P_transposed_equation", "P_A_minus_BK",
        "residual_rho_left_out", "residual_A_minus_BK"])
def test_e1_typical_mistakes_on_the_graders_operating_point(edit, test, expected):
    msg = message("E1", e1_namespace(edit), test)
    assert expected in msg, msg


# ----- E2 -----

def e2_namespace(**functions):
    ns = solution_functions("E2")
    ns.update(functions)
    return ns


def test_e2_solution_functions_match_kmpc_knode():
    ns = e2_namespace()
    for test in ("test_1_right_hand_side", "test_2_one_step", "test_3_loss"):
        assert outcome("E2", ns, test)["message"] == ""


def test_e2_residual_added_after_the_step():
    from kmpc.knode import nominal_one_step

    def after(system, ens, x, u, dt):
        return nominal_one_step(system, x, u, dt) + dt * ens.residual(x, u)
    assert "added after the step" in message("E2", e2_namespace(knode_one_step=after), "test_2_one_step")


def test_e2_mean_over_states_instead_of_sum():
    ns = solution_functions("E2", [("((pred - target) ** 2).sum(-1).mean(-1)", "((pred - target) ** 2).mean(-1).mean(-1)")])
    assert "mean over the state components" in message("E2", ns, "test_3_loss")


def test_e2_classical_rk4_instead_of_torchdiffeqs_three_eighths_rule():
    ns = solution_functions("E2", [("X0 + dt * k1 / 3", "X0 + dt / 2 * k1"), ("X0 + dt * (k2 - k1 / 3)", "X0 + dt / 2 * k2"),
                                   ("X0 + dt * (k1 - k2 + k3)", "X0 + dt * k3"),
                                   ("dt / 8 * (k1 + 3 * (k2 + k3) + k4)", "dt / 6 * (k1 + 2 * (k2 + k3) + k4)")])
    assert "3/8 rule" in message("E2", ns, "test_2_one_step")


def test_e2_solution_adam_step_matches_on_the_graders_problem():
    ns = e2_namespace()
    for test in ("test_4_gradients", "test_5_adam_step"):
        assert outcome("E2", ns, test)["message"] == ""


@pytest.mark.parametrize("edit, test, expected", [
    ((").sum()  # summed over the models", ").mean()"), "test_4_gradients", "mean over the models"),
    (("    opt.step()\n", "    opt.step()\n    again = one_step_loss(knode_one_step(system, ens, X, U, system.dt), Y)\n"
                        "    opt.zero_grad()\n    again.sum().backward()\n    opt.step()\n"),
     "test_5_adam_step", "two Adam steps"),
    (("lr=lr, weight_decay=weight_decay)", "lr=1e-3, weight_decay=weight_decay)"), "test_5_adam_step",
     "default learning rate"),
    (("    opt.step()\n", ""), "test_5_adam_step", "initial weights"),
    (("grads = {name: q.grad.detach().clone()", "grads = {name: 0 * q.grad.detach().clone()"),
     "test_4_gradients", "every gradient is zero"),
], ids=["mean_over_models", "two_steps", "default_lr", "no_step", "zero_gradients"])
def test_e2_adam_step_mistakes(edit, test, expected):
    msg = message("E2", solution_functions("E2", [edit]), test)
    assert expected in msg, msg


# ----- E3 -----

def test_e3_gram_normalised_by_m_minus_one():
    ns = solution_functions("E3", [("/ errors.shape[1]", "/ (errors.shape[1] - 1)")])
    assert "M - 1" in message("E3", ns, "test_1_gram")


def test_e3_gram_normalised_by_the_state_dimension_too():
    ns = solution_functions("E3", [("/ errors.shape[1]", "/ (errors.shape[1] * errors.shape[2])")])
    assert "state components" in message("E3", ns, "test_1_gram")


def test_e3_constraint_dropped():
    def dropped(G):
        return np.linalg.solve(G, np.ones(len(G)))  # the stationarity condition alone, not normalised
    ns = dict(solution_functions("E3"), kkt_weights=dropped)
    assert "constraint is dropped" in message("E3", ns, "test_2_kkt")


def test_e3_simplex_by_clipping_the_affine_solution():
    ns = solution_functions("E3")

    def clipped(G):
        a = np.clip(ns["kkt_weights"](G), 0, None)
        return a / a.sum()
    assert "clipping" in message("E3", dict(ns, simplex_weights=clipped), "test_3_simplex")


def test_e3_solution_functions_pass():
    ns = solution_functions("E3")
    for test in ("test_1_gram", "test_2_kkt", "test_3_simplex"):
        assert outcome("E3", ns, test)["message"] == ""


# ----- E4 -----

def test_e4_solution_functions_pass():
    ns = solution_functions("E4")
    for test in ("test_1_sampler", "test_2_margins", "test_3_bisection"):
        assert outcome("E4", ns, test)["message"] == ""


def test_e4_samples_of_rho_p():
    ns = solution_functions("E4", [("np.linalg.cholesky(P)", "np.linalg.cholesky(1.1 * P)")])
    assert "already contains rho" in message("E4", ns, "test_1_sampler")


def test_e4_rho_p_in_the_conditions():
    ns = solution_functions("E4", [("e, ing.P, e)", "e, 1.1 * ing.P, e)")])
    assert "rho P" in message("E4", ns, "test_2_margins")


def test_e4_samples_outside_the_ellipsoid():
    ns = solution_functions("E4", [("np.linalg.inv(np.linalg.cholesky(P)).T", "np.linalg.cholesky(P)")])
    assert "outside the ellipsoid" in message("E4", ns, "test_1_sampler")


def test_e4_bisection_returning_the_failing_end():
    ns = solution_functions("E4", [("else (lo, mid)\n    return lo", "else (lo, mid)\n    return hi")])
    assert "where they fail" in message("E4", ns, "test_3_bisection")


# ----- E5 -----

def test_e5_solution_matches_reference_nmpc():
    ns = solution_functions("E5")
    assert outcome("E5", ns, "test_1_first_input")["message"] == ""


@pytest.mark.parametrize("edit, expected", [
    (("U[:, k] - Ur[:, k]", "U[:, k]"), "not v = u - u_ref"),
    (("eN = X[:, N] - Xr[:, N]", "eN = X[:, N - 1] - Xr[:, N - 1]"), "wrong index"),
    (("        opti.subject_to(opti.bounded(u_min, U[:, k], u_max))\n", ""), "bounds are missing"),
], ids=["u_ref_shift_forgotten", "terminal_cost_on_the_wrong_index", "bounds_missing"])
def test_e5_typical_mistakes(edit, expected):
    assert expected in message("E5", solution_functions("E5", [edit]), "test_1_first_input")


# ----- names of the student's own: no text search, full marks -----

def test_e3_a_local_variable_gram_and_a_helper_named_exact_weights_keep_full_marks():
    kkt = ("    M = np.block([[2 * G, np.ones((L, 1))], [np.ones((1, L)), np.zeros((1, 1))]])\n"
           "    return np.linalg.solve(M, np.r_[np.zeros(L), 1.0])[:L]")
    ns = solution_functions("E3", [
        ('    return np.einsum("jmk,lmk->jl", errors, errors) / errors.shape[1]',
         '    gram = np.einsum("jmk,lmk->jl", errors, errors) / errors.shape[1]\n    return gram'),
        (kkt, "    return exact_weights(G, L)"),
        ("def kkt_weights(G):", "def exact_weights(G, L):\n" + kkt + "\n\n\ndef kkt_weights(G):")])
    import inspect
    assert "gram = " in inspect.getsource(ns["gram_matrix"]) and "exact_weights" in inspect.getsource(ns["kkt_weights"])
    rows = run_tests("E3", ns, only=["test_1_gram", "test_2_kkt", "test_3_simplex"])
    assert [r["points"] for r in rows] == [r["max_points"] for r in rows] == [2, 2, 2], rows


# ----- the public local check of a release: form only, never "done" -----

def form_check(ex, ns):
    """The rows and the table of the public local check of ``ex`` (its ``FORM``) on ``ns``."""
    graded = exercise_tests(ex)
    tests = form_tests(graded.title, load_checks(ex).FORM, graded=(6, 9))
    rows = run_tests(ex, ns, tests=tests)
    return rows, format_table(ex, rows, tests=tests)


@pytest.mark.parametrize("ex", ["E1", "E2", "E3"])
def test_the_form_check_of_an_unfinished_notebook_reports_no_marks_and_not_yet_graded(ex):
    rows, table = form_check(ex, notebook_namespace(STUDENT / source_path(ex).name))
    assert all(r["points"] == r["max_points"] == 0 for r in rows)
    assert "not yet graded: 6 tests (9 points) are run by the instructor on hidden inputs" in table
    assert "total" not in table and " / " not in table
    functions = [r for r in rows if load_checks(ex).FORM[r["title"].split("`")[1]][0] == "function"]
    assert functions and all(r["form"] == "not started" for r in functions), table
    assert f"0 of {len(rows)} answers ok" in table or ex == "E3", table


@pytest.mark.parametrize("ex", ["E1", "E2", "E3"])
def test_the_form_check_of_a_solution_says_ok_and_still_not_graded(ex):
    rows, table = form_check(ex, notebook_namespace(source_path(ex)))
    assert [r["form"] for r in rows] == ["ok"] * len(rows), table
    assert all(r["points"] == 0 for r in rows) and "not yet graded" in table


def test_an_untouched_region_is_not_started_and_scores_zero_locally():
    """A function whose region still holds the defaults, and a variable whose cell (in IPython's
    history) does; a region with any change of the student's is started."""
    form = load_checks("E2").FORM
    spec = form["knode_rhs"]
    regions = {"grads": ("dict", None, ((("grads = {}",), 'print("gradient norms:", grads)'),)),
               "knode_rhs": spec}
    tests = form_tests("t", regions)
    student = notebook_namespace(STUDENT / source_path("E2").name)
    cell = 'x = 1\n# YOUR CODE HERE\ngrads = {}\nprint("gradient norms:", grads)'
    rows = run_tests("E2", dict(student, In=["", cell], grads={}), tests=tests)
    assert [(r["form"], r["points"]) for r in rows] == [("not started", 0)] * 2, rows
    assert all("not started" in r["message"] for r in rows)
    started = cell.replace("grads = {}\n", "grads = {}\ngrads['W1'] = 1\n")
    solved = solution_functions("E2")
    rows = run_tests("E2", dict(student, In=["", cell, started], grads={"W1": 1}, knode_rhs=solved["knode_rhs"]),
                     tests=tests)
    assert [r["form"] for r in rows] == ["ok", "ok"], rows
