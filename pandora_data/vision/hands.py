"""Hand identity from geometry and motion, gap filling, and One-Euro smoothing of landmark tracks.

MediaPipe's handedness label is unreliable on piano videos (it assumes a mirrored selfie image and
flips with camera orientation), so the player's left/right hand is decided here:

* **Chirality.** With image coordinates u right, v down, the 2D cross product of wrist->index MCP
  and wrist->little MCP is positive for a right hand seen from the back and negative for a left
  hand seen from the back; a rotation of the camera (player at the top of the image, 180 degrees)
  does not change the sign. On a piano the palms face down, so a camera above or in front of the
  keys sees the backs of the hands; ``palm_facing_camera=True`` flips the rule (e.g. selfie clips).
* **Continuity.** Detections are linked over time into tracklets by nearest predicted centroid
  (constant velocity, distances in hand sizes; chirality breaks ties when hands are close). Each
  tracklet is labelled once, by its chirality evidence summed over all its frames, so a hand keeps
  its label through frames where the cue is ambiguous (seen edge-on), and hands that cross keep
  theirs; two tracklets seen in the same frame get different sides.

Afterwards short gaps are filled by linear interpolation and each contiguous run is smoothed with a
One-Euro filter (Casiez et al., CHI 2012) whose cutoff adapts to the landmarks' image speed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from pandora_data.tables import HAND_SIDES, NUM_LANDMARKS

WRIST, INDEX_MCP, MIDDLE_MCP, PINKY_MCP = 0, 5, 9, 17

# A |sin| of the wrist->MCP angle above this counts as full chirality evidence; below it the hand is
# seen nearly edge-on and motion should decide.
_CHIRALITY_FULL = 0.35
# Linking detections into tracklets, costs in hand sizes of centroid distance from the prediction:
_MAX_MATCH_HAND_SIZES = 1.5  # farther than this is not the same hand
_NEW_TRACK_COST = 1.0  # starting a new tracklet costs as much as a one-hand-size jump
_W_CHIRALITY = 0.5  # weight of a full chirality contradiction against a tracklet's history
_TRACK_MEMORY_FRAMES = 15  # a tracklet not seen for longer ends (its prediction is stale)
_SIZE_GAIN = 0.2  # exponential smoothing of the tracklet's hand size
# A frame where two tracklets would claim the same side costs this much evidence (per frame).
_CLASH_COST = 2.0
# Two detections closer than this many hand sizes are the same hand detected twice.
_DUPLICATE_HAND_SIZES = 0.35
_VELOCITY_GAIN = 0.5  # exponential smoothing of the centroid velocity (px/frame)

DEFAULT_MIN_CUTOFF_HZ = 1.0
DEFAULT_BETA = 0.02  # Hz per (px/s) of landmark image speed: 2 px jitter -> ~1/4, lag ~13 ms at 400 px/s
DEFAULT_D_CUTOFF_HZ = 1.0


@dataclass
class Detection:
    """One hand as MediaPipe returned it.

    Attributes:
        px: (21, 2) image landmarks (u right, v down), full-resolution pixels.
        z: (21,) MediaPipe relative depth (image-width units).
        world: (21, 3) world landmarks (m, hand-centred).
        score: MediaPipe's handedness score (0..1).
    """

    px: np.ndarray
    z: np.ndarray
    world: np.ndarray
    score: float

    @property
    def centroid(self) -> np.ndarray:
        return self.px.mean(axis=0)

    @property
    def size(self) -> float:
        """Wrist to middle-finger MCP distance (px), a scale that ignores finger pose."""
        return float(np.linalg.norm(self.px[MIDDLE_MCP] - self.px[WRIST]))


def chirality(px: np.ndarray) -> float:
    """Signed sine of the angle wrist->index MCP to wrist->little MCP in the image.

    Args:
        px: (21, 2) image landmarks (u right, v down).

    Returns:
        A value in [-1, 1]: > 0 for a right hand seen from the back (or a left hand seen from the
        palm side), < 0 for the mirror case, near 0 for a hand seen edge-on.
    """
    a = px[INDEX_MCP] - px[WRIST]
    b = px[PINKY_MCP] - px[WRIST]
    denom = float(np.linalg.norm(a) * np.linalg.norm(b))
    if denom <= 0.0:
        return 0.0
    return float((a[0] * b[1] - a[1] * b[0]) / denom)


def right_evidence(px: np.ndarray, palm_facing_camera: bool = False) -> float:
    """Evidence in [-1, 1] that a detection is the player's right hand (+1) or left hand (-1)."""
    e = float(np.clip(chirality(px) / _CHIRALITY_FULL, -1.0, 1.0))
    return -e if palm_facing_camera else e


