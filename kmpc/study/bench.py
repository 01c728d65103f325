"""``python -m kmpc bench``: speed, each route against the one it replaced or the paper's, measured in one run.
Times are only compared with each other within a run (the machine is shared), never asserted in tests.

``--part nmpc`` (the default): per-step NMPC solve time of the paper-style formulation against ours. Both solve the
same problem at the same sequence of states (taken from a closed loop driven by the reference formulation); each
warm-starts from its own previous solution. Each formulation goes through the whole sequence in a pass of its own,
as it would on a controller: interleaved, every solve would start with caches that the others' solves had filled
(measured: the solve after IPOPT's took 25-30 % longer).

``--part plant``: the compiled true plant :func:`kmpc.plant.plant_hold` (``kmpc/native/rk45.c``) against scipy's
``solve_ivp`` (:func:`kmpc.plant.plant_hold_scipy`), per call and in agreement. ``--part training``: an Adam step by
the written-out RK4 (:func:`kmpc.knode.one_step`) against torchdiffeq's ``odeint``, and an epoch of
:func:`kmpc.knode.train` without and with ``keep_best_epoch`` (its full-set evaluation). ``--part prediction``: the
prediction study of notebooks 02 and 05 (:func:`kmpc.study.stages.prediction_study`, on the profile's cached stages
of seed 0) in this process against two worker processes, and whether the two agree bitwise. ``--part theorem1``:
notebook 03's eight cases of Theorem 1's check (:func:`kmpc.study.terminal_sets.terminal_cases`, on the same stages)
the same two ways.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from timeit import repeat

import numpy as np
import torch
from torchdiffeq import odeint

from ..cases import case
from ..knode import make_ensemble, one_step, train
from ..plant import plant_hold, plant_hold_scipy
from ..profiles import ENV_VAR, PROFILES, ROOT, STUDY_VAR, get_profile
from ..results import clean, versions, write_atomic
from ..simulation import controller, reference_window
from ..systems import SYSTEMS, make_system
from . import stages
from .stages import scaled
from .terminal_sets import terminal_cases

REFERENCE = "Opti/MX/IPOPT (reference)"
SAMPLES = {name: case(name).plant_samples for name in SYSTEMS}  # samples per plant call, the paper's cases
PLANT_CALLS, TRAINING_STEPS, TRAINING_EPOCHS = 500, 150, 10  # the defaults
THEOREM1_CASE = "pendulum"  # notebook 03's Theorem 1 check is the pendulum's


def run_nmpc(system_name="pendulum", steps=200, profile=None):
    """``{formulation: solve-time statistics [ms], largest input difference to the reference, failures}``."""
    system = make_system(system_name)
    model = stages.prediction_models(system, profile)["EnKNODE Different"]
    # the reference: the paper-style formulation, exact Hessian, solved tightly; then ours and the real-time iteration beside it
    variants = {REFERENCE: dict(method="opti"),
                f"compiled SQP, exact Hessian, {system.config.mpc.solver} (ours)": dict(),
                "ours, the MPC period as wall-time budget": dict(time_budget=system.mpc_dt),
                "real-time iteration (another controller)": dict(rti=True)}
    ctrls, build = {}, {}
    for name, kw in variants.items():
        t0 = time.perf_counter()
        kw = dict(kw)
        ctrls[name] = controller(system, model, kw.pop("method", "fast"), **kw)
        build[name] = time.perf_counter() - t0
    reference, N, every = ctrls[REFERENCE], ctrls[REFERENCE].N, system.control_every
    x0, x_ref = system.sample_task(np.random.default_rng([0, 99]), (steps + N) * system.mpc_dt)
    X = [x0]
    U = {n: [] for n in variants}
    windows = [reference_window(x_ref, k * every, N, every) for k in range(steps)]
    for k in range(steps):  # the reference's closed loop gives the states
        U[REFERENCE].append(reference(X[-1], windows[k])[0])
        X.append(plant_hold(system, X[-1], U[REFERENCE][-1], every)[-1])
    for n, ctl in ctrls.items():  # then each of the others, in a pass of its own through the same states
        if n != REFERENCE:
            U[n] = [ctl(X[k], windows[k])[0] for k in range(steps)]
    u_ref = np.array(U[REFERENCE])
    scale = np.maximum(np.abs(u_ref), 1e-3 * system.u_max)
    out = {}
    for n, ctl in ctrls.items():
        st = ctl.nmpc.stats
        rel = np.max(np.abs(np.array(U[n]) - u_ref) / scale, axis=1)
        t = 1e3 * np.array(st["times"])
        out[n] = dict(median_ms=float(np.median(t)), p90_ms=float(np.percentile(t, 90)),
                      p99_ms=float(np.percentile(t, 99)), worst_ms=float(t.max()),
                      over_period=int(np.sum(t > 1e3 * system.mpc_dt)),
                      max_rel_diff=float(rel.max()), steps_over_1e5=int(np.sum(rel > 1e-5)),
                      failures=st["failures"], retries=st["retries"], build_s=build[n])
    return out


def best_time(fun, times=3):
    """The shortest of ``times`` wall times of ``fun()`` [s]."""
    return min(repeat(fun, number=1, repeat=times))


def random_calls(system, rng, n):
    """``n`` plant calls ``(x, u)`` of ``system`` where its case study times them (its ``bench_calls``)."""
    return case(system.name).bench_calls(system, rng, n)


# a nominal-MPC closed loop's plant calls, recorded in a process of its own: the NMPC's libraries are built with
# -ffast-math, and loading one turns on flush-to-zero (FTZ/DAZ) for the rest of the process
_CLOSED_LOOP = """import sys, numpy as np
from kmpc.nmpc import PredictionModel
from kmpc.simulation import run_task
from kmpc.systems import make_system
out = {}
for name, k in %r.items():
    s = make_system(name)
    o = run_task(s, PredictionModel("nominal", "nominal"), np.random.default_rng(1), int(sys.argv[1]) * k * s.dt)
    out[name + "_x"], out[name + "_u"] = o["x"][:-1:k], o["u"][::k]
