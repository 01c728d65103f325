"""The book (``python -m kmpc book``): built once from the committed files, served on a local port and opened,
page by page, in headless Chromium.

Every page opens with no console error, no failed or outside request, no broken internal link or image; its
math is typeset (no ``$...$`` or ``\\(...\\)`` left in the text) and every figure has an alt text; Sphinx's
search finds the terminal-set pages; screenshots of the landing page, notebook 04 and the report are written to
``build/book/_screenshots/``. Without a browser (Debian's ``chromium`` and the ``playwright`` package) these tests
skip with how to install it, or fail where ``KMPC_REQUIRE_BROWSER=1`` (CI). The tests that need no browser check
that no exercise solution and no page of ``exercises/source/`` or ``exercises/checks/`` reaches the site, that
every notebook page says which notebook it is, the paper's section and how to run it, and how links are
rewritten. The last test opens JupyterLab, runs a small notebook with the slider widgets and moves them.
"""
from __future__ import annotations

import functools
import html
import http.server
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from kmpc.book.build import OUT, STAGE, build, stage
from kmpc.book.contents import Site, Source
from kmpc.book.links import rewrite_markdown

ROOT = Path(__file__).resolve().parent.parent
SITE = ROOT / OUT
SHOTS = SITE / "_screenshots"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
MACHINE_PATH = re.compile(r"PosixPath\(|(?<![\w.])/(?:home|root|work|tmp|usr|opt|var|Users)/")
HISTORY = re.compile(r"\b(issues?|tickets?|TODO|FIXME|XXX|previous (?:run|version|commit)s?)\b", re.I)


def chromium():
    """The path of Chromium and the playwright module, or skip (fail under KMPC_REQUIRE_BROWSER=1) saying how to
    install them."""
    path = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
    try:
        import playwright.sync_api  # noqa: F401
        missing = [] if path else ["chromium"]
    except ImportError:
        missing = ["playwright"] + ([] if path else ["chromium"])
    if missing:
        msg = (f"the book's browser tests need {' and '.join(missing)}: apt-get install -y chromium (Debian's, as "
               f"root) and pip install -r environment.txt (playwright, which drives it; no browser download)")
        if os.environ.get("KMPC_REQUIRE_BROWSER") == "1":
            pytest.fail(msg + " [KMPC_REQUIRE_BROWSER=1]")
        pytest.skip(msg)
    return path


# ---------------- the site, built once ----------------

@pytest.fixture(scope="module")
def book():
    return build(ROOT)


def html_pages():
    return sorted(p for p in SITE.rglob("*.html") if not p.relative_to(SITE).parts[0].startswith("_"))


def text_of(page_html):
    """The visible text of an HTML page, roughly: scripts and styles dropped, tags removed, entities unescaped."""
    body = re.sub(r"(?is)<(script|style)\b.*?</\1>", " ", page_html)
    return html.unescape(re.sub(r"<[^>]+>", "", body))


def test_every_page_is_there_and_none_from_the_solutions(book):
    built = {p.relative_to(SITE).as_posix() for p in html_pages()}
    notebooks = sorted(f.name for f in (ROOT / "notebooks").glob("0[1-9]_*.ipynb"))
    assert len(notebooks) >= 8
    want = {"index.html", "figures/REPORT.html", "exercises/README.html"}
    want |= {f"notebooks/{Path(n).stem}.html" for n in notebooks}
    want |= {f"exercises/student/{p.stem}.html" for p in (ROOT / "exercises" / "student").glob("E*.ipynb")}
    want |= {f"docs/{p.stem}.html" for p in (ROOT / "docs").glob("*.md")}
    assert want <= built, sorted(want - built)
    everything = [p.relative_to(SITE).as_posix() for p in SITE.rglob("*")]
    stray = [p for p in everything if "exercises/source" in p or "exercises/checks" in p]
    assert not stray, stray
    assert not [p for p in book["pages"] if p.startswith(("exercises/source", "exercises/checks"))]
    index = (SITE / "searchindex.js").read_text()
    assert "exercises/source" not in index and "exercises/checks" not in index


