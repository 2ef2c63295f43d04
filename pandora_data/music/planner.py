"""MIDI-only demonstrations: a fingering planner for RoboPianist's Shadow Hands and synthetic 3D
fingertip trajectories.

For a song with no video (or for the frames a video cannot explain) this plans, from the notes:

1. which hand plays each note: a Viterbi pass over the chords (notes starting in the same control
   step), each state a split of the chord's pitch-sorted notes between the hands, costed by hand
   capacity (four comfortable fingers, the thumb as a fifth), the Shadow Hand's measured reach
   (index->little ~9.4 cm), hand travel, the hands' centres' minimum gap (12 cm), a weak register
   prior;
2. which finger: per hand a Viterbi pass whose states are order-preserving finger combinations for
   the chord (a "hand position": the combination fixes where the index finger sits), costed by the
   measured reach between each pair of fingers, cramping (fingers are ~18 mm wide), thumb use (the
   robot thumb presses badly), hand-position shifts and their speed, and releasing a held key early
   so that its finger or the hand can move on. A dynamic-programming relative of RP1M's
   optimal-transport fingering, with the robot's hand shape as the constraint;
3. fingertip positions in the piano frame (m), per control step: each hand follows a sequence of
   hand positions (pressed fingers on their keys, the free ones at the Shadow Hand's natural
   ~one-white-key spacing, at least 20 mm apart, ordered thumb->little along +y for the right hand
   and -y for the left), moving with a minimum-jerk profile between chords; a pressing finger sits
   on its key's press point at the key top while it holds the key, and lifts to a hover height 3 cm
   above the black keys between notes, with cosine ramps (a re-struck key lifts within its
   one-step release gap). Before a hand's first note it waits over its first keys.

Everything is computed on the control-step grid of the goal roll (:mod:`pandora_data.music.goals`),
so "pressing" means "the goal holds this key at this step"; a held key may be released early
(never before its onset step) where the robot hand cannot hold it and play what follows.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from pandora_data.music.goals import current_goal, note_steps
from pandora_data.music.midi import MidiSong
from pandora_data.piano import LOWEST_PITCH, geometry
from pandora_data.schema import CONTROL_TIMESTEP_S, FINGERS_PER_HAND, NUM_FINGERS

RIGHT, LEFT = 0, 1
THUMB = 0
# -- robot hand geometry (the planner plans for RoboPianist's Shadow Hands, not a human hand) -----
WHITE_KEY_PITCH_M = 0.0235  # y distance between neighbouring white keys (robopianist piano MJCF)
# Fingertip spacing of the Shadow Hand's index..little at the IK rest pose (robot/scene.py model,
# robot/ik.py rest pose: tips at y 0.117, 0.139, 0.161, 0.183 m), i.e. ~one white key per finger.
FINGER_SPACING_M = 0.022
# Free (non-pressing) fingertips at least this far apart: Shadow fingers are ~18 mm wide, plus a
# 2 mm margin so they do not touch each other or brush the neighbouring keys.
MIN_SPACING_M = 0.020
_PRESS_MIN_SPACING_M = 0.018  # pressing fingers closer than a finger width per finger step: cramp
# Reach between two non-thumb fingers dj apart (measured with the mink IK of robot/ik.py, index on
# C4's neighbour, the other finger on white keys further up): index->middle 2 white keys,
# index->ring 3, index->little 4, middle->ring 2, middle->little 3, ring->little 2; one white key
# more leaves 2-16 mm of IK error. So: (dj + 1) white keys.
_REACH_EXTRA_KEYS = 1
# The thumb tip sits 70 mm below the index tip (along the thumb->little direction) at the rest
# pose (y 0.047 vs 0.117) and in front of the keys (x 0.055 m); it reaches index - 3 white keys
# (4 give 12.5 mm of error), and never gets closer than ~5 mm to a white key's press point, so it
# is used only when the other fingers cannot play a chord. (Pressing further back on the key, as
# was suggested, measured worse: 6.3-8 mm error at -15/-30 mm.)
THUMB_OFFSET_M = 0.070
THUMB_REST_X_M = 0.055
_THUMB_REACH_M = 3 * WHITE_KEY_PITCH_M
HAND_REACH_M = 4 * WHITE_KEY_PITCH_M  # index->little (~9.4 cm)
HAND_REACH_THUMB_M = HAND_REACH_M + _THUMB_REACH_M  # thumb->little at full stretch
# The two hands' key centres (their fingers' mean y) closer than this cost (_W_HANDS_GAP). Not the
# retarget IK's hard forearm-to-forearm gap (pandora_data.robot.config.MIN_HAND_GAP_M, 0.155 m):
# the forearms sit behind the hands' outer fingers, so their centres may come closer.
HAND_CENTRE_GAP_M = 0.12
# Free fingers hover this far above the black-key tops (the Shadow Hand's middle phalanges hang
# below the tips' line when curled: 3 cm keeps them off the keys).
HOVER_ABOVE_BLACK_M = 0.03
_THUMB_LIFT_M = 0.02  # a free thumb waits higher still (its rest pose is at z 0.111 m)
_RAMP_STEPS = 2  # descent/lift ramps (control steps) when the notes leave room
_MIDDLE_C_KEY = 39
_RIGHT_HOME_KEY = 51  # C5: where an idle right hand waits
_LEFT_HOME_KEY = 27  # C3
_HELD_EPS_S = 1e-6
_GAP_CM = 0.01  # cost unit of distances in centimetres

# Hand assignment costs.
_W_CAPACITY = 100.0  # per note above five in one hand
_W_THUMB_NEEDED = 3.0  # per note above four in one hand (the thumb must play)
_W_SPAN = 1.0  # per cm of a chord's span above HAND_REACH_M (thumb needed)
_W_SPAN_HARD = 20.0  # per cm above HAND_REACH_THUMB_M (out of reach: flagged)
_W_HELD_SPAN = 0.3  # per cm that held keys add beyond the reach (they are released early)
_W_REGISTER = 0.3  # per 10 cm on the "wrong" side of middle C
_W_HAND_MOVE = 1.0  # per 10 cm of hand-centre travel
_W_HANDS_GAP = 2.0  # per cm the two hands' centres come closer than HAND_CENTRE_GAP_M
_W_HANDS_CROSS = 50.0  # left hand centre right of the right hand's
_W_HELD_CROSS = 10.0  # a new note of one hand on the other side of a key the other hand holds

# Finger assignment costs.
_W_STRETCH = 0.5  # per (finger-spacing deviation / spacing)^2 between neighbouring fingers
_W_CRAMP = 10.0  # neighbouring pressing fingertips closer than a finger width
# One white key beyond the reach still leaves only 2-4 mm of IK error for every pair (measured as
# above): a marginal stretch, cheaper than a thumb press; further is out of reach.
_W_MARGINAL = 2.5  # per white key of stretch beyond the reach, up to one
_W_OVERSPAN = 50.0  # pair distance beyond the reach plus one white key
_W_THUMB = 4.0  # per thumb press (the robot thumb presses badly)
_W_THUMB_BLACK = 2.0
_W_LITTLE_BLACK = 0.5
_FINGER_PRIOR = (0.0, 0.0, 0.0, 0.1, 0.3)  # ring and little fingers are weaker
_W_FINGER_MOVE = 0.5  # per finger spacing of hand-origin travel
_W_SPEED = 2.0  # per m/s of hand travel above _COMFORT_SPEED
_COMFORT_SPEED_M_S = 1.0
_W_RELEASE = 2.0  # a held key released early so that its finger / the hand can move on
_W_QUICK_REUSE = 1.0  # the same finger on another key within _QUICK_S
_QUICK_S = 0.3


@dataclass(frozen=True)
class Plan:
    """A planned demonstration of a song.

    Attributes:
        finger: (n,) int64 finger per note (0-4 right thumb->little, 5-9 left thumb->little).
        hand: (n,) int64 per note, 0 right, 1 left.
        fingertips: (T, 10, 3) float32 fingertip targets, piano frame (m).
        fingering: (T, 10) float32, 1 where the finger presses a key the goal holds at this step.
        key_of_finger: (T, 10) int64 key index 0..87 the finger presses, -1 if none.
        run: (n, 2) int64 per note, the steps [start, end) the goal holds its key (start == end
            if the note never shows in the goal).
        dt: control timestep (s).
        cost: total DP cost (lower is more comfortable).
        press: (n, 2) int64 per note, the steps [start, end) its finger presses (end <= run's end:
            a held key is let go early where the hand must move on).
        out_of_reach: (n,) bool, the note's finger could not reach it from the hand position
            that the rest of its chord (and held keys) needs: assigned anyway, flagged.
    """

    finger: np.ndarray
    hand: np.ndarray
    fingertips: np.ndarray
    fingering: np.ndarray
    key_of_finger: np.ndarray
    run: np.ndarray
    dt: float
    cost: float
    press: np.ndarray | None = None
    out_of_reach: np.ndarray | None = None


# -- goal runs ---------------------------------------------------------------------------------
def press_runs(song: MidiSong, dt: float = CONTROL_TIMESTEP_S,
               goal: np.ndarray | None = None) -> np.ndarray:
    """(n, 2) per note, the steps [start, end) during which the goal roll holds its key.

    A run of the goal that begins at step a belongs to the note starting at step a, or, after a
    one-step release gap, at a - 1.
    """
    goal = current_goal(song, dt) if goal is None else goal
    sf, _ = note_steps(song, dt)
    keys = song.pitch - LOWEST_PITCH
    out = np.repeat(sf[:, None], 2, axis=1)
    for k in np.unique(keys):
        col = np.concatenate([[0], goal[:, k] > 0, [0]]).astype(np.int8)
        d = np.diff(col)
        starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
        idx = np.nonzero(keys == k)[0]
        taken: set[int] = set()
        for a, b in zip(starts, ends, strict=True):
            for lag in (0, 1):
                cand = [i for i in idx if sf[i] == a - lag and i not in taken]
                if cand:
                    i = cand[0]
                    out[i] = (a, b)
                    taken.add(i)
                    break
    return out


def chords_of(steps: np.ndarray, order_key: np.ndarray) -> list[np.ndarray]:
    """Groups note indices by start step; each group sorted by ``order_key`` (e.g. key y)."""
    groups: list[np.ndarray] = []
    for s in np.unique(steps):
        idx = np.nonzero(steps == s)[0]
        groups.append(idx[np.argsort(order_key[idx], kind="stable")])
    return groups


# -- hand assignment ---------------------------------------------------------------------------
def _span_cost(ys: np.ndarray) -> float:
    """Cost of one hand playing keys at ``ys`` (m) at once: free within the index->little reach,
    a little beyond (the thumb must stretch), heavily beyond the thumb->little reach."""
    if len(ys) < 2:
        return 0.0
    span = float(np.ptp(ys))
    return (_W_SPAN * max(0.0, span - HAND_REACH_M) / _GAP_CM
            + _W_SPAN_HARD * max(0.0, span - HAND_REACH_THUMB_M) / _GAP_CM)


def assign_hands(key_y: np.ndarray, steps: np.ndarray, hold_end: np.ndarray
                 ) -> tuple[np.ndarray, float]:
    """Hand per note (0 right, 1 left) by Viterbi over chord splits; returns (hand, cost).

    Args:
        key_y: per note, the key's y (m).
        steps: per note, its start step; hold_end: the step its key is released (exclusive).
    """
    y_mid = geometry().center[_MIDDLE_C_KEY, 1]
    chords = chords_of(steps, key_y)
    onset, offset = steps.astype(np.float64), hold_end.astype(np.float64)
    # Per state: (cost, left_centre, right_centre, held [(offset, y, hand)], back-pointer).
    prev: list[tuple[float, float | None, float | None, list, int]] = [(0.0, None, None, [], -1)]
    back: list[list[int]] = []
    splits_per_chord: list[int] = []
    for c in chords:
        m = len(c)
        t0 = float(onset[c[0]])
        ys = key_y[c]
        cur: list[tuple[float, float | None, float | None, list, int]] = []
        bp: list[int] = []
        for s in range(m + 1):
            left_y, right_y = ys[:s], ys[s:]
            base = 0.0
            base += _W_REGISTER * (np.clip(left_y - y_mid, 0, None).sum()
                                   + np.clip(y_mid - right_y, 0, None).sum()) / 0.1
            best, best_j = np.inf, -1
            best_mem = None
            for j, (pc, plc, prc, held, _) in enumerate(prev):
                held_now = [h for h in held if h[0] > t0 + _HELD_EPS_S]
                cost = pc + base
                for hh, hy in ((LEFT, left_y), (RIGHT, right_y)):
                    cost += _span_cost(hy)
                    # Keys the hand still holds widen its span; past the reach they are let go
                    # early (a smaller loss than a missed onset).
                    ys_all = np.concatenate([hy, [h[1] for h in held_now if h[2] == hh]])
                    if len(hy) and len(ys_all) > len(hy):
                        cost += _W_HELD_SPAN * max(0.0, float(np.ptp(ys_all)) - HAND_REACH_M
                                                   ) / _GAP_CM
                cost += _W_CAPACITY * (max(0, s - FINGERS_PER_HAND)
                                       + max(0, m - s - FINGERS_PER_HAND))
                cost += _W_THUMB_NEEDED * (max(0, s - FINGERS_PER_HAND + 1)
                                           + max(0, m - s - FINGERS_PER_HAND + 1))
                lc = float(left_y.mean()) if s else plc
                rc = float(right_y.mean()) if m - s else prc
                if s and plc is not None:
                    cost += _W_HAND_MOVE * abs(lc - plc) / 0.1
                if m - s and prc is not None:
                    cost += _W_HAND_MOVE * abs(rc - prc) / 0.1
                if lc is not None and rc is not None:
                    if lc > rc:
                        cost += _W_HANDS_CROSS
                    cost += _W_HANDS_GAP * max(0.0, HAND_CENTRE_GAP_M - (rc - lc)) / _GAP_CM
                for _hoff, hy, hh in held_now:
                    if hh == LEFT and len(right_y) and right_y.min() < hy:
                        cost += _W_HELD_CROSS
                    if hh == RIGHT and len(left_y) and left_y.max() > hy:
                        cost += _W_HELD_CROSS
                if cost < best:
                    best, best_j = cost, j
                    new_held = held_now + [(float(offset[i]), float(key_y[i]),
                                            LEFT if k < s else RIGHT) for k, i in enumerate(c)]
                    best_mem = (lc, rc, new_held)
            cur.append((best, best_mem[0], best_mem[1], best_mem[2], best_j))
            bp.append(best_j)
        back.append(bp)
        splits_per_chord.append(m)
        prev = cur
    hand = np.zeros(len(key_y), dtype=np.int64)
    s_idx = int(np.argmin([p[0] for p in prev]))
    total = float(prev[s_idx][0])
    for ci in range(len(chords) - 1, -1, -1):
        c = chords[ci]
        hand[c[:s_idx]] = LEFT
        hand[c[s_idx:]] = RIGHT
        s_idx = back[ci][s_idx]
    return hand, total


# -- finger assignment -------------------------------------------------------------------------
def natural_offset(j: int) -> float:
    """Where finger j (0 thumb .. 4 little) sits relative to the index finger at rest, along the
    hand's thumb->little direction (m)."""
    return -THUMB_OFFSET_M if j == THUMB else (j - 1) * FINGER_SPACING_M


