"""The corrected expert's plan: when each finger presses which key, and its fingertip targets.

From the human (or planner's) fingertips and the key each finger plays per control step
(``key_of_finger``, :mod:`pandora_data.robot.schedule`) to the robot's press schedule and the
IK targets of the retarget stage (:mod:`pandora_data.stages.retarget`):

* :func:`lead_schedule`: presses start ``lead_steps`` before the goal onset and are held
  ``hold_steps`` past the goal release (a key commanded up at step t is already up after it).
* :func:`release_for_jumps`: holds that would keep a hand from leaping to its next onset end early.
* :func:`infeasible_holds`: with ``retarget.hold_tol_mm``, holds the plan's IK cannot keep on
  their keys are let go too (with ``jump_m`` large: in place of the leap rule).
* :func:`hand_over`: a press one hand cannot reach goes to the other hand's free thumb, or the
  chord is rolled within the onset tolerance.
* :func:`expert_targets`: pressing fingertips on their keys at the press depth, the others above
  the keys, a finger waiting above its key before pressing it (:func:`approach_and_lift`) and the
  hovering fingers taking the hand shape of the coming onset (:func:`shape_ahead`).
"""

from __future__ import annotations

import numpy as np

from pandora_data import schema
from pandora_data.metrics import ONSET_TOLERANCE_STEPS
from pandora_data.piano import geometry
from pandora_data.robot.config import RetargetConfig
from pandora_data.robot.schedule import press_starts, step_after, step_before

_JUMP_M = 0.06  # a hand's onset this far (y, centroids) from the keys it holds is a leap
# A hold cut for a leap keeps its key this long at least. Nocturne, onset F1 averaged over press
# depths 9.7/10/10.3 mm: 0.818 (2 steps), 0.852 (3), 0.865 (4), 0.834 (5). The shortest presses
# were the thumb's: the weak wrist servo had two steps to flex it down onto the key.
_MIN_HOLD_STEPS = 4
_MAX_RELEASE_STEPS = 20  # look this far back for a hold that delays a leap
APPROACH_STEPS = 3  # a finger hovers over its key this many steps before pressing it
_APPROACH_M = 0.02  # ... this far above the key top
_LIFT_STEPS = 1
_HAND_OVER_REACH_M = 0.12  # thumb to the hand's furthest key when it takes the other's note
_RELEASE_M = 0.006  # above the key top between two strikes of the same key
_CALM_STEPS = 4  # a press is led at a shallow depth only after this many steps without presses


def _hand(f: int) -> slice:
    """The columns (fingers) of finger f's hand."""
    first = f - f % schema.FINGERS_PER_HAND
    return slice(first, first + schema.FINGERS_PER_HAND)


def press_end(kof: np.ndarray, t: int, f: int) -> int:
    """The step after the run of finger f's key that covers step t (t's key held from t on)."""
    key = kof[t, f]
    end = t + 1
    while end < len(kof) and kof[end, f] == key:
        end += 1
    return end


def hold_before(kof: np.ndarray, t0: int, f: int, max_back: int) -> tuple[int, int, int] | None:
    """``(start, end, key)`` of finger f's press on at step t0 - 1, or else the one that ended
    most recently, at most ``max_back`` steps before t0 (a finger that lifts a step before its
    hand leaps still holds until then); the run may go on through t0 (end exclusive). None: no
    such press."""
    end = t0
    while end > 0 and kof[end - 1, f] < 0 and t0 - end < max_back:
        end -= 1
    if end == 0 or kof[end - 1, f] < 0:
        return None
    key = int(kof[end - 1, f])
    start = end - 1
    while start > 0 and kof[start - 1, f] == key:
        start -= 1
    return start, press_end(kof, end - 1, f), key


