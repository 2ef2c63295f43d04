"""Executors: where the runner's per-song work runs (this process, local worker processes, Ray).

The runner (:mod:`pandora_data.runner`) decides *what* runs for a song (stage order,
skip-by-hash, reports); an executor decides *where*. Every executor gets the same
``run_song(song, workdir, stages, options, force, queue) -> SongResult`` function, which never
raises, and returns one :class:`SongResult` per song in manifest order, so skipping, atomic
outputs and per-song failure isolation are identical everywhere.

Implementations: :class:`LocalExecutor` here (in this process, or ``jobs`` spawned worker
processes) and :class:`pandora_data.scale.RayExecutor` (one Ray task per song). Neither imports
the runner (it hands them ``run_song``), so there is no import cycle.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Protocol

from pandora_data import interrupts
from pandora_data.errors import Interrupted
from pandora_data.manifest import Song

_POLL_S = 0.2  # how often the parent refreshes progress from worker messages


@dataclass
class SongResult:
    """One song's outcome.

    Attributes:
        song: the song id.
        ok: every stage finished (or was skipped).
        reports: stage name -> its report.
        error: ``"<stage>: <message>"`` when not ok.
    """

    song: str
    ok: bool
    reports: dict[str, dict] = field(default_factory=dict)
    error: str = ""


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Ends a pool's workers now (Ctrl-C): their outputs are atomic, so nothing half-written is
    left that looks finished, and a re-run resumes."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            p.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(OSError, ValueError, AttributeError, AssertionError):
            p.join(timeout=5.0)



RunSongFn = Callable[..., SongResult]  # (song, workdir, stages, options, force, queue)


class Executor(Protocol):
    """Runs ``run_song`` for every song; results in the order of ``songs``."""

    def run(self, songs: Sequence[Song], workdir: str, stages: list[str], options: dict,
            force: bool, run_song: RunSongFn, show_progress: bool = True) -> list[SongResult]:
        ...


@dataclass(frozen=True)
class LocalExecutor:
    """Songs one after another in this process (``jobs == 1``), or in ``jobs`` spawned processes.

    Attributes:
        jobs: worker processes (1 = this process).
    """

    jobs: int = 1

    def run(self, songs: Sequence[Song], workdir: str, stages: list[str], options: dict,
            force: bool, run_song: RunSongFn, show_progress: bool = True) -> list[SongResult]:
        from pandora_data.progress import SongProgress

        with SongProgress(len(songs), enabled=show_progress) as prog:
            if self.jobs <= 1:
                results = []
                for s in songs:
                    prog.start_song(s.id)
                    results.append(run_song(s, workdir, stages, options, force, prog.queue))
                    interrupts.check()
                    prog.drain()
                    prog.finish_song(s.id, results[-1].ok)
                return results
            ctx = mp.get_context("spawn")
            mgr = ctx.Manager()
            queue = mgr.Queue()
            prog.queue = queue
            by_id: dict[str, SongResult] = {}
            pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=ctx)
            try:
                futs = {pool.submit(run_song, s, workdir, list(stages), options, force, queue): s
                        for s in songs}
                pending = set(futs)
                while pending:
                    done, pending = wait(pending, timeout=_POLL_S)
                    interrupts.check()  # a SIGINT swallowed by a finalizer still stops the pool
                    prog.drain()
                    for f in done:
                        r = f.result()
                        by_id[r.song] = r
                        prog.finish_song(r.song, r.ok)
                prog.drain()
                pool.shutdown()
            except KeyboardInterrupt:
                _stop_workers(pool)
                with contextlib.suppress(Exception):  # the manager may have had the SIGINT too
                    prog.drain()
                stage_of = prog.running()
                running = [f"song {s.id}, stage {stage_of[s.id]}" for s in songs
                           if s.id in stage_of and s.id not in by_id]  # in manifest order
                raise Interrupted("; ".join(running)) from None
            finally:
                pool.shutdown(wait=False, cancel_futures=True)
                with contextlib.suppress(Exception):
                    mgr.shutdown()
            return [by_id[s.id] for s in songs]
