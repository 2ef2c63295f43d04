"""R_audio: how a performance sounds against its target, scored per window.

Both the target (the goal piano roll) and the performance (the simulated key-state sequence) are
turned into MIDI, rendered to audio with the same synthesiser, and compared window by window on
features chosen so that the ordering

    exact performance > same notes slightly late > one octave off > wrong notes > silence

holds strictly (raw MFCC cosine does not: it barely separates silence from music). Per window the
feature vector concatenates

* a pitch profile: the window's mean log-compressed constant-Q spectrum, one bin per piano key
  (A0..C8), unit-normalised -- octave-sensitive, and an octave error still shares harmonics;
* a chroma profile: the pitch profile folded to 12 pitch classes, unit-normalised -- an octave
  error keeps it, wrong notes do not;
* an onset profile: positive spectral flux per sub-block, scaled by the peak flux of the two signals --
  notes struck at the right moments;
* an energy envelope: frame log-energy per sub-block mapped to [0, 1] from a dB floor -- sound
  where sound belongs, and the part that puts wrong notes above silence.

Timing tolerance: a performed window may slide up to 0.15 s against the target's window, at a
cost linear in the lag, and the best lag counts -- so notes a control step or two late lose a
little (strictly less than exact), far less than any pitch error.

The similarity is silence-aware: a window silent in both signals scores 1 (cosine) / 0 (distance),
a window silent in only one gets the cosine 0 and the full distance. Two scores per window are
reported: cosine similarity (in [0, 1], the features being non-negative) and negative squared
distance (<= 0).

Synthesis uses FluidSynth (pyfluidsynth, through pretty_midi) with pretty_midi's bundled GM
soundfont (TimGM6mb.sf2); when libfluidsynth cannot be loaded a pure-numpy additive synth (decaying
harmonics) takes over, and the result names which one was used.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass

import numpy as np

from pandora_data.piano import LOWEST_PITCH, NUM_KEYS

SAMPLE_RATE_HZ = 20480  # 1024 samples per 20 Hz control step; hop 256 -> 4 frames per step.
_HOP = 256  # samples per feature frame (12.5 ms); a multiple of 2**7 as the 7-octave CQT needs.
_BINS_PER_SEMITONE = 3  # CQT resolution; only each key's centre bin is kept (less leakage).
_CQT_FMIN_HZ = 27.5  # A0, the lowest piano key.
_LOG_COMPRESSION = 10.0  # log1p(gamma * |CQT|): compresses dynamics so quiet partials count.
_ENERGY_FLOOR_DB = -60.0  # frame RMS (dB re full scale) mapped to 0 in the energy envelope.
_SILENCE_DB = -50.0  # a window whose loudest frame is below this is silent.
_SUB_BLOCKS = 5  # energy/onset envelope resolution within a window.
_ONSET_SMOOTH_S = 0.05  # Gaussian smoothing of the onset strength: a few-ms shift is no miss.
# Timing tolerance: each performed window may slide up to _MAX_LAG_S against the target's, at a
# cost growing linearly with the lag, so "slightly late" is far closer than any pitch error but
# still strictly below exact.
_MAX_LAG_S = 0.15
_LAG_STEP_FRAMES = 2
_LAG_COST_COS = 0.05  # cosine lost at the full lag
_LAG_COST_DIST = 0.2  # squared distance added at the full lag
_SILENT_DB_PAD = -200.0  # energy of the frames a lag shifts in from outside the signal
_RELEASE_S = 0.3  # extra audio rendered after the last step so releases are heard.
_DEFAULT_VELOCITY = 80  # key states carry no velocity; both renders use the same one.
_SUSTAIN_CC = 64
_SUSTAIN_ON = 127
_PIANO_PROGRAM = 0  # GM Acoustic Grand Piano.
# pretty_midi returns FluidSynth's output on a 16-bit-like scale; a fixed gain (never per-signal
# normalisation, which would make a quiet performance as loud as a full one) brings a mezzo-forte
# note to about -25 dBFS, the level of the numpy synth.
_FLUIDSYNTH_GAIN = 1.0 / 2048.0

# Feature-group weights (tuned on random melodies with both synths): the onset and energy groups
# carry enough weight that wrong-but-timely notes stay closer to the target than silence under
# the squared distance, while the pitch and chroma groups keep pitch errors below timing errors.
_W_PITCH = 1.0
_W_CHROMA = 1.0
_W_ONSET = 0.6
_W_ENERGY = 0.8

# numpy fallback synth: harmonic amplitudes ~ 1/k, exponential decay while held, fast release.
_NP_HARMONICS = 6
_NP_DECAY_S = 0.8
_NP_RELEASE_S = 0.08
_NP_GAIN = 0.15


@dataclass
class AudioScore:
    """Audio similarity of a performance to its target.

    Attributes:
        cosine: mean per-window silence-aware cosine similarity, in [0, 1].
        neg_sq_dist: mean per-window negative squared feature distance (<= 0).
        cosine_windows: (W,) per-window cosine.
        neg_sq_dist_windows: (W,) per-window negative squared distance.
        synth: "fluidsynth" or "numpy".
        window_s: window length (s).
    """

    cosine: float
    neg_sq_dist: float
    cosine_windows: np.ndarray
    neg_sq_dist_windows: np.ndarray
    synth: str
    window_s: float

    def to_dict(self) -> dict:
        return {
            "cosine": float(self.cosine),
            "neg_sq_dist": float(self.neg_sq_dist),
            "windows": int(len(self.cosine_windows)),
            "window_s": float(self.window_s),
            "synth": self.synth,
        }


# ----------------------------------------------------------------------------------------- MIDI


def roll_to_midi(
    keys: np.ndarray,
    dt: float,
    sustain: np.ndarray | None = None,
    velocity: int = _DEFAULT_VELOCITY,
):
    """Build a piano MIDI from a key roll: a note per run of consecutive "on" steps.

    Args:
        keys: (T, 88) bool/float key roll (goal or simulated key states); > 0.5 is "on".
        dt: step length (s).
        sustain: optional (T,) sustain pedal state; > 0.5 is down (CC64).
        velocity: MIDI velocity of every note.

    Returns:
        A ``pretty_midi.PrettyMIDI`` with one piano instrument.
    """
    import pretty_midi

    on = np.asarray(keys) > 0.5
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(program=_PIANO_PROGRAM)
    padded = np.zeros((on.shape[0] + 2, on.shape[1]), dtype=np.int8)
    padded[1:-1] = on
    edges = np.diff(padded, axis=0)  # +1 at onset step, -1 after the last "on" step.
    for key in range(on.shape[1]):
        starts = np.nonzero(edges[:, key] == 1)[0]
        ends = np.nonzero(edges[:, key] == -1)[0]
        for s, e in zip(starts, ends, strict=True):
            pitch = LOWEST_PITCH + key
            inst.notes.append(pretty_midi.Note(velocity, pitch, s * dt, e * dt))
    if sustain is not None:
        ped = np.asarray(sustain) > 0.5
        prev = False
        for t, down in enumerate(ped):
            if down != prev:
                value = _SUSTAIN_ON if down else 0
                inst.control_changes.append(pretty_midi.ControlChange(_SUSTAIN_CC, value, t * dt))
                prev = bool(down)
    inst.notes.sort(key=lambda n: (n.start, n.pitch))
    pm.instruments.append(inst)
    return pm


# ------------------------------------------------------------------------------------ synthesis


@functools.cache
def fluidsynth_available() -> bool:
    """True when pyfluidsynth imports and libfluidsynth loads (pretty_midi's check)."""
    try:
        from pretty_midi import fluidsynth as pm_fluidsynth

        return bool(pm_fluidsynth._HAS_FLUIDSYNTH)
    except Exception:  # noqa: BLE001 -- any loader failure means "not available".
        return False


def _fit(audio: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros(n, dtype=np.float32)
    m = min(n, len(audio))
    out[:m] = audio[:m]
    return out


def synth_numpy(pm, duration_s: float, sr: int = SAMPLE_RATE_HZ) -> np.ndarray:
    """Pure-numpy piano-like synth: decaying harmonics per note, sustain pedal honoured.

    Args:
        pm: ``pretty_midi.PrettyMIDI``.
        duration_s: length of the output (s).
        sr: sample rate (Hz).

    Returns:
        (round(duration_s * sr),) float32 audio.
    """
    n = int(round(duration_s * sr))
    out = np.zeros(n, dtype=np.float64)
    for inst in pm.instruments:
        pedal = sorted((cc.time, cc.value >= 64) for cc in inst.control_changes
                       if cc.number == _SUSTAIN_CC)
        for note in inst.notes:
            end = note.end
            # With the pedal down at note-off, the string rings until the pedal lifts.
            down = False
            for t, is_down in pedal:
                if t <= note.end:
                    down = is_down
            if down:
                later = [t for t, is_down in pedal if t > note.end and not is_down]
                end = later[0] if later else duration_s
            s0 = int(note.start * sr)
            s1 = min(n, int((end + _NP_RELEASE_S * 5) * sr))
            if s0 >= n or s1 <= s0:
                continue
            t = np.arange(s1 - s0) / sr
            f0 = 440.0 * 2.0 ** ((note.pitch - 69) / 12.0)
            env = np.exp(-t / _NP_DECAY_S)
            held = end - note.start
            rel = t > held
            env[rel] *= np.exp(-(t[rel] - held) / _NP_RELEASE_S)
            wave = np.zeros_like(t)
            for k in range(1, _NP_HARMONICS + 1):
                if k * f0 < sr / 2:
                    wave += np.sin(2 * np.pi * k * f0 * t) / k
            out[s0:s1] += _NP_GAIN * (note.velocity / 127.0) * env * wave
    return out.astype(np.float32)


def synth_fluidsynth(pm, duration_s: float, sr: int = SAMPLE_RATE_HZ) -> np.ndarray:
    """FluidSynth render with pretty_midi's bundled GM soundfont, unnormalised (levels matter)."""
    n = int(round(duration_s * sr))
    out = np.zeros(n, dtype=np.float32)
    for inst in pm.instruments:
        if inst.notes:
            wave = np.asarray(inst.fluidsynth(fs=sr), dtype=np.float32) * _FLUIDSYNTH_GAIN
            out += _fit(wave, n)
    return out


def render(pm, duration_s: float, synth: str = "auto", sr: int = SAMPLE_RATE_HZ):
    """Render MIDI to audio.

    Args:
        pm: ``pretty_midi.PrettyMIDI``.
        duration_s: output length (s).
        synth: "auto" (FluidSynth when available, else numpy), "fluidsynth" or "numpy".
        sr: sample rate (Hz).

    Returns:
        (audio (N,) float32, synth name used).
    """
    if synth == "auto":
        synth = "fluidsynth" if fluidsynth_available() else "numpy"
    if synth == "fluidsynth":
        if not fluidsynth_available():
            from pandora_data.errors import PandoraError

            raise PandoraError(
                "audio synth 'fluidsynth' requested but libfluidsynth cannot be loaded; "
                "install libfluidsynth3 (apt) or use synth='numpy'"
            )
        return synth_fluidsynth(pm, duration_s, sr), "fluidsynth"
    if synth == "numpy":
        return synth_numpy(pm, duration_s, sr), "numpy"
    raise ValueError(f"unknown synth {synth!r}: use auto, fluidsynth or numpy")


# ------------------------------------------------------------------------------------- features


@dataclass
class FrameFeatures:
    """Frame-level features of one audio signal (frames at ``_HOP`` samples).

    Attributes:
        logcqt: (F, 88) log-compressed CQT magnitude, one bin per piano key.
        flux: (F,) positive spectral flux of ``logcqt`` (onset strength).
        energy_db: (F,) frame RMS in dB re full scale.
    """

    logcqt: np.ndarray
    flux: np.ndarray
    energy_db: np.ndarray


def frame_features(audio: np.ndarray, sr: int = SAMPLE_RATE_HZ) -> FrameFeatures:
    """CQT, onset strength and log-energy per frame (librosa)."""
    import librosa

    audio = np.asarray(audio, dtype=np.float32)
    n_frames = 1 + len(audio) // _HOP
    with warnings.catch_warnings():
        # librosa warns that its top-octave FFT exceeds very short (sub-second) signals; the
        # result is still correct, just zero-padded.
        warnings.filterwarnings("ignore", message="n_fft=.*too large", category=UserWarning)
        cqt = np.abs(
            librosa.cqt(
                audio, sr=sr, hop_length=_HOP, fmin=_CQT_FMIN_HZ,
                n_bins=NUM_KEYS * _BINS_PER_SEMITONE, bins_per_octave=12 * _BINS_PER_SEMITONE,
            )
        ).T[:n_frames, ::_BINS_PER_SEMITONE]
    logcqt = np.log1p(_LOG_COMPRESSION * cqt)
    flux = librosa.onset.onset_strength(
        S=logcqt.T, sr=sr, hop_length=_HOP, lag=1, max_size=1, aggregate=np.sum, center=False
    )[:n_frames]
    flux = _fit(flux, n_frames)
    if _ONSET_SMOOTH_S > 0:
        from scipy.ndimage import gaussian_filter1d

        flux = gaussian_filter1d(flux, _ONSET_SMOOTH_S * sr / _HOP, mode="constant")
    rms = librosa.feature.rms(y=audio, frame_length=2 * _HOP, hop_length=_HOP)[0][:n_frames]
    energy_db = 20.0 * np.log10(np.maximum(_fit(rms, n_frames), 1e-10))
    return FrameFeatures(logcqt=logcqt, flux=flux, energy_db=energy_db)


def _unit(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x)
    return x / n if n > 0 else np.zeros_like(x)


def _blocks(x: np.ndarray, reduce) -> np.ndarray:
    parts = np.array_split(x, _SUB_BLOCKS)
    return np.array([reduce(p) if len(p) else 0.0 for p in parts])


def window_vectors(
    feats: FrameFeatures, frames_per_window: int, n_windows: int, flux_scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-window feature vectors and silence flags.

    Args:
        feats: frame features.
        frames_per_window: frames in a window.
        n_windows: number of windows.
        flux_scale: divisor of the onset profile (the target's loudest frame flux), shared by
            target and performance so they are on one scale.

    Returns:
        (vectors (W, D), silent (W,) bool).
    """
    vecs, silent = [], []
    for w in range(n_windows):
        sl = slice(w * frames_per_window, (w + 1) * frames_per_window)
        c, fl, e = feats.logcqt[sl], feats.flux[sl], feats.energy_db[sl]
        is_silent = len(e) == 0 or float(e.max()) < _SILENCE_DB
        if is_silent:
            dim = NUM_KEYS + 12 + 2 * _SUB_BLOCKS
            vecs.append(np.zeros(dim))
            silent.append(True)
            continue
        pitch = c.mean(axis=0)
        chroma = np.zeros(12)
        np.add.at(chroma, (np.arange(NUM_KEYS) + LOWEST_PITCH) % 12, pitch)
        onset = np.clip(_blocks(fl, np.max) / flux_scale, 0.0, 1.0)
        energy = np.clip((_blocks(e, np.mean) - _ENERGY_FLOOR_DB) / -_ENERGY_FLOOR_DB, 0.0, 1.0)
        vecs.append(np.concatenate([
            _W_PITCH * _unit(pitch), _W_CHROMA * _unit(chroma), _W_ONSET * onset,
            _W_ENERGY * energy,
        ]))
        silent.append(False)
    return np.array(vecs), np.array(silent, dtype=bool)


def compare_windows(
    target: np.ndarray, t_silent: np.ndarray, perf: np.ndarray, p_silent: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Silence-aware cosine and negative squared distance per window.

    Returns:
        (cosine (W,), neg_sq_dist (W,)).
    """
    dot = (target * perf).sum(axis=1)
    norms = np.linalg.norm(target, axis=1) * np.linalg.norm(perf, axis=1)
    cos = np.where(norms > 0, dot / np.maximum(norms, 1e-12), 0.0)
    cos = np.where(t_silent & p_silent, 1.0, np.where(t_silent ^ p_silent, 0.0, cos))
    nsd = -((target - perf) ** 2).sum(axis=1)
    return cos, nsd


def _shifted(f: FrameFeatures, lag: int) -> FrameFeatures:
    """Features delayed by ``lag`` frames (frame i of the result is frame i + lag of ``f``)."""
    if lag == 0:
        return f

    def shift(x: np.ndarray, pad: float) -> np.ndarray:
        out = np.full_like(x, pad)
        if lag > 0:
            out[: len(x) - lag] = x[lag:]
        else:
            out[-lag:] = x[: len(x) + lag]
        return out

    return FrameFeatures(shift(f.logcqt, 0.0), shift(f.flux, 0.0),
                         shift(f.energy_db, _SILENT_DB_PAD))


def audio_score_signals(
    target_audio: np.ndarray, perf_audio: np.ndarray, window_s: float, synth: str,
    sr: int = SAMPLE_RATE_HZ,
) -> AudioScore:
    """Score two equally long audio signals window by window.

    Each window's score is the best over performed-window lags within +-``_MAX_LAG_S``, less a
    cost linear in the lag (timing tolerance, see the constants).
    """
    ft, fp = frame_features(target_audio, sr), frame_features(perf_audio, sr)
    fpw = max(1, int(round(window_s * sr / _HOP)))
    n_windows = max(1, int(np.ceil(len(ft.energy_db) / fpw)))
    flux_scale = max(float(ft.flux.max()), float(fp.flux.max()), 1e-6)
    vt, st = window_vectors(ft, fpw, n_windows, flux_scale)
    max_lag = int(round(_MAX_LAG_S * sr / _HOP))
    cos = np.full(n_windows, -np.inf)
    nsd = np.full(n_windows, -np.inf)
    for lag in range(-max_lag, max_lag + 1, _LAG_STEP_FRAMES):
        vp, sp = window_vectors(_shifted(fp, lag), fpw, n_windows, flux_scale)
        c, d = compare_windows(vt, st, vp, sp)
        frac = abs(lag) / max(max_lag, 1)
        cos = np.maximum(cos, c - _LAG_COST_COS * frac)
        nsd = np.maximum(nsd, d - _LAG_COST_DIST * frac)
    return AudioScore(float(cos.mean()), float(nsd.mean()), cos, nsd, synth, window_s)


def audio_reward(
    target_keys: np.ndarray,
    perf_keys: np.ndarray,
    dt: float,
    target_sustain: np.ndarray | None = None,
    perf_sustain: np.ndarray | None = None,
    window_s: float = 0.5,
    synth: str = "auto",
    sr: int = SAMPLE_RATE_HZ,
) -> AudioScore:
    """R_audio of a performance: render target and performance, compare per window.

    Args:
        target_keys: (T, 88) goal key roll (current step).
        perf_keys: (T, 88) simulated key states.
        dt: control step (s).
        target_sustain: optional (T,) goal sustain.
        perf_sustain: optional (T,) performed sustain.
        window_s: window length (s); windows tile the episode from t = 0.
        synth: "auto", "fluidsynth" or "numpy".
        sr: sample rate (Hz).

    Returns:
        The :class:`AudioScore`.
    """
    t_steps = np.asarray(target_keys).shape[0]
    if np.asarray(perf_keys).shape[0] != t_steps:
        raise ValueError("target and performed key rolls must have the same number of steps")
    duration = t_steps * dt + _RELEASE_S
    ta, used = render(roll_to_midi(target_keys, dt, target_sustain), duration, synth, sr)
    pa, _ = render(roll_to_midi(perf_keys, dt, perf_sustain), duration, used, sr)
    return audio_score_signals(ta, pa, window_s, used, sr)
