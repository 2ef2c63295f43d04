"""Writes episodes as a LeRobot v3.0 shards folder (streaming, size-capped, deterministic).

Every episode lies in exactly one data file, as one Parquet row group, so reading an episode
touches only that row group. A data file is closed once it holds ``max_file_bytes`` or more, so a
file exceeds the cap by at most one episode; ``chunk_size`` files make a chunk.

Everything is built in a temporary sibling folder and renamed onto ``out`` at the end, so a
half-written dataset never looks complete. Writing is deterministic and location-free: the same
episodes give byte-identical files (fixed zstd level, no timestamps, fixed key order), and no file
holds an absolute path, so two builds of the same songs from different work dirs are identical.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pandora_data import interrupts, schema
from pandora_data.dataset import layout, splits
from pandora_data.dataset.stats import RunningStats
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song, is_url
from pandora_data.schema import EpisodeMeta
from pandora_data.workdir import SongDir, dumps_json, json_default

_TIMESTAMP_TOL_S = 1e-3  # timestamp vs frame_index / fps; float32 keeps ~0.25 ms at one hour
_COMMAND_LINE_MANIFEST = "<command line>"  # Song.manifest of songs given on the command line
_SPOOL_DIR = ".spool"  # in the temporary build folder: val/test episodes waiting their turn


def stats_shapes(features: dict[str, dict]) -> dict[str, tuple[int, ...]]:
    """Features that carry stats: the schema's stats=True features present in ``features``."""
    return {n: layout.feature_shape(f) for n, f in features.items()
            if n in schema.FEATURES and schema.FEATURES[n].stats}


def absolute_paths(obj: Any, where: str = "") -> list[str]:
    """Keys (dotted) of the strings in ``obj`` that are absolute file paths."""
    if isinstance(obj, str):
        return [where or "(value)"] if len(obj) > 1 and os.path.isabs(obj) else []
    if isinstance(obj, dict):
        return [k for key, v in obj.items() for k in absolute_paths(v, f"{where}.{key}".strip("."))]
    if isinstance(obj, list | tuple):
        return [k for i, v in enumerate(obj) for k in absolute_paths(v, f"{where}[{i}]")]
    return []


class _DataFiles:
    """Appends episodes (one row group each) to size-capped data files."""

    def __init__(self, root: Path, arrow_schema: pa.Schema, max_bytes: int, chunk_size: int):
        self.root, self.schema = root, arrow_schema
        self.max_bytes, self.chunk_size = max_bytes, chunk_size
        self.chunk_index, self.file_index = 0, 0
        self.paths: list[str] = []
        self._sink: pa.NativeFile | None = None
        self._writer: pq.ParquetWriter | None = None

    def write(self, table: pa.Table) -> tuple[int, int]:
        """Writes one episode; returns the (chunk_index, file_index) of the file holding it."""
        if self._writer is not None and self._sink.tell() >= self.max_bytes:
            self._close()
            self.file_index += 1
            if self.file_index >= self.chunk_size:
                self.chunk_index, self.file_index = self.chunk_index + 1, 0
        if self._writer is None:
            rel = layout.DATA_PATH.format(chunk_index=self.chunk_index, file_index=self.file_index)
            path = self.root / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            self._sink = pa.OSFile(str(path), "wb")
            self._writer = pq.ParquetWriter(
                self._sink, self.schema, compression=layout.COMPRESSION,
                compression_level=layout.COMPRESSION_LEVEL, use_dictionary=False,
                write_statistics=True,
            )
            self.paths.append(rel)
        self._writer.write_table(table, row_group_size=max(table.num_rows, 1))
        return self.chunk_index, self.file_index

    def _close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._sink.close()
        self._writer = self._sink = None

    def close(self) -> None:
        self._close()


