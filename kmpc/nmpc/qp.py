"""The structured QP of the compiled NMPC's SQP, and the one seam for the solver of that QP.

Layout (:class:`StructuredQp`): the decision vector stage-wise, ``[x_0 u_0 | ... | x_{N-1} u_{N-1} s |
x_N]``; the slack is an extra input of the last stage and the terminal row is written in stage N-1
(the linearised dynamics substituted), so the QP has the optimal-control structure.

QP solvers, the seam: a class built as ``cls(layout)`` (a built :class:`StructuredQp`) with
``solve(data, start) -> solution or None`` (``data = (H, g, A, lba, uba, lbx, ubx)`` of ``qpdata``;
``start`` a :class:`QpStart`; the solution a dict with ``x``, ``lam_a``, ``lam_x``; ``None`` when it
failed) and ``failures``, its failed attempts; registered in ``QP_SOLVERS`` under the name
``MpcConfig.solver`` gives. A new solver is a new class and a registry entry.

:class:`Convexifier`: the same QP with its Hessian made convex on the null space of the dynamics, for
the SQP's iterations far from the solution (solved by qrqp).
"""
from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import casadi as ca
import numpy as np

from .codegen import compiled
from .derivatives import stage_derivatives, step_function

QP_MAX_ITER = 200    # active-set iterations per QP (bounds the worst case)
HPIPM_INF = 1e8      # HPIPM's infinity (1e20 stalls its interior point)
HPIPM_MAX_ITER = 15  # interior-point iterations per QP (measured: 4-6 in the quadrotor's steady tracking)
PROXIMAL = 1e-6      # the proximal term of the last QP retry (changes the step, not the SQP's solution)
CONVEX_FLOOR = 1e-8  # a mirrored eigenvalue's least magnitude, relative to the largest (bounds the conditioning)
NO_BOUND = 1e20      # CasADi's conic interface reads bounds beyond this as none