np.savez(sys.argv[2], **out)""" % SAMPLES


def run_plant(n=PLANT_CALLS):
    """Per system: the time of a call [us] of either plant at the states and inputs of a nominal-MPC closed loop
    (min(n, 300) calls, best of 3 passes), and over ``n`` random calls the share of bitwise-identical results
    and the largest absolute difference. The closed loop runs in a subprocess, so this process keeps the
    arithmetic it had (plain IEEE, unless an NMPC was loaded before)."""
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-c", _CLOSED_LOOP, str(min(n, 300)), f"{tmp}/loop.npz"],
                       check=True, cwd=ROOT)
        loop = dict(np.load(f"{tmp}/loop.npz"))
    out = {}
    for name, samples in SAMPLES.items():
        s = make_system(name)
        pairs = list(zip(loop[name + "_x"], loop[name + "_u"]))
        scipy_us, compiled_us = (best_time(lambda: [f(s, x, u, samples) for x, u in pairs]) / len(pairs) * 1e6
                                 for f in (plant_hold_scipy, plant_hold))
        res = [(plant_hold(s, x, u, samples), plant_hold_scipy(s, x, u, samples))
               for x, u in random_calls(s, np.random.default_rng(7), n)]
        out[name] = dict(samples=samples, calls_timed=len(pairs), scipy_us=scipy_us, compiled_us=compiled_us,
                         ratio=scipy_us / compiled_us, random_calls=n,  # bitwise: the sign of zero included
                         share_bitwise=float(np.mean([a.tobytes() == b.tobytes() for a, b in res])),
                         max_abs_diff=float(max(np.max(np.abs(a - b)) for a, b in res)))
    return out


def synthetic_data(system):
    """The training split's size of random transitions ``(x, u, x_next)`` (as many samples as the case study's)."""
    c = system.config.data
    rng = np.random.default_rng(0)
    M = int(round(c.train_fraction * c.samples))
    x, u = rng.standard_normal((M, system.nx)) * 0.3, rng.standard_normal((M, system.nu)) * 0.1
    near_rest = case(system.name).near_rest
    if near_rest is not None:  # e.g. the quadrotor's upright attitude
        x = near_rest(x)
    return x, u, x + 0.01 * rng.standard_normal(x.shape)


def run_training(steps=TRAINING_STEPS, epochs=TRAINING_EPOCHS):
    """Per system, the case study's widths, batch size and Adam settings: an Adam step [ms] by either RK4 route
    (alternating, best of 2 rounds of ``steps``), and whether their losses and gradients are bitwise equal; an
    epoch of ``train`` [s] (over ``epochs``) without and with ``keep_best_epoch``; and the paper profile's
    training time of one ensemble [s], its epochs times that epoch time."""
    out = {}
    for name in SAMPLES:
        s = make_system(name)
        c = s.config.training
        x, u, xn = synthetic_data(s)
        X, U, Y = (torch.as_tensor(a)[:c.batch_size] for a in (x, u, xn))
        t = torch.tensor([0.0, s.dt], dtype=X.dtype)
        routes = {"one_step": lambda ens: one_step(s, ens, X, U, s.dt),
                  "odeint": lambda ens: odeint(lambda _, Z: s.f(Z, U) + ens.residual(Z, U), X.expand(ens.L, *X.shape),
                                               t, method="rk4", options=dict(step_size=s.dt))[-1]}
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as train does
        grads, steppers = {}, {}
        for route, predict in routes.items():
            ens = make_ensemble(s, c.widths, 0, x, u)  # the same initial weights for both routes
            opt = torch.optim.Adam(ens.parameters(), lr=c.lr, weight_decay=c.weight_decay)

            def adam_steps(predict=predict, ens=ens, opt=opt, n=steps):
                for _ in range(n):
                    opt.zero_grad()
                    loss = ((predict(ens) - Y) ** 2).sum(-1).mean(-1)
                    loss.sum().backward()
                    opt.step()
                return [loss.detach()] + [p.grad.clone() for p in ens.parameters()]
            grads[route], steppers[route] = adam_steps(n=1), adam_steps  # the first step's loss and gradients
        rounds = [{r: best_time(f, 1) / steps * 1e3 for r, f in steppers.items()} for _ in range(2)]
        step_ms = {r: min(d[r] for d in rounds) for r in routes}
        torch.set_num_threads(threads)
        epoch_s = [best_time(lambda: train(s, make_ensemble(s, c.widths, 0, x, u), x, u, xn,
                                           replace(c, epochs=epochs, keep_best_epoch=keep), seed=0), 1) / epochs
                   for keep in (False, True)]
        paper_epochs = scaled(c.epochs, PROFILES["paper"].epoch_scale)
        out[name] = dict(samples=len(x), batch_size=c.batch_size, widths=c.widths,
                         step_ms_one_step=step_ms["one_step"], step_ms_odeint=step_ms["odeint"],
                         step_ratio=step_ms["odeint"] / step_ms["one_step"],
                         bitwise_equal=all(torch.equal(a, b) for a, b in zip(grads["one_step"], grads["odeint"])),
                         epoch_s=epoch_s[0], epoch_s_keep_best=epoch_s[1], keep_best_ratio=epoch_s[1] / epoch_s[0],
                         paper_epochs=paper_epochs, paper_s=paper_epochs * epoch_s[0],
                         paper_s_keep_best=paper_epochs * epoch_s[1])
    return out


def run_prediction(profile):
    """Per system: the prediction study in this process and in two worker processes (one BLAS thread each), on
    ``profile``'s stages of its seed (computed first where not cached), and whether the two agree bitwise."""
    out = {}
    for name in SYSTEMS:
        system = make_system(name)
        stages.prediction_models(system, profile)  # the stages first (cached), so that only the study is timed
        stages.test_trajectories(system, profile)
        seconds, studies = {}, {}
        for processes in (1, 2):
            t0 = time.perf_counter()
            studies[processes] = stages.prediction_study(system, profile, processes=processes, cached=False)
            seconds[processes] = time.perf_counter() - t0
        one, two = studies[1], studies[2]
        same = all(np.array_equal(one[k][n], two[k][n]) for k in ("one_step", "n_step") for n in one[k]) and \
            all(one[k] == two[k] for k in ("summary_one_step", "summary_n_step"))
        out[name] = dict(tests=len(one["one_step"]["nominal"]), models=len(one["one_step"]), one_process_s=seconds[1],
                         two_processes_s=seconds[2], ratio=seconds[1] / seconds[2], bitwise_equal=same)
    return out


