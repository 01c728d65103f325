"""What :func:`kmpc.course.grade.grade` writes for the instructor, in one folder:

* ``grades.md``, ``grades.csv``: one row per submitted file (file, student, exercise, points, maximum,
  status, seconds, messages; ``grades.md`` also the ``name`` the notebook gives itself). Below the
  table ``grades.md`` lists the exercises whose points await a person's review, the notebooks whose
  metadata names another student than their path, and, last, points to ``similarities.md``;
* ``lms.csv``: one row per student: ``student, name, E1, ..., E<n>, total, awaiting_review``, for an LMS
  to import; an exercise's column holds the points of the student's best file so far (blank: none
  handed in), ``awaiting_review`` the exercises (``E6``) whose points are incomplete until a person
  has read a written answer;
* ``feedback/<student>.md``: each student's files, tests, points and what to fix, to hand back (and
  which points still await review);
* ``reviews.csv``: the written answers awaiting review, each with its whole text and the SHA-256 of
  that whole text; the instructor fills the ``points`` (and ``comment``) column, and ``grade --review``
  applies them;
* ``similarities.md``: identical notebooks (the same bytes, by the rows' ``sha256``) and identical
  written answers (the same text up to white space, by SHA-256) handed in by different students;
* ``grades.json``: every row in full (what re-grading one student and ``--review`` start from).

The rules these files keep:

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
* **Reviews**: a review holds for the exact whole text of the answer (its SHA-256 in the sheet); an
  answer changed anywhere awaits review again. A ``points`` cell is either empty (not reviewed yet) or
  a finite number from 0 to the test's maximum, written with a point (``1.5``); anything else
  (``nan``, ``1,5``, ``-1``, above the maximum) stops ``--review`` with a message naming the sheet,
  its line, the file, the test and the value, and nothing is written.
* **Refused files** (a symbolic link or a special file: status ``refused``, no exercise, 0 of 0
  points, the reason in ``errors``) get one row each like any other file, and no exercise column.
* A row missing a key (``student``, ``tests``, ``seconds``, ...) or holding an odd value in it is
  written as best it can be; no row stops the reports.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import pathlib
import re
import unicodedata

REVIEW_FIELDS = ["file", "exercise", "test", "max_points", "points", "comment", "answer_sha256", "answer"]
REVIEW_TEXT_FIELDS = ("file", "exercise", "test", "comment", "answer")
FEEDBACK_SLUG = re.compile(r"[a-z0-9][a-z0-9_-]{0,39}")
RESERVED_NAMES = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(10)), *(f"lpt{i}" for i in range(10))}
POINTS = re.compile(r"(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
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


# ----- the reports -----

def write_reports(rows, folder):
    """Every file of this module's docstring, in ``folder``; returns their paths."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = [_write(folder / "grades.json", json.dumps(rows, indent=1, default=str))]
    paths += [*write_table(rows, folder), write_lms(rows, folder)]
    paths += write_feedback(rows, folder)
    paths.append(write_review_sheet(rows, folder))
    paths.append(write_similarities(rows, folder))
    return paths


