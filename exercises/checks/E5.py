"""E5's checks: the paper's NMPC in CasADi Opti and one closed loop (paper Sec. 4, eq.
ftocp_knode_ensemble), the reference being kmpc.nmpc.ReferenceNmpc."""
import functools
from dataclasses import replace

import numpy as np

from kmpc.course.grader import ExerciseTest, timeout, weight
from kmpc.course.remote import make

from ._common import E1_THETA, close, nominal_reference, pendulum
from .E4 import notebook_model

# the exercises whose steps this one's notebook uses from the package (its set-up trains a small ensemble
# (E2's train) and computes the learned model's equilibrium and terminal ingredients (E1's)): a release
# hands it out only once their deadlines have passed (kmpc.course.assign.release)
AFTER = ('E1', 'E2')

# What the graded kernel's copy of the package leaves out (kmpc.course.withhold): every route in the
# package to the NMPC that E5 asks for, and to its closed loop. kmpc.nmpc: the reference formulation
# (ReferenceNmpc), the compiled SQP that solves the same problem (CompiledNmpc), IPOPT's second
# opinion on it (SecondOpinion, second_opinion), the factory that builds either by name (make_nmpc),
# and the SQP's generation of the problem's cost and constraints (StructuredQp.build). kmpc.simulation:
# the tracking controller around an NMPC (TrackingController, controller), the receding-horizon loop on
# the true plant (closed_loop) and the study's task (run_task). What stays: the prediction model and its
# step functions, the terminal ingredients of the set-up, the plant (plant_step), and the kernel-side
# factories E5's tests use (the nominal step function, the MPC config), none of which calls the above.
WITHHELD = {
    "kmpc.nmpc.reference": ("ReferenceNmpc",),
    "kmpc.nmpc.sqp": ("CompiledNmpc",),
    "kmpc.nmpc.second_opinion": ("SecondOpinion", "second_opinion"),
    "kmpc.nmpc.base": ("make_nmpc",),
    "kmpc.nmpc.qp": ("StructuredQp.build",),
    "kmpc.simulation": ("TrackingController", "controller", "closed_loop", "run_task"),
}

E5_IPOPT_TOL = 1e-12    # IPOPT's tolerance in the reference formulation (kmpc.nmpc.ReferenceNmpc)


def opti_nmpc(F, config, u_min, u_max, mistake=None):
    """The NMPC of :class:`kmpc.nmpc.ReferenceNmpc` as a function ``solve(x0, x_ref, u_ref, P) -> (u0, X, U)``;
    ``mistake`` builds a typical wrong variant: ``'no_u_ref'``, ``'terminal_index'``, ``'no_bounds'``,
    ``'no_terminal_set'``, ``'terminal_reversed'``."""
    import casadi as ca

    nx, nu, N = F.size1_in(0), F.size1_in(1), config.N
    opti = ca.Opti()
    X, U, s = opti.variable(nx, N + 1), opti.variable(nu, N), opti.variable()
    x0, Xr, Ur, Pm = opti.parameter(nx), opti.parameter(nx, N + 1), opti.parameter(nu, N), opti.parameter(nx, nx)
    J = 0
    for k in range(N):
        e = X[:, k] - Xr[:, k]
        v = U[:, k] - (0 if mistake == "no_u_ref" else Ur[:, k])
        J += ca.bilin(config.Q, e, e) + ca.bilin(config.R, v, v)
        opti.subject_to(X[:, k + 1] == F(X[:, k], U[:, k]))
        if mistake != "no_bounds":
            opti.subject_to(opti.bounded(u_min, U[:, k], u_max))
    kN = N - 1 if mistake == "terminal_index" else N
    eN = X[:, kN] - Xr[:, kN]
    pN = ca.bilin(Pm, eN, eN)
    opti.subject_to(X[:, 0] == x0)
    if mistake == "no_terminal_set":
        opti.minimize(J + pN)
    elif mistake == "terminal_reversed":
        opti.minimize(J + pN + config.terminal_penalty * s)
        opti.subject_to(pN >= config.gamma + s)
        opti.subject_to(s >= 0)
    else:
        opti.minimize(J + pN + config.terminal_penalty * s)
        opti.subject_to(pN <= config.gamma + s)
        opti.subject_to(s >= 0)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": E5_IPOPT_TOL})

    def solve(x0_, x_ref, u_ref, P):
        opti.set_value(x0, x0_)
        opti.set_value(Xr, np.asarray(x_ref).T)
        opti.set_value(Ur, np.asarray(u_ref).T)
        opti.set_value(Pm, P)
        opti.set_initial(X, np.vstack([x0_, np.asarray(x_ref)[1:]]).T)
        opti.set_initial(U, np.asarray(u_ref).T)
        opti.set_initial(s, 0.0)
        sol = opti.solve()
        Xs = np.asarray(sol.value(X)).reshape(nx, -1).T
        Us = np.asarray(sol.value(U)).reshape(nu, -1).T
        return Us[0], Xs, Us
    return solve