def reach(j1: int, j2: int) -> float:
    """Largest distance (m, along the keyboard) fingers j1 < j2 of one robot hand can press apart."""
    if j1 == THUMB:
        return _THUMB_REACH_M + (reach(1, j2) if j2 > 1 else 0.0)
    return (j2 - j1 + _REACH_EXTRA_KEYS) * WHITE_KEY_PITCH_M


def _overspan(combo: tuple[int, ...], u: np.ndarray, margin: float = WHITE_KEY_PITCH_M
              ) -> list[tuple[int, int, float]]:
    """(a, b, excess m) for index pairs (into combo) of fingers pressing farther apart than their
    reach plus ``margin``."""
    out = []
    for a in range(len(combo)):
        for b in range(a + 1, len(combo)):
            j1, j2 = combo[a], combo[b]
            if j1 != j2:
                excess = abs(u[b] - u[a]) - reach(min(j1, j2), max(j1, j2))
                if excess > margin:
                    out.append((a, b, excess))
    return out


def _shape_cost(combo: tuple[int, ...], u: np.ndarray, black: np.ndarray) -> float:
    cost = sum(_FINGER_PRIOR[j] for j in combo)
    for (j1, u1), (j2, u2) in itertools.pairwise(zip(combo, u, strict=True)):
        dj, du = j2 - j1, u2 - u1
        nat = natural_offset(j2) - natural_offset(j1)
        cost += _W_STRETCH * ((du - nat) / FINGER_SPACING_M) ** 2 if j1 != THUMB else 0.0
        if dj > 0 and du < dj * _PRESS_MIN_SPACING_M:
            cost += _W_CRAMP * (1.0 + (dj * _PRESS_MIN_SPACING_M - du) / _PRESS_MIN_SPACING_M)
    for _, _, excess in _overspan(combo, u, margin=0.0):
        stretch = excess / WHITE_KEY_PITCH_M
        cost += _W_MARGINAL * min(stretch, 1.0)
        if stretch > 1.0:
            cost += _W_OVERSPAN * stretch
    for j, b in zip(combo, black, strict=True):
        if j == THUMB:
            cost += _W_THUMB + (_W_THUMB_BLACK if b else 0.0)
        if b and j == FINGERS_PER_HAND - 1:
            cost += _W_LITTLE_BLACK
    return cost


