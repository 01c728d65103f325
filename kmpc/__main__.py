"""Command line: ``python -m kmpc reproduce|report|sensitivity|bench|clean|assign|grade``.

Each command is a module with ``add_parser(subparsers)`` (its options, ``set_defaults(main=main)``) and
``main(args)``; this module only builds the parser, checks the environment and dispatches.
"""
from __future__ import annotations

import argparse
import sys

from .course import assign, grade
from .profiles import get_profile
from .study import bench, report, reproduce, sensitivity, stages

COMMANDS = (reproduce, report, sensitivity, bench, stages, assign, grade)


def parser():
    ap = argparse.ArgumentParser(prog="python -m kmpc", description="The reproduction's and the course's commands "
                                 "(python -m kmpc COMMAND --help for each).")
    sub = ap.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return ap


def check_environment():
    """Exit with a one-line message if ``$KMPC_PROFILE`` or ``$KMPC_SEED`` is set to a value no profile has."""
    try:
        get_profile()
    except ValueError as err:
        raise SystemExit(f"python -m kmpc: {err}") from None


def main(argv=None):
    args = parser().parse_args(argv)
    check_environment()
    try:
        return args.main(args)
    except KeyboardInterrupt:
        raise SystemExit("python -m kmpc: interrupted") from None


if __name__ == "__main__":
    sys.exit(main())
