"""Stored notebook outputs (and the README) speak of the project only, and are clean to compare:
no machine paths, no stderr text, no errors, execution counts in order, no words about how the
project came to be. Each failure names the notebook and the cell."""
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))

ABSOLUTE_PATH = re.compile(r"PosixPath\(|(?<![\w.])/(?:home|root|work|tmp|usr|opt|var|Users)/")
HISTORY = re.compile(r"\b(issues?|sessions?|ticket|TODO|FIXME|XXX|previous (?:run|version|commit)s?|"
                     r"no longer|used to be|for now|(?:a|the) later (?:change|notebook version))\b", re.I)


def _text(output):
    if "text" in output:
        return "".join(output["text"])
    data = output.get("data", {})
    return "".join(data.get("text/plain", "")) + "".join(data.get("text/markdown", ""))


def problems(nb_path):
    """Every rule a stored notebook breaks, as ``'<notebook> cell <i>: <what>'``."""
    nb = json.loads(nb_path.read_text())
    out, last = [], 0
    for i, cell in enumerate(nb["cells"]):
        where = f"{nb_path.name} cell {i}"
        src = "".join(cell["source"])
        if m := HISTORY.search(src):
            out.append(f"{where}: source speaks of the project's history ({m.group(0)!r})")
        if cell["cell_type"] != "code":
            continue
        count = cell.get("execution_count")
        if count is None:
            out.append(f"{where}: not executed (stored notebooks hold every output)")
        elif count <= last:
            out.append(f"{where}: execution count {count} after {last} (run the notebook top to bottom)")
        else:
            last = count
        for o in cell.get("outputs", []):
            if o["output_type"] == "error":
                out.append(f"{where}: stored error {o.get('ename')}: {o.get('evalue', '')[:80]}")
            if o["output_type"] == "stream" and o.get("name") == "stderr":
                out.append(f"{where}: stderr text {_text(o)[:80]!r} (warnings or progress bars)")
            text = _text(o)
            if m := ABSOLUTE_PATH.search(text):
                out.append(f"{where}: output shows a machine path near {text[max(0, m.start() - 20):m.end() + 40]!r}")
            if m := HISTORY.search(text):
                out.append(f"{where}: output speaks of the project's history ({m.group(0)!r})")
    return out


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_stored_notebook_is_clean(nb_path):
    found = problems(nb_path)
    assert not found, "re-run with `python -m kmpc reproduce --profile paper` after fixing:\n" + "\n".join(found)


def test_readme_speaks_of_the_project_only():
    found = [f"README.md line {n}: {m.group(0)!r}" for n, line in enumerate((ROOT / "README.md").read_text().splitlines(), 1)
             if (m := HISTORY.search(line)) or (m := ABSOLUTE_PATH.search(line))]
    assert not found, "\n".join(found)


def test_the_rules_catch_what_they_should(tmp_path):
    bad = dict(cells=[
        dict(cell_type="markdown", source=["as a later issue will show"], metadata={}),
        dict(cell_type="code", source=["x"], execution_count=2, metadata={}, outputs=[
            dict(output_type="execute_result", data={"text/plain": "PosixPath('/work/main/figures/results.json')"},
                 metadata={}, execution_count=2),
            dict(output_type="stream", name="stderr", text=["epoch 3/500"])]),
        dict(cell_type="code", source=["y"], execution_count=1, metadata={}, outputs=[
            dict(output_type="error", ename="ValueError", evalue="boom", traceback=[])]),
    ], metadata={}, nbformat=4, nbformat_minor=5)
    path = tmp_path / "99_bad.ipynb"
    path.write_text(json.dumps(bad))
    found = "\n".join(problems(path))
    for expected in ("cell 0: source speaks of the project's history", "cell 1: output shows a machine path",
                     "cell 1: stderr text", "cell 2: execution count 1 after 2", "cell 2: stored error ValueError"):
        assert expected in found, (expected, found)
