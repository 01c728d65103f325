"""The compiled NMPC: the problem of :mod:`kmpc.nmpc.reference`, solved by a full-step SQP on one
compiled C function per problem (:class:`kmpc.nmpc.qp.StructuredQp`).

* Warm start: the previous primal-dual solution shifted by one step, the new tail simulated.
* Each iteration solves one QP with the solver ``config.solver`` names (:data:`kmpc.nmpc.qp.QP_SOLVERS`);
  an iteration whose QP fails every retry is retried with the Gauss-Newton Hessian and a proximal term.
* Where the exact Hessian is not convex on the null space of the dynamics, the QP is convexified
  (:class:`kmpc.nmpc.qp.Convexifier`: its negative curvature mirrored, solved by qrqp) when the SQP
  shows it is far off: the first iteration from a start that is not steady tracking, an iteration
  after a step the merit cut short or a QP that failed, or after a convexified step of at least
  ``SMALL_STEP``; and at once, out of steady tracking, when the QP solver fails or steps outside the
  bounds (why: docs/decisions/2026-12-16-convexified-qp.md). Near the solution the exact Hessian
  keeps the convergence quadratic; a solve from steady tracking with full steps and QPs that solve
  never convexifies (its steps are bitwise those without).
* Stops when the step, scaled by the input range, is below ``config.tol``, or when quadratic
  convergence predicts the next one below ``config.predicted_tol`` (exact Hessian;
  :class:`ContractionPredictor`; why: docs/decisions/2026-12-15-predicted-step-stop.md).
* The worst case is bounded: at most ``config.max_iter`` SQP iterations (``RECOVERY_BUDGET`` times as
  many for the first solve, after a failed step and once a step is at least ``SMALL_STEP``: a start far
  from the solution, where convexified steps converge linearly), ``QP_MAX_ITER`` active-set and
  ``HPIPM_MAX_ITER`` interior-point iterations per QP, and ``config.time_budget`` seconds of wall time
  if set (off in the studies, so that their numbers do not depend on the machine's load). A step that
  does not converge within them gets a second opinion from IPOPT on the same problem (not over the
  time budget; :mod:`kmpc.nmpc.second_opinion`: the SQP's layout and derivatives, built with the SQP),
  else is a failed step (the base class applies the shifted previous plan and counts it).
  ``config.rti``: one iteration per sample, the real-time iteration of acados (a different
  controller: it does not solve to convergence).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .base import Nmpc
from .codegen import compiled
from .derivatives import step_function
from .qp import Convexifier, ProximalGaussNewton, QpStart, StructuredQp, _vector, qp_solvers
from .second_opinion import second_opinion

C_REUSE = 4        # solves in a row that may stop on the last solve's measured contraction (keeps C current)
STEADY_STEPS = 3   # a solve that converged within this many steps measured a contraction for the next
RECOVERY_BUDGET = 3  # SQP budget factor for a start that is not a converged plan (start-up, recovery) or far off
SECOND_OPINION_ITER = 100  # IPOPT's budget when it re-solves a step the SQP could not
SMALL_STEP = 1e-3  # a step below this (scaled) is near the solution: full steps, no line search, no convexifying


@dataclass
class Iterate:
    """A primal-dual SQP iterate: ``w (nw,)``, the terminal set's multiplier ``mu``, the QP's
    constraint and bound multipliers ``lam_a (na,)``, ``lam_x (nw,)``, the dynamics' ``lam_dyn (nx, N)``."""
    w: np.ndarray
    mu: float
    lam_a: np.ndarray
    lam_x: np.ndarray
    lam_dyn: np.ndarray


