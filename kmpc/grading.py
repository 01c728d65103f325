"""A thin grader on unittest for the exercises (``exercises/``), in the manner of underactuated's.

Each exercise is a ``unittest.TestCase`` whose tests read the notebook's variables (``self.ns``);
a test's ``@weight`` is its points, ``@timeout`` its time limit in seconds. A failing test says
what is wrong and where to look. In a notebook::

    from kmpc.grading import check
    check("E1", globals())

prints points per test and the message of each failure; ``results=path`` also writes them as JSON
(what :func:`kmpc.course.grade` reads). The references are the package's own functions
(``kmpc.stability``, ``kmpc.knode``, ``kmpc.ensemble``, ``kmpc.mpc``), recomputed here.
"""
from __future__ import annotations

import contextlib
import functools
import json
import signal
import textwrap
import threading
import traceback
import unittest
from dataclasses import replace

import numpy as np

E1_THETA = 0.5          # rad: the equilibrium of E1, E4 and E5
E5_IPOPT_TOL = 1e-12    # IPOPT's tolerance in the reference formulation (kmpc.mpc.ReferenceNmpc)
E2_WIDTHS = (8, 16)     # the two KNODE models of E2
E2_SAMPLES, E2_SEED = 64, 2
E6_VARIANTS = ("all five", "without the widest", "three models")


# ----- the framework -----

def weight(points):
    """Points a test is worth."""
    def mark(f):
        f.weight = points
        return f
    return mark


def timeout(seconds):
    """Time limit of a test in seconds (enforced in the main thread)."""
    def mark(f):
        f.timeout = seconds
        return f
    return mark


class GradingTimeout(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds):
    """Raise :class:`GradingTimeout` in the main thread after ``seconds`` (no limit elsewhere)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGALRM"):
        yield
        return

    def handler(signum, frame):
        raise GradingTimeout(f"the test took longer than {seconds} s")
    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


class ExerciseTest(unittest.TestCase):
    """Base of the exercises' tests; ``self.ns`` is the notebook's namespace."""
    longMessage = False
    title = ""
    ns: dict = {}

    def get(self, name):
        if name not in self.ns:
            self.fail(f"`{name}` is not defined: run the cell that defines it (and every cell above it).")
        return self.ns[name]

    def array(self, name, shape, value=None):
        """``ns[name]`` as a float array of ``shape`` (or fail saying what it is instead)."""
        v = self.get(name) if value is None else value
        try:
            a = np.asarray(v.detach() if hasattr(v, "detach") else v, dtype=float)
        except (TypeError, ValueError):
            self.fail(f"`{name}` must be a numpy array of shape {shape}, got {type(v).__name__}.")
        if a.shape != tuple(shape):
            if a.size == int(np.prod(shape)) and a.shape != tuple(shape)[::-1]:
                return a.reshape(shape)
            self.fail(f"`{name}` has shape {a.shape}, expected {tuple(shape)}.")
        if not np.all(np.isfinite(a)):
            self.fail(f"`{name}` holds NaN or inf.")
        return a

    def function(self, name):
        f = self.get(name)
        if not callable(f):
            self.fail(f"`{name}` must be a function, got {type(f).__name__}.")
        return f


def close(a, b, rtol=0.0, atol=1e-9):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=rtol, atol=atol))


def test_names(cls):
    return sorted(n for n in dir(cls) if n.startswith("test_"))


class _Result(unittest.TestResult):
    def __init__(self):
        super().__init__()
        self.outcome = None

    def addFailure(self, test, err):
        self.outcome = ("fail", err)

    def addError(self, test, err):
        self.outcome = ("error", err)


def _error_message(err):
    exc_type, exc, tb = err
    if isinstance(exc, GradingTimeout):
        return f"{exc}: look for a loop that does far more work than asked."
    frames = [f for f in traceback.extract_tb(tb) if not f.filename.endswith(("grading.py", "unittest/case.py"))]
    where = f" (in `{frames[-1].name}`, line {frames[-1].lineno} of its cell)" if frames else ""
    return f"your code raised {exc_type.__name__}: {str(exc)[:300]}{where}."


def run_tests(exercise, namespace, only=None):
    """Run the tests of ``exercise`` (or those named in ``only``) on ``namespace``; one dict per test:
    ``name, title, points, max_points, message`` (message empty when the test passed)."""
    cls = EXERCISES[exercise]
    rows = []
    for name in test_names(cls):
        if only is not None and name not in only:
            continue
        method = getattr(cls, name)
        points, limit = getattr(method, "weight", 1), getattr(method, "timeout", 60)
        case = cls(name)
        case.ns = namespace
        res = _Result()
        with time_limit(limit):
            try:
                case.run(res)
            except GradingTimeout as err:  # raised between unittest's own steps
                res.outcome = ("error", (GradingTimeout, err, None))
        title = (method.__doc__ or name).strip().splitlines()[0]
        if res.outcome is None:
            rows.append(dict(name=name, title=title, points=points, max_points=points, message=""))
            continue
        kind, err = res.outcome
        msg = str(err[1]) if kind == "fail" else _error_message(err)
        rows.append(dict(name=name, title=title, points=0, max_points=points, message=msg))
    return rows


def format_table(exercise, rows, width=96):
    cls = EXERCISES[exercise]
    total, most = sum(r["points"] for r in rows), sum(r["max_points"] for r in rows)
    w = max([len(r["title"]) for r in rows] + [20]) + 3
    rule = "-" * (w + 12)
    lines = [f"{exercise} · {cls.title}", f"{'test':<{w}} {'points':>8}", rule]
    for i, r in enumerate(rows, 1):
        mark = "ok" if r["points"] == r["max_points"] else "--"
        lines.append(f"{f'{i} ' + r['title']:<{w}} {r['points']:>3g} / {r['max_points']:<3g} {mark}")
        if r["message"]:
            lines += textwrap.wrap(r["message"], width, initial_indent="    ", subsequent_indent="    ")
    lines += [rule, f"{'total':<{w}} {total:>3g} / {most:g}"]
    return "\n".join(lines)


def check(exercise, namespace, results=None, quiet=False):
    """Grade ``exercise`` (``'E1'`` ... ``'E6'``) on a notebook's ``globals()``: print the table (unless
    ``quiet``) and write the rows to ``results`` (a JSON path) if given. Returns nothing, so that a
    notebook's check cell shows the table only; :func:`run_tests` returns the rows."""
    if exercise not in EXERCISES:
        raise ValueError(f"unknown exercise {exercise!r}: choose one of {sorted(EXERCISES)}")
    rows = run_tests(exercise, namespace)
    if not quiet:
        print(format_table(exercise, rows))
    if results is not None:
        with open(results, "w", encoding="utf-8") as fh:
            json.dump(dict(exercise=exercise, tests=rows), fh, indent=1)


