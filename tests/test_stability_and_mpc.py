from dataclasses import replace

import re

import numpy as np
import pytest

from kmpc.casadi_bridge import wide_mlp
from kmpc.knode import make_ensemble
from kmpc.nmpc import CompiledNmpc, PredictionModel, ReferenceNmpc, make_nmpc
from kmpc.nmpc import qp
from kmpc.simulation import TrackingController, closed_loop, plant_hold, plant_step
from kmpc.stability import check_conditions, linearise, model_equilibrium, terminal_ingredients
from kmpc.systems import make_system

C = make_system("pendulum").config.mpc


def test_lyapunov_equation_and_sign_convention(pendulum):
    m = PredictionModel("nominal", "nominal")
    x_eq, u_eq = model_equilibrium(pendulum, m, np.zeros(2))
    A, B = linearise(pendulum, m, x_eq, u_eq)
    ing = terminal_ingredients(A, B, C.Q, C.R, C.rho)
    assert np.max(np.abs(np.linalg.eigvals(A + B @ ing.K))) < 1          # u = K x stabilises (paper sign)
    assert np.max(np.abs(ing.residual())) < 1e-9 * np.abs(ing.P).max()
    assert np.all(np.linalg.eigvalsh(ing.P) > 0)


def test_rho_must_exceed_one(pendulum):
    A, B = np.eye(2), np.array([[0.0], [1.0]])
    with pytest.raises(ValueError, match="rho"):
        terminal_ingredients(A, B, C.Q, C.R, 1.0)


def test_descent_condition_holds_on_the_true_model(pendulum):
    m = PredictionModel("true", "true")
    x_eq, u_eq = model_equilibrium(pendulum, m, np.array([0.3, 0.0]))
    assert u_eq[0] == pytest.approx(-0.55 * 10 * np.sin(0.3) / 2, rel=1e-9)
    ing = terminal_ingredients(*linearise(pendulum, m, x_eq, u_eq), C.Q, C.R, C.rho)
    r = check_conditions(pendulum, m, x_eq, u_eq, ing, C.gamma, n=2000)
    assert r["a"] and r["b"] and r["d"] and r["e"]
    assert r["e_worst"] < 0


def small_ensemble_model(pendulum):
    """Two small KNODE models trained briefly on transitions of the true pendulum, as an ensemble."""
    from kmpc.knode import train
    from kmpc.systems import rk4
    rng = np.random.default_rng(0)
    x, u = rng.uniform(-1, 1, (512, 2)) * [0.8, 3.0], rng.uniform(-8, 8, (512, 1))
    xn = rk4(lambda a, b: pendulum.f(a, b, "true"), x, u, pendulum.dt)
    ens = make_ensemble(pendulum, [16, 32], seed=1, x=x, u=u)
    train(pendulum, ens, x, u, xn, replace(pendulum.config.training, epochs=100), seed=0)
    return PredictionModel("small", "nominal", wide_mlp(ens))


def assert_same_first_inputs(pendulum, ref, other, steps, rel):
    """Both controllers succeed along the closed loop that ``ref`` drives (from 0.1 rad towards a
    0.2 rad command), and ``other``'s first input is ``ref``'s within ``rel`` (relative, floored at
    1e-3 of the torque bound)."""
    x, win = np.array([0.1, 0.0]), np.tile([0.2, 0.0], (C.N + 1, 1))
    for _ in range(steps):
        u_ref, i_ref = ref(x, win)
        u_other, i_other = other(x, win)
        assert i_ref.success and i_other.success
        assert abs(u_other[0] - u_ref[0]) <= rel * max(abs(u_ref[0]), 1e-3 * 8), (u_other, u_ref)
        x = plant_step(pendulum, x, u_ref)


