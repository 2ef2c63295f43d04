"""Checks a shards folder against the layout and the schema (validate), and summarises it (info).

validate streams one data file at a time and recomputes the statistics, so it holds at most one
data file in memory. Its checks are the ones LeRobot's loader depends on (types as info.json
says, contiguous episode ranges, tasks as the pandas index, stats shaped like the features,
splits as contiguous episode ranges) plus PANDORA's own (schema, song-level splits, no absolute
paths, NaN-free data).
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
from pandora_data.dataset import layout, splits
from pandora_data.dataset.layout import EPISODES_PATH, INFO_PATH, STATS_PATH, TASKS_PATH
from pandora_data.dataset.reader import ShardReader
from pandora_data.dataset.stats import STAT_KEYS, RunningStats
from pandora_data.dataset.writer import absolute_paths, stats_shapes
from pandora_data.errors import PandoraError

_STATS_RTOL = 1e-4  # stats.json vs recomputed stats (both accumulated in float64)
_STATS_ATOL = 1e-5
_TIMESTAMP_TOL_S = 1e-3  # timestamp vs frame_index / fps; float32 keeps ~0.25 ms at one hour
_MAX_LISTED = 5  # problem lines quote at most this many offending items


def _problem_list(items: Sequence[Any]) -> str:
    head = ", ".join(str(x) for x in items[:_MAX_LISTED])
    return head + (f", ... ({len(items)} in all)" if len(items) > _MAX_LISTED else "")


def _check_info(info: dict) -> list[str]:
    where = INFO_PATH
    problems = [f"{where}: missing field {k!r}" for k in layout.INFO_FIELDS if k not in info]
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
    for name in ("timestamp", *layout.INDEX_COLUMNS):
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
            elif got.get("names") != want["names"]:
                problems.append(f"{where}: feature {name!r} names differ from schema "
                                f"{schema.SCHEMA_VERSION}'s; rebuild the shards")
    try:
        info.get("data_path", layout.DATA_PATH).format(chunk_index=0, file_index=0)
    except (KeyError, IndexError, ValueError, AttributeError):
        problems.append(f"{where}: data_path {info.get('data_path')!r} is not a template with "
                        "{chunk_index} and {file_index}")
    return problems


def _read_meta(root: Path, problems: list[str]) -> tuple[dict | None, dict | None,
                                                          pa.Table | None, pa.Table | None]:
    loaded: list[Any] = []
    for rel in layout.META_FILES:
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
    pandas_meta = json.loads((tasks.schema.metadata or {}).get(b"pandas", b"{}"))
    if pandas_meta.get("index_columns") != ["task"]:
        problems.append(f"{TASKS_PATH}: the task string is not the pandas index (LeRobot reads "
                        "tasks.iloc[i].name); rebuild the shards")
    if info.get("total_tasks") != len(idx):
        problems.append(f"{INFO_PATH}: total_tasks is {info.get('total_tasks')}, "
                        f"{TASKS_PATH} has {len(idx)}")
    return problems, dict(zip(names, idx, strict=True))


def _check_episodes(eps: pa.Table, info: dict, task_ids: dict[str, int]
                    ) -> tuple[list[str], list[dict]]:
    missing = [c for c in layout.EPISODE_COLUMNS if c not in eps.column_names]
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
        want_split = splits.split_of(e["song_id"] or "")
        if e["split"] != want_split:
            problems.append(f"{tag}: song {e['song_id']!r} is in split {e['split']!r}, its id "
                            f"puts it in {want_split!r}")
        meta = e.get("meta")
        try:
            found = absolute_paths(json.loads(meta)) if meta else []
        except ValueError:
            found = ["(not JSON)"]
        found = [f"meta.{k}" for k in found] + absolute_paths(
            {k: v for k, v in e.items() if k != "meta"})
        if found:
            problems.append(f"{tag}: absolute path(s) in {', '.join(found)}")
        prev_to = e["dataset_to_index"]
    problems += _check_splits(info, [e["split"] for e in rows])
    if info.get("total_episodes") != len(rows):
        problems.append(f"{INFO_PATH}: total_episodes is {info.get('total_episodes')}, "
                        f"{EPISODES_PATH} has {len(rows)}")
    if info.get("total_frames") != prev_to:
        problems.append(f"{INFO_PATH}: total_frames is {info.get('total_frames')}, "
                        f"episodes cover {prev_to}")
    return problems, rows


def _check_splits(info: dict, episode_splits: list[str]) -> list[str]:
    """info.json ``splits`` are the contiguous episode ranges of the episodes' splits."""
    got = info.get("splits")
    try:
        want = splits.ranges(episode_splits)
    except PandoraError as e:  # episodes not grouped by split
        return [f"{EPISODES_PATH}: {e}"]
    if got != want:
        return [f"{INFO_PATH}: splits are {got}, the episodes' splits give {want}"]
    return []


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
        got, want = table.schema.field(name).type, layout.arrow_type(f)
        if not layout.same_storage(got, want):
            problems.append(f"{rel}: feature {name!r} stored as {layout.describe(got)}, expected "
                            f"{layout.describe(want)} ({INFO_PATH}: dtype {f['dtype']}, shape "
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


def _check_stats(stats: dict, recomputed: RunningStats, features: dict[str, dict],
                 total_frames: int) -> list[str]:
    problems = []
    got_all = recomputed.result()
    for name in recomputed.count:
        if name not in stats:
            problems.append(f"{STATS_PATH}: feature {name!r} has no stats")
            continue
        s, want = stats[name], got_all[name]
        shape = layout.feature_shape(features[name])
        for key in STAT_KEYS:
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
    one data file at a time; names as the schema's; tasks as the pandas index; each episode's
    split that of its song id and info.json ``splits`` their contiguous ranges; no absolute path
    in the episodes table.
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

    template = info.get("data_path", layout.DATA_PATH)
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
        recomputed = RunningStats(stats_shapes(features))
    except (KeyError, TypeError, ValueError):
        return problems
    p, stats_ok, total_rows = _check_data_files(root, by_file, features, task_ids, float(fps),
                                                recomputed)
    problems += p
    if total_rows != info.get("total_frames"):
        problems.append(f"{INFO_PATH}: total_frames is {info.get('total_frames')}, the data "
                        f"files hold {total_rows} rows")
    if stats is not None and stats_ok:
        problems += _check_stats(stats, recomputed, features, total_rows)
    elif stats is not None:
        problems.append(f"{STATS_PATH}: not checked, fix the data file problems first")
    return problems


def _check_data_files(root: Path, by_file: dict[str, list[dict]], features: dict,
                      task_ids: dict[str, int], fps: float, recomputed: RunningStats
                      ) -> tuple[list[str], bool, int]:
    """Reads each data file once: its schema, its rows, and (episode by episode) the stats.

    Returns:
        (problems, whether ``recomputed`` saw every row so the stats can be compared, rows read).
    """
    problems: list[str] = []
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
                  and layout.same_storage(table.schema.field(n).type, layout.arrow_type(features[n]))]
        data = {n: layout.column_numpy(table.column(n), features[n]["shape"]) for n in usable}
        if not data:
            stats_ok = False
            continue
        problems += _check_file_rows(rel, data, file_eps, task_ids, fps)
        finite = all(np.isfinite(v).all() for v in data.values()
                     if np.issubdtype(v.dtype, np.floating))
        if schema_problems or not finite or any(n not in data for n in recomputed.count):
            stats_ok = False
        else:
            # Episode by episode, as the writer adds them (quantiles are per episode).
            start = 0
            for e in file_eps:
                k = e["dataset_to_index"] - e["dataset_from_index"]
                recomputed.update({n: data[n][start:start + k] for n in recomputed.count})
                start += k
    return problems, stats_ok, total_rows


def info(root: Path | str) -> dict:
    """Summary of a shards folder: songs (id, frames, duration_s, split), totals, features."""
    r = ShardReader(root)
    songs = []
    for i in range(r.num_episodes):
        m = r.episode_meta(i)
        songs.append({"id": m["song_id"], "episode_index": i, "frames": m["length"],
                      "duration_s": round(m["length"] / r.fps, 3), "task": m["tasks"][0],
                      "split": m.get("split"),
                      # The retarget stage's replay figures (P/R/F1, onset F1, coverage) and
                      # where the goal's key-down time went.
                      **{k: ((m.get("meta") or {}).get("episode") or {}).get(k)
                         for k in ("replay", "nominal_replay", "coverage_causes")}})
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
        "splits": r.info.get("splits"),
        "data_files": len(data_files),
        "data_bytes": size,
        "songs": songs,
        "features": [{"name": n, "dtype": f["dtype"], "shape": list(f["shape"])}
                     for n, f in r.features.items()],
    }
    r.close()
    return out
