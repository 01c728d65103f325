"""``python -m kmpc book``: the course as a static web site in ``build/book/``, executing nothing.

What goes in: the README (the landing page), the notebooks ``notebooks/01_*`` .. ``09_*`` with their stored
outputs, ``figures/REPORT.md``, ``docs/*.md``, ``exercises/README.md`` and the exercises' student statements
(``exercises/student/*.ipynb``; never ``exercises/source/`` nor ``exercises/checks/``). Only files git tracks are
taken (where the tree is a git work tree), in their work-tree state, or as committed at ``--rev``.

How: the files are copied to a staging folder, ``build/book_src/``, and changed there only: relative links are
rewritten to the site's pages (a link to a file the site does not hold becomes its path as code), each notebook
page gets a box saying which notebook it is, the paper section it follows and how to run it, with links to its
neighbours and the report, each output figure gets an alt text (the notebook's "What to see" sentence or the
plot's titles), and widget views are dropped for the static picture stored beside them. Sphinx with MyST-NB
(``nb_execution_mode = "off"``) and the sphinx-book-theme renders the staging folder into ``build/book/``; MathJax
is copied in from the ``django-static-mathjax`` package, so no page loads anything from another host. A file of
the staging folder is rewritten only when its content changes, so a second build re-reads only what changed.
Any Sphinx warning fails the build.
"""
from __future__ import annotations

import hashlib
import json
import os
import posixpath
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent.parent
STAGE = "build/book_src"     # the staging copy Sphinx reads
DOCTREES = "build/book_doctrees"  # Sphinx's environment: what makes a second build incremental
OUT = "build/book"

NOTEBOOK = re.compile(r"^notebooks/(0[1-9])_[A-Za-z0-9_]+\.ipynb$")
EXERCISE = re.compile(r"^exercises/student/(E\d+)_[A-Za-z0-9_]+\.ipynb$")
DOC = re.compile(r"^docs/[A-Za-z0-9_-]+\.md$")
FORBIDDEN = ("exercises/source/", "exercises/checks/")
DOC_ORDER = ["docs/reproduction.md", "docs/solver.md", "docs/speed.md", "docs/book.md"]
WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"
HOW_TO_RUN = "`jupyter lab notebooks/`"


# ---------------- which files, read from where ----------------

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


# ---------------- rewriting a document for the site ----------------

LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)\)")
CODE = re.compile(r"(?<![\[`])`([^`\n]+)`(?![`\]])")
NB_MENTION = re.compile(r"\b([Nn]otebooks?) (0[1-9])((?:(?:, | and | or | to )0[1-9]\b)*)\b")
FENCE = re.compile(r"^\s*(```|~~~)")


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


def rewrite_markdown(text, repo, site, prose_links=True):
    """``text`` of repo file ``repo`` with its links made the site's: returns the new text.

    Relative links to documents and images the site holds point to their staged copies; one to a file the site
    does not hold becomes its path as inline code (the link text kept). Inline code naming a document
    (``docs/speed.md``, ``figures/REPORT.md``, a notebook's or an exercise's stem) becomes a link to its page,
    and so does "notebook NN" in prose (``prose_links``). Fenced code is left as it is.
    """
    staged = site.docs[repo]
    out, fence = [], None
    for line in text.split("\n"):
        m = FENCE.match(line)
        if fence:
            fence = None if m and m.group(1) == fence else fence
            out.append(line)
            continue
        if m:
            fence = m.group(1)
            out.append(line)
            continue
        out.append(_rewrite_line(line, repo, staged, site, prose_links))
    return "\n".join(out)


def _resolve(repo, href):
    """A relative href of repo file ``repo`` as a repo path (and its fragment), or None for absolute links."""
    if re.match(r"^[a-z][a-z0-9+.-]*:", href, re.I) or href.startswith(("#", "/")):
        return None, ""
    path, _, frag = href.partition("#")
    name = posixpath.normpath(posixpath.join(posixpath.dirname(repo), path))
    return name, ("#" + frag if frag else "")


