"""What a stage's code is, by meaning, and which codes were shown to compute the same.

A stage's code digest (:func:`digest`) reads what the code does, not how it is written: a Python module as its
syntax tree with the docstrings dropped (comments are not in it), a C file with its comments and blank space
removed. A comment, a docstring or a re-indented C line moves no key; a changed constant, name or statement does.

Two digests of one stage are *equivalent* when ``python -m kmpc verify`` re-made the study's results with the newer
code and found every leaf bitwise equal (:mod:`kmpc.study.verify`). The equivalences are recorded in
``equivalent_code.json`` beside this module, each with what was compared, on which CPU and when; a stage's key is
made of the oldest digest its code is equivalent to (:func:`canonical`), so that the study's records, its caches
and its sensitivity entries stay valid for code that computes the same. A stage newer than the study's records has
a *first code* instead: the digest verify showed to compute the study's results with it (:func:`first_code`).
"""
from __future__ import annotations

import ast
import hashlib
import json
import pathlib
import re

EQUIVALENCES = pathlib.Path(__file__).resolve().parent / "equivalent_code.json"

# a string or character literal, a comment, or anything else up to the next of these
_C_TOKEN = re.compile(r'"(?:\\.|[^"\\\n])*"|\'(?:\\.|[^\'\\\n])*\'|/\*.*?\*/|//[^\n]*|[^"\'/]+|/', re.S)
# a literal, a word or number, or a run of other characters (so that "&&" and "& &" stay apart)
_C_WORD = re.compile(r'"(?:\\.|[^"\\])*"|\'(?:\\.|[^\'\\])*\'|[\w.]+|[^\w\s"\']+')


def python_meaning(text):
    """The syntax tree of the Python source ``text`` without its docstrings, as text (``None`` if it does not
    parse). Comments and layout are not in a syntax tree; names, constants and statements are."""
    try:
        tree = ast.parse(text)
    except SyntaxError:
        return None
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return _dump(tree)


def _dump(node):
    """A syntax tree as text, fields that are empty left out (so that a field a later Python adds, empty in this
    code, changes nothing)."""
    if isinstance(node, ast.AST):
        parts = [f"{name}={_dump(value)}" for name, value in ast.iter_fields(node) if value not in (None, [])]
        return f"{type(node).__name__}({', '.join(parts)})"
    if isinstance(node, list):
        return "[" + ", ".join(_dump(x) for x in node) + "]"
    return repr(node)


def c_meaning(text):
    """The C source ``text`` without comments and blank space: its tokens one space apart, each preprocessor
    directive on a line of its own (the only place where a line's end matters)."""
    text = "".join(" " if t.startswith(("/*", "//")) else t for t in _C_TOKEN.findall(text))
    out, code = [], []
    for line in text.replace("\\\n", " ").splitlines():
        tokens = _C_WORD.findall(line)
        if tokens and tokens[0] == "#":
            if code:
                out.append(" ".join(code))
                code = []
            out.append(" ".join(tokens))
        else:
            code.extend(tokens)
    if code:
        out.append(" ".join(code))
    return "\n".join(out)


_MEANINGS = {}  # (suffix, sha256 of the bytes) -> meaning: a file read for several stages is parsed once a process


def file_meaning(path):
    """What :func:`digest` reads of the file at ``path``: its meaning (a Python or C file) or its bytes."""
    data = path.read_bytes()
    memo = (path.suffix, hashlib.sha256(data).digest())
    if memo not in _MEANINGS:
        _MEANINGS[memo] = _meaning(path.suffix, data)
    return _MEANINGS[memo]


def _meaning(suffix, data):
    if suffix == ".py":
        meaning = python_meaning(data.decode())
        return data if meaning is None else meaning.encode()
    if suffix in (".c", ".h"):
        return c_meaning(data.decode()).encode()
    return data


