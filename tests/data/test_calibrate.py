"""The calibrate stage end to end: synthetic videos through the real runner, and the real clips."""

from __future__ import annotations

import json
import os
from pathlib import Path

import av
import cv2
import numpy as np
import pretty_midi
import pytest

from pandora_data import piano, tables
from pandora_data.errors import StageError
from pandora_data.manifest import KeyboardOverride, Song
from pandora_data.runner import StageContext, run_stage
from pandora_data.stages import calibrate
from pandora_data.vision import keyboard as kb
from pandora_data.vision import keyboard_video
from pandora_data.workdir import SongDir
from tests.data.keyboard_views import DOCUMENTED_KEYS, view

W, H = 640, 360
FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "piano"
LO, HI = 36, 84
CORNERS = [(40, 262), (600, 272), (585, 150), (52, 138)]
_N_FRAMES = 30


def _hand_centres(i: int) -> list[tuple[float, float]]:
    """Two 'hands' gliding over the keys (px), a different place in every frame."""
    t = i / _N_FRAMES
    return [(120 + 300 * t, 200 + 15 * np.sin(6 * t)), (560 - 280 * t, 210)]


def _write_video(path: Path, frames_bgr: list[np.ndarray], fps: int = 10) -> None:
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.options = {"crf": "12"}
        for img in frames_bgr:
            fr = av.VideoFrame.from_ndarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), format="rgb24")
            for p in s.encode(fr):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _write_midi(path: Path, pitches) -> None:
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    for i, p in enumerate(pitches):
        inst.notes.append(pretty_midi.Note(80, int(p), 0.25 * i, 0.25 * i + 0.2))
    pm.instruments.append(inst)
    pm.write(str(path))


def _song_dir(tmp: Path, sid: str, frames_bgr, pitches=range(40, 80)) -> SongDir:
    wd = SongDir.of(tmp, sid)
    wd.source_dir.mkdir(parents=True)
    _write_video(wd.video_path("mp4"), frames_bgr)
    _write_midi(wd.midi, pitches)
    return wd


def _keyboard_frames(hands: bool = True) -> list[np.ndarray]:
    img = kb.render_model_keyboard(view(LO, HI, CORNERS), (W, H), (LO, HI))
    out = []
    for i in range(_N_FRAMES):
        f = img.copy()
        if hands:
            for c in _hand_centres(i):
                cv2.ellipse(f, (int(c[0]), int(c[1])), (38, 55), 20, 0, 360, (120, 150, 200), -1)
        out.append(f)
    return out


def _ctx(wd: SongDir, song: Song, **opts) -> StageContext:
    return StageContext(song=song, wd=wd, options=opts, log=lambda m: None)


def _song(sid: str, wd: SongDir, keyboard=None) -> Song:
    return Song(id=sid, midi=str(wd.midi), video=str(wd.video()), keyboard=keyboard)


@pytest.fixture(scope="module")
def synth_frames() -> list[np.ndarray]:
    return _keyboard_frames()


def test_stage_detects_the_keyboard_and_writes_its_outputs(tmp_path, synth_frames):
    wd = _song_dir(tmp_path, "synth", synth_frames)
    song = _song("synth", wd)
    rep = run_stage("calibrate", _ctx(wd, song, **{"calibrate.samples": 12}))
    assert rep["status"] == "ok" and rep["skipped"] is False
    for key in ("homography", "pitch_range", "residual_px", "confidence", "method",
                "frames_used", "white_keys", "black_keys"):
        assert key in rep
    assert rep["pitch_range"] == [LO, HI]
    assert rep["method"] == "auto" and rep["player_side"] == "bottom"
    assert (rep["white_keys"], rep["black_keys"]) == (29, 20)
    assert 10 <= rep["frames_used"] <= 24
    assert rep["hands_masked"] is False and "hands" not in rep["inputs"]
    assert rep["residual_px"] < 0.6 and rep["confidence"] > 0.6
    doc = json.loads(wd.keyboard.read_text())
    assert set(doc) == DOCUMENTED_KEYS
    assert doc["pitch_range"] == [LO, HI] and doc["image_size"] == [W, H]
    assert 0 <= doc["frame_index"] < _N_FRAMES
    # the homography maps C4's centre pixel onto C4
    g_true = view(LO, HI, CORNERS)
    c4 = piano.geometry().center[piano.pitch_to_key(60), :2]
    uv = kb._apply(g_true, c4[None])
    xy = kb._apply(np.asarray(doc["homography"]), uv)[0]
    assert np.abs(xy - c4).max() < 0.003
    overlay = cv2.imread(str(wd.keyboard_overlay))
    assert overlay is not None and overlay.shape[1] >= W
    assert not list(wd.root.glob(".tmp-*"))
    again = run_stage("calibrate", _ctx(wd, song, **{"calibrate.samples": 12}))
    assert again["skipped"] is True


