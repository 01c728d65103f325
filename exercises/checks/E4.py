"""E4's checks: Theorem 1 on samples, the terminal set, conditions (d) and (e), the largest gamma (paper
Sec. 4.1), the reference recomputed with kmpc.stability."""
import functools

import numpy as np
from scipy import stats

from kmpc.course.grader import ExerciseTest, timeout, weight
from kmpc.course.remote import make

from ._common import close, nominal_reference, pendulum

# the exercises whose steps this one's notebook uses from the package (its set-up trains a small ensemble
# (E2's train) and computes the learned model's equilibrium and terminal ingredients (E1's)): a release
# hands it out only once their deadlines have passed (kmpc.course.assign.release)
AFTER = ('E1', 'E2')

# What the graded kernel's copy of the package leaves out (kmpc.course.withhold): the three steps E4
# asks for and every other route in the package to them. kmpc.stability's sampler of the terminal set,
# its check of the conditions (the margins of (d) and (e)) and its bisection for the largest gamma; and
# kmpc.study.terminal_sets, which runs the whole recipe (the conditions and both largest gammas) per
# case. The set-up's steps (model_equilibrium, linearise, terminal_ingredients: E1's) stay, as do the
# kernel-side factories E4's tests use (the pendulum, a generator, the nominal or a learned model's
# numpy step, a namespace, the predicates), none of which calls a withheld function.
WITHHELD = {
    "kmpc.stability": ("sample_sublevel_set", "check_conditions", "largest_gamma"),
    "kmpc.study.terminal_sets": ("terminal_cases", "_case"),
}

SAMPLER_N = 4000          # samples asked of the sampler: 3000 inside, where the radii are tested
BOUNDARY_TOL = 1e-8       # |e'Pe / gamma - 1| of a sample on the boundary (rounding is ~1e-15)
BOUNDARY_SHARE = (0.2, 0.3)  # a quarter asked; a share drawn at random (n = 4000) stays inside by 7 sd
KS_ALPHA = 1e-7           # a uniform fill fails the radial test this rarely; U or U^(1/4) radii: p < 1e-100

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


def ingredients_request(ing):
    """Terminal ingredients ``ing`` rebuilt in the student's kernel (their fields, as plain data)."""
    return make("namespace", **{k: getattr(ing, k) for k in ("A", "B", "K", "P", "A_cl", "rho", "Q", "R")})


@functools.lru_cache(maxsize=None)
def notebook_model():
    """The learned model of the notebook's set-up cell, its equilibrium and terminal ingredients."""
    from kmpc.casadi_bridge import wide_mlp
    from kmpc.course.problems import small_ensemble
    from kmpc.nmpc import PredictionModel
    from kmpc.stability import linearise, model_equilibrium, terminal_ingredients
    p = pendulum()
    c = p.config.mpc
    ens = small_ensemble(p, widths=(8, 16, 32), epochs=100)["ensemble"]
    model = PredictionModel("KNODE ensemble (Equal)", "nominal", wide_mlp(ens))
    x_eq, u_eq = model_equilibrium(p, model, np.array([0.5, 0.0]))
    ing = terminal_ingredients(*linearise(p, model, x_eq, u_eq), c.Q, c.R, c.rho)
    return model, x_eq, u_eq, ing


def hidden_reference(rng):
    """A reference angle the notebook never uses (where the learned model's largest gamma is well inside
    [1e-8, 1e4]) and a seed for the samples of X_f."""
    return float(rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 0.45)), int(rng.integers(2 ** 31))


@functools.lru_cache(maxsize=None)
def learned_ingredients(theta):
    """The notebook's learned model's equilibrium nearest ``theta`` and its terminal ingredients."""
    from kmpc.stability import linearise, model_equilibrium, terminal_ingredients
    model = notebook_model()[0]
    c = pendulum().config.mpc
    x_eq, u_eq = model_equilibrium(pendulum(), model, np.array([theta, 0.0]))
    return x_eq, u_eq, terminal_ingredients(*linearise(pendulum(), model, x_eq, u_eq), c.Q, c.R, c.rho)