class StructuredQp:
    """Index sets of the stage-wise decision vector ``w (nw,)`` of ``system`` and ``config.N``.

    ``ix (N+1, nx)``, ``iu (N, nu)``: the positions of the states and inputs, ``islk`` the slack's;
    ``gap_rows (N, nx)``: the rows of the dynamics in the QP's constraints; ``scale (nw,)``: the input
    range at the inputs, 1 elsewhere (what the SQP's step size is measured in). :meth:`build` generates
    the QP data and the merit function.
    """

    def __init__(self, system, config):
        self.system, self.config = system, config
        N, nx, nu = config.N, system.nx, system.nu
        self.nus = [nu] * (N - 1) + [nu + 1] + [0]
        self.off = [int(v) for v in np.cumsum([0] + [nx + self.nus[k] for k in range(N)])]
        self.nw = self.off[N] + nx
        self.ix = np.array([self.off[k] + np.arange(nx) for k in range(N + 1)])
        self.iu = np.array([self.off[k] + nx + np.arange(nu) for k in range(N)])
        self.islk = self.off[N - 1] + nx + nu
        self.gap_rows = np.arange(N * nx).reshape(N, nx)
        self.scale = np.ones(self.nw)
        self.scale[self.iu.ravel()] = np.tile(system.u_max - system.u_min, N)

    def pack(self, X, U, sl):
        """``w`` of states ``X (N+1, nx)``, inputs ``U (N, nu)`` and slack ``sl``."""
        w = np.zeros(self.nw)
        w[self.ix.ravel()], w[self.iu.ravel()], w[self.islk] = X.ravel(), U.ravel(), sl
        return w

    def multipliers(self, lam_a):
        """What the QP data take of the constraint multipliers ``lam_a``: the terminal set's (``mu``,
        at least 0) and the dynamics gaps' as ``(nx, N)``."""
        return max(float(lam_a[-1]), 0.0), lam_a[self.gap_rows].T

    def build(self, model, dt, exact):
        """Generate and compile, for ``model`` with MPC step ``dt``:

        ``qpdata(w, p, mu, lam_dyn) -> (H, g, A, lba, uba, lbx, ubx)``, each QP in one call of generated
        C, from :func:`stage_derivatives` mapped over the horizon (``exact``: the Hessian of the
        Lagrangian, the dynamics' curvature weighted by their multipliers and the terminal
        constraint's by its own; else Gauss-Newton, without the dynamics' curvature), and
        ``merit_parts(w, p) -> (cost, violation)`` of the l1 merit function. ``p`` is
        ``[x0, vec(Xr), vec(Ur), vec(P)]``. Sets ``na`` (the QP's rows) and ``sparsity``.
        """
        FJ = stage_derivatives(self.system, model, dt, exact)
        v = _symbols(self)
        N, lam = v.N, v.lam_dyn
        if exact:  # the multiplier of F_{N-1} - x_N in the NLP: its gap multiplier plus mu 2 P e_N
            res = FJ.map(N)(v.X[:, :N], v.U, ca.horzcat(lam[:, :N - 1], lam[:, N - 1] + v.mu * v.Pe2))
        else:
            res = FJ.map(N)(v.X[:, :N], v.U)
        H, g = _objective(self, v, res[2] if exact else None)
        A, lba, uba = _constraints(self, v, res[0], res[1])
        lbx, ubx = _step_bounds(self, v)
        self.qpdata = compiled(ca.Function("qpdata", [v.w, v.p, v.mu, v.lam_dyn], [H, g, A, lba, uba, lbx, ubx]),
                               model.name)
        self.merit_parts = compiled(_merit_function(self, v, model, dt), model.name)
        self.na = A.shape[0]
        self.sparsity = {"h": H.sparsity(), "a": A.sparsity()}
        return self

    def merit_at(self, w, d, Xr, Ur, P, nu):
        """The l1 merit ``cost + nu * violation`` at ``w`` from the QP data ``d`` there (its equality
        rows hold the dynamics' gaps), without another pass of the model over the horizon."""
        c, Q, R = self.config, np.atleast_2d(self.config.Q), np.atleast_2d(self.config.R)
        X, U, sl = w[self.ix], w[self.iu], w[self.islk]
        e, v, eN = X[:-1] - Xr[:-1], U - Ur, X[-1] - Xr[-1]
        terminal = float(eN @ P @ eN)
        cost = float(np.sum((e @ Q) * e) + np.sum((v @ R) * v)) + terminal + c.terminal_penalty * sl
        gaps = np.asarray(d[3]).ravel()[:c.N * self.system.nx]
        return cost + nu * (float(np.sum(np.abs(gaps))) + max(0.0, terminal - c.gamma - sl))


def _symbols(layout):
    """The symbols of the QP data and their views: ``w``, ``p``, ``mu``, ``lam_dyn`` and
    ``X (nx, N+1)``, ``U (nu, N)``, ``sl``, ``Xr``, ``Ur``, ``Pm``, ``eN``, ``Pe2 = 2 P e_N``."""
    N, nx, nu = layout.config.N, layout.system.nx, layout.system.nu
    v = SimpleNamespace(N=N, nx=nx, nu=nu)
    v.w = ca.MX.sym("w", layout.nw)
    v.p = ca.MX.sym("p", nx + nx * (N + 1) + nu * N + nx * nx)
    v.mu, v.lam_dyn = ca.MX.sym("mu"), ca.MX.sym("lam_dyn", nx, N)
    o = nx
    v.Xr = ca.reshape(v.p[o:o + nx * (N + 1)], nx, N + 1)
    o += nx * (N + 1)
    v.Ur = ca.reshape(v.p[o:o + nu * N], nu, N)
    o += nu * N
    v.Pm = ca.reshape(v.p[o:], nx, nx)
    v.X = ca.horzcat(*[v.w[layout.off[k]:layout.off[k] + nx] for k in range(N + 1)])
    v.U = ca.horzcat(*[v.w[layout.off[k] + nx:layout.off[k] + nx + nu] for k in range(N)])
    v.sl = v.w[layout.islk]
    v.eN = v.X[:, N] - v.Xr[:, N]
    v.Pe2 = 2 * ca.mtimes(v.Pm, v.eN)
    return v


