"""The ``pointcrack3d`` command line: ``main(argv=None) -> int``.

Exit codes: 0 success, 1 bad input (a :class:`PointCrackError`, printed as one line), 2 usage.
Warnings are printed as one line each, naming the command.
Options that set a configuration value are built from the configuration dataclasses
(:mod:`pointcrack3d.cli.options`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from pointcrack3d import __version__
from pointcrack3d.cli import learn, run, scans
from pointcrack3d.errors import PointCrackError

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="pointcrack3d",
        description="Find, count and measure cracks in LIDAR scans of rock.",
    )
    parser.add_argument("--version", action="version", version=f"pointcrack3d {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    scans.add_parsers(sub)
    learn.add_parsers(sub)
    run.add_parsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; return the exit code instead of raising."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or usage error (2)
        return int(exc.code or 0)
    import warnings

    def one_line(message, category, filename, lineno, file=None, line=None) -> None:
        print(f"pointcrack3d {args.command}: warning: {message}", file=sys.stderr)

    shown = warnings.showwarning
    warnings.showwarning = one_line
    try:
        return int(args.func(args) or 0)
    except PointCrackError as exc:
        print(f"pointcrack3d {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"pointcrack3d {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`, which has exited
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    finally:
        warnings.showwarning = shown