def lead_schedule(key_of_finger: np.ndarray, lead: int, hold: int | None = None,
                  hold_near_m: float | None = None) -> np.ndarray:
    """Each finger's press schedule: presses start ``lead`` steps early and end ``hold`` steps
    after the goal's release (``None``: ``-lead``, the whole press shifted).

    A later press of the same finger wins where the two overlap; a re-struck key keeps a
    one-step gap before its next strike (where the finger lifts just off the key). With
    ``hold_near_m``, a hold is extended (``hold`` > 0) only while the hand's next onset in that
    time lies within this distance (y) of the held key: a hand that must move on lets go.
    """
    hold = -lead if hold is None else hold
    if lead <= 0 and hold == 0:
        return key_of_finger.copy()
    n = len(key_of_finger)
    out = np.full_like(key_of_finger, -1)
    starts = press_starts(key_of_finger)
    y = geometry().center[:, 1]
    for f in range(key_of_finger.shape[1]):
        col = key_of_finger[:, f]
        hand = _hand(f)
        runs = [(int(t), press_end(key_of_finger, int(t), f)) for t in np.nonzero(starts[:, f])[0]]
        for i, (s, e) in enumerate(runs):
            s2, e2 = max(s - lead, 0), min(e + hold, n)
            if hold > 0 and hold_near_m is not None:
                window = slice(max(e - lead, 0), min(e + hold + lead, n))
                new = key_of_finger[window, hand][starts[window, hand]]
                if len(new) and np.abs(y[new] - y[col[s]]).max() > hold_near_m:
                    e2 = e
            if i + 1 < len(runs):
                nxt = max(runs[i + 1][0] - lead, 0)
                e2 = min(e2, nxt - 1 if col[runs[i + 1][0]] == col[s] else nxt)
            if e2 > s2:
                out[s2:e2, f] = col[s]
    return out


def led_steps(kof: np.ndarray, led: np.ndarray, lead: int) -> np.ndarray:
    """(T, 10) bool: the steps a press is commanded before its goal onset (the lead)."""
    ahead = np.zeros(led.shape, dtype=bool)
    later = kof.copy()
    for _ in range(lead):
        later = step_after(later)
        ahead |= (led >= 0) & (led != kof) & (later == led)
    return ahead


def _calm(led: np.ndarray) -> np.ndarray:
    """(T, 10) bool: no press of the finger's hand starts, and the finger presses nothing, in the
    ``_CALM_STEPS`` steps before (a finger with time to settle over its key needs no push)."""
    starts = press_starts(led)
    n = len(led)
    out = np.zeros(led.shape, dtype=bool)
    for h in range(2):
        sl = slice(h * schema.FINGERS_PER_HAND, (h + 1) * schema.FINGERS_PER_HAND)
        hand_start = starts[:, sl].any(axis=1)
        for t in range(n):
            lo = max(t - _CALM_STEPS, 0)
            if not hand_start[lo:t].any():
                out[t, sl] = ~(led[lo:t, sl] >= 0).any(axis=0)
    return out


