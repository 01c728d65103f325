"""E6's checks: an experiment on the ensemble's composition (paper Sec. 6), on the active profile's
cached stages (kmpc.study.stages)."""
import functools
import os

import numpy as np

from kmpc.course.grader import ExerciseTest, timeout, weight

from ._common import close, pendulum

# the exercises whose steps this one's notebook uses from the package (its set-up and tools train the
# stages' ensemble (E2's), weigh models (E3's exact_weights) and run the package's NMPC (E5's controller,
# closed_loop; E1's terminal ingredients)): a release hands it out only once their deadlines have passed
# (kmpc.course.assign.release)
AFTER = ('E1', 'E2', 'E3', 'E5')

# What the graded kernel's copy of the package leaves out (kmpc.course.withhold): E6 asks for the
# steady-state error (`steady_state`) and the closed loops of each variant; the package's own
# steady-state metric (kmpc.metrics.steady_state_error) and the study function that computes the
# steady-state errors of a set of runs with it (kmpc.study.sensitivity.run.closed_loop_summary) are
# withheld. The tools the exercise hands out stay: the stage data, wide_mlp and PredictionModel, the
# simplex weights (kmpc.ensemble.exact_weights: E3's step, here a given tool), the prediction MSE
# (kmpc.metrics.prediction_mse) and the package's NMPC and closed loop (kmpc.simulation.controller,
# closed_loop: E5's step, here the controller being compared). E6's tests use no kernel-side factory.
# the case studies whose stages (kmpc.study.stages: the trained ensemble, G, the test trajectories) the
# notebook reads: the grader computes them and hands them to the kernel as plain arrays (kmpc.course.problems)
STAGE_DATA = ("pendulum",)

WITHHELD = {
    "kmpc.metrics": ("steady_state_error",),
    "kmpc.study.sensitivity.run": ("closed_loop_summary",),
}

E6_VARIANTS = ("all five", "without the widest", "three models")
E6_SS_RTOL = 1e-6   # the grader's closed loop is the notebook's, bitwise (deterministic compiled NMPC and plant)


def e6_stages():
    """The stages E6 works on: the grader's data of this run where one is set (``$KMPC_COURSE_DATA``, the
    file the kernels read: its models in an order of the run's own), else the profile's cached stages."""
    from kmpc.course.problems import COURSE_DATA_VAR
    return _e6_stages(os.environ.get(COURSE_DATA_VAR, ""))


@functools.lru_cache(maxsize=None)
def _e6_stages(data):
    from kmpc.course.problems import stage_data
    return stage_data(pendulum())


def steady_state_error(system, run):
    """Mean |angle error| over the last second before each command change, minus the N samples in which
    the MPC already sees the next command (as notebook 04)."""
    e = np.abs(system.tracking_error(run["x"], run["x_ref"]))
    per, last, N = int(round(system.config.task["cl_step_period"] / system.dt)), int(round(1.0 / system.dt)), \
        system.config.mpc.N
    segs = [e[s - last:s - N] for s in range(per, len(e) + 1, per)] or [e[-last:]]
    return float(np.mean(np.concatenate(segs)))


def steady_state_variants(system, run):
    """What typical wrong windows give on ``run``: ``{mistake: value}``."""
    err = system.tracking_error(run["x"], run["x_ref"])
    e = np.abs(err)
    per, last, N = int(round(system.config.task["cl_step_period"] / system.dt)), int(round(1.0 / system.dt)), \
        system.config.mpc.N
    return {"whole": float(np.mean(e)), "no_skip": float(np.mean(e[per - last:per])),
            "signed": float(np.mean(err[per - last:per - N])), "squared": float(np.mean(e[per - last:per - N] ** 2)),
            "after": float(np.mean(e[per - N:per])), "last": float(np.mean(e[-last:]))}


def hidden_runs(system, rng, n=2):
    """Runs of the closed loop's form (5 s, one command change at the end) whose states the grader draws:
    a random command, a decaying transient and noise, so that each window gives another value."""
    c = system.config
    K = int(round(c.task["cl_step_period"] / system.dt))
    t = np.arange(K + 1) * system.dt
    runs = []
    for _ in range(n):
        levels = rng.uniform(-0.8, 0.8, 2)
        theta_ref = np.where(np.arange(K + 1) < K, levels[0], levels[1])
        x_ref = np.stack([theta_ref, np.zeros(K + 1)], axis=1)
        theta = theta_ref + rng.uniform(0.2, 0.6) * np.exp(-t / rng.uniform(0.3, 1.0)) \
            + rng.uniform(-0.02, 0.02) + rng.normal(0, 0.01, K + 1)
        x = np.stack([theta, np.gradient(theta, system.dt)], axis=1)
        n_mpc = K // system.control_every
        runs.append(dict(x=x, u=rng.uniform(-8, 8, (K, 1)), x_ref=x_ref, slack=np.zeros(n_mpc),
                         fallback=np.zeros(n_mpc, bool), second_opinion=np.zeros(n_mpc, bool),
                         solve_time=np.full(n_mpc, 1e-3)))
    return runs


