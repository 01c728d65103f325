"""`python -m kmpc assign --release DIR` writes what students get and nothing else: the package with the
steps the exercises teach withheld, no solution line anywhere (the package included), no reference,
and a student notebook runs from it with a local check that never says "done" for unfinished work."""
import ast
import json
import os
import pathlib
import re
import subprocess
import sys

import nbformat
import pytest

from kmpc.course import withhold
from kmpc.course.assign import BEGIN, DEFAULT, END, after, source_notebooks, waves
from kmpc.course.grader import exercises
from kmpc.course.kernel import Kernel

ROOT = pathlib.Path(__file__).resolve().parents[1]
MIN_CHARS = 16  # a solution line "over 15 characters"
# a loop's or a condition's header alone (``for k in range(N):``) says nothing of the solution
GENERIC = re.compile(r"(for|while|if) [\w, ]+( in (range\(\w+( [+-] 1)?\)|\w+))?:")


def solution_lines(only=None):
    """The stripped lines over 15 characters between the solution markers of the source notebooks (of the
    exercises ``only``), leaving out those the student copies show too (``for name in VARIANTS:``)."""
    inside, outside = set(), set()
    for path in source_notebooks():
        ex = path.name.split("_")[0]
        for cell in nbformat.read(path, as_version=4).cells:
            if cell.cell_type != "code":
                continue
            region = False
            for line in cell.source.splitlines():
                s = line.strip()
                if s.startswith((BEGIN, END)):
                    region = s.startswith(BEGIN)
                elif s.startswith(DEFAULT):
                    outside.add(s[len(DEFAULT):].strip())
                elif region and (only is None or ex in only):
                    inside.add(s)
                else:
                    outside.add(s)
    return {s for s in inside - outside if len(s) >= MIN_CHARS and not s.startswith("#") and not GENERIC.fullmatch(s)}


