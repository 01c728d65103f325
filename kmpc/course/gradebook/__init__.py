"""The gradebook: what :func:`kmpc.course.grade.grade` writes for the instructor, in one folder.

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

Its modules, each with the rules it keeps:

* :mod:`.rows`: a row as the files read it: who it belongs to (its path alone), its fields whatever
  they hold, and its text made safe for Markdown and for a spreadsheet;
* :mod:`.reports`: the files above, written from the rows (:func:`.reports.write_reports`);
* :mod:`.reviews`: ``reviews.csv``, written, read back and applied to the rows.
"""