def run_theorem1(profile):
    """Notebook 03's Theorem 1 cases (four models, two references) one after the other in this process against two
    worker processes (one BLAS thread each), on ``profile``'s stages of its seed, and whether the two agree bitwise."""
    system = make_system(THEOREM1_CASE)
    models = stages.prediction_models(system, profile)  # the stages first (cached), so that only the check is timed
    cases = [(models[name], np.array([theta_r, 0.0])) for name in ("EnKNODE Different", "EnKNODE Equal", "nominal", "true")
             for theta_r in (0.0, 0.5)]
    seconds, rows = {}, {}
    for processes in (1, 2):
        t0 = time.perf_counter()
        rows[processes] = terminal_cases(system, cases, profile.samples(20000), profile.samples(4000),
                                         processes=processes)
        seconds[processes] = time.perf_counter() - t0
    same = all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and np.array_equal(a[2].K, b[2].K)
               and np.array_equal(a[2].P, b[2].P) and a[3:] == b[3:] for a, b in zip(rows[1], rows[2]))
    return {system.name: dict(cases=len(cases), one_process_s=seconds[1], two_processes_s=seconds[2],
                              ratio=seconds[1] / seconds[2], bitwise_equal=same)}


# the printed tables: (header, key, format) per column, one row per system
COLUMNS = dict(
    plant=(("samples", "samples", "d"), ("scipy us", "scipy_us", ".1f"), ("compiled us", "compiled_us", ".2f"),
           ("ratio", "ratio", ".0f"), ("bitwise", "share_bitwise", ".2%"), ("max |diff|", "max_abs_diff", ".3g")),
    training=(("one_step ms", "step_ms_one_step", ".2f"), ("odeint ms", "step_ms_odeint", ".2f"),
              ("ratio", "step_ratio", ".3f"), ("bitwise", "bitwise_equal", ""), ("epoch s", "epoch_s", ".3f"),
              ("keep_best epoch s", "epoch_s_keep_best", ".3f"), ("ratio", "keep_best_ratio", ".2f"),
              ("paper epochs", "paper_epochs", "d"), ("paper s", "paper_s", ".0f"),
              ("keep_best paper s", "paper_s_keep_best", ".0f")),
    prediction=(("tests", "tests", "d"), ("models", "models", "d"), ("1 process s", "one_process_s", ".1f"),
                ("2 processes s", "two_processes_s", ".1f"), ("ratio", "ratio", ".2f"), ("bitwise", "bitwise_equal", "")),
    theorem1=(("cases", "cases", "d"), ("1 process s", "one_process_s", ".1f"), ("2 processes s", "two_processes_s", ".1f"),
              ("ratio", "ratio", ".2f"), ("bitwise", "bitwise_equal", "")))


