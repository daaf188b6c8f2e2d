"""The ``volseg`` command line.

Sub-commands register themselves from the module that implements them, so this file
stays a table of contents:

* ``eigen``, ``segment``  — :mod:`volseg.cli_core` (the numerical pipeline)
* ``serve``, ``worker``, ``gc`` — :mod:`service.cli` (the web service)
* ``evaluate`` — :mod:`volseg.evaluate` (the Princeton benchmark harness)
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from . import __version__
from .cli_core import HelpFormatter

_COMMAND_MODULES = ["volseg.cli_core", "service.cli", "volseg.evaluate"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="volseg",
        description="Segment point clouds with volumetric Laplace-Beltrami eigenfunctions (Li et al., CAGD 2019).",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"volseg {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a part not installed or not written yet
            if exc.name and name.startswith(exc.name):
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
