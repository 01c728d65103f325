"""``python -m kmpc reproduce`` never loses results: it runs in staging and replaces the committed outputs only when
every notebook succeeded, and ends within seconds of an interrupt at any moment; bad profiles are one-line errors.
Each test runs tiny notebooks in a copy of the package."""
import asyncio
import contextlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import nbformat
import pytest
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

REPO = pathlib.Path(__file__).resolve().parent.parent

FIGURE = """import matplotlib.pyplot as plt
from kmpc.plots import save_figure
from kmpc.progress import progress
from kmpc.results import record
fig, ax = plt.subplots()
ax.plot([0, 1], [float(sum(progress(range(3)))), 1.0])
save_figure(fig, "fig_a")"""
RECORD_A = 'record("A", dict(x=1))'
RECORD_B = 'from kmpc.results import record\nrecord("B", dict(y=2))'
REPORT = "from kmpc.study.report import load_results\nassert list(load_results()) == [0, 1]"  # as notebook 07 does
# as notebook 07 does: the seeds of one setup pooled, the seed being run among them (it records its provenance first)
POOLS = "from kmpc.study.report import load_results, pooled\nkeep, excluded = pooled(load_results())\nassert list(keep) == [0], excluded"
# a cell that says it runs (its kernel's pid in the file $CELL_RUNNING), then runs on
RUNNING = 'import os, pathlib, time\npathlib.Path(os.environ["CELL_RUNNING"]).write_text(str(os.getpid()))\ntime.sleep(10 ** 6)'
# on the copy's path: a kernel whose process has started says so ($KERNEL_STARTING) and is slow to become ready
SLOW_KERNEL_START = """import os, pathlib, sys, time
if "ipykernel_launcher" in sys.orig_argv and os.environ.get("KERNEL_STARTING"):
    pathlib.Path(os.environ["KERNEL_STARTING"]).write_text(str(os.getpid()))
    time.sleep(10 ** 6)
"""


def write_notebook(repo, name, *cells, metadata=None):
    nb = new_notebook(cells=[new_markdown_cell(f"# {name}")] + [new_code_cell(c) for c in cells],
                      metadata={"kmpc": metadata} if metadata else {})
    nbformat.write(nb, repo / "notebooks" / f"{name}.ipynb")


@pytest.fixture
def repo(tmp_path, copy_package):
    """A copy of the package with two tiny notebooks and committed outputs of known content (quick and paper)."""
    copy_package(tmp_path)
    (tmp_path / "notebooks").mkdir()
    write_notebook(tmp_path, "01_figure", FIGURE, RECORD_A)
    write_notebook(tmp_path, "02_record", RECORD_B)
    for folder, profile in [("build/quick", "quick"), ("figures", "paper"), ("figures/seeds/seed1", "paper")]:
        (tmp_path / folder).mkdir(parents=True)
        seed = 1 if folder.endswith("seed1") else 0
        (tmp_path / folder / "results.json").write_text(json.dumps(dict(old=1, profile=profile, seed=seed)))
        (tmp_path / folder / "fig_a.png").write_bytes(b"old figure")
    return tmp_path


