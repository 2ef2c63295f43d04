"""Onset envelopes (audio and MIDI) and their cross-correlation, for the audio alignment method.

Both sides become onset-strength envelopes on one hop grid (10 ms): the video's audio through
librosa's spectral-flux onset strength, the MIDI either through the same function applied to the
MIDI rendered with FluidSynth (General-MIDI piano from pretty_midi's bundled TimGM6mb.sf2; same
timbre processing on both sides) or as velocity-weighted impulses at the note onsets. The lag of
the cross-correlation peak, refined below one hop by a parabola, is the offset.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pandora_data.errors import PandoraError
from pandora_data.music.midi import MidiSong

SAMPLE_RATE = 16000  # Hz; onsets of piano notes need nothing above 8 kHz
HOP = 160  # samples; 10 ms envelope frames
HOP_S = HOP / SAMPLE_RATE
_IMPULSE_SIGMA_S = 0.02  # width of the Gaussian drawn at each MIDI onset (s)
_MIN_OVERLAP = 0.3  # a lag needs this share of the shorter envelope overlapping
_PEAK_EXCLUSION_S = 0.15  # around the best lag, other lags are the same peak
_MAX_VELOCITY = 127.0


@dataclass(frozen=True)
class LagEstimate:
    """Result of matching two envelopes.

    Attributes:
        lag_s: shift of the second envelope that best matches the first (s): a(t) ~ b(t - lag).
        confidence: 0..1, peak correlation times how much the peak stands above the next best.
        peak: normalised correlation at the peak (Pearson over the overlap, -1..1).
        separation: 0..1, 1 - (second peak - median) / (peak - median).
    """

    lag_s: float
    confidence: float
    peak: float
    separation: float


def read_audio(path: Path | str, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Mono float32 samples of a WAV/FLAC file, resampled to ``sr``."""
    import librosa
    import soundfile

    try:
        y, file_sr = soundfile.read(str(path), dtype="float32", always_2d=True)
    except Exception as e:  # noqa: BLE001 - libsndfile errors come as RuntimeError/LibsndfileError
        raise PandoraError(f"{path}: cannot read the audio track ({e}); re-run fetch") from None
    y = y.mean(axis=1)
    if file_sr != sr:
        y = librosa.resample(y, orig_sr=file_sr, target_sr=sr)
    return y.astype(np.float32)


