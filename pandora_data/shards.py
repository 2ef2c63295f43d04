"""LeRobot dataset v3 shard store: writer, streaming reader, per-feature stats, validate, info.

Layout of a shards folder (LeRobot ``codebase_version`` v3.0)::

    meta/info.json                            fps, features (dtype/shape/names), totals, path templates
    meta/stats.json                           per feature: mean/std/min/max/count, per element
    meta/tasks.parquet                        task_index int64, task string (one row per task)
    meta/episodes/chunk-000/file-000.parquet  one row per episode: its data file and global row range
    data/chunk-XXX/file-YYY.parquet           frames of many episodes, a new file once the cap is hit

Storage of features in the data files: scalar features (``shape == [1]`` in info.json) are plain
columns; every other feature is a fixed-size list column holding the per-frame array flattened in
row-major (C) order, so ``observation.goal`` (11, 89) is a list of 979 float32 per row. The reader
reshapes with info.json's shape, giving ``(n_frames, *shape)`` arrays. Every episode lies in exactly
one data file, as one Parquet row group, so reading an episode touches only that row group.

Size cap: a data file is closed once it holds ``max_file_bytes`` or more, so a file exceeds the cap
by at most one episode (an episode is never split across files). ``chunk_size`` files make a chunk.

Everything is built in a temporary sibling folder and renamed onto ``out`` at the end, so a
half-written dataset never looks complete. Writing is deterministic: the same episodes give
byte-identical files (fixed zstd level, no timestamps, fixed key order).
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

from pandora_data import schema
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.schema import EpisodeMeta
from pandora_data.workdir import SongDir, dumps_json, json_default

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
META_FILES = (INFO_PATH, STATS_PATH, TASKS_PATH, EPISODES_PATH)
ROBOT_TYPE = "shadow_hands_robopianist"
# Episode meta keys (meta/episodes "meta" JSON) through which a policy env finds the song's MIDI.
ALIGNED_MIDI_B64_KEY = "aligned_midi_b64"  # base64 of the work dir's aligned.mid (episode time)
MIDI_PATH_KEY = "midi_path"  # absolute path of that aligned.mid when the shards were built

_COMPRESSION = "zstd"
_COMPRESSION_LEVEL = 3  # fixed so that the bytes of a file depend only on its content
_BYTES_PER_MB = 1 << 20
_SHAPES_KEY = b"pandora.shapes"  # same key as tables.py, so tables.read_table reads data files too
_STATS_RTOL = 1e-4  # stats.json vs recomputed stats (both accumulated in float64)
_STATS_ATOL = 1e-5
_TIMESTAMP_TOL_S = 1e-3  # timestamp vs frame_index / fps; float32 keeps ~0.25 ms at one hour
_MAX_LISTED = 5  # problem lines quote at most this many offending items
_STAT_KEYS = ("mean", "std", "min", "max")
_INFO_FIELDS = ("codebase_version", "robot_type", "fps", "features", "total_episodes",
                "total_frames", "total_tasks", "chunks_size", "data_files_size_in_mb",
                "data_path", "splits")
_EPISODE_COLUMNS = ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                    "dataset_from_index", "dataset_to_index", "song_id")
_INDEX_COLUMNS = ("episode_index", "frame_index", "index", "task_index")


# --------------------------------------------------------------------------------------------
# Features <-> Arrow


def _arrow_type(feature: dict) -> pa.DataType:
    """Storage type of a feature given its info.json dict (dtype, shape)."""
    value = pa.from_numpy_dtype(np.dtype(feature["dtype"]))
    shape = list(feature["shape"])
    if shape == [1]:
        return value
    return pa.list_(value, int(np.prod(shape)))


def _same_storage(got: pa.DataType, want: pa.DataType) -> bool:
    """Equal storage types, ignoring the list item's field name (writers differ on it)."""
    if pa.types.is_fixed_size_list(got) and pa.types.is_fixed_size_list(want):
        return got.list_size == want.list_size and got.value_type == want.value_type
    return got == want


def _describe(t: pa.DataType) -> str:
    if pa.types.is_fixed_size_list(t):
        return f"{t.value_type.to_pandas_dtype().__name__} x{t.list_size}"
    try:
        return np.dtype(t.to_pandas_dtype()).name
    except (NotImplementedError, TypeError):
        return str(t)


def _info_features() -> dict[str, dict]:
    return {name: f.to_info() for name, f in schema.FEATURES.items()}


