"""E2's checks: the KNODE one-step prediction, the paper's loss and one Adam step (paper Sec. 3),
the reference recomputed with kmpc.knode and torch. Every graded function is called on inputs of
the grader's own (states, inputs, ensembles and data drawn from a seed fresh for each grading run)."""
import functools
import unittest

import numpy as np

from kmpc.course.grader import ExerciseTest, weight
from kmpc.course.remote import ModuleData, make

from ._common import form_of, pendulum

# the exercises whose steps this one's notebook uses from the package (its set-up needs no other exercise's
# step): a release hands it out only once their deadlines have passed (kmpc.course.assign.release)
AFTER = ()

# what this exercise asks students to write, and the package's other routes to it: withheld in the
# package a graded kernel (and a release) imports (kmpc.course.withhold). rk4_step is torchdiffeq's
# 3/8 rule written out, nominal_one_step integrates any system.f with it, one_step is the KNODE step
# itself, and train takes Adam steps on the paper's loss (one epoch of one full batch is one step).
# The notebook keeps make_ensemble, ens.residual and the transitions; torchdiffeq itself, which the
# exercise names, stays available.
WITHHELD = {"kmpc.knode": ("rk4_step", "one_step", "nominal_one_step", "train")}

E2_WIDTHS = (8, 16)     # the two KNODE models of the notebook
E2_SAMPLES, E2_SEED = 64, 2


@functools.lru_cache(maxsize=None)
def e2_problem():
    """The data of the notebook: ``(x, u, x_next)`` numpy, ``E2_SAMPLES`` true-plant transitions."""
    from kmpc.course.problems import transitions
    return transitions(pendulum(), E2_SAMPLES, E2_SEED)


def e2_fresh_ensemble():
    from kmpc.knode import make_ensemble
    x, u, _ = e2_problem()
    return make_ensemble(pendulum(), E2_WIDTHS, 0, x, u)


@functools.lru_cache(maxsize=None)
def adam_problem(seed):
    """A hidden problem of the Adam step: ``dict(x, u, x_next, widths, ens_seed)``, true-plant transitions
    and an ensemble of two models, all drawn from ``seed``."""
    from kmpc.course.problems import transitions
    rng = np.random.default_rng(seed)
    widths = (int(rng.integers(4, 12)), int(rng.integers(12, 24)))
    x, u, x_next = transitions(pendulum(), int(rng.integers(24, 48)), int(rng.integers(2 ** 31)))
    return dict(x=x, u=u, x_next=x_next, widths=widths, ens_seed=int(rng.integers(1000)))


def problem_ensemble(problem):
    from kmpc.knode import make_ensemble
    return make_ensemble(pendulum(), problem["widths"], problem["ens_seed"], problem["x"], problem["u"])


@functools.lru_cache(maxsize=None)
def adam_reference(seed):
    """For :func:`adam_problem` ``(seed)``: the gradients of the summed per-model loss at the initial
    ensemble; the parameters initially, after one and two Adam steps (and after one step at Adam's
    default learning rate)."""
    import torch

    from kmpc.knode import one_step

    p, problem = pendulum(), adam_problem(seed)
    X, U, Y = (torch.as_tensor(problem[k]) for k in ("x", "u", "x_next"))
    cfg = p.config.training
    out = {}
    for key, lr, steps in (("ref", cfg.lr, 2), ("default_lr", 1e-3, 1)):
        ens = problem_ensemble(problem)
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


def fresh_ensemble_request():
    """The fresh ensemble of :func:`e2_fresh_ensemble`, built in the student's kernel."""
    x, u, _ = e2_problem()
    return make("knode_ensemble", widths=list(E2_WIDTHS), seed=0, x=x, u=u)


def ensemble_request(problem):
    """The ensemble of :func:`problem_ensemble`, built in the student's kernel."""
    return make("knode_ensemble", widths=list(problem["widths"]), seed=problem["ens_seed"], x=problem["x"],
                u=problem["u"])


def tensor(t):
    return make("tensor", value=t.detach().numpy() if hasattr(t, "detach") else np.asarray(t))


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


