"""The instructor's reports: a feedback file per student, an LMS table (one row per student, one
column per exercise), written answers that score nothing until reviewed, re-grading one student
(the ``course`` fixture: real kernels); then, on synthetic rows and without a kernel, what a hostile
submission must not do to them: claim another student, share a feedback file, break a table, inject
a spreadsheet formula, slip an invalid review through, hide points awaiting review or copied work,
or stop the reports with a refused file or an odd row."""
import csv
import hashlib
import json
import pathlib
import re
import subprocess
import sys

import pytest

from kmpc.course.grade import grade
from kmpc.course.gradebook.reports import write_lms, write_reports
from kmpc.course.gradebook.reviews import apply_reviews
from kmpc.course.gradebook.rows import assign_students, csv_text, csv_untext, feedback_name, student_of

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE, STUDENT = ROOT / "exercises" / "source", ROOT / "exercises" / "student"


def _copy(src_dir, ex, dest):
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_bytes(next(src_dir.glob(f"{ex}_*.ipynb")).read_bytes())


@pytest.fixture(scope="module")
def course(tmp_path_factory):
    folder = tmp_path_factory.mktemp("course")
    _copy(SOURCE, "E1", folder / "ada" / "E1.ipynb")
    _copy(SOURCE, "E6", folder / "ada" / "E6.ipynb")
    _copy(STUDENT, "E1", folder / "bo" / "E1.ipynb")
    rows = grade(folder, timeout=240, jobs=2)
    return folder, {(r["student"], r["exercise"]): r for r in rows}


def _lms(folder):
    with (folder / "lms.csv").open() as fh:
        return {d["student"]: d for d in csv.DictReader(fh)}


def test_one_lms_row_per_student_and_one_feedback_file_each(course):
    folder, rows = course
    lms = _lms(folder)
    assert set(lms) == {"ada", "bo"} and list(next(iter(lms.values()))) == ["student", "name", "E1", "E6", "total",
                                                                     "awaiting_review"]
    assert lms["ada"]["E1"] == "9" and lms["bo"]["E1"] == "0" and lms["bo"]["E6"] == ""
    bo = (folder / "feedback" / "bo.md").read_text()
    assert "E1.ipynb" in bo and "to fix" in bo and "ada" not in bo


def test_a_written_answer_scores_nothing_until_reviewed(course):
    folder, rows = course
    r = rows[("ada", "E6")]
    assert r["status"] == "awaiting review" and r["points"] == r["max_points"] - 2
    with (folder / "reviews.csv").open() as fh:
        (line,) = list(csv.DictReader(fh))
    assert line["test"] == "test_5_answer" and line["points"] == "" and "widest" in line["answer"]
    text = (folder / "reviews.csv").read_text().replace(f",2,,,{line['answer_sha256']}", f",2,1.5,clear,{line['answer_sha256']}")
    (folder / "reviews.csv").write_text(text)
    subprocess.run([sys.executable, "-m", "kmpc", "grade", str(folder), "--review"], check=True, capture_output=True)
    lms = _lms(folder)
    assert lms["ada"]["E6"] == "7.5" and "awaiting review" not in (folder / "grades.md").read_text()
    assert "reviewed: clear" in (folder / "feedback" / "ada.md").read_text()


def test_regrading_one_student_keeps_the_others(course):
    folder, rows = course
    _copy(SOURCE, "E1", folder / "bo" / "E1.ipynb")  # bo hands in a corrected notebook
    new = grade(folder, timeout=240, only=[folder / "bo"])
    by = {(r["student"], r["exercise"]): r for r in new}
    assert by[("bo", "E1")]["points"] == 9 and len(new) == 3
    assert by[("ada", "E1")]["seconds"] == rows[("ada", "E1")]["seconds"]  # not run again
    assert _lms(folder)["bo"]["E1"] == "9"


# ----- the reports on synthetic rows (no kernel) -----