@pytest.mark.parametrize("which", ["nominal", "ensemble"])
def test_fast_nmpc_matches_the_opti_reference(pendulum, which):
    model = PredictionModel("nominal", "nominal") if which == "nominal" else small_ensemble_model(pendulum)
    ref = TrackingController(pendulum, model, method="opti")
    assert isinstance(ref.nmpc, ReferenceNmpc)
    _, info = ref(np.array([0.1, 0.0]), np.tile([0.2, 0.0], (C.N + 1, 1)))
    assert info.status == "Solve_Succeeded"   # IPOPT's own status: the reference is solved by IPOPT
    assert_same_first_inputs(pendulum, ref, TrackingController(pendulum, model), 15, 1e-5)


def test_nominal_mpc_regression(pendulum):
    """A stored closed-loop result: nominal MPC, 30 steps from a fixed state; must not drift."""
    ctl = TrackingController(pendulum, PredictionModel("nominal", "nominal"))
    x_ref = np.tile([0.2, 0.0], (31, 1))
    out = closed_loop(pendulum, ctl, np.array([0.1, 0.0]), x_ref)
    assert not out["fallback"].any() and not out["second_opinion"].any()
    np.testing.assert_allclose(out["x"][-1], REGRESSION_FINAL_STATE, rtol=0, atol=1e-6)


def test_a_dither_excites_the_inputs_within_their_bounds_and_none_changes_nothing(pendulum):
    """Training data that excites the inputs (a variant): the inputs returned are the applied ones, inside the
    bounds and spread wider than the MPC's own; without a dither the run is bitwise the plain one."""
    x_ref, x0 = np.tile([0.2, 0.0], (31, 1)), np.array([0.1, 0.0])
    run = lambda **kw: closed_loop(pendulum, TrackingController(pendulum, PredictionModel("nominal", "nominal")),
                                   x0, x_ref, **kw)
    plain, undithered = run(), run(dither=None)
    assert all(np.array_equal(plain[k], undithered[k]) for k in ("x", "u"))
    dithered = run(dither=(0.5, np.random.default_rng(0)))
    u = dithered["u"]
    assert np.all(u >= pendulum.u_min) and np.all(u <= pendulum.u_max)
    assert np.std(u) > np.std(plain["u"]) and not np.allclose(dithered["x"], plain["x"])
    # the states follow the applied inputs: replaying them open loop, held as the loop holds them, gives its states
    every, x = pendulum.control_every, [x0]
    for k in range(0, len(u), every):
        x.extend(plant_hold(pendulum, x[-1], u[k], min(every, len(u) - k)))
    assert np.array_equal(np.array(x), dithered["x"])


def test_a_step_ipopt_solves_is_counted_as_a_second_opinion(pendulum, monkeypatch):
    """The SQP forced to fail: IPOPT's second opinion solves the step, the closed loop records it and the
    solver summary counts it (the report's solver table shows that count)."""
    from kmpc import metrics

    ctl = TrackingController(pendulum, PredictionModel("nominal", "nominal"))
    monkeypatch.setattr(ctl.nmpc, "_iterate", lambda x, *args: (False, "forced failure", 1, x))
    out = closed_loop(pendulum, ctl, np.array([0.1, 0.0]), np.tile([0.2, 0.0], (7, 1)))
    assert out["second_opinion"].all() and not out["fallback"].any()
    assert metrics.solver_summary({"nominal": [out]})["nominal"]["second_opinions"] == out["second_opinion"].size


