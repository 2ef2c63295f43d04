"""Rerun view of a song: real work dirs (the demo songs' fetch + align, a cut of the t13 fixture
clip) with a small synthetic retarget table, logged to .rrd files that are read back with
Rerun's chunk API: entity paths, row counts, and every timeline on every row."""

from __future__ import annotations

import os
import socket
import time
import urllib.request
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest

from pandora_data import manifest, metrics, piano, runner, tables, viz
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.viz import live, tracks
from pandora_data.workdir import SongDir, write_json

ROOT = Path(__file__).resolve().parents[2]
T13 = ROOT.parent / "shared" / "fixtures" / "piano" / "overhead_flipped_t13.wmv"
_CUT_S = 3.0  # seconds of the fixture clip the test keeps (60 frames at 20 fps)
_OFFSET_S = 0.5  # the synthetic alignment: episode step 0 at 0.5 s of video (a lead-in)
_STATE_DIM = 52

HUMAN = {"/scene/keyboard", "/scene/human/fingertips", "/scene/human/fingertips/trail",
         "/roll/notes", "/roll/cursor", "/music/notes", "/plots/height/human", "/plots/sustain"}
ROBOT = {"/scene/robot/fingertips", "/scene/robot/fingertips/trail", "/scene/robot/targets",
         "/scene/robot/ik_fingertips", "/scene/robot/right/palm", "/scene/robot/left/palm",
         "/scene/robot/right/ffdistal", "/roll/played", "/plots/f1", "/plots/ik_error_mm",
         "/plots/tracking_error_mm", "/plots/height/robot"}
VIDEO = {"/video/source", "/video/keys", "/video/hands/left/points", "/video/hands/left/bones",
         "/video/hands/right/points", "/video/hands/right/bones"}


class Recording:
    """An .rrd read back: temporal rows and timelines per entity, static entities, blueprint."""

    def __init__(self, rrd: Path) -> None:
        from rerun.chunk import RrdReader

        reader = RrdReader(rrd)
        self.blueprints = reader.blueprints()
        self.rows: Counter = Counter()
        self.timelines: dict[str, set[tuple[str, ...]]] = defaultdict(set)
        self.static: set[str] = set()
        self.columns: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        for chunk in reader.stream().to_chunks():
            path = chunk.entity_path
            if path.startswith("/__"):  # recording properties
                continue
            if chunk.is_static:
                self.static.add(path)
                continue
            self.rows[path] += chunk.num_rows
            self.timelines[path].add(tuple(sorted(chunk.timeline_names)))
            batch = chunk.to_record_batch()
            for name in chunk.timeline_names:
                col = batch.column(name)
                assert col.null_count == 0, f"{path}: rows without {name}"
                self.columns[path][name].extend(col.to_pylist())

    @property
    def paths(self) -> set[str]:
        return set(self.rows) | self.static

    def values(self, path: str, timeline: str) -> np.ndarray:
        v = self.columns[path][timeline]
        if v and hasattr(v[0], "total_seconds"):
            return np.array([x.total_seconds() for x in v])
        return np.array(v)

    def check_timelines(self, expected: tuple[str, ...]) -> None:
        """Every temporal row of every entity carries exactly ``expected``."""
        want = tuple(sorted(expected))
        for path, sets in self.timelines.items():
            assert sets == {want}, f"{path}: timelines {sets}, expected {want}"


# -- work dirs -------------------------------------------------------------------------------

def _robot_tables(wd: SongDir, goal: np.ndarray, fingertips: np.ndarray) -> dict[str, np.ndarray]:
    """A small retarget_extra.parquet + episode goal consistent with align's plan: the robot
    follows the targets 2 mm low, presses each goal key one step late, rest pose joints."""
    n = len(goal)
    rng = np.random.default_rng(0)
    tips = np.where(np.isfinite(fingertips), fingertips, 0.0).astype(np.float32)
    keys = np.zeros((n, piano.NUM_KEYS), bool)
    keys[1:] = goal[:-1, :piano.NUM_KEYS] > 0.5
    joints = np.zeros((n, _STATE_DIM), np.float32)
    joints[:, 0] = np.linspace(0.0, 0.1, n)  # the right forearm slides a little
    extra = {
        "frame_index": np.arange(n), "targets": tips,
        "ik_fingertips": tips + np.float32(0.001), "ik_error_m": np.full((n, 10), 1e-3, np.float32),
        "ik_joints": joints, "sim_fingertips": tips - np.float32(0.002), "sim_joints": joints,
        "key_states": keys, "nominal_key_states": rng.random((n, piano.NUM_KEYS)) < 0.01,
    }
    tables.write_table(wd.retarget_extra, extra)
    window = np.repeat(goal[:, None, :], 11, axis=1).astype(np.float32)
    tables.write_table(wd.episode, {"observation.goal": window})
    return extra