def environment(repo, **extra):
    """The venv's interpreter and kernel, the package copy in ``repo`` first on the path, no profile set."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("KMPC_")}
    path = f"{pathlib.Path(sys.executable).parent}{os.pathsep}{env['PATH']}"
    return env | dict(PYTHONPATH=str(repo), PATH=path) | extra


def kmpc(repo, *args, **extra):
    return subprocess.run([sys.executable, "-m", "kmpc", *args], cwd=repo, env=environment(repo, **extra),
                          capture_output=True, text=True, timeout=300)


def committed(repo):
    """Every file a run may replace, with its bytes (the staging folder and the package excluded)."""
    files = [p for top in ("notebooks", "figures", "build") for p in (repo / top).rglob("*") if p.is_file()]
    return {p.relative_to(repo): p.read_bytes() for p in files if "staging" not in p.parts}


def results(folder):
    return json.loads((folder / "results.json").read_text())


def test_a_successful_run_replaces_the_committed_outputs_and_says_nothing_else(repo):
    write_notebook(repo, "03_report", REPORT)
    before = committed(repo)
    run = kmpc(repo, "reproduce", "--profile", "quick")
    assert run.returncode == 0, run.stderr
    out = repo / "build" / "quick"
    assert set(results(out)) >= {"A", "B", "run"} and "old" not in results(out), "a full run starts its results afresh"
    assert (out / "fig_a.png").read_bytes().startswith(b"\x89PNG")
    source = pathlib.Path("notebooks/01_figure.ipynb")
    assert committed(repo)[source] == before[source], "quick runs store executed notebooks under build/ only"
    assert not (repo / "build" / "staging").exists()
    for line in (run.stdout + run.stderr).splitlines():
        assert "IPKernelApp" not in line and "WARNING" not in line and "Traceback" not in line, run.stdout + run.stderr
    for path in (out / "seed0" / "notebooks").glob("*.ipynb"):  # no progress bars, no paths, no stderr stored
        outputs = [o for c in nbformat.read(path, as_version=4).cells for o in c.get("outputs", [])]
        assert all(o.get("name") != "stderr" for o in outputs) and "PosixPath" not in json.dumps(outputs), path


def test_a_notebook_that_pools_the_seeds_counts_the_seed_it_runs_in(repo):
    write_notebook(repo, "03_report", POOLS)  # the committed seed 1 records no provenance: it is not pooled
    run = kmpc(repo, "reproduce", "--profile", "paper")
    assert run.returncode == 0, run.stderr
    assert "provenance" in results(repo / "figures")


def test_a_paper_seed_sees_the_other_seeds_and_a_partial_run_adds_up(repo):
    write_notebook(repo, "03_report", REPORT)
    seed0 = (repo / "figures" / "results.json").read_bytes()
    run = kmpc(repo, "reproduce", "--profile", "paper", "--first-seed", "1")
    assert run.returncode == 0, run.stderr
    seed1 = repo / "figures" / "seeds" / "seed1"
    assert {"A", "B", "run"} <= set(results(seed1)) and "old" not in results(seed1)
    assert (repo / "figures" / "results.json").read_bytes() == seed0, "another seed's results are left alone"
    report = (repo / "figures" / "REPORT.md").read_text()
    assert "Seeds pooled: 0," in report and "seed 1, made by other code" in report, "written on the committed one"
    assert (repo / "build" / "paper" / "seed1" / "notebooks" / "03_report.ipynb").exists()

    (seed1 / "results.json").write_text(json.dumps(results(seed1) | dict(kept=1)))
    run = kmpc(repo, "reproduce", "--profile", "paper", "--first-seed", "1", "--only", "02")
    assert run.returncode == 0 and "seed 1: reproduced: 1 result leaves" in run.stdout, run.stdout + run.stderr
    assert "run_partial" not in results(seed1), "a seed the study holds is compared, not replaced"
    run = kmpc(repo, "reproduce", "--profile", "paper", "--first-seed", "1", "--only", "02", "--replace")
    assert run.returncode == 0, run.stderr
    assert {"kept", "B", "run_partial"} <= set(results(seed1)), "a partial run starts from the committed results"


def test_a_seed_the_study_holds_is_compared_and_replaced_only_when_asked(repo):
    """Re-running a published seed reports whether it reproduced the committed results, leaf by leaf, and changes
    nothing committed; a moved leaf is named with both values; ``--replace`` stores the run."""
    seed1 = repo / "figures" / "seeds" / "seed1"
    held = dict(A=dict(x=1), B=dict(y=2), profile="paper", seed=1,
                run=dict(notebook_seconds={"01_figure.ipynb": 1.0, "02_record.ipynb": 1.0}))
    (seed1 / "results.json").write_text(json.dumps(held))
    before = committed(repo)
    run = kmpc(repo, "reproduce", "--profile", "paper", "--first-seed", "1")
    assert run.returncode == 0, run.stderr
    assert "seed 1: reproduced: 2 result leaves of figures/seeds/seed1/results.json bitwise equal" in run.stdout
    assert committed(repo) == before, "a comparison changes nothing committed"

    (seed1 / "results.json").write_text(json.dumps(held | dict(A=dict(x=5))))
    before = committed(repo)
    run = kmpc(repo, "reproduce", "--profile", "paper", "--first-seed", "1")
    assert run.returncode != 0 and "seed 1: NOT reproduced: 1 of 2 result leaves" in run.stdout, run.stdout
    assert "  A/x: 5 -> 1" in run.stdout and "nothing committed was changed" in run.stderr
    assert committed(repo) == before

    run = kmpc(repo, "reproduce", "--profile", "paper", "--first-seed", "1", "--replace")
    assert run.returncode == 0, run.stderr
    assert results(seed1)["A"] == {"x": 1} and "run" in results(seed1)


def test_a_notebook_that_reads_every_seed_runs_with_seed_0_only(monkeypatch, capsys):
    """Notebooks 07 and 08 read every seed's results: seed 0 runs them (its outputs are the stored ones), another
    seed's run leaves them out, so that their checks on the whole study wait until it is whole. (The runs
    themselves are the other tests'; here ``run_seed`` records what each seed would execute.)"""
    from kmpc.__main__ import main
    from kmpc.study import reproduce
    assert [p.name[:2] for p in reproduce.NOTEBOOKS if reproduce.reads_every_seed(p)] == ["07", "08"]
    ran = {}
    monkeypatch.setattr(reproduce, "run_seed", lambda prof, notebooks, **options: ran.setdefault(
        prof.seed, [p.name[:2] for p in notebooks]))
    monkeypatch.setattr(reproduce, "made_by_this_code", lambda prof: False)
    main(["reproduce", "--profile", "quick", "--seeds", "2"])
    assert ran == {0: ["01", "02", "03", "04", "05", "06", "07", "08"], 1: ["01", "02", "03", "04", "05", "06"]}
    ran.clear()
    main(["reproduce", "--profile", "quick", "--first-seed", "1", "--only", "07", "08"])
    assert ran == {} and "seed 1: nothing to run (07_report.ipynb, 08_what_the_results_depend_on.ipynb read every " \
        "seed's results and run with seed 0)" in capsys.readouterr().out


