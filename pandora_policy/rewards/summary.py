"""The compact, text-serialisable summary of one hand's performance that the oracles judge.

Notes are the runs of consecutive "on" steps of a key roll. Each target note (from the goal) is
matched to the performed note (from the simulated key states) of the same key whose onset is
nearest within ``match_tolerance_s``; unmatched target notes are *missed*, unmatched performed
notes *extra*. From the matches:

* timing: onset deviation (performed - target) mean / std / max |.| (ms);
* rhythm: inter-onset-interval jitter -- the std of (performed IOI - target IOI) over consecutive
  matched onsets (ms) -- and the tempo ratio (median performed IOI / target IOI);
* articulation: median ratio of performed to target note duration (1 = as written; < 1 more
  detached, > 1 more legato);
* dynamics: key states carry no velocity, so the proxy is the downward fingertip speed at matched
  onsets (m/s), robot against human, and their ratio (None when fingertips are unavailable).

``HandSummary.to_text()`` is canonical (sorted keys, rounded numbers), so equal performances give
equal prompts and the HTTP oracle's cache hits.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields

import numpy as np

from pandora_policy.rewards.task import HANDS, LEFT_FINGERS, RIGHT_FINGERS

MATCH_TOLERANCE_S = 0.2  # a performed onset further than this from the target is another note.
_ROUND = 4  # decimals in the text form (stable prompts).
_SPEED_LAG_STEPS = 2  # downward speed from the fingertip height this many steps before onset.
_MIN_SPEED_M_S = 1e-3  # below this a press speed is "no motion", ratios are undefined.
_MS = 1000.0


@dataclass
class HandSummary:
    """One hand's performance against the target, compact enough for a prompt.

    Attributes:
        song_id: song.
        hand: "left" or "right".
        style_hints: free text about the piece's style (from the manifest), may be empty.
        duration_s: episode length (s).
        n_target: target notes.
        n_played: performed notes.
        n_matched: target notes played (within the tolerance).
        missed: target notes not played.
        extra: performed notes not in the target.
        onset_dev_mean_ms: mean onset deviation, performed - target (ms).
        onset_dev_std_ms: std of the onset deviation (ms).
        onset_dev_max_ms: largest |onset deviation| (ms).
        ioi_jitter_ms: std of (performed IOI - target IOI) (ms); None with < 3 matched onsets.
        tempo_ratio: median performed IOI / target IOI; None with < 2 matched onsets.
        duration_ratio: median performed / target note duration; None with no match.
        press_speed_robot: mean downward robot fingertip speed at matched onsets (m/s) or None.
        press_speed_human: the same for the human demonstration (m/s) or None.
        dynamics_ratio: press_speed_robot / press_speed_human, or None.
    """

    song_id: str
    hand: str
    style_hints: str
    duration_s: float
    n_target: int
    n_played: int
    n_matched: int
    missed: int
    extra: int
    onset_dev_mean_ms: float
    onset_dev_std_ms: float
    onset_dev_max_ms: float
    ioi_jitter_ms: float | None
    tempo_ratio: float | None
    duration_ratio: float | None
    press_speed_robot: float | None
    press_speed_human: float | None
    dynamics_ratio: float | None

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (round(v, _ROUND) if isinstance(v, float) else v) for k, v in d.items()}

    def to_text(self) -> str:
        """Canonical JSON text (sorted keys, rounded floats)."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict) -> HandSummary:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class Note:
    """A note of a key roll: key index, onset and end step (exclusive)."""

    key: int
    on: int
    off: int


def roll_notes(roll: np.ndarray) -> list[Note]:
    """Notes of a (T, 88) roll, one per run of consecutive on steps, in onset order."""
    on = np.asarray(roll)[:, :88] > 0.5
    padded = np.zeros((on.shape[0] + 2, on.shape[1]), dtype=np.int8)
    padded[1:-1] = on
    edges = np.diff(padded, axis=0)
    notes = []
    for key in range(on.shape[1]):
        starts = np.nonzero(edges[:, key] == 1)[0]
        ends = np.nonzero(edges[:, key] == -1)[0]
        notes += [Note(key, int(s), int(e)) for s, e in zip(starts, ends, strict=True)]
    notes.sort(key=lambda n: (n.on, n.key))
    return notes


def match_notes(
    target: list[Note], played: list[Note], tolerance_steps: int
) -> list[tuple[Note, Note]]:
    """Greedy per-key matching by nearest onset within the tolerance, in target onset order."""
    by_key: dict[int, list[Note]] = {}
    for n in played:
        by_key.setdefault(n.key, []).append(n)
    used: set[Note] = set()
    pairs = []
    for t in target:
        cands = [p for p in by_key.get(t.key, []) if p not in used
                 and abs(p.on - t.on) <= tolerance_steps]
        if cands:
            best = min(cands, key=lambda p: (abs(p.on - t.on), p.on))
            used.add(best)
            pairs.append((t, best))
    return pairs