def _write_hands(wd: SongDir, centre: tuple[int, int], present: np.ndarray) -> None:
    """hands.parquet: a right hand whose 21 landmarks outline an ellipse at ``centre`` (px)."""
    n = len(present)
    ang = np.linspace(0, 2 * np.pi, 21, endpoint=False)
    lm = np.zeros((n, 21, 2), np.float32)
    lm[:, :, 0] = centre[0] + 32 * np.cos(ang)
    lm[:, :, 1] = centre[1] + 48 * np.sin(ang)
    cols: dict[str, np.ndarray] = {"frame_index": np.arange(n), "timestamp": np.arange(n) / 10.0}
    for side in tables.HAND_SIDES:
        here = present if side == "right" else np.zeros(n, bool)
        cols[f"{side}.present"] = here
        cols[f"{side}.filled"] = np.zeros(n, bool)
        cols[f"{side}.score"] = here.astype(np.float32)
        cols[f"{side}.landmarks_px"] = lm
        cols[f"{side}.landmarks_z"] = np.zeros((n, 21), np.float32)
        cols[f"{side}.world"] = np.zeros((n, 21, 3), np.float32)
    tables.write_table(wd.hands, cols, {"width": W, "height": H, "fps": 10.0})


def test_stage_masks_tracked_hands(tmp_path):
    # A hand that sits over C4 in 4 of every 5 frames: the plain median keeps it, the masked
    # median (tracked hands left out) sees the keys.
    frames = _keyboard_frames(hands=False)
    centre = (int(0.5 * (CORNERS[0][0] + CORNERS[1][0])), 205)
    present = np.arange(_N_FRAMES) % 5 != 0
    for f, here in zip(frames, present, strict=True):
        if here:
            cv2.ellipse(f, centre, (38, 55), 0, 0, 360, (120, 150, 200), -1)
    wd = _song_dir(tmp_path, "handy", frames)
    _write_hands(wd, centre, present)
    song = _song("handy", wd)
    rep = run_stage("calibrate", _ctx(wd, song, **{"calibrate.samples": 15}))
    assert "hands" in rep["inputs"] and rep["hands_masked"] is True
    assert rep["pitch_range"] == [LO, HI]
    kept = json.loads(wd.keyboard.read_text())["frame_index"]
    assert kept % 5 == 0  # the overlay frame is one where the hand is away
    # without the masks the hand stays in the median over the keys
    samples = keyboard_video.sample_frames(wd.video(), 15)
    plain = kb.background([kb.to_gray(f) for _, f in samples])
    assert plain[centre[1], centre[0]] < 200


def test_stage_override_path(tmp_path, synth_frames):
    wd = _song_dir(tmp_path, "manual", synth_frames)
    song = _song("manual", wd, KeyboardOverride(tuple(CORNERS), LO))
    rep = run_stage("calibrate", _ctx(wd, song, **{"calibrate.samples": 8}))
    assert rep["method"] == "override"
    assert rep["pitch_range"] == [LO, HI]
    assert rep["inputs"]["params"]["value"]["override"]["lowest_pitch"] == LO
    doc = json.loads(wd.keyboard.read_text())
    assert set(doc) == DOCUMENTED_KEYS and doc["method"] == "override"
    g_true = view(LO, HI, CORNERS)
    assert np.allclose(np.asarray(doc["homography"]), np.linalg.inv(g_true) /
                       np.linalg.inv(g_true)[2, 2], atol=1e-6)
    assert wd.keyboard_overlay.exists()


def test_video_without_a_keyboard_fails_cleanly(tmp_path):
    rng = np.random.default_rng(3)
    frames = []
    for _ in range(12):
        f = np.full((H, W, 3), 90, np.uint8)
        for _ in range(6):
            c = tuple(int(v) for v in rng.uniform((0, 0), (W, H)))
            cv2.circle(f, c, int(rng.uniform(10, 60)), tuple(int(v) for v in rng.uniform(0, 255, 3)),
                       -1)
        frames.append(f)
    wd = _song_dir(tmp_path, "nokeys", frames)
    song = _song("nokeys", wd)
    with pytest.raises(StageError) as e:
        run_stage("calibrate", _ctx(wd, song, **{"calibrate.samples": 6}))
    msg = str(e.value)
    assert "\n" not in msg and "no keyboard found" in msg and "[songs.keyboard]" in msg
    assert not wd.keyboard.exists() and not wd.keyboard_overlay.exists()
    assert not wd.report("calibrate").exists()


def test_stage_needs_a_fetched_video(tmp_path):
    wd = SongDir.of(tmp_path, "empty")
    wd.source_dir.mkdir(parents=True)
    _write_midi(wd.midi, [60])
    song = Song(id="empty", midi=str(wd.midi), video="/nonexistent.mp4")
    with pytest.raises(StageError, match="fetch"):
        calibrate.run(_ctx(wd, song))