class KnodeFunctionTests(ExerciseTest):
    """E2's tests of the three functions: the vector field, one RK4 step, the loss."""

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
        x, u = self._inputs(5, seed=int(self.hidden_rng(12).integers(2 ** 31)))
        X = x.expand(ens.L, *x.shape) + 0.1 * torch.arange(ens.L, dtype=x.dtype)[:, None, None]
        got = self._tensor("knode_rhs", f(make("pendulum"), fresh_ensemble_request(), tensor(X), tensor(u)),
                           (ens.L, 5, 2))
        with torch.no_grad():
            nominal, resid = p.f(X, u), ens.residual(X, u)
        if torch.allclose(got, nominal + resid, atol=1e-12, rtol=0):
            return
        if torch.allclose(got, resid, atol=1e-12, rtol=0):
            self.fail("knode_rhs returns the residual alone. A KNODE's vector field is the nominal physics plus "
                      "the learned residual (Sec. 3).")
        if torch.allclose(got, nominal, atol=1e-12, rtol=0):
            self.fail("knode_rhs returns the nominal model alone: add the ensemble's learned residual.")
        self.fail("knode_rhs differs from the nominal vector field plus the ensemble's residual on states of "
                  "shape (L, B, nx); evaluate both at the x it is given (each model at its own state).")

    @weight(2)
    def test_2_one_step(self):
        """knode_one_step: one RK4 step of f_hat + d_theta, as kmpc.knode.one_step (1e-10)"""
        import torch

        from kmpc.knode import nominal_one_step, one_step
        p, ens, f = pendulum(), e2_fresh_ensemble(), self.function("knode_one_step")
        x, u = self._inputs(seed=int(self.hidden_rng(11).integers(2 ** 31)))
        dt = p.dt
        out = f(make("pendulum"), fresh_ensemble_request(), tensor(x), tensor(u), dt)
        if isinstance(out, torch.Tensor) and tuple(out.shape) == tuple(x.shape):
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
        rng = self.hidden_rng(13)
        L, M = int(rng.integers(2, 4)), int(rng.integers(8, 21))
        pred, target = torch.as_tensor(rng.normal(size=(L, M, 2))), torch.as_tensor(rng.normal(size=(M, 2)))
        out = f(tensor(pred), tensor(target))
        ref = ((pred - target) ** 2).sum(-1).mean(-1)
        if isinstance(out, torch.Tensor) and out.dim() == 0:
            self.fail("one_step_loss returned one number; return one loss per model, shape (L,) (the models "
                      "are trained side by side; the batch loss is their sum).")
        got = self._tensor("one_step_loss", out, (L,))
        if torch.allclose(got, ref, atol=1e-12, rtol=0):
            return
        if torch.allclose(got, ref / 2, atol=1e-12, rtol=0):
            self.fail("your loss is the mean over the state components too (half the reference for nx = 2). The "
                      "paper's loss is the squared norm ||x_hat - x||^2, summed over the states, averaged over "
                      "the samples (Sec. 3).")
        if torch.allclose(got, ref * M, atol=1e-10, rtol=0):
            self.fail("your loss is summed over the samples; the paper averages it (1/(M-1) over the M-1 pairs).")
        if torch.allclose(got, ref * M / (M - 1), atol=1e-12, rtol=0):
            self.fail("you divided by M - 1 with M the number of rows. The paper's 1/(M-1) counts the M-1 pairs of "
                      "a trajectory of M samples; here each row already is a pair, so take the mean over rows.")
        if torch.allclose(got, ref.sqrt(), atol=1e-12, rtol=0):
            self.fail("this is a root mean square; the loss is the mean of the squared norms (no square root).")
        self.fail("one_step_loss differs from the paper's loss per model: the squared error norm of each "
                  "sample (summed over the states), averaged over the samples (Sec. 3).")


