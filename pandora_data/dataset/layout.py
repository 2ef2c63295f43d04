"""The on-disk format of a shards folder: paths, Arrow storage of features, meta table schemas.

This module is the single owner of how PANDORA episodes are laid out as a LeRobot v3.0 dataset;
the writer, reader and validator only call it. Layout (``codebase_version`` v3.0)::

    meta/info.json                            fps, features (dtype/shape/names), totals, splits
    meta/stats.json                           per feature: mean/std/min/max/q01..q99 + count
    meta/tasks.parquet                        task_index int64; task string (the pandas index)
    meta/episodes/chunk-000/file-000.parquet  one row per episode: data file, global row range
    data/chunk-XXX/file-YYY.parquet           frames of many episodes, a new file once the cap is hit

Feature storage in the data files (what LeRobot's ``get_hf_features_from_features`` builds from
info.json): ``shape == [1]`` -> a plain column (``datasets.Value``); a 1-D feature -> a
fixed-size list (``datasets.List(length=n)``); a 2-D feature such as ``observation.goal``
(11, 89) -> a fixed-size list of fixed-size lists, row-major, which ``datasets`` casts to the
``datasets.Array2D`` LeRobot asks for (plain pyarrow/pandas readers see nested lists). The
per-frame shape is in the Arrow type itself, so the files need no private metadata.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pandora_data import schema

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
META_FILES = (INFO_PATH, STATS_PATH, TASKS_PATH, EPISODES_PATH)
ROBOT_TYPE = "shadow_hands_robopianist"
# Episode meta key (meta/episodes "meta" JSON) through which a policy env finds the song's MIDI.
ALIGNED_MIDI_B64_KEY = "aligned_midi_b64"  # base64 of the work dir's aligned.mid (episode time)

COMPRESSION = "zstd"
COMPRESSION_LEVEL = 3  # fixed so that the bytes of a file depend only on its content
BYTES_PER_MB = 1 << 20
_PANDAS_KEY = b"pandas"  # schema metadata key that pandas reads its index from
INDEX_COLUMNS = ("episode_index", "frame_index", "index", "task_index")
INFO_FIELDS = ("codebase_version", "robot_type", "fps", "features", "total_episodes",
               "total_frames", "total_tasks", "chunks_size", "data_files_size_in_mb",
               "data_path", "splits")
EPISODE_COLUMNS = ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                   "dataset_from_index", "dataset_to_index", "song_id", "split")
EPISODES_SCHEMA = pa.schema([
    ("episode_index", pa.int64()), ("tasks", pa.list_(pa.string())), ("length", pa.int64()),
    ("data/chunk_index", pa.int64()), ("data/file_index", pa.int64()),
    ("dataset_from_index", pa.int64()), ("dataset_to_index", pa.int64()),
    ("meta/episodes/chunk_index", pa.int64()), ("meta/episodes/file_index", pa.int64()),
    ("song_id", pa.string()), ("split", pa.string()), ("source", pa.string()),
    ("license", pa.string()), ("meta", pa.string()),
])


def info_features() -> dict[str, dict]:
    """meta/info.json ``features`` of the current schema."""
    return {name: f.to_info() for name, f in schema.FEATURES.items()}


def feature_shape(feature: dict) -> tuple[int, ...]:
    """Per-frame array shape of an info.json feature: () for ``shape == [1]``."""
    shape = tuple(int(d) for d in feature["shape"])
    return () if shape == (1,) else shape


def arrow_type(feature: dict) -> pa.DataType:
    """Storage type of a feature given its info.json dict (dtype, shape): nested fixed lists."""
    t = pa.from_numpy_dtype(np.dtype(feature["dtype"]))
    for d in reversed(feature_shape(feature)):
        t = pa.list_(t, d)
    return t


def same_storage(got: pa.DataType, want: pa.DataType) -> bool:
    """Equal storage types, ignoring list item field names (writers differ on them)."""
    if pa.types.is_fixed_size_list(got) and pa.types.is_fixed_size_list(want):
        return got.list_size == want.list_size and same_storage(got.value_type, want.value_type)
    return got == want


def describe(t: pa.DataType) -> str:
    """A storage type in words, e.g. ``float32 x11 x89``."""
    dims = []
    while pa.types.is_fixed_size_list(t):
        dims.append(t.list_size)
        t = t.value_type
    try:
        name = np.dtype(t.to_pandas_dtype()).name
    except (NotImplementedError, TypeError):
        name = str(t)
    return name + "".join(f" x{d}" for d in dims)


def arrow_schema(features: dict[str, dict]) -> pa.Schema:
    """Data file schema: one non-null column per feature, in info.json order."""
    return pa.schema([pa.field(n, arrow_type(f), nullable=False) for n, f in features.items()])


def to_arrow(columns: dict[str, np.ndarray], schema_: pa.Schema) -> pa.Table:
    """Per-frame arrays ``(n, *shape)`` as a table of ``schema_`` (nested fixed-size lists)."""
    arrays = []
    for fld in schema_:
        arr = np.ascontiguousarray(columns[fld.name])
        t, sizes = fld.type, []
        while pa.types.is_fixed_size_list(t):
            sizes.append(t.list_size)
            t = t.value_type
        out: pa.Array = pa.array(arr.reshape(-1), type=t)
        for size in reversed(sizes):
            out = pa.FixedSizeListArray.from_arrays(out, size)
        arrays.append(out)
    return pa.Table.from_arrays(arrays, schema=schema_)


def column_numpy(col: pa.ChunkedArray | pa.Array, shape: Sequence[int]) -> np.ndarray:
    """A stored column as ``(n, *shape)`` (list columns) or ``(n,)`` (scalar columns)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    n = len(col)
    if not pa.types.is_fixed_size_list(col.type):
        return col.to_numpy(zero_copy_only=False)
    while pa.types.is_fixed_size_list(col.type):
        col = col.flatten()
    shape = tuple(shape)
    return col.to_numpy(zero_copy_only=False).reshape(n, *(() if shape == (1,) else shape))


def write_small_parquet(table: pa.Table, path: Path) -> None:
    """A meta table, compressed with the fixed codec and level (deterministic bytes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression=COMPRESSION, compression_level=COMPRESSION_LEVEL)


def tasks_table(tasks: Sequence[str]) -> pa.Table:
    """meta/tasks.parquet: ``task_index`` 0..n-1 and ``task``, the task string.

    LeRobot reads this file with pandas and takes a task's string from the row's index
    (``tasks.iloc[i].name``), so the pandas metadata makes ``task`` the index, as LeRobot's own
    writer does; pyarrow readers still see two plain columns.
    """
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pandora"},  # no version: the bytes depend on the content only
        "pandas_version": "2.0.0",
    }
    sch = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                    metadata={_PANDAS_KEY: json.dumps(pandas_meta).encode()})
    return pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                     "task": pa.array(list(tasks), pa.string())}, schema=sch)


def data_path(info: dict[str, Any], chunk_index: int, file_index: int) -> str:
    """Relative path of one data file, from info.json's template."""
    return info.get("data_path", DATA_PATH).format(chunk_index=chunk_index, file_index=file_index)
