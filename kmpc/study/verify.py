"""``python -m kmpc verify``: show that changed code still computes the published study, instead of re-running it.

1. The regression chain (:mod:`kmpc.study.regression`) against its stored references (not re-run where it passed
   bitwise before under the same code it runs (by meaning), references, libraries and machine:
   ``build/regression_chain.json``).
2. Which stages' code differs by meaning from the code that made the study (seed 0's recorded provenance, and its
   ``code_digests`` for a stage no provenance names: the prediction study's), each found through the recorded
   equivalences (:mod:`kmpc.study.code_keys`). A stage newer than seed 0's records counts as changed.
3. For those, seed 0 of the paper profile is re-made in a folder of its own with the notebooks of the study's
   prediction part (``--closed-loop``: also of its closed-loop part), every stage they need computed afresh, and
   its results are compared with the committed ones leaf by leaf, bitwise, times aside.

All equal: the new code's digests are recorded as equivalent to the study's (what was compared, on which CPU,
when; a stage newer than the records: its first code), so that ``reproduce``, ``report`` and ``sensitivity`` accept the study under the new code, and its caches
serve it. Not equal: the leaves that moved are named, nothing is recorded, and the change makes a new study
(``reproduce --next``).
"""
from __future__ import annotations

import datetime
import hashlib
import json
import shutil
import sys
import time

from ..cpu import machine
from ..profiles import PROFILES, ROOT, STUDY_DEFAULT, get_profile
from ..results import describe_moved, load, versions
from . import code_keys
from .reproduce import remake_and_compare
from .runner import CELL_TIMEOUT
from .seeds import NOTEBOOKS, notebook_metadata

FOLDER = ROOT / "build" / "verify"
PREDICTION_STAGES = ("data", "ensemble", "weights", "test", "prediction")  # what the study's prediction part computes


def study_digests(recorded, keys, table, made_by=None):
    """``{stage: digest}``: for each stage, the digest the study's recorded code keys (``recorded``, one system's
    ``{stage: {"code": ...}}``) were made of, among the digests the equivalences know and this code's own; a stage
    whose key matches none is left out (its maker cannot be named). ``table``: the equivalences that hold;
    ``made_by``: the digests the results record having been made by (``code_digests``, where they do). A stage no
    provenance names (``recorded=False``) is found by ``made_by`` alone, else by the first code the equivalences
    record for it (:func:`kmpc.study.code_keys.first_code`), else left out: it is newer than the study's records."""
    out, made_by = {}, made_by or {}
    for st, spec in keys.STAGES.items():  # upstream first (the table's order)
        if not spec.recorded:
            made = made_by.get(st) or code_keys.first_code(st, table)
            if made is not None:
                out[st] = code_keys.canonical(st, made, table)
            continue
        own = keys._source_digest(spec)
        candidates = {own, code_keys.canonical(st, own, table)} | set(table.get(st, {})) | \
            {r["same_as"] for r in table.get(st, {}).values()} | ({made_by[st]} if st in made_by else set())
        upstream = [recorded.get(u, {}).get("code") for u in spec.upstream]
        for c in sorted(candidates):
            if keys.code_key(st, c, upstream) == recorded.get(st, {}).get("code"):
                out[st] = code_keys.canonical(st, c, table)
                break
    return out


def changed_stages(prof):
    """``(changed, unknown, made)``: the stages whose code, by meaning and by the recorded equivalences, is not the
    code that made ``prof``'s committed results (with those newer than its records: not in ``made``), those whose
    maker the records cannot name, and ``{stage: the study's digest}``."""
    from ..systems import SYSTEMS
    from . import keys  # the keys alone: a verify with nothing to re-make loads no numeric library
    done = load(prof)
    recorded, made_by = done.get("provenance", {}), done.get("code_digests", {})
    if not recorded:
        raise SystemExit(f"verify: seed {prof.seed}'s committed results record no provenance; nothing to compare with")
    changed, unknown = set(), set()
    table = code_keys.equivalences(prof.name)
    for system in SYSTEMS:
        made = study_digests(recorded.get(system, {}), keys, table, made_by)
        for st, spec in keys.STAGES.items():
            if st not in made:
                (unknown if spec.recorded else changed).add(st)
            elif keys.code_digest(st, prof.name) != made[st]:
                changed.add(st)
    order = list(keys.STAGES)
    return sorted(changed, key=order.index), sorted(unknown, key=order.index), made