@pytest.fixture(scope="module")
def demo_workdir(tmp_path_factory) -> tuple[list[Song], Path]:
    """The demo songs through the real fetch + align stages (MIDI-only planner), plus the
    synthetic robot tables."""
    root = tmp_path_factory.mktemp("viz-demo")
    songs = manifest.load_any(str(ROOT / "manifests" / "demo.toml"), None)
    results = runner.run_songs(songs, root, ["fetch", "align"], show_progress=False)
    assert all(r.ok for r in results), [r.error for r in results]
    for s in songs:
        wd = SongDir.of(root, s.id)
        traj, _ = tables.read_table(wd.trajectory)
        _robot_tables(wd, traj["goal"], traj["fingertips"])
    return songs, root


def _cut_clip(src: Path, dest: Path, seconds: float) -> None:
    """The first ``seconds`` of a video, its packets copied (same codec, no re-encoding)."""
    import av

    dest.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(src)) as inp, av.open(str(dest), "w", format="asf") as out:
        s = inp.streams.video[0]
        o = out.add_stream_from_template(s)
        for p in inp.demux(s):
            if p.dts is None:
                continue
            if float(p.pts * p.time_base) >= seconds:
                break
            p.stream = o
            out.mux(p)


@pytest.fixture(scope="module")
def clip_workdir(tmp_path_factory) -> tuple[Song, SongDir]:
    """A cut of the t13 fixture clip (its WMV bitstream) with synthetic stage tables."""
    if not T13.exists():
        pytest.skip(f"{T13} not available (../shared/fixtures)")
    from pandora_data.vision.frames import iter_frames

    wd = SongDir.of(tmp_path_factory.mktemp("viz-clip"), "clip")
    _cut_clip(T13, wd.video_path("wmv"), _CUT_S)
    times = np.array([t for _, t, _ in iter_frames(wd.video_path("wmv"))])
    f = len(times)
    rng = np.random.default_rng(1)
    hands: dict[str, np.ndarray] = {"frame_index": np.arange(f), "timestamp": times}
    for side in tables.HAND_SIDES:
        present = np.ones(f, bool)
        if side == "left":
            present[::4] = False  # the left hand drops out now and then
        px = rng.uniform(0, 300, (f, 21, 2)).astype(np.float32)
        px[~present] = np.nan
        hands |= {f"{side}.present": present, f"{side}.filled": np.zeros(f, bool),
                  f"{side}.score": present.astype(np.float32), f"{side}.landmarks_px": px,
                  f"{side}.landmarks_z": np.zeros((f, 21), np.float32),
                  f"{side}.world": np.zeros((f, 21, 3), np.float32)}
    tables.write_table(wd.hands, hands, meta={"width": 640, "height": 360, "fps": 20.0})
    geo = piano.geometry()
    pts = np.repeat(geo.press_points()[0][[40, 42, 44, 45, 47, 28, 26, 24, 23, 21]][None], f, 0)
    pts = pts.astype(np.float32) + np.float32(0.02)
    valid = np.ones((f, 10), bool)
    valid[5, 3] = False
    pts[~valid] = np.nan
    tables.write_table(wd.fingertips, {"frame_index": np.arange(f), "timestamp": times,
                                       "fingertips": pts, "valid": valid})
    keys = [{"pitch": 60 + i, "black": piano.is_black(60 + i),
             "polygon_px": [[10 * i, 10], [10 * i + 9, 10], [10 * i + 9, 50], [10 * i, 50]]}
            for i in range(12)]
    write_json(wd.keyboard, {"homography": np.eye(3).tolist(), "image_size": [640, 360],
                             "keys": keys})
    n = int((times[-1] - _OFFSET_S) / 0.05)  # the episode ends with the clip
    goal = np.zeros((n, 89), np.float32)
    goal[5:15, 39] = goal[20:30, 43] = goal[:, 88] = 1.0
    tables.write_table(wd.trajectory, {"frame_index": np.arange(n),
                                       "timestamp": np.arange(n) * 0.05, "goal": goal,
                                       "fingertips": pts[:1].repeat(n, 0)},
                       meta={"offset_s": _OFFSET_S, "episode_start_midi_s": 0.0, "dt": 0.05})
    tables.write_table(wd.notes, {"pitch": np.array([60, 64]), "onset_s": np.array([0.25, 1.0]),
                                  "offset_s": np.array([0.75, 1.5]), "hand": np.array([0, 0]),
                                  "finger": np.array([0, 2]),
                                  "confidence": np.ones(2, np.float32)})
    _robot_tables(wd, goal, pts[:1].repeat(n, 0))
    return Song(id="clip", midi="x.mid", video=str(T13)), wd


