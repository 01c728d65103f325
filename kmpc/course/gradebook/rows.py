"""A gradebook row as the files read it: who it belongs to, its fields whatever they hold, and its text made safe.

* **Who a row belongs to** comes from its path alone (:func:`student_of`): the first folder under the
  submissions folder (``ada/E1.ipynb``: ``ada``), else the file name without its exercise
  (``E1_ada.ipynb``: ``ada``); a symbolic link is not followed for this. A notebook's ``kmpc.student``
  metadata is only a display name (``name``): it never moves a row to another student, and where it
  names another id than the path, ``grades.md`` lists it (:func:`assign_students` sets both).
* **Ids** are compared after Unicode NFC normalisation (``zoë`` typed either way is one student;
  ``zoë`` and ``zoé`` are two). A feedback file's name is the id itself where the id is a short
  lower-case ASCII slug (``a-z``, ``0-9``, ``_``, ``-``), else that slug, a dot and 16 hex digits of
  the SHA-256 of the exact id (``zo.1f2e....md``): no two students share a file, no name leaves
  ``feedback/`` or differs only in letter case. In Markdown every text cell is escaped (``|``, ``\\``,
  ``<``, ``[``; line breaks and control characters become spaces); a CSV is quoted by the csv module.
* **Spreadsheet formulas**: a text cell of a CSV written here that starts with ``=``, ``+``, ``-``,
  ``@``, a tab or a carriage return (after any leading ``'``) gets one ``'`` in front, so a
  spreadsheet shows it as text; numbers (points, maxima, seconds) are written as numbers. Reading
  ``reviews.csv`` takes that ``'`` off again.
* A row missing a key (``student``, ``tests``, ``seconds``, ...) or holding an odd value in it is
  read as best it can be: no row stops the reports.
"""
from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import pathlib
import re
import unicodedata

FEEDBACK_SLUG = re.compile(r"[a-z0-9][a-z0-9_-]{0,39}")
RESERVED_NAMES = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(10)), *(f"lpt{i}" for i in range(10))}
FORMULA = re.compile(r"'*[=+\-@\t\r]")


# ----- who a row belongs to -----

def normalise_id(value):
    """A student id as compared and written: ``str`` in Unicode NFC (``""`` for None)."""
    return "" if value is None else unicodedata.normalize("NFC", str(value))


def _relative(path, folder):
    """``path`` relative to ``folder`` without following a link in its last component (None if outside)."""
    p, f = pathlib.Path(os.path.abspath(path)), pathlib.Path(os.path.abspath(folder))
    try:
        return p.relative_to(f)
    except ValueError:
        pass
    try:
        return (p.parent.resolve() / p.name).relative_to(f.resolve())
    except (ValueError, OSError):
        return None


def student_of(path, folder, metadata_id=None):
    """A submission's student id, from its path alone: the first folder under ``folder``, else the file
    name without its exercise prefix (``E1_ada.ipynb``: ``ada``). ``metadata_id`` is ignored (a
    notebook's metadata never names its student; it is kept so that older callers still work)."""
    rel = _relative(path, folder)
    if rel is not None and len(rel.parts) > 1:
        return normalise_id(rel.parts[0])
    stem = pathlib.Path(str(path)).stem
    return normalise_id(re.sub(r"^E\d+[_-]?", "", stem) or stem)


def _display_name(value):
    """The metadata's name as shown: one line, at most 100 characters (None if empty)."""
    if value is None:
        return None
    text = " ".join(_no_controls(normalise_id(value)).split())[:100]
    return text or None


def assign_students(rows, folder):
    """Set each row's ``student`` from its path under the submissions ``folder`` (:func:`student_of`)
    and its ``display_name`` from ``row.pop("student_id")`` (the notebook's ``kmpc.student``
    metadata; a row without that key keeps the display name it has). Returns the conflicts
    (:func:`identity_conflicts`): rows whose metadata names another id than their path."""
    for r in rows:
        if "student_id" in r:
            r["display_name"] = _display_name(r.pop("student_id"))
        r["student"] = student_of(r.get("file") or "", folder)
    return identity_conflicts(rows)


def identity_conflicts(rows):
    """``[{file, student, claimed}]``: the rows whose notebook metadata names another id (``claimed``)
    than the student of their path."""
    out = []
    for r in rows:
        name = r.get("display_name")
        if name is not None and normalise_id(name) != _sid(r):
            out.append(dict(file=r.get("file") or "", student=_sid(r), claimed=normalise_id(name)))
    return out