class ContractionPredictor:
    """Whether the next SQP step, predicted from quadratic convergence, is below a tolerance.

    Near the solution Newton-type steps contract as ``n_{k+1} ~ C n_k^2``. ``C`` is measured from a
    solve's last two steps, ``n_k / n_{k-1}^2``; that is conservative early on (the first pair is not
    yet in the quadratic regime). When the last solve converged within ``STEADY_STEPS`` steps, its last
    measured ``C`` also serves for a full step below ``SMALL_STEP`` (steady tracking, where the warm
    start is close), at most ``C_REUSE`` solves in a row, so that ``C`` stays current; a step after a
    transient, a failure or a reset measures its own.
    """

    def __init__(self):
        self.forget()

    def forget(self):
        """No measured contraction: the next solve measures its own."""
        self.C, self.uses = None, 0

    def converged(self, steps, t, tol, newton=0):
        """``steps``: this solve's scaled step sizes so far; ``t``: the last step's length; ``newton``: the
        first of ``steps`` in the exact-Hessian tail (a convexified step measures no contraction)."""
        n = steps[-1]
        if self.C is not None and self.uses < C_REUSE and t == 1.0 and n < SMALL_STEP and self.C * n ** 2 < tol:
            self.uses += 1
            return True
        if len(steps) - newton >= 2 and steps[-2] > 0 and n < 1e-2:
            C = n / steps[-2] ** 2
            if C * n ** 2 < tol:
                self.C, self.uses = (C, 0) if len(steps) <= STEADY_STEPS else (None, 0)
                return True
        return False

    def converged_by_size(self, steps):
        """A solve that stopped on the step size itself keeps ``C`` only if it was short."""
        if len(steps) > STEADY_STEPS:
            self.forget()


def line_search(layout, w, dw, p, nu, m0, trial, rti):
    """The step length and, for a full step, the QP data at the new iterate (else ``None``): the full
    step when it lowers the l1 merit ``cost + nu * violation`` (``m0()`` at ``w``; or when the step is
    already small: near the solution SQP converges quadratically with full steps), else the first of
    1/2, 1/4, 1/8 that does (else the full step). Keeps the full-step SQP from cycling when the active
    set changes, e.g. as the terminal set stops binding. ``trial(v) -> (merit, d)`` takes the merit of
    the full step from the next iteration's QP data, so an accepted step costs no extra pass of the
    model."""
    if np.max(np.abs(dw) / layout.scale) < SMALL_STEP or rti:
        return 1.0, None
    m0 = m0()
    m1, d1 = trial(w + dw)
    if m1 < m0:
        return 1.0, d1
    merit = lambda v: (lambda c: float(c[0]) + nu * float(c[1]))(layout.merit_parts(v, p))
    for t in (0.5, 0.25, 0.125):
        if merit(w + t * dw) < m0:
            return t, None
    return 1.0, d1