def _objective(layout, v, curvature):
    """The QP's Hessian (block diagonal; ``curvature (nz, N nz)``: the dynamics', or ``None``) and gradient."""
    N, nx, nu, nz = v.N, v.nx, v.nu, v.nx + v.nu
    Q, R = np.atleast_2d(layout.config.Q), np.atleast_2d(layout.config.R)
    Wc = np.block([[2 * Q, np.zeros((nx, nu))], [np.zeros((nu, nx)), 2 * R]])
    blocks = []
    for k in range(N):
        Hk = ca.MX(Wc) + (curvature[:, k * nz:(k + 1) * nz] if curvature is not None else 0)
        blocks.append(ca.diagcat(Hk, ca.MX(1, 1)) if k == N - 1 else Hk)
    blocks.append(2 * (1 + v.mu) * v.Pm)  # the exact curvature of e'Pe (cost and constraint)
    H = ca.diagcat(*blocks)
    g = ca.vertcat(*sum([[2 * ca.mtimes(Q, v.X[:, k] - v.Xr[:, k]), 2 * ca.mtimes(R, v.U[:, k] - v.Ur[:, k])]
                         for k in range(N)], []), ca.MX(layout.config.terminal_penalty), v.Pe2)
    return H, g


def _constraints(layout, v, Xn, J):
    """The linearised dynamics (one ``nx`` row block per stage; ``Xn (nx, N)`` the steps,
    ``J (nx, N nz)`` their Jacobians) and the linearised terminal set, with their bounds."""
    N, nx, nz = v.N, v.nx, v.nx + v.nu
    rows, rhs, eye = [], [], ca.MX(ca.DM.eye(nx))
    for k in range(N):
        row = ([ca.MX(nx, layout.off[k])] if layout.off[k] else []) + [J[:, k * nz:(k + 1) * nz]]
        row += ([ca.MX(nx, 1)] if k == N - 1 else []) + [-eye]
        if layout.nw - layout.off[k + 1] - nx:
            row.append(ca.MX(nx, layout.nw - layout.off[k + 1] - nx))
        rows.append(ca.horzcat(*row))
        rhs.append(v.X[:, k + 1] - Xn[:, k])
    cN = Xn[:, N - 1] - v.X[:, N]
    rows.append(ca.horzcat(ca.MX(1, layout.off[N - 1]), ca.mtimes(v.Pe2.T, J[:, (N - 1) * nz:]), ca.MX(-1),
                           ca.MX(1, nx)))
    A = ca.vertcat(*rows)
    lba = ca.vertcat(*rhs, -NO_BOUND)
    uba = ca.vertcat(*rhs, layout.config.gamma - ca.bilin(v.Pm, v.eN, v.eN) + v.sl - ca.dot(v.Pe2, cN))
    return A, lba, uba


def _step_bounds(layout, v):
    """Bounds of the step: the input bounds and ``s >= 0`` less the iterate; ``x_0`` fixed by them."""
    N, nx, s = v.N, v.nx, layout.system
    lbw, ubw = np.full(layout.nw, -NO_BOUND), np.full(layout.nw, NO_BOUND)
    lbw[layout.iu.ravel()], ubw[layout.iu.ravel()] = np.tile(s.u_min, N), np.tile(s.u_max, N)
    lbw[layout.islk] = 0.0
    first = np.zeros(layout.nw)
    first[:nx] = 1
    d0 = ca.vertcat(v.p[:nx] - v.w[:nx], ca.MX(layout.nw - nx, 1))
    lbx = (1 - first) * ca.fmax(ca.DM(lbw) - v.w, -NO_BOUND) + first * d0
    ubx = (1 - first) * ca.fmin(ca.DM(ubw) - v.w, NO_BOUND) + first * d0
    return lbx, ubx


