"""Shard store: schema round-trip, multi-file writer/reader, determinism, validate, build."""

from __future__ import annotations

import base64
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pandora_data import schema, shards
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.schema import EpisodeMeta
from pandora_data.tables import write_table
from pandora_data.workdir import SongDir

LENGTHS = (30, 45, 20, 50, 35)


def make_episode(n: int, seed: int) -> dict[str, np.ndarray]:
    """A synthetic episode in the schema, random but reproducible."""
    rng = np.random.default_rng(seed)
    ep = schema.empty_episode(n)
    for name in schema.DATA_FEATURES:
        f = schema.FEATURES[name]
        ep[name] = rng.standard_normal((n, *f.shape)).astype(f.dtype)
    ep["observation.fingering"] = (rng.random((n, schema.NUM_FINGERS)) < 0.3).astype(np.float32)
    return ep


def episodes(lengths=LENGTHS, tasks=None):
    out = []
    for i, n in enumerate(lengths):
        task = tasks[i] if tasks else ""
        meta = EpisodeMeta(song_id=f"song-{i}", task=task, source=f"src {i}", license="CC-BY",
                           extra={"z": 1, "a": [i, 2.5]})
        out.append((make_episode(n, seed=i), meta))
    return out


@pytest.fixture(scope="module")
def eps():
    return episodes()


@pytest.fixture(scope="module")
def multi(tmp_path_factory, eps) -> Path:
    """Five episodes over several files (about two episodes per file, two files per chunk)."""
    base = tmp_path_factory.mktemp("multi")
    single = shards.write_dataset(eps, base / "single")
    cap = int(1.5 * single["data_bytes"] / len(eps))
    out = base / "shards"
    shards.write_dataset(eps, out, max_file_bytes=cap, chunk_size=2)
    return out