def _checked_episode(cols: dict[str, np.ndarray], meta: EpisodeMeta, fps: float
                     ) -> tuple[dict[str, np.ndarray], int]:
    """Episode columns cast to the schema's dtypes; raises PandoraError on any schema breach."""
    who = f"song {meta.song_id!r}"
    missing = [c for c in schema.EPISODE_COLUMNS if c not in cols]
    if missing:
        raise PandoraError(f"{who}: episode lacks column(s) {', '.join(missing)}; "
                           "re-run the retarget stage (columns come from schema.EPISODE_COLUMNS)")
    n = len(cols["frame_index"])
    if n == 0:
        raise PandoraError(f"{who}: episode has no frames; check the align/retarget reports")
    out: dict[str, np.ndarray] = {}
    for name in schema.EPISODE_COLUMNS:
        f = schema.FEATURES[name]
        arr = np.asarray(cols[name])
        if arr.shape != (n, *f.shape):
            raise PandoraError(f"{who}: column {name!r} has shape {arr.shape}, schema "
                               f"{schema.SCHEMA_VERSION} needs {(n, *f.shape)}")
        if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
            bad = int(np.flatnonzero(~np.isfinite(arr.reshape(n, -1)).all(axis=1))[0])
            raise PandoraError(f"{who}: column {name!r} has NaN/inf (first at frame {bad}); "
                               "the retarget stage must fill every frame")
        out[name] = arr.astype(f.dtype, copy=False)
    if not np.array_equal(out["frame_index"], np.arange(n)):
        raise PandoraError(f"{who}: frame_index is not 0..{n - 1}")
    drift = np.abs(out["timestamp"].astype(np.float64) - np.arange(n) / fps)
    if drift.max() > _TIMESTAMP_TOL_S:
        raise PandoraError(f"{who}: timestamp is not frame_index / {fps} Hz "
                           f"(off by {drift.max():.4f} s at frame {int(drift.argmax())})")
    return out, n


def _check_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and
                                              not (out / layout.INFO_PATH).exists())):
        raise PandoraError(f"{out}: exists and is not a shards folder; choose another --out "
                           "or remove it")


