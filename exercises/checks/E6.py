"""E6's checks: an experiment on the ensemble's composition (paper Sec. 6), on the active profile's
cached stages (kmpc.study.stages)."""
import functools

import numpy as np

from kmpc.course.grader import ExerciseTest, timeout, weight

from ._common import close, pendulum

E6_VARIANTS = ("all five", "without the widest", "three models")


@functools.lru_cache(maxsize=None)
def e6_stages():
    """The quick-profile (or active profile's) cached stages E6 works on."""
    from kmpc.study import stages
    p = pendulum()
    ens, _ = stages.trained_ensemble(p)
    return dict(ens=ens, G=stages.ensemble_weights(p)["G"], tests=stages.test_trajectories(p))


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
        if len(three) != 3 or len(set(three)) != 3 or not all(0 <= int(j) < ens.L for j in three):
            self.fail("'three models' must hold three different model indices.")

    @weight(1)
    def test_2_weights(self):
        """Different weights of each ensemble: the simplex optimum on its part of G"""
        from kmpc.ensemble import exact_weights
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
            self.fail(f"alpha['{name}'] is not the simplex optimum of the sub-matrix of G of its members (E3's "
                      "simplex weights, on those models only).")

    @weight(2)
    def test_3_prediction(self):
        """one-step prediction MSE of each ensemble on every test trajectory"""
        from kmpc.casadi_bridge import wide_mlp
        from kmpc.metrics import prediction_mse
        from kmpc.nmpc import PredictionModel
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
                          "kmpc.metrics.prediction_mse); the exercise asks for the one-step MSE (the first).")
            self.fail(f"mse['{name}'] differs from kmpc.metrics.prediction_mse's one-step MSE of that ensemble "
                      "on stages.test_trajectories(pendulum).")

    @weight(2)
    @timeout(120)
    def test_4_steady_state(self):
        """steady-state error of each ensemble's MPC, in range and reproducible"""
        from kmpc.casadi_bridge import wide_mlp
        from kmpc.course.problems import closed_loop_tasks
        from kmpc.nmpc import PredictionModel
        from kmpc.simulation import closed_loop, controller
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
        """written answer (at least 40 words; scored by the instructor)"""
        a = self.get("answer")
        if not isinstance(a, str) or len(a.split()) < 40:
            n = len(a.split()) if isinstance(a, str) else 0
            self.fail(f"`answer` has {n} words: write at least 40, saying what you measured, what it shows about "
                      "the claim of Sec. 6, and what you would run to be sure.")
        self.await_review(a)


# what the public local check of a release verifies: each name's kind (and shape)
FORM = {"members": ("dict", E6_VARIANTS), "alpha": ("dict", E6_VARIANTS), "mse": ("dict", E6_VARIANTS),
        "ss_error": ("dict", E6_VARIANTS), "answer": ("text",)}
TESTS = E6Tests
