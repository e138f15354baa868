"""Errors raised by PointCrack3D.

Every error the user can cause derives from :class:`PointCrackError`; the CLI turns these into a
one-line message and exit code 1, never a traceback.
"""

from __future__ import annotations

from os import PathLike


class PointCrackError(Exception):
    """Base class of every error PointCrack3D raises on purpose."""


class BadInputError(PointCrackError, ValueError):
    """An input file or value is unusable; the message names the file and the problem.

    Args:
        path: The offending file, or None for a value that did not come from a file.
        problem: What is wrong, and where possible how to fix it.
    """

    def __init__(self, path: str | PathLike[str] | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        # One line: a library's message may carry a multi-line dump after its first line.
        lines = str(problem).strip().splitlines()
        self.problem = lines[0].rstrip() + (" ..." if len(lines) > 1 else "") if lines else ""
        super().__init__(f"{self.path}: {self.problem}" if self.path else self.problem)


class ModelFileError(BadInputError):
    """A model file is missing, corrupt or of an unknown version."""


class ConfigError(PointCrackError, ValueError):
    """A configuration value or file is invalid."""


class OutputExistsError(PointCrackError, FileExistsError):
    """An output file exists and ``overwrite`` was not given."""

    def __init__(self, path: str | PathLike[str]) -> None:
        self.path = str(path)
        super().__init__(f"{self.path}: exists; pass --overwrite (overwrite=True) to replace it")


class MissingDependencyError(PointCrackError, ImportError):
    """An optional dependency needed for this feature is not installed."""

    def __init__(self, package: str, extra: str) -> None:
        super().__init__(
            f"this feature needs the '{package}' package: pip install 'pointcrack3d[{extra}]'"
        )
