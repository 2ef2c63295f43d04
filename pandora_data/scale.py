"""Ray executor for the stage runner: one Ray task per song, same code path as local runs.

``runner.run_songs(..., executor="ray")`` hands its songs here, through :class:`RayExecutor` (the
Ray implementation of :class:`pandora_data.executors.Executor`). Each song becomes one Ray task that
runs ``run_song_fn`` (``runner._run_song``) for its stages in order, exactly as a local worker
process would, so skip-by-hash, atomic outputs, reports and per-song failure isolation are the
same. Results come back in manifest order.

Options (the runner's ``options`` dict):
    ray.address     join this Ray cluster (``ray://host:10001`` or ``auto``); omitted: start a
                    local Ray instance for the run and shut it down afterwards.
    ray.local_cpus  CPUs of that local instance (default: all of this machine's).
    ray.num_cpus    CPUs reserved per song task (default 1).
    ray.num_gpus    GPUs reserved per song task (default 0; e.g. 1 for a GPU depth backend).
    ray.max_retries times Ray re-runs a song whose worker process died (default 1; safe because
                    stages write atomically and resume).

On a cluster, the work dir must be on storage every node sees (the same path), and the
``pandora_data`` package is shipped to the workers with Ray's ``py_modules`` runtime env, so the
nodes need only the third-party dependencies installed.
"""

from __future__ import annotations

import contextlib
import os
import queue as queue_mod
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandora_data
from pandora_data.errors import PandoraError
from pandora_data.executors import RunSongFn, SongResult
from pandora_data.manifest import Song

_INSTALL_HINT = "--executor ray needs Ray: pip install 'pandora[scale]'"
_POLL_S = 0.2  # how often the driver refreshes the progress bars
_FLUSH_S = 0.25  # how often a song task forwards its buffered progress messages
_DEFAULT_MAX_RETRIES = 1
_PACKAGE_DIR = Path(pandora_data.__file__).resolve().parent


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as e:
        raise PandoraError(_INSTALL_HINT) from e
    return ray


class _BatchingQueue:
    """Worker side: buffers progress messages and forwards them in batches.

    ``runner._run_song`` puts one message per progress call; sending each as its own actor call
    would cost more than the work it reports, so messages go out at most every ``_FLUSH_S``.
    """

    def __init__(self, remote: Any) -> None:
        self._remote = remote
        self._items: list[tuple] = []
        self._last = time.monotonic()

    def put(self, item: tuple) -> None:
        self._items.append(item)
        if time.monotonic() - self._last >= _FLUSH_S:
            self.flush()

    def flush(self) -> None:
        if self._items:
            try:
                self._remote.put_nowait_batch(self._items)
            except Exception:  # noqa: BLE001 - progress must never fail a song
                pass
        self._items = []
        self._last = time.monotonic()


class _DrainingQueue:
    """Driver side: the ``get_nowait`` that :class:`SongProgress` drains, in batches."""

    def __init__(self, remote: Any) -> None:
        self._remote = remote
        self._local: deque = deque()

    def put(self, item: tuple) -> None:
        self._local.append(item)

    def get_nowait(self) -> Any:
        if not self._local:
            n = self._remote.qsize()
            if n == 0:
                raise queue_mod.Empty
            self._local.extend(self._remote.get_nowait_batch(n))
        return self._local.popleft()


def _song_task(run_song_fn: Callable[..., Any], song: Song, workdir: str, stages: list[str],
               options: dict, force: bool, remote_queue: Any) -> Any:
    """Body of one Ray task: the song's stages in order through ``run_song_fn``."""
    q = _BatchingQueue(remote_queue) if remote_queue is not None else None
    try:
        return run_song_fn(song, workdir, stages, options, force, q)
    finally:
        if q is not None:
            q.flush()


