"""Shared CLI plumbing: one console, and user errors as one red line with a non-zero exit."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator

import typer
from rich.console import Console

console = Console(stderr=True, highlight=False)

# Third-party import noise (GLFW without a display, pydub without ffmpeg) is not the user's concern.
warnings.filterwarnings("ignore", module="glfw")
warnings.filterwarnings("ignore", module="pydub")
warnings.filterwarnings("ignore", message=".*audioop.*", category=DeprecationWarning)
# dm_control's composer prepends simplefilter("always", DeprecationWarning) when imported, which
# beats the filters above; pydub (imported later by robopianist) would then warn about audioop on
# every run. Importing it once here, silenced, caches the module before that happens.
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    try:
        import pydub.utils  # noqa: F401
    except ImportError:
        pass


@contextlib.contextmanager
def fail_on_user_error(exit_code: int = 2, also: tuple[type[Exception], ...] = ()
                       ) -> Iterator[None]:
    """Turns :class:`PandoraError` (and ``also``) into ``error: <message>`` and ``exit_code``,
    no traceback."""
    from pandora_data.errors import PandoraError

    try:
        yield
    except (PandoraError, *also) as e:
        console.print(f"[red]error:[/red] {e}", soft_wrap=True)
        raise typer.Exit(exit_code) from None