class E2Tests(KnodeFunctionTests):
    """E2's tests: the functions' (inherited) and those of the training step, its gradients and Adam step."""
    title = "KNODE: the RK4 one-step prediction, the paper's loss and one Adam step (Sec. 3)"

    def upstream(self, what):
        """Fail saying which earlier function to fix first when ``what`` follows from a wrong one."""
        for test, name in (("test_3_loss", "one_step_loss (test 3)"), ("test_2_one_step", "knode_one_step (test 2)")):
            case = type(self)(test)
            case.ns = self.ns
            result = unittest.TestResult()
            case.run(result)
            if result.failures or result.errors:
                self.fail(f"{what} follow from {name}, which fails its test: fix it first.")

    @property
    def problem_seed(self):
        return int(self.hidden_rng(14).integers(2 ** 31))

    def adam_step(self):
        """``(grads, ens, reference)``: what the student's ``adam_step`` returns for the grader's problem
        (a fresh ensemble built in the kernel, transitions of the grader's), and the reference."""
        seed = self.problem_seed
        problem, cfg = adam_problem(seed), pendulum().config.training
        f = self.function("adam_step")
        out = f(make("pendulum"), ensemble_request(problem), *(tensor(problem[k]) for k in ("x", "u", "x_next")),
                cfg.lr, cfg.weight_decay)
        if not isinstance(out, (tuple, list)) or len(out) != 2:
            self.fail(f"`adam_step` must return two things, (grads, ens); got {type(out).__name__}.")
        return out[0], out[1], adam_reference(seed)

    @weight(2)
    def test_4_gradients(self):
        """adam_step: the loss gradients of every parameter before the step (1e-10)"""
        grads, _, r = self.adam_step()
        ref = r["grads"]
        got = _as_tensor_dict(grads, list(ref))
        if not got:
            self.fail("the gradients `adam_step` returns are empty. After the backward pass of the summed loss (and "
                      "before the optimiser step), store a copy of each parameter's gradient under the parameter's name.")
        if set(got) != set(ref):
            self.fail(f"the gradients have the keys {sorted(got)}; expected {sorted(ref)} (the ensemble's parameter names).")
        if _same(got, ref):
            return
        L = len(adam_problem(self.problem_seed)["widths"])
        if _same(got, {n: g / L for n, g in ref.items()}):
            self.fail(f"the gradients are 1/{L} of the reference: you back-propagated the mean over the models. "
                      "The batch loss is the sum of the L models' losses, so each model gets exactly its own gradient.")
        if _same(got, {n: g / 2 for n, g in ref.items()}):
            self.fail("the gradients are half the reference: the loss averages over the state components too "
                      "(see the loss test).")
        if all(bool((g == 0).all()) for g in got.values()):
            self.fail("every gradient is zero: store them after the backward pass and before the gradients are "
                      "zeroed again, or your prediction does not depend on the parameters.")
        self.upstream("the gradients")
        self.fail("the gradients differ from those of the paper's loss at the ensemble `adam_step` is given: take "
                  "them from the first backward pass, before any optimiser step.")

    @weight(2)
    def test_5_adam_step(self):
        """adam_step: the ensemble after exactly one Adam step with the lr and weight decay it is given"""
        import torch
        _, ens, r = self.adam_step()
        widths = adam_problem(self.problem_seed)["widths"]
        if not isinstance(ens, ModuleData) or ens.type_name != "KnodeEnsemble" or \
                tuple(ens.widths or ()) != widths or not isinstance(ens.params, dict):
            self.fail("the second thing `adam_step` returns must be the ensemble it is given (of widths "
                      f"{widths} here), after the step.")
        got = {n: torch.as_tensor(q) for n, q in ens.params.items()}
        if _same(got, r["ref_1"]):
            return
        if _same(got, r["initial"]):
            self.fail("the ensemble still has its initial weights: take the optimiser step after the backward pass.")
        if _same(got, r["ref_2"]):
            self.fail("the ensemble has taken two Adam steps: `adam_step` takes exactly one.")
        if _same(got, r["default_lr_1"]):
            self.fail("this is Adam's default learning rate 1e-3; use the lr and weight_decay `adam_step` is given "
                      "(the notebook passes the paper's, pendulum.config.training.lr = 2e-2 and its weight decay).")
        self.upstream("the weights after the step")
        self.fail("the weights after the step differ from one Adam step with the given learning rate and weight "
                  "decay on the sum of the models' losses.")


# what the public local check of a release verifies: each name's kind (and whether it was started)
FORM = form_of("E2", {"knode_rhs": ("function",), "knode_one_step": ("function",), "one_step_loss": ("function",),
                      "adam_step": ("function",)})
TESTS = E2Tests
