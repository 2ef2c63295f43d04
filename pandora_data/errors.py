"""User-facing errors: one clear line, no traceback."""

from __future__ import annotations


class PandoraError(Exception):
    """An error caused by the user's input or environment.

    The CLI prints ``str(err)`` as one line and exits non-zero; the message should say what went
    wrong, in which file/field, and how to fix it.
    """


class StageError(PandoraError):
    """A stage could not produce its output for a song (bad video, no hands, no keyboard, ...)."""


class SongBusy(StageError):
    """Another process holds the song's work-dir lock (it is running stages for that song)."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) during work; ``where`` says what was running (e.g. "song x, stage track").

    A KeyboardInterrupt, so code that only knows that still sees the interrupt.
    """

    def __init__(self, where: str = "") -> None:
        super().__init__(where)
        self.where = where


_LIST_ALL_BELOW = 12  # up to this many choices an error lists them all; above, the closest few
_CLOSEST = 5


def choices_hint(name: str, choices: list[str], what: str = "songs") -> str:
    """The ``choices`` to name in an error about an unknown ``name``: all of a short list, or
    the few closest to ``name`` (and how many there are) for a long one, so the line stays one
    readable line for a 350-song manifest."""
    choices = sorted(choices)
    if len(choices) <= _LIST_ALL_BELOW:
        return f"{what} are: {', '.join(choices)}"
    import difflib

    close = difflib.get_close_matches(name, choices, n=_CLOSEST, cutoff=0.0)
    return f"{len(choices)} {what}, the closest: {', '.join(close)}"