def _combos(m: int) -> list[tuple[int, ...]]:
    if m <= FINGERS_PER_HAND:
        return list(itertools.combinations(range(FINGERS_PER_HAND), m))
    # More notes than fingers: the extra notes share the little finger (reported as a cost).
    return [tuple(range(FINGERS_PER_HAND)) + (FINGERS_PER_HAND - 1,) * (m - FINGERS_PER_HAND)]


def _conflicts(held: dict[int, tuple[float, float]], combo: tuple[int, ...], u: np.ndarray
               ) -> list[int]:
    """Held fingers that must let go for ``combo`` to press keys at ``u``: the same finger on
    another key, a finger order the hand cannot make, or a pair beyond the reach."""
    out = []
    for hj, (_, hu) in held.items():
        for cj, cu in zip(combo, u, strict=True):
            if hj == cj:
                bad = hu != cu
            else:
                bad = ((cj - hj) * (cu - hu) <= 0 or abs(cu - hu)
                       > reach(min(cj, hj), max(cj, hj)) + WHITE_KEY_PITCH_M)
            if bad:
                out.append(hj)
                break
    return out


def assign_fingers_hand(u: np.ndarray, black: np.ndarray, onset: np.ndarray, offset: np.ndarray,
                        chords: list[np.ndarray], dt: float = 1.0) -> tuple[dict[int, int], float]:
    """Local finger (0 thumb .. 4 little) per note of one hand, by Viterbi over its chords.

    Args:
        u: per note, key position along the hand's thumb->little direction (m).
        black: per note, whether the key is black.
        onset, offset: per note, the step its key goes down and the step it is released
            (exclusive), so that "still held" means exactly what the goal roll says.
        chords: note indices per chord, each sorted by ascending ``u``.
        dt: seconds per step (for travel speeds).
    """
    out: dict[int, int] = {}
    if not chords:  # this hand plays nothing
        return out, 0.0
    states_per_chord = [_combos(len(c)) for c in chords]
    emis = [np.array([_shape_cost(cb, u[c], black[c]) for cb in cbs])
            for c, cbs in zip(chords, states_per_chord, strict=True)]
    origin = [np.array([float(np.mean(u[c] - np.array([natural_offset(j) for j in cb])))
                        for cb in cbs])
              for c, cbs in zip(chords, states_per_chord, strict=True)]
    acc = emis[0].copy()
    # Per state, the keys its best path still holds: {finger: (offset step, u)}.
    mem = [{j: (float(offset[n]), float(u[n])) for j, n in zip(cb, chords[0], strict=True)}
           for cb in states_per_chord[0]]
    back: list[np.ndarray] = []
    for ci in range(1, len(chords)):
        pc, c = chords[ci - 1], chords[ci]
        t_new = float(onset[c[0]])
        gap = max((t_new - float(onset[pc[0]])) * dt, 1e-3)
        n_prev, n_cur = len(states_per_chord[ci - 1]), len(states_per_chord[ci])
        trans = np.zeros((n_prev, n_cur))
        dor = np.abs(origin[ci][None, :] - origin[ci - 1][:, None])
        trans += _W_FINGER_MOVE * dor / FINGER_SPACING_M
        trans += _W_SPEED * np.clip(dor / gap - _COMFORT_SPEED_M_S, 0, None)
        quick = gap < _QUICK_S
        helds = [{j: v for j, v in mem[a].items() if v[0] > t_new + _HELD_EPS_S}
                 for a in range(n_prev)]
        for a, pcb in enumerate(states_per_chord[ci - 1]):
            for b, ccb in enumerate(states_per_chord[ci]):
                extra = _W_RELEASE * len(_conflicts(helds[a], ccb, u[c]))
                if quick:
                    for cj, cn in zip(ccb, c, strict=True):
                        if cj in pcb and cj not in helds[a]:
                            pn = pc[pcb.index(cj)]
                            if u[pn] != u[cn]:
                                extra += _W_QUICK_REUSE * (1.0 - gap / _QUICK_S)
                trans[a, b] += extra
        tot = acc[:, None] + trans
        bp = np.argmin(tot, axis=0)
        acc = tot[bp, np.arange(n_cur)] + emis[ci]
        new_mem = []
        for b, ccb in enumerate(states_per_chord[ci]):
            held = dict(helds[bp[b]])
            for j in _conflicts(held, ccb, u[c]):
                del held[j]
            held.update({j: (float(offset[n]), float(u[n])) for j, n in zip(ccb, c, strict=True)})
            new_mem.append(held)
        mem = new_mem
        back.append(bp)
    s = int(np.argmin(acc))
    total = float(acc[s])
    for ci in range(len(chords) - 1, -1, -1):
        for j, n in zip(states_per_chord[ci][s], chords[ci], strict=True):
            out[int(n)] = int(j)
        if ci > 0:
            s = int(back[ci - 1][s])
    return out, total


