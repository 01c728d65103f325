"""E1's checks: terminal ingredients (paper Sec. 4.1, Proposition 1), the reference recomputed with
kmpc.stability and python-control."""
import numpy as np

from kmpc.course.grader import ExerciseTest, weight

from ._common import E1_THETA, close, nominal_reference, pendulum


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


class E1Tests(ExerciseTest):
    title = "Terminal ingredients: linearisation, LQR gain, Lyapunov terminal cost (Sec. 4.1, Prop. 1)"

    @property
    def ref(self):
        return nominal_reference()

    @weight(1)
    def test_1_equilibrium(self):
        """equilibrium input u_eq at theta = 0.5 rad"""
        r, p = self.ref, pendulum()
        u = self.array("u_eq", (1,), np.atleast_1d(np.asarray(self.get("u_eq"), float)).ravel())
        if close(u, r["u_eq"]):
            return
        if close(u, -r["u_eq"]):
            self.fail("u_eq has the wrong sign. theta = 0 is upright, so at theta = 0.5 gravity pulls the "
                      "pendulum further over (theta_ddot > 0): the torque must push back, tau < 0.")
        if close(u, r["u_eq"] * p.true["m"] / p.nominal["m"]):
            self.fail("u_eq uses the true mass 0.55 kg. The prediction model is the nominal one "
                      "(pendulum.nominal, m = 1 kg): the MPC does not know the true mass.")
        theta_ddot = float(p.f(np.array([E1_THETA, 0.0]), u)[1])
        self.fail(f"with your u_eq the nominal model gives theta_ddot = {theta_ddot:.3g} rad/s^2 at theta = 0.5, "
                  "not 0. Solve 3 g sin(theta) / (2 l) + 3 tau / (m l^2) = 0 for tau with pendulum.nominal.")

    @weight(1)
    def test_2_continuous_jacobians(self):
        """continuous-time Jacobians Ac = df/dx, Bc = df/du"""
        r = self.ref
        Ac, Bc = self.array("Ac", (2, 2)), self.array("Bc", (2, 1))
        if close(Ac, r["Ac"]) and close(Bc, r["Bc"]):
            return
        if close(Ac.T, r["Ac"]) and not close(Ac, r["Ac"]):
            self.fail("Ac is transposed: row i holds the derivatives of xdot_i, column j those with respect to x_j.")
        at_zero = r["Ac"].copy()
        at_zero[1, 0] = 3 * pendulum().nominal["g"] / (2 * pendulum().nominal["l"])
        if close(Ac, at_zero):
            self.fail("Ac[1, 0] is its value at theta = 0. Differentiate the gravity term 3 g sin(theta) / (2 l) "
                      "with respect to theta and evaluate the derivative at theta_eq, not at 0.")
        if not close(Ac, r["Ac"]):
            self.fail("Ac is not df/dx at (x_eq, u_eq). Write xdot = [theta_dot, 3 g sin(theta)/(2l) + "
                      "3 tau/(m l^2)] and differentiate each row with respect to theta and theta_dot.")
        self.fail("Bc is not df/du: the torque enters only theta_ddot, with the factor 3 / (m l^2) of the "
                  "nominal mass.")

    @weight(2)
    def test_3_discrete_jacobians(self):
        """discrete A, B: Jacobians of one RK4 step of the MPC (kmpc.stability.linearise)"""
        r, dt = self.ref, pendulum().mpc_dt
        self.not_delegated("A", ("linearise",), "the linearisation (kmpc.stability.linearise)")
        A, B = self.array("A", (2, 2)), self.array("B", (2, 1))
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
        self.fail(f"A, B differ from the RK4 step's Jacobians by up to {max(np.abs(A - r['A']).max(), np.abs(B - r['B']).max()):.2g}. "
                  "Check that you linearised the nominal model at (x_eq, u_eq) with h = pendulum.mpc_dt.")

    @weight(2)
    def test_4_lqr_gain(self):
        """LQR gain K in the paper's convention u = K x (control.dlqr)"""
        r = self.ref
        self.not_delegated("K", ("terminal_ingredients",), "the terminal ingredients (kmpc.stability)")
        K = self.array("K", (1, 2))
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
        for cand in (_try(_dlqr_gain, r["Ac"], r["Bc"], r["Q"], r["R"]),):
            if cand is not None and (close(K, cand, rtol=1e-6) or close(K, -cand, rtol=1e-6)):
                self.fail("K is the gain of control.dlqr on the continuous Ac, Bc. dlqr needs the discrete pair "
                          "A, B of the RK4 step.")
        import control
        lqr = _try(lambda: -np.asarray(control.lqr(r["Ac"], r["Bc"], r["Q"], r["R"])[0]))
        if lqr is not None and (close(K, lqr, rtol=1e-6) or close(K, -lqr, rtol=1e-6)):
            self.fail("K is the continuous-time LQR gain (control.lqr). The MPC is discrete: use the discrete-time LQR on A, B.")
        own = _try(_dlqr_gain, *(np.asarray(self.ns.get(n), float) for n in ("A", "B")), r["Q"], r["R"])
        if own is not None and (close(K, own, rtol=1e-6) or close(K, -own, rtol=1e-6)):
            self.fail("K is the LQR gain of your A, B, and those are wrong (see the test of A, B): fix them first.")
        self.fail("K differs from the discrete-time LQR gain of the RK4 pair (A, B) with the weights Q and R of "
                  "pendulum.config.mpc, in the convention u = K x. Check the weights and that K has shape (1, 2).")

    @weight(2)
    def test_5_terminal_cost(self):
        """terminal cost P of Proposition 1 (control.dlyap, with rho)"""
        r = self.ref
        self.not_delegated("P", ("terminal_ingredients",), "the terminal ingredients (kmpc.stability)")
        P = self.array("P", (2, 2))
        ing, rho, Q, R = r["ing"], r["rho"], r["Q"], r["R"]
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
        own = {n: self.ns.get(n) for n in ("A", "B", "K")}
        try:
            A_, B_, K_ = (np.asarray(own[n], float) for n in ("A", "B", "K"))
            mine = _try(_lyap, A_ + B_ @ K_, rho * (Q + K_.T @ R @ K_))
        except (TypeError, ValueError):
            mine = None
        if mine is not None and close(P, mine, rtol=1e-6) and not close(K_, K, rtol=1e-6):
            self.fail("P follows from your A, B, K, and those fail the tests above: fix them first.")
        if not close(P, P.T, atol=1e-9 * max(1.0, np.abs(P).max())):
            self.fail("P is not symmetric: the Lyapunov solution of a symmetric right-hand side is.")
        self.fail("P does not solve Proposition 1's equation A_cl' P A_cl + rho (Q + K'RK) - P = 0 with "
                  "A_cl = A + B K. Check rho, Q and R from pendulum.config.mpc.")

    @weight(1)
    def test_6_lyapunov_residual(self):
        """the Lyapunov residual A_cl' P A_cl + rho (Q + K'RK) - P, computed and ~ 0"""
        r = self.ref
        res = self.array("residual", (2, 2))
        A, B, K, P = (self.array(n, s) for n, s in (("A", (2, 2)), ("B", (2, 1)), ("K", (1, 2)), ("P", (2, 2))))
        A_cl = A + B @ K
        formula = A_cl.T @ P @ A_cl + r["rho"] * (r["Q"] + K.T @ r["R"] @ K) - P
        scale = max(1.0, np.abs(P).max())
        if not close(res, formula, atol=1e-9 * scale):
            self.fail("`residual` is not A_cl' P A_cl + rho (Q + K'RK) - P with A_cl = A + B K computed from your "
                      "own A, B, K, P. Write the formula out; it is the check that P is right.")
        if np.abs(formula).max() > 1e-8 * scale:  # a residual of the student's own A, B, K, P: upstream errors do not count here
            self.fail(f"your residual is {np.abs(formula).max():.2g}, not ~0: your P does not solve the Lyapunov "
                      "equation of your own closed loop A + B K; see the test of P.")


# what the public local check of a release verifies: each name's kind (and shape)
FORM = {"u_eq": ("array", (1,)), "Ac": ("array", (2, 2)), "Bc": ("array", (2, 1)), "A": ("array", (2, 2)),
        "B": ("array", (2, 1)), "K": ("array", (1, 2)), "P": ("array", (2, 2)), "residual": ("array", (2, 2))}
TESTS = E1Tests