@pytest.mark.parametrize("which", ["nominal", "ensemble"])
def test_the_second_opinion_solves_the_reference_problem(pendulum, which):
    """IPOPT's second opinion (the stage-wise problem with its own derivatives) reaches the plan of the reference
    formulation (Opti, the problem as the paper writes it) on a transient where the torque bound binds, from a
    cold start and from a shifted plan; a nominal and an ensemble (MLP kernels) model."""
    from kmpc.nmpc.second_opinion import second_opinion
    model = PredictionModel("nominal", "nominal") if which == "nominal" else small_ensemble_model(pendulum)
    ctl = TrackingController(pendulum, model)
    x_ref = np.tile([0.7, 0.0], (C.N + 1, 1))
    X_t = np.array([ctl.ingredients(r)[0] for r in x_ref])
    U_t, P = np.array([ctl.ingredients(r)[1] for r in x_ref[:-1]]), ctl.ingredients(x_ref[-1])[2].P
    x0 = np.array([-0.2, 0.5])
    ok_r, _, X_r, U_r, sl_r = ReferenceNmpc(pendulum, model).plan(x0, X_t, U_t, P)
    assert ok_r and np.any(np.isclose(np.abs(U_r), pendulum.u_max[0])), "the transient must reach the torque bound"
    so = second_opinion(ctl.nmpc.layout, model, pendulum.mpc_dt, 100)
    assert so is ctl.nmpc.second, "built once per model and process, with the SQP"
    cold = np.vstack([x0] + [X_t[k] for k in range(1, C.N + 1)]), U_t.copy()
    shifted = np.vstack([x0, X_r[2:], X_r[-1]]), np.vstack([U_r[1:], U_r[-1]])
    for start in (cold, shifted):
        ok, X, U, sl = so.plan(x0, X_t, U_t, P, *start)
        assert ok
        np.testing.assert_allclose(U, U_r, rtol=0, atol=1e-8 * pendulum.u_max[0])
        np.testing.assert_allclose(X, X_r, rtol=0, atol=1e-8)
        assert abs(sl - sl_r) < 1e-8

REGRESSION_FINAL_STATE = np.array([0.18044548213482403, 0.05093959797170957])


def test_bad_solver_inputs_raise(pendulum):
    nominal = PredictionModel("nominal", "nominal")
    m = CompiledNmpc(pendulum, nominal)
    P = np.eye(2)
    with pytest.raises(ValueError, match="solve expects"):
        m.solve(np.zeros(3), np.zeros((C.N + 1, 2)), np.zeros((C.N, 1)), P)
    with pytest.raises(ValueError, match="not finite"):
        m.solve(np.array([np.nan, 0.0]), np.zeros((C.N + 1, 2)), np.zeros((C.N, 1)), P)
    with pytest.raises(ValueError, match="unknown NMPC method"):
        make_nmpc(pendulum, nominal, method="magic")
    with pytest.raises(ValueError, match="unknown Hessian"):
        CompiledNmpc(pendulum, nominal, replace(C, hessian="bfgs"))
    with pytest.raises(ValueError, match=f"unknown QP solver 'snopt': use one of {re.escape(str(sorted(qp.QP_SOLVERS)))}"):
        CompiledNmpc(pendulum, nominal, replace(C, solver="snopt"))
    with pytest.raises(ValueError, match="Q must be"):
        CompiledNmpc(pendulum, nominal, replace(C, Q=np.eye(3)))


def test_failed_solve_is_counted_and_falls_back(pendulum):
    """Over the SQP's budget IPOPT re-solves (a counted retry); if that fails too, the step is a
    counted failure and the shifted previous plan is applied."""
    m = CompiledNmpc(pendulum, PredictionModel("nominal", "nominal"))
    win, ur, P = np.tile([0.2, 0.0], (C.N + 1, 1)), np.zeros((C.N, 1)), np.diag([36.0, 0.12])
    u_ok, info = m.solve(np.array([0.1, 0.0]), win, ur, P)
    assert info.success and m.stats["retries"] == 0
    m.config = replace(m.config, max_iter=0)  # no SQP iteration allowed: the second opinion must solve it
    u_2, info = m.solve(np.array([0.1, 0.0]), win, ur, P)
    assert info.success and "second opinion" in info.status and m.stats["retries"] == 1
    m._second_opinion = lambda *args: None  # and now neither solves
    u_fb, info = m.solve(np.array([0.1, 0.0]), win, ur, P)
    assert info.fallback and not info.success
    assert m.stats["failures"] == 1 and m.stats["fallbacks"] == 1
    assert np.all(np.abs(u_fb) <= pendulum.u_max)


