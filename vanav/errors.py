"""Error and warning classes of vanav.

``InputError`` is for bad input a user can act on (the command line exits 2 and
prints its one-line message, which names the file, row, column, topic or key).
``DataWarning`` reports recoverable faults that were skipped and counted.
"""

from __future__ import annotations

__all__ = ["VanavError", "InputError", "DataWarning"]


class VanavError(Exception):
    """Base class of every error vanav raises on purpose."""


class InputError(VanavError, ValueError):
    """Bad input: a missing file or column, a malformed value, a wrong key.

    The message is one line that names where the problem is (file, row, column,
    topic or suite key) and what is wrong with it.
    """


class DataWarning(UserWarning):
    """Recoverable bad input that was dropped, counted and reported."""