def test_a_run_resumes_where_the_results_of_this_code_end_and_never_mixes_in_other_code(repo):
    run = kmpc(repo, "reproduce", "--profile", "quick")
    assert run.returncode == 0, run.stderr
    out = repo / "build" / "quick" / "results.json"
    made = json.loads(out.read_text())
    from kmpc.systems import SYSTEMS
    assert set(made["provenance"]) == set(SYSTEMS)
    assert set(made["provenance"]["pendulum"]["closed_loop"]) == {"key", "setup", "code"}

    # results of this code, none of whose stages is in this clone's cache (a fresh clone's): computed here
    run = kmpc(repo, "reproduce", "--profile", "quick")
    assert run.returncode == 0 and "made by this code and these parameters, elsewhere" in run.stdout, run.stdout
    made = json.loads(out.read_text())
    touch = ("from kmpc.profiles import get_profile\nfrom kmpc.study import stages\nfrom kmpc.systems import SYSTEMS, "
             "make_system\nfor s in SYSTEMS:\n    for st in stages.STAGES:\n        p = stages.cache_path(make_system(s), "
             "st, get_profile('quick'))\n        p.parent.mkdir(parents=True, exist_ok=True)\n        p.touch()")
    subprocess.run([sys.executable, "-c", touch], cwd=repo, env=environment(repo), check=True)
    run = kmpc(repo, "reproduce", "--profile", "quick", "--seeds", "2")
    assert run.returncode == 0, run.stderr
    assert "seed 0: its committed results were made by this code and these parameters, in this clone; skipped" \
        in run.stdout, run.stdout
    assert json.loads(out.read_text()) == made, "seed 0 was skipped, its results untouched"
    seed1 = json.loads((repo / "build" / "quick" / "seed1" / "results.json").read_text())
    assert seed1["provenance"]["pendulum"]["data"]["setup"] == made["provenance"]["pendulum"]["data"]["setup"]
    assert seed1["provenance"]["pendulum"]["data"]["key"] != made["provenance"]["pendulum"]["data"]["key"]

    with open(repo / "kmpc" / "plant.py", "a") as f:  # the plant's code changes: what the data stage runs
        f.write("\nCHANGED = 1\n")
    run = kmpc(repo, "reproduce", "--profile", "quick", "--only", "02")
    assert run.returncode != 0 and "made by other code" in run.stderr, run.stderr
    assert json.loads(out.read_text()) == made, "a partial run never adds to results of other code"
    run = kmpc(repo, "reproduce", "--profile", "quick")
    assert run.returncode == 0 and "skipped" not in run.stdout, run.stdout + run.stderr
    now = json.loads(out.read_text())["provenance"]["pendulum"]
    assert now["data"]["code"] != made["provenance"]["pendulum"]["data"]["code"]
    assert now["ensemble"]["code"] != made["provenance"]["pendulum"]["ensemble"]["code"], "its data's code is its own"