def _merit_function(layout, v, model, dt):
    """``merit(w, p) -> (cost, violation)``: the cost, and the l1 violation of the dynamics and the
    terminal set."""
    N, c, X, U, Xr, Ur, eN = v.N, layout.config, v.X, v.U, v.Xr, v.Ur, v.eN
    Q, R = np.atleast_2d(c.Q), np.atleast_2d(c.R)
    cost = sum(ca.bilin(Q, X[:, k] - Xr[:, k], X[:, k] - Xr[:, k]) + ca.bilin(R, U[:, k] - Ur[:, k],
               U[:, k] - Ur[:, k]) for k in range(N)) + ca.bilin(v.Pm, eN, eN) + c.terminal_penalty * v.sl
    Xn_only = step_function(layout.system, model, dt).map(N)(X[:, :N], U)
    violation = ca.sum1(ca.fabs(ca.vec(X[:, 1:] - Xn_only))) + ca.fmax(0, ca.bilin(v.Pm, eN, eN) - c.gamma - v.sl)
    return ca.Function("merit", [v.w, v.p], [cost, violation])


@dataclass
class QpStart:
    """What a QP solve may start from: the last multipliers ``lam_a (na,)``, ``lam_x (nw,)``, and
    ``steady``: the SQP is in steady tracking (the last solve converged within a few iterations with
    every QP solved first time, and no QP of this solve has failed yet)."""
    lam_a: np.ndarray
    lam_x: np.ndarray
    steady: bool


def _solved(qp, sol):
    """Whether the conic ``qp`` solved its last QP, ``sol`` finite."""
    return qp.stats()["success"] and np.all(np.isfinite(_vector(sol["x"])))


class Qrqp:
    """CasADi's active-set QP solver: exact solutions, takes the indefinite exact Hessian;
    warm-started with the last multipliers, then cold if that fails. ``failures``: failed attempts."""

    OPTIONS = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False,
               "max_iter": QP_MAX_ITER}

    RETRY = "qrqp"  # the registered solver of the retries (convexified, proximal) when this one is the SQP's

    def __init__(self, layout, sparsity=None):
        """``sparsity``: of the QPs it solves, default ``layout.sparsity``."""
        self.qrqp = ca.conic("nmpc_qp", "qrqp", layout.sparsity if sparsity is None else sparsity, self.OPTIONS)
        self.failures = 0

    def solve(self, d, start, warm=True):
        """The solution (``x``, ``lam_a``, ``lam_x``) of the QP ``d``, or ``None`` (see the module); ``warm``:
        first from ``start``'s multipliers, then cold (else cold only)."""
        starts = (dict(lam_a0=start.lam_a, lam_x0=start.lam_x), {}) if warm else ({},)
        for warm in starts:
            try:
                sol = self.qrqp(h=d[0], g=d[1], a=d[2], lba=d[3], uba=d[4], lbx=d[5], ubx=d[6], **warm)
            except RuntimeError:  # qrqp raises on some ill-posed QPs ("Ill-posed problem detected"): a failed try
                sol = None
            if sol is not None and _solved(self.qrqp, sol):
                return sol
            self.failures += 1
        return None


class HpipmFirst(Qrqp):
    """HPIPM, Riccati-based, in steady tracking only (``start.steady``: from a start far off the exact
    Hessian can be indefinite); qrqp (:class:`Qrqp`) is its retry and the rest of the time.
    Why: docs/decisions/2026-12-15-hpipm-in-steady-tracking.md."""

    def __init__(self, layout, sparsity=None):
        if sparsity is not None:
            raise ValueError("HPIPM solves the SQP's own QP layout only: it cannot be a retry solver (RETRY)")
        super().__init__(layout)
        N, nx = layout.config.N, layout.system.nx
        self.hpipm = ca.conic("nmpc_hpipm", "hpipm", layout.sparsity, {
            "N": N, "nx": [nx] * (N + 1), "nu": layout.nus, "ng": [0] * (N - 1) + [1, 0], "error_on_fail": False,
            "hpipm": {"mode": "balance", "iter_max": HPIPM_MAX_ITER, "warm_start": 0}})

    def solve(self, d, start, warm=True):
        if start.steady:  # its interior point needs finite bounds: HPIPM_INF stands for none
            sol = self.hpipm(h=d[0], g=d[1], a=d[2], lba=ca.fmax(d[3], -HPIPM_INF), uba=d[4],
                             lbx=ca.fmax(d[5], -HPIPM_INF), ubx=ca.fmin(d[6], HPIPM_INF))
            if _solved(self.hpipm, sol):
                return sol
            self.failures += 1
        return super().solve(d, start, warm)


