"""The LeRobot-facing format of the shards: names, stats, nested 2-D features, no absolute paths
(byte-identical builds from two work dirs), and song-level splits."""

from __future__ import annotations

import collections
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pandora_data import schema, shards
from pandora_data.dataset import splits
from pandora_data.dataset.stats import STAT_KEYS
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.schema import EpisodeMeta
from pandora_data.tables import write_table
from pandora_data.workdir import SongDir

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_shards import make_episode  # noqa: E402

# Ids whose splits (fixed by the hash rule) cover train, val and test.
IDS = {"song-0": "train", "song-6": "val", "song-8": "test", "song-1": "train",
       "song-23": "test", "song-22": "val"}
_N_IDS = 4000  # ids drawn to check the split fractions
_FRACTION_TOL = 0.02


def _episodes(ids, n=12):
    return [(make_episode(n + k, seed=k), EpisodeMeta(song_id=s, task=f"play {s}"))
            for k, s in enumerate(ids)]


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> Path:
    """Six episodes given in interleaved split order (the writer groups them)."""
    out = tmp_path_factory.mktemp("mixed") / "shards"
    shards.write_dataset(_episodes(IDS), out)
    return out


def test_names_present_and_sized(mixed):
    info = json.loads((mixed / shards.INFO_PATH).read_text())
    for name, f in schema.DATA_FEATURES.items():
        names = info["features"][name]["names"]
        assert names is not None, name
        sizes = [len(v) for v in names.values()] if isinstance(names, dict) else [len(names)]
        assert tuple(sizes) == f.shape, name
    goal = info["features"]["observation.goal"]["names"]
    assert goal["lookahead"][0] == "t+0" and goal["key"][0] == "A0"
    assert goal["key"][-2:] == ["C8", "sustain"]
    assert info["features"]["observation.fingertips"]["names"]["axis"] == ["x", "y", "z"]
    assert info["features"]["action"]["names"][-1] == "sustain"


def test_joint_and_actuator_names_are_robopianists():
    from pandora_data.robot.scene import hands_scene

    scene = hands_scene()

    def short(full: str, side: str) -> str:  # "rh_shadow_hand/rh_FFJ4" -> "rh_FFJ4"
        leaf = full.split("/")[-1]
        return leaf if leaf.startswith(f"{side}_") else f"{side}_{leaf}"

    sides = ("rh", "lh")
    joints = [short(n, s) for s, hand in zip(sides, scene.joint_names, strict=True) for n in hand]
    acts = [short(n, s) for s, hand in zip(sides, scene.actuator_names, strict=True) for n in hand]
    assert list(schema.STATE_NAMES) == joints
    assert list(schema.ACTION_NAMES) == [*acts, "sustain"]


def test_stats_json_is_lerobots_form(mixed):
    stats = json.loads((mixed / shards.STATS_PATH).read_text())
    n = json.loads((mixed / shards.INFO_PATH).read_text())["total_frames"]
    for name, f in schema.FEATURES.items():
        if not f.stats:
            assert name not in stats
            continue
        assert set(stats[name]) == {*STAT_KEYS, "count"}, name
        for key in STAT_KEYS:
            assert np.asarray(stats[name][key]).shape == f.shape, (name, key)
        assert stats[name]["count"] == [n]


def test_nested_lists_round_trip_through_pandas(tmp_path):
    cols, meta = _episodes(["song-0"])[0]
    shards.write_dataset([(cols, meta)], tmp_path / "ds")
    df = pd.read_parquet(tmp_path / "ds/data/chunk-000/file-000.parquet")
    goal = np.stack([np.stack(cell) for cell in df["observation.goal"]])
    np.testing.assert_array_equal(goal, cols["observation.goal"])
    tips = np.stack([np.stack(cell) for cell in df["observation.fingertips"]])
    np.testing.assert_array_equal(tips, cols["observation.fingertips"])
    # LeRobot reads the task string from the pandas index of tasks.parquet.
    tasks = pd.read_parquet(tmp_path / "ds" / shards.TASKS_PATH)
    assert tasks.iloc[0].name == "play song-0" and int(tasks.iloc[0].task_index) == 0


def _workdir(root: Path, songs: list[Song]) -> Path:
    for k, song in enumerate(songs):
        d = SongDir.of(root, song.id)
        write_table(d.episode, make_episode(10 + k, seed=k), meta={"fps": 20.0, "song": song.id})
        d.aligned_midi.write_bytes(b"MThd\x00\x00\x00\x06\x00\x00\x00\x01\x01\xe0" + bytes([k]))
    return root