def max_points():
    """``{exercise: points}``."""
    return {ex: sum(getattr(getattr(cls, n), "weight", 1) for n in test_names(cls)) for ex, cls in EXERCISES.items()}


def zero_results(exercise, message):
    """Rows of zero points for every test of ``exercise``, each with ``message``."""
    cls = EXERCISES[exercise]
    return [dict(name=n, title=(getattr(cls, n).__doc__ or n).strip().splitlines()[0], points=0,
                 max_points=getattr(getattr(cls, n), "weight", 1), message=message) for n in test_names(cls)]


# ----- references (the package's functions), cached per process -----

@functools.lru_cache(maxsize=None)
def pendulum():
    from .systems import make_system
    return make_system("pendulum")


@functools.lru_cache(maxsize=None)
def nominal_reference(theta=E1_THETA):
    """The nominal model's equilibrium at ``theta``, its Jacobians and terminal ingredients."""
    import casadi as ca

    from .mpc import PredictionModel
    from .stability import linearise, model_equilibrium, terminal_ingredients

    p = pendulum()
    c = p.config.mpc
    model = PredictionModel("nominal", "nominal")
    x_eq, u_eq = model_equilibrium(p, model, np.array([theta, 0.0]))
    A, B = linearise(p, model, x_eq, u_eq)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    J = ca.Function("J", [x, u], [ca.jacobian(p.f(x, u), x), ca.jacobian(p.f(x, u), u)])
    Ac, Bc = (np.array(m) for m in J(x_eq, u_eq))
    return dict(model=model, x_eq=x_eq, u_eq=u_eq, A=A, B=B, Ac=Ac, Bc=Bc,
                ing=terminal_ingredients(A, B, c.Q, c.R, c.rho), Q=c.Q, R=c.R, rho=c.rho)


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


# ----- E1: terminal ingredients (Proposition 1) -----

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
            self.fail("Ac[1, 0] is its value at theta = 0. Differentiate 3 g sin(theta) / (2 l) at theta_eq: "
                      "3 g cos(theta_eq) / (2 l).")
        if not close(Ac, r["Ac"]):
            self.fail("Ac is not df/dx at (x_eq, u_eq). Write xdot = [theta_dot, 3 g sin(theta)/(2l) + "
                      "3 tau/(m l^2)] and differentiate each row with respect to theta and theta_dot.")
        self.fail("Bc is not df/du: the torque enters only theta_ddot, with the factor 3 / (m l^2) of the "
                  "nominal mass.")

    @weight(2)
    def test_3_discrete_jacobians(self):
        """discrete A, B: Jacobians of one RK4 step of the MPC (kmpc.stability.linearise)"""
        r, dt = self.ref, pendulum().mpc_dt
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
        K = self.array("K", (1, 2))
        Kr = r["ing"].K
        if not K.any():
            self.fail("K is still zero: compute it from control.dlqr(A, B, Q, R) in the paper's sign convention.")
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
            self.fail("K is the continuous-time LQR gain (control.lqr). The MPC is discrete: use control.dlqr(A, B, Q, R).")
        own = _try(_dlqr_gain, *(np.asarray(self.ns.get(n), float) for n in ("A", "B")), r["Q"], r["R"])
        if own is not None and (close(K, own, rtol=1e-6) or close(K, -own, rtol=1e-6)):
            self.fail("K is the LQR gain of your A, B, and those are wrong (see the test of A, B): fix them first.")
        self.fail("K differs from -K_pc of control.dlqr(A, B, Q, R) with Q = pendulum.config.mpc.Q and "
                  "R = pendulum.config.mpc.R. Check the weights and that K has shape (1, 2).")

    @weight(2)
    def test_5_terminal_cost(self):
        """terminal cost P of Proposition 1 (control.dlyap, with rho)"""
        r = self.ref
        P = self.array("P", (2, 2))
        ing, rho, Q, R = r["ing"], r["rho"], r["Q"], r["R"]
        if not P.any():
            self.fail("P is still zero: solve Proposition 1's Lyapunov equation with control.dlyap.")
        if close(P, ing.P, rtol=1e-6, atol=1e-9):
            return
        if close(P, ing.P / rho, rtol=1e-6):
            self.fail("rho is left out: your P solves A_cl' P A_cl + Q + K'RK - P = 0 (which is also dlqr's Riccati "
                      "solution S). Proposition 1 scales the right-hand side by rho = 1.1 > 1: "
                      "control.dlyap(A_cl.T, rho * (Q + K.T @ R @ K)).")
        K = ing.K
        M = rho * (Q + K.T @ R @ K)
        no_t = _try(lambda: np.asarray(__import__("control").dlyap(ing.A_cl, M)))
        if no_t is not None and close(P, no_t, rtol=1e-6):
            self.fail("P solves A_cl P A_cl' - P + M = 0. control.dlyap(A, Q) solves A X A' - X + Q = 0, so for the "
                      "paper's A_cl' P A_cl + rho (Q + K'RK) - P = 0 pass A_cl.T: control.dlyap(A_cl.T, ...).")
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
        self.fail("P differs from control.dlyap(A_cl.T, rho * (Q + K.T @ R @ K)) with A_cl = A + B K. Check rho, "
                  "Q and R from pendulum.config.mpc.")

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
        if np.abs(formula).max() > 1e-8 * scale or not close(P, r["ing"].P, rtol=1e-6):
            self.fail(f"your residual is {np.abs(formula).max():.2g}, not ~0 (or P is not the reference): P does "
                      "not solve the Lyapunov equation of the RK4 model's LQR loop; see the tests above.")


# ----- E2: the KNODE one-step prediction, the loss, one Adam step -----

@functools.lru_cache(maxsize=None)
def e2_problem():
    """The data of E2: ``(x, u, x_next)`` numpy, ``E2_SAMPLES`` true-plant transitions."""
    from .course import transitions
    return transitions(pendulum(), E2_SAMPLES, E2_SEED)


def e2_fresh_ensemble():
    from .knode import make_ensemble
    x, u, _ = e2_problem()
    return make_ensemble(pendulum(), E2_WIDTHS, 0, x, u)


@functools.lru_cache(maxsize=None)
def e2_reference():
    """Gradients of the summed per-model loss at the initial ensemble; the parameters after one and two
    Adam steps (and after one step at Adam's default learning rate)."""
    import torch

    from .knode import one_step

    p = pendulum()
    X, U, Y = (torch.as_tensor(a) for a in e2_problem())
    cfg = p.config.training
    out = {}
    for key, lr, steps in (("ref", cfg.lr, 2), ("default_lr", 1e-3, 1)):
        ens = e2_fresh_ensemble()
        if key == "ref":
            out["initial"] = {n: q.detach().clone() for n, q in ens.named_parameters()}
        opt = torch.optim.Adam(ens.parameters(), lr=lr, weight_decay=cfg.weight_decay)
        for s in range(steps):
            loss = ((one_step(p, ens, X, U, p.dt) - Y) ** 2).sum(-1).mean(-1)
            opt.zero_grad()
            loss.sum().backward()
            if s == 0 and key == "ref":
                out["grads"] = {n: q.grad.detach().clone() for n, q in ens.named_parameters()}
            opt.step()
            out[f"{key}_{s + 1}"] = {n: q.detach().clone() for n, q in ens.named_parameters()}
    return out


