"""The instructor's reports: a feedback file per student, an LMS table (one row per student, one
column per exercise), written answers that score nothing until reviewed, re-grading one student."""
import csv
import pathlib
import subprocess
import sys

import pytest

from kmpc.course.grade import grade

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
    assert set(lms) == {"ada", "bo"} and list(next(iter(lms.values()))) == ["student", "E1", "E6", "total"]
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