def function_meanings(path):
    """``{name: meaning}`` of the top-level functions of the Python file at ``path``, decorators included and
    docstrings dropped ({} if it does not parse: then every stage that runs one counts as changed)."""
    text = path.read_text()
    memo = ("functions", hashlib.sha256(text.encode()).digest())
    if memo not in _MEANINGS:
        try:
            tree = ast.parse(text)
        except SyntaxError:
            return {}
        _MEANINGS[memo] = {n.name: python_meaning(ast.unparse(n)) for n in tree.body
                           if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
    return dict(_MEANINGS[memo])


def module_level_meaning(path):
    """The meaning of the Python file at ``path`` without its top-level functions: its imports, assignments and other
    statements, which run whenever it is imported (``None`` if it does not parse)."""
    try:
        tree = ast.parse(path.read_text())
    except SyntaxError:
        return None
    tree.body = [n for n in tree.body if not isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    return python_meaning(ast.unparse(tree))


def reached_functions(path, names):
    """``names`` and, transitively, every top-level function of the Python file at ``path`` that their bodies name,
    in sorted order (the functions a call of ``names`` can run in that file)."""
    tree = ast.parse(path.read_text())
    defs = {n.name: n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
    todo, seen = list(names), set()
    while todo:
        name = todo.pop()
        if name in seen or name not in defs:
            continue
        seen.add(name)
        todo.extend(n.id for n in ast.walk(defs[name]) if isinstance(n, ast.Name) and n.id in defs)
    return sorted(seen)


def digest(files, package, functions):
    """The digest of ``files`` (paths under ``package``, each with its path) and of ``functions`` (their
    meanings, in order)."""
    h = hashlib.sha256()
    for path in files:
        h.update(path.relative_to(package).as_posix().encode())
        h.update(file_meaning(path))
    for f in functions:
        h.update((f or "").encode())
    return h.hexdigest()


def equivalences_path(profile_name="paper"):
    """Where the equivalences shown on ``profile_name``'s study are kept: the paper's beside this module (they hold
    for every profile), another profile's in its build folder (they hold for that profile alone: its runs are
    smaller and cover less)."""
    if profile_name == "paper":
        return EQUIVALENCES
    from ..profiles import ROOT
    return ROOT / "build" / profile_name / EQUIVALENCES.name


_READ = {}  # path -> (mtime, table): a long run reads the file once unless verify writes it


def _table(path):
    if not path.exists():
        return {}
    mtime = path.stat().st_mtime_ns
    if _READ.get(path, (None,))[0] != mtime:
        _READ[path] = (mtime, json.loads(path.read_text()).get("stages", {}))
    return _READ[path][1]


def equivalences(profile_name="paper"):
    """``{stage: {digest: record}}`` that hold for ``profile_name``: each record says which older digest
    (``same_as``) this one computes the same as, and what showed it."""
    table = {st: dict(v) for st, v in _table(EQUIVALENCES).items()}
    if profile_name != "paper":
        for st, v in _table(equivalences_path(profile_name)).items():
            table.setdefault(st, {}).update(v)
    return table


def canonical(stage, d, table=None):
    """The oldest digest of ``stage`` that ``d`` is equivalent to (``d`` itself if none), by ``table`` (default
    the paper's :func:`equivalences`)."""
    table = equivalences() if table is None else table
    seen = set()
    while d in table.get(stage, {}) and d not in seen:
        seen.add(d)
        d = table[stage][d]["same_as"]
    return d


def first_code(stage, table):
    """The digest ``table`` records as ``stage``'s first code (its own ``same_as``): the code of a stage newer than
    the study's records, shown by verify to compute the study's results (``None`` if none)."""
    return next((d for d, r in table.get(stage, {}).items() if r["same_as"] == d), None)


def record_equivalences(records, path=EQUIVALENCES):
    """Add ``records`` (``[(stage, digest, same_as, evidence)]``; ``same_as`` the digest itself: its
    :func:`first_code`) to the file of equivalences at ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = json.loads(path.read_text()) if path.exists() else {"stages": {}}
    for stage, d, same_as, evidence in records:
        data["stages"].setdefault(stage, {})[d] = dict(same_as=same_as, **evidence)
    data["about"] = ("Stage code digests that compute what an older digest computed: python -m kmpc verify re-made "
                     "the study's results with the newer code and compared every leaf (kmpc.study.code_keys)")
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    tmp.replace(path)
