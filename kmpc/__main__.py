"""Command line: ``python -m kmpc reproduce|verify|report|sensitivity|bench|clean|assign|grade|book``.

Each command is a module with ``add_parser(subparsers)`` (its options, ``set_defaults(main=main)``) and
``main(args)``; this module only builds the parser, checks the environment and dispatches. A command's module is
imported only when it is run (or when the command is not known, to list them all): ``grade`` and ``assign`` start
without loading torch, CasADi and python-control.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .profiles import get_profile

# each command and the module that defines it
COMMANDS = {"reproduce": "kmpc.study.reproduce", "report": "kmpc.study.report",
            "sensitivity": "kmpc.study.sensitivity.run", "bench": "kmpc.study.bench", "clean": "kmpc.study.clean",
            "assign": "kmpc.course.assign", "grade": "kmpc.course.grade", "book": "kmpc.book.build",
            "verify": "kmpc.study.verify"}


def parser(argv=None):
    """The parser of the command named first in ``argv`` alone, or of every command (no argv, or no known command
    named)."""
    named = next((a for a in (argv or ()) if not a.startswith("-")), None)
    ap = argparse.ArgumentParser(prog="python -m kmpc", description="The reproduction's and the course's commands "
                                 "(python -m kmpc COMMAND --help for each).")
    sub = ap.add_subparsers(dest="command", required=True)
    for name, module in COMMANDS.items():
        if named not in COMMANDS or name == named:
            importlib.import_module(module).add_parser(sub)
    return ap


def check_environment():
    """Exit with a one-line message if ``$KMPC_PROFILE`` or ``$KMPC_SEED`` is set to a value no profile has."""
    try:
        get_profile()
    except ValueError as err:
        raise SystemExit(f"python -m kmpc: {err}") from None


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser(argv).parse_args(argv)
    check_environment()
    try:
        return args.main(args)
    except KeyboardInterrupt:
        raise SystemExit("python -m kmpc: interrupted") from None


if __name__ == "__main__":
    sys.exit(main())
