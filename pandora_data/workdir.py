"""The per-song work-dir contract: where every stage's outputs and report live, atomic writes.

Layout of ``W/<song_id>/`` (every path a stage reads or writes comes from :class:`SongDir`)::

    source/video.<ext>        fetch: the video as downloaded (ext kept: mp4, webm, wmv, ...)
    source/video.info.json    fetch: yt-dlp info JSON (or a small stand-in for local/HTTP files)
    source/song.mid           fetch: the MIDI file
    source/audio.wav          fetch: the video's audio track, mono float32 WAV (PyAV)
    hands.parquet             track: per decoded frame, two hands x 21 landmarks (see tables.py)
    keyboard.json             calibrate: homography pixels -> piano frame, per-key polygons
    keyboard_overlay.png      calibrate: detected keys drawn on a frame
    fingertips.parquet        depth: per frame, 10 fingertips (RoboPianist numbering) in the piano frame (m)
    notes.parquet             align: one row per MIDI note with hand/finger/confidence (episode time)
    trajectory.parquet        align: per control step goal roll, fingertip targets, fingering
    aligned.mid               align: the MIDI in episode time (transposed, window cut, shifted so that
                              episode t=0 is 0 s), with sustain; what RoboPianist replays
    episode.parquet           retarget: one episode in the shard schema (see schema.py)
    retarget_extra.parquet    retarget: IK targets, achieved fingertips, IK error per step
    reports/<stage>.json      every stage: inputs + hashes, versions, counts, quality figures, timings

Every file is written to a temporary sibling and renamed into place, so a path that exists is finished.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pandora_data import interrupts

_HASH_CHUNK_BYTES = 1 << 20
_TMP_PREFIX = ".tmp-"
_FILE_MODE = 0o666  # like open(): the user's umask decides, not mkstemp's private 0600


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@dataclass(frozen=True)
class SongDir:
    """Paths of one song's work dir. Creating the object touches nothing on disk."""

    root: Path

    @classmethod
    def of(cls, workdir: Path | str, song_id: str) -> SongDir:
        return cls(Path(workdir) / song_id)

    # -- fetch -------------------------------------------------------------------------------
    @property
    def source_dir(self) -> Path:
        return self.root / "source"

    def video(self) -> Path | None:
        """The fetched video (any extension), or None if fetch has not produced one."""
        if not self.source_dir.is_dir():
            return None
        for p in sorted(self.source_dir.glob("video.*")):
            if p.name != "video.info.json" and not p.name.startswith(_TMP_PREFIX):
                return p
        return None

    def video_path(self, ext: str) -> Path:
        return self.source_dir / f"video.{ext.lstrip('.')}"

    @property
    def video_info(self) -> Path:
        return self.source_dir / "video.info.json"

    @property
    def midi(self) -> Path:
        return self.source_dir / "song.mid"

    @property
    def audio(self) -> Path:
        return self.source_dir / "audio.wav"

    # -- later stages ------------------------------------------------------------------------
    @property
    def hands(self) -> Path:
        return self.root / "hands.parquet"

    @property
    def keyboard(self) -> Path:
        return self.root / "keyboard.json"

    @property
    def keyboard_overlay(self) -> Path:
        return self.root / "keyboard_overlay.png"

    @property
    def fingertips(self) -> Path:
        return self.root / "fingertips.parquet"

    @property
    def notes(self) -> Path:
        return self.root / "notes.parquet"

    @property
    def trajectory(self) -> Path:
        return self.root / "trajectory.parquet"

    @property
    def aligned_midi(self) -> Path:
        return self.root / "aligned.mid"

    @property
    def episode(self) -> Path:
        return self.root / "episode.parquet"

    @property
    def retarget_extra(self) -> Path:
        """retarget: per-step IK targets, achieved fingertips, IK error, joint positions."""
        return self.root / "retarget_extra.parquet"

    @property
    def reports_dir(self) -> Path:
        return self.root / "reports"

    def report(self, stage: str) -> Path:
        return self.reports_dir / f"{stage}.json"

    def scratch(self, name: str) -> Path:
        """A stage-private folder for resumable partial work (e.g. per-chunk results)."""
        p = self.root / "scratch" / name
        p.mkdir(parents=True, exist_ok=True)
        return p

    def read_report(self, stage: str) -> dict[str, Any] | None:
        p = self.report(stage)
        if not p.exists():
            return None
        return json.loads(p.read_text())


@contextlib.contextmanager
def atomic_path(dest: Path | str) -> Iterator[Path]:
    """Yields a temporary path next to ``dest``; renames it onto ``dest`` only on success.

    The temporary name keeps ``dest``'s suffix so that libraries choosing a format by
    extension (PyAV, OpenCV, pyarrow) still work.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX, suffix=dest.suffix, dir=dest.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, _FILE_MODE & ~_umask())
        interrupts.check()  # a Ctrl-C swallowed during the work must not commit it
        os.replace(tmp_path, dest)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes(dest: Path | str, data: bytes) -> None:
    with atomic_path(dest) as tmp:
        tmp.write_bytes(data)


def write_text(dest: Path | str, text: str) -> None:
    write_bytes(dest, text.encode())


def dumps_json(obj: Any) -> str:
    """Indented JSON with numpy values and paths converted, newline-terminated."""
    return json.dumps(obj, indent=2, sort_keys=False, default=json_default) + "\n"


def write_json(dest: Path | str, obj: Any) -> None:
    write_text(dest, dumps_json(obj))


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for numpy values and paths."""
    # numpy scalars/arrays show up in reports all the time; converting here keeps stages simple.
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def file_hash(path: Path | str) -> str:
    """SHA-256 of a file's content, as ``sha256:<hex>``."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_HASH_CHUNK_BYTES):
            h.update(chunk)
    return f"sha256:{h.hexdigest()}"


def text_hash(text: str) -> str:
    return f"sha256:{hashlib.sha256(text.encode()).hexdigest()}"


def clean_temporaries(root: Path | str) -> int:
    """Removes temp files an interrupted run left behind; returns how many."""
    n = 0
    for p in Path(root).rglob(f"{_TMP_PREFIX}*"):
        if p.is_file():
            p.unlink()
            n += 1
    return n
