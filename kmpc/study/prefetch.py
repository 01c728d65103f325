"""The stages a seed's notebooks need, computed before the notebooks run: every system at once, on two workers.

``reproduce`` reads in the notebooks' code which systems' stages they call (:func:`needed`): the prediction stages
(data, ensemble, weights, test set) and the closed-loop study. It computes them first, into the stage cache that
the notebooks then read, as one queue of tasks on a local Dask cluster of two single-threaded workers, one per
core: each system's prediction stages, then its closed-loop study's tasks (:func:`kmpc.study.stages.closed_loop_runs`
sends its compilations and runs to the same cluster). So the pendulum's closed loops start while the quadrotor is
still training, and no core waits for the other system's longer training or a study's last runs.

The numbers are those of a run without it, bitwise: every task has its own seed and one thread wherever it runs
(:mod:`kmpc.study.cluster`), and the cache keys do not depend on where a stage was computed. Two workers on two
cores, and nothing else computing meanwhile, so the solve times the closed loops record are measured as in the
notebooks' own pool. Not with a scheduler of the user's (its workers would fill their own caches).
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

from tqdm import tqdm

from .cluster import ONE_THREAD, environment, scheduler_address
from .stopping import wait_or_stop

# what a notebook calls when it needs a system's prediction stages, and its closed-loop study
CALLS = dict(prediction=re.compile(r"stages\.(trained_ensemble|ensemble_weights|prediction_models|prediction_study)\("),
             closed_loop=re.compile(r"stages\.closed_loop_runs\("))
PREDICTION = ("ensemble_weights", "test_trajectories")  # with what they depend on (the data, the ensemble)
WORKERS = 2
# Dask's defaults that slow the training (measured, a pendulum training of 20 epochs in a worker: 2.3 times
# as long as in a local process; each alone 1.1-2.4 times): its nanny sets MALLOC_TRIM_THRESHOLD_=65536 in
# the workers, which returns freed memory to the system at once (torch frees many small tensors every
# step), and its workers sample their threads' stacks every 10 ms. Neither changes a number.
WORKER_CONFIG = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                 "distributed.worker.profile.enabled": False}


def needed(notebooks):
    """``{"prediction": [system, ...], "closed_loop": [...]}``: the systems (``make_system("...")``) of the notebooks
    whose code calls their prediction stages, and those whose code calls their closed-loop study."""
    out = {kind: set() for kind in CALLS}
    for path in notebooks:
        cells = json.loads(path.read_text())["cells"]
        code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
        systems = re.findall(r'make_system\("(\w+)"\)', code)
        for kind, call in CALLS.items():
            if call.search(code):
                out[kind].update(systems)
    out["prediction"] |= out["closed_loop"]  # a closed loop controls with the trained models
    return {kind: sorted(names) for kind, names in out.items()}


def prefetch(prof, notebooks, staging):
    """Compute the stages of :func:`needed` for ``prof`` in a process of its own (:func:`compute_stages`), which
    writes its log into ``staging``; returns the seconds it took (0: nothing to do).

    The process has its own process group, so that an interrupt ends it and its workers as it ends a kernel."""
    need = needed(notebooks)
    if not need["prediction"] or scheduler_address():
        return 0.0
    what = ", ".join(need["prediction"])
    code = (f"from kmpc.study.prefetch import compute_stages; "
            f"compute_stages({prof.name!r}, {prof.seed}, {need['prediction']!r}, {need['closed_loop']!r})")
    log = staging / "prefetch.log"
    t0 = time.time()
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=out, stderr=subprocess.STDOUT, start_new_session=True)

        def kill():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        stopped = wait_or_stop(lambda: proc.poll() is None, kill)
    text = log.read_text(errors="replace")
    log.unlink()
    if stopped:
        raise SystemExit(f"reproduce interrupted while computing the stages of {what}: nothing committed was changed")
    if proc.returncode != 0:
        print(text, end="", file=sys.stderr)
        raise SystemExit(f"reproduce failed while computing the stages of {what} (exit code {proc.returncode}, its "
                         "output above): nothing committed was changed")
    seconds = time.time() - t0
    closed = f" (closed loops: {', '.join(need['closed_loop'])})" if need["closed_loop"] else ""
    tqdm.write(f"stages of {what}{closed}: {seconds:.0f} s")
    return seconds


def compute_stages(profile, seed, prediction, closed_loop, workers=WORKERS):
    """The prediction stages of the systems ``prediction`` and the closed-loop studies of ``closed_loop``, of
    profile ``profile`` and ``seed``, on a local Dask cluster of ``workers`` single-threaded workers (the
    prefetch's job). One thread per system submits its work, in order; the cluster runs both systems' tasks
    side by side, the longest training first."""
    import dask
    from distributed import Client, LocalCluster

    with dask.config.set(WORKER_CONFIG), environment(ONE_THREAD):  # the workers read both when they start
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    failures = []
    with cluster, Client(cluster) as client:
        # the quadrotor's training is the longest: its first stage is submitted first, so that it starts first
        order = sorted(prediction, key=lambda s: s != "quadrotor")
        first = {s: client.submit(_compute_stage, (profile, seed, s, PREDICTION[0]), pure=False) for s in order}

        def lane(system):  # one system's stages one after another (they share its data)
            try:
                first[system].result()
                for stage in PREDICTION[1:]:
                    client.submit(_compute_stage, (profile, seed, system, stage), pure=False).result()
                if system in closed_loop:
                    _closed_loop(profile, seed, system, client)
            except BaseException as err:  # the main thread reports it
                failures.append((system, err))
        threads = [threading.Thread(target=lane, args=(s,), name=s, daemon=True) for s in order]
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads) and not failures:
            time.sleep(0.2)
    # a failure leaves here with the cluster closed, which ends the other lane's tasks too
    if failures:
        system, err = failures[0]
        raise RuntimeError(f"the stages of {system} failed: {type(err).__name__}: {err}") from err


def _compute_stage(args):
    import torch

    from ..profiles import get_profile
    from ..systems import make_system
    from . import stages
    profile, seed, system, stage = args
    torch.set_num_threads(1)
    getattr(stages, stage)(make_system(system), get_profile(profile, seed))


def _closed_loop(profile, seed, system, client):
    """The closed-loop study of ``system``, its tasks sent to ``client``'s cluster (cached as the notebooks' own)."""
    from ..profiles import get_profile
    from ..systems import make_system
    from . import stages
    stages.closed_loop_runs(make_system(system), profile=get_profile(profile, seed), scheduler=client)
