"""The ``ripjax`` command line.

``ripjax SUBCOMMAND --help`` for each: params, model, simulate, viz, sweep, tune, identify, export.

One module per subcommand (``ripjax/cli/params.py``, ``model.py``, ...), each with
``add_parser(subparsers)`` and ``run(args) -> int``, importing only :mod:`ripjax.cli._common`
and the library; a new subcommand is a new module and one entry in :data:`SUBCOMMANDS`.
:func:`main` returns the exit status, so the CLI is testable without a subprocess. Bad
arguments exit with status 2 and a one-line ``ripjax: error: ...`` message naming what is wrong.
"""

from __future__ import annotations

import importlib
import sys
from typing import Sequence

from ._common import Parser, run_reporting_errors

__all__ = ["main"]

SUBCOMMANDS = ("params", "model", "simulate", "viz", "sweep", "tune", "identify", "export")  # modules here, in ``ripjax --help`` order


def _build_parser() -> Parser:
    parser = Parser(prog="ripjax", description="Rotary inverted (Furuta) pendulum: model, simulate, tune.")
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    for name in SUBCOMMANDS:
        importlib.import_module(f".{name}", __name__).add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()

    def parse_and_run(argv):
        args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
        if args.command is None:
            return parser.print_help() or 0  # print_help returns None
        return args.func(args)

    return run_reporting_errors(parse_and_run, argv)
