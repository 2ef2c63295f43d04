"""`--split`: train and eval select the episodes of one song-level split of the dataset."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli.main import app
from pandora_data.dataset import write_dataset
from pandora_data.errors import PandoraError
from pandora_data.schema import EpisodeMeta
from pandora_policy.data import open_shards, training_episodes
from pandora_policy.evaluate import select_episodes

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy_fixtures import synthetic_episode  # noqa: E402

# The hash rule puts these ids in train, val and test (tests/data/test_dataset.py pins them).
TRAIN, VAL, TEST = ["song-0", "song-1", "song-2"], ["song-6"], ["song-8", "song-23"]
_FRAMES = 12


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    ids = [TEST[0], *TRAIN[:2], VAL[0], TEST[1], TRAIN[2]]  # interleaved on purpose
    eps = [(synthetic_episode(_FRAMES + k, seed=k), EpisodeMeta(song_id=s))
           for k, s in enumerate(ids)]
    root = tmp_path_factory.mktemp("splits") / "shards"
    write_dataset(eps, root)
    return root


def _songs(reader, episodes) -> list[str]:
    ids = reader.song_ids()
    return [ids[i] for i in episodes]


def test_training_episodes_come_from_the_split(shards: Path) -> None:
    r = open_shards(shards)
    train, val = training_episodes(r, "train", 0.0, seed=0)
    assert _songs(r, train) == TRAIN and val == []
    train, val = training_episodes(r, "train", 0.34, seed=0)
    assert len(val) == 1 and sorted(_songs(r, train + val)) == sorted(TRAIN)
    assert _songs(r, training_episodes(r, "all", 0.0, seed=0)[0]) == [*TRAIN, *VAL, *TEST]
    with pytest.raises(PandoraError, match="no 'holdout' episodes"):
        training_episodes(r, "holdout", 0.0, seed=0)


def test_eval_selects_the_songs_of_the_split(shards: Path) -> None:
    r = open_shards(shards)
    assert _songs(r, select_episodes(r, None, "test")) == TEST
    assert _songs(r, select_episodes(r, [TEST[1]], "test")) == [TEST[1]]
    assert _songs(r, select_episodes(r, None)) == [*TRAIN, *VAL, *TEST]
    with pytest.raises(PandoraError, match="not in split 'test'"):
        select_episodes(r, [TRAIN[0]], "test")


def test_cli_train_split_is_recorded(shards: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    base = ["train", "--dataset", str(shards), "--epochs", "1", "--batch-size", "8",
            "--down-dims", "16,32", "--max-steps", "1", "--threads", "1", "--val-fraction", "0",
            "--no-progress"]
    res = runner.invoke(app, [*base, "--out", str(tmp_path / "run"), "--split", "val"])
    assert res.exit_code == 0, res.output
    train = json.loads((tmp_path / "run" / "config.json").read_text())["train"]
    assert train["split"] == "val" and _songs(open_shards(shards), train["train_episodes"]) == VAL
    res = runner.invoke(app, [*base, "--out", str(tmp_path / "bad"), "--split", "nope"])
    assert res.exit_code != 0 and "Traceback" not in res.output
    assert "--split nope" in res.output and "train, val, test" in res.output


def test_max_songs_takes_nested_subsets_by_the_id_hash(shards: Path) -> None:
    from pandora_data.dataset.splits import song_hash

    r = open_shards(shards)
    ranked = sorted(TRAIN, key=song_hash)
    one, _ = training_episodes(r, "train", 0.0, seed=0, max_songs=1)
    two, _ = training_episodes(r, "train", 0.0, seed=0, max_songs=2)
    assert _songs(r, one) == ranked[:1]
    assert set(_songs(r, two)) == set(ranked[:2]) and set(one) < set(two)
    assert sorted(_songs(r, training_episodes(r, "train", 0.0, 0, max_songs=99)[0])) == sorted(TRAIN)
    from pandora_policy.data import first_songs

    pool = r.split_episodes("train")
    assert set(first_songs(r, pool[::-1], 2)) == set(two)  # not the dataset's episode order