def _init_ray(ray: Any, options: dict) -> bool:
    """Starts or joins Ray unless already initialised; returns whether this call started it."""
    if ray.is_initialized():
        return False
    address = options.get("ray.address")
    if address:
        ray.init(address=address, runtime_env={"py_modules": [str(_PACKAGE_DIR)]},
                 log_to_driver=True)
        return True
    # A local instance's workers run this machine's Python and inherit the raylet's environment:
    # the package's parent on PYTHONPATH makes pandora_data importable even when it is not
    # pip-installed. (Setting it here rather than as a runtime env lets Ray use its prestarted
    # workers, which saves seconds per run.)
    kw: dict[str, Any] = {}
    if options.get("ray.local_cpus"):
        kw["num_cpus"] = int(options["ray.local_cpus"])
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(_PACKAGE_DIR.parent), old) if p)
    try:
        ray.init(include_dashboard=False, log_to_driver=True, **kw)
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old
    return True


@contextlib.contextmanager
def ray_session(options: dict | None = None) -> Iterator[Any]:
    """Starts (or joins) Ray for several runs; shuts it down at exit only if it started it.

    Args:
        options: the ``ray.*`` options (see the module docstring).

    Yields:
        The ``ray`` module, initialised.

    Raises:
        PandoraError: Ray is not installed.
    """
    ray = _import_ray()
    started = _init_ray(ray, options or {})
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def run_songs_ray(
    songs: Sequence[Song],
    workdir: str,
    stages: Sequence[str],
    options: dict,
    force: bool,
    run_song_fn: Callable[..., Any],
    show_progress: bool = True,
) -> list[SongResult]:
    """Runs ``stages`` for every song as one Ray task per song; results in manifest order.

    Args:
        songs: manifest records.
        workdir: the work dir (shared storage on a cluster).
        stages: stage names, run in this order within each song.
        options: runner options; ``ray.*`` keys are described in the module docstring.
        force: rerun stages even when their inputs' hashes match.
        run_song_fn: ``runner._run_song``; must never raise (errors are its result).
        show_progress: draw the songs/frames progress bars.

    Returns:
        One :class:`SongResult` per song, in the order of ``songs``.

    Raises:
        PandoraError: Ray is not installed.
    """
    _import_ray()
    from ray.util.queue import Queue

    from pandora_data.progress import SongProgress

    if not songs:
        return []
    with ray_session(options) as ray:
        task = ray.remote(_song_task).options(
            num_cpus=float(options.get("ray.num_cpus", 1)),
            num_gpus=float(options.get("ray.num_gpus", 0)),
            max_retries=int(options.get("ray.max_retries", _DEFAULT_MAX_RETRIES)),
        )
        # The progress queue is an actor; it reserves no CPU so it never blocks a song task.
        remote_queue = Queue(actor_options={"num_cpus": 0})
        refs = {task.remote(run_song_fn, s, workdir, list(stages), options, force,
                            remote_queue): s for s in songs}
        by_id: dict[str, SongResult] = {}
        with SongProgress(len(songs), enabled=show_progress) as prog:
            prog.queue = _DrainingQueue(remote_queue)
            for s in songs:
                prog.start_song(s.id)
            pending = list(refs)
            while pending:
                done, pending = ray.wait(pending, num_returns=len(pending), timeout=_POLL_S)
                prog.drain()
                for ref in done:
                    song = refs[ref]
                    try:
                        res = ray.get(ref)
                    except Exception as e:  # noqa: BLE001 - a dead worker fails only its song
                        first = str(e).splitlines()[0] if str(e) else ""
                        res = SongResult(song=song.id, ok=False,
                                         error=f"ray: task failed {type(e).__name__}: {first}")
                    by_id[song.id] = res
                    prog.finish_song(song.id, res.ok)
            prog.drain()
        ray.kill(remote_queue.actor)
        return [by_id[s.id] for s in songs]


@dataclass(frozen=True)
class RayExecutor:
    """One Ray task per song (``ray.*`` options: see the module docstring)."""

    def run(self, songs: Sequence[Song], workdir: str, stages: list[str], options: dict,
            force: bool, run_song: RunSongFn, show_progress: bool = True) -> list[SongResult]:
        return run_songs_ray(songs, workdir, stages, options, force, run_song,
                             show_progress=show_progress)