MEMO = ROOT / "build" / "regression_chain.json"  # the chain's last pass: what it ran on, and when


def chain_conditions():
    """What the regression chain's numbers depend on: the code it runs by meaning (:data:`kmpc.study.regression.CODE`,
    the stage functions it calls with those they call, and :mod:`kmpc.study.stages`' statements outside its functions,
    which run when the chain imports it: a comment or a docstring moves nothing, nor an edit of code it does not run),
    the stored references' bytes, the libraries' versions, the Python and the machine (:func:`kmpc.cpu.machine`: the
    CPU, its pinned numeric paths, the compiled code's target)."""
    from .keys import STAGES_MODULE, StageSpec, _source_digest
    from .regression import CHAIN, CODE, DATA, STAGE_FUNCTIONS
    # digested as a stage's code is (the chain as a stage that reads no settings), and stages.py's statements outside
    # its functions besides (no stage key reads them)
    chain = StageSpec(CODE, tuple(code_keys.reached_functions(STAGES_MODULE, STAGE_FUNCTIONS)), (), ())
    code = code_keys.digest([], ROOT / "kmpc", [_source_digest(chain, now=True),
                                                code_keys.module_level_meaning(STAGES_MODULE)])
    references = {n: hashlib.sha256((DATA / f"regression_{n}.json").read_bytes()).hexdigest()
                  if (DATA / f"regression_{n}.json").exists() else None for n in CHAIN}
    return dict(code=code, references=references, libraries=versions(), machine=machine())


def regression():
    """Run the regression chain of every system; ``(ok, lines)``. Where the chain passed bitwise under the very
    same conditions (:func:`chain_conditions`) before, it is not run again: its numbers are a function of them."""
    from .regression import CHAIN
    conditions = chain_conditions()
    memo = json.loads(MEMO.read_text()) if MEMO.exists() else {}
    if memo.get("conditions") == conditions:
        return True, [f"regression chain, {name}: bitwise the stored references (an earlier verify ran it on "
                      f"{memo['date']} under the same code, references, libraries and machine: not re-run)"
                      for name in CHAIN]
    from .regression import compare
    ok, lines, bitwise_all = True, [], True
    for name in CHAIN:
        bitwise, moved = compare(name)
        bitwise_all &= bitwise
        if moved:
            ok = False
            lines.append(f"regression chain, {name}: moved beyond its tolerance:\n  " + "\n  ".join(moved))
        else:
            lines.append(f"regression chain, {name}: " + ("bitwise the stored references" if bitwise else
                         "within the tolerance of the stored references, not bitwise (another machine kind)"))
    MEMO.unlink(missing_ok=True)
    if bitwise_all:
        MEMO.parent.mkdir(parents=True, exist_ok=True)
        # every kmpc module present while the chain ran, those verify had loaded before it too (the chain may use
        # them): tests/test_verify.py checks each is in the chain's CODE or is declared to compute none of its numbers
        present = sorted(m for m in sys.modules if m.startswith("kmpc."))
        MEMO.write_text(json.dumps(dict(conditions=conditions, present=present, date=datetime.datetime.now().isoformat(
            timespec="seconds")), indent=1, sort_keys=True) + "\n")
    return ok, lines