def expert_targets(fingertips: np.ndarray, kof: np.ndarray, cfg: RetargetConfig,
                   cut: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot targets for the corrected expert: led press schedule, releases, approaches.

    Args:
        fingertips: (T, 10, 3) human (or planner's) fingertips, piano frame (m); NaN unknown.
        kof: (T, 10) key each finger plays per step in the goal's timing (-1 none).
        cfg: the retarget options (lead, hold, press depth, clearance, hand scale, speed).
        cut: (T, 10) bool, steps of held presses to let go of (:func:`infeasible_holds`), or None.

    Returns:
        (targets (T, 10, 3), led key_of_finger (T, 10), guided (T, 10) bool: the approach and
        lift steps of :func:`approach_and_lift`).
    """
    from pandora_data.robot.ik import robot_targets

    base = cfg.lead_steps
    led = release_for_jumps(lead_schedule(kof, base, cfg.hold_steps, cfg.hold_near_m),
                            cfg.transport_speed, jump_m=cfg.jump_m, reach_m=cfg.leap_reach_m)
    if cut is not None:
        led = np.where(cut, -1, led)
    targets = robot_targets(fingertips, led, press_depth_m=cfg.press_depth_m,
                            clearance_m=cfg.clearance_m, hand_scale=cfg.hand_scale)
    hover = led < 0
    g = geometry()
    if cfg.lead_depth_m is not None:  # the led steps only reach into the key, not to the bottom
        ahead = led_steps(kof, led, base) & _calm(led)
        keys = led[ahead]
        targets[ahead, 2] = g.top_z[keys] - min(cfg.lead_depth_m, cfg.press_depth_m)
    # A re-struck key: in the one-step gap lift just off the key instead of flying to hover.
    prev, nxt = step_before(led), step_after(led)
    gap = hover & (prev >= 0) & (prev == nxt)
    for t, f in np.argwhere(gap):
        k = prev[t, f]
        targets[t, f] = g.press_point(int(k), thumb=f % schema.FINGERS_PER_HAND == 0)
        targets[t, f, 2] = g.top_z[k] + _RELEASE_M
    shape_ahead(targets, led, base)
    guided = approach_and_lift(targets, led, g)
    return targets, led, guided


def shape_ahead(targets: np.ndarray, led: np.ndarray, base: int) -> None:
    """Hovering fingers take on the hand's shape of the coming onset while it is approached.

    The press schedule is led (``base`` steps) and its key is approached ``APPROACH_STEPS``
    earlier still, but the human's (or planner's) other fingers only get to the new hand position
    at the onset itself: meanwhile the IK would have to stretch the pressing finger away from
    its fingers' targets and leave the hand between the two positions. From the approach on,
    the hand's hovering fingers aim (in the key plane) where they will be at the onset. Edits
    ``targets`` in place.
    """
    n = len(led)
    src = targets.copy()
    for t, f in np.argwhere(press_starts(led)):
        at = min(t + base, n - 1)
        hand = range(5 * (f // 5), 5 * (f // 5) + 5)
        for s in range(max(t - APPROACH_STEPS, 0), at):
            for o in hand:
                if o != f and led[s, o] < 0 and led[at, o] < 0 and not np.isnan(src[at, o, 0]):
                    targets[s, o, :2] = src[at, o, :2]


def approach_and_lift(targets: np.ndarray, led: np.ndarray, g) -> np.ndarray:
    """Hovering fingers wait above the key they press next, and leave a key straight upward.

    A hovering finger's own target (the human's, or the planner's) may lie anywhere; a finger
    that reaches its key sideways in the last step arrives late or strikes a neighbour. For
    ``APPROACH_STEPS`` steps before each press the finger's target is its key's press point
    at ``_APPROACH_M`` above the key top, and for ``_LIFT_STEPS`` after a release it lifts above
    the key it left. Edits ``targets`` in place.

    Returns:
        (T, 10) bool, the steps and fingers whose target was set here.
    """
    n = len(led)
    guided = np.zeros(led.shape, dtype=bool)
    points = g.press_points()
    for t, f in np.argwhere(press_starts(led)):
        k = led[t, f]
        press = points[int(f % schema.FINGERS_PER_HAND == 0)]
        for s in range(t - 1, max(t - 1 - APPROACH_STEPS, -1), -1):
            if led[s, f] >= 0 or guided[s, f]:
                break
            targets[s, f, :2] = press[k, :2]
            targets[s, f, 2] = max(targets[s, f, 2], g.top_z[k] + _APPROACH_M) \
                if not np.isnan(targets[s, f, 2]) else g.top_z[k] + _APPROACH_M
            guided[s, f] = True
    for t, f in np.argwhere((led >= 0) & (step_after(led) < 0)):
        k = led[t, f]
        press = points[int(f % schema.FINGERS_PER_HAND == 0)]
        for s in range(t + 1, min(t + 1 + _LIFT_STEPS, n)):
            if led[s, f] >= 0 or guided[s, f]:
                break
            targets[s, f, :2] = press[k, :2]
            targets[s, f, 2] = g.top_z[k] + _APPROACH_M
            guided[s, f] = True
    return guided


def infeasible_holds(led: np.ndarray, error: np.ndarray, tol_m: float) -> np.ndarray:
    """The steps of held presses the IK could not keep on their keys, to the end of each hold.

    A hold (the press's steps after its first ``_MIN_HOLD_STEPS``) whose fingertip the IK leaves
    more than ``tol_m`` from its target has been pulled off by the hand's other presses (a
    leap, a wide chord): from that step on it is let go, so the IK meets the others exactly.
    Where holding costs nothing the key is held to its end, whatever the distance to the hand's
    next onset (:func:`release_for_jumps` cuts by distance alone).

    Args:
        led: (T, 10) the press schedule the IK solved (-1 none).
        error: (T, 10) that IK's fingertip errors (m; NaN no target).
        tol_m: largest error a hold keeps (m).

    Returns:
        (T, 10) bool, the steps to let go of.
    """
    cut = np.zeros(led.shape, dtype=bool)
    bad = np.nan_to_num(error, nan=0.0) > tol_m
    for t, f in np.argwhere(press_starts(led)):
        end = press_end(led, int(t), int(f))
        late = np.nonzero(bad[t + _MIN_HOLD_STEPS:end, f])[0]
        if len(late):
            cut[t + _MIN_HOLD_STEPS + late[0]:end, f] = True
    return cut


def release_for_jumps(led: np.ndarray, speed_m_s: float, dt: float = schema.CONTROL_TIMESTEP_S,
                      jump_m: float = _JUMP_M, reach_m: float = 0.0) -> np.ndarray:
    """Ends held keys early where the same hand must leap to its next onset.

    A hand holding keys (a bass note) while its next onset lies far from them (centroids ``_JUMP_M``
    apart, e.g. the chord an octave up) can only make the onset if it lets go first: its forearm servos need
    about ``distance / speed_m_s`` to get there. Presses are cut at that time before the onset,
    never shorter than ``_MIN_HOLD_STEPS`` (the onset itself is what is scored; a note that
    cannot be held is better released than dragging the hand away from the next one).

    A hand still holding the key is not where it held it from: its other fingers already
    spread toward the onset, so with ``reach_m`` the forearm's travel after the release is the
    distance less that reach (a hold nearer than ``reach_m`` is let go at the onset only).

    Args:
        led: (T, 10) key each finger presses per step (-1 none).
        speed_m_s: forearm transport speed the schedule allows for (m/s); <= 0 disables.
        jump_m: a held key this far (y) from the onset's keys' centroid makes it a leap (m).
        reach_m: how far toward the onset the hand reaches while holding (m; 0: nowhere).

    Returns:
        a new (T, 10) schedule.
    """
    out = led.copy()
    if speed_m_s <= 0:
        return out
    y = geometry().center[:, 1]
    onset = press_starts(led)
    for h in range(2):
        fingers = np.arange(5 * h, 5 * h + 5)
        for t0 in np.nonzero(onset[1:, fingers].any(axis=1))[0] + 1:
            new = [f for f in fingers if onset[t0, f]]
            goal_y = float(np.mean(y[led[t0, new]]))
            for f in fingers:
                hold = hold_before(out, int(t0), int(f), _MAX_RELEASE_STEPS)
                if hold is None:
                    continue
                start, end, key = hold
                dist = abs(goal_y - y[key])
                if dist < jump_m:  # the hand plays both from about one position: keep holding
                    continue
                need = int(np.ceil(max(dist - reach_m, 0.0) / speed_m_s / dt))
                if end <= t0 - need:
                    continue
                cut = max(t0 - need, start + _MIN_HOLD_STEPS)
                out[cut:end, f] = -1
    return out


def holds_to_cut(held: np.ndarray, configured: np.ndarray, goal_onsets: np.ndarray,
                 hits: list[np.ndarray], wrong: list[np.ndarray], lead: int) -> np.ndarray:
    """The holds of the held plan to let go of as the configured plan does, judged by the two
    plans' first passes.

    The two plans differ where the configured one lets go of a key earlier (a hold cut for a
    leap, a release ahead of the goal's). Each such run of a finger's steps is judged on the
    window from its first step to its hand's next onset (plus the lead and the onset
    tolerance): where the configured plan's pass played more of that hand's goal onsets there,
    net of the wrong onsets sounded in the window, the run is cut; where the held pass did as
    well, the hold is kept (it is what holds the notes).

    Args:
        held, configured: (T, 10) the two plans' led press schedules (-1 none).
        goal_onsets: (T, 88) bool, the goal roll's onsets.
        hits: per plan (held, configured), (T, 88) bool: the goal onsets its pass hit.
        wrong: per plan, (T, 88) bool: the wrong key-down onsets its pass sounded.
        lead: the plans' ``lead_steps``.

    Returns:
        (T, 10) bool, the held plan's steps to let go of.
    """
    n = len(held)
    cut = np.zeros(held.shape, dtype=bool)
    starts = press_starts(held)
    tol = ONSET_TOLERANCE_STEPS
    extra = (held >= 0) & (configured < 0)
    for f in range(held.shape[1]):
        hand = _hand(f)
        d = np.diff(np.r_[0, extra[:, f].astype(np.int8), 0])
        for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True):
            nxt = np.flatnonzero(starts[a:, hand].any(axis=1))
            stop = a + int(nxt[0]) if len(nxt) and nxt[0] <= b - a + _MAX_RELEASE_STEPS else b
            window = slice(a, min(stop + lead + tol + 1, n))
            keys = np.zeros(goal_onsets.shape[1], dtype=bool)
            for plan in (held, configured):
                pressed = plan[window, hand]
                keys[pressed[pressed >= 0]] = True
            mine = goal_onsets[window] & keys
            held_score, conf_score = ((h[window] & mine).sum() - w[window].sum()
                                      for h, w in zip(hits, wrong, strict=True))
            if conf_score > held_score:
                cut[a:b, f] = True
    return cut


def ik_masks(led: np.ndarray, guided: np.ndarray, cfg: RetargetConfig) -> tuple[np.ndarray, np.ndarray]:
    """(clear, weights) of the expert IK: which fingers stay above the keys, and their weights.

    Equal fingertip weights for the presses and the guided approaches: favouring onsets over
    hovering fingers measured worse (the neglected fingers then hit neighbouring keys). The
    other hovering fingers only need to stay clear of the keys (a hard IK constraint), so
    their human positions are a weak preference.
    """
    clear = led < 0
    return clear, np.where(clear & ~guided, cfg.hover_weight, 1.0)

def hand_over(kof: np.ndarray, presses: list[tuple[int, int, int, int]], pad: int
              ) -> tuple[np.ndarray, int, int]:
    """Gives presses one hand cannot reach to the other hand's thumb, where it is free.

    A left hand stretched over a wide chord cannot reach its top note with the thumb (the
    Shadow thumb reaches less far than a pianist's), but the right hand's thumb often can: it is
    free and the right hand plays above that note. The press goes to that thumb when the thumb
    presses nothing from ``pad`` steps before the press to its end and the other hand's keys in
    that time all lie on its own side of the note, within ``_HAND_OVER_REACH_M``.

    Args:
        kof: (T, 10) key per finger and step (-1 none), without the unreachable presses.
        presses: (start, end, finger, key) of the unreachable presses.
        pad: steps before a press the finger must be free (approach and lead).

    Where that thumb is free but its hand plays on the wrong side of the note or too far from
    it, the chord is rolled instead (:func:`roll`); where the thumb is busy, the press stays
    unreachable.

    Returns:
        (the new schedule, presses handed over, chords rolled).
    """
    y = geometry().center[:, 1]
    out = kof.copy()
    moved = rolled = 0
    for t, end, f, k in presses:
        other = 1 - f // 5
        thumb = 5 * other
        lo, hi = max(t - pad, 0), min(end + 1, len(out))
        if (out[lo:hi, thumb] >= 0).any():
            continue
        keys = out[lo:hi, 5 * other:5 * other + 5]
        ys = y[keys[keys >= 0]]
        # The right hand (other == 0) plays above the note, the left hand below it.
        side = ys - y[k] if other == 0 else y[k] - ys
        if len(ys) and (side.min() <= 0 or side.max() > _HAND_OVER_REACH_M):
            rolled += roll(out, t, end, f, k)
            continue
        out[t:end, thumb] = k
        moved += 1
    return out, moved, rolled


def roll(kof: np.ndarray, t: int, end: int, f: int, k: int) -> int:
    """Plays a chord too wide for the hand as a quick arpeggio inside the onset tolerance.

    The hand's other notes of the chord sound one step (``ONSET_TOLERANCE_STEPS``) after
    their press starts and are released right after, and the unreachable note starts one step
    late, once the hand is free to shift toward it: both land within the tolerance of the
    onset. Edits ``kof`` in place; returns 1 if the chord was rolled.
    """
    if end - t < 2:
        return 0
    hand = range(5 * (f // 5), 5 * (f // 5) + 5)
    chord = [o for o in hand if o != f and kof[t, o] >= 0 and (t == 0 or kof[t - 1, o] != kof[t, o])]
    if not chord:
        return 0
    for o in chord:
        kof[t + ONSET_TOLERANCE_STEPS:press_end(kof, t, o), o] = -1
    kof[t + ONSET_TOLERANCE_STEPS:end, f] = k
    return 1