def test_no_solution_reaches_the_site(book):
    """No solution line (over 15 characters, between ``# BEGIN SOLUTION`` and ``# END SOLUTION`` in
    ``exercises/source/``, and not also outside them) is in any file of the site. Lines that the course's own
    notebooks (``notebooks/``) also hold are public text of the course, not the exercises' answers: the whole
    site may hold those, the exercises' pages not even those."""
    from kmpc.course.assign import solution_split

    inside, outside = solution_split()
    solutions = {line for line in inside - outside if len(line) > 15}
    assert solutions, "exercises/source holds no solution region: the check would check nothing"
    taught = "\n".join("".join(cell["source"]) for nb in (ROOT / "notebooks").glob("*.ipynb")
                        for cell in json.loads(nb.read_text())["cells"])
    texts = {}
    for p in SITE.rglob("*"):
        if p.is_file() and p.suffix in (".html", ".js", ".txt", ".json", ".ipynb", ".md", ".inv") \
                and "_screenshots" not in p.parts and "mathjax" not in p.parts:
            raw = p.read_text(errors="replace")
            name = p.relative_to(SITE).as_posix()
            texts[name] = raw
            if p.suffix == ".html":
                texts[name + " (text)"] = text_of(raw)
    assert any(n.startswith("exercises/student/") for n in texts)
    found = sorted({(line, name) for name, t in texts.items() for line in solutions
                    if line in t and (line not in taught or name.startswith("exercises/"))})
    assert not found, "solution lines in the site:\n" + "\n".join(f"{n}: {line}" for line, n in found[:20])


def test_notebook_pages_say_which_what_and_how(book):
    report = SITE / "figures" / "REPORT.html"
    assert report.exists()
    pages = sorted((SITE / "notebooks").glob("0[1-9]_*.html"))
    for i, page in enumerate(pages):
        nn = page.name[:2]
        raw = page.read_text()
        text = " ".join(text_of(raw).split())
        nb = json.loads((ROOT / "notebooks" / (page.stem + ".ipynb")).read_text())
        first = next(c for c in nb["cells"] if c["cell_type"] == "markdown")
        section = re.search(r"\*\*Paper:\*\*\s*(.+?)(?:\(|,|\n)", "".join(first["source"])).group(1).strip()
        # a template (a case outside the paper) runs with its own sizes: reproduce does not make its outputs
        template = nb.get("metadata", {}).get("kmpc", {}).get("study_part") == "template"
        made_by = "own small sizes" if template else "python -m kmpc reproduce"
        for words in [f"Notebook {nn} of {len(pages):02d}", f"notebooks/{page.stem}.ipynb", section,
                      "jupyter lab notebooks/", "quick", made_by]:
            assert words in text, (page.name, words)
        hrefs = set(re.findall(r'href="([^"#]+)(?:#[^"]*)?"', raw))
        assert "../figures/REPORT.html" in hrefs, page.name
        neighbours = [p.name for p in pages[max(0, i - 1):i + 2] if p != page]
        assert all(n in hrefs for n in neighbours), (page.name, neighbours)
    for page in sorted((SITE / "exercises" / "student").glob("E*.html")):
        text = " ".join(text_of(page.read_text()).split())
        assert "jupyter lab exercises/student/" in text and "Paper:" in text, page.name


def test_the_site_is_self_contained_and_speaks_of_the_project(book):
    assert (SITE / "_static" / "mathjax" / "tex-chtml-full.js").exists()
    assert list((SITE / "_static" / "mathjax" / "output" / "chtml" / "fonts" / "woff-v2").glob("*.woff"))
    loaded = re.compile(r"""<(?:script|link|img|iframe|source)\b[^>]*\b(?:src|href)=["']((?:https?:)?//[^"']+)""")
    problems = []
    for page in html_pages():
        raw = page.read_text()
        problems += [f"{page.relative_to(SITE)}: loads {u}" for u in loaded.findall(raw)]
        text = text_of(raw)
        for rule in (MACHINE_PATH, HISTORY):
            if m := rule.search(text):
                problems.append(f"{page.relative_to(SITE)}: {text[max(0, m.start() - 40):m.end() + 40]!r}")
    assert not problems, "\n".join(problems)


