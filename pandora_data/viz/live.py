"""Live Rerun viewers for ``view --spawn`` and ``view --serve``, started as child processes of the
``rerun`` executable the environment installed, so that a missing viewer or display fails in
seconds with one line instead of a hang or a traceback.

``--serve`` runs ``rerun --serve-web --bind 127.0.0.1``: the gRPC server (which buffers the
recording for viewers that connect later) and the web viewer both listen on loopback only.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from pandora_data.errors import PandoraError

_STOP_WAIT_S = 5.0  # how long a stopped viewer (and the binary it started) may take to exit
_STOP_POLL_S = 0.05

LOOPBACK = "127.0.0.1"
_READY_S = 20.0  # a viewer that does not listen by then is not coming up
_POLL_S = 0.1
_DISPLAY_VARS = ("DISPLAY", "WAYLAND_DISPLAY")
HINT = "use --serve (web viewer in a browser) or --save OUT.rrd"
_WHY_CHARS = 200


@dataclass
class Viewer:
    """A started viewer process and where a recording connects to it.

    Attributes:
        process: the ``rerun`` child process.
        grpc_url: the recording's sink (``rerun+http://127.0.0.1:PORT/proxy``).
        web_url: for ``--serve``, the address to open in a browser.
    """

    process: subprocess.Popen
    grpc_url: str
    web_url: str | None = None
    log: Any = None  # the process's stdout + stderr (a temporary file)

    def stop(self) -> None:
        """Ends the viewer: its whole process group (the venv's ``rerun`` is a Python wrapper
        that runs the real binary as a child)."""
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=_STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait()
        # The wrapper may exit before the viewer binary it started (same group) has closed its
        # sockets: wait for the whole group, then kill what is left.
        deadline = time.monotonic() + _STOP_WAIT_S
        while time.monotonic() < deadline:
            try:
                os.killpg(self.process.pid, 0)
            except (ProcessLookupError, PermissionError):
                return
            time.sleep(_STOP_POLL_S)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.process.pid, signal.SIGKILL)

    def why(self) -> str:
        """The last clause of the viewer's last output line, e.g. why it exited."""
        return _last_clause(self.log, self.process.returncode)


def _last_clause(log: Any, returncode: int | None) -> str:
    if log is None:
        return f"exit code {returncode}"
    log.seek(0)
    lines = [ln for ln in log.read().decode(errors="replace").splitlines() if ln.strip()]
    # The last line's last clause says why ("Failed to open connection to X server").
    why = lines[-1].rsplit(": ", 1)[-1].strip() if lines else f"exit code {returncode}"
    return why.split(". ", 1)[0][:_WHY_CHARS]  # its first sentence


def rerun_executable() -> Path:
    """The ``rerun`` viewer next to this Python (the venv's), else the one on PATH.

    Raises:
        PandoraError: none found.
    """
    here = Path(sys.executable).parent / "rerun"
    if here.is_file() and os.access(here, os.X_OK):
        return here
    found = shutil.which("rerun")
    if found:
        return Path(found)
    raise PandoraError(f"view: no Rerun viewer executable (looked in {here.parent} and on PATH); "
                       "reinstall rerun-sdk in this environment, or " + HINT)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def _start(args: list[str], what: str, port: int) -> tuple[subprocess.Popen, Any]:
    log = tempfile.TemporaryFile()
    env = {**os.environ, "RERUN_APP_ONLY": "true"}  # as rerun's own spawn: no analytics prompt
    proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=log, stderr=log, env=env,
                            start_new_session=True)
    deadline = time.monotonic() + _READY_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            why = _last_clause(log, proc.returncode)
            raise PandoraError(f"view: the Rerun {what} exited at start ({why}); {HINT}")
        with socket.socket() as s:
            s.settimeout(_POLL_S)
            if s.connect_ex((LOOPBACK, port)) == 0:
                return proc, log
        time.sleep(_POLL_S)
    Viewer(proc, "").stop()
    raise PandoraError(f"view: the Rerun {what} did not listen on port {port} within "
                       f"{_READY_S:.0f} s; {HINT}")


def spawn_viewer() -> Viewer:
    """Starts the native viewer (detached: it stays open after this process ends).

    Raises:
        PandoraError: no display, no viewer executable, or the viewer failed to start.
    """
    if sys.platform.startswith("linux") and not any(os.environ.get(v) for v in _DISPLAY_VARS):
        raise PandoraError("view --spawn: no display for the Rerun viewer (DISPLAY and "
                           f"WAYLAND_DISPLAY are unset); {HINT}")
    exe = rerun_executable()
    port = _free_port()
    proc, log = _start([str(exe), "--port", str(port), "--expect-data-soon"], "viewer", port)
    return Viewer(proc, f"rerun+http://{LOOPBACK}:{port}/proxy", log=log)


def serve_web() -> Viewer:
    """Starts a loopback gRPC server and web viewer; the caller keeps it alive, then stops it.

    Raises:
        PandoraError: no viewer executable, or it failed to start.
    """
    exe = rerun_executable()
    port, web_port = _free_port(), _free_port()
    proc, log = _start([str(exe), "--serve-web", "--bind", LOOPBACK, "--port", str(port),
                        "--web-viewer-port", str(web_port)], "web viewer server", web_port)
    grpc = f"rerun+http://{LOOPBACK}:{port}/proxy"
    return Viewer(proc, grpc, f"http://{LOOPBACK}:{web_port}/?url={quote(grpc, safe='')}",
                  log=log)
