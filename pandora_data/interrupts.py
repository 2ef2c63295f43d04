"""Ctrl-C that is never lost: a SIGINT handler that also remembers the request.

Python runs a signal handler between any two bytecodes, also inside a finalizer (``__del__``, a
weakref callback, a garbage-collection pass), and an exception raised there is printed as
"Exception ignored in ..." and dropped. A Ctrl-C that lands in one (rollouts free many objects
per step) was lost: the stage ran on and committed its outputs. The handler here raises
KeyboardInterrupt as Python's own does and also sets a flag; :func:`check` raises again wherever
work is committed (:func:`pandora_data.workdir.atomic_path`, a stage's report) or progress is
reported, so a swallowed interrupt still stops the run before anything looks finished; the
"Exception ignored" traceback Python would print for it is not shown (the user pressed Ctrl-C and
gets the one ``interrupted`` line).
"""

from __future__ import annotations

import signal
import sys
import threading

_requested = False


def _on_sigint(signum: int, frame: object) -> None:
    del signum, frame
    global _requested
    _requested = True
    raise KeyboardInterrupt


def _quiet_unraisable(unraisable) -> None:
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and _requested:
        return  # check() raises it again where it can stop the work
    sys.__unraisablehook__(unraisable)


def install() -> None:
    """Installs the handler for SIGINT (main thread only: elsewhere Python forbids it)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_sigint)
        sys.unraisablehook = _quiet_unraisable


def requested() -> bool:
    """Whether a SIGINT reached the handler in this process."""
    return _requested


def check() -> None:
    """Raises KeyboardInterrupt if a SIGINT reached the handler, even if it was swallowed."""
    if _requested:
        raise KeyboardInterrupt


def reset() -> None:
    """Forgets a request (tests, and an interactive caller that handled the interrupt)."""
    global _requested
    _requested = False