def test_a_second_build_stages_nothing_new(book):
    site, written = stage(Source(ROOT), ROOT / STAGE)
    assert written == 0
    assert len(site.docs) == len(book["pages"])


def test_links_are_rewritten_for_the_site(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "notebooks").mkdir()
    (tmp_path / "figures").mkdir()
    (tmp_path / "docs" / "speed.md").write_text("# Speed\n\nSee [the README](../README.md).\n")
    (tmp_path / "figures" / "f.png").write_bytes(b"\x89PNG")
    nb = dict(cells=[dict(cell_type="markdown", metadata={}, source="# 01 · A\n\n**Paper:** Sec. 1.\n")],
              metadata={}, nbformat=4, nbformat_minor=4)
    (tmp_path / "notebooks" / "01_a.ipynb").write_text(json.dumps(nb))
    readme = ("# R\n\n[speed](docs/speed.md), [params](kmpc/params.py), ![F1](figures/f.png), "
              "`01_a` and `docs/speed.md`; notebook 01, notebooks 01 and 02.\n\n```\n[x](docs/speed.md) `01_a`\n```\n")
    (tmp_path / "README.md").write_text(readme)
    site = Site(Source(tmp_path))
    out = rewrite_markdown(readme, "README.md", site)
    assert "[speed](docs/speed.md)" in out
    assert "params (`kmpc/params.py`)" in out and "(kmpc/params.py)" not in out
    assert "![F1](figures/f.png)" in out
    assert "[`01_a`](notebooks/01_a.ipynb)" in out and "[`docs/speed.md`](docs/speed.md)" in out
    assert "[notebook 01](notebooks/01_a.ipynb)" in out
    assert "notebooks [01](notebooks/01_a.ipynb) and 02." in out  # the site has no notebook 02
    assert "```\n[x](docs/speed.md) `01_a`\n```" in out  # fenced code is left alone
    assert "[the README](../index.md)" in rewrite_markdown((tmp_path / "docs" / "speed.md").read_text(),
                                                          "docs/speed.md", site)


# ---------------- in the browser ----------------

class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def server(book):
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(SITE)))
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{srv.server_port}/"
    srv.shutdown()
    srv.server_close()


PAGE_CHECKS = r"""async () => {
  if (window.MathJax && MathJax.startup && MathJax.startup.promise) { await MathJax.startup.promise; }
  const imgs = [...document.querySelectorAll('article img, .bd-article img')];
  await Promise.all(imgs.map(i => i.complete ? null : new Promise(r => { i.onload = i.onerror = r; })));
  const clone = document.querySelector('.bd-article, article, body').cloneNode(true);
  clone.querySelectorAll('pre, code, script, style, mjx-container, mjx-assistive-mml, .highlight').forEach(e => e.remove());
  return {
    ids: [...document.querySelectorAll('[id], a[name]')].map(e => e.id || e.getAttribute('name')),
    links: [...document.querySelectorAll('a[href]')].map(a => a.href),
    images: imgs.map(i => ({src: i.currentSrc || i.src, alt: i.getAttribute('alt'), ok: i.complete && i.naturalWidth > 0})),
    text: clone.textContent,
    rawMath: [...document.querySelectorAll('.math')].filter(e => !e.querySelector('mjx-container')).map(e => e.textContent.slice(0, 80)),
    texErrors: [...document.querySelectorAll('mjx-merror')].map(e => e.textContent.slice(0, 80)),
    typeset: document.querySelectorAll('mjx-container').length,
  };
}"""


