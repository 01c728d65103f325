"""The registry of case studies (``kmpc.cases``): every case, the paper's two and the cart-pole, each a folder behind
one interface. The tests iterate over the registry, so a case added there is checked here without a line more."""
import ast
import json
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

from kmpc.cases import CASES, case, make_case
from kmpc.systems import SYSTEMS, make_system

ROOT = Path(__file__).resolve().parent.parent


def random_state(system, rng, n=None):
    """States of ``system`` drawn around zero, projected onto its state manifold where it has one (the
    quadrotor's unit quaternion)."""
    x = rng.normal(size=(system.nx,) if n is None else (n, system.nx))
    return system.project(x) if system.manifold(np.zeros(system.nx)) else x


def test_the_registry_holds_every_case_as_a_folder_and_the_study_keeps_the_paper_two():
    assert list(SYSTEMS) == ["pendulum", "quadrotor"]  # what the paper's study iterates over, in its order
    assert {"pendulum", "quadrotor", "cartpole"} <= set(CASES)
    assert [n for n, c in CASES.items() if c.paper] == list(SYSTEMS)
    for name, c in CASES.items():
        assert c.system.__module__ == f"kmpc.cases.{name}.model" and c.name == c.config.name == name
        assert (ROOT / "kmpc" / "cases" / name / "params.py").exists()
        assert c.make().config is c.config and c.make().name == name
    for name in SYSTEMS:
        mine, theirs = make_case(name), make_system(name)
        assert type(mine) is type(theirs) and mine.config is theirs.config and SYSTEMS[name] is CASES[name].system
    assert not CASES["cartpole"].paper and CASES["cartpole"].claims == ()
    with pytest.raises(ValueError, match="unknown system 'cartpole'"):
        make_system("cartpole")  # the paper's study never builds a case outside the paper


def test_the_paper_cases_answer_what_the_study_asks_of_them():
    from kmpc.study.bench import SAMPLES
    from kmpc.study.claims import REGISTRY
    from kmpc.study.sensitivity.variants import VARIANTS, applies_to, variant_config
    assert SAMPLES == {name: CASES[name].plant_samples for name in SYSTEMS}
    for name in SYSTEMS:
        c, s = CASES[name], make_system(name)
        assert c.plant_samples == s.control_every  # one plant call, one MPC step
        assert callable(c.closed_loop_measures) and c.mismatch_metrics and callable(c.mismatch_level)
        assert c.mismatch_level(c.config.plant, c.config)[0] == pytest.approx(
            {"pendulum": 0.45, "quadrotor": 1.0}[name])  # the headline's mismatch
        for v in c.variants:  # a case's own variants exist, run on it alone and change its parameters
            assert applies_to(VARIANTS[v]) == (name,) and variant_config(c.config, VARIANTS[v]) != c.config
    named = {v for n in SYSTEMS for v in CASES[n].variants}
    assert all(applies_to(v) == tuple(SYSTEMS) for n, v in VARIANTS.items() if n not in named)
    for q in REGISTRY:  # a claim names the case it concerns, and that case lists the claim's figure
        if q.sensitivity is not None:
            assert q.figure in CASES[q.sensitivity.system].claims, q.id
    assert {f for n in SYSTEMS for f in CASES[n].claims} == {q.figure for q in REGISTRY}