@dataclass
class Tracklet:
    """One hand followed over consecutive frames by nearest-centroid matching.

    Attributes:
        id: index in creation order.
        rows: (frame position, detection index within that frame) of each member.
        evidence: sum of :func:`right_evidence` over members (> 0: right hand).
    """

    id: int
    rows: list[tuple[int, int]] = field(default_factory=list)
    evidence: float = 0.0
    centroid: np.ndarray = field(default_factory=lambda: np.zeros(2))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    size: float = 0.0
    last_frame: int = 0

    def predict(self, frame: int) -> np.ndarray:
        return self.centroid + self.velocity * (frame - self.last_frame)

    def add(self, pos: int, k: int, frame: int, det: Detection, evidence: float) -> None:
        c = det.centroid
        if self.rows:
            step = (c - self.centroid) / max(frame - self.last_frame, 1)
            self.velocity = (1 - _VELOCITY_GAIN) * self.velocity + _VELOCITY_GAIN * step
            self.size = (1 - _SIZE_GAIN) * self.size + _SIZE_GAIN * det.size
        else:
            self.size = det.size
        self.rows.append((pos, k))
        self.evidence += evidence
        self.centroid = c
        self.last_frame = frame

    @property
    def mean_evidence(self) -> float:
        return self.evidence / max(len(self.rows), 1)


@dataclass
class Assignment:
    """Per-frame side labels and how they were reached.

    Attributes:
        sides: per frame, side -> detection (or None).
        tracklets: number of identity tracklets found.
        duplicates: detections dropped as double detections of one hand.
        against_chirality: labelled detections whose own chirality said the other side (the
            tracklet's accumulated evidence or a co-occurring hand overruled it).
        conflicts: detections dropped because two tracklets claimed one side in one frame.
    """

    sides: list[dict[str, Detection | None]]
    tracklets: int
    duplicates: int
    against_chirality: int
    conflicts: int


def dedupe(dets: list[Detection]) -> tuple[list[Detection], int]:
    """Drops lower-score detections lying on top of another (the same hand found twice)."""
    keep: list[Detection] = []
    for d in sorted(dets, key=lambda d: -d.score):
        if all(np.linalg.norm(d.centroid - k.centroid)
               > _DUPLICATE_HAND_SIZES * max(d.size, k.size, 1.0) for k in keep):
            keep.append(d)
    return keep, len(dets) - len(keep)


