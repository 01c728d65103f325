"""E4-E6: the wrong answers the graded tests once gave full marks, the hidden inputs of every graded
part, helpers named like the package's functions, and what each exercise withholds.

The checks run in this process on namespaces built here (kmpc.course.grader.run_tests), with a
grading seed of their own where it matters; the notebooks themselves, in kernels on the withheld
package, are graded by tests/test_exercises.py.
"""
import ast
import os
import pathlib
import re
import subprocess
import sys
import textwrap

import nbformat
import numpy as np
import pytest

from kmpc.course.grader import load_checks, run_tests
from kmpc.course.rpc import LocalNamespace
from kmpc.course.withhold import declared, withheld_package

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE = ROOT / "exercises" / "source"
common, e4, e5, e6 = (load_checks(n) for n in ("_common", "E4", "E5", "E6"))


def solution_code(ex, edits=()):
    """The code of the solution notebook of ``ex`` (its code cells but the check, magics left out), after
    the text ``edits`` ``(old, new)``."""
    (path,) = SOURCE.glob(f"{ex}_*.ipynb")
    nb = nbformat.read(path, as_version=4)
    code = "\n\n".join(c.source for c in nb.cells if c.cell_type == "code" and not c.source.startswith(("%", "check(")))
    for old, new in edits:
        assert old in code, f"edit target not in the solution of {ex}: {old!r}"
        code = code.replace(old, new)
    return code


def solution_functions(ex, edits=(), **globals_):
    """The functions the solution of ``ex`` defines (its ``def`` statements only), with ``globals_``."""
    tree = ast.parse(solution_code(ex, edits))
    tree.body = [n for n in tree.body if isinstance(n, ast.FunctionDef)]
    ns = dict(np=np, **globals_)
    exec(compile(tree, f"<{ex} solution>", "exec"), ns)
    return ns


def define(ns, code, folder, name):
    """Run ``code`` in ``ns`` from a file of its own in ``folder``, so that its functions' source can be read."""
    path = pathlib.Path(folder) / f"{name}.py"
    path.write_text(textwrap.dedent(code))
    exec(compile(path.read_text(), str(path), "exec"), ns)
    return ns


def grade(ex, ns, only, seed=20260101):
    """The rows of the tests ``only`` of ``ex`` on ``ns``, the hidden inputs drawn from ``seed``."""
    local = LocalNamespace(ns)
    local.seed = seed
    return {r["name"]: r for r in run_tests(ex, local, only=only)}


def failed(ex, ns, test, seed=20260101):
    row = grade(ex, ns, [test], seed)[test]
    assert row["points"] == 0, f"{ex} {test} passed a wrong answer"
    return row["message"]


def passed(ex, ns, test, seed=20260101):
    row = grade(ex, ns, [test], seed)[test]
    assert row["points"] == row["max_points"] > 0, row["message"]


# ----- E4: the sampler's radial distribution and boundary share, hidden inputs everywhere -----

def test_e4_a_correct_sampler_passes_on_every_hidden_draw():
    ns = solution_functions("E4")
    for seed in range(60):
        passed("E4", ns, "test_1_sampler", seed)


def test_e4_radius_drawn_as_u_to_the_one_over_p_size_fails():
    ns = solution_functions("E4", [("** (1 / nx)", "** (1 / P.size)")])  # U^(1/4) for the pendulum's 2x2 P
    msg = failed("E4", ns, "test_1_sampler")
    assert "U^(1/4)" in msg and "P.size" in msg and "nx = 2" in msg, msg


def test_e4_a_sampler_without_samples_on_the_boundary_fails():
    ns = solution_functions("E4", [("    r[: n // 4] = 1.0\n", "")])
    msg = failed("E4", ns, "test_1_sampler")
    assert "none of your samples lies on the boundary" in msg and "a quarter" in msg, msg


def test_e4_half_of_the_samples_on_the_boundary_fails():
    ns = solution_functions("E4", [("r[: n // 4] = 1.0", "r[: n // 2] = 1.0")])
    assert "50% of your samples lie on the boundary" in failed("E4", ns, "test_1_sampler")


