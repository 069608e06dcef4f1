"""Errors raised by sfl_core for bad user input.

Every error about a file names the file and says what is wrong with it in one sentence.
They subclass ``ValueError`` so callers that only know the standard library can still catch them.
"""

from __future__ import annotations

from pathlib import Path


class ScanFormatError(ValueError):
    """A scan, pair or sequence file could not be read: wrong size, dtype, shape, empty, unknown type."""

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        where = f"{self.path}: " if self.path else ""
        super().__init__(f"{where}{problem}")


class SequenceError(ValueError):
    """A folder of frames could not be turned into an ordered sequence."""

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        where = f"{self.path}: " if self.path else ""
        super().__init__(f"{where}{problem}")
