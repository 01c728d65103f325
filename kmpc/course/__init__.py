"""The course: six graded exercises (``exercises/``), the grader that checks them, and the commands
that hand them out and grade them.

* :mod:`kmpc.course.grader`: the grading framework; each exercise's checks and reference solutions
  are in ``exercises/checks/E<k>.py``, outside the package;
* :mod:`kmpc.course.problems`: the small problems the exercises and their checks share;
* :mod:`kmpc.course.assign`: ``python -m kmpc assign``, the student copies of the source notebooks;
* :mod:`kmpc.course.grade`: ``python -m kmpc grade FOLDER``, execute and grade submitted notebooks.

A notebook's check cell is ``from kmpc.course import check`` then ``check("E1", globals())``.
"""
from .grader import check

__all__ = ["check"]