def test_the_next_study_is_made_beside_the_published_one_and_promoted_only_when_whole(repo):
    """``--next`` writes a study of its own (figures/next/, its notebooks there too) that reads only its own seeds
    and leaves the published one as it is; ``--promote`` refuses, changing nothing, until it holds every seed the
    published study holds, each whole (partial runs may add up to it), and then moves it in whole."""
    write_notebook(repo, "03_seen", "from kmpc.study.report import load_results\nfrom kmpc.results import record\n"
                   "record('seen', dict(seeds=list(load_results())))")
    before = committed(repo)
    run = kmpc(repo, "reproduce", "--profile", "paper", "--next")
    assert run.returncode == 0, run.stderr
    nxt = repo / "figures" / "next"
    assert {"A", "B", "run", "provenance"} <= set(results(nxt)) and results(nxt)["seen"] == {"seeds": [0]}, \
        "the next study's seed 0 sees its own study only"
    assert (nxt / "fig_a.png").read_bytes().startswith(b"\x89PNG") and (nxt / "notebooks" / "01_figure.ipynb").exists()
    after = committed(repo)
    assert {p: b for p, b in after.items() if "next" not in p.parts and "cache" not in p.parts} == \
        {p: b for p, b in before.items()}, "the published study and the stored notebooks are left as they were"

    refused = kmpc(repo, "reproduce", "--promote")
    assert refused.returncode != 0 and "not whole yet, nothing was changed" in refused.stderr, refused.stderr
    assert "seed 1: figures/next/seeds/seed1/results.json" in refused.stderr and committed(repo) == after
    assert kmpc(repo, "reproduce", "--promote", "--next").returncode != 0, "--promote takes no other option"

    # seed 1 in two partial runs: the first leaves it incomplete, the two add up to the whole seed
    run = kmpc(repo, "reproduce", "--profile", "paper", "--next", "--first-seed", "1", "--only", "01")
    assert run.returncode == 0, run.stderr
    refused = kmpc(repo, "reproduce", "--promote")
    assert refused.returncode != 0 and "seed 1: figures/next/seeds/seed1/results.json" in refused.stderr
    run = kmpc(repo, "reproduce", "--profile", "paper", "--next", "--first-seed", "1", "--only", "02", "03")
    assert run.returncode == 0, run.stderr
    assert results(nxt / "seeds" / "seed1")["seen"] == {"seeds": [0, 1]}
    (repo / "figures" / "bench_x.json").write_text("{}")  # a file of the published study that no seed writes
    refused = kmpc(repo, "reproduce", "--promote")
    assert refused.returncode != 0 and "figures/next/bench_x.json (the published study holds figures/bench_x.json)" \
        in refused.stderr, refused.stderr
    (nxt / "bench_x.json").write_text('{"next": 1}')
    made = {p.relative_to(nxt): p.read_bytes() for p in nxt.rglob("*") if p.is_file()}
    run = kmpc(repo, "reproduce", "--promote")
    assert run.returncode == 0 and "promoted the next study" in run.stdout, run.stderr
    assert not nxt.exists()
    assert results(repo / "figures") == json.loads(made[pathlib.Path("results.json")]) and "old" not in \
        results(repo / "figures" / "seeds" / "seed1")
    assert (repo / "notebooks" / "01_figure.ipynb").read_bytes() == made[pathlib.Path("notebooks/01_figure.ipynb")]
    assert "Seeds pooled: 0, 1" in (repo / "figures" / "REPORT.md").read_text()
    assert (repo / "figures" / "bench_x.json").read_text() == '{"next": 1}'