def write_table(rows, folder):
    """``grades.md`` and ``grades.csv`` in ``folder``: one row per submitted file; ``grades.md`` then
    the points awaiting review, the metadata naming another student, and the identical work."""
    folder, rel = pathlib.Path(folder), _rel(folder)
    lines = ["| file | student | exercise | points | of | status | seconds | messages | name |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        msgs = "<br>".join(_md(m) for m in _messages(r)) or "-"
        name = r.get("display_name")
        lines.append(f"| {_md(rel(r.get('file')))} | {_md(_sid(r)) or '-'} | {_md(_exercise(r) or '-')} | "
                     f"{_fmt(r.get('points'))} | {_fmt(r.get('max_points'))} | {_md(r.get('status') or '-')} | "
                     f"{_fmt(r.get('seconds'))} | {msgs} | {'-' if name is None else _md(name)} |")
    pending = [(r, pending_points(r)) for r in rows if pending_points(r) > 0]
    lines += ["", "## Awaiting review", ""]
    lines += [f"- {_md(_sid(r)) or '-'}, {_md(_exercise(r) or '-')} ({_md(rel(r.get('file')))}): "
              f"{_fmt(r.get('points'))} points so far, {p:g} more await review in `reviews.csv`"
              for r, p in pending] or ["none"]
    conflicts = identity_conflicts(rows)
    lines += ["", "## Metadata naming another student", "",
              "The student of a file is the folder it was handed in under (or its file name); a "
              "notebook's `kmpc.student` metadata only gives the name shown. These name another id:", ""]
    lines += [f"- {_md(rel(c['file']))}: handed in as {_md(c['student']) or '-'}, its metadata names "
              f"{_md(c['claimed'])}" for c in conflicts] or ["none found"]
    groups = similar_groups(rows)
    lines += ["", "## Identical work", ""]
    lines.append(f"{len(groups['notebooks'])} set(s) of identical notebooks and {len(groups['answers'])} of "
                 "identical written answers from different students: see `similarities.md`."
                 if groups["notebooks"] or groups["answers"] else "none found (see `similarities.md`)")
    _write(folder / "grades.md", "\n".join(lines) + "\n")
    table = [[csv_text(rel(r.get("file"))), csv_text(_sid(r)), csv_text(_exercise(r) or ""), _fmt(r.get("points")),
              _fmt(r.get("max_points")), csv_text(r.get("status") or ""), _fmt(r.get("seconds")),
              csv_text(" | ".join(_no_controls(m) for m in _messages(r)))] for r in rows]
    _write(folder / "grades.csv", _csv(["file", "student", "exercise", "points", "max_points", "status",
                                        "seconds", "messages"], table))
    return folder / "grades.md", folder / "grades.csv"


def _best(rows):
    """``{(student, exercise): points}`` of each student's best file, and ``{student: [exercise]}`` of
    the exercises whose points may still rise with a review (a file of it awaits review and could pass
    the best so far)."""
    best, files = {}, {}
    for r in rows:
        ex = _exercise(r)
        if ex:
            key = (_sid(r), ex)
            best[key] = max(best[key], _num(r.get("points"))) if key in best else _num(r.get("points"))
            files.setdefault(key, []).append(r)
    open_ = {}
    for (s, ex), rs in files.items():
        if any(pending_points(r) > 0 and _num(r.get("points")) + pending_points(r) > best[(s, ex)] for r in rs):
            open_.setdefault(s, []).append(ex)
    return best, {s: sorted(v, key=_ex_key) for s, v in open_.items()}


def write_lms(rows, folder):
    """``lms.csv``: ``student, name, E1, ..., E<n>, total, awaiting_review`` (a student's best file per
    exercise so far, blank: none; ``awaiting_review``: the exercises whose points await review)."""
    exercises = sorted({_exercise(r) for r in rows if _exercise(r)}, key=_ex_key)
    best, open_ = _best(rows)
    names = _names(rows)
    lines = []
    for s in sorted({_sid(r) for r in rows}):
        pts = [best.get((s, e)) for e in exercises]
        lines.append([csv_text(s), csv_text(names.get(s, "")), *("" if p is None else f"{p:g}" for p in pts),
                      f"{sum(p or 0 for p in pts):g}", csv_text(" ".join(open_.get(s, [])))])
    header = ["student", "name", *map(csv_text, exercises), "total", "awaiting_review"]
    return _write(pathlib.Path(folder) / "lms.csv", _csv(header, lines))


def write_feedback(rows, folder):
    """``feedback/<student>.md`` (:func:`feedback_name`): per file, the points of each test, what to fix
    and what awaits review."""
    out = pathlib.Path(folder) / "feedback"
    out.mkdir(exist_ok=True)
    rel, written = _rel(folder), []
    names, (_, open_) = _names(rows), _best(rows)
    for s in sorted({_sid(r) for r in rows}):
        name = f" ({_md(names[s])})" if s in names else ""
        lines = [f"# Feedback for {_md(s) or '-'}{name}", ""]
        if open_.get(s):
            lines += [f"Not final yet: {', '.join(open_[s])}. A written answer awaits the instructor's review; "
                      "its points count once it is read.", ""]
        for r in (r for r in rows if _sid(r) == s):
            wait = pending_points(r)
            lines += [f"## {_md(rel(r.get('file')))} ({_md(_exercise(r) or '?')}): {_fmt(r.get('points'))} / "
                      f"{_fmt(r.get('max_points'))}, {_md(r.get('status') or '-')}"
                      + (f"; {wait:g} points await review" if wait else ""), ""]
            lines += [f"- {_md(e)}" for e in _errors(r)]
            for t in _tests(r):
                mark = ("ok" if _num(t.get("points")) == _num(t.get("max_points"))
                        else "awaiting review" if _pending(t) else "to fix")
                lines.append(f"- {_md(_title(t))}: {_fmt(t.get('points'))} / {_fmt(t.get('max_points'))} ({mark})"
                             + (f": {_md(t['message'])}" if t.get("message") else ""))
            lines.append("")
        written.append(_write(out / feedback_name(s), "\n".join(lines)))
    return written


def _normalised_answer(text):
    return " ".join(unicodedata.normalize("NFC", str(text)).split())


def similar_groups(rows):
    """``{"notebooks": [...], "answers": [...]}``: each a list of ``(sha256, [rows or (row, test)])``
    shared by two or more students: notebooks by the rows' ``sha256`` (the submitted bytes), written
    answers by the SHA-256 of their text with white space collapsed."""
    books, answers = {}, {}
    for r in rows:
        if r.get("sha256"):
            books.setdefault(str(r["sha256"]), []).append(r)
        for t in _tests(r):
            if t.get("review") is not None and _normalised_answer(t["review"]):
                answers.setdefault(_sha(_normalised_answer(t["review"])), []).append((r, t))

    def shared(groups, row_of):
        return [(k, v) for k, v in sorted(groups.items()) if len({_sid(row_of(x)) for x in v}) > 1]
    return dict(notebooks=shared(books, lambda r: r), answers=shared(answers, lambda rt: rt[0]))


def write_similarities(rows, folder):
    """``similarities.md``: the identical notebooks and written answers of different students."""
    rel, groups = _rel(folder), similar_groups(rows)
    lines = ["# Identical work across students", "",
             "Notebooks with the same bytes (SHA-256 of the submitted file) and written answers with the same "
             "text up to white space (SHA-256), handed in by different students. A match is a lead to look "
             "into, not a verdict (an unchanged copy of the handed-out notebook matches too).", "",
             "## Identical notebooks", ""]
    for sha, rs in groups["notebooks"]:
        lines.append(f"- `{_md(sha[:16])}`: " + ", ".join(f"{_md(_sid(r)) or '-'} ({_md(rel(r.get('file')))})"
                                                         for r in rs))
    if not groups["notebooks"]:
        lines.append("none found")
    lines += ["", "## Identical written answers", ""]
    for sha, rts in groups["answers"]:
        text = _normalised_answer(rts[0][1]["review"])
        lines.append(f"- `{sha[:16]}`: " + ", ".join(
            f"{_md(_sid(r)) or '-'} ({_md(rel(r.get('file')))}, {_md(t.get('name') or _title(t))})" for r, t in rts)
            + f": \"{_md(text[:100])}{'...' if len(text) > 100 else ''}\"")
    if not groups["answers"]:
        lines.append("none found")
    return _write(pathlib.Path(folder) / "similarities.md", "\n".join(lines) + "\n")


# ----- the review sheet -----

def _review_key(r, t, folder):
    return (_shown(r.get("file"), folder), str(t.get("name") or ""), _sha(t["review"]))


def write_review_sheet(rows, folder):
    """``reviews.csv``: one line per written answer awaiting or having had review, with its whole text
    and the SHA-256 of it; the points and comments already filled in for the same text are kept."""
    path = pathlib.Path(folder) / "reviews.csv"
    old = read_reviews(path)
    lines = []
    for r in rows:
        for t in _tests(r):
            if t.get("review") is None:
                continue
            key = _review_key(r, t, folder)
            done = old.get(key, {})
            pts = done.get("points", "").strip()
            value = _points_value(pts, _num(t.get("max_points")))
            lines.append([csv_text(key[0]), csv_text(_exercise(r) or ""), csv_text(key[1]), _fmt(t.get("max_points")),
                          f"{value:g}" if value is not None else csv_text(pts), csv_text(done.get("comment", "")),
                          key[2], csv_text(t["review"])])
    return _write(path, _csv(REVIEW_FIELDS, lines))


def _points_value(text, most):
    """The points ``text`` (a finite number from 0 to ``most``, a point before decimals), else None."""
    if not POINTS.fullmatch(text):
        return None
    v = float(text)
    return v if math.isfinite(v) and 0 <= v <= most else None


def _refusal(sheet, d, value, most):
    return (f"{sheet.name}, line {d['_line']}: {d.get('file') or '-'}, {d.get('test') or '-'}: points {value!r} "
            f"refused; allowed: a number from 0 to {most:g}, written with a point (1.5), or an empty cell while "
            "the answer is not reviewed yet")


def read_reviews(path):
    """``{(file, test, answer_sha256): {column: text, "_line": line}}`` of a filled ``reviews.csv``
    (empty if none); the ``'`` in front of a text cell taken off. A ``points`` cell that is not empty
    and not a number from 0 to the line's ``max_points`` stops with a message (SystemExit)."""
    path = pathlib.Path(path)
    if not path.exists():
        return {}
    limit = csv.field_size_limit(max(csv.field_size_limit(), path.stat().st_size + 1))  # a long answer: one field
    try:
        out, problems = _read_sheet(path)
    finally:
        csv.field_size_limit(limit)
    if problems:
        raise SystemExit("\n".join(problems))
    return out


def _read_sheet(path):
    out, problems = {}, []
    with path.open(newline="", encoding="utf-8-sig", errors="replace") as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader, [])]
        missing = [c for c in ("file", "test", "points", "answer_sha256") if c not in header]
        if missing:
            raise SystemExit(f"{path.name}: no column {', '.join(missing)} in its first line; expected "
                             f"{','.join(REVIEW_FIELDS)}")
        prev = reader.line_num
        for values in reader:
            line, prev = prev + 1, reader.line_num
            if not any(v.strip() for v in values):
                continue
            d = dict(zip(header, values))
            d = {k: (csv_untext(v) if k in REVIEW_TEXT_FIELDS else v) for k, v in d.items()}
            d["_line"] = line
            pts = (d.get("points") or "").strip()
            most = _num(d.get("max_points")) if POINTS.fullmatch((d.get("max_points") or "").strip()) else math.inf
            if pts and _points_value(pts, most) is None:
                problems.append(_refusal(path, d, pts, most))
            out[(d.get("file") or "", d.get("test") or "", (d.get("answer_sha256") or "").strip())] = d
    return out, problems


