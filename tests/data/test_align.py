"""Alignment: audio and visual offset methods, and the align stage end to end."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from pandora_data.manifest import Song
from pandora_data.music import fingering, onsets
from pandora_data.music.midi import load_midi
from pandora_data.music.planner import plan
from pandora_data.runner import StageContext, run_stage
from pandora_data.tables import read_table, write_table
from pandora_data.workdir import SongDir

FIXTURES = Path(__file__).resolve().parents[2] / "../shared/fixtures/piano"
TOL_S = 0.02
OFFSET_S = 1.37
_VIDEO_FPS = 30.0
_FINE_DT = 0.01  # planner grid for synthetic "human" tracks (finer than any video)


def _rousseau(name: str) -> Path:
    import robopianist

    return Path(robopianist.__file__).parent / "music/data/rousseau" / name


@pytest.fixture(scope="module")
def nocturne():
    s = load_midi(_rousseau("nocturne-trimmed.mid"))
    return s.cut(s.first_onset)


@pytest.fixture(scope="module")
def rendered(nocturne):
    """FluidSynth audio of the song, delayed by OFFSET_S, with noise (the 'video' soundtrack)."""
    sr = onsets.SAMPLE_RATE
    y = onsets.synthesize(nocturne, sr)
    rng = np.random.default_rng(1)
    audio = np.concatenate([np.zeros(int(round(OFFSET_S * sr)), np.float32), y,
                            np.zeros(2 * sr, np.float32)])
    return audio + 0.005 * rng.standard_normal(len(audio)).astype(np.float32)


def _tracks(song, offset_s: float, seconds: float, seed: int = 0):
    """Video-clock fingertip tracks at 30 fps of the planned demonstration, 3 mm noise."""
    p = plan(song, _FINE_DT)
    vt = np.arange(0.0, seconds, 1.0 / _VIDEO_FPS)
    idx = (vt - offset_s) / _FINE_DT
    i0 = np.clip(np.floor(idx).astype(int), 0, len(p.fingertips) - 1)
    i1 = np.clip(i0 + 1, 0, len(p.fingertips) - 1)
    a = np.clip(idx - i0, 0.0, 1.0)[:, None, None]
    xyz = (1 - a) * p.fingertips[i0] + a * p.fingertips[i1]
    xyz = xyz + np.random.default_rng(seed).normal(0, 0.003, xyz.shape)
    inside = (idx >= 0) & (idx <= len(p.fingertips) - 1)
    valid = np.repeat(inside[:, None], 10, axis=1)
    xyz[~valid] = np.nan
    return vt, xyz.astype(np.float32), valid


def test_audio_method_recovers_shift(nocturne, rendered):
    e = onsets.estimate_offset(rendered, nocturne)
    assert abs(e.lag_s - OFFSET_S) < TOL_S
    assert e.confidence > 0.3
    # Video starting 2.5 s into the music: a negative offset.
    cut = rendered[int((OFFSET_S + 2.5) * onsets.SAMPLE_RATE):]
    e = onsets.estimate_offset(cut, nocturne)
    assert abs(e.lag_s + 2.5) < TOL_S


def test_audio_method_from_note_impulses(nocturne, rendered):
    e = onsets.estimate_offset(rendered, nocturne, reference="notes")
    assert abs(e.lag_s - OFFSET_S) < 3 * TOL_S  # spectral onsets lag note-on by a few frames


def test_visual_method_recovers_shift(nocturne):
    for off in (OFFSET_S, -2.5):
        vt, xyz, valid = _tracks(nocturne, off, nocturne.duration + max(off, 0) + 2.0)
        e = fingering.visual_offset(nocturne, vt, xyz, valid)
        assert abs(e.offset_s - off) < TOL_S, (off, e)
        assert e.cover > 0.8 and e.confidence > 0.2


def test_tempo_drift_fit(nocturne):
    from pandora_data.music.alignment import fit_drift

    drift, off = 0.003, 1.0  # the video plays 0.3 % slower than the MIDI
    audio = onsets.synthesize(nocturne.warped(1 + drift, off))
    glob = onsets.estimate_offset(audio, nocturne)
    got, off0, n = fit_drift(nocturne, audio, glob.lag_s, "synth")
    assert n >= 3
    assert abs(got - drift) < 0.001 and abs(off0 - off) < TOL_S


def _workdir(tmp_path: Path, sid: str, midi: Path) -> SongDir:
    wd = SongDir.of(tmp_path, sid)
    wd.source_dir.mkdir(parents=True)
    shutil.copy(midi, wd.midi)
    return wd


def _check_outputs(wd: SongDir, report: dict) -> None:
    for k in ("offset_s", "method", "confidence", "notes_explained", "episode_start_midi_s",
              "audio", "visual"):
        assert k in report
    cols, meta = read_table(wd.trajectory)
    ref = _robopianist_goal(wd.aligned_midi)
    assert np.array_equal(cols["goal"], ref)
    n = len(ref)
    assert cols["fingertips"].shape == (n, 10, 3) and cols["key_of_finger"].shape == (n, 10)
    assert np.isfinite(cols["fingertips"]).all()
    np.testing.assert_allclose(cols["timestamp"], np.arange(n) * 0.05)
    notes, _ = read_table(wd.notes)
    assert ((notes["finger"] >= 0) & (notes["finger"] <= 9)).all()
    assert np.array_equal(notes["hand"], notes["finger"] // 5)
    assert meta["offset_s"] == pytest.approx(report["offset_s"])


def _robopianist_goal(path: Path) -> np.ndarray:
    from robopianist.music import midi_file

    traj = midi_file.NoteTrajectory.from_midi(midi_file.MidiFile.from_file(path), 0.05)
    g = np.zeros((len(traj.notes), 89), dtype=np.float32)
    for t, ns in enumerate(traj.notes):
        g[t, [x.key for x in ns]] = 1.0
        g[t, 88] = traj.sustains[t]
    return g


def test_stage_midi_only(tmp_path):
    wd = _workdir(tmp_path, "twinkle", _rousseau("twinkle-twinkle-trimmed.mid"))
    rep = run_stage("align", StageContext(song=Song(id="twinkle", midi="x"), wd=wd))
    assert rep["method"] == "none" and rep["offset_s"] == 0.0
    _check_outputs(wd, rep)
    src = load_midi(wd.midi)
    # A 0.5 s lead-in: the hands get 10 steps to reach their first keys from the zero pose.
    assert rep["lead_in_s"] == 0.5
    assert rep["episode_start_midi_s"] == pytest.approx(src.first_onset - 0.5)
    assert load_midi(wd.aligned_midi).first_onset == pytest.approx(0.5, abs=1e-3)
    cols, _ = read_table(wd.trajectory)
    assert (cols["source"] == 1).all()
    assert not cols["goal"][:10, :88].any() and cols["goal"][10, :88].any()
    # skip-by-hash: a second run is a no-op
    assert run_stage("align", StageContext(song=Song(id="twinkle", midi="x"), wd=wd))["skipped"]


def _video_song(tmp_path, nocturne, rendered, sid, tips_offset=OFFSET_S, **kw):
    """A work dir for the full nocturne file (first note at `first` s) whose 'video' starts the
    first note at OFFSET_S (audio) / ``tips_offset`` (fingertips): offset = OFFSET_S - first."""
    import soundfile

    src = _rousseau("nocturne-trimmed.mid")
    wd = _workdir(tmp_path, sid, src)
    first = load_midi(src).first_onset
    soundfile.write(wd.audio, rendered, onsets.SAMPLE_RATE, subtype="FLOAT")
    vt, xyz, valid = _tracks(nocturne, tips_offset, nocturne.duration + tips_offset + 1.0)
    write_table(wd.fingertips, {"frame_index": np.arange(len(vt)), "timestamp": vt,
                                "fingertips": xyz, "valid": valid}, meta={"backend": "synthetic"})
    song = Song(id=sid, midi="x", video="/nonexistent/video.mp4", **kw)
    return wd, song, first


def test_stage_with_video(tmp_path, nocturne, rendered):
    wd, song, first = _video_song(tmp_path, nocturne, rendered, "noct")
    rep = run_stage("align", StageContext(song=song, wd=wd))
    want = OFFSET_S - first
    assert abs(rep["audio"]["offset_s"] - want) < TOL_S
    assert abs(rep["visual"]["offset_s"] - want) < TOL_S
    assert rep["method"] in ("audio", "visual") and abs(rep["offset_s"] - want) < TOL_S
    assert "disagreement_s" in rep and not any("disagree" in w for w in rep["warnings"])
    _check_outputs(wd, rep)
    # The episode starts at the first note that the video shows.
    assert rep["episode_start_midi_s"] == pytest.approx(first, abs=1e-6)
    assert rep["notes_explained"] > 0.9
    cols, _ = read_table(wd.trajectory)
    assert (cols["source"] == 0).mean() > 0.9
    notes, _ = read_table(wd.notes)
    assert notes["explained"].mean() > 0.9 and (notes["source"] == 0).mean() > 0.9
    # Video fingertips at a pressing step sit on the pressed key (within tracking noise).
    from pandora_data.piano import geometry

    t, f = np.nonzero(cols["key_of_finger"] >= 0)
    keys = cols["key_of_finger"][t, f]
    d = np.abs(cols["fingertips"][t, f, 1] - geometry().center[keys, 1])
    assert np.median(d) < 0.01


def test_stage_octave_search(tmp_path, nocturne, rendered):
    from dataclasses import replace

    notes = nocturne.notes.copy()
    notes["pitch"] += 12  # the pianist played an octave higher than the MIDI says
    wd, song, _ = _video_song(tmp_path, replace(nocturne, notes=notes), rendered, "oct")
    rep = run_stage("align", StageContext(song=song, wd=wd))
    assert rep["octave_shift_auto"] == 1 and rep["transposition_semitones"] == 12
    assert rep["notes_explained"] > 0.9
    assert load_midi(wd.aligned_midi).pitch.min() == nocturne.pitch.min() + 12


def test_stage_manual_override_and_disagreement(tmp_path, nocturne, rendered):
    wd, song, first = _video_song(tmp_path, nocturne, rendered, "man", offset_s=0.5)
    logs: list[str] = []
    rep = run_stage("align", StageContext(song=song, wd=wd, log=logs.append))
    assert rep["method"] == "manual" and rep["offset_s"] == 0.5 and rep["confidence"] == 1.0
    wd2, song2, _ = _video_song(tmp_path, nocturne, rendered, "dis", tips_offset=OFFSET_S + 0.3)
    logs.clear()
    rep = run_stage("align", StageContext(song=song2, wd=wd2, log=logs.append))
    assert rep["disagreement_s"] > 0.05
    assert any("disagree" in m for m in logs) and any("disagree" in w for w in rep["warnings"])


# -- real clips (skip when ../shared/fixtures is absent) ------------------------------------------
def _decode_audio(path: Path) -> np.ndarray | None:
    import av

    with av.open(str(path)) as c:
        if not c.streams.audio:
            return None
        res = av.AudioResampler(format="flt", layout="mono", rate=onsets.SAMPLE_RATE)
        out = []
        for fr in c.decode(c.streams.audio[0]):
            out += [f.to_ndarray().reshape(-1) for f in res.resample(fr)]
        out += [f.to_ndarray().reshape(-1) for f in res.resample(None)]
    return np.concatenate(out) if out else None


@pytest.mark.parametrize("clip,transpose",
                         [("overhead_flipped_t13", 1), ("overhead_flipped_v10", 0)])
def test_real_clip_audio_method(clip, transpose):
    wmv, mid = FIXTURES / f"{clip}.wmv", FIXTURES / f"{clip}.mid"
    if not wmv.exists() or not mid.exists():
        pytest.skip("../shared/fixtures/piano absent")
    audio = _decode_audio(wmv)
    if audio is None:
        pytest.skip(f"{wmv.name} has no audio track: the audio method cannot run on it")
    e = onsets.estimate_offset(audio, load_midi(mid, transpose=transpose))
    print(f"{clip}: audio offset {e.lag_s:.3f} s, confidence {e.confidence:.2f}")
    assert np.isfinite(e.lag_s)


@pytest.mark.slow
@pytest.mark.fixtures
def test_real_clip_t13_visual_offset_and_fingering(tmp_path):
    """Full front-end + align on the real clip; the dataset's note "30" / "0:0:2:1" reads as
    30 fps, MIDI start at 0 h 0 min 2 s + 1 frame = 2.033 s of video."""
    from pandora_data.runner import run_songs

    wmv, mid = FIXTURES / "overhead_flipped_t13.wmv", FIXTURES / "overhead_flipped_t13.mid"
    note = FIXTURES / "overhead_flipped_t13.offset.txt"
    if not (wmv.exists() and mid.exists() and note.exists()):
        pytest.skip("../shared/fixtures/piano absent")
    fps_line, stamp = note.read_text().split()
    h, m, s, f = (int(x) for x in stamp.split(":"))
    dataset_offset = 3600 * h + 60 * m + s + f / float(fps_line)
    song = Song(id="t13", midi=str(mid), video=str(wmv))
    res = run_songs([song], tmp_path, ["fetch", "track", "calibrate", "depth", "align"],
                    show_progress=False)
    if not res[0].ok:
        pytest.skip(f"video front-end could not run here: {res[0].error}")
    rep = res[0].reports["align"]
    print(f"t13: offset {rep['offset_s']:.3f} s ({rep['method']}, conf {rep['confidence']:.2f}), "
          f"dataset {dataset_offset:.3f} s, notes_explained {rep['notes_explained']:.2f}, "
          f"octave shift {rep['octave_shift_auto']}")
    assert rep["octave_shift_auto"] == 1  # the MIDI is an octave low against the keys played
    assert abs(rep["offset_s"] - dataset_offset) < 0.15
    assert rep["notes_explained"] > 0.6


def test_video_fingertips_interpolated_across_missing_detections_are_marked_filled():
    from pandora_data.music.alignment import filled

    fp_t = np.arange(10) / 30.0  # a 30 fps video
    xyz = np.zeros((10, 10, 3))
    valid = np.ones((10, 10), dtype=bool)
    valid[3:7, 2] = False  # finger 2 not detected for 4 frames
    times = np.array([1, 4.5, 8]) / 30.0
    out = filled(times, fp_t, xyz, valid)
    assert not out[:, [0, 1, 3]].any()  # measured (or interpolated between neighbours)
    assert out[:, 2].tolist() == [False, True, False]
