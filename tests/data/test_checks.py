"""pandora_data.checks: a far longer MIDI is an error, not 12 % of notes explained; whole shards."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from pandora_data import checks
from pandora_data.errors import StageError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policy"))
from policy_fixtures import write_synthetic_shards  # noqa: E402


def test_far_longer_midi_is_an_error() -> None:
    with pytest.raises(StageError, match=r"MIDI spans 1800 s but the video only 38 s.*give the "
                                         "MIDI of this video"):
        checks.midi_in_video("a", 5000, 110, 1800.0, 38.0)


def test_midi_that_fits_the_video_passes() -> None:
    got = checks.midi_in_video("a", 147, 140, 30.0, 25.0)  # a lead-in/out longer than the clip
    assert got["notes_share"] == pytest.approx(140 / 147, abs=1e-4)
    # a long MIDI whose notes mostly fall inside (a long video) passes too
    assert checks.midi_in_video("a", 100, 90, 600.0, 60.0)["notes_share"] == 0.9


def test_shard_files(tmp_path: Path) -> None:
    root = write_synthetic_shards(tmp_path / "s", 2, 10)
    assert checks.shard_files(root) == []
    data = sorted((root / "data").rglob("*.parquet"))[0]
    cut = tmp_path / "cut"
    shutil.copytree(root, cut)
    p = cut / data.relative_to(root)
    p.write_bytes(p.read_bytes()[:100])
    (problem,) = checks.shard_files(cut)
    assert "not a whole Parquet file" in problem and "rebuild" in problem
    (cut / "meta" / "info.json").write_text("[")
    assert "not valid JSON" in checks.shard_files(cut)[0]
    assert "no meta/info.json" in checks.shard_files(tmp_path)[0]