def _test(name="test_1", points=1.0, most=1.0, message="", review=None):
    t = dict(name=name, title=name.replace("_", " "), points=points, max_points=most, message=message)
    if review is not None:
        t["review"] = review
    return t


def _row(folder, rel, exercise="E1", tests=None, status="ok", **extra):
    tests = [_test()] if tests is None else tests
    row = dict(file=str(folder / rel), exercise=exercise, points=float(sum(t["points"] for t in tests)),
               max_points=float(sum(t["max_points"] for t in tests)), seconds=1.0, status=status, tests=tests,
               errors=[])
    row.update(extra)
    return row


def _answer_row(folder, rel, text, points=6.0, name="test_5_answer", **extra):
    tests = [_test("test_1", points, 6.0), _test(name, 0, 2.0, "awaiting review: the instructor reads it", text)]
    return dict(_row(folder, rel, "E6", tests, "awaiting review", **extra), points=points)


def _read_csv(path):
    with pathlib.Path(path).open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _fill(sheet, points, comment="fine"):
    """Fill the points of every line of ``sheet`` whose file ends with a key of ``points``."""
    limit = csv.field_size_limit(10 ** 8)
    try:
        with sheet.open(newline="", encoding="utf-8") as fh:
            lines = list(csv.reader(fh))
    finally:
        csv.field_size_limit(limit)  # as it was: the reports must cope with the default
    for line in lines[1:]:
        for end, value in points.items():
            if line[0].endswith(end):
                line[4], line[5] = value, comment
    with sheet.open("w", newline="", encoding="utf-8") as fh:
        csv.writer(fh, lineterminator="\n").writerows(lines)


def _table_cells(line):
    """The cells of a Markdown table line, split at the bars no backslash escapes."""
    cells, cur, i = [], "", 0
    while i < len(line):
        if line[i] == "\\" and i + 1 < len(line):
            cur += line[i:i + 2]
            i += 2
            continue
        if line[i] == "|":
            cells.append(cur)
            cur = ""
        else:
            cur += line[i]
        i += 1
    return cells[1:]


def test_the_student_comes_from_the_path_never_from_the_metadata(tmp_path):
    assert student_of(tmp_path / "ada" / "E1.ipynb", tmp_path, "bo") == "ada"
    assert student_of(tmp_path / "E1_ada.ipynb", tmp_path) == "ada"
    assert student_of(tmp_path / "ada" / "late" / "E1.ipynb", tmp_path) == "ada"
    # ada hands in a full-marks notebook whose metadata names bo; bo's own scores nothing
    rows = [_row(tmp_path, "ada/E1.ipynb", tests=[_test(points=9, most=9)], student_id="bo"),
            _row(tmp_path, "bo/E1.ipynb", tests=[_test(points=0, most=9)], student_id=None)]
    conflicts = assign_students(rows, tmp_path)
    assert [r["student"] for r in rows] == ["ada", "bo"] and "student_id" not in rows[0]
    assert rows[0]["display_name"] == "bo" and rows[1]["display_name"] is None
    assert [(c["student"], c["claimed"]) for c in conflicts] == [("ada", "bo")]
    write_reports(rows, tmp_path)
    lms = {d["student"]: d for d in _read_csv(tmp_path / "lms.csv")}
    assert lms["ada"]["E1"] == "9" and lms["bo"]["E1"] == "0" and lms["ada"]["name"] == "bo"
    md = (tmp_path / "grades.md").read_text()
    assert "- ada/E1.ipynb: handed in as ada, its metadata names bo" in md
    assert "0 / 9" in (tmp_path / "feedback" / "bo.md").read_text()
    # a row merged from an earlier run (no metadata key) keeps its display name
    assign_students(rows, tmp_path)
    assert rows[0]["display_name"] == "bo"