def _arrow_schema(features: dict[str, dict]) -> pa.Schema:
    shapes = {n: ([] if list(f["shape"]) == [1] else list(f["shape"])) for n, f in features.items()}
    fields = [pa.field(n, _arrow_type(f), nullable=False) for n, f in features.items()]
    return pa.schema(fields, metadata={_SHAPES_KEY: json.dumps(shapes, sort_keys=True).encode()})


def _to_arrow(columns: dict[str, np.ndarray], arrow_schema: pa.Schema) -> pa.Table:
    arrays = []
    for fld in arrow_schema:
        arr = np.ascontiguousarray(columns[fld.name])
        if pa.types.is_fixed_size_list(fld.type):
            flat = pa.array(arr.reshape(-1), type=fld.type.value_type)
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, fld.type.list_size))
        else:
            arrays.append(pa.array(arr, type=fld.type))
    return pa.Table.from_arrays(arrays, schema=arrow_schema)


def _column_numpy(col: pa.ChunkedArray | pa.Array, shape: Sequence[int]) -> np.ndarray:
    """A stored column as ``(n, *shape)`` (list columns) or ``(n,)`` (scalar columns)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), *shape)
    return col.to_numpy(zero_copy_only=False)


def _dump_json(obj: Any) -> str:
    return dumps_json(obj)


def _write_small_parquet(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression=_COMPRESSION, compression_level=_COMPRESSION_LEVEL)


# --------------------------------------------------------------------------------------------
# Streaming statistics


class _RunningStats:
    """Per-element mean/std/min/max of features, merged batch by batch (Chan et al.).

    Holds one float64 array of the feature's shape per statistic, never the data itself.
    """

    def __init__(self, shapes: dict[str, tuple[int, ...]]) -> None:
        self.count = dict.fromkeys(shapes, 0)
        self.mean = {n: np.zeros(s) for n, s in shapes.items()}
        self.m2 = {n: np.zeros(s) for n, s in shapes.items()}
        self.min = {n: np.full(s, np.inf) for n, s in shapes.items()}
        self.max = {n: np.full(s, -np.inf) for n, s in shapes.items()}

    def update(self, columns: dict[str, np.ndarray]) -> None:
        for name in self.count:
            x = np.asarray(columns[name], dtype=np.float64)
            nb = len(x)
            if nb == 0:
                continue
            bmean = x.mean(axis=0)
            bm2 = ((x - bmean) ** 2).sum(axis=0)
            na = self.count[name]
            n = na + nb
            delta = bmean - self.mean[name]
            self.mean[name] = self.mean[name] + delta * (nb / n)
            self.m2[name] = self.m2[name] + bm2 + delta**2 * (na * nb / n)
            self.min[name] = np.minimum(self.min[name], x.min(axis=0))
            self.max[name] = np.maximum(self.max[name], x.max(axis=0))
            self.count[name] = n

    def result(self) -> dict[str, dict[str, np.ndarray | int]]:
        out: dict[str, dict[str, np.ndarray | int]] = {}
        for name, n in self.count.items():
            out[name] = {
                "mean": self.mean[name],
                "std": np.sqrt(self.m2[name] / max(n, 1)),
                "min": self.min[name],
                "max": self.max[name],
                "count": n,
            }
        return out

    def to_json(self) -> dict[str, dict[str, list]]:
        return {name: {"mean": s["mean"].tolist(), "std": s["std"].tolist(),
                       "min": s["min"].tolist(), "max": s["max"].tolist(), "count": [s["count"]]}
                for name, s in self.result().items()}


def _stats_shapes(features: dict[str, dict]) -> dict[str, tuple[int, ...]]:
    """Features that carry stats: the schema's stats=True features present in ``features``."""
    return {n: tuple(f["shape"]) for n, f in features.items()
            if n in schema.FEATURES and schema.FEATURES[n].stats}


# --------------------------------------------------------------------------------------------
# Writer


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
            rel = DATA_PATH.format(chunk_index=self.chunk_index, file_index=self.file_index)
            path = self.root / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            self._sink = pa.OSFile(str(path), "wb")
            self._writer = pq.ParquetWriter(
                self._sink, self.schema, compression=_COMPRESSION,
                compression_level=_COMPRESSION_LEVEL, use_dictionary=False,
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
                                              not (out / INFO_PATH).exists())):
        raise PandoraError(f"{out}: exists and is not a shards folder; choose another --out "
                           "or remove it")