class ProximalGaussNewton:
    """The last retry of an SQP step: the Gauss-Newton QP (the caller passes its data) with a
    proximal term ``PROXIMAL * I``, by the retry solver ``solver`` (a class of :data:`QP_SOLVERS`, built with
    this sparsity) from a cold start."""

    def __init__(self, layout, solver):
        self.prox = PROXIMAL * ca.DM.eye(layout.nw)
        self.qp = solver(layout, {"h": layout.sparsity["h"] + self.prox.sparsity(), "a": layout.sparsity["a"]})

    @property
    def failures(self):
        return self.qp.failures

    def solve(self, d, start):
        return self.qp.solve((d[0] + self.prox,) + tuple(d[1:]), start, warm=False)


def _vector(v):
    """The column ``v`` (a CasADi DM) as a numpy vector (its nonzeros when dense: 5x faster than ``full``)."""
    return np.array(v.nonzeros()) if v.is_dense() else np.asarray(v).ravel()


def _nonzeros(sparsity, rows, cols):
    """The indices of the entries ``(rows[i], cols[i])`` among ``sparsity``'s nonzeros (-1: none)."""
    r, c = sparsity.get_triplet()
    where = {(i, j): k for k, (i, j) in enumerate(zip(r, c))}
    return np.array([where.get((i, j), -1) for i, j in zip(rows, cols)], dtype=int)


