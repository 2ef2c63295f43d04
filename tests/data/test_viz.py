"""Rerun view of a song: log a synthetic work dir to an .rrd, read it back, check entities/counts."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from pandora_data import tables, viz
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.workdir import SongDir, write_json
from tests.conftest import write_noise_video

W, H, N = 96, 64, 12


def _hands(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    cols: dict[str, np.ndarray] = {"frame_index": np.arange(n), "timestamp": np.arange(n) / 30.0}
    for side in tables.HAND_SIDES:
        present = np.ones(n, bool)
        if side == "left":
            present[::4] = False  # the left hand drops out now and then
        cols[f"{side}.present"] = present
        cols[f"{side}.filled"] = np.zeros(n, bool)
        cols[f"{side}.score"] = present.astype(np.float32)
        cols[f"{side}.landmarks_px"] = rng.uniform(0, W, (n, 21, 2)).astype(np.float32)
        cols[f"{side}.landmarks_z"] = np.zeros((n, 21), np.float32)
        cols[f"{side}.world"] = np.zeros((n, 21, 3), np.float32)
    return cols


def _fingertips(n: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    t = np.arange(n) / 30.0
    pts = np.zeros((n, 10, 3), np.float32)
    pts[..., 0] = 0.02
    pts[..., 1] = np.linspace(-0.4, 0.4, 10)[None] + 0.01 * t[:, None]
    pts[..., 2] = 0.03
    valid = np.ones((n, 10), bool)
    valid[5, 3] = False  # one gap splits finger 3's path
    valid[:, 9] = False  # finger 9 never seen: no trajectory
    pts[~valid] = np.nan
    return {"frame_index": np.arange(n), "timestamp": t, "fingertips": pts, "valid": valid}, valid


def _keyboard() -> dict:
    keys = [{"pitch": 60 + i, "black": i in (1, 3), "polygon_px": [[10 * i, 10], [10 * i + 9, 10],
                                                                  [10 * i + 9, 50], [10 * i, 50]]}
            for i in range(5)]
    return {"homography": np.eye(3).tolist(), "image_size": [W, H], "keys": keys}


def _entity_rows(rrd: Path) -> tuple[Counter, set[str]]:
    """Rows per entity over the temporal chunks, and the set of all entity paths."""
    from rerun.chunk import RrdReader

    rows: Counter = Counter()
    paths: set[str] = set()
    for chunk in RrdReader(rrd).stream().to_chunks():
        paths.add(chunk.entity_path)
        if not chunk.is_static:
            rows[chunk.entity_path] += chunk.num_rows
    return rows, paths


def test_log_song_video_song_to_rrd(tmp_path):
    wd = SongDir.of(tmp_path, "clip")
    write_noise_video(wd.video_path("mp4"), n=N, width=W, height=H, seed=0)
    tables.write_table(wd.hands, _hands(N), meta={"width": W, "height": H, "fps": 30.0})
    write_json(wd.keyboard, _keyboard())
    ft, valid = _fingertips(N)
    tables.write_table(wd.fingertips, ft)
    out = tmp_path / "view" / "clip.rrd"
    song = Song(id="clip", midi="robopianist:x.mid", video="/x.mp4")
    counts = viz.log_song(song, wd, save=out, frame_stride=3)
    assert counts["images"] == 4 and counts["landmark_frames"] == 4  # frames 0, 3, 6, 9
    assert counts["key_polygons"] == 5 and counts["keys_3d"] == 88
    assert counts["fingertip_frames"] == N and counts["trajectories"] == 9
    assert out.exists() and not list(out.parent.glob(".tmp-*"))
    rows, paths = _entity_rows(out)
    for p in ("/video/keys", "/piano/keys", "/piano/trajectories/finger_0"):
        assert p in paths
    assert "/piano/trajectories/finger_9" not in paths
    assert rows["/video/frame"] == 4
    assert rows["/piano/fingertips"] == N
    assert rows["/video/hands/right/points"] == 4 and rows["/video/hands/right/bones"] == 4
    # the left hand is absent at frames 0, 4, 8: of the logged 0, 3, 6, 9 only 0 is absent
    assert rows["/video/hands/left/points"] == 3


def test_log_song_midi_only_and_max_frames(tmp_path):
    wd = SongDir.of(tmp_path, "tune")
    n = 20
    pts = np.zeros((n, 10, 3), np.float32)
    pts[..., 1] = np.linspace(-0.3, 0.3, 10)
    tables.write_table(wd.trajectory, {"frame_index": np.arange(n),
                                       "timestamp": np.arange(n) * 0.05, "fingertips": pts},
                       meta={"offset_s": 0.0, "episode_start_midi_s": 0.0, "dt": 0.05})
    out = tmp_path / "tune.rrd"
    counts = viz.log_song(Song(id="tune", midi="robopianist:x.mid"), wd, save=out, max_frames=8)
    assert counts["images"] == 0 and counts["fingertip_frames"] == 0
    assert counts["target_steps"] == 8 and counts["trajectories"] == 10
    rows, paths = _entity_rows(out)
    assert rows["/piano/targets"] == 8 and "/piano/keys" in paths


def test_log_song_needs_a_sink_and_an_existing_workdir(tmp_path):
    song = Song(id="x", midi="robopianist:x.mid")
    with pytest.raises(PandoraError, match="--save"):
        viz.log_song(song, SongDir.of(tmp_path, "x"))
    with pytest.raises(PandoraError, match="does not exist"):
        viz.log_song(song, SongDir.of(tmp_path, "x"), save=tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()
