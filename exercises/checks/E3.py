"""E3's checks: the ensemble weights, the hold-out Gram matrix, the KKT solution, the simplex (paper
Sec. 3, eq. nnls), the reference recomputed with kmpc.ensemble. The functions are called on problems
of the grader's own (predictions and Gram matrices drawn from a seed fresh for each grading run); the
notebook's own G and weights are recomputed here from its small ensemble."""
import functools

import numpy as np

from kmpc.course.grader import ExerciseTest, weight

from ._common import close, form_of, pendulum

# the exercises whose steps this one's notebook uses from the package (its set-up trains a small ensemble
# and predicts with it (kmpc.knode.train, one_step: E2's)): a release hands it out only once their deadlines
# have passed (kmpc.course.assign.release)
AFTER = ('E2',)

# what this exercise asks students to write, and the package's other routes to it: withheld in the
# package a graded kernel (and a release) imports (kmpc.course.withhold). adam_weights reaches the
# exact affine optimum (and an interior simplex optimum) to 1e-14 given enough steps, and any G is
# the Gram matrix of some errors, so it is withheld too; the study's stage computes G and every
# weight at once. objective (alpha' G alpha) stays: the notebook prints it.
WITHHELD = {"kmpc.ensemble": ("gram", "exact_weights", "adam_weights"),
            "kmpc.study.stages": ("ensemble_weights",)}


def e3_grams():
    """Two Gram matrices: ``G1`` with a positive affine solution, ``G2`` whose affine solution has a
    negative weight (so the simplex constraint is active)."""
    G1 = np.array([[2.0, 0.3, 0.1], [0.3, 1.0, 0.2], [0.1, 0.2, 1.5]]) * 1e-4
    G2 = np.array([[1.0, 0.9, 0.3], [0.9, 1.2, 0.5], [0.3, 0.5, 0.6]]) * 1e-4
    return G1, G2


def _synthetic_predictions(rng):
    """Predictions of three models with correlated errors on 30 to 60 samples, and their targets."""
    M = int(rng.integers(30, 61))
    target = rng.normal(size=(M, 2))
    common = rng.normal(size=(M, 2)) * 0.05
    pred = target[None] + common[None] + rng.normal(size=(3, M, 2)) * np.array([0.02, 0.05, 0.1])[:, None, None]
    return pred, target


def random_gram(rng, L=4):
    """A Gram matrix of ``L`` models with correlated errors, of the grader's hidden inputs."""
    E = rng.normal(size=(L, 30)) * rng.uniform(0.5, 2.0, (L, 1)) + rng.normal(size=30)
    return E @ E.T / 30 * 1e-4


@functools.lru_cache(maxsize=None)
def notebook_predictions():
    """The hold-out and training predictions and targets of the notebook's small ensemble, here."""
    import torch

    from kmpc.course.problems import small_ensemble
    from kmpc.knode import one_step
    p = pendulum()
    small = small_ensemble(p, widths=(8, 16, 32), epochs=100)
    out = {}
    for split in ("holdout", "train"):
        x, u, target = small[split]
        with torch.no_grad():
            out[split] = (one_step(p, small["ensemble"], torch.as_tensor(x), torch.as_tensor(u), p.dt).numpy(), target)
    return out


class E3Tests(ExerciseTest):
    title = "Ensemble weights: the hold-out Gram matrix, the KKT solution, the simplex (Sec. 3, eq. nnls)"

    @weight(2)
    def test_1_gram(self):
        """gram_matrix: G from the hold-out errors, as kmpc.ensemble.gram"""
        from kmpc.ensemble import gram
        f = self.function("gram_matrix")
        pred, target = _synthetic_predictions(self.hidden_rng(5))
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
        from kmpc.ensemble import exact_weights
        for G in (*e3_grams(), random_gram(self.hidden_rng(6))):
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
        from kmpc.ensemble import exact_weights, objective
        for G in (*e3_grams(), random_gram(self.hidden_rng(7))):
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
        """G, alpha_affine, alpha_simplex of the notebook's small ensemble (recomputed by the grader)"""
        from kmpc.ensemble import exact_weights, gram
        data = notebook_predictions()
        ref = gram(*data["holdout"])
        L = ref.shape[0]
        G = self.array("G", (L, L))
        if close(G, gram(*data["train"]), rtol=1e-6, atol=0) and not close(G, ref, rtol=1e-6, atol=0):
            self.fail("`G` is built from the training errors. The weights are fitted on data the models were not "
                      "trained on: use the hold-out split (Sec. 3; the set-up cell's hold-out predictions).")
        if not close(G, ref, rtol=1e-6, atol=0):
            self.fail("`G` is not the Gram matrix of the small ensemble's hold-out errors that the grader recomputes: "
                      "build it with your gram_matrix from the set-up cell's hold-out predictions and targets.")
        for name, simplex in (("alpha_affine", False), ("alpha_simplex", True)):
            a = self.array(name, (L,))
            if not close(a, exact_weights(ref, simplex), atol=1e-6):
                self.fail(f"`{name}` is not the {'simplex' if simplex else 'affine'} optimum for the hold-out G: "
                          f"apply your {'simplex_weights' if simplex else 'kkt_weights'} to G.")


# what the public local check of a release verifies: each name's kind and shape (and whether it was started)
FORM = form_of("E3", {"gram_matrix": ("function",), "kkt_weights": ("function",), "simplex_weights": ("function",),
                      "G": ("array", (3, 3)), "alpha_affine": ("array", (3,)), "alpha_simplex": ("array", (3,))})
TESTS = E3Tests
