"""The course as a book: a static web site of the committed notebooks, the README, the report and the docs.

``python -m kmpc book`` (:mod:`kmpc.book.build`) stages copies of the committed files under ``build/book_src/``
(which files: :mod:`kmpc.book.contents`; their links: :mod:`kmpc.book.links`; a notebook's page:
:mod:`kmpc.book.notebook_pages`) and runs Sphinx with MyST-NB on them (:mod:`kmpc.book.conf`), executing
nothing: the notebooks' stored outputs are the book's. Math is
typeset by a local copy of MathJax, so the site works with no network. :mod:`kmpc.book.sliders` holds the two
slider widgets of notebooks 02 and 03. ``docs/book.md`` says what the book holds and what it costs.
"""
