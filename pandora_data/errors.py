"""User-facing errors: one clear line, no traceback."""

from __future__ import annotations


class PandoraError(Exception):
    """An error caused by the user's input or environment.

    The CLI prints ``str(err)`` as one line and exits non-zero; the message should say what went
    wrong, in which file/field, and how to fix it.
    """


class StageError(PandoraError):
    """A stage could not produce its output for a song (bad video, no hands, no keyboard, ...)."""