def test_a_linked_submission_is_its_own_path_not_its_target(tmp_path):
    outside = tmp_path / "elsewhere" / "secret.ipynb"
    outside.parent.mkdir()
    outside.write_text("{}")
    subs = tmp_path / "subs"
    (subs / "ada").mkdir(parents=True)
    (subs / "ada" / "E1.ipynb").symlink_to(outside)
    row = dict(file=str(subs / "ada" / "E1.ipynb"), exercise=None, points=0.0, max_points=0.0, seconds=0.0,
               status="refused", tests=[], errors=["a symbolic link: not graded"])
    assign_students([row], subs)
    assert row["student"] == "ada"
    write_reports([row], subs)
    md = (subs / "grades.md").read_text()
    assert "| ada/E1.ipynb | ada | - | 0 | 0 | refused |" in md and "secret" not in md


def test_ids_are_nfc_and_two_students_never_share_a_feedback_file(tmp_path):
    composed, decomposed, other = "zo\u00eb", "zoe\u0308", "zo\u00e9"
    rows = [_row(tmp_path, f"{s}/E1.ipynb", tests=[_test(points=p)]) for s, p in
            [(composed, 1), (decomposed, 0), (other, 0)]]
    assign_students(rows, tmp_path)
    assert rows[0]["student"] == rows[1]["student"] == composed != rows[2]["student"]
    write_reports(rows, tmp_path)
    files = sorted((tmp_path / "feedback").iterdir())
    assert len(files) == 2 and {f.read_text().splitlines()[0] for f in files} == {
        f"# Feedback for {composed}", f"# Feedback for {other}"}
    assert sorted(d["student"] for d in _read_csv(tmp_path / "lms.csv")) == sorted([composed, other])
    odd = ["ada", "Ada", "ADA", "zo_", "zo-", "../up", "..", ".", "a/b", "a\\b", "con", "", "x\x00y", "tab\tid",
           "a" * 300, "\u65e5\u672c", "ada.md"]
    names = [feedback_name(s) for s in odd]
    assert len({n.lower() for n in names}) == len(odd)  # injective, also blind to case
    for n in names:
        assert re.fullmatch(r"[a-z0-9][a-z0-9_-]*(\.[0-9a-f]{16})?\.md", n) and ".." not in n, n
    assert feedback_name("ada") == "ada.md" and feedback_name("con").startswith("con_.")


def test_an_id_with_a_bar_or_a_line_break_keeps_grades_md_a_table(tmp_path):
    rows = [_row(tmp_path, "x.ipynb", student="a|b\nc\x07d", display_name="n|m",
                 tests=[_test(points=0, message="wrong | here\nand <img src=x> [link](http://x)")]),
            _row(tmp_path, "y.ipynb", student="plain")]
    write_reports(rows, tmp_path)
    table = [line for line in (tmp_path / "grades.md").read_text().splitlines() if line.startswith("|")]
    assert len(table) == 4 and {len(_table_cells(line)) for line in table} == {9}
    assert "<img" not in table[2] and "&lt;img" in table[2] and not re.search(r"(?<!\\)\[", table[2])
    assert [d["student"] for d in _read_csv(tmp_path / "grades.csv")] == ["a|b\nc\x07d", "plain"]
    feedback = [f.read_text() for f in (tmp_path / "feedback").iterdir()]
    assert any(text.startswith("# Feedback for a\\|b c d") for text in feedback)


