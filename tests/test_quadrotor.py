import casadi as ca
import numpy as np
import pytest
import torch

from kmpc.cases.quadrotor import QUADROTOR
from kmpc.nmpc import PredictionModel
from kmpc.simulation import controller, plant_hold, reference_window
from kmpc.stability import linearise, model_equilibrium, terminal_ingredients
from kmpc.systems import make_system

C = QUADROTOR.plant
M = QUADROTOR.mpc


@pytest.fixture(scope="module")
def quad():
    return make_system("quadrotor")


def random_state(quad, rng):
    x = rng.normal(size=13)
    return quad.project(x)


def test_three_backends_agree(quad):
    rng = np.random.default_rng(0)
    for _ in range(10):
        x, u = random_state(quad, rng), rng.uniform(quad.u_min, quad.u_max)
        for which in ("nominal", "true"):
            f = quad.f(x, u, which)
            assert np.allclose(f, quad.f(torch.tensor(x), torch.tensor(u), which).numpy(), rtol=0, atol=1e-12)
            assert np.allclose(f, np.array(quad.f(ca.DM(x), ca.DM(u), which)).ravel(), rtol=0, atol=1e-12)


def test_hover_is_an_equilibrium_and_thrust_points_up(quad):
    mg = C["m"] * C["g"]
    assert np.allclose(quad.f(quad.hover_state(), np.array([mg, 0, 0, 0])), 0, atol=1e-15)
    # pitch +90 deg about body y: thrust along world +x
    x = quad.hover_state()
    quad.part(x, "quaternion")[:] = [np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0]
    a = quad.part(quad.f(x, np.array([mg, 0, 0, 0])), "velocity")
    assert a == pytest.approx([C["g"], 0, -C["g"]], abs=1e-12)


def test_quaternion_stays_on_the_unit_sphere(quad):
    x = quad.hover_state()
    quad.part(x, "rates")[:] = [3.0, -2.0, 5.0]   # spinning fast
    X = plant_hold(quad, x, np.array([0.3, 1e-3, -1e-3, 5e-4]), 200)
    assert np.max(np.abs(np.linalg.norm(quad.part(X, "quaternion"), axis=1) - 1)) < 1e-14


def test_disturbance_is_measurable(quad):
    x = quad.hover_state()
    quad.part(x, "velocity")[:] = [1.0, 0.0, 0.0]
    u = np.array([C["m"] * C["g"], 0, 0, 0])
    drag = (quad.f(x, u, "true") - quad.f(x, u, "nominal"))[3] * C["m"]
    assert drag == pytest.approx(-(C["drag_k1"] + C["drag_k2"] * np.sqrt(1 + C["drag_eps"] ** 2)), rel=1e-12)
    assert np.allclose(quad.f(quad.hover_state(), u, "true"), quad.f(quad.hover_state(), u, "nominal"))


def test_quaternion_chart_makes_the_lqr_solvable(quad):
    m = PredictionModel("nominal", "nominal")
    x_eq, u_eq = model_equilibrium(quad, m, quad.hover_state())
    A, B = linearise(quad, m, x_eq, u_eq)
    assert np.isclose(A[6, 6], 1) and np.allclose(B[6], 0)      # q_w: unit eigenvalue, unreachable
    ing = terminal_ingredients(A, B, M.Q, M.R, M.rho, quad.chart)
    assert np.max(np.abs(np.linalg.eigvals(ing.A_cl_c))) < 1
    assert np.all(np.linalg.eigvalsh(ing.P_c) > 0)
    assert np.allclose(ing.P[6], 0) and np.allclose(ing.P[:, 6], 0)
    assert np.max(np.abs(ing.residual())) < 1e-8 * np.abs(ing.P_c).max()


@pytest.mark.parametrize("hessian", ["exact", "gauss-newton"])
def test_fast_nmpc_matches_the_opti_reference(quad, hessian):
    """Same problem, same optimum: the compiled formulation (exact or Gauss-Newton Hessian) against
    the paper-style Opti/MX one, both solved to 1e-12."""
    model = PredictionModel("nominal", "nominal")
    ref = controller(quad, model, method="opti")
    fast = controller(quad, model, hessian=hessian, max_iter=100)
    x, x_ref = quad.sample_task(np.random.default_rng(3), 2.0)
    for k in range(3):
        win = reference_window(x_ref, 10 * k, ref.N, 10)
        u_ref, i_ref = ref(x, win)
        u_fast, i_fast = fast(x, win)
        assert i_ref.success and i_fast.success
        assert np.max(np.abs(u_fast - u_ref) / np.maximum(np.abs(u_ref), 1e-3 * quad.u_max)) < 1e-5
        x = plant_hold(quad, x, u_ref, 10)[-1]


def test_bad_quadrotor_inputs_raise(quad):
    with pytest.raises(ValueError, match="last dimension 13"):
        quad.f(np.zeros(12), np.zeros(4))
    with pytest.raises(ValueError, match="last dimension 4"):
        quad.f(np.zeros(13), np.zeros(3))


def test_learned_equilibrium_lies_on_the_unit_sphere_and_the_compiled_mpc_solves(quad):
    """A learned residual moves the equilibrium; it is searched on |q| = 1, and the compiled NMPC
    (structured SQP, exact Hessian written from the MLP's structure) solves with the learned model."""
    from kmpc.casadi_bridge import wide_mlp
    from kmpc.knode import make_ensemble
    rng = np.random.default_rng(4)
    x = quad.project(quad.hover_state() + 0.05 * rng.normal(size=(64, 13)))
    u = np.tile([0.3, 0, 0, 0], (64, 1)) + 1e-3 * rng.normal(size=(64, 4))
    ens = make_ensemble(quad, [6, 10], seed=2, x=x, u=u)
    with torch.no_grad():
        torch.manual_seed(0)
        ens.W2.normal_(0.0, 0.02)  # a small residual, as after training
    model = PredictionModel("small", "nominal", wide_mlp(ens, [0.5, 0.5]))
    residual = lambda x_, u_: np.asarray(model.continuous(quad, x_, u_)).ravel() - quad.f(x_, u_)
    assert np.max(np.abs(residual(quad.hover_state(), np.array([0.2943, 0, 0, 0])))) > 1e-4  # hover moved
    x_eq, u_eq = model_equilibrium(quad, model, quad.hover_state())
    assert abs(np.linalg.norm(quad.part(x_eq, "quaternion")) - 1) < 1e-9
    assert np.max(np.abs(np.asarray(model.continuous(quad, x_eq, u_eq)))) < 1e-8
    ctl = controller(quad, model)
    assert ctl.nmpc.config.hessian == "exact"
    x0, x_ref = quad.sample_task(np.random.default_rng(5), 2.0)
    for k in range(3):
        u_k, info = ctl(x0, reference_window(x_ref, 10 * k, ctl.N, 10))
        assert info.success, info.status
        x0 = plant_hold(quad, x0, u_k, 10)[-1]