def _swap_into_place(tmp: Path, out: Path) -> None:
    """Renames the finished ``tmp`` folder onto ``out`` (replacing an older dataset there)."""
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

    Args:
        episodes: (columns, meta) pairs; columns hold :data:`schema.EPISODE_COLUMNS` shaped
            ``(n_frames, *feature.shape)``. The writer adds ``episode_index``, the global
            ``index`` and ``task_index`` (task = ``meta.task`` or the song id).
        out: the dataset folder; an existing dataset there is replaced only once the new one is
            complete.
        max_file_bytes: a data file is closed once it reaches this many bytes.
        chunk_size: data files per ``data/chunk-XXX`` folder.

    Returns:
        Summary: path, episodes, frames, tasks, songs, data_files (relative paths), data_bytes.

    Raises:
        PandoraError: an episode breaks the schema (names the song and column), no episodes,
            or ``out`` is something other than a shards folder.
    """
    out = Path(out)
    if max_file_bytes <= 0 or chunk_size <= 0:
        raise PandoraError("max_file_bytes and chunk_size must be positive")
    _check_out(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{out.name}-", dir=out.parent))
    try:
        summary = _write_into(tmp, episodes, max_file_bytes, chunk_size)
        _swap_into_place(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    summary["path"] = str(out)
    return summary


def _write_into(root: Path, episodes: Iterable[tuple[dict[str, np.ndarray], EpisodeMeta]],
                max_file_bytes: int, chunk_size: int) -> dict:
    fps = schema.CONTROL_RATE_HZ
    features = _info_features()
    arrow_schema = _arrow_schema(features)
    files = _DataFiles(root, arrow_schema, max_file_bytes, chunk_size)
    stats = _RunningStats(_stats_shapes(features))
    tasks: dict[str, int] = {}
    rows: list[dict[str, Any]] = []
    index = 0
    try:
        for ep, (cols, meta) in enumerate(episodes):
            arrays, n = _checked_episode(cols, meta, fps)
            task = meta.task or meta.song_id
            task_index = tasks.setdefault(task, len(tasks))
            arrays["episode_index"] = np.full(n, ep, dtype=np.int64)
            arrays["index"] = np.arange(index, index + n, dtype=np.int64)
            arrays["task_index"] = np.full(n, task_index, dtype=np.int64)
            chunk_index, file_index = files.write(_to_arrow(arrays, arrow_schema))
            stats.update(arrays)
            rows.append({
                "episode_index": ep, "tasks": [task], "length": n,
                "data/chunk_index": chunk_index, "data/file_index": file_index,
                "dataset_from_index": index, "dataset_to_index": index + n,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                "song_id": meta.song_id, "source": meta.source, "license": meta.license,
                "meta": json.dumps(meta.extra, sort_keys=True, default=json_default),
            })
            index += n
    finally:
        files.close()
    if not rows:
        raise PandoraError("no episodes to write; check the manifest and the retarget stage")

    ep_schema = pa.schema([
        ("episode_index", pa.int64()), ("tasks", pa.list_(pa.string())), ("length", pa.int64()),
        ("data/chunk_index", pa.int64()), ("data/file_index", pa.int64()),
        ("dataset_from_index", pa.int64()), ("dataset_to_index", pa.int64()),
        ("meta/episodes/chunk_index", pa.int64()), ("meta/episodes/file_index", pa.int64()),
        ("song_id", pa.string()), ("source", pa.string()), ("license", pa.string()),
        ("meta", pa.string()),
    ])
    _write_small_parquet(pa.Table.from_pylist(rows, schema=ep_schema), root / EPISODES_PATH)
    task_table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()),
                           "task": pa.array(list(tasks), pa.string())})
    _write_small_parquet(task_table, root / TASKS_PATH)
    (root / STATS_PATH).write_text(_dump_json(stats.to_json()))
    info = {
        "codebase_version": schema.CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": len(rows),
        "total_frames": index,
        "total_tasks": len(tasks),
        "chunks_size": chunk_size,
        "data_files_size_in_mb": max_file_bytes / _BYTES_PER_MB,
        # LeRobot readers expect an integer fps; keep a float only for a fractional rate.
        "fps": int(fps) if float(fps).is_integer() else fps,
        "splits": {"train": f"0:{len(rows)}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features,
        "pandora": {
            "schema_version": schema.SCHEMA_VERSION,
            "control_rate_hz": schema.CONTROL_RATE_HZ,
            "control_timestep_s": schema.CONTROL_TIMESTEP_S,
            "storage": "non-scalar features are fixed-size lists, row-major flattened",
        },
    }
    (root / INFO_PATH).write_text(_dump_json(info))
    data_bytes = sum((root / p).stat().st_size for p in files.paths)
    return {"episodes": len(rows), "frames": index, "tasks": len(tasks),
            "songs": [r["song_id"] for r in rows], "data_files": list(files.paths),
            "data_bytes": data_bytes}


def build_from_workdir(songs: Sequence[Song], workdir: Path | str, out: Path | str,
                       **kw: Any) -> dict:
    """Writes the shards of ``songs`` (manifest order) from their ``episode.parquet`` files.

    Args:
        songs: manifest records; each song's retarget output ``SongDir(...).episode`` must exist.
        workdir: the work dir holding one folder per song.
        out: the shards folder.
        **kw: passed to :func:`write_dataset` (max_file_bytes, chunk_size).

    Each episode's meta carries the manifest's midi/video/offset_s, the episode table's meta,
    and, when the song's ``aligned.mid`` exists, its bytes (base64, key
    :data:`ALIGNED_MIDI_B64_KEY`) and path (:data:`MIDI_PATH_KEY`).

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
            extra: dict[str, Any] = {"midi": song.midi, "video": song.video,
                                     "offset_s": song.offset_s, "episode": table_meta}
            aligned = SongDir.of(workdir, song.id).aligned_midi
            if aligned.exists():
                # The MIDI travels inside the shards, so an env can replay the song without
                # the work dir; the path is a fallback for tools that still have it.
                extra[ALIGNED_MIDI_B64_KEY] = base64.b64encode(aligned.read_bytes()).decode()
                extra[MIDI_PATH_KEY] = str(aligned.resolve())
            if song.extra:
                extra["song"] = song.extra
            yield cols, EpisodeMeta(song_id=song.id, task=song.task, source=song.source,
                                    license=song.license, extra=extra)

    return write_dataset(episodes(), out, **kw)