def add_parser(subparsers):
    b = subparsers.add_parser("bench", help="speed, measured before and after: NMPC solve times (paper-style "
                              "formulation against ours), the compiled true plant, the training step")
    b.add_argument("--part", default="nmpc", choices=("nmpc", "plant", "training", "prediction", "theorem1"),
                   help="nmpc (default): NMPC solve times; plant: compiled RK45 against scipy's; training: "
                        "the written-out RK4 step against odeint's, and an epoch of train; prediction: the "
                        "prediction study in one process against two; theorem1: notebook 03's Theorem 1 "
                        "check in one process against two")
    b.add_argument("--system", default="pendulum", choices=sorted(SYSTEMS), help="(nmpc) the system")
    b.add_argument("--steps", type=int, help="nmpc: MPC steps (200); plant: random calls per system "
                   f"({PLANT_CALLS}); training: timed Adam steps ({TRAINING_STEPS})")
    b.add_argument("--epochs", type=int, default=TRAINING_EPOCHS, help="(training) epochs timed")
    b.add_argument("--profile", choices=sorted(PROFILES), help=f"default ${ENV_VAR}, else quick")
    b.add_argument("--next", action="store_true", help="(nmpc) write into the next study (figures/next/; see "
                                                        "reproduce --next)")
    b.set_defaults(main=main)


