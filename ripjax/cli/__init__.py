"""The ``ripjax`` command line.

``ripjax SUBCOMMAND --help`` for each: params, model, simulate, viz, sweep, tune, identify, export, trajopt, train.

One module per subcommand (``ripjax/cli/params.py``, ``model.py``, ...), each with
``add_parser(subparsers)`` and ``run(args) -> int``, importing only :mod:`ripjax.cli._common`
and the library; a new subcommand is a new module and one entry in :data:`SUBCOMMANDS`.
:func:`main` returns the exit status, so the CLI is testable without a subprocess. Bad
arguments exit with status 2 and a one-line ``ripjax: error: ...`` message naming what is wrong.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys
from typing import Sequence

from ._common import Parser, run_reporting_errors

__all__ = ["main"]

SUBCOMMANDS = ("params", "model", "simulate", "viz", "sweep", "tune", "identify", "export", "trajopt", "train")  # modules here, in ``ripjax --help`` order

# subcommands that compile JAX programs: the process turns on the persistent compilation
# cache (ripjax.compile_cache) before running one (tune also unless --no-cache, in-process too)
COMPILING = ("model", "simulate", "viz", "sweep", "identify", "export", "trajopt", "train")


_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|nan)$", re.IGNORECASE)


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--opt -1e-3`` -> ``--opt=-1e-3``: argparse takes a token like ``-1e-3`` for an
    option and says "expected one argument"; joined, the option's own check names the
    allowed range."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if (a.startswith("--") and "=" not in a and a != "--" and i + 1 < len(argv)
                and _NEGATIVE_NUMBER.match(argv[i + 1])):  # fmt: skip
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ripjax")
    except PackageNotFoundError:
        from .. import __version__

        return __version__


class _VersionAction(argparse.Action):
    """``--version``, looked up only when asked for (``importlib.metadata`` is slow to import)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0,
                         help=help or "show program's version number and exit")  # fmt: skip

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"ripjax {_version()}")  # on stdout, as argparse's own version action
        parser.exit()


def _build_parser() -> Parser:
    parser = Parser(prog="ripjax", description="Rotary inverted (Furuta) pendulum: model, simulate, tune.")
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    for name in SUBCOMMANDS:
        importlib.import_module(f".{name}", __name__).add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()

    def parse_and_run(argv):
        args = parser.parse_args(_join_negative_values(list(sys.argv[1:] if argv is None else argv)))
        if args.command is None:
            return parser.print_help() or 0  # print_help returns None
        if argv is None and args.command in COMPILING:  # the command itself, not a test calling main()
            from ..compile_cache import enable

            enable()
        return args.func(args)

    if argv is None:
        from ._common import install_interrupt_handling

        install_interrupt_handling()
    rc = run_reporting_errors(parse_and_run, argv)
    if argv is None and sys.getprofile() is None:  # the command itself (not a test calling main(), nor under a
        _leave(rc)  # profiler such as python -m cProfile, which writes its output after main returns)
    return rc


def _flush() -> None:
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError):  # a closed pipe (``ripjax ... | head``): nothing more to say there
            pass


def _leave(rc) -> None:
    """End the process now with status ``rc``, without the interpreter's teardown.

    Every file a command writes is closed and ``fsync``-ed when it returns, so the teardown
    left (JAX's modules, executables and threads freed one by one) is skipped
    (``docs/speed.md``, "Exit"). The exit handlers run first, then stdout and stderr are
    flushed. After Ctrl-C (``rc`` 130) the handlers are skipped too: they would wait for
    (or crash in) JAX's compile and device threads.
    """
    _flush()
    if rc != 130:
        import atexit

        run = getattr(atexit, "_run_exitfuncs", None)
        if run is not None:
            run()
    _flush()
    os._exit(int(rc or 0))