def _as_tensor_dict(d, names):
    import torch

    if isinstance(d, dict):
        return {n: torch.as_tensor(d[n]).double() for n in names if n in d}
    if isinstance(d, (list, tuple)) and len(d) == len(names):
        return {n: torch.as_tensor(g).double() for n, g in zip(names, d)}
    return {}


def _same(d1, d2, atol=1e-10):
    return set(d1) == set(d2) and all(d1[n].shape == d2[n].shape and bool((d1[n] - d2[n]).abs().max() <= atol)
                                      for n in d1)


class E2Tests(ExerciseTest):
    title = "KNODE: the RK4 one-step prediction, the paper's loss and one Adam step (Sec. 3)"

    def _inputs(self, batch=16, seed=11):
        import torch
        rng = np.random.default_rng(seed)
        x = torch.as_tensor(rng.uniform(-1, 1, (batch, 2)) * [1.0, 3.0])
        u = torch.as_tensor(rng.uniform(-8, 8, (batch, 1)))
        return x, u

    def _tensor(self, name, value, shape):
        import torch
        if not isinstance(value, torch.Tensor):
            self.fail(f"`{name}` must return a torch tensor (to back-propagate through it), got {type(value).__name__}.")
        if tuple(value.shape) != tuple(shape):
            self.fail(f"`{name}` returned shape {tuple(value.shape)}, expected {tuple(shape)}.")
        return value.detach()

    @weight(1)
    def test_1_right_hand_side(self):
        """knode_rhs: nominal dynamics plus the residual of every model"""
        import torch
        p, ens, f = pendulum(), e2_fresh_ensemble(), self.function("knode_rhs")
        x, u = self._inputs(5)
        X = x.expand(ens.L, *x.shape) + 0.1 * torch.arange(ens.L, dtype=x.dtype)[:, None, None]
        got = self._tensor("knode_rhs", f(p, ens, X, u), (ens.L, 5, 2))
        with torch.no_grad():
            nominal, resid = p.f(X, u), ens.residual(X, u)
        if torch.allclose(got, nominal + resid, atol=1e-12, rtol=0):
            return
        if torch.allclose(got, resid, atol=1e-12, rtol=0):
            self.fail("knode_rhs returns the residual alone. A KNODE is the nominal physics plus the learned "
                      "residual: system.f(x, u) + ens.residual(x, u).")
        if torch.allclose(got, nominal, atol=1e-12, rtol=0):
            self.fail("knode_rhs returns the nominal model alone: add ens.residual(x, u), the learned part.")
        self.fail("knode_rhs differs from system.f(x, u) + ens.residual(x, u) on states of shape (L, B, nx); "
                  "evaluate the residual at the x it is given (each model at its own state).")

    @weight(2)
    def test_2_one_step(self):
        """knode_one_step: one RK4 step of f_hat + d_theta, as kmpc.knode.one_step (1e-10)"""
        import torch

        from .knode import nominal_one_step, one_step
        p, ens, f = pendulum(), e2_fresh_ensemble(), self.function("knode_one_step")
        x, u = self._inputs()
        dt = p.dt
        out = f(p, ens, x, u, dt)
        import torch as _t
        if isinstance(out, _t.Tensor) and tuple(out.shape) == tuple(x.shape):
            self.fail("knode_one_step returned one prediction (B, nx); return one per model, (L, B, nx): start "
                      "RK4 from x.expand(ens.L, *x.shape).")
        got = self._tensor("knode_one_step", out, (ens.L, *x.shape))
        with torch.no_grad():
            ref = one_step(p, ens, x, u, dt)
            resid = ens.residual(x, u)
            nominal = nominal_one_step(p, x, u, dt)
            X = x.expand(ens.L, *x.shape)
            rhs = lambda Z: p.f(Z, u) + ens.residual(Z, u)
            euler = X + dt * rhs(X)
            k1 = rhs(X)
            k2 = rhs(X + dt / 2 * k1)
            k3 = rhs(X + dt / 2 * k2)
            classical = X + dt / 6 * (k1 + 2 * k2 + 2 * k3 + rhs(X + dt * k3))
        if torch.allclose(got, ref, atol=1e-10, rtol=0):
            return
        if torch.allclose(got, nominal + dt * resid, atol=1e-9, rtol=0) or \
                torch.allclose(got, nominal + resid, atol=1e-9, rtol=0):
            self.fail("the residual is added after the step (nominal RK4 step + dt * d(x, u)). In a KNODE the "
                      "residual is part of the vector field: every RK4 stage evaluates f = f_hat + d_theta, "
                      "k1 = f(x), k2 = f(x + h k1 / 3), ...")
        if torch.allclose(got, classical, atol=1e-12, rtol=0):
            self.fail("this is the classical RK4 (stages at h/2, weights 1, 2, 2, 1 over 6). torchdiffeq's 'rk4', "
                      "which kmpc.knode.one_step and the paper's training use, is Kutta's 3/8 rule: stages at h/3 "
                      "and 2h/3, weights 1, 3, 3, 1 over 8. Both are fourth order; here they differ by ~1e-9.")
        if torch.allclose(got, euler, atol=1e-9, rtol=0):
            self.fail("this is a forward Euler step, x + h (f_hat + d). The paper integrates with torchdiffeq's RK4: "
                      "four stages k1..k4 and x + h/8 (k1 + 3 k2 + 3 k3 + k4).")
        self.fail(f"knode_one_step differs from kmpc.knode.one_step by {float((got - ref).abs().max()):.2g}. "
                  "Check the 3/8 rule's stage points (x + h k1/3, x + h (k2 - k1/3), x + h (k1 - k2 + k3)), "
                  "the weights 1, 3, 3, 1 over 8, and that u is held over the step.")

    @weight(1)
    def test_3_loss(self):
        """one_step_loss: per model, mean over samples of the squared error norm"""
        import torch
        f = self.function("one_step_loss")
        rng = np.random.default_rng(3)
        pred, target = torch.as_tensor(rng.normal(size=(2, 10, 2))), torch.as_tensor(rng.normal(size=(10, 2)))
        out = f(pred, target)
        ref = ((pred - target) ** 2).sum(-1).mean(-1)
        if isinstance(out, torch.Tensor) and out.dim() == 0:
            self.fail("one_step_loss returned one number; return one loss per model, shape (L,) (the models "
                      "are trained side by side; the batch loss is their sum).")
        got = self._tensor("one_step_loss", out, (2,))
        if torch.allclose(got, ref, atol=1e-12, rtol=0):
            return
        if torch.allclose(got, ref / 2, atol=1e-12, rtol=0):
            self.fail("your loss is the mean over the state components too (half the reference for nx = 2). The "
                      "paper's loss is the squared norm ||x_hat - x||^2, summed over the states, averaged over "
                      "the samples: ((pred - target) ** 2).sum(-1).mean(-1).")
        if torch.allclose(got, ref * 10, atol=1e-10, rtol=0):
            self.fail("your loss is summed over the samples; the paper averages it (1/(M-1) over the M-1 pairs).")
        if torch.allclose(got, ref * 10 / 9, atol=1e-12, rtol=0):
            self.fail("you divided by M - 1 with M the number of rows. The paper's 1/(M-1) counts the M-1 pairs of "
                      "a trajectory of M samples; here each row already is a pair, so take the mean over rows.")
        if torch.allclose(got, ref.sqrt(), atol=1e-12, rtol=0):
            self.fail("this is a root mean square; the loss is the mean of the squared norms (no square root).")
        self.fail("one_step_loss differs from ((pred - target) ** 2).sum(-1).mean(-1).")

    @weight(2)
    def test_4_gradients(self):
        """grads: the loss gradients of every parameter at the initial ensemble (1e-10)"""
        ref = e2_reference()["grads"]
        got = _as_tensor_dict(self.get("grads"), list(ref))
        if not got:
            self.fail("`grads` is empty. After loss.sum().backward() (and before opt.step()), store "
                      "{name: p.grad.clone() for name, p in ens.named_parameters()}.")
        if set(got) != set(ref):
            self.fail(f"`grads` has the keys {sorted(got)}; expected {sorted(ref)} (ens.named_parameters()).")
        if _same(got, ref):
            return
        L = len(E2_WIDTHS)
        if _same(got, {n: g / L for n, g in ref.items()}):
            self.fail(f"the gradients are 1/{L} of the reference: you back-propagated the mean over the models. "
                      "The batch loss is the sum of the L models' losses, so each model gets exactly its own gradient.")
        if _same(got, {n: g / 2 for n, g in ref.items()}):
            self.fail("the gradients are half the reference: the loss averages over the state components too "
                      "(see the loss test).")
        if all(bool((g == 0).all()) for g in got.values()):
            self.fail("every gradient is zero: store them after backward() and before opt.zero_grad() is called "
                      "again, or your prediction does not depend on the parameters.")
        self.fail("the gradients differ from those of kmpc.knode.one_step with the paper's loss at the initial "
                  "ensemble: take them from the first backward(), before any optimiser step.")

    @weight(2)
    def test_5_adam_step(self):
        """ens after exactly one Adam step with the paper's lr and weight decay"""
        from .knode import KnodeEnsemble
        r = e2_reference()
        ens = self.get("ens")
        if not isinstance(ens, KnodeEnsemble) or ens.widths != E2_WIDTHS:
            self.fail(f"`ens` must be the ensemble of widths {E2_WIDTHS} built in the set-up cell.")
        got = {n: q.detach() for n, q in ens.named_parameters()}
        if _same(got, r["ref_1"]):
            return
        if _same(got, r["initial"]):
            self.fail("`ens` still has its initial weights: call opt.step() after loss.sum().backward().")
        if _same(got, r["ref_2"]):
            self.fail("`ens` has taken two Adam steps: the cell ran twice. Restart the kernel and run all cells "
                      "from the top.")
        if _same(got, r["default_lr_1"]):
            self.fail("this is Adam's default learning rate 1e-3; the paper's is pendulum.config.training.lr "
                      "(2e-2), with weight decay pendulum.config.training.weight_decay.")
        self.fail("the weights after the step differ from one step of torch.optim.Adam(ens.parameters(), "
                  "lr=cfg.lr, weight_decay=cfg.weight_decay) on the summed per-model loss.")


