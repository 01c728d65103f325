"""The course's exercises (exercises/): solutions score full marks, student copies run and score zero,
every typical mistake gets its own message, and the committed student copies are what `assign` writes.

The student copies are not collected by nbval (they live outside notebooks/), so they are executed
here through kmpc.course.grade, two notebooks side by side. The checks are exercises/checks/E<k>.py.
"""
import ast
import itertools
import pathlib
import textwrap

import casadi as ca
import control
import nbformat
import numpy as np
import pytest
import torch

from kmpc.course.assign import BEGIN, DEFAULT, END, assign, strip_solutions
from kmpc.course.grade import grade
from kmpc.course.grader import load_checks, run_tests

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE, STUDENT = ROOT / "exercises" / "source", ROOT / "exercises" / "student"
EXERCISES = [f"E{k}" for k in range(1, 7)]
common, e2_checks = load_checks("_common"), load_checks("E2")  # the checks' references


def source_path(ex):
    (path,) = SOURCE.glob(f"{ex}_*.ipynb")
    return path


def solution_functions(ex, edits=()):
    """The functions the solution of ``ex`` defines (its ``def`` cells), after the text ``edits``
    ``(old, new)`` that turn the solution into a typical mistake."""
    nb = nbformat.read(source_path(ex), as_version=4)
    code = "\n\n".join(c.source for c in nb.cells if c.cell_type == "code" and not c.source.startswith("%"))
    for old, new in edits:
        assert old in code, f"edit target not in the solution of {ex}: {old!r}"
        code = code.replace(old, new)
    tree = ast.parse(code)
    tree.body = [node for node in tree.body if isinstance(node, ast.FunctionDef)]  # the definitions only
    ns = dict(np=np, torch=torch, ca=ca, itertools=itertools)
    exec(compile(tree, f"<{ex} solution>", "exec"), ns)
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
    assert scored == {"test_1_equilibrium", "test_2_continuous_jacobians", "test_3_discrete_jacobians",
                      "test_4_lqr_gain"}
    md = (folder / "grades.md").read_text()
    assert "| broken/E1_broken.ipynb | broken | E1 | 6 | 9 | error |" in md and "stopped on purpose" in md
    csv = (folder / "grades.csv").read_text().splitlines()
    assert csv[0] == "file,student,exercise,points,max_points,status,seconds,messages" and len(csv) == 1 + len(rows)


def test_a_hanging_submission_times_out_and_is_still_graded(tmp_path):
    nb = nbformat.v4.new_notebook()
    nb.metadata["kmpc"] = {"exercise": "E1"}
    nb.cells = [nbformat.v4.new_code_cell("import numpy as np\nu_eq = np.zeros(1)"),
                nbformat.v4.new_code_cell("import time\ntime.sleep(600)")]
    nbformat.write(nb, tmp_path / "hangs.ipynb")
    (r,) = grade(tmp_path, timeout=12)
    assert r["status"] == "time-out" and r["points"] == 0
    assert any("time-out of 12 s" in e for e in r["errors"])
    assert "theta_ddot" in r["tests"][0]["message"]  # the grader saw the variable defined before the hang


def test_a_cell_that_ignores_the_interrupt_is_killed_and_skipped(tmp_path):
    nb = nbformat.read(source_path("E1"), as_version=4)
    last = max(i for i, c in enumerate(nb.cells) if c.cell_type == "code" and "residual =" in c.source)
    nb.cells.insert(last + 1, nbformat.v4.new_code_cell(
        "import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\nwhile True:\n    pass"))
    nbformat.write(nb, tmp_path / "E1_spins.ipynb")
    (r,) = grade(tmp_path, timeout=20)
    assert r["status"] == "time-out" and r["seconds"] < 20 + 60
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


# ----- E1: every typical mistake has its message -----

@pytest.fixture(scope="module")
def e1_ok():
    r = common.nominal_reference()
    ing = r["ing"]
    ns = dict(u_eq=r["u_eq"], Ac=r["Ac"], Bc=r["Bc"], A=r["A"], B=r["B"], K=ing.K, P=ing.P)
    A_cl = r["A"] + r["B"] @ ing.K
    ns["residual"] = A_cl.T @ ing.P @ A_cl + r["rho"] * (r["Q"] + ing.K.T @ r["R"] @ ing.K) - ing.P
    return ns


def test_e1_reference_namespace_scores_full_marks(e1_ok):
    rows = run_tests("E1", e1_ok)
    assert all(r["points"] == r["max_points"] for r in rows), [r["message"] for r in rows]


def test_e1_sign_of_K(e1_ok):
    K_pc = control.dlqr(e1_ok["A"], e1_ok["B"], common.pendulum().config.mpc.Q, common.pendulum().config.mpc.R)[0]
    assert "wrong sign" in message("E1", dict(e1_ok, K=np.asarray(K_pc)), "test_4_lqr_gain")


def test_e1_rho_left_out(e1_ok):
    A_cl = e1_ok["A"] + e1_ok["B"] @ e1_ok["K"]
    c = common.pendulum().config.mpc
    P = control.dlyap(A_cl.T, c.Q + e1_ok["K"].T @ c.R @ e1_ok["K"])
    assert "rho is left out" in message("E1", dict(e1_ok, P=P), "test_5_terminal_cost")


def test_e1_continuous_instead_of_discrete(e1_ok):
    ns = dict(e1_ok, A=e1_ok["Ac"], B=e1_ok["Bc"])
    assert "continuous-time Jacobians" in message("E1", ns, "test_3_discrete_jacobians")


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


def test_e2_gradients_of_the_mean_over_models_and_a_repeated_step():
    ref = e2_checks.e2_reference()
    L = len(e2_checks.E2_WIDTHS)
    msg = message("E2", dict(grads={n: g / L for n, g in ref["grads"].items()}), "test_4_gradients")
    assert "mean over the models" in msg
    ens = e2_checks.e2_fresh_ensemble()
    with torch.no_grad():
        for n, q in ens.named_parameters():
            q.copy_(ref["ref_2"][n])
    assert "ran twice" in message("E2", dict(ens=ens), "test_5_adam_step")


# ----- E3 -----

def test_e3_gram_normalised_by_m_minus_one():
    ns = solution_functions("E3", [("/ E.shape[1]", "/ (E.shape[1] - 1)")])
    assert "M - 1" in message("E3", ns, "test_1_gram")


def test_e3_gram_normalised_by_the_state_dimension_too():
    ns = solution_functions("E3", [("/ E.shape[1]", "/ (E.shape[1] * E.shape[2])")])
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