def audio_envelope(y: np.ndarray, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Onset strength of audio samples, one value per ``HOP_S`` from t = 0, normalised to max 1."""
    import librosa

    if sr != SAMPLE_RATE:
        y = librosa.resample(y, orig_sr=sr, target_sr=SAMPLE_RATE)
    env = librosa.onset.onset_strength(y=np.asarray(y, dtype=np.float32), sr=SAMPLE_RATE,
                                       hop_length=HOP, center=True)
    return _unit(env)


def synthesize(song: MidiSong, sr: int = SAMPLE_RATE) -> np.ndarray:
    """The song rendered with FluidSynth (pretty_midi's default GM soundfont), mono float32."""
    import pretty_midi

    pm = pretty_midi.PrettyMIDI(initial_tempo=120.0)
    inst = pretty_midi.Instrument(program=0)
    for n in song.notes:
        inst.notes.append(pretty_midi.Note(int(n["velocity"]), int(n["pitch"]),
                                           float(n["onset_s"]), float(n["offset_s"])))
    for s, e in song.sustain:
        inst.control_changes += [pretty_midi.ControlChange(64, 127, float(s)),
                                 pretty_midi.ControlChange(64, 0, float(e))]
    pm.instruments.append(inst)
    try:
        return pm.fluidsynth(fs=float(sr)).astype(np.float32)
    except (ImportError, OSError, ValueError) as e:
        raise PandoraError(f"FluidSynth could not render the MIDI ({e}); install libfluidsynth3 "
                           "or use align.audio_reference=notes") from None


def midi_envelope(song: MidiSong, reference: str = "synth") -> np.ndarray:
    """Onset envelope of a song on the ``HOP_S`` grid from MIDI time 0.

    Args:
        reference: "synth" (onset strength of the FluidSynth rendering) or "notes"
            (velocity-weighted Gaussians at the note onsets).
    """
    if reference == "synth":
        return audio_envelope(synthesize(song))
    if reference != "notes":
        raise PandoraError(f"align.audio_reference={reference!r}: use 'synth' or 'notes'")
    n = int(np.ceil((song.duration + 1.0) / HOP_S))
    env = np.zeros(n)
    idx = np.clip(np.round(song.onset_s / HOP_S).astype(int), 0, n - 1)
    np.add.at(env, idx, song.velocity / _MAX_VELOCITY)
    k = np.arange(-4, 5) * HOP_S
    kernel = np.exp(-0.5 * (k / _IMPULSE_SIGMA_S) ** 2)
    return _unit(np.convolve(env, kernel, mode="same"))


def _unit(env: np.ndarray) -> np.ndarray:
    env = np.asarray(env, dtype=np.float64)
    m = env.max() if env.size else 0.0
    return env / m if m > 0 else env


def parabolic(y_m: float, y_0: float, y_p: float) -> float:
    """Sub-sample position (-0.5..0.5) of the extremum of a parabola through three samples."""
    den = y_m - 2 * y_0 + y_p
    if den >= 0 or not np.isfinite(den):
        return 0.0
    return float(np.clip(0.5 * (y_m - y_p) / den, -0.5, 0.5))


def normalised_xcorr(a: np.ndarray, b: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """Pearson correlation of a[t] with b[t - lag] over their overlap, for integer lags."""
    from scipy.signal import correlate

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ones_a, ones_b = np.ones_like(a), np.ones_like(b)
    # full correlation index i corresponds to lag = i - (len(b) - 1)
    zero = len(b) - 1
    sab = correlate(a, b, mode="full", method="fft")[zero + lags]
    cnt = correlate(ones_a, ones_b, mode="full", method="fft")[zero + lags]
    sa = correlate(a, ones_b, mode="full", method="fft")[zero + lags]
    sb = correlate(ones_a, b, mode="full", method="fft")[zero + lags]
    saa = correlate(a * a, ones_b, mode="full", method="fft")[zero + lags]
    sbb = correlate(ones_a, b * b, mode="full", method="fft")[zero + lags]
    cnt = np.maximum(np.round(cnt), 1.0)
    cov = sab - sa * sb / cnt
    va = np.maximum(saa - sa * sa / cnt, 1e-12)
    vb = np.maximum(sbb - sb * sb / cnt, 1e-12)
    return cov / np.sqrt(va * vb)


def best_lag(scores: np.ndarray, lags: np.ndarray, step_s: float, quality: float | None = None
             ) -> LagEstimate:
    """Peak of a score-per-lag curve with sub-step refinement and a 0..1 confidence.

    Args:
        scores: score for each lag (higher is better).
        lags: integer lags (steps of ``step_s``).
        quality: 0..1 factor of how good the peak is in absolute terms (defaults to the peak).
    """
    i = int(np.argmax(scores))
    frac = parabolic(scores[i - 1], scores[i], scores[i + 1]) if 0 < i < len(scores) - 1 else 0.0
    peak = float(scores[i])
    excl = int(round(_PEAK_EXCLUSION_S / step_s))
    mask = np.abs(lags - lags[i]) > excl
    med = float(np.median(scores))
    second = float(scores[mask].max()) if mask.any() else med
    sep = float(np.clip(1.0 - (second - med) / max(peak - med, 1e-9), 0.0, 1.0))
    q = float(np.clip(peak if quality is None else quality, 0.0, 1.0))
    return LagEstimate(lag_s=float((lags[i] + frac) * step_s), confidence=q * sep, peak=peak,
                       separation=sep)


def lag_range(n_a: int, n_b: int, min_overlap: float = _MIN_OVERLAP,
              around: int | None = None, radius: int | None = None) -> np.ndarray:
    """Integer lags where a[t] and b[t - lag] overlap by at least ``min_overlap`` of the shorter."""
    need = int(np.ceil(min_overlap * min(n_a, n_b)))
    lo, hi = -(n_b - need), n_a - need
    if around is not None and radius is not None:
        lo, hi = max(lo, around - radius), min(hi, around + radius)
    if hi - lo < 2:
        raise PandoraError("the audio and the MIDI barely overlap in time; check the song's files")
    return np.arange(lo, hi + 1)


def estimate_offset(audio: np.ndarray, song: MidiSong, sr: int = SAMPLE_RATE,
                    reference: str = "synth", search: tuple[float, float] | None = None
                    ) -> LagEstimate:
    """Video-time offset of MIDI time 0 from the video's audio (t_video = t_midi + lag_s).

    Args:
        audio: mono samples of the video's audio track (video time 0 at sample 0).
        song: the MIDI song.
        sr: sample rate of ``audio``.
        reference: MIDI envelope kind, see :func:`midi_envelope`.
        search: optional (centre_s, radius_s) to restrict the lags searched.
    """
    a = audio_envelope(audio, sr)
    b = midi_envelope(song, reference)
    return match_envelopes(a, b, search)


def match_envelopes(a: np.ndarray, b: np.ndarray, search: tuple[float, float] | None = None
                    ) -> LagEstimate:
    """Lag of envelope ``b`` (MIDI) inside envelope ``a`` (audio), both on the ``HOP_S`` grid."""
    if search is None:
        lags = lag_range(len(a), len(b))
    else:
        lags = lag_range(len(a), len(b), min_overlap=0.0, around=int(round(search[0] / HOP_S)),
                         radius=int(round(search[1] / HOP_S)))
    scores = normalised_xcorr(a, b, lags)
    # Only lags that put enough of the MIDI's onsets inside the audio count (not its silences).
    from scipy.signal import correlate

    inside = correlate(np.ones(len(a)), b, mode="full", method="fft")[len(b) - 1 + lags]
    enough = inside >= _MIN_OVERLAP * float(b.sum())
    if not enough.any():
        raise PandoraError("the audio and the MIDI barely overlap in time; check the song's files")
    return best_lag(scores[enough], lags[enough], HOP_S)