def test_csv_cells_that_look_like_formulas_are_written_as_text(tmp_path):
    evil = '=HYPERLINK("evil.example?"&A1,"y")'
    rows = [_row(tmp_path, f"{evil}/E1.ipynb", tests=[_test(points=-1.5, message="+1 then")], status="@x"),
            _answer_row(tmp_path, "-2+3/E6.ipynb", "=cmd|' /C calc'!A0 and more text"),
            _row(tmp_path, "'=q/E1.ipynb")]
    assign_students(rows, tmp_path)
    write_reports(rows, tmp_path)
    cells = {}
    for name in ("grades.csv", "lms.csv", "reviews.csv"):
        with (tmp_path / name).open(newline="", encoding="utf-8") as fh:
            cells[name] = list(csv.reader(fh))
    for name, lines in cells.items():
        for cell in (c for line in lines for c in line):
            assert not re.match(r"[=+\-@\t\r]", cell) or re.fullmatch(r"-\d+(\.\d+)?", cell), (name, cell)
    grades = _read_csv(tmp_path / "grades.csv")
    assert grades[0]["student"] == "'" + evil and grades[0]["points"] == "-1.5" and grades[0]["status"] == "'@x"
    assert grades[0]["messages"].startswith("test 1: +1 then") and grades[2]["student"] == "''=q"
    lms = {d["student"]: d for d in _read_csv(tmp_path / "lms.csv")}
    assert lms["'" + evil]["E1"] == "-1.5" and lms["'-2+3"]["awaiting_review"] == "E6"
    (line,) = _read_csv(tmp_path / "reviews.csv")
    assert line["file"] == "'-2+3/E6.ipynb" and line["answer"].startswith("'=cmd")
    # the sheet read back matches the row again: the review applies
    _fill(tmp_path / "reviews.csv", {"E6.ipynb": "1.5"}, comment="-ok")
    apply_reviews(rows, tmp_path)
    assert rows[1]["tests"][1]["reviewed"] == 1.5 and rows[1]["points"] == 7.5
    assert rows[1]["tests"][1]["message"] == "reviewed: -ok"
    write_reports(rows, tmp_path)  # written again, the comment does not gather quotes
    assert _read_csv(tmp_path / "reviews.csv")[0]["comment"] == "'-ok"
    assert csv_untext(csv_text("''=x")) == "''=x" and csv_untext("'plain") == "'plain"


@pytest.mark.parametrize("value", ["nan", "1,5", "5", "-1", "inf", "1e400", "one", "=1", "0x1"])
def test_review_points_that_are_not_a_number_within_the_maximum_are_refused(tmp_path, value):
    rows = [_answer_row(tmp_path, "ada/E6.ipynb", "first answer,\nover two lines"),
            _answer_row(tmp_path, "bo/E6.ipynb", "second answer")]
    write_reports(rows, tmp_path)
    _fill(tmp_path / "reviews.csv", {"ada/E6.ipynb": "1", "bo/E6.ipynb": value})
    before = json.dumps(rows)
    with pytest.raises(SystemExit) as err:
        apply_reviews(rows, tmp_path)
    msg = str(err.value)
    assert "reviews.csv, line 4: bo/E6.ipynb, test_5_answer" in msg and repr(value) in msg and "0 to 2" in msg
    assert "ada/E6.ipynb" not in msg and json.dumps(rows) == before  # nothing applied


def test_review_points_empty_or_within_the_maximum_apply(tmp_path):
    rows = [_answer_row(tmp_path, "ada/E6.ipynb", "first"), _answer_row(tmp_path, "bo/E6.ipynb", "second"),
            _answer_row(tmp_path, "cy/E6.ipynb", "third")]
    write_reports(rows, tmp_path)
    _fill(tmp_path / "reviews.csv", {"ada/E6.ipynb": " 2 ", "bo/E6.ipynb": "", "cy/E6.ipynb": "0.5"})
    apply_reviews(rows, tmp_path)
    assert [r["points"] for r in rows] == [8.0, 6.0, 6.5]
    assert [r["status"] for r in rows] == ["ok", "awaiting review", "ok"]