def _swap_into_place(tmp: Path, out: Path) -> None:
    """Renames the finished ``tmp`` folder onto ``out`` (replacing an older dataset there)."""
    interrupts.check()
    if not out.exists():
        os.replace(tmp, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".tmp-old-{out.name}-", dir=out.parent))
    os.replace(out, old / out.name)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def write_dataset(
    episodes: Iterable[tuple[dict[str, np.ndarray], EpisodeMeta]],
    out: Path | str,
    max_file_bytes: int = 64 << 20,
    chunk_size: int = 1000,
) -> dict:
    """Writes episodes as a LeRobot v3 dataset at ``out``, streaming one episode at a time.

    Episodes are written in split order (:mod:`pandora_data.dataset.splits`: train, val, test,
    each in the order given), whatever order they come in: train episodes are written as they
    arrive, val and test ones wait in a spool file each (uncompressed ``.npz`` in the temporary
    folder) until the end, so memory stays bounded by one episode.

    Args:
        episodes: (columns, meta) pairs; columns hold :data:`schema.EPISODE_COLUMNS` shaped
            ``(n_frames, *feature.shape)``. The writer adds ``episode_index``, the global
            ``index`` and ``task_index`` (task = ``meta.task`` or the song id).
        out: the dataset folder; an existing dataset there is replaced only once the new one is
            complete.
        max_file_bytes: a data file is closed once it reaches this many bytes.
        chunk_size: data files per ``data/chunk-XXX`` folder.

    Returns:
        Summary: path, episodes, frames, tasks, songs, splits, data_files (relative paths),
        data_bytes.

    Raises:
        PandoraError: an episode breaks the schema (names the song and column), its meta holds
            an absolute path, no episodes, or ``out`` is something other than a shards folder.
    """
    out = Path(out)
    if max_file_bytes <= 0 or chunk_size <= 0:
        raise PandoraError("max_file_bytes and chunk_size must be positive")
    _check_out(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{out.name}-", dir=out.parent))
    try:
        spool = tmp / _SPOOL_DIR
        spool.mkdir()
        summary = _write_into(tmp, _in_split_order(episodes, spool), max_file_bytes, chunk_size)
        shutil.rmtree(spool)
        _swap_into_place(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    summary["path"] = str(out)
    return summary


def _in_split_order(episodes: Iterable[tuple[dict[str, np.ndarray], EpisodeMeta]], spool: Path
                    ) -> Iterator[tuple[dict[str, np.ndarray], EpisodeMeta]]:
    """``episodes`` train first, then val, then test (each in arrival order); the later splits
    wait on disk in ``spool``, one file per episode."""
    first, *later = splits.SPLITS
    waiting: dict[str, list[tuple[Path, EpisodeMeta]]] = {name: [] for name in later}
    for k, (cols, meta) in enumerate(episodes):
        split = splits.split_of(meta.song_id)
        if split == first:
            yield cols, meta
            continue
        path = spool / f"{k}.npz"
        np.savez(path, **{name: np.asarray(arr) for name, arr in cols.items()})
        waiting[split].append((path, meta))
    for name in later:
        for path, meta in waiting[name]:
            with np.load(path) as z:
                cols = {key: z[key] for key in z.files}
            path.unlink()
            yield cols, meta


def _episode_row(ep: int, meta: EpisodeMeta, task: str, n: int, index: int, split: str,
                 file_key: tuple[int, int]) -> dict[str, Any]:
    row = {
        "episode_index": ep, "tasks": [task], "length": n,
        "data/chunk_index": file_key[0], "data/file_index": file_key[1],
        "dataset_from_index": index, "dataset_to_index": index + n,
        "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
        "song_id": meta.song_id, "split": split, "source": meta.source, "license": meta.license,
        "meta": json.dumps(meta.extra, sort_keys=True, default=json_default),
    }
    found = absolute_paths({k: v for k, v in row.items() if k != "meta"})
    found += [f"meta.{k}" for k in absolute_paths(json.loads(row["meta"]))]
    if found:
        raise PandoraError(f"song {meta.song_id!r}: episode field(s) {', '.join(found)} hold an "
                           "absolute path; shards must not depend on where they were built "
                           "(store a path relative to the manifest, or none)")
    return row


def _write_into(root: Path, episodes: Iterable[tuple[dict[str, np.ndarray], EpisodeMeta]],
                max_file_bytes: int, chunk_size: int) -> dict:
    fps = schema.CONTROL_RATE_HZ
    features = layout.info_features()
    arrow_schema = layout.arrow_schema(features)
    files = _DataFiles(root, arrow_schema, max_file_bytes, chunk_size)
    stats = RunningStats(stats_shapes(features))
    tasks: dict[str, int] = {}
    rows: list[dict[str, Any]] = []
    index = 0
    try:
        for ep, (cols, meta) in enumerate(episodes):
            split = splits.split_of(meta.song_id)
            arrays, n = _checked_episode(cols, meta, fps)
            task = meta.task or meta.song_id
            task_index = tasks.setdefault(task, len(tasks))
            arrays["episode_index"] = np.full(n, ep, dtype=np.int64)
            arrays["index"] = np.arange(index, index + n, dtype=np.int64)
            arrays["task_index"] = np.full(n, task_index, dtype=np.int64)
            row_meta = _episode_row(ep, meta, task, n, index, split, (0, 0))
            chunk_file = files.write(layout.to_arrow(arrays, arrow_schema))
            row_meta["data/chunk_index"], row_meta["data/file_index"] = chunk_file
            stats.update(arrays)
            rows.append(row_meta)
            index += n
    finally:
        files.close()
    if not rows:
        raise PandoraError("no episodes to write; check the manifest and the retarget stage")

    layout.write_small_parquet(pa.Table.from_pylist(rows, schema=layout.EPISODES_SCHEMA),
                               root / layout.EPISODES_PATH)
    layout.write_small_parquet(layout.tasks_table(list(tasks)), root / layout.TASKS_PATH)
    (root / layout.STATS_PATH).write_text(dumps_json(stats.to_json()))
    split_ranges = splits.ranges([r["split"] for r in rows])
    info = {
        "codebase_version": schema.CODEBASE_VERSION,
        "robot_type": layout.ROBOT_TYPE,
        "total_episodes": len(rows),
        "total_frames": index,
        "total_tasks": len(tasks),
        "chunks_size": chunk_size,
        "data_files_size_in_mb": max_file_bytes / layout.BYTES_PER_MB,
        # LeRobot readers expect an integer fps; keep a float only for a fractional rate.
        "fps": int(fps) if float(fps).is_integer() else fps,
        "splits": split_ranges,
        "data_path": layout.DATA_PATH,
        "video_path": None,
        "features": features,
        "pandora": {
            "schema_version": schema.SCHEMA_VERSION,
            "control_rate_hz": schema.CONTROL_RATE_HZ,
            "control_timestep_s": schema.CONTROL_TIMESTEP_S,
            "splits": {"rule": "sha256(song id) -> u in [0, 1): train < 0.8 <= val < 0.9 <= test",
                       "fractions": dict(zip(splits.SPLITS, splits.FRACTIONS, strict=True))},
        },
    }
    (root / layout.INFO_PATH).write_text(dumps_json(info))
    data_bytes = sum((root / p).stat().st_size for p in files.paths)
    return {"episodes": len(rows), "frames": index, "tasks": len(tasks),
            "songs": [r["song_id"] for r in rows], "splits": split_ranges,
            "data_files": list(files.paths), "data_bytes": data_bytes}


def portable_source(value: str | None, manifest: str) -> str | None:
    """A song's midi/video as recorded in shards: URLs and schemes as they are, a local file
    relative to its manifest's folder (as written there), or its bare name for command-line songs.
    """
    if value is None or is_url(value) or not os.path.isabs(value):
        return value
    if not manifest or manifest == _COMMAND_LINE_MANIFEST:
        return Path(value).name
    return Path(os.path.relpath(value, Path(manifest).resolve().parent)).as_posix()


def build_from_workdir(songs: Sequence[Song], workdir: Path | str, out: Path | str,
                       **kw: Any) -> dict:
    """Writes the shards of ``songs`` (split order, then manifest order) from their episodes.

    Args:
        songs: manifest records; each song's retarget output ``SongDir(...).episode`` must exist.
        workdir: the work dir holding one folder per song.
        out: the shards folder.
        **kw: passed to :func:`write_dataset` (max_file_bytes, chunk_size).

    Each episode's meta carries the manifest's midi/video (see :func:`portable_source`) and
    offset_s, the episode table's meta, and, when the song's ``aligned.mid`` exists, its bytes
    (base64, key :data:`layout.ALIGNED_MIDI_B64_KEY`), so eval needs no work dir. The episode
    reads every column of ``episode.parquet`` that the schema names (extra columns are ignored).

    Raises:
        PandoraError: a song has no episode file (names the song) or lacks schema columns.
    """
    from pandora_data.tables import read_table

    if not songs:
        raise PandoraError("no songs to build shards from")
    paths = []
    for song in songs:
        p = SongDir.of(workdir, song.id).episode
        if not p.exists():
            raise PandoraError(f"song {song.id!r}: no episode at {p}; run `pandora-data retarget` "
                               "for it first (or `pandora-data build`)")
        paths.append(p)

    def episodes() -> Iterator[tuple[dict[str, np.ndarray], EpisodeMeta]]:
        for song, p in zip(songs, paths, strict=True):
            present = set(pq.read_schema(p).names)
            missing = [c for c in schema.EPISODE_COLUMNS if c not in present]
            if missing:
                raise PandoraError(f"song {song.id!r}: {p} lacks column(s) {', '.join(missing)}; "
                                   "re-run `pandora-data retarget --force` for it")
            cols, table_meta = read_table(p, columns=list(schema.EPISODE_COLUMNS))
            extra: dict[str, Any] = {"midi": portable_source(song.midi, song.manifest),
                                     "video": portable_source(song.video, song.manifest),
                                     "offset_s": song.offset_s, "episode": table_meta}
            aligned = SongDir.of(workdir, song.id).aligned_midi
            if aligned.exists():
                # The MIDI travels inside the shards: an env replays the song without a work dir.
                extra[layout.ALIGNED_MIDI_B64_KEY] = base64.b64encode(aligned.read_bytes()).decode()
            if song.extra:
                extra["song"] = song.extra
            yield cols, EpisodeMeta(song_id=song.id, task=song.task, source=song.source,
                                    license=song.license, extra=extra)

    return write_dataset(episodes(), out, **kw)