def test_e4_a_sampler_that_ignores_its_inputs_fails():
    ns = solution_functions("E4")
    sampler, P0 = ns["sample_terminal_set"], common.nominal_reference()["ing"].P
    # the samples of the notebook's P and gamma (0.01) from a seed of its own, whatever it is asked
    ns["sample_terminal_set"] = lambda P, gamma, n, rng: sampler(P0, 0.01, n, np.random.default_rng(0))
    failed("E4", ns, "test_1_sampler")


@pytest.fixture(scope="module")
def e4_gamma_max():
    from kmpc.stability import largest_gamma
    model, x_eq, u_eq, ing = e4.notebook_model()
    return largest_gamma(common.pendulum(), model, x_eq, u_eq, ing, ("d", "e"), n=4000, seed=0)


def test_e4_the_notebooks_gamma_max_with_correct_functions_scores(e4_gamma_max):
    passed("E4", dict(solution_functions("E4"), gamma_max=e4_gamma_max), "test_4_gamma_max")


def test_e4_a_hard_coded_gamma_max_fails(e4_gamma_max):
    ns = dict(sample_terminal_set=lambda P, gamma, n, rng: np.zeros((n, P.shape[0])),  # the student defaults
              condition_margins=lambda F, x_eq, u_eq, ing, gamma, E: (np.zeros(len(E)), np.zeros(len(E))),
              largest_gamma_bisection=lambda holds, lo, hi, iters: lo, gamma_max=e4_gamma_max)
    msg = failed("E4", ns, "test_4_gamma_max")
    assert "at a reference of the grader's" in msg and "Fix tests 1 and 2 first" in msg, msg


def test_e4_own_helpers_named_like_the_packages_functions_keep_full_marks(tmp_path):
    ns = solution_functions("E4")
    ns.update(mine_sampler=ns["sample_terminal_set"], mine_margins=ns["condition_margins"],
              mine_bisection=ns["largest_gamma_bisection"])
    define(ns, """
        def sample_sublevel_set(P, gamma, n, rng):
            return mine_sampler(P, gamma, n, rng)

        def check_conditions(F, x_eq, u_eq, ing, gamma, E):
            return mine_margins(F, x_eq, u_eq, ing, gamma, E)

        def largest_gamma(holds, lo, hi, iters):
            return mine_bisection(holds, lo, hi, iters)

        def sample_terminal_set(P, gamma, n, rng):
            return sample_sublevel_set(P, gamma, n, rng)

        def condition_margins(F, x_eq, u_eq, ing, gamma, E):
            return check_conditions(F, x_eq, u_eq, ing, gamma, E)

        def largest_gamma_bisection(holds, lo, hi, iters):
            return largest_gamma(holds, lo, hi, iters)
        """, tmp_path, "e4_helpers")
    for test in ("test_1_sampler", "test_2_margins", "test_3_bisection"):
        passed("E4", ns, test)


# ----- E5: hidden states, the closed loop against the package's NMPC -----

def e5_solution(**globals_):
    import casadi as ca
    return solution_functions("E5", ca=ca, **globals_)


def test_e5_a_lookup_of_the_given_states_fails():
    """First inputs right on the states the check file lists (and nothing else) no longer score."""
    case = e5.e5_cases()
    table = {}
    for (ci, si), u0 in zip(e5.E5_CASES, e5.reference_first_inputs(case, e5.e5_problems(np.random.default_rng(0)))):
        c = case["configs"][ci]
        table[(float(c.R.item()), float(c.gamma), e5.E5_STATES[si])] = u0

    def build_nmpc(F, config, u_min, u_max):
        def solve(x0, x_ref, u_ref, P):
            u0 = table.get((float(config.R.item()), float(config.gamma), tuple(float(v) for v in x0)), 0.0)
            return np.array([u0]), np.tile(x0, (config.N + 1, 1)), np.full((config.N, 1), u0)
        return solve
    assert "differs from the package's NMPC" in failed("E5", dict(build_nmpc=build_nmpc), "test_1_first_input")


def test_e5_own_helper_named_reference_nmpc_keeps_full_marks(tmp_path):
    ns = e5_solution()
    ns["mine"] = ns["build_nmpc"]
    define(ns, """
        class ReferenceNmpc:
            # the student's own wrapper of the problem built above
            def __init__(self, F, config, u_min, u_max):
                self.solve = mine(F, config, u_min, u_max)

        def build_nmpc(F, config, u_min, u_max):
            return ReferenceNmpc(F, config, u_min, u_max).solve
        """, tmp_path, "e5_helper")
    passed("E5", ns, "test_1_first_input")