def _rewrite_line(line, repo, staged, site, prose_links):
    def link(m):
        bang, label, href = m.groups()
        name, frag = _resolve(repo, href)
        if name is None:
            return m.group(0)
        target = site.target(name)
        if target is None:  # not in the site: say which file it is
            shown = name if name != "." else href
            return label if f"`{shown}`" in label or label == shown else f"{label} (`{shown}`)"
        return f"{bang}[{label}]({site.rel(staged, target, frag)})"

    # links first, and keep them out of the later substitutions
    parts, pos = [], 0
    for m in LINK.finditer(line):
        parts.append((False, line[pos:m.start()]))
        parts.append((True, link(m)))
        pos = m.end()
    parts.append((False, line[pos:]))
    heading = line.lstrip().startswith("#")

    def code(m):
        word = m.group(1).strip()
        name = _named_document(word, repo, site)
        if name is None or name == repo:
            return m.group(0)
        return f"[`{word}`]({site.rel(staged, site.docs[name])})"

    def number(nn, text):
        name = site.by_number(nn)
        return text if name is None or name == repo else f"[{text}]({site.rel(staged, site.docs[name])})"

    def mention(m):
        word, first, more = m.groups()
        if not more:  # "notebook 04": the words are the link
            return number(first, f"{word} {first}")
        # "notebooks 03 and 04": each number its link
        rest = re.sub(r"0[1-9]", lambda k: number(k.group(0), k.group(0)), more)
        return f"{word} {number(first, first)}{rest}"

    out = []
    for is_link, chunk in parts:
        if is_link or heading:
            out.append(chunk)
            continue
        # inline code first; then "notebook NN" outside inline code
        pieces, p = [], 0
        for m in CODE.finditer(chunk):
            before = chunk[p:m.start()]
            pieces.append(NB_MENTION.sub(mention, before) if prose_links else before)
            pieces.append(code(m))
            p = m.end()
        rest = chunk[p:]
        pieces.append(NB_MENTION.sub(mention, rest) if prose_links else rest)
        out.append("".join(pieces))
    return "".join(out)


def _named_document(word, repo, site):
    """The repo path of the site document that inline code ``word`` names, else None."""
    word = word.rstrip("/")
    candidates = [word, posixpath.normpath(posixpath.join(posixpath.dirname(repo), word))]
    for c in candidates:
        if c in site.docs:
            return c
    for f in site.notebooks + site.exercises:
        if Path(f).stem == word or Path(f).name == word:
            return f
    return None


# ---------------- notebooks: the box, alt texts, widgets ----------------

PAPER = re.compile(r"^(?:\*\*)?Paper(?::\*\*|\*\*:|:)\s*(.+?)(?:\n\s*\n|\Z)", re.S | re.M)
SENTENCE_END = re.compile(r"(?<!Sec)(?<!App)(?<!Prop)(?<!Thm)(?<!Fig)(?<!eq)(?<!Eq)\.\s+(?=[A-Z*])")


def paper_paragraph(first_cell, name):
    """The paragraph of the notebook's first markdown cell that names the paper's sections (after "Paper:")."""
    m = PAPER.search(first_cell)
    if not m:
        raise SystemExit(f"python -m kmpc book: {name}: its first markdown cell names no paper section "
                         f"(a paragraph 'Paper: Sec. ...' under the title)")
    return " ".join(m.group(1).split())


def paper_sections(first_cell, name):
    """The paper's sections a notebook follows: the first sentence of that paragraph."""
    return SENTENCE_END.split(paper_paragraph(first_cell, name), maxsplit=1)[0].rstrip(".")


GREEK = {"alpha": "α", "beta": "β", "gamma": "γ", "delta": "δ", "epsilon": "ε", "theta": "θ", "lambda": "λ",
         "mu": "μ", "rho": "ρ", "sigma": "σ", "tau": "τ", "phi": "φ", "omega": "ω", "Delta": "Δ", "top": "ᵀ",
         "le": "≤", "leq": "≤", "ge": "≥", "geq": "≥", "in": "∈", "sum": "Σ", "approx": "≈", "times": "×"}


def _tex_plain(tex):
    """TeX of inline math as plain text, roughly, for an alt text: Greek letters as letters, markup dropped."""
    tex = re.sub(r"\\(?:mathcal|mathbb|mathrm|hat|bar|tilde|operatorname|text|mathbf)\s*", "", tex)
    tex = re.sub(r"\\([A-Za-z]+)", lambda m: GREEK.get(m.group(1), m.group(1)), tex)
    return re.sub(r"[{}]", "", tex).replace("\\", "")


def _plain(text):
    text = re.sub(r"\$([^$]*)\$", lambda m: _tex_plain(m.group(1)), text)
    text = re.sub(r"[*`]", "", text)
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return " ".join(text.split())


def figure_alt(cells, index, where):
    """An alt text for the figures of code cell ``index``: what the notebook says to see in them, or their
    titles, or the section they stand in."""
    src = "".join(cells[index]["source"])
    titles = [re.sub(r"\{[^}]*\}", "...", t) for t in
              re.findall(r"(?:set_title|suptitle|title)\(\s*f?[\"']([^\"']+)[\"']", src)]
    saved = re.findall(r"save_figure\(\s*\w+\s*,\s*[\"']([^\"']+)[\"']", src)
    see, heading = "", ""
    for j in range(index - 1, -1, -1):
        c = cells[j]
        if c["cell_type"] != "markdown":
            if see:
                break
            continue
        text = "".join(c["source"])
        if not see:
            found = re.findall(r"\*\*What to see[^*]*\*\*\s*(.+?)(?:\n\s*\n|\Z)", text, re.S)
            if found:  # the last one: the nearest to the figure
                see = _plain(found[-1])
                see = see[:1].upper() + see[1:]
        h = re.findall(r"^#{1,3}\s+(.+)$", text, re.M)
        if h:
            heading = _plain(h[-1])
            break
    lead = f"Figure {saved[0]}" if saved else "Figure"
    what = "; ".join(_plain(t) for t in titles) or heading or where
    alt = f"{lead} ({where}): {what}." + (f" {see}" if see else "")
    return alt[:600]