# -- tests -----------------------------------------------------------------------------------

@pytest.mark.parametrize("song_id", ["twinkle-twinkle", "nocturne"])
def test_demo_song_recording(demo_workdir, tmp_path, song_id):
    songs, root = demo_workdir
    song = next(s for s in songs if s.id == song_id)
    wd = SongDir.of(root, song_id)
    out = tmp_path / f"{song_id}.rrd"
    counts = viz.log_song(song, wd, save=out, log=lambda _: None)
    rec = Recording(out)
    assert HUMAN | ROBOT <= rec.paths and not rec.paths & VIDEO
    assert rec.blueprints, "no blueprint in the recording"
    rec.check_timelines((viz.TIMELINES[0], viz.TIMELINES[1]))  # no video: no frame timeline
    robot = tracks.read_robot(wd)
    notes = tracks.read_notes(wd)
    n = robot.steps
    assert counts["steps"] == n
    for path in ("/scene/keyboard", "/scene/robot/right/palm", "/scene/robot/fingertips",
                 "/scene/human/fingertips", "/plots/f1", "/roll/cursor"):
        assert rec.rows[path] == n, path
    assert rec.rows["/scene/robot/fingertips/trail"] == n - 1
    assert rec.rows["/music/notes"] == len(notes.pitch) == counts["notes"]
    assert counts["robot_parts"] == 48  # the Shadow Hands' visual meshes, both hands
    np.testing.assert_array_equal(rec.values("/scene/robot/fingertips", "step"), np.arange(n))
    # the per-step scores average to the episode's RoboPianist F1 (metrics.py)
    assert counts["f1"] == pytest.approx(metrics.robopianist_prf(robot.key_states,
                                                                 robot.goal)["f1"])
    assert out.exists() and not list(tmp_path.glob(".tmp-*"))


def test_demo_song_without_retarget_and_max_frames(demo_workdir, tmp_path):
    songs, root = demo_workdir
    song = songs[0]
    wd = SongDir.of(root, song.id)
    bare = SongDir.of(tmp_path, song.id)
    bare.root.mkdir()
    for name in ("trajectory.parquet", "notes.parquet"):
        (bare.root / name).write_bytes((wd.root / name).read_bytes())
    out = tmp_path / "plan.rrd"
    counts = viz.log_song(song, bare, save=out, max_frames=30, log=lambda _: None)
    rec = Recording(out)
    assert counts["steps"] == 30 and rec.rows["/scene/human/fingertips"] == 30
    assert rec.rows["/scene/keyboard"] == 30  # lit by the goal alone
    assert not rec.paths & ROBOT and "/plots/sustain" in rec.paths


def test_fixture_clip_recording(clip_workdir, tmp_path):
    song, wd = clip_workdir
    out = tmp_path / "clip.rrd"
    counts = viz.log_song(song, wd, save=out, log=lambda _: None)
    rec = Recording(out)
    assert HUMAN | ROBOT | VIDEO <= rec.paths
    rec.check_timelines(viz.TIMELINES)
    hands = tracks.read_hands(wd)
    f, n = len(hands.frame_index), counts["steps"]
    # the video is referenced once (an AV1/H.264 asset), not re-encoded per frame
    assert "/video/source" in rec.static and rec.rows["/video/source"] == f
    assert counts["video_frames"] == f
    assert rec.rows["/video/hands/right/points"] == f == rec.rows["/video/hands/left/points"]
    assert counts["left_hand_frames"] == f - len(range(0, f, 4))
    assert rec.rows["/scene/human/fingertips"] == f
    assert rec.rows["/scene/robot/right/palm"] == n and rec.rows["/scene/robot/targets"] == n
    # the video starts before the episode: one rest-colour row, then one per step
    assert rec.rows["/scene/keyboard"] == n + 1 and rec.rows["/video/keys"] == n + 1
    assert rec.rows["/music/notes"] == 2
    # step rows sit at their frames (not all at the last one), frame rows at their steps
    frames = rec.values("/scene/robot/targets", "frame")
    vt = rec.values("/scene/robot/targets", "video_time")
    np.testing.assert_allclose(vt, _OFFSET_S + 0.05 * np.arange(n), atol=1e-6)
    np.testing.assert_array_equal(frames, np.searchsorted(hands.timestamp, vt + 1e-6) - 1)
    steps = rec.values("/video/source", "step")
    assert steps.min() == -round(_OFFSET_S / 0.05) and np.all(np.diff(steps) >= 0)
    # a recording is at most twice its source video plus 5 MB (the t13 bound, on the cut)
    assert out.stat().st_size <= 2 * wd.video().stat().st_size + 5e6
    # the transcode is cached: a second recording reuses it
    mp4 = wd.root / "scratch" / "view" / "video.mp4"
    stamp = mp4.stat().st_mtime_ns
    viz.log_song(song, wd, save=tmp_path / "again.rrd", max_frames=10, log=lambda _: None)
    assert mp4.stat().st_mtime_ns == stamp