def _build_tracklets(frames: list[list[Detection]], frame_index: np.ndarray,
                     palm_facing_camera: bool) -> tuple[list[Tracklet], list[list[int]]]:
    """Links detections over time; returns tracklets and, per frame, each detection's tracklet."""
    tracklets: list[Tracklet] = []
    member: list[list[int]] = []
    active: list[Tracklet] = []
    for pos, dets in enumerate(frames):
        f = int(frame_index[pos])
        active = [t for t in active if f - t.last_frame <= _TRACK_MEMORY_FRAMES]
        ev = [right_evidence(d.px, palm_facing_camera) for d in dets]
        best: tuple[float, tuple[int | None, ...]] | None = None
        options: list[int | None] = [*range(len(active)), None]
        for combo in itertools.product(options, repeat=len(dets)):
            used = [c for c in combo if c is not None]
            if len(used) != len(set(used)):
                continue
            cost = 0.0
            ok = True
            for d, e, c in zip(dets, ev, combo, strict=True):
                if c is None:
                    cost += _NEW_TRACK_COST
                    continue
                t = active[c]
                dist = float(np.linalg.norm(d.centroid - t.predict(f))) / max(t.size, d.size, 1.0)
                if dist > _MAX_MATCH_HAND_SIZES:
                    ok = False
                    break
                # Chirality breaks ties when two hands are close (crossing): a detection whose
                # evidence contradicts the tracklet's history is a less likely continuation.
                cost += dist + _W_CHIRALITY * 0.5 * abs(e - np.clip(t.mean_evidence, -1, 1))
            if ok and (best is None or cost < best[0] - 1e-12):
                best = (cost, combo)
        assert best is not None  # all-None is always feasible
        ids = []
        for k, (d, e, c) in enumerate(zip(dets, ev, best[1], strict=True)):
            if c is None:
                t = Tracklet(id=len(tracklets))
                tracklets.append(t)
                active.append(t)
            else:
                t = active[c]
            t.add(pos, k, f, d, e)
            ids.append(t.id)
        member.append(ids)
    return tracklets, member


def assign_sides(frames: list[list[Detection]], frame_index: np.ndarray,
                 palm_facing_camera: bool = False) -> Assignment:
    """Labels every detection of a video as the player's left or right hand.

    Tracklets (identities over time) are labelled by their accumulated chirality evidence, the most
    confident first; a tracklet that co-occurs with an already labelled one takes the side that
    costs least in evidence plus clashes, so two simultaneous hands end up on different sides.

    Args:
        frames: per decoded frame, MediaPipe's detections.
        frame_index: (n,) decoded frame index of each entry of ``frames``.
        palm_facing_camera: flips the chirality rule (camera sees palms, not a piano set-up).
    """
    clean: list[list[Detection]] = []
    duplicates = 0
    for dets in frames:
        keep, dropped = dedupe(dets)
        clean.append(keep[: len(HAND_SIDES)])
        duplicates += dropped + max(len(keep) - len(HAND_SIDES), 0)
    tracklets, member = _build_tracklets(clean, frame_index, palm_facing_camera)
    frames_of = [{pos for pos, _ in t.rows} for t in tracklets]
    label: dict[int, str] = {}
    taken: dict[str, set[int]] = {s: set() for s in HAND_SIDES}
    for t in sorted(tracklets, key=lambda t: -abs(t.evidence)):
        costs = {}
        for s in HAND_SIDES:
            sign = 1.0 if s == "right" else -1.0
            clashes = len(frames_of[t.id] & taken[s])
            costs[s] = -sign * t.evidence + _CLASH_COST * clashes
        side = min(HAND_SIDES, key=lambda s: costs[s])
        label[t.id] = side
        taken[side] |= frames_of[t.id]
    sides: list[dict[str, Detection | None]] = []
    against = conflicts = 0
    for pos, dets in enumerate(clean):
        out: dict[str, Detection | None] = {s: None for s in HAND_SIDES}
        # The more confident tracklet keeps a contested side.
        order = sorted(range(len(dets)), key=lambda k: -abs(tracklets[member[pos][k]].evidence))
        for k in order:
            s = label[member[pos][k]]
            if out[s] is not None:
                conflicts += 1
                continue
            out[s] = dets[k]
            e = right_evidence(dets[k].px, palm_facing_camera)
            if (e > 0) != (s == "right") and e != 0:
                against += 1
        sides.append(out)
    return Assignment(sides=sides, tracklets=len(tracklets), duplicates=duplicates,
                      against_chirality=against, conflicts=conflicts)


@dataclass
class SideArrays:
    """One side's per-frame arrays (n frames); absent frames hold NaN landmarks and score 0."""

    present: np.ndarray
    filled: np.ndarray
    score: np.ndarray
    px: np.ndarray
    z: np.ndarray
    world: np.ndarray

    @classmethod
    def empty(cls, n: int) -> SideArrays:
        nan = np.float32(np.nan)
        return cls(
            present=np.zeros(n, bool), filled=np.zeros(n, bool), score=np.zeros(n, np.float32),
            px=np.full((n, NUM_LANDMARKS, 2), nan, np.float32),
            z=np.full((n, NUM_LANDMARKS), nan, np.float32),
            world=np.full((n, NUM_LANDMARKS, 3), nan, np.float32),
        )

    def set(self, i: int, det: Detection) -> None:
        self.present[i] = True
        self.score[i] = det.score
        self.px[i], self.z[i], self.world[i] = det.px, det.z, det.world


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index runs where ``mask`` is True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(),
                    strict=True))


