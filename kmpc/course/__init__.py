"""The course: six graded exercises (``exercises/``), the grader that checks them, and the commands
that hand them out and grade them.

* :mod:`kmpc.course.grader`: the grading framework; each exercise's checks and reference solutions
  are in ``exercises/checks/E<k>.py``, outside the package; :mod:`kmpc.course.public_check`: a
  release's public check of each answer's form;
* :mod:`kmpc.course.rpc`: the grader <-> kernel protocol: the checks read a submission's variables and
  call its functions as plain data, from the grader's process (:mod:`kmpc.course.remote`: its
  ``make`` and ``ModuleData``, where the check files import them);
* :mod:`kmpc.course.kernel`, :mod:`kmpc.course.sandbox`: a kernel under a deadline that always holds,
  in an OS sandbox where the machine has one;
* :mod:`kmpc.course.problems`: the small problems the exercises and their checks share;
* :mod:`kmpc.course.assign`: ``python -m kmpc assign``, the student copies, and ``--release DIR``;
* :mod:`kmpc.course.grade`: ``python -m kmpc grade FOLDER``, grade the notebooks handed in;
  :mod:`kmpc.course.execute`: one notebook executed in a fresh kernel and graded;
* :mod:`kmpc.course.gradebook`: the instructor's files (tables, LMS CSV, feedback, similarities) and
  the review sheet.

A notebook's check cell is ``from kmpc.course import check`` then ``check("E1", globals())``.
"""
from .grader import check

__all__ = ["check"]