def _defined(paths):
    names = set()
    for path in paths:
        tree = ast.parse(path.read_text())
        names |= {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    return names


def reference_names():
    """The functions and classes only the graded checks define (their references among them)."""
    return _defined((ROOT / "exercises" / "checks").glob("*.py")) - _defined((ROOT / "kmpc").rglob("*.py"))


def _release(dest, *exercises_):
    args = [sys.executable, "-m", "kmpc", "assign", "--release", str(dest)]
    if exercises_:
        args += ["--exercises", *exercises_]
    subprocess.run(args, check=True, capture_output=True, cwd=ROOT)
    return dest


@pytest.fixture(scope="module")
def releases(tmp_path_factory):
    """One release per wave (E1 E2; then E3 E4 E5; then E6): ``{wave: folder}``."""
    base = tmp_path_factory.mktemp("release")
    return {tuple(w): _release(base / "-".join(w), *w) for w in waves()}


def _texts(folder):
    for p in folder.rglob("*"):
        if p.is_file():
            yield p, p.read_text(errors="replace")


def test_no_release_holds_a_solution_line_of_its_exercises_anywhere_nor_a_reference(releases):
    refs = reference_names()
    assert {"nominal_reference"} <= refs
    for wave, release in releases.items():
        assert not (release / "exercises" / "source").exists()
        assert sorted(p.name for p in (release / "exercises" / "checks").iterdir()) == [f"{e}.py" for e in wave]
        sol = solution_lines(set(wave))
        assert len(sol) > 5, wave
        for p, text in _texts(release):
            defined = set(re.findall(r"^(?:def|class)\s+(\w+)", text, re.M))
            assert not defined & refs, (p, defined & refs)
            if p.parts[len(release.parts)] != "kmpc":  # the package's assign.py names the markers
                assert BEGIN not in text and END not in text, p
            leaked = sorted(line for line in sol if line in text)
            assert not leaked, (wave, p.relative_to(release), leaked[:5])


# run in the release (its package on the path): every withheld name's source raises and names the exercise
STUBS_RAISE = """import importlib, inspect, json, os, sys
wrong = []
for ex, module, name in json.loads(sys.argv[1]):
    obj = importlib.import_module(module)
    if not os.path.realpath(obj.__file__).startswith(os.path.realpath(os.getcwd()) + os.sep):
        wrong.append([ex, module, name, "imported from outside the release: " + obj.__file__])
        continue
    for part in name.split("."):
        obj = getattr(obj, part)
    src = inspect.getsource(obj)
    if not ("NotImplementedError" in src and ex in src):
        wrong.append([ex, module, name, src[:300]])
print(json.dumps(wrong))"""


def test_every_withheld_function_says_which_exercise_asks_for_it(releases):
    """Each name an exercise withholds is, in its release, a stub that raises and names the exercise (one process a
    release, importing the release's package only)."""
    for wave, release in releases.items():
        named = [[ex, module, name] for ex in wave for module, names in withhold.declared(ex).items() for name in names]
        assert named, wave
        res = subprocess.run([sys.executable, "-c", STUBS_RAISE, json.dumps(named)], capture_output=True, text=True,
                             cwd=release, env=dict(os.environ, PYTHONPATH=str(release)))
        assert res.returncode == 0, (wave, res.stderr[-800:])
        assert json.loads(res.stdout) == [], (wave, res.stdout)


def test_a_later_release_restores_the_functions_of_exercises_past_their_deadline(releases):
    first, second = (releases[tuple(w)] for w in waves()[:2])
    e4 = withhold.declared("E4")["kmpc.stability"]
    e1 = [n for n in withhold.declared("E1").get("kmpc.stability", ()) if n.split(".")[0] not in e4]
    assert e1, "E1 withholds something of kmpc.stability that E4 does not"
    stub = lambda text, name: re.search(rf"def {name.split('.')[-1]}\(.*\n\s+raise NotImplementedError", text)
    text1, text2 = ((r / "kmpc" / "stability.py").read_text() for r in (first, second))
    assert all(stub(text1, n) for n in e1) and not any(stub(text1, n) for n in e4)
    assert all(stub(text2, n) for n in e4) and not any(stub(text2, n) for n in e1)


def test_a_release_names_its_exercises_and_no_two_that_depend_on_each_other(tmp_path):
    for args, said in (([], "--exercises"), (["--exercises", "E9"], "unknown exercise"),
                       (["--exercises", "E1", "E4"], "E4 cannot go out with E1")):
        res = subprocess.run([sys.executable, "-m", "kmpc", "assign", "--release", str(tmp_path / "x"), *args],
                             capture_output=True, text=True, cwd=ROOT)
        assert res.returncode != 0 and said in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert not (tmp_path / "x").exists()


def test_the_waves_respect_every_exercises_after():
    seen = set()
    for wave in waves():
        for ex in wave:
            assert set(after(ex)) <= seen, (ex, after(ex))
        seen |= set(wave)
    assert seen == set(exercises())


@pytest.fixture(scope="module")
def course_data(tmp_path_factory):
    from kmpc.course.grade import prepare_data
    folder = tmp_path_factory.mktemp("course-data")
    prepare_data(folder)
    return folder


@pytest.mark.parametrize("ex", [e for w in waves() for e in w])
def test_each_student_notebook_runs_from_its_release_and_is_not_told_it_is_done(releases, course_data, tmp_path, ex):
    (release,) = [r for w, r in releases.items() if ex in w]
    (path,) = (release / "exercises" / "student").glob(f"{ex}_*.ipynb")
    cells = [c.source for c in nbformat.read(path, as_version=4).cells if c.cell_type == "code"]
    assert cells[-1].strip().startswith("check(")
    cells[-1] = ("import contextlib, io\nbuf = io.StringIO()\nwith contextlib.redirect_stdout(buf):\n"
                 f"    {cells[-1].strip()}\nopen({str(tmp_path / 'out.txt')!r}, 'w').write(buf.getvalue())")
    cells.append(f"import kmpc, pathlib\nassert pathlib.Path(kmpc.__file__).is_relative_to({str(release)!r})")
    env = dict(os.environ, PYTHONPATH=str(release), MPLBACKEND="Agg", KMPC_PROGRESS="0",
               KMPC_COURSE_DATA=str(course_data))
    with Kernel(path.parent, env, sockets_dir=tmp_path) as kernel:
        for source in cells:
            r = kernel.execute(source, 180)
            assert r["status"] == "ok", (ex, source[:80], r)
    out = (tmp_path / "out.txt").read_text()
    assert "public check of form only" in out and "not yet graded" in out, out
    assert "not started" in out and "total" not in out, out  # never "total 8 / 8" for unfinished work
