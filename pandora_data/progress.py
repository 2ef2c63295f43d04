"""Rich progress bars for the stage runner: one bar for songs, one for the current stage's frames."""

from __future__ import annotations

import queue as queue_mod
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

console = Console(stderr=True)


class _LocalQueue:
    """The in-process stand-in for a worker queue: messages are shown as they are put."""

    def __init__(self, handle: Any) -> None:
        self._handle = handle

    def put(self, item: Any) -> None:
        self._handle(item)

    def get_nowait(self) -> Any:
        raise queue_mod.Empty


class SongProgress:
    """Songs bar plus one work bar per running song, fed by messages on :attr:`queue`.

    Messages are tuples ``(kind, song_id, text, total, advance)`` with kind in
    ``stage`` | ``progress`` | ``log``.
    """

    def __init__(self, n_songs: int, enabled: bool = True) -> None:
        self.enabled = enabled
        self.queue: Any = _LocalQueue(self._handle)
        self._progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TimeElapsedColumn(), TimeRemainingColumn(), console=console, disable=not enabled,
            transient=False,
        )
        self._songs_task = self._progress.add_task("songs", total=n_songs)
        self._work: dict[str, int] = {}
        self._stage: dict[str, str] = {}

    def __enter__(self) -> SongProgress:
        self._progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.drain()
        self._progress.__exit__(*exc)

    def start_song(self, song_id: str) -> None:
        self._ensure(song_id)

    def _ensure(self, song_id: str) -> int:
        if song_id not in self._work:
            self._work[song_id] = self._progress.add_task(f"{song_id}", total=None)
        return self._work[song_id]

    def finish_song(self, song_id: str, ok: bool) -> None:
        tid = self._ensure(song_id)
        self._progress.update(tid, description=f"{song_id} {'done' if ok else 'FAILED'}",
                              visible=False)
        self._progress.advance(self._songs_task)

    def running(self) -> dict[str, str]:
        """Song id -> the stage it last started (songs seen so far)."""
        return dict(self._stage)

    def drain(self) -> None:
        while True:
            try:
                item = self.queue.get_nowait()
            except (queue_mod.Empty, EOFError, OSError):
                return
            self._handle(item)

    def _handle(self, item: tuple) -> None:
        kind, song_id, text, total, advance = item
        tid = self._ensure(song_id)
        if kind == "stage":
            self._stage[song_id] = text
            self._progress.reset(tid, total=None, description=f"{song_id} {text}")
        elif kind == "progress":
            desc = f"{song_id} {self._stage.get(song_id, '')} {text}".rstrip()
            if total is not None:
                self._progress.reset(tid, total=total, description=desc)
            self._progress.advance(tid, advance)
        elif kind == "log":
            self._progress.console.print(f"[dim]{song_id}[/dim] {escape(str(text))}")