def main(args):
    """Run ``args.part``: the NMPC's solve times (:func:`run_nmpc`, ``bench_<system>.json``), else
    :func:`main_part`."""
    if args.part != "nmpc":
        return main_part(args)
    steps = 200 if args.steps is None else args.steps
    if args.next:
        os.environ[STUDY_VAR] = "next"
    prof = get_profile(args.profile)
    out = run_nmpc(args.system, steps, prof)
    ref = out[REFERENCE]["median_ms"]
    print(f"{args.system}: ensemble NMPC (EnKNODE Different), {steps} MPC steps, same state sequence, one run")
    print(f"{'formulation':44s} {'median ms':>10s} {'p90 ms':>8s} {'p99 ms':>8s} {'worst ms':>9s} {'speed-up':>9s} "
          f"{'max rel du':>11s} {'>1e-5':>6s} {'fails':>6s} {'>period':>8s}")
    for n, r in out.items():
        print(f"{n:44s} {r['median_ms']:10.2f} {r['p90_ms']:8.2f} {r['p99_ms']:8.2f} {r['worst_ms']:9.2f} "
              f"{ref / r['median_ms']:8.1f}x {r['max_rel_diff']:11.2e} {r['steps_over_1e5']:6d} {r['failures']:6d} "
              f"{r['over_period']:8d}")
    path = prof.out_dir / f"bench_{args.system}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(clean(dict(steps=steps, versions=versions(), results=out)), indent=1))
    print(f"written to {path}")


def main_part(args):
    """Run ``args.part`` (``plant``, ``training``, ``prediction`` or ``theorem1``), print its table and write
    ``bench_<part>.json``."""
    prof = get_profile(args.profile)
    if min(1 if args.steps is None else args.steps, args.epochs) < 1:
        raise SystemExit("python -m kmpc bench: --steps and --epochs must be at least 1")
    if args.part == "plant":
        sizes = dict(random_calls=PLANT_CALLS if args.steps is None else args.steps)
        out = run_plant(sizes["random_calls"])
        print(f"true plant, scipy's solve_ivp RK45 against the compiled rk45.c, one run: time per call at a "
              f"closed loop's calls, agreement over {sizes['random_calls']} random calls")
    elif args.part == "prediction":
        sizes = dict(profile=prof.name, seed=prof.seed)
        out = run_prediction(prof)
        print(f"the prediction study ({prof.name} profile, seed {prof.seed}'s stages), one run: in this process "
              "against two worker processes")
    elif args.part == "theorem1":
        sizes = dict(profile=prof.name, seed=prof.seed)
        out = run_theorem1(prof)
        print(f"Theorem 1's check of notebook 03 ({prof.name} profile, seed {prof.seed}'s stages), one run: in this "
              "process against two worker processes")
    else:
        sizes = dict(steps=TRAINING_STEPS if args.steps is None else args.steps, epochs=args.epochs)
        out = run_training(**sizes)
        print(f"KNODE training, one run: an Adam step by the written-out RK4 (one_step) against odeint's "
              f"({sizes['steps']} steps), an epoch of train without and with keep_best_epoch ({args.epochs} epochs)")
    columns = COLUMNS[args.part]
    print(f"{'system':10s}" + "".join(f" {h:>{max(len(h), 8)}}" for h, _, _ in columns))
    for name, r in out.items():
        print(f"{name:10s}" + "".join(f" {format(r[k], f):>{max(len(h), 8)}}" for h, k, f in columns))
    path = prof.out_dir / f"bench_{args.part}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(clean(dict(sizes, versions=versions(), results=out)), indent=1))
    print(f"written to {path}")