# ----- E3: ensemble weights -----

def e3_grams():
    """Two Gram matrices: ``G1`` with a positive affine solution, ``G2`` whose affine solution has a
    negative weight (so the simplex constraint is active)."""
    G1 = np.array([[2.0, 0.3, 0.1], [0.3, 1.0, 0.2], [0.1, 0.2, 1.5]]) * 1e-4
    G2 = np.array([[1.0, 0.9, 0.3], [0.9, 1.2, 0.5], [0.3, 0.5, 0.6]]) * 1e-4
    return G1, G2


def _synthetic_predictions():
    rng = np.random.default_rng(5)
    target = rng.normal(size=(40, 2))
    common = rng.normal(size=(40, 2)) * 0.05
    pred = target[None] + common[None] + rng.normal(size=(3, 40, 2)) * np.array([0.02, 0.05, 0.1])[:, None, None]
    return pred, target


class E3Tests(ExerciseTest):
    title = "Ensemble weights: the hold-out Gram matrix, the KKT solution, the simplex (Sec. 3, eq. nnls)"

    @weight(2)
    def test_1_gram(self):
        """gram_matrix: G from the hold-out errors, as kmpc.ensemble.gram"""
        from .ensemble import gram
        f = self.function("gram_matrix")
        pred, target = _synthetic_predictions()
        L, M, nx = pred.shape
        got = np.asarray(f(pred, target), float)
        ref = gram(pred, target)
        if got.shape == (M, M):
            self.fail(f"G has shape {got.shape}: it is indexed by models, (L, L) = ({L}, {L}); "
                      "G_jl = mean over samples of e_j . e_l.")
        self.array("gram_matrix(pred, target)", (L, L), got)
        if close(got, ref, rtol=1e-10, atol=0):
            return
        for factor, msg in ((M / (M - 1), "you divided by M - 1 with M the number of hold-out pairs. The paper's "
                             "1/(M_v - 1) counts the M_v - 1 predictions of M_v samples; here every row is a "
                             "prediction, so G is the mean over rows (divide by M)."),
                            (1 / nx, "you divided by the number of state components too: G_jl = (1/M) sum_i "
                             "e_ij . e_il, the dot product summed over the states, averaged over the samples."),
                            (M, "G is not normalised: divide the sum over samples by M (the objective is a mean).")):
            if close(got, ref * factor, rtol=1e-10, atol=0):
                self.fail(msg)
        raw = np.einsum("jmk,lmk->jl", pred, pred) / M
        if close(got, raw, rtol=1e-8, atol=0):
            self.fail("G is built from the predictions; it must be built from the errors e_ij = x_hat_ij - x_i "
                      "(subtract the target). With sum alpha = 1, the objective is alpha' G alpha only for errors.")
        self.fail("G differs from kmpc.ensemble.gram: G_jl = (1/M) sum_i (x_hat_ij - x_i) . (x_hat_il - x_i).")

    def _weights(self, name, G):
        f = self.function(name)
        a = np.asarray(f(G), float).ravel()
        return self.array(f"{name}(G)", (G.shape[0],), a)

    @weight(2)
    def test_2_kkt(self):
        """kkt_weights: min alpha' G alpha subject to sum alpha = 1, exactly"""
        from .ensemble import exact_weights
        for G in e3_grams():
            a, ref = self._weights("kkt_weights", G), exact_weights(G, simplex=False)
            if close(a, ref, atol=1e-9):
                continue
            if abs(a.sum() - 1) > 1e-9:
                self.fail(f"your weights sum to {a.sum():.6g}, not 1: the constraint is dropped (without it the "
                          "minimiser of alpha' G alpha is alpha = 0). Solve the KKT system [[2G, 1], [1', 0]] "
                          "[alpha; lambda] = [0; 1].")
            if close(a, np.full(len(a), 1 / len(a))):
                self.fail("these are the Equal weights; the KKT system gives the best sum-to-one weights for G.")
            inv = (1 / np.diag(G)) / (1 / np.diag(G)).sum()
            if close(a, inv, atol=1e-9):
                self.fail("these are inverse-MSE weights, 1/G_jj normalised: they ignore the cross terms G_jl, "
                          "i.e. that the models' errors are correlated. Use the whole G in the KKT system.")
            self.fail("the weights sum to one but do not minimise alpha' G alpha: check the KKT system "
                      "(stationarity 2 G alpha + lambda 1 = 0).")

    @weight(2)
    def test_3_simplex(self):
        """simplex_weights: the same problem with alpha >= 0 (kmpc.ensemble.exact_weights)"""
        from .ensemble import exact_weights, objective
        G1, G2 = e3_grams()
        for G in (G1, G2):
            a, ref = self._weights("simplex_weights", G), exact_weights(G, simplex=True)
            if close(a, ref, atol=1e-9):
                continue
            if np.any(a < -1e-12):
                self.fail("a weight is negative: that is the affine (sum-to-one) solution. The simplex case adds "
                          "alpha >= 0.")
            if abs(a.sum() - 1) > 1e-9:
                self.fail(f"your weights sum to {a.sum():.6g}, not 1.")
            aff = exact_weights(G, simplex=False)
            clipped = np.clip(aff, 0, None) / np.clip(aff, 0, None).sum()
            if close(a, clipped, atol=1e-9):
                self.fail("clipping the negative weights of the affine solution and renormalising is feasible but "
                          "not optimal. Solve the KKT system on each support set (the models allowed non-zero "
                          "weights) and keep the best one whose weights are all >= 0.")
            self.fail(f"a feasible point, but objective {objective(G, a):.4g} > the optimum {objective(G, ref):.4g}: "
                      "try every support set (2^L - 1 of them for L models).")

    @weight(1)
    def test_4_notebook(self):
        """G, alpha_affine, alpha_simplex of the notebook's small ensemble"""
        from .ensemble import exact_weights, gram
        pred, target = np.asarray(self.get("pred"), float), np.asarray(self.get("target"), float)
        L = pred.shape[0]
        G = self.array("G", (L, L))
        if not close(G, gram(pred, target), rtol=1e-10, atol=0):
            self.fail("`G` is not the Gram matrix of the notebook's hold-out predictions: G = gram_matrix(pred, target).")
        for name, simplex in (("alpha_affine", False), ("alpha_simplex", True)):
            a = self.array(name, (L,))
            if not close(a, exact_weights(G, simplex), atol=1e-9):
                self.fail(f"`{name}` is not the {'simplex' if simplex else 'affine'} optimum for the notebook's G.")


