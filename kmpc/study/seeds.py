"""The study's notebooks (which are part of it, which read every seed, which a seed runs, what they save), and
``reproduce --promote``: the next study made the published one.

The next study (``figures/next/``, :mod:`kmpc.profiles`) is promoted only when it holds every seed and every
sensitivity entry the published study holds, each made by this code (:mod:`kmpc.study.provenance`) with the
notebooks the published seed ran.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
from dataclasses import replace

from ..profiles import ROOT, STUDY_VAR, get_profile
from .provenance import made_whole_by_this_code
from .report import figures_dir, load_results, write_report


def notebook_metadata(path):
    """The ``kmpc`` part of the notebook's metadata (``{}`` if none)."""
    return json.loads(path.read_text()).get("metadata", {}).get("kmpc", {})


def in_study(path):
    """Whether the notebook at ``path`` is part of the study: every numbered notebook but a template (its metadata
    ``"kmpc": {"study_part": "template"}``, notebook 09: a case outside the paper, run with its own sizes, recording
    under ``build/`` only), which ``reproduce``, ``verify`` and ``--promote`` leave alone."""
    return notebook_metadata(path).get("study_part") != "template"


NOTEBOOKS = sorted(p for p in (ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb") if in_study(p))
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # a run ends on them; moving a study's files holds them off


def seed_notebooks(prof, names=None):
    """The notebooks (names) of ``names`` (default: every notebook) that ``prof``'s seed runs: those that read every
    seed run with seed 0 only."""
    runs = {p.name for p in NOTEBOOKS if prof.seed == 0 or not reads_every_seed(p)}
    return runs if names is None else runs & set(names)


def promote():
    """Make the next study (``figures/next/``) the published one: when it holds every seed and every sensitivity
    entry the published study holds, each made by this code (:func:`missing_from_next`), replace ``figures/`` by
    it, the stored notebooks by its seed 0's, and write the report and the README's table; else exit, naming what
    is missing, with nothing changed."""
    from .sensitivity.run import missing_entries

    nxt, pub = figures_dir(ROOT, "next"), figures_dir(ROOT, "published")
    if not nxt.exists():
        raise SystemExit(f"--promote: there is no next study ({nxt.relative_to(ROOT)}/); make it with "
                         "reproduce --next and sensitivity --next")
    missing = missing_from_next(pub, nxt) + missing_entries(pub / "sensitivity.json", nxt / "sensitivity.json")
    if missing:
        raise SystemExit("--promote: the next study is not whole yet, nothing was changed. Missing or made by other "
                         "code:\n  " + "\n  ".join(missing))
    handlers = {s: signal.signal(s, signal.SIG_IGN) for s in STOP_SIGNALS}  # a half-moved study would be neither
    try:
        for old in pub.iterdir():
            if old != nxt:
                shutil.rmtree(old) if old.is_dir() else old.unlink()
        for new in (nxt / "notebooks").glob("*.ipynb"):
            os.replace(new, ROOT / "notebooks" / new.name)
        shutil.rmtree(nxt / "notebooks")
        for new in nxt.iterdir():
            os.replace(new, pub / new.name)
        nxt.rmdir()
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    os.environ.pop(STUDY_VAR, None)
    print(f"promoted the next study into {pub.relative_to(ROOT)}/ and notebooks/; report: "
          f"{write_report(pub)} (and the README's headline table)")


def missing_from_next(pub, nxt):
    """What the next study in ``nxt`` lacks of the published one in ``pub``: each paper seed the published study
    holds whose next results were not made by this code with the notebooks the published seed ran, each notebook
    seed 0 stores, and every other file of the published study (its figures, ``python -m kmpc bench --next``'s)."""
    published = load_results(pub) or {0: {}}
    out = []
    for seed, d in sorted(published.items()):  # the notebooks the published seed ran (seeds 5-9: the prediction's)
        ran = d.get("run", d.get("run_partial", {})).get("notebook_seconds")
        prof = replace(get_profile("paper", seed), study="next")
        if not made_whole_by_this_code(prof, seed_notebooks(prof, ran)):
            which = f" (by notebooks {', '.join(sorted(n[:2] for n in seed_notebooks(prof, ran)))})" if ran else ""
            out.append(f"seed {seed}: {prof.output_dir(ROOT).relative_to(ROOT)}/results.json{which}")
    for path in NOTEBOOKS:
        if not (nxt / "notebooks" / path.name).exists():
            out.append(f"the executed notebook {(nxt / 'notebooks' / path.name).relative_to(ROOT)}")
    # every other file the published study holds (figures, the benchmarks), but a seed's figure that only a notebook
    # this seed no longer runs writes (one that reads every seed, run with seed 0 only: its figure is seed 0's)
    dropped = {f for p in NOTEBOOKS if reads_every_seed(p) for f in figures_saved(p)} - \
        {f for p in NOTEBOOKS if not reads_every_seed(p) for f in figures_saved(p)}
    for path in sorted(pub.rglob("*")):
        rel = path.relative_to(pub)
        if rel.parts[0] == "seeds" and rel.name in dropped:
            continue
        if path.is_file() and rel.parts[0] != nxt.name and rel.name != "results.json" and not (nxt / rel).exists():
            out.append(f"{(nxt / rel).relative_to(ROOT)} (the published study holds {pub.name}/{rel})")
    return out


def figures_saved(path):
    """The figure files (``<id>.png``) the notebook at ``path`` writes with ``save_figure(fig, "<id>")``."""
    cells = json.loads(path.read_text())["cells"]
    return {f"{m}.png" for c in cells if c["cell_type"] == "code"
            for m in re.findall(r"save_figure\(\s*\w+\s*,\s*[\"']([\w-]+)[\"']", "".join(c["source"]))}


def reads_every_seed(path):
    """Whether the notebook at ``path`` reads the results of every seed (the report's, the sensitivity study's):
    its metadata say ``"kmpc": {"reads_every_seed": true}``. Such a notebook runs with seed 0, whose outputs are
    the stored ones; in another seed's run it would only repeat them, and while a study is re-run seed by seed
    (the pool of one code growing), the checks it makes on the whole study do not hold yet."""
    return bool(notebook_metadata(path).get("reads_every_seed", False))
