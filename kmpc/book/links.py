"""A document's links made the site's: relative links to the staged pages and images, inline code and
"notebook NN" in prose that name a page turned into links to it, a link to a file the site does not
hold turned into its path as code; fenced code left as it is.
"""
from __future__ import annotations

import posixpath
import re
from pathlib import Path

LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)\)")
CODE = re.compile(r"(?<![\[`])`([^`\n]+)`(?![`\]])")
NB_MENTION = re.compile(r"\b([Nn]otebooks?) (0[1-9])((?:(?:, | and | or | to )0[1-9]\b)*)\b")
FENCE = re.compile(r"^\s*(```|~~~)")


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