@functools.lru_cache(maxsize=None)
def _e6_closed_loops(data, members, alpha_bytes):
    """The closed loops of E6's tasks under the package's NMPC of the ensemble of ``members`` with the
    weights ``alpha_bytes`` (float64), as the notebook runs them; cached per ensemble."""
    from kmpc.casadi_bridge import wide_mlp
    from kmpc.course.problems import closed_loop_tasks
    from kmpc.nmpc import PredictionModel
    from kmpc.simulation import closed_loop, controller
    p = pendulum()
    alpha = np.frombuffer(alpha_bytes, dtype=float)
    model = PredictionModel("E6 ensemble", "nominal", wide_mlp(e6_stages()["ens"], alpha, list(members)))
    ctl = controller(p, model)
    return tuple(closed_loop(p, ctl, x0, x_ref) for x0, x_ref in closed_loop_tasks(p))


def e6_closed_loops(members, alpha):
    """:func:`_e6_closed_loops` of ``members`` (indices) and ``alpha`` (weights)."""
    from kmpc.course.problems import COURSE_DATA_VAR
    return _e6_closed_loops(os.environ.get(COURSE_DATA_VAR, ""), tuple(int(j) for j in members),
                            np.ascontiguousarray(alpha, dtype=float).tobytes())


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
        """steady-state errors: steady_state on the grader's runs, and every ss_error against the grader's loops"""
        from kmpc.course.problems import closed_loop_tasks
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
        # the metric, on runs the notebook never sees
        f = self.function("steady_state")
        windows = {
            "whole": "the mean error over the whole run, transient included. The steady state is the last second "
                     "before the command changes (at 5 s), minus the N samples in which the MPC already sees the "
                     "next command.",
            "no_skip": "the whole last second before the command change: leave out its last N samples, in which the "
                       "MPC already sees the next command and starts to move.",
            "signed": "the mean of the signed error: take |theta - theta_ref|, so that errors of both signs add up.",
            "squared": "the mean squared error: the steady-state error is the mean |theta - theta_ref| [rad].",
            "after": "the N samples just before the command change: the window is the second before them.",
            "last": "the last second of the run: the command changes at 5 s, so the window ends N samples before "
                    "that change, not at the run's end.",
        }
        for i, run in enumerate(hidden_runs(p, self.hidden_rng(9))):
            try:
                got = float(np.ravel(np.asarray(f(run), float))[0])
            except (TypeError, ValueError, IndexError):
                self.fail("`steady_state` must return one number for a run, its steady-state error [rad].")
            ref = steady_state_error(p, run)
            if abs(got - ref) <= 1e-9 * max(abs(ref), 1e-12):
                continue
            for mistake, value in steady_state_variants(p, run).items():
                if abs(got - value) <= 1e-9 * max(abs(value), 1e-12):
                    self.fail(f"on a run of the grader's, steady_state gives {got:.4g} rad, expected {ref:.4g}: it is "
                              + windows[mistake])
            self.fail(f"on a run of the grader's (5 s, a command change at the end), steady_state gives {got:.4g} rad, "
                      f"expected {ref:.4g}: the mean |angle error| over [4 s, 5 s - N samples), read from that run's "
                      "own x and x_ref.")
        # every value, against the grader's closed loop of each variant's model on each task
        members, alphas = {}, {}
        for name in E6_VARIANTS:
            S = [int(j) for j in m[name]]
            a = np.asarray(al[name], float).ravel()
            if not S or not all(0 <= j < st["ens"].L for j in S) or a.shape != (len(S),) or not np.all(np.isfinite(a)):
                self.fail(f"members['{name}'] and alpha['{name}'] must be model indices and one weight per member; "
                          "fix them first (tests 1 and 2).")
            members[name], alphas[name] = S, a
        refs = {name: np.array([steady_state_error(p, run) for run in e6_closed_loops(members[name], alphas[name])])
                for name in E6_VARIANTS}
        same = lambda a, b: abs(a - b) <= E6_SS_RTOL * max(abs(b), 1e-12)
        for name in E6_VARIANTS:
            got = np.asarray(ss[name], float).ravel()
            for i in range(len(tasks)):
                if same(got[i], refs[name][i]):
                    continue
                where = f"ss_error['{name}'][{i}] = {got[i]:.5g} rad (task {i})"
                other = [j for j in range(len(tasks)) if j != i and same(got[i], refs[name][j])]
                if other:
                    self.fail(f"{where} is the steady-state error of task {other[0]}'s run, not task {i}'s "
                              f"({refs[name][i]:.5g} rad): compute each task's error from the run of that task.")
                under = [o for o in E6_VARIANTS if o != name and any(same(got[i], r) for r in refs[o])]
                if under:
                    self.fail(f"{where} is what the controller of '{under[0]}' gives, not that of '{name}' "
                              f"({refs[name][i]:.5g} rad): run each variant's loops under the controller built "
                              f"for its own model, models['{name}'].")
                run = e6_closed_loops(members[name], alphas[name])[i]
                for mistake, value in steady_state_variants(p, run).items():
                    if same(got[i], value):
                        self.fail(f"{where}: expected {refs[name][i]:.5g} rad; it is " + windows[mistake])
                self.fail(f"{where} differs from what the grader measures for the closed loop of that variant's "
                          f"model (its members and alpha) on task {i}, {refs[name][i]:.5g} rad: check that each "
                          f"task's run is the package's closed loop under the controller of models['{name}'], from that "
                          "task's x0 with its x_ref, and that steady_state reads that run.")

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
