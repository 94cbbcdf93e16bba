"""The one exception type for user mistakes.

The CLI catches `AppError`, prints its message on one line without a traceback and exits
non-zero. Anything else escaping is a bug and keeps its traceback.
"""

from __future__ import annotations


class AppError(Exception):
    """A user-facing error: the message says what is wrong and what to do about it."""
