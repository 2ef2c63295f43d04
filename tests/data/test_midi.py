"""MIDI parsing and validation (pandora_data.music.midi)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pretty_midi
import pytest

from pandora_data.errors import PandoraError
from pandora_data.music.midi import MAX_DURATION_S, load_midi

FIXTURES = Path(__file__).resolve().parents[2] / "../shared/fixtures/piano"


def _rousseau(name: str) -> Path:
    import robopianist

    p = Path(robopianist.__file__).parent / "music/data/rousseau" / name
    assert p.exists(), p
    return p


def _write(path: Path, notes: list[tuple[int, float, float]], sustain=()) -> Path:
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(program=0)
    for p, s, e in notes:
        inst.notes.append(pretty_midi.Note(velocity=80, pitch=p, start=s, end=e))
    for t, v in sustain:
        inst.control_changes.append(pretty_midi.ControlChange(64, v, t))
    pm.instruments.append(inst)
    pm.write(str(path))
    return path


def test_bundled_twinkle_parses():
    song = load_midi(_rousseau("twinkle-twinkle-trimmed.mid"))
    pm = pretty_midi.PrettyMIDI(str(_rousseau("twinkle-twinkle-trimmed.mid")))
    assert song.n_notes == sum(len(i.notes) for i in pm.instruments)
    assert song.duration == pytest.approx(max(n.end for i in pm.instruments for n in i.notes))
    assert np.all(np.diff(song.onset_s) >= 0)
    assert len(song.sustain) > 0 and np.all(song.sustain[:, 1] > song.sustain[:, 0])
    assert song.tempo_bpm[1][0] == pytest.approx(120.0)


def test_sustain_threshold_and_open_pedal(tmp_path):
    p = _write(tmp_path / "s.mid", [(60, 0.0, 2.0)], sustain=[(0.5, 64), (1.0, 63), (1.5, 100)])
    song = load_midi(p)
    np.testing.assert_allclose(song.sustain, [[0.5, 1.0], [1.5, 2.0]], atol=2e-3)


@pytest.mark.parametrize("case", ["garbage", "empty", "no_notes", "too_long", "low_pitch"])
def test_bad_midi_one_line_error(tmp_path, case):
    p = tmp_path / f"{case}.mid"
    if case == "garbage":
        p.write_bytes(b"this is not a midi file at all")
    elif case == "empty":
        p.write_bytes(b"")
    elif case == "no_notes":
        _write(p, [])
    elif case == "too_long":
        _write(p, [(60, 0.0, 1.0), (62, MAX_DURATION_S + 5, MAX_DURATION_S + 6)])
    else:
        _write(p, [(60, 0.0, 1.0), (12, 1.0, 2.0)])
    with pytest.raises(PandoraError) as ei:
        load_midi(p)
    msg = str(ei.value)
    assert "\n" not in msg and str(p) in msg


def test_transpose_and_octave_fix(tmp_path):
    p = _write(tmp_path / "t.mid", [(60, 0.0, 1.0), (12, 1.0, 2.0), (20, 2.0, 3.0)])
    up = load_midi(p, transpose=1)
    assert sorted(up.pitch.tolist()) == [24, 32, 72] and up.transpose_semitones == 12
    fixed = load_midi(p, fix_octaves=True)
    assert sorted(fixed.pitch.tolist()) == [24, 32, 60] and fixed.octave_fixed == 2
    with pytest.raises(PandoraError, match="outside"):
        load_midi(_write(tmp_path / "h.mid", [(60, 0, 1)]), transpose=5)


def test_cut_shifts_and_clips(tmp_path):
    p = _write(tmp_path / "c.mid", [(60, 1.0, 2.0), (62, 2.0, 5.0), (64, 6.0, 7.0)],
               sustain=[(1.5, 127), (4.0, 0)])
    c = load_midi(p).cut(1.5, 4.5)
    assert c.pitch.tolist() == [62]
    np.testing.assert_allclose([c.onset_s[0], c.offset_s[0]], [0.5, 3.0], atol=2e-3)
    np.testing.assert_allclose(c.sustain, [[0.0, 2.5]], atol=2e-3)


def test_fixture_t13_needs_octave_handling():
    p = FIXTURES / "overhead_flipped_t13.mid"
    if not p.exists():
        pytest.skip("../shared/fixtures/piano absent")
    with pytest.raises(PandoraError, match="transpose"):
        load_midi(p)
    assert load_midi(p, transpose=1).pitch.max() <= 108
    assert load_midi(p, fix_octaves=True).octave_fixed == 3
