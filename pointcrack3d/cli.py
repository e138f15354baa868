"""The ``pointcrack3d`` command line: ``main(argv=None) -> int``.

Exit codes: 0 success, 1 bad input (a :class:`PointCrackError`, printed as one line), 2 usage.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from pointcrack3d import __version__
from pointcrack3d.errors import PointCrackError


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="pointcrack3d",
        description="Find, count and measure cracks in LIDAR scans of rock.",
    )
    parser.add_argument("--version", action="version", version=f"pointcrack3d {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    # --- subcommands: each adds its parser here and sets func=... ---
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; return the exit code instead of raising."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or usage error (2)
        return int(exc.code or 0)
    try:
        return int(args.func(args) or 0)
    except PointCrackError as exc:
        print(f"pointcrack3d {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"pointcrack3d {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