# -- real clips ------------------------------------------------------------------------------------
def _real(name: str) -> Path:
    p = FIXTURES / name
    if not p.exists():
        pytest.skip(f"real media not available: {p}")
    return p


def _check_keys_against_image(video: Path, cal: kb.KeyboardCalibration) -> None:
    """Every black key's middle is dark and every white key's front is bright in the median."""
    frames = keyboard_video.sample_frames(video, 16)
    bg = kb.background([kb.to_gray(f) for _, f in frames])
    m = kb._model()
    for k in cal.keys:
        y = kb._real_black_y(k.pitch) if k.black else kb._key_y(k.pitch)
        x = -0.03 if k.black else 0.5 * (m.black_front + m.white_front)
        u, v = cal.to_image(np.array([x, y]))
        val = bg[int(round(v)), int(round(u))]
        assert (val < 110) if k.black else (val > 150), (k.pitch, val)


@pytest.mark.parametrize("name, lowest", [
    # A0 lies almost wholly beyond the right image border in V10 (its centre is at u ~ 644 of
    # 640): the lowest visible key is A#0.
    ("overhead_flipped_v10.wmv", 22),
    ("overhead_flipped_t13.wmv", 21),
])
def test_real_overhead_clips(tmp_path, name, lowest):
    video = _real(name)
    wd = SongDir.of(tmp_path, "real")
    wd.source_dir.mkdir(parents=True)
    os.symlink(video, wd.video_path(video.suffix))
    os.symlink(video.with_suffix(".mid"), wd.midi)
    song = Song(id="real", midi=str(wd.midi), video=str(video))
    rep = run_stage("calibrate", _ctx(wd, song))
    assert rep["pitch_range"] == [lowest, piano.HIGHEST_PITCH]
    assert rep["player_side"] == "top"  # the pianist sits at the top of these images
    assert rep["black_keys"] == 36
    assert rep["residual_px"] < 0.6 and rep["confidence"] > 0.6
    cal_doc = json.loads(wd.keyboard.read_text())
    keys = cal_doc["keys"]
    # player at the top: C8 is the leftmost key in the image, the lowest pitch the rightmost
    by_u = sorted(keys, key=lambda k: np.mean(np.asarray(k["polygon_px"])[:, 0]))
    assert by_u[0]["pitch"] == piano.HIGHEST_PITCH and by_u[-1]["pitch"] == lowest
    cal = kb.KeyboardCalibration(np.asarray(cal_doc["homography"]), (W, H),
                                 tuple(cal_doc["pitch_range"]),
                                 [kb.KeyPolygon(k["pitch"], k["black"],
                                                np.asarray(k["polygon_px"])) for k in keys],
                                 cal_doc["residual_px"], cal_doc["confidence"],
                                 cal_doc["player_side"], cal_doc["method"])
    _check_keys_against_image(video, cal)


def test_real_scarlatti_clip():
    # Stage piano, pianist at the bottom, no MIDI: all 88 keys are in view, so no octave choice.
    video = _real("overhead_scarlatti.mp4")
    cal, _, overlay, extra = keyboard_video.calibrate_video(video, None, None, samples=16)
    assert cal.pitch_range == (piano.LOWEST_PITCH, piano.HIGHEST_PITCH)
    assert cal.player_side == "bottom"
    assert len(cal.details["octave_candidates"]) == 1
    assert cal.residual_px < 0.6 and cal.confidence > 0.5
    _check_keys_against_image(video, cal)


@pytest.mark.parametrize("u0, u1", [(150, 450), (300, 640)])
def test_real_clip_cropped_to_part_of_the_keyboard(u0, u1):
    # Only part of the keyboard in view: the pitch classes come from the 2-3 grouping, and the
    # octave is a choice the report flags (this clip's MIDI sits partly an octave low).
    video = _real("overhead_flipped_t13.wmv")
    frames = keyboard_video.sample_frames(video, 12)
    bg = kb.background([kb.to_gray(f) for _, f in frames])
    full = kb.detect(bg)
    pitches = calibrate._midi_pitches(video.with_suffix(".mid"))
    part = kb.detect(np.ascontiguousarray(bg[:, u0:u1]), pitches)
    assert len(part.details["octave_candidates"]) > 1
    assert part.details["octave_source"] in ("midi", "guess")
    geo = piano.geometry()
    m = kb._model()
    for k in part.keys:
        if k.black:
            continue
        u, v = part.to_image(np.array([0.5 * (m.black_front + m.white_front), kb._key_y(k.pitch)]))
        key_full = geo.key_at(*full.to_piano(np.array([u + u0, v])))
        assert key_full is not None
        assert (piano.key_to_pitch(key_full) - k.pitch) % 12 == 0
