"""How the logbook's readers report damage: a warning that names the file and the offset."""

from __future__ import annotations

import warnings
from collections.abc import Callable

__all__ = ["CorruptLogWarning", "Reporter", "warning_reporter"]

#: Called with one sentence per problem found (file, offset, what, and what was kept).
Reporter = Callable[[str], None]


class CorruptLogWarning(UserWarning):
    """A log file is truncated or damaged; it was read up to the last valid record."""


def warning_reporter(problems: list[str] | None = None) -> Reporter:
    """A reporter that warns (``CorruptLogWarning``) and appends to ``problems`` if given."""

    def report(message: str) -> None:
        if problems is not None:
            problems.append(message)
        warnings.warn(message, CorruptLogWarning, stacklevel=4)

    return report