def fill_gaps(side: SideArrays, max_gap: int) -> tuple[int, int]:
    """Linearly interpolates interior gaps of at most ``max_gap`` frames (in place).

    Returns:
        (gaps filled, frames filled).
    """
    gaps = frames = 0
    if max_gap <= 0:
        return 0, 0
    n = len(side.present)
    for a, b in true_runs(~side.present):
        if a == 0 or b == n or b - a > max_gap:
            continue  # leading/trailing or long gaps stay missing
        w = (np.arange(a, b) - (a - 1)) / (b - (a - 1))
        for arr in (side.px, side.z, side.world, side.score):
            lo, hi = arr[a - 1], arr[b]
            shape = (-1,) + (1,) * (arr.ndim - 1)
            arr[a:b] = lo + (hi - lo) * w.reshape(shape).astype(np.float32)
        side.present[a:b] = True
        side.filled[a:b] = True
        gaps += 1
        frames += b - a
    return gaps, frames


@dataclass(frozen=True)
class OneEuroParams:
    """One-Euro filter parameters.

    Attributes:
        min_cutoff: cutoff at rest (Hz); lower = smoother, more lag on slow motion.
        beta: cutoff increase per unit of landmark image speed (Hz per px/s); higher = less lag.
        d_cutoff: cutoff of the speed estimate (Hz).
    """

    min_cutoff: float = DEFAULT_MIN_CUTOFF_HZ
    beta: float = DEFAULT_BETA
    d_cutoff: float = DEFAULT_D_CUTOFF_HZ

    def as_dict(self) -> dict[str, float | str]:
        return {"filter": "one-euro", "min_cutoff_hz": self.min_cutoff, "beta": self.beta,
                "d_cutoff_hz": self.d_cutoff, "speed_units": "px/s"}


def _alpha(cutoff: np.ndarray | float, dt: float) -> np.ndarray:
    tau = 1.0 / (2.0 * np.pi * np.asarray(cutoff))
    return 1.0 / (1.0 + tau / dt)


def smooth(side: SideArrays, t: np.ndarray, params: OneEuroParams) -> int:
    """One-Euro filters each contiguous present run of one side, in place.

    The adaptive cutoff of each landmark comes from its image speed (px/s); the same per-landmark
    smoothing factor is applied to its pixel position, relative depth and world position, so the
    three stay consistent.

    Args:
        t: (n,) frame timestamps (s), strictly increasing.

    Returns:
        Number of runs filtered.
    """
    runs = true_runs(side.present)
    for a, b in runs:
        px_hat = side.px[a].astype(np.float64)
        z_hat = side.z[a].astype(np.float64)
        w_hat = side.world[a].astype(np.float64)
        dx_hat = np.zeros(NUM_LANDMARKS)
        for i in range(a + 1, b):
            dt = float(t[i] - t[i - 1])
            if dt <= 0:
                continue
            px = side.px[i].astype(np.float64)
            speed = np.linalg.norm(px - px_hat, axis=1) / dt
            a_d = _alpha(params.d_cutoff, dt)
            dx_hat = a_d * speed + (1 - a_d) * dx_hat
            a_x = _alpha(params.min_cutoff + params.beta * dx_hat, dt)
            px_hat = a_x[:, None] * px + (1 - a_x[:, None]) * px_hat
            z_hat = a_x * side.z[i] + (1 - a_x) * z_hat
            w_hat = a_x[:, None] * side.world[i] + (1 - a_x[:, None]) * w_hat
            side.px[i], side.z[i], side.world[i] = px_hat, z_hat, w_hat
    return len(runs)
