"""The package without the steps being taught: what a graded kernel and a student release import.

Each exercise's check file declares what it asks students to write, and every other route in the
package to the same result, as ``WITHHELD = {"kmpc.stability": ("linearise", ...), ...}`` (module ->
names of top-level functions and classes, or ``"Class.method"``). :func:`withheld_package` copies
``kmpc/`` with the body of each such definition replaced by a ``raise NotImplementedError`` that
says which exercise asks for it. A kernel that imports this copy has nothing to reach: an alias, a
``functools.partial``, ``getattr`` by pieces or ``exec(inspect.getsource(...))`` of a withheld
function all end in that error, and a student may name a helper of their own what they like.
The tutorials and the grader's own process keep the full package.
"""
from __future__ import annotations

import ast
import pathlib
import shutil

from ..profiles import ROOT

PACKAGE = ROOT / "kmpc"
MESSAGE = ("{qualname} is withheld in this copy of the package: it is what exercise {ex} asks you to write "
           "(or another route to it). Write it in your notebook; the package's own is not available here.")


def declared(exercise):
    """``{module: (name, ...)}`` that ``exercise`` withholds: its check file's ``WITHHELD`` (empty if none)."""
    from .checks import load_checks

    withheld = getattr(load_checks(exercise), "WITHHELD", {})
    if not isinstance(withheld, dict) or not all(isinstance(v, (tuple, list)) for v in withheld.values()):
        raise ValueError(f"exercises/checks/{exercise}.py: WITHHELD must map module names to tuples of names")
    return {m: tuple(names) for m, names in withheld.items()}


def _module_file(package_dir, module):
    """The source file of ``module`` (``'kmpc.stability'``) under the copy ``package_dir`` (its ``kmpc/``)."""
    parts = module.split(".")
    if parts[0] != "kmpc":
        raise ValueError(f"WITHHELD names {module!r}: only modules of the package kmpc can be withheld")
    base = package_dir.joinpath(*parts[1:])
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    raise ValueError(f"WITHHELD names {module!r}, which is not a module of the package")


def _find(tree, qualname):
    """The definition ``qualname`` (``'f'`` or ``'Class.method'``) at the top of module ``tree``."""
    body, node = tree.body, None
    for part in qualname.split("."):
        node = next((n for n in body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
                     and n.name == part), None)
        if node is None:
            return None
        body = node.body
    return node


def _stub_function(node, message):
    """``node`` (a function definition) with its docstring and body replaced by a raise of ``message``."""
    raise_ = ast.Raise(exc=ast.Call(func=ast.Name("NotImplementedError", ast.Load()),
                                    args=[ast.Constant(message)], keywords=[]), cause=None)
    new = type(node)(name=node.name, args=node.args, body=[raise_], decorator_list=node.decorator_list,
                     returns=node.returns, type_comment=None, **({"type_params": []} if hasattr(node, "type_params") else {}))
    return ast.fix_missing_locations(ast.copy_location(new, node))


def _stub(node, message):
    """A function stubbed; a class kept with every method stubbed and its docstring dropped (its other
    statements, class attributes and nested classes, kept so that the package still imports)."""
    if not isinstance(node, ast.ClassDef):
        return _stub_function(node, message)
    body = [n for n in node.body if not (isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)
                                         and isinstance(n.value.value, str))]
    body = [_stub(n, message) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) else n
            for n in body]
    new = ast.ClassDef(name=node.name, bases=node.bases, keywords=node.keywords, body=body or [ast.Pass()],
                       decorator_list=node.decorator_list, **({"type_params": []} if hasattr(node, "type_params") else {}))
    return ast.fix_missing_locations(ast.copy_location(new, node))


def withhold_source(text, names, module):
    """The source ``text`` of ``module`` with each definition of ``names`` (``{qualname: exercises}``)
    stubbed, its message naming the exercises that ask for it; the other lines as they are. A class and
    one of its methods both named: the whole class is withheld."""
    tree = ast.parse(text)
    lines = text.splitlines(keepends=True)
    whole = {q for q in names if "." not in q}
    spans = []
    for qualname, exs in sorted(names.items()):
        if "." in qualname and qualname.split(".")[0] in whole:
            continue
        node = _find(tree, qualname)
        if node is None:
            raise ValueError(f"exercises/checks/{exs[0]}.py withholds {module}.{qualname}, which the package "
                             "does not define: fix WITHHELD")
        asked = sorted(set(exs) | {e for q, es in names.items() if q.startswith(qualname + ".") for e in es},
                       key=lambda e: int(e[1:]) if e[1:].isdigit() else 0)
        first = min([node.lineno] + [d.lineno for d in node.decorator_list])
        indent = " " * node.col_offset
        stub = ast.unparse(_stub(node, MESSAGE.format(qualname=f"{module}.{qualname}", ex=" and ".join(asked))))
        spans.append((first, node.end_lineno, "".join(indent + line + "\n" for line in stub.splitlines())))
    for first, last, new in sorted(spans, reverse=True):
        lines[first - 1:last] = [new]
    out = "".join(lines)
    ast.parse(out)  # still a module
    return out


def withheld_package(exercises, dest):
    """Copy the package into ``dest/kmpc`` with what each of ``exercises`` (``['E1', 'E4']``) teaches
    withheld; returns ``dest`` (put it first on ``PYTHONPATH``). ``dest`` must not hold a package yet."""
    dest = pathlib.Path(dest)
    target = dest / "kmpc"
    if target.exists():
        raise ValueError(f"{target} exists: the withheld package goes into a new folder")
    shutil.copytree(PACKAGE, target, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.so", "*.o"))
    by_file = {}
    for ex in exercises:
        for module, names in declared(ex).items():
            entry = by_file.setdefault(_module_file(target, module), (module, {}))
            for name in names:
                entry[1].setdefault(name, []).append(ex)
    for path, (module, names) in by_file.items():
        path.write_text(withhold_source(path.read_text(encoding="utf-8"), names, module), encoding="utf-8")
    return dest