@pytest.fixture(scope="module")
def crawl(server, tmp_path_factory):
    """Every page of the site opened once: what each page showed, logged and requested."""
    path = chromium()
    from playwright.sync_api import sync_playwright

    out = {}
    outside = []
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(str(tmp_path_factory.mktemp("chromium-profile")),
                                                    executable_path=path, headless=True, args=FLAGS,
                                                    viewport={"width": 1280, "height": 900})

        def route(r):
            host = urllib.parse.urlsplit(r.request.url).hostname
            if host not in ("127.0.0.1", "localhost"):
                outside.append(r.request.url)
                return r.abort()
            return r.continue_()
        ctx.route("**/*", route)
        page = ctx.new_page()
        log = []
        page.on("console", lambda m: log.append(f"console {m.type}: {m.text}") if m.type in ("error", "warning") else None)
        page.on("pageerror", lambda e: log.append(f"page error: {e}"))
        # a favicon's fetch that Chromium abandons (ERR_ABORTED, seen on a loaded machine) is the browser's, not the
        # page's: the file is in the site (test_the_site_is_self_contained_and_speaks_of_the_project)
        page.on("requestfailed", lambda r: None if (r.failure == "net::ERR_ABORTED" and r.url.startswith(server)
                                                    and r.url.endswith("favicon.svg"))
                else log.append(f"request failed: {r.url} {r.failure}"))
        page.on("response", lambda r: log.append(f"HTTP {r.status}: {r.url}") if r.status >= 400 else None)
        for p in html_pages():
            rel = p.relative_to(SITE).as_posix()
            log.clear()
            page.goto(server + rel, wait_until="load")
            info = page.evaluate(PAGE_CHECKS)
            page.wait_for_load_state("networkidle")
            info["log"] = list(log)
            out[rel] = info
        SHOTS.mkdir(exist_ok=True)
        for name, rel in [("landing", "index.html"), ("notebook04", next(r for r in out if r.startswith("notebooks/04_"))),
                          ("report", "figures/REPORT.html")]:
            page.goto(server + rel, wait_until="load")
            page.evaluate(PAGE_CHECKS)
            page.screenshot(path=str(SHOTS / f"{name}.png"))
        page.set_viewport_size({"width": 390, "height": 844})
        page.goto(server + "index.html", wait_until="load")
        page.screenshot(path=str(SHOTS / "landing-phone.png"))
        page.set_viewport_size({"width": 1280, "height": 900})
        log.clear()
        page.goto(server + "search.html?q=terminal+set", wait_until="load")
        page.wait_for_function("() => document.body.innerText.includes('Search finished')", timeout=60_000)
        results = page.eval_on_selector_all("#search-results ul.search li a", "els => els.map(a => a.href)")
        search = dict(results=results, log=list(log))
        ctx.close()
    return dict(pages=out, outside=outside, search=search, base=server)


def test_every_page_opens_without_an_error_or_an_outside_request(crawl):
    assert len(crawl["pages"]) >= 20
    logged = [f"{p}: {m}" for p, info in crawl["pages"].items() for m in info["log"]]
    assert not logged, "\n".join(logged)
    assert not crawl["outside"], crawl["outside"]


def test_no_broken_internal_link_or_image(crawl):
    base = crawl["base"]
    ids = {p: set(info["ids"]) for p, info in crawl["pages"].items()}
    broken = []
    for p, info in crawl["pages"].items():
        for href in info["links"]:
            if not href.startswith(base):
                continue
            url = urllib.parse.urlsplit(href[len(base):])
            target = urllib.parse.unquote(url.path) or p
            if target.endswith("/") or not target:
                target += "index.html"
            if not (SITE / target).is_file():
                broken.append(f"{p}: link to {target} (no such file)")
            elif url.fragment and target in ids and urllib.parse.unquote(url.fragment) not in ids[target]:
                broken.append(f"{p}: link to {target}#{url.fragment} (no such anchor)")
        broken += [f"{p}: image {i['src']} did not load" for i in info["images"] if not i["ok"]]
    assert not broken, "\n".join(sorted(set(broken)))