class E4Tests(ExerciseTest):
    title = "Theorem 1 on samples: the terminal set, conditions (d) and (e), the largest gamma (Sec. 4.1)"

    @weight(2)
    def test_1_sampler(self):
        """sample_terminal_set: n points filling the ellipsoid e'Pe <= gamma, a quarter on its boundary"""
        r = nominal_reference()
        P, n, nx = r["ing"].P, SAMPLER_N, r["ing"].P.shape[0]
        rng = self.hidden_rng(1)
        gamma, seed = float(10 ** rng.uniform(-3, 0)), int(rng.integers(2 ** 31))
        f = self.function("sample_terminal_set")
        E = self.array("sample_terminal_set(P, gamma, n, rng)", (n, nx), f(P, gamma, n, make("rng", seed=seed)))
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
                      f"e'Pe / gamma = {ratio.max():.3g}, gamma = {gamma:.3g}). Draw z in the unit ball and map it "
                      "through P's Cholesky factor: e = sqrt(gamma) L^{-T} z.")
        if abs(ratio.max() - 1 / rho) < 0.02:
            self.fail("your samples fill {e : rho e'Pe <= gamma}: the P of Proposition 1 already contains rho (it "
                      "solves the Lyapunov equation with rho (Q + K'RK)); the terminal set is {e'Pe <= gamma}.")
        on = np.abs(ratio - 1) <= BOUNDARY_TOL
        share = float(np.mean(on))
        if share > BOUNDARY_SHARE[1] and np.mean(ratio < 0.9) < 0.2:
            self.fail("almost every sample sits on the boundary; X_f is the whole ellipsoid: draw the radius as "
                      "U^(1/nx) for a uniform fill.")
        if share == 0:
            self.fail(f"none of your samples lies on the boundary e'Pe = gamma (largest e'Pe / gamma = "
                      f"{ratio.max():.4f}). The worst case of (d) sits on the boundary: put a quarter of the samples "
                      "on it (radius 1), the others inside.")
        if not BOUNDARY_SHARE[0] <= share <= BOUNDARY_SHARE[1]:
            self.fail(f"{share:.0%} of your samples lie on the boundary e'Pe = gamma; section 1 asks for a quarter "
                      "there (radius 1), the other three quarters filling the inside uniformly.")
        # inside, a uniform fill has radius r = U^(1/nx), so (e'Pe / gamma)^(nx/2) = r^nx is uniform on [0, 1]
        radius = np.sqrt(ratio[~on])
        p_value = stats.kstest(radius ** nx, "uniform").pvalue
        if p_value < KS_ALPHA:
            k = 1 / max(float(np.mean(-np.log(np.maximum(radius, 1e-300)))), 1e-12)  # r = U^(1/k): E[-ln r] = 1/k
            inner = float(np.mean(radius < 0.5))
            if abs(k - 1) < 0.25:
                self.fail(f"{inner:.0%} of your samples inside the ellipse lie within half its radius, where a uniform "
                          "fill puts a quarter: the radius is drawn as U. Areas grow as r^nx, so a uniform fill in nx "
                          "dimensions draws the radius as U^(1/nx).")
            if abs(k - P.size) < 0.25 * P.size and P.size != nx:
                self.fail(f"the radii inside are distributed as U^(1/{P.size}) (only {inner:.0%} of them within half "
                          f"the radius, where a uniform fill puts a quarter): {P.size} is P.size, the number of "
                          f"entries of P. The exponent is 1/nx with nx = {nx}, the state dimension (P's number of rows).")
            self.fail(f"the radii of your samples inside the ellipsoid are not those of a uniform fill: "
                      f"(e'Pe / gamma)^(nx/2) should be uniform on [0, 1], and a Kolmogorov-Smirnov test rejects it "
                      f"(p = {p_value:.1g}; the radii look like U^(1/{k:.2g}), {inner:.0%} of them within half the "
                      "radius). Draw each radius as U^(1/nx), independently of its direction.")
        lam, vecs = np.linalg.eigh(P)
        reach = np.abs(E @ vecs).max(0) / np.sqrt(gamma / lam)
        if reach.min() < 0.9:
            self.fail(f"the samples do not reach the ends of the ellipsoid's axes (they reach {reach.min():.0%} of the "
                      "long one): draw directions uniformly on the sphere, then map them through P.")

    @weight(2)
    def test_2_margins(self):
        """condition_margins: the margins of (d) and (e) on given samples"""
        from kmpc.stability import sample_sublevel_set
        r = nominal_reference()
        ing, gamma = r["ing"], 0.05
        F = r["model"].discrete_numpy(pendulum(), pendulum().mpc_dt)
        E = sample_sublevel_set(ing.P, gamma, 200, self.hidden_rng(4))
        f = self.function("condition_margins")
        out = f(make("nominal_discrete"), r["x_eq"], r["u_eq"], ingredients_request(ing), gamma, E)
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
        hidden = float(10 ** self.hidden_rng(3).uniform(-6, 3))
        for threshold, iters in ((0.37, 30), (3e-6, 30), (250.0, 30), (0.37, 8), (hidden, 30)):
            holds = lambda g, t=threshold: g <= t
            got = float(f(make("at_most", threshold=threshold), lo, hi, iters))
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
        if float(f(make("constant", value=True), lo, hi, iters)) != hi:
            self.fail("when the conditions hold at hi already, return hi (the search range is exhausted).")
        if float(f(make("constant", value=False), lo, hi, iters)) != 0.0:
            self.fail("when the conditions fail at lo already, return 0 (no admissible gamma in the range).")

    @weight(1)
    @timeout(120)
    def test_4_gamma_max(self):
        """the largest gamma of the learned model, the notebook's and at a reference of the grader's"""
        from kmpc.stability import largest_gamma
        g = float(self.get("gamma_max"))
        model, x_eq, u_eq, ing = notebook_model()
        ref = largest_gamma(pendulum(), model, x_eq, u_eq, ing, ("d", "e"), n=4000, seed=0)
        if abs(g - ref) > 0.1 * ref:
            self.fail(f"gamma_max = {g:.4g} is more than 10 % away from what kmpc.stability.largest_gamma finds for "
                      "(d) and (e) on 4000 samples of the same model. Check the sampler and the margins (tests 1 and "
                      "2), and that holds(gamma) draws fresh samples of X_f for each gamma.")
        # the same search at a reference the notebook never uses: your sampler and margins, on fresh samples of
        # X_f for each gamma, bisected here as in section 3
        theta, seed = hidden_reference(self.hidden_rng(6))
        x_eq, u_eq, ing = learned_ingredients(theta)
        ref = largest_gamma(pendulum(), model, x_eq, u_eq, ing, ("d", "e"), n=4000, seed=0)
        sampler, margins = self.function("sample_terminal_set"), self.function("condition_margins")
        F, ing_k = make("model_discrete", weights=list(model.weights)), ingredients_request(ing)

        def holds(gamma):
            E = np.asarray(sampler(ing.P, gamma, 4000, make("rng", seed=seed)), float)
            out = margins(F, x_eq, u_eq, ing_k, gamma, E)
            d, e = (np.asarray(m, float).ravel() for m in out)
            return bool(np.all(d <= 1e-12) and np.all(e <= 1e-12))
        got = bisection(holds, 1e-8, 1e4, 30)
        if abs(got - ref) <= 0.1 * ref:
            return
        self.fail(f"at a reference of the grader's (theta_ref = {theta:.3f} rad, the same learned model), your "
                  f"sample_terminal_set and condition_margins give a largest gamma of {got:.4g} (bisected in log "
                  f"scale on fresh samples for each gamma), where kmpc.stability.largest_gamma finds {ref:.4g}. "
                  "Fix tests 1 and 2 first; then check that both use only their arguments (P, gamma, n, rng; F, "
                  "x_eq, u_eq, ing, gamma, E), not the notebook's variables.")


# what the public local check of a release verifies: each name's kind (and shape)
FORM = {"sample_terminal_set": ("function",), "condition_margins": ("function",),
        "largest_gamma_bisection": ("function",), "gamma_max": ("number",)}
TESTS = E4Tests
