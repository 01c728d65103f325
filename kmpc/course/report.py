"""What :func:`kmpc.course.grade.grade` writes for the instructor, in one folder:

* ``grades.md``, ``grades.csv``: one row per submitted file (points, status, seconds, messages);
* ``lms.csv``: one row per student, one column per exercise (the points), for an LMS to import;
* ``feedback/<student>.md``: each student's tests, points and messages, to hand back;
* ``reviews.csv``: the written answers awaiting review, with their text; the instructor fills the
  ``points`` (and ``comment``) column, and ``grade --review`` applies them;
* ``grades.json``: every row in full (what re-grading one student and ``--review`` start from).
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import pathlib
import re

REVIEW_FIELDS = ["file", "exercise", "test", "max_points", "points", "comment", "answer_sha256", "answer"]


def student_of(path, folder, metadata_id=None):
    """A submission's student id: its notebook's ``kmpc.student`` metadata, else the first folder
    under ``folder``, else the file name without its exercise prefix (``E1_ada.ipynb``: ``ada``)."""
    if metadata_id:
        return str(metadata_id)
    rel = pathlib.Path(os.path.relpath(pathlib.Path(path).resolve(), pathlib.Path(folder).resolve()))
    if len(rel.parts) > 1:
        return rel.parts[0]
    return re.sub(r"^E\d+[_-]?", "", rel.stem) or rel.stem


def _messages(row):
    msgs = list(row["errors"])
    msgs += [f"{t['title']}: {t['message']}" for t in row["tests"] if t["points"] < t["max_points"]]
    return msgs


def _rel(folder):
    base = pathlib.Path(folder).resolve()
    return lambda p: os.path.relpath(pathlib.Path(p).resolve(), base)


def _sha(text):
    return hashlib.sha256(str(text).encode("utf-8")).hexdigest()


def write_reports(rows, folder):
    """Every file of this module's docstring, in ``folder``; returns their paths."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "grades.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
    paths = [folder / "grades.json", *write_table(rows, folder), write_lms(rows, folder)]
    paths += write_feedback(rows, folder)
    paths.append(write_review_sheet(rows, folder))
    return paths