def test_two_work_dirs_give_byte_identical_shards(tmp_path):
    music, manifest = tmp_path / "music", tmp_path / "manifests" / "m.toml"
    songs = [Song(id="song-8", midi=str(music / "a.mid"), video=str(music / "a.mp4"),
                  manifest=str(manifest), source="test", license="CC0"),
             Song(id="song-0", midi="robopianist:rousseau/x.mid", manifest=str(manifest)),
             Song(id="song-6", midi=str(music / "c.mid"), manifest="<command line>")]
    digests, outs = [], []
    for k in range(2):
        work = _workdir(tmp_path / ("work" if k == 0 else "elsewhere/other-work"), songs)
        out = tmp_path / f"out-{k}" / "shards"
        shards.build_from_workdir(songs, work, out)
        assert shards.validate(out) == []
        files = sorted(p for p in out.rglob("*") if p.is_file())
        digests.append({str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
                        for p in files})
        assert not [p for p in files if str(tmp_path).encode() in p.read_bytes()]
        outs.append(out)
    assert set(digests[0]) >= set(shards.META_FILES) and digests[0] == digests[1]
    r = shards.ShardReader(outs[0])
    metas = {m["song_id"]: m["meta"] for m in map(r.episode_meta, range(r.num_episodes))}
    assert metas["song-8"]["midi"] == "../music/a.mid" and metas["song-8"]["video"] == "../music/a.mp4"
    assert metas["song-0"]["midi"] == "robopianist:rousseau/x.mid"
    assert metas["song-6"]["midi"] == "c.mid"
    assert "midi_path" not in metas["song-8"]


def test_writer_refuses_absolute_paths(tmp_path):
    cols, _ = _episodes(["song-0"])[0]
    meta = EpisodeMeta(song_id="song-0", extra={"episode": {"source": "/home/me/x.mp4"}})
    with pytest.raises(PandoraError, match="meta.episode.source"):
        shards.write_dataset([(cols, meta)], tmp_path / "ds")


def test_split_rule_is_fixed_and_proportioned():
    # Pinned: a changed rule would move songs between splits of existing datasets.
    assert {s: splits.split_of(s) for s in IDS} == IDS
    assert splits.split_of("twinkle-twinkle") == "train" and splits.split_of("nocturne") == "test"
    counts = collections.Counter(splits.split_of(f"bach-bwv{i}") for i in range(_N_IDS))
    for name, frac in zip(splits.SPLITS, splits.FRACTIONS, strict=True):
        assert abs(counts[name] / _N_IDS - frac) < _FRACTION_TOL, counts


def test_splits_are_contiguous_episode_ranges(mixed):
    info = json.loads((mixed / shards.INFO_PATH).read_text())
    assert info["splits"] == {"train": "0:2", "val": "2:4", "test": "4:6"}
    r = shards.ShardReader(mixed)
    # Train first, then val, then test; each in the order given.
    assert r.song_ids() == ["song-0", "song-1", "song-6", "song-22", "song-8", "song-23"]
    assert r.splits == {"train": [0, 1], "val": [2, 3], "test": [4, 5]}
    assert [r.episode_meta(i)["split"] for i in r.split_episodes("val")] == ["val", "val"]
    assert r.split_episodes("all") == list(range(6))
    # Each episode's frames are the ones written for its song, whatever the reordering.
    given = {m.song_id: c for c, m in _episodes(IDS)}
    for i, sid in enumerate(r.song_ids()):
        np.testing.assert_array_equal(r.episode(i)["action"], given[sid]["action"])


def test_a_stream_in_any_order_is_written_in_split_order(tmp_path, mixed):
    out = tmp_path / "streamed"
    shards.write_dataset(iter(_episodes(IDS)), out, max_file_bytes=1)
    assert not list(out.rglob("*.npz")) and not (out / ".spool").exists()
    for rel in (shards.STATS_PATH, shards.TASKS_PATH):  # same episodes, same order
        assert (out / rel).read_bytes() == (mixed / rel).read_bytes()
    assert shards.ShardReader(out).song_ids() == shards.ShardReader(mixed).song_ids()
    assert shards.validate(out) == []


def test_a_missing_split_is_a_user_error(tmp_path):
    out = tmp_path / "train-only"
    shards.write_dataset(_episodes(["song-0", "song-1"]), out)
    assert json.loads((out / shards.INFO_PATH).read_text())["splits"] == {"train": "0:2"}
    with pytest.raises(PandoraError, match="no 'test' episodes; its splits are train"):
        shards.ShardReader(out).split_episodes("test")
