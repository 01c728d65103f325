"""The gradebook's files, written from the rows: ``grades.md`` and ``grades.csv``, ``lms.csv``,
``feedback/<student>.md``, ``similarities.md`` and ``grades.json`` (and, through :mod:`.reviews`,
``reviews.csv``): :func:`write_reports` writes them all.

**Refused files** (a symbolic link or a special file: status ``refused``, no exercise, 0 of 0
points, the reason in ``errors``) get one row each like any other file, and no exercise column. A row
missing a key or holding an odd value in it is written as best it can be (:mod:`.rows`); no row stops
the reports.
"""
from __future__ import annotations

import json
import pathlib
import unicodedata

from .reviews import write_review_sheet
from .rows import (_csv, _errors, _ex_key, _exercise, _fmt, _md, _messages, _names, _no_controls, _num, _pending, _rel,
                   _sha, _sid, _tests, _title, _write, csv_text, feedback_name, identity_conflicts, pending_points)


def write_reports(rows, folder):
    """Every file of the gradebook (:mod:`kmpc.course.gradebook`), in ``folder``; returns their paths."""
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
