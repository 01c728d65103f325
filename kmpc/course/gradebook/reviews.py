"""The review sheet, ``reviews.csv``: the written answers a person scores, written out, read back and
applied to the rows (``python -m kmpc grade --review``).

A review holds for the exact whole text of the answer (its SHA-256 in the sheet); an answer changed
anywhere awaits review again. A ``points`` cell is either empty (not reviewed yet) or a finite number
from 0 to the test's maximum, written with a point (``1.5``); anything else (``nan``, ``1,5``, ``-1``,
above the maximum) stops ``--review`` with a message naming the sheet, its line, the file, the test
and the value, and nothing is written.
"""
from __future__ import annotations

import csv
import math
import pathlib
import re

from .rows import _csv, _exercise, _fmt, _num, _pending, _sha, _shown, _tests, _write, csv_text, csv_untext

REVIEW_FIELDS = ["file", "exercise", "test", "max_points", "points", "comment", "answer_sha256", "answer"]
REVIEW_TEXT_FIELDS = ("file", "exercise", "test", "comment", "answer")
POINTS = re.compile(r"(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")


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
