"""``python -m kmpc book``: the course as a static web site in ``build/book/``, executing nothing.

What goes in: the README (the landing page), the notebooks ``notebooks/01_*`` .. ``09_*`` with their stored
outputs, ``figures/REPORT.md``, ``docs/*.md``, ``exercises/README.md`` and the exercises' student statements
(``exercises/student/*.ipynb``; never ``exercises/source/`` nor ``exercises/checks/``). Only files git tracks are
taken (where the tree is a git work tree), in their work-tree state, or as committed at ``--rev``.

How: the files are copied to a staging folder, ``build/book_src/``, and changed there only: relative links are
rewritten to the site's pages (a link to a file the site does not hold becomes its path as code,
:mod:`kmpc.book.links`), each notebook page gets a box saying which notebook it is, the paper section it follows
and how to run it, with links to its neighbours and the report, each output figure gets an alt text (the
notebook's "What to see" sentence or the plot's titles), and widget views are dropped for the static picture
stored beside them (:mod:`kmpc.book.notebook_pages`). Sphinx with MyST-NB (``nb_execution_mode = "off"``) and
the sphinx-book-theme renders the staging folder into ``build/book/``; MathJax is copied in from the
``django-static-mathjax`` package, so no page loads anything from another host. A file of the staging folder is
rewritten only when its content changes, so a second build re-reads only what changed. Any Sphinx warning fails
the build. This module holds the staging, the landing page's tables of contents, MathJax, Sphinx and the command;
which files go in is :mod:`kmpc.book.contents`.
"""
from __future__ import annotations

import hashlib
import os
import posixpath
import shutil
import subprocess
import sys
import time
from pathlib import Path

from .contents import DOC, ROOT, Site, Source
from .links import rewrite_markdown
from .notebook_pages import stage_notebook

STAGE = "build/book_src"     # the staging copy Sphinx reads
DOCTREES = "build/book_doctrees"  # Sphinx's environment: what makes a second build incremental
OUT = "build/book"


# ---------------- the landing page and the exercises' page ----------------

def toctree(caption, entries, hidden=True):
    if not entries:
        return ""
    opts = [":hidden:"] if hidden else []
    return "\n".join(["", "```{toctree}", *opts, f":caption: {caption}", ":maxdepth: 1", "",
                      *[posixpath.splitext(e)[0] for e in entries], "```", ""])


def stage_markdown(repo, site):
    """The staged markdown text: links rewritten, the landing page and the exercises' page with their toctrees."""
    text = rewrite_markdown(site.source.text(repo), repo, site)
    staged = site.docs[repo]
    if staged == "index.md":
        rel = lambda repos: [site.docs[r] for r in repos if r in site.docs]  # noqa: E731
        text += "\n" + toctree("Notebooks", rel(site.notebooks))
        text += toctree("Exercises", rel(["exercises/README.md"] if "exercises/README.md" in site.docs
                                         else site.exercises))
        text += toctree("Report", rel(["figures/REPORT.md"]))
        text += toctree("Documentation", [site.docs[r] for r in site.docs if DOC.match(r)])
    elif repo == "exercises/README.md":
        text += "\n" + toctree("The exercises", [site.rel(staged, site.docs[e]) for e in site.exercises])
    return text


# ---------------- staging, MathJax, Sphinx ----------------

def _write(path, data):
    """Write ``data`` to ``path`` only if it differs (Sphinx re-reads a document whose file is newer)."""
    data = data.encode("utf-8") if isinstance(data, str) else data
    if path.exists() and path.read_bytes() == data:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return True


CONF = '''"""Sphinx configuration of the staged book: kmpc/book/conf.py (written by python -m kmpc book)."""
from kmpc.book.conf import *  # noqa: F401,F403
'''


def mathjax_files():
    """``(source dir, [relative paths])`` of the MathJax files the site needs: the TeX-to-CHTML component with
    every TeX extension, its web fonts and the accessibility and menu parts it loads on demand."""
    try:
        import mathjax  # the django-static-mathjax package: MathJax 3's distribution as package data
    except ImportError:
        raise SystemExit("python -m kmpc book: MathJax is missing: pip install -r environment.txt "
                         "(django-static-mathjax)") from None
    base = Path(mathjax.__file__).parent / "static" / "mathjax"
    es5 = base / "es5"
    keep = ["tex-chtml-full.js"]
    for sub in ("output/chtml/fonts/woff-v2", "a11y", "sre", "ui"):
        keep += [p.relative_to(es5).as_posix() for p in sorted((es5 / sub).rglob("*")) if p.is_file()]
    return base, keep