def test_schema_round_trip(tmp_path, eps):
    cols, meta = eps[0]
    out = tmp_path / "ds"
    summary = shards.write_dataset([(cols, meta)], out)
    assert summary["episodes"] == 1 and summary["frames"] == len(cols["frame_index"])
    info = json.loads((out / shards.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == schema.CONTROL_RATE_HZ
    assert info["pandora"]["schema_version"] == schema.SCHEMA_VERSION
    assert info["features"] == {n: f.to_info() for n, f in schema.FEATURES.items()}
    r = shards.ShardReader(out)
    back = r.episode(0)
    assert set(back) == set(schema.FEATURES)
    for name in schema.EPISODE_COLUMNS:
        assert back[name].dtype == np.dtype(schema.FEATURES[name].dtype), name
        assert back[name].shape == cols[name].shape, name
        np.testing.assert_array_equal(back[name], cols[name])
    assert back["episode_index"].tolist() == [0] * len(back["index"])
    assert back["index"].tolist() == list(range(len(back["index"])))
    # 2-D features are nested lists (LeRobot's Array2D), 1-D fixed lists, scalars plain columns.
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    goal = table.schema.field("observation.goal").type
    assert pa.types.is_fixed_size_list(goal) and goal.list_size == schema.N_STEPS_LOOKAHEAD + 1
    assert goal.value_type.list_size == schema.GOAL_DIM
    assert goal.value_type.value_type == pa.float32()
    row = table.column("observation.fingertips")[3].as_py()
    assert len(row) == schema.NUM_FINGERS and all(len(xyz) == 3 for xyz in row)
    np.testing.assert_array_equal(np.array(row, np.float32), cols["observation.fingertips"][3])
    assert table.schema.field("action").type == pa.list_(pa.float32(), schema.ACTION_DIM)
    assert table.schema.field("timestamp").type == pa.float32()
    assert shards.validate(out) == []


def test_writer_reader_many_files(multi, eps):
    r = shards.ShardReader(multi)
    assert r.num_episodes == len(LENGTHS) and r.num_frames == sum(LENGTHS)
    files = [r.data_file(i) for i in range(r.num_episodes)]
    assert len(set(files)) >= 2, "expected several data files"
    assert len(set(files)) < len(files), "expected a file holding several episodes"
    assert any("chunk-001" in str(f) for f in files), "chunk_size=2 should open a second chunk"
    assert r.song_ids() == [m.song_id for _, m in eps]
    start = 0
    for i, ((cols, meta), got) in enumerate(zip(eps, r.iter_episodes(), strict=True)):
        n = len(cols["frame_index"])
        for name in schema.EPISODE_COLUMNS:
            np.testing.assert_array_equal(got[name], cols[name], err_msg=f"{i} {name}")
        assert got["index"].tolist() == list(range(start, start + n))
        m = r.episode_meta(i)
        assert (m["length"], m["dataset_from_index"], m["dataset_to_index"]) == (n, start, start + n)
        assert m["song_id"] == meta.song_id and m["source"] == meta.source
        assert m["license"] == "CC-BY" and m["meta"] == meta.extra
        assert m["tasks"] == [meta.song_id]
        start += n
    # Stats match numpy over the whole (small) dataset, per element, shaped like the feature.
    for name in ("observation.state", "observation.goal", "action"):
        allv = np.concatenate([c[name] for c, _ in eps]).astype(np.float64)
        s = r.stats[name]
        assert s["mean"].shape == schema.FEATURES[name].shape
        np.testing.assert_allclose(s["mean"], allv.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(s["std"], allv.std(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(s["min"], allv.min(0).astype(np.float32))
        np.testing.assert_array_equal(s["max"], allv.max(0).astype(np.float32))
        assert s["count"] == sum(LENGTHS)
    assert "timestamp" not in r.stats  # index features carry no stats (schema stats=False)
    # Quantiles as LeRobot aggregates them: per-episode quantiles weighted by episode length.
    q = sum(len(c["action"]) * np.quantile(c["action"].astype(np.float64), 0.9, axis=0)
            for c, _ in eps) / sum(LENGTHS)
    np.testing.assert_allclose(r.stats["action"]["q90"], q, rtol=1e-5, atol=1e-6)
    assert r.stats["observation.goal"]["q01"].shape == schema.FEATURES["observation.goal"].shape
    wins = list(r.windows([1, 2], horizon=16, columns=["action"], stride=4))
    assert len(wins) == len(range(0, 45 - 15, 4)) + len(range(0, 20 - 15, 4))
    np.testing.assert_array_equal(wins[0]["action"], eps[1][0]["action"][:16])
    assert shards.validate(multi) == []


def test_episode_reads_only_its_file(tmp_path, multi, eps):
    copy = tmp_path / "copy"
    shutil.copytree(multi, copy)
    r = shards.ShardReader(copy)
    keep = r.data_file(3)
    for p in (copy / "data").rglob("*.parquet"):
        if p != keep:
            p.unlink()
    np.testing.assert_array_equal(r.episode(3, ["action"])["action"], eps[3][0]["action"])


def test_deterministic_bytes(tmp_path, eps):
    a = shards.write_dataset(eps, tmp_path / "a", max_file_bytes=150_000)
    b = shards.write_dataset(eps, tmp_path / "b", max_file_bytes=150_000)
    assert a["data_files"] == b["data_files"] and len(a["data_files"]) > 1
    for rel in [*a["data_files"], *shards.META_FILES]:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_tasks_and_info(tmp_path):
    out = tmp_path / "ds"
    shards.write_dataset(episodes((10, 12, 8), tasks=["play twinkle", "", "play twinkle"]), out)
    tasks = pq.read_table(out / shards.TASKS_PATH).to_pylist()
    assert tasks == [{"task_index": 0, "task": "play twinkle"},
                     {"task_index": 1, "task": "song-1"}]
    r = shards.ShardReader(out)
    assert [int(r.episode(i, ["task_index"])["task_index"][0]) for i in range(3)] == [0, 1, 0]
    d = shards.info(out)
    assert d["episodes"] == 3 and d["total_frames"] == 30
    assert d["duration_s"] == pytest.approx(30 / schema.CONTROL_RATE_HZ)
    assert [s["id"] for s in d["songs"]] == ["song-0", "song-1", "song-2"]
    assert [s["frames"] for s in d["songs"]] == [10, 12, 8]
    feats = {f["name"]: f for f in d["features"]}
    assert feats["observation.goal"]["shape"] == [11, 89]


# ------------------------------------------------------------------------------------------
# validate catches each corruption (applied to a copy)


def _rewrite_data(root: Path, fn: Callable[[pa.Table], pa.Table]) -> None:
    p = root / "data/chunk-000/file-000.parquet"
    pq.write_table(fn(pq.read_table(p)), p)


def _set_column(table: pa.Table, name: str, arr: pa.Array) -> pa.Table:
    return table.set_column(table.column_names.index(name), name, arr)


def _broken_index(t: pa.Table) -> pa.Table:
    idx = t.column("index").to_numpy().copy()
    idx[7] += 1
    return _set_column(t, "index", pa.array(idx))


def _broken_frame_index(t: pa.Table) -> pa.Table:
    fi = t.column("frame_index").to_numpy().copy()
    fi[3] = 99
    return _set_column(t, "frame_index", pa.array(fi))


def _nan(t: pa.Table) -> pa.Table:
    col = t.column("observation.state").combine_chunks()
    flat = col.flatten().to_numpy().copy()
    flat[5] = np.nan
    return _set_column(t, "observation.state",
                       pa.FixedSizeListArray.from_arrays(pa.array(flat), col.type.list_size))


def _inf_goal(t: pa.Table) -> pa.Table:
    col = t.column("observation.goal").combine_chunks()
    flat = col.flatten().flatten().to_numpy().copy()
    flat[-1] = np.inf
    rows = pa.FixedSizeListArray.from_arrays(pa.array(flat), col.type.value_type.list_size)
    return _set_column(t, "observation.goal",
                       pa.FixedSizeListArray.from_arrays(rows, col.type.list_size))


def _flat_goal(t: pa.Table) -> pa.Table:
    """The goal stored flattened (979 floats per row), as shards before LeRobot's Array2D."""
    col = t.column("observation.goal").combine_chunks()
    flat = col.flatten().flatten()
    return _set_column(t, "observation.goal",
                       pa.FixedSizeListArray.from_arrays(flat, len(flat) // len(col)))


def _tasks_without_index(root: Path) -> None:
    p = root / shards.TASKS_PATH
    t = pq.read_table(p)
    pq.write_table(t.replace_schema_metadata(None), p)


def _absolute_midi(root: Path) -> None:
    p = root / shards.EPISODES_PATH
    t = pq.read_table(p)
    meta = [json.dumps({**json.loads(m), "midi_path": "/home/me/work/song/aligned.mid"})
            for m in t.column("meta").to_pylist()]
    pq.write_table(_set_column(t, "meta", pa.array(meta)), p)


def _wrong_width(t: pa.Table) -> pa.Table:
    n = t.num_rows
    flat = np.zeros(n * (schema.STATE_DIM - 1), np.float32)
    return _set_column(t, "observation.state",
                       pa.FixedSizeListArray.from_arrays(pa.array(flat), schema.STATE_DIM - 1))


def _edit_json(rel: str, fn: Callable[[dict], None]) -> Callable[[Path], None]:
    def apply(root: Path) -> None:
        p = root / rel
        d = json.loads(p.read_text())
        fn(d)
        p.write_text(json.dumps(d))
    return apply


def _edit_episodes(col: str, row: int, delta: int) -> Callable[[Path], None]:
    def apply(root: Path) -> None:
        p = root / shards.EPISODES_PATH
        t = pq.read_table(p)
        v = t.column(col).to_numpy().copy()
        v[row] += delta
        pq.write_table(_set_column(t, col, pa.array(v)), p)
    return apply


def _delete(rel: str) -> Callable[[Path], None]:
    return lambda root: (root / rel).unlink()


def _delete_second_data_file(root: Path) -> None:
    files = sorted((root / "data").rglob("*.parquet"))
    files[1].unlink()


def _add_stray_data_file(root: Path) -> None:
    shutil.copy(root / "data/chunk-000/file-000.parquet", root / "data/chunk-000/file-099.parquet")


def _stats_mean(d: dict) -> None:
    d["action"]["mean"][0] += 0.5


def _stats_shape(d: dict) -> None:
    d["observation.state"]["std"] = d["observation.state"]["std"][:-1]


CORRUPTIONS = {
    "missing info": (_delete(shards.INFO_PATH), "meta/info.json: missing"),
    "missing stats": (_delete(shards.STATS_PATH), "meta/stats.json: missing"),
    "missing tasks": (_delete(shards.TASKS_PATH), "meta/tasks.parquet: missing"),
    "missing episodes": (_delete(shards.EPISODES_PATH), "meta/episodes"),
    "deleted data file": (_delete_second_data_file, "missing (episodes"),
    "stray data file": (_add_stray_data_file, "not referenced"),
    "broken index": (lambda r: _rewrite_data(r, _broken_index), "'index' is discontinuous"),
    "broken frame_index": (lambda r: _rewrite_data(r, _broken_frame_index), "'frame_index'"),
    "NaN": (lambda r: _rewrite_data(r, _nan), "'observation.state' has NaN/inf"),
    "inf": (lambda r: _rewrite_data(r, _inf_goal), "'observation.goal' has NaN/inf"),
    "goal flattened": (lambda r: _rewrite_data(r, _flat_goal),
                       "'observation.goal' stored as float32 x979, expected float32 x11 x89"),
    "names missing": (_edit_json(shards.INFO_PATH, lambda d: d["features"]["action"]
                                 .update(names=None)), "'action' names differ"),
    "tasks not indexed": (_tasks_without_index, "not the pandas index"),
    "absolute path": (_absolute_midi, "absolute path(s) in meta.midi_path"),
    "splits wrong": (_edit_json(shards.INFO_PATH, lambda d: d.update(splits={"train": "0:2"})),
                     "the episodes' splits give"),
    "wrong shape in data": (lambda r: _rewrite_data(r, _wrong_width),
                            "'observation.state' stored as"),
    "wrong shape in info": (_edit_json(shards.INFO_PATH, lambda d: d["features"]["action"]
                                       .update(shape=[44])), "'action'"),
    "wrong dtype in info": (_edit_json(shards.INFO_PATH, lambda d: d["features"]["index"]
                                       .update(dtype="int32")), "'index'"),
    "stats tampered": (_edit_json(shards.STATS_PATH, _stats_mean), "'action' mean disagrees"),
    "stats wrong shape": (_edit_json(shards.STATS_PATH, _stats_shape), "std has shape"),
    "stats count": (_edit_json(shards.STATS_PATH,
                               lambda d: d["action"].update(count=[1])), "count"),
    "total_frames wrong": (_edit_json(shards.INFO_PATH,
                                      lambda d: d.update(total_frames=d["total_frames"] + 1)),
                           "total_frames"),
    "total_episodes wrong": (_edit_json(shards.INFO_PATH, lambda d: d.update(total_episodes=9)),
                             "total_episodes"),
    "total_tasks wrong": (_edit_json(shards.INFO_PATH, lambda d: d.update(total_tasks=0)),
                          "total_tasks"),
    "info field missing": (_edit_json(shards.INFO_PATH, lambda d: d.pop("fps")), "'fps'"),
    "unknown codebase_version": (_edit_json(shards.INFO_PATH,
                                            lambda d: d.update(codebase_version="v2.1")),
                                 "unknown codebase_version"),
    "episode range": (_edit_episodes("dataset_to_index", 1, -1), "episode row"),
    "episode length": (_edit_episodes("length", 0, 3), "length"),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_validate_catches(tmp_path, multi, name):
    corrupt, needle = CORRUPTIONS[name]
    copy = tmp_path / "copy"
    shutil.copytree(multi, copy)
    assert shards.validate(copy) == []
    corrupt(copy)
    problems = shards.validate(copy)
    assert problems, f"{name}: validate found nothing"
    assert any(needle in p for p in problems), f"{name}: {problems}"


def test_validate_not_a_folder(tmp_path):
    assert shards.validate(tmp_path / "nope")


# ------------------------------------------------------------------------------------------
# writer refuses bad input, is atomic


@pytest.mark.parametrize("breakage, needle", [
    (lambda e: e.pop("action"), "lacks column"),
    (lambda e: e.update(action=e["action"][:, :40]), "'action' has shape"),
    (lambda e: e["observation.fingertips"].__setitem__((4, 2, 1), np.nan), "NaN/inf"),
    (lambda e: e.update(frame_index=e["frame_index"] + 1), "frame_index"),
])
def test_writer_rejects_bad_episode(tmp_path, breakage, needle):
    ep = make_episode(12, seed=3)
    breakage(ep)
    with pytest.raises(PandoraError, match="song 'bad'") as err:
        shards.write_dataset([(ep, EpisodeMeta(song_id="bad"))], tmp_path / "ds")
    assert needle in str(err.value)
    assert not (tmp_path / "ds").exists()
    assert list(tmp_path.iterdir()) == []  # the temp folder is gone too


def test_interrupted_write_keeps_old_dataset(tmp_path, eps):
    out = tmp_path / "ds"
    shards.write_dataset(eps[:2], out)
    before = (out / shards.INFO_PATH).read_bytes()

    def failing():
        yield eps[0]
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        shards.write_dataset(failing(), out)
    assert (out / shards.INFO_PATH).read_bytes() == before
    assert shards.validate(out) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    # A successful rewrite replaces it.
    shards.write_dataset(eps[:3], out)
    assert shards.ShardReader(out).num_episodes == 3


def test_refuses_to_overwrite_other_folder(tmp_path, eps):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "precious.txt").write_text("x")
    with pytest.raises(PandoraError, match="not a shards folder"):
        shards.write_dataset(eps[:1], tmp_path / "ds")
    assert (tmp_path / "ds" / "precious.txt").exists()


# ------------------------------------------------------------------------------------------
# build_from_workdir


def _songs_with_episodes(workdir: Path, lengths: tuple[int, ...]) -> list[Song]:
    songs = []
    for i, n in enumerate(lengths):
        song = Song(id=f"piece-{i}", midi=f"piece-{i}.mid", source="test", license="CC0")
        write_table(SongDir.of(workdir, song.id).episode, make_episode(n, seed=10 + i),
                    meta={"fps": schema.CONTROL_RATE_HZ, "n": n})
        songs.append(song)
    return songs


def test_build_from_workdir(tmp_path):
    wd = tmp_path / "work"
    songs = _songs_with_episodes(wd, (14, 9))
    midi_bytes = b"MThd\x00\x00\x00\x06\x00\x00\x00\x01\x01\xe0"
    SongDir.of(wd, "piece-1").aligned_midi.write_bytes(midi_bytes)
    out = tmp_path / "shards"
    summary = shards.build_from_workdir(songs, wd, out, max_file_bytes=1)
    assert summary["songs"] == ["piece-0", "piece-1"] and len(summary["data_files"]) == 2
    assert shards.validate(out) == []
    r = shards.ShardReader(out)
    m = r.episode_meta(1)
    assert m["song_id"] == "piece-1" and m["license"] == "CC0" and m["length"] == 9
    assert m["meta"]["episode"] == {"fps": schema.CONTROL_RATE_HZ, "n": 9}
    assert base64.b64decode(m["meta"][shards.ALIGNED_MIDI_B64_KEY]) == midi_bytes
    assert shards.ALIGNED_MIDI_B64_KEY not in r.episode_meta(0)["meta"]  # piece-0 has none
    np.testing.assert_array_equal(r.episode(1)["action"], make_episode(9, seed=11)["action"])


def test_build_from_workdir_missing_episode(tmp_path):
    wd = tmp_path / "work"
    songs = _songs_with_episodes(wd, (10,))
    songs.append(Song(id="never-retargeted", midi="x.mid"))
    with pytest.raises(PandoraError, match="'never-retargeted'"):
        shards.build_from_workdir(songs, wd, tmp_path / "shards")
    assert not (tmp_path / "shards").exists()


def test_build_from_workdir_missing_column(tmp_path):
    wd = tmp_path / "work"
    songs = _songs_with_episodes(wd, (10,))
    ep = make_episode(10, seed=1)
    del ep["action.nominal"]
    write_table(SongDir.of(wd, songs[0].id).episode, ep)
    with pytest.raises(PandoraError, match="piece-0.*action.nominal"):
        shards.build_from_workdir(songs, wd, tmp_path / "shards")