def test_a_seed_that_would_complete_a_study_of_other_code_stops_at_once(repo):
    """A paper seed 0 with a notebook that checks the whole study (07's kind), where the other committed seeds were
    made by other code: it would fail there after the whole seed, so it stops before anything runs, says why and
    what to do, and changes nothing."""
    nb = new_notebook(cells=[new_code_cell("raise AssertionError('must not run')")],
                      metadata={"kmpc": {"reads_every_seed": True}})
    nbformat.write(nb, repo / "notebooks" / "03_whole_study.ipynb")
    before = committed(repo)
    run = kmpc(repo, "reproduce", "--profile", "paper")
    assert run.returncode != 0 and "holds seeds made by other code than this checkout's (seeds 1)" in run.stderr
    assert "reproduce --next" in run.stderr and "Nothing was changed" in run.stderr and committed(repo) == before

def test_a_failing_notebook_changes_nothing_committed(repo):
    write_notebook(repo, "02_record", RECORD_B, 'raise ValueError("boom")')
    before = committed(repo)
    run = kmpc(repo, "reproduce", "--profile", "quick")
    assert run.returncode != 0
    assert committed(repo) == before
    staging = repo / "build" / "staging" / "quick-seed0"
    assert "reproduce failed in 02_record.ipynb, cell 3 of 3" in run.stderr and "ValueError: boom" in run.stderr
    assert f"partial outputs are in {staging}/" in run.stderr
    assert "B" in results(staging / "build" / "quick"), "the partial outputs are kept in staging"


def test_a_cell_that_never_ends_stops_the_run_at_its_time_limit_and_changes_nothing(repo):
    # the cell would never end: that the run ends at all (kmpc's own time-out is a hang guard) is the limit working.
    # The limit leaves the first cell, which runs as the kernel has just started, time on a loaded machine
    # (measured: over 5 s once in CI)
    write_notebook(repo, "02_record", RECORD_B, "import time\ntime.sleep(10 ** 6)", "print('never reached')")
    before = committed(repo)
    run = kmpc(repo, "reproduce", "--profile", "quick", "--cell-timeout", "15")
    assert run.returncode != 0, "the run stops at the cell's limit"
    assert "reproduce stopped in 02_record.ipynb, cell 3 of 4 (import time): it ran longer than the time limit of " \
        "a cell, 15 s (--cell-timeout SECONDS sets another)" in run.stderr, run.stderr
    assert "nothing committed was changed" in run.stderr and committed(repo) == before
    bad = kmpc(repo, "reproduce", "--profile", "quick", "--cell-timeout", "0")
    assert bad.returncode != 0 and "--cell-timeout must be a positive number of seconds, got 0.0" in bad.stderr


def start(repo, **extra):
    """``reproduce --profile quick`` in a session of its own (so that the test can kill all of it)."""
    return subprocess.Popen([sys.executable, "-m", "kmpc", "reproduce", "--profile", "quick"], cwd=repo,
                            env=environment(repo, **extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def wait_for(path, proc, seconds=120):
    """Whether ``path`` appears within ``seconds`` while ``proc`` runs (a bounded poll)."""
    deadline = time.monotonic() + seconds
    while not path.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    return path.exists()


def pid_in(path):
    with contextlib.suppress(OSError, ValueError):
        return int(path.read_text())
    return None


def alive(pid):
    """Whether process ``pid`` runs (a zombie does not)."""
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def gone_within(pid, seconds):
    deadline = time.monotonic() + seconds
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    return not alive(pid)


@contextlib.contextmanager
def killed_afterwards(proc, *pid_files):
    """Whatever happens in the test, kill the run (its session) and the kernels named in ``pid_files`` (theirs)."""
    try:
        yield
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        for pid in filter(None, map(pid_in, pid_files)):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pid, signal.SIGKILL)
        proc.wait(timeout=60)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_an_interrupted_or_killed_run_changes_nothing_committed(repo, sig, tmp_path):
    write_notebook(repo, "02_record", RECORD_B, RUNNING)
    before = committed(repo)
    running = tmp_path / "cell_running"
    proc = start(repo, CELL_RUNNING=str(running))
    with killed_afterwards(proc, running):
        assert wait_for(running, proc), "the second notebook's cell never ran"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)  # the cell never ends: the run ends by the signal (a hang guard)
        assert proc.returncode != 0
        assert committed(repo) == before
        if sig == signal.SIGINT:
            assert "reproduce interrupted in 02_record.ipynb" in err and "nothing committed was changed" in err, err
            assert gone_within(pid_in(running), 60), "the kernel outlived the run"