def main(args):
    prof = get_profile(args.profile or STUDY_DEFAULT, 0)  # the published study's, whatever $KMPC_PROFILE says
    if prof.name != "paper":
        print(f"verify: against the {prof.name} profile's seed 0 ({prof.output_dir(ROOT).relative_to(ROOT)}/), not "
              "the published study", flush=True)
    parts = ["prediction"] + (["closed_loop"] if args.closed_loop else [])
    notebooks = [p for p in NOTEBOOKS if notebook_metadata(p).get("study_part") in parts]
    for part in parts:  # a part no notebook computes would be verified by nothing (said before the chain runs)
        if not any(notebook_metadata(p).get("study_part") == part for p in notebooks):
            raise SystemExit(f"verify: no notebook declares the study's {part} part (metadata \"kmpc\": "
                             f"{{\"study_part\": \"{part}\"}}); nothing could show that its stages compute the same")
    t0 = time.time()
    ok, lines = regression()
    print("\n".join(lines), flush=True)
    if not ok:
        raise SystemExit("verify: the regression chain moved: this change moves numbers; it makes a new study "
                         "(reproduce --next), or update the references deliberately (tests/test_regression.py)")
    changed, unknown, made = changed_stages(prof)
    if unknown:
        raise SystemExit(f"verify: the code that made the study's stages {', '.join(unknown)} is not among the "
                         "recorded codes (kmpc/study/equivalent_code.json); it cannot be compared: make a new study "
                         "(reproduce --next)")
    if not changed:
        print("verify: every stage's code is the study's (by meaning, or by a recorded equivalence); nothing to "
              f"re-make ({time.time() - t0:.0f} s)")
        return
    checked = [st for st in changed if st in PREDICTION_STAGES or args.closed_loop]
    new = [st for st in changed if st not in made]  # no record names their code: re-made, compared, recorded first
    print(f"verify: the code of stages {', '.join(changed)} differs from the study's" + (
          f" (stages {', '.join(new)}: newer than its records)" if new else "") + "; re-making seed 0 with notebooks "
          f"{' '.join(p.name[:2] for p in notebooks)} (every stage they need afresh)", flush=True)
    shutil.rmtree(FOLDER, ignore_errors=True)
    staging, (n, moved, missing, _) = remake_and_compare(prof, notebooks, cell_timeout=args.cell_timeout, root=FOLDER)
    seconds = time.time() - t0
    if moved or missing:
        raise SystemExit(f"verify: {len(moved)} of {n} result leaves of seed 0 moved ({len(missing)} missing): this "
                         "change makes a new study (python -m kmpc reproduce --next); nothing was recorded. The "
                         f"leaves:\n" + "\n".join(describe_moved(moved, missing)) + f"\nThe run: {staging}/")
    evidence = dict(by="python -m kmpc verify" + (" --closed-loop" if args.closed_loop else ""),
                    compared=f"seed 0 of the paper profile, notebooks {' '.join(p.name[:2] for p in notebooks)}: "
                             f"{n} result leaves bitwise equal (times aside); the regression chain" + (
                                 "" if prof.name == "paper" else f" (the {prof.name} profile)"),
                    cpu=machine(), date=datetime.datetime.now().isoformat(timespec="seconds"))
    from . import keys
    path = code_keys.equivalences_path(prof.name)
    own = {st: keys._source_digest(keys.STAGES[st]) for st in checked}
    code_keys.record_equivalences([(st, own[st], made.get(st, own[st]), evidence) for st in checked], path)
    shutil.rmtree(FOLDER, ignore_errors=True)
    left = [st for st in changed if st not in checked]
    print(f"verify: {n} result leaves of seed 0 bitwise equal, times aside; recorded the code of stages "
          f"{', '.join(checked)} as the study's ({path.relative_to(ROOT)}) in {seconds:.0f} s" +
          (f". Not verified: {', '.join(left)} (its closed loops: verify --closed-loop)" if left else ""))
    if left:
        raise SystemExit(1)


def add_parser(subparsers):
    v = subparsers.add_parser("verify", help="show that changed code still computes the published study (seed 0 "
                                             "re-made and compared leaf by leaf); record it if so")
    v.add_argument("--closed-loop", action="store_true", help="re-make seed 0's closed loops too (notebooks 03, 04, "
                                                              "06): needed when the closed loop's code changed")
    v.add_argument("--profile", choices=sorted(PROFILES), help="the profile whose seed 0 is compared (default paper: "
                                                               "the published study)")
    v.add_argument("--cell-timeout", type=float, default=CELL_TIMEOUT, metavar="SECONDS",
                   help=f"the most a notebook cell may run (default {CELL_TIMEOUT:.0f} s)")
    v.set_defaults(main=main)