# --------------------------------------------------------------------------------------------
# Reader


class ShardReader:
    """Reads a shards folder episode by episode, never loading the whole dataset.

    Attributes:
        root: the shards folder.
        info: meta/info.json.
        stats: feature -> {"mean", "std", "min", "max"} float32 arrays shaped like the feature,
            plus "count" (frames).
    """

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        info_p = self.root / INFO_PATH
        if not info_p.exists():
            raise PandoraError(f"{self.root}: not a shards folder (no {INFO_PATH}); write one "
                               "with `pandora-data build`")
        self.info: dict = json.loads(info_p.read_text())
        version = self.info.get("codebase_version")
        if version != schema.CODEBASE_VERSION:
            raise PandoraError(f"{info_p}: unknown codebase_version {version!r}; this reader "
                               f"knows {schema.CODEBASE_VERSION!r}")
        self.features: dict[str, dict] = self.info["features"]
        self.fps = float(self.info["fps"])
        self.stats = self._load_stats()
        eps = pq.read_table(self.root / EPISODES_PATH).to_pylist()
        self._episodes: list[dict] = sorted(eps, key=lambda e: e["episode_index"])
        self._file_start: dict[tuple[int, int], int] = {}
        for e in self._episodes:
            key = (e["data/chunk_index"], e["data/file_index"])
            start = self._file_start.get(key, e["dataset_from_index"])
            self._file_start[key] = min(start, e["dataset_from_index"])
        self._open: tuple[tuple[int, int], pq.ParquetFile] | None = None

    def _load_stats(self) -> dict[str, dict[str, Any]]:
        p = self.root / STATS_PATH
        if not p.exists():
            return {}
        out: dict[str, dict[str, Any]] = {}
        for name, s in json.loads(p.read_text()).items():
            shape = tuple(self.features.get(name, {}).get("shape", ()))
            d: dict[str, Any] = {k: np.asarray(s[k], dtype=np.float32).reshape(shape)
                                 for k in _STAT_KEYS}
            d["count"] = int(np.asarray(s.get("count", [0])).reshape(-1)[0])
            out[name] = d
        return out

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        return int(self.info["total_frames"])

    def __len__(self) -> int:
        return self.num_episodes

    def episode_meta(self, i: int) -> dict:
        """Episode ``i``'s row of meta/episodes, with ``meta`` parsed from JSON."""
        e = dict(self._row(i))
        e["meta"] = json.loads(e.get("meta") or "{}")
        return e

    def song_ids(self) -> list[str]:
        return [e["song_id"] for e in self._episodes]

    def data_file(self, i: int) -> Path:
        e = self._row(i)
        return self.root / self.info["data_path"].format(
            chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])

    def _row(self, i: int) -> dict:
        if not 0 <= i < len(self._episodes):
            raise IndexError(f"episode {i} out of range (dataset has {len(self._episodes)})")
        return self._episodes[i]

    def _parquet(self, key: tuple[int, int], path: Path) -> pq.ParquetFile:
        # Keep the last file open: consecutive episodes usually share it.
        if self._open is None or self._open[0] != key:
            if self._open is not None:
                self._open[1].close()
            self._open = (key, pq.ParquetFile(path))
        return self._open[1]

    def episode(self, i: int, columns: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Episode ``i`` as ``{feature: (n_frames, *shape)}`` arrays (scalars as ``(n,)``).

        Reads only the row groups of the episode's data file that hold its row range.
        """
        e = self._row(i)
        names = list(columns) if columns is not None else list(self.features)
        unknown = [c for c in names if c not in self.features]
        if unknown:
            raise PandoraError(f"{self.root}: unknown feature(s) {', '.join(unknown)}; "
                               f"features are: {', '.join(self.features)}")
        key = (e["data/chunk_index"], e["data/file_index"])
        pf = self._parquet(key, self.data_file(i))
        lo = e["dataset_from_index"] - self._file_start[key]
        hi = e["dataset_to_index"] - self._file_start[key]
        groups, first_row, row = [], None, 0
        for g in range(pf.metadata.num_row_groups):
            n = pf.metadata.row_group(g).num_rows
            if row < hi and row + n > lo:
                groups.append(g)
                first_row = row if first_row is None else first_row
            row += n
        table = pf.read_row_groups(groups, columns=names).slice(lo - first_row, hi - lo)
        return {n: _column_numpy(table.column(n), self.features[n]["shape"]) for n in names}

    def iter_episodes(self, columns: Sequence[str] | None = None
                      ) -> Iterator[dict[str, np.ndarray]]:
        """Yields every episode in order, one at a time."""
        for i in range(self.num_episodes):
            yield self.episode(i, columns)

    def windows(self, episode_indices: Iterable[int], horizon: int,
                columns: Sequence[str] | None = None, stride: int = 1
                ) -> Iterator[dict[str, np.ndarray]]:
        """Yields ``horizon``-frame windows (every ``stride`` frames) of the given episodes.

        Each window maps feature -> ``(horizon, *shape)`` plus ``episode`` and ``start`` (ints).
        """
        for i in episode_indices:
            ep = self.episode(i, columns)
            n = len(next(iter(ep.values())))
            for s in range(0, n - horizon + 1, stride):
                w: dict[str, Any] = {k: v[s:s + horizon] for k, v in ep.items()}
                w["episode"], w["start"] = i, s
                yield w

    def close(self) -> None:
        if self._open is not None:
            self._open[1].close()
            self._open = None


# --------------------------------------------------------------------------------------------
# validate / info


def _problem_list(items: Sequence[Any]) -> str:
    head = ", ".join(str(x) for x in items[:_MAX_LISTED])
    return head + (f", ... ({len(items)} in all)" if len(items) > _MAX_LISTED else "")


def _check_info(info: dict) -> list[str]:
    where = INFO_PATH
    problems = [f"{where}: missing field {k!r}" for k in _INFO_FIELDS if k not in info]
    version = info.get("codebase_version")
    if "codebase_version" in info and version != schema.CODEBASE_VERSION:
        problems.append(f"{where}: unknown codebase_version {version!r} "
                        f"(this reader knows {schema.CODEBASE_VERSION!r})")
    fps = info.get("fps")
    if "fps" in info and not (isinstance(fps, int | float) and fps > 0):
        problems.append(f"{where}: fps must be a positive number, got {fps!r}")
    features = info.get("features")
    if "features" in info and not isinstance(features, dict):
        return [*problems, f"{where}: features must be a mapping name -> {{dtype, shape}}"]
    for name, f in (features or {}).items():
        try:
            np.dtype(f["dtype"])
            shape = list(f["shape"])
            if not shape or not all(isinstance(d, int) and d > 0 for d in shape):
                raise ValueError
        except (KeyError, TypeError, ValueError):
            problems.append(f"{where}: feature {name!r} needs a numpy dtype and a shape of "
                            f"positive ints, got {f!r}")
    for name in ("timestamp", *_INDEX_COLUMNS):
        if features is not None and name not in features:
            problems.append(f"{where}: required feature {name!r} is missing")
    same_schema = (info.get("pandora") or {}).get("schema_version") == schema.SCHEMA_VERSION
    if same_schema and isinstance(features, dict):
        for name, f in schema.FEATURES.items():
            want = f.to_info()
            got = features.get(name)
            if got is None:
                problems.append(f"{where}: feature {name!r} of schema {schema.SCHEMA_VERSION} "
                                "is missing")
            elif got.get("dtype") != want["dtype"] or list(got.get("shape", [])) != want["shape"]:
                problems.append(f"{where}: feature {name!r} is {got.get('dtype')} "
                                f"{got.get('shape')}, schema {schema.SCHEMA_VERSION} says "
                                f"{want['dtype']} {want['shape']}")
    try:
        info.get("data_path", DATA_PATH).format(chunk_index=0, file_index=0)
    except (KeyError, IndexError, ValueError, AttributeError):
        problems.append(f"{where}: data_path {info.get('data_path')!r} is not a template with "
                        "{chunk_index} and {file_index}")
    return problems


def _read_meta(root: Path, problems: list[str]) -> tuple[dict | None, dict | None,
                                                          pa.Table | None, pa.Table | None]:
    loaded: list[Any] = []
    for rel in META_FILES:
        p = root / rel
        if not p.exists():
            problems.append(f"{rel}: missing")
            loaded.append(None)
            continue
        try:
            loaded.append(json.loads(p.read_text()) if rel.endswith(".json")
                          else pq.read_table(p))
        except (ValueError, OSError, pa.ArrowException) as e:
            problems.append(f"{rel}: unreadable ({type(e).__name__}: {e})")
            loaded.append(None)
    return loaded[0], loaded[1], loaded[2], loaded[3]


def _check_tasks(tasks: pa.Table, info: dict) -> tuple[list[str], dict[str, int]]:
    problems: list[str] = []
    if not {"task_index", "task"} <= set(tasks.column_names):
        return [f"{TASKS_PATH}: needs columns task_index and task"], {}
    idx = tasks.column("task_index").to_pylist()
    names = tasks.column("task").to_pylist()
    if idx != list(range(len(idx))):
        problems.append(f"{TASKS_PATH}: task_index is not 0..{len(idx) - 1}")
    if info.get("total_tasks") != len(idx):
        problems.append(f"{INFO_PATH}: total_tasks is {info.get('total_tasks')}, "
                        f"{TASKS_PATH} has {len(idx)}")
    return problems, dict(zip(names, idx, strict=True))


def _check_episodes(eps: pa.Table, info: dict, task_ids: dict[str, int]
                    ) -> tuple[list[str], list[dict]]:
    missing = [c for c in _EPISODE_COLUMNS if c not in eps.column_names]
    if missing:
        return [f"{EPISODES_PATH}: missing column(s) {', '.join(missing)}"], []
    rows = eps.to_pylist()
    problems: list[str] = []
    prev_to = 0
    for i, e in enumerate(rows):
        tag = f"{EPISODES_PATH}: episode row {i}"
        if e["episode_index"] != i:
            problems.append(f"{tag}: episode_index is {e['episode_index']}, expected {i}")
        if e["dataset_from_index"] != prev_to:
            problems.append(f"{tag}: dataset_from_index is {e['dataset_from_index']}, expected "
                            f"{prev_to} (end of the previous episode)")
        if e["dataset_to_index"] - e["dataset_from_index"] != e["length"] or e["length"] <= 0:
            problems.append(f"{tag}: length {e['length']} does not match range "
                            f"[{e['dataset_from_index']}, {e['dataset_to_index']})")
        unknown = [t for t in (e["tasks"] or []) if t not in task_ids]
        if task_ids and (unknown or not e["tasks"]):
            problems.append(f"{tag}: task(s) {unknown or e['tasks']} not in {TASKS_PATH}")
        prev_to = e["dataset_to_index"]
    if info.get("total_episodes") != len(rows):
        problems.append(f"{INFO_PATH}: total_episodes is {info.get('total_episodes')}, "
                        f"{EPISODES_PATH} has {len(rows)}")
    if info.get("total_frames") != prev_to:
        problems.append(f"{INFO_PATH}: total_frames is {info.get('total_frames')}, "
                        f"episodes cover {prev_to}")
    return problems, rows


def _check_file_schema(rel: str, table: pa.Table, features: dict[str, dict]) -> list[str]:
    problems = []
    cols = set(table.column_names)
    missing = [n for n in features if n not in cols]
    extra = sorted(cols - set(features))
    if missing:
        problems.append(f"{rel}: missing feature column(s) {', '.join(missing)}")
    if extra:
        problems.append(f"{rel}: column(s) not in {INFO_PATH} features: {', '.join(extra)}")
    for name, f in features.items():
        if name not in cols:
            continue
        got, want = table.schema.field(name).type, _arrow_type(f)
        if not _same_storage(got, want):
            problems.append(f"{rel}: feature {name!r} stored as {_describe(got)}, expected "
                            f"{_describe(want)} ({INFO_PATH}: dtype {f['dtype']}, shape "
                            f"{list(f['shape'])})")
    return problems


def _first_mismatch(got: np.ndarray, want: np.ndarray) -> int | None:
    bad = np.flatnonzero(got != want)
    return int(bad[0]) if len(bad) else None


def _check_file_rows(rel: str, data: dict[str, np.ndarray], eps: list[dict],
                     task_ids: dict[str, int], fps: float) -> list[str]:
    problems = []
    n = len(next(iter(data.values())))
    # Rows expected from the episodes' global ranges (a length/range clash is reported apart).
    sizes = [max(e["dataset_to_index"] - e["dataset_from_index"], 0) for e in eps]
    if n != sum(sizes):
        return [f"{rel}: has {n} rows, the ranges of its episodes "
                f"{_problem_list([e['episode_index'] for e in eps])} cover {sum(sizes)}"]
    want = {
        "episode_index": np.concatenate([np.full(k, e["episode_index"])
                                         for e, k in zip(eps, sizes, strict=True)]),
        "frame_index": np.concatenate([np.arange(k) for k in sizes]),
        "index": np.concatenate([np.arange(e["dataset_from_index"], e["dataset_from_index"] + k)
                                 for e, k in zip(eps, sizes, strict=True)]),
    }
    if task_ids:
        want["task_index"] = np.concatenate(
            [np.full(k, task_ids.get((e["tasks"] or [""])[0], -1))
             for e, k in zip(eps, sizes, strict=True)])
    for name, w in want.items():
        if name not in data:
            continue
        r = _first_mismatch(data[name], w)
        if r is not None:
            problems.append(f"{rel}: column {name!r} is discontinuous at row {r} "
                            f"(expected {int(w[r])}, found {int(data[name][r])})")
    if "timestamp" in data and "frame_index" in data:
        drift = np.abs(data["timestamp"].astype(np.float64) - data["frame_index"] / fps)
        if drift.max() > _TIMESTAMP_TOL_S:
            problems.append(f"{rel}: timestamp is not frame_index / fps at row "
                            f"{int(drift.argmax())} (off by {drift.max():.4f} s)")
    for name, arr in data.items():
        if np.issubdtype(arr.dtype, np.floating):
            bad_rows = ~np.isfinite(arr.reshape(n, -1)).all(axis=1)
            if bad_rows.any():
                problems.append(f"{rel}: feature {name!r} has NaN/inf in {int(bad_rows.sum())} "
                                f"row(s), first at row {int(np.flatnonzero(bad_rows)[0])}")
    return problems


def _check_stats(stats: dict, recomputed: _RunningStats, features: dict[str, dict],
                 total_frames: int) -> list[str]:
    problems = []
    got_all = recomputed.result()
    for name in recomputed.count:
        if name not in stats:
            problems.append(f"{STATS_PATH}: feature {name!r} has no stats")
            continue
        s, want = stats[name], got_all[name]
        shape = tuple(features[name]["shape"])
        for key in _STAT_KEYS:
            if key not in s:
                problems.append(f"{STATS_PATH}: feature {name!r} lacks {key!r}")
                continue
            arr = np.asarray(s[key], dtype=np.float64)
            if arr.shape != shape:
                problems.append(f"{STATS_PATH}: feature {name!r} {key} has shape "
                                f"{list(arr.shape)}, the feature is {list(shape)}")
                continue
            ok = np.isclose(arr, want[key], rtol=_STATS_RTOL, atol=_STATS_ATOL)
            if not ok.all():
                k = int(np.flatnonzero(~ok.reshape(-1))[0])
                problems.append(f"{STATS_PATH}: feature {name!r} {key} disagrees with the data at "
                                f"element {k} ({arr.reshape(-1)[k]:.6g} vs recomputed "
                                f"{want[key].reshape(-1)[k]:.6g})")
        count = np.asarray(s.get("count", [-1])).reshape(-1)
        if len(count) != 1 or int(count[0]) != total_frames:
            problems.append(f"{STATS_PATH}: feature {name!r} count is {count.tolist()}, "
                            f"the data has {total_frames} frames")
    return problems


def validate(root: Path | str) -> list[str]:
    """Checks a shards folder; returns one line per problem (empty when valid).

    Checks: meta files present and readable; info.json fields, codebase_version, features (and
    against the schema when the schema version matches); tasks; episode ranges contiguous and
    consistent with lengths and totals; every data file present, referenced, typed as info.json
    says; per row episode_index/frame_index/index/task_index continuity and timestamps; no
    NaN/inf; stats.json equal (within tolerance) to stats recomputed from the data, streaming
    one data file at a time.
    """
    root = Path(root)
    if not root.is_dir():
        return [f"{root}: not a folder"]
    problems: list[str] = []
    info, stats, tasks, eps = _read_meta(root, problems)
    if info is None:
        return problems
    problems += _check_info(info)
    features = info.get("features")
    fps = info.get("fps")
    if not isinstance(features, dict) or not isinstance(fps, int | float) or fps <= 0:
        return problems
    task_ids: dict[str, int] = {}
    if tasks is not None:
        p, task_ids = _check_tasks(tasks, info)
        problems += p
    if eps is None:
        return problems
    p, rows = _check_episodes(eps, info, task_ids)
    problems += p
    if not rows:
        return problems

    template = info.get("data_path", DATA_PATH)
    by_file: dict[str, list[dict]] = {}
    for e in rows:
        try:
            rel = template.format(chunk_index=e["data/chunk_index"],
                                  file_index=e["data/file_index"])
        except (KeyError, IndexError, ValueError, AttributeError):
            return problems
        by_file.setdefault(rel, []).append(e)
    on_disk = {str(p.relative_to(root)) for p in (root / "data").rglob("*.parquet")
               if not p.name.startswith(".tmp-")} if (root / "data").is_dir() else set()
    for rel in sorted(on_disk - set(by_file)):
        problems.append(f"{rel}: data file not referenced by {EPISODES_PATH}")

    try:
        recomputed = _RunningStats(_stats_shapes(features))
    except (KeyError, TypeError, ValueError):
        return problems
    stats_ok, total_rows = True, 0
    for rel, file_eps in by_file.items():
        path = root / rel
        if not path.exists():
            problems.append(f"{rel}: missing (episodes "
                            f"{_problem_list([e['episode_index'] for e in file_eps])} are in it)")
            stats_ok = False
            continue
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as e:
            problems.append(f"{rel}: unreadable ({type(e).__name__}: {e})")
            stats_ok = False
            continue
        schema_problems = _check_file_schema(rel, table, features)
        problems += schema_problems
        total_rows += table.num_rows
        usable = [n for n in table.column_names if n in features
                  and _same_storage(table.schema.field(n).type, _arrow_type(features[n]))]
        data = {n: _column_numpy(table.column(n), features[n]["shape"]) for n in usable}
        if not data:
            stats_ok = False
            continue
        problems += _check_file_rows(rel, data, file_eps, task_ids, float(fps))
        finite = all(np.isfinite(v).all() for v in data.values()
                     if np.issubdtype(v.dtype, np.floating))
        if schema_problems or not finite or any(n not in data for n in recomputed.count):
            stats_ok = False
        else:
            recomputed.update(data)
    if total_rows != info.get("total_frames"):
        problems.append(f"{INFO_PATH}: total_frames is {info.get('total_frames')}, the data "
                        f"files hold {total_rows} rows")
    if stats is not None and stats_ok:
        problems += _check_stats(stats, recomputed, features, total_rows)
    elif stats is not None:
        problems.append(f"{STATS_PATH}: not checked, fix the data file problems first")
    return problems


def info(root: Path | str) -> dict:
    """Summary of a shards folder: songs (id, frames, duration_s), totals, features."""
    r = ShardReader(root)
    songs = []
    for i in range(r.num_episodes):
        m = r.episode_meta(i)
        songs.append({"id": m["song_id"], "episode_index": i, "frames": m["length"],
                      "duration_s": round(m["length"] / r.fps, 3), "task": m["tasks"][0]})
    data_files = sorted({str(r.data_file(i).relative_to(r.root)) for i in range(r.num_episodes)})
    size = sum((r.root / p).stat().st_size for p in data_files if (r.root / p).exists())
    out = {
        "path": str(r.root),
        "codebase_version": r.info["codebase_version"],
        "schema_version": (r.info.get("pandora") or {}).get("schema_version"),
        "fps": r.fps,
        "episodes": r.num_episodes,
        "total_frames": r.num_frames,
        "duration_s": round(r.num_frames / r.fps, 3),
        "tasks": r.info.get("total_tasks"),
        "data_files": len(data_files),
        "data_bytes": size,
        "songs": songs,
        "features": [{"name": n, "dtype": f["dtype"], "shape": list(f["shape"])}
                     for n, f in r.features.items()],
    }
    r.close()
    return out