def test_an_interrupt_while_the_kernel_starts_ends_the_run_and_the_kernel(repo, tmp_path):
    (repo / "sitecustomize.py").write_text(SLOW_KERNEL_START)
    before = committed(repo)
    starting = tmp_path / "kernel_starting"
    proc = start(repo, KERNEL_STARTING=str(starting))
    with killed_afterwards(proc, starting):
        assert wait_for(starting, proc), "the first notebook's kernel never started"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)  # the kernel's start never ends: the run ends by Ctrl-C (a hang guard)
        assert proc.returncode != 0 and "reproduce interrupted in 01_figure.ipynb" in err, err
        assert committed(repo) == before
        assert gone_within(pid_in(starting), 60), "the starting kernel outlived the run"


def test_a_kernel_killed_before_its_launch_is_never_launched():
    """The other side of the race: Ctrl-C before the kernel process exists."""
    from kmpc.study.runner import KillableKernel, current_interpreter_specs
    km = KillableKernel(kernel_name="python3", kernel_spec_manager=current_interpreter_specs())
    km.kill()
    try:
        with pytest.raises(RuntimeError, match="interrupted before"):
            asyncio.run(km.start_kernel())
        assert not km.has_kernel
    finally:
        km.cleanup_connection_file()


@pytest.mark.parametrize("command", [["reproduce"], ["reproduce", "--profile", "quick"], ["report"], ["sensitivity"],
                                     ["bench", "--profile", "quick"], ["clean", "--profile", "quick"]])
def test_an_unknown_profile_or_seed_is_a_one_line_error_for_every_command(monkeypatch, command):
    """Before any work: the exit carries the one line Python prints instead of a traceback."""
    import importlib

    from kmpc.__main__ import COMMANDS, main
    for module in COMMANDS.values():
        monkeypatch.setattr(importlib.import_module(module), "main", lambda args: pytest.fail("the command ran with a bad environment"))
    monkeypatch.setenv("KMPC_PROFILE", "bogus")
    with pytest.raises(SystemExit) as exit_:
        main(command)
    assert "'bogus'" in str(exit_.value.code) and "['paper', 'quick']" in str(exit_.value.code)
    monkeypatch.setenv("KMPC_PROFILE", "quick")
    monkeypatch.setenv("KMPC_SEED", "-1")
    with pytest.raises(SystemExit) as exit_:
        main(command)
    assert "KMPC_SEED must be a non-negative integer, got -1" in str(exit_.value.code)


def test_clean_lists_then_removes_stale_cache_entries(repo):
    stale = repo / "build" / "quick" / "seed3" / "cache" / "stale.pkl"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"")
    run = kmpc(repo, "clean", "--profile", "quick", "--all-seeds", "--dry-run")
    assert run.returncode == 0, run.stderr
    assert f"would remove {stale}" in run.stdout and "seeds 0, 3" in run.stdout and stale.exists()
    run = kmpc(repo, "clean", "--profile", "quick", "--all-seeds")
    assert run.returncode == 0 and f"removed {stale}" in run.stdout and not stale.exists(), run.stderr
    run = kmpc(repo, "clean", "--profile", "quick", "--all-seeds")
    assert run.returncode == 0 and "removed 0 stale cache entries" in run.stdout, run.stderr


# a notebook that names a system and its prediction stages: reproduce computes those first, in a process group
USES_STAGES = 'if False:\n    stages.trained_ensemble(make_system("pendulum"))'
# on the copy's path: the prefetch's process says it runs ($PREFETCH_RUNNING), then runs on, or fails ($PREFETCH_FAILS)
SLOW_PREFETCH = """import os, pathlib, sys, time
if any("compute_stages" in a for a in sys.orig_argv) and os.environ.get("PREFETCH_RUNNING"):
    pathlib.Path(os.environ["PREFETCH_RUNNING"]).write_text(str(os.getpid()))
    if os.environ.get("PREFETCH_FAILS"):
        print("RuntimeError: no data", file=sys.stderr, flush=True)
        os._exit(3)
    time.sleep(10 ** 6)
"""


