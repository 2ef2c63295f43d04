"""Fingering from tracked fingertips, and the visual MIDI<->video offset.

Fingering: each note is given one of the 10 fingers (0-4 right thumb->little, 5-9 left) from the
fingertips at its onset. A finger's cost for a note is its squared distance (in 1 cm units) from
the key's top footprint in the piano plane plus its height above the key top; chords (notes
starting within ``CHORD_WINDOW_S``) are assigned jointly with distinct fingers, and a Viterbi pass
over the chords adds ergonomic transition costs (a finger still holding one key cannot strike
another; fingers of one hand keep their order along the keyboard). Nothing ever prompts: a note no
tracked finger explains is still given the most plausible finger, with a low confidence and
``explained = False``.

Visual offset: the lag that maximises agreement between "a fingertip is low over key k" and "key k
sounds" (plus fingertips coming down onto a key at its onsets), searched over all lags by FFT
cross-correlation on a 10 ms grid, with sub-step refinement.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from pandora_data.errors import PandoraError
from pandora_data.music.midi import MidiSong
from pandora_data.music.onsets import best_lag, lag_range
from pandora_data.piano import LOWEST_PITCH, NUM_KEYS, geometry
from pandora_data.schema import FINGERS_PER_HAND, NUM_FINGERS

CHORD_WINDOW_S = 0.03  # notes this close together count as one chord
_SIGMA_XY_M = 0.01  # lateral distance scale of the finger cost
_SIGMA_Z_M = 0.01  # height-above-key scale
_INVALID_COST = 36.0  # an untracked finger costs like one 6 cm away
_TOP_K = 3  # candidate fingers per note in a chord
_MAX_STATES = 16  # candidate chord assignments kept per chord
_W_HELD = 10.0  # finger already holding another key
# Legato playing overlaps consecutive notes by tens of ms (and the MIDI-only planner lifts a finger a
# control step early), so a finger only counts as holding a key when the overlap is longer.
_LEGATO_OVERLAP_S = 0.1
_W_ORDER = 2.0  # two fingers of one hand in the wrong order along the keyboard
_SOFTMAX_T = 2.0  # temperature of the per-note confidence (cost units)
_MAX_INTERP_GAP_S = 0.15  # fingertip samples further apart than this are not interpolated

GRID_S = 0.01  # visual method time grid (s)
_LOW_H_M = 0.02  # a fingertip this far above its "on the key" height or lower counts as on it
_FLOOR_PERCENTILE = 5.0  # a finger's "on the key" height, when depth sits above the key tops
_FOOT_MARGIN_M = 0.003  # footprint tolerance of the visual method
_W_DOWN = 0.5  # weight of the "finger comes down at the onset" term
_ONSET_SIGMA_S = 0.03
_MIN_MUSIC_SHARE = 0.3  # a lag must put this share of the sounding notes inside the video


@dataclass(frozen=True)
class Fingering:
    """Per-note fingering from video.

    Attributes:
        finger: (n,) int64 finger 0-9.
        confidence: (n,) float32 0..1 (softmax weight of the chosen finger among all ten).
        explained: (n,) bool, the chosen fingertip was tracked and lay within half a key width of
            the key's footprint at the onset.
        distance_m: (n,) float32 lateral distance of the chosen fingertip to the key footprint
            (inf if untracked).
    """

    finger: np.ndarray
    confidence: np.ndarray
    explained: np.ndarray
    distance_m: np.ndarray


def sample(times: np.ndarray, fp_t: np.ndarray, fp_xyz: np.ndarray, fp_valid: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """Fingertips at ``times`` by linear interpolation between valid samples.

    Args:
        times: (m,) query times (s, the fingertips' clock).
        fp_t: (N,) sample times, increasing.
        fp_xyz: (N, 10, 3) positions; fp_valid: (N, 10) bool.

    Returns:
        (m, 10, 3) float64 positions (NaN where invalid) and (m, 10) validity; a query is valid when
        both neighbouring samples are valid and at most ``_MAX_INTERP_GAP_S`` apart (or it hits a
        valid sample exactly).
    """
    times = np.asarray(times, dtype=np.float64)
    out = np.full((len(times), NUM_FINGERS, 3), np.nan)
    ok = np.zeros((len(times), NUM_FINGERS), dtype=bool)
    if len(fp_t) == 0:
        return out, ok
    for f in range(NUM_FINGERS):
        v = fp_valid[:, f] & np.isfinite(fp_xyz[:, f]).all(axis=1)
        t, p = fp_t[v], fp_xyz[v, f].astype(np.float64)
        if len(t) == 0:
            continue
        i = np.searchsorted(t, times)
        i0, i1 = np.clip(i - 1, 0, len(t) - 1), np.clip(i, 0, len(t) - 1)
        exact = np.isclose(t[i1], times, atol=1e-6)
        inside = (i > 0) & (i < len(t)) & ((t[i1] - t[i0]) <= _MAX_INTERP_GAP_S)
        good = inside | exact
        span = np.where(t[i1] > t[i0], t[i1] - t[i0], 1.0)
        a = np.clip((times - t[i0]) / span, 0.0, 1.0)[:, None]
        pos = (1 - a) * p[i0] + a * p[i1]
        pos[exact] = p[i1][exact]
        out[good, f] = pos[good]
        ok[good, f] = True
    return out, ok


def _footprint_distance(xy: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Distance (m) from points (..., 2) to the top rectangles of ``keys`` (broadcast)."""
    g = geometry()
    c, h = g.center[keys, :2], g.half_size[keys, :2]
    d = np.clip(np.abs(xy - c) - h, 0.0, None)
    return np.linalg.norm(d, axis=-1)


def note_costs(song: MidiSong, tips: np.ndarray, valid: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """(n, 10) cost of each finger for each note, and (n, 10) footprint distances (m)."""
    g = geometry()
    keys = song.pitch - LOWEST_PITCH
    xy = np.nan_to_num(tips[..., :2])
    dist = _footprint_distance(xy, keys[:, None])
    above = np.clip(np.nan_to_num(tips[..., 2]) - g.top_z[keys][:, None], 0.0, None)
    cost = (dist / _SIGMA_XY_M) ** 2 + (above / _SIGMA_Z_M) ** 2
    cost = np.where(valid, cost, _INVALID_COST)
    dist = np.where(valid, dist, np.inf)
    return cost, dist


def _chords(onset: np.ndarray) -> list[np.ndarray]:
    order = np.argsort(onset, kind="stable")
    groups: list[list[int]] = []
    for i in order:
        if groups and onset[i] - onset[groups[-1][0]] <= CHORD_WINDOW_S:
            groups[-1].append(int(i))
        else:
            groups.append([int(i)])
    return [np.array(g) for g in groups]


def _order_penalty(fingers: tuple[int, ...], ys: np.ndarray) -> float:
    pen = 0.0
    for (f1, y1), (f2, y2) in itertools.combinations(zip(fingers, ys, strict=True), 2):
        if f1 // FINGERS_PER_HAND != f2 // FINGERS_PER_HAND or f1 == f2:
            continue
        # Right hand: finger number grows with y; left hand: falls with y.
        sign = 1.0 if f1 < 5 else -1.0
        if sign * (f2 - f1) * (y2 - y1) < 0:
            pen += _W_ORDER
    return pen


def _candidates(cost: np.ndarray, ys: np.ndarray) -> list[tuple[tuple[int, ...], float]]:
    m = len(cost)
    tops = [np.argsort(cost[i])[: min(_TOP_K + m - 1, NUM_FINGERS)] for i in range(m)]
    cands = []
    for combo in itertools.product(*tops):
        if len(set(combo)) < m:
            continue
        c = float(sum(cost[i, f] for i, f in enumerate(combo))) + _order_penalty(combo, ys)
        cands.append((tuple(int(f) for f in combo), c))
    if not cands:  # more notes than distinct candidates: optimal assignment (or shared fingers)
        from scipy.optimize import linear_sum_assignment

        if m <= NUM_FINGERS:
            r, f = linear_sum_assignment(cost)
            combo = tuple(int(x) for x in f[np.argsort(r)])
        else:
            combo = tuple(int(np.argmin(cost[i])) for i in range(m))
        cands = [(combo, float(sum(cost[i, f] for i, f in enumerate(combo))))]
    cands.sort(key=lambda x: x[1])
    return cands[:_MAX_STATES]


def assign(song: MidiSong, tips: np.ndarray, valid: np.ndarray) -> Fingering:
    """Fingering of every note from the fingertips at the onsets.

    Args:
        song: the notes (onsets in any clock consistent with ``tips``).
        tips: (n, 10, 3) fingertips at each note's onset, piano frame (m).
        valid: (n, 10) tracked flags.
    """
    g = geometry()
    n = song.n_notes
    cost, dist = note_costs(song, tips, valid)
    ys = g.center[song.pitch - LOWEST_PITCH, 1]
    chords = _chords(song.onset_s)
    cands = [_candidates(cost[c], ys[c]) for c in chords]
    acc = np.array([c for _, c in cands[0]])
    back: list[np.ndarray] = []
    for ci in range(1, len(chords)):
        pc, c = chords[ci - 1], chords[ci]
        t_new = float(song.onset_s[c].min())
        held = song.offset_s[pc] > t_new + _LEGATO_OVERLAP_S
        trans = np.zeros((len(cands[ci - 1]), len(cands[ci])))
        for a, (pf, _) in enumerate(cands[ci - 1]):
            held_f = {f: song.pitch[pn] for f, pn, h in zip(pf, pc, held, strict=True) if h}
            for b, (cf, _) in enumerate(cands[ci]):
                trans[a, b] = sum(_W_HELD for f, cn in zip(cf, c, strict=True)
                                  if f in held_f and held_f[f] != song.pitch[cn])
        tot = acc[:, None] + trans
        bp = np.argmin(tot, axis=0)
        acc = tot[bp, np.arange(len(cands[ci]))] + np.array([c for _, c in cands[ci]])
        back.append(bp)
    finger = np.full(n, -1, dtype=np.int64)
    s = int(np.argmin(acc))
    for ci in range(len(chords) - 1, -1, -1):
        for f, note in zip(cands[ci][s][0], chords[ci], strict=True):
            finger[note] = f
        if ci > 0:
            s = int(back[ci - 1][s])
    rows = np.arange(n)
    w = np.exp(-(cost - cost.min(axis=1, keepdims=True)) / _SOFTMAX_T)
    conf = (w[rows, finger] / w.sum(axis=1)).astype(np.float32)
    chosen_valid = valid[rows, finger]
    conf[~chosen_valid] = 0.0
    d = dist[rows, finger]
    half_width = g.half_size[song.pitch - LOWEST_PITCH, 1]
    explained = chosen_valid & (d <= half_width)
    return Fingering(finger=finger, confidence=conf, explained=explained,
                     distance_m=d.astype(np.float32))


# -- visual offset -------------------------------------------------------------------------------
@dataclass(frozen=True)
class VisualEstimate:
    offset_s: float
    confidence: float
    cover: float  # share of sounding-key time with a fingertip low over the key, at the peak
    separation: float


def _key_signals(fp_t: np.ndarray, fp_xyz: np.ndarray, fp_valid: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, float]:
    """Per 10 ms grid step from the first sample: cover (G, 88) and press-down (G, 88)."""
    g = geometry()
    t0 = float(fp_t[0])
    grid = t0 + np.arange(int(np.floor((fp_t[-1] - t0) / GRID_S)) + 1) * GRID_S
    pos, ok = sample(grid, fp_t, fp_xyz, fp_valid)
    pos = np.nan_to_num(pos)
    n_grid = len(grid)
    cover = np.zeros((n_grid, NUM_KEYS), dtype=np.float32)
    down = np.zeros((n_grid, NUM_KEYS), dtype=np.float32)
    c, h, top = g.center, g.half_size, g.top_z
    for f in range(NUM_FINGERS):
        x, y, z = pos[:, f, 0:1], pos[:, f, 1:2], pos[:, f, 2:3]
        # Monocular depth can sit centimetres above the keys: measure "low" from the finger's
        # own lowest heights when they are above the key tops.
        zs = z[ok[:, f], 0]
        floor = float(np.percentile(zs, _FLOOR_PERCENTILE)) if len(zs) else 0.0
        ref = np.maximum(top[None, :], floor)
        inside = ((np.abs(x - c[None, :, 0]) <= h[None, :, 0] + _FOOT_MARGIN_M)
                  & (np.abs(y - c[None, :, 1]) <= h[None, :, 1] + _FOOT_MARGIN_M)
                  & ok[:, f:f + 1])
        low = np.clip((ref + _LOW_H_M - z) / _LOW_H_M, 0.0, 1.0) * inside
        cover = np.maximum(cover, low)
        dl = np.zeros_like(low)
        dl[1:-1] = np.clip(low[2:] - low[:-2], 0.0, None) * 0.5
        down = np.maximum(down, dl)
    return cover, down, t0


def _roll_on_grid(song: MidiSong, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Sounding roll and smoothed onset impulses of a song on the GRID_S grid from MIDI t = 0."""
    roll = np.zeros((n, NUM_KEYS), dtype=np.float32)
    ons = np.zeros((n, NUM_KEYS), dtype=np.float32)
    keys = song.pitch - LOWEST_PITCH
    a = np.clip(np.round(song.onset_s / GRID_S).astype(int), 0, n - 1)
    b = np.clip(np.round(song.offset_s / GRID_S).astype(int), 0, n)
    for k, i, j in zip(keys, a, b, strict=True):
        roll[i:max(j, i + 1), k] = 1.0
        ons[i, k] = 1.0
    r = int(3 * _ONSET_SIGMA_S / GRID_S)
    kern = np.exp(-0.5 * (np.arange(-r, r + 1) * GRID_S / _ONSET_SIGMA_S) ** 2)
    from scipy.ndimage import convolve1d

    return roll, convolve1d(ons, kern, axis=0, mode="constant")


def _xcorr_keys(a: np.ndarray, b: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """sum_k sum_t a[t, k] * b[t - lag, k] for each lag (FFT along time)."""
    n = len(a) + len(b) - 1
    nfft = 1 << int(np.ceil(np.log2(n)))
    fa = np.fft.rfft(a, nfft, axis=0)
    fb = np.fft.rfft(b[::-1], nfft, axis=0)
    full = np.fft.irfft((fa * fb).sum(axis=1), nfft)[:n]
    return full[len(b) - 1 + lags]


def visual_offset(song: MidiSong, fp_t: np.ndarray, fp_xyz: np.ndarray, fp_valid: np.ndarray,
                  search: tuple[float, float] | None = None) -> VisualEstimate:
    """Video-time offset of MIDI time 0 from fingertips over keys (t_video = t_midi + offset).

    Args:
        song: the MIDI song (MIDI time).
        fp_t: (N,) fingertip sample times (s, video time); fp_xyz (N, 10, 3); fp_valid (N, 10).
        search: optional (centre_s, radius_s) restricting the offsets tried.
    """
    cover, down, t0 = _key_signals(fp_t, fp_xyz, fp_valid)
    n_midi = int(np.ceil(song.duration / GRID_S)) + 2
    roll, ons = _roll_on_grid(song, n_midi)
    if search is None:
        lags = lag_range(len(cover), n_midi)
    else:
        lags = lag_range(len(cover), n_midi, min_overlap=0.0,
                         around=int(round((search[0] - t0) / GRID_S)),
                         radius=int(round(search[1] / GRID_S)))
    ones = np.ones((len(cover), 1), dtype=np.float32)
    hit = _xcorr_keys(cover, roll, lags)
    tot = _xcorr_keys(ones, roll.sum(axis=1, keepdims=True), lags)
    dhit = _xcorr_keys(down, ons, lags)
    dtot = _xcorr_keys(ones, ons.sum(axis=1, keepdims=True), lags)
    # Lags where the video sees too little of the music say nothing (and divide noise by noise).
    enough = tot >= _MIN_MUSIC_SHARE * float(roll.sum())
    if not enough.any():
        raise PandoraError("the fingertips and the MIDI barely overlap in time; check the files")
    lags = lags[enough]
    cov = hit[enough] / tot[enough]
    dn = dhit[enough] / np.maximum(dtot[enough], 1e-6)
    dn = dn / max(float(dn.max()), 1e-9)
    score = cov + _W_DOWN * dn * float(cov.max())
    at = int(np.argmax(score))
    est = best_lag(score, lags, GRID_S, quality=float(cov[at]))
    return VisualEstimate(offset_s=t0 + est.lag_s, confidence=est.confidence,
                          cover=float(cov[at]), separation=est.separation)