def test_a_review_holds_for_the_whole_answer_and_only_for_it(tmp_path):
    text = "".join(f"word{i} " for i in range(1500))  # 10,390 characters
    assert len(text) > 7000
    rows = [_answer_row(tmp_path, "ada/E6.ipynb", text)]
    write_reports(rows, tmp_path)
    (line,) = _read_csv(tmp_path / "reviews.csv")
    assert line["answer"] == text and line["answer_sha256"] == hashlib.sha256(text.encode()).hexdigest()
    _fill(tmp_path / "reviews.csv", {"E6.ipynb": "2"})
    apply_reviews(rows, tmp_path)
    assert rows[0]["points"] == 8
    changed = text[:6500] + "X" + text[6501:]
    rows = [_answer_row(tmp_path, "ada/E6.ipynb", changed)]
    apply_reviews(rows, tmp_path)
    assert rows[0]["status"] == "awaiting review" and rows[0]["points"] == 6
    write_reports(rows, tmp_path)
    (line,) = _read_csv(tmp_path / "reviews.csv")
    assert line["points"] == "" and line["answer"] == changed
    # an answer longer than the csv module's default field limit is read back too
    huge = "x " * 150_000
    rows = [_answer_row(tmp_path, "ada/E6.ipynb", huge)]
    write_reports(rows, tmp_path)
    _fill(tmp_path / "reviews.csv", {"E6.ipynb": "1"})
    apply_reviews(rows, tmp_path)
    assert rows[0]["points"] == 7


def test_lms_marks_the_exercises_whose_points_await_review(tmp_path):
    done = _answer_row(tmp_path, "ada/E6_first.ipynb", "the first answer", points=6.0)
    done["tests"][1].update(points=0.0, reviewed=0.0, message="reviewed: off topic")
    rows = [done, _answer_row(tmp_path, "ada/E6_second.ipynb", "the second answer", points=5.0),
            _row(tmp_path, "ada/E1.ipynb", tests=[_test(points=9, most=9)]),
            _answer_row(tmp_path, "bo/E6.ipynb", "bo's answer", points=3.0)]
    rows[0]["status"] = "ok"
    assign_students(rows, tmp_path)
    write_reports(rows, tmp_path)
    lms = {d["student"]: d for d in _read_csv(tmp_path / "lms.csv")}
    assert list(lms["ada"]) == ["student", "name", "E1", "E6", "total", "awaiting_review"]
    # ada's best so far is 6, but the second file's review could lift it to 7
    assert lms["ada"]["E6"] == "6" and lms["ada"]["total"] == "15" and lms["ada"]["awaiting_review"] == "E6"
    assert lms["bo"]["E6"] == "3" and lms["bo"]["awaiting_review"] == "E6"
    md = (tmp_path / "grades.md").read_text()
    assert "- ada, E6 (ada/E6_second.ipynb): 5 points so far, 2 more await review" in md
    assert "ada/E6_first.ipynb): 6" not in md
    ada = (tmp_path / "feedback" / "ada.md").read_text()
    assert "Not final yet: E6." in ada and "5 / 8, awaiting review; 2 points await review" in ada
    _fill(tmp_path / "reviews.csv", {"E6_first.ipynb": "0", "E6_second.ipynb": "0", "bo/E6.ipynb": "2"})
    apply_reviews(rows, tmp_path)
    write_reports(rows, tmp_path)
    lms = {d["student"]: d for d in _read_csv(tmp_path / "lms.csv")}
    assert lms["ada"]["awaiting_review"] == "" and lms["bo"]["E6"] == "5" and lms["bo"]["awaiting_review"] == ""
    assert "Not final" not in (tmp_path / "feedback" / "ada.md").read_text()
    # a review still to come that cannot pass the best file leaves the exercise complete
    low = _answer_row(tmp_path, "ada/E6_third.ipynb", "a third answer", points=1.0, student="ada")
    write_lms(rows + [low], tmp_path)
    assert {d["student"]: d for d in _read_csv(tmp_path / "lms.csv")}["ada"]["awaiting_review"] == ""