def test_math_is_typeset(crawl):
    left = []
    for p, info in crawl["pages"].items():
        left += [f"{p}: untypeset math {m!r}" for m in info["rawMath"]]
        left += [f"{p}: TeX error {m!r}" for m in info["texErrors"]]
        for pattern in (r"\$[^$\s][^$]{0,200}?\$", r"\\\(.{0,80}?\\\)", r"\\\[.{0,80}?\\\]"):
            left += [f"{p}: {m.group(0)!r} in the text" for m in re.finditer(pattern, info["text"], re.S)]
    assert not left, "\n".join(left[:30])
    typeset = {p: info["typeset"] for p, info in crawl["pages"].items() if p.startswith("notebooks/")}
    assert all(n > 0 for n in typeset.values()), typeset  # every notebook page has math, and it was typeset


def test_every_figure_has_an_alt_text(crawl):
    bad, figures = [], 0
    for p, info in crawl["pages"].items():
        for i in info["images"]:
            figures += 1
            alt = (i["alt"] or "").strip()
            if not alt or re.search(r"\.(png|jpe?g|svg|gif)$", alt, re.I) or "/" in alt.split()[0]:
                bad.append(f"{p}: {i['src']} alt={alt!r}")
    assert figures >= 20
    assert not bad, "\n".join(bad)


def test_search_finds_the_terminal_set(crawl):
    found = [urllib.parse.urlsplit(u).path for u in crawl["search"]["results"]]
    assert any("/notebooks/03_stability_terminal_ingredients.html" in f for f in found), found
    assert any("/exercises/student/E4_terminal_set.html" in f for f in found), found
    assert not crawl["search"]["log"], crawl["search"]["log"]