def test_interrupted_save_leaves_nothing(demo_workdir, tmp_path, monkeypatch):
    songs, root = demo_workdir
    out = tmp_path / "out" / "x.rrd"

    def interrupt(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(viz.music, "log_cursor", interrupt)
    with pytest.raises(KeyboardInterrupt):
        viz.log_song(songs[0], SongDir.of(root, songs[0].id), save=out, log=lambda _: None)
    assert not out.exists() and not list(out.parent.glob("*"))


def test_sinks_and_missing_workdir(tmp_path):
    song = Song(id="x", midi="robopianist:x.mid")
    with pytest.raises(PandoraError, match="--save"):
        viz.log_song(song, SongDir.of(tmp_path, "x"))
    with pytest.raises(PandoraError, match="does not exist"):
        viz.log_song(song, SongDir.of(tmp_path, "x"), save=tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()


def test_spawn_without_display_fails_fast(demo_workdir, monkeypatch):
    songs, root = demo_workdir
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    t0 = time.perf_counter()
    with pytest.raises(PandoraError, match="--serve.*--save"):
        viz.log_song(songs[0], SongDir.of(root, songs[0].id), spawn=True)
    assert time.perf_counter() - t0 < 5.0


def test_viewer_executable_is_the_environments():
    exe = live.rerun_executable()
    assert exe.name == "rerun" and os.access(exe, os.X_OK)


_PORT_CLOSE_S = 15.0


def test_serve_binds_loopback_and_prints_the_address(demo_workdir):
    songs, root = demo_workdir
    counts = viz.log_song(songs[0], SongDir.of(root, songs[0].id), serve=True, max_frames=20,
                          log=lambda _: None)
    viewer = counts["viewer"]
    try:
        url = counts["web_url"]
        assert url.startswith(f"http://{live.LOOPBACK}:") and "%2Fproxy" in url
        assert urllib.request.urlopen(url, timeout=10).status == 200
        assert viewer.process.args[viewer.process.args.index("--bind") + 1] == live.LOOPBACK
    finally:
        viewer.stop()
    assert viewer.process.poll() is not None
    port = int(url.split(":")[2].split("/")[0])
    # The server itself goes, not only the venv's wrapper script (the binary had the same SIGTERM
    # and may take a moment to close its socket on a loaded machine).
    deadline = time.monotonic() + _PORT_CLOSE_S
    while True:
        with socket.socket() as s:
            open_ = s.connect_ex((live.LOOPBACK, port)) == 0
        if not open_ or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert not open_


def test_read_robot_names_a_missing_column(tmp_path):
    wd = SongDir.of(tmp_path, "x")
    tables.write_table(wd.retarget_extra, {"frame_index": np.arange(3)})
    with pytest.raises(PandoraError, match="lacks column.*retarget --force"):
        tracks.read_robot(wd)


def test_an_h264_mp4_is_referenced_as_it_is(tmp_path):
    src = T13.parent / "overhead_scarlatti.mp4"
    if not src.exists():
        pytest.skip(f"{src} not available (../shared/fixtures)")
    from pandora_data.viz import video

    wd = SongDir.of(tmp_path, "s")
    wd.video_path("mp4").parent.mkdir(parents=True)
    wd.video_path("mp4").symlink_to(src)
    assert video.playable_video(wd, log=lambda _: None) == wd.video_path("mp4")
    assert not (wd.root / "scratch" / "view" / "video.mp4").exists()