def _press_speed(tips: np.ndarray | None, fingers: slice, notes: list[Note], dt: float):
    """Mean downward speed (m/s) of the hand's lowest fingertip at the given onsets, or None."""
    if tips is None or not notes:
        return None
    z = np.asarray(tips, dtype=np.float64)[:, fingers, 2]
    speeds = []
    for n in notes:
        t0 = max(0, n.on - _SPEED_LAG_STEPS)
        if n.on == t0 or not np.isfinite(z[n.on]).any():
            continue
        f = int(np.nanargmin(z[n.on]))  # the pressing finger is the lowest one
        if np.isfinite(z[t0, f]):
            speeds.append(max(0.0, (z[t0, f] - z[n.on, f]) / ((n.on - t0) * dt)))
    return float(np.mean(speeds)) if speeds else None


def summarize_hand(
    hand: str,
    target_keys: np.ndarray,
    played_keys: np.ndarray,
    dt: float,
    song_id: str = "",
    style_hints: str = "",
    fingertips_robot: np.ndarray | None = None,
    fingertips_human: np.ndarray | None = None,
    match_tolerance_s: float = MATCH_TOLERANCE_S,
) -> HandSummary:
    """Summarise one hand.

    Args:
        hand: "left" or "right".
        target_keys: (T, 88) goal roll restricted to this hand's keys.
        played_keys: (T, 88) simulated key states restricted to this hand's keys.
        dt: control step (s).
        song_id: song id.
        style_hints: style text for the oracle.
        fingertips_robot: optional (T, 10, 3) robot fingertips (dynamics proxy).
        fingertips_human: optional (T, 10, 3) human fingertips (dynamics proxy).
        match_tolerance_s: onset tolerance of a match (s).

    Returns:
        The :class:`HandSummary`.
    """
    if hand not in HANDS:
        raise ValueError(f"hand must be one of {sorted(HANDS)}, not {hand!r}")
    target, played = roll_notes(target_keys), roll_notes(played_keys)
    pairs = match_notes(target, played, int(round(match_tolerance_s / dt)))
    dev = np.array([(p.on - t.on) * dt for t, p in pairs]) * _MS
    # Rhythm over distinct target onsets (a chord is one onset): first matched note per onset.
    onsets: dict[int, int] = {}
    for t, p in pairs:
        onsets.setdefault(t.on, p.on)
    t_on = np.array(sorted(onsets), dtype=np.float64)
    p_on = np.array([onsets[k] for k in sorted(onsets)], dtype=np.float64)
    jitter = tempo = None
    if len(t_on) >= 2:
        t_ioi, p_ioi = np.diff(t_on) * dt, np.diff(p_on) * dt
        tempo = float(np.median(p_ioi / t_ioi))
        if len(t_on) >= 3:
            jitter = float(np.std(p_ioi - t_ioi) * _MS)
    dur = None
    if pairs:
        dur = float(np.median([(p.off - p.on) / (t.off - t.on) for t, p in pairs]))
    fingers = RIGHT_FINGERS if hand == "right" else LEFT_FINGERS
    matched_played = [p for _, p in pairs]
    matched_target = [t for t, _ in pairs]
    sp_r = _press_speed(fingertips_robot, fingers, matched_played, dt)
    sp_h = _press_speed(fingertips_human, fingers, matched_target, dt)
    ratio = None
    if sp_r is not None and sp_h is not None and sp_h > _MIN_SPEED_M_S:
        ratio = sp_r / sp_h
    return HandSummary(
        song_id=song_id,
        hand=hand,
        style_hints=style_hints,
        duration_s=float(np.asarray(target_keys).shape[0] * dt),
        n_target=len(target),
        n_played=len(played),
        n_matched=len(pairs),
        missed=len(target) - len(pairs),
        extra=len(played) - len(pairs),
        onset_dev_mean_ms=float(dev.mean()) if len(dev) else 0.0,
        onset_dev_std_ms=float(dev.std()) if len(dev) else 0.0,
        onset_dev_max_ms=float(np.abs(dev).max()) if len(dev) else 0.0,
        ioi_jitter_ms=jitter,
        tempo_ratio=tempo,
        duration_ratio=dur,
        press_speed_robot=sp_r,
        press_speed_human=sp_h,
        dynamics_ratio=ratio,
    )
