"""R_audio: the strict ordering exact > slightly late > octave off > wrong notes > silence."""

from __future__ import annotations

import numpy as np
import pytest

from pandora_data.errors import PandoraError
from pandora_policy.rewards import audio as A

DT = 0.05
STEPS = 80
SLIGHTLY_LATE_STEPS = 2  # 0.1 s
WRONG_SHIFTS = (-5, -3, -2, -1, 1, 2, 3, 4, 7)  # never an octave


def _song(seed: int) -> list[tuple[int, int, int]]:
    """(pitch, onset step, length in steps) of a random melody with some bass notes."""
    rng = np.random.default_rng(seed)
    notes, t = [], 0
    while t < STEPS - 8:
        d = int(rng.integers(3, 8))
        p = int(rng.integers(55, 80))
        notes.append((p, t, d - 1))
        if rng.random() < 0.4:
            notes.append((p - 12 - int(rng.integers(0, 5)), t, d + 4))
        t += d
    return notes


def _roll(notes, delay: int = 0, transpose=None) -> np.ndarray:
    roll = np.zeros((STEPS, 88), dtype=bool)
    for i, (p, t, d) in enumerate(notes):
        q = p + (0 if transpose is None else int(transpose[i]))
        s = min(STEPS, t + delay)
        roll[s : min(STEPS, s + d), q - 21] = True
    return roll


def _cases(seed: int) -> dict[str, np.ndarray]:
    notes = _song(seed)
    rng = np.random.default_rng(seed + 100)
    return {
        "exact": _roll(notes),
        "late": _roll(notes, delay=SLIGHTLY_LATE_STEPS),
        "octave": _roll(notes, transpose=np.full(len(notes), 12)),
        "wrong": _roll(notes, transpose=rng.choice(WRONG_SHIFTS, size=len(notes))),
        "silence": np.zeros((STEPS, 88), dtype=bool),
    }


@pytest.mark.parametrize("synth", ["fluidsynth", "numpy"])
@pytest.mark.parametrize("seed", [0, 1])
def test_strict_ordering(synth, seed):
    if synth == "fluidsynth" and not A.fluidsynth_available():
        pytest.skip("libfluidsynth not loadable")
    cases = _cases(seed)
    scores = {n: A.audio_reward(cases["exact"], r, DT, synth=synth) for n, r in cases.items()}
    order = ["exact", "late", "octave", "wrong", "silence"]
    cos = [scores[n].cosine for n in order]
    nsd = [scores[n].neg_sq_dist for n in order]
    assert all(a > b for a, b in zip(cos, cos[1:], strict=False)), dict(zip(order, cos, strict=True))
    assert all(a > b for a, b in zip(nsd, nsd[1:], strict=False)), dict(zip(order, nsd, strict=True))
    assert cos[0] == pytest.approx(1.0) and nsd[0] == pytest.approx(0.0)
    assert all(s.synth == synth for s in scores.values())
    assert all(0.0 <= c <= 1.0 + 1e-9 for c in cos)


def test_fallback_synth_named_when_fluidsynth_missing(monkeypatch):
    monkeypatch.setattr(A, "fluidsynth_available", lambda: False)
    roll = np.zeros((20, 88), dtype=bool)
    roll[2:8, 39] = True
    score = A.audio_reward(roll, roll, DT)  # synth="auto"
    assert score.synth == "numpy"
    assert score.to_dict()["synth"] == "numpy"
    with pytest.raises(PandoraError, match="libfluidsynth"):
        A.render(A.roll_to_midi(roll, DT), 1.0, "fluidsynth")


def test_roll_to_midi_notes_and_pedal():
    roll = np.zeros((10, 88), dtype=bool)
    roll[1:4, 39] = True
    roll[5:6, 39] = True  # re-struck after a gap: a second note
    sustain = np.zeros(10)
    sustain[2:7] = 1
    pm = A.roll_to_midi(roll, DT, sustain)
    notes = pm.instruments[0].notes
    assert [(n.pitch, round(n.start, 3), round(n.end, 3)) for n in notes] == [
        (60, 0.05, 0.2), (60, 0.25, 0.3)]
    ccs = [(c.number, c.value, round(c.time, 3)) for c in pm.instruments[0].control_changes]
    assert ccs == [(64, 127, 0.1), (64, 0, 0.35)]


def test_numpy_synth_pitch_and_silence():
    roll = np.zeros((20, 88), dtype=bool)
    roll[0:10, 48] = True  # A4 = 440 Hz
    audio, name = A.render(A.roll_to_midi(roll, DT), 1.0, "numpy")
    assert name == "numpy" and audio.shape == (A.SAMPLE_RATE_HZ,)
    spec = np.abs(np.fft.rfft(audio[: A.SAMPLE_RATE_HZ // 2]))
    freqs = np.fft.rfftfreq(A.SAMPLE_RATE_HZ // 2, 1 / A.SAMPLE_RATE_HZ)
    assert abs(freqs[spec.argmax()] - 440.0) < 5.0
    silent, _ = A.render(A.roll_to_midi(np.zeros((20, 88)), DT), 1.0, "numpy")
    assert not silent.any()
    both_silent = A.audio_reward(np.zeros((20, 88)), np.zeros((20, 88)), DT, synth="numpy")
    assert both_silent.cosine == 1.0 and both_silent.neg_sq_dist == 0.0