# ----- E4: the terminal set, conditions (d) and (e), the largest gamma -----

def reference_margins(F, x_eq, u_eq, ing, gamma, E, rho_in_p=1.0, rho_in_q=1.0, k_sign=1.0, offsets=True,
                      d_at_start=False):
    """Margins of (d) ``p(e+) - gamma`` and (e) ``p(e+) - p(e) + q(e, Ke)`` (both <= 0 when they hold) on
    error samples ``E (n, nx)``, as in :func:`kmpc.stability.check_conditions`; the keyword arguments
    build the typical mistakes."""
    P, Q, R = ing.P * rho_in_p, ing.Q, ing.R
    V = k_sign * E @ ing.K.T
    if offsets:
        En = F(x_eq + E, u_eq + V) - x_eq
    else:
        En = F(E, V)
    p = lambda e: np.einsum("bi,ij,bj->b", e, P, e)
    q = np.einsum("bi,ij,bj->b", E, Q, E) + np.einsum("bi,ij,bj->b", V, R, V)
    d = (p(E) if d_at_start else p(En)) - gamma
    return d, p(En) - p(E) + rho_in_q * q


def bisection(holds, lo, hi, iters, log=True):
    """The bisection of :func:`kmpc.stability.largest_gamma` on a predicate (``log=False``: linear midpoints)."""
    if not holds(lo):
        return 0.0
    if holds(hi):
        return hi
    for _ in range(iters):
        mid = np.sqrt(lo * hi) if log else 0.5 * (lo + hi)
        lo, hi = (mid, hi) if holds(mid) else (lo, mid)
    return lo