def e5_loop(control, steps=150):
    """The closed loop of E5's set-up (from rest, theta_ref = 0.5) on the true pendulum under ``control(x)``."""
    from kmpc.simulation import plant_step
    p = common.pendulum()
    x_cl, u_cl = np.zeros((steps + 1, 2)), np.zeros((steps, 1))
    for k in range(steps):
        u_cl[k] = np.clip(control(x_cl[k]), p.u_min, p.u_max)
        x_cl[k + 1] = plant_step(p, x_cl[k], u_cl[k])
    return dict(x_cl=x_cl, u_cl=u_cl, theta_ref=0.5)


def test_e5_the_closed_loop_of_the_nmpc_scores():
    model, x_eq, u_eq, ing = e5.notebook_model()
    p = common.pendulum()
    ns = e5_solution()
    solve = ns["build_nmpc"](model.step_function(p, p.mpc_dt), p.config.mpc, p.u_min, p.u_max)
    x_ref, u_ref = np.tile(x_eq, (p.config.mpc.N + 1, 1)), np.tile(u_eq, (p.config.mpc.N, 1))
    passed("E5", e5_loop(lambda x: solve(x, x_ref, u_ref, ing.P)[0]), "test_3_closed_loop")


def test_e5_a_closed_loop_of_another_controller_that_settles_fails():
    """The local LQR law about the learned equilibrium settles within 0.02 rad on the true plant (all the
    old checks held), but it is not the NMPC."""
    model, x_eq, u_eq, ing = e5.notebook_model()
    ns = e5_loop(lambda x: u_eq + ing.K @ (x - x_eq))
    assert abs(ns["x_cl"][-1, 0] - 0.5) < 0.02
    msg = failed("E5", ns, "test_3_closed_loop")
    assert "is not the NMPC's input at x_cl[" in msg, msg


# ----- E6: every steady-state value against the grader's closed loops, the metric on hidden runs -----

E6_TASK = 1  # the task a wrong answer below gets wrong


@pytest.fixture(scope="module")
def e6_answer():
    """E6's solution computed here as the notebook computes it: members, weights, the closed loops of each
    variant on both tasks and their steady-state errors."""
    from kmpc.casadi_bridge import wide_mlp
    from kmpc.course.problems import closed_loop_tasks
    from kmpc.ensemble import exact_weights
    from kmpc.nmpc import PredictionModel
    from kmpc.simulation import closed_loop, controller
    p = common.pendulum()
    st = e6.e6_stages()
    ens, G = st["ens"], st["G"]
    widest = int(np.argmax(ens.widths))
    members = {"all five": list(range(ens.L)), "without the widest": [j for j in range(ens.L) if j != widest],
               "three models": [0, 1, 2]}
    alpha = {n: exact_weights(G[np.ix_(S, S)], simplex=True) for n, S in members.items()}
    ns = solution_functions("E6", pendulum=p, N=p.config.mpc.N)
    tasks = closed_loop_tasks(p)
    runs = {}
    for name, S in members.items():
        ctl = controller(p, PredictionModel(name, "nominal", wide_mlp(ens, alpha[name], S)))
        runs[name] = [closed_loop(p, ctl, x0, x_ref) for x0, x_ref in tasks]
    ss = {n: np.array([ns["steady_state"](r) for r in rs]) for n, rs in runs.items()}
    return dict(ns, members=members, alpha=alpha, ss_error=ss), runs


def with_ss(answer, **changes):
    ns, _ = answer
    ss = {n: v.copy() for n, v in ns["ss_error"].items()}
    ss.update(changes)
    return dict(ns, ss_error=ss)


def test_e6_the_solutions_steady_state_errors_score(e6_answer):
    passed("E6", e6_answer[0], "test_4_steady_state")