class Convexifier:
    """The QP of ``qpdata`` made convex where its Hessian is not, as IPOPT's inertia correction does
    for its Newton steps: the Hessian reduced to the null space of the linearised dynamics (``x_0``
    fixed, the states eliminated: ``(N nu, N nu)`` in the inputs), when it has negative eigenvalues,
    has them replaced by their absolute values (at least ``CONVEX_FLOOR`` times the largest), by a
    change of the inputs' block alone. That block is dense over the horizon, so ``qp`` (the retry solver
    ``solver``, a class of :data:`QP_SOLVERS`, built with that sparsity) solves the convexified QPs. The slack has
    no curvature and is not in the dynamics."""

    def __init__(self, layout, solver):
        self.layout = layout
        nx, nu, N, nw = layout.system.nx, layout.system.nu, layout.config.N, layout.nw
        iu = layout.iu.ravel()
        rows, cols = np.repeat(iu, iu.size).tolist(), np.tile(iu, iu.size).tolist()
        h, a = layout.sparsity["h"], layout.sparsity["a"]
        self.sparsity = h + ca.Sparsity.triplet(nw, nw, rows, cols)
        bounds, (hr, hc) = layout.off + [nw], (np.array(i) for i in h.get_triplet())
        self._blocks = []  # H is block diagonal by stage: (first row, size, its nonzeros, their rows, columns)
        for first, end in zip(bounds[:-1], bounds[1:]):
            at = np.flatnonzero((hr >= first) & (hr < end))
            self._blocks.append((first, end - first, at, hr[at] - first, hc[at] - first))
        self._h_out = _nonzeros(self.sparsity, *h.get_triplet())  # where they go in the convexified H
        self._inputs_out = _nonzeros(self.sparsity, rows, cols)   # the inputs' block there, row-major
        jr = [k * nx + i for k in range(N) for i in range(nx) for _ in range(nx + nu)]
        jc = [layout.off[k] + j for k in range(N) for _ in range(nx) for j in range(nx + nu)]
        self._jacobians = _nonzeros(a, jr, jc).reshape(N, nx, nx + nu)  # the dynamics rows' [A_k B_k]
        self._jacobians[self._jacobians < 0] = a.nnz()  # a structural zero reads the 0 appended to A's nonzeros
        self.qp = solver(layout, {"h": self.sparsity, "a": a})
        self._tol = 1e-6 * layout.scale  # of keeps_bounds

    def reduced_hessian(self, d):
        """``Z' H Z (N nu, N nu)`` of the QP data ``d``: ``Z (nw, N nu)`` the null space of the
        linearised dynamics, the states' sensitivities to the inputs through the stages' Jacobians."""
        L, nx, nu, N = self.layout, self.layout.system.nx, self.layout.system.nu, self.layout.config.N
        J = np.append(d[2].nonzeros(), 0.0)[self._jacobians]
        Z, S = np.zeros((L.nw, N * nu)), np.zeros((nx, N * nu))
        Z[L.iu.ravel(), np.arange(N * nu)] = 1.0
        for k in range(N):
            S = J[k, :, :nx] @ S
            S[:, k * nu:(k + 1) * nu] += J[k, :, nx:]
            Z[L.off[k + 1]:L.off[k + 1] + nx] = S
        h, Hr = np.asarray(d[0].nonzeros()), np.zeros((N * nu, N * nu))
        for k, (first, size, at, rows, cols) in enumerate(self._blocks):  # small products: a large one
            Hk = np.zeros((size, size))                                      # goes multi-threaded, slowly
            Hk[rows, cols] = h[at]
            Zk = Z[first:first + size, :(k + 1) * nu]  # the inputs after stage k do not reach it
            Hr[:(k + 1) * nu, :(k + 1) * nu] += Zk.T @ (Hk @ Zk)
        return Hr

    def solve(self, qp, d, start, convexify):
        """``(solution, convexified)`` of the QP data ``d`` (solution ``None``: failed): by the QP solver
        ``qp``; the convexified QP's by the retry solver instead with ``convexify``, or, out of steady tracking, once
        ``qp`` failed or stepped outside the bounds (a nonconvex QP it could not solve), should the
        Hessian not be convex."""
        convex = self.data(d) if convexify else None
        sol = qp.solve(d, start) if convex is None else self.qp.solve(convex, start)
        if not convexify and not start.steady and not self.keeps_bounds(sol, d):
            convex = self.data(d)
            if convex is not None:
                sol = self.qp.solve(convex, start)
        return sol, convex is not None

    def keeps_bounds(self, sol, d):
        """Whether the QP solution ``sol`` (``None``: failed) keeps the step bounds of ``d``, to 1e-6 of
        the input range (measured: qrqp reported indefinite QPs solved with steps 5-50 outside them)."""
        if sol is None:
            return False
        dw = _vector(sol["x"])
        return bool(np.all(dw >= _vector(d[5]) - self._tol) and np.all(dw <= _vector(d[6]) + self._tol))

    def data(self, d):
        """The QP data ``d`` with the Hessian convexified, or ``None`` when its reduced Hessian is positive
        definite already (``d`` is then the convex QP itself)."""
        Hr = self.reduced_hessian(d)
        try:
            np.linalg.cholesky(Hr)  # positive definite: the QP is convex (and Cholesky costs a tenth of eigh)
            return None
        except np.linalg.LinAlgError:
            pass
        ev, V = np.linalg.eigh(Hr)
        if ev[0] >= 0.0:
            return None
        floor = CONVEX_FLOOR * float(np.max(np.abs(ev)))
        shift = np.where(ev < 0.0, np.maximum(-ev, floor) - ev, 0.0)
        h = np.zeros(self.sparsity.nnz())
        h[self._h_out] = d[0].nonzeros()
        h[self._inputs_out] += ((V * shift) @ V.T).ravel()
        return (ca.DM(self.sparsity, h),) + tuple(d[1:])


QP_SOLVERS = {"qrqp": Qrqp, "hpipm": HpipmFirst}  # MpcConfig.solver -> QP solver class(layout)


def qp_solver_class(name):
    """The QP solver class registered as ``name`` (``MpcConfig.solver``; its ``RETRY`` names the retries' solver,
    also a registered one); a clear error for any other."""
    if name not in QP_SOLVERS:
        raise ValueError(f"unknown QP solver {name!r}: use one of {sorted(QP_SOLVERS)}")
    return QP_SOLVERS[name]


def qp_solvers(name):
    """``(solver, retry)``: the QP solver classes of the SQP registered as ``name`` and of its retries (its
    ``RETRY``): every QP goes through the registry."""
    solver = qp_solver_class(name)
    return solver, qp_solver_class(solver.RETRY)