def test_the_notebooks_declare_the_prediction_stages_their_code_uses():
    """Each notebook's metadata names the systems whose prediction stages its code calls (``reproduce`` computes
    those first, side by side), and the part of the study it belongs to."""
    import re

    from kmpc.study.runner import notebook_metadata, prefetch_systems
    from kmpc.study.seeds import NOTEBOOKS

    calls = re.compile(r"stages\.(trained_ensemble|ensemble_weights|prediction_models|prediction_study)\(")
    for path in NOTEBOOKS:
        code = "\n".join(c.source for c in nbformat.read(path, as_version=4).cells if c.cell_type == "code")
        named = sorted(set(re.findall(r'make_system\("(\w+)"\)', code))) if calls.search(code) else []
        assert prefetch_systems([path]) == named, path.name
        meta = notebook_metadata(path)
        assert meta.get("reads_every_seed") or meta.get("study_part") in ("prediction", "closed_loop"), path.name
    from kmpc.cases import CASES
    from kmpc.systems import SYSTEMS
    assert prefetch_systems(NOTEBOOKS) == list(SYSTEMS)
    assert prefetch_systems([p for p in NOTEBOOKS if p.name in CASES["quadrotor"].notebooks]) == ["quadrotor"]
    assert prefetch_systems([p for p in NOTEBOOKS if p.name[:2] in ("01", "07")]) == []


@pytest.mark.parametrize("fails", [False, True])
def test_an_interrupted_or_failed_prefetch_ends_the_run_and_its_processes(repo, tmp_path, fails):
    write_notebook(repo, "02_record", RECORD_B, USES_STAGES, metadata={"prediction_stages_of": ["pendulum"]})
    (repo / "sitecustomize.py").write_text(SLOW_PREFETCH)
    before = committed(repo)
    running = tmp_path / "prefetch_running"
    proc = start(repo, PREFETCH_RUNNING=str(running), **(dict(PREFETCH_FAILS="1") if fails else {}))
    with killed_afterwards(proc, running):
        assert wait_for(running, proc), "the prediction stages were never computed"
        if not fails:
            proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)  # the prefetch never ends: the run ends by the signal (a hang guard)
        assert proc.returncode != 0 and committed(repo) == before
        if fails:
            assert "RuntimeError: no data" in err, err
            assert "reproduce failed while computing the prediction stages of pendulum (exit code 3" in err, err
        else:
            assert "reproduce interrupted while computing the prediction stages of pendulum" in err, err
        assert gone_within(pid_in(running), 60), "the prefetch outlived the run"


def test_a_run_during_which_the_code_changes_publishes_nothing(repo):
    write_notebook(repo, "02_record", RECORD_B, 'open("../kmpc/plant.py", "a").write("\\nCHANGED_MID_RUN = 1\\n")')
    before = committed(repo)
    run = kmpc(repo, "reproduce", "--profile", "quick")
    assert run.returncode != 0 and "the code or parameters changed while seed 0 ran" in run.stderr, run.stderr
    assert committed(repo) == before


def test_the_next_study_is_not_asked_for_a_seeds_figure_of_a_notebook_that_seed_no_longer_runs(tmp_path, monkeypatch):
    """Notebook 08 reads every seed and runs with seed 0 only: its figures in another seed's folder of the published
    study (from when every seed ran it) are not missing from the next study; a figure of 04 there is."""
    from kmpc.study import seeds
    assert seeds.figures_saved(seeds.ROOT / "notebooks" / "08_what_the_results_depend_on.ipynb") == {"mismatch.png",
                                                                                                "sensitivity.png"}
    pub, nxt = tmp_path / "figures", tmp_path / "figures" / "next"
    for d in (pub / "seeds" / "seed1", nxt / "seeds" / "seed1", nxt / "notebooks"):
        d.mkdir(parents=True)
    for name in ("cl_plots.png", "sensitivity.png", "mismatch.png"):
        (pub / "seeds" / "seed1" / name).write_bytes(b"png")
    for p in seeds.NOTEBOOKS:
        (nxt / "notebooks" / p.name).write_text("{}")
    monkeypatch.setattr(seeds, "ROOT", tmp_path)
    monkeypatch.setattr(seeds, "load_results", lambda d: {})
    monkeypatch.setattr(seeds, "made_whole_by_this_code", lambda prof, ran: True)
    assert seeds.missing_from_next(pub, nxt) == [
        "figures/next/seeds/seed1/cl_plots.png (the published study holds figures/seeds/seed1/cl_plots.png)"]
    (nxt / "seeds" / "seed1" / "cl_plots.png").write_bytes(b"png")
    assert seeds.missing_from_next(pub, nxt) == []