class E4Tests(ExerciseTest):
    title = "Theorem 1 on samples: the terminal set, conditions (d) and (e), the largest gamma (Sec. 4.1)"

    @weight(2)
    def test_1_sampler(self):
        """sample_terminal_set: n points filling the ellipsoid e'Pe <= gamma"""
        r = nominal_reference()
        P, gamma, n = r["ing"].P, 0.01, 2000
        f = self.function("sample_terminal_set")
        E = self.array("sample_terminal_set(P, gamma, n, rng)", (n, 2), f(P, gamma, n, np.random.default_rng(0)))
        ratio = np.einsum("bi,ij,bj->b", E, P, E) / gamma
        rho = r["rho"]
        if ratio.max() > 1 + 1e-9:
            Lc = np.linalg.cholesky(P)
            Z = E / np.sqrt(gamma)
            if np.all(np.einsum("bi,bi->b", *(2 * [np.linalg.solve(Lc, Z.T).T])) <= 1 + 1e-9):
                self.fail(f"{np.mean(ratio > 1 + 1e-9):.0%} of your samples lie outside the ellipsoid: you mapped the "
                          "unit ball with the Cholesky factor L of P = L L'. Points e = sqrt(gamma) L^{-T} z with "
                          "|z| <= 1 satisfy e'Pe = gamma |z|^2 <= gamma.")
            self.fail(f"{np.mean(ratio > 1 + 1e-9):.0%} of your samples lie outside {{e : e'Pe <= gamma}} (largest "
                      f"e'Pe / gamma = {ratio.max():.3g}). Draw z in the unit ball and map it through P's "
                      "Cholesky factor: e = sqrt(gamma) L^{-T} z.")
        if abs(ratio.max() - 1 / rho) < 0.02:
            self.fail("your samples fill {e : rho e'Pe <= gamma}: the P of Proposition 1 already contains rho (it "
                      "solves the Lyapunov equation with rho (Q + K'RK)); the terminal set is {e'Pe <= gamma}.")
        if ratio.max() < 0.98:
            self.fail(f"no sample reaches the boundary (largest e'Pe / gamma = {ratio.max():.3g}). The worst case of "
                      "(d) sits on the boundary: put some samples on it (radius 1).")
        if np.mean(ratio < 0.9) < 0.2:
            self.fail("almost every sample sits on the boundary; X_f is the whole ellipsoid: draw the radius as "
                      "U^(1/nx) for a uniform fill.")
        lam, vecs = np.linalg.eigh(P)
        reach = np.abs(E @ vecs).max(0) / np.sqrt(gamma / lam)
        if reach.min() < 0.9:
            self.fail(f"the samples do not reach the ends of the ellipsoid's axes (they reach {reach.min():.0%} of the "
                      "long one): draw directions uniformly on the sphere, then map them through P.")

    @weight(2)
    def test_2_margins(self):
        """condition_margins: the margins of (d) and (e) on given samples"""
        from .stability import sample_sublevel_set
        r = nominal_reference()
        ing, gamma = r["ing"], 0.05
        F = r["model"].discrete_numpy(pendulum(), pendulum().mpc_dt)
        E = sample_sublevel_set(ing.P, gamma, 200, np.random.default_rng(4))
        f = self.function("condition_margins")
        out = f(F, r["x_eq"], r["u_eq"], ing, gamma, E)
        if not (isinstance(out, (tuple, list)) and len(out) == 2):
            self.fail("condition_margins must return two arrays, (d_margin, e_margin).")
        d = self.array("d_margin", (200,), np.asarray(out[0], float).ravel())
        e = self.array("e_margin", (200,), np.asarray(out[1], float).ravel())
        ref = reference_margins(F, r["x_eq"], r["u_eq"], ing, gamma, E)
        scale = max(1e-12, np.abs(ref[1]).max())
        d_ok, e_ok = close(d, ref[0], atol=1e-12), close(e, ref[1], atol=1e-9 * scale)
        if d_ok and e_ok:
            return
        rho = r["rho"]
        mistakes = [
            (dict(rho_in_p=rho), "you used rho P for the terminal cost p(e). P from Proposition 1 already contains "
             "rho: p(e) = e'Pe and X_f = {e'Pe <= gamma}."),
            (dict(rho_in_q=rho), "(e) has rho times the stage cost. rho is inside P already; (e) is "
             "p(e+) - p(e) + q(e, Ke) <= 0 with the plain stage cost q."),
            (dict(k_sign=-1.0), "the local law has the wrong sign: in the paper's convention it is v = K e "
             "(ing.K), u = u_eq + K e."),
            (dict(offsets=False), "the model is stepped from the error e instead of the state: the next state is "
             "F(x_eq + e, u_eq + K e), and the next error that minus x_eq."),
            (dict(d_at_start=True), "(d) is checked at the sample itself. Invariance means the next error stays "
             "inside: p(e+) <= gamma with e+ = F(x_eq + e, u_eq + K e) - x_eq."),
        ]
        for kw, msg in mistakes:
            cand = reference_margins(F, r["x_eq"], r["u_eq"], ing, gamma, E, **kw)
            if (close(d, cand[0], atol=1e-12) and not d_ok) or (close(e, cand[1], atol=1e-9 * scale) and not e_ok):
                self.fail(msg)
        which = "(d)" if not d_ok else "(e)"
        self.fail(f"the margins of {which} differ from kmpc.stability.check_conditions': d = p(e+) - gamma, "
                  "e = p(e+) - p(e) + e'Qe + v'Rv with v = K e and e+ = F(x_eq + e, u_eq + v) - x_eq.")

    @weight(2)
    def test_3_bisection(self):
        """largest_gamma_bisection: bisection in log scale on a predicate"""
        f = self.function("largest_gamma_bisection")
        lo, hi = 1e-8, 1e4
        # few iterations leave a wide bracket, so returning its failing end shows
        for threshold, iters in ((0.37, 30), (3e-6, 30), (250.0, 30), (0.37, 8)):
            holds = lambda g, t=threshold: g <= t
            got = float(f(holds, lo, hi, iters))
            ref = bisection(holds, lo, hi, iters)
            if abs(got - ref) <= 1e-3 * ref:
                continue
            if not holds(got):
                self.fail(f"for conditions that hold up to gamma = {threshold:g} you return {got:.4g}, where they fail. "
                          "Keep lo as the last gamma that passed and return it, not the midpoint or hi.")
            if abs(got - bisection(holds, lo, hi, iters, log=False)) <= 1e-3 * max(got, 1e-12):
                self.fail(f"linear midpoints: for a threshold of {threshold:g} in [1e-8, 1e4] the bracket shrinks "
                          "by halves of 1e4 and never resolves small gammas. Bisect in log scale, "
                          "mid = sqrt(lo * hi).")
            self.fail(f"for conditions that hold up to gamma = {threshold:g} you return {got:.4g}; expected about "
                      f"{ref:.4g} after {iters} log-scale bisection steps in [{lo:g}, {hi:g}].")
        iters = 30
        if float(f(lambda g: True, lo, hi, iters)) != hi:
            self.fail("when the conditions hold at hi already, return hi (the search range is exhausted).")
        if float(f(lambda g: False, lo, hi, iters)) != 0.0:
            self.fail("when the conditions fail at lo already, return 0 (no admissible gamma in the range).")

    @weight(1)
    @timeout(120)
    def test_4_gamma_max(self):
        """gamma_max of the notebook's learned model, near kmpc.stability.largest_gamma"""
        from .stability import largest_gamma
        g = float(self.get("gamma_max"))
        ref = largest_gamma(pendulum(), self.get("model"), np.asarray(self.get("x_eq")),
                            np.asarray(self.get("u_eq")), self.get("ing"), ("d", "e"), n=4000, seed=0)
        if abs(g - ref) <= 0.1 * ref:
            return
        self.fail(f"gamma_max = {g:.4g} is more than 10 % away from what kmpc.stability.largest_gamma finds for (d) "
                  "and (e) on 4000 samples of the same model. Check the sampler and the margins (tests 1 and 2), and that "
                  "holds(gamma) draws fresh samples of X_f for each gamma.")