def write_table(rows, folder):
    """``grades.md`` and ``grades.csv`` in ``folder``: one row per submitted file."""
    folder, rel = pathlib.Path(folder), _rel(folder)
    lines = ["| file | student | exercise | points | of | status | seconds | messages |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        msgs = "<br>".join(m.replace("|", "\\|").replace("\n", " ") for m in _messages(r)) or "-"
        lines.append(f"| {rel(r['file'])} | {r.get('student', '-')} | {r['exercise'] or '-'} | {r['points']:g} | "
                     f"{r['max_points']:g} | {r['status']} | {r['seconds']:g} | {msgs} |")
    (folder / "grades.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["file", "student", "exercise", "points", "max_points", "status", "seconds", "messages"])
    for r in rows:
        w.writerow([rel(r["file"]), r.get("student", ""), r["exercise"] or "", f"{r['points']:g}",
                    f"{r['max_points']:g}", r["status"], f"{r['seconds']:g}",
                    " | ".join(m.replace("\n", " ") for m in _messages(r))])
    (folder / "grades.csv").write_text(buf.getvalue(), encoding="utf-8")
    return folder / "grades.md", folder / "grades.csv"


def write_lms(rows, folder):
    """``lms.csv``: ``student, E1, ..., E<n>, total`` (a student's best file per exercise; blank: none)."""
    exercises = sorted({r["exercise"] for r in rows if r["exercise"]}, key=lambda e: int(e[1:]))
    best = {}
    for r in rows:
        if r["exercise"]:
            key = (r.get("student", ""), r["exercise"])
            best[key] = max(best.get(key, 0.0), r["points"])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["student", *exercises, "total"])
    for s in sorted({r.get("student", "") for r in rows}):
        pts = [best.get((s, e)) for e in exercises]
        w.writerow([s, *("" if p is None else f"{p:g}" for p in pts), f"{sum(p or 0 for p in pts):g}"])
    (pathlib.Path(folder) / "lms.csv").write_text(buf.getvalue(), encoding="utf-8")
    return pathlib.Path(folder) / "lms.csv"


def write_feedback(rows, folder):
    """``feedback/<student>.md``: per file, the points of each test and what to fix."""
    out = pathlib.Path(folder) / "feedback"
    out.mkdir(exist_ok=True)
    rel, written = _rel(folder), []
    for s in sorted({r.get("student", "") for r in rows}):
        lines = [f"# Feedback for {s}", ""]
        for r in (r for r in rows if r.get("student", "") == s):
            lines += [f"## {rel(r['file'])} ({r['exercise'] or '?'}): {r['points']:g} / {r['max_points']:g}, "
                      f"{r['status']}", ""]
            lines += [f"- {e}" for e in r["errors"]]
            for t in r["tests"]:
                mark = "ok" if t["points"] == t["max_points"] else ("awaiting review" if t.get("review") is not None
                                                                    and t.get("reviewed") is None else "to fix")
                lines.append(f"- {t['title']}: {t['points']:g} / {t['max_points']:g} ({mark})"
                             + (f": {t['message']}" if t["message"] else ""))
            lines.append("")
        path = out / f"{re.sub(r'[^A-Za-z0-9_.-]', '_', s) or 'unknown'}.md"
        path.write_text("\n".join(lines), encoding="utf-8")
        written.append(path)
    return written


def write_review_sheet(rows, folder):
    """``reviews.csv``: one line per written answer; the points and comments already filled in for
    the same answer text are kept."""
    path = pathlib.Path(folder) / "reviews.csv"
    old = read_reviews(path)
    rel, lines = _rel(folder), []
    for r in rows:
        for t in r["tests"]:
            if t.get("review") is None:
                continue
            key = (rel(r["file"]), t["name"], _sha(t["review"]))
            done = old.get(key, {})
            lines.append(dict(file=key[0], exercise=r["exercise"], test=t["name"], max_points=f"{t['max_points']:g}",
                              points=done.get("points", ""), comment=done.get("comment", ""),
                              answer_sha256=key[2], answer=t["review"]))
    buf = io.StringIO()
    w = csv.DictWriter(buf, REVIEW_FIELDS, lineterminator="\n")
    w.writeheader()
    w.writerows(lines)
    path.write_text(buf.getvalue(), encoding="utf-8")
    return path


def read_reviews(path):
    """``{(file, test, answer_sha256): {points, comment}}`` of a filled ``reviews.csv`` (empty if none)."""
    path = pathlib.Path(path)
    if not path.exists():
        return {}
    with path.open(newline="", encoding="utf-8") as fh:
        return {(d["file"], d["test"], d["answer_sha256"]): d for d in csv.DictReader(fh)}


def apply_reviews(rows, folder, sheet=None):
    """Give each answer awaiting review the points filled in ``sheet`` (default ``folder/reviews.csv``)
    for that very text (capped at its maximum); a row with answers still unread says so in its status."""
    reviews, rel = read_reviews(sheet or pathlib.Path(folder) / "reviews.csv"), _rel(folder)
    for r in rows:
        pending = False
        for t in r["tests"]:
            if t.get("review") is None:
                continue
            d = reviews.get((rel(r["file"]), t["name"], _sha(t["review"])))
            try:
                pts = min(max(float(d["points"]), 0.0), t["max_points"]) if d and d["points"].strip() else None
            except ValueError:
                pts = None
            t["reviewed"] = pts
            t["points"] = pts or 0.0
            t["message"] = (f"reviewed: {d.get('comment') or 'no comment'}" if pts is not None
                            else "awaiting review: the instructor reads and scores this answer")
            pending |= pts is None
        r["points"] = float(sum(t["points"] for t in r["tests"]))
        if r["status"] in ("ok", "awaiting review"):
            r["status"] = "awaiting review" if pending else "ok"
    return rows