def _branches_on_a_case_name(tree, names):
    """The lines of ``tree`` that compare something with a case's name or key a dict literal by case names."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and any(isinstance(c, ast.Constant) and c.value in names
                                                 for c in [node.left, *node.comparators]):
            lines.append(node.lineno)
        if isinstance(node, ast.Dict) and sum(isinstance(k, ast.Constant) and k.value in names
                                              for k in node.keys) >= 2:
            lines.append(node.lineno)
    return lines


PENDING = set()  # where a branch would be left, to be moved (none: the prefetch orders by training passes)


def test_no_code_outside_the_case_folders_branches_on_a_case_or_keeps_a_table_of_them():
    """A case's specifics live in its folder: elsewhere the code asks the case (``case(name).plant_samples``),
    never compares a system's name with a case's or keeps a dict keyed by case names."""
    found = {}
    for path in sorted((ROOT / "kmpc").rglob("*.py")):
        if "cases" in path.relative_to(ROOT / "kmpc").parts[:1]:
            continue
        lines = _branches_on_a_case_name(ast.parse(path.read_text()), set(CASES))
        if lines:
            found[str(path.relative_to(ROOT))] = lines
    assert set(found) <= PENDING, found


@pytest.mark.parametrize("name", sorted(CASES))
def test_numpy_torch_and_casadi_dynamics_agree(name):
    s = make_case(name)
    rng = np.random.default_rng(0)
    for _ in range(10):
        x = random_state(s, rng)
        u = rng.uniform(s.u_min, s.u_max)
        for which in ("nominal", "true"):
            f_np = s.f(x, u, which)
            f_torch = s.f(torch.tensor(x), torch.tensor(u), which).numpy()
            f_ca = np.array(s.f(ca.DM(x), ca.DM(u), which)).ravel()
            assert f_np.shape == (s.nx,)
            assert np.abs(f_np - f_torch).max() < 1e-9 and np.abs(f_np - f_ca).max() < 1e-9, (name, which)
    X = random_state(s, rng, 7)
    U = rng.uniform(s.u_min, s.u_max, (7, s.nu))
    assert s.f(X, U).shape == (7, s.nx) and s.f(torch.tensor(X), torch.tensor(U)).shape == (7, s.nx)


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_raises_a_clear_error(name):
    s = make_case(name)
    with pytest.raises(ValueError, match="last dimension"):
        s.f(np.zeros(s.nx + 1), np.zeros(s.nu))
    with pytest.raises(ValueError, match="last dimension"):
        s.f(torch.zeros(3, s.nx), torch.zeros(3, s.nu + 1))
    with pytest.raises(ValueError, match="unknown model"):
        s.f(np.zeros(s.nx), np.zeros(s.nu), "heavy")
    with pytest.raises(ValueError, match="no state part"):
        s.part(np.zeros(s.nx), "elbow")


def test_an_unknown_case_name_raises_a_clear_error():
    for bad in ("segway", "", None, 3):
        with pytest.raises(ValueError, match="unknown case study .* choose one of"):
            make_case(bad)
        with pytest.raises(ValueError, match="unknown case study"):
            case(bad)


@pytest.mark.parametrize("name", sorted(CASES))
def test_each_case_samples_its_task_and_names_its_notebooks(name):
    c = CASES[name]
    s = c.make()
    x0, x_ref = s.sample_task(np.random.default_rng(1), 1.0)
    assert x0.shape == (s.nx,) and x_ref.shape == (int(round(1.0 / s.dt)) + 1, s.nx)
    assert np.all(np.isfinite(x_ref)) and s.tracking_error(x_ref, x_ref).shape == (len(x_ref),)
    for metric in c.metrics.values():  # a run on its reference scores zero
        assert metric(s, dict(x=x_ref, x_ref=x_ref)) == 0.0
    assert c.notebooks and all((ROOT / "notebooks" / nb).exists() for nb in c.notebooks), c.notebooks
    assert c.make(replace(c.config, name=c.config.name)).config == c.config  # a variant is another config


def test_the_cartpole_runs_its_own_sizes_and_writes_under_build(monkeypatch):
    c = CASES["cartpole"]
    for profile in ("paper", "quick"):
        monkeypatch.setenv("KMPC_PROFILE", profile)
        p = c.profile()
        assert p is c.sizes and p.name == "cartpole" and "cartpole" in p.closed_loop_duration
        assert p.out_dir.relative_to(p.out_dir.parents[1]).parts == ("build", "cartpole")
    assert c.profile(seed=3).seed == 3
    with pytest.raises(ValueError, match="seed"):
        c.profile(seed=-1)
    monkeypatch.setenv("KMPC_PROFILE", "quick")
    assert CASES["pendulum"].profile().name == "quick"  # a paper case: the active profile


def test_notebook_09_is_a_template_the_study_leaves_alone():
    from kmpc.study.seeds import NOTEBOOKS
    nb = ROOT / "notebooks" / "09_your_own_system.ipynb"
    assert json.loads(nb.read_text())["metadata"]["kmpc"] == {"study_part": "template"}
    assert nb not in NOTEBOOKS and len(NOTEBOOKS) == 8


def mass_matrix_friction_effect(s, x, params):
    """The accelerations the friction forces of ``params`` cause at ``x``, by solving the 2x2 mass matrix."""
    M, m, l = params["M"], params["m"], params["l"]
    _, theta, v, w = x
    mass = np.array([[M + m, m * l * np.cos(theta)], [m * l * np.cos(theta), 4 / 3 * m * l * l]])
    friction = np.array([-params["b_c"] * v - params["mu_c"] * np.tanh(v / params["v_c"]), -params["b_p"] * w])
    return np.linalg.solve(mass, friction)


def test_the_cartpole_true_plant_differs_from_its_nominal_model_by_friction_only():
    s = make_case("cartpole")
    assert {k: v for k, v in s.true.items() if k not in ("b_c", "mu_c", "b_p")} == \
        {k: v for k, v in s.nominal.items() if k not in ("b_c", "mu_c", "b_p")}
    assert s.nominal["b_c"] == s.nominal["mu_c"] == s.nominal["b_p"] == 0 < s.true["b_c"]
    rng = np.random.default_rng(2)
    for _ in range(20):
        x, u = rng.uniform(-1, 1, 4) * [1.0, 1.2, 2.0, 4.0], rng.uniform(s.u_min, s.u_max)
        d = s.f(x, u, "true") - s.f(x, u)
        assert d[0] == d[1] == 0.0  # the kinematics agree exactly
        assert np.allclose(d[2:], mass_matrix_friction_effect(s, x, s.true), rtol=1e-10, atol=1e-12)
        no_friction = dict(s.true, b_c=0.0, mu_c=0.0, b_p=0.0)
        assert np.array_equal(s.f(x, u, no_friction), s.f(x, u))
    at_rest = np.array([0.3, 0.2, 0.0, 0.0])
    assert np.array_equal(s.f(at_rest, np.zeros(1), "true"), s.f(at_rest, np.zeros(1)))  # friction: none at rest


def test_the_cartpole_equations_match_a_uniform_rod_on_a_cart():
    s = make_case("cartpole")
    p = s.nominal
    M, m, l, g = p["M"], p["m"], p["l"], p["g"]
    F = 2.0
    a = s.f(np.zeros(4), np.array([F]))  # upright, at rest: theta'' = -(3 / 4l) p'', (M + m/4) p'' = F
    assert a[2] == pytest.approx(F / (M + m / 4), rel=1e-12)
    assert a[3] == pytest.approx(-3 / (4 * l) * a[2], rel=1e-12)
    tilt = s.f(np.array([0.0, 0.1, 0.0, 0.0]), np.zeros(1))
    assert tilt[3] > 0 and tilt[2] < 0  # the pole falls the way it leans, and pushes the cart back
    det = (M + m) * 4 / 3 * m * l * l - (m * l * np.cos(0.1)) ** 2
    assert tilt[3] == pytest.approx((M + m) * m * g * l * np.sin(0.1) / det, rel=1e-12)


@pytest.mark.parametrize("name", sorted(CASES))
def test_each_plant_holds_its_bench_states_and_rejects_a_wrong_shape(name):
    from kmpc.plant import plant_hold, plant_hold_scipy
    c = CASES[name]
    s = c.make()
    calls = list(c.bench_calls(s, np.random.default_rng(3), 5))
    assert len(calls) == 5
    for x, u in calls:
        assert x.shape == (s.nx,) and u.shape == (s.nu,) and np.all((s.u_min <= u) & (u <= s.u_max))
        out = plant_hold(s, x, u, c.plant_samples)
        assert out.shape == (c.plant_samples, s.nx) and np.all(np.isfinite(out))
        assert np.allclose(out, plant_hold_scipy(s, x, u, c.plant_samples), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match=rf"expected x of shape \({s.nx},\)"):
        plant_hold(s, np.zeros(s.nx - 1), np.zeros(s.nu), 1)


def test_a_small_knode_beats_the_nominal_model_on_cartpole_data():
    """Data from the true plant under a stabilising LQR law with a random excitation (no MPC to compile), a
    two-model ensemble of the cart-pole's kind, trained for a few seconds: its one-step MSE on held-out runs is far
    below the nominal model's."""
    from kmpc.knode import make_ensemble, nominal_one_step, one_step, train
    from kmpc.nmpc import PredictionModel
    from kmpc.plant import plant_hold
    from kmpc.stability import linearise, terminal_ingredients

    s = make_case("cartpole")
    c = s.config
    K = terminal_ingredients(*linearise(s, PredictionModel("nominal", "nominal"), s.upright(), np.zeros(1)),
                             c.mpc.Q, c.mpc.R, c.mpc.rho).K
    rng = np.random.default_rng(4)
    runs = []
    for _ in range(6):
        x, xs, us = s.upright(rng.uniform(-0.2, 0.2)), [], []
        for k in range(100):
            u = np.clip(K @ x + rng.normal(scale=1.5, size=1), s.u_min, s.u_max)
            xs.append(x)
            us.append(u)
            x = plant_hold(s, x, u, 1)[-1]
        runs.append((np.array(xs[:-1]), np.array(us[:-1]), np.array(xs[1:])))
    train_set = [np.concatenate(a) for a in zip(*runs[:4])]
    held = [torch.as_tensor(np.concatenate(a)) for a in zip(*runs[4:])]
    ens = make_ensemble(s, (8, 16), 0, train_set[0], train_set[1])
    train(s, ens, *train_set, replace(c.training, epochs=40), seed=0)
    with torch.no_grad():
        knode = ((one_step(s, ens, held[0], held[1], s.dt) - held[2]) ** 2).sum(-1).mean(-1).numpy()
        nominal = float(((nominal_one_step(s, held[0], held[1], s.dt) - held[2]) ** 2).sum(-1).mean())
    assert np.all(knode < 0.1 * nominal), (knode, nominal)


def test_the_stage_code_holds_what_the_paper_cases_run_and_no_parameters():
    """``STAGE_CODE``: the files of ``kmpc/cases/`` the paper's stages run (their code keys digest them); the
    parameters enter the keys by value, so no ``params.py`` is among them, and what a case holds (the registry, each
    case's ``__init__.py``: its claims, variants, notebooks) is no code a stage runs."""
    import inspect
    import sys

    from kmpc.cases import STAGE_CODE
    assert all((ROOT / "kmpc" / f"{name}.py").exists() for name in STAGE_CODE), STAGE_CODE
    assert not any(name.endswith(("params", "__init__")) for name in STAGE_CODE)
    as_name = lambda module: module.removeprefix("kmpc.").replace(".", "/")
    for name in SYSTEMS:
        s = make_system(name)
        classes = [cls.__module__ for cls in type(s).__mro__ if cls.__module__.startswith("kmpc.cases")]
        model = sys.modules[CASES[name].system.__module__]
        used = [m.__name__ for m in vars(model).values() if inspect.ismodule(m) and m.__name__.startswith("kmpc.cases")]
        for module in classes + used + ["kmpc.cases.case", f"kmpc.cases.{name}.task"]:
            assert as_name(module) in STAGE_CODE, module
