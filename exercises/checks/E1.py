"""E1's checks: terminal ingredients (paper Sec. 4.1, Proposition 1), the reference recomputed with
kmpc.stability and python-control. Every graded part is a function of the notebook, called here at an
operating point of the grader's own (``hidden_theta``: fresh for each grading run, never 0.5)."""
import numpy as np

from kmpc.course.grader import ExerciseTest, weight

from ._common import E1_THETA, close, form_of, nominal_reference, pendulum

# the exercises whose steps this one's notebook uses from the package (its set-up needs no other exercise's
# step): a release hands it out only once their deadlines have passed (kmpc.course.assign.release)
AFTER = ()

# what this exercise asks students to write, and the package's other routes to it: withheld in the
# package a graded kernel (and a release) imports (kmpc.course.withhold)
WITHHELD = {
    # the equilibrium, the discrete Jacobians, K and P together, and the Lyapunov residual
    "kmpc.stability": ("model_equilibrium", "linearise", "terminal_ingredients", "TerminalIngredients.residual"),
    # the Jacobian of one RK4 step of a prediction model, [A, B] in one call
    "kmpc.nmpc.derivatives": ("stage_derivatives",),
    # a controller's equilibrium and terminal ingredients per reference
    "kmpc.simulation": ("TrackingController.ingredients",),
    # the notebooks' recipe per (model, reference): equilibrium, linearisation, ingredients
    "kmpc.study.terminal_sets": ("terminal_cases", "_case"),
}


def _dlqr_gain(A, B, Q, R):
    import control
    return -np.asarray(control.dlqr(A, B, Q, R)[0])


def _lyap(A_cl, M):
    import control
    return np.asarray(control.dlyap(A_cl.T, M))


def _try(f, *args):
    """``f(*args)``, or None if it fails (a candidate mistake that cannot even be computed)."""
    try:
        with np.errstate(all="ignore"):
            return f(*args)
    except Exception:
        return None


def hidden_operating_point(rng):
    """An equilibrium angle of the grader's: |theta| in [0.15, 1.2] rad and at least 0.15 rad from
    +-0.5 (the linearisation depends on cos theta alone, so -0.5 would give the notebook's A, K, P)."""
    while True:
        theta = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 1.2))
        if abs(abs(theta) - E1_THETA) > 0.15:
            return round(theta, 6)


