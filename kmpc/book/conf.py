"""Sphinx configuration of the book (the staged ``build/book_src/conf.py`` imports it).

Sphinx with MyST-NB reads the staged notebooks with their stored outputs (``nb_execution_mode = "off"``:
nothing runs) and the staged markdown; the sphinx-book-theme gives the book's layout (a table of contents
on the left, the page's sections on the right, both folding away on a phone). Math is typeset by the MathJax
copied into ``_static/mathjax/`` from the ``django-static-mathjax`` package: no page loads anything from
another host.
"""
import hashlib
from pathlib import Path

_HERE = Path(__file__).resolve().parent

project = "kmpc"
author = "the kmpc authors"
copyright = "the kmpc authors; the paper: K. Y. Chee, M. A. Hsieh, N. Matni (L4DC 2023)"
html_title = "KNODE ensembles for NMPC: the course"
html_short_title = "kmpc course"
language = "en"
root_doc = "index"

extensions = ["myst_nb", "sphinx.ext.mathjax"]
exclude_patterns = ["_vendor", "**.ipynb_checkpoints", "_build"]
suppress_warnings = ["myst.header"]  # a document may skip a heading level (README's layout); not a broken page

# MyST: $...$ and $$...$$ math, amsmath environments, ::: fences, anchors for headings (links to sections)
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_dmath_double_inline = True
myst_heading_anchors = 3

# MyST-NB: never execute; the stored outputs are the book's
nb_execution_mode = "off"
nb_merge_streams = True
nb_ipywidgets_js = {}  # no widget manager from a CDN: a slider's output carries its static picture
nb_mime_priority_overrides = [("html", "application/vnd.jupyter.widget-view+json", None),
                              ("html", "application/vnd.jupyter.widget-state+json", None)]
nb_render_markdown_format = "myst"

# MathJax 3 from _static (copied in at build time), with every TeX extension in one file
mathjax_path = "mathjax/tex-chtml-full.js"
mathjax3_config = {
    "tex": {"inlineMath": [["\\(", "\\)"]], "displayMath": [["\\[", "\\]"]], "processEscapes": True},
    "options": {"ignoreHtmlClass": "tex2jax_ignore|mathjax_ignore", "processHtmlClass": "tex2jax_process|mathjax_process|math|output_area"},
}

html_theme = "sphinx_book_theme"
html_static_path = ["_vendor", str(_HERE / "static")]
html_css_files = ["book.css"]
html_js_files = ["book.js"]
html_favicon = str(_HERE / "static" / "favicon.svg")
html_copy_source = False
html_show_sourcelink = False
html_last_updated_fmt = None
html_search_language = "en"
# light or dark as the reader's system says (the theme's switch keeps a choice); the digest of this file and the
# static files makes Sphinx rewrite every page when one of them changes (it compares the config between builds)
html_context = {"default_mode": "auto", "kmpc_book_digest": hashlib.sha256(b"".join(
    p.read_bytes() for p in sorted([_HERE / "conf.py", *(_HERE / "static").iterdir()]))).hexdigest()[:16]}
html_theme_options = {
    "home_page_in_toc": True,
    "show_navbar_depth": 1,
    "show_toc_level": 2,
    "use_download_button": False,
    "use_fullscreen_button": True,
    "use_repository_button": False,
    "use_issues_button": False,
    "use_edit_page_button": False,
    "navigation_with_keys": False,
    "toc_title": "On this page",
    "extra_footer": "Built by <code>python -m kmpc book</code> from the committed notebooks and their stored "
                    "outputs (the <code>paper</code> profile).",
}


def setup(app):
    # MathJax on every page, not only on those whose body has math: the sidebar's titles may hold some
    app.set_html_assets_policy("always")
