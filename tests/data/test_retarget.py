"""The retarget stage end to end on a synthetic scale (trajectory.parquet + aligned.mid)."""

from __future__ import annotations

import numpy as np
import pretty_midi
import pytest

from pandora_data import schema, tables
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.runner import StageContext, run_stage
from pandora_data.workdir import SongDir
from tests.data.retarget_demo import write_demo_song

_SCALE = (60, 62, 64, 65, 67, 65, 64, 62)  # up and down around middle C, right hand


def _scale_midi(path, start_s: float = 0.5, note_s: float = 0.3):
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    for i, p in enumerate(_SCALE):
        inst.notes.append(pretty_midi.Note(80, p, start_s + i * note_s,
                                           start_s + (i + 1) * note_s - 0.05))
    pm.instruments.append(inst)
    pm.write(str(path))


@pytest.fixture
def song_dir(tmp_path):
    src = tmp_path / "scale.mid"
    _scale_midi(src)
    wd = SongDir.of(tmp_path / "work", "scale")
    write_demo_song(wd.root, src)
    return wd


def test_stage_writes_episode_and_report(song_dir):
    ctx = StageContext(song=Song(id="scale", midi=str(song_dir.aligned_midi)), wd=song_dir,
                       options={"retarget.correction_passes": 1})
    report = run_stage("retarget", ctx)
    ep, _ = tables.read_table(song_dir.episode)
    assert tuple(ep) == schema.EPISODE_COLUMNS
    n = report["frames"]
    for name in schema.EPISODE_COLUMNS:
        f = schema.FEATURES[name]
        assert ep[name].shape == (n, *f.shape), name
        assert np.isfinite(ep[name].astype(np.float64)).all(), name
    for key in ("replay", "nominal_replay"):
        assert set(report[key]) >= {"precision", "recall", "f1", "onset_f1"}
    assert set(report["ik_error_mm"]) == {"median", "p95"}
    assert report["ik_error_mm"]["median"] < 2.0
    assert report["correction_passes"] <= 1
    # Pressing at depth on the key beats the raw surface-touching nominal, and plays the scale.
    assert report["replay"]["onset_f1"] >= 0.8
    assert report["replay"]["onset_f1"] >= report["nominal_replay"]["onset_f1"]
    assert not np.array_equal(ep["action"], ep["action.nominal"])
    extra, _ = tables.read_table(song_dir.root / "retarget_extra.parquet")
    assert extra["targets"].shape == (n, 10, 3)
    # The recorded action is the closed-loop expert's applied command: open loop it replays the
    # same performance.
    from pandora_data.robot.env import replay

    again = replay(ep["action"], song_dir.aligned_midi)
    assert np.array_equal(again.key_states, extra["key_states"])
    assert again.metrics["onset_f1"] == pytest.approx(report["replay"]["onset_f1"], abs=1e-4)
    # A second run with the same inputs is skipped by hash.
    assert run_stage("retarget", ctx)["skipped"] is True


def test_bad_trajectory_is_one_clear_error(song_dir):
    cols, meta = tables.read_table(song_dir.trajectory)
    del cols["key_of_finger"]
    tables.write_table(song_dir.trajectory, cols, meta)
    ctx = StageContext(song=Song(id="scale", midi="x"), wd=song_dir)
    with pytest.raises(PandoraError, match="key_of_finger"):
        run_stage("retarget", ctx)