E5_STATES = ((0.0, 0.0), (0.3, -1.0), (-0.6, 2.0), (0.52, 0.1))
# (config, state) pairs compared: the paper's config only where the torque bound decides u0 (with
# R = 1e-5 the cost is so flat in u0 elsewhere that IPOPT fixes it to ~1e-5 only), R = 1e-2 everywhere
E5_CASES = ((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (1, 3), (2, 3))
# the paper's config; one where a forgotten u_ref shows; one whose terminal set (gamma = 0.5) is so
# large that the optimum near the equilibrium lies deep inside it, where a reversed constraint shows
E5_CONFIG_CHANGES = ({}, {"R": np.diag([1e-2])}, {"R": np.diag([1e-2]), "gamma": 0.5})


# hidden states (drawn per grading run) are compared where u0 is well determined: R = 1e-2, both terminal sets
E5_HIDDEN_CONFIGS = (1, 1, 2)
E5_HIDDEN_BOX = ((-0.8, -2.0), (0.8, 2.0))   # theta [rad], theta_dot [rad/s]


@functools.lru_cache(maxsize=None)
def e5_cases():
    """The configs (the paper's and one with R = 1e-2, where a forgotten u_ref shows), the step function
    of the nominal model, the references and ReferenceNmpc for each config."""
    from kmpc.nmpc import ReferenceNmpc
    p, r = pendulum(), nominal_reference()
    cfg = p.config.mpc
    configs = tuple(replace(cfg, **changes) for changes in E5_CONFIG_CHANGES)
    F = r["model"].step_function(p, p.mpc_dt)
    x_ref, u_ref = np.tile(r["x_eq"], (cfg.N + 1, 1)), np.tile(r["u_eq"], (cfg.N, 1))
    nmpcs = tuple(ReferenceNmpc(p, r["model"], c) for c in configs)
    return dict(configs=configs, F=F, x_ref=x_ref, u_ref=u_ref, P=r["ing"].P, nmpcs=nmpcs)


def e5_problems(rng):
    """``(config index, x0)`` of every case compared: E5_CASES, then one hidden state per E5_HIDDEN_CONFIGS."""
    hidden = rng.uniform(*E5_HIDDEN_BOX, (len(E5_HIDDEN_CONFIGS), 2))
    return [(ci, np.array(E5_STATES[si])) for ci, si in E5_CASES] + \
        [(ci, x0) for ci, x0 in zip(E5_HIDDEN_CONFIGS, hidden)]


def reference_first_inputs(case, problems):
    """ReferenceNmpc's first input (cold start) for each ``(config index, x0)`` of ``problems``."""
    out = []
    for ci, x0 in problems:
        nmpc = case["nmpcs"][ci]
        nmpc.reset()
        out.append(float(nmpc.solve(x0, case["x_ref"], case["u_ref"], case["P"])[0][0]))
    return np.array(out)


def student_problem(changes):
    """The nominal step function and the config with ``changes``, built in the student's kernel."""
    return make("nominal_step_function"), make("mpc_config", **changes)


def e5_first_inputs(builder, case, problems, student=False):
    """First inputs of ``builder``'s NMPC on ``problems`` (not clipped: a missing bound must show);
    ``student``: the builder is the student's, called with its inputs built in its kernel."""
    p = pendulum()
    built = ([student_problem(ch) for ch in E5_CONFIG_CHANGES] if student
             else [(case["F"], c) for c in case["configs"]])
    solvers = {}
    out = []
    for ci, x0 in problems:
        if ci not in solvers:
            solvers[ci] = builder(*built[ci], p.u_min, p.u_max)
        u0 = solvers[ci](x0, case["x_ref"], case["u_ref"], case["P"])[0]
        out.append(float(np.ravel(np.asarray(u0, float))[0]))
    return np.array(out)


@functools.lru_cache(maxsize=None)
def e5_notebook_nmpc():
    """The set-up cell's learned model, its equilibrium at theta_ref, P, and ReferenceNmpc on it."""
    from kmpc.nmpc import ReferenceNmpc
    model, x_eq, u_eq, ing = notebook_model()
    p = pendulum()
    N = p.config.mpc.N
    return dict(nmpc=ReferenceNmpc(p, model, p.config.mpc), x_ref=np.tile(x_eq, (N + 1, 1)),
                u_ref=np.tile(u_eq, (N, 1)), P=ing.P)


class E5Tests(ExerciseTest):
    title = "The paper's NMPC in CasADi Opti, and one closed loop (Sec. 4, eq. ftocp_knode_ensemble)"

    @weight(3)
    @timeout(180)
    def test_1_first_input(self):
        """the first input equals kmpc.nmpc.ReferenceNmpc's within 1e-6, on given states and the grader's"""
        case = e5_cases()
        problems = e5_problems(self.hidden_rng(5))
        ref = reference_first_inputs(case, problems)
        got = e5_first_inputs(self.function("build_nmpc"), case, problems, student=True)
        err = np.abs(got - ref)
        if err.max() <= 1e-6:
            return
        messages = {
            "no_u_ref": "the input cost penalises u, not v = u - u_ref: the MPC works in error coordinates about "
                        "the equilibrium, so the stage cost is e'Qe + (u - u_ref)'R(u - u_ref); otherwise it "
                        "pulls the torque towards 0, away from what holds the pendulum.",
            "terminal_index": "the terminal cost sits on the wrong index: X has N + 1 columns, x_0 ... x_N, and the "
                              "terminal cost and set act on x_N = X[:, N], not X[:, N - 1].",
            "no_bounds": "the input bounds are missing: every planned input u_k must lie in [u_min, u_max] (at these "
                         "states the unconstrained optimum exceeds the 8 N m bound).",
            "terminal_reversed": "the terminal constraint points the wrong way: the terminal set is {e : e'Pe <= gamma}, "
                                 "so the soft constraint keeps e_N'P e_N at most gamma + s (Sec. 4, the terminal set).",
            "no_terminal_set": "the terminal set is missing: add e_N'P e_N <= gamma + s with s >= 0 and the penalty "
                               "terminal_penalty * s in the cost (the package's exact-penalty soft constraint).",
        }
        for mistake, msg in messages.items():
            wrong = e5_first_inputs(lambda F, c, lo, hi, m=mistake: opti_nmpc(F, c, lo, hi, m), case, problems)
            if np.abs(got - wrong).max() <= 1e-6:
                self.fail(msg)
        ci, x0 = problems[int(np.argmax(err))]
        self.fail(f"the first input differs from the package's NMPC (kmpc.nmpc.ReferenceNmpc) by up to {err.max():.2g} "
                  f"N m (e.g. at x0 = {np.round(x0, 3).tolist()}, R = {case['configs'][ci].R.item():g}, gamma = "
                  f"{case['configs'][ci].gamma:g}). Compare term by term with the "
                  "problem in the markdown: the stage cost for k < N, x_{k+1} = F(x_k, u_k), the bounds, the soft "
                  "terminal set, IPOPT's tol = 1e-12, and the initial guess (X at x0 then x_ref, U at u_ref).")

    @weight(1)
    @timeout(60)
    def test_2_plan(self):
        """the returned plan X (N+1, nx), U (N, nu) satisfies the model and the bounds, from the grader's state"""
        case = e5_cases()
        p, c = pendulum(), case["configs"][0]
        solve = self.function("build_nmpc")(*student_problem(E5_CONFIG_CHANGES[0]), p.u_min, p.u_max)
        x0 = self.hidden_rng(7).uniform(*E5_HIDDEN_BOX)
        u0, X, U = solve(x0, case["x_ref"], case["u_ref"], case["P"])
        X = self.array("X (plan)", (c.N + 1, 2), np.asarray(X, float))
        U = self.array("U (plan)", (c.N, 1), np.asarray(U, float))
        if not close(X[0], x0, atol=1e-9):
            self.fail("the plan's first state X[0] is not x0: add the constraint X[:, 0] == x0 (or return X "
                      "with time along the rows, shape (N + 1, nx)).")
        Fn = np.array([np.asarray(case["F"](X[k], U[k])).ravel() for k in range(c.N)])
        if np.abs(Fn - X[1:]).max() > 1e-8:
            self.fail("the plan does not follow the model: x_{k+1} = F(x_k, u_k) must hold for k = 0 ... N-1.")
        if np.any(U < p.u_min - 1e-6) or np.any(U > p.u_max + 1e-6):  # IPOPT relaxes bounds by ~1e-8
            self.fail("the planned inputs leave the torque bounds |tau| <= 8 N m.")
        if not close(np.ravel(u0)[:1], U[0], atol=1e-9):
            self.fail("u0 is not the plan's first input U[0].")

    @weight(2)
    @timeout(120)
    def test_3_closed_loop(self):
        """the closed loop x_cl, u_cl: the paper's NMPC on the true plant, settling at theta_ref"""
        from kmpc.simulation import plant_step
        p = pendulum()
        x_cl = np.asarray(self.get("x_cl"), float)
        u_cl = np.asarray(self.get("u_cl"), float)
        if x_cl.ndim != 2 or x_cl.shape[1] != 2 or len(x_cl) < 101:
            self.fail(f"`x_cl` must hold at least 101 states (1 s), shape (steps + 1, 2); got {x_cl.shape}.")
        if u_cl.shape != (len(x_cl) - 1, 1):
            self.fail(f"`u_cl` must have shape ({len(x_cl) - 1}, 1), one input per step; got {u_cl.shape}.")
        if not np.all(np.isfinite(x_cl)) or not np.all(np.isfinite(u_cl)):
            self.fail("`x_cl` or `u_cl` holds NaN or inf.")
        if np.any(np.abs(u_cl) > p.u_max + 1e-6):
            self.fail("the applied torque leaves |tau| <= 8 N m.")
        theta_ref = float(self.get("theta_ref"))
        if abs(theta_ref - E1_THETA) > 1e-12:
            self.fail(f"theta_ref is {theta_ref:g}: keep the set-up cell's command, {E1_THETA} rad (the grader "
                      "checks the loop of that set-up).")
        # the steps checked: the first, the middle, the last, and three of the grader's (one in the transient)
        rng = self.hidden_rng(8)
        hidden = [int(rng.integers(1, 25)), *(int(k) for k in rng.integers(25, len(u_cl), 2))]
        for k in sorted({0, len(u_cl) // 2, len(u_cl) - 1, *hidden}):
            if not close(plant_step(p, x_cl[k], u_cl[k]), x_cl[k + 1], atol=1e-7):
                self.fail(f"x_cl[{k + 1}] is not the true plant's next state from x_cl[{k}] under u_cl[{k}]: apply "
                          "u0 to kmpc.simulation.plant_step (the true pendulum), not to the model.")
        nb = e5_notebook_nmpc()
        for k in hidden:
            nb["nmpc"].reset()
            ref = float(nb["nmpc"].solve(x_cl[k], nb["x_ref"], nb["u_ref"], nb["P"])[0][0])
            if abs(u_cl[k, 0] - ref) > 1e-4:
                self.fail(f"u_cl[{k}] = {u_cl[k, 0]:.5f} N m is not the NMPC's input at x_cl[{k}]: the package's "
                          f"NMPC (kmpc.nmpc.ReferenceNmpc on the set-up's model, x_ref, u_ref and P) gives "
                          f"{ref:.5f} N m there. At every step solve your NMPC at the current state, with the set-up's "
                          "x_ref, u_ref and ing.P, and apply its first input u0.")
        err = abs(x_cl[-1, 0] - theta_ref)
        if err > 0.02:
            self.fail(f"the pendulum ends {err:.3g} rad from theta_ref: it should settle within 0.02 rad. Check the "
                      "reference window you pass to solve at each step.")


# what the public local check of a release verifies: each name's kind (and shape)
FORM = {"build_nmpc": ("function",), "x_cl": ("array", None), "u_cl": ("array", None), "theta_ref": ("number",)}
TESTS = E5Tests