def test_e6_the_second_task_measured_on_the_first_tasks_run_fails(e6_answer):
    ns, runs = e6_answer
    for name in e6.E6_VARIANTS:  # the slip in one variant only: each value is compared
        v = ns["ss_error"][name].copy()
        v[E6_TASK] = ns["steady_state"](runs[name][0])
        msg = failed("E6", with_ss(e6_answer, **{name: v}), "test_4_steady_state")
        assert f"ss_error['{name}'][{E6_TASK}]" in msg and f"task {E6_TASK}" in msg and "task 0's run" in msg, msg


def test_e6_three_models_run_under_the_controller_of_all_five_fails(e6_answer):
    ns, _ = e6_answer
    msg = failed("E6", with_ss(e6_answer, **{"three models": ns["ss_error"]["all five"].copy()}), "test_4_steady_state")
    assert "ss_error['three models'][0]" in msg and "controller of 'all five'" in msg, msg


def test_e6_hard_coded_steady_state_errors_with_an_unwritten_metric_fail(e6_answer):
    ns = dict(e6_answer[0], steady_state=lambda run: 0.0)  # the student default, the values pasted
    msg = failed("E6", ns, "test_4_steady_state")
    assert "on a run of the grader's" in msg, msg


def test_e6_a_metric_over_the_whole_run_is_named(e6_answer):
    p = common.pendulum()
    ns = dict(e6_answer[0], steady_state=lambda run: float(np.mean(np.abs(p.tracking_error(run["x"], run["x_ref"])))))
    assert "over the whole run" in failed("E6", ns, "test_4_steady_state")


# ----- what each exercise withholds -----

PROBE = """
import importlib, inspect, json, sys
import numpy as np
dest, remote_file, withheld, kinds = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), json.loads(sys.argv[4])
import kmpc
assert kmpc.__file__.startswith(dest), kmpc.__file__
for module, names in withheld.items():
    for name in names:
        obj = importlib.import_module(module)
        for part in name.split("."):
            obj = getattr(obj, part)
        assert "withheld" in inspect.getsource(obj), (module, name)
remote = {"__name__": "kmpc_remote"}  # as the grader runs it in a kernel, on the kernel's package
exec(compile(open(remote_file).read(), "<kmpc-remote>", "exec"), remote)
EXAMPLES = {  # kind: (kwargs, a use of what it builds)
    "pendulum": ({}, None),
    "rng": ({"seed": 3}, lambda g: g.uniform()),
    "namespace": ({"P": np.eye(2)}, None),
    "nominal_discrete": ({}, lambda F: F(np.zeros((1, 2)), np.zeros((1, 1)))),
    "nominal_step_function": ({}, lambda F: F(np.zeros(2), np.zeros(1))),
    "model_discrete": ({"weights": [np.ones((3, 3)), np.zeros(3), np.ones((2, 3)), np.zeros(2)]},
                       lambda F: F(np.zeros((1, 2)), np.zeros((1, 1)))),
    "mpc_config": ({"gamma": 0.5}, None),
    "at_most": ({"threshold": 0.1}, lambda f: f(0.05)),
    "constant": ({"value": True}, lambda f: f(1.0)),
}
missing = [k for k in kinds if k not in EXAMPLES]
assert not missing, f"give the probe an example of the factories {missing}"
for kind in kinds:
    kwargs, use = EXAMPLES[kind]
    built = remote["FACTORIES"][kind](**kwargs)
    if use is not None:
        use(built)
print("ok", kinds)
"""


@pytest.mark.parametrize("ex", ["E4", "E5", "E6"])
def test_the_withheld_package_keeps_what_the_exercises_tests_build(ex, tmp_path):
    """Every name ``ex`` withholds exists in the package and is a stub in its copy, and each kernel-side
    factory its tests use builds, on that copy, what the tests call."""
    import json
    dest = withheld_package([ex], tmp_path / "pkg")
    kinds = sorted(set(re.findall(r'make\("(\w+)"', (ROOT / "exercises" / "checks" / f"{ex}.py").read_text())))
    (tmp_path / "probe.py").write_text(PROBE)
    env = dict(os.environ, PYTHONPATH=str(dest), KMPC_PROGRESS="0")
    out = subprocess.run([sys.executable, str(tmp_path / "probe.py"), str(dest), str(ROOT / "kmpc" / "course" / "rpc.py"),
                          json.dumps(declared(ex)), json.dumps(kinds)],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.startswith("ok"), out.stdout
    assert declared(ex), f"{ex} withholds nothing"