def apply_reviews(rows, folder, sheet=None):
    """Give each answer awaiting review the points filled in ``sheet`` (default ``folder/reviews.csv``)
    for that very text; a row with answers still unread says so in its status. A ``points`` value that
    is not a number from 0 to the test's maximum stops with a message (SystemExit), nothing changed."""
    sheet = pathlib.Path(sheet) if sheet else pathlib.Path(folder) / "reviews.csv"
    reviews, decided, problems = read_reviews(sheet), [], []
    for r in rows:
        for t in _tests(r):
            if t.get("review") is None:
                continue
            d = reviews.get(_review_key(r, t, folder))
            raw = (d or {}).get("points", "").strip()
            pts = _points_value(raw, _num(t.get("max_points"))) if raw else None
            if raw and pts is None:
                problems.append(_refusal(sheet, d, raw, _num(t.get("max_points"))))
            decided.append((t, d, pts))
    if problems:
        raise SystemExit("\n".join(problems))
    for t, d, pts in decided:
        t["reviewed"] = pts
        t["points"] = pts or 0.0
        t["message"] = (f"reviewed: {d.get('comment') or 'no comment'}" if pts is not None
                        else "awaiting review: the instructor reads and scores this answer")
    for r in rows:
        tests = _tests(r)
        if not any(t.get("review") is not None for t in tests):
            continue
        r["points"] = float(sum(_num(t.get("points")) for t in tests))
        if r.get("status") in ("ok", "awaiting review"):
            r["status"] = "awaiting review" if any(_pending(t) for t in tests) else "ok"
    return rows