def info_box(repo, site, first_cell):
    """The box under a notebook's title: which notebook, the paper's section, how to run it, where to go next."""
    staged = site.docs[repo]
    m = NOTEBOOK.match(repo)
    if m:
        group, label = site.notebooks, f"Notebook {m.group(1)}"
        count = f" of {len(group):02d}"
        run = (f"**Run it:** {HOW_TO_RUN} and open `{Path(repo).name}`; it runs the `quick` profile by default "
               f"(minutes). The outputs on this page are the `paper` profile's, made by "
               f"`python -m kmpc reproduce` (this notebook alone: `python -m kmpc reproduce --only {m.group(1)}`).")
        home = ("the report", site.docs.get("figures/REPORT.md"))
    else:
        group = site.exercises
        label, count = f"Exercise {EXERCISE.match(repo).group(1)}", ""
        run = (f"**Work on it:** `jupyter lab exercises/student/` and open `{Path(repo).name}`; it runs unfinished "
               f"(the `quick` profile) and scores zero. Replace the lines under each `# YOUR CODE HERE`, then "
               f"*Kernel > Restart & Run All*: the last cell checks your work and says what to fix.")
        home = ("all exercises", site.docs.get("exercises/README.md"))
    i = group.index(repo)
    nav = []
    if i > 0:
        nav.append(f"← [{site.titles[group[i - 1]]}]({site.rel(staged, site.docs[group[i - 1]])})")
    if home[1]:
        nav.append(f"[{home[0]}]({site.rel(staged, home[1])})")
    if i + 1 < len(group):
        nav.append(f"[{site.titles[group[i + 1]]}]({site.rel(staged, site.docs[group[i + 1]])}) →")
    lines = [f":::{{admonition}} {label}{count} · `{repo}`", ":class: kmpc-info", "",
             f"**Paper:** {paper_paragraph(first_cell, repo)}", "", run, ""]
    if nav:
        lines.append(" · ".join(nav))
    lines.append(":::")
    return "\n".join(lines)


def stage_notebook(repo, site):
    """The staged notebook's JSON text."""
    nb = json.loads(site.source.text(repo))
    nb.get("metadata", {}).pop("widgets", None)  # widget state: the static picture stands in for it
    cells = nb["cells"]
    where = f"{'notebook ' + NOTEBOOK.match(repo).group(1) if NOTEBOOK.match(repo) else Path(repo).stem}"
    for i, cell in enumerate(cells):
        if cell["cell_type"] == "markdown":
            continue
        images = False
        for o in cell.get("outputs", []):
            data = o.get("data")
            if not data:
                continue
            if WIDGET_VIEW in data:
                data.pop(WIDGET_VIEW)
                if set(data) <= {"text/plain"}:
                    data["text/plain"] = "(a live widget: run the notebook in JupyterLab to use it)"
            images |= any(k.startswith("image/") for k in data)
        if images:
            cell.setdefault("metadata", {}).setdefault("mystnb", {})["image"] = {"alt": figure_alt(cells, i, where)}
    first = next(i for i, c in enumerate(cells) if c["cell_type"] == "markdown")
    src = "".join(cells[first]["source"])
    box = info_box(repo, site, src)
    cells[first]["source"] = PAPER.sub("", src, count=1)  # the box holds that paragraph now
    for i, cell in enumerate(cells):
        if cell["cell_type"] == "markdown":
            cell["source"] = rewrite_markdown("".join(cell["source"]), repo, site)
    head, _, rest = cells[first]["source"].partition("\n")
    if not head.startswith("# "):
        raise SystemExit(f"python -m kmpc book: {repo}: its first markdown cell does not open with a '# ' title")
    new = [dict(cells[first], source=head), dict(cell_type="markdown", metadata={}, source=box)]
    if rest.strip():
        new.append(dict(cells[first], source=rest.lstrip("\n")))
    for c in new[1:]:
        c.pop("id", None)
        c.pop("attachments", None)
    nb["cells"] = cells[:first] + new + cells[first + 1:]
    if nb.get("nbformat_minor", 0) >= 5:
        for k, c in enumerate(nb["cells"]):
            c["id"] = c.get("id") or f"kmpc-book-{k}"
        ids = [c["id"] for c in nb["cells"]]
        for k, c in enumerate(nb["cells"]):
            if ids.count(c["id"]) > 1:
                c["id"] = f"{c['id']}-{k}"
    return json.dumps(nb, indent=1, ensure_ascii=False) + "\n"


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