class E1Tests(ExerciseTest):
    title = "Terminal ingredients: linearisation, LQR gain, Lyapunov terminal cost (Sec. 4.1, Prop. 1)"

    @property
    def theta(self):
        """The operating point of this grading run (the same for every test of the run)."""
        return hidden_operating_point(self.hidden_rng(101))

    @property
    def ref(self):
        return nominal_reference(self.theta)

    @property
    def notebook_ref(self):
        return nominal_reference(E1_THETA)

    def result(self, name, *args):
        """``name(*args)``: the student's function called on the grader's inputs."""
        return self.function(name)(*args)

    def pair(self, name, out, shapes):
        """``out`` as the two arrays of ``shapes`` that ``name`` returns."""
        if not isinstance(out, (tuple, list)) or len(out) != 2:
            self.fail(f"`{name}` must return two arrays, {shapes[0]} and {shapes[1]}; got {type(out).__name__}.")
        return tuple(self.array(f"{name}(...)[{i}]", s, v) for i, (s, v) in enumerate(zip(shapes, out)))

    def not_from_arguments(self, name, same):
        """Fail if ``same`` (the result equals the notebook's value at theta = 0.5): the function ignores
        the inputs it is given."""
        if same:
            self.fail(f"`{name}` returns its value at the notebook's theta_eq = 0.5 for the grader's operating point "
                      f"theta_eq = {self.theta:.3f}: compute it from its arguments, not from the notebook's variables "
                      "or from numbers (the grader calls it at operating points of its own).")

    @weight(1)
    def test_1_equilibrium(self):
        """equilibrium_input(theta_eq): the torque that holds the nominal pendulum at theta_eq"""
        r, p, th = self.ref, pendulum(), self.theta
        u = self.array("equilibrium_input(theta_eq)", (1,),
                       np.atleast_1d(np.asarray(self.result("equilibrium_input", th), float)).ravel())
        if close(u, r["u_eq"]):
            return
        if close(u, -r["u_eq"]):
            self.fail(f"the torque has the wrong sign (theta_eq = {th:.3f}). theta = 0 is upright, so gravity pulls "
                      "the pendulum further over (theta_ddot has the sign of sin theta_eq): the torque must push "
                      "back, with the opposite sign.")
        if close(u, r["u_eq"] * p.true["m"] / p.nominal["m"]):
            self.fail("the torque uses the true mass 0.55 kg. The prediction model is the nominal one "
                      "(pendulum.nominal, m = 1 kg): the MPC does not know the true mass.")
        self.not_from_arguments("equilibrium_input", close(u, self.notebook_ref["u_eq"]))
        theta_ddot = float(p.f(np.array([th, 0.0]), u)[1])
        self.fail(f"with your torque the nominal model gives theta_ddot = {theta_ddot:.3g} rad/s^2 at theta_eq = "
                  f"{th:.3f}, not 0. Solve 3 g sin(theta) / (2 l) + 3 tau / (m l^2) = 0 for tau with "
                  "pendulum.nominal.")

    @weight(1)
    def test_2_continuous_jacobians(self):
        """continuous_jacobians(theta_eq, u_eq): Ac = df/dx, Bc = df/du"""
        r, th = self.ref, self.theta
        Ac, Bc = self.pair("continuous_jacobians", self.result("continuous_jacobians", th, r["u_eq"]),
                           ((2, 2), (2, 1)))
        if close(Ac, r["Ac"]) and close(Bc, r["Bc"]):
            return
        if close(Ac.T, r["Ac"]) and not close(Ac, r["Ac"]):
            self.fail("Ac is transposed: row i holds the derivatives of xdot_i, column j those with respect to x_j.")
        at_zero = r["Ac"].copy()
        at_zero[1, 0] = 3 * pendulum().nominal["g"] / (2 * pendulum().nominal["l"])
        if close(Ac, at_zero):
            self.fail("Ac[1, 0] is its value at theta = 0. Differentiate the gravity term 3 g sin(theta) / (2 l) "
                      "with respect to theta and evaluate the derivative at theta_eq, not at 0.")
        self.not_from_arguments("continuous_jacobians", close(Ac, self.notebook_ref["Ac"]))
        if not close(Ac, r["Ac"]):
            self.fail(f"Ac is not df/dx at theta_eq = {th:.3f}. Write xdot = [theta_dot, 3 g sin(theta)/(2l) + "
                      "3 tau/(m l^2)] and differentiate each row with respect to theta and theta_dot.")
        self.fail("Bc is not df/du: the torque enters only theta_ddot, with the factor 3 / (m l^2) of the "
                  "nominal mass.")

    @weight(2)
    def test_3_discrete_jacobians(self):
        """discrete_jacobians(theta_eq, u_eq): A, B of one RK4 step of the MPC"""
        r, dt, th = self.ref, pendulum().mpc_dt, self.theta
        A, B = self.pair("discrete_jacobians", self.result("discrete_jacobians", th, r["u_eq"]), ((2, 2), (2, 1)))
        if close(A, r["A"], atol=1e-8) and close(B, r["B"], atol=1e-8):
            return
        if close(A, r["Ac"], atol=1e-6) or close(B, r["Bc"], atol=1e-6):
            self.fail("A, B are the continuous-time Jacobians. The MPC predicts with a discrete model, one RK4 "
                      "step of dt = 0.01 s: use the Jacobians of x_next = RK4(x, u) (CasADi's jacobian of "
                      "kmpc.systems.rk4), or, at an equilibrium, A = I + h Ac + (h Ac)^2/2 + (h Ac)^3/6 + "
                      "(h Ac)^4/24.")
        if close(A, np.eye(2) + dt * r["Ac"], atol=1e-10):
            self.fail("A is forward Euler, I + dt Ac: the MPC's model is one RK4 step, and Euler differs from it "
                      "by (dt Ac)^2/2 + ...; the terminal cost must be computed for the model the MPC uses.")
        if close(A.T, r["A"], atol=1e-8):
            self.fail("A is transposed: A[i, j] = d x_next_i / d x_j.")
        self.not_from_arguments("discrete_jacobians", close(A, self.notebook_ref["A"], atol=1e-8))
        self.fail(f"A, B differ from the RK4 step's Jacobians by up to {max(np.abs(A - r['A']).max(), np.abs(B - r['B']).max()):.2g}. "
                  f"Check that you linearised the nominal model at x = (theta_eq, 0), u = u_eq (theta_eq = {th:.3f} "
                  "here) with h = pendulum.mpc_dt.")

    @weight(2)
    def test_4_lqr_gain(self):
        """lqr_gain(A, B): the LQR gain K in the paper's convention u = K x (control.dlqr)"""
        r = self.ref
        K = self.array("lqr_gain(A, B)", (1, 2), self.result("lqr_gain", r["A"], r["B"]))
        Kr = r["ing"].K
        if not K.any():
            self.fail("K is still zero: it is the discrete-time LQR gain of the pair (A, B) with the weights Q and R "
                      "(python-control's dlqr), in the paper's sign convention u = K x (Sec. 4.1).")
        if close(K, Kr, rtol=1e-6, atol=1e-9):
            return
        if close(K, -Kr, rtol=1e-6, atol=1e-9):
            self.fail("K has the wrong sign. python-control's dlqr returns K_pc for u = -K_pc x; the paper writes "
                      "the local law as u = K x, so K = -K_pc. Check: the eigenvalues of A + B K must lie inside "
                      "the unit circle.")
        import control
        lqr = _try(lambda: -np.asarray(control.lqr(r["A"], r["B"], r["Q"], r["R"])[0]))
        if lqr is not None and (close(K, lqr, rtol=1e-6) or close(K, -lqr, rtol=1e-6)):
            self.fail("K is the continuous-time LQR gain (control.lqr). The MPC is discrete: use the discrete-time LQR on A, B.")
        for cand in (_try(_dlqr_gain, r["Ac"], r["Bc"], r["Q"], r["R"]),
                     _try(_dlqr_gain, self.notebook_ref["Ac"], self.notebook_ref["Bc"], r["Q"], r["R"])):
            if cand is not None and (close(K, cand, rtol=1e-6) or close(K, -cand, rtol=1e-6)):
                self.fail("K is the gain of control.dlqr on the continuous Ac, Bc. dlqr needs the discrete pair "
                          "A, B of the RK4 step: the arguments of lqr_gain.")
        Kn = self.notebook_ref["ing"].K
        self.not_from_arguments("lqr_gain", close(K, Kn, rtol=1e-6) or close(K, -Kn, rtol=1e-6))
        self.fail("K differs from the discrete-time LQR gain of the pair (A, B) it is given with the weights Q and "
                  "R of pendulum.config.mpc, in the convention u = K x. Check the weights and that K has shape (1, 2).")

    @weight(2)
    def test_5_terminal_cost(self):
        """terminal_cost(A, B, K): the terminal cost P of Proposition 1 (control.dlyap, with rho)"""
        r = self.ref
        ing, rho, Q, R = r["ing"], r["rho"], r["Q"], r["R"]
        P = self.array("terminal_cost(A, B, K)", (2, 2), self.result("terminal_cost", r["A"], r["B"], ing.K))
        if not P.any():
            self.fail("P is still zero: solve Proposition 1's Lyapunov equation with control.dlyap.")
        if close(P, ing.P, rtol=1e-6, atol=1e-9):
            return
        if close(P, ing.P / rho, rtol=1e-6):
            self.fail("rho is left out: your P solves A_cl' P A_cl + Q + K'RK - P = 0 (which is also dlqr's Riccati "
                      "solution S). Proposition 1 scales the stage-cost term by rho = 1.1 > 1 "
                      "(the terminal-cost cell of the tutorial, and Prop. 1).")
        K = ing.K
        M = rho * (Q + K.T @ R @ K)
        no_t = _try(lambda: np.asarray(__import__("control").dlyap(ing.A_cl, M)))
        if no_t is not None and close(P, no_t, rtol=1e-6):
            self.fail("P solves A_cl P A_cl' - P + M = 0, the transposed equation. control.dlyap(A, Q) solves "
                      "A X A' - X + Q = 0; the paper's A_cl' P A_cl + rho (Q + K'RK) - P = 0 has the transpose of "
                      "A_cl where dlyap puts A.")
        minus = _try(_lyap, r["A"] - r["B"] @ K, M)
        if minus is not None and close(P, minus, rtol=1e-6):
            self.fail("P is computed with A_cl = A - B K. In the paper's convention u = K x the closed loop is "
                      "A_cl = A + B K.")
        self.not_from_arguments("terminal_cost", close(P, self.notebook_ref["ing"].P, rtol=1e-6))
        if not close(P, P.T, atol=1e-9 * max(1.0, np.abs(P).max())):
            self.fail("P is not symmetric: the Lyapunov solution of a symmetric right-hand side is.")
        self.fail("P does not solve Proposition 1's equation A_cl' P A_cl + rho (Q + K'RK) - P = 0 with "
                  "A_cl = A + B K for the A, B, K it is given. Check rho, Q and R from pendulum.config.mpc.")

    @weight(1)
    def test_6_lyapunov_residual(self):
        """lyapunov_residual(A, B, K, P): A_cl' P A_cl + rho (Q + K'RK) - P"""
        r = self.ref
        ing, rho, Q, R = r["ing"], r["rho"], r["Q"], r["R"]
        A, B, K = r["A"], r["B"], ing.K
        S = self.hidden_rng(106).normal(size=(2, 2))
        P = ing.P + 0.05 * np.abs(ing.P).max() * (S + S.T)  # not the solution: its residual is not zero
        res = self.array("lyapunov_residual(A, B, K, P)", (2, 2), self.result("lyapunov_residual", A, B, K, P))
        formula = lambda A_cl, scale: A_cl.T @ P @ A_cl + scale * rho * (Q + K.T @ R @ K) - P
        tol = 1e-9 * max(1.0, np.abs(P).max())
        if close(res, formula(A + B @ K, 1.0), atol=tol):
            return
        if not res.any() or np.abs(res).max() < 1e-6 * max(1.0, np.abs(P).max()):
            self.fail("your residual is ~0 for a P that does not solve the equation (the grader passes one): "
                      "compute A_cl' P A_cl + rho (Q + K'RK) - P from the arguments A, B, K, P, with A_cl = A + B K.")
        if close(res, formula(A - B @ K, 1.0), atol=tol):
            self.fail("the residual uses A_cl = A - B K. In the paper's convention u = K x the closed loop is "
                      "A_cl = A + B K.")
        if close(res, formula(A + B @ K, 1 / rho), atol=tol):
            self.fail("rho is left out of the residual: Proposition 1's equation has rho (Q + K'RK).")
        A_cl = A + B @ K
        if close(res, A_cl @ P @ A_cl.T + rho * (Q + K.T @ R @ K) - P, atol=tol):
            self.fail("the residual has A_cl P A_cl' where the paper has A_cl' P A_cl.")
        self.fail("`lyapunov_residual` is not A_cl' P A_cl + rho (Q + K'RK) - P with A_cl = A + B K computed from "
                  "the A, B, K, P it is given. Write the formula out; it is the check that P is right.")


# what the public local check of a release verifies: each name's kind (and whether it was started)
FORM = form_of("E1", {"equilibrium_input": ("function",), "continuous_jacobians": ("function",),
                      "discrete_jacobians": ("function",), "lqr_gain": ("function",),
                      "terminal_cost": ("function",), "lyapunov_residual": ("function",)})
TESTS = E1Tests