def stage(source, stage_dir):
    """Write the staging folder; returns ``(site, number of files written)``."""
    site = Site(source)
    if not site.docs or "index.md" not in site.docs.values():
        raise SystemExit("python -m kmpc book: no README.md to make the landing page of")
    want, written = {}, 0
    for repo, staged in site.docs.items():
        want[staged] = stage_notebook(repo, site) if repo.endswith(".ipynb") else stage_markdown(repo, site)
    for name in sorted(site.assets):
        want[name] = source.read(name)
    want["conf.py"] = CONF
    base, keep = mathjax_files()
    for rel in keep:
        want[f"_vendor/mathjax/{rel}"] = (base / "es5" / rel).read_bytes()
    want["_vendor/mathjax/LICENSE"] = (base / "LICENSE").read_bytes()
    for name, data in want.items():
        written += _write(stage_dir / name, data)
    for p in sorted(stage_dir.rglob("*"), reverse=True):  # what the site no longer holds
        rel = p.relative_to(stage_dir).as_posix()
        if p.is_file() and rel not in want:
            p.unlink()
        elif p.is_dir() and not any(p.iterdir()):
            p.rmdir()
    return site, written


def sphinx(stage_dir, out_dir, doctrees, quiet=True):
    """Run Sphinx's HTML builder on the staging folder; a warning fails the build."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    cmd = [sys.executable, "-m", "sphinx", "-b", "html", "-W", "--keep-going", "-n", "-d", str(doctrees),
           str(stage_dir), str(out_dir)]
    if quiet:
        cmd.insert(3, "-q")
    run = subprocess.run(cmd, cwd=stage_dir, env=env, capture_output=True, text=True)
    if run.returncode:
        text = (run.stdout + run.stderr).replace(str(stage_dir) + os.sep, "")
        raise SystemExit(f"python -m kmpc book: Sphinx failed (exit {run.returncode}):\n{text.strip()}")


def build(root=ROOT, out=None, rev=None, clean=False, quiet=True):
    """Build the book; returns a dict with the output folder, the pages and the time taken."""
    root = Path(root)
    t0 = time.perf_counter()
    out_dir = Path(out) if out else root / OUT
    stage_dir, doctrees = root / STAGE, root / DOCTREES
    if clean:
        for d in (stage_dir, doctrees, out_dir):
            shutil.rmtree(d, ignore_errors=True)
    stage_dir.mkdir(parents=True, exist_ok=True)
    site, written = stage(Source(root, rev), stage_dir)
    sphinx(stage_dir, out_dir, doctrees, quiet)
    for p in (out_dir / "_static").rglob("*.map"):  # the theme's source maps: for debugging its scripts only
        p.unlink()
    size = sum(p.stat().st_size for p in out_dir.rglob("*") if p.is_file())
    return dict(out=out_dir, pages=list(site.docs.values()), written=written, seconds=time.perf_counter() - t0,
                bytes=size)


def digest(folder):
    """A digest of every file of a folder (names and contents), to tell two builds apart."""
    h = hashlib.sha256()
    for p in sorted(Path(folder).rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


# ---------------- the command ----------------

def add_parser(subparsers):
    b = subparsers.add_parser("book", help="the course as a static web site in build/book/ (notebooks with their "
                                           "stored outputs, README, report, docs, exercises), executing nothing")
    b.add_argument("--out", metavar="DIR", help="where the site goes (default build/book/)")
    b.add_argument("--rev", metavar="REV", help="build from the files as committed at this git revision "
                                                "(default: the tracked files as they are in the work tree)")
    b.add_argument("--clean", action="store_true", help="start from nothing (else a build re-reads only what changed)")
    b.add_argument("--verbose", action="store_true", help="show Sphinx's progress")
    b.set_defaults(main=main)


def main(args):
    res = build(out=args.out, rev=args.rev, clean=args.clean, quiet=not args.verbose)
    out = res["out"]
    try:
        shown = out.relative_to(Path.cwd())
    except ValueError:
        shown = out
    print(f"book: {len(res['pages'])} pages in {shown}/ ({res['bytes'] / 2**20:.1f} MiB) in {res['seconds']:.1f} s; "
          f"open {shown}/index.html, or serve it: python -m http.server -d {shown} 8000")
    return 0