@pytest.mark.parametrize("system_name", ["pendulum", "quadrotor"])
def test_mlp_kernels_give_the_derivatives_of_the_rk4_step(system_name):
    """The C kernels of the MLP (its value, its Jacobian and the Hessian of m' mlp) inside the RK4
    step and its derivatives agree with CasADi's expression of the same step and its automatic
    differentiation."""
    import casadi as ca
    from kmpc.nmpc import stage_derivatives, step_function
    system = make_system(system_name)
    nx, nu = system.nx, system.nu
    rng = np.random.default_rng(4)
    weights = (rng.normal(size=(12, nx + nu)) * 0.3, rng.normal(size=12) * 0.1,
               rng.normal(size=(nx, 12)) * 0.1, rng.normal(size=nx) * 0.01)
    model = PredictionModel("random MLP", "nominal", weights)
    FJH = stage_derivatives(system, model, system.mpc_dt, exact=True)
    x, u, lam = ca.MX.sym("x", nx), ca.MX.sym("u", nu), ca.MX.sym("lam", nx)
    xn = model.step_function(system, system.mpc_dt)(x, u)   # CasADi's expression of the MLP
    xn_kernel = step_function(system, model, system.mpc_dt)
    z = ca.vertcat(x, u)
    ad = ca.Function("ad", [x, u, lam], [xn, ca.jacobian(xn, z), ca.hessian(ca.dot(lam, xn), z)[0]])
    for _ in range(3):
        x0 = np.clip(rng.normal(size=nx) * 0.3, -1, 1)
        if system_name == "quadrotor":
            x0[6:10] = [1, 0, 0, 0] + x0[6:10] * 0.1
        u0 = 0.5 * (system.u_min + system.u_max) + 0.1 * (system.u_max - system.u_min) * rng.normal(size=nu)
        l0 = rng.normal(size=nx)
        for ours, theirs in zip([xn_kernel(x0, u0), *FJH(x0, u0, l0)], ad(x0, u0, l0)[:1] + ad(x0, u0, l0)):
            ours, theirs = np.asarray(ours), np.asarray(theirs)
            assert np.max(np.abs(ours - theirs)) <= 1e-10 * max(1.0, np.max(np.abs(theirs)))


def test_wall_time_budget_is_a_counted_failure(pendulum):
    """A solve over its wall-time budget is a failure with the fallback, and no second opinion is
    tried (there is no time left for one); a budget of zero is always exceeded."""
    m = CompiledNmpc(pendulum, PredictionModel("nominal", "nominal"), replace(C, time_budget=0.0))
    m._second_opinion = lambda *args: pytest.fail("the second opinion ran over the budget")
    win, ur, P = np.tile([0.2, 0.0], (C.N + 1, 1)), np.zeros((C.N, 1)), np.diag([36.0, 0.12])
    u, info = m.solve(np.array([0.1, 0.0]), win, ur, P)
    assert not info.success and info.fallback and "wall-time budget" in info.status
    assert m.stats["failures"] == 1 and np.all(np.abs(u) <= pendulum.u_max)


def test_stopping_on_the_predicted_step_keeps_the_converged_answer(pendulum):
    """The SQP stops once the next step is predicted below predicted_tol (fewer iterations): its first
    inputs are those of the same SQP iterated until the step itself is below 1e-10."""
    model = small_ensemble_model(pendulum)
    early = TrackingController(pendulum, model)
    strict = TrackingController(pendulum, model, replace(C, predicted_tol=0.0, max_iter=30))
    assert_same_first_inputs(pendulum, strict, early, 40, 1e-6)
    assert sum(early.nmpc.stats["iterations"]) < sum(strict.nmpc.stats["iterations"])


def test_hpipm_first_gives_the_same_answer(pendulum):
    """HPIPM as the SQP's QP solver (qrqp its retry) converges to the qrqp answer."""
    model = small_ensemble_model(pendulum)
    a, b = TrackingController(pendulum, model), TrackingController(pendulum, model, replace(C, solver="hpipm"))
    assert_same_first_inputs(pendulum, a, b, 15, 1e-5)