def test_identical_work_across_students_is_listed(tmp_path):
    same = "The widest model drops out and the error stays small in steady state, since the others cover it."
    rows = [_answer_row(tmp_path, "ada/E6.ipynb", same, sha256="a" * 64),
            _answer_row(tmp_path, "bo/E6.ipynb", "  " + same.replace(" ", "\n", 3), sha256="b" * 64),
            _row(tmp_path, "ada/E1.ipynb", sha256="c" * 64), _row(tmp_path, "cy/E1.ipynb", sha256="c" * 64),
            _row(tmp_path, "cy/E1_again.ipynb", sha256="d" * 64), _row(tmp_path, "cy/E1_copy.ipynb", sha256="d" * 64),
            _row(tmp_path, "dee/E1.ipynb")]  # no sha256: tolerated
    assign_students(rows, tmp_path)
    write_reports(rows, tmp_path)
    sim = (tmp_path / "similarities.md").read_text()
    books, answers = sim.split("## Identical written answers")
    assert "ada (ada/E1.ipynb), cy (cy/E1.ipynb)" in books and "dddd" not in books and "none found" not in books
    assert "ada (ada/E6.ipynb, test_5_answer), bo (bo/E6.ipynb, test_5_answer)" in answers
    md = (tmp_path / "grades.md").read_text()
    assert md.rstrip().endswith("1 set(s) of identical notebooks and 1 of identical written answers from "
                                "different students: see `similarities.md`.")
    write_reports(rows[-3:], tmp_path)
    sim = (tmp_path / "similarities.md").read_text()
    assert sim.count("none found") == 2
    assert (tmp_path / "grades.md").read_text().rstrip().endswith("none found (see `similarities.md`)")


def test_refused_files_get_a_row_each_and_no_exercise_column(tmp_path):
    rows = [dict(file=str(tmp_path / "ada" / "E1.ipynb"), exercise=None, points=0.0, max_points=0.0, seconds=0.0,
                 status="refused", tests=[], errors=["a symbolic link, not a file: not graded"]),
            dict(file=str(tmp_path / "bo" / "E2.ipynb"), exercise=None, points=0, max_points=0, status="refused",
                 errors=["a special file (a FIFO), not a notebook: not graded"]),  # no tests, no seconds
            _row(tmp_path, "ada/E2.ipynb", "E2", [_test(points=3, most=4)])]
    assign_students(rows, tmp_path)
    write_reports(rows, tmp_path)
    md = (tmp_path / "grades.md").read_text()
    assert "| ada/E1.ipynb | ada | - | 0 | 0 | refused | 0 | a symbolic link, not a file: not graded | - |" in md
    assert "| bo/E2.ipynb | bo | - | 0 | 0 | refused | 0 | a special file (a FIFO)" in md
    lms = _read_csv(tmp_path / "lms.csv")
    assert [(d["student"], d.get("E2"), d["total"]) for d in lms] == [("ada", "3", "3"), ("bo", "", "0")]
    assert list(lms[0]) == ["student", "name", "E2", "total", "awaiting_review"]
    assert "not a notebook" in (tmp_path / "feedback" / "bo.md").read_text()
    assert len(_read_csv(tmp_path / "grades.csv")) == 3


def test_odd_or_missing_students_never_stop_the_reports(tmp_path):
    rows = [_row(tmp_path, "a.ipynb"), _row(tmp_path, "b.ipynb", student=None), _row(tmp_path, "c.ipynb", student=3),
            _row(tmp_path, "d.ipynb", student="../../outside"), _row(tmp_path, "e.ipynb", student=""),
            _row(tmp_path, "f.ipynb", student="con", exercise="Ex"),
            _answer_row(tmp_path, "g.ipynb", "a lone surrogate \ud800 in the answer"),
            dict(file=None, exercise="E1", points=None, max_points="9", status=None, tests=None, errors=None),
            dict()]
    paths = write_reports(rows, tmp_path)
    assert all(p.exists() for p in paths)
    assert all(p.parent == tmp_path / "feedback" for p in (tmp_path / "feedback").rglob("*"))
    assert not (tmp_path.parent / "outside.md").exists()
    lms = [d["student"] for d in _read_csv(tmp_path / "lms.csv")]
    assert lms == sorted({"", "3", "../../outside", "con"})
    assert len([line for line in (tmp_path / "grades.md").read_text().splitlines() if line.startswith("| ")]) == 10
    assert json.loads((tmp_path / "grades.json").read_text())[5]["exercise"] == "Ex"
