"""Input errors that point at a file, line and column and say what would be valid."""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class Mark:
    """A position in a source file; line and column are 1-based."""

    file: str
    line: int
    column: int

    def __str__(self) -> str:
        if self.file.startswith("--set "):
            return self.file
        return f"{self.file}:{self.line}:{self.column}"


class InputError(Exception):
    """Bad user input (a tree, a config, a command-line value): exit code 2.

    Args:
        message: what is wrong, in one sentence.
        mark: where it is; None when the input has no file (a command-line flag).
        hint: what would be valid, or a near-miss suggestion.
    """

    def __init__(self, message: str, mark: Mark | None = None, hint: str | None = None):
        self.message = message
        self.mark = mark
        self.hint = hint
        super().__init__(self.format())

    def format(self) -> str:
        where = f"{self.mark}: " if self.mark else ""
        text = f"{where}error: {self.message}"
        if self.hint:
            text += f"\n  hint: {self.hint}"
        return text


class InputErrors(InputError):
    """Several input errors found in one pass, reported together in file order."""

    def __init__(self, errors: Iterable[InputError]):
        self.errors = sorted(
            errors,
            key=lambda e: (e.mark.file, e.mark.line, e.mark.column) if e.mark else ("", 0, 0),
        )
        first = self.errors[0]
        super().__init__(first.message, first.mark, first.hint)

    def format(self) -> str:
        return "\n".join(error.format() for error in self.errors)


def did_you_mean(name: str, options: Iterable[str]) -> str:
    """A hint that lists the valid options and the nearest one to `name`, if any is close."""
    options = sorted(options)
    close = difflib.get_close_matches(name, options, n=1, cutoff=0.6)
    listing = ", ".join(options) if len(options) <= 12 else ", ".join(options[:12]) + ", ..."
    if close:
        return f"did you mean '{close[0]}'? valid: {listing}"
    return f"valid: {listing}"