def release_early(finger: np.ndarray, run: np.ndarray, key_u: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """When each note's finger actually presses, and which notes are out of reach.

    A held key is let go one step before a new press of its hand that it conflicts with (its
    finger is needed elsewhere, or the hand must move beyond its reach), never before its own
    onset step; a finger going straight from one key to another also lets go a step early so that
    it can lift and travel.

    Args:
        finger: (n,) global finger per note.
        run: (n, 2) steps [start, end) the goal holds each note's key.
        key_u: (n, 2) per note, its key's position along each hand's thumb->little axis (m):
            column h for hand h.

    Returns:
        (press (n, 2) steps [start, end), out_of_reach (n,) bool).
    """
    press = run.copy()
    flagged = np.zeros(len(finger), dtype=bool)
    shows = run[:, 1] > run[:, 0]
    for hand in (RIGHT, LEFT):
        base = hand * FINGERS_PER_HAND
        sel = np.nonzero((finger // FINGERS_PER_HAND == hand) & shows)[0]
        u = key_u[:, hand]
        for s in np.unique(run[sel, 0]):
            new = sel[run[sel, 0] == s]
            combo = tuple(int(finger[n]) - base for n in new)
            order = np.argsort(u[new], kind="stable")
            for a, b, _ in _overspan(tuple(combo[i] for i in order), u[new][order]):
                flagged[new[order[a]]] = flagged[new[order[b]]] = True
            held = sel[(press[sel, 0] < s) & (press[sel, 1] >= s)]
            for h in held:
                hj = int(finger[h]) - base
                if press[h, 1] == s:  # released at s: only a finger moving to a new key matters
                    bad = any(hj == cj and u[h] != u[n] for cj, n in zip(combo, new, strict=True))
                else:
                    bad = bool(_conflicts({hj: (0.0, float(u[h]))}, combo, u[new]))
                if bad:
                    press[h, 1] = max(press[h, 0] + 1, s - 1)
    return press, flagged


# -- trajectories ------------------------------------------------------------------------------
def hover_z() -> float:
    g = geometry()
    return float(g.top_z[g.is_black].max() + HOVER_ABOVE_BLACK_M)


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s ** 2)


def _shape(fixed: dict[int, float], rest_origin: float) -> tuple[np.ndarray, float]:
    """A hand position: (5,) fingertip u (thumb->little) and the index finger's u (m).

    The ``fixed`` (pressing) fingers stay on their keys; the hand's origin (index-finger u) is
    where those keys put it, and the free fingers take their natural place about it, pushed to
    stay at least MIN_SPACING_M from their neighbours and in thumb->little order.
    """
    if fixed:
        origin = float(np.mean([fixed[j] - natural_offset(j) for j in fixed]))
    else:
        origin = rest_origin
    u = np.array([origin + natural_offset(j) for j in range(FINGERS_PER_HAND)])
    pinned = np.zeros(FINGERS_PER_HAND, dtype=bool)
    for j, v in fixed.items():
        u[j] = v
        pinned[j] = True
    return _order(u[None], pinned[None])[0], origin


def synthesize(song: MidiSong, finger: np.ndarray, run: np.ndarray, n_steps: int,
               dt: float = CONTROL_TIMESTEP_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fingertip targets for a fingering: (fingertips (T,10,3), fingering (T,10), key (T,10))."""
    keys = song.pitch - LOWEST_PITCH
    tips = np.zeros((n_steps, NUM_FINGERS, 3))
    fingering = np.zeros((n_steps, NUM_FINGERS), dtype=np.float32)
    key_of = np.full((n_steps, NUM_FINGERS), -1, dtype=np.int64)
    for hand in (RIGHT, LEFT):
        d = 1.0 if hand == RIGHT else -1.0  # u = d * y grows thumb -> little
        base_f = hand * FINGERS_PER_HAND
        sel = np.nonzero((finger >= base_f) & (finger < base_f + FINGERS_PER_HAND)
                         & (run[:, 1] > run[:, 0]))[0]
        hu, hx = _hand_path(keys, finger, run, sel, hand, n_steps)
        pinned = np.zeros((n_steps, FINGERS_PER_HAND), dtype=bool)
        for j in range(FINGERS_PER_HAND):
            f = base_f + j
            mine = sel[finger[sel] == f]
            mine = mine[np.argsort(run[mine, 0], kind="stable")]
            pinned[:, j] = _finger_track(keys, run, mine, j, d * hu[:, j], hx[:, j], f, tips,
                                         fingering, key_of)
        sl = slice(base_f, base_f + FINGERS_PER_HAND)
        tips[:, sl, 1] = d * _order(d * tips[:, sl, 1], pinned)
    return tips.astype(np.float32), fingering, key_of


def _hand_path(keys: np.ndarray, finger: np.ndarray, run: np.ndarray, sel: np.ndarray,
               hand: int, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """A hand's finger positions per step between its keyframes (one per distinct run start).

    Returns:
        (u (T, 5): y along the hand (thumb -> little grows), x (T, 5)), in metres.
    """
    g = geometry()
    press = g.press_points()[0]
    d = 1.0 if hand == RIGHT else -1.0
    base_f = hand * FINGERS_PER_HAND
    home = _RIGHT_HOME_KEY if hand == RIGHT else _LEFT_HOME_KEY
    prev_origin = d * g.center[home, 1]
    starts = np.unique(run[sel, 0]) if len(sel) else np.array([0])
    shapes_u, shapes_x, t_from, t_to = [], [], [], []
    for ki, s in enumerate(starts):
        now = sel[(run[sel, 0] <= s) & (run[sel, 1] > s)]  # pressing at step s (incl. held)
        fixed_u: dict[int, float] = {}
        fixed_x: list[float] = []
        for n in now[np.argsort(run[now, 0])]:  # newest press wins a shared finger
            fixed_u[int(finger[n]) - base_f] = d * press[keys[n], 1]
            fixed_x.append(press[keys[n], 0])
        u, prev_origin = _shape(fixed_u, prev_origin)
        x = np.full(FINGERS_PER_HAND, float(np.mean(fixed_x)) if fixed_x else press[home, 0])
        x[THUMB] = THUMB_REST_X_M
        for n in now:
            x[int(finger[n]) - base_f] = press[keys[n], 0]
        shapes_u.append(u)
        shapes_x.append(x)
        if ki + 1 < len(starts):
            nxt = starts[ki + 1]
            # Move once the fingers that do not carry over have released (or mid-way).
            leaving = now[run[now, 1] <= nxt]
            rel = float(run[leaving, 1].max() - 1) if len(leaving) else float(s)
            t0 = float(np.clip(rel, s, nxt - 1))
            t0 = min(t0, s + 0.5 * (nxt - s))
            t_from.append(t0)
            t_to.append(float(nxt))
    steps = np.arange(n_steps, dtype=np.float64)
    hu = np.repeat(shapes_u[0][None], n_steps, axis=0)
    hx = np.repeat(shapes_x[0][None], n_steps, axis=0)
    for ki in range(len(t_from)):
        a, b = t_from[ki], t_to[ki]
        s = _min_jerk((steps - a) / max(b - a, 1e-9))[:, None]
        m = steps >= a
        hu[m] = ((1 - s) * shapes_u[ki] + s * shapes_u[ki + 1])[m]
        hx[m] = ((1 - s) * shapes_x[ki] + s * shapes_x[ki + 1])[m]
    return hu, hx


def _finger_track(keys: np.ndarray, run: np.ndarray, mine: np.ndarray, j: int, ty: np.ndarray,
                  tx: np.ndarray, f: int, tips: np.ndarray, fingering: np.ndarray,
                  key_of: np.ndarray) -> np.ndarray:
    """One finger's fingertip track: its hand-path position, blended onto each of its presses.

    Press weights with cosine ramps that leave each gap's middle fully lifted. Writes finger f's
    columns of ``tips``, ``fingering`` and ``key_of`` in place.

    Args:
        mine: indices of the notes finger f plays, in time order.
        j: the finger's index in its hand (0 = thumb); ty, tx: its hand-path y and x (T,).

    Returns:
        (T,) bool, the steps the finger is fully on a key.
    """
    press = geometry().press_points()[0]
    n_steps = len(ty)
    w = np.zeros(n_steps)
    z_free = hover_z() + (_THUMB_LIFT_M if j == THUMB else 0.0)
    tx, ty, tz = tx.copy(), np.asarray(ty, dtype=np.float64), np.full(n_steps, z_free)
    px, py, pz = tx.copy(), ty.copy(), tz.copy()
    for q, n in enumerate(mine):
        a, b = int(run[n, 0]), int(run[n, 1])
        k = int(keys[n])
        gap_before = a - (int(run[mine[q - 1], 1]) if q > 0 else -10 ** 6)
        gap_after = (int(run[mine[q + 1], 0]) if q + 1 < len(mine) else 10 ** 6) - b
        n_in = min(_RAMP_STEPS, (gap_before - 1) // 2)
        n_out = min(_RAMP_STEPS, (gap_after - 1) // 2)
        w[a:b] = 1.0
        px[a:b], py[a:b], pz[a:b] = press[k, 0], press[k, 1], press[k, 2]
        fingering[a:b, f] = 1.0
        key_of[a:b, f] = k
        for dd in range(1, n_in + 1):
            i = a - dd
            if 0 <= i < n_steps and w[i] < 1.0:
                w[i] = 0.5 * (1 + np.cos(np.pi * dd / (n_in + 1)))
                px[i], py[i], pz[i] = press[k]
        for dd in range(n_out):
            i = b + dd
            if 0 <= i < n_steps:
                w[i] = 0.5 * (1 + np.cos(np.pi * (dd + 1) / (n_out + 1)))
                px[i], py[i], pz[i] = press[k]
    tips[:, f, 0] = (1 - w) * tx + w * px
    tips[:, f, 1] = (1 - w) * ty + w * py
    tips[:, f, 2] = (1 - w) * tz + w * pz
    return w >= 1.0


def _fit(v: float, lo: float, hi: float) -> float:
    """v clipped into [lo, hi], or the middle of the two where the room is empty (cramped)."""
    return float(np.clip(v, lo, hi)) if lo <= hi else 0.5 * (lo + hi)


def _order(u: np.ndarray, pinned: np.ndarray) -> np.ndarray:
    """Pushes unpinned fingertips (T, 5) so that u grows thumb -> little by >= MIN_SPACING_M.

    Pinned fingers (pressing a key) never move; a lifting finger between two others is clamped
    into the room they leave (or centred when there is none), so hands never look crossed.
    """
    out = u.copy()
    g = MIN_SPACING_M
    for t in range(len(u)):
        row, pin = out[t], pinned[t]
        js = np.nonzero(pin)[0]
        lo_b = np.full(FINGERS_PER_HAND, -np.inf)
        hi_b = np.full(FINGERS_PER_HAND, np.inf)
        for p in js:
            for j in range(FINGERS_PER_HAND):
                if j > p:
                    lo_b[j] = max(lo_b[j], row[p] + (j - p) * g)
                elif j < p:
                    hi_b[j] = min(hi_b[j], row[p] - (p - j) * g)
        for j in range(FINGERS_PER_HAND):
            if not pin[j]:
                row[j] = _fit(row[j], lo_b[j], hi_b[j])
        for j in range(1, FINGERS_PER_HAND):  # free neighbours among themselves
            if not pin[j] and row[j] < row[j - 1] + g:
                row[j] = _fit(row[j - 1] + g, lo_b[j], hi_b[j])
        for j in range(FINGERS_PER_HAND - 2, -1, -1):
            if not pin[j] and row[j] > row[j + 1] - g:
                row[j] = _fit(row[j + 1] - g, lo_b[j], hi_b[j])
    return out


def plan(song: MidiSong, dt: float = CONTROL_TIMESTEP_S, fingers: np.ndarray | None = None
         ) -> Plan:
    """Plans a fingering (unless ``fingers`` is given) and synthesizes fingertip trajectories.

    Args:
        song: the song in episode time (its goal roll defines the steps).
        dt: control timestep (s).
        fingers: optional (n,) fingers per note to use as is (e.g. from video); -1 entries are
            planned.

    Returns:
        A :class:`Plan` with T = the goal roll's length.
    """
    g = geometry()
    goal = current_goal(song, dt)
    n_steps = len(goal)
    run = press_runs(song, dt, goal)
    keys = song.pitch - LOWEST_PITCH
    key_y = g.center[keys, 1]
    black = g.is_black[keys]
    sf, _ = note_steps(song, dt)
    finger = np.full(song.n_notes, -1, dtype=np.int64)
    if fingers is not None:
        finger[:] = fingers
    todo = finger < 0
    cost = 0.0
    if todo.any():
        hand, c_h = assign_hands(key_y, sf, run[:, 1])
        known = ~todo
        hand[known] = finger[known] // FINGERS_PER_HAND
        cost += c_h
        for h in (RIGHT, LEFT):
            d = 1.0 if h == RIGHT else -1.0
            u = d * key_y
            idx = np.nonzero(hand == h)[0]
            chords = chords_of(sf[idx], u[idx])
            chords = [idx[c] for c in chords]
            local, c_f = assign_fingers_hand(u, black, sf, run[:, 1], chords, dt)
            cost += c_f
            for n, j in local.items():
                if todo[n]:
                    finger[n] = h * FINGERS_PER_HAND + j
    hand = finger // FINGERS_PER_HAND
    press, flagged = release_early(finger, run, np.stack([key_y, -key_y], axis=1))
    tips, fingering, key_of = synthesize(song, finger, press, n_steps, dt)
    return Plan(finger=finger, hand=hand, fingertips=tips, fingering=fingering,
                key_of_finger=key_of, run=run, dt=dt, cost=cost, press=press,
                out_of_reach=flagged)