def test_screenshots_are_written(crawl):
    for name in ("landing", "notebook04", "report", "landing-phone"):
        data = (SHOTS / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name


# ---------------- the sliders, live in JupyterLab ----------------

SLIDER_NOTEBOOK = [
    """import numpy as np
from kmpc.book.sliders import gamma_slider, weights_slider

rng = np.random.default_rng(0)
M = rng.normal(size=(6, 5, 5))
G_test = np.einsum("kij,klj->kil", M, M) / 5 + 0.1 * np.eye(5)   # six small test trajectories
equal = np.full(5, 0.2)
different = np.array([0.1, 0.3, 0.0, 0.2, 0.4])
weights_slider(G_test, [64, 128, 192, 256, 320], equal, different, single_median=1.0, G_holdout=G_test[0])""",
    """Z = rng.normal(size=(200, 2))

def margins(gamma):   # a toy (d) and (e): (e) fails above gamma = 0.3
    E = np.sqrt(gamma) * Z / np.linalg.norm(Z, axis=1, keepdims=True).max()
    return E, -0.5 * gamma + 0 * E[:, 0], (gamma - 0.3) * np.abs(E[:, 1])

gamma_slider(margins, largest=0.3, gamma=0.01, grid=9)""",
]


# the caption of slider figure i no longer reads ``old`` (the HTML widget replaces its element on each move)
CHANGED = "([i, old]) => document.querySelectorAll('.kmpc-slider-caption')[i].innerText !== old"


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def jupyterlab(tmp_path):
    """JupyterLab on a local port with a token, in a folder holding the small slider notebook."""
    cells = [dict(cell_type="code", execution_count=None, metadata={}, outputs=[], source=s, id=f"c{i}")
             for i, s in enumerate(SLIDER_NOTEBOOK)]
    nb = dict(cells=cells, metadata=dict(kernelspec=dict(name="python3", display_name="Python 3", language="python")),
              nbformat=4, nbformat_minor=5)
    work = tmp_path / "work"
    work.mkdir()
    (work / "sliders.ipynb").write_text(json.dumps(nb))
    port, token = _free_port(), os.urandom(12).hex()
    env = dict(os.environ, KMPC_PROFILE="quick", JUPYTER_CONFIG_DIR=str(tmp_path / "config"),
               JUPYTER_RUNTIME_DIR=str(tmp_path / "runtime"), IPYTHONDIR=str(tmp_path / "ipython"),
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    cmd = [sys.executable, "-m", "jupyter", "lab", "--no-browser", f"--port={port}", "--ServerApp.ip=127.0.0.1",
           "--ServerApp.port_retries=0", f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={work}",
           "--allow-root", "--LabApp.expose_app_in_browser=True", "--LabApp.news_url=", "--LabApp.extension_manager=readonly",
           "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
           f"--LabApp.user_settings_dir={tmp_path / 'settings'}", f"--LabApp.workspaces_dir={tmp_path / 'workspaces'}"]
    log = open(tmp_path / "jupyterlab.log", "w")
    proc = subprocess.Popen(cmd, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(240):  # a hang guard: up to two minutes for the server to answer
            if proc.poll() is not None:
                break
            try:
                urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=2).read()
                break
            except OSError:
                time.sleep(0.5)
        else:
            pytest.fail("JupyterLab did not answer: " + (tmp_path / "jupyterlab.log").read_text()[-2000:])
        if proc.poll() is not None:
            pytest.fail("JupyterLab stopped: " + (tmp_path / "jupyterlab.log").read_text()[-2000:])
        yield dict(url=f"{base}/lab/tree/sliders.ipynb?token={token}", log=tmp_path / "jupyterlab.log")
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def test_the_sliders_move_in_jupyterlab(jupyterlab, tmp_path):
    path = chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(str(tmp_path / "chromium-profile"), executable_path=path,
                                                    headless=True, args=FLAGS, viewport={"width": 1400, "height": 1000})
        page = ctx.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(jupyterlab["url"], wait_until="load")
        page.wait_for_selector(".jp-Notebook .jp-Cell", timeout=120_000)
        page.wait_for_function("() => window.jupyterapp && window.jupyterapp.shell.currentWidget"
                               " && window.jupyterapp.shell.currentWidget.sessionContext"
                               " && window.jupyterapp.shell.currentWidget.sessionContext.session"
                               " && window.jupyterapp.shell.currentWidget.sessionContext.session.kernel", timeout=120_000)
        page.evaluate("() => window.jupyterapp.commands.execute('notebook:run-all-cells')")
        captions = page.locator(".kmpc-slider-caption")
        captions.nth(1).wait_for(timeout=120_000)
        images = page.locator(".jp-OutputArea-output .widget-image")
        before = [captions.nth(i).inner_text() for i in range(2)], [images.nth(i).get_attribute("src") for i in range(2)]
        assert "weights [0.2 0.2 0.2 0.2 0.2]" in before[0][0], before[0][0]
        assert "gamma = 0.01:" in before[0][1], before[0][1]

        # the first weight slider, dragged by the mouse to its right end; the gamma slider, by the keyboard
        handles = page.locator(".widget-slider .noUi-handle")
        box = handles.nth(0).bounding_box()
        track = page.locator(".widget-slider .noUi-target").nth(0).bounding_box()
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.mouse.down()
        page.mouse.move(track["x"] + track["width"] - 1, box["y"] + box["height"] / 2, steps=8)
        page.mouse.up()
        page.wait_for_function(CHANGED, arg=[0, before[0][0]], timeout=60_000)
        gamma_handle = handles.nth(handles.count() - 1)
        gamma_handle.focus()
        for _ in range(10):  # ten steps of the log slider: gamma from 0.01 to about 0.016
            page.keyboard.press("ArrowRight")
        page.wait_for_function(CHANGED, arg=[1, before[0][1]], timeout=60_000)
        after = [captions.nth(i).inner_text() for i in range(2)], [images.nth(i).get_attribute("src") for i in range(2)]
        page.screenshot(path=str(tmp_path / "jupyterlab.png"))
        ctx.close()
    assert after[0][0] != before[0][0] and "weights [0.2 0.2 0.2 0.2 0.2]" not in after[0][0], after[0][0]
    assert after[0][1] != before[0][1] and "gamma = 0.01:" not in after[0][1], after[0][1]
    assert after[1][0] != before[1][0] and after[1][1] != before[1][1], "the figures were not redrawn"
    assert not errors, errors