class CompiledNmpc(Nmpc, method="fast"):
    """The problem of :class:`kmpc.nmpc.ReferenceNmpc`, solved fast by a full-step SQP on compiled C
    (see the module). ``layout``: the QP's :class:`kmpc.nmpc.qp.StructuredQp`; ``qp``: the QP solver
    of ``config.solver``; ``sim``: the compiled RK4 step of the model; ``second``: IPOPT's second opinion
    (:class:`kmpc.nmpc.second_opinion.SecondOpinion`)."""

    def _build(self):
        solver, retry = qp_solvers(self.config.solver)  # an unknown name fails before anything is compiled
        exact = self.config.hessian == "exact"
        self.layout = StructuredQp(self.system, self.config).build(self.model, self.dt, exact)
        self.qp, self.proximal = solver(self.layout), ProximalGaussNewton(self.layout, retry)
        self.convexifier = Convexifier(self.layout, retry) if exact else None
        self.sim = compiled(step_function(self.system, self.model, self.dt), self.model.name)
        # built now (once per model and process), so that a step that hands over pays no set-up
        self.second = second_opinion(self.layout, self.model, self.dt, SECOND_OPINION_ITER)
        self.predictor = ContractionPredictor()
        self._pd = None  # the last primal-dual solution (w, mu, lam_a, lam_x)
        self._converged = False
        self._steady = False  # the last solve converged within STEADY_STEPS iterations, every QP solved first time
        self.stats.update(qp_failures=0, iterations=[])

    def reset(self):
        super().reset()
        self._pd, self._converged, self._steady = None, False, False
        self.predictor.forget()

    def _solve(self, x0, Xr, Ur, P):
        p = np.r_[x0, np.ravel(Xr), np.ravel(Ur), np.ravel(P, order="F")]
        x = self._start(x0, Xr, Ur)
        start = (x.w, x.mu, x.lam_a, x.lam_x) if self._pd is not None else None
        # a start from a converged plan gets the real-time budget; the first solve and the one after a
        # failed step (the loop's start-up and recovery) get RECOVERY_BUDGET times as much
        budget = self.config.max_iter if self._converged else RECOVERY_BUDGET * self.config.max_iter
        deadline = None if self.config.time_budget is None else time.perf_counter() + self.config.time_budget
        failures = self.stats["qp_failures"]
        ok, status, it, x = self._iterate(x, p, (Xr, Ur, P), budget, deadline)
        ok = ok and bool(np.all(np.isfinite(x.w)))
        over = deadline is not None and time.perf_counter() > deadline
        if not ok and not over:  # a second opinion, within its own budget, before the step counts as failed
            second = self._second_opinion(x0, Xr, Ur, P)
            if second is not None:
                self.stats["retries"] += 1
                X2, U2, sl2 = second
                self._pd, self._converged = (self.layout.pack(X2, U2, sl2), 0.0, np.zeros(self.layout.na),
                                             np.zeros(self.layout.nw)), False
                self._steady = False
                self.stats["iterations"].append(it)
                return True, {"return_status": "solved by IPOPT (second opinion)", "iter_count": it, "second_opinion": True}, X2, U2, sl2
        # after a failed step the next one starts from this one's start, the last converged plan shifted:
        # a failed iterate can be far off (measured: QPs that fail from it in the steps after)
        self._pd = (x.w, x.mu, x.lam_a, x.lam_x) if ok else start
        self._converged = ok
        self._steady = ok and it <= STEADY_STEPS and self.stats["qp_failures"] == failures
        if not ok:
            self.predictor.forget()
        self.stats["iterations"].append(it)
        L = self.layout
        return ok, {"return_status": status, "iter_count": it}, x.w[L.ix], x.w[L.iu], float(x.w[L.islk])

    def _iterate(self, x, p, refs, budget, deadline):
        """SQP iterations from ``x`` within ``budget`` and ``deadline``: ``(ok, status, iterations, x)``.
        The QP solver is told whether the SQP is in steady tracking: the last solve was, and no QP of
        this one has failed yet (HPIPM is tried only then)."""
        exact, zero = self.config.hessian == "exact", np.zeros((self.system.nx, self.N))
        steady, failures = self._steady, self.stats["qp_failures"]
        it, steps, nu, d = 0, [], 0.0, None  # d: the QP data at x.w, when the line search has computed them
        convexify, newton = exact and not steady, 0  # newton: the first step after the last convexified one
        while it < budget:
            if deadline is not None and it and time.perf_counter() > deadline:
                return False, "over the wall-time budget", it, x
            it, before = it + 1, self.stats["qp_failures"]
            sol, d, convexified = self._qp_step(x, p, x.lam_dyn if exact else zero, steady, d, convexify)
            steady = steady and self.stats["qp_failures"] == failures
            if sol is None:
                return False, "QP failed (every retry)", it, x
            dw, qp_a, qp_x = _vector(sol["x"]), _vector(sol["lam_a"]), _vector(sol["lam_x"])
            nu = max(nu, 2 * float(np.max(np.abs(qp_a))))
            t, d = self._line_search(x, dw, qp_a, p, refs, nu, d, exact, zero)
            x = self._update(x, t, dw, qp_a, qp_x)
            scale = self.layout.scale.copy()
            scale[self.layout.islk] = max(1.0, abs(x.w[self.layout.islk]))
            steps.append(float(np.max(np.abs(t * dw) / scale)))
            if steps[-1] >= SMALL_STEP:  # a start far from the solution, as at start-up
                budget = max(budget, RECOVERY_BUDGET * self.config.max_iter)
            # far off (see the module): a step the merit cut short, a failed QP, a long convexified step
            failed = self.stats["qp_failures"] != before
            convexify = exact and (t < 1.0 or failed or (convexified and steps[-1] >= SMALL_STEP))
            newton = len(steps) if convexified else newton  # a convexified step measures no contraction
            if self.config.rti:
                return True, "one real-time iteration", it, x
            if exact and not convexified and self.predictor.converged(steps, t, self.config.predicted_tol, newton):
                return True, "converged", it, x
            if steps[-1] < self.config.tol:
                self.predictor.converged_by_size(steps)
                return True, "converged", it, x
        return False, "iteration budget reached", it, x

    def _qp_step(self, x, p, lam_dyn, steady, d=None, convexify=False):
        """One SQP step's QP ``(solution, data, convexified)`` (``(None, None, False)`` if every retry fails):
        the QP solver (through :meth:`kmpc.nmpc.qp.Convexifier.solve` for the exact Hessian), then the
        Gauss-Newton QP with a proximal term. ``d``: the QP data at ``x.w`` if already computed."""
        if d is None:
            d = self.layout.qpdata(x.w, p, x.mu, lam_dyn)
        start = QpStart(x.lam_a, x.lam_x, steady)
        cv = self.convexifier
        sol, convexified = (self.qp.solve(d, start), False) if cv is None else cv.solve(self.qp, d, start, convexify)
        if sol is None:
            d = self.layout.qpdata(x.w, p, x.mu, np.zeros_like(lam_dyn))
            sol = self.proximal.solve(d, start)
        self.stats["qp_failures"] = self.qp.failures + self.proximal.failures + (cv.qp.failures if cv else 0)
        return (sol, d, convexified) if sol is not None else (None, None, False)

    def _line_search(self, x, dw, qp_a, p, refs, nu, d, exact, zero):
        """:func:`line_search` from ``x`` along ``dw``; the trial's QP data use the QP's multipliers ``qp_a``."""
        L = self.layout

        def trial(v):  # the merit of the full step, from the QP data there
            m, l_dyn = L.multipliers(qp_a)
            d1 = L.qpdata(v, p, m, l_dyn if exact else zero)
            return L.merit_at(v, d1, *refs, nu), d1
        return line_search(L, x.w, dw, p, nu, lambda: L.merit_at(x.w, d, *refs, nu), trial, self.config.rti)

    def _update(self, x, t, dw, qp_a, qp_x):
        """The iterate after a step of length ``t``: ``w + t dw``, the multipliers as far towards the QP's."""
        lam_a, lam_x = x.lam_a + t * (qp_a - x.lam_a), x.lam_x + t * (qp_x - x.lam_x)
        mu, lam_dyn = self.layout.multipliers(lam_a)
        return Iterate(x.w + t * dw, mu, lam_a, lam_x, lam_dyn)

    def _second_opinion(self, x0, Xr, Ur, P):
        """IPOPT on the same problem (:mod:`kmpc.nmpc.second_opinion`, exact derivatives, compiled) from the
        shifted last plan, at most ``SECOND_OPINION_ITER`` iterations: ``(X, U, slack)`` if it solves, else ``None``."""
        ok, X, U, sl = self.second.plan(x0, Xr, Ur, P, *self._guess(x0, Xr, Ur))
        return (X, U, sl) if ok and np.all(np.isfinite(U)) else None

    def _start(self, x0, Xr, Ur):
        """The first iterate: the shifted primal-dual solution, else a roll-out of the model from x0."""
        L, nx, N = self.layout, self.system.nx, self.N
        if self._pd is not None:
            wp, mu, lam_a, lam_x = self._pd
            X, U, sl = wp[L.ix], wp[L.iu], wp[L.islk]
            tail = np.asarray(self.sim(X[-1], U[-1])).ravel()
            G = lam_a[L.gap_rows]
            return Iterate(L.pack(np.vstack([x0, X[2:], tail]), np.vstack([U[1:], U[-1]]), sl), mu, lam_a, lam_x,
                           np.vstack([G[1:], G[-1]]).T)
        _, U = self._guess(x0, Xr, Ur)  # the shifted last plan after a failure, else u_ref
        U = np.clip(U, self.system.u_min, self.system.u_max)
        X = [x0]
        for k in range(N):
            X.append(np.asarray(self.sim(X[-1], U[k])).ravel())
        return Iterate(L.pack(np.array(X), U, 0.0), 0.0, np.zeros(L.na), np.zeros(L.nw), np.zeros((nx, N)))
