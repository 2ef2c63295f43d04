"""Shared CLI plumbing for `pandora` and `pandora-data`: one console, one set of exit codes, and
every failure as one line with no traceback.

Exit codes (both console scripts):

====  ===========================================================================================
0     success (warnings, if any, were printed)
1     the work ran but failed: some songs failed, ``validate`` found problems, or an internal
      error (a bug: the line says how to get the traceback)
2     user error: a bad argument, option, manifest, input file or output location; nothing ran
130   interrupted (Ctrl-C / SIGINT): finished stages and checkpoints are kept, a re-run resumes
====  ===========================================================================================

Messages are printed without Rich markup (user text such as ``[songs.keyboard]`` or a path with
brackets must print as written); only the fixed ``error:`` / ``ok`` prefixes are styled.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import sys
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path

import typer
from rich.console import Console
from rich.text import Text

console = Console(stderr=True, highlight=False)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130
DEBUG_ENV = "PANDORA_DEBUG"  # set to 1 to get the traceback of an internal error
_MIB = 1 << 20
# Errnos that mean "the user's environment", not a bug: full disk, no permission, bad path.
_ENV_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR,
               errno.EISDIR, errno.ENOENT, errno.EEXIST, errno.ENAMETOOLONG, errno.EMFILE}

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


def say(message: str, prefix: str = "", style: str = "") -> None:
    """Prints one line to stderr exactly as written (no markup), after an optional styled prefix."""
    text = Text()
    if prefix:
        text.append(prefix, style=style)
        text.append(" ")
    text.append(str(message))
    console.print(text, soft_wrap=True)


def error_line(message: str) -> None:
    say(message, "error:", "red")


def warning_line(message: str) -> None:
    say(message, "warning:", "yellow")


def os_error_message(e: OSError) -> str:
    """One line for an OSError on a user path: which path, what, and what to do."""
    path = e.filename or ""
    what = e.strerror or str(e)
    where = f"{path}: " if path else ""
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        fix = "free some space or write somewhere else (-w / --out)"
    elif e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        fix = "choose a folder you can write (-w / --out) or fix its permissions"
    elif e.errno == errno.ENOTDIR:
        fix = "a part of this path is a file, not a folder; choose another path"
    else:
        fix = "check the path"
    return f"{where}{what}; {fix}"


@contextlib.contextmanager
def fail_on_user_error(exit_code: int = EXIT_USER_ERROR,
                       also: tuple[type[Exception], ...] = (),
                       on_interrupt: str = "finished work is kept: re-run the same command to "
                                           "resume") -> Iterator[None]:
    """Turns failures into one line and an exit code, never a traceback.

    :class:`PandoraError` (and ``also``) and environment OSErrors (full disk, no permission) exit
    ``exit_code`` (default 2, user error); any other exception is an internal error (exit 1, the
    line says to set ``PANDORA_DEBUG=1`` for the traceback); Ctrl-C exits 130 with a line saying
    what was interrupted and ``on_interrupt`` (what is kept, how to resume).
    """
    from pandora_data.errors import Interrupted, PandoraError

    try:
        yield
    except typer.Exit:
        raise
    except (PandoraError, *also) as e:
        error_line(str(e))
        raise typer.Exit(exit_code) from None
    except KeyboardInterrupt as e:
        where = f" ({e.where})" if isinstance(e, Interrupted) and e.where else ""
        error_line(f"interrupted{where}; {on_interrupt}")
        raise typer.Exit(EXIT_INTERRUPTED) from None
    except OSError as e:
        if e.errno not in _ENV_ERRNOS or os.environ.get(DEBUG_ENV):
            if os.environ.get(DEBUG_ENV):
                raise
            error_line(f"internal error {type(e).__name__}: {e}; re-run with {DEBUG_ENV}=1 for "
                       "the traceback and report it")
            raise typer.Exit(EXIT_FAILED) from None
        error_line(os_error_message(e))
        raise typer.Exit(exit_code) from None
    except Exception as e:  # noqa: BLE001 - the last line of defence: no traceback for users
        if os.environ.get(DEBUG_ENV):
            raise
        error_line(f"internal error {type(e).__name__}: {e}; re-run with {DEBUG_ENV}=1 for the "
                   "traceback and report it")
        raise typer.Exit(EXIT_FAILED) from None


def run_app(app: typer.Typer) -> None:
    """Runs a console script's Typer app and exits with the shared codes; a usage error (a bad
    option value, a missing argument) is one ``error:`` line naming the option and pointing at
    ``--help``, not Click's boxed panel."""
    try:  # this typer vendors its own click; older ones use the click package
        from typer._click import exceptions as cx
    except ImportError:
        from click import exceptions as cx

    from pandora_data import interrupts

    interrupts.install()
    try:
        rv = app(standalone_mode=False)
    except cx.NoArgsIsHelpError as e:
        e.show()  # the help text, as with no arguments before
        sys.exit(EXIT_USER_ERROR)
    except cx.UsageError as e:
        cmd = e.ctx.command_path if e.ctx is not None else Path(sys.argv[0]).name
        error_line(f"{e.format_message().rstrip('.')}; see `{cmd} --help`")
        sys.exit(EXIT_USER_ERROR)
    except cx.ClickException as e:
        error_line(e.format_message())
        sys.exit(e.exit_code)
    except typer.Abort:
        error_line("interrupted; nothing was started: re-run the same command")
        sys.exit(EXIT_INTERRUPTED)
    sys.exit(rv if isinstance(rv, int) else EXIT_OK)


def check_output(path: Path | str, option: str, need_mib: float = 0.0, folder: bool = True
                 ) -> Path:
    """Checks before any work that ``path`` can be created and written, with about ``need_mib``
    MiB free; creates nothing.

    Args:
        path: the output folder (``folder``) or file.
        option: the option that named it, for the message (e.g. ``"--out"``).
        need_mib: rough free space needed (MiB); 0 skips the check.
        folder: whether ``path`` is a folder (else a file: its parent must be a folder).

    Raises:
        PandoraError: one line naming the option, the path, what is wrong and how to fix it.
    """
    from pandora_data.errors import PandoraError

    p = Path(path).expanduser()
    absolute = p if p.is_absolute() else Path.cwd() / p
    if p.exists():
        if folder and not p.is_dir():
            raise PandoraError(f"{option} {p}: is a file, not a folder; choose another {option}")
        if not folder and p.is_dir():
            raise PandoraError(f"{option} {p}: is a folder; give a file name, e.g. {p / 'x'}")
    probe_dir = absolute if (folder and p.is_dir()) else absolute.parent
    existing = probe_dir
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise PandoraError(f"{option} {p}: {existing} is a file, not a folder, so {p} cannot be "
                           f"created; choose another {option}")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-probe-", dir=existing)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise PandoraError(f"{option} {p}: cannot write in {existing} ({e.strerror or e}); "
                           f"choose a folder you can write for {option}") from None
    if need_mib > 0:
        free = shutil.disk_usage(existing).free / _MIB
        if free < need_mib:
            raise PandoraError(f"{option} {p}: only {free:.0f} MiB free on {existing}, about "
                               f"{need_mib:.0f} MiB needed; free some space or choose another "
                               f"{option}")
    return p