# ----- E5: the paper's NMPC in CasADi Opti -----

def opti_nmpc(F, config, u_min, u_max, mistake=None):
    """The NMPC of :class:`kmpc.mpc.ReferenceNmpc` as a function ``solve(x0, x_ref, u_ref, P) -> (u0, X, U)``;
    ``mistake`` builds a typical wrong variant: ``'no_u_ref'``, ``'terminal_index'``, ``'no_bounds'``,
    ``'no_terminal_set'``."""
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
E5_CASES = ((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (1, 3))


@functools.lru_cache(maxsize=None)
def e5_cases():
    """The configs (the paper's and one with R = 1e-2, where a forgotten u_ref shows), the step function
    of the nominal model, the references and ReferenceNmpc's first input for every case of E5_CASES."""
    from .mpc import ReferenceNmpc
    p, r = pendulum(), nominal_reference()
    cfg = p.config.mpc
    configs = (cfg, replace(cfg, R=np.diag([1e-2])))
    F = r["model"].step_function(p, p.mpc_dt)
    x_ref, u_ref = np.tile(r["x_eq"], (cfg.N + 1, 1)), np.tile(r["u_eq"], (cfg.N, 1))
    nmpcs = [ReferenceNmpc(p, r["model"], c) for c in configs]
    ref = []
    for ci, si in E5_CASES:
        nmpcs[ci].reset()
        ref.append(nmpcs[ci].solve(np.array(E5_STATES[si]), x_ref, u_ref, r["ing"].P)[0][0])
    return dict(configs=configs, F=F, x_ref=x_ref, u_ref=u_ref, P=r["ing"].P, ref=np.array(ref))


def e5_first_inputs(builder, case):
    """First inputs of ``builder``'s NMPC on E5_CASES (not clipped: a missing bound must show)."""
    p = pendulum()
    solvers = [builder(case["F"], c, p.u_min, p.u_max) for c in case["configs"]]
    out = []
    for ci, si in E5_CASES:
        u0 = solvers[ci](np.array(E5_STATES[si]), case["x_ref"], case["u_ref"], case["P"])[0]
        out.append(float(np.ravel(np.asarray(u0, float))[0]))
    return np.array(out)


class E5Tests(ExerciseTest):
    title = "The paper's NMPC in CasADi Opti, and one closed loop (Sec. 4, eq. ftocp_knode_ensemble)"

    @weight(3)
    @timeout(180)
    def test_1_first_input(self):
        """the first input equals kmpc.mpc.ReferenceNmpc's within 1e-6 on given states"""
        case = e5_cases()
        got = e5_first_inputs(self.function("build_nmpc"), case)
        err = np.abs(got - case["ref"])
        if err.max() <= 1e-6:
            return
        messages = {
            "no_u_ref": "the input cost penalises u, not v = u - u_ref: the MPC works in error coordinates about "
                        "the equilibrium, so the stage cost is e'Qe + (u - u_ref)'R(u - u_ref); otherwise it "
                        "pulls the torque towards 0, away from what holds the pendulum.",
            "terminal_index": "the terminal cost sits on the wrong index: X has N + 1 columns, x_0 ... x_N, and the "
                              "terminal cost and set act on x_N = X[:, N], not X[:, N - 1].",
            "no_bounds": "the input bounds are missing: add opti.subject_to(opti.bounded(u_min, U[:, k], u_max)) for "
                         "every k (at these states the unconstrained optimum exceeds the 8 N m bound).",
            "no_terminal_set": "the terminal set is missing: add e_N'P e_N <= gamma + s with s >= 0 and the penalty "
                               "terminal_penalty * s in the cost (the package's exact-penalty soft constraint).",
        }
        for mistake, msg in messages.items():
            wrong = e5_first_inputs(lambda F, c, lo, hi, m=mistake: opti_nmpc(F, c, lo, hi, m), case)
            if np.abs(got - wrong).max() <= 1e-6:
                self.fail(msg)
        ci, si = E5_CASES[int(np.argmax(err))]
        self.fail(f"the first input differs from ReferenceNmpc's by up to {err.max():.2g} N m (e.g. at x0 = "
                  f"{list(E5_STATES[si])}, R = {case['configs'][ci].R.item():g}). Compare term by term with the "
                  "problem in the markdown: the stage cost for k < N, x_{k+1} = F(x_k, u_k), the bounds, the soft "
                  "terminal set, IPOPT's tol = 1e-12, and the initial guess (X at x0 then x_ref, U at u_ref).")

    @weight(1)
    @timeout(60)
    def test_2_plan(self):
        """the returned plan X (N+1, nx), U (N, nu) satisfies the model and the bounds"""
        case = e5_cases()
        p, c = pendulum(), case["configs"][0]
        solve = self.function("build_nmpc")(case["F"], c, p.u_min, p.u_max)
        x0 = np.array(E5_STATES[1])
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
    def test_3_closed_loop(self):
        """the closed loop x_cl, u_cl: the true plant, settling at theta_ref"""
        from .simulation import plant_step
        p = pendulum()
        x_cl = np.asarray(self.get("x_cl"), float)
        u_cl = np.asarray(self.get("u_cl"), float)
        if x_cl.ndim != 2 or x_cl.shape[1] != 2 or len(x_cl) < 101:
            self.fail(f"`x_cl` must hold at least 101 states (1 s), shape (steps + 1, 2); got {x_cl.shape}.")
        if u_cl.shape != (len(x_cl) - 1, 1):
            self.fail(f"`u_cl` must have shape ({len(x_cl) - 1}, 1), one input per step; got {u_cl.shape}.")
        if np.any(np.abs(u_cl) > p.u_max + 1e-6):
            self.fail("the applied torque leaves |tau| <= 8 N m.")
        for k in (0, len(u_cl) // 2, len(u_cl) - 1):
            if not close(plant_step(p, x_cl[k], u_cl[k]), x_cl[k + 1], atol=1e-7):
                self.fail(f"x_cl[{k + 1}] is not the true plant's next state from x_cl[{k}] under u_cl[{k}]: apply "
                          "u0 to kmpc.simulation.plant_step (the true pendulum), not to the model.")
        err = abs(x_cl[-1, 0] - self.get("theta_ref"))
        if err > 0.02:
            self.fail(f"the pendulum ends {err:.3g} rad from theta_ref: it should settle within 0.02 rad. Check the "
                      "reference window you pass to solve at each step.")


# ----- E6: an experiment on the ensemble's composition -----

@functools.lru_cache(maxsize=None)
def e6_stages():
    """The quick-profile (or active profile's) cached stages E6 works on."""
    from . import pipeline as pl
    ens, _ = pl.trained_ensemble("pendulum")
    return dict(ens=ens, G=pl.ensemble_weights("pendulum")["G"], tests=pl.test_trajectories("pendulum"))


def steady_state_error(system, run):
    """Mean |angle error| over the last second before each command change, minus the N samples in which
    the MPC already sees the next command (as notebook 04)."""
    e = np.abs(system.tracking_error(run["x"], run["x_ref"]))
    per, last, N = int(round(system.config.task["cl_step_period"] / system.dt)), int(round(1.0 / system.dt)), \
        system.config.mpc.N
    segs = [e[s - last:s - N] for s in range(per, len(e) + 1, per)] or [e[-last:]]
    return float(np.mean(np.concatenate(segs)))


class E6Tests(ExerciseTest):
    title = "An experiment: which models does the ensemble need? (Sec. 6)"

    def _dict(self, name):
        d = self.get(name)
        if not isinstance(d, dict) or set(d) != set(E6_VARIANTS):
            self.fail(f"`{name}` must be a dict with the keys {list(E6_VARIANTS)}; got "
                      f"{sorted(d) if isinstance(d, dict) else type(d).__name__}.")
        return d

    @weight(1)
    def test_1_members(self):
        """members of the three ensembles"""
        ens = e6_stages()["ens"]
        m = self._dict("members")
        widest = int(np.argmax(ens.widths))
        if sorted(m["all five"]) != list(range(ens.L)):
            self.fail(f"'all five' must hold every model, {list(range(ens.L))}.")
        if sorted(m["without the widest"]) != [j for j in range(ens.L) if j != widest]:
            self.fail(f"'without the widest' must hold every model but the widest (index {widest}, width "
                      f"{ens.widths[widest]}; ens.widths gives the widths).")
        three = list(m["three models"])
        if len(set(three)) != 3 or not all(0 <= int(j) < ens.L for j in three):
            self.fail("'three models' must hold three different model indices.")

    @weight(1)
    def test_2_weights(self):
        """Different weights of each ensemble: the simplex optimum on its part of G"""
        from .ensemble import exact_weights
        st, m, al = e6_stages(), self._dict("members"), self._dict("alpha")
        full = exact_weights(st["G"], True)
        for name in E6_VARIANTS:
            S = list(m[name])
            a = self.array(f"alpha['{name}']", (len(S),), np.asarray(al[name], float).ravel())
            ref = exact_weights(st["G"][np.ix_(S, S)], True)
            if close(a, ref, atol=1e-8):
                continue
            if close(a, full[S] / full[S].sum(), atol=1e-8):
                self.fail(f"alpha['{name}'] is the five-model weights renormalised. Without a model the optimum "
                          "changes: solve the problem again on the sub-matrix G[S][:, S] of the chosen members.")
            self.fail(f"alpha['{name}'] is not exact_weights(G[np.ix_(S, S)], simplex=True) for its members S.")

    @weight(2)
    def test_3_prediction(self):
        """one-step prediction MSE of each ensemble on every test trajectory"""
        from .casadi_bridge import wide_mlp
        from .mpc import PredictionModel
        from .pipeline import prediction_mse
        st, m, al, mse = e6_stages(), self._dict("members"), self._dict("alpha"), self._dict("mse")
        p = pendulum()
        for name in E6_VARIANTS:
            model = PredictionModel(name, "nominal", wide_mlp(st["ens"], np.asarray(al[name], float), list(m[name])))
            both = np.array([prediction_mse(p, model, tr, p.config.mpc.N) for tr in st["tests"]])
            got = np.asarray(mse[name], float).ravel()
            if got.shape != (len(st["tests"]),):
                self.fail(f"mse['{name}'] must hold one MSE per test trajectory, shape ({len(st['tests'])},); "
                          f"got {got.shape}.")
            if close(got, both[:, 0], rtol=1e-6, atol=0):
                continue
            if close(got, both[:, 1], rtol=1e-6, atol=0):
                self.fail(f"mse['{name}'] is the open-loop MSE over the horizon (the second value of "
                          "kmpc.pipeline.prediction_mse); the exercise asks for the one-step MSE (the first).")
            self.fail(f"mse['{name}'] differs from kmpc.pipeline.prediction_mse's one-step MSE of that ensemble "
                      "on pl.test_trajectories('pendulum').")

    @weight(2)
    @timeout(120)
    def test_4_steady_state(self):
        """steady-state error of each ensemble's MPC, in range and reproducible"""
        from .casadi_bridge import wide_mlp
        from .course import closed_loop_tasks
        from .mpc import PredictionModel
        from .pipeline import controller
        from .simulation import closed_loop
        st, m, al, ss = e6_stages(), self._dict("members"), self._dict("alpha"), self._dict("ss_error")
        p = pendulum()
        tasks = closed_loop_tasks(p)
        for name in E6_VARIANTS:
            v = np.asarray(ss[name], float).ravel()
            if v.shape != (len(tasks),) or not np.all(np.isfinite(v)):
                self.fail(f"ss_error['{name}'] must hold one finite error per closed-loop task, shape "
                          f"({len(tasks)},); got {v.shape}.")
            if np.any(v < 0) or np.any(v > 0.1):
                self.fail(f"ss_error['{name}'] = {v} rad lies outside [0, 0.1] rad: an MPC with a learned model "
                          "holds the pendulum within a few hundredths of a radian or better; check the window "
                          "and that you take absolute values.")
        name = "without the widest"
        model = PredictionModel(name, "nominal", wide_mlp(st["ens"], np.asarray(al[name], float), list(m[name])))
        run = closed_loop(p, controller(p, model), *tasks[0])
        ref = steady_state_error(p, run)
        got = float(np.ravel(ss[name])[0])
        if abs(got - ref) <= 1e-3 * ref + 1e-9:
            return
        whole = float(np.mean(np.abs(p.tracking_error(run["x"], run["x_ref"]))))
        if abs(got - whole) <= 1e-3 * whole:
            self.fail("ss_error is the mean error over the whole run, transient included. The steady state is the "
                      "last second before each new command, minus the N samples in which the MPC already sees "
                      "the next command.")
        self.fail(f"ss_error['{name}'][0] = {got:.4g} rad differs from what the grader measures for the same model "
                  "and task (mean |angle error| over the last second before the command change, without its last N "
                  "samples).")

    @weight(2)
    def test_5_answer(self):
        """written answer (at least 40 words; the instructor reads it)"""
        a = self.get("answer")
        if not isinstance(a, str) or len(a.split()) < 40:
            n = len(a.split()) if isinstance(a, str) else 0
            self.fail(f"`answer` has {n} words: write at least 40, saying what you measured, what it shows about "
                      "the claim of Sec. 6, and what you would run to be sure.")


EXERCISES = {"E1": E1Tests, "E2": E2Tests, "E3": E3Tests, "E4": E4Tests, "E5": E5Tests, "E6": E6Tests}