class CountingQrqp(qp.Qrqp):
    """A QP solver plugged in through the registry: qrqp, counting its calls."""
    calls = 0

    RETRY = "counting"  # the retries (convexified, proximal) through it too

    def solve(self, d, start, warm=True):
        CountingQrqp.calls += 1
        return super().solve(d, start, warm)


def test_a_qp_solver_registered_in_the_seam_is_the_one_used(pendulum, monkeypatch):
    """A new QP solver is a class and a registry entry: chosen by MpcConfig.solver, it solves every QP
    of the SQP, the retries too when its RETRY names it (the same first inputs, bit for bit, as the qrqp it
    wraps), and the error for an unknown name lists the registry."""
    monkeypatch.setitem(qp.QP_SOLVERS, "counting", CountingQrqp)
    monkeypatch.setattr(CountingQrqp, "calls", 0)
    model = PredictionModel("nominal", "nominal")
    a, b = TrackingController(pendulum, model), TrackingController(pendulum, model, replace(C, solver="counting"))
    assert isinstance(b.nmpc.qp, CountingQrqp) and type(a.nmpc.qp) is qp.Qrqp
    assert isinstance(b.nmpc.proximal.qp, CountingQrqp) and isinstance(b.nmpc.convexifier.qp, CountingQrqp)
    assert type(a.nmpc.proximal.qp) is qp.Qrqp and type(a.nmpc.convexifier.qp) is qp.Qrqp
    assert_same_first_inputs(pendulum, a, b, 5, 0.0)
    assert CountingQrqp.calls >= sum(b.nmpc.stats["iterations"]) > 0
    with pytest.raises(ValueError, match=f"unknown QP solver 'osqp': use one of {re.escape(str(sorted(qp.QP_SOLVERS)))}"):
        CompiledNmpc(pendulum, model, replace(C, solver="osqp"))


def test_theorem_1_cases_in_two_processes_are_bitwise_those_of_one_loop(pendulum):
    """Notebooks 03 and 06 run their cases through ``terminal_cases``: side by side in worker processes, the
    same numbers as one after the other (a learned model among them), and nonsense is refused."""
    from kmpc.study.terminal_sets import terminal_cases
    cases = [(small_ensemble_model(pendulum), np.array([0.2, 0.0])),
             (PredictionModel("true", "true"), np.array([0.5, 0.0]))]
    one = terminal_cases(pendulum, cases, n_check=2000, n_gamma=500, iters=12, processes=1)
    two = terminal_cases(pendulum, cases, n_check=2000, n_gamma=500, iters=12, processes=2)
    for a, b in zip(one, two):
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])          # the equilibrium
        assert np.array_equal(a[2].K, b[2].K) and np.array_equal(a[2].P, b[2].P)  # the ingredients
        assert a[3] == b[3] and a[4] == b[4] and a[5] == b[5]                      # (a)-(e), both gammas
    assert one[1][3]["e"] and one[1][4] > 0 and one[1][5] <= one[1][4]
    with pytest.raises(ValueError, match="2 states"):
        terminal_cases(pendulum, [(cases[1][0], np.zeros(3))], n_check=10, n_gamma=10)
    with pytest.raises(ValueError, match="n_check must be a positive whole number"):
        terminal_cases(pendulum, cases, n_check=0, n_gamma=10)


def test_a_qp_that_raises_is_a_failed_attempt_not_an_escape(pendulum):
    """qrqp raises on some ill-posed QPs ("Ill-posed problem detected"): the solver counts a failed attempt and
    returns None, so the SQP's retries and its fallback handle the step (reported in its stats), never a crash."""
    ctl = TrackingController(pendulum, PredictionModel("nominal", "nominal"))
    solver = ctl.nmpc.qp

    def ill_posed(**kwargs):
        raise RuntimeError("Ill-posed problem detected")
    solver.qrqp = ill_posed
    before = solver.failures
    start = qp.QpStart(lam_a=None, lam_x=None, steady=False)
    assert solver.solve([None] * 7, start) is None and solver.failures == before + 2  # warm, then cold
    assert solver.solve([None] * 7, start, warm=False) is None and solver.failures == before + 3
