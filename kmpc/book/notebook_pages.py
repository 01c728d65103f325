"""A notebook's page: the box under its title (which notebook, the paper's section it follows, how to run
it, its neighbours), an alt text for each output figure, widget views dropped for the static picture stored
beside them, and its markdown's links made the site's (:mod:`kmpc.book.links`).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

from .contents import EXERCISE, NOTEBOOK, ROOT
from .links import rewrite_markdown

WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"
HOW_TO_RUN = "`jupyter lab notebooks/`"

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


def _is_template(site, repo):
    """Whether the notebook ``repo`` (a path in the repository) is a template outside the study (its metadata
    ``"kmpc": {"study_part": "template"}``)."""
    path = ROOT / repo
    return path.exists() and json.loads(path.read_text()).get("metadata", {}).get("kmpc", {}).get(
        "study_part") == "template"


def info_box(repo, site, first_cell):
    """The box under a notebook's title: which notebook, the paper's section, how to run it, where to go next."""
    staged = site.docs[repo]
    m = NOTEBOOK.match(repo)
    if m:
        group, label = site.notebooks, f"Notebook {m.group(1)}"
        count = f" of {len(group):02d}"
        if _is_template(site, repo):  # a case outside the paper, run with its own sizes
            run = (f"**Run it:** {HOW_TO_RUN} and open `{Path(repo).name}`; it runs with its case study's own "
                   "small sizes whatever the profile (`quick` or `paper`: minutes), and the outputs on this page are "
                   "those. Copy its case folder to start your own system.")
        else:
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