def feedback_name(student):
    """The file name of a student's feedback: the id where it is a short lower-case ASCII slug (and
    no reserved device name), else the slug of its letters, a dot and 16 hex digits of the SHA-256
    of the exact (NFC) id. Distinct ids give distinct names, also on a file system blind to case."""
    sid = normalise_id(student)
    if FEEDBACK_SLUG.fullmatch(sid) and sid not in RESERVED_NAMES:
        return f"{sid}.md"
    slug = unicodedata.normalize("NFKD", sid).encode("ascii", "ignore").decode().lower()
    slug = re.sub(r"[^a-z0-9_-]+", "_", slug).strip("_-")[:40] or "student"
    slug += "_" if slug in RESERVED_NAMES else ""  # Windows reserves ``con.<anything>`` too
    return f"{slug}.{_sha(sid)[:16]}.md"


# ----- reading a row whatever it holds -----

def _sid(r):
    return normalise_id(r.get("student"))


def _num(x):
    try:
        v = float(x)
    except (TypeError, ValueError):
        return 0.0
    return v if math.isfinite(v) else 0.0


def _fmt(x):
    return f"{_num(x):g}"


def _exercise(r):
    ex = r.get("exercise")
    return str(ex) if ex else None


def _ex_key(e):
    m = re.fullmatch(r"E(\d+)", e)
    return (0, int(m.group(1)), e) if m else (1, 0, e)


def _tests(r):
    tests = r.get("tests")
    return [t for t in tests if isinstance(t, dict)] if isinstance(tests, list) else []


def _errors(r):
    errors = r.get("errors")
    if isinstance(errors, (list, tuple)):
        return [str(e) for e in errors]
    return [str(errors)] if errors else []


def _title(t):
    return str(t.get("title") or t.get("name") or "test")


def _pending(t):
    """A test whose written answer awaits a person's review."""
    return t.get("review") is not None and t.get("reviewed") is None


def pending_points(r):
    """The points of a row that await review (the maxima of its answers not yet reviewed)."""
    return sum(_num(t.get("max_points")) for t in _tests(r) if _pending(t))


def _messages(row):
    msgs = _errors(row)
    msgs += [f"{_title(t)}: {t.get('message') or ''}" for t in _tests(row)
             if _num(t.get("points")) < _num(t.get("max_points"))]
    return msgs


def _shown(path, folder):
    """A file as the reports name it: relative to the reports' ``folder``, a link not followed."""
    if not path:
        return "-"
    p = pathlib.Path(os.path.abspath(str(path)))
    try:
        p = p.parent.resolve() / p.name
    except OSError:
        pass
    return os.path.relpath(p, pathlib.Path(folder).resolve())


def _rel(folder):
    return lambda p: _shown(p, folder)


def _sha(text):
    return hashlib.sha256(str(text).encode("utf-8", "surrogatepass")).hexdigest()


def _names(rows):
    """``{student: display name}`` (the distinct names of a student's rows, joined by ``; ``)."""
    names = {}
    for r in rows:
        if r.get("display_name") is not None:
            names.setdefault(_sid(r), [])
            if str(r["display_name"]) not in names[_sid(r)]:
                names[_sid(r)].append(str(r["display_name"]))
    return {s: "; ".join(v) for s, v in names.items()}


# ----- escaping -----

def _no_controls(text):
    """``text`` with line breaks, control and format characters as spaces."""
    return "".join(" " if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp") else c for c in str(text))


def _md(text):
    """``text`` safe in a Markdown table cell and line: one line, no cell break, no tag, no link."""
    s = _no_controls(text)
    return s.replace("\\", "\\\\").replace("|", "\\|").replace("<", "&lt;").replace("[", "\\[")


def csv_text(value):
    """A CSV text cell a spreadsheet shows as text: one ``'`` in front where it starts (after any ``'``)
    with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return."""
    s = "" if value is None else str(value)
    return "'" + s if FORMULA.match(s) else s


def csv_untext(cell):
    """The text :func:`csv_text` wrote as ``cell``."""
    return cell[1:] if cell.startswith("'") and FORMULA.match(cell) else cell


def _write(path, text):
    pathlib.Path(path).write_text(text, encoding="utf-8", errors="replace")
    return pathlib.Path(path)


def _csv(header, lines):
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(lines)
    return buf.getvalue()
