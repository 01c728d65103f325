"""Which files the book holds, read from where, and where each stands in the staged site.

:class:`Source` reads the repository's tracked files (in their work-tree state, or as committed at a
revision; a folder that is no git work tree, such as a release, by the folders the book reads).
:func:`pages` picks the book's documents in its order: the README (the landing page), the notebooks
``notebooks/01_*`` .. ``09_*``, ``exercises/README.md`` and the student statements, ``figures/REPORT.md``
and ``docs/*.md``; never ``exercises/source/`` nor ``exercises/checks/``. :class:`Site` is what the
staged site holds (repo path -> staged path, titles, the images its pages link to).
"""
from __future__ import annotations

import json
import posixpath
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent.parent

NOTEBOOK = re.compile(r"^notebooks/(0[1-9])_[A-Za-z0-9_]+\.ipynb$")
EXERCISE = re.compile(r"^exercises/student/(E\d+)_[A-Za-z0-9_]+\.ipynb$")
DOC = re.compile(r"^docs/[A-Za-z0-9_-]+\.md$")
FORBIDDEN = ("exercises/source/", "exercises/checks/")
DOC_ORDER = ["docs/reproduction.md", "docs/design.md", "docs/speed.md", "docs/book.md"]


class Source:
    """The repository's files as the book reads them: tracked files in their work-tree state, or at ``rev``."""

    def __init__(self, root=ROOT, rev=None):
        self.root, self.rev = Path(root), rev
        try:
            cmd = ["git", "-C", str(self.root), "ls-files", "-z"] if rev is None else \
                ["git", "-C", str(self.root), "ls-tree", "-r", "-z", "--name-only", rev]
            out = subprocess.run(cmd, capture_output=True, check=True).stdout.decode()
            names = [n for n in out.split("\0") if n]
            self.files = sorted(n for n in names if rev is not None or (self.root / n).is_file())
        except (OSError, subprocess.CalledProcessError) as err:
            if rev is not None:
                raise SystemExit(f"python -m kmpc book: cannot read revision {rev!r} ({err})") from None
            # not a git work tree (a release folder): the files under the folders the book reads
            found = [self.root / "README.md"]
            for d in ("notebooks", "docs", "figures", "exercises"):
                found += (self.root / d).rglob("*")
            self.files = sorted(p.relative_to(self.root).as_posix() for p in found if p.is_file())

    def read(self, name):
        if self.rev is None:
            return (self.root / name).read_bytes()
        return subprocess.run(["git", "-C", str(self.root), "show", f"{self.rev}:{name}"], capture_output=True,
                              check=True).stdout

    def text(self, name):
        return self.read(name).decode("utf-8")


def pages(files):
    """The site's documents in the order of the book: ``[(repo path, staged path)]``."""
    have = set(files)
    notebooks = sorted(f for f in files if NOTEBOOK.match(f))
    exercises = sorted((f for f in files if EXERCISE.match(f)), key=lambda f: int(EXERCISE.match(f).group(1)[1:]))
    docs = [d for d in DOC_ORDER if d in have] + sorted(f for f in files if DOC.match(f) and f not in DOC_ORDER)
    out = [("README.md", "index.md")] if "README.md" in have else []
    out += [(f, f) for f in notebooks]
    out += [(f, f) for f in ["exercises/README.md"] if f in have] + [(f, f) for f in exercises]
    out += [(f, f) for f in ["figures/REPORT.md"] if f in have] + [(f, f) for f in docs]
    bad = [f for f, _ in out if f.startswith(FORBIDDEN)]
    assert not bad, bad  # the patterns above never select them; kept as the rule's statement
    return out


class Site:
    """What the staged site holds, for rewriting links: repo path -> staged path, titles and labels."""

    def __init__(self, source):
        self.source = source
        self.docs = dict(pages(source.files))
        self.files = set(source.files)
        self.titles = {}
        for repo, _ in self.docs.items():
            self.titles[repo] = title_of(source, repo)
        self.notebooks = [f for f in self.docs if NOTEBOOK.match(f)]
        self.exercises = [f for f in self.docs if EXERCISE.match(f)]
        self.assets = set()  # images and other files the staged pages link to

    def by_number(self, nn):
        return next((f for f in self.notebooks if NOTEBOOK.match(f).group(1) == nn), None)

    def target(self, name):
        """The staged path of a repo file the site holds (a document or an asset), else None."""
        if name in self.docs:
            return self.docs[name]
        if name in self.files and Path(name).suffix.lower() in (".png", ".jpg", ".jpeg", ".svg", ".gif"):
            self.assets.add(name)
            return name
        return None

    def rel(self, staged_from, staged_to, fragment=""):
        return posixpath.relpath(staged_to, posixpath.dirname(staged_from) or ".") + fragment


def title_of(source, repo):
    """A document's first level-1 heading (for notebooks: of its first markdown cell)."""
    if repo.endswith(".ipynb"):
        nb = json.loads(source.text(repo))
        text = "\n".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "markdown")
    else:
        text = source.text(repo)
    m = re.search(r"^#\s+(.+?)\s*$", text, re.M)
    return m.group(1).strip() if m else Path(repo).stem
